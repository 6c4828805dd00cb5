"""The fault suite: every kind of bad input, built from real photos, in one run."""

import io
import os

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import analyze, DatasetEquity
from datasetequity.embedding.precomputed import load_precomputed


def _save(image, path, fmt, **kwargs):
    buffer = io.BytesIO()
    image.save(buffer, fmt, **kwargs)
    path.write_bytes(buffer.getvalue())
    return buffer.getvalue()


@pytest.fixture(scope="module")
def faulty(tmp_path_factory, china, flower):
    root = tmp_path_factory.mktemp("faulty")
    good, bad = root / "images", {}
    good.mkdir()
    photo = Image.fromarray(china[50:350, 100:500])
    rng = np.random.default_rng(0)
    for k in range(10):  # plain good photos
        top, left = rng.integers(0, 100), rng.integers(0, 200)
        Image.fromarray(china[top : top + 300, left : left + 400]).save(good / f"good_{k}.jpg")
    # Odd but valid: each must decode and land in the bank.
    valid = {
        "cmyk": lambda p: _save(photo.convert("CMYK"), p.with_suffix(".jpg"), "JPEG"),
        "gray": lambda p: _save(photo.convert("L"), p.with_suffix(".png"), "PNG"),
        "rgba": lambda p: _save(photo.convert("RGBA"), p.with_suffix(".png"), "PNG"),
        "palette": lambda p: _save(photo.convert("P"), p.with_suffix(".png"), "PNG"),
        "sixteen_bit": lambda p: _save(Image.fromarray((np.asarray(photo.convert("L"), np.uint16) * 257)), p.with_suffix(".png"), "PNG"),
        "png_named_jpg": lambda p: _save(photo, p.with_suffix(".jpg"), "PNG"),
        "gif_named_jpg": lambda p: _save(photo.convert("P"), p.with_suffix(".jpg"), "GIF"),
    }
    exif = Image.Exif()
    exif[0x0112] = 8
    valid["exif_rotated"] = lambda p: _save(photo, p.with_suffix(".jpg"), "JPEG", exif=exif.tobytes())
    for name, write in valid.items():
        write(good / name)
    odd_name = os.fsdecode(b"caf\xe9_latin1")  # not UTF-8
    _save(photo, good / f"{odd_name}.jpg", "JPEG")
    _save(photo, good / "space and ünïcode.jpg", "JPEG")
    # Bad: each must be skipped with its reason, and the run goes on.
    (good / "zero_bytes.jpg").write_bytes(b"")
    bad["zero_bytes"] = "empty file"
    jpeg = _save(photo, good / "truncated_jpeg.jpg", "JPEG")
    (good / "truncated_jpeg.jpg").write_bytes(jpeg[: len(jpeg) // 3])
    bad["truncated_jpeg"] = "cannot decode JPEG"
    png = _save(photo, good / "truncated_png.png", "PNG")
    (good / "truncated_png.png").write_bytes(png[: len(png) // 3])
    bad["truncated_png"] = "cannot decode PNG"
    (good / "random_bytes.jpg").write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    bad["random_bytes"] = "not a recognised image format"
    Image.new("L", (5000, 5000)).save(good / "bomb.png")
    bad["bomb"] = "above the limit of 1,000,000"
    os.symlink(good / "does_not_exist.jpg", good / "broken_link.jpg")
    bad["broken_link"] = "file not found"
    os.mkfifo(good / "fifo.jpg")
    bad["fifo"] = "not a regular file"
    os.symlink(good, good / "loop")  # a link back up: must not be walked
    unreadable = good / "unreadable.jpg"
    _save(photo, unreadable, "JPEG")
    unreadable.chmod(0)
    return root, good, valid, bad, odd_name


def test_fault_suite(faulty, tmp_path, monkeypatch):
    root, folder, valid, bad, odd_name = faulty
    # As root, chmod 0 does not stop reads; make that file unreadable the way a user sees it.
    if os.geteuid() == 0:
        import datasetequity.store as store_module

        real = store_module.file_fingerprint

        def guarded(path):
            if os.fspath(path).endswith("unreadable.jpg"):
                raise PermissionError(13, "Permission denied")
            return real(path)

        monkeypatch.setattr(store_module, "file_fingerprint", guarded)
    bad = dict(bad, unreadable="Permission denied")
    result = analyze(folder, tmp_path / "run", progress=False, max_pixels=1_000_000, workers=0)
    errors = pd.read_csv(tmp_path / "run" / "errors.csv").set_index("sample_id")
    assert sorted(errors.index) == sorted(bad), errors
    for sample_id, reason in bad.items():
        assert reason in errors.loc[sample_id, "reason"], (sample_id, errors.loc[sample_id, "reason"])
    ids = set(result.bank.sample_ids)
    expected = {f"good_{k}" for k in range(10)} | set(valid) | {"caf\\xe9_latin1", "space and ünïcode"}
    assert ids == expected
    assert result.bank.meta["skipped_inputs"] == len(bad)
    # The odd-named file was read through its real (undecodable) path.
    assert result.bank.to_pandas().set_index("sample_id").loc["caf\\xe9_latin1", "path"] == "caf\\xe9_latin1.jpg"


def test_precomputed_nan_is_refused_naming_the_sample(tmp_path):
    matrix = np.random.default_rng(0).normal(size=(6, 4))
    matrix[3, 1] = np.inf
    np.save(tmp_path / "e.npy", matrix)
    (tmp_path / "ids.txt").write_text("\n".join(f"id{i}" for i in range(6)))
    with pytest.raises(ValueError, match="the first is sample 'id3'"):
        load_precomputed(tmp_path / "e.npy", tmp_path / "ids.txt")


def test_object_npy_needs_explicit_pickle(tmp_path):
    np.save(tmp_path / "o.npy", np.array([[1, 2], [3, None]], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="allow_pickle"):
        load_precomputed(tmp_path / "o.npy")


def test_edge_cases_single_sample_and_fewer_than_min_samples(sample_folder, tmp_path):
    import shutil

    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(sample_folder / "night" / "temple_night_00.jpg", one)
    result = analyze(one, tmp_path / "r1", progress=False)
    assert result.bank.likelihood("temple_night_00") == 1.0
    three = tmp_path / "three"
    shutil.copytree(sample_folder / "night", three)
    result = analyze(three, tmp_path / "r3", progress=False, min_samples=5)
    assert result.bank.meta["parameters"]["min_samples"] == 3
    assert result.bank.meta["parameters"]["min_samples_requested"] == 5


def test_all_noise_is_warned_and_recorded(sample_folder, tmp_path):
    with pytest.warns(UserWarning, match="all 12 samples are noise"):
        result = analyze(sample_folder / "flower", tmp_path / "r", progress=False, eps=1e-9, likelihood="cluster")
    assert result.bank.likelihood(result.bank.sample_ids).tolist() == [1.0] * 12
    assert any("noise" in w for w in result.bank.meta["warnings"])


def test_duplicate_embeddings_are_fine():
    X = np.repeat(np.random.default_rng(0).normal(size=(4, 8)), 10, axis=0)
    model = DatasetEquity(projection="pca").fit(X)
    assert model.likelihood_.min() > 0 and model.n_clusters_ >= 1


def test_second_run_on_the_same_folder_is_refused(sample_folder, tmp_path):
    from datasetequity._lock import RunLock, RunLockedError

    with RunLock(tmp_path / "out"):
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
            analyze(sample_folder / "night", tmp_path / "out", progress=False)
    # Released: the next run goes ahead.
    assert len(analyze(sample_folder / "night", tmp_path / "out", progress=False).bank) == 3


# -- Messages that name the value and what was expected (reliability round three) -------------
def _coco_with(tmp_path, flower, file_name, extra_annotation=None):
    import json

    (tmp_path / "images").mkdir(exist_ok=True)
    Image.fromarray(flower[:64, :96]).save(tmp_path / "images" / "a.jpg")
    data = {"images": [{"id": 1, "file_name": file_name}], "annotations": [{"id": 1, "image_id": 1, "category_id": 1}],
            "categories": [{"id": 1, "name": "car"}]}
    if extra_annotation:
        data["annotations"].append(extra_annotation)
    (tmp_path / "ann.json").write_text(json.dumps(data))
    return tmp_path / "ann.json"


def _small_bank(tmp_path):
    from datasetequity.cli import main

    np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(40, 8)).astype(np.float32))
    assert main(["cluster", str(tmp_path / "e.npy"), "--out", str(tmp_path / "bank"), "--projection", "pca", "--quiet"]) == 0
    return tmp_path / "bank"


@pytest.mark.parametrize("case", ["images_url", "file_name_up", "file_name_absolute", "unknown_image_id", "thumbnails",
                                  "place_ids", "zero_vectors", "out_is_a_folder", "disk_full", "non_utf8_manifest",
                                  "pca_components", "toml_type", "ids_for_parquet", "explain_list", "config_paths",
                                  "hf_schema", "hf_truncated", "gzip_named_tar", "wds_truncated_key", "score_read_only"])
def test_messages_name_the_value_and_what_was_expected(case, tmp_path, flower, capsys, monkeypatch):
    from datasetequity.cli import main
    from datasetequity.sources import create_source

    def one_line_error(argv, *expected):
        assert main([str(a) for a in argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("datasetequity: error: ") and err.count("\n") == 1, err
        for text in expected:
            assert text in err, err

    if case == "images_url":
        annotations = _coco_with(tmp_path, flower, "a.jpg")
        with pytest.raises(ValueError, match="--images 's3://bucket/images': the coco source reads .* local disk only"):
            create_source("coco", tmp_path / "images", annotations=str(annotations), images="s3://bucket/images")
    elif case in ("file_name_up", "file_name_absolute"):
        name = "../ann.json" if case == "file_name_up" else str(tmp_path / "ann.json")
        annotations = _coco_with(tmp_path, flower, name)
        with pytest.raises(ValueError, match="has file_name .* outside the images folder"):
            create_source("coco", tmp_path / "images", annotations=str(annotations)).samples()
    elif case == "unknown_image_id":
        annotations = _coco_with(tmp_path, flower, "a.jpg", {"id": 2, "image_id": 99, "category_id": 1})
        with pytest.warns(UserWarning, match="1 annotation.* name image ids that are not in 'images' \\(99\\)"):
            samples = create_source("coco", tmp_path / "images", annotations=str(annotations)).samples()
        assert samples[0].metadata["n_objects"] == 1
    elif case == "thumbnails":
        from datasetequity.cli import main

        with pytest.raises(SystemExit):
            main(["report", str(tmp_path), "--thumbnails", "x"])
        from datasetequity.report import ReportLimits

        with pytest.raises(ValueError, match=r"max_hover_thumbnails \(--thumbnails\) must be an integer >= 0, got -1"):
            ReportLimits(max_hover_thumbnails=-1)
    elif case == "place_ids":
        X = np.random.default_rng(0).normal(size=(30, 4))
        model = DatasetEquity(projection="pca").fit(X, sample_ids=[str(i) for i in range(30)])
        with pytest.raises(ValueError, match="place\\(\\) got 2 sample ids for 3 new embeddings"):
            model.place(X[:3], sample_ids=["a", "b"])
    elif case == "zero_vectors":
        X = np.random.default_rng(0).normal(size=(30, 4))
        X[3] = 0
        with pytest.warns(UserWarning, match="1 embedding\\(s\\) are all zeros \\(the first: '3'\\)"):
            DatasetEquity(projection="pca").fit(X, sample_ids=[str(i) for i in range(30)])
    elif case == "out_is_a_folder":  # was ".bank.csv.5vjh7n7b.tmp: Is a directory"
        bank = _small_bank(tmp_path)
        (tmp_path / "folder").mkdir()
        one_line_error(["weights", bank, "--out", tmp_path / "folder"], f"{tmp_path / 'folder'}: is a folder", "expected the path of a file")
    elif case == "disk_full":
        import errno

        from datasetequity import _io

        bank = _small_bank(tmp_path)
        monkeypatch.setattr(_io.tempfile, "mkstemp", lambda **kw: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device", f"{kw['dir']}/.x.tmp")))
        one_line_error(["weights", bank, "--out", tmp_path / "w.csv"], f"{tmp_path / 'w.csv'}: No space left on device",
                       "run the same command again")
    elif case == "non_utf8_manifest":
        (tmp_path / "m.csv").write_bytes("id,path\nnuit,caf\xe9.jpg\n".encode("latin-1"))
        one_line_error(["analyze", tmp_path / "m.csv", "--out", tmp_path / "run"], f"manifest '{tmp_path / 'm.csv'}' is not UTF-8")
    elif case == "pca_components":  # was scikit-learn's "n_components=3 must be between 0 and min(n_samples, n_features)=1"
        np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(40, 8)).astype(np.float32))
        one_line_error(["cluster", tmp_path / "e.npy", "--out", tmp_path / "b", "--pca-components", "1"],
                       "pca_components (--pca-components) must be at least 3 for projection 'tsne3d'")
    elif case == "toml_type":  # was "argument --eps: invalid float value"
        (tmp_path / "c.toml").write_text('eps = "abc"\n')
        with pytest.raises(SystemExit, match=r"c.toml: eps = 'abc' is not a number"):
            main(["cluster", str(tmp_path / "e.npy"), "--out", str(tmp_path / "b"), "--config", str(tmp_path / "c.toml")])
    elif case == "ids_for_parquet":  # was ignored
        import pyarrow as pa
        import pyarrow.parquet as pq

        vectors = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(12, np.float32) + 1), 4)
        pq.write_table(pa.table({"sample_id": ["a", "b", "c"], "embedding": vectors}), tmp_path / "e.parquet")
        (tmp_path / "ids.txt").write_text("x\ny\nz\n")
        one_line_error(["cluster", tmp_path / "e.parquet", "--ids", tmp_path / "ids.txt", "--out", tmp_path / "b"],
                       "--ids applies to .npy matrices only")
    elif case == "explain_list":
        from datasetequity import LikelihoodBank

        bank = LikelihoodBank.from_arrays(list("abc"), labels=np.array([0, 0, 1]), metadata=pd.DataFrame({"tags": [["x"], ["y"], []]}))
        bank.save(tmp_path / "bank")
        one_line_error(["explain", tmp_path / "bank", "--by", "tags"], "column 'tags' holds lists")
    elif case == "config_paths":  # a run's config.toml names its files absolute, to be reused from anywhere
        np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(40, 8)).astype(np.float32))
        monkeypatch.chdir(tmp_path)
        assert main(["cluster", "e.npy", "--out", "run", "--projection", "pca", "--quiet"]) == 0
        assert f'embeddings = "{tmp_path / "e.npy"}"' in (tmp_path / "run" / "config.toml").read_text()
    elif case in ("hf_schema", "hf_truncated"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        image = pa.array([{"bytes": b"x", "path": None}], pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        (tmp_path / "d").mkdir()
        pq.write_table(pa.table({"image": image, "uid": ["a"], "label": [1]}), tmp_path / "d" / "train-00000-of-00002.parquet")
        second = tmp_path / "d" / "train-00001-of-00002.parquet"
        if case == "hf_schema":  # was "error: label"
            pq.write_table(pa.table({"image": image, "uid": ["b"]}), second)
            expected = "has no column(s) ['label'], which"
        else:  # was pyarrow's message without the file's name
            pq.write_table(pa.table({"image": image, "uid": ["b"], "label": [2]}), second)
            second.write_bytes(second.read_bytes()[:40])
            expected = "train-00001-of-00002.parquet is not a readable Parquet file"
        one_line_error(["analyze", tmp_path / "d", "--dataset", "hf", "--id-column", "uid", "--out", tmp_path / "run"], expected)
    elif case == "gzip_named_tar":  # was "an unlistable folder"
        import gzip
        import tarfile

        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w") as tar:
            data = _save(Image.fromarray(flower[:64, :96]), tmp_path / "a.jpg", "JPEG")
            info = tarfile.TarInfo("a.jpg")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        (tmp_path / "s.tar").write_bytes(gzip.compress(buffer.getvalue()))
        one_line_error(["analyze", tmp_path / "s.tar", "--dataset", "webdataset", "--out", tmp_path / "run"],
                       "gzip-compressed data under a .tar name")
    elif case == "wds_truncated_key":  # the dd3d export's missing ids: the sample key, not the tar member
        import tarfile

        with tarfile.open(tmp_path / "s.tar", "w") as tar:
            for key in ("k0", "k1"):
                data = _save(Image.fromarray(flower[:64, :96]), tmp_path / "a.jpg", "JPEG")
                info = tarfile.TarInfo(f"{key}.jpg")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        with tarfile.open(tmp_path / "s.tar") as tar:
            last = tar.getmembers()[-1]
        (tmp_path / "s.tar").write_bytes((tmp_path / "s.tar").read_bytes()[:last.offset_data + last.size // 2])
        source = create_source("webdataset", tmp_path / "s.tar")
        assert [s.sample_id for s in source.samples()] == ["k0"] and [row[0] for row in source.skipped] == ["k1"]
    elif case == "score_read_only":  # score keeps its lock, store and errors beside --out
        from datasetequity import analyze, score as score_module
        from datasetequity.score import score

        folder = tmp_path / "images"
        folder.mkdir()
        for k in range(12):
            Image.fromarray(flower[k * 10:k * 10 + 96, k * 10:k * 10 + 128]).save(folder / f"f{k}.jpg")
        analyze(folder, tmp_path / "bank", progress=False, projection="pca")
        before = sorted(p.name for p in (tmp_path / "bank").rglob("*"))
        monkeypatch.setattr(score_module, "_writable", lambda folder: False)
        with pytest.warns(UserWarning, match="cannot be written: the new embeddings, the lock and score_errors.csv go to"):
            table = score(tmp_path / "bank", folder, tmp_path / "out" / "s.parquet", progress=False)
        assert len(table) == 12 and (tmp_path / "out" / "s.score" / "store").is_dir()
        assert sorted(p.name for p in (tmp_path / "bank").rglob("*")) == before
