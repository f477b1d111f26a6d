"""The ``annmpc`` command line. Bad input -> one-line error on stderr, exit status 2.

Each command lives in a module of this package with ``register(subparsers)``; a module imports
what its command needs when the command runs, never when the parser is built, so ``annmpc
--help`` (and every command's start) costs an argparse and no numpy.
"""
from __future__ import annotations

import importlib
import sys

from .. import __version__, single_threaded_blas
from ..errors import ConfigError
from .common import Parser

# Modules that add subcommands (each defines ``register(subparsers)``), in help order.
COMMAND_MODULES: tuple = ("simulate", "learn", "firmware", "reproduce", "sil", "selftest", "budget", "importing",
                          "exporting")
# Which module registers each command: a command's start-up builds only its own module's parsers
# (a test checks this map against what the modules register).
COMMAND_MODULE: dict = {
    "simulate": "simulate", "verify-expert": "simulate", "dataset": "learn", "train": "learn",
    "firmware": "firmware", "reproduce": "reproduce", "sweep": "reproduce", "sil": "sil",
    "selftest": "selftest", "pil-host": "selftest", "budget": "budget", "import": "importing",
    "export": "exporting",
}


def build_parser(command: str | None = None) -> Parser:
    """The whole parser, or with ``command`` (a known command name) only the parsers of the
    module that registers it: what ``main`` builds when the command is on the line."""
    p = Parser(
        prog="annmpc",
        description="Neural-network MPC of a three-phase inverter with LC filter: simulate the plant, "
                    "run the paper's FS-MPC expert, train the MLP, generate embedded C and check it.")
    p.add_argument("--version", action="version", version=f"annmpc {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    mods = (COMMAND_MODULE[command],) if command in COMMAND_MODULE else COMMAND_MODULES
    for mod in mods:
        importlib.import_module(f"{__name__}.{mod}").register(sub)
    return p


def main(argv=None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:
        # the reader of stdout left (`annmpc budget | head`): stop quietly with SIGPIPE's status, as
        # a C tool would; stdout goes to /dev/null so the interpreter's last flush cannot fail again
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _main(argv) -> int:
    single_threaded_blas()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv else None)
    a = parser.parse_args(argv)
    if not getattr(a, "func", None):
        parser.print_help()
        return 2
    try:
        return int(a.func(a) or 0)
    except ConfigError as e:
        print(f"annmpc {a.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("annmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
