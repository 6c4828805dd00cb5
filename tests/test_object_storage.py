"""Sources in object storage, against a real S3 API server (moto's server mode) on 127.0.0.1.

Credentials and the endpoint come the usual way, from the environment (AWS_ACCESS_KEY_ID,
AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL). A small TCP proxy between the client and the server
stands in for the network, so a test can cut it mid-run and bring it back.
"""

import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import pandas as pd
import pytest

from datasetequity import LikelihoodBank
from datasetequity.cli import main

pytest.importorskip("moto", reason="the dev extra installs moto[server], s3fs and boto3")
pytest.importorskip("s3fs", reason="the dev extra installs moto[server], s3fs and boto3")
boto3 = pytest.importorskip("boto3", reason="the dev extra installs moto[server], s3fs and boto3")

from conftest import write_photos  # noqa: E402
from fakes import make_webdataset  # noqa: E402

FAST = ["--shard-size", "2", "--batch-size", "2", "--workers", "0", "--projection", "pca", "--quiet"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(env=None) -> tuple[subprocess.Popen, int]:
    port = _free_port()
    command = [sys.executable, "-c", "from moto.server import main; main()", "-H", "127.0.0.1", "-p", str(port)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, **(env or {})})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return process, port
        except OSError:
            time.sleep(0.1)
    process.kill()
    raise RuntimeError("moto server did not start")


class Proxy:
    """Forwards 127.0.0.1:port to the server; cut() drops every connection and refuses new ones."""

    def __init__(self, target: int):
        self.target, self.port = target, _free_port()
        self.connections: list[socket.socket] = []
        self.listener = None
        self.restore()

    def restore(self):
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", self.port))
        self.listener.listen(64)
        threading.Thread(target=self._accept, args=(self.listener,), daemon=True).start()

    def cut(self):
        self.listener.close()
        for connection in self.connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            connection.close()
        self.connections = []

    def _accept(self, listener):
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target))
            self.connections += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a, b):
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    s.close()
                except OSError:
                    pass


@pytest.fixture(scope="module")
def s3(tmp_path_factory, china, flower):
    """A moto S3 server with bucket 'photos': a folder of photos, a manifest, WebDataset shards."""
    server, port = _start_server()
    proxy = Proxy(port)
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{proxy.port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    local = tmp_path_factory.mktemp("s3data")
    write_photos(local / "photos" / "day", china, 8, seed=1)
    write_photos(local / "photos" / "flower", flower, 5, seed=2)
    (local / "photos" / "manifest.csv").write_text("id,path,weather\n" + "".join(
        f"d{k},day/img_{k:03d}.jpg,clear\n" for k in range(4)) + "gone,day/missing.jpg,clear\n")
    make_webdataset(local / "shards", [china, flower])
    client = boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}")
    client.create_bucket(Bucket="photos")
    for path in sorted(p for p in local.rglob("*") if p.is_file()):
        client.upload_file(str(path), "photos", path.relative_to(local).as_posix())
    yield {"local": local, "client": client, "proxy": proxy, "port": port}
    proxy.cut()
    server.terminate()
    server.wait()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_a_folder_in_s3_gives_the_bank_of_the_same_local_folder(s3, tmp_path):
    local = s3["local"] / "photos"
    copy = tmp_path / "local"
    shutil.copytree(local, copy, ignore=shutil.ignore_patterns("*.csv"))
    assert main(["analyze", "s3://photos/photos", "--out", str(tmp_path / "remote"), *FAST]) == 0
    assert main(["analyze", str(copy), "--out", str(tmp_path / "here"), *FAST]) == 0
    remote, here = LikelihoodBank.load(tmp_path / "remote").to_pandas(), LikelihoodBank.load(tmp_path / "here").to_pandas()
    assert remote["sample_id"].tolist() == here["sample_id"].tolist() == sorted(here["sample_id"])
    assert remote["path"].tolist() == here["path"].tolist()  # relative to the source's root, as for a local folder
    assert LikelihoodBank.load(tmp_path / "remote").meta["source"]["root"] == "s3://photos/photos"
    pd.testing.assert_series_equal(remote["likelihood"], here["likelihood"])
    # A rerun lists the bucket again and embeds nothing: the fingerprints are the objects' ETags.
    assert main(["analyze", "s3://photos/photos", "--out", str(tmp_path / "remote"), *FAST[:-1]]) == 0


