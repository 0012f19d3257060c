"""``devices=auto``: how the GPU probe decides, and that a CPU fallback is said in the log with its
reason (a warning when a GPU was to be expected). The probe's subprocess is mocked."""

from __future__ import annotations

import json
import logging
import subprocess

import pytest

import service.config as config
from service.config import CudaProbe, Settings, auto_devices, probe_cuda


def _fake_run(stdout: str = "", returncode: int = 0, raises: BaseException | None = None):
    def run(cmd, **kw):
        assert "torch" in cmd[-1]  # the probe imports torch in a child process, never here
        if raises is not None:
            raise raises
        return subprocess.CompletedProcess(cmd, returncode, stdout=stdout, stderr="Traceback ...\nboom\n")
    return run


@pytest.fixture(autouse=True)
def _visible(monkeypatch):
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)


def test_two_gpus_become_two_devices_and_are_logged(monkeypatch, caplog) -> None:
    out = json.dumps({"torch": "2.13.0", "cuda": "13.0", "available": True, "count": 2,
                      "names": ["NVIDIA H100 80GB HBM3"] * 2, "warnings": []})
    monkeypatch.setattr(subprocess, "run", _fake_run(out))
    with caplog.at_level(logging.INFO, logger="rice.config"):
        assert Settings(devices="auto").device_list() == ["cuda:0", "cuda:1"]
    rec = [r for r in caplog.records if r.name == "rice.config"]
    assert rec and rec[-1].levelno == logging.INFO and "2 CUDA device" in rec[-1].getMessage()


def test_a_cuda_build_that_sees_no_gpu_warns_with_the_driver_it_needs(monkeypatch, caplog) -> None:
    out = json.dumps({"torch": "2.13.0", "cuda": "13.0", "available": False, "count": 0, "names": [],
                      "warnings": ["CUDA initialization: The NVIDIA driver on your system is too old "
                                   "(found version 12080)."]})
    monkeypatch.setattr(subprocess, "run", _fake_run(out))
    with caplog.at_level(logging.INFO, logger="rice.config"):
        assert Settings(devices="auto").device_list() == ["cpu"]
    warn = [r for r in caplog.records if r.name == "rice.config" and r.levelno == logging.WARNING]
    assert len(warn) == 1, caplog.records
    msg = warn[0].getMessage()
    assert "running on the CPU" in msg and "CUDA 13.0" in msg and "too old" in msg and ">= 580.65.06" in msg


@pytest.mark.parametrize("fake, needle", [
    (_fake_run(raises=subprocess.TimeoutExpired("python", 60)), "took over"),
    (_fake_run(stdout="", returncode=1), "probe failed: boom"),
    (_fake_run(json.dumps({"error": "ImportError: libcudart.so.13: cannot open shared object file"})),
     "torch cannot be imported (ImportError: libcudart"),
])
def test_a_failed_probe_is_a_warning_with_its_reason(monkeypatch, caplog, fake, needle) -> None:
    monkeypatch.setattr(subprocess, "run", fake)
    monkeypatch.setattr(config, "_nvidia_gpu_present", lambda: False)
    with caplog.at_level(logging.INFO, logger="rice.config"):
        assert Settings(devices="auto").device_list() == ["cpu"]
    warn = [r.getMessage() for r in caplog.records if r.name == "rice.config" and r.levelno == logging.WARNING]
    assert len(warn) == 1 and needle in warn[0], warn


def test_a_cpu_build_without_a_driver_is_only_an_info_line(monkeypatch, caplog) -> None:
    out = json.dumps({"torch": "2.13.0+cpu", "cuda": None, "available": False, "count": 0, "names": [],
                      "warnings": []})
    monkeypatch.setattr(subprocess, "run", _fake_run(out))
    monkeypatch.setattr(config, "_nvidia_gpu_present", lambda: False)
    with caplog.at_level(logging.INFO, logger="rice.config"):
        assert Settings(devices="auto").device_list() == ["cpu"]
    rec = [r for r in caplog.records if r.name == "rice.config"]
    assert [r.levelno for r in rec] == [logging.INFO]
    assert "CPU-only build" in rec[0].getMessage()


def test_a_cpu_build_on_a_gpu_machine_warns(monkeypatch, caplog) -> None:
    monkeypatch.setattr(config, "_nvidia_gpu_present", lambda: True)
    with caplog.at_level(logging.INFO, logger="rice.config"):
        assert auto_devices(CudaProbe(0, "torch 2.13.0+cpu is a CPU-only build", "2.13.0+cpu", None)) == ["cpu"]
    warn = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warn == ["devices=auto: running on the CPU: torch 2.13.0+cpu is a CPU-only build"]


def test_cuda_visible_devices_empty_hides_every_gpu_without_a_probe(monkeypatch) -> None:
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    monkeypatch.setattr(subprocess, "run", _fake_run(raises=AssertionError("no probe needed")))
    p = probe_cuda()
    assert p.count == 0 and "hides every GPU" in p.reason


def test_the_real_probe_on_this_machine_names_its_torch() -> None:
    """No mock: this machine's torch (the CPU build in CI) answers, with a reason when it has no GPU."""
    p = probe_cuda(timeout_s=120)
    assert p.torch and p.torch.startswith("2.") and not p.failed
    assert p.count > 0 or p.reason


def test_explicit_devices_do_not_probe(monkeypatch) -> None:
    monkeypatch.setattr(subprocess, "run", _fake_run(raises=AssertionError("probed")))
    assert Settings(devices="cuda:1,cuda:0").device_list() == ["cuda:1", "cuda:0"]
    assert Settings(devices="cpu").device_list() == ["cpu"]
