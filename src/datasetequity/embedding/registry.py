"""Embedding backends registered by name (``--model NAME``)."""

from __future__ import annotations

from typing import Callable

__all__ = ["available_embeddings", "create_embedding", "register_embedding", "register_embedding_prefix"]

_REGISTRY: dict[str, Callable] = {}
_PREFIXES: dict[str, Callable] = {}


def register_embedding(name: str):
    """Class decorator: make a backend available as ``create_embedding(name, ...)``."""

    def decorate(factory):
        _REGISTRY[name] = factory
        return factory

    return decorate


def register_embedding_prefix(prefix: str):
    """Decorator: ``create_embedding("prefix:rest")`` calls ``factory(rest, **options)``."""

    def decorate(factory):
        _PREFIXES[prefix] = factory
        return factory

    return decorate


def available_embeddings() -> list[str]:
    return sorted(_REGISTRY) + [f"{p}:<name>" for p in sorted(_PREFIXES)]


def create_embedding(name: str, **options):
    """Instantiate the embedding backend registered as ``name`` (or ``prefix:rest``)."""
    if name in _REGISTRY:
        return _REGISTRY[name](**options)
    prefix, _, rest = name.partition(":")
    if rest and prefix in _PREFIXES:
        return _PREFIXES[prefix](rest, **options)
    raise ValueError(f"unknown embedding model {name!r}; expected one of {available_embeddings()}")
