"""Correctness against the libraries users already hold: inputs written by webdataset's
TarWriter, ``datasets``' to_parquet, COCO files read back by pycocotools, nuScenes layouts
scored as they were analysed, and scikit-learn's brace and estimator conventions. Each test
compares our result with that library's own reader (the correctness issue, round three)."""

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import LikelihoodBank
from datasetequity.cli import build_parser, main
from datasetequity.sources import create_source

from fakes import make_coco, make_nuscenes

FAST = ["--shard-size", "2", "--batch-size", "2", "--workers", "0", "--projection", "pca", "--quiet"]


def _jpeg(array) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "JPEG", quality=90)
    return buffer.getvalue()


def _png(array) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "PNG")
    return buffer.getvalue()


@pytest.fixture(scope="module")
def crops(photos):
    rng = np.random.default_rng(0)
    out = []
    for k in range(12):
        photo = photos[k % 2]
        y, x = rng.integers(0, photo.shape[0] - 64), rng.integers(0, photo.shape[1] - 96)
        out.append(np.ascontiguousarray(photo[y:y + 64, x:x + 96]))
    return out


def _member_bytes(sample) -> bytes:
    with open(sample.path, "rb") as handle:
        handle.seek(sample.member.offset)
        return handle.read(sample.member.size)


# -- 1. score reads SOURCE as the bank's source was read ----------------------------------------
@pytest.fixture(scope="module")
def nuscenes_run(tmp_path_factory, photos):
    root = make_nuscenes(tmp_path_factory.mktemp("ns"), photos)
    run = tmp_path_factory.mktemp("ns-run") / "run"
    assert main(["analyze", str(root), "--dataset", "nuscenes", "--version", "v1.0-mini", "--split", "all",
                 "--cameras", "CAM_FRONT,CAM_BACK", "--out", str(run), *FAST]) == 0
    return root, run


def test_score_of_the_training_images_finds_each_itself_with_the_banks_cameras(nuscenes_run, tmp_path):
    root, run = nuscenes_run
    out = tmp_path / "scores.parquet"
    # No source flag: the bank's dataset, version, split and both cameras are the defaults.
    assert main(["score", str(run), str(root), "--out", str(out), "--quiet"]) == 0
    scores, bank = pd.read_parquet(out), LikelihoodBank.load(run).to_pandas()
    assert sorted(scores["sample_id"]) == sorted(bank["sample_id"])
    assert (scores["nearest_id"] == scores["sample_id"]).all() and (scores["nn_distance"] < 1e-4).all()
    # The same flags given explicitly are taken; other cameras would be another space: refused.
    assert main(["score", str(run), str(root), "--version", "v1.0-mini", "--cameras", "CAM_FRONT,CAM_BACK",
                 "--out", str(tmp_path / "again.parquet"), "--quiet"]) == 0
    assert main(["score", str(run), str(root), "--cameras", "CAM_FRONT", "--out", str(tmp_path / "no.parquet"), "--quiet"]) == 2
    assert not (tmp_path / "no.parquet").exists()


def test_a_two_camera_bank_is_not_scored_from_single_images(nuscenes_run, tmp_path, capsys):
    root, run = nuscenes_run
    assert main(["score", str(run), str(root / "samples"), "--dataset", "folder", "--out", str(tmp_path / "s.parquet"), "--quiet"]) == 2
    assert "combined embeddings of cameras CAM_FRONT, CAM_BACK" in capsys.readouterr().err


