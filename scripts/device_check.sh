#!/usr/bin/env bash
# Device check in one go: the CUDA tests, the other CUDA-relevant tests, and the benchmark with CUDA rows.
#
#   bash scripts/device_check.sh                   # results under ./results/bench
#   OUT=/some/dir BENCH_ARGS="--n 1000 100000" bash scripts/device_check.sh
#
# Exits 0 with a message when no GPU is present. PYTHON picks the interpreter (default: python).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python}"
OUT_DIR="${OUT:-results}"

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi >/dev/null 2>&1; then
    echo "device_check: no NVIDIA GPU here (nvidia-smi missing or failing); nothing to check."
    exit 0
fi
nvidia-smi
if ! "$PYTHON" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "device_check: nvidia-smi sees a GPU but torch.cuda.is_available() is False; torch has no CUDA build?" >&2
    exit 1
fi
"$PYTHON" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"

# cuBLAS needs this for torch.use_deterministic_algorithms(True) (tests/test_determinism.py)
export CUBLAS_WORKSPACE_CONFIG="${CUBLAS_WORKSPACE_CONFIG:-:4096:8}"

echo "== tests marked cuda"
"$PYTHON" -m pytest -q -m cuda -p no:cacheprovider
echo "== CUDA tests not marked cuda (found by name; they should carry the marker)"
set +e
"$PYTHON" -m pytest -q -p no:cacheprovider -m "not cuda" -k cuda
status=$?
set -e
if [[ $status -ne 0 && $status -ne 5 ]]; then  # 5: none left unmarked
    exit "$status"
fi
echo "== benchmark (cpu and cuda rows)"
# shellcheck disable=SC2086  # BENCH_ARGS is a list of flags
"$PYTHON" scripts/benchmark.py --devices cpu cuda --out "$OUT_DIR/bench" ${BENCH_ARGS:-}
echo "device_check: done; benchmark in $OUT_DIR/bench"
