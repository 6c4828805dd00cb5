"""TOML for the command line: ``--config`` files read and checked against a command's flags, and
the ``config.toml`` each run writes of its resolved settings."""

from __future__ import annotations

import argparse
from pathlib import Path


from .. import __version__

from .text import printable


def load_config(path: Path, parser: argparse.ArgumentParser) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    if not path.is_file():
        _refuse(f"config file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        _refuse(f"{path} is not valid TOML: {error}")
    except UnicodeDecodeError as error:
        _refuse(f"{path} is not UTF-8 text (TOML files are): {error}")
    if "datasetequity" in data:
        outside = sorted(k for k in data if k != "datasetequity")
        if outside:
            _refuse(f"{path}: settings both at the top level ({', '.join(outside)}) and in a "
                             "[datasetequity] table; put them all in one place")
        data = data["datasetequity"]
    if not isinstance(data, dict):
        _refuse(f"{path}: [datasetequity] must be a table of settings")
    actions = {dest: a for dest, a in parser.options.items() if dest not in ("help", "config", "out")}
    config = {}
    spelled: dict = {}
    for key, value in data.items():
        dest = key.replace("-", "_")
        if dest in spelled:
            _refuse(f"{path}: {spelled[dest]!r} and {key!r} are the same setting; give it once")
        spelled[dest] = key
        if dest not in actions:
            _refuse(f"{path}: unknown key {key!r}; expected one of {sorted(actions)}")
        action = actions[dest]
        if _is_switch(action) and not isinstance(value, bool):
            _refuse(f"{path}: {key} must be true or false, got {value!r}")
        if action.choices is not None and value not in action.choices:
            _refuse(f"{path}: {key} must be one of {list(action.choices)}, got {value!r}")
        if isinstance(value, (dict, list)):
            _refuse(f"{path}: {key} must be a single value, got {value!r}")
        convert = action.type if callable(action.type) and action.type is not str else None
        if convert is not None and isinstance(value, str):
            # argparse would convert a text default itself, and blame the flag: name the file and key.
            try:
                value = convert(value)
            except (ValueError, TypeError, argparse.ArgumentTypeError) as error:
                expected = {int: "an integer", float: "a number"}.get(convert)
                what = f"is not {expected}" if expected else f"is refused: {error}"
                _refuse(f"{path}: {key} = {value!r} {what}")
        config[dest] = value
    return config


class ConfigError(SystemExit):
    """A refused config file: exit status 2, as the same value given as a flag gets from argparse
    (it was 1), its message printed once on stderr."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _refuse(message: str):
    import sys

    print(f"datasetequity: error: {message}", file=sys.stderr)
    raise ConfigError(message)


def _is_switch(action: argparse.Action) -> bool:
    """A flag that takes no value and stores true or false (store_true, store_false, --x/--no-x)."""
    return isinstance(action, argparse.BooleanOptionalAction) or (action.nargs == 0 and isinstance(action.const, bool))


def subparser(parser, name):
    """The parser of command ``name`` (a parser made by :func:`~datasetequity.cli.parser.build_parser`)."""
    return parser.commands[name]


# Settings that name files: config.toml records them absolute.
_PATH_KEYS = frozenset({"source", "embeddings", "ids", "annotations", "images", "split_file", "checkpoint"})


def save_config(out: Path, args: argparse.Namespace, config=None) -> None:
    """config.toml: every flag of the run as resolved, the embedding options from ``config``."""
    from dataclasses import asdict

    from .._io import write_text_atomic

    values = dict(vars(args))
    values.pop("weights", None)
    values.pop("given", None)  # which flags were typed: not a setting
    if config is not None:
        values.update(asdict(config))
    from ..locations import is_url

    import tomli_w

    settings = {}
    for key, value in sorted(values.items()):
        if key in ("command", "config", "out", "quiet", "verbose", "export", "report", "eta", "gamma", "max_points", "thumbnails") or value is None:
            continue
        if key in _PATH_KEYS and not is_url(str(value)):
            value = str(Path(value).resolve())  # the file reused from another folder is still the same file
        # TOML is UTF-8: a file name's undecodable bytes are kept as \xNN escapes; tomli-w escapes the rest
        # (quotes, backslashes, a newline in a folder's name), so the file always reads back.
        settings[key] = value if isinstance(value, (bool, int, float)) else printable(value)
    header = f"# resolved configuration of this run (datasetequity {__version__})\n"
    write_text_atomic(out / "config.toml", header + tomli_w.dumps(settings))
