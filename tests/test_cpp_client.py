"""The C++ gRPC client (examples/cpp): CMake builds it (once, cached), and over ``RefineStream`` it gets
the demo frame refined by a real ``rice serve`` with the same labels as the Python engine; it waits out
RESOURCE_EXHAUSTED with the server's retry hint and reports refusals.

The build needs Debian's cmake, g++, libgrpc++-dev, libprotobuf-dev, protobuf-compiler,
protobuf-compiler-grpc and nlohmann-json3-dev (``make cpp-deps``); without them these tests skip.
The build is cached in ``$RICE_CPP_CACHE`` (default ``~/.cache/rice/cpp``), keyed by the contents of
examples/cpp and the proto, so another clone of the same sources reuses it.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest

from rice_engine import io as rio
from rice_engine.types import Frame, Intrinsics, RefineParams
from service.testing import fault_seed

from helpers import ServeProcess, wait_for

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "examples" / "cpp"
PROTO = REPO / "protos" / "rice" / "v1" / "refiner.proto"
DEMO = REPO / "rice_engine" / "assets" / "demo"
CACHE = Path(os.environ.get("RICE_CPP_CACHE", Path.home() / ".cache" / "rice" / "cpp"))
TOOLS = ("cmake", "c++", "make", "protoc", "grpc_cpp_plugin")
HEADERS = ("grpcpp/grpcpp.h", "google/protobuf/message.h", "nlohmann/json.hpp")
INCLUDE_DIRS = (Path("/usr/include"), Path("/usr/local/include"))
# a search in which every sampled child is kept (threshold 0, no SGS-Net), so the labels depend on the seed
SEARCH = dict(iterations=2, branch=2, threshold=0.0, use_sgs=False, seed=2)
SEARCH_ARGS = ["--iterations", "2", "--branch", "2", "--threshold", "0", "--use-sgs", "false", "--seed", "2"]


def _missing() -> list[str]:
    missing = [t for t in TOOLS if shutil.which(t) is None]
    return missing + [h for h in HEADERS if not any((d / h).is_file() for d in INCLUDE_DIRS)]


def _sources() -> list[tuple[str, Path]]:
    """(path relative to the repository, file) of everything the build reads."""
    files = [(f"examples/cpp/{p.name}", p) for p in sorted(SRC.iterdir()) if p.is_file()]
    return files + [("protos/rice/v1/refiner.proto", PROTO)]


@pytest.fixture(scope="module")
def client_bin() -> Path:
    missing = _missing()
    if missing:
        pytest.skip(f"no C++ gRPC toolchain ({', '.join(missing)} missing): `make cpp-deps` installs it")
    h = hashlib.sha256()
    for rel, p in _sources():
        h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
    root = CACHE / h.hexdigest()[:16]
    exe = root / "build" / "rice_client"
    CACHE.mkdir(parents=True, exist_ok=True)
    with open(CACHE / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time, also across test sessions
        if not exe.is_file():
            for old in CACHE.iterdir():  # keep only the build of these sources
                if old.is_dir() and old != root:
                    shutil.rmtree(old, ignore_errors=True)
            for rel, p in _sources():  # a copy, so that the cache is not tied to this clone's path
                (root / "src" / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(p, root / "src" / rel)
            jobs = os.environ.get("RICE_CPP_JOBS", str(os.cpu_count() or 1))
            for cmd in (["cmake", "-S", str(root / "src" / "examples" / "cpp"), "-B", str(root / "build"),
                         "-DCMAKE_BUILD_TYPE=Release"],
                        ["cmake", "--build", str(root / "build"), "--parallel", jobs]):
                out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
                assert out.returncode == 0, f"{' '.join(cmd)} failed:\n{out.stdout[-4000:]}\n{out.stderr[-4000:]}"
    assert exe.is_file()
    return exe


def run_client(exe: Path, *args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def demo_wire() -> tuple[dict[str, bytes], dict]:
    wire = {name: (DEMO / f"{name}.png").read_bytes() for name in ("rgb", "depth", "initial")}
    return wire, json.loads((DEMO / "meta.json").read_text())


# --------------------------------------------------------------------------- a real service, the real engine
@pytest.fixture(scope="module")
def direct():
    """The shipped engine in this process, with one torch thread as in the served worker."""
    import torch

    from rice_engine.refiner import Refiner

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield Refiner.load(device="cpu")
    torch.set_num_threads(old)


def test_cpp_client_gets_what_the_python_engine_returns(client_bin, real_service, direct, tmp_path) -> None:
    out = run_client(client_bin, "--target", real_service.grpc, "--frame", DEMO, "--out", tmp_path / "refined.png",
                     "--deadline-ms", 120000, "--request-id", "cpp-demo-1", *SEARCH_ARGS)
    assert out.returncode == 0, out.stderr + out.stdout
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["request_id"] == "cpp-demo-1" and summary["tries"] == 1 and not summary["partial"], summary
    got = rio.read_labels(tmp_path / "refined.png")

    # the same request to the engine in-process: the arrays the service decodes from the same bytes
    wire, meta = demo_wire()
    frame = Frame(rgb=rio.decode_rgb(wire["rgb"]), depth=rio.decode_depth(wire["depth"], meta["depth_scale"]),
                  intrinsics=Intrinsics(**meta["intrinsics"]))
    initial = rio.decode_labels(wire["initial"])
    expected = direct.refine(frame, initial, None, RefineParams(**SEARCH))
    assert expected.stats.accepted > 0, "the search kept nothing: the comparison would prove little"
    assert got.dtype == np.uint16 and got.shape == initial.shape
    assert np.array_equal(got, expected.labels)
    assert summary["num_objects"] == len(expected.objects) == int(got.max())
    assert [(o["id"], o["area"], o["op"]) for o in summary["objects"]] == \
        [(o.id, o.area, o.op) for o in expected.objects]
    assert summary["score"] == pytest.approx(expected.score, abs=1e-5)
    assert summary["stats"]["accepted"] == expected.stats.accepted
    # the human-readable part: one table row per object, then the tree and the file written
    assert f"{summary['num_objects']} objects" in out.stdout and "tree:" in out.stdout
    assert f"wrote {tmp_path / 'refined.png'}" in out.stdout


# --------------------------------------------------------------------------- a stub service: overload, refusals
@pytest.fixture(scope="module")
def busy_service():
    """One worker and no queue: while one request runs, the next is refused RESOURCE_EXHAUSTED."""
    srv = ServeProcess(["--workers-per-device", "1", "--queue-size", "0", "--retry-after-s", "0.3"])
    yield srv
    srv.close()


def rest_refine(url: str, wire: dict[str, bytes], params: dict, accept: str = "image/png") -> httpx.Response:
    files = {k: (f"{k}.png", v, "image/png") for k, v in wire.items()}
    files["params"] = (None, json.dumps(params), "application/json")
    return httpx.post(url + "/v1/refine", files=files, headers={"Accept": accept}, timeout=120)


def test_cpp_client_waits_out_resource_exhausted(client_bin, busy_service, tmp_path) -> None:
    wire, meta = demo_wire()
    base = {"intrinsics": meta["intrinsics"], "depth_scale": meta["depth_scale"]}
    # keep the only worker busy for 3 s (the stub engine's "sleep" fault)
    blocker = threading.Thread(target=rest_refine, args=(busy_service.url, wire,
                                                         {**base, "seed": fault_seed("sleep", 3000)}))
    blocker.start()
    try:
        assert wait_for(lambda: httpx.get(busy_service.url + "/readyz").json()["busy_workers"] == 1, 30)
        out = run_client(client_bin, "--target", busy_service.grpc, "--frame", DEMO, "--out",
                         tmp_path / "refined.png", "--retries", 40, "--deadline-ms", 30000)
    finally:
        blocker.join(60)
    assert out.returncode == 0, out.stderr + out.stdout
    assert re.search(r"RESOURCE_EXHAUSTED: queue full.*; retrying in \d+\.\d s \(retry 1 of 40\)", out.stderr), \
        out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["tries"] >= 2 and summary["num_objects"] > 0
    # the labels are the service's answer to the same request over REST
    same = rest_refine(busy_service.url, wire, base)
    assert same.status_code == 200, same.text
    assert np.array_equal(rio.read_labels(tmp_path / "refined.png"), rio.decode_labels(same.content))


def test_cpp_client_reports_a_refusal(client_bin, busy_service, tmp_path) -> None:
    frame = tmp_path / "frame"
    shutil.copytree(DEMO, frame)
    (frame / "initial.png").write_text("not a PNG\n")
    out = run_client(client_bin, "--target", busy_service.grpc, "--frame", frame, "--out", tmp_path / "x.png")
    assert out.returncode == 2, out.stderr + out.stdout
    assert "refused: INVALID_ARGUMENT (initial): initial: not a PNG or .npy image" in out.stderr, out.stderr
    assert not (tmp_path / "x.png").exists()
    usage = run_client(client_bin, "--target", busy_service.grpc)
    assert usage.returncode == 1 and "--frame is required" in usage.stderr
