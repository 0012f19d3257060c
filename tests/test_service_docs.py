"""The README's API examples (curl and Python), the robot-loop example and ``rice demo`` work as written."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from rice_engine import io as rio
from rice_engine.data.frame_format import write_frame
from rice_engine.types import Frame, Intrinsics
from service.config import Settings
from service.server import ThreadedServer
from service.testing import synthetic_frame

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def api_section() -> str:
    text = README.read_text()
    m = re.search(r"^## API\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, "README.md has no '## API' section"
    return m.group(1)


def blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", api_section(), re.S | re.M)


@pytest.fixture(scope="module")
def server():
    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", queue_size=8, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=30)
    yield srv
    srv.stop()


@pytest.fixture()
def workdir(tmp_path: Path) -> Path:
    rgb, depth, initial, _ = synthetic_frame(120, 160, 4)
    rio.write_rgb(tmp_path / "rgb.png", rgb)
    rio.write_depth(tmp_path / "depth.png", depth, 0.0001)
    rio.write_labels(tmp_path / "initial.png", initial)
    return tmp_path


def localize(code: str, server) -> str:
    return code.replace("127.0.0.1:8080", f"127.0.0.1:{server.server.http_port}").replace(
        "127.0.0.1:50051", server.grpc_target)


def env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def test_readme_curl_example(server, workdir: Path) -> None:
    (code,) = [b for b in blocks("bash") if "/v1/refine" in b]
    out = subprocess.run(["bash", "-euo", "pipefail", "-c", localize(code, server)], cwd=workdir,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr + out.stdout
    assert re.search(r"x-rice-num-objects: 5", out.stdout, re.I), out.stdout
    labels = rio.read_labels(workdir / "refined.png")
    assert labels.shape == (120, 160) and labels.max() == 5


def test_readme_score_curl_example(server, workdir: Path) -> None:
    (code,) = [b for b in blocks("bash") if "/v1/score" in b]
    out = subprocess.run(["bash", "-euo", "pipefail", "-c", localize(code, server)], cwd=workdir,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr + out.stdout
    d = json.loads((workdir / "score.json").read_text())
    assert 0.0 <= d["score"] <= 1.0 and [o["id"] for o in d["objects"]] == [1, 2, 3, 4, 5]
    score, keeps = out.stdout.strip().split(" ", 1)
    assert float(score) == d["score"] and len(ast.literal_eval(keeps)) == 5


def test_readme_python_example(server, workdir: Path) -> None:
    (code,) = blocks("python")
    out = subprocess.run([sys.executable, "-c", localize(code, server)], cwd=workdir, capture_output=True,
                         text=True, timeout=120, env=env())
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("5 (120, 160) uint16")
    assert [ln.split()[0] for ln in lines[1:-1]] == ["frame-0", "frame-1", "frame-2"]
    assert all(ln.endswith("5 None") for ln in lines[1:-1])
    assert lines[-1].startswith("score ") and lines[-1].endswith("0 (120, 160)"), lines[-1]


def test_robot_loop_example(server) -> None:
    out = subprocess.run([sys.executable, str(REPO / "examples" / "robot_loop.py"), "--target", server.grpc_target,
                          "--frames", "4", "--hz", "20"], capture_output=True, text=True, timeout=60, env=env())
    assert out.returncode == 0, out.stderr
    counts = eval(out.stdout.strip().splitlines()[-1], {})  # the loop prints its counts dict last
    assert counts == {"sent": 4, "ok": 4, "partial": 0, "refused": 0}
    assert "tick-3:" in out.stdout and "grasp #" in out.stdout


def test_rice_demo_and_client(server, tmp_path: Path) -> None:
    rgb, depth, initial, intr = synthetic_frame(120, 160, 4)
    frame_dir = write_frame(tmp_path / "frame", Frame(rgb=rgb, depth=depth, intrinsics=Intrinsics(*intr)),
                            initial=initial)
    demo = subprocess.run([sys.executable, "-m", "service.cli", "demo", "--url", server.http_url, "--grpc",
                           server.grpc_target, "--frame", str(frame_dir), "--out", str(tmp_path / "demo")],
                          capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
    assert demo.returncode == 0, demo.stderr
    assert "same labels as REST: True" in demo.stdout
    overlay = rio.read_rgb(tmp_path / "demo" / "rest_overlay.png")
    assert overlay.shape == (120, 3 * 160, 3)
    assert json.loads((tmp_path / "demo" / "grpc_result.json").read_text())["num_objects"] == 5
    for where in (["--grpc", server.grpc_target], ["--url", server.http_url, "--body", "protobuf"]):
        cli = subprocess.run([sys.executable, "-m", "service.cli", "client", *where, "--frame", str(frame_dir),
                              "--out", str(tmp_path / "cli"), "--iterations", "50"],
                             capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
        assert cli.returncode == 0, cli.stderr
        summary = json.loads(cli.stdout.strip().splitlines()[-1])
        assert summary["num_objects"] == 5 and any("tree.iterations clamped" in n for n in summary["notes"])
        assert rio.read_labels(tmp_path / "cli" / "labels.png").shape == (120, 160)


def test_rice_client_score(server, tmp_path: Path) -> None:
    rgb, depth, initial, intr = synthetic_frame(120, 160, 4)
    frame_dir = write_frame(tmp_path / "frame", Frame(rgb=rgb, depth=depth, intrinsics=Intrinsics(*intr)),
                            initial=initial)
    for where in (["--grpc", server.grpc_target], ["--url", server.http_url]):
        cli = subprocess.run([sys.executable, "-m", "service.cli", "client", *where, "--frame", str(frame_dir),
                              "--score", "--out", str(tmp_path / "cli")],
                             capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
        assert cli.returncode == 0, cli.stderr
        summary = json.loads(cli.stdout.strip().splitlines()[-1])
        assert summary["num_objects"] == 5 and 0.0 <= summary["score"] <= 1.0
        saved = json.loads((tmp_path / "cli" / "score.json").read_text())
        assert saved["score"] == summary["score"] and [o["id"] for o in saved["objects"]] == [1, 2, 3, 4, 5]
        assert rio.read_labels(tmp_path / "cli" / "missed_labels.png").shape == (120, 160)


def test_rice_demo_without_the_bundled_frame_skips_cleanly(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "service.cli", "demo", "--frame", str(tmp_path / "missing")],
                         capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
    assert out.returncode == 0 and "skipped" in out.stdout and "missing" in out.stdout
