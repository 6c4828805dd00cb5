"""CLIP image towers through open_clip (extra ``clip``): L2-normalised image embeddings."""

from __future__ import annotations

from .._optional import require
from .base import EmbeddingBackend, Preprocess
from .registry import register_embedding, register_embedding_prefix

__all__ = ["CLIP_MEAN", "CLIP_STD", "OpenCLIP"]

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_ONNX_BY_DEFAULT = ("ViT-B-32",)
_KNOWN_DIMS = {"ViT-B-32": 512, "ViT-B-16": 512, "ViT-L-14": 768, "RN50": 1024}


class OpenCLIP(EmbeddingBackend):
    """An open_clip model's image tower.

    Parameters
    ----------
    architecture : str, default="ViT-B-32"
    checkpoint : str, default="openai"
        open_clip's pretrained tag (downloaded to its cache on first use), a checkpoint
        file, or "random" (tests). ``pretrained`` is the old name.
    runtime : {"auto", "torch", "onnx"}, default="auto"
        ``"auto"``: ONNX Runtime on the CPU for ViT-B-32 (tested against eager PyTorch on real
        photos in the second environment, .ci/vision-env; faster there), eager PyTorch for other
        towers and on a GPU. ``"onnx"`` exports any tower and keeps the graph only when it
        reproduces eager PyTorch on a probe image.
    precision : {"auto", "fp32", "fp16"}, default="auto"
        ``"auto"``: half precision on CUDA where it reproduces fp32 on a probe batch, else fp32.
        See :class:`EmbeddingBackend`.
    """

    name = "clip"
    default_checkpoint = "openai"

    def __init__(self, architecture: str = "ViT-B-32", *, checkpoint=None, preprocess: Preprocess | None = None,
                 device: str = "cpu", weights=None, image_size: int = 224, pretrained=None, runtime: str = "auto",
                 precision: str = "auto"):
        preprocess = preprocess or Preprocess(size=image_size, resize="center-crop", mean=CLIP_MEAN, std=CLIP_STD, crop_fraction=1.0)
        self.architecture = architecture
        self.name = f"open_clip:{architecture}"
        self.dim = _KNOWN_DIMS.get(architecture)  # otherwise read from the model when it is built
        # ONNX by default where tested against eager PyTorch and measured faster (ViT-B/32: 1.2-1.3x,
        # benchmarks/results/backend_throughput.md); other towers run ONNX when asked.
        self.onnx_by_default = architecture in _ONNX_BY_DEFAULT
        super().__init__(preprocess=preprocess, device=device, checkpoint=checkpoint or pretrained, weights=weights,
                         runtime=runtime, precision=precision)

    def _is_tag(self, text: str) -> bool:
        # open_clip names its pretrained weights freely ("openai", "laion2b_s34b_b79k");
        # anything that looks like a path must be a file.
        from pathlib import Path

        return "/" not in text and "\\" not in text and Path(text).suffix.lower() not in (".pt", ".pth", ".bin", ".safetensors", ".ckpt")

    def _build(self):

        open_clip = require("open_clip", "clip")
        file = self.checkpoint_file()
        pretrained = None if self.checkpoint == "random" else str(file or self.checkpoint)
        model = open_clip.create_model(self.architecture, pretrained=pretrained, device=self.device)
        self.dim = int(model.visual.output_dim)
        return model.eval()

    def forward_with(self, network, batch):
        import torch

        features = network.encode_image(batch.contiguous())
        return torch.nn.functional.normalize(features.float(), dim=-1)


@register_embedding("clip-vit-b32")
def clip_vit_b32(**options):
    return OpenCLIP("ViT-B-32", **options)


@register_embedding_prefix("open_clip")
def open_clip_model(architecture: str, **options):
    return OpenCLIP(architecture, **options)
