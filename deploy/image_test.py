#!/usr/bin/env python3
"""``make image-test``: build the CPU image, run it, and check it from outside the container.

Steps (each bounded in time; the container is removed at the end, also on failure):

1. the engine: ``docker`` when a Docker daemon answers, else ``podman`` (the Makefile installs
   Debian's ``podman``, ``runc`` and ``debootstrap`` first). podman runs with ``--runtime runc
   --cgroup-manager=cgroupfs`` and a containers.conf of its own (``default_ulimits = []``, file
   events) under the cache folder, never the system's;
2. the base image: the Dockerfile's default (``PYTHON_IMAGE``, python:3.11-slim-bookworm) when an
   image registry answers, else a Debian rootfs with Python made by ``debootstrap`` (bookworm:
   Python 3.11, the same Debian release as the public base), imported as
   ``localhost/rice-base:…`` and passed as ``--build-arg PYTHON_IMAGE``; it carries this machine's
   CA bundle (pip's ``cert``), so that pip in the build reaches PyPI through the same
   TLS-intercepting proxy as the host. The rootfs tarball is
   cached under ``~/.cache/rice/image/`` and the imported image reused while it exists;
3. the torch wheel: asks this machine's pip (the one ``make install`` uses, config and all)
   which file ``pip install torch==…`` would take, without downloading it. When that is a local
   CPU build (``+cpu``), the build gets it from a one-wheel index served on 127.0.0.1
   (``--build-arg TORCH_INDEX_URL``) and the build runs with ``--network host``; the local
   indexes and wheel folders in pip's configuration are served the same way
   (``PIP_EXTRA_INDEX_URL``, ``PIP_FIND_LINKS`` build arguments), so the image gets the same
   wheels as the host. Otherwise the Dockerfile's default (PyTorch's CPU index) applies;
4. ``build --target cpu`` (podman: ``--format docker``, so the HEALTHCHECK is kept), under
   ``nice -n 10``; the engine's layer cache makes a rebuild fast;
5. run it with ``--network host`` on two free high ports of 127.0.0.1 (``RICE_HOST``,
   ``RICE_HTTP_PORT``, ``RICE_GRPC_PORT``), wait for ``/readyz``;
6. checks: the demo frame (rice_engine/assets/demo) refined through REST and gRPC with
   rice_client gives the same labels; every process in the container runs as a non-root user;
   torch in the image is the CPU build; the image's HEALTHCHECK is there (on /healthz) and
   passes; SIGTERM stops the container, exit code 0, within the grace period (40 s, the
   ``stop_grace_period`` of deploy/docker-compose.yml and ``--stop-timeout`` of docs/deploy.md).

Prints one line per step with its time and, at the end, a JSON summary (also written to
``build/image-test.json``). Environment: ``IMAGE_TEST_ENGINE`` (docker|podman),
``IMAGE_TEST_BASE`` (auto|public|debootstrap|an image reference), ``IMAGE_TEST_CACHE``
(default ~/.cache/rice/image), ``IMAGE_TEST_DEBIAN_MIRROR`` (default http://deb.debian.org/debian),
``IMAGE_TEST_PIP_PORT`` (the pip server's fixed port, default 47391: its URLs are build arguments,
so a fixed port keeps the layer cache). The built image stays (tag ``localhost/rice-service:
cpu-image-test``) as the cache of the next run; the container never does.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import html
import http.server
import json
import os
import re
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any, Iterator, Optional

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "rice_engine" / "assets" / "demo"
CACHE = Path(os.environ.get("IMAGE_TEST_CACHE") or Path.home() / ".cache" / "rice" / "image")
IMAGE = "localhost/rice-service:cpu-image-test"
GRACE_S = 40.0  # deploy/docker-compose.yml stop_grace_period, docs/deploy.md --stop-timeout
SUITE = "bookworm"  # python:3.11-slim-bookworm's Debian; its python3 is 3.11
BASE_DEBS = ["python3", "python3-venv", "python-is-python3", "ca-certificates"]
READY_TIMEOUT_S = 300.0
DEADLINE_MS = 120000.0  # service.config.Settings.max_deadline_ms
BUILD_TIMEOUT_S = 3600.0
DEBOOTSTRAP_TIMEOUT_S = 1200.0

T0 = time.monotonic()
TIMES: dict[str, float] = {}


def log(msg: str) -> None:
    print(f"image-test [{time.monotonic() - T0:6.1f} s] {msg}", flush=True)


class Failed(Exception):
    pass


def run(cmd: list[str], *, timeout: float, check: bool = True, capture: bool = True,
        env: Optional[dict[str, str]] = None, quiet: bool = False) -> subprocess.CompletedProcess:
    """One command, bounded in time; its output is shown when it fails."""
    if not quiet:
        log("$ " + " ".join(cmd))
    try:
        p = subprocess.run(cmd, timeout=timeout, text=True, env=env, stdin=subprocess.DEVNULL,
                           stdout=subprocess.PIPE if capture else None,
                           stderr=subprocess.STDOUT if capture else None)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        raise Failed(f"timed out after {timeout:.0f} s: {' '.join(cmd)}\n{out[-4000:]}") from None
    if check and p.returncode != 0:
        raise Failed(f"exit {p.returncode}: {' '.join(cmd)}\n{(p.stdout or '')[-4000:]}")
    return p


@contextlib.contextmanager
def step(name: str) -> Iterator[None]:
    t = time.monotonic()
    log(f"{name} …")
    yield
    TIMES[name] = round(time.monotonic() - t, 1)
    log(f"{name}: {TIMES[name]} s")


# --------------------------------------------------------------------------- engine
class Engine:
    def __init__(self, name: str):
        self.name = name
        self.env = dict(os.environ)
        self.cmd = [name]
        if name == "podman":
            CACHE.mkdir(parents=True, exist_ok=True)
            conf = CACHE / "containers.conf"
            conf.write_text('[containers]\ndefault_ulimits = []\n\n'
                            '[engine]\nruntime = "runc"\ncgroup_manager = "cgroupfs"\nevents_logger = "file"\n')
            self.env["CONTAINERS_CONF"] = str(conf)
            self.cmd = [name, "--runtime", "runc", "--cgroup-manager=cgroupfs"]

    def __call__(self, *args: str, timeout: float = 120, check: bool = True, capture: bool = True,
                 quiet: bool = False, nice: bool = False) -> subprocess.CompletedProcess:
        pre = ["nice", "-n", "10"] if nice else []
        return run(pre + self.cmd + list(args), timeout=timeout, check=check, capture=capture, env=self.env,
                   quiet=quiet)

    def image_exists(self, ref: str) -> bool:
        return self("image", "inspect", ref, timeout=60, check=False, quiet=True).returncode == 0


def pick_engine() -> Engine:
    want = os.environ.get("IMAGE_TEST_ENGINE")
    if want:
        return Engine(want)
    if shutil.which("docker"):
        try:
            if subprocess.run(["docker", "info"], capture_output=True, timeout=20).returncode == 0:
                return Engine("docker")
        except subprocess.TimeoutExpired:
            pass
    if shutil.which("podman"):
        return Engine("podman")
    raise Failed("no Docker daemon and no podman: install podman (Debian: apt-get install podman runc debootstrap; "
                 "`make image-test` does this as root)")


# --------------------------------------------------------------------------- base image
def dockerfile_default_base() -> str:
    m = re.search(r"^ARG PYTHON_IMAGE=(\S+)", (ROOT / "Dockerfile").read_text(), re.M)
    if not m:
        raise Failed("Dockerfile: no `ARG PYTHON_IMAGE=…` (the CPU base-image build argument)")
    return m.group(1)


def registry_reachable(timeout: float = 5.0) -> bool:
    try:
        urllib.request.urlopen("https://registry-1.docker.io/v2/", timeout=timeout)
        return True
    except urllib.error.HTTPError:  # 401: it answers
        return True
    except (OSError, ValueError):
        return False


def debootstrap_base(engine: Engine) -> str:
    mirror = os.environ.get("IMAGE_TEST_DEBIAN_MIRROR", "http://deb.debian.org/debian")
    ca = host_ca_bundle()
    ca_hash = hashlib.sha256(ca.read_bytes()).hexdigest() if ca else "-"
    key = hashlib.sha256(" ".join([SUITE, mirror, *BASE_DEBS, ca_hash, "v1"]).encode()).hexdigest()[:12]
    tag = f"localhost/rice-base:{SUITE}-python3-{key}"
    tar = CACHE / f"rootfs-{SUITE}-python3-{key}.tar"
    if engine.image_exists(tag):
        log(f"base image {tag}: cached")
        return tag
    if not tar.exists():
        if shutil.which("debootstrap") is None:
            raise Failed("no registry answers and debootstrap is missing (apt-get install debootstrap)")
        if os.geteuid() != 0:
            raise Failed("debootstrap needs root (or set IMAGE_TEST_BASE to an image you have)")
        rootfs = CACHE / f"rootfs-{key}.tmp"
        shutil.rmtree(rootfs, ignore_errors=True)
        with step("debootstrap"):
            run(["nice", "-n", "10", "debootstrap", "--variant=minbase", "--include=" + ",".join(BASE_DEBS),
                 SUITE, str(rootfs), mirror], timeout=DEBOOTSTRAP_TIMEOUT_S)
            if ca is not None:  # this machine's trust store (a proxy's CA), as the host's pip has it
                shutil.copyfile(ca, rootfs / "etc" / "ssl" / "certs" / "ca-certificates.crt")
            for junk in ("var/lib/apt/lists", "var/cache/apt/archives"):
                for p in (rootfs / junk).glob("*"):
                    if p.is_file():
                        p.unlink()
            part = tar.with_suffix(".tar.part")
            run(["tar", "-C", str(rootfs), "--numeric-owner", "-cf", str(part), "."], timeout=600)
            part.rename(tar)
            shutil.rmtree(rootfs, ignore_errors=True)
    with step("import base"):
        engine("import", "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
               "--change", "ENV LANG=C.UTF-8", "--change", 'CMD ["python3"]', str(tar), tag, timeout=600)
    return tag


def host_ca_bundle() -> Optional[Path]:
    """The CA bundle this machine's pip verifies HTTPS with (its ``cert`` setting, else OpenSSL's
    default file). It goes into the debootstrapped base so that pip in the build reaches PyPI
    through the same TLS-intercepting proxy, if there is one."""
    cfg = _pip_config(sys.executable)
    for c in cfg["cert"] + [os.environ.get("SSL_CERT_FILE") or "", ssl.get_default_verify_paths().cafile or ""]:
        if c and Path(c).is_file():
            return Path(c)
    return None


def base_image(engine: Engine) -> tuple[str, bool]:
    """(image reference, built here) for --build-arg PYTHON_IMAGE."""
    mode = os.environ.get("IMAGE_TEST_BASE", "auto")
    if mode == "public" or (mode == "auto" and registry_reachable()):
        return dockerfile_default_base(), False
    if mode in ("auto", "debootstrap"):
        log("no image registry answers: base = a debootstrapped Debian rootfs with Python")
        return debootstrap_base(engine), True
    return mode, True


# --------------------------------------------------------------------------- pip sources
def _pip_config(py: str) -> dict[str, list[str]]:
    """Values of index-url / extra-index-url / find-links / cert from `pip config list` (all scopes, env too)."""
    out = run([py, "-m", "pip", "config", "list"], timeout=60, quiet=True).stdout
    vals: dict[str, list[str]] = {"index-url": [], "extra-index-url": [], "find-links": [], "cert": []}
    for line in out.splitlines():
        m = re.match(r"^[^=]*\.([\w-]+)='(.*)'$", line.strip())
        if m and m.group(1) in vals:
            for v in m.group(2).split():
                if v not in vals[m.group(1)]:
                    vals[m.group(1)].append(v)
    return vals


def torch_pin() -> str:
    m = re.search(r"^TORCH_PIN\s*\??=\s*(\S+)", (ROOT / "Makefile").read_text(), re.M)
    if not m:
        raise Failed("Makefile: no TORCH_PIN")
    return m.group(1)


def local_torch_wheel(py: str, pin: str) -> Optional[Path]:
    """The file this machine's pip installs for ``pin`` when it is a local CPU wheel (no download)."""
    p = run([py, "-m", "pip", "install", "--dry-run", "--no-deps", "--ignore-installed", "--quiet", "--report", "-",
             pin], timeout=300, check=False, quiet=True)
    try:
        rep = json.loads(p.stdout[p.stdout.index("{"):])
        url = rep["install"][0]["download_info"]["url"]
    except (ValueError, KeyError, IndexError):
        log(f"pip's choice for {pin} unknown (rc {p.returncode}): using the Dockerfile's TORCH_INDEX_URL")
        return None
    name = urllib.parse.unquote(url.rsplit("/", 1)[-1])
    log(f"this machine's pip takes {pin} from {url}")
    if url.startswith("file://") and "+cpu" in name:
        return Path(urllib.parse.unquote(urllib.parse.urlparse(url).path))
    log("not a local CPU wheel: using the Dockerfile's TORCH_INDEX_URL (PyTorch's CPU index)")
    return None


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *a: Any) -> None:
        pass


