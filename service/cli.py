"""``rice`` console script: the engine's commands plus the service's."""

from __future__ import annotations

import sys

from rice_engine.commands import main as engine_main

SERVICE_COMMANDS = [
    "service.serve_cli",   # rice serve
    "service.tools.client_cli",  # rice client | demo
    "service.tools.loadtest",    # rice loadtest
    "service.tools.bench",       # rice bench-service
    "service.tools.bag_cli",     # rice bag
]


def main(argv: list[str] | None = None) -> int:
    return engine_main(argv, extra_modules=SERVICE_COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
