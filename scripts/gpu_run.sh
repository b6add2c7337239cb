#!/usr/bin/env bash
# A full-length QDC run on one GPU: 100k steps, evaluation every 10k, then the speed benchmark.
# Usage: bash scripts/gpu_run.sh [ENV] [OUT_DIR]     (ENV defaults to maze2d-umaze)
# Prints the wall time and the final normalized score, and writes everything under OUT_DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${1:-maze2d-umaze}
OUT=${2:-runs/gpu}
mkdir -p "$OUT"
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
start=$(date +%s)
python3 qdc.py --env "$ENV" --steps 100000 --eval-every 10000 --eval-episodes 10 --device cuda --bf16 \
    --out-dir "$OUT" --run-name "$ENV-gpu" 2>&1 | tee "$OUT/$ENV-gpu.log"
end=$(date +%s)
python3 - "$OUT/$ENV-gpu/summary.json" $((end - start)) <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
f = s["final"]
print(f"{s['env']} ({s['origin']} data): {s['steps']} steps in {sys.argv[2]} s wall "
      f"({s['steps_per_s']} steps/s training); final score {f.get('score', float('nan')):.1f} ± "
      f"{f.get('score_se', float('nan')):.1f}")
PY
python3 scripts/bench.py --device cuda --bf16 | tee "$OUT/bench-cuda.txt"
