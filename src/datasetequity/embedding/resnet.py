"""ResNet-101, the paper's backbone, in plain PyTorch: 2048-d globally pooled features.

No torchvision import: the network is written here with torchvision's ``resnet101`` parameter
names (``conv1``, ``bn1``, ``layer1.0.conv1``, ..., ``layer4.2.downsample.1``, ``fc``), so a
torchvision checkpoint loads with ``torch.load(..., weights_only=True)``: a file given with
``--checkpoint``, or torchvision's own download in the torch hub cache
(``$TORCH_HOME/hub/checkpoints/resnet101-*.pth``). Nothing is ever downloaded. The features are
the output of global average pooling, before ``fc``: what the authors'
``data_analysis/feature_extraction.py`` took (``nn.Sequential(*list(model.children())[:-1])``).
"""

from __future__ import annotations

import os
from pathlib import Path

from .base import EmbeddingBackend, Preprocess, load_state_dict
from .registry import register_embedding

__all__ = ["HUB_FILES", "PRESETS", "ResNet101", "hub_checkpoint"]

PRESETS = {
    # The authors' feature_extraction.py: transforms.Resize((384, 384)) (bilinear, the whole
    # frame to a square), ToTensor, Normalize(0.5, 0.5) on every channel.
    "authors": Preprocess(size=384, resize="squash", mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), interpolation="bilinear"),
    # torchvision's ImageNet evaluation: short side 256, centre crop 224, ImageNet mean and std.
    "imagenet": Preprocess(size=224, resize="center-crop", mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225), interpolation="bilinear"),
}
# torchvision's file names: IMAGENET1K_V1 (what `pretrained=True`, the authors' call, gives) and V2.
HUB_FILES = ("resnet101-63fe2227.pth", "resnet101-cd907fc2.pth")
_LAYERS = (3, 4, 23, 3)


def hub_checkpoint() -> Path:
    """torchvision's ResNet-101 download in the torch hub cache (V1 first, the authors'), or a
    FileNotFoundError saying where to put one."""
    home = Path(os.environ.get("TORCH_HOME") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torch")
    folder = home / "hub" / "checkpoints"
    for name in HUB_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(folder.glob("resnet101-*.pth")) if folder.is_dir() else []
    if found:
        return found[0]
    raise FileNotFoundError(
        f"no ResNet-101 checkpoint: pass --checkpoint FILE (a torchvision resnet101 state dict), or put torchvision's "
        f"download at {folder / HUB_FILES[0]} (IMAGENET1K_V1, what the authors used) or {folder / HUB_FILES[1]}; "
        "datasetequity never downloads weights")


def _build_network():
    from torch import nn

    class Bottleneck(nn.Module):
        """torchvision's Bottleneck (ResNet v1.5: the stride on the 3x3 convolution)."""

        def __init__(self, inplanes: int, planes: int, stride: int = 1):
            super().__init__()
            self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(planes)
            self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
            self.bn2 = nn.BatchNorm2d(planes)
            self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
            self.bn3 = nn.BatchNorm2d(planes * 4)
            self.relu = nn.ReLU(inplace=True)
            self.downsample = None
            if stride != 1 or inplanes != planes * 4:
                self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride=stride, bias=False), nn.BatchNorm2d(planes * 4))

        def forward(self, x):
            identity = x if self.downsample is None else self.downsample(x)
            out = self.relu(self.bn1(self.conv1(x)))
            out = self.relu(self.bn2(self.conv2(out)))
            out = self.bn3(self.conv3(out))
            return self.relu(out + identity)

    class ResNet101Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.relu = nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
            inplanes = 64
            for index, (planes, blocks, stride) in enumerate(zip((64, 128, 256, 512), _LAYERS, (1, 2, 2, 2)), start=1):
                layer = [Bottleneck(inplanes, planes, stride)] + [Bottleneck(planes * 4, planes) for _ in range(blocks - 1)]
                setattr(self, f"layer{index}", nn.Sequential(*layer))
                inplanes = planes * 4
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(2048, 1000)

        def features(self, x):
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
            x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
            return self.avgpool(x).flatten(1)

        def forward(self, x):
            return self.fc(self.features(x))

    return ResNet101Net()


@register_embedding("resnet101")
class ResNet101(EmbeddingBackend):
    """ImageNet ResNet-101; the 2048-d output of global average pooling (the layer the authors used).

    Parameters
    ----------
    preset : {"imagenet", "authors"}, default="imagenet"
    checkpoint : path, "imagenet" or "random", default="imagenet"
        A state-dict file with torchvision's ``resnet101`` parameter names (loaded with
        ``weights_only=True``; a ``{"state_dict": ...}`` or ``{"model": ...}`` wrapper is fine);
        ``"imagenet"``: torchvision's download in the torch hub cache (:func:`hub_checkpoint`),
        refused with a message saying where to put one when there is none; ``"random"``:
        seeded random initialisation (tests). Runs on CPU and CUDA (``device``).
    runtime : {"auto", "torch", "onnx"}, default="auto"
        ``"auto"``: ONNX Runtime on the CPU (checked against eager PyTorch; 2x its speed at the
        authors' 384-pixel preset here, benchmarks/results/backend_throughput.md), eager PyTorch
        on a GPU. See :class:`EmbeddingBackend`.
    precision : {"auto", "fp32", "fp16"}, default="auto"
        ``"auto"``: half precision on CUDA where it reproduces fp32 on a probe batch, else fp32.
        See :class:`EmbeddingBackend`.
    """

    name = "resnet101"
    dim = 2048
    onnx_by_default = True
    checkpoint_tags = ("imagenet", "random")
    default_checkpoint = "imagenet"

    def __init__(self, *, preprocess: Preprocess | None = None, device: str = "cpu", checkpoint=None, preset: str = "imagenet",
                 weights=None, runtime: str = "auto", precision: str = "auto"):
        if preset not in PRESETS:
            raise ValueError(f"resnet101 preset must be one of {sorted(PRESETS)}, got {preset!r}")
        super().__init__(preprocess=preprocess or PRESETS[preset], device=device, checkpoint=checkpoint, weights=weights,
                         runtime=runtime, precision=precision)

    def checkpoint_file(self) -> Path | None:
        if self.checkpoint == "imagenet":
            return hub_checkpoint()
        return super().checkpoint_file()

    def _build(self):
        import torch

        if self.checkpoint == "random":
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)  # the same random network every time: the model id says "random"
                network = _build_network()
        else:
            network = _build_network()
            load_state_dict(network, self.checkpoint_file(), self.name)
        return network.eval().to(self.device).to(memory_format=torch.channels_last)

    def forward_with(self, network, batch):
        return network.features(batch)
