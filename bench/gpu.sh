#!/usr/bin/env bash
# The GPU measurements in one command, for a bare machine that has this repository, Python 3.11+
# and an NVIDIA driver (docs/performance.md, "GPU"). From anywhere:
#
#   bash bench/gpu.sh                 # the real run: a venv, the CUDA torch, then every measurement
#   bash bench/gpu.sh --dry-run       # CPU, tiny sizes, the existing .venv, nothing downloaded (make test)
#   bash bench/gpu.sh --plan          # only say which torch build the driver gets, then stop
#
# 1. Reads the driver (nvidia-smi) and picks the CUDA build of the pinned torch (the Makefile's
#    TORCH_PIN) that the driver runs: driver >= 580 -> PyPI's wheel (CUDA 13.0); 570-579 ->
#    PyTorch's cu128 index; 525-569 -> its cu126 index; older -> stop. It says which.
# 2. Makes its own virtual environment (VENV, default .venv-gpu; a venv, so a system Python that
#    refuses pip installs, PEP 668, is never touched) and installs that torch, then rice-client
#    (clients/python) and this package into it; checks torch.cuda.is_available().
# 3. Runs, in one go and within RUN_BUDGET_S (default 540 s, so that the runs fit in 10 minutes),
#    each step under its own `timeout`:
#      engine   rice bench --device cuda:0,cpu: latency per stage (synchronised stage timers),
#               cached vs uncached, the same frame, seed and labels compared on both devices and modes
#      service  rice bench-service --devices cuda:0: service overhead and throughput, REST and gRPC
#      load     rice loadtest --start --engine real --devices cuda:0: a short load with a ledger
# 4. Writes OUT/gpu_report.json (every step's JSON, the machine, the install) and OUT/gpu_report.md
#    (the tables), with bench/gpu_report.py. Exit code 0 only when every step passed.
#
# Settings (environment): OUT (default bench_gpu), VENV, PYTHON (default python3), RUN_BUDGET_S,
# TORCH_INDEX_URL (force an index), WHEELS (a folder of wheels: pip --find-links; with OFFLINE=1
# also --no-index, for a machine without network: fill it elsewhere with `pip download`),
# SKIP_INSTALL=1 (use VENV as it is), TORCH=system (a venv that sees the system's site-packages and
# keeps the torch installed there, e.g. a machine image with a CUDA torch and no network: the
# report then names that torch, not the pin). Extra arguments after `--` go to `rice bench`.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

DRY=0
PLAN=0
BENCH_EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --plan) PLAN=1 ;;
    --out) OUT=$2; shift ;;
    --) shift; BENCH_EXTRA=("$@"); break ;;
    -h|--help) sed -n '2,30p' "$0"; exit 0 ;;
    *) echo "bench/gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

OUT=${OUT:-bench_gpu}
PYTHON=${PYTHON:-python3}
RUN_BUDGET_S=${RUN_BUDGET_S:-540}
TORCH_PIN=$(sed -n 's/^TORCH_PIN[[:space:]]*?*=[[:space:]]*//p' Makefile | head -n1)
TORCH_PIN=${TORCH_PIN:-torch==2.13.0}
if [ "$DRY" = 1 ]; then
  VENV=${VENV:-.venv}
  SKIP_INSTALL=${SKIP_INSTALL:-1}
else
  VENV=${VENV:-.venv-gpu}
  SKIP_INSTALL=${SKIP_INSTALL:-0}
fi
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
STEPS=$OUT/steps.tsv
ENVJSON=$OUT/environment.json
: >"$STEPS"
say() { echo "bench/gpu.sh: $*" >&2; }
die() { say "$*"; exit 1; }

# ------------------------------------------------------------------ 1. driver -> torch build
DRIVER="" GPU_NAME="" TORCH_CUDA_WANTED="" INDEX_URL=""
if [ "$DRY" = 1 ]; then
  say "dry run: CPU only, tiny sizes, venv $VENV as it is (nothing is downloaded)"
