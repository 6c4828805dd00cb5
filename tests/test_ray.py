"""The Ray engine against the local one, on a local Ray instance with 2 CPUs."""

import shutil

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the Ray engine needs the 'ray' extra: pip install 'datasetequity[ray]'")

from datasetequity import LikelihoodBank, analyze  # noqa: E402
from datasetequity.cli import main  # noqa: E402
from datasetequity.store import EmbeddingStore  # noqa: E402


@pytest.fixture(scope="module")
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield
    ray.shutdown()


def _store(out):
    folder = next((out / "store").glob("efficientnet-lite0-*"))
    import json

    meta = json.loads((folder / "store.json").read_text())
    return EmbeddingStore(out / "store", meta["model_id"], meta["dim"])


def test_ray_engine_matches_local_and_resumes(ray_local, sample_folder, analyzed, tmp_path):
    folder = tmp_path / "data"
    shutil.copytree(sample_folder, folder)
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    out = tmp_path / "ray"
    result = analyze(folder, out, engine="ray", ray_actors=1, batch_size=8, progress=False, shard_size=16)
    assert result.embedded == 45 and [e[0] for e in result.errors] == ["broken"]
    local, remote = _store(analyzed.out), _store(out)
    fingerprints = [fp for fps in LikelihoodBank.load(analyzed.out).to_pandas()["fingerprint"] for fp in fps]
    # The actor runs torch on its own thread count, so sums are taken in another order: seen here,
    # one value in 57,600 off by 2e-6 (2e-5 relative) on one machine, none on another.
    np.testing.assert_allclose(remote.get(fingerprints), local.get(fingerprints), rtol=1e-4, atol=1e-5)
    assert len(remote.shards()) == 3  # 16 + 16 + 13: the same shard layout as a local run
    # A rerun embeds nothing, like the local engine; a grown folder embeds only what is new.
    again = analyze(folder, out, engine="ray", progress=False)
    assert again.embedded == 0
    shutil.copy(sample_folder / "night" / "temple_night_00.jpg", folder / "copy_of_night.jpg")
    (folder / "new.jpg").write_bytes((sample_folder / "flower" / "flower_00.jpg").read_bytes()[::-1])  # garbage, recorded
    grown = analyze(folder, out, engine="ray", progress=False)
    assert grown.embedded == 0 and len(grown.bank) == 46  # the copy's content is stored already


def test_ray_cli_flag(ray_local, sample_folder, tmp_path):
    assert main(["embed", str(sample_folder / "night"), "--out", str(tmp_path / "e"), "--engine", "ray", "--ray-actors", "1", "--quiet"]) == 0
    assert len(_store(tmp_path / "e")) == 3


def test_interrupted_ray_run_keeps_its_shards_and_resumes(ray_local, sample_folder, tmp_path):
    import os
    import signal
    import threading
    import time

    out = tmp_path / "interrupted"

    def interrupt_after_first_shard():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(out.glob("store/*/shard-*.parquet")):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # what Ctrl-C does; the engine stops after the batch in hand

    threading.Thread(target=interrupt_after_first_shard, daemon=True).start()
    first = analyze(sample_folder, out, engine="ray", ray_actors=1, batch_size=4, shard_size=4, progress=False)
    assert first.interrupted and first.bank is None
    kept = len(_store(out))
    assert 4 <= kept < 45
    resumed = analyze(sample_folder, out, engine="ray", ray_actors=1, batch_size=4, shard_size=4, progress=False)
    assert resumed.embedded == 45 - kept and len(resumed.bank) == 45


@pytest.mark.parametrize("runtime, precision", [("torch", "fp32"), ("onnx", "fp32"), ("torch", "fp16")])
def test_model_actors_rebuild_the_drivers_model_id(runtime, precision):
    # An actor rebuilds the backend from these options; a different model id would put one
    # runtime's embeddings into the other's store.
    from datasetequity.embedding import EfficientNetLite0, Preprocess, create_embedding
    from datasetequity.engines.ray import actor_options

    backend = EfficientNetLite0(runtime=runtime, precision=precision, preprocess=Preprocess(size=160))
    options = actor_options(backend, gpu=False)
    assert actor_options(backend, gpu=True)["precision"] == precision  # an actor on a GPU must not pick its own
    assert create_embedding(backend.name, **options).model_id == backend.model_id
