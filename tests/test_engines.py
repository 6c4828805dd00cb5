"""The local engine's CPU path: one decode+inference pipeline thread per core."""

import numpy as np
import pytest
import torch
from PIL import Image

from datasetequity.embed_config import EmbedConfig
from datasetequity.embedding import EfficientNetLite0
from datasetequity.engines import embed_items
from datasetequity.engines.local import local_batches, pipelined_batches
from datasetequity.image_decode import DEFAULT_MAX_PIXELS
from datasetequity.store import EmbeddingStore


@pytest.fixture(scope="module")
def images(tmp_path_factory, china, flower):
    """19 real photo crops (not a multiple of the batch) and two files that are no images."""
    folder = tmp_path_factory.mktemp("engine")
    paths = []
    for k in range(19):
        photo = (china, flower)[k % 2]
        crop = Image.fromarray(photo[k * 7:k * 7 + 300, k * 11:k * 11 + 400])
        paths.append(folder / f"{k:02d}.jpg")
        crop.save(paths[-1], quality=90)
    for name in ("05b.jpg", "12b.png"):
        (folder / name).write_bytes(b"no image")
        paths.append(folder / name)
    return sorted(paths)


def _items(paths):
    return [(p.name, (p, None), f"fp-{p.name}") for p in paths]


@pytest.mark.parametrize("runtime", ["onnx", "torch"])
def test_pipelined_batches_equal_the_loaders_in_order_with_the_bad_files_named(images, runtime):
    backend = EfficientNetLite0(runtime=runtime)
    items = _items(images)
    threads_before = torch.get_num_threads()
    pipelined = list(pipelined_batches(items, backend, 4, DEFAULT_MAX_PIXELS, threads=2))
    assert torch.get_num_threads() == threads_before  # eager PyTorch ran on one thread per pipeline, and is restored
    loader = list(local_batches(items, backend, EmbedConfig(batch_size=4, workers=0, runtime=runtime), DEFAULT_MAX_PIXELS))
    assert [b[0] for b in pipelined] == [b[0] for b in loader]  # the same items, batch by batch, in item order
    indices = [i for b in pipelined for i in b[0]]
    assert indices == sorted(indices) and len(indices) == 19
    bad = [items[i][0] for b in pipelined for i, _ in b[2]]
    assert bad == ["05b.jpg", "12b.png"]
    assert all("not a recognised image format" in reason for b in pipelined for _, reason in b[2])
    np.testing.assert_allclose(np.concatenate([b[1] for b in pipelined]), np.concatenate([b[1] for b in loader]), rtol=1e-4, atol=1e-5)


def test_the_cpu_default_is_pipelined_and_workers_choose_the_loader(images, monkeypatch):
    import datasetequity.engines.local as local

    chosen = []
    monkeypatch.setattr(local, "pipelined_batches", lambda *a: chosen.append("pipelined") or iter(()))
    monkeypatch.setattr(local, "_loader_batches", lambda *a: chosen.append("loader") or iter(()))
    backend = EfficientNetLite0()
    list(local_batches(_items(images), backend, EmbedConfig(), DEFAULT_MAX_PIXELS))
    list(local_batches(_items(images), backend, EmbedConfig(workers=2), DEFAULT_MAX_PIXELS))
    assert chosen == ["pipelined", "loader"]


def test_closing_the_pipeline_stops_it_and_keeps_what_was_stored(images, tmp_path, monkeypatch):
    """An interrupted run: the batch being stored finishes, nothing queued is lost or half-written."""
    import datasetequity.engines as engines

    backend = EfficientNetLite0()
    store = EmbeddingStore(tmp_path, backend.model_id, backend.dim, shard_size=4)
    items = _items(images)
    original = engines.ENGINES["local"]

    def stop_after_two_batches(*args):
        for count, batch in enumerate(original(*args), start=1):
            yield batch
            if count == 2:
                import os
                import signal

                os.kill(os.getpid(), signal.SIGINT)

    engines.register_engine("local", stop_after_two_batches, replace=True)
    try:
        report = embed_items(items, backend, store, EmbedConfig(batch_size=4), max_pixels=DEFAULT_MAX_PIXELS, progress=False)
    finally:
        engines.register_engine("local", original, replace=True)
    assert report.interrupted and 0 < report.embedded < 19
    stored = EmbeddingStore(tmp_path, backend.model_id, backend.dim)
    assert sum(fp in stored for *_, fp in items) == report.embedded
