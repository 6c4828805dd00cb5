"""Embedding backends (registered by name), the batched embedding loop, precomputed input."""

from .._threads import prefer_passive_omp_wait

prefer_passive_omp_wait()  # before any backend imports torch: waiting OpenMP threads sleep instead of spinning

from .base import RESIZE_MODES, EmbeddingBackend, Preprocess
from .registry import EMBEDDING_PREFIXES, EMBEDDINGS, available, available_embeddings, create_embedding, register_embedding
from .efficientnet_lite import EfficientNetLite0, efficientnet_lite0_weights
from .precomputed import load_precomputed
from .resnet import ResNet101
from .clip import OpenCLIP
from .timm import TimmBackend

__all__ = [
    "EMBEDDINGS",
    "EMBEDDING_PREFIXES",
    "RESIZE_MODES",
    "EfficientNetLite0",
    "EmbeddingBackend",
    "OpenCLIP",
    "ResNet101",
    "TimmBackend",
    "Preprocess",
    "available",
    "available_embeddings",
    "create_embedding",
    "efficientnet_lite0_weights",
    "load_precomputed",
    "register_embedding",
]