@contextlib.contextmanager
def pip_sources(py: str, pin: str) -> Iterator[list[str]]:
    """Build arguments that give the image this machine's pip sources, served on 127.0.0.1."""
    serve = CACHE / "serve"
    shutil.rmtree(serve, ignore_errors=True)
    serve.mkdir(parents=True)
    port = stable_port()
    base = f"http://127.0.0.1:{port}"
    args: list[str] = []
    wheel = local_torch_wheel(py, pin)
    if wheel is not None:
        (serve / "torch-index" / "torch").mkdir(parents=True)
        (serve / "wheels").mkdir()
        (serve / "wheels" / wheel.name).symlink_to(wheel)
        href = urllib.parse.quote(f"../../wheels/{wheel.name}")
        (serve / "torch-index" / "torch" / "index.html").write_text(
            f'<!DOCTYPE html><html><body><a href="{href}">{html.escape(wheel.name)}</a></body></html>\n')
        args += ["--build-arg", f"TORCH_INDEX_URL={base}/torch-index/"]
    cfg = _pip_config(py)
    extra, links = [], []
    for i, u in enumerate(cfg["index-url"] + cfg["extra-index-url"]):
        if u.startswith("file://"):
            d = Path(urllib.parse.unquote(urllib.parse.urlparse(u).path)).resolve()
            if d.is_dir():  # serve the index's parent: its pages link to ../../files/…
                (serve / f"idx{i}").symlink_to(d.parent)
                extra.append(f"{base}/idx{i}/{d.name}/")
        elif u.startswith(("http://", "https://")) and "pypi.org" not in u:
            extra.append(u)
    for i, u in enumerate(cfg["find-links"]):
        d = Path(urllib.parse.unquote(urllib.parse.urlparse(u).path) if u.startswith("file://") else u)
        if d.is_dir():
            (serve / f"links{i}").symlink_to(d.resolve())
            links.append(f"{base}/links{i}/")
        elif u.startswith(("http://", "https://")):
            links.append(u)
    if extra:
        args += ["--build-arg", "PIP_EXTRA_INDEX_URL=" + " ".join(extra)]
    if links:
        args += ["--build-arg", "PIP_FIND_LINKS=" + " ".join(links)]
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", port), functools.partial(_Quiet, directory=str(serve)))
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    if args:
        log(f"pip sources served on {base}: " + " ".join(a for a in args if a != "--build-arg"))
    try:
        yield args
    finally:
        srv.shutdown()
        srv.server_close()


