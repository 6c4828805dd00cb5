"""One registry type for every kind of named plug-in: likelihood estimators, embedding models,
sources, engines and export formats. An entry is added only by :meth:`Registry.register`, which
refuses to replace one silently; the registry itself is a read-only mapping."""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["Registry"]


class Registry(Mapping):
    """Named entries of one ``kind`` (its word in messages), in the order they were registered.

    >>> formats = Registry("format")
    >>> @formats.register("csv")
    ... def write_csv(table, out): ...
    >>> formats.available(), formats.get_entry("csv") is write_csv
    (['csv'], True)
    >>> formats.register("csv", print)
    Traceback (most recent call last):
    ...
    ValueError: format 'csv' is already registered (write_csv); pass replace=True to replace it
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._registered: dict = {}

    def register(self, name: str, entry=None, *, replace: bool = False):
        """Add ``entry`` under ``name``; without ``entry``, a decorator that adds what it decorates.
        A name already taken is refused unless ``replace``."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} needs a non-empty string name, got {name!r}")

        def add(value):
            if name in self._registered and not replace:
                held = getattr(self._registered[name], "__name__", type(self._registered[name]).__name__)
                raise ValueError(f"{self.kind} {name!r} is already registered ({held}); pass replace=True to replace it")
            self._registered[name] = value
            return value

        return add if entry is None else add(entry)

    def get_entry(self, name: str):
        """The entry registered as ``name``; an unknown name is a ValueError listing the known ones."""
        try:
            return self._registered[name]
        except (KeyError, TypeError):
            raise ValueError(f"unknown {self.kind} {name!r}; expected one of {self.available()}") from None

    def available(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._registered)

    def __getitem__(self, name):
        return self._registered[name]

    def __iter__(self):
        return iter(self._registered)

    def __len__(self) -> int:
        return len(self._registered)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}: {', '.join(self._registered)})"
