"""A stub engine for tests that says what it was asked: ``service.testing.StubRefiner`` whose
results carry, as their last note, ``echo:`` and the JSON of the ``RefineParams`` the engine got
(and the size of the foreground, when one came). Serve it as ``echo_engine:EchoRefiner`` from a
process that has tests/ on its path (pytest's, or its spawned workers)."""

from __future__ import annotations

import json
from typing import Callable, Optional

import numpy as np

from rice_engine.types import RefineParams, RefineResult
from service.testing import StubRefiner

PREFIX = "echo:"


class EchoRefiner(StubRefiner):
    def refine(self, frame, initial_labels: np.ndarray, foreground: Optional[np.ndarray] = None,
               params: RefineParams = RefineParams(), should_stop: Optional[Callable[[], bool]] = None,
               **kw) -> RefineResult:
        res = super().refine(frame, initial_labels, foreground, params, should_stop, **kw)
        fg = None if foreground is None else int(np.count_nonzero(foreground))
        res.notes.append(PREFIX + json.dumps({"params": params.to_dict(), "foreground_px": fg}))
        return res


def echoed(notes) -> dict:
    """The engine's view of the request from a result's notes."""
    (note,) = [n for n in notes if n.startswith(PREFIX)]
    return json.loads(note[len(PREFIX):])