def test_score_takes_coco_and_hf_options_from_the_bank(tmp_path, photos):
    pytest.importorskip("datasets", reason="the dev extra installs datasets, to write the test data the way it does")
    from fakes import make_hf

    images, annotations, _ = make_coco(tmp_path / "coco", photos)
    run = tmp_path / "coco-run"
    assert main(["analyze", str(images), "--dataset", "coco", "--annotations", str(annotations), "--out", str(run), *FAST]) == 0
    assert main(["score", str(run), str(images), "--out", str(tmp_path / "c.parquet"), "--quiet"]) == 0
    coco_scores = pd.read_parquet(tmp_path / "c.parquet")
    assert set(coco_scores["sample_id"]) == set(LikelihoodBank.load(run).sample_ids)
    root, columns = make_hf(tmp_path / "hf", photos)
    run = tmp_path / "hf-run"
    assert main(["analyze", str(root / "parquet"), "--dataset", "hf", "--id-column", "uid", "--out", str(run), *FAST]) == 0
    assert main(["score", str(run), str(root / "parquet"), "--out", str(tmp_path / "h.parquet"), "--quiet"]) == 0
    ids = pd.read_parquet(tmp_path / "h.parquet")["sample_id"]
    assert set(ids) == set(columns["uid"]) - {"img-003"}  # the uid column, not row positions


def test_every_source_flag_of_analyze_is_taken_by_score_and_embed():
    parser = build_parser()
    subparsers = {name: sub for action in parser._actions if hasattr(action, "choices") and isinstance(action.choices, dict)
                  for name, sub in action.choices.items()}
    group = next(g for g in subparsers["analyze"]._action_groups if g.title == "input")
    flags = {option for action in group._group_actions for option in action.option_strings}
    assert {"--dataset", "--cameras", "--version", "--annotations", "--id-column", "--image-key"} <= flags
    for command in ("score", "embed"):
        taken = {option for action in subparsers[command]._actions for option in action.option_strings}
        assert flags <= taken, f"{command} lacks {sorted(flags - taken)}"


def _fit_parity_gaps(estimator_class, parser, tmp_path) -> list[str]:
    """Each parameter of ``estimator_class`` that analyze or cluster lacks as a flag with the same
    default, or that a --config TOML file cannot set."""
    from datasetequity.cli.config import load_config

    params = estimator_class().get_params()
    gaps = []
    for command in ("analyze", "cluster"):
        options = parser.commands[command].options
        args = parser.parse_args([command, "x", "--out", "o"])
        gaps += [f"{command}: no flag for {name}" for name in params if name not in options]
        gaps += [f"{command}: {name} defaults to {getattr(args, name)!r}, the estimator to {default!r}"
                 for name, default in params.items() if name in options and getattr(args, name) != default]
        toml = tmp_path / f"{command}.toml"  # every parameter as a TOML key (TOML has no null: set ones only)
        toml.write_text("".join(f"{name} = {json.dumps(value)}\n" for name, value in params.items() if value is not None))
        try:
            read = load_config(toml, parser.commands[command])
        except SystemExit as error:
            gaps.append(f"{command}: {error}")
        else:
            gaps += [f"{command}: TOML key {name} read as {read.get(name)!r}" for name, value in params.items()
                     if value is not None and read.get(name) != value]
    return gaps


def test_every_fit_parameter_has_a_flag_and_a_toml_key_with_the_estimators_default(tmp_path):
    import dataclasses

    from datasetequity import DatasetEquity
    from datasetequity.fit_options import FIT_OPTIONS

    assert sorted(o.name for o in FIT_OPTIONS) == sorted(DatasetEquity().get_params())  # the table is the parameters
    assert _fit_parity_gaps(DatasetEquity, build_parser(), tmp_path) == []
    # A parameter added beside the table, not in it, has no flag: the check says so.
    extended = dataclasses.make_dataclass("Extended", [("new_knob", int, dataclasses.field(default=1))], bases=(DatasetEquity,),
                                          kw_only=True, repr=False, eq=False)
    assert "analyze: no flag for new_knob" in _fit_parity_gaps(extended, build_parser(), tmp_path)


def test_docs_options_is_the_option_table():
    from datasetequity.cli.reference import options_markdown

    written = (Path(__file__).resolve().parents[1] / "docs" / "options.md").read_text(encoding="utf-8")
    assert written == options_markdown(), "docs/options.md is stale: rewrite it with the command at its top"


