"""``rice serve``: REST + gRPC in one process; every setting is a flag (``--http-port`` ↔ ``RICE_HTTP_PORT``)."""

from __future__ import annotations

import argparse
import asyncio
import sys
import typing
from typing import Any, Optional

from pydantic import ValidationError

from .config import Settings


def _flag_type(annotation: Any):
    """(argparse type, choices, is_bool) for a Settings field annotation."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    base = args[0] if typing.get_origin(annotation) is typing.Union and args else annotation
    if typing.get_origin(base) is typing.Literal:
        return str, list(typing.get_args(base)), False
    if base is bool:
        return None, None, True
    return (base if base in (int, float) else str), None, False


def add_settings_flags(p: argparse.ArgumentParser) -> None:
    for name, f in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        typ, choices, is_bool = _flag_type(f.annotation)
        help_ = f"{f.description or ''} (env RICE_{name.upper()}; default {f.default!r})"
        if is_bool:
            p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_)
        else:
            p.add_argument(flag, dest=name, type=typ, choices=choices, default=None, help=help_,
                           metavar=name.upper() if not choices else None)


def settings_from_args(args: argparse.Namespace) -> Settings:
    given = {k: getattr(args, k) for k in Settings.model_fields if getattr(args, k, None) is not None}
    return Settings(**given)


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the refinement service (REST + gRPC)",
                              description=__doc__)
    add_settings_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except ValidationError as e:
        print(f"rice serve: invalid settings:\n{e}", file=sys.stderr)
        return 2
    return serve(settings)


def serve(settings: Settings, slots: Optional[list[str]] = None) -> int:
    from .logs import setup_logging
    from .server import RiceServer

    setup_logging(settings.log_level, settings.log_format)

    async def main() -> None:
        server = RiceServer(settings, slots)
        await server.run()

    asyncio.run(main())
    return 0
