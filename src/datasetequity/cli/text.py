"""Text for the terminal and for config.toml."""

from ..sources.base import printable_name


def printable(value) -> str:
    """Any value (a path, an error) as valid UTF-8: undecodable file-name bytes as ``\\xNN``."""
    return printable_name(str(value))
