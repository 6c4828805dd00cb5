import numpy as np
import pytest
import torch
from PIL import Image
from sklearn.datasets import load_sample_image

from datasetequity.embedding import EfficientNetLite0, Preprocess, available_embeddings, create_embedding
from datasetequity.image_decode import decode_image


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


@pytest.mark.parametrize("model, options", [
    ("efficientnet-lite0", {}),
    ("resnet101", {"checkpoint": "random", "preset": "authors"}),  # the paper's backbone at the authors' input
])
def test_onnx_runtime_gives_the_eager_embeddings(model, options, china, flower, tmp_path, monkeypatch):
    """The default CPU runtime: per real photo, cosine >= 0.9999 against eager PyTorch."""
    from datasetequity.embedding import create_embedding
    from datasetequity.embedding.agreement import cosines

    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path))
    fast, eager = create_embedding(model, **options), create_embedding(model, runtime="torch", **options)
    assert fast.runtime == "onnx"  # the default on the CPU
    assert fast.model_id != eager.model_id  # never mixed with eager embeddings in a store
    batch = np.stack([fast.preprocess(Image.fromarray(a)) for a in (china, flower, china[:, ::-1])])
    a, b = eager.embed(batch), fast.embed(batch)
    assert b.shape == a.shape and b.dtype == np.float32
    assert cosines(a, b).min() >= 0.9999
    assert len(list(tmp_path.glob("*.onnx"))) == 1
    again = create_embedding(model, **options).embed(batch[:1], threads=1)  # the cached graph, another thread count
    np.testing.assert_allclose(again[0], b[0], rtol=1e-4, atol=1e-5)


def test_onnx_export_needs_no_onnx_package(china, tmp_path, monkeypatch):
    """The default install has onnxruntime but not onnx; exporting must work without it."""
    import sys

    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path))
    batch = EfficientNetLite0().preprocess(Image.fromarray(china))[None]
    got, expected = EfficientNetLite0().embed(batch), EfficientNetLite0(runtime="torch").embed(batch)
    assert np.dot(got[0], expected[0]) / np.linalg.norm(got[0]) / np.linalg.norm(expected[0]) >= 0.9999
    from torch.onnx._internal.torchscript_exporter import onnx_proto_utils

    assert onnx_proto_utils._add_onnxscript_fn.__name__ == "_add_onnxscript_fn"  # torch's own again afterwards


def test_an_export_that_computes_something_else_is_refused(tmp_path, monkeypatch):
    class Drifting(EfficientNetLite0):
        """Eager PyTorch adds noise the traced graph does not have: the check must see it."""

        def forward_with(self, network, batch):
            import torch

            features = network.features(batch)
            if not torch.jit.is_tracing():
                features = features + torch.randn(features.shape, generator=torch.Generator().manual_seed(1))
            return features

    monkeypatch.setenv("DATASETEQUITY_CACHE", str(tmp_path))
    backend = Drifting(runtime="onnx")
    with pytest.raises(ValueError, match="does not reproduce eager PyTorch.*--runtime torch"):
        backend.embed(np.zeros((1, 3, 224, 224), np.float32))
    assert not list(tmp_path.glob("*.onnx*"))  # nothing half-checked left in the cache


def test_runtime_choices():
    with pytest.raises(ValueError, match="runtime must be one of"):
        EfficientNetLite0(runtime="tensorrt")
    with pytest.raises(ValueError, match="runs on the CPU"):
        EfficientNetLite0(runtime="onnx", device="cuda")
    assert EfficientNetLite0(runtime="torch").model_id != EfficientNetLite0().model_id
    assert "runtime" not in EfficientNetLite0(runtime="torch").config()  # eager ids are what they were before runtimes


