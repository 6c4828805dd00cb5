"""ResNet-101 (torchvision), the paper's backbone: 2048-d pooled features (extra ``torchvision``).

torchvision from PyPI does not import beside the CPU torch this project installs by
default; see docs/backends.md for an environment where it does.
"""

from __future__ import annotations

from .._optional import require
from .base import EmbeddingBackend, Preprocess
from .registry import register_embedding

__all__ = ["PRESETS", "ResNet101"]

PRESETS = {
    # What the authors' feature_extraction.py did: Resize((384, 384)), Normalize(0.5, 0.5).
    "authors": Preprocess(size=384, resize="squash", mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), interpolation="bilinear"),
    "imagenet": Preprocess(size=224, resize="center-crop", mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225), interpolation="bilinear"),
}


@register_embedding("resnet101")
class ResNet101(EmbeddingBackend):
    """ImageNet ResNet-101; the 2048-d output of global average pooling (the layer the authors used).

    Parameters
    ----------
    preset : {"imagenet", "authors"}, default="imagenet"
    checkpoint : path, "imagenet" or "random", default="imagenet"
        A state-dict file (loaded with ``weights_only=True``), torchvision's
        IMAGENET1K_V2 weights (downloaded to torch's cache on first use), or random
        initialisation (tests).
    """

    name = "resnet101"
    dim = 2048

    checkpoint_tags = ("imagenet", "random")
    default_checkpoint = "imagenet"

    def __init__(self, *, preprocess: Preprocess | None = None, device: str = "cpu", checkpoint=None, preset: str = "imagenet",
                 weights=None):
        if preset not in PRESETS:
            raise ValueError(f"resnet101 preset must be one of {sorted(PRESETS)}, got {preset!r}")
        super().__init__(preprocess=preprocess or PRESETS[preset], device=device, checkpoint=checkpoint, weights=weights)

    def _build(self):
        import torch

        from .base import load_state_dict

        models = require("torchvision.models", "torchvision")
        if self.checkpoint == "imagenet":
            network = models.resnet101(weights=models.ResNet101_Weights.IMAGENET1K_V2)
        else:
            network = models.resnet101(weights=None)
            if self.checkpoint_file() is not None:
                load_state_dict(network, self.checkpoint_file(), self.name)
        network.fc = torch.nn.Identity()
        return network.eval().to(self.device).to(memory_format=torch.channels_last)

    def _forward(self, batch):
        return self.network(batch)
