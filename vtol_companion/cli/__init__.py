"""`vtol-companion` entry point.

Subcommands live in ``cmd_<name>.py`` modules of this package, each exposing ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. They are discovered by name, so adding a command is
adding a file. Heavy imports (sympy, osqp, pymavlink) happen inside ``run``, and a command line builds only
its own subcommand's options (``bench``'s import the benchmark modules), so a command starts fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from collections.abc import Callable, Sequence

from vtol_companion import __version__
from vtol_companion.errors import VtolError

PROG = "vtol-companion"


def _commands() -> list:
    mods = []
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name.startswith("cmd_"):
            mods.append(importlib.import_module(f"{__name__}.{info.name}"))
    return mods


def build_parser(command: str | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The whole parser; with ``command`` only that subcommand's options are added (the others keep their name
    and help; ``""``: none, enough for the top-level ``--help``): ``bench``'s options import every benchmark
    module, ~0.5 s that ``run`` should not pay."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    table = {}
    for mod in _commands():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        if command is None or command == mod.NAME:
            mod.add_arguments(p)
        table[mod.NAME] = mod
    return parser, table


def dispatch(prog: str, command: str, call: Callable[[], int | None]) -> int:
    """Run one subcommand as every console script of the project does (``vtol-companion``, ``vtol-log``).

    A :class:`VtolError` is one line ``PROG CMD: error: ...`` and exit 2; Ctrl-C is exit 130; a reader that
    left the pipe (``| head``) ends the command quietly with exit 0.
    """
    try:
        return int(call() or 0)
    except VtolError as exc:
        print(f"{prog} {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog} {command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout goes to /dev/null so that the interpreter's final flush does not report the broken pipe
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    parser, table = build_parser(next((w for w in words if not w.startswith("-")), ""))
    args = parser.parse_args(argv)
    return dispatch(PROG, args.command, lambda: table[args.command].run(args))


if __name__ == "__main__":
    sys.exit(main())