# --------------------------------------------------------------------------- run + checks
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stable_port() -> int:
    """The pip server's port: the same on every run while it is free, because the URLs are build
    arguments and a changed build argument misses the layer cache."""
    want = int(os.environ.get("IMAGE_TEST_PIP_PORT", "47391"))
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", want))
            return want
        except OSError:
            log(f"port {want} is taken: serving pip sources on another one (the build's layer cache misses)")
    return free_port()


def free_high_ports(n: int) -> list[int]:
    ports: list[int] = []
    while len(ports) < n:
        p = free_port()
        if p >= 20000 and p not in ports:
            ports.append(p)
    return ports


def wait_ready(engine: Engine, name: str, url: str, timeout: float) -> None:
    end = time.monotonic() + timeout
    last = ""
    while time.monotonic() < end:
        try:
            with urllib.request.urlopen(url + "/readyz", timeout=5) as r:
                if r.status == 200:
                    return
        except urllib.error.HTTPError as e:
            last = f"/readyz {e.code}"
        except OSError as e:
            last = f"{type(e).__name__}: {e}"
        st = engine("inspect", "--format", "{{.State.Status}}", name, timeout=30, check=False, quiet=True)
        if st.stdout.strip() not in ("running", "created", "configured", "initialized"):
            raise Failed(f"the container stopped before it was ready ({st.stdout.strip()})")
        time.sleep(1.0)
    raise Failed(f"not ready after {timeout:.0f} s ({last})")


