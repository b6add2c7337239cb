#!/usr/bin/env bash
# Grid M and the peer's Decision Transformer on a 2-core CPU machine, one process per core, in this order:
#   1. grid M's lines (a) and (b): qdc, dc and bc on rebuilt maze2d-medium and maze2d-large, seeds 0-2;
#   2. d3rlpy's DT with its defaults (scripts/peers.py run): maze2d-medium at seeds 0 and 1, then
#      hopper-medium-replay's two, two at a time; about 6 h a run here; each finished run's last
#      checkpoint is then scored on final's 50 start states (peers.py final, results/peers-final.csv);
#   3. the rest of grid M: the extensions to 50k of lines still rising at 20k, line (c), its extensions,
#      and dc at DC's own 100k steps on maze2d-medium.
# Grid M runs from FROZEN, a clone of this repository whose qdc.py, data/ and scripts/run_io.py are those
# of 05d1a3f, the commit its runs started with (its branch grid-M adds only the driver's later
# bookkeeping); the peer's runs from this checkout. Every step continues from its checkpoints and
# skips what is done, so after a stop, running this again goes on where it was.
# Usage: bash scripts/grid_m.sh [FROZEN] [ROOT]        (defaults: ~/qdc-grid ~/qdc-runs)
# (QDC_REPO=checkout bash copy-of-this-script ... runs a copy, which edits of the checkout cannot disturb.)
set -uo pipefail
HERE=${QDC_REPO:-$(cd "$(dirname "$0")/.." && pwd)}
FROZEN=${1:-$HOME/qdc-grid}
ROOT=${2:-$HOME/qdc-runs}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
if ! git -C "$FROZEN" diff --quiet 05d1a3f -- qdc.py data scripts/run_io.py; then
    echo "$FROZEN: qdc.py, data/ or scripts/run_io.py differ from 05d1a3f, the code grid M's runs started with;" \
         "make it with: git clone $HERE $FROZEN && git -C $FROZEN checkout grid-M (or 05d1a3f)" >&2
    exit 2
fi
(cd "$FROZEN" && python scripts/experiments.py run M --root "$ROOT" -j 2 --skip=-50k,-100k,-eta1,-qt) || exit $?
# the four DT runs as a queue on two slots, so a core freed by one run starts the next at once (scripts/peer_dt.sh)
printf '%s\n' "maze2d-medium 0 2000" "maze2d-medium 1 2000" "hopper-medium-replay 0 4000" "hopper-medium-replay 1 4000" |
    xargs -P 2 -L 1 bash -c 'bash "$0/scripts/peer_dt.sh" "$2" "$3" "$4" "$1"' "$HERE" "$ROOT" || exit $?
cd "$FROZEN" && python scripts/experiments.py run M --root "$ROOT" -j 2
