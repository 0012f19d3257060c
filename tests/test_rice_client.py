"""rice-client (clients/python, import rice_client) against real ``rice serve`` processes on loopback.

The bundled demo frame refined through REST and gRPC (unary and streaming) gives what
``Refiner.refine`` gives for the same request, the tree's acceptance margins travel end to end,
every failure is its own error class, and the client never imports the server's stack.
"""

from __future__ import annotations

import ast
import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import rice_client
from rice_client import (BadInput, ConnectionFailed, DeadlineExceeded, GrpcClient, NoHealthyWorker, Overloaded,
                         RestClient, RiceError, Unauthenticated, build_options)
from rice_client import errors as E

from helpers import ServeProcess, metric, wait_for

REPO = Path(__file__).resolve().parents[1]
CLIENT = REPO / "clients" / "python"
DEMO = REPO / "rice_engine" / "assets" / "demo"
META = json.loads((DEMO / "meta.json").read_text())
DEMO_FILES = {"rgb": DEMO / "rgb.png", "depth": DEMO / "depth.png", "initial": DEMO / "initial.png"}
DEMO_OPTS = {"intrinsics": META["intrinsics"], "depth_scale": META["depth_scale"], "seed": 0}
SMALL = {"iterations": 1, "branch": 2}  # a cheap tree: seconds per frame on one CPU thread
LOOSE = {**SMALL, "margin": -1.0, "add_margin": -1.0, "merge_margin": -1.0,
         "delete_margin": -1.0}  # every child is kept, whatever SGS-Net thinks of it
SERVER_STACK = ("torch", "fastapi", "pydantic", "pydantic_settings", "starlette", "uvicorn", "cv2", "scipy",
                "skimage", "rice_engine", "service")
KEY = "rice-client-test-key"


def stub_frame(h: int = 96, w: int = 128, n: int = 4, seed: int = 0) -> dict:
    from service.testing import synthetic_frame

    rgb, depth, initial, intr = synthetic_frame(h, w, n, seed=seed)
    return {"rgb": rgb, "depth": depth, "initial": initial, "intrinsics": intr}


# --------------------------------------------------------------------------- servers
@pytest.fixture(scope="module")
def engine_server():
    """``rice serve`` with the real engine and the shipped weights, one worker on one thread (as the direct call)."""
    pytest.importorskip("torch")
    s = ServeProcess(["--workers-per-device", "1", "--torch-threads", "1", "--queue-size", "8",
                      "--default-deadline-ms", "600000", "--max-deadline-ms", "600000", "--stall-timeout-s", "300",
                      "--load-timeout-s", "600"], engine="rice_engine.refiner:Refiner", ready_s=600)
    yield s
    s.close()


@pytest.fixture(scope="module")
def expected():
    """``Refiner.refine`` on the demo frame, in this process, for SMALL and LOOSE."""
    torch = pytest.importorskip("torch")
    from rice_engine import Refiner, RefineParams
    from rice_engine.data.frame_format import read_frame

    old = torch.get_num_threads()
    torch.set_num_threads(1)  # as the worker (--torch-threads 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            refiner = Refiner.load(device="cpu")
        frame, _, initial = read_frame(DEMO)
        out = {name: refiner.refine(frame, initial, params=RefineParams(seed=0, **p))
               for name, p in (("small", SMALL), ("loose", LOOSE))}
    finally:
        torch.set_num_threads(old)
    # the margin must change what the engine does, or the end-to-end checks below prove nothing
    assert out["loose"].stats.accepted > out["small"].stats.accepted, (out["loose"].stats, out["small"].stats)
    return {"frame": frame, "initial": initial, **out}


@pytest.fixture(scope="module")
def stub():
    s = ServeProcess(["--workers-per-device", "1", "--queue-size", "1"])
    yield s
    s.close()


@pytest.fixture(scope="module")
def keyed():
    s = ServeProcess(["--workers-per-device", "1", "--api-key", KEY])
    yield s
    s.close()


