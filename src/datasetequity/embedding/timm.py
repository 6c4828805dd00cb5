"""Any timm model (``timm:<name>``) and DINOv2 (``dinov2-small|base|large``), extra ``timm``."""

from __future__ import annotations

from .._optional import require
from .base import EmbeddingBackend, Preprocess
from .registry import register_embedding, register_embedding_prefix

__all__ = ["DINOV2", "TimmBackend"]

DINOV2 = {"dinov2-small": "vit_small_patch14_dinov2.lvd142m", "dinov2-base": "vit_base_patch14_dinov2.lvd142m",
          "dinov2-large": "vit_large_patch14_dinov2.lvd142m"}
_KNOWN_DIMS = {"vit_small_patch14_dinov2.lvd142m": 384, "vit_base_patch14_dinov2.lvd142m": 768, "vit_large_patch14_dinov2.lvd142m": 1024}


class TimmBackend(EmbeddingBackend):
    """A timm model with its classifier removed (``num_classes=0``): pooled features.

    Preprocessing follows the model's own ``pretrained_cfg`` (input size, mean, std,
    crop fraction, interpolation) unless given. ``checkpoint`` is a state-dict file,
    "pretrained" (timm's hub download, first use only) or "random". ``runtime="auto"`` is eager
    PyTorch (DINOv2-small on ONNX Runtime measured no faster, benchmarks/results/backend_throughput.md);
    ``"onnx"`` exports the model and keeps the graph only when it reproduces eager PyTorch on a
    probe image (tested on real photos for resnet18 and DINOv2-small in the second environment,
    .ci/vision-env). ``precision="auto"`` is half precision on CUDA where it reproduces fp32 on a
    probe batch, else fp32 (see :class:`EmbeddingBackend`).
    """

    checkpoint_tags = ("pretrained", "random")
    default_checkpoint = "pretrained"

    def __init__(self, model_name: str, *, preprocess: Preprocess | None = None, device: str = "cpu", checkpoint=None, weights=None,
                 runtime: str = "auto", precision: str = "auto"):
        self.model_name = model_name
        self.name = f"timm:{model_name}"
        self.dim = _KNOWN_DIMS.get(model_name)  # otherwise read from the model when it is built
        super().__init__(preprocess=preprocess or self._default_preprocess(), device=device, checkpoint=checkpoint, weights=weights,
                         runtime=runtime, precision=precision)

    def _default_preprocess(self) -> Preprocess:
        timm = require("timm", "timm")
        cfg = timm.models.get_pretrained_cfg(self.model_name)
        cfg = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg or {})
        size = int((cfg.get("input_size") or (3, 224, 224))[-1])
        interpolation = cfg.get("interpolation", "bicubic")
        return Preprocess(size=size, resize="center-crop", mean=tuple(cfg.get("mean", (0.485, 0.456, 0.406))),
                          std=tuple(cfg.get("std", (0.229, 0.224, 0.225))), crop_fraction=float(cfg.get("crop_pct", 0.875)),
                          interpolation=interpolation if interpolation in ("bicubic", "bilinear") else "bicubic")

    def _build(self):
        from .base import load_state_dict

        timm = require("timm", "timm")
        path = self.checkpoint_file()
        model = timm.create_model(self.model_name, pretrained=self.checkpoint == "pretrained", num_classes=0)
        if path is not None:
            load_state_dict(model, path, self.name)
        self.dim = int(model.num_features)
        return model.eval().to(self.device)

    def forward_with(self, network, batch):
        return network(batch)


@register_embedding_prefix("timm")
def timm_model(model_name: str, **options):
    return TimmBackend(model_name, **options)


def _dinov2(name):
    def factory(**options):
        return TimmBackend(DINOV2[name], **options)

    return factory


for _name in DINOV2:
    register_embedding(_name)(_dinov2(_name))
