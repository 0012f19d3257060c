"""How much of a request's deadline to keep for its reply.

A search that runs until the deadline leaves no time to bring the result back from the worker,
encode it (PNGs, JSON or protobuf) and send it, so the caller would get its answer after its
deadline, or DEADLINE_EXCEEDED and nothing. :class:`ReplyBudget` learns what that tail costs on
this server from its recent requests (a high quantile of the last replies' tails, scaled to the
frame's size, so a loaded machine's slower replies raise it) and the pool stops the engine that
much before the deadline.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np


class ReplyBudget:
    """Seconds to reserve for the reply of a frame of ``pixels`` pixels.

    Each of the last ``window`` replies gives an estimate for the new frame: its own tail time,
    scaled up by the pixel ratio when the new frame is larger (never down: a reply's fixed costs,
    pickling, the pipe, the event loop, do not shrink with the frame). The budget is ``safety`` ×
    the ``quantile`` of those estimates + ``floor_s`` for what no timer sees (the front end's
    send, the client's receive), capped at ``max_share`` of the time left so that a short deadline
    still leaves the search most of it. Before the first reply: ``prior_s`` + ``prior_s_per_mpx``.
    """

    def __init__(self, *, window: int = 64, quantile: float = 0.9, safety: float = 2.0, floor_s: float = 0.03,
                 prior_s: float = 0.02, prior_s_per_mpx: float = 0.1, max_share: float = 0.4):
        if not 0 < quantile <= 1 or safety < 1 or min(floor_s, prior_s, prior_s_per_mpx) < 0 or not 0 < max_share < 1:
            raise ValueError("ReplyBudget: quantile in (0, 1], safety >= 1, floor and priors >= 0, "
                             "max_share in (0, 1)")
        self._seen: deque[tuple[int, float]] = deque(maxlen=window)  # (pixels, seconds)
        self._lock = threading.Lock()
        self.quantile, self.safety, self.floor_s = quantile, safety, floor_s
        self.prior_s, self.prior_s_per_mpx, self.max_share = prior_s, prior_s_per_mpx, max_share

    def observe(self, pixels: int, seconds: float) -> None:
        """One reply of a ``pixels``-pixel frame took ``seconds`` from the engine's return to sent."""
        if pixels <= 0 or not seconds >= 0:
            return
        with self._lock:
            self._seen.append((int(pixels), float(seconds)))

    def tail_s(self, pixels: int) -> float:
        """The expected tail (no safety factor, no floor) for a ``pixels``-pixel frame."""
        with self._lock:
            seen = list(self._seen)
        if not seen:
            return self.prior_s + self.prior_s_per_mpx * max(0, pixels) / 1e6
        est = [s * max(1.0, pixels / p) for p, s in seen]
        return float(np.quantile(est, self.quantile))

    def estimate(self, pixels: int) -> float:
        """Seconds the reply of a ``pixels``-pixel frame is budgeted (safety factor and floor included)."""
        return self.floor_s + self.safety * self.tail_s(pixels)

    def reserve(self, pixels: int, remaining_s: float) -> float:
        """Seconds of the ``remaining_s`` left to keep for the reply (the engine gets the rest)."""
        return max(0.0, min(self.estimate(pixels), self.max_share * max(0.0, remaining_s)))

    @property
    def observations(self) -> int:
        with self._lock:
            return len(self._seen)
