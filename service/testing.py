"""A stand-in engine for tests, load tests and fault injection (no torch).

``RICE_ENGINE=service.testing:StubRefiner`` serves it. It honours the engine
contract (``load(weights=, device=)``, ``.version``, ``.device``,
``refine(frame, initial_labels, foreground, params) -> RefineResult``,
``assess(frame, labels, foreground, min_size) -> ScoreResult``), is a
deterministic function of its inputs and seed, and returns a partial result
when ``params.deadline_ms`` runs out.

Its ``weights`` argument is a comma-separated ``key=value`` list:
``load_s`` (seconds to sleep in ``load``), ``work_ms`` (compute time per
frame), ``fail_load`` (1: ``load`` raises), ``warmup_s`` (seconds the warm-up
inference takes; the worker reports ready only after it), ``fail_warmup``
(1: the warm-up raises a sticky CUDA error).

The GPU side of the engine contract, without a GPU: ``StubRefiner.bind_device(device)``
(the worker calls it before ``load``; the stub records the device, as the real engine
calls ``torch.cuda.set_device``), ``warm_up()`` (one inference before ready) and
``release_memory()`` (after an out-of-memory error; the stub records whether the
failed request's buffers were already freed when it was called, as
``torch.cuda.empty_cache`` can only return blocks no tensor holds).

Faults are asked for per request through the seed (``fault_seed(kind, ms)``):

- ``sleep``  — work for ``ms`` milliseconds (stops early, partial, at the deadline; stops on cancel)
- ``hang``   — sleep ``ms`` ignoring deadline and cancel (a stalled engine)
- ``raise``  — raise RuntimeError
- ``oom``    — raise an out-of-memory error like torch's
- ``exit``   — the process dies (``os._exit``)
- ``freeze`` — the process stops itself (SIGSTOP): no heartbeats
- ``input``  — raise InputError naming ``initial``
- ``illegal`` — work ``ms``, then raise torch's sticky CUDA error (``AcceleratorError``: illegal memory access)
- ``assert`` — work ``ms``, then raise a device-side assert (the same type)
- ``report`` — answer normally, with the stub's GPU-contract record in ``notes`` (JSON, see ``stub_report``)
"""

from __future__ import annotations

import json
import os
import signal
import time
import weakref
from typing import Any, Callable, Optional

import numpy as np

from rice_engine.types import (Frame, InputError, MissedRegion, ObjectInfo, RefineParams, RefineResult,
                               ScoredObject, ScoreResult, TreeStats, relabel_sequential, validate_labels)

FAULT_BASE = 10**12
FAULTS = {"sleep": 1, "hang": 2, "raise": 3, "oom": 4, "exit": 5, "freeze": 6, "input": 7, "illegal": 8,
          "assert": 9, "report": 10}
_KINDS = {v: k for k, v in FAULTS.items()}


def fault_seed(kind: str, ms: int = 0) -> int:
    """The seed that makes :class:`StubRefiner` inject fault ``kind`` (``ms`` is its duration)."""
    return FAULTS[kind] * FAULT_BASE + int(ms)


class OutOfMemoryError(RuntimeError):
    """Named like ``torch.cuda.OutOfMemoryError`` (the pool recognises the name)."""


class AcceleratorError(RuntimeError):
    """Named like ``torch.AcceleratorError`` (a RuntimeError), which torch raises for CUDA errors."""


# the messages torch gives for the two sticky CUDA errors a worker is most likely to meet
ILLEGAL_ADDRESS = ("CUDA error: an illegal memory access was encountered\n"
                   "CUDA kernel errors might be asynchronously reported at some other API call, so the stacktrace "
                   "below might be incorrect.\nFor debugging consider passing CUDA_LAUNCH_BLOCKING=1")
DEVICE_ASSERT = ("CUDA error: device-side assert triggered\n"
                 "CUDA kernel errors might be asynchronously reported at some other API call, so the stacktrace "
                 "below might be incorrect.\nFor debugging consider passing CUDA_LAUNCH_BLOCKING=1")


class _DeviceBuffer:
    """Stands for the tensors a failed request held (weak-referenced to see when they are freed)."""

    def __init__(self, nbytes: int):
        self.data = bytearray(nbytes)


def stub_report(result: RefineResult) -> dict[str, Any]:
    """The GPU-contract record a ``report`` request carries in its notes."""
    for n in result.notes:
        if n.startswith("stub-report "):
            return json.loads(n[len("stub-report "):])
    raise ValueError("not a report result")


