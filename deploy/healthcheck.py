#!/usr/bin/env python3
"""Container health check: GET a probe path of the local RICE server, exit 0 if it answers 2xx.

Used by the image's ``HEALTHCHECK`` (``rice-healthcheck /healthz``), so it needs
nothing beyond the standard library (no curl in the image). It reads the same
``RICE_*`` variables as the server: ``RICE_HTTP_PORT`` (default 8080),
``RICE_TLS_CERT_FILE`` (set: probe over HTTPS, certificate not verified — it is
loopback), ``RICE_API_KEY`` with ``RICE_PUBLIC_PROBES=false`` (send the key).

Usage: ``rice-healthcheck [PATH] [--timeout S]``; exit 0 healthy, 1 not.
"""

from __future__ import annotations

import argparse
import os
import ssl
import sys
import urllib.error
import urllib.request

DEFAULT_HTTP_PORT = 8080  # service.config.Settings.http_port (checked by tests/test_deploy.py)


def probe_url(path: str, env: "os._Environ[str] | dict[str, str]") -> str:
    scheme = "https" if env.get("RICE_TLS_CERT_FILE") else "http"
    port = int(env.get("RICE_HTTP_PORT") or DEFAULT_HTTP_PORT)
    return f"{scheme}://127.0.0.1:{port}{path if path.startswith('/') else '/' + path}"


def check(path: str = "/healthz", timeout_s: float = 3.0, env=None) -> tuple[bool, str]:
    """(healthy, one-line reason) for one GET of ``path`` on the local server."""
    env = os.environ if env is None else env
    url = probe_url(path, env)
    req = urllib.request.Request(url, method="GET")
    key = env.get("RICE_API_KEY")
    if key and env.get("RICE_PUBLIC_PROBES", "true").strip().lower() in ("0", "false", "no", "off"):
        req.add_header("X-API-Key", key)
    ctx = None
    if url.startswith("https"):
        ctx = ssl.create_default_context()
        ctx.check_hostname = False
        ctx.verify_mode = ssl.CERT_NONE
    try:
        with urllib.request.urlopen(req, timeout=timeout_s, context=ctx) as resp:
            return 200 <= resp.status < 300, f"{url} -> {resp.status}"
    except urllib.error.HTTPError as e:
        return False, f"{url} -> {e.code}"
    except (OSError, ValueError) as e:
        return False, f"{url} -> {type(e).__name__}: {e}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rice-healthcheck", description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", default="/healthz")
    ap.add_argument("--timeout", type=float, default=3.0, help="seconds (default 3)")
    args = ap.parse_args(argv)
    ok, reason = check(args.path, args.timeout)
    print(("healthy: " if ok else "unhealthy: ") + reason)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