def test_manifest_and_webdataset_in_s3_and_a_missing_key(s3, tmp_path, capsys):
    run = tmp_path / "manifest"
    assert main(["analyze", "s3://photos/photos/manifest.csv", "--out", str(run), *FAST]) == 0
    bank = LikelihoodBank.load(run).to_pandas()
    assert bank["sample_id"].tolist() == ["d0", "d1", "d2", "d3"] and (bank["weather"] == "clear").all()
    errors = pd.read_csv(run / "errors.csv")
    assert errors["sample_id"].tolist() == ["gone"] and "object not found" in errors["reason"].iloc[0]
    wds = tmp_path / "wds"
    assert main(["analyze", "s3://photos/shards/train-{000000..000002}.tar", "--dataset", "webdataset", "--out", str(wds), *FAST]) == 0
    local = tmp_path / "wds-local"
    pattern = str(s3["local"] / "shards" / "train-{000000..000002}.tar")
    assert main(["analyze", pattern, "--dataset", "webdataset", "--out", str(local), *FAST]) == 0
    remote_bank, local_bank = LikelihoodBank.load(wds).to_pandas(), LikelihoodBank.load(local).to_pandas()
    assert remote_bank["sample_id"].tolist() == local_bank["sample_id"].tolist()
    pd.testing.assert_series_equal(remote_bank["likelihood"], local_bank["likelihood"])


def test_a_brace_pattern_naming_a_missing_shard_in_s3_names_the_shard_and_the_pattern(s3, tmp_path, capsys):
    pattern = "s3://photos/shards/train-{000000..000005}.tar"  # 3 shards exist
    assert main(["analyze", pattern, "--dataset", "webdataset", "--out", str(tmp_path / "r"), *FAST]) == 2
    err = capsys.readouterr().err
    assert f"WebDataset shard not found: s3://photos/shards/train-000003.tar (named by the pattern '{pattern}')" in err, err
    assert len(err.strip().splitlines()) == 1


def test_missing_bucket_and_url_out_are_refused_by_name(s3, tmp_path, capsys):
    assert main(["analyze", "s3://no-such-bucket/photos", "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "'s3://no-such-bucket/photos' does not exist (no such bucket or prefix)" in capsys.readouterr().err
    assert main(["analyze", "s3://photos/nothing-here", "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["analyze", "s3://photos/photos", "--out", "s3://photos/runs/a", *FAST])
    assert "--out must be a local folder" in capsys.readouterr().err


@pytest.mark.subprocess
def test_access_denied_is_reported(tmp_path, capsys, china):
    # A server that enforces authentication after the setup's requests: the test's keys are
    # then unknown to it, as a wrong or expired key is to S3 (403).
    write_photos(tmp_path / "photos", china, 2, seed=3)
    server, port = _start_server({"INITIAL_NO_AUTH_ACTION_COUNT": "3"})
    try:
        client = boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}", aws_access_key_id="testing",
                              aws_secret_access_key="testing", region_name="us-east-1")
        client.create_bucket(Bucket="locked")
        for path in sorted((tmp_path / "photos").iterdir()):
            client.upload_file(str(path), "locked", f"p/{path.name}")
        env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
               "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
        done = subprocess.run([sys.executable, "-m", "datasetequity.cli", "analyze", "s3://locked/p", "--out", str(tmp_path / "r"),
                               *FAST], capture_output=True, text=True, env={**os.environ, **env}, timeout=300)
    finally:
        server.terminate()
        server.wait()
    assert done.returncode == 2, done.stderr
    assert "access denied" in done.stderr and "s3://locked/p" in done.stderr


@pytest.mark.subprocess
def test_network_cut_mid_run_stops_keeps_the_work_and_resumes_to_the_same_bank(s3, tmp_path):
    reference = tmp_path / "reference"
    assert main(["analyze", "s3://photos/photos", "--out", str(reference), *FAST]) == 0
    out = tmp_path / "cut"
    process = subprocess.Popen([sys.executable, "-m", "datasetequity.cli", "analyze", "s3://photos/photos", "--out", str(out), *FAST],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None and len(list(out.glob("store/*/shard-*.parquet"))) < 2:
        time.sleep(0.01)
    s3["proxy"].cut()
    try:
        _, stderr = process.communicate(timeout=300)
    finally:
        s3["proxy"].restore()
    assert process.returncode == 3, stderr
    assert "run the same command again to resume" in stderr
    kept = len(list(out.glob("store/*/shard-*.parquet")))
    assert kept >= 2  # what was embedded before the cut is on disk
    assert main(["analyze", "s3://photos/photos", "--out", str(out), *FAST]) == 0
    pd.testing.assert_frame_equal(LikelihoodBank.load(out).to_pandas(), LikelihoodBank.load(reference).to_pandas())


def test_the_ray_engine_reads_s3_too(s3, tmp_path):
    pytest.importorskip("ray", reason="the Ray engine needs the 'ray' extra")
    local, ray_run = tmp_path / "local", tmp_path / "ray"
    assert main(["analyze", "s3://photos/photos/day", "--out", str(local), *FAST]) == 0
    assert main(["analyze", "s3://photos/photos/day", "--out", str(ray_run), "--engine", "ray", "--ray-actors", "1", *FAST]) == 0
    # Batches of another size give embeddings equal to float round-off (1e-5), not to the bit.
    pd.testing.assert_frame_equal(LikelihoodBank.load(ray_run).to_pandas(), LikelihoodBank.load(local).to_pandas(),
                                  check_exact=False, rtol=1e-3, atol=1e-3)
