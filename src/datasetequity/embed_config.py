"""The embedding options, defined once: :class:`EmbedConfig`.

The Python API takes one ``EmbedConfig``; the command line builds its flags from the
fields below (their ``metadata`` holds the help text), and ``bank.json`` records the fields
that change an embedding (:meth:`EmbedConfig.record`) so that ``score`` rebuilds exactly
the model a bank was made with.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field, fields

from ._validation import InvalidOptionError, check_positive_int
from .engines import ENGINES
from .options import Option

__all__ = ["DEPRECATED_NAMES", "EMBED_OPTIONS", "RUN_FIELDS", "EmbedConfig", "VIEW_COMBINE"]

VIEW_COMBINE = ("mean", "concat")
ENGINE_NAMES = tuple(ENGINES)
STORE_DTYPES = ("float32", "float16")
RUNTIMES = ("torch", "onnx")
PRECISIONS = ("fp32", "fp16")
PRESETS = ("imagenet", "authors")
DEFAULT_MODEL = "efficientnet-lite0"
MAX_IMAGE_SIZE = 4096
# Old option names users may have in scripts and config files: accepted for one release.
DEPRECATED_NAMES = {"weights": "checkpoint"}


def _check_str(value, name: str, allow_path: bool = False) -> None:
    import os

    if allow_path and isinstance(value, os.PathLike):
        return
    if not isinstance(value, str) or not value:
        raise TypeError(f"{name} must be a non-empty string, got {value!r}")


def _check_device(device) -> None:
    import re

    if not isinstance(device, str) or not re.fullmatch(r"cpu|mps|cuda(:\d+)?", device):
        raise ValueError(f"device must be cpu, cuda, cuda:N or mps, got {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} was asked for, but this torch ({torch.__version__}) sees no CUDA device; use --device cpu")
        index = int(device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} does not exist: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if device == "mps":
        import torch

        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise ValueError("device 'mps' was asked for, but this torch sees no Apple GPU; use --device cpu")


def _option(default, kind: str, help: str, **declared):
    """A field declared by its :class:`~datasetequity.options.Option` (made with the field's name
    once the class exists: :data:`EMBED_OPTIONS`)."""
    return field(default=default, metadata={"option": {"default": default, "kind": kind, "help": help, **declared}})


def _models() -> list[str]:
    from .embedding.registry import available_embeddings

    return available_embeddings()


def _check_model(value) -> None:
    _check_str(value, "model")
    if value not in _models():
        prefix, _, rest = value.partition(":")
        if not (rest and f"{prefix}:<name>" in _models()):
            raise ValueError(f"unknown embedding model {value!r}; expected one of {_models()}")


def _check_checkpoint(value) -> None:
    if value is not None:
        _check_str(value, "checkpoint", allow_path=True)


def _optional_str(name: str):
    def check(value) -> None:
        if value is not None:
            _check_str(value, name)

    return check


def _optional_choice(name: str, allowed: tuple):
    def check(value) -> None:
        if value is not None and value not in allowed:
            raise ValueError(f"{name} must be one of {list(allowed)} or None, got {value!r}")

    return check


def _int_check(name: str, minimum: int, maximum: int | None = None, *, optional: bool = False, auto: bool = False):
    def check(value) -> None:
        if not ((optional and value is None) or (auto and value == "auto")):
            check_positive_int(value, name, minimum=minimum, maximum=maximum)

    return check


def _bool_check(name: str):
    def check(value) -> None:
        if not isinstance(value, bool):
            raise TypeError(f"{name} must be true or false, got {value!r}")

    return check


def _auto_or_int(text: str):
    """A flag's text: "auto" or an integer."""
    import argparse

    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or an integer, got {text!r}") from None


