#!/usr/bin/env bash
# The GPU check, on a bare NVIDIA machine that has only this repository (and python3 >= 3.10):
#   1. a venv with the project, its export extra and onnxruntime-gpu==1.32.0 (+ its CUDA/cuDNN wheels);
#   2. the MSDeformAttn library built with its CUDA kernel (nvcc from the system, else the pip wheel);
#   3. benchmarks/gpu_check.py: the op on CUDAExecutionProvider vs the CPU kernel (<= 1e-5), the three
#      models' fixture parity on CUDA (<= 1e-4), batch 1 and 8 timings (CUDA kernel vs GridSample,
#      SkipLayerNormFusion on/off), printed as one table.
# The whole run is bounded (default 600 s): each step gets what is left, timing stops early if needed.
#
#   benchmarks/gpu_check.sh [--wheels DIR] [--python PY] [--budget S] [--exports DIR] [--cpu-dry-run]
#
#   --wheels DIR    install offline from a wheelhouse (pip download ... -d DIR on a connected machine)
#   --python PY     use this interpreter as is (no venv, no installs), e.g. an already prepared env
#   --exports DIR   cache of the fixture-weight exports (reused across runs; saves ~2-4 min)
#   --cpu-dry-run   no GPU: CPU provider, CPU-only build, tiny counts — checks this script's logic
set -euo pipefail
cd "$(dirname "$0")/.."

BUDGET=600 WHEELS="" PY="" EXPORTS=".gpu-check/exports" DRY=0 VENV=".gpu-check/venv"
ORT_VERSION=1.32.0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --wheels) WHEELS="$2"; shift 2 ;;
    --python) PY="$2"; shift 2 ;;
    --budget) BUDGET="$2"; shift 2 ;;
    --exports) EXPORTS="$2"; shift 2 ;;
    --cpu-dry-run) DRY=1; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
START=$(date +%s)
DEADLINE=$((START + BUDGET))
left() { echo $((DEADLINE - $(date +%s))); }
step() { echo "== $* ($(left) s left)" >&2; }
need_time() { if (( $(left) < $1 )); then echo "gpu_check.sh: out of time before: $2" >&2; exit 124; fi; }

if (( DRY == 0 )); then
  step "GPU"
  command -v nvidia-smi >/dev/null || { echo "gpu_check.sh: nvidia-smi not found: no NVIDIA driver here (use --cpu-dry-run)" >&2; exit 2; }
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader >&2
fi

PIP_SRC=()
[[ -n "$WHEELS" ]] && PIP_SRC=(--no-index --find-links "$WHEELS")
if [[ -z "$PY" ]]; then
  step "venv and installs"
  need_time 60 "the installs"
  python3 -m venv "$VENV"
  PY="$VENV/bin/python"
  PIP=("$PY" -m pip install --disable-pip-version-check -q "${PIP_SRC[@]}")
  timeout "$(left)" "${PIP[@]}" -e '.[export]'
  if (( DRY == 0 )); then
    # onnxruntime-gpu provides the same `onnxruntime` module: swap it in at the pinned version, with the
    # CUDA 12 / cuDNN 9 runtime wheels (its [cuda,cudnn] extras) unless the system provides them.
    "$PY" -m pip uninstall -y -q onnxruntime
    timeout "$(left)" "${PIP[@]}" "onnxruntime-gpu[cuda,cudnn]==$ORT_VERSION" \
      || timeout "$(left)" "${PIP[@]}" "onnxruntime-gpu==$ORT_VERSION"
  fi
fi

if (( DRY == 0 )); then
  step "nvcc"
  if ! command -v nvcc >/dev/null && [[ ! -x "${CUDA_HOME:-/usr/local/cuda}/bin/nvcc" ]]; then
    # No toolkit: the pip nvcc and runtime headers, arranged as a CUDA_HOME (bin/, include/, lib64/).
    timeout "$(left)" "$PY" -m pip install -q "${PIP_SRC[@]}" nvidia-cuda-nvcc-cu12 nvidia-cuda-runtime-cu12
    NV=$("$PY" -c 'import nvidia; print(list(nvidia.__path__)[0])')   # site-packages/nvidia (a namespace)
    export CUDA_HOME="$PWD/.gpu-check/cuda"
    mkdir -p "$CUDA_HOME/bin" "$CUDA_HOME/include" "$CUDA_HOME/lib64"
    ln -sf "$NV/cuda_nvcc/bin/"* "$CUDA_HOME/bin/"
    cp -rs "$NV/cuda_nvcc/include/." "$NV/cuda_runtime/include/." "$CUDA_HOME/include/" 2>/dev/null || true
    ln -sf "$NV/cuda_runtime/lib/libcudart.so.12" "$CUDA_HOME/lib64/libcudart.so"
    [[ -d "$NV/cuda_nvcc/nvvm" ]] && ln -sfn "$NV/cuda_nvcc/nvvm" "$CUDA_HOME/nvvm"
  fi
fi

step "build the MSDeformAttn library"
need_time 30 "the build"
CUDA_FLAG=on; (( DRY == 1 )) && CUDA_FLAG=off
timeout "$(left)" "$PY" -m custom_ops.build msda --cuda "$CUDA_FLAG"

step "checks and timings"
need_time 60 "the checks"
ARGS=(--exports "$EXPORTS" --out .gpu-check/gpu_check.json --deadline $((DEADLINE - 20)))
(( DRY == 1 )) && ARGS+=(--cpu-dry-run)
mkdir -p .gpu-check
timeout "$(left)" "$PY" benchmarks/gpu_check.py "${ARGS[@]}"