def idle(server: ServeProcess) -> bool:
    return wait_for(lambda: metric(server.url, "rice_workers_busy") == 0 and metric(server.url, "rice_queue_depth") == 0
                    and metric(server.url, "rice_workers_ready") == 1, 15)


def same_as_engine(out, ref, api: str) -> None:
    assert out.error is None, (api, out.error)
    assert not out.partial, api
    assert np.array_equal(out.labels, ref.labels), f"{api}: labels differ from Refiner.refine"
    assert out.num_objects == len(ref.objects), api
    assert out.stats["accepted"] == ref.stats.accepted and out.stats["graphs"] == ref.stats.graphs, api
    assert np.array_equal(np.round(out.uncertainty * 255), np.round(np.clip(ref.uncertainty, 0, 1) * 255)), api
    assert out.model_version == ref.model_version, api
    # the per-object confidence and the "look here" flag come through as the engine set them
    assert [o["uncertain"] for o in out.objects] == [o.uncertain for o in ref.objects], api
    assert np.allclose([o["confidence"] for o in out.objects], [o.confidence for o in ref.objects], atol=1e-6), api
    # ... and so do the SO-Nets' doubts per object
    for o, r in zip(out.objects, ref.objects):
        assert set(o["doubts"]) == set(r.doubts) == {"delete", "split", "merge"}, api
        assert np.allclose([o["doubts"][k] for k in r.doubts], list(r.doubts.values()), atol=1e-6), api


# --------------------------------------------------------------------------- the real engine, end to end
def test_demo_frame_over_rest_equals_the_engine(engine_server, expected) -> None:
    with RestClient(engine_server.url, timeout_s=600) as rest:
        small = rest.refine(**DEMO_FILES, params=SMALL, **DEMO_OPTS)  # files in, multipart + JSON
        loose = rest.refine(**DEMO_FILES, params=LOOSE, body="protobuf", accept="protobuf", **DEMO_OPTS)
    same_as_engine(small, expected["small"], "REST multipart")
    same_as_engine(loose, expected["loose"], "REST protobuf")
    assert loose.stats["accepted"] > small.stats["accepted"], "tree.margin did not reach the engine over REST"
    assert small.labels.dtype == np.uint16 and small.uncertainty.dtype == np.float32


def test_demo_frame_over_grpc_unary_and_stream_equals_the_engine(engine_server, expected) -> None:
    frame, initial = expected["frame"], expected["initial"]
    arrays = {"rgb": frame.rgb, "depth": frame.depth, "initial": initial}  # numpy in: float32 depth sent raw
    with GrpcClient(engine_server.grpc) as g:
        unary = g.refine(**arrays, params=LOOSE, timeout_s=600, **DEMO_OPTS)
        streamed = list(g.stream([dict(**DEMO_FILES, params=p, request_id=f"demo-{i}", **DEMO_OPTS)
                                  for i, p in enumerate((SMALL, LOOSE))], timeout_s=600))
    same_as_engine(unary, expected["loose"], "gRPC unary")
    assert [o.request_id for o in streamed] == ["demo-0", "demo-1"]
    same_as_engine(streamed[0], expected["small"], "gRPC stream")
    same_as_engine(streamed[1], expected["loose"], "gRPC stream")
    assert unary.stats["accepted"] > streamed[0].stats["accepted"], "tree.margin did not reach the engine over gRPC"