@dataclass(frozen=True)
class EmbedConfig:
    """How images become embeddings: model, checkpoint, preprocessing, device, engine.

    Every field is checked when the config is made (an :class:`~datasetequity.InvalidOptionError`,
    a ValueError and TypeError, naming the field and what was expected), before any image is read.

    Examples
    --------
    >>> config = EmbedConfig(batch_size=16)
    >>> config.model, config.batch_size
    ('efficientnet-lite0', 16)
    >>> EmbedConfig(image_size=100000)
    Traceback (most recent call last):
    ...
    datasetequity._validation.InvalidOptionError: image_size must be an integer in [8, 4096], got 100000
    """

    model: str = _option(DEFAULT_MODEL, "str", "embedding backend: {models}; all but efficientnet-lite0 need an extra, see "
                         "docs/backends.md", check=_check_model)
    checkpoint: str | None = _option(None, "str or None", "network weights to load instead of the backend's own (a state-dict "
                                     "file; resnet101 also 'imagenet'/'random', timm 'pretrained'/'random'); its content is "
                                     "part of the model id", parse=str, check=_check_checkpoint, default_text="the backend's own")
    runtime: str = _option("auto", "str", "inference runtime: onnx (the network exported once to ONNX, checked against PyTorch "
                           "and run by ONNX Runtime on the CPU) or torch (eager PyTorch); auto: onnx on the CPU with the local "
                           "engine for efficientnet-lite0, resnet101 and clip-vit-b32, else torch; part of the model id",
                           choices=("auto", *RUNTIMES))
    precision: str = _option("auto", "str", "eager PyTorch's arithmetic: fp32, or fp16 (float16 autocast, used only where it "
                             "reproduces fp32 on a probe batch, cosine >= 0.999 per image, else refused); auto: fp16 on CUDA "
                             "where that check passes, else fp32; part of the model id", choices=("auto", *PRECISIONS))
    preset: str | None = _option(None, "str or None", "resnet101 preprocessing preset: imagenet or authors (384x384, "
                                 "Normalize(0.5, 0.5))", choices=PRESETS, check=_optional_choice("preset", PRESETS), default_text="imagenet")
    resize: str = _option("squash", "str", "efficientnet-lite0 input: squash the whole frame to a square, or center-crop as "
                          "ImageNet", choices=("squash", "center-crop"))
    image_size: int = _option(224, "int", f"efficientnet-lite0 input side in pixels, 8-{MAX_IMAGE_SIZE}", parse=int,
                              check=_int_check("image_size", 8, MAX_IMAGE_SIZE))
    draft: bool = _option(True, "bool", "decode JPEGs at full size instead of letting the decoder downscale in the DCT domain",
                          switch="off", check=_bool_check("draft"), default_text="downscale in the DCT domain")
    device: str = _option("cpu", "str", "torch device: cpu, cuda, cuda:1, mps", check=_check_device)
    batch_size: int | str = _option("auto", "int or 'auto'", "images per inference batch; auto: 8 on CPU, where larger batches "
                                    "run slower, 64 on CUDA", parse=_auto_or_int, check=_int_check("batch_size", 1, auto=True))
    workers: int | str = _option("auto", "int or 'auto'", "DataLoader decode worker processes, inference in the main process; "
                                 "auto: on the CPU none, one thread per core decodes and embeds its own batches; on a GPU 0 "
                                 "for small inputs, else one per core but one", parse=_auto_or_int,
                                 check=_int_check("workers", 0, auto=True))
    max_pixels: int | None = _option(None, "int or None", "refuse images with more pixels", parse=int,
                                     check=_int_check("max_pixels", 1, optional=True), default_text="178,956,970, as Pillow")
    store_dtype: str = _option("float32", "str", "embedding storage type; float16 halves the disk and moves the default "
                               "likelihood by more than 1e-3 for about a third of the samples (benchmarks/results/bank_scale.md)",
                               choices=STORE_DTYPES)
    shard_size: int = _option(1024, "int", "embeddings per store shard, the most a kill can lose", parse=int,
                              check=_int_check("shard_size", 1))
    view_combine: str = _option("mean", "str", "how a sample's several camera embeddings become one: their mean, or "
                                "concatenation", choices=VIEW_COMBINE)
    engine: str = _option("local", "str", "local: DataLoader workers and this process; ray: Ray Data tasks and model actors "
                          "(extra 'ray')", choices=ENGINE_NAMES)
    ray_address: str | None = _option(None, "str or None", "Ray cluster to join", parse=str, check=_optional_str("ray_address"),
                                      default_text="$RAY_ADDRESS, else a local Ray instance")
    ray_actors: int | None = _option(None, "int or None", "model actors", parse=int, check=_int_check("ray_actors", 1, optional=True),
                                     default_text="one per GPU, else half the CPUs")

    def __post_init__(self):
        """Refuse a value with :class:`~datasetequity.InvalidOptionError`, as the fit options do:
        each field by its option's check, then the fields that depend on each other. None, the
        spelling of "auto" before it had one, is taken as "auto"."""
        for name in _AUTO_FIELDS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, "auto")
        for option in EMBED_OPTIONS:
            option.check_value(getattr(self, option.name))
        if self.checkpoint is not None:
            object.__setattr__(self, "checkpoint", str(self.checkpoint))
        try:
            self._check_together()
        except InvalidOptionError:
            raise
        except (ValueError, TypeError) as error:
            raise InvalidOptionError(str(error)) from None

    def _check_together(self) -> None:
        """Options that only one backend or engine reads are refused elsewhere, not dropped."""
        if self.runtime == "onnx" and not self.device.startswith("cpu"):
            raise ValueError(f"runtime 'onnx' runs on the CPU; device {self.device!r} runs eager PyTorch (runtime 'torch')")
        if self.runtime == "onnx" and self.precision == "fp16":
            raise ValueError("precision 'fp16' runs on eager PyTorch (runtime 'torch'); ONNX Runtime runs fp32")
        if self.preset is not None and self.model != "resnet101":
            raise ValueError(f"preset applies to resnet101 only; {self.model!r} brings its own preprocessing")
        if self.model != DEFAULT_MODEL:
            changed = [name for name in ("resize", "image_size", "draft") if getattr(self, name) != _DEFAULTS[name]]
            if changed:
                raise ValueError(f"{', '.join(changed)} shape(s) the {DEFAULT_MODEL} input only; {self.model!r} brings its own "
                                 "preprocessing")
        if self.engine != "ray":
            given = [name for name in ("ray_address", "ray_actors") if getattr(self, name) is not None]
            if given:
                raise ValueError(f"{', '.join(given)} need(s) engine 'ray', got engine {self.engine!r}")

    def resolved_batch_size(self) -> int:
        """``batch_size``, or 8 on CPU and 64 on a GPU.

        On the CPU the default path (ONNX Runtime, one pipeline thread per core) ran batches of
        4 and 16 within 4% of 8 (benchmarks/results/embedding_throughput.md); eager PyTorch
        slowed at 32 (its depthwise convolutions stop fitting in cache). Embeddings do not
        depend on it.
        """
        if self.batch_size != "auto":
            return self.batch_size
        return 8 if self.device.startswith("cpu") else 64

    # -- building -------------------------------------------------------------------------
    @classmethod
    def from_options(cls, options: dict, *, base: "EmbedConfig | None" = None) -> "EmbedConfig":
        """A config from keyword options (old names accepted with a DeprecationWarning);
        an unknown key is a TypeError naming it."""
        options = dict(options)
        for old, new in DEPRECATED_NAMES.items():
            if old in options:
                warnings.warn(f"the embedding option {old!r} is now {new!r}; {old!r} will be removed in the next release",
                              DeprecationWarning, stacklevel=3)
                value = options.pop(old)
                options.setdefault(new, value)
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise TypeError(f"unknown embedding option(s) {unknown}; expected some of {sorted(names)}")
        return dataclasses.replace(base or cls(), **options)

    def backend_options(self) -> dict:
        """Keyword arguments of the backend's constructor that this config sets."""
        from .embedding.base import Preprocess

        options: dict = {"device": self.device}
        if self.model == DEFAULT_MODEL:
            options["preprocess"] = Preprocess(size=self.image_size, resize=self.resize, draft=self.draft)
        if self.checkpoint is not None:
            options["checkpoint"] = self.checkpoint
        if self.runtime != "auto":
            options["runtime"] = self.runtime
        elif self.engine == "ray":
            options["runtime"] = "torch"  # Ray's model actors may hold GPUs, where eager PyTorch runs
        if self.precision != "auto":
            options["precision"] = self.precision
        if self.preset is not None:
            options["preset"] = self.preset
        return options

    def create_backend(self, **overrides):
        """The embedding backend this config describes."""
        from .embedding.registry import create_embedding

        return create_embedding(self.model, **{**self.backend_options(), **overrides})

    def record(self, backend) -> dict:
        """What ``bank.json`` keeps of the model: the id, the backend's config, and every
        field that rebuilds it (:meth:`from_record`)."""
        from pathlib import Path

        rebuild = {name: getattr(self, name) for name in _MODEL_FIELDS}
        rebuild["runtime"] = backend.runtime  # what ran, not "auto": score runs the same
        rebuild["precision"] = backend.precision
        if self.checkpoint is not None and Path(self.checkpoint).is_file():
            rebuild["checkpoint"] = str(Path(self.checkpoint).resolve())
        return {"id": backend.model_id, **backend.config(), "dim": backend.resolve_dim(), "view_combine": self.view_combine,
                "embed": rebuild}

    @classmethod
    def from_record(cls, record: dict, **overrides) -> "EmbedConfig":
        """The config a bank's model was made with (``bank.json``'s ``model``), with
        ``overrides`` (device, batch size, ...: what does not change an embedding)."""
        rebuild = dict(record.get("embed") or {})
        if not rebuild:
            # Banks written before the record kept every field: name and preprocessing only.
            preprocess = record.get("preprocess") or {}
            rebuild = {"model": record.get("model", DEFAULT_MODEL)}
            if rebuild["model"] == DEFAULT_MODEL:
                rebuild.update({k: preprocess[k] for k in ("resize", "draft") if k in preprocess})
                if "size" in preprocess:
                    rebuild["image_size"] = preprocess["size"]
            if record.get("runtime"):
                rebuild["runtime"] = record["runtime"]
        if rebuild.get("runtime") is None:
            # Written before ONNX Runtime became the default on the CPU: those banks ran eager PyTorch.
            rebuild["runtime"] = "torch"
        if rebuild.get("precision") is None:
            rebuild["precision"] = "fp32"  # written before half precision existed: those banks ran fp32
        rebuild["view_combine"] = record.get("view_combine", "mean")
        unchanging = {name for name in _MODEL_FIELDS} | {"view_combine"}
        changed = sorted(set(overrides) & unchanging)
        if changed:
            raise ValueError(f"{', '.join(changed)} change(s) the embeddings; a bank is scored with its own settings")
        return cls(**rebuild, **overrides)

    # -- command line ---------------------------------------------------------------------
    @classmethod
    def add_arguments(cls, group, only: tuple[str, ...] | None = None) -> None:
        """Add one flag per field (or per field named in ``only``) to an argparse group, from
        its option; a flag not given leaves the field at its default (None in the namespace)."""
        for option in EMBED_OPTIONS:
            if only is None or option.name in only:
                option.add_to(group, unset=True, models=", ".join(_models()))

    @classmethod
    def from_namespace(cls, args) -> "EmbedConfig":
        """A config from parsed flags: the fields that were given, defaults for the rest."""
        given = {f.name: getattr(args, f.name) for f in fields(cls) if getattr(args, f.name, None) is not None}
        return cls(**given)


# Options that change how a pass runs but never an embedding's value: ``score`` takes these only.
RUN_FIELDS = ("device", "batch_size", "workers", "max_pixels", "shard_size")
_MODEL_FIELDS = ("model", "checkpoint", "runtime", "precision", "preset", "resize", "image_size", "draft")
_DEFAULTS = {f.name: f.default for f in fields(EmbedConfig)}
# The fields whose "auto" was spelled None before: None is still taken for it.
_AUTO_FIELDS = ("runtime", "precision", "batch_size", "workers")
EMBED_OPTIONS: tuple[Option, ...] = tuple(Option(name=f.name, **f.metadata["option"]) for f in fields(EmbedConfig))
