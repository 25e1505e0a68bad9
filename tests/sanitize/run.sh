#!/usr/bin/env bash
# Sanitizer check of the native code: build both libraries with ASan + UBSan into their own
# folder, run the op's and the LSD's tests against them, then fuzz (atheris, a fixed time
# each) the op's input validation through onnxruntime, the native LSD, the metadata parser, the EXIF reader
# and the MATLAB annotation reader.
# Any ASan/UBSan report, test failure or fuzz finding fails the run.
#   tests/sanitize/run.sh [PYTHON]          FUZZ_SECONDS (default 45) per fuzz target
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${1:-${PYTHON:-python3}}
FUZZ_SECONDS=${FUZZ_SECONDS:-45}
CXX=${CXX:-g++}
start=$(date +%s)

export SOFI_EDGE_SANITIZE=1          # custom_ops.paths: build into and load from _build_sanitize/
"$PY" -m custom_ops.build --sanitize msda lsd      # not the OpenVINO extension: its SDK is not instrumented

# The interpreter is not instrumented, so libasan must be loaded first; libstdc++ is named with
# it, or ASan's __cxa_throw interceptor finds no real one and aborts on onnxruntime's first C++
# exception. CPython frees little at exit: leak reports would be noise.
export LD_PRELOAD="$(realpath "$("$CXX" -print-file-name=libasan.so)") $(realpath "$("$CXX" -print-file-name=libstdc++.so)")"
export ASAN_OPTIONS=detect_leaks=0:abort_on_error=1:halt_on_error=1
export UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1

"$PY" - <<'PY'
from custom_ops.msda import library_path
from custom_ops import lsd
for name in ("msda", "lsd"):
    assert "_build_sanitize" in str(library_path(name)) or "build-sanitize" in str(library_path(name)), library_path(name)
assert lsd.available()
print("sanitized libraries:", library_path("msda"), library_path("lsd"))
PY

# Left out: the header-fetching tests (apt and Python only, and they need the network) and the
# CUDA variant's compile check (nvcc itself crashes with libasan preloaded; the sanitized build
# is CPU-only, and the CUDA launch shares validate.h with it).
"$PY" -m pytest -q -p no:cacheprovider tests/custom_ops/test_msda_kernel.py tests/custom_ops/test_lsd_native.py \
    -k "not fetch_debian_headers and not debian_archive and not cuda_variant"

artifacts=$(mktemp -d)
for target in msda lsd metadata exif matfile; do
    log="$artifacts/$target.log"
    status=0
    "$PY" -m "tests.sanitize.fuzz_${target}" -max_total_time="$FUZZ_SECONDS" -timeout=30 -rss_limit_mb=4096 \
        -artifact_prefix="$artifacts/" >"$log" 2>&1 || status=$?
    grep -E "^Done [0-9]+ runs" "$log" | sed "s/^/fuzz $target: /" || true
    if [ "$status" -ne 0 ] || ls "$artifacts"/crash-* "$artifacts"/timeout-* "$artifacts"/oom-* >/dev/null 2>&1; then
        grep -v "^INFO: Instrumenting" "$log" | tail -40 >&2
        echo "fuzz $target failed (exit $status); inputs kept in $artifacts" >&2
        exit 1
    fi
done
rm -rf "$artifacts"
echo "sanitizer run clean in $(( $(date +%s) - start )) s"
