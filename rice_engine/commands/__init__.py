"""The engine's subcommands of the ``rice`` command line, apart from the method.

Each command lives in its own module of this package, which exposes ``register(subparsers)``
adding one subparser whose ``func`` default runs it. Modules are listed here,
so one file names every command; ``service.cli`` adds the service's own.
Nothing else under ``rice_engine/`` imports a command (tests/test_import_ties.py).
"""

from __future__ import annotations

import argparse
import importlib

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


def main(argv: list[str] | None = None, extra_modules: list[str] = ()) -> int:
    parser = build_parser(extra_modules)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    rc = args.func(args)
    return int(rc or 0)
