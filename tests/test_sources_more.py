"""COCO, Hugging Face datasets, WebDataset shards and object storage as sources (real files of each format)."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import LikelihoodBank
from datasetequity.cli import main
from datasetequity.sources import create_source

from fakes import make_coco

FAST = ["--shard-size", "2", "--batch-size", "2", "--workers", "0", "--projection", "pca", "--quiet"]



@pytest.fixture(scope="module")
def coco(tmp_path_factory, photos):
    return make_coco(tmp_path_factory.mktemp("coco"), photos)


def _errors(run):
    return pd.read_csv(run / "errors.csv", dtype=str)


def _kill_then_resume(command, out, reference):
    """SIGKILL the run once its first shard is on disk, run it again, compare with ``reference``."""
    process = subprocess.Popen([sys.executable, "-m", "datasetequity.cli", *command, "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None and not list(out.glob("store/*/shard-*.parquet")):
        time.sleep(0.02)
    killed = process.poll() is None
    if killed:
        process.send_signal(signal.SIGKILL)
    process.wait()
    assert main([*command, "--out", str(out)]) == 0
    pd.testing.assert_frame_equal(LikelihoodBank.load(out).to_pandas(), LikelihoodBank.load(reference).to_pandas())
    return killed


# -- COCO -----------------------------------------------------------------------------------------
def test_coco_ids_are_image_ids_with_object_counts(coco):
    images, annotations, data = coco
    samples = create_source("coco", images, annotations=str(annotations)).samples()
    assert [s.sample_id for s in samples] == [str(image["id"]) for image in data["images"]]
    by_id = {s.sample_id: s.metadata for s in samples}
    # image k: k % 3 persons, a traffic light when k is even (the one of image 4 a crowd)
    assert by_id["1014"] == {"file_name": "000000000002.jpg", "width": 240, "height": 320, "n_objects": 3, "n_crowd": 0,
                             "n_person": 2, "n_traffic_light": 1}
    assert by_id["1028"]["n_crowd"] == 1 and by_id["1007"]["n_traffic_light"] == 0


def test_coco_bad_files_are_refused_by_name(coco, tmp_path):
    images, annotations, data = coco
    with pytest.raises(ValueError, match="needs its annotation file"):
        create_source("coco", images)
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({**data, "images": data["images"] + [dict(data["images"][0])]}))
    with pytest.raises(ValueError, match="image id 1000 appears more than once"):
        create_source("coco", images, annotations=str(broken))
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="broken.json is not valid JSON"):
        create_source("coco", images, annotations=str(broken))
    with pytest.raises(FileNotFoundError, match="nowhere.json"):
        create_source("coco", images, annotations=str(tmp_path / "nowhere.json"))


@pytest.mark.subprocess
def test_coco_analyze_skips_bad_images_and_exports_into_a_copy(coco, tmp_path, capsys):
    images, annotations, data = coco
    run = tmp_path / "run"
    assert main(["analyze", str(images), "--dataset", "coco", "--annotations", str(annotations), "--out", str(run), *FAST]) == 0
    bank = LikelihoodBank.load(run).to_pandas().set_index("sample_id")
    assert sorted(bank.index) == sorted(str(i["id"]) for i in data["images"][:-2])
    assert bank.loc["1014", "n_person"] == 2 and bank.loc["1014", "width"] == 240
    errors = _errors(run).set_index("sample_id")
    assert set(errors.index) == {"1056", "1063"}  # the undecodable file and the missing one
    assert errors.loc["1063", "stage"] == "read" and errors.loc["1056", "stage"] == "decode"
    # The export: a copy of the file, every image carrying the bank's likelihood and its weight.
    out = tmp_path / "equity.json"
    assert main(["export", str(run), "--format", "coco", "--annotations", str(annotations), "--out", str(out)]) == 2
    assert "2 image(s) of" in capsys.readouterr().err and not out.exists()
    assert main(["export", str(run), "--format", "coco", "--annotations", str(annotations), "--out", str(out),
                 "--fill-missing", "common", "--eta", "0.5", "--gamma", "3"]) == 0
    exported = json.loads(out.read_text())
    assert exported["annotations"] == data["annotations"] and exported["categories"] == data["categories"]
    for image in exported["images"]:
        likelihood = bank.loc[str(image["id"]), "likelihood"] if str(image["id"]) in bank.index else 1.0
        assert image["datasetequity"]["likelihood"] == likelihood
        assert image["datasetequity"]["weight"] == pytest.approx((0.5 + (1 - likelihood) ** 3) / 1.5)
    assert exported["datasetequity"]["filled"] == 2 and exported["datasetequity"]["estimator"] == "calibrated"
    assert json.loads(annotations.read_text()) == data  # the original is untouched
    # A kill mid-run resumes to the same bank.
    command = ["analyze", str(images), "--dataset", "coco", "--annotations", str(annotations), *FAST]
    assert _kill_then_resume(command, tmp_path / "killed", run)  # it was killed, and resumed to the same bank


# -- Hugging Face datasets ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def hf(tmp_path_factory, photos):
    pytest.importorskip("datasets", reason="the dev extra installs datasets, to write the test data the way it does")
    from fakes import make_hf

    return make_hf(tmp_path_factory.mktemp("hf"), photos)


def test_hf_every_layout_gives_the_same_rows(hf):
    root, columns = hf
    listed = {}
    for layout in ("disk", "dict", "parquet"):
        samples = create_source("hf", root / layout, id_column="uid").samples()
        listed[layout] = [(s.sample_id, s.metadata) for s in samples]
        assert samples[0].member is not None and samples[0].member.column == "image"
    assert listed["disk"] == listed["dict"] == listed["parquet"]
    assert [i for i, _ in listed["disk"]] == columns["uid"]
    assert listed["disk"][0][1] == {"label": 0, "weather": "night"}
    assert len(create_source("hf", root / "dict", split="test", id_column="uid").samples()) == 2
    with pytest.raises(ValueError, match="no id column 'name'"):
        create_source("hf", root / "disk", id_column="name")
    with pytest.raises(ValueError, match="no image column 'picture'"):
        create_source("hf", root / "disk", image_column="picture")
    with pytest.raises(ValueError, match="'weather' is string, not an Image column"):
        create_source("hf", root / "disk", image_column="weather")
    with pytest.raises(ValueError, match="split 'validation' is not one of the saved splits"):
        create_source("hf", root / "dict", split="validation")
    with pytest.raises(ValueError, match="id 'clear' appears more than once"):
        create_source("hf", root / "disk", id_column="weather").samples()
    with pytest.warns(UserWarning, match="sample ids are row positions"):
        assert [s.sample_id for s in create_source("hf", root / "parquet").samples()] == [str(k) for k in range(9)]


@pytest.mark.subprocess
def test_hf_analyze_reads_bytes_in_place_skips_the_bad_row_and_resumes(hf, tmp_path):
    root, columns = hf
    banks = {}
    for layout in ("disk", "parquet"):
        run = tmp_path / layout
        assert main(["analyze", str(root / layout), "--dataset", "hf", "--id-column", "uid", "--out", str(run), *FAST]) == 0
        banks[layout] = LikelihoodBank.load(run).to_pandas()
        errors = _errors(run)
        assert errors["sample_id"].tolist() == ["img-003"] and errors["stage"].tolist() == ["decode"]
    assert banks["disk"]["sample_id"].tolist() == [u for u in columns["uid"] if u != "img-003"]
    assert (banks["disk"]["weather"] == ["night"] + ["clear"] * 7).all()
    # The same images give the same likelihoods, whichever file layout holds them.
    np.testing.assert_allclose(banks["disk"]["likelihood"], banks["parquet"]["likelihood"], rtol=1e-6)
    command = ["analyze", str(root / "parquet"), "--dataset", "hf", "--id-column", "uid", *FAST]
    assert _kill_then_resume(command, tmp_path / "killed", tmp_path / "parquet")


# -- WebDataset ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shards(tmp_path_factory, photos):
    from fakes import make_webdataset

    return make_webdataset(tmp_path_factory.mktemp("wds") / "shards", photos)


def test_brace_patterns_expand_as_webdataset_writes_them():
    from datasetequity.sources.webdataset import expand_braces

    assert expand_braces("a/train-{000..002}.tar") == ["a/train-000.tar", "a/train-001.tar", "a/train-002.tar"]
    assert expand_braces("{x,y}-{08..10}") == ["x-08", "x-09", "x-10", "y-08", "y-09", "y-10"]
    assert expand_braces("plain.tar") == ["plain.tar"]
    assert expand_braces("t-{5..2}.tar") == ["t-5.tar", "t-4.tar", "t-3.tar", "t-2.tar"]  # descending, as braceexpand
    with pytest.raises(ValueError, match="brace pattern"):
        expand_braces("t-{1,2.tar")


def test_webdataset_lists_members_in_place_and_records_what_it_skips(shards):
    root, keys = shards
    source = create_source("webdataset", str(root / "train-{000000..000002}.tar"))
    samples = source.samples()
    ids = [s.sample_id for s in samples]
    # s1/000006 has no image; s2/000011's image is cut by the truncation, so is not listed
    assert ids == [k for k in keys if k not in ("s1/000006", "s2/000011")]
    first = samples[0]
    assert first.metadata == {"shard": "train-000000.tar", "cls": 0, "weather": "night"}
    data = (root / "train-000000.tar").read_bytes()
    assert data[first.member.offset:first.member.offset + first.member.size][:2] == b"\xff\xd8"  # the JPEG's own bytes
    reasons = {row[0]: row[3] for row in source.skipped}
    assert "no image member (has: .cls, .json)" in reasons["s1/000006"]
    assert any("truncated shard" in r for r in reasons.values())
    # A folder of shards is the same source.
    assert [s.sample_id for s in create_source("webdataset", root).samples()] == ids
    with pytest.raises(FileNotFoundError, match="train-000007.tar"):
        create_source("webdataset", str(root / "train-{000006..000007}.tar"))


@pytest.mark.subprocess
def test_webdataset_analyze_skips_bad_members_and_resumes(shards, tmp_path):
    root, keys = shards
    pattern = str(root / "train-{000000..000002}.tar")
    run = tmp_path / "run"
    assert main(["analyze", pattern, "--dataset", "webdataset", "--out", str(run), *FAST]) == 0
    bank = LikelihoodBank.load(run).to_pandas()
    assert "s1/000005" not in set(bank["sample_id"]) and len(bank) == len(keys) - 3
    assert bank.set_index("sample_id").loc["s0/000000", "weather"] == "night"
    errors = _errors(run).set_index("sample_id")
    assert errors.loc["s1/000005", "stage"] == "decode" and errors.loc["s1/000006", "stage"] == "list"
    assert _kill_then_resume(["analyze", pattern, "--dataset", "webdataset", *FAST], tmp_path / "killed", run)


class _Pixels:
    """A stand-in preprocessing step: the decoded image's pixels, no resizing."""

    draft_size = None

    def __call__(self, image):
        return np.asarray(image)


