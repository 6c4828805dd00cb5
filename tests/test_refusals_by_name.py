"""Bad input, refused or recorded by name: each input that once gave a silent result, a traceback
or an unclear message or exit status, built with the ecosystem's own writer where one exists,
and what it must give now (one line naming the input, the reason and the fix; exit 2 for bad
input, 3 for the environment, 130 for an interrupt; an errors.csv row for a skipped item)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from fakes import make_bdd100k, make_coco, make_kitti
from PIL import Image

from datasetequity import DatasetEquity, analyze
from datasetequity.cli import main

CLI = [sys.executable, "-m", "datasetequity.cli"]
PCA = {"projection": "pca", "progress": False}
QUICK = ["--quiet", "--no-report", "--projection", "pca"]


def _errors(run) -> pd.DataFrame:
    return pd.read_csv(run / "errors.csv", dtype=str, keep_default_na=False)


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# -- exit statuses ---------------------------------------------------------------------------
@pytest.mark.parametrize("text, flags, message", [
    ("epsilon = 2\n", None, "unknown key 'epsilon'"),
    ('eps = "abc"\n', ["--eps", "abc"], "eps = 'abc' is not a number"),
    ('cluster = "kmeans"\n', ["--cluster", "kmeans"], "cluster must be one of"),
    ('normalize_embeddings = "yes"\n', None, "normalize_embeddings must be true or false"),
    ("seed = [1]\n", None, "seed must be a single value"),
    ("seed = \n", None, "is not valid TOML"),
])
def test_a_config_refusal_exits_2_as_the_same_value_as_a_flag_does(sample_folder, tmp_path, capsys, text, flags, message):
    config = tmp_path / "c.toml"
    config.write_text(text)
    with pytest.raises(SystemExit) as refused:
        main(["analyze", str(sample_folder), "--out", str(tmp_path / "run"), "--config", str(config)])
    assert refused.value.code == 2 and message in capsys.readouterr().err  # was exit 1
    if flags is not None:
        with pytest.raises(SystemExit) as flag:
            main(["analyze", str(sample_folder), "--out", str(tmp_path / "run"), *flags])
        assert flag.value.code == 2
    assert not (tmp_path / "run" / "store").exists()


@pytest.mark.subprocess
def test_a_config_refusal_is_exit_status_2_for_the_shell(sample_folder, tmp_path):
    (tmp_path / "c.toml").write_text("epsilon = 2\n")
    done = subprocess.run([*CLI, "analyze", str(sample_folder), "--out", str(tmp_path / "r"), "--config", str(tmp_path / "c.toml")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown key 'epsilon'" in _one_line(done.stderr)


@pytest.mark.parametrize("flags, message", [
    (["--seed", "99999999999999999999999"], "seed must be at most 4294967295"),
    (["--max-dbscan-gb", "nan"], "argument --max-dbscan-gb: expected a finite number of GB > 0, got 'nan'"),
])
def test_fit_options_out_of_range_are_refused_before_anything_is_embedded(sample_folder, tmp_path, capsys, flags, message):
    out = tmp_path / "run"
    try:
        rc = main(["analyze", str(sample_folder / "night"), "--out", str(out), "--quiet", *flags])
    except SystemExit as exit_:  # argparse's refusal of the flag's text
        rc = exit_.code
    assert rc == 2 and message in capsys.readouterr().err
    assert not (out / "store").exists()  # was refused only after embedding (the seed), or by an internal name


@pytest.fixture(scope="module")
def kitti(tmp_path_factory, photos):
    return make_kitti(tmp_path_factory.mktemp("kitti_refusals"), photos)


def test_min_box_size_must_be_finite_and_no_object_to_embed_says_why(kitti, tmp_path, capsys):
    args = ["analyze", str(kitti), "--dataset", "kitti", "--unit", "object", *QUICK]
    assert main([*args, "--out", str(tmp_path / "a"), "--min-box-size", "inf"]) == 2
    assert "min_box_size must be a finite number of pixels >= 0, got inf" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "b"), "--min-box-size", "5000"]) == 2
    err = _one_line(capsys.readouterr().err)  # was "no images found"
    assert "no object of" in err and "under --min-box-size 5000 px" in err and str(tmp_path / "b" / "errors.csv") in err
    assert len(_errors(tmp_path / "b")) > 0


def test_a_coco_set_without_annotations_says_it_has_no_boxes(tmp_path, photos, capsys):
    images, annotations, data = make_coco(tmp_path, photos)
    annotations.write_text(json.dumps({**data, "annotations": []}))
    assert main(["analyze", str(images), "--dataset", "coco", "--annotations", str(annotations), "--unit", "object",
                 "--out", str(tmp_path / "run"), *QUICK]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"the coco annotations of {images} hold no boxes to embed as objects (--unit object)" in err, err


# -- export options and output folders ---------------------------------------------------------
@pytest.mark.parametrize("flags, refused", [
    (["--format", "csv", "--eta", "nan"], "eta must be a finite number >= 0, got nan"),  # csv carries the weight
    (["--format", "dd3d", "--gamma", "-2"], "--gamma does not apply to --format dd3d"),
    (["--format", "json", "--trust-pickle"], "--trust-pickle does not apply to --format json"),
    (["--format", "bevformer", "--eta", "1", "--gamma", "5"], "--eta, --gamma do not apply to --format bevformer"),
    (["--format", "parquet", "--eta", "1", "--gamma", "5"], None),
    (["--format", "csv", "--defaults", "paper"], None),  # a preset sets defaults only; nothing was given
])
def test_export_options_the_format_does_not_use_are_refused(analyzed, tmp_path, capsys, flags, refused):
    rc = main(["export", str(analyzed.out), "--out", str(tmp_path / "export"), *flags])
    err = capsys.readouterr().err
    if refused is None:
        assert rc == 0, err
    else:
        assert rc == 2 and refused in _one_line(err) and not (tmp_path / "export").exists()  # was exit 0, the option dropped


@pytest.mark.parametrize("command", ["analyze", "embed", "figures", "import-pkl"])
def test_out_naming_a_file_is_said_so(sample_folder, analyzed, tmp_path, capsys, command):
    taken = tmp_path / "taken"
    taken.write_text("a file")
    args = {"analyze": ["analyze", str(sample_folder)], "embed": ["embed", str(sample_folder)],
            "figures": ["figures", str(analyzed.out)], "import-pkl": ["import-pkl", str(tmp_path / "x.pkl"), "--trust-pickle"]}[command]
    if command == "figures":
        pytest.importorskip("matplotlib", reason="the figures need matplotlib (the report extra)")
    if command == "import-pkl":  # the authors' cluster-info pickle
        import pickle

        (tmp_path / "x.pkl").write_bytes(pickle.dumps({"000000": {"cluster_id": 0, "cluster_size": 1, "largest_cluster_size": 1}}))
    assert main([*args, "--out", str(taken), "--quiet"] if command in ("analyze", "embed") else [*args, "--out", str(taken)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"'{taken}' (--out) is a file; expected a folder" in err, err  # was "taken: File exists"
    assert taken.read_text() == "a file"


# -- sources -----------------------------------------------------------------------------------
def test_bdd100k_labels_that_are_a_dict_or_hold_nulls_are_recorded(tmp_path, photos):
    bdd, frames = make_bdd100k(tmp_path, photos)
    rows = frames["train"]
    rows[0]["labels"] = {"0": rows[0]["labels"][0]}  # a dict where a list belongs
    rows[2]["labels"] = [None, *rows[2]["labels"]]  # a null entry
    (bdd / "labels" / "det_20" / "det_train.json").write_text(json.dumps(rows))
    with pytest.warns(UserWarning, match="label entries of .* are not a list of label objects"):  # frame level: counted for no class
        frame_bank = analyze(bdd, tmp_path / "frames", dataset_options={"dataset": "bdd100k"}, **PCA).bank.to_pandas()
    assert frame_bank.set_index("sample_id").loc[rows[0]["name"][:-4], "n_car"] == 0
    out = tmp_path / "objects"
    result = analyze(bdd, out, dataset_options={"dataset": "bdd100k", "unit": "object", "min_box_size": 1}, **PCA)
    reasons = _errors(out).set_index("sample_id")["reason"]
    assert "are a dict, expected a list of labels" in reasons[rows[0]["name"][:-4]]  # was an AttributeError traceback
    assert "label 0 of" in reasons[f"{rows[2]['name'][:-4]}:0"] and "is null, expected an object" in reasons[f"{rows[2]['name'][:-4]}:0"]
    assert f"{rows[2]['name'][:-4]}:0" in result.bank.sample_ids  # the label with id "0", beside the null at position 0
    (bdd / "labels" / "det_20" / "det_train.json").write_text(json.dumps([*rows, "not a frame"]))
    with pytest.raises(ValueError, match=r"det_train.json: frame 6 is not an object with a 'name'"):
        analyze(bdd, tmp_path / "again", dataset_options={"dataset": "bdd100k"}, **PCA)


def test_a_kitti_label_file_that_is_not_utf8_is_named(kitti, tmp_path):
    copy = tmp_path / "KITTI3D"
    shutil.copytree(kitti, copy)
    label = copy / "training" / "label_2" / "000000.txt"
    label.write_bytes("Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59 caf\xe9\n".encode("latin-1"))
    with pytest.warns(UserWarning, match=f"could not be read.*KITTI label file {label} is not UTF-8 text"):
        analyze(copy, tmp_path / "frames", dataset_options={"dataset": "kitti"}, **PCA)
    out = tmp_path / "objects"
    with pytest.warns(UserWarning):
        analyze(copy, out, dataset_options={"dataset": "kitti", "unit": "object"}, **PCA)
    row = _errors(out).set_index("sample_id").loc["000000"]
    assert f"KITTI label file {label} is not UTF-8 text (byte" in row["reason"] and "none of its boxes read" in row["reason"]


def test_a_coco_annotation_of_an_unknown_category_is_recorded_not_a_class_of_its_own(tmp_path, photos):
    from pycocotools.coco import COCO

    images, annotation_file, data = make_coco(tmp_path, photos)
    first = data["images"][0]["id"]
    data["annotations"] = [{"id": 1, "image_id": first, "category_id": 1, "bbox": [10, 10, 60, 40], "iscrowd": 0, "area": 2400.0},
                           {"id": 2, "image_id": first, "category_id": 777, "bbox": [20, 20, 50, 50], "iscrowd": 0, "area": 2500.0}]
    annotation_file.write_text(json.dumps(data))
    coco = COCO(str(annotation_file))  # the referee: category 777 is not among its categories
    assert 777 not in coco.cats and len(coco.getAnnIds()) == 2
    out = tmp_path / "run"
    result = analyze(images, out, dataset_options={"dataset": "coco", "annotations": str(annotation_file), "unit": "object"}, **PCA)
    assert result.bank.sample_ids == ["1"] and "777" not in set(result.bank.to_pandas()["class"])  # was class '777'
    assert "has category_id 777, which is not among the file's categories [1, 10]" in _errors(out).set_index("sample_id").loc["2", "reason"]
    with pytest.warns(UserWarning, match=r"1 annotation\(s\) have a category_id that is not among the 'categories' \(777\)"):
        analyze(images, tmp_path / "frames", dataset_options={"dataset": "coco", "annotations": str(annotation_file)}, **PCA)


def test_hf_images_stored_by_a_relative_path_are_read_where_datasets_reads_them(tmp_path, china, monkeypatch):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets, the referee")
    work = tmp_path / "work"
    (work / "imgs").mkdir(parents=True)
    for k in range(6):
        Image.fromarray(china[k * 30:k * 30 + 200, k * 20:k * 20 + 300]).save(work / "imgs" / f"{k}.jpg")
    monkeypatch.chdir(work)
    dataset = datasets.Dataset.from_dict({"id": [f"p{k}" for k in range(6)], "image": [f"imgs/{k}.jpg" for k in range(6)]})
    (tmp_path / "data").mkdir()
    dataset.cast_column("image", datasets.Image()).to_parquet(str(tmp_path / "data" / "train.parquet"))
    back = datasets.load_dataset("parquet", data_files=str(tmp_path / "data" / "train.parquet"), split="train")
    assert all(row["image"].size == (300, 200) for row in back)  # datasets opens them from the working folder
    result = analyze(tmp_path / "data", tmp_path / "run", dataset_options={"dataset": "hf"}, **PCA)
    assert sorted(result.bank.sample_ids) == [f"p{k}" for k in range(6)]  # was 0 of 6
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with pytest.raises(ValueError, match="6 input\\(s\\) could not be listed"):
        analyze(tmp_path / "data", tmp_path / "run2", dataset_options={"dataset": "hf"}, **PCA)
    reason = _errors(tmp_path / "run2").set_index("sample_id").loc["p0", "reason"]
    assert f"neither in the dataset's folder ({tmp_path / 'data' / 'imgs' / '0.jpg'})" in reason
    assert f"nor in the working folder ({elsewhere / 'imgs' / '0.jpg'})" in reason


def test_webdataset_link_members_are_recorded_not_dropped(tmp_path, china, flower):
    import io
    import tarfile

    webdataset = pytest.importorskip("webdataset", reason="the dev extra installs webdataset, whose TarWriter writes the shard")
    shard = tmp_path / "shards" / "train-000000.tar"
    shard.parent.mkdir()
    with webdataset.TarWriter(str(shard)) as sink:
        for k, photo in enumerate([china, flower, china[::-1]]):
            buffer = io.BytesIO()
            Image.fromarray(photo[:200, :300]).save(buffer, "JPEG")
            sink.write({"__key__": f"s{k:03d}", "jpg": buffer.getvalue(), "cls": k % 2})
    with tarfile.open(shard, "a") as tar:  # TarWriter writes regular members only: the links by tarfile
        link = tarfile.TarInfo("s100.jpg")
        link.type, link.linkname = tarfile.SYMTYPE, "s000.jpg"
        tar.addfile(link)
        hard = tarfile.TarInfo("s101.jpg")
        hard.type, hard.linkname = tarfile.LNKTYPE, "s001.jpg"
        tar.addfile(hard)
    read = [sample["__key__"] for sample in webdataset.WebDataset(str(shard), shardshuffle=False)]
    assert read == ["s000", "s001", "s002"]  # webdataset itself reads no link
    result = analyze(shard, tmp_path / "run", dataset_options={"dataset": "webdataset"}, **PCA)
    assert sorted(result.bank.sample_ids) == ["s000", "s001", "s002"]
    reasons = _errors(tmp_path / "run").set_index("sample_id")["reason"]
    assert "member s100.jpg is a symbolic link (to s000.jpg), not a file" in reasons["s100"]
    assert "member s101.jpg is a hard link (to s001.jpg), not a file" in reasons["s101"]


def test_a_null_embedding_row_is_named_as_null(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [list(np.random.default_rng(k).normal(size=8)) for k in range(20)]
    rows[3] = None
    pq.write_table(pa.table({"sample_id": [f"s{k}" for k in range(20)], "embedding": rows}), tmp_path / "e.parquet")
    assert main(["cluster", str(tmp_path / "e.parquet"), "--out", str(tmp_path / "run"), "--quiet", "--projection", "pca"]) == 2
    err = _one_line(capsys.readouterr().err)  # was "embeddings differ in length: 's0' has 8.0, 's3' has nan"
    assert "1 row(s) have no embedding (a null value), the first is sample 's3' (row 3)" in err


# -- the Python API ------------------------------------------------------------------------------
def test_null_sample_ids_are_refused_not_turned_into_text():
    X = np.random.default_rng(0).normal(size=(30, 4))
    for null in (None, float("nan")):
        ids = [f"s{k}" for k in range(30)]
        ids[7] = null
        with pytest.raises(ValueError, match=r"sample_ids\[7\] is (None|nan); every sample needs an id"):
            DatasetEquity(projection="pca").fit(X, sample_ids=ids)  # was the id 'None'
    model = DatasetEquity(projection="pca").fit(X, sample_ids=[f"s{k}" for k in range(30)])
    with pytest.raises(ValueError, match=r"sample_ids\[1\] is None"):
        model.place(X[:2], sample_ids=["a", None])


def test_the_torch_helpers_refuse_a_nan_weight_and_a_zero_normalizer():
    import torch

    from datasetequity.torch import EquityWeightedLoss
    from datasetequity.torch.detection import weight_box_loss, weight_instance_loss

    loss = EquityWeightedLoss(torch.nn.CrossEntropyLoss(reduction="none"))
    logits, target = torch.zeros(3, 4), torch.tensor([0, 1, 2])
    with pytest.raises(ValueError, match="weights must be finite numbers >= 0, got nan for sample 1"):
        loss(logits, target, weights=torch.tensor([1.0, float("nan"), 1.0]))  # was a NaN loss
    with pytest.raises(ValueError, match="got -1.0 for sample 0"):
        loss(logits, target, weights=torch.tensor([-1.0, 1.0, 1.0]))
    per_box = torch.ones(4)
    for normalizer in (0, 0.0, torch.tensor(0.0), float("inf")):
        with pytest.raises(ValueError, match="normalizer must be one finite number > 0"):
            weight_box_loss(per_box, torch.ones(4), normalizer=normalizer)  # was inf or NaN
        with pytest.raises(ValueError, match="normalizer must be one finite number > 0"):
            weight_instance_loss(per_box, torch.ones(2), torch.tensor([0, 0, 1, 1]), normalizer=normalizer)
    assert float(weight_box_loss(per_box, torch.full((4,), 0.5), normalizer=torch.tensor(2.0))) == 1.0


# -- errors about the environment -------------------------------------------------------------
def test_an_unreadable_input_is_not_told_to_change_out(tmp_path, capsys, monkeypatch):
    np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(40, 8)).astype(np.float32))
    real = np.load

    def denied(path, *args, **kwargs):  # root reads past chmod 0; refuse as the kernel would for a user
        if str(path) == str(tmp_path / "e.npy"):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(np, "load", denied)
    assert main(["cluster", str(tmp_path / "e.npy"), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"{tmp_path / 'e.npy'}: Permission denied; this input cannot be read: check its permissions" in err
    assert "--out" not in err  # was "write the outputs to a folder you may write to (--out)"


@pytest.mark.subprocess
def test_the_file_size_limit_names_the_output_and_promises_no_resume(tmp_path):
    import resource

    np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(400, 64)).astype(np.float32))
    done = subprocess.run([*CLI, "cluster", str(tmp_path / "e.npy"), "--out", str(tmp_path / "run"), "--quiet", "--projection", "pca"],
                          capture_output=True, text=True, timeout=300,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000)))
    err = _one_line(done.stderr)
    assert done.returncode == 2 and f"writing into {tmp_path / 'run'}" in err and "File too large" in err
    assert "raise the file size limit (ulimit -f)" in err and "kept" not in err  # nothing embedded, nothing to resume


def test_an_interrupted_report_says_nothing_was_written(analyzed, tmp_path, capsys, monkeypatch):
    import datasetequity.report as report

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_report", interrupted)
    assert main(["report", str(analyzed.out), "--out", str(tmp_path / "r.html")]) == 130
    err = _one_line(capsys.readouterr().err)
    assert err == "datasetequity: interrupted; nothing was written"  # was "what was embedded is kept in r.html"


def test_a_model_read_from_an_edited_bank_json_is_said_to_come_from_there(analyzed, sample_folder, tmp_path):
    from datasetequity.score import score

    run = tmp_path / "run"
    shutil.copytree(analyzed.out, run)
    meta = json.loads((run / "bank.json").read_text())
    meta["model"]["embed"]["image_size"] = -5
    (run / "bank.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"bank.json: the embedding model it records cannot be rebuilt: image_size must be .*"
                                         r"was bank.json edited"):
        score(run, sample_folder / "night", progress=False)
    with pytest.raises(ValueError, match="batch_size") as own:  # the caller's own option is the caller's
        score(analyzed.out, sample_folder / "night", batch_size=-1, progress=False)
    assert "bank.json" not in str(own.value)


@pytest.mark.subprocess
def test_warnings_are_one_line_without_the_librarys_source(tmp_path, photos):
    images, annotation_file, data = make_coco(tmp_path, photos)
    data["annotations"].append({"id": 999, "image_id": data["images"][0]["id"], "category_id": 777, "bbox": [0, 0, 9, 9]})
    annotation_file.write_text(json.dumps(data))
    done = subprocess.run([*CLI, "analyze", str(images), "--dataset", "coco", "--annotations", str(annotation_file), "--out",
                           str(tmp_path / "run"), "--no-report", "--projection", "pca"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    warned = [line for line in done.stderr.splitlines() if "category_id that is not among" in line]
    assert warned and warned[0].startswith("datasetequity: warning: ")
    assert "UserWarning" not in done.stderr and ".py:" not in done.stderr and "warnings.warn" not in done.stderr


@pytest.mark.subprocess
@pytest.mark.parametrize("delay", [0.3, 0.8])
def test_ctrl_c_while_the_command_line_starts_is_one_line_and_exit_130(sample_folder, tmp_path, delay):
    subprocess.run([*CLI, "--version"], capture_output=True, timeout=120)  # compiled and cached: the start is the imports
    process = subprocess.Popen([*CLI, "analyze", str(sample_folder), "--out", str(tmp_path / "run")], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 130, err  # was a KeyboardInterrupt traceback from the imports (once ImportError, exit 1)
    line = _one_line(err.split("\r")[-1] if "\r" in err else err)
    assert line.startswith("datasetequity: interrupted"), err
    assert "Exception ignored" not in err and "KeyboardInterrupt" not in err


@pytest.mark.subprocess
def test_the_lightning_module_imports_without_lightning_and_names_the_extra_when_used():
    code = ("import sys; sys.modules['lightning'] = sys.modules['lightning.pytorch'] = sys.modules['pytorch_lightning'] = None\n"
            "import datasetequity.torch.lightning as module\n"  # the doctests collect it without the extra
            "try:\n    module.EquityWeightMonitor\nexcept ImportError as error:\n    print('REFUSED', error)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "REFUSED" in done.stdout and "lightning" in done.stdout, done.stderr[-2000:]


# -- one error type for a refused option ---------------------------------------------------------
def test_a_refused_option_is_one_error_type_everywhere(tmp_path):
    """A bool where an integer goes, or an integer out of range, is an InvalidOptionError (a
    ValueError and a TypeError, as scikit-learn's InvalidParameterError) from every option table,
    with one wording: the fit options, the embedding options and score's k."""
    from datasetequity import DatasetEquity, EmbedConfig, InvalidOptionError
    from datasetequity.score import check_k

    refusals = [
        (lambda: DatasetEquity(min_samples=True).fit(np.eye(4)), "min_samples must be an integer, got bool True"),
        (lambda: DatasetEquity(min_samples=0).fit(np.eye(4)), "min_samples must be an integer >= 1, got 0"),
        (lambda: DatasetEquity(cluster="kmeans").fit(np.eye(4)), "cluster must be one of"),
        (lambda: EmbedConfig(batch_size=True), "batch_size must be an integer, got bool True"),
        (lambda: EmbedConfig(batch_size=0), "batch_size must be an integer >= 1, got 0"),
        (lambda: EmbedConfig(model="no-such-model"), "unknown embedding model 'no-such-model'"),
        (lambda: check_k(True), "k (--k) must be an integer, got bool True"),
        (lambda: check_k(0), "k (--k) must be an integer >= 1, got 0"),
    ]
    for call, message in refusals:
        with pytest.raises(InvalidOptionError) as caught:
            call()
        assert message in str(caught.value)
        assert isinstance(caught.value, ValueError) and isinstance(caught.value, TypeError)