def check_demo(http_url: str, grpc_target: str) -> dict[str, Any]:
    import numpy as np
    from rice_client import GrpcClient, RestClient

    meta = json.loads((DEMO / "meta.json").read_text())
    k = meta["intrinsics"]
    kw = dict(rgb=str(DEMO / "rgb.png"), depth=str(DEMO / "depth.png"), initial=str(DEMO / "initial.png"),
              intrinsics=(k["fx"], k["fy"], k["cx"], k["cy"]), depth_scale=meta.get("depth_scale", 0.001), seed=0,
              deadline_ms=DEADLINE_MS)  # the longest the server allows: a busy machine must not make it partial
    with RestClient(http_url, timeout_s=DEADLINE_MS / 1000 + 60) as rest:
        models = rest.models()
        r1 = rest.refine(**kw)
    with GrpcClient(grpc_target) as g:
        r2 = g.refine(**kw, timeout_s=DEADLINE_MS / 1000 + 60)
    if r1.labels is None or r2.labels is None:
        raise Failed("a reply carries no labels")
    same = bool(np.array_equal(r1.labels, r2.labels))
    log(f"demo frame: REST {r1.num_objects} objects score {r1.score:.4f} partial={r1.partial} "
        f"{r1.timings.get('total', 0):.1f} s; gRPC {r2.num_objects} objects score {r2.score:.4f} "
        f"partial={r2.partial} {r2.timings.get('total', 0):.1f} s; same labels: {same}")
    if not same:
        raise Failed(f"REST and gRPC labels differ ({int((r1.labels != r2.labels).sum())} pixels)")
    if r1.partial or r2.partial or r1.num_objects < 1:
        raise Failed(f"unexpected reply: partial={r1.partial}/{r2.partial}, {r1.num_objects} objects")
    return {"objects": r1.num_objects, "score": r1.score, "rest_total_s": r1.timings.get("total"),
            "grpc_total_s": r2.timings.get("total"), "model_version": models.get("model_version")}


