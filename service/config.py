"""The service's settings: one pydantic object read from ``RICE_*`` variables.

Every field is also a ``rice serve`` flag of the same name (``http_port`` ↔
``--http-port`` ↔ ``RICE_HTTP_PORT``); flags win over the environment.

Limits policy (documented in the README's API section):
- *clamped, with a note in the response*: ``budget.max_nodes``,
  ``budget.max_edges``, ``budget.deadline_ms``, ``tree.iterations``,
  ``tree.branch``, ``tree.perturbations`` — asking for more compute than the
  server allows still gets an answer, within the server's budget;
- *rejected before queueing*: payloads over ``max_payload_bytes`` (413), images
  over ``max_image_pixels`` (413), initial labels with more than
  ``max_objects`` objects (422) — these cannot be shrunk without changing what
  was asked.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from typing import Literal, Optional

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_ENGINE = "rice_engine.refiner:Refiner"

log = logging.getLogger("rice.config")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="RICE_", extra="ignore", validate_default=True)

    # --- network
    host: str = Field("0.0.0.0", description="address both servers bind to")
    http_port: int = Field(8080, ge=0, le=65535, description="REST port (0 = ephemeral)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0 = ephemeral)")
    grpc_max_connection_age_s: Optional[float] = Field(
        300.0, gt=0, description="close gRPC connections after this age so a Kubernetes L4 balancer can rebalance")
    grpc_max_connection_age_grace_s: float = Field(30.0, ge=0, description="grace for in-flight RPCs at max age")
    tls_cert_file: Optional[str] = Field(None, description="PEM certificate: serve HTTPS and gRPC over TLS")
    tls_key_file: Optional[str] = Field(None, description="PEM private key for tls_cert_file")

    # --- workers
    devices: str = Field("auto", description="auto | cpu | cuda:0,cuda:1,… (one or more device slots)")
    workers_per_device: int = Field(1, ge=1, le=64, description="worker processes per device")
    torch_threads: int = Field(0, ge=0, le=256, description="torch threads per CPU worker (0 = cores / workers)")
    thread_governor: bool = Field(True, description="a CPU worker whose cores another process keeps busy runs "
                                                    "with one torch thread until they are free again "
                                                    "(ThreadGovernor in service/runtime/worker.py)")
    engine: str = Field(DEFAULT_ENGINE, description="module:Class whose .load(weights=, device=) returns the refiner")
    weights: Optional[str] = Field(None, description="checkpoint path (default: the shipped weights)")
    load_timeout_s: float = Field(300.0, gt=0, description="a worker that has not loaded by then is replaced")

    # --- queue, deadlines, reliability
    queue_size: int = Field(16, ge=0, le=100000, description="requests waiting for a worker; more are refused (429)")
    default_deadline_ms: float = Field(30000.0, gt=0, description="deadline when a request sets none")
    max_deadline_ms: float = Field(120000.0, gt=0, description="longest deadline a request may ask for (clamped)")
    retry_after_s: float = Field(1.0, gt=0, description="retry hint sent with overload / unavailable errors")
    heartbeat_interval_s: float = Field(1.0, gt=0, description="workers report liveness this often")
    stall_timeout_s: float = Field(10.0, gt=0, description="a worker silent for this long, or busy this long past "
                                                           "its request's deadline, is stalled and replaced")
    restart_backoff_s: float = Field(0.5, ge=0, description="first restart delay after a worker fails")
    restart_backoff_max_s: float = Field(30.0, ge=0, description="restart delay cap (doubling per consecutive failure)")
    drain_timeout_s: float = Field(20.0, ge=0, description="on SIGTERM, how long queued and running work may finish "
                                                           "(keep below Kubernetes' terminationGracePeriodSeconds)")
    ready_min_workers: int = Field(0, ge=0, description="ready workers needed for /readyz (0 = all slots)")
    stream_window: int = Field(4, ge=1, le=64, description="frames of one RefineStream in flight at once")

    # --- limits
    max_payload_bytes: int = Field(64 * 2**20, ge=1024, description="largest request body / gRPC message")
    max_image_pixels: int = Field(4096 * 4096, ge=64, description="largest width × height accepted")
    max_objects: int = Field(256, ge=1, description="most objects allowed in the initial labels (rejected above)")
    max_nodes: int = Field(2000, ge=1, description="tree node budget cap (clamped)")
    max_edges: int = Field(10000, ge=0, description="tree edge budget cap (clamped)")
    max_iterations: int = Field(10, ge=0, description="cap on tree.iterations (clamped)")
    max_branch: int = Field(10, ge=1, description="cap on tree.branch (clamped)")
    max_perturbations: int = Field(10, ge=1, description="cap on tree.perturbations (clamped)")

    # --- access and logs
    api_key: Optional[str] = Field(None, description="if set, required as X-API-Key / Bearer (REST) or x-api-key "
                                                     "metadata (gRPC)")
    public_probes: bool = Field(True, description="serve /healthz, /readyz, /metrics and gRPC health without the key")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log threshold")
    log_format: Literal["json", "text"] = Field("json", description="json: one object per line with request ids")

    @field_validator("devices")
    @classmethod
    def _check_devices(cls, v: str) -> str:
        v = v.strip()
        if v in ("auto", "cpu"):
            return v
        for d in v.split(","):
            d = d.strip()
            if not (d == "cpu" or (d.startswith("cuda:") and d[5:].isdigit())):
                raise ValueError(f"expected auto, cpu or cuda:N[,cuda:M…], got {v!r}")
        return v

    @field_validator("engine")
    @classmethod
    def _check_engine(cls, v: str) -> str:
        if ":" not in v:
            raise ValueError(f"expected module:attribute, got {v!r}")
        return v

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, v: object) -> object:
        return v.lower() if isinstance(v, str) else v

    # ------------------------------------------------------------------ derived
    def device_list(self) -> list[str]:
        """The device of each distinct device slot (before × workers_per_device)."""
        if self.devices == "cpu":
            return ["cpu"]
        if self.devices == "auto":
            return auto_devices()
        return [d.strip() for d in self.devices.split(",")]

    def slots(self) -> list[str]:
        """One device string per worker process."""
        return [d for d in self.device_list() for _ in range(self.workers_per_device)]

    def threads_for(self, device: str, n_workers: int) -> int:
        if self.torch_threads:
            return self.torch_threads
        if device != "cpu":
            return 1
        return max(1, (os.cpu_count() or 1) // max(1, n_workers))

    def min_ready(self, n_slots: int) -> int:
        return min(n_slots, self.ready_min_workers) if self.ready_min_workers else n_slots


@dataclass(frozen=True)
class CudaProbe:
    """What the GPU probe found: ``count`` usable CUDA devices and, when there are none, ``reason``."""

    count: int
    reason: str = ""
    torch: Optional[str] = None  # torch.__version__
    cuda: Optional[str] = None  # torch.version.cuda (None: a CPU-only build)
    names: tuple[str, ...] = ()
    failed: bool = False  # the probe itself went wrong (timeout, crash, torch not importable)


# run in a subprocess: everything the API process needs to say why there is no GPU
_PROBE = r"""
import json, warnings
out = {}
try:
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        import torch
        out["torch"] = torch.__version__
        out["cuda"] = torch.version.cuda
        out["available"] = bool(torch.cuda.is_available())
        out["count"] = torch.cuda.device_count() if out["available"] else 0
        out["names"] = [torch.cuda.get_device_name(i) for i in range(out["count"])]
    out["warnings"] = [str(x.message).strip().splitlines()[0] for x in w if "cuda" in str(x.message).lower()]