@pytest.mark.parametrize("command", ["analyze", "embed", "cluster", "weights", "export", "import-pkl", "explain", "score",
                                     "quality", "report", "figures", "sample"])
def test_help_of_every_command_runs(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "usage:" in text and "openTSNE transform" not in text


# -- 2-4. WebDataset as webdataset reads it ------------------------------------------------------
def _wds_samples(pattern, **decode):
    import webdataset as wds

    return list(wds.WebDataset(pattern, shardshuffle=False).decode("pil"))


def test_keys_with_dots_and_multi_part_suffixes_group_as_webdataset_does(tmp_path, crops):
    wds = pytest.importorskip("webdataset", reason="the dev extra installs webdataset, to write shards with its TarWriter")
    with wds.TarWriter(str(tmp_path / "dots.tar")) as sink:
        for k in range(4):
            sink.write({"__key__": f"a/b/c{k}.{k:04d}", "jpg": _jpeg(crops[k]), "cls": k % 2})
    theirs = _wds_samples(str(tmp_path / "dots.tar"))
    ours = create_source("webdataset", tmp_path / "dots.tar").samples()
    assert [s.sample_id for s in ours] == [s["__key__"] for s in theirs] == [f"a/b/c{k}" for k in range(4)]
    for k, (sample, reference) in enumerate(zip(ours, theirs)):
        assert sample.member.name.endswith(".jpg") and sample.metadata["cls"] == reference[f"{k:04d}.cls"]
        decoded = np.asarray(Image.open(io.BytesIO(_member_bytes(sample))).convert("RGB"))
        np.testing.assert_array_equal(decoded, np.asarray(reference[next(k for k in reference if k.endswith("jpg"))]))


@pytest.mark.parametrize("pair", [("left.jpg", "right.jpg"), ("rgb.png", "seg.png")])
def test_samples_with_several_images_take_the_image_key_and_refuse_ambiguity(tmp_path, crops, pair):
    wds = pytest.importorskip("webdataset", reason="the dev extra installs webdataset, to write shards with its TarWriter")
    encode = _jpeg if pair[0].endswith("jpg") else _png
    with wds.TarWriter(str(tmp_path / "pairs.tar")) as sink:
        for k in range(4):
            sink.write({"__key__": f"{k:06d}", pair[0]: encode(crops[k]), pair[1]: encode(crops[k + 4]), "json": {"k": k}})
    theirs = _wds_samples(str(tmp_path / "pairs.tar"))
    assert len(theirs) == 4
    with pytest.raises(ValueError, match=rf"'000000'.*2 image members \({pair[0]}, {pair[1]}\).*--image-key"):
        create_source("webdataset", tmp_path / "pairs.tar").samples()
    for key in pair:
        ours = create_source("webdataset", tmp_path / "pairs.tar", image_key=key).samples()
        assert [s.sample_id for s in ours] == [s["__key__"] for s in theirs]
        for sample, reference in zip(ours, theirs):
            decoded = np.asarray(Image.open(io.BytesIO(_member_bytes(sample))).convert("RGB"))
            np.testing.assert_array_equal(decoded, np.asarray(reference[key].convert("RGB")))
            assert sample.metadata["k"] == reference["json"]["k"]
    # The flag reaches the source from the command line; a key no sample has skips each, recorded.
    run = tmp_path / "run"
    assert main(["analyze", str(tmp_path / "pairs.tar"), "--dataset", "webdataset", "--image-key", pair[0], "--out", str(run), *FAST]) == 0
    assert len(LikelihoodBank.load(run)) == 4
    source = create_source("webdataset", tmp_path / "pairs.tar", image_key="depth.png")
    assert source.samples() == [] and all("no image member .depth.png" in row[3] for row in source.skipped)


def test_compressed_shards_are_refused_with_the_reason(tmp_path, crops, capsys):
    wds = pytest.importorskip("webdataset", reason="the dev extra installs webdataset, to write shards with its TarWriter")
    with wds.TarWriter(str(tmp_path / "gz.tar.gz")) as sink:
        for k in range(4):
            sink.write({"__key__": f"{k:06d}", "jpg": _jpeg(crops[k])})
    assert len(_wds_samples(str(tmp_path / "gz.tar.gz"))) == 4  # webdataset streams it
    with pytest.raises(ValueError, match="compressed WebDataset shards are not supported.*byte range"):
        create_source("webdataset", tmp_path / "gz.tar.gz")
    (tmp_path / "named").mkdir()
    (tmp_path / "named" / "shard.tar").write_bytes((tmp_path / "gz.tar.gz").read_bytes())
    with pytest.raises(ValueError, match="gzip-compressed data under a .tar name"):
        create_source("webdataset", tmp_path / "named" / "shard.tar").samples()
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "a.tar.gz").write_bytes((tmp_path / "gz.tar.gz").read_bytes())
    assert main(["analyze", str(tmp_path / "folder"), "--dataset", "webdataset", "--out", str(tmp_path / "run"), *FAST]) == 2
    assert "a.tar.gz is a compressed shard" in capsys.readouterr().err