_IN_CONTAINER = r"""
import glob, json, os
uids = {}
for st in glob.glob("/proc/[0-9]*/status"):
    try:
        lines = dict(l.split(":", 1) for l in open(st) if ":" in l)
    except OSError:
        continue
    pid = int(st.split("/")[2])
    if pid == os.getpid():
        continue
    uids[pid] = [lines["Name"].strip(), [int(x) for x in lines["Uid"].split()]]
try:
    import torch
    tv, cuda = torch.__version__, torch.version.cuda
except Exception as e:
    tv, cuda = repr(e), "?"
import importlib.metadata as md
nvidia = sorted(d.metadata["Name"] for d in md.distributions() if d.metadata["Name"].lower().startswith("nvidia"))
print(json.dumps({"procs": uids, "torch": tv, "cuda": cuda, "nvidia": nvidia, "uid": os.getuid()}))
"""


def check_inside(engine: Engine, name: str) -> dict[str, Any]:
    out = engine("exec", name, "python", "-c", _IN_CONTAINER, timeout=120).stdout
    info = json.loads(out.strip().splitlines()[-1])
    procs = info["procs"]
    root = {p: v for p, v in procs.items() if 0 in v[1]}
    log("processes in the container: " + ", ".join(f"{v[0]}(uid {v[1][0]})" for v in procs.values()))
    if not procs or root:
        raise Failed(f"processes running as root: {root or 'none found'}")
    if info["uid"] == 0:
        raise Failed("`exec` runs as root: the image's USER is root")
    log(f"torch in the image: {info['torch']} (CUDA {info['cuda']}), nvidia packages: {info['nvidia'] or 'none'}")
    if info["cuda"] is not None or info["nvidia"]:
        raise Failed("the CPU image carries a CUDA build of torch")
    return {"uids": sorted({v[1][0] for v in procs.values()}), "torch": info["torch"], "processes": len(procs)}


