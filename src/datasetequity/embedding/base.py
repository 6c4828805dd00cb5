"""What an embedding backend provides, and the preprocessing shared by the CNN backends."""

from __future__ import annotations

import abc
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["EmbeddingBackend", "Preprocess", "RESIZE_MODES", "checkpoint_digest"]

RESIZE_MODES = ("squash", "center-crop")
_FILTERS = {"bicubic": "BICUBIC", "bilinear": "BILINEAR"}


@dataclass(frozen=True)
class Preprocess:
    """Image -> normalised CHW float32 array. Picklable, so DataLoader workers can run it.

    Attributes
    ----------
    size : int
        Side of the square network input.
    resize : {"squash", "center-crop"}
        ``"squash"`` resizes the whole frame to ``size x size`` (nothing is cut off; the
        authors resized to a square too). ``"center-crop"`` resizes the short side to
        ``size / crop_fraction`` and crops the centre, the usual ImageNet evaluation.
    mean, std : tuple of 3 floats
        Per-channel normalisation of pixels scaled to [0, 1].
    draft : bool
        Let JPEG decoding downscale in the DCT domain, to no less than 1.5 times the
        resize target: with that margin the embeddings match full decoding (cosine >= 0.999
        in the tests, 0.9996 for a 1600x900 photo), with none they do not (0.987).
    interpolation : {"bicubic", "bilinear"}
        Resampling filter of the resize (antialiased).
    crop_fraction : float
        For ``"center-crop"``: the crop's share of the resized short side (0.875 for the
        ImageNet evaluation, 1.0 for CLIP, which resizes the short side to ``size``).
    """

    size: int = 224
    resize: str = "squash"
    mean: tuple = (0.5, 0.5, 0.5)
    std: tuple = (0.5, 0.5, 0.5)
    draft: bool = True
    interpolation: str = "bicubic"
    crop_fraction: float = 0.875

    def __post_init__(self):
        if self.interpolation not in _FILTERS:
            raise ValueError(f"interpolation must be one of {tuple(_FILTERS)}, got {self.interpolation!r}")
        if self.resize not in RESIZE_MODES:
            raise ValueError(f"resize must be one of {RESIZE_MODES}, got {self.resize!r}")
        if not (isinstance(self.size, int) and self.size >= 8):
            raise ValueError(f"input size must be an integer >= 8, got {self.size!r}")
        if not 0 < self.crop_fraction <= 1:
            raise ValueError(f"crop_fraction must be in (0, 1], got {self.crop_fraction!r}")

    def draft_size(self, width: int, height: int) -> tuple[int, int] | None:
        if not self.draft:
            return None
        if self.resize == "squash":
            return (3 * self.size // 2, 3 * self.size // 2)
        scale = 1.5 * round(self.size / self.crop_fraction) / min(width, height)
        return (max(1, round(width * scale)), max(1, round(height * scale)))

    def __call__(self, image) -> np.ndarray:
        from PIL import Image

        resample = getattr(Image, _FILTERS[self.interpolation])
        if self.resize == "squash":
            image = image.resize((self.size, self.size), resample)
        else:
            short = round(self.size / self.crop_fraction)
            w, h = image.size
            scale = short / min(w, h)
            image = image.resize((max(self.size, round(w * scale)), max(self.size, round(h * scale))), resample)
            w, h = image.size
            left, top = (w - self.size) // 2, (h - self.size) // 2
            image = image.crop((left, top, left + self.size, top + self.size))
        array = np.asarray(image, dtype=np.float32) * (1.0 / 255.0)
        array = (array - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)
        return np.ascontiguousarray(array.transpose(2, 0, 1))


_DIGESTS: dict[tuple, str] = {}


def checkpoint_digest(path) -> str:
    """BLAKE2b-128 of a checkpoint file's bytes: what a model id records of its weights.

    The content, not the path: two paths to one file share stored embeddings, and a file
    overwritten in place gets a new id. Memoised per (path, size, mtime, inode) within a
    process only, so a long-lived process rehashes a file that changed.
    """
    import os

    path = Path(path)
    try:
        stat = path.stat()
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist") from None
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} is not a file")
    key = (os.path.abspath(path), stat.st_size, stat.st_mtime_ns, stat.st_ino)
    if key not in _DIGESTS:
        from .._io import file_blake2b

        _DIGESTS[key] = file_blake2b(path)
    return _DIGESTS[key]


