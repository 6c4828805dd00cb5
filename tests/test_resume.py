"""Killed runs resume with nothing lost; SIGTERM stops cleanly after the current batch."""

import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from datasetequity import LikelihoodBank, analyze

ARGS = ["--shard-size", "4", "--batch-size", "2", "--workers", "0", "--quiet"]


def _start(folder, out):
    return subprocess.Popen(
        [sys.executable, "-m", "datasetequity.cli", "analyze", str(folder), "--out", str(out), *ARGS],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _shards(out):
    return sorted(out.glob("store/*/shard-*.parquet"))


def _wait(condition, process, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if process.poll() is not None:
            return False
        time.sleep(0.02)
    raise TimeoutError("the run never reached the kill point")


@pytest.mark.subprocess
def test_sigkill_at_many_points_then_resume_gives_the_same_bank(sample_folder, tmp_path):
    reference = analyze(sample_folder, tmp_path / "reference", progress=False, shard_size=4, batch_size=2, workers=0)
    out = tmp_path / "killed"
    kill_points = [
        ("during start-up, before any shard", lambda: True, 0.3),
        ("right after the first shard", lambda: len(_shards(out)) >= 1, 0.0),
        ("mid-shard, after the third", lambda: len(_shards(out)) >= 3, 0.15),
        ("mid-shard, after the sixth", lambda: len(_shards(out)) >= 6, 0.1),
        ("mid-shard, after the ninth", lambda: len(_shards(out)) >= 9, 0.05),
        ("after embedding, while projecting", lambda: (out / "errors.csv").exists(), 0.0),
    ]
    killed_at = []
    for name, condition, delay in kill_points:
        process = _start(sample_folder, out)
        reached = _wait(condition, process)
        time.sleep(delay)
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
            process.wait()
            killed_at.append((name, len(_shards(out))))
        else:
            assert reached or process.returncode == 0, process.stderr.read().decode()
        # Whatever was on disk is whole: every shard reads, no temporary file is taken for one.
        for shard in _shards(out):
            import pyarrow.parquet as pq

            assert pq.read_table(shard).num_rows >= 1
    assert len(killed_at) >= 5, killed_at
    shard_counts = [n for _, n in killed_at]
    assert shard_counts == sorted(shard_counts) and shard_counts[-1] > shard_counts[0]  # progress was kept

    final = _start(sample_folder, out)
    _, stderr = final.communicate(timeout=300)
    assert final.returncode == 0, stderr.decode()
    resumed, expected = LikelihoodBank.load(out).to_pandas(), reference.bank.to_pandas()
    pd.testing.assert_frame_equal(resumed, expected)


@pytest.mark.subprocess
def test_sigterm_stops_after_the_current_batch_and_keeps_the_work(sample_folder, tmp_path):
    out = tmp_path / "run"
    process = _start(sample_folder, out)
    _wait(lambda: len(_shards(out)) >= 2, process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr.decode()
    assert "run the same command to resume" in stderr.decode()
    assert not (out / "bank.parquet").exists()
    kept = sum(__import__("pyarrow.parquet").parquet.read_table(s).num_rows for s in _shards(out))
    assert 8 <= kept < 45
    resumed = analyze(sample_folder, out, progress=False, shard_size=4, batch_size=2, workers=0)
    assert resumed.embedded == 45 - kept and len(resumed.bank) == 45
