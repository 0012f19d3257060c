# syntax=docker/dockerfile:1
# RICE as a service — two images from one file (docs/deploy.md):
#   docker build --target gpu -t rice-service:gpu .   # NVIDIA GPUs: official CUDA base, CUDA torch wheel
#   docker build --target cpu -t rice-service:cpu .   # slim Python base, CPU torch wheel
# A plain `docker build .` builds the last stage, `gpu`.
#
# Install recipe = the Makefile's (no second recipe): the pinned torch first, then the
# client (clients/python: the package requires rice-client) and the package with pip, so
# that its `torch>=2.1,<3` requirement installs nothing more. The image installs `.` and
# the client (not editable, no dev extras): the shipped weights in
# rice_engine/weights/ are package data and land in site-packages, i.e. baked in.
# Nothing is downloaded at run time. The containers are configured only by RICE_*
# variables (service/config.py); tests/test_deploy.py checks all of this and lints
# this file with hadolint.

# CPU base. `make image-test` passes a debootstrapped Debian bookworm rootfs with Python 3.11
# here where no image registry answers (deploy/image_test.py).
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
# torch's CUDA wheel brings its own CUDA/cuDNN libraries (nvidia-* wheels), so the
# official CUDA image's `base` flavour (driver hooks, cudart) is all the GPU stage needs.
# Its CUDA version must be the wheel's: PyPI's torch==2.13.0 is a CUDA 13.0 build
# (cuda-toolkit 13.0.3, nvidia-*-cu13), which needs an NVIDIA driver >= 580 on the host; this
# base sets NVIDIA_REQUIRE_CUDA=cuda>=13.0, so on an older driver the container runtime refuses
# to start the container (instead of a container whose torch sees no GPU). deploy/validate.py
# checks the two versions agree. For hosts with driver 525-579 build the CUDA 12 pair:
#   --build-arg CUDA_IMAGE=nvidia/cuda:12.8.1-base-ubuntu24.04 \
#   --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128   (driver >= 570; cu126 for >= 525)
ARG CUDA_IMAGE=nvidia/cuda:13.0.3-base-ubuntu24.04
# Keep equal to TORCH_PIN in the Makefile (checked by tests/test_deploy.py).
ARG TORCH_PIN=torch==2.13.0
# 1: fail the build if rice_engine/weights/ holds no checkpoint (the service would run
# randomly initialised networks); 0: allow it, for a smoke-test image only.
ARG REQUIRE_WEIGHTS=1

# ----------------------------------------------------------------------------- CPU
FROM ${PYTHON_IMAGE} AS cpu-base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
RUN groupadd --system --gid 10001 rice \
 && useradd --system --uid 10001 --gid rice --create-home --home-dir /home/rice --shell /usr/sbin/nologin rice

FROM cpu-base AS cpu-build
ARG TORCH_PIN
ARG REQUIRE_WEIGHTS
# PyTorch's CPU wheel index (torch==2.13.0 → 2.13.0+cpu, no CUDA libraries).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# Optional extra pip sources for this stage (a mirror, a machine's local wheels); unset, pip uses
# PyPI (and TORCH_INDEX_URL for torch). pip reads them from the environment of each RUN below.
# `make image-test` serves the host's CPU torch wheel as a one-wheel TORCH_INDEX_URL and its local
# indexes through these, on 127.0.0.1 with `--network host` (deploy/image_test.py).
ARG PIP_EXTRA_INDEX_URL
ARG PIP_FIND_LINKS
# Like the Makefile: current pip, then the pinned torch.
# hadolint ignore=DL3013
RUN python -m venv /opt/venv \
 && pip install --no-cache-dir --upgrade pip \
 && pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "${TORCH_PIN}"
WORKDIR /src
# the light client first: the package requires rice-client (and imports its generated protobuf code)
COPY clients/python ./clients/python
RUN pip install --no-cache-dir ./clients/python
COPY pyproject.toml README.md ./
COPY rice_engine ./rice_engine
COPY service ./service
RUN pip install --no-cache-dir . \
 && python -c "import importlib.util as u, pathlib, sys; w = pathlib.Path(u.find_spec('rice_engine').submodule_search_locations[0]) / 'weights'; pts = sorted(p.name for p in w.glob('*.pt')); print('baked-in weights:', pts); sys.exit(0 if pts or '${REQUIRE_WEIGHTS}' == '0' else 'no checkpoint in rice_engine/weights/ (REQUIRE_WEIGHTS=0 allows a random-init smoke image)')"

FROM cpu-base AS cpu
COPY --from=cpu-build /opt/venv /opt/venv
COPY deploy/healthcheck.py /usr/local/bin/rice-healthcheck
USER 10001:10001
WORKDIR /home/rice
# REST (RICE_HTTP_PORT) and gRPC (RICE_GRPC_PORT), the settings' defaults.
EXPOSE 8080 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
  CMD ["python", "/usr/local/bin/rice-healthcheck", "/healthz"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["rice"]
CMD ["serve"]

# ----------------------------------------------------------------------------- GPU
FROM ${CUDA_IMAGE} AS gpu-base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
# Unpinned apt packages on purpose: the distribution's current security updates.
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 rice \
 && useradd --system --uid 10001 --gid rice --create-home --home-dir /home/rice --shell /usr/sbin/nologin rice

FROM gpu-base AS gpu-build
ARG TORCH_PIN
ARG REQUIRE_WEIGHTS
# PyPI's Linux x86_64 torch wheel is the CUDA build (2.13.0: CUDA 13.0; see CUDA_IMAGE).
ARG TORCH_INDEX_URL=https://pypi.org/simple
# Like the Makefile: current pip, then the pinned torch.
# hadolint ignore=DL3013
RUN python3 -m venv /opt/venv \
 && pip install --no-cache-dir --upgrade pip \
 && pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "${TORCH_PIN}"
WORKDIR /src
# the light client first: the package requires rice-client (and imports its generated protobuf code)
COPY clients/python ./clients/python
RUN pip install --no-cache-dir ./clients/python
COPY pyproject.toml README.md ./
COPY rice_engine ./rice_engine
COPY service ./service
RUN pip install --no-cache-dir . \
 && python -c "import importlib.util as u, pathlib, sys; w = pathlib.Path(u.find_spec('rice_engine').submodule_search_locations[0]) / 'weights'; pts = sorted(p.name for p in w.glob('*.pt')); print('baked-in weights:', pts); sys.exit(0 if pts or '${REQUIRE_WEIGHTS}' == '0' else 'no checkpoint in rice_engine/weights/ (REQUIRE_WEIGHTS=0 allows a random-init smoke image)')"

FROM gpu-base AS gpu
COPY --from=gpu-build /opt/venv /opt/venv
COPY deploy/healthcheck.py /usr/local/bin/rice-healthcheck
USER 10001:10001
WORKDIR /home/rice
# REST (RICE_HTTP_PORT) and gRPC (RICE_GRPC_PORT), the settings' defaults.
EXPOSE 8080 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
  CMD ["python", "/usr/local/bin/rice-healthcheck", "/healthz"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["rice"]
CMD ["serve"]