@pytest.mark.parametrize("pattern", ["s-{a,b{1,2}}.tar", "{1..003}.tar", "{003..1}.tar", "t-{5..2}.tar", "{0..10..3}",
                                     "{a..e..2}", "x{,y}z", "{000000..000002}-{x,y}.tar", r"lit\{1,2\}.tar", "{a}", "plain.tar"])
def test_brace_patterns_expand_exactly_as_braceexpand(pattern):
    from braceexpand import braceexpand

    from datasetequity.sources.webdataset import expand_braces

    assert expand_braces(pattern) == list(braceexpand(pattern))


# -- 5-6. Hugging Face files as datasets reads them ---------------------------------------------
@pytest.fixture(scope="module")
def path_dataset(tmp_path_factory, crops):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets, to write the test data the way it does")
    root = tmp_path_factory.mktemp("hfpaths")
    (root / "images").mkdir()
    paths = []
    for k, crop in enumerate(crops):
        Image.fromarray(crop).save(root / "images" / f"{k:02d}.jpg", quality=90)
        paths.append(str(root / "images" / f"{k:02d}.jpg"))
    data = datasets.Dataset.from_dict({"image": paths, "uid": [f"u{k:02d}" for k in range(12)]}).cast_column("image", datasets.Image())
    data.to_parquet(str(root / "paths.parquet"))
    (root / "splits").mkdir()
    for split, part in {"train": data.select(range(8)), "test": data.select(range(8, 12))}.items():
        part.to_parquet(str(root / "splits" / f"{split}.parquet"))
    return root


def test_images_stored_by_path_are_read_from_their_files(path_dataset, tmp_path):
    import datasets

    from datasetequity.image_decode import decode_image

    theirs = datasets.load_dataset("parquet", data_files=str(path_dataset / "paths.parquet"), split="train")
    ours = create_source("hf", path_dataset / "paths.parquet", id_column="uid").samples()
    assert [s.sample_id for s in ours] == theirs["uid"] and len(ours) == 12
    for sample, row in zip(ours, theirs):
        assert sample.member is None
        np.testing.assert_array_equal(np.asarray(decode_image(sample.path)), np.asarray(row["image"].convert("RGB")))
    run = tmp_path / "run"
    assert main(["analyze", str(path_dataset / "paths.parquet"), "--dataset", "hf", "--id-column", "uid", "--out", str(run), *FAST]) == 0
    assert len(LikelihoodBank.load(run)) == 12
    # The same containment rule as manifests: images outside the dataset's folder need the flag.
    with pytest.raises(ValueError, match="outside the dataset's folder.*--allow-outside-root"):
        create_source("hf", path_dataset / "splits", id_column="uid").samples()
    assert len(create_source("hf", path_dataset / "splits", id_column="uid", allow_outside_root=True).samples()) == 8