def check_healthcheck(engine: Engine, name: str) -> dict[str, Any]:
    raw = engine("image", "inspect", IMAGE, timeout=60, quiet=True).stdout
    img = json.loads(raw)[0]
    # docker: Config.Healthcheck; podman: a top-level Healthcheck (present only with --format docker)
    hc = (img.get("Config") or {}).get("Healthcheck") or img.get("Healthcheck") or img.get("HealthCheck")
    if not hc or "/healthz" not in " ".join(hc.get("Test") or []):
        raise Failed(f"the image has no HEALTHCHECK on /healthz (podman: build with --format docker): {hc}")
    log(f"HEALTHCHECK in the image: {hc.get('Test')}")
    if engine.name == "podman":
        p = engine("healthcheck", "run", name, timeout=60, check=False)
        ok = p.returncode == 0
        status = "healthy" if ok else f"rc {p.returncode}: {p.stdout.strip()}"
    else:
        end, status = time.monotonic() + 90, "?"
        while time.monotonic() < end:
            status = engine("inspect", "--format", "{{.State.Health.Status}}", name, timeout=30,
                            quiet=True).stdout.strip()
            if status in ("healthy", "unhealthy"):
                break
            time.sleep(2)
        ok = status == "healthy"
    if not ok:
        raise Failed(f"health check does not pass: {status}")
    log("health check: healthy")
    return {"test": hc.get("Test"), "status": "healthy"}


def check_sigterm(engine: Engine, name: str) -> float:
    t = time.monotonic()
    engine("kill", "--signal", "TERM", name, timeout=30)
    p = engine("wait", name, timeout=GRACE_S + 20, check=False)
    took = time.monotonic() - t
    code = engine("inspect", "--format", "{{.State.ExitCode}}", name, timeout=30, quiet=True).stdout.strip()
    log(f"SIGTERM → exit {code} after {took:.1f} s (grace {GRACE_S:g} s); wait said {p.stdout.strip()!r}")
    if took >= GRACE_S or code != "0":
        raise Failed(f"SIGTERM: exit {code} after {took:.1f} s (expected 0 within {GRACE_S:g} s)")
    return round(took, 1)


def logs_tail(engine: Engine, name: str) -> str:
    p = engine("logs", "--tail", "40", name, timeout=30, check=False, quiet=True)
    return p.stdout or ""


