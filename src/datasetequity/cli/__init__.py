"""Command line: thin parsing around the pipeline functions, plus printed summaries.

:mod:`.parser` builds the parser, :mod:`.config` reads and writes TOML, :mod:`.commands` runs each
command, :mod:`.summary` prints what a run found; :func:`main` ties them together."""

from __future__ import annotations

import contextlib
import sys

from .commands import COMMANDS
from .config import load_config, subparser
from .parser import build_parser
from .text import printable

__all__ = ["build_parser", "main"]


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
    from .._threads import prefer_passive_omp_wait

    prefer_passive_omp_wait()  # before torch loads: a busy machine must not lose its cores to spinning threads

    parser = build_parser()
    args = parser.parse_args(argv)
    with _shown_logs(args.verbose, getattr(args, "quiet", False)):
        return _run_command(parser, args, argv)


def _run_command(parser, args, argv) -> int:
    from .._lock import RunLockedError
    from ..locations import StorageError

    config = load_config(args.config, subparser(parser, args.command)) if getattr(args, "config", None) else {}
    preset = args.defaults if getattr(args, "defaults", None) is not None else config.get("defaults")
    if config or preset is not None:
        # A preset changes defaults only: config keys override it, command-line flags override both.
        from ..presets import preset_options

        sub = subparser(parser, args.command)
        dests = set(sub.options)
        defaults = {k: v for k, v in preset_options(preset).items() if k in dests} if preset is not None else {}
        sub.set_defaults(**{**defaults, **config})
        args = parser.parse_args(argv)
    runner = COMMANDS[args.command]
    try:
        return runner(args)
    except (ValueError, TypeError, FileNotFoundError, NotADirectoryError, KeyError, ImportError, RunLockedError, MemoryError) as error:
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"datasetequity: error: {printable(message)}", file=sys.stderr)
        return 2
    except StorageError as error:
        out = getattr(args, "out", None)
        kept = f"; what was embedded is kept in {printable(out)}: run the same command again to resume" if out else ""
        print(f"datasetequity: error: {printable(error)}{kept}", file=sys.stderr)
        return 3
    except OSError as error:
        # An output that cannot be written: --out a file, a read-only folder, a full disk.
        import errno

        where = f"{printable(error.filename)}: " if error.filename else ""
        hint = ""
        if error.errno in (errno.ENOSPC, errno.EDQUOT):
            hint = "; free some space and run the same command again (what was embedded is kept and reused)"
        elif error.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
            hint = "; write the outputs to a folder you may write to (--out)"
        print(f"datasetequity: error: {where}{error.strerror or error}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        out = getattr(args, "out", None)
        if interrupt.args:  # the command said what it kept
            print(f"datasetequity: {printable(interrupt.args[0])}; run the same command to resume", file=sys.stderr)
            return 130
        if args.command == "score":
            print(f"datasetequity: interrupted; nothing written (the new embeddings are kept in {printable(args.bank)}'s "
                  "store), run the same command to resume", file=sys.stderr)
            return 130
        kept = f"; what was embedded is kept in {printable(out)}, run the same command to resume" if out else ""
        print(f"datasetequity: interrupted{kept}", file=sys.stderr)
        return 130
