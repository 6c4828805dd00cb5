"""What an embedding backend provides, and the preprocessing shared by the CNN backends."""

from __future__ import annotations

import abc
import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["EmbeddingBackend", "Preprocess", "RESIZE_MODES"]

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


class EmbeddingBackend(abc.ABC):
    """A pretrained network that maps preprocessed images to fixed-size vectors.

    Subclasses set ``name`` and ``dim``, build the network lazily in ``_build`` (so a run
    that finds every embedding stored never loads weights) and implement ``_forward``.
    """

    name = "backend"
    dim = 0

    def __init__(self, *, preprocess: Preprocess | None = None, device: str = "cpu"):
        self.preprocess = preprocess or Preprocess()
        self.device = device
        self._network = None

    def config(self) -> dict:
        """Everything that changes the numbers an image maps to."""
        return {"model": self.name, "dim": self.dim, "preprocess": asdict(self.preprocess)}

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
    def _forward(self, batch):
        """Features (N, dim) of a preprocessed batch already on the device."""

    def embed(self, batch) -> np.ndarray:
        """Embed a batch (torch tensor or array, N x 3 x H x W) -> float32 array (N, dim)."""
        import torch

        if not isinstance(batch, torch.Tensor):
            batch = torch.from_numpy(np.asarray(batch, dtype=np.float32))
        network = self.network
        with torch.inference_mode():
            batch = batch.to(self.device).contiguous(memory_format=torch.channels_last)
            features = self._forward(batch)
        return features.float().cpu().numpy()