# --------------------------------------------------------------------------- typed errors
def test_bad_input_is_bad_input(stub) -> None:
    kw = stub_frame()
    with RestClient(stub.url) as rest, GrpcClient(stub.grpc) as g:
        for call, field_prefix in ((rest.refine, "params."), (lambda **k: g.refine(timeout_s=10, **k), "")):
            with pytest.raises(BadInput) as ei:
                call(**{**kw, "rgb": b"\x89PNG\r\n\x1a\nbroken"})
            assert ei.value.field == "rgb" and not ei.value.retryable
            for params, field, words in (({"margin": 5.0}, "tree.margin", "less than or equal to 1"),
                                         ({"add_margin": -1.5}, "tree.add_margin", "greater than or equal to -1"),
                                         ({"min_cut_step": -0.01}, "tree.min_cut_step", "greater than or equal to 0"),
                                         ({"min_cut_step": 2.0}, "tree.min_cut_step", "less than or equal to 1"),
                                         ({"margin": float("nan")}, "tree.margin", "finite")):
                with pytest.raises(BadInput) as ei:
                    call(**kw, params=params)
                assert ei.value.field == field_prefix + field, (params, ei.value)
                assert words in ei.value.message and field in ei.value.message, (params, ei.value.message)
        strict = {"margin": 1.0, "merge_margin": 1.0, "delete_margin": 1.0, "add_margin": -1.0, "min_cut_step": 0.0}
        assert rest.refine(**kw, params=strict).num_objects == 5
        out = list(g.stream([kw, {**kw, "params": {"margin": 7.0}}, kw], timeout_s=20))
    assert [o.error is None for o in out] == [True, False, True]
    assert isinstance(out[1].error, BadInput) and out[1].error.field == "tree.margin"
    assert rest.http.is_closed


def test_overload_is_overloaded_with_a_retry_hint(stub) -> None:
    from service.testing import fault_seed

    assert idle(stub)
    kw = stub_frame()
    slow = {**kw, "seed": fault_seed("sleep", 4000)}

    def slow_call():
        with RestClient(stub.url) as c:
            return c.refine(**slow)

    with RestClient(stub.url) as rest, GrpcClient(stub.grpc) as g, ThreadPoolExecutor(2) as ex:
        first = [ex.submit(slow_call) for _ in range(2)]  # one on the worker, one in the queue (queue_size 1)
        assert wait_for(lambda: metric(stub.url, "rice_workers_busy") == 1 and metric(stub.url, "rice_queue_depth") == 1,
                        10)
        with pytest.raises(Overloaded) as ei:
            rest.refine(**kw)
        with pytest.raises(Overloaded) as eg:
            g.refine(**kw, timeout_s=10)
        assert metric(stub.url, "rice_queue_depth") == 1, "the queue drained during the test: it proved nothing"
        assert all(not f.result(30).partial for f in first)
    assert ei.value.status == 429 and ei.value.retry_after_s >= 1 and ei.value.retryable
    assert eg.value.code == "RESOURCE_EXHAUSTED" and eg.value.retry_after_s >= 0.5 and eg.value.slug == "overloaded"


def test_deadline_is_deadline_exceeded(stub) -> None:
    from service.testing import fault_seed

    assert idle(stub)
    kw = stub_frame()
    with RestClient(stub.url) as rest, pytest.raises(DeadlineExceeded) as ei:
        rest.refine(**kw, seed=fault_seed("hang", 1500), deadline_ms=300)  # nothing computed by the deadline
    assert ei.value.status == 504 and ei.value.slug == "deadline-exceeded"
    assert idle(stub)
    with GrpcClient(stub.grpc) as g, pytest.raises(DeadlineExceeded) as eg:
        g.refine(**kw, seed=fault_seed("hang", 1500), deadline_ms=300, timeout_s=10)
    assert eg.value.code == "DEADLINE_EXCEEDED"
    assert idle(stub)
    with RestClient(stub.url, timeout_s=0.3) as impatient, pytest.raises(DeadlineExceeded) as ec:
        impatient.refine(**kw, seed=fault_seed("sleep", 3000))  # the client's own timeout
    assert ec.value.status is None
    assert idle(stub)


def test_wrong_api_key_is_unauthenticated(keyed) -> None:
    kw = stub_frame()
    with RestClient(keyed.url, api_key="wrong") as rest, pytest.raises(Unauthenticated) as ei:
        rest.refine(**kw)
    assert ei.value.status == 401 and not ei.value.retryable
    with GrpcClient(keyed.grpc, api_key="wrong") as g:
        with pytest.raises(Unauthenticated):
            g.refine(**kw, timeout_s=10)
        with pytest.raises(Unauthenticated):
            list(g.stream([kw], timeout_s=10))
    with RestClient(keyed.url, api_key=KEY) as rest, GrpcClient(keyed.grpc, api_key=KEY) as g:
        assert rest.refine(**kw).num_objects == g.refine(**kw, timeout_s=10).num_objects == 5


