"""Shared fixtures: the real labeled frames in ../shared/data (evaluation only)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RICE_SHARED", REPO.parent / "shared"))
YCBV = SHARED / "data" / "ycbv"


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    if not YCBV.is_dir():
        pytest.skip(f"real YCB-Video frames not found at {YCBV} (set RICE_SHARED)")
    return YCBV


@pytest.fixture(scope="session")
def real_service():
    """One real ``rice serve`` with the shipped engine on loopback, shared by the browser and C++ client tests.

    One CPU worker with one torch thread (so an in-process ``Refiner`` with one thread gives the same
    labels); deadlines and the stall timeout are generous so that a busy test machine slows it down
    rather than failing it.
    """
    pytest.importorskip("torch")
    from helpers import ServeProcess

    srv = ServeProcess(["--workers-per-device", "1", "--torch-threads", "1", "--default-deadline-ms", "120000",
                        "--stall-timeout-s", "120"],
                       engine="rice_engine.refiner:Refiner", ready_s=600)
    yield srv
    srv.close(graceful=True)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module's tests: small networks on a shared 2-core machine run many times
    faster so (use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def added_head(tmp_path):
    """``added_head(switch)`` → (nets, nets with the head of an addable config switch such as
    ``"sgs_geo"``, the checkpoint's path): both loaded from one seeded random checkpoint, in eval mode."""
    import torch

    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets, load_checkpoint, save_checkpoint

    def make(switch: str):
        torch.manual_seed(0)
        path = tmp_path / "base.pt"
        save_checkpoint(RiceNets(NetConfig(), pretrained=False), path, half=False)
        without, _ = load_checkpoint(path)
        with_head, _ = load_checkpoint(path, add={switch: True})
        assert not getattr(without.cfg, switch) and getattr(with_head.cfg, switch)
        return without.eval(), with_head.eval(), path

    return make


@pytest.fixture(scope="module")
def random_nets():
    """Untrained networks of the default size, seeded: for tests of rules, not of what the weights learned."""
    import torch

    from rice_engine.nets.config import NetConfig
    from rice_engine.nets.model import RiceNets

    torch.manual_seed(0)
    return RiceNets(NetConfig())


@pytest.fixture(scope="module")
def stub_server():
    """A real server on loopback (REST + gRPC, ephemeral ports) with one stub-engine worker, for one module."""
    from service.config import Settings
    from service.server import ThreadedServer

    s = Settings(host="127.0.0.1", http_port=0, grpc_port=0, devices="cpu", workers_per_device=1,
                 engine="service.testing:StubRefiner", heartbeat_interval_s=0.2, log_level="warning")
    srv = ThreadedServer(s).start(wait_ready_s=60)
    yield srv
    srv.stop()