class EmbeddingBackend(abc.ABC):
    """A pretrained network that maps preprocessed images to fixed-size vectors.

    Subclasses set ``name`` and ``dim``, build the network lazily in ``_build`` (so a run
    that finds every embedding stored never loads weights) and implement ``_forward``.
    ``checkpoint`` is a file of network weights, or one of the subclass's
    ``checkpoint_tags`` (``"imagenet"``, ``"random"``, ...); a file's content is part of
    the model id (:meth:`config`).

    ``runtime`` is ``"torch"`` (eager PyTorch) or ``"onnx"`` (the same network exported to ONNX
    and run by ONNX Runtime on the CPU, :mod:`.onnx_runtime`); ``"auto"`` picks ONNX on the CPU
    for backends whose ONNX embeddings are tested equal to eager ones on real photos
    (``onnx_by_default``), else torch. ONNX has its own model id, so the two never mix in a store.

    ``precision`` is ``"fp32"`` or ``"fp16"`` (eager PyTorch under float16 autocast, allowed only
    where it reproduces fp32 on a probe batch: cosine >= 0.999 per image, else refused);
    ``"auto"`` is fp16 on CUDA where that check passes, else fp32. fp16 has its own model id.
    """

    name = "backend"
    dim = 0
    checkpoint_tags: tuple = ()
    default_checkpoint = None
    runtimes = ("torch", "onnx")
    precisions = ("fp32", "fp16")
    # True where tests check ONNX Runtime against eager PyTorch on real photos (cosine >= 0.9999).
    onnx_by_default = False

    def __init__(self, *, preprocess: Preprocess | None = None, device: str = "cpu", checkpoint=None, weights=None,
                 runtime: str = "auto", precision: str = "auto"):
        if weights is not None:
            import warnings

            warnings.warn("the 'weights' argument of embedding backends is now 'checkpoint'; 'weights' will be removed "
                          "in the next release", DeprecationWarning, stacklevel=3)
            if checkpoint is None:
                checkpoint = weights
        self.preprocess = preprocess or Preprocess()
        self.device = device
        # The size as known before the network is built: the model id must not change when a
        # backend that learns its size from the network (timm, open_clip) builds it.
        self._id_dim = self.dim or None
        self.checkpoint = self.default_checkpoint if checkpoint is None else checkpoint
        if self.checkpoint is not None and not self.checkpoint_file() and not self._is_tag(str(self.checkpoint)):
            expected = f" or one of {list(self.checkpoint_tags)}" if self.checkpoint_tags else ""
            raise FileNotFoundError(f"checkpoint {str(self.checkpoint)!r} does not exist; expected a file of weights{expected}")
        if precision not in ("auto", *self.precisions):
            raise ValueError(f"precision must be one of {['auto', *self.precisions]}, got {precision!r}")
        self.runtime = self._resolve_runtime("torch" if runtime == "auto" and precision == "fp16" else runtime)
        self._network = None
        self._half_agreement = None
        self.precision = self._resolve_precision(precision)

    def _resolve_runtime(self, runtime) -> str:
        if runtime == "auto":
            from .onnx_runtime import onnxruntime_available

            cpu = str(self.device).startswith("cpu")
            return "onnx" if self.onnx_by_default and cpu and onnxruntime_available() else "torch"
        if runtime not in self.runtimes:
            raise ValueError(f"runtime must be one of {['auto', *self.runtimes]}, got {runtime!r}")
        if runtime == "onnx" and not str(self.device).startswith("cpu"):
            raise ValueError(f"runtime 'onnx' runs on the CPU; device {self.device!r} runs eager PyTorch (runtime 'torch')")
        return runtime

    def _resolve_precision(self, precision: str) -> str:
        if precision == "fp16" and self.runtime != "torch":
            raise ValueError("precision 'fp16' runs on eager PyTorch (runtime 'torch'); ONNX Runtime runs fp32")
        if precision != "auto":
            return precision
        if self.runtime != "torch" or not str(self.device).startswith("cuda"):
            return "fp32"
        # Decided before the model id is needed: the id must say which precision made the numbers.
        return "fp16" if self._half_precision_holds() else "fp32"

    def _half_precision_holds(self) -> bool:
        """Whether float16 autocast reproduces float32 on the probe batch (measured once)."""
        from .agreement import MIN_HALF_COSINE, half_precision_agreement

        if self._half_agreement is None:
            self._half_agreement = half_precision_agreement(self)
        return self._half_agreement >= MIN_HALF_COSINE

    def _is_tag(self, text: str) -> bool:
        return text in self.checkpoint_tags

    def checkpoint_file(self) -> Path | None:
        """The checkpoint as a path, when it names a file (tags return None)."""
        if self.checkpoint is None:
            return None
        text = str(self.checkpoint)
        if text in self.checkpoint_tags:
            return None
        path = Path(text)
        if path.is_file():
            return path
        if path.exists():
            raise ValueError(f"checkpoint {text!r} is not a file")
        return None

    def weights_file(self) -> Path | None:
        """The file the network's weights are loaded from (a checkpoint, or weights a package
        bundles), or None where none is (random weights, a library's own download cache)."""
        return self.checkpoint_file()

    def weights_digest(self) -> str | None:
        """The BLAKE2b of :meth:`weights_file` (computed once per file and process), or None."""
        path = self.weights_file()
        return None if path is None else checkpoint_digest(path)

    def _checkpoint_record(self) -> dict:
        path = self.checkpoint_file()
        if path is not None:
            return {"checkpoint": {"blake2b": checkpoint_digest(path)}}
        return {} if self.checkpoint is None else {"checkpoint": str(self.checkpoint)}

    def config(self) -> dict:
        """Everything that changes the numbers an image maps to: model, preprocessing, and
        the checkpoint's content (its BLAKE2b, not its path)."""
        config = {"model": self.name, "dim": self._id_dim, "preprocess": asdict(self.preprocess), **self._checkpoint_record()}
        if self.runtime != "torch":
            config["runtime"] = self.runtime  # torch ids stay what they were before runtimes existed
        if getattr(self, "precision", "fp32") != "fp32":
            config["precision"] = self.precision  # and fp32 ids what they were before precisions
        return config

    @property
    def model_id(self) -> str:
        """Stable id of model + preprocessing; stored embeddings are only reused under the same id."""
        digest = hashlib.blake2b(json.dumps(self.config(), sort_keys=True).encode(), digest_size=4).hexdigest()
        return f"{self.name}-{digest}"

    def resolve_dim(self) -> int:
        """The embedding size; backends that learn it from their network build it first."""
        if not self.dim:
            self.network
        return int(self.dim)

    @property
    def network(self):
        if self._network is None:
            self._network = self._build()
        return self._network

    @abc.abstractmethod
    def _build(self):
        """Build the network (called once, on first use) and return it."""

    @abc.abstractmethod
    def forward_with(self, network, batch):
        """Features (N, dim) that ``network`` (this backend's network, or its copy being exported)
        computes from a preprocessed batch already on its device."""

    def _forward(self, batch):
        return self.forward_with(self.network, batch)

    def embed(self, batch, *, threads: int | None = None) -> np.ndarray:
        """Embed a batch (torch tensor or array, N x 3 x H x W) -> float32 array (N, dim).

        ``threads``: ONNX Runtime's intra-op threads for this call (default: torch's thread
        count); eager PyTorch uses torch's own setting (``torch.set_num_threads``). Safe to call
        from several threads at once.
        """
        if self.runtime == "onnx":
            from .onnx_runtime import onnx_session

            if threads is None:
                import torch

                threads = torch.get_num_threads()
            array = batch.numpy() if hasattr(batch, "numpy") else np.asarray(batch)
            return onnx_session(self, threads).run(None, {"images": np.ascontiguousarray(array, dtype=np.float32)})[0]
        import torch

        from .agreement import autocast

        if not isinstance(batch, torch.Tensor):
            batch = torch.from_numpy(np.asarray(batch, dtype=np.float32))
        if self.precision == "fp16" and not self._half_precision_holds():
            from .agreement import MIN_HALF_COSINE

            raise ValueError(f"{self.name} in half precision does not reproduce float32 on {self.device} (cosine "
                             f"{self._half_agreement:.6f} < {MIN_HALF_COSINE} on a probe image); use --precision fp32")
        with torch.inference_mode(), autocast(self.device, self.precision):
            # From a pinned batch (the DataLoader's on CUDA) the copy overlaps the work queued before it.
            batch = batch.to(self.device, non_blocking=True).contiguous(memory_format=torch.channels_last)
            features = self._forward(batch)
        return features.float().cpu().numpy()


