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
