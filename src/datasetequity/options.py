"""One way to declare an option: :class:`Option`.

Every option of the library and the command line is an ``Option`` in a table beside the code that
reads it: the fit options (``fit_options.FIT_OPTIONS``), the embedding options (``EmbedConfig``'s
fields, ``embed_config.EMBED_OPTIONS``), how a source is read (``sources.source_options``), the
weights (``weights.WEIGHT_OPTIONS``), the report (``report.REPORT_OPTIONS``), the exports
(``export.EXPORT_FLAG_OPTIONS``), scoring (``score.SCORE_OPTIONS``) and the commands' own
(``cli/parser.py``). From an option come its check (:meth:`Option.check_value`, one error type),
its flag (:meth:`Option.add_to`: a test fails on a flag added any other way), its ``--config``
TOML key (its name) and its row of docs/options.md (:func:`options_table`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Callable

from ._validation import InvalidOptionError, flag_name

__all__ = ["Option", "options_table"]


@dataclass(frozen=True)
class Option:
    """One option. ``kind`` says what it takes, in words (docs and the fit parameters' types);
    ``check`` raises ValueError/TypeError naming the option (without one, a value outside
    ``choices`` is refused); ``parse`` turns the flag's text into a value (argparse ``type``);
    ``flag`` is the flag where it is not the name's (``--jobs`` for ``n_jobs``); ``flag_help`` the
    flag's text where the flag takes another unit than the parameter; ``default_text`` says what
    the default means where its value does not. ``switch``: a flag without a value, ``"on"``
    (``--x`` sets True) or ``"off"`` (``--no-x`` sets False); a bool option without it gets both
    ``--x`` and ``--no-x``; ``"count"``: each ``--x`` (or ``short``) adds one. ``{what}`` in the help is filled by :meth:`add_to`'s words."""

    name: str
    default: object
    kind: str
    help: str
    choices: tuple | None = None
    check: Callable | None = None
    parse: Callable | None = None
    flag: str | None = None
    flag_help: str | None = None
    default_text: str | None = None
    switch: str | None = None
    metavar: str | None = None
    required: bool = False
    short: str | None = None

    @property
    def cli_flag(self) -> str:
        if self.flag:
            return self.flag
        return flag_name(f"no_{self.name}") if self.switch == "off" else flag_name(self.name)

    def described_default(self) -> str:
        if self.default_text is not None:
            return self.default_text
        if isinstance(self.default, bool):
            return "on" if self.default else "off"
        return "not set" if self.default is None else str(self.default)

    def check_value(self, value) -> None:
        """Refuse a value with :class:`InvalidOptionError`, whatever the check raised."""
        try:
            if self.check is not None:
                self.check(value)
            elif self.choices is not None and value not in self.choices:
                raise InvalidOptionError(f"{self.name} must be one of {self.choices}, got {value!r}")
        except InvalidOptionError:
            raise
        except (ValueError, TypeError) as error:
            raise InvalidOptionError(str(error)) from None

    def text(self, **words) -> str:
        """The flag's help, its ``{what}`` filled, with the default said."""
        text = (self.flag_help or self.help).format(**words)
        return text if self.required else f"{text} (default: {self.described_default().format(**words)})"

    def add_to(self, parser, *, unset: bool = False, dest: str | None = None, **words) -> argparse.Action:
        """Add the option's flag to an argparse parser or group and return its action.

        ``unset``: the flag's value is None when it is not given (the library's default, or the
        bank's, applies then), instead of the option's default. The parser (``cli/parser.py``'s
        ``OptionsParser``) keeps which option made each flag.
        """
        kwargs = {"dest": dest or self.name, "help": self.text(**words).replace("%", "%%")}
        default = None if unset else self.default
        if self.switch == "count":
            kwargs.update(action="count", default=default)
        elif self.switch is not None:
            kwargs.update(action="store_true" if self.switch == "on" else "store_false", default=default)
        elif isinstance(self.default, bool):
            kwargs.update(action=argparse.BooleanOptionalAction, default=default)
        else:
            kwargs.update(default=default, type=self.parse, choices=self.choices, metavar=self.metavar)
            if self.required:
                kwargs["required"] = True
        action = parser.add_argument(*((self.short,) if self.short else ()), self.cli_flag, **kwargs)
        declared = getattr(parser, "declared", None)
        if declared is not None:
            declared[action.dest] = self
        return action


def options_table(options, **words) -> list[str]:
    """The Markdown rows of docs/options.md for ``options``: key, flag, default, what it does."""

    def cell(text) -> str:
        return str(text).replace("|", "\\|")

    lines = ["| parameter / TOML key | flag | default | what it does |", "|---|---|---|---|"]
    for option in options:
        default = "required" if option.required else option.described_default().format(**words)
        flags = f"`{option.cli_flag}`"
        if option.switch is None and isinstance(option.default, bool):  # a BooleanOptionalAction: both spellings
            flags += f" / `{flag_name(f'no_{option.name}')}`"
        lines.append(f"| `{option.name}` | {flags} | {cell(default)} | {cell((option.flag_help or option.help).format(**words))} |")
    return lines
