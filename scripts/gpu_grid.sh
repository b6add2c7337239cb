#!/usr/bin/env bash
# A grid at QT's budget (batch 256, 51k steps, evaluation every 5k; bf16) on this machine's GPUs:
# M-gpu (maze2d-medium, qdc and dc at three seeds) by default, or A-gpu (maze2d-umaze). One
# `experiments.py run` on a local Ray, PER_GPU runs sharing each GPU (a task of 1/PER_GPU of a GPU
# and one CPU each). With MINUTES > 0 it is stopped after that long: the runs checkpoint on the
# signal, so running this again continues them. Then the grid's status and results/GRID.csv.
# Usage: bash scripts/gpu_grid.sh [GRID] [PER_GPU] [MINUTES] [ROOT]
# (defaults: M-gpu 6 0 runs/gpu; MINUTES 0: until every run is done)
set -euo pipefail
cd "$(dirname "$0")/.."
GRID=${1:-M-gpu}; PER_GPU=${2:-6}; MINUTES=${3:-0}; ROOT=${4:-runs/gpu}
GPUS=$(python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; \
print(torch.cuda.device_count())")
echo "$GPUS GPU(s), $PER_GPU runs on each"
python3 -c "
import sys; sys.path.insert(0, 'scripts'); import data, experiments
for env in sorted({r['env'] for r in experiments.GRIDS['$GRID']}): print(data.resolve(env).describe())
"      # build the data once, not once a run
SHARE=$(python3 -c "print(int(10000 / $PER_GPU) / 10000)")     # Ray counts GPUs in units of 0.0001
limit=()
if [ "$MINUTES" -gt 0 ]; then limit=(timeout --signal=INT --kill-after=120 $((MINUTES * 60))); fi
start=$(date +%s)
rc=0
"${limit[@]}" python3 scripts/experiments.py run "$GRID" --gpus-per-run "$SHARE" --root "$ROOT" \
    || rc=$?
echo "wall time: $(( $(date +%s) - start )) s"
if [ "$rc" -ne 0 ] && [ "$rc" -ne 124 ] && [ "$rc" -ne 130 ]; then exit "$rc"; fi  # 124, 130: stopped
python3 scripts/experiments.py status "$GRID" --root "$ROOT" -j $((PER_GPU * GPUS))
python3 scripts/experiments.py collect "$GRID" --root "$ROOT"