def test_remote_shard_members_come_one_request_per_run(shards, monkeypatch):
    import fsspec

    from datasetequity import locations
    from datasetequity.engines.decoding import DecodeItems

    root, _ = shards
    data = (root / "train-000000.tar").read_bytes()
    url = "memory://wds-runs/train-000000.tar"
    fs = fsspec.filesystem("memory")
    fs.pipe(url, data)
    samples = create_source("webdataset", url).samples()
    items = [(s.sample_id, (s.path, s.member), "") for s in samples]
    local = DecodeItems([(s.sample_id, (root / "train-000000.tar", s.member), "") for s in samples], _Pixels(), 10**8)
    requests = []
    read = locations._read
    monkeypatch.setattr(locations, "_read", lambda *args: requests.append(args) or read(*args))
    remote = DecodeItems(items, _Pixels(), 10**8, run_length=3)
    for k in range(len(items)):
        _, pixels, error = remote[k]
        assert error is None and np.array_equal(pixels, local[k][1])
    # 4 images in runs of 3: two ranged requests, not four; each run's span starts at its first image
    assert len(requests) == 2 and [r[1] for r in requests] == [samples[0].member.offset, samples[3].member.offset]
    # A shard cut short after listing: the run's span fails, each member is then read alone, and
    # the members past the cut are recorded as bad, not fatal.
    fs.pipe(url, data[:samples[2].member.offset + 10])
    cut = DecodeItems(items, _Pixels(), 10**8, run_length=4)
    outcomes = [cut[k] for k in range(len(items))]
    assert [o[2] is None for o in outcomes] == [True, True, False, False]
    assert "expected" in outcomes[2][2] and "truncated" in outcomes[2][2]
    fs.rm(url)