def test_no_healthy_worker_and_no_server_are_unavailable() -> None:
    from service.config import Settings
    from service.server import ThreadedServer

    kw = stub_frame()
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", weights="fail_load=1", restart_backoff_s=0.2,
                 heartbeat_interval_s=0.2, log_level="warning")
    with ThreadedServer(s).start(wait_ready_s=None) as srv:
        with RestClient(srv.http_url) as rest, pytest.raises(NoHealthyWorker) as ei:
            rest.refine(**kw)
        with GrpcClient(srv.grpc_target) as g, pytest.raises(NoHealthyWorker) as eg:
            g.refine(**kw, timeout_s=10)
    assert ei.value.status == 503 and ei.value.retry_after_s and ei.value.retryable
    assert eg.value.code == "UNAVAILABLE" and "no healthy worker" in eg.value.message
    with socket.socket() as sock:  # a port that nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with RestClient(f"http://127.0.0.1:{port}") as rest, pytest.raises(ConnectionFailed):
        rest.refine(**kw)
    with GrpcClient(f"127.0.0.1:{port}") as g, pytest.raises(ConnectionFailed) as eg:
        g.refine(**kw, timeout_s=5)
    assert eg.value.retryable and not isinstance(eg.value, NoHealthyWorker)


@pytest.mark.parametrize("kw, cls", [
    ({"type": "https://rice.example/problems/overloaded", "status": 429}, E.Overloaded),
    ({"type": "engine-out-of-memory", "code": "RESOURCE_EXHAUSTED"}, E.EngineOutOfMemory),
    ({"type": "https://rice.example/problems/draining", "status": 503}, E.Draining),
    ({"type": "worker-failed", "code": "UNAVAILABLE"}, E.WorkerFailed),
    ({"type": "https://rice.example/problems/no-healthy-worker", "status": 503}, E.NoHealthyWorker),
    ({"type": "https://rice.example/problems/engine-failed", "status": 500}, E.ServerError),
    ({"status": 413}, E.BadInput), ({"status": 422}, E.BadInput), ({"status": 401}, E.Unauthenticated),
    ({"status": 429}, E.Overloaded), ({"status": 503}, E.Unavailable), ({"status": 504}, E.DeadlineExceeded),
    ({"code": "INVALID_ARGUMENT"}, E.BadInput), ({"code": "DEADLINE_EXCEEDED"}, E.DeadlineExceeded),
    ({"code": "CANCELLED"}, E.RiceError),
])
def test_error_classes(kw, cls) -> None:
    err = E.make_error("m", **kw)
    assert type(err) is cls and isinstance(err, RiceError) and err.message == "m"


