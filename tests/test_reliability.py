"""The fault suite, round two: what a large, messy dataset and a shared cluster produce.

Each test generates one kind of fault (folders that cannot be listed, content changed under
a kept mtime, hostile names, process-group signals, kills at write boundaries, degenerate
data, wrong-type configuration) and checks what docs/guide/reliability.md ("Bad inputs, kills
and concurrent runs") promises for it: nothing left out without a word, no traceback for
bad input, outputs that other users can read.
"""

import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from datasetequity import DatasetEquity, LikelihoodBank, analyze
from datasetequity.cli import main

from conftest import write_photos

CLI = [sys.executable, "-m", "datasetequity.cli"]


def _cli(*args, command=CLI, **kwargs):
    return subprocess.Popen([*command, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, **kwargs)


def _wait_for(condition, process, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if process.poll() is not None:
            raise AssertionError(f"the run ended first: {process.stderr.read().decode()[-2000:]}")
        time.sleep(0.02)
    raise TimeoutError("the run never got there")


def _shards(out):
    return sorted(Path(out).glob("store/*/shard-*.parquet"))


# -- 1. nothing left out without a word ------------------------------------------------
def test_a_folder_that_cannot_be_listed_is_recorded(sample_folder, tmp_path, monkeypatch):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(sample_folder / "night", data / "night")
    shutil.copytree(sample_folder / "flower", data / "locked")
    # A path over the OS limit, built one level at a time (each name is within NAME_MAX).
    fd = os.open(data, os.O_RDONLY)
    for _ in range(18):
        os.mkdir("d" * 250, dir_fd=fd)
        fd, old = os.open("d" * 250, os.O_RDONLY, dir_fd=fd), fd
        os.close(old)
    Image.new("RGB", (32, 32)).save(f"/proc/self/fd/{fd}/deep.png")
    os.close(fd)
    # Permissions do not stop root (CI runs as root), so the locked folder's listing fails here.
    real = os.scandir

    def scandir(path="."):
        if os.fspath(path).endswith("locked"):
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    result = analyze(data, tmp_path / "run", progress=False, projection="pca")
    errors = pd.read_csv(tmp_path / "run" / "errors.csv")
    listed = errors[errors["stage"] == "list"]
    assert len(result.bank) == 3 and len(listed) == 2, errors  # was 3 in the bank and errors.csv empty
    assert listed["reason"].str.contains("Permission denied").any()
    assert listed["reason"].str.contains("File name too long").any()
    assert result.bank.meta["skipped_inputs"] == 2


def test_content_changed_under_a_kept_mtime_is_embedded_again(china, flower, tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    path = folder / "frame.bmp"
    Image.fromarray(china[:120, :160]).save(path)
    write_photos(folder / "more", flower, 4, fmt="png")
    first = analyze(folder, tmp_path / "run", progress=False, projection="pca")
    stat = path.stat()
    Image.fromarray(flower[:120, :160]).save(path)  # new pixels, the same size in bytes
    assert path.stat().st_size == stat.st_size
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # and the old mtime restored
    second = analyze(folder, tmp_path / "run", progress=False, projection="pca")
    assert second.embedded == 1  # was 0: the old embedding was reused
    assert first.image_fingerprints["frame"] != second.image_fingerprints["frame"]


# -- 3. memory ----------------------------------------------------------------------------
def _peak_rss_mb(folder, out) -> float:
    code = ("import resource, sys; from datasetequity.cli import main; rc = main(sys.argv[1:]); "
            "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024); sys.exit(rc)")
    done = subprocess.run([sys.executable, "-c", code, "analyze", str(folder), "--out", str(out), "--quiet", "--no-report",
                           "--projection", "pca", "--workers", "0"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return float(done.stdout.split("PEAK")[-1])


@pytest.mark.subprocess
def test_a_large_non_image_file_costs_no_memory(sample_folder, tmp_path):
    import shutil

    plain, big = tmp_path / "plain", tmp_path / "big"
    shutil.copytree(sample_folder / "night", plain)
    shutil.copytree(sample_folder / "night", big)
    # 768 MB of zeros named .jpg, sparse on disk; it is read (hashed) once, 10-30 s a GB on this machine (3 GB took 57 s)
    with open(big / "huge.jpg", "wb") as handle:
        handle.truncate(768 * 1024**2)
    without, with_big = _peak_rss_mb(plain, tmp_path / "r1"), _peak_rss_mb(big, tmp_path / "r2")
    assert with_big <= 1.2 * without, (with_big, without)  # was without + the file (about 0.7 GB without it)
    reasons = pd.read_csv(tmp_path / "r2" / "errors.csv").set_index("sample_id")["reason"]
    assert reasons["huge"].endswith("not a recognised image format")


# -- 4. hostile names ----------------------------------------------------------------------
HOSTILE = ["<!--<script>", "</script><script>alert(1)</script>", "a&amp;b\u2028c", "x#1:2"]


def test_names_cannot_change_the_reports_markup(tmp_path, flower):
    from datasetequity.report import render_report

    folder = tmp_path / "data"
    folder.mkdir()
    for k, name in enumerate(HOSTILE + ["plain"]):
        Image.fromarray(flower[k * 10: k * 10 + 200, :300]).save(folder / f"{name.replace('/', '_')}.jpg")
    result = analyze(folder, tmp_path / "run", progress=False, projection="pca")
    page = render_report(result.bank, folder=tmp_path / "run")
    start = page.index('<script type="application/json" id="report-data">') + len('<script type="application/json" id="report-data">')
    payload = page[start: page.index("</script>", start)]
    assert "<" not in payload and ">" not in payload
    data = json.loads(payload)
    ids = {point[5] for point in data["scatter"]["points"]}
    assert {n.replace("/", "_") for n in HOSTILE} <= ids
    # The rest of the page is the page's own: one data element, one script, in that order.
    assert page.count("<script") == 2 and page.count("</script>") == 2
    # A '#' in a file name keeps its thumbnail (it used to be read as a Parquet row).
    from datasetequity.report._data import load_thumbnail

    assert load_thumbnail(folder, "x#1:2.jpg", 64) is not None


# -- 5. the bank is one unit -----------------------------------------------------------------
def test_a_table_left_beside_other_metadata_is_refused(tmp_path, capsys):
    first = LikelihoodBank.from_arrays(["a", "b", "c"], labels=np.array([0, 0, 1]), meta={"parameters": {"eps": 1.0}})
    first.save(tmp_path / "run")
    second = LikelihoodBank.from_arrays(["a", "b", "c", "d"], labels=np.array([0, 1, 1, 1]), meta={"parameters": {"eps": 2.0}})
    second.save(tmp_path / "other")
    # A kill between the two writes: the new table, the old bank.json.
    (tmp_path / "run" / "bank.parquet").write_bytes((tmp_path / "other" / "bank.parquet").read_bytes())
    with pytest.raises(ValueError, match="is not the table .*bank.json describes"):
        LikelihoodBank.load(tmp_path / "run")
    assert main(["report", str(tmp_path / "run")]) == 2
    assert "run the command that made the bank again" in capsys.readouterr().err


# -- 6, 7. kills and signals ---------------------------------------------------------------------
@pytest.mark.subprocess
def test_an_immediate_restart_after_kill_9_is_not_refused(sample_folder, tmp_path):
    out = tmp_path / "run"
    args = ["analyze", sample_folder, "--out", out, "--workers", "2", "--batch-size", "2", "--shard-size", "4", "--quiet"]
    process = _cli(*args)
    _wait_for(lambda: len(_shards(out)) >= 1, process)
    process.send_signal(signal.SIGKILL)  # the parent only: its decode workers are orphaned
    process.wait()
    again = _cli(*args)
    _, stderr = again.communicate(timeout=300)
    assert again.returncode == 0, stderr.decode()[-2000:]  # was "another datasetequity run (pid N)"
    assert len(LikelihoodBank.load(out)) == 45


@pytest.mark.subprocess
def test_sigterm_to_the_whole_process_group_stops_cleanly(sample_folder, tmp_path):
    out = tmp_path / "run"
    process = _cli("analyze", sample_folder, "--out", out, "--workers", "2", "--batch-size", "2", "--shard-size", "4",
                   "--quiet", start_new_session=True)
    _wait_for(lambda: len(_shards(out)) >= 2, process)
    os.killpg(process.pid, signal.SIGTERM)  # as scancel and systemd do
    _, stderr = process.communicate(timeout=120)
    text = stderr.decode()
    assert process.returncode == 130, text[-2000:]  # was 1, with a DataLoader traceback
    assert "Traceback" not in text and "run the same command to resume" in text
    resumed = analyze(sample_folder, out, progress=False, shard_size=4, batch_size=2)
    assert len(resumed.bank) == 45 and resumed.reused >= 8


# The CLI with a projection that takes as long as a large one does (45 photos project in well under
# a second, faster than a signal can be aimed), and says when it has started. Ctrl-C is handled as
# in a terminal even where this suite was started with SIGINT ignored (a background job in a
# script): a process that inherits an ignored SIGINT rightly keeps ignoring it.
_SLOW_PROJECTION = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
import datasetequity.pipeline.estimator as pipeline
real, marker = pipeline.project, sys.argv.pop(1)
def slow_project(*args, **kwargs):
    open(marker, "w").close()
    time.sleep(60)
    return real(*args, **kwargs)
pipeline.project = slow_project
from datasetequity.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.subprocess
def test_ctrl_c_while_projecting_keeps_the_embeddings(sample_folder, tmp_path):
    out, marker = tmp_path / "run", tmp_path / "projecting"
    process = _cli("analyze", sample_folder, "--out", out, "--quiet", "--no-report", command=[sys.executable, "-c", _SLOW_PROJECTION, marker])
    _wait_for(marker.exists, process)  # embedding is over, the projection has begun
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    text = stderr.decode()
    assert process.returncode == 130 and "Traceback" not in text, text[-2000:]
    assert "run the same command to resume" in text
    assert analyze(sample_folder, out, progress=False).embedded == 0


# -- 9. manifests whose ids would change silently ---------------------------------------------
def test_manifest_id_problems_are_refused_or_read_right(sample_folder, tmp_path):
    from datasetequity.sources import create_source

    photo = next((sample_folder / "night").glob("*.jpg"))
    cases = {
        "dup.csv": (f"id,path,id\na,{photo},b\n", "appear more than once in the header"),
        "header.csv": ("id,path\n", "lists no samples"),
        "null.jsonl": (json.dumps({"id": None, "path": str(photo)}) + "\n", "'id' must be a non-empty string or integer, got None"),
        "nopath.jsonl": (json.dumps({"id": "a", "path": None}) + "\n", "'path' must be a non-empty string, got None"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=message):
            create_source("manifest", tmp_path / name, allow_outside_root=True).samples()
    (tmp_path / "bom.csv").write_text(f"\ufeffid,path,weather\nframe_1,{photo},rain\n", encoding="utf-8")
    samples = create_source("manifest", tmp_path / "bom.csv", allow_outside_root=True).samples()
    assert samples[0].sample_id == "frame_1" and samples[0].metadata == {"weather": "rain"}


# -- 10. degenerate data -------------------------------------------------------------------
def test_copies_of_one_image_are_one_appearance(flower, tmp_path):
    folder = tmp_path / "data"
    write_photos(folder / "other", flower, 36, seed=1)
    copy = Image.fromarray(flower[:200, :300])
    (folder / "copies").mkdir()
    for k in range(40):
        copy.save(folder / "copies" / f"{k:02d}.png")
    bank = analyze(folder, tmp_path / "run", progress=False).bank.to_pandas()
    copies = bank[bank["sample_id"].str.startswith("copies/")]
    assert copies["likelihood"].nunique() == 1 and copies["cluster_size"].min() >= 40  # 4 were singletons, L = 0.028


@pytest.mark.parametrize("projection", ["tsne3d", "tsne2d", "pca", "none"])
def test_all_identical_embeddings_are_one_cluster(projection):
    X = np.tile(np.random.default_rng(0).normal(size=(1, 32)), (40, 1))
    model = DatasetEquity(projection=projection).fit(X, sample_ids=[str(i) for i in range(40)])  # openTSNE crashed
    assert (model.likelihood_ == 1.0).all()


# -- 11. late or cryptic failures ----------------------------------------------------------------
def test_a_source_folder_with_a_non_utf8_name(sample_folder, tmp_path, capsys):
    import shutil

    folder = Path(os.fsdecode(os.path.join(os.fsencode(tmp_path), b"caf\xe9")))
    shutil.copytree(sample_folder / "night", folder)
    assert main(["analyze", str(folder), "--out", str(tmp_path / "run"), "--quiet", "--projection", "pca"]) == 0
    assert "\\xe9" in (tmp_path / "run" / "config.toml").read_text(encoding="utf-8")  # was "surrogates not allowed"
    assert (tmp_path / "run" / "report.html").is_file()


def test_config_toml_reads_back_whatever_the_folder_is_called(sample_folder, tmp_path):
    # A newline, a quote and a backslash in a folder's name: config.toml was written by hand and
    # did not parse again; it is a TOML library's now, and the same run can be made from it.
    import shutil
    import tomllib

    folder = tmp_path / 'night\nshots "2" \\ raw'
    shutil.copytree(sample_folder / "night", folder)
    assert main(["analyze", str(folder), "--out", str(tmp_path / "run"), "--quiet", "--projection", "pca"]) == 0
    settings = tomllib.loads((tmp_path / "run" / "config.toml").read_text(encoding="utf-8"))
    assert settings["source"] == str(folder) and settings["projection"] == "pca" and settings["seed"] == 0
    assert main(["analyze", str(folder), "--out", str(tmp_path / "again"), "--config", str(tmp_path / "run" / "config.toml"), "--quiet"]) == 0
    assert LikelihoodBank.load(tmp_path / "again").meta["parameters"]["projection"] == "pca"


def test_outputs_that_cannot_be_written_get_one_line(sample_folder, tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("x")
    night = str(sample_folder / "night")
    for out in (tmp_path / "file", Path("/proc/datasetequity-cannot-be-here")):
        assert main(["analyze", night, "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("datasetequity: error: ") and err.count("\n") == 1, err
    import errno

    from datasetequity import _io

    def full(path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(_io.tempfile, "mkstemp", lambda **kw: full(kw.get("dir")))
    assert main(["analyze", night, "--out", str(tmp_path / "full"), "--quiet", "--projection", "pca"]) == 2
    assert "No space left on device" in capsys.readouterr().err


def test_bad_files_given_as_input_get_one_line(tmp_path, capsys):
    cases = []
    for name, array in (("str.npy", np.array([["a", "b"]])), ("bool.npy", np.ones((3, 2), bool)), ("complex.npy", np.ones((3, 2), complex))):
        np.save(tmp_path / name, array)
        cases.append((["cluster", tmp_path / name], "expected real numbers"))
    import pyarrow as pa
    import pyarrow.parquet as pq

    for name, values in (("scalar.parquet", [1.0, 2.0]), ("text.parquet", ["a", "b"])):
        pq.write_table(pa.table({"sample_id": ["a", "b"], "embedding": values}), tmp_path / name)
        cases.append((["cluster", tmp_path / name], "must hold lists of numbers"))
    for name, text in (("list", "[]"), ("version", '{"format_version": "two"}')):
        bank = LikelihoodBank.from_arrays(["a", "b"], labels=np.array([0, 0]))
        bank.save(tmp_path / name)
        (tmp_path / name / "bank.json").write_text(text)
        cases.append((["weights", tmp_path / name, "--out", tmp_path / f"{name}.csv"], "bank.json"))
    data = pickle.dumps({"a": {"cluster_id": 0, "cluster_size": 1, "largest_cluster_size": 1}})
    (tmp_path / "cut.pkl").write_bytes(data[: len(data) // 2])
    cases.append((["import-pkl", tmp_path / "cut.pkl", "--out", tmp_path / "imp", "--trust-pickle"], "not a readable pickle"))
    (tmp_path / "latin.toml").write_bytes(b"model = \"caf\xe9\"\n")
    cases.append((["cluster", tmp_path / "str.npy", "--config", tmp_path / "latin.toml"], "not UTF-8"))
    (tmp_path / "flag.toml").write_text('[datasetequity]\ntsne-backend = "umap"\n')
    cases.append((["cluster", tmp_path / "str.npy", "--config", tmp_path / "flag.toml"], "tsne-backend must be one of"))
    for argv, message in cases:
        argv = [str(a) for a in argv] + ([] if "--out" in argv else ["--out", str(tmp_path / "o")])
        try:
            rc = main(argv)
        except SystemExit as exit_:  # a config file's error exits as argparse's do, with the message
            rc, text = 2, str(exit_)
        else:
            text = capsys.readouterr().err
        assert rc == 2 and message in text and "Traceback" not in text, (argv, text)


# -- 12. permissions -------------------------------------------------------------------------
def test_outputs_follow_the_umask(sample_folder, tmp_path):
    previous = os.umask(0o022)
    try:
        analyze(sample_folder / "night", tmp_path / "run", progress=False, projection="pca")
    finally:
        os.umask(previous)
    for name in ("bank.parquet", "bank.json", "fitted.npz", "errors.csv"):
        assert (tmp_path / "run" / name).stat().st_mode & 0o777 == 0o644, name  # was 0600
    assert next((tmp_path / "run" / "store").rglob("shard-*.parquet")).stat().st_mode & 0o777 == 0o644


def test_toml_booleans_must_be_booleans(sample_folder, tmp_path, capsys):
    (tmp_path / "c.toml").write_text('report = "false"\n')
    with pytest.raises(SystemExit, match="report must be true or false"):
        main(["analyze", str(sample_folder / "night"), "--out", str(tmp_path / "r"), "--config", str(tmp_path / "c.toml")])


# -- 13, 14. a lock for import-pkl, and the small ones ----------------------------------------------
def test_import_pkl_takes_the_folders_lock(tmp_path, capsys):
    from datasetequity._lock import RunLock

    (tmp_path / "a.pkl").write_bytes(pickle.dumps({"a": {"cluster_id": 0, "cluster_size": 1, "largest_cluster_size": 1}}))
    with RunLock(tmp_path / "run"):
        assert main(["import-pkl", str(tmp_path / "a.pkl"), "--out", str(tmp_path / "run"), "--trust-pickle"]) == 2
    assert "another datasetequity run" in capsys.readouterr().err
    assert not (tmp_path / "run" / "bank.parquet").exists()


def test_zero_and_empty_values_are_refused_not_clamped(sample_folder, tmp_path, capsys):
    night = str(sample_folder / "night")
    for flags, message in ((["--max-pixels", "0"], "max_pixels must be an integer >= 1"),
                           (["--max-dbscan-gb", "0"], "max_dbscan_bytes must be an integer >= 1")):
        assert main(["analyze", night, "--out", str(tmp_path / "r"), "--quiet", *flags]) == 2
        assert message in capsys.readouterr().err
    analyze(sample_folder / "night", tmp_path / "run", progress=False, projection="pca")
    assert main(["quality", str(tmp_path / "run"), "--by", "sample_id", "--k", "0"]) == 2
    assert "k (--k) must be an integer >= 1" in capsys.readouterr().err
    assert main(["score", str(tmp_path / "run"), night, "--out", str(tmp_path / "s.parquet"), "--k", "0", "--quiet"]) == 2
    assert "k (--k) must be an integer >= 1" in capsys.readouterr().err
    empty = LikelihoodBank(LikelihoodBank.from_arrays(["a"], labels=np.array([0])).to_pandas().iloc[:0])
    empty.save(tmp_path / "empty")
    assert main(["weights", str(tmp_path / "empty"), "--out", str(tmp_path / "w.csv")]) == 0
    assert "nan" not in capsys.readouterr().out


# == Round three: an interrupted or edited run never leaves a wrong result behind ==============
# The CLI with Ctrl-C handled as in a terminal (see _SLOW_PROJECTION); small shards and one image
# per batch, so that a signal lands mid-embedding.
_INTERRUPTIBLE = """
import signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
from datasetequity.cli import main
sys.exit(main(sys.argv[1:]))
"""
_SLOW = ["--workers", "0", "--batch-size", "1", "--shard-size", "2"]


def _interrupt_after_first_shard(store_folder, *args):
    already = len(_shards(store_folder))
    process = _cli(*args, command=[sys.executable, "-c", _INTERRUPTIBLE])
    _wait_for(lambda: len(_shards(store_folder)) > already, process)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=180)
    return process.returncode, stderr.decode()


@pytest.fixture(scope="module")
def pca_run(sample_folder, tmp_path_factory):
    """A finished run over the sample (PCA projection: quick), copied by tests that change it."""
    out = tmp_path_factory.mktemp("r3") / "run"
    assert main(["analyze", str(sample_folder), "--out", str(out), "--projection", "pca", "--quiet", "--no-report"]) == 0
    return out


def _copy_run(run, tmp_path):
    import shutil

    return Path(shutil.copytree(run, tmp_path / "run"))


def test_ctrl_c_during_score_writes_nothing_and_exits_130(pca_run, tmp_path, china):
    run = _copy_run(pca_run, tmp_path)
    write_photos(tmp_path / "new", china, 40, seed=7)  # images the store has not seen
    out = tmp_path / "scores.parquet"
    code, text = _interrupt_after_first_shard(run, "score", run, tmp_path / "new", "--out", out, "--quiet", *_SLOW)
    assert code == 130 and "Traceback" not in text, text[-2000:]  # was 0, with 8 of 45 rows written
    assert not out.exists() and "nothing written" in text


def test_an_interrupted_rerun_replaces_none_of_the_runs_outputs(sample_folder, tmp_path, china):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(sample_folder, data)
    (data / "broken.jpg").write_bytes(b"not an image")
    out = tmp_path / "run"
    assert main(["analyze", str(data), "--out", str(out), "--projection", "pca", "--quiet", "--no-report"]) == 0
    before = {name: (out / name).read_bytes() for name in ("bank.parquet", "bank.json", "errors.csv", "config.toml", "fitted.npz")}
    write_photos(data / "more", china, 30, seed=3)
    code, text = _interrupt_after_first_shard(out, "analyze", data, "--out", out, "--projection", "tsne3d", "--quiet", "--no-report", *_SLOW)
    assert code == 130, text[-2000:]
    assert {name: (out / name).read_bytes() for name in before} == before  # errors.csv and config.toml were replaced
    # The dd3d export's guard reads the run's own errors.csv: a replaced one is refused.
    (out / "errors.csv").write_text("sample_id,path,stage,reason\n", encoding="utf-8")
    assert main(["export", str(out), "--format", "dd3d", "--out", str(tmp_path / "x.pkl")]) == 2
    assert not (tmp_path / "x.pkl").exists()


def test_ctrl_c_during_embed_keeps_the_store_and_writes_no_sample_list(sample_folder, tmp_path, capsys):
    out = tmp_path / "emb"
    code, text = _interrupt_after_first_shard(out, "embed", sample_folder, "--out", out, "--export", tmp_path / "e.parquet", "--quiet", *_SLOW)
    assert code == 130 and "interrupted" in text, text[-2000:]
    assert not (out / "samples.parquet").exists() and not (tmp_path / "e.parquet").exists()
    assert _shards(out)  # the work is kept
    assert main(["cluster", str(out), "--out", str(tmp_path / "bank"), "--quiet"]) == 2  # no 8-sample bank from it
    assert "not an 'embed' output folder" in capsys.readouterr().err


def test_a_bank_resaved_with_its_rows_reordered_still_scores_right(pca_run, tmp_path, sample_folder):
    from datasetequity.score import score

    run = _copy_run(pca_run, tmp_path)
    bank = LikelihoodBank.load(run)
    LikelihoodBank(bank.to_pandas().sort_values("likelihood", kind="stable"), bank.meta).save(run)
    table = score(run, sample_folder, progress=False).set_index("sample_id")
    stored = LikelihoodBank.load(run).to_pandas().set_index("sample_id")
    assert (table["nearest_id"] == table.index).all()  # was 45 of 45 matched to the wrong neighbour
    np.testing.assert_allclose(table["likelihood"], stored.loc[table.index, "likelihood"])
    # A bank of other samples than the fitted state's is refused, not placed against.
    LikelihoodBank(bank.to_pandas().iloc[:40], bank.meta).save(run)
    with pytest.raises(ValueError, match="fitted on other samples"):
        score(run, sample_folder, progress=False)
    # A fitted state of the previous release (no ids, no parameters) is trusted while bank.json's
    # digest of it holds, and refused once a re-save has dropped that digest.
    with np.load(pca_run / "fitted.npz") as arrays:
        previous = {k: arrays[k] for k in arrays.files if k not in ("sample_ids", "parameters")}
    bank.save(run, fitted=previous)
    assert DatasetEquity.load(run).space_.shape[0] == 45
    LikelihoodBank(bank.to_pandas(), bank.meta).save(run)
    with pytest.raises(ValueError, match="cannot be shown to belong to the bank"):
        DatasetEquity.load(run)


@pytest.mark.parametrize("key,value", [("likelihood", "density"), ("normalize_embeddings", False)])
def test_an_edited_bank_json_is_refused(pca_run, tmp_path, sample_folder, key, value, capsys):
    from datasetequity.score import score

    run = _copy_run(pca_run, tmp_path)
    meta = json.loads((run / "bank.json").read_text())
    meta["parameters"][key] = value
    (run / "bank.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="edited"):
        score(run, sample_folder, progress=False)
    if key == "likelihood":  # weights and exports read the table's column: the same refusal
        assert main(["weights", str(run), "--out", str(tmp_path / "w.csv")]) == 2
        assert "edited" in capsys.readouterr().err


def test_toml_settings_in_two_places_or_two_spellings_are_refused(sample_folder, tmp_path, capsys):
    cases = {"mixed.toml": ('seed = 3\n[datasetequity]\nmin_samples = 4\n', r"both at the top level \(seed\)"),
             "spelled.toml": ('min-samples = 3\nmin_samples = 4\n', "'min-samples' and 'min_samples' are the same setting")}
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(SystemExit, match=message):
            main(["analyze", str(sample_folder), "--out", str(tmp_path / "o"), "--config", str(tmp_path / name)])


def test_a_duplicate_key_inside_one_shard_is_recorded(tmp_path, flower):
    import io
    import tarfile

    from datasetequity.sources import create_source

    def jpeg(k):
        buffer = io.BytesIO()
        Image.fromarray(flower[k * 20:k * 20 + 64, :96]).save(buffer, "JPEG")
        return buffer.getvalue()

    with tarfile.open(tmp_path / "dup.tar", "w") as tar:
        for name, data in (("a.jpg", jpeg(0)), ("b.jpg", jpeg(1)), ("a.jpg", jpeg(2))):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    source = create_source("webdataset", tmp_path / "dup.tar")
    assert [s.sample_id for s in source.samples()] == ["a", "b"]
    assert [row[0] for row in source.skipped] == ["a"] and "appears twice in the shard" in source.skipped[0][3]


def test_metadata_named_like_bank_columns_or_of_mixed_kinds_is_kept(sample_folder, tmp_path):
    photos = sorted(sample_folder.rglob("*.jpg"))[:12]
    rows = [{"id": f"f{k}", "path": str(p), "cluster_id": k % 3, "x": 0.5 * k, "likelihood_cluster": "mine",
             "weather": "rain" if k % 2 else 3} for k, p in enumerate(photos)]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    with pytest.warns(UserWarning) as caught:
        result = analyze(tmp_path / "m.jsonl", tmp_path / "run", progress=False, projection="pca", dataset_options={"allow_outside_root": True})
    messages = " ".join(str(w.message) for w in caught)
    assert "'cluster_id' is one of the bank's own columns: kept as 'source_cluster_id'" in messages
    assert "'weather' holds number and text values: kept as text" in messages
    table = LikelihoodBank.load(tmp_path / "run").to_pandas().set_index("sample_id")
    assert table.loc["f4", "source_cluster_id"] == 1 and table.loc["f4", "source_x"] == 2.0
    assert table.loc["f4", "source_likelihood_cluster"] == "mine" and table.loc["f4", "weather"] == "3"
    assert table["cluster_id"].dtype.kind == "i" and len(result.bank) == 12


def test_null_ids_are_refused_and_integral_ids_stay_integral(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from datasetequity.embedding.precomputed import load_precomputed

    vectors = pa.FixedSizeListArray.from_arrays(pa.array(np.arange(12, dtype=np.float32)), 4)
    pq.write_table(pa.table({"sample_id": pa.array([1.0, None, 3.0]), "embedding": vectors}), tmp_path / "null.parquet")
    with pytest.raises(ValueError, match="row 1 .*sample id is null"):
        load_precomputed(tmp_path / "null.parquet")
    pq.write_table(pa.table({"sample_id": pa.array([1.0, 2.0, 3.0]), "embedding": vectors}), tmp_path / "float.parquet")
    assert load_precomputed(tmp_path / "float.parquet")[0] == ["1", "2", "3"]  # was "1.0", "2.0", "3.0"


def test_hf_null_ids_are_refused_by_row(tmp_path, flower):
    datasets = pytest.importorskip("datasets", reason="the dev extra installs datasets")
    import io

    from datasetequity.sources import create_source

    buffer = io.BytesIO()
    Image.fromarray(flower[:64, :96]).save(buffer, "JPEG")
    data = datasets.Dataset.from_dict({"image": [{"bytes": buffer.getvalue(), "path": None}] * 3, "uid": [7, None, 9]},
                                      features=datasets.Features({"image": datasets.Image(), "uid": datasets.Value("int64")}))
    data.to_parquet(str(tmp_path / "d.parquet"))
    with pytest.raises(ValueError, match="row 1 .*'uid'.*null"):
        create_source("hf", tmp_path / "d.parquet", id_column="uid").samples()


def test_embeddings_of_huge_magnitude_give_the_same_likelihoods():
    from sklearn.datasets import make_blobs

    X, _ = make_blobs([60, 20, 5], n_features=16, random_state=0)
    ids = [str(i) for i in range(len(X))]
    plain = DatasetEquity(projection="pca").fit(X.astype(np.float32), sample_ids=ids)
    huge = DatasetEquity(projection="pca").fit((X * 1e30).astype(np.float32), sample_ids=ids)
    assert (huge.likelihood_ < 1).any()  # was 1.0 everywhere: the norms overflowed float32
    np.testing.assert_allclose(huge.likelihood_, plain.likelihood_, atol=1e-3)


_UNREACHABLE = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_MAX_ATTEMPTS": "1",
                "AWS_RETRY_MODE": "standard"}


def _closed_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]  # closed again once the probe is: nothing listens there


@pytest.mark.subprocess
@pytest.mark.parametrize("source,dataset", [("s3://photos/folder", None), ("s3://photos/shards/train-{000..001}.tar", "webdataset"),
                                            ("s3://photos/shards", "webdataset")])
def test_an_unreachable_store_is_one_line_and_exit_3(tmp_path, source, dataset):
    pytest.importorskip("s3fs", reason="the dev extra installs s3fs")
    env = {**os.environ, **_UNREACHABLE, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{_closed_port()}"}
    command = [*CLI, "analyze", source, "--out", str(tmp_path / "run"), "--quiet"] + (["--dataset", dataset] if dataset else [])
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=240)
    assert done.returncode == 3 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert re.search(r"(cannot|could not) (list|reach|read)", done.stderr) and "s3://photos" in done.stderr


def test_hf_in_object_storage_and_an_unreachable_ray_address_are_refused(sample_folder, tmp_path, capsys):
    for dataset in ("hf", "kitti", "coco"):  # was AttributeError: 'str' object has no attribute 'exists'
        assert main(["analyze", "s3://bucket/data", "--dataset", dataset, "--out", str(tmp_path / "a"), "--quiet"]) == 2
        assert f"the {dataset} source reads local files only" in capsys.readouterr().err
    from datasetequity.engines.ray import check_reachable

    start = time.monotonic()
    with pytest.raises(ConnectionError, match=r"cannot reach the Ray cluster at '127\.0\.0\.1:\d+'"):
        check_reachable(f"127.0.0.1:{_closed_port()}", timeout=5)
    assert time.monotonic() - start < 10


def test_the_coco_export_never_overwrites_its_annotation_file(tmp_path, photos, capsys):
    from fakes import make_coco

    images, annotations, _ = make_coco(tmp_path / "coco", photos)
    np.save(tmp_path / "e.npy", np.random.default_rng(0).normal(size=(20, 8)).astype(np.float32))
    assert main(["cluster", str(tmp_path / "e.npy"), "--out", str(tmp_path / "bank"), "--projection", "pca", "--quiet"]) == 0
    before = annotations.read_bytes()
    for out in (annotations, annotations.parent / ".." / annotations.parent.name / annotations.name):
        assert main(["export", str(tmp_path / "bank"), "--format", "coco", "--annotations", str(annotations), "--out", str(out),
                     "--fill-missing", "common"]) == 2
        assert "is the annotation file itself" in capsys.readouterr().err
    assert annotations.read_bytes() == before  # the docs' promise: the original is never touched
