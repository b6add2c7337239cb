#!/usr/bin/env bash
# A grid at QT's budget (batch 256, 51k steps, evaluation every 5k; bf16) on one GPU: M-gpu
# (maze2d-medium, qdc and dc at three seeds) by default, or A-gpu (maze2d-umaze). As many runs at once
# as JOBS, stopped after MINUTES: the runs checkpoint on the signal, so running this again continues
# them. Collects whatever was evaluated into results/GRID.csv (scripts/report.py figures draws it).
# Usage: bash scripts/gpu_grid.sh [GRID] [JOBS] [MINUTES] [ROOT]     (defaults: M-gpu 6 9 runs/gpu)
set -euo pipefail
cd "$(dirname "$0")/.."
GRID=${1:-M-gpu}; JOBS=${2:-6}; MINUTES=${3:-9}; ROOT=${4:-runs/gpu}
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
python3 -c "
import sys; sys.path.insert(0, 'scripts'); import data, experiments
for env in sorted({r['env'] for r in experiments.GRIDS['$GRID']}): print(data.resolve(env).describe())
"      # build the data once, not once a run
start=$(date +%s)
timeout --signal=INT --kill-after=120 $((MINUTES * 60)) \
    python3 scripts/experiments.py run "$GRID" -j "$JOBS" --root "$ROOT" || true
echo "wall time: $(( $(date +%s) - start )) s"
python3 scripts/experiments.py status "$GRID" --root "$ROOT"
python3 scripts/experiments.py collect "$GRID" --root "$ROOT"