# --------------------------------------------------------------------------- the client alone
def test_params_and_refine_params() -> None:
    from rice_engine import RefineParams

    d = build_options(params=RefineParams(margin=0.1, min_cut_step=0.0, seed=3), deadline_ms=500)
    assert d["tree"]["margin"] == 0.1 and d["tree"]["min_cut_step"] == 0.0, "0.0 is a value, not 'unset'"
    assert "add_margin" not in d["tree"] and "threshold" not in d["tree"], "None: the checkpoint's default"
    assert d["seed"] == 3 and d["budget"]["deadline_ms"] == 500 and "cache" not in json.dumps(d)
    req = rice_client.build_request({}, d)
    assert req.tree.HasField("min_cut_step") and req.tree.min_cut_step == 0.0 and not req.tree.HasField("add_margin")
    with pytest.raises(ValueError, match="unknown params"):
        build_options(params={"margins": 0.1})

    @dataclass
    class EngineParams:  # an engine with a field the API does not carry: fine at its default only
        margin: float = 0.0
        beam_width: int = 1

    assert build_options(params=EngineParams(margin=0.2)) == {"tree": {"margin": 0.2}}
    with pytest.raises(ValueError, match="beam_width"):
        build_options(params=EngineParams(beam_width=3))
    with pytest.raises(ValueError, match="rgb"):
        rice_client.prepare_images(rgb=np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[0, 65535\]"):
        rice_client.prepare_images(initial=np.full((4, 4), 70000, np.int32))


def test_service_client_is_only_a_re_export() -> None:
    import service.client as sc

    assert sc.RestClient is RestClient and sc.GrpcClient is GrpcClient and sc.RiceError is RiceError
    assert sc.build_request is rice_client.build_request and sc.prepare_images is rice_client.prepare_images
    tree = ast.parse((REPO / "service" / "client.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))], "a second copy"


BLOCKER = textwrap.dedent("""
    import sys
    BLOCKED = {blocked!r}

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"rice_client must not import {{name}}")
            return None

    sys.meta_path.insert(0, Block())
""")


def run_blocked(code: str, tmp_path: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter where importing any of SERVER_STACK raises, the client from clients/python."""
    script = BLOCKER.format(blocked=SERVER_STACK) + textwrap.dedent(code) + textwrap.dedent(f"""
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in {SERVER_STACK!r})
        assert not leaked, leaked
        print("clean")
    """)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(CLIENT)
    return subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_client_never_imports_the_server_stack(stub, tmp_path: Path) -> None:
    """Every call path (REST multipart / protobuf / PNG, gRPC unary / stream, score, errors) with torch, FastAPI,
    pydantic, OpenCV and the server's own packages made unimportable."""
    kw = stub_frame(48, 64, 3)
    np.savez(tmp_path / "frame.npz", rgb=kw["rgb"], depth=kw["depth"], initial=kw["initial"],
             intrinsics=np.array(kw["intrinsics"]))
    out = run_blocked(f"""
        import numpy as np
        import rice_client
        from rice_client import BadInput, GrpcClient, RestClient
        f = np.load("frame.npz")
        kw = dict(rgb=f["rgb"], depth=f["depth"], initial=f["initial"], intrinsics=tuple(f["intrinsics"]))
        params = {{"iterations": 2, "margin": 0.05, "add_margin": 0.3, "min_cut_step": 0.02}}
        with RestClient({stub.url!r}) as rest:
            outs = [rest.refine(**kw, params=params, seed=1),
                    rest.refine(**kw, body="protobuf", accept="protobuf", float_encoding="raw"),
                    rest.refine(**kw, accept="png")]
            q = rest.score(rgb=kw["rgb"], depth=kw["depth"], labels=kw["initial"], intrinsics=kw["intrinsics"])
            try:
                rest.refine(**kw, params={{"margin": 3}})
            except BadInput as e:
                assert e.field == "params.tree.margin", e
        with GrpcClient({stub.grpc!r}) as g:
            outs.append(g.refine(**kw, params=params, timeout_s=10))
            outs += list(g.stream([kw, kw], timeout_s=10))
            g.score(rgb=kw["rgb"], depth=kw["depth"], labels=kw["initial"], intrinsics=kw["intrinsics"], timeout_s=10)
        assert all(o.labels.dtype == np.uint16 and o.labels.shape == (48, 64) and o.num_objects == 4 for o in outs)
        assert outs[0].uncertainty.dtype == np.float32 and 0 <= q.score <= 1
        assert rice_client.__file__.startswith({str(CLIENT)!r}), rice_client.__file__
    """, tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    assert out.stdout.strip().endswith("clean")


def test_blocker_blocks(tmp_path: Path) -> None:
    """The import blocker of the test above does block (or that test would prove nothing)."""
    out = run_blocked("import rice_engine\n", tmp_path)
    assert out.returncode != 0 and "rice_client must not import rice_engine" in out.stderr


def test_robot_loop_example_needs_only_the_client(stub, tmp_path: Path) -> None:
    out = run_blocked(f"""
        import runpy
        sys.argv = ["robot_loop.py", "--target", {stub.grpc!r}, "--frames", "3", "--hz", "20",
                    {str(DEMO)!r}]  # a frame folder, sent as files
        try:
            runpy.run_path({str(REPO / "examples" / "robot_loop.py")!r}, run_name="__main__")
        except SystemExit as e:
            assert e.code == 0, e.code
    """, tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    counts = ast.literal_eval(out.stdout.strip().splitlines()[-2])  # the loop prints its counts last
    # the stub server's queue holds one frame: a frame sent while two are in flight is refused, typed
    assert counts["sent"] == 3 and counts["ok"] >= 1 and counts["ok"] + counts["refused"] == 3, out.stdout
    assert "grasp #" in out.stdout and (counts["refused"] == 0 or "refused, Overloaded" in out.stdout), out.stdout
    assert out.stdout.strip().endswith("clean")


def readme_block(path: Path, heading: str) -> str:
    text = path.read_text()
    m = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, f"{path.name} has no '## {heading}' section"
    (code,) = re.findall(r"^```python\n(.*?)^```", m.group(1), re.S | re.M)
    return code


@pytest.mark.parametrize("readme", ["README.md", "clients/python/README.md"])
def test_readme_python_client_example(stub, tmp_path: Path, readme: str) -> None:
    """The usage example of the README's (and the client README's) "Python client" section runs as written."""
    from rice_engine import io as rio

    kw = stub_frame(120, 160, 4)
    rio.write_rgb(tmp_path / "rgb.png", kw["rgb"])
    rio.write_depth(tmp_path / "depth.png", kw["depth"], 0.0001)
    rio.write_labels(tmp_path / "initial.png", kw["initial"])
    code = readme_block(REPO / readme, "Python client")
    assert len(code.strip().splitlines()) <= 14, "keep it short"
    code = code.replace("127.0.0.1:8080", stub.url.removeprefix("http://")).replace("127.0.0.1:50051", stub.grpc)
    out = run_blocked(code, tmp_path)
    assert out.returncode == 0, out.stderr + out.stdout
    assert out.stdout.strip().endswith("clean")


# --------------------------------------------------------------------------- a fresh virtualenv
@pytest.mark.slow
def test_fresh_virtualenv_gets_the_client_and_nothing_of_the_server(stub, tmp_path: Path) -> None:
    """``pip install ./clients/python`` into an empty venv: works, brings no torch / FastAPI / pydantic / OpenCV,
    and the installed client (not the source tree) talks to the server."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    t = time.monotonic()
    inst = subprocess.run([str(py), "-m", "pip", "install", "-q", str(CLIENT)], capture_output=True, text=True,
                          timeout=900)
    assert inst.returncode == 0, inst.stderr[-4000:]
    took = time.monotonic() - t
    frozen = subprocess.run([str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True,
                            check=True).stdout
    names = {p["name"].lower().replace("_", "-") for p in json.loads(frozen)}
    assert "rice-client" in names
    assert not names & {"torch", "fastapi", "pydantic", "pydantic-core", "starlette", "uvicorn", "opencv-python",
                        "opencv-python-headless", "scipy", "rice-service"}, names
    kw = stub_frame(48, 64, 3)
    code = (f"import numpy as np, rice_client\n"
            f"from rice_client import GrpcClient\n"
            f"assert '{tmp_path}' in rice_client.__file__, rice_client.__file__\n"
            f"rgb = np.zeros((48, 64, 3), np.uint8); depth = np.full((48, 64), 0.8, np.float32)\n"
            f"initial = np.zeros((48, 64), np.uint16); initial[10:30, 10:30] = 1\n"
            f"with GrpcClient({stub.grpc!r}) as g:\n"
            f"    print(g.refine(rgb, initial, depth, intrinsics={kw['intrinsics']!r}, timeout_s=20).num_objects)\n")
    run = subprocess.run([str(py), "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "1"
    print(f"fresh-venv install of rice-client: {took:.0f} s")
