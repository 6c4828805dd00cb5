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


@pytest.fixture(scope="session")
def china() -> np.ndarray:
    return load_sample_image("china.jpg")


@pytest.fixture(scope="session")
def flower() -> np.ndarray:
    return load_sample_image("flower.jpg")


@pytest.fixture(scope="session")
def photos(china, flower):
    """The two bundled photos the dataset fakes are cut from."""
    return [china, flower]


@pytest.fixture(scope="session")
def sample_folder(tmp_path_factory):
    """The bundled demo sample: 30 day temple crops, 12 flower crops, 3 night crops."""
    return make_sample_folder(tmp_path_factory.mktemp("sample"))


@pytest.fixture(scope="session")
def analyzed(sample_folder, tmp_path_factory):
    """One ``analyze`` run over the sample, shared by tests that only read its outputs."""
    from datasetequity import analyze

    out = tmp_path_factory.mktemp("run")
    result = analyze(sample_folder, out, progress=False, seed=0)
    return result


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