@pytest.mark.parametrize("model, options", [
    ("efficientnet-lite0", {}),
    ("resnet101", {"checkpoint": "random", "preset": "authors"}),
])
def test_half_precision_keeps_the_embeddings(model, options, china, flower):
    """What a GPU runs by default, run here on the CPU's float16 autocast: per real photo, cosine
    >= 0.999 against float32, under its own model id."""
    from datasetequity.embedding import create_embedding
    from datasetequity.embedding.agreement import MIN_HALF_COSINE, cosines

    half, full = create_embedding(model, precision="fp16", **options), create_embedding(model, runtime="torch", **options)
    assert (half.runtime, half.precision, full.precision) == ("torch", "fp16", "fp32")  # fp16 picks eager PyTorch
    assert half.model_id != full.model_id and "precision" not in full.config()  # fp32 ids are what they were
    batch = np.stack([half.preprocess(Image.fromarray(a)) for a in (china, flower, china[:, ::-1])])
    a, b = full.embed(batch), half.embed(batch)
    assert b.dtype == np.float32 and cosines(a, b).min() >= MIN_HALF_COSINE
    assert not np.array_equal(a, b)  # it did run in half precision


def test_half_precision_that_drifts_is_refused_or_not_chosen(monkeypatch):
    from datasetequity.embedding import agreement

    monkeypatch.setattr(agreement, "half_precision_agreement", lambda backend: 0.998)
    with pytest.raises(ValueError, match=r"half precision does not reproduce float32.*0\.998000.*--precision fp32"):
        EfficientNetLite0(precision="fp16").embed(np.zeros((1, 3, 224, 224), np.float32))
    # "auto" on CUDA checks before the model id is read, and keeps fp32 where the check fails
    # (the network is not built: the check is patched, so no CUDA device is needed).
    assert EfficientNetLite0(device="cuda").precision == "fp32"
    monkeypatch.setattr(agreement, "half_precision_agreement", lambda backend: 0.9995)
    chosen = EfficientNetLite0(device="cuda")
    assert (chosen.runtime, chosen.precision) == ("torch", "fp16")
    assert chosen.model_id == EfficientNetLite0(precision="fp16").model_id  # the device is not in the id
    assert EfficientNetLite0().precision == "fp32"  # the CPU's default: ONNX Runtime, float32
    with pytest.raises(ValueError, match="precision must be one of"):
        EfficientNetLite0(precision="bf16")
    with pytest.raises(ValueError, match="'fp16' runs on eager PyTorch"):
        EfficientNetLite0(precision="fp16", runtime="onnx")


def test_precision_is_recorded_and_rebuilt():
    from datasetequity import EmbedConfig

    config = EmbedConfig(precision="fp16")
    record = config.record(config.create_backend())
    assert record["embed"]["precision"] == "fp16" and record["precision"] == "fp16"
    rebuilt = EmbedConfig.from_record(record).create_backend()
    assert (rebuilt.precision, rebuilt.model_id) == ("fp16", record["id"])
    earlier = EmbedConfig(runtime="torch").record(EfficientNetLite0(runtime="torch"))
    del earlier["embed"]["precision"]  # what banks written before precisions hold
    assert EmbedConfig.from_record(earlier).precision == "fp32"
    with pytest.raises(ValueError, match="precision.*change"):
        EmbedConfig.from_record(record, precision="fp32")
    with pytest.raises(ValueError, match="'fp16' runs on eager PyTorch"):
        EmbedConfig(precision="fp16", runtime="onnx")


def test_decode_workers_on_a_gpu():
    from datasetequity.engines.local import loader_workers, usable_cores

    assert loader_workers(10, 64, "cuda") == 0  # small inputs: in this process
    assert loader_workers(10_000, 64, "cuda:1") == max(1, usable_cores() - 1)
    assert loader_workers(10_000, 8, "mps") == min(4, usable_cores())


def _tuned_checkpoint(path, scale=1.5):
    from datasetequity.embedding import efficientnet_lite0_weights

    state = torch.load(efficientnet_lite0_weights(), map_location="cpu", weights_only=True)
    state["_conv_head.weight"] = state["_conv_head.weight"] * scale
    torch.save(state, path)
    return path


