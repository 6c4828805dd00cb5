"""Embedding backends registered by name (``--model NAME``)."""

from __future__ import annotations

from .._registry import Registry

__all__ = ["EMBEDDINGS", "EMBEDDING_PREFIXES", "available", "available_embeddings", "create_embedding", "register_embedding",
           "register_embedding_prefix"]

EMBEDDINGS = Registry("embedding model")
EMBEDDING_PREFIXES = Registry("embedding model prefix")


def register_embedding(name: str, *, replace: bool = False):
    """Class decorator: make a backend available as ``create_embedding(name, ...)``."""
    return EMBEDDINGS.register(name, replace=replace)


def register_embedding_prefix(prefix: str, *, replace: bool = False):
    """Decorator: ``create_embedding("prefix:rest")`` calls ``factory(rest, **options)``."""
    return EMBEDDING_PREFIXES.register(prefix, replace=replace)


def available_embeddings() -> list[str]:
    return EMBEDDINGS.available() + [f"{p}:<name>" for p in EMBEDDING_PREFIXES.available()]


available = available_embeddings


def create_embedding(name: str, **options):
    """Instantiate the embedding backend registered as ``name`` (or ``prefix:rest``)."""
    if name in EMBEDDINGS:
        return EMBEDDINGS[name](**options)
    prefix, _, rest = name.partition(":")
    if rest and prefix in EMBEDDING_PREFIXES:
        return EMBEDDING_PREFIXES[prefix](rest, **options)
    raise ValueError(f"unknown embedding model {name!r}; expected one of {available_embeddings()}")