def test_split_files_are_never_mixed(path_dataset):
    import datasets

    theirs = datasets.load_dataset("parquet", data_dir=str(path_dataset / "splits"))
    assert {k: len(v) for k, v in theirs.items()} == {"train": 8, "test": 4}
    read = lambda **options: create_source("hf", path_dataset / "splits", id_column="uid", allow_outside_root=True, **options)  # noqa: E731
    with pytest.warns(UserWarning, match=r"holds the splits \['test', 'train'\]; reading 'train' only"):
        train = read().samples()
    assert [s.sample_id for s in train] == theirs["train"]["uid"]
    for name in ("test", "testing", "eval"):
        assert [s.sample_id for s in read(split=name).samples()] == theirs["test"]["uid"]
    with pytest.raises(ValueError, match="no Parquet files of split 'validation'"):
        read(split="validation")


@pytest.mark.parametrize("names,expected", [
    (["train.parquet", "test.parquet"], {"train": ["train.parquet"], "test": ["test.parquet"]}),
    (["data/training-00000.parquet", "data/dev-00000.parquet"], {"train": ["data/training-00000.parquet"], "validation": ["data/dev-00000.parquet"]}),
    (["my_valid_1.parquet", "my_train_1.parquet"], {"train": ["my_train_1.parquet"], "validation": ["my_valid_1.parquet"]}),
    (["train/a.parquet", "eval/b.parquet", "eval/train.parquet"], {"train": ["train/a.parquet"], "test": ["eval/b.parquet", "eval/train.parquet"]}),
    (["constrain.parquet", "latest.parquet"], {"train": ["constrain.parquet", "latest.parquet"]}),
])
def test_split_names_are_read_as_datasets_reads_them(tmp_path, names, expected):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets")
    from datasets.data_files import get_data_patterns

    from datasetequity.sources.hf import _splits_of

    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    theirs = {split: sorted(str(Path(p).relative_to(tmp_path)) for p in datasets.data_files.DataFilesList.from_patterns(patterns, str(tmp_path)))
              for split, patterns in get_data_patterns(str(tmp_path)).items()}
    ours = {split: sorted(str(p.relative_to(tmp_path)) for p in files) for split, files in _splits_of(sorted(tmp_path.rglob("*.parquet")), tmp_path).items()}
    assert ours == theirs == expected


# -- 7-8. COCO as pycocotools reads it ----------------------------------------------------------
@pytest.fixture()
def colliding_coco(tmp_path, photos):
    images, annotations, data = make_coco(tmp_path / "coco", photos)
    data["categories"] = [{"id": 1, "name": "person"}, {"id": 10, "name": "traffic light"}, {"id": 11, "name": "traffic-light"},
                          {"id": 12, "name": "objects"}, {"id": 13, "name": "crowd"}, {"id": 14, "name": "Straße"}]
    extra = [(data["images"][0]["id"], 11), (data["images"][0]["id"], 12), (data["images"][2]["id"], 13), (data["images"][2]["id"], 14)]
    for image_id, category in extra:
        data["annotations"].append({"id": len(data["annotations"]) + 1, "image_id": image_id, "category_id": category,
                                    "bbox": [0, 0, 3, 3], "area": 9.0, "iscrowd": 0})
    data["info"]["description"] = "Straßenszenen, 東京"
    annotations.write_text(json.dumps(data, ensure_ascii=False), encoding="utf-8")
    return images, annotations, data


def test_category_columns_never_collide_and_match_pycocotools(colliding_coco):
    pycocotools = pytest.importorskip("pycocotools.coco", reason="the dev extra installs pycocotools")
    images, annotations, _ = colliding_coco
    source = create_source("coco", images, annotations=str(annotations))
    samples = source.samples()
    columns = source.describe()["category_columns"]
    assert len(columns) == 6 and {"n_objects", "n_crowd", "file_name"}.isdisjoint(set(columns) - {"n_objects", "n_crowd"})
    assert columns["n_traffic_light_10"] == 10 and columns["n_traffic_light_11"] == 11
    assert columns["n_objects_12"] == 12 and columns["n_crowd_13"] == 13
    coco = pycocotools.COCO(str(annotations))
    for sample in samples:
        image_id = int(sample.sample_id)
        assert sample.metadata["n_objects"] == len(coco.getAnnIds(imgIds=[image_id]))
        assert sample.metadata["n_crowd"] == len(coco.getAnnIds(imgIds=[image_id], iscrowd=True))
        for column, category in columns.items():
            assert sample.metadata[column] == len(coco.getAnnIds(imgIds=[image_id], catIds=[category])), (sample.sample_id, column)