def test_model_id_covers_the_checkpoints_content(tmp_path):
    from datasetequity.embedding import efficientnet_lite0_weights

    default = EfficientNetLite0().model_id
    tuned = EfficientNetLite0(checkpoint=_tuned_checkpoint(tmp_path / "a.pth")).model_id
    assert tuned != default  # was the same id: the store handed back the bundled model's embeddings
    # Content, not path: a copy shares the id, the same path rewritten does not.
    (tmp_path / "copy.pth").write_bytes((tmp_path / "a.pth").read_bytes())
    assert EfficientNetLite0(checkpoint=tmp_path / "copy.pth").model_id == tuned
    _tuned_checkpoint(tmp_path / "a.pth", scale=2.0)
    assert EfficientNetLite0(checkpoint=tmp_path / "a.pth").model_id not in (tuned, default)
    # The bundled weights named by their path keep the default id.
    assert EfficientNetLite0(checkpoint=efficientnet_lite0_weights()).model_id == default
    assert EfficientNetLite0(runtime="torch").model_id != default
    with pytest.warns(DeprecationWarning, match="checkpoint"):
        assert EfficientNetLite0(weights=tmp_path / "copy.pth").model_id == tuned


def test_a_run_with_another_checkpoint_embeds_again(sample_folder, tmp_path):
    from datasetequity import analyze

    night = sample_folder / "night"
    first = analyze(night, tmp_path / "run", progress=False, projection="none")
    assert first.embedded == 3
    second = analyze(night, tmp_path / "run", progress=False, projection="none", checkpoint=_tuned_checkpoint(tmp_path / "t.pth"))
    assert second.embedded == 3 and second.reused == 0  # was 0 embedded, 3 reused from the other network
    assert second.model_id != first.model_id


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint .*nope.pth' does not exist"):
        EfficientNetLite0(checkpoint=tmp_path / "nope.pth")
    torch.save({"conv.weight": torch.zeros(3)}, tmp_path / "wrong.pth")
    with pytest.raises(ValueError, match=r"wrong.pth does not fit efficientnet-lite0: .*missing key"):
        EfficientNetLite0(checkpoint=tmp_path / "wrong.pth").network
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), tmp_path / "script.pt")
    with pytest.raises(ValueError, match="TorchScript archive"):
        EfficientNetLite0(checkpoint=tmp_path / "script.pt").network


def test_model_id_does_not_change_when_the_network_reveals_its_size():
    from datasetequity.embedding.base import EmbeddingBackend

    class Learns(EmbeddingBackend):
        name = "learns"

        def _build(self):
            self.dim = 7  # as timm and open_clip backends learn it from the model
            return torch.nn.Identity()

        def forward_with(self, network, batch):
            return batch.flatten(1)[:, :7]

    backend = Learns(checkpoint=None)
    before = backend.model_id
    assert backend.resolve_dim() == 7 and backend.model_id == before  # the store and the bank must agree on it


@pytest.mark.subprocess
@pytest.mark.parametrize("before, env, expected", [
    ("", {}, "PASSIVE"),                              # waiting OpenMP threads sleep: two runs at once do not collapse
    ("", {"OMP_WAIT_POLICY": "ACTIVE"}, "ACTIVE"),    # the user's choice is kept
    ("import torch; ", {}, None),                     # torch already read the environment: nothing to change
])
def test_omp_wait_policy_is_passive_unless_chosen(before, env, expected):
    import os
    import subprocess
    import sys

    child_env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"} | env
    code = f"{before}import os, datasetequity.embedding; print(os.environ.get('OMP_WAIT_POLICY'))"
    out = subprocess.run([sys.executable, "-c", code], env=child_env, capture_output=True, text=True, check=True).stdout.split()
    assert out[-1] == str(expected)