else
  command -v nvidia-smi >/dev/null || die "no nvidia-smi: no NVIDIA driver on this machine"
  q=$(nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | head -n1) ||
    die "nvidia-smi failed: the driver does not answer"
  GPU_NAME=${q%,*}
  DRIVER=$(echo "${q##*,}" | tr -d ' ')
  major=${DRIVER%%.*}
  if [ -n "${TORCH_INDEX_URL:-}" ]; then
    INDEX_URL=$TORCH_INDEX_URL TORCH_CUDA_WANTED="(forced by TORCH_INDEX_URL)"
  elif [ "$major" -ge 580 ]; then
    INDEX_URL="" TORCH_CUDA_WANTED="13.0"   # PyPI's Linux wheel of torch 2.13.0 is the CUDA 13.0 build
  elif [ "$major" -ge 570 ]; then
    INDEX_URL=https://download.pytorch.org/whl/cu128 TORCH_CUDA_WANTED="12.8"
  elif [ "$major" -ge 525 ]; then
    INDEX_URL=https://download.pytorch.org/whl/cu126 TORCH_CUDA_WANTED="12.6"
  else
    die "driver $DRIVER is older than 525: no CUDA build of $TORCH_PIN runs on it (update the driver)"
  fi
  say "GPU $GPU_NAME, driver $DRIVER -> $TORCH_PIN for CUDA $TORCH_CUDA_WANTED from ${INDEX_URL:-the default index (PyPI)}"
fi
[ "$PLAN" = 1 ] && exit 0

# ------------------------------------------------------------------ 2. venv + install
VPY=$VENV/bin/python
if [ "$SKIP_INSTALL" != 1 ]; then
  if [ ! -x "$VPY" ]; then
    VENV_ARGS=()
    [ "${TORCH:-}" = system ] && VENV_ARGS=(--system-site-packages)
    "$PYTHON" -m venv ${VENV_ARGS[@]+"${VENV_ARGS[@]}"} "$VENV" ||
      die "$PYTHON -m venv failed (on Debian/Ubuntu: apt-get install python3-venv)"
  fi
  PIP=("$VPY" -m pip install --disable-pip-version-check -q)
  [ -n "${WHEELS:-}" ] && PIP+=(--find-links "$WHEELS")
  [ "${OFFLINE:-0}" = 1 ] && PIP+=(--no-index)
  [ "${OFFLINE:-0}" = 1 ] || "${PIP[@]}" --upgrade pip
  if [ "${TORCH:-}" = system ]; then
    "$VPY" -c "import torch" || die "TORCH=system but $PYTHON has no torch"
    say "TORCH=system: keeping $("$VPY" -c 'import torch; print(torch.__version__)') from the system, not $TORCH_PIN"
  elif [ -n "$INDEX_URL" ] && [ "${OFFLINE:-0}" != 1 ]; then
    "${PIP[@]}" --index-url "$INDEX_URL" "$TORCH_PIN" || die "could not install $TORCH_PIN from $INDEX_URL"
  else
    "${PIP[@]}" "$TORCH_PIN" || die "could not install $TORCH_PIN"
  fi
  "${PIP[@]}" -e ./clients/python -e . || die "could not install rice-client and the package"
fi
[ -x "$VPY" ] || die "no Python at $VPY (run without SKIP_INSTALL=1, or point VENV at a venv)"
"$VPY" - "$DRY" "$ENVJSON" "$TORCH_PIN" "$DRIVER" "$INDEX_URL" "$TORCH_CUDA_WANTED" <<'PY'
import json, platform, sys
dry, path, pin, driver, index, wanted = sys.argv[1:7]
import torch
info = {"dry_run": dry == "1", "python": platform.python_version(), "platform": platform.platform(),
        "torch": torch.__version__, "torch_cuda": torch.version.cuda, "torch_pin": pin, "driver": driver or None,
        "torch_index": index or "default", "torch_cuda_wanted": wanted or None,
        "cuda_available": torch.cuda.is_available()}
if info["cuda_available"]:
    info["gpu"] = torch.cuda.get_device_name(0)
    info["gpu_memory_gib"] = round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1)
json.dump(info, open(path, "w"), indent=1)
if not torch.__version__.startswith(pin.split("==")[-1]):
    print(f"bench/gpu.sh: warning: torch {torch.__version__} is not the pinned {pin}", file=sys.stderr)
