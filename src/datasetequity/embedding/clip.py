"""CLIP image towers through open_clip (extra ``clip``): L2-normalised image embeddings."""

from __future__ import annotations

from .._optional import require
from .base import EmbeddingBackend, Preprocess
from .registry import register_embedding, register_embedding_prefix

__all__ = ["CLIP_MEAN", "CLIP_STD", "OpenCLIP"]

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_KNOWN_DIMS = {"ViT-B-32": 512, "ViT-B-16": 512, "ViT-L-14": 768, "RN50": 1024}


class OpenCLIP(EmbeddingBackend):
    """An open_clip model's image tower.

    Parameters
    ----------
    architecture : str, default="ViT-B-32"
    pretrained : str, default="openai"
        open_clip's pretrained tag (downloaded to its cache on first use), a checkpoint
        path, or "random" (tests).
    """

    name = "clip"

    def __init__(self, architecture: str = "ViT-B-32", *, pretrained: str = "openai", preprocess: Preprocess | None = None,
                 device: str = "cpu", weights=None, image_size: int = 224):
        preprocess = preprocess or Preprocess(size=image_size, resize="center-crop", mean=CLIP_MEAN, std=CLIP_STD, crop_fraction=1.0)
        super().__init__(preprocess=preprocess, device=device)
        self.architecture, self.pretrained = architecture, str(weights or pretrained)
        self.name = f"open_clip:{architecture}"
        self.dim = _KNOWN_DIMS.get(architecture)  # otherwise read from the model when it is built

    def config(self) -> dict:
        return super().config() | {"pretrained": self.pretrained}

    def _build(self):
        import torch

        open_clip = require("open_clip", "clip")
        pretrained = None if self.pretrained == "random" else self.pretrained
        model = open_clip.create_model(self.architecture, pretrained=pretrained, device=self.device)
        self.dim = int(model.visual.output_dim)
        return model.eval()

    def _forward(self, batch):
        import torch

        features = self.network.encode_image(batch.contiguous())
        return torch.nn.functional.normalize(features.float(), dim=-1)


@register_embedding("clip-vit-b32")
def clip_vit_b32(**options):
    return OpenCLIP("ViT-B-32", **options)


@register_embedding_prefix("open_clip")
def open_clip_model(architecture: str, **options):
    return OpenCLIP(architecture, **options)
