"""Shared fixtures: tiny folders of real photos (scikit-learn's bundled images)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest
from PIL import Image
from sklearn.datasets import load_sample_image

from datasetequity.demo import make_sample_folder

# The exported ONNX graphs of this session (the default runtime exports on first use): shared by
# every test and the processes they start, never the user's ~/.cache.
if "DATASETEQUITY_CACHE" not in os.environ:
    os.environ["DATASETEQUITY_CACHE"] = tempfile.mkdtemp(prefix="datasetequity-cache-")
    atexit.register(shutil.rmtree, os.environ["DATASETEQUITY_CACHE"], True)


# fast_hdbscan's numba functions compile when first imported and called (about a minute on one
# core in a fresh environment) and cache what they compiled. The controller compiles them once, in
# a process of its own started before pytest-xdist starts its workers; the workers run their tests
# meanwhile, and one about to cluster with HDBSCAN waits for that compile instead of compiling too
# (a fresh clone's suite spent 95 and 145 s in two tests whose workers compiled at the same time;
# compiling before the workers started kept a core idle for most of a minute).
_WARM_HDBSCAN = ("import sys, numpy as np\ntry:\n    from datasetequity.clustering import cluster_points\n"
                 "    cluster_points(np.random.default_rng(0).normal(size=(600, 3)), method='hdbscan', hdbscan_backend='fast_hdbscan')\n"
                 "finally:\n    open(sys.argv[1], 'w').close()\n")
_WARM_DONE = "DATASETEQUITY_TEST_HDBSCAN_COMPILED"
_warming = []


def pytest_configure(config):
    import importlib.util
    import subprocess
    import sys

    if hasattr(config, "workerinput"):
        _wait_for_the_compile_before_hdbscan()
        return
    if importlib.util.find_spec("fast_hdbscan") is None:
        return  # nothing to compile
    done = os.path.join(tempfile.mkdtemp(prefix="datasetequity-warm-"), "compiled")
    os.environ[_WARM_DONE] = done  # the workers inherit it
    _warming.append(subprocess.Popen([sys.executable, "-c", _WARM_HDBSCAN, done], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL))
    _wait_for_the_compile_before_hdbscan()  # without workers this process runs the tests


def pytest_unconfigure(config):
    for process in _warming:
        process.wait(timeout=900)


def _wait_for_the_compile_before_hdbscan() -> None:
    import time

    import datasetequity.clustering as clustering

    done, compute = os.environ.get(_WARM_DONE), clustering._hdbscan_labels
    if not done:
        return

    def after_the_compile(*args, **kwargs):
        deadline = time.monotonic() + 900
        while not os.path.exists(done) and time.monotonic() < deadline:
            time.sleep(0.2)
        return compute(*args, **kwargs)

    clustering._hdbscan_labels = after_the_compile


# Shared fixtures are never changed by a test: the photos are read-only arrays (an in-place
# change raises), and the shared folders are compared with their digest when the session ends.
def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _tree_digest(folder) -> dict:
    """Each file's (or folder's) relative name and BLAKE2b of its bytes."""
    import hashlib

    return {str(path.relative_to(folder)): hashlib.blake2b(path.read_bytes() if path.is_file() else b"", digest_size=16).hexdigest()
            for path in sorted(folder.rglob("*"))}


def _unchanged(folder, before: dict, what: str) -> None:
    after = _tree_digest(folder)
    changed = sorted(name for name in before.keys() | after.keys() if before.get(name) != after.get(name))
    assert not changed, f"a test changed {what} ({folder}): {changed[:5]}; copy it first (shutil.copytree)"


@pytest.fixture(scope="session")
def china() -> np.ndarray:
    return _read_only(load_sample_image("china.jpg"))


@pytest.fixture(scope="session")
def flower() -> np.ndarray:
    return _read_only(load_sample_image("flower.jpg"))


@pytest.fixture(scope="session")
def photos(china, flower):
    """The two bundled photos the dataset fakes are cut from."""
    return [china, flower]


@pytest.fixture(scope="session")
def sample_folder(tmp_path_factory):
    """The bundled demo sample: 30 day temple crops, 12 flower crops, 3 night crops."""
    folder = make_sample_folder(tmp_path_factory.mktemp("sample"))
    before = _tree_digest(folder)
    yield folder
    _unchanged(folder, before, "the shared sample folder")


@pytest.fixture(scope="session")
def analyzed(sample_folder, tmp_path_factory):
    """One ``analyze`` run over the sample, shared by tests that only read its outputs."""
    from datasetequity import analyze

    out = tmp_path_factory.mktemp("run")
    result = analyze(sample_folder, out, progress=False, seed=0)
    before = _tree_digest(out)
    yield result
    _unchanged(out, before, "the shared analyze run")


def write_photos(folder, image: np.ndarray, count: int, size=(160, 120), seed=0, fmt="jpg"):
    """Write ``count`` random crops of ``image`` into ``folder``; return their paths."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    h, w = image.shape[:2]
    paths = []
    for k in range(count):
        top, left = rng.integers(0, h // 3), rng.integers(0, w // 3)
        crop = Image.fromarray(image[top : top + 2 * h // 3, left : left + 2 * w // 3]).resize(size)
        path = folder / f"img_{k:03d}.{fmt}"
        crop.save(path)
        paths.append(path)
    return paths
