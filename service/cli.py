"""``rice`` console script: the engine's commands plus the service's."""

from __future__ import annotations

import sys

from rice_engine.cli import main as engine_main

SERVICE_COMMANDS = [
    "service.serve_cli",   # rice serve
    "service.client_cli",  # rice client | demo
    "service.loadtest",    # rice loadtest
    "service.bench",       # rice bench-service
    "service.bag_cli",     # rice bag
]


def main(argv: list[str] | None = None) -> int:
    return engine_main(argv, extra_modules=SERVICE_COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