except Exception as e:  # noqa: BLE001
    out["error"] = f"{type(e).__name__}: {e}"
print(json.dumps(out))
"""


def probe_cuda(timeout_s: float = 60.0) -> CudaProbe:
    """The CUDA devices torch can use, asked of a short subprocess, with the reason when none.

    The API process never imports torch; a probe keeps it light and also sees
    a CPU-only torch build as zero devices.
    """
    import subprocess
    import sys

    cvd = os.environ.get("CUDA_VISIBLE_DEVICES", None)
    if cvd in ("", "-1"):
        return CudaProbe(0, f"CUDA_VISIBLE_DEVICES={cvd!r} hides every GPU")
    try:
        out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return CudaProbe(0, f"the GPU probe (import torch; torch.cuda.device_count()) took over {timeout_s:g} s",
                         failed=True)
    except OSError as e:
        return CudaProbe(0, f"the GPU probe could not start: {e}", failed=True)
    try:
        info = json.loads(out.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = (out.stderr or "").strip().splitlines()[-1:] or [f"exit code {out.returncode}"]
        return CudaProbe(0, f"the GPU probe failed: {tail[0]}", failed=True)
    if "error" in info:
        return CudaProbe(0, f"torch cannot be imported ({info['error']})", failed=True)
    ver, cuda = info.get("torch"), info.get("cuda")
    n = int(info.get("count") or 0)
    names = tuple(info.get("names") or ())
    if n:
        return CudaProbe(n, "", ver, cuda, names)
    if not cuda:
        why = f"torch {ver} is a CPU-only build (install the CUDA build of the same version for a GPU)"
    else:
        hint = "; ".join(info.get("warnings") or []) or "no GPU, no driver, or a driver too old for it"
        why = (f"torch {ver} is built for CUDA {cuda} but sees no usable GPU ({hint}); CUDA {cuda.split('.')[0]} "
               f"needs an NVIDIA driver >= {min_driver_for(cuda)}")
    return CudaProbe(0, why, ver, cuda)


def min_driver_for(cuda: str) -> str:
    """The oldest Linux NVIDIA driver branch that runs CUDA ``cuda``'s major version (minor-version
    compatibility, as NVIDIA's CUDA compatibility table gives it)."""
    major = int(str(cuda).split(".")[0])
    return {11: "450.80.02", 12: "525.60.13", 13: "580.65.06"}.get(major, f"the {major}.x release's")


def auto_devices(probe: Optional[CudaProbe] = None) -> list[str]:
    """``devices=auto``: every CUDA device torch can use, else the CPU, said in the log either way
    (a warning with the reason when a GPU was expected but cannot be used)."""
    p = probe if probe is not None else probe_cuda()
    if p.count:
        log.info("devices=auto: using %d CUDA device(s)", p.count,
                 extra={"devices": [f"cuda:{i}" for i in range(p.count)], "gpus": list(p.names),
                        "torch": p.torch, "torch_cuda": p.cuda})
        return [f"cuda:{i}" for i in range(p.count)]
    expected = p.failed or bool(p.cuda) or _nvidia_gpu_present()
    msg = f"devices=auto: running on the CPU: {p.reason}"
    if expected:
        log.warning(msg, extra={"torch": p.torch, "torch_cuda": p.cuda, "reason": p.reason})
    else:
        log.info(msg, extra={"torch": p.torch, "torch_cuda": p.cuda, "reason": p.reason})
    return ["cpu"]


def _nvidia_gpu_present() -> bool:
    """An NVIDIA kernel driver is loaded (a GPU the CPU fallback leaves idle)."""
    return os.path.exists("/proc/driver/nvidia/version") or os.path.exists("/dev/nvidia0")


def detect_cuda_devices(timeout_s: float = 60.0) -> int:
    """Number of CUDA devices torch can use (see :func:`probe_cuda`)."""
    return probe_cuda(timeout_s).count