def test_analyze_of_a_shard_with_no_whole_sample_says_why_and_writes_errors_csv(photos, tmp_path, capsys):
    # One sample, written by webdataset itself, its shard cut inside the image: nothing can be
    # listed, and analyze must say so (it once failed on the errors file's name instead).
    import io
    import tarfile

    import webdataset

    buffer = io.BytesIO()
    Image.fromarray(photos[0]).save(buffer, "JPEG")
    with webdataset.TarWriter(str(tmp_path / "cut.tar")) as sink:
        sink.write({"__key__": "only", "jpg": buffer.getvalue(), "cls": 1})
    data = (tmp_path / "cut.tar").read_bytes()
    (tmp_path / "cut.tar").write_bytes(data[: len(data) // 2])
    code = main(["analyze", str(tmp_path / "cut.tar"), "--dataset", "webdataset", "--out", str(tmp_path / "run"), "--quiet"])
    assert code == 2
    assert f"no images found in {tmp_path / 'cut.tar'}; 2 input(s) could not be listed, see {tmp_path / 'run' / 'errors.csv'}" in capsys.readouterr().err
    errors = pd.read_csv(tmp_path / "run" / "errors.csv")
    assert errors["sample_id"].tolist() == ["only", "only"] and errors["stage"].tolist() == ["list", "list"]
    assert errors["reason"].tolist() == ["truncated shard: member only.jpg ends past the end of the file", "no image member (has: .cls)"]
    # webdataset's own reader agrees: strictly it stops at the cut, and told to go on it yields
    # the sample with its .cls only, no image.
    with pytest.raises(tarfile.ReadError, match="unexpected end of data"):
        list(webdataset.WebDataset(str(tmp_path / "cut.tar"), shardshuffle=False))
    tolerant = webdataset.WebDataset(str(tmp_path / "cut.tar"), shardshuffle=False, handler=webdataset.ignore_and_continue)
    assert [(s["__key__"], sorted(k for k in s if not k.startswith("__"))) for s in tolerant] == [("only", ["cls"])]