if dry != "1" and not info["cuda_available"]:
    sys.exit(f"bench/gpu.sh: torch {torch.__version__} (CUDA {torch.version.cuda}) sees no GPU: "
             "torch.cuda.is_available() is False (driver too old for this build, or no device visible)")
print(f"bench/gpu.sh: torch {torch.__version__}, CUDA {torch.version.cuda}, "
      + (f"GPU {info['gpu']}" if info["cuda_available"] else "no GPU (dry run on the CPU)"), file=sys.stderr)
PY

# ------------------------------------------------------------------ 3. the runs
if [ "$DRY" = 1 ]; then
  DEV=cpu ENGINE_DEVICES=cpu,cpu
  ENGINE_ARGS=(--objects 3 --size 160x120 --repeats 1 --no-sweep --threads 1)
  SERVICE_ARGS=(--requests 2 --concurrency 1 --workers 1 --threads 1 --objects 3 --size 160x120)
  LOAD_ARGS=(--requests 4 --concurrency 2 --workers 1 --objects 2-4 --size 96x128 --frames 2 --max-duration-s 60)
  LIMITS=(120 120 120)
else
  DEV=cuda:0 ENGINE_DEVICES=cuda:0,cpu
  ENGINE_ARGS=(--repeats 3 --no-sweep)
  SERVICE_ARGS=(--requests 8 --concurrency 1,2,4 --workers 1 --threads 4)
  LOAD_ARGS=(--requests 60 --concurrency 4 --workers 1 --objects 5-20 --size 480x640 --frames 8 --max-duration-s 100)
  LIMITS=(240 150 150)
fi
START=$(date +%s)
FAILED=0
step() {  # step NAME LIMIT_S command...: run under timeout (capped by what is left of RUN_BUDGET_S)
  local name=$1 limit=$2; shift 2
  local left=$(( RUN_BUDGET_S - ($(date +%s) - START) ))
  [ "$left" -lt "$limit" ] && limit=$left
  if [ "$limit" -le 5 ]; then
    say "$name: skipped, no time left in RUN_BUDGET_S=$RUN_BUDGET_S"
    printf '%s\t%s\t%s\t%s\n' "$name" skipped 0 0 >>"$STEPS"; FAILED=1; return 0
  fi
  say "$name (at most ${limit} s): $*"
  local t0 rc=0
  t0=$(date +%s)
  timeout --kill-after=10 "$limit" "$@" >"$OUT/$name.log" 2>&1 || rc=$?
  local status=ok
  [ "$rc" = 0 ] || status=$([ "$rc" = 124 ] || [ "$rc" = 137 ] && echo timeout || echo failed)
  [ "$rc" = 0 ] || FAILED=1
  printf '%s\t%s\t%s\t%s\n' "$name" "$status" "$rc" "$(( $(date +%s) - t0 ))" >>"$STEPS"
  say "$name: $status in $(( $(date +%s) - t0 )) s (log $OUT/$name.log)"
  [ "$rc" = 0 ] || tail -n 5 "$OUT/$name.log" >&2 || true
  return 0
}
export PYTHONUNBUFFERED=1
step engine "${LIMITS[0]}" "$VPY" -m service.cli bench --device "$ENGINE_DEVICES" "${ENGINE_ARGS[@]}" \
  ${BENCH_EXTRA[@]+"${BENCH_EXTRA[@]}"} --json "$OUT/engine.json"
step service "${LIMITS[1]}" "$VPY" -m service.cli bench-service --devices "$DEV" "${SERVICE_ARGS[@]}" \
  --json "$OUT/service.json"
step load "${LIMITS[2]}" "$VPY" -m service.cli loadtest --start --engine real --devices "$DEV" "${LOAD_ARGS[@]}" \
  --timeout-s 60 --json "$OUT/load.json"

# ------------------------------------------------------------------ 4. one JSON, one table
"$VPY" bench/gpu_report.py "$OUT" || FAILED=1
say "wrote $OUT/gpu_report.json and $OUT/gpu_report.md"
exit "$FAILED"
