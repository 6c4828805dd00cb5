"""Embedding backends registered by name (``--model NAME``)."""

from __future__ import annotations

from typing import Callable

__all__ = ["available_embeddings", "create_embedding", "register_embedding"]

_REGISTRY: dict[str, Callable] = {}


def register_embedding(name: str):
    """Class decorator: make a backend available as ``create_embedding(name, ...)``."""

    def decorate(factory):
        _REGISTRY[name] = factory
        return factory

    return decorate


def available_embeddings() -> list[str]:
    return sorted(_REGISTRY)


def create_embedding(name: str, **options):
    """Instantiate the embedding backend registered as ``name``."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown embedding model {name!r}; expected one of {available_embeddings()}") from None
    return factory(**options)
