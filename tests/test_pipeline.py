"""One pipeline (issue 27, item 1): typed request → typed job → typed result, dispatched by type;
one API-key check for both front ends."""

from __future__ import annotations

import dataclasses
import io
import pickle
import time

import numpy as np
import pytest

from rice_engine import image_io as rio
from rice_engine.types import Frame, Intrinsics, RefineParams, RefineResult, ScoreResult
from service.pipeline import operations as codecs
from service.pipeline.operations import REFINE, SCORE, Blob, DecodedRequest, DecodedScoreRequest, decode_request, parse_options
from service.config import Settings
from service.pipeline.core import ApiKeyCheck
from service.runtime.jobs import RefineJob, ScoreJob, as_job
from service.testing import StubRefiner, synthetic_frame

S = Settings()
RGB, DEPTH, LABELS, INTR = synthetic_frame(48, 64, 3)
FRAME = Frame(rgb=RGB, depth=DEPTH, intrinsics=Intrinsics(*INTR))
OPTS = {"intrinsics": dict(zip(("fx", "fy", "cx", "cy"), INTR))}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _blobs(labels_field: str) -> dict[str, Blob]:
    return {"rgb": Blob(rio.encode_rgb(RGB)), "depth": Blob(_npy(DEPTH)), labels_field: Blob(rio.encode_labels(LABELS))}


@pytest.mark.parametrize("op, request_type, job_type", [(REFINE, DecodedRequest, RefineJob),
                                                        (SCORE, DecodedScoreRequest, ScoreJob)])
def test_one_decoder_gives_each_operation_its_typed_request_and_job(op, request_type, job_type):
    options = parse_options(OPTS, model=op.options_model)
    req = decode_request(_blobs(op.labels_field), options, S, request_id="r-1")
    assert type(req) is request_type and codecs.operation_of(req) is op
    job = req.job()
    assert type(job) is job_type and job.kind == op.name and job.request_id == "r-1"
    assert type(pickle.loads(pickle.dumps(job))) is job_type  # what travels to the worker


def test_the_worker_dispatches_on_the_job_type():
    engine = StubRefiner.load()
    refined = RefineJob(frame=FRAME, initial=LABELS, foreground=None, params=RefineParams(seed=0)).run(engine)
    scored = ScoreJob(frame=FRAME, labels=LABELS, foreground=None).run(engine)
    assert isinstance(refined, RefineResult) and isinstance(scored, ScoreResult)


def test_a_refine_job_carries_the_engine_deadline_to_the_worker():
    job = RefineJob(frame=FRAME, initial=LABELS, foreground=None, params=RefineParams(seed=0, deadline_ms=9000))
    sent = job.with_deadline(1.5, time.monotonic() + 1.5)
    assert sent.params.deadline_ms == 1500.0 and job.params.deadline_ms == 9000  # a copy

    class Engine:
        def refine(self, frame, initial, foreground, params, **kw):
            return params.deadline_ms

    assert 1000.0 < sent.run(Engine()) <= 1500.0  # counted from the absolute deadline when the engine starts
    late = dataclasses.replace(sent, engine_deadline=time.monotonic() - 1.0)
    assert late.run(Engine()) == 1.0


def test_plain_dict_payloads_become_typed_jobs():
    d = {"frame": FRAME, "initial": LABELS, "foreground": None, "params": RefineParams(seed=3)}
    assert as_job(d) == RefineJob(frame=FRAME, initial=LABELS, foreground=None, params=RefineParams(seed=3))
    s = as_job({"kind": "score", "frame": FRAME, "labels": LABELS, "foreground": None, "min_size": 10})
    assert isinstance(s, ScoreJob) and s.min_size == 10


@pytest.mark.parametrize("headers, ok", [
    ({}, False), ({"x-api-key": "k3y"}, True), ({"x-api-key": "nope"}, False), ({"x-api-key": ""}, False),
    ({"authorization": "Bearer k3y"}, True), ({"authorization": "bearer  k3y "}, True),
    ({"authorization": "Basic k3y"}, False), ({"x-api-key": "nope", "authorization": "Bearer k3y"}, False),
])
def test_one_api_key_check(headers, ok):
    assert ApiKeyCheck("k3y").allows(headers.get) is ok
    assert ApiKeyCheck(None).allows(headers.get) and not ApiKeyCheck(None).required


def test_both_front_ends_use_the_one_check():
    from service.api.deps import ObserveMiddleware
    from service.grpc.server import ApiKeyInterceptor
    from service.metrics import ServiceMetrics

    mw = ObserveMiddleware(None, Settings(api_key="k3y"), ServiceMetrics())
    ic = ApiKeyInterceptor("k3y", public_health=True)
    assert type(mw.auth) is ApiKeyCheck and type(ic.auth) is ApiKeyCheck


def test_the_worker_process_stays_light():
    """What a worker process imports (its loop, the jobs it unpickles and the pipe framing, its logging) brings
    no web stack, no protobuf and no torch (the engine brings torch)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, service.runtime.worker, service.runtime.jobs, service.logs\n"
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                cwd=Path(__file__).resolve().parents[1]).stdout.split())
    assert "service" in loaded
    assert loaded & {"fastapi", "starlette", "uvicorn", "grpc", "google", "pydantic", "prometheus_client", "torch"} == set()
