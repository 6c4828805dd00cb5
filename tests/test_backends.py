"""Backends: ResNet-101 runs everywhere (plain PyTorch); open_clip and timm run where their
package imports, skipped with the reason where it does not.

open_clip and timm (which both import torchvision) do not import beside the CPU torch 2.13.0
this project installs; docs/backends.md gives an environment where they do.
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
    ("resnet101", {"checkpoint": "random"}, "torch", 2048),
    ("resnet101", {"checkpoint": "random", "preset": "authors"}, "torch", 2048),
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
        if _importable(module) is None:  # runs where it imports; nothing to check here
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


def test_resnet101_has_torchvisions_parameter_names_and_refuses_without_a_checkpoint(tmp_path, monkeypatch, china):
    import torch

    from datasetequity.embedding.resnet import HUB_FILES, ResNet101, _build_network

    names = list(_build_network().state_dict())
    assert names[:2] == ["conv1.weight", "bn1.weight"] and "layer3.22.conv3.weight" in names
    assert "layer4.0.downsample.1.running_var" in names and names[-2:] == ["fc.weight", "fc.bias"]
    assert len([n for n in names if n.endswith(".weight")]) == 1 + 1 + 3 * 2 * 33 + 4 * 2 + 1  # conv1, bn1, blocks, downsamples, fc
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    with pytest.raises(FileNotFoundError, match=r"no ResNet-101 checkpoint: pass --checkpoint FILE.*resnet101-63fe2227.pth"):
        ResNet101()
    # A torchvision-style file in the hub cache is found; its content is the model id.
    state = _build_network().state_dict()
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}  # as torchvision's 2017 files
    (tmp_path / "torch" / "hub" / "checkpoints").mkdir(parents=True)
    torch.save(state, tmp_path / "torch" / "hub" / "checkpoints" / HUB_FILES[1])
    found = ResNet101()
    assert found.checkpoint_file().name == HUB_FILES[1]
    same = ResNet101(checkpoint=tmp_path / "torch" / "hub" / "checkpoints" / HUB_FILES[1])
    assert found.model_id == same.model_id != ResNet101(checkpoint="random").model_id
    image = Image.fromarray(china)
    vector = found.embed(found.preprocess(image)[None])
    assert vector.shape == (1, 2048) and np.isfinite(vector).all() and (vector >= 0).all()  # after ReLU and pooling
    # Wrong keys or shapes, and TorchScript, are named.
    torch.save({"conv1.weight": torch.zeros(64, 3, 3, 3)}, tmp_path / "wrong.pth")
    with pytest.raises(ValueError, match=r"wrong.pth does not fit resnet101: .*missing key.*wrong shape"):
        ResNet101(checkpoint=tmp_path / "wrong.pth").network


def test_resnet101_analyze_and_score_in_the_default_install(sample_folder, tmp_path):
    import torch

    from datasetequity.cli import main
    from datasetequity.embedding.resnet import _build_network

    torch.manual_seed(1)
    torch.save(_build_network().state_dict(), tmp_path / "r101.pth")
    out = tmp_path / "r101"
    assert main(["analyze", str(sample_folder / "flower"), "--out", str(out), "--model", "resnet101", "--checkpoint",
                 str(tmp_path / "r101.pth"), "--preset", "authors", "--projection", "pca", "--quiet", "--no-report"]) == 0
    from datasetequity import LikelihoodBank
    from datasetequity.score import score

    bank = LikelihoodBank.load(out)
    assert bank.meta["model"]["model"] == "resnet101" and bank.meta["model"]["dim"] == 2048
    assert bank.meta["model"]["preprocess"]["size"] == 384
    table = score(out, sample_folder / "flower", progress=False)
    assert (table["nn_distance"] < 1e-3).all()
