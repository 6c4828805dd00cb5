"""Command line: thin parsing around the pipeline functions, plus printed summaries.

:mod:`.parser` builds the parser, :mod:`.config` reads and writes TOML, :mod:`.commands` runs each
command, :mod:`.summary` prints what a run found; :func:`main` ties them together."""

from __future__ import annotations

import contextlib
import sys

# Nothing heavy at import: ``datasetequity`` (the console script) imports this module and calls
# :func:`main`, which holds Ctrl-C back while it imports numpy, scikit-learn and torch (an
# interrupt inside those imports left a traceback, or half-initialised C extensions).
__all__ = ["build_parser", "main"]


def build_parser():
    """The argument parser of every command (:func:`.parser.build_parser`)."""
    from .parser import build_parser as build

    return build()


@contextlib.contextmanager
def _interrupts_held_while_starting():
    """While the command's modules load, a first Ctrl-C is held until they have (then the command
    exits 130 having done nothing) and a second ends the process at once, also with 130. Only in
    the main thread and only over Python's own handler: a caller's handler is left alone."""
    import os
    import signal
    import threading
    import types

    state = types.SimpleNamespace(interrupted=False)
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield state
        return

    def hold(signum, frame):
        if state.interrupted:
            os.write(2, b"datasetequity: interrupted while starting; nothing was done\n")
            os._exit(130)
        state.interrupted = True

    signal.signal(signal.SIGINT, hold)
    try:
        yield state
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


# The commands that embed images (and keep what they embedded in --out's store).
_EMBEDDING_COMMANDS = ("analyze", "embed", "score")


def _load_what_the_command_needs(command: str) -> None:
    """The libraries every command imports on its way (numpy, pandas, pyarrow, scikit-learn, scipy:
    an interrupt inside their imports gave a traceback, or was swallowed by importlib's callbacks),
    loaded while Ctrl-C is held. torch is not: a rerun that finds every embedding stored never
    loads it (about 1.5 s here), and an interrupt while it loads is the command's, exit 130."""
    import importlib

    for name in ("datasetequity.pipeline", "pyarrow.parquet"):
        try:
            importlib.import_module(name)
        except ImportError:
            pass  # the command itself says what is missing


def _given_on_the_command_line(parser, argv, command: str) -> frozenset:
    """The options of ``command`` given on the command line (not defaults, presets or config keys):
    the arguments parsed again with every default suppressed."""
    import argparse

    from .config import subparser

    actions = subparser(parser, command).options.values()
    saved = [(action, action.default) for action in actions]
    try:
        for action in actions:
            action.default = argparse.SUPPRESS
        return frozenset(vars(parser.parse_args(argv)))
    finally:
        for action, default in saved:
            action.default = default


@contextlib.contextmanager
def _plain_warnings():
    """Warnings as one line each, ``datasetequity: warning: ...``, not Python's file, line and
    source line of wherever inside the library they were raised."""
    import warnings

    from .text import printable

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"datasetequity: warning: {printable(str(message))}", file=sys.stderr if file is None else file)

    previous = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


@contextlib.contextmanager
def _shown_logs(verbose: int, quiet: bool):
    """The library's log on stderr while a command runs: warnings and errors by default, errors
    only with --quiet, stages, chosen defaults and skipped inputs with -v, everything with -vv.
    Taken off again after, so that a caller's later API calls stay silent."""
    import logging

    logger = logging.getLogger("datasetequity")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("datasetequity: %(message)s"))
    previous = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.ERROR if quiet else logging.WARNING if not verbose else logging.INFO if verbose == 1 else logging.DEBUG)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(previous)


def main(argv=None) -> int:
    with _interrupts_held_while_starting() as starting:
        from .._threads import prefer_passive_omp_wait

        prefer_passive_omp_wait()  # before torch loads: a busy machine must not lose its cores to spinning threads
        from . import commands  # noqa: F401  (the modules every command needs, loaded while Ctrl-C is held)
        from .parser import build_parser as build

        parser = build()
        args = parser.parse_args(argv)
        _load_what_the_command_needs(args.command)
    if starting.interrupted:
        print("datasetequity: interrupted while starting; nothing was done", file=sys.stderr)
        return 130
    with _shown_logs(args.verbose, getattr(args, "quiet", False)), _plain_warnings():
        return _run_command(parser, args, argv)


