"""One process, one event loop: uvicorn (REST) + grpc.aio (gRPC) + the worker pool.

Shutdown (SIGTERM/SIGINT, or :meth:`RiceServer.shutdown`):
1. readiness flips at once (``/readyz`` 503, gRPC health NOT_SERVING), new
   requests get 503 / UNAVAILABLE "draining" with a retry hint;
2. queued and running requests may finish for up to ``drain_timeout_s``;
   what is left is answered 503 / UNAVAILABLE "draining" (retry elsewhere);
3. the gRPC and HTTP servers close, the workers stop, the process exits —
   within ``drain_timeout_s`` + a few seconds (keep the sum below
   Kubernetes' ``terminationGracePeriodSeconds``, 30 s by default).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
import threading
import time
from typing import Optional

import uvicorn

from .api import create_app
from .config import Settings
from .grpc import GrpcServer
from .metrics import ServiceMetrics
from .pipeline.core import RefineCore
from .runtime.pool import WorkerPool

log = logging.getLogger("rice.server")


def listen_socket(host: str, port: int) -> socket.socket:
    """The REST listening socket (non-blocking, backlog 2048) whose accepted connections have TCP_NODELAY.

    proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY on accepted sockets only when the
    listening socket says it is TCP. With proto 0, Nagle's algorithm held back the end of every
    response until the client's delayed ACK (about 40 ms per REST request, measured)."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(fam, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # inherited by accepted sockets on Linux
    sock.bind((host, port))
    sock.listen(2048)
    sock.setblocking(False)
    return sock


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handlers: :class:`RiceServer` orchestrates shutdown."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield


class RiceServer:
    def __init__(self, settings: Settings, slots: Optional[list[str]] = None):
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.pool = WorkerPool(settings, self.metrics, on_change=self._pool_changed, slots=slots)
        self.core = RefineCore(settings, self.pool, self.metrics)  # the pipeline both front ends share
        self.app = create_app(settings, self.pool, self.metrics, self.core)
        self.grpc = GrpcServer(settings, self.pool, self.metrics, self.core)
        self.http_port: Optional[int] = None
        self.grpc_port: Optional[int] = None
        self._uvicorn: Optional[_Uvicorn] = None
        self._uvicorn_task: Optional[asyncio.Task] = None
        self._stopped = asyncio.Event()
        self._shutdown_task: Optional[asyncio.Task] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None

    def _pool_changed(self) -> None:
        if self._loop is not None:
            self._loop.create_task(self.grpc.update_health())

    async def start(self) -> None:
        """Bind both ports, spawn the workers, start serving (readiness follows the workers)."""
        s = self.settings
        self._loop = asyncio.get_running_loop()
        sock = listen_socket(s.host, s.http_port)
        self.http_port = sock.getsockname()[1]
        self.grpc_port = self.grpc.bind(s.host, s.grpc_port)
        await self.pool.start()
        await self.grpc.start()
        config = uvicorn.Config(self.app, log_config=None, access_log=False, lifespan="off",
                                timeout_graceful_shutdown=5, ssl_certfile=s.tls_cert_file, ssl_keyfile=s.tls_key_file,
                                limit_concurrency=None, timeout_keep_alive=5)
        logging.getLogger("uvicorn.access").disabled = True  # ObserveMiddleware logs each request, with its id
        self._uvicorn = _Uvicorn(config)
        self._uvicorn_task = asyncio.create_task(self._uvicorn.serve(sockets=[sock]), name="uvicorn")
        while not self._uvicorn.started:
            if self._uvicorn_task.done():
                self._uvicorn_task.result()
            await asyncio.sleep(0.01)
        log.info("serving", extra={"http_port": self.http_port, "grpc_port": self.grpc_port,
                                   "slots": self.pool.size, "engine": s.engine})

    def install_signal_handlers(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.request_shutdown, sig.name)

    def request_shutdown(self, reason: str = "requested") -> None:
        if self._shutdown_task is None:
            log.info("shutdown requested", extra={"reason": reason})
            self._shutdown_task = asyncio.get_running_loop().create_task(self.shutdown())

    async def shutdown(self) -> None:
        """Flip readiness, drain, stop servers and workers (see the module docstring)."""
        s = self.settings
        t0 = time.monotonic()
        self.pool.begin_drain()
        await self.grpc.update_health()
        left = await self.pool.drain(s.drain_timeout_s)
        log.info("drained", extra={"unfinished": left, "drain_s": round(time.monotonic() - t0, 3)})
        await self.grpc.stop(grace_s=1.0)
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
            if self._uvicorn_task is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self._uvicorn_task, timeout=7)
        await self.pool.close()
        log.info("stopped", extra={"shutdown_s": round(time.monotonic() - t0, 3)})
        self._stopped.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def run(self) -> None:
        """Start, serve until a signal, shut down."""
        await self.start()
        self.install_signal_handlers()
        await self.wait_stopped()


class ThreadedServer:
    """A :class:`RiceServer` on its own event loop in a background thread (tests, ``rice demo``)."""

    def __init__(self, settings: Settings, slots: Optional[list[str]] = None):
        self.settings = settings
        self.slots = slots
        self.server: Optional[RiceServer] = None
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="rice-server", daemon=True)

    def start(self, wait_ready_s: Optional[float] = 60.0) -> "ThreadedServer":
        self._thread.start()

        async def _start() -> RiceServer:
            srv = RiceServer(self.settings, self.slots)
            await srv.start()
            return srv

        self.server = self.call(_start())
        if wait_ready_s:
            if not self.call(self.server.pool.wait_ready(wait_ready_s)):
                raise TimeoutError(f"workers not ready after {wait_ready_s} s: {self.server.pool.snapshot()}")
        return self

    def call(self, coro, timeout: Optional[float] = None):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.server.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.server.grpc_port}"

    def stop(self) -> None:
        if self.server is not None:
            self.call(self.server.shutdown(), timeout=120)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)

    def __enter__(self) -> "ThreadedServer":
        return self if self.server is not None else self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