# --------------------------------------------------------------------------- main
def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build-only", action="store_true", help="build the image, do not run it")
    ap.add_argument("--no-build", action="store_true", help="run the checks on the image already built")
    ap.add_argument("--summary", default=str(ROOT / "build" / "image-test.json"))
    a = ap.parse_args(argv)

    def stop(signum: int, _frame: Any) -> None:  # SIGTERM / SIGHUP (a CI timeout): clean up like a failure
        raise Failed(f"stopped by signal {signum}")

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGHUP, stop)
    summary: dict[str, Any] = {"ok": False, "image": IMAGE}
    engine: Optional[Engine] = None
    superseded: list[str] = []
    name = f"rice-image-test-{os.getpid()}"
    started = False
    try:
        engine = pick_engine()
        summary["engine"] = engine.name
        log(f"engine: {engine.name} ({engine('--version', timeout=30, quiet=True).stdout.strip()})")
        if not a.no_build:
            base, local = base_image(engine)
            summary["base"] = base
            py = sys.executable
            pin = torch_pin()
            old = engine("image", "inspect", "--format", "{{.Id}}", IMAGE, timeout=60, check=False,
                         quiet=True).stdout.strip()
            # untagged images left by earlier builds (their build stages' outputs): superseded by this one
            stale = engine("images", "-q", "--no-trunc", "--filter", "dangling=true", timeout=60, check=False,
                           quiet=True).stdout.split()
            with pip_sources(py, pin) as pip_args, step("build"):
                cmd = ["build", "--target", "cpu", "-t", IMAGE, "--network", "host",
                       "--build-arg", f"PYTHON_IMAGE={base}", *pip_args]
                if engine.name == "podman":
                    cmd += ["--format", "docker", "--layers"] + (["--pull=never"] if local else [])
                engine(*cmd, str(ROOT), timeout=BUILD_TIMEOUT_S, nice=True, capture=False)
            new_id = engine("image", "inspect", "--format", "{{.Id}}", IMAGE, timeout=60, quiet=True).stdout.strip()
            # the image this build replaced (its copy of the venv) and the stale ones: not a cache of this
            # build; removed after the checks (it takes a while), to keep the store from growing each run
            superseded = ([old] if old and old != new_id else []) + [x for x in stale if x != new_id]
            size = engine("image", "inspect", "--format", "{{.Size}}", IMAGE, timeout=60, quiet=True).stdout.strip()
            summary["image_mb"] = round(int(size) / 2**20) if size.isdigit() else size
        if a.build_only:
            summary["ok"] = True
            return 0
        http_port, grpc_port = free_high_ports(2)
        http_url, grpc_target = f"http://127.0.0.1:{http_port}", f"127.0.0.1:{grpc_port}"
        with step("start + ready"):
            engine("rm", "-f", name, timeout=60, check=False, quiet=True)
            started = True  # from here on the container is removed at the end, whatever happens
            engine("run", "-d", "--name", name, "--network", "host", "--stop-timeout", str(int(GRACE_S)),
                   "-e", "RICE_HOST=127.0.0.1", "-e", f"RICE_HTTP_PORT={http_port}",
                   "-e", f"RICE_GRPC_PORT={grpc_port}", "-e", "RICE_LOG_FORMAT=text", IMAGE, timeout=120)
            wait_ready(engine, name, http_url, READY_TIMEOUT_S)
        with step("demo REST + gRPC"):
            summary["demo"] = check_demo(http_url, grpc_target)
        with step("inside checks"):
            summary["inside"] = check_inside(engine, name)
            summary["healthcheck"] = check_healthcheck(engine, name)
        with step("SIGTERM"):
            summary["sigterm_s"] = check_sigterm(engine, name)
        summary["ok"] = True
        return 0
    except Failed as e:
        summary["error"] = str(e).splitlines()[0]
        print(f"image-test: FAILED: {e}", file=sys.stderr)
        if engine is not None and started:
            print("--- container log (last 40 lines) ---\n" + logs_tail(engine, name), file=sys.stderr)
        return 1
    finally:
        if engine is not None and started:
            engine("rm", "-f", "-t", "0", name, timeout=120, check=False, quiet=True) if engine.name == "podman" \
                else engine("rm", "-f", name, timeout=120, check=False, quiet=True)
        if engine is not None and superseded:
            with step("remove superseded images"):
                for ref in superseded:
                    engine("rmi", ref, timeout=300, check=False, quiet=True)
        summary["times_s"] = TIMES
        summary["total_s"] = round(time.monotonic() - T0, 1)
        with contextlib.suppress(OSError):
            Path(a.summary).parent.mkdir(parents=True, exist_ok=True)
            Path(a.summary).write_text(json.dumps(summary, indent=2, default=str) + "\n")
        print(json.dumps(summary, default=str), flush=True)


if __name__ == "__main__":
    sys.exit(main())
