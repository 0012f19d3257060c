"""A stand-in engine for tests, load tests and fault injection (no torch).

``RICE_ENGINE=service.testing:StubRefiner`` serves it. It honours the engine
contract (``load(weights=, device=)``, ``.version``, ``.device``,
``refine(frame, initial_labels, foreground, params) -> RefineResult``), is a
deterministic function of its inputs and seed, and returns a partial result
when ``params.deadline_ms`` runs out.

Its ``weights`` argument is a comma-separated ``key=value`` list:
``load_s`` (seconds to sleep in ``load``), ``work_ms`` (compute time per
frame), ``fail_load`` (1: ``load`` raises).

Faults are asked for per request through the seed (``fault_seed(kind, ms)``):

- ``sleep``  — work for ``ms`` milliseconds (stops early, partial, at the deadline; stops on cancel)
- ``hang``   — sleep ``ms`` ignoring deadline and cancel (a stalled engine)
- ``raise``  — raise RuntimeError
- ``oom``    — raise an out-of-memory error like torch's
- ``exit``   — the process dies (``os._exit``)
- ``freeze`` — the process stops itself (SIGSTOP): no heartbeats
- ``input``  — raise InputError naming ``initial``
"""

from __future__ import annotations

import os
import signal
import time
from typing import Callable, Optional

import numpy as np

from rice_engine.types import (Frame, InputError, ObjectInfo, RefineParams, RefineResult, TreeStats,
                               relabel_sequential)

FAULT_BASE = 10**12
FAULTS = {"sleep": 1, "hang": 2, "raise": 3, "oom": 4, "exit": 5, "freeze": 6, "input": 7}
_KINDS = {v: k for k, v in FAULTS.items()}


def fault_seed(kind: str, ms: int = 0) -> int:
    """The seed that makes :class:`StubRefiner` inject fault ``kind`` (``ms`` is its duration)."""
    return FAULTS[kind] * FAULT_BASE + int(ms)


class OutOfMemoryError(RuntimeError):
    """Named like ``torch.cuda.OutOfMemoryError`` (the pool recognises the name)."""


def _parse_weights(weights: Optional[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in (weights or "").split(","):
        if "=" in item:
            k, v = item.split("=", 1)
            out[k.strip()] = float(v)
    return out


class StubRefiner:
    """Relabels the initial segmentation (a seed-dependent permutation of ids 1..N)."""

    def __init__(self, device: str, work_ms: float):
        self.device = device
        self.version = "stub-1"
        self.work_ms = work_ms

    @classmethod
    def load(cls, weights: Optional[str] = None, device: str = "cpu") -> "StubRefiner":
        opts = _parse_weights(weights)
        if opts.get("fail_load"):
            raise RuntimeError("stub engine asked to fail while loading")
        time.sleep(opts.get("load_s", 0.0))
        return cls("cpu" if device == "auto" else device, opts.get("work_ms", 0.0))

    def refine(self, frame: Frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               params: RefineParams = RefineParams(), should_stop: Optional[Callable[[], bool]] = None) -> RefineResult:
        t0 = time.perf_counter()
        kind, ms = _KINDS.get(params.seed // FAULT_BASE, None), params.seed % FAULT_BASE
        partial = self._work(self.work_ms if kind is None else (ms if kind == "sleep" else 0), params, should_stop)
        if kind == "hang":
            time.sleep(ms / 1000.0)
        elif kind == "raise":
            raise RuntimeError("stub engine asked to raise")
        elif kind == "oom":
            raise OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB (stub)")
        elif kind == "exit":
            os._exit(17)
        elif kind == "freeze":
            os.kill(os.getpid(), signal.SIGSTOP)
        elif kind == "input":
            raise InputError("initial", "stub engine refuses this label image")
        return self._result(frame, initial_labels, params, partial, time.perf_counter() - t0)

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
                            notes=["deadline reached; best graph so far"] if partial else [],
                            model_version=self.version)