def _parse_weights(weights: Optional[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in (weights or "").split(","):
        if "=" in item:
            k, v = item.split("=", 1)
            out[k.strip()] = float(v)
    return out


class StubRefiner:
    """Relabels the initial segmentation (a seed-dependent permutation of ids 1..N)."""

    bound_device: Optional[str] = None  # set by bind_device (one engine per worker process)

    def __init__(self, device: str, work_ms: float, opts: Optional[dict[str, float]] = None):
        self.device = device
        self.version = "stub-1"
        self.work_ms = work_ms
        self.opts = opts or {}
        self.warmed_up = False
        self.warm_up_s = 0.0
        self.refines = 0
        self.bound_at_load = type(self).bound_device
        self._held: list[weakref.ref] = []  # the last failed request's buffers
        self.releases: list[dict[str, Any]] = []

    @classmethod
    def bind_device(cls, device: str) -> str:
        """What the real engine does with ``torch.cuda.set_device(N)``: recorded, nothing else."""
        cls.bound_device = device
        return f"{device} (stub)"

    @classmethod
    def load(cls, weights: Optional[str] = None, device: str = "cpu") -> "StubRefiner":
        opts = _parse_weights(weights)
        if opts.get("fail_load"):
            raise RuntimeError("stub engine asked to fail while loading")
        time.sleep(opts.get("load_s", 0.0))
        return cls("cpu" if device == "auto" else device, opts.get("work_ms", 0.0), opts)

    def warm_up(self) -> None:
        """One inference on a small frame, as the real engine's warm-up (``warmup_s`` long)."""
        t = time.perf_counter()
        if self.opts.get("fail_warmup"):
            raise AcceleratorError(ILLEGAL_ADDRESS)
        rgb, depth, initial, intr = synthetic_frame(24, 32, 2)
        from rice_engine.types import Intrinsics

        self.refine(Frame(rgb, depth=depth, intrinsics=Intrinsics(*intr)), initial)
        time.sleep(self.opts.get("warmup_s", 0.0))
        self.warmed_up = True
        self.warm_up_s = time.perf_counter() - t

    def release_memory(self) -> None:
        """Called by the worker after an out-of-memory error: records whether the failed request's
        buffers were already gone (the real engine empties torch's CUDA cache here)."""
        alive = sum(1 for r in self._held if r() is not None)
        self.releases.append({"held": len(self._held), "still_alive": alive})
        self._held = []

    def _report(self) -> dict[str, Any]:
        return {"device": self.device, "bound_device": type(self).bound_device, "bound_at_load": self.bound_at_load,
                "warmed_up": self.warmed_up, "warm_up_s": self.warm_up_s, "refines": self.refines,
                "releases": self.releases, "pid": os.getpid()}

    def refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               params: RefineParams = RefineParams(), should_stop: Optional[Callable[[], bool]] = None) -> RefineResult:
        t0 = time.perf_counter()
        self.refines += 1
        kind, ms = _KINDS.get(params.seed // FAULT_BASE, None), params.seed % FAULT_BASE
        work = self.work_ms if kind is None else (ms if kind in ("sleep", "illegal", "assert") else 0)
        partial = self._work(work, params, should_stop)
        if kind == "hang":
            time.sleep(ms / 1000.0)
        elif kind == "raise":
            raise RuntimeError("stub engine asked to raise")
        elif kind == "oom":
            # the request's "tensors": referenced by this frame only, so they live as long as the
            # exception's traceback does (as a torch OOM keeps the failed forward pass's tensors)
            held = [_DeviceBuffer(1 << 20) for _ in range(4)]
            self._held = [weakref.ref(b) for b in held]
            raise OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity "
                                   "of 79.19 GiB of which 1.06 GiB is free (stub)")
        elif kind == "illegal":
            raise AcceleratorError(ILLEGAL_ADDRESS)
        elif kind == "assert":
            raise AcceleratorError(DEVICE_ASSERT)
        elif kind == "exit":
            os._exit(17)
        elif kind == "freeze":
            os.kill(os.getpid(), signal.SIGSTOP)
        elif kind == "input":
            raise InputError("initial", "stub engine refuses this label image")
        res = self._result(frame, initial_labels, params, partial, time.perf_counter() - t0)
        if kind == "report":
            res.notes.append("stub-report " + json.dumps(self._report()))
        return res

    def assess(self, frame: Frame, labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               min_size: Optional[int] = None) -> ScoreResult:
        """``score`` = the share of the foreground (every pixel, without one) that scored masks cover;
        ``keep`` = area / (area + min_size); missed = connected uncovered foreground ≥ min_size (keep 0.5)."""
        from scipy import ndimage

        t0 = time.perf_counter()
        self._work(self.work_ms, RefineParams(), None)
        min_size = RefineParams(min_size=250 if min_size is None else min_size).min_size
        labels = validate_labels(labels, (frame.height, frame.width), "labels")
        if foreground is not None and np.asarray(foreground).shape != labels.shape:
            raise InputError("foreground", f"expected shape {labels.shape}, got {np.asarray(foreground).shape}")
        objects, covered = [], np.zeros(labels.shape, bool)
        for i in np.unique(labels[labels > 0]):
            m = labels == i
            ys, xs = np.nonzero(m)
            area = int(len(ys))
            keep = area / (area + min_size) if area >= min_size else None
            if keep is not None:
                covered |= m
            objects.append(ScoredObject(int(i), area, (int(xs.min()), int(ys.min()), int(xs.max()) + 1,
                                                        int(ys.max()) + 1), keep))
        fg = np.ones(labels.shape, bool) if foreground is None else np.asarray(foreground, bool)
        score = float((covered & fg).sum() / max(1, fg.sum()))
        missed, missed_labels = [], np.zeros(labels.shape, np.uint16)
        if foreground is not None:
            comp, n = ndimage.label(fg & (labels == 0))
            for k in range(1, n + 1):
                m = comp == k
                if m.sum() >= min_size:
                    ys, xs = np.nonzero(m)
                    missed_labels[m] = len(missed) + 1
                    missed.append(MissedRegion(len(missed) + 1, int(m.sum()), (int(xs.min()), int(ys.min()),
                                                                               int(xs.max()) + 1, int(ys.max()) + 1),
                                               0.5))
        return ScoreResult(score=score, objects=objects, missed=missed, missed_labels=missed_labels,
                           timings={"total": time.perf_counter() - t0}, model_version=self.version)

    @staticmethod
    def _work(ms: float, params: RefineParams, should_stop: Optional[Callable[[], bool]]) -> bool:
        """Sleep ``ms`` in small steps; True if the deadline cut it short."""
        start = time.perf_counter()
        end = start + ms / 1000.0
        limit = start + params.deadline_ms / 1000.0 if params.deadline_ms else float("inf")
        while time.perf_counter() < end:
            if time.perf_counter() >= limit:
                return True
            if should_stop is not None and should_stop():
                return True
            time.sleep(min(0.005, max(0.0, end - time.perf_counter())))
        return False

    def _result(self, frame: Frame, initial: np.ndarray, params: RefineParams, partial: bool,
                elapsed: float) -> RefineResult:
        labels = relabel_sequential(initial)
        n = int(labels.max()) if labels.size else 0
        perm = np.random.default_rng(params.seed).permutation(n).astype(np.uint16) + 1
        lut = np.concatenate([[0], perm]).astype(np.uint16)
        labels = lut[labels]
        edge = np.zeros(labels.shape, dtype=bool)
        edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
        edge[1:, :] |= labels[1:, :] != labels[:-1, :]
        uncertainty = edge.astype(np.float32) * 0.5
        objects = []
        for i in range(1, n + 1):
            ys, xs = np.nonzero(labels == i)
            if len(ys):
                objects.append(ObjectInfo(id=i, area=int(len(ys)), bbox=(int(xs.min()), int(ys.min()),
                                                                           int(xs.max()) + 1, int(ys.max()) + 1),
                                          confidence=1.0, op="initial"))
        stats = TreeStats(graphs=1, nodes=n + 1, edges=max(0, n - 1), leaves=1)
        return RefineResult(labels=labels, uncertainty=uncertainty, contour_mean=uncertainty.copy(), objects=objects,
                            score=0.5, stats=stats, timings={"total": elapsed}, partial=partial,
                            notes=(["deadline reached; best graph so far"] if partial else [])
                            + ([] if n else ["the initial segmentation was empty (every pixel 0) and nothing was added"]),
                            model_version=self.version)


def synthetic_frame(height: int = 120, width: int = 160, n_objects: int = 4, seed: int = 0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    """A small tabletop frame: (rgb uint8 H×W×3, depth float32 metres H×W, initial uint16 H×W, (fx, fy, cx, cy)).

    A tilted table plane with ``n_objects`` boxes standing on it, each a flat
    colour with noise; the initial segmentation splits the first box in two
    and misses a strip of another, so a refiner has something to do.
    """
    rng = np.random.default_rng(seed)
    f = 0.9 * width
    intr = (f, f, (width - 1) / 2.0, (height - 1) / 2.0)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    depth = (0.9 + 0.4 * (height - ys) / height).astype(np.float32)  # table, farther at the top
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = (150, 130, 110)
    labels = np.zeros((height, width), np.uint16)
    cells = max(1, int(np.ceil(np.sqrt(n_objects))))
    ch, cw = height // cells, width // cells
    for i in range(n_objects):
        r, c = divmod(i, cells)
        h = int(rng.integers(ch // 2, max(ch // 2 + 1, ch - 4)))
        w = int(rng.integers(cw // 2, max(cw // 2 + 1, cw - 4)))
        y0, x0 = r * ch + (ch - h) // 2, c * cw + (cw - w) // 2
        sl = (slice(y0, y0 + h), slice(x0, x0 + w))
        depth[sl] -= float(rng.uniform(0.05, 0.15))
        rgb[sl] = rng.integers(30, 230, size=3, dtype=np.uint8)
        labels[sl] = i + 1
    rgb = np.clip(rgb.astype(np.int16) + rng.integers(-8, 9, size=rgb.shape), 0, 255).astype(np.uint8)
    initial = labels.copy()
    if n_objects >= 1:  # over-segment object 1
        yy, xx = np.nonzero(labels == 1)
        initial[(labels == 1) & (xs > xx.mean())] = n_objects + 1
    if n_objects >= 2:  # under-cover object 2
        yy, xx = np.nonzero(labels == 2)
        initial[(labels == 2) & (ys > yy.max() - 3)] = 0
    return rgb, depth.astype(np.float32), initial, intr
