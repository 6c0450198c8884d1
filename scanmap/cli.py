"""The ``scanmap`` command: a thin layer that maps options onto the pipelines.

Each sub-command is a module in :mod:`scanmap.commands` (module ``tracker_check`` is the command
``tracker-check``) with ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``. Command modules
import heavy libraries inside ``run`` so that ``scanmap --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from scanmap import __version__
from scanmap.errors import ScanmapError


class _StderrFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.lower()}: {record.getMessage()}"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the message (tests and callers swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def _setup_logging(verbose: int) -> None:
    logger = logging.getLogger("scanmap")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        h = _StderrHandler()
        h.setFormatter(_StderrFormatter())
        logger.addHandler(h)
    logger.setLevel(logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)


def _command_modules():
    import scanmap.commands as pkg

    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield info.name.rstrip("_").replace("_", "-"), f"scanmap.commands.{info.name}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scanmap", description="Map a robot cell with a tracked ToF camera "
                                     "and export its obstacles for motion planners.")
    parser.add_argument("--version", action="version", version=f"scanmap {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more messages (-vv for debug)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in _command_modules():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except ScanmapError as exc:
        # one line whatever a message carries (library messages are one line; the fuzz tests check them)
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except MemoryError:
        if args.debug:
            raise
        print("error: out of memory (rerun as scanmap --debug ... for the traceback; SCANMAP_MAX_ARRAY_BYTES "
              "sets the budget input-sized arrays are checked against)", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # the last line of defence: a bug, not bad input the code knows about
        if args.debug:
            raise
        msg = " ".join(str(exc).split())
        msg = msg if len(msg) <= 300 else msg[:300] + "..."
        print(f"error: internal error: {type(exc).__name__}{': ' + msg if msg else ''} "
              f"(rerun as scanmap --debug ... for the traceback; please report it)", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
