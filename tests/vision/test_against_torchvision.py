"""Run only in the second environment (torch 2.14 + torchvision 0.29, timm, open_clip), made by
``.ci/vision-env``: our plain-PyTorch ResNet-101 against torchvision's, and every optional
backend's real loading code end to end, on random weights saved to local checkpoint files.
Nothing is downloaded."""

import numpy as np
import pytest
import torch
from PIL import Image

torchvision = pytest.importorskip("torchvision", reason="the second environment (.ci/vision-env) has torchvision")


def _photos():
    from skimage import data
    from sklearn.datasets import load_sample_image

    images = [load_sample_image("china.jpg"), load_sample_image("flower.jpg"), data.astronaut(), data.coffee()]
    return [Image.fromarray(np.asarray(a)[..., :3]) for a in images]


@pytest.mark.parametrize("preset", ["imagenet", "authors"])
def test_plain_resnet101_equals_torchvisions(tmp_path, preset):
    from datasetequity.embedding.resnet import ResNet101

    torch.manual_seed(0)
    reference = torchvision.models.resnet101(weights=None).eval()
    # Random weights with non-trivial BatchNorm statistics, so every parameter matters.
    with torch.no_grad():
        for module in reference.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.1, 0.1)
                module.running_var.uniform_(0.5, 1.5)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.1, 0.1)
    torch.save(reference.state_dict(), tmp_path / "resnet101.pth")
    ours = ResNet101(checkpoint=tmp_path / "resnet101.pth", preset=preset, runtime="torch")  # the network itself
    batch = np.stack([ours.preprocess(im) for im in _photos()])
    features = ours.embed(batch)
    reference.fc = torch.nn.Identity()
    with torch.no_grad():
        expected = reference(torch.from_numpy(batch)).numpy()
    assert features.shape == (4, 2048)
    np.testing.assert_allclose(features, expected, rtol=1e-5, atol=1e-5 * float(np.abs(expected).max()))


def _timm_checkpoint(name, path):
    import timm

    torch.manual_seed(0)
    model = timm.create_model(name, pretrained=False, num_classes=0)
    torch.save(model.state_dict(), path)
    return path


def _clip_checkpoint(architecture, path):
    import open_clip

    torch.manual_seed(0)
    model = open_clip.create_model(architecture, pretrained=None)
    torch.save(model.state_dict(), path)
    return path


def _reference_features(model, checkpoint, batch):
    batch = torch.from_numpy(np.asarray(batch))
    with torch.no_grad():
        if model.startswith(("clip", "open_clip")):
            import open_clip

            net = open_clip.create_model("ViT-B-32" if model == "clip-vit-b32" else model.split(":")[1], pretrained=None).eval()
            net.load_state_dict(torch.load(checkpoint, weights_only=True))
            return torch.nn.functional.normalize(net.encode_image(batch), dim=-1)[0].numpy()
        import timm

        name = "vit_small_patch14_dinov2.lvd142m" if model == "dinov2-small" else model.split(":")[1]
        net = timm.create_model(name, pretrained=False, num_classes=0).eval()
        net.load_state_dict(torch.load(checkpoint, weights_only=True))
        return net(batch)[0].numpy()


# The optional backends, each with a maker of a random local checkpoint for it.
OPTIONAL_BACKENDS = [
    ("clip-vit-b32", lambda p: _clip_checkpoint("ViT-B-32", p)),
    ("open_clip:RN50", lambda p: _clip_checkpoint("RN50", p)),
    ("timm:resnet18", lambda p: _timm_checkpoint("resnet18", p)),
    ("dinov2-small", lambda p: _timm_checkpoint("vit_small_patch14_dinov2.lvd142m", p)),
]


@pytest.mark.parametrize("model, make", OPTIONAL_BACKENDS)
def test_optional_backend_analyze_and_score_end_to_end(model, make, sample_folder, tmp_path):
    from datasetequity import LikelihoodBank
    from datasetequity.cli import main
    from datasetequity.score import score

    checkpoint = make(tmp_path / "weights.pth")
    out = tmp_path / "run"
    assert main(["analyze", str(sample_folder / "night"), "--out", str(out), "--model", model, "--checkpoint", str(checkpoint),
                 "--projection", "pca", "--quiet", "--no-report"]) == 0
    bank = LikelihoodBank.load(out)
    assert len(bank) == 3 and bank.meta["model"]["embed"]["model"] == model
    assert bank.meta["model"]["checkpoint"]["blake2b"]
    assert bank.meta["model"]["embed"]["runtime"] == ("onnx" if model == "clip-vit-b32" else "torch")  # the defaults
    # The checkpoint's weights are the ones that ran: the backend's own features equal the
    # library's model loaded from the same file.
    from datasetequity.embed_config import EmbedConfig

    backend = EmbedConfig(model=model, checkpoint=str(checkpoint), runtime="torch").create_backend()  # the weights themselves
    image = Image.open(next((sample_folder / "night").glob("*.jpg"))).convert("RGB")
    ours = backend.embed(backend.preprocess(image)[None])[0]
    reference = _reference_features(model, checkpoint, backend.preprocess(image)[None])
    np.testing.assert_allclose(ours, reference, rtol=1e-4, atol=1e-5)
    table = score(out, sample_folder / "night", progress=False)
    assert (table["nn_distance"] < 1e-3).all()


@pytest.mark.parametrize("model, make", OPTIONAL_BACKENDS)
def test_every_torch_backend_on_onnx_runtime_gives_the_eager_embeddings(model, make, tmp_path, monkeypatch):
    """--runtime onnx for the optional backends: per real photo, cosine >= 0.9999 against eager PyTorch."""
    from datasetequity.embed_config import EmbedConfig
    from datasetequity.embedding.agreement import cosines

    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path / "cache"))
    checkpoint = str(make(tmp_path / "weights.pth"))
    fast = EmbedConfig(model=model, checkpoint=checkpoint, runtime="onnx").create_backend()
    eager = EmbedConfig(model=model, checkpoint=checkpoint, runtime="torch").create_backend()
    batch = np.stack([eager.preprocess(im) for im in _photos()])
    assert fast.model_id != eager.model_id
    assert cosines(eager.embed(batch), fast.embed(batch)).min() >= 0.9999
