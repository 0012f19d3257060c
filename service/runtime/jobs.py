"""What crosses the pipe between the API process and a worker, and how.

The typed jobs, one dataclass per operation: a front end decodes a request into a typed request
(``pipeline.operations``), the request makes its job (``.job()``), the pool queues it and hands it to
a worker, and the worker calls ``job.run(engine)``: the pool and the worker dispatch on the job's type
(``kind``), never on the keys of a dict.

The pipe framing (:func:`send_msg` / :func:`recv_msg`), used by both ends for jobs, results and
control messages: pickle protocol 5 with out-of-band buffers, so a message's numpy arrays are not
copied into the pickle stream but sent as separate raw frames and received straight into fresh
writable buffers; crossing the process boundary costs one memcpy per array and no per-pixel Python
work. Only objects this code base built travel this way (never client bytes as pickles).

The worker imports this module, so it stays light: numpy arrays, ``rice_engine.types`` and the
standard library only (no FastAPI, gRPC, pydantic or torch).
"""

from __future__ import annotations

import dataclasses
import pickle
import struct
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Callable, ClassVar, Optional, Union

import numpy as np

from rice_engine.types import Frame, RefineParams, RefineResult, ScoreResult


@dataclass
class RefineJob:
    """``engine.refine(frame, initial, foreground, params)``; the engine is told the time left."""

    kind: ClassVar[str] = "refine"
    frame: Frame
    initial: Optional[np.ndarray]  # uint16 H×W; None: made here by the classical segmenter (segment_initial)
    foreground: Optional[np.ndarray]  # bool H×W
    params: RefineParams
    request_id: str = ""
    # absolute time (time.monotonic()) at which the engine must stop, set by the pool at dispatch:
    # the worker turns it into params.deadline_ms when the engine starts (the trip to it counts)
    engine_deadline: Optional[float] = None

    def pixels(self) -> int:
        return int(self.frame.rgb.shape[0] * self.frame.rgb.shape[1])

    def with_deadline(self, left_s: float, engine_deadline: float) -> "RefineJob":
        """The copy sent to a worker: the engine may search ``left_s`` seconds, until ``engine_deadline``
        (``time.monotonic()``; the pool has kept the reply's share of the deadline out of both)."""
        return dataclasses.replace(self, params=dataclasses.replace(self.params, deadline_ms=max(1.0, left_s * 1000.0)),
                                   engine_deadline=engine_deadline)

    def run(self, engine: Any, should_stop: Optional[Callable[[], bool]] = None) -> RefineResult:
        initial, segment_s = self.initial, None
        if initial is None:  # before the deadline is read: the segmentation spends the engine's time
            t = time.perf_counter()
            initial = segment_initial(self.frame, self.foreground, self.params.seed)
            segment_s = time.perf_counter() - t
        params = self.params
        if self.engine_deadline is not None:  # the time the job spent reaching this process is not the engine's
            left_ms = (self.engine_deadline - time.monotonic()) * 1000.0
            params = dataclasses.replace(params, deadline_ms=max(1.0, left_ms))
        kw = {} if should_stop is None else {"should_stop": should_stop}
        result = engine.refine(self.frame, initial, self.foreground, params, **kw)
        if getattr(result, "doubt_map", None) is not None:  # in the uncertainty map already; no reply carries it
            result = dataclasses.replace(result, doubt_map=None)  # (1.2 MB less through the pipe at 640×480)
        if segment_s is not None:
            n = int(np.count_nonzero(np.bincount(initial.ravel())[1:]))
            timings = {"initial_segmentation": segment_s, **result.timings}
            timings["total"] = timings.get("total", 0.0) + segment_s  # the engine's work: it counts as the engine's
            result = dataclasses.replace(result, timings=timings, notes=[
                f"initial: none sent; the server's classical segmenter (rice_engine.initial.segment) made {n} "
                f"segments in {segment_s * 1000:.0f} ms", *result.notes])
        return result


def segment_initial(frame: Frame, foreground: Optional[np.ndarray], seed: Optional[int]) -> np.ndarray:
    """The classical segmenter's labels of ``frame`` (uint16 H×W): what a refine without an ``initial``
    refines. Imported here, in the worker, so that the API process never loads it."""
    from rice_engine.initial import segment

    return segment(frame, foreground=foreground, seed=int(seed or 0)).astype(np.uint16)


@dataclass
class ScoreJob:
    """``engine.assess(frame, labels, foreground, min_size)``: one fixed pass, no deadline inside."""

    kind: ClassVar[str] = "score"
    frame: Frame
    labels: np.ndarray  # uint16 H×W
    foreground: Optional[np.ndarray]  # bool H×W
    min_size: Optional[int] = None
    request_id: str = ""

    def pixels(self) -> int:
        return int(self.frame.rgb.shape[0] * self.frame.rgb.shape[1])

    def run(self, engine: Any, should_stop: Optional[Callable[[], bool]] = None) -> ScoreResult:
        return engine.assess(self.frame, self.labels, self.foreground, min_size=self.min_size)


Job = Union[RefineJob, ScoreJob]
JOB_TYPES: dict[str, type] = {"refine": RefineJob, "score": ScoreJob}


def as_job(job: Union[Job, dict[str, Any]]) -> Job:
    """A typed job, also from the plain dict older callers pass (``frame``, ``initial``, ``foreground``,
    ``params``; or ``kind="score"`` with ``labels`` and ``min_size``)."""
    if isinstance(job, (RefineJob, ScoreJob)):
        return job
    d = dict(job)
    cls = JOB_TYPES[d.pop("kind", "refine")]
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in names})


# --------------------------------------------------------------------------- the pipe framing
_HEAD = struct.Struct("<I")  # number of out-of-band buffers
_SIZE = struct.Struct("<Q")


def send_msg(conn: Connection, obj: Any) -> None:
    """Send ``obj``; array data travels as separate frames (no copy into the pickle)."""
    buffers: list[pickle.PickleBuffer] = []
    body = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sizes = b"".join(_SIZE.pack(r.nbytes) for r in raws)
    conn.send_bytes(_HEAD.pack(len(raws)) + sizes + body)
    for r in raws:
        conn.send_bytes(r)


def recv_msg(conn: Connection) -> Any:
    """Receive one message sent by :func:`send_msg`; arrays come back writable."""
    head = conn.recv_bytes()
    (n,) = _HEAD.unpack_from(head, 0)
    sizes = [_SIZE.unpack_from(head, _HEAD.size + i * _SIZE.size)[0] for i in range(n)]
    buffers = []
    for size in sizes:
        buf = bytearray(size)
        if size:
            got = conn.recv_bytes_into(buf)
            if got != size:
                raise EOFError(f"short buffer frame: {got} of {size} bytes")
        else:
            conn.recv_bytes()
        buffers.append(buf)
    body = memoryview(head)[_HEAD.size + n * _SIZE.size:]
    return pickle.loads(body, buffers=buffers)
