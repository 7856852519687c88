#!/usr/bin/env bash
# The engine on a GPU beside the CPU, in one table (issue 15, item 5).
#
#   bash benchmarks/gpu_check.sh            # on a machine with an NVIDIA GPU, < 5 min
#   bash benchmarks/gpu_check.sh --cpu      # dry run without a GPU: the GPU's code path
#                                           # (XLA's evaluation) on the CPU backend, small sizes
#
# 1. installs what is missing: jaxrail from this checkout (no network needed
#    where its dependencies are present; else PYTHONPATH is set to it), its
#    dependencies if any is missing, and a CUDA build of jax matching the
#    installed jax if jax sees no GPU;
# 2. runs the engine's throughput sweep n = 10^4, 10^5, 10^6 on the GPU
#    (float64, XLA's evaluation, benchmarks/gpu_sweep.py) and then on all CPU
#    cores (the compiled lane kernels), each within a time budget (a size that
#    would not fit is skipped and its estimate printed);
# 3. prints one table of both (and keeps the JSON files in $OUT_DIR).
#
# Environment: PYTHON (default python3), OUT_DIR (default a fresh temporary
# folder), GPU_BUDGET, CPU_BUDGET (seconds for the compiles and runs of each side, default
# 170 and 60; a size that would not fit is skipped),
# GPU_LANES (default 32768), SIZES (default 10000,100000,1000000).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
MODE=gpu
if [[ "${1:-}" == "--cpu" ]]; then MODE=cpu; fi
OUT_DIR=${OUT_DIR:-$(mktemp -d)}
mkdir -p "$OUT_DIR"
T0=$SECONDS
say() { echo "[gpu_check $((SECONDS - T0)) s] $*" >&2; }

# ---- 1. install ------------------------------------------------------------
missing() {
    "$PY" - <<'EOF'
import importlib.util
need = ["jax", "diffrax", "equinox", "optimistix", "jaxtyping", "numpy", "scipy", "tqdm"]
print(" ".join(n for n in need if importlib.util.find_spec(n) is None))
EOF
}
if ! "$PY" -m pip install -q --no-deps --no-build-isolation -e . >"$OUT_DIR/pip_jaxrail.log" 2>&1; then
    say "pip could not install jaxrail in place (see $OUT_DIR/pip_jaxrail.log): using PYTHONPATH=$PWD"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [[ -n "$(missing)" ]]; then
    say "installing jaxrail's dependencies ($(missing))"
    "$PY" -m pip install -q -e . || { say "could not install: $(missing)"; exit 1; }
fi
if [[ "$MODE" == gpu ]]; then
    if ! "$PY" -c "import jax, sys; sys.exit(0 if jax.devices('gpu') else 1)" >/dev/null 2>&1; then
        JAXV=$("$PY" -c "import jax; print(jax.__version__)")
        CUDA=12
        if command -v nvidia-smi >/dev/null && nvidia-smi | grep -q "CUDA Version: 1[3-9]"; then CUDA=13; fi
        say "jax $JAXV sees no GPU: installing jax[cuda$CUDA]==$JAXV"
        "$PY" -m pip install -q "jax[cuda$CUDA]==$JAXV" || { say "no CUDA build of jax could be installed"; exit 1; }
    fi
    "$PY" -c "import jax; print('GPU:', jax.devices('gpu'))" >&2
fi
say "installed"

# ---- 2. the sweeps -----------------------------------------------------------
SIZES=${SIZES:-10000,100000,1000000}
if [[ "$MODE" == gpu ]]; then
    JAX_PLATFORMS=cuda "$PY" -m benchmarks.gpu_sweep --backend gpu --sizes "$SIZES" \
        --lanes "${GPU_LANES:-32768}" --budget "${GPU_BUDGET:-170}" --json "$OUT_DIR/gpu.json"
    GPU_JSON="$OUT_DIR/gpu.json"
else
    # dry run: the GPU's code path (XLA's evaluation, many lanes) on one CPU device
    SIZES=${SIZES_DRY:-1000,2000}
    JAX_NUM_CPU_DEVICES=1 "$PY" -m benchmarks.gpu_sweep --backend cpu --force-xla --sizes "$SIZES" \
        --chunk 1000 --lanes 256 --budget 60 --json "$OUT_DIR/gpu.json"
    GPU_JSON="$OUT_DIR/gpu.json"
fi
say "GPU side done"
"$PY" -m benchmarks.gpu_sweep --backend cpu --sizes "$SIZES" --budget "${CPU_BUDGET:-60}" --json "$OUT_DIR/cpu.json"
say "CPU side done"

# ---- 3. one table ------------------------------------------------------------
"$PY" -m benchmarks.gpu_sweep --table "$OUT_DIR/cpu.json" "$GPU_JSON" | tee "$OUT_DIR/table.txt"
say "done in $((SECONDS - T0)) s; files in $OUT_DIR"
