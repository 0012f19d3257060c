"""The ROS-free core of the node: newest-frame mailbox, the refinement thread, retries and statistics.

A ROS adapter (:mod:`rice_ros.node` for ROS 1; a ROS 2 one would be as small) turns its messages into
:class:`FrameIn` with :mod:`rice_ros.convert`, calls :meth:`Bridge.submit` from its subscriber callback
and publishes what :meth:`Bridge` hands to ``on_result``. Nothing here imports ROS.

- **Newest frame only.** :class:`LatestSlot` holds one frame; a frame that arrives while the service
  is still busy with the previous one replaces the waiting one (counted in ``dropped``), so a slow
  service drops old frames instead of queueing them and the lag stays one refinement long.
- **Service down or overloaded.** A refused call (``Overloaded``, ``Unavailable``: queue full, no
  healthy worker, draining, connection refused) is logged, waited out for the server's retry hint
  (``retry_after_s``), or without one an exponential back-off capped at ``retry_max_s``, and retried with the
  newest frame then waiting (the held one if none came). A dropped connection gets a new channel, so
  the node is back as soon as the server is. Other failures (bad input, deadline) drop that frame.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional

import numpy as np

from rice_client import BUDGET_FIELDS, TREE_FIELDS, ConnectionFailed, GrpcClient, RefineOutput, RiceError
from rice_client.errors import BadInput, Overloaded, Unavailable

SEGMENTERS = ("auto", "local", "service")


@dataclass
class FrameIn:
    """One synchronised RGB-D frame, converted (:mod:`rice_ros.convert`)."""

    rgb: np.ndarray  # uint8 H×W×3 RGB
    depth: np.ndarray  # float32 metres H×W, or uint16 H×W in units of depth_scale (sent as a PNG)
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy
    initial: Optional[np.ndarray] = None  # uint16 H×W; None: the segmenter makes one
    depth_scale: Optional[float] = None  # metres per unit of a uint16 depth
    header: Any = None  # the RGB message's header, handed back with the result
    stamp_s: float = 0.0  # the header's stamp (seconds, ROS time)
    received: float = field(default_factory=time.monotonic)


@dataclass
class Settings:
    target: str = "127.0.0.1:50051"
    api_key: Optional[str] = None
    tls: bool = False
    deadline_ms: float = 5000.0  # the refinement budget; the gRPC deadline is this + timeout_margin_s
    timeout_margin_s: float = 2.0
    seed: int = 0
    params: dict[str, Any] = field(default_factory=dict)  # tree / budget fields (rice_client.TREE_FIELDS, …)
    segmenter: str = "auto"  # without an initial segmentation: local | service | auto (local when installed)
    retry_min_s: float = 0.2  # back-off after a refusal without a retry hint: doubles up to retry_max_s
    retry_max_s: float = 5.0
    log_every_s: float = 10.0  # how often a persisting outage is logged again

    def __post_init__(self) -> None:
        known = set(TREE_FIELDS) | set(BUDGET_FIELDS) - {"deadline_ms"}
        unknown = sorted(set(self.params) - known)
        if unknown:
            raise ValueError(f"unknown tree parameters {unknown}; known: {sorted(known)}")
        if self.segmenter not in SEGMENTERS:
            raise ValueError(f"segmenter: one of {SEGMENTERS}, got {self.segmenter!r}")
        if not self.deadline_ms > 0:
            raise ValueError(f"deadline_ms must be > 0, got {self.deadline_ms}")


class LatestSlot:
    """A mailbox of one: :meth:`put` replaces what waits (returns True then), :meth:`take` empties it."""

    def __init__(self) -> None:
        self._item: Any = None
        self._cv = threading.Condition()

    def put(self, item: Any) -> bool:
        with self._cv:
            replaced = self._item is not None
            self._item = item
            self._cv.notify()
            return replaced

    def take(self, timeout: Optional[float] = None) -> Any:
        with self._cv:
            if self._item is None:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            return item

    def wake(self) -> None:
        with self._cv:
            self._cv.notify_all()


def local_segmenter() -> Optional[Callable[[FrameIn], np.ndarray]]:
    """The bundled classical segmenter (``rice_engine.initial.segment``: numpy, OpenCV, SciPy; no torch) when
    ``rice_engine`` is importable here, else None."""
    try:
        from rice_engine.initial import segment
        from rice_engine.types import Frame, Intrinsics
    except ImportError:
        return None

    def run(f: FrameIn) -> np.ndarray:
        depth = f.depth if f.depth.dtype == np.float32 else \
            f.depth.astype(np.float32) * np.float32(f.depth_scale or 0.001)
        return segment(Frame(rgb=f.rgb, depth=depth, intrinsics=Intrinsics(*f.intrinsics))).astype(np.uint16)

    return run


class Bridge:
    """Refines the newest submitted frame over gRPC on its own thread and hands each result to ``on_result``.

    ``on_result(frame, output, info)``: ``info`` has ``latency_s`` (the call), ``lag_s`` (``now()`` − the
    frame's stamp, i.e. camera to result), ``dropped`` and ``refined`` so far. ``now`` is the adapter's clock
    (ROS time); ``log`` a :class:`logging.Logger`-like object.
    """

    def __init__(self, settings: Settings, on_result: Callable[[FrameIn, RefineOutput, dict], None], *,
                 log: Any = None, now: Callable[[], float] = time.time):
        self.settings, self.on_result, self.now = settings, on_result, now
        self.log = log or logging.getLogger("rice_ros")
        self.slot = LatestSlot()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._client: Optional[GrpcClient] = None
        self._thread: Optional[threading.Thread] = None
        self._segment = None if settings.segmenter == "service" else local_segmenter()
        if settings.segmenter == "local" and self._segment is None:
            raise RuntimeError("segmenter=local needs rice_engine (pip install the rice-service package beside "
                               "rice-client), or subscribe to an initial segmentation")
        self.counts = {"received": 0, "refined": 0, "dropped": 0, "failed": 0, "retries": 0, "overloaded": 0,
                       "unavailable": 0}
        self.last: dict[str, Any] = {"latency_s": None, "lag_s": None, "error": None}
        self._down_since: Optional[float] = None
        self._last_logged = 0.0

    @property
    def segmenter(self) -> str:
        """Who makes a missing initial segmentation: ``local`` (here) or ``service``."""
        return "service" if self._segment is None else "local"

    # ------------------------------------------------------------------ life cycle
    def start(self) -> "Bridge":
        self._thread = threading.Thread(target=self._run, name="rice-refine", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self.slot.wake()
        if self._thread is not None:
            self._thread.join(timeout)
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None

    # ------------------------------------------------------------------ input
    def submit(self, frame: FrameIn) -> None:
        """Hand over a frame (never blocks): it replaces the frame waiting, if any."""
        with self._lock:
            self.counts["received"] += 1
        if self.slot.put(frame):
            with self._lock:
                self.counts["dropped"] += 1

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {**self.counts, **self.last, "target": self.settings.target,
                    "service_down_s": None if self._down_since is None else time.monotonic() - self._down_since}

    # ------------------------------------------------------------------ the call
    def client(self) -> GrpcClient:
        with self._lock:
            if self._client is None:
                s = self.settings
                self._client = GrpcClient(s.target, api_key=s.api_key or None, tls=s.tls)
            return self._client

    def _reset_client(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None

    def initial_for(self, frame: FrameIn) -> Optional[np.ndarray]:
        if frame.initial is not None or self._segment is None:
            return frame.initial  # None: the service is asked to segment (segmenter=service)
        return self._segment(frame)

    def refine(self, frame: FrameIn) -> RefineOutput:
        """One call to the service for ``frame`` (raises a :class:`rice_client.RiceError`); thread-safe."""
        s = self.settings
        initial = self.initial_for(frame)
        opts: dict[str, Any] = dict(intrinsics=frame.intrinsics, seed=s.seed, deadline_ms=s.deadline_ms,
                                    timeout_s=s.deadline_ms / 1000.0 + s.timeout_margin_s)
        if s.params:
            opts["params"] = dict(s.params)
        if frame.depth.dtype == np.uint16:
            opts["depth_scale"] = frame.depth_scale if frame.depth_scale is not None else 0.001
        try:
            return self.client().refine(rgb=frame.rgb, depth=frame.depth, initial=initial, **opts)
        except ConnectionFailed:
            self._reset_client()  # a fresh channel: no reconnect back-off between the server and us
            raise

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.slot.take(timeout=0.2)
            if frame is not None:
                self._process(frame)

    def _process(self, frame: FrameIn) -> None:
        backoff = self.settings.retry_min_s
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                out = self.refine(frame)
            except (Overloaded, Unavailable) as e:
                kind = "overloaded" if isinstance(e, Overloaded) else "unavailable"
                # the server's hint when it gives one (capped at a minute), else the back-off
                wait = min(max(e.retry_after_s, 0.01), 60.0) if e.retry_after_s else max(backoff, 0.01)
                backoff = min(backoff * 2.0, self.settings.retry_max_s)
                with self._lock:
                    self.counts[kind] += 1
                    self.counts["retries"] += 1
                    self.last["error"] = f"{type(e).__name__}: {e.message}"
                    first = self._down_since is None
                    if first:
                        self._down_since = t0
                self._log_outage(first, e, wait)
                if self._stop.wait(wait):
                    return
                newer = self.slot.take(timeout=0)
                if newer is not None:  # the held frame is older than what the camera sent meanwhile
                    with self._lock:
                        self.counts["dropped"] += 1
                    frame = newer
                continue
            except RiceError as e:
                with self._lock:
                    self.counts["failed"] += 1
                    self.last["error"] = f"{type(e).__name__}: {e.message}"
                if isinstance(e, BadInput) and e.field == "initial" and frame.initial is None:
                    self._throttled_error(f"the service needs an initial segmentation: subscribe to one "
                                          f"(~use_initial) or install rice_engine for ~segmenter:=local ({e.message})")
                else:
                    self._throttled_error(f"frame at {frame.stamp_s:.3f} failed: {type(e).__name__}: {e.message}")
                return
            except Exception as e:  # noqa: BLE001 - a bug in conversion or the segmenter must not kill the thread
                with self._lock:
                    self.counts["failed"] += 1
                    self.last["error"] = f"{type(e).__name__}: {e}"
                self.log.exception("frame at %.3f failed", frame.stamp_s)
                return
            latency = time.monotonic() - t0
            with self._lock:
                if self._down_since is not None:
                    self.log.info("service %s answers again after %.1f s", self.settings.target,
                                  time.monotonic() - self._down_since)
                    self._down_since = None
                self.counts["refined"] += 1
                lag = self.now() - frame.stamp_s if frame.stamp_s else None
                self.last.update(latency_s=latency, lag_s=lag, error=None)
                info = {"latency_s": latency, "lag_s": lag, "dropped": self.counts["dropped"],
                        "refined": self.counts["refined"]}
            try:
                self.on_result(frame, out, info)
            except Exception:  # noqa: BLE001
                self.log.exception("publishing the result of the frame at %.3f failed", frame.stamp_s)
            return

    def _log_outage(self, first: bool, e: RiceError, wait: float) -> None:
        now = time.monotonic()
        if first or now - self._last_logged >= self.settings.log_every_s:
            self._last_logged = now
            self.log.warning("service %s refused a frame (%s: %s); retrying in %.2f s, keeping only the newest frame",
                             self.settings.target, type(e).__name__, e.message, wait)

    def _throttled_error(self, msg: str) -> None:
        now = time.monotonic()
        if now - self._last_logged >= self.settings.log_every_s or self.counts["failed"] <= 1:
            self._last_logged = now
            self.log.error(msg)


def settings_from_params(p: Mapping[str, Any]) -> Settings:
    """:class:`Settings` from a flat parameter dict (the node's private ROS parameters)."""
    tree = dict(p.get("tree") or {})
    kw = {k: p[k] for k in ("target", "api_key", "tls", "deadline_ms", "timeout_margin_s", "seed", "segmenter",
                            "retry_min_s", "retry_max_s", "log_every_s") if k in p and p[k] is not None}
    if "seed" in kw:
        kw["seed"] = int(kw["seed"])
    for k in ("deadline_ms", "timeout_margin_s", "retry_min_s", "retry_max_s", "log_every_s"):
        if k in kw:
            kw[k] = float(kw[k])
    return Settings(params=tree, **kw)
