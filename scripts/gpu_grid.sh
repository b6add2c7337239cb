#!/usr/bin/env bash
# Grid A at QT's budget (maze2d-umaze: batch 256, 51k steps, evaluation every 5k; bf16) on one GPU,
# as many runs at once as JOBS, stopped after MINUTES: the runs checkpoint on the signal, so
# running this again continues them. Collects whatever was evaluated into results/A-gpu.csv/.svg.
# Usage: bash scripts/gpu_grid.sh [JOBS] [MINUTES] [ROOT]        (defaults: 15 9 runs/gpu)
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS=${1:-15}; MINUTES=${2:-9}; ROOT=${3:-runs/gpu}
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
python3 -c "import data; print(data.resolve('maze2d-umaze').describe())"      # build the data once, not 15 times
start=$(date +%s)
timeout --signal=INT --kill-after=120 $((MINUTES * 60)) \
    python3 scripts/experiments.py run A-gpu -j "$JOBS" --root "$ROOT" || true
echo "wall time: $(( $(date +%s) - start )) s"
python3 scripts/experiments.py status A-gpu --root "$ROOT"
python3 scripts/experiments.py collect A-gpu --root "$ROOT"