def load_state_dict(network, path, model: str) -> None:
    """Load a state-dict checkpoint into ``network`` (``weights_only=True``), with errors naming the file.

    Accepts a bare state dict or one under ``"state_dict"``/``"model"`` (the usual training
    checkpoints). Refuses a TorchScript archive, a pickle of anything else, and missing,
    unexpected or wrongly shaped parameters.
    """
    import zipfile

    import torch

    path = Path(path)
    if zipfile.is_zipfile(path):
        # torch.load hands a TorchScript archive to torch.jit.load, which runs its code: refuse it first.
        with zipfile.ZipFile(path) as archive:
            if any(name.endswith("constants.pkl") or "/code/" in name for name in archive.namelist()):
                raise ValueError(f"checkpoint {path} is a TorchScript archive; {model} expects a state dict "
                                 "(torch.save(model.state_dict(), FILE))")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"checkpoint {path} cannot be read as a state dict with weights_only=True: "
                         f"{str(error).splitlines()[0] if str(error) else type(error).__name__}") from None
    if isinstance(state, dict):
        for key in ("state_dict", "model"):
            if key in state and isinstance(state[key], dict):
                state = state[key]
                break
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"checkpoint {path} does not hold a state dict of tensors (got {type(state).__name__})")
    own = network.state_dict()
    # Checkpoints saved before PyTorch 0.4.1 (torchvision's ResNet files among them) have no
    # BatchNorm step counters; they do not change what the network computes in eval mode.
    state = dict(state)
    for key in own:
        if key.endswith("num_batches_tracked") and key not in state:
            state[key] = torch.zeros((), dtype=torch.long)
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k} {tuple(state[k].shape)} (expected {tuple(own[k].shape)})" for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s), e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s), e.g. {unexpected[:3]}")
        if shapes:
            parts.append(f"wrong shape(s): {'; '.join(shapes[:3])}")
        raise ValueError(f"checkpoint {path} does not fit {model}: " + ", ".join(parts))
    network.load_state_dict(state)
