#!/usr/bin/env bash
# One-shot GPU check: GPU-relevant tests + forward, speed-vs-error, frame and batched-frames
# benchmarks at the paper's scale, writing JSON under benchmarks/results/gpu/ (or $OUT if set).
#
#   bash benchmarks/gpu_check.sh          # on a machine with an NVIDIA GPU and jax[cuda]
#   bash benchmarks/gpu_check.sh --cpu    # CI-size mode on the CPU (small, quick)
#
# Designed to finish in < 8 minutes on one H100/H200. Each step is time-limited, and a
# failing step is recorded in status.json without stopping the others.
set -uo pipefail
cd "$(dirname "$0")/.."
MODE=gpu
[[ "${1:-}" == "--cpu" ]] && MODE=cpu
PY=${PYTHON:-python}
DEST=${OUT:-benchmarks/results/gpu}
[[ $MODE == cpu ]] && DEST=${OUT:-benchmarks/results/gpu_check_cpu}
mkdir -p "$DEST"
export PYTHONUNBUFFERED=1
if [[ $MODE == cpu ]]; then
  export JAX_PLATFORMS=cpu
  QUICK=--quick
else
  QUICK=
  $PY - <<'PY' || { echo "no GPU visible to JAX (install jax[cuda12]); use --cpu"; exit 2; }
import jax, sys
print("devices:", jax.devices())
sys.exit(0 if jax.default_backend() == "gpu" else 1)
PY
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$DEST/gpu.txt" 2>/dev/null || true
fi
declare -A RC
run() {  # name, limit_s, command...
  local name=$1 lim=$2; shift 2
  echo "== $name"; local t0=$(date +%s)
  timeout "$lim" "$@" 2>&1 | tee "$DEST/$name.log" | tail -n 25
  RC[$name]=${PIPESTATUS[0]}
  echo "   $name: rc=${RC[$name]} in $(( $(date +%s) - t0 )) s"
}
if [[ $MODE == cpu ]]; then
  run tests 300 $PY -m pytest -q -x tests/test_forward.py -k "brazilian or float32 or loop_vmap"
else
  run tests 150 $PY -m pytest -q -x tests/test_forward.py tests/test_fit.py
fi
run forward 90 $PY benchmarks/forward.py $QUICK
if [[ $MODE == cpu ]]; then
  # CPU mode checks that each script runs end to end: two settings of a small suite, a
  # synthetic frame without the real photographs (the test suite covers those)
  run speed_vs_error 300 $PY benchmarks/speed_vs_error.py --quick --n 24 --only default f32 --no-pepe --no-big --out "$DEST/speed_vs_error"
  run frame 300 $PY benchmarks/frame.py --quick --n 40 --independent --no-real --out "$DEST/frame.json"
else
  run speed_vs_error 200 $PY benchmarks/speed_vs_error.py --no-pepe --out "$DEST/speed_vs_error"
  run frame 150 $PY benchmarks/frame.py --subsample 2 --out "$DEST/frame.json"
fi
# several small frames in one batched solve vs one by one (issue 20)
if [[ $MODE == cpu ]]; then
  run batch_frames 300 $PY benchmarks/batch_frames.py --quick --out "$DEST/batch_frames.json"
else
  run batch_frames 150 $PY benchmarks/batch_frames.py --k 8 --n 256 --out "$DEST/batch_frames.json"
fi
for f in benchmarks/results/forward*.json; do [[ -f $f ]] && cp "$f" "$DEST/"; done
$PY - "$DEST" "${RC[@]}" <<'PY'
import json, sys, jax
dest = sys.argv[1]
json.dump({"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
           "return_codes": sys.argv[2:]}, open(f"{dest}/status.json", "w"), indent=2)
PY
echo "results in $DEST"
fail=0; for k in "${!RC[@]}"; do [[ ${RC[$k]} -ne 0 ]] && { echo "FAILED: $k"; fail=1; }; done
exit $fail
