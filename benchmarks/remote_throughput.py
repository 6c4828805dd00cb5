"""Embedding throughput: WebDataset shards on a local S3 server against the same images in a folder.

10,000 JPEGs (crops of scikit-learn's and scikit-image's bundled photos, 320x240) are written once
to a local folder and as WebDataset shards (1,000 images each), and the shards are uploaded to
moto's S3 server on 127.0.0.1 (the server runs on the same 2 cores, as a local MinIO would).
Each run is ``datasetequity embed SOURCE --out FRESH_DIR`` in a fresh process, timed from start to
exit (listing, fingerprints, model load, decoding, inference, store); the two sources alternate,
and the summary is the median of --runs runs of each.

    python benchmarks/remote_throughput.py [--images 10000] [--runs 2]

Needs the dev extra (moto[server], s3fs, boto3). Writes benchmarks/results/remote_throughput.md/.json.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, markdown_table, write_results  # noqa: E402


def _photos():
    from skimage import data
    from sklearn.datasets import load_sample_images

    return list(load_sample_images().images) + [data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]


def make_images(folder: Path, shards: Path, n: int, per_shard: int = 1000, seed: int = 0) -> None:
    from PIL import Image

    rng = np.random.default_rng(seed)
    photos = _photos()
    folder.mkdir(parents=True)
    shards.mkdir(parents=True)
    tar = None
    for k in range(n):
        if k % per_shard == 0:
            if tar is not None:
                tar.close()
            tar = tarfile.open(shards / f"train-{k // per_shard:06d}.tar", "w")
        photo = photos[k % len(photos)]
        h, w = photo.shape[:2]
        ch, cw = int(h * rng.uniform(0.4, 0.8)), int(w * rng.uniform(0.4, 0.8))
        top, left = rng.integers(0, h - ch), rng.integers(0, w - cw)
        buffer = io.BytesIO()
        Image.fromarray(photo[top:top + ch, left:left + cw]).resize((320, 240)).save(buffer, "JPEG", quality=85)
        data = buffer.getvalue()
        key = f"{k:06d}"
        (folder / f"{key}.jpg").write_bytes(data)
        info = tarfile.TarInfo(f"{key}.jpg")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    tar.close()


def start_s3(shards: Path) -> tuple[subprocess.Popen, int]:
    import boto3

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-c", "from moto.server import main; main()", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(300):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.1)
    client = boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}", aws_access_key_id="testing",
                          aws_secret_access_key="testing", region_name="us-east-1")
    client.create_bucket(Bucket="bench")
    for shard in sorted(shards.glob("*.tar")):
        client.upload_file(str(shard), "bench", f"shards/{shard.name}")
    return server, port


def run_embed(source: list[str], out: Path, env: dict) -> float:
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "datasetequity.cli", "embed", *source, "--out", str(out), "--quiet"],
                          capture_output=True, text=True, env=env, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(source)} failed: {done.stderr[-2000:]}")
    return seconds


def write(runs: list[dict], sources, args, shards: int) -> None:
    done = [name for name in sources if any(r["source"] == name for r in runs)]
    medians = {name: statistics.median(r["images_per_second"] for r in runs if r["source"] == name) for name in done}
    base = medians.get("local folder")
    rows = [[name, sum(r["source"] == name for r in runs), round(statistics.median(r["seconds"] for r in runs if r["source"] == name), 1),
             round(value, 1), f"{value / base:.0%}" if base else "-"] for name, value in medians.items()]
    md = ("# WebDataset on a local S3 server against a local folder\n\n"
          f"Command: `{machine()['command']}`. {args.images:,} JPEGs (320x240), {shards} shards; each run "
          "`datasetequity embed` in a fresh process with a fresh --out (listing, fingerprints, model load, decoding, "
          "EfficientNet-Lite0 on 2 CPU threads, store), the sources alternating; medians over the runs.\n\n"
          + "".join(f"- {note}\n" for note in args.note) + "\n"
          + markdown_table(["source", "runs", "seconds", "images/s", "of the folder's"], rows))
    write_results("remote_throughput", {"machine": machine(), "images": args.images, "shards": shards, "runs": runs,
                                        "notes": args.note}, md)
    print(md, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=10_000)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--note", action="append", default=[])
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="datasetequity-remote-"))
    try:
        make_images(work / "folder", work / "shards", args.images)
        server, port = start_s3(work / "shards")
        shards = len(list((work / "shards").glob("*.tar")))
        env = {**os.environ, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
               "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
        sources = {
            "local folder": [str(work / "folder")],
            "WebDataset on the local S3 server": [f"s3://bench/shards/train-{{000000..{shards - 1:06d}}}.tar", "--dataset", "webdataset"],
        }
        runs = []
        try:
            for r in range(args.runs):
                for name, source in sources.items():
                    seconds = run_embed(source, work / "out", env)
                    runs.append({"source": name, "run": r, "seconds": seconds, "images_per_second": args.images / seconds})
                    print(runs[-1], flush=True)
                write(runs, sources, args, shards)  # after every round: a stopped run keeps what it measured
        finally:
            server.terminate()
            server.wait()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