def _run_command(parser, args, argv) -> int:
    from .._lock import RunLockedError
    from ..embedding.onnx_runtime import GraphCacheError
    from ..locations import StorageError
    from .commands import COMMANDS
    from .config import load_config, subparser
    from .text import printable

    args.given = _given_on_the_command_line(parser, argv, args.command)
    config = load_config(args.config, subparser(parser, args.command)) if getattr(args, "config", None) else {}
    preset = args.defaults if getattr(args, "defaults", None) is not None else config.get("defaults")
    if config or preset is not None:
        # A preset changes defaults only: config keys override it, command-line flags override both.
        from ..presets import preset_options

        sub = subparser(parser, args.command)
        dests = set(sub.options)
        defaults = {k: v for k, v in preset_options(preset).items() if k in dests} if preset is not None else {}
        sub.set_defaults(**{**defaults, **config})
        given, args = args.given, parser.parse_args(argv)
        args.given = given
    runner = COMMANDS[args.command]
    try:
        return runner(args)
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError, KeyError, ImportError, RunLockedError, MemoryError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"datasetequity: error: {printable(message)}", file=sys.stderr)
        return 2
    except GraphCacheError as error:
        print(f"datasetequity: error: {printable(error.strerror)}", file=sys.stderr)
        return 3
    except StorageError as error:
        print(f"datasetequity: error: {printable(error)}{_kept(args, ': run the same command again to resume')}", file=sys.stderr)
        return 3
    except OSError as error:
        print(f"datasetequity: error: {_os_error_text(error, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        if interrupt.args:  # the command said what it kept
            print(f"datasetequity: {printable(interrupt.args[0])}; run the same command to resume", file=sys.stderr)
        elif args.command == "score":
            print(f"datasetequity: interrupted; nothing written (the new embeddings are kept in {printable(args.bank)}'s "
                  "store), run the same command to resume", file=sys.stderr)
        else:
            print(f"datasetequity: interrupted{_kept(args, ', run the same command to resume') or '; nothing was written'}",
                  file=sys.stderr)
        return 130


def _kept(args, then: str) -> str:
    """What an interrupted or failed run keeps for the next one: the embeddings in ``--out``'s
    store, when this command embeds and something was embedded; else nothing to say."""
    from pathlib import Path

    from .text import printable

    out = getattr(args, "out", None)
    if out is None or args.command not in _EMBEDDING_COMMANDS or not any(Path(out, "store").glob("*/shard-*.parquet")):
        return ""
    return f"; what was embedded is kept in {printable(out)}{then}"


def _is_output(path, out) -> bool:
    """Whether ``path`` is ``--out`` or inside it (or a temporary file beside it: ``.<name>.*``)."""
    from pathlib import Path

    if out is None:
        return False
    path, out = Path(path).absolute(), Path(out).absolute()
    return path == out or out in path.parents or (path.parent == out.parent and path.name.startswith(f".{out.name}."))


def _os_error_text(error: OSError, args) -> str:
    """An input that cannot be read, or an output that cannot be written (a folder where a file
    should be, a read-only folder, a full disk, the file size limit), in one line naming it."""
    import errno

    from .text import printable

    out = getattr(args, "out", None)
    output = error.filename is None or _is_output(error.filename, out)
    if error.filename is not None:
        where = f"{printable(error.filename)}: "
    else:
        where = f"writing into {printable(out)}: " if out is not None else ""
    hint = ""
    if error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        room = "raise the file size limit (ulimit -f)" if error.errno == errno.EFBIG else "free some space"
        hint = f"; {room} and run the same command again{_kept(args, ' and reused')}"
    elif error.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
        hint = ("; write the outputs to a folder you may write to (--out)" if output
                else "; this input cannot be read: check its permissions")
    return f"{where}{error.strerror or error}{hint}"
