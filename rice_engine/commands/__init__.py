"""The engine's subcommands of the ``rice`` command line, apart from the method.

Each command lives in its own module of this package, which exposes ``register(subparsers)``
adding one subparser whose ``func`` default runs it. Modules are listed here,
so one file names every command; ``service.cli`` adds the service's own.
Nothing else under ``rice_engine/`` imports a command (tests/test_import_ties.py).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import TextIO

ENGINE_COMMANDS = [
    "rice_engine.commands.evaluate",  # rice eval
    "rice_engine.commands.data",      # rice data synth | assets | preview
    "rice_engine.commands.refine",    # rice refine
    "rice_engine.commands.segment",   # rice segment
    "rice_engine.commands.train",     # rice train
    "rice_engine.commands.bench",     # rice bench
]


def register_all(sub: argparse._SubParsersAction, modules: list[str]) -> None:
    for name in modules:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # command not built yet
                continue
            raise
        mod.register(sub)


def build_parser(extra_modules: list[str] = ()) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rice", description="RICE instance-mask refinement: engine and service")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register_all(sub, ENGINE_COMMANDS + list(extra_modules))
    return parser


LOGGED_PROGRESS_S = "30"  # seconds between progress-bar updates when stderr is a file or a pipe


def quiet_progress_when_logged(stream: TextIO) -> None:
    """Progress bars redraw up to ten times a second; on a terminal that is one line, in a log file
    (``nohup rice train … > log``) it is megabytes of carriage returns. When ``stream`` is not a
    terminal, every bar updates at most every ``LOGGED_PROGRESS_S`` seconds (tqdm reads
    ``TQDM_MININTERVAL``; a value the caller set is kept)."""
    isatty = getattr(stream, "isatty", None)
    if not (isatty and isatty()):
        os.environ.setdefault("TQDM_MININTERVAL", LOGGED_PROGRESS_S)


def main(argv: list[str] | None = None, extra_modules: list[str] = ()) -> int:
    quiet_progress_when_logged(sys.stderr)
    parser = build_parser(extra_modules)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    rc = args.func(args)
    return int(rc or 0)
