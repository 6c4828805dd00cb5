import numpy as np
import pytest
import torch
from PIL import Image
from sklearn.datasets import load_sample_image

from datasetequity.embedding import EfficientNetLite0, Preprocess, available_embeddings, create_embedding
from datasetequity.decode import decode_image


@pytest.fixture(scope="module")
def backend():
    return EfficientNetLite0()


def test_daisy(backend):
    """The backend's own ImageNet head puts scikit-learn's flower.jpg in class 985 (daisy)."""
    image = Image.fromarray(load_sample_image("flower.jpg"))
    for resize in ("squash", "center-crop"):
        x = Preprocess(resize=resize)(image)[None]
        logits = backend.classify(torch.from_numpy(x))
        assert int(np.argmax(logits[0])) == 985


def test_features_shape_and_determinism(backend, china, flower):
    batch = np.stack([backend.preprocess(Image.fromarray(a)) for a in (china, flower)])
    first, second = backend.embed(batch), backend.embed(torch.from_numpy(batch))
    assert first.shape == (2, 1280) and first.dtype == np.float32
    np.testing.assert_array_equal(first, second)
    assert (first >= 0).all()  # ReLU6 before pooling
    # One at a time equals batched.
    single = backend.embed(batch[:1])
    np.testing.assert_allclose(single[0], first[0], rtol=1e-4, atol=1e-5)


def test_features_are_the_heads_input(backend, flower):
    x = torch.from_numpy(backend.preprocess(Image.fromarray(flower))[None])
    features = backend.embed(x)
    logits = features @ backend.network._fc.weight.detach().numpy().T + backend.network._fc.bias.detach().numpy()
    np.testing.assert_allclose(logits, backend.classify(x), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("size", [(1600, 900), (1280, 720)])
@pytest.mark.parametrize("photo", ["china.jpg", "flower.jpg"])
def test_draft_decoding_matches_full_decoding(backend, photo, size):
    """The fast JPEG path (DCT-domain downscaling) gives embeddings with cosine >= 0.999."""
    import io

    big = Image.fromarray(load_sample_image(photo)).resize(size, Image.BICUBIC)
    buffer = io.BytesIO()
    big.save(buffer, "JPEG", quality=92)
    data = buffer.getvalue()
    draft = backend.preprocess.draft_size(*size)
    assert decode_image(data, draft_size=draft).size == (size[0] // 2, size[1] // 2)  # it does decode smaller
    full = backend.preprocess(decode_image(data))
    fast = backend.preprocess(decode_image(data, draft_size=draft))
    a, b = backend.embed(np.stack([full, fast]))
    assert float(a @ b / np.linalg.norm(a) / np.linalg.norm(b)) >= 0.999


def test_model_id_changes_with_preprocessing():
    a = EfficientNetLite0().model_id
    assert a == EfficientNetLite0().model_id and a.startswith("efficientnet-lite0-")
    assert EfficientNetLite0(preprocess=Preprocess(resize="center-crop")).model_id != a


def test_weights_load_without_pickle(backend):
    # The checkpoint loads with weights_only=True (a plain state dict of tensors).
    from datasetequity.embedding import efficientnet_lite0_weights

    state = torch.load(efficientnet_lite0_weights(), weights_only=True)
    assert state["_fc.weight"].shape == (1000, 1280)


def test_registry():
    assert "efficientnet-lite0" in available_embeddings()
    with pytest.raises(ValueError, match=r"unknown embedding model 'resnet9000'; expected one of \[.*'efficientnet-lite0'"):
        create_embedding("resnet9000")


def test_bad_preprocess():
    with pytest.raises(ValueError, match="resize must be one of"):
        Preprocess(resize="stretch")
    with pytest.raises(ValueError, match="input size must be an integer >= 8"):
        Preprocess(size=4)


def test_onnx_runtime_matches_torch(backend, china, flower, tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime", reason="the ONNX runtime needs the 'onnx' extra")
    pytest.importorskip("onnx", reason="exporting needs the 'onnx' extra")
    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path))
    fast = EfficientNetLite0(runtime="onnx")
    assert fast.model_id != backend.model_id  # never mixed with torch embeddings in a store
    batch = np.stack([fast.preprocess(Image.fromarray(a)) for a in (china, flower, china[:, ::-1])])
    a, b = backend.embed(batch), fast.embed(batch)
    cosine = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert b.shape == (3, 1280) and cosine.min() >= 0.999
    assert len(list(tmp_path.glob("*.onnx"))) == 1
    again = EfficientNetLite0(runtime="onnx").embed(batch[:1])  # reuses the cached export
    np.testing.assert_allclose(again[0], b[0], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="runtime must be"):
        EfficientNetLite0(runtime="tensorrt")