def test_coco_export_is_compact_utf8_and_leaves_every_field(colliding_coco, tmp_path, capsys):
    pycocotools = pytest.importorskip("pycocotools.coco", reason="the dev extra installs pycocotools")
    images, annotations, data = colliding_coco
    run = tmp_path / "run"
    assert main(["analyze", str(images), "--dataset", "coco", "--annotations", str(annotations), "--out", str(run), *FAST]) == 0
    bank = LikelihoodBank.load(run).to_pandas()
    assert {"n_traffic_light_10", "n_traffic_light_11", "n_objects_12", "n_crowd_13", "n_stra_e"} <= set(bank.columns)
    assert LikelihoodBank.load(run).meta["source"]["category_columns"]["n_objects_12"] == 12
    out = tmp_path / "export.json"
    assert main(["export", str(run), "--format", "coco", "--annotations", str(annotations), "--out", str(out), "--fill-missing", "common"]) == 0
    text = out.read_text(encoding="utf-8")
    assert "Straßenszenen, 東京" in text and "\\u" not in text and "\n" not in text.strip()
    assert out.stat().st_size < 1.2 * annotations.stat().st_size
    exported = json.loads(text)
    for key in data:
        if key != "images":
            assert exported[key] == data[key], key
    assert [{k: v for k, v in image.items() if k != "datasetequity"} for image in exported["images"]] == data["images"]
    coco = pycocotools.COCO(str(out))
    assert len(coco.getImgIds()) == len(data["images"]) and all("datasetequity" in coco.imgs[i] for i in coco.getImgIds())
    # The original is never the output.
    before = annotations.read_bytes()
    assert main(["export", str(run), "--format", "coco", "--annotations", str(annotations), "--out", str(annotations),
                 "--fill-missing", "common"]) == 2
    assert "is the annotation file itself" in capsys.readouterr().err and annotations.read_bytes() == before


def test_the_functions_defaults_are_the_estimators():
    import inspect

    from datasetequity import DatasetEquity
    from datasetequity.clustering import cluster_points
    from datasetequity.likelihood_estimators import neighbourhood_likelihoods
    from datasetequity.projection import project

    estimator = DatasetEquity()
    params = estimator.get_params()
    # What the estimator's "auto" resolves to where the clusters are the likelihood, as they are
    # for a caller who clusters project()'s points.
    clustering = DatasetEquity(likelihood="cluster")
    resolved = {**params, "tsne_max_samples": clustering._max_samples(), "tsne_theta": clustering._theta()}
    names = {
        project: {"method": "projection", "normalize": "normalize_embeddings", "pca_components": "pca_components",
                  "perplexity": "perplexity", "seed": "seed", "n_jobs": "n_jobs", "tsne_backend": "tsne_backend",
                  "tsne_max_samples": "tsne_max_samples", "tsne_dof": "tsne_dof", "tsne_theta": "tsne_theta"},
        cluster_points: {"method": "cluster", "eps": "eps", "min_samples": "min_samples", "eps_method": "eps_method",
                         "eps_quantile": "eps_quantile", "min_cluster_size": "min_cluster_size", "hdbscan_backend": "hdbscan_backend"},
        neighbourhood_likelihoods: {"density_k": "density_k", "seed": "seed", "backend": "knn_backend"},
    }
    for function, mapping in names.items():
        signature = inspect.signature(function).parameters
        for argument, parameter in mapping.items():
            assert signature[argument].default == resolved[parameter], f"{function.__name__}({argument}=) against {parameter}"
