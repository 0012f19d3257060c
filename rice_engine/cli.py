"""The engine's subcommands of the ``rice`` command line.

Each command lives in its own module, which exposes ``register(subparsers)``
adding one subparser whose ``func`` default runs it. Modules are listed here,
so one file names every command; ``service.cli`` adds the service's own.
"""

from __future__ import annotations

import argparse
import importlib

ENGINE_COMMANDS = [
    "rice_engine.evaluate",       # rice eval
    "rice_engine.data.cli",       # rice data synth | preview
    "rice_engine.refine_cli",     # rice refine
    "rice_engine.initial",        # rice segment
    "rice_engine.train.cli",      # rice train
    "rice_engine.bench",          # rice bench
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
