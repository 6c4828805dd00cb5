"""Optional backends: run where their package imports, skipped with the reason where it does not.

torchvision, open_clip and timm (which both import torchvision) do not import beside the CPU
torch 2.13.0 this project installs; docs/backends.md gives an environment where they do.
"""

import importlib

import numpy as np
import pytest
from PIL import Image

from datasetequity.embedding import available_embeddings, create_embedding


def _importable(module):
    try:
        importlib.import_module(module)
        return None
    except Exception as error:  # ImportError, or torchvision's RuntimeError beside another torch
        return f"{module} does not import here ({type(error).__name__}: {str(error)[:80]})"


CASES = [
    ("resnet101", {"checkpoint": "random"}, "torchvision.models", 2048),
    ("resnet101", {"checkpoint": "random", "preset": "authors"}, "torchvision.models", 2048),
    ("clip-vit-b32", {"checkpoint": "random"}, "open_clip", 512),
    ("timm:resnet18", {"checkpoint": "random"}, "timm", 512),
    ("dinov2-small", {"checkpoint": "random"}, "timm", 384),
]


@pytest.mark.parametrize("name, options, module, dim", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_backend_shape_determinism_and_batching(name, options, module, dim, china, flower):
    reason = _importable(module)
    if reason:
        pytest.skip(reason)
    backend = create_embedding(name, **options)
    images = [backend.preprocess(Image.fromarray(a)) for a in (china, flower, china[::-1])]
    batch = np.stack(images)
    first, second = backend.embed(batch), backend.embed(batch)
    assert first.shape == (3, dim) and backend.resolve_dim() == dim
    np.testing.assert_array_equal(first, second)
    np.testing.assert_allclose(backend.embed(batch[:1])[0], first[0], rtol=1e-4, atol=1e-5)


def test_missing_packages_name_the_extra():
    for name, options, module, _ in CASES:
        if _importable(module) is None:
            continue
        backend = create_embedding(name, **options) if module != "timm" else None
        if backend is None:
            with pytest.raises(ImportError, match=r"pip install 'datasetequity\[timm\]'"):
                create_embedding(name, **options)
        else:
            with pytest.raises(ImportError, match=r"pip install 'datasetequity\["):
                backend.network


def test_authors_preset_is_their_preprocessing():
    from datasetequity.embedding.resnet import PRESETS

    authors = PRESETS["authors"]
    assert (authors.size, authors.resize, authors.mean, authors.std) == (384, "squash", (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    x = authors(Image.new("RGB", (1242, 375), (255, 0, 0)))
    assert x.shape == (3, 384, 384) and x[0].min() == pytest.approx(1.0) and x[1].max() == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="preset must be one of"):
        create_embedding("resnet101", preset="tf")


def test_registry_lists_prefixes():
    names = available_embeddings()
    assert {"efficientnet-lite0", "resnet101", "clip-vit-b32", "dinov2-small", "timm:<name>", "open_clip:<name>"} <= set(names)
    with pytest.raises(ValueError, match="unknown embedding model 'vgg'"):
        create_embedding("vgg")


def test_clip_preprocessing_crops_the_short_side():
    from datasetequity.embedding.clip import CLIP_MEAN, OpenCLIP

    backend = OpenCLIP("ViT-B-32", pretrained="random")
    assert backend.preprocess.crop_fraction == 1.0 and backend.preprocess.mean == CLIP_MEAN
    assert backend.preprocess(Image.new("RGB", (640, 480))).shape == (3, 224, 224)
    assert backend.model_id == OpenCLIP("ViT-B-32", pretrained="random").model_id != OpenCLIP("ViT-B-32").model_id
