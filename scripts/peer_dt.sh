#!/usr/bin/env bash
# One run of d3rlpy's Decision Transformer (its defaults, or ALGO's settings; 20k steps) on this project's data,
# then its last checkpoint scored on final's 50 start states; what scripts/grid_m.sh queues, one process per core.
# A run with rows in results/peers.csv but no checkpoint here (it went with a machine) is trained again from
# step 0 into a scratch CSV beside the checkpoints (peers.py run --again), and its new steps reach peers.csv only
# if every step both hold agrees to the last digit. Run it again after a stop: it continues from its checkpoint.
# Usage: bash scripts/peer_dt.sh ENV SEED EVAL_EVERY [ROOT] [ALGO]  (ROOT default ~/qdc-runs, checkpoints in
# ROOT/peers; ALGO dt, the default, or dt-repro: DT as d3rlpy's reproduction script trains it)
set -uo pipefail
HERE=${QDC_REPO:-$(cd "$(dirname "$0")/.." && pwd)}
ENV=$1 SEED=$2 EVERY=$3 ROOT=${4:-$HOME/qdc-runs} ALGO=${5:-dt}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
P=(python "$HERE/scripts/peers.py")
TAG=$([ "$ALGO" = dt ] && echo "" || echo "-$ALGO")      # dt's scratch CSVs keep their first names
"${P[@]}" run --env "$ENV" --algo "$ALGO" --seed "$SEED" --steps 20000 --eval-every "$EVERY" --log-dir "$ROOT/peers" \
    --again "$ROOT/peers/$ENV$TAG-s$SEED-repeat.csv" || exit $?
"${P[@]}" final --env "$ENV" --algo "$ALGO" --seed "$SEED" --log-dir "$ROOT/peers"
