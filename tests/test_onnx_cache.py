"""The ONNX graph cache is keyed and verified by what the graph was exported from: a foreign,
edited or truncated graph is exported again (with a warning), never used, and a cache that
cannot be written is one line naming its folder."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from datasetequity.cli import main
from datasetequity.embedding import onnx_runtime
from datasetequity.embedding.efficientnet_lite import EfficientNetLite0


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(onnx_runtime, "_SESSIONS", {})  # this process's open sessions: none yet
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def other_weights(tmp_path_factory):
    """A state dict of EfficientNet-Lite0 with every weight scaled: another network's graph."""
    import torch

    network = EfficientNetLite0(runtime="torch").network
    state = {k: (v * 1.5 if v.is_floating_point() else v) for k, v in network.state_dict().items()}
    path = tmp_path_factory.mktemp("weights") / "other.pt"
    torch.save(state, path)
    return path


def _batch(china, flower):
    model = EfficientNetLite0()
    return np.stack([model.preprocess(Image.fromarray(a)) for a in (china, flower)])


def test_a_graph_of_other_weights_under_the_caches_name_is_exported_again(cache, other_weights, china, flower, monkeypatch):
    batch = _batch(china, flower)
    expected = EfficientNetLite0(runtime="torch").embed(batch)
    mine = EfficientNetLite0()
    path = onnx_runtime.graph_path(mine)
    other = EfficientNetLite0(checkpoint=other_weights)
    other.embed(batch)  # its graph is exported and cached under its own name
    foreign = onnx_runtime.graph_path(other)
    assert foreign != path and foreign.is_file()
    record = json.loads(foreign.with_suffix(".json").read_text())
    assert record["inputs"]["weights_blake2b"] and record["inputs"]["exporter"].startswith("torch ")
    for with_its_record in (False, True):
        monkeypatch.setattr(onnx_runtime, "_SESSIONS", {})
        shutil.copy(foreign, path)
        if with_its_record:
            shutil.copy(foreign.with_suffix(".json"), path.with_suffix(".json"))
        with pytest.warns(UserWarning, match=r"cached ONNX graph .* is not efficientnet-lite0's: .*exporting it again"):
            got = EfficientNetLite0().embed(batch)
        np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4)  # was the other network's: up to 0.70 in likelihood
    monkeypatch.setattr(onnx_runtime, "_SESSIONS", {})
    with _no_warnings():
        np.testing.assert_allclose(EfficientNetLite0().embed(batch), expected, rtol=1e-3, atol=1e-4)  # verified, reused


def test_a_truncated_or_unrecorded_graph_is_exported_again_not_a_traceback(cache, china, flower, monkeypatch):
    batch = _batch(china, flower)
    first = EfficientNetLite0().embed(batch)
    path = onnx_runtime.graph_path(EfficientNetLite0())
    for damage, why in ((lambda: path.write_bytes(path.read_bytes()[: path.stat().st_size // 2]), "changed or truncated"),
                        (lambda: path.with_suffix(".json").write_text("{not json"), "cannot be read"),
                        (lambda: path.with_suffix(".json").unlink(), "has no record")):
        damage()
        monkeypatch.setattr(onnx_runtime, "_SESSIONS", {})
        with pytest.warns(UserWarning, match=why):
            np.testing.assert_array_equal(EfficientNetLite0().embed(batch), first)


@pytest.mark.parametrize("shape", ["file", "read-only"])
def test_a_cache_that_cannot_be_written_is_named_with_exit_3(sample_folder, tmp_path, monkeypatch, capsys, shape):
    cache = tmp_path / "cache"
    if shape == "file":
        cache.write_text("not a folder")
    else:
        import os

        cache.mkdir()
        real = os.replace

        def refuse(source, target, *args, **kwargs):  # root ignores permissions; the cache's rename fails as for a user
            if str(target).startswith(str(cache)):
                raise PermissionError(13, "Permission denied", str(target))
            return real(source, target, *args, **kwargs)

        monkeypatch.setattr(os, "replace", refuse)
    monkeypatch.setenv("DATASETEQUITY_CACHE", str(cache))
    monkeypatch.setattr(onnx_runtime, "_SESSIONS", {})
    rc = main(["analyze", str(sample_folder / "night"), "--out", str(tmp_path / "run"), "--quiet", "--no-report"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert f"cannot write the ONNX graph cache {cache}" in err and "DATASETEQUITY_CACHE" in err
    assert "--out" not in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


class _no_warnings:
    def __enter__(self):
        import warnings

        self._catch = warnings.catch_warnings(record=True)
        self.caught = self._catch.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._catch.__exit__(*exc)
        assert not [w for w in self.caught if issubclass(w.category, UserWarning)], [str(w.message) for w in self.caught]
