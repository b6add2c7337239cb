"""Experiment grids: run them, resume them, collect them into results/.

    python scripts/experiments.py run A              # a Ray task per run: one per core, one thread each
    python scripts/experiments.py status A           # done / running / waiting, with an ETA
    python scripts/experiments.py collect A          # results/A.csv (report.py figures draws A.svg)
    python scripts/experiments.py verdicts           # the README's table, from results/A.csv and B.csv
    python scripts/experiments.py final A --episodes 50   # finished runs' last checkpoints, evaluated again
    python scripts/experiments.py verdicts --final   # the table from those: results/A-final.csv, B-final.csv
    python scripts/experiments.py run A --only qdc --root ~/qdc-runs -j 2
    python scripts/experiments.py run A-gpu --gpus-per-run 0.125    # eight runs on each GPU
    python scripts/experiments.py run M --address HEAD:6379 --root /shared/qdc-runs   # on a Ray cluster
    python scripts/experiments.py run M --skip=-50k,-eta1,-qt   # M's lines (a) and (b) alone
    python scripts/experiments.py paths M --seed 2   # seed 2's evaluation paths, qdc's and dc's, per maze
    python scripts/experiments.py cross M --only large-qdc-s   # each seed's checkpoint on each seed's start states

Each grid below is data: a list of runs (method, dataset, seed, steps, options). A run lives
in ROOT/<grid>/<name>/ (outside the checkout by default). `run` starts the runs that have not
started, resumes from its checkpoint every run that stopped before its last step (a killed or
interrupted one), skips finished ones (summary.json with the run's step count) and extends
finished runs whose grid entry now asks for more steps. An extension entry (`extended`) continues a
finished run in a folder of its own, once its method's seeds have all finished, if their mean curve
still rises (`rises`). Each run is a Ray task (one CPU, or --gpus-per-run of a GPU) on a local Ray or
on the cluster at --address; a task whose worker dies is retried and its run resumes from its
checkpoint. One driver per grid at a time. SIGINT / SIGTERM are passed on to the running runs,
which finish their step, save a checkpoint and exit; `run` again continues them. `collect` turns every run's evaluations (log.csv) into results/<grid>.csv
(one row per evaluation, with the run's settings), from which `python scripts/report.py figures`
draws results/<grid>.svg and .png: normalized score against steps, mean ± standard error over
seeds, one line per method and dataset.
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import fcntl
import functools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "results")


def runs(method, env, seeds, steps, every, episodes=10, tag="", named=None, **options):
    """`named`: the name the runs and their rows go by, when not the method's (grids A and B ran
    today's bc preset, then called dc)."""
    return [
        dict(
            name=f"{env}-{named or method}{tag}-s{seed}",
            label=f"{named or method}{tag}",
            method=method,
            env=env,
            seed=seed,
            steps=steps,
            eval_every=every,
            eval_episodes=episodes,
            options=options,
        )
        for seed in seeds
    ]


def extended(line, steps, seed=0):
    """The entry that continues `line`'s run at `seed` (line: one method's runs, one per seed, all
    of one length) to `steps`, in a folder of its own, so the run's own folder stays as it
    finished. It runs only if the method's mean curve still rises at the line's last step (rises);
    until every run of the line has finished, it waits."""
    r = next(r for r in line if r["seed"] == seed)
    k = f"-{steps // 1000}k"
    return dict(
        r, name=r["name"] + k, label=r["label"] + k, steps=steps, extends=r, decided_by=list(line)
    )


def trend(points, steps):
    """Slope, in score per 1000 steps, of the least-squares line through the evaluations
    [(step, score)] made from steps / 2 on (nan with fewer than two)."""
    pts = [(s / 1000, v) for s, v in points if s >= steps / 2]
    if len(pts) < 2:
        return float("nan")
    mx, my = (sum(p[i] for p in pts) / len(pts) for i in (0, 1))
    return sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)


M_AB = [
    r
    for maze in ("medium", "large")
    for seed in (0, 1, 2)
    for m in ("qdc", "dc", "bc")
    for r in runs(m, f"maze2d-{maze}", (seed,), 20_000, 2_000, holdout=0.0)
]
M_C = [
    r
    for maze in ("medium", "large")
    for seed in (0, 1, 2)
    for r in runs(
        "qdc", f"maze2d-{maze}", (seed,), 20_000, 2_000, tag="-eta1", eta=1.0, holdout=0.0
    )
    + runs("qt", f"maze2d-{maze}", (seed,), 20_000, 4_000, holdout=0.0)
]


def lines(rs):
    return [
        [r for r in rs if (r["env"], r["label"]) == key]
        for key in dict.fromkeys((r["env"], r["label"]) for r in rs)
    ]


GRIDS = {
    # A, stitching: rebuilt maze2d-umaze, the four methods, 3 seeds, 20k steps; and QDC's η at seed 0.
    # Seed-major order, so a grid stopped early has every method at the same seeds; QDC and DC
    # (the stitching claim) come first at seeds 0 and 1.
    # Their "dc" was QDC's recipe without the critic: today's bc preset, run under its old name.
    "A": [
        r
        for pair in (("qdc", "bc"), ("dc-select", "qt"))
        for seed in (0, 1)
        for m in pair
        for r in runs(m, "maze2d-umaze", (seed,), 20_000, 2_000, named="dc" if m == "bc" else None)
    ]
    + sum(
        (
            runs("qdc", "maze2d-umaze", (0,), 20_000, 2_000, tag=f"-eta{eta:g}", eta=eta)
            for eta in (0.5, 1, 2)
        ),
        [],
    )
    # η = 1 led dc-select at every evaluation from 8k on at seed 0: its other seeds test that
    + runs("qdc", "maze2d-umaze", (1, 2), 20_000, 2_000, tag="-eta1", eta=1.0)
    + [
        r
        for m in ("qdc", "bc", "dc-select", "qt")
        for r in runs(m, "maze2d-umaze", (2,), 20_000, 2_000, named="dc" if m == "bc" else None)
    ],
    # A at QT's budget on one GPU (scripts/gpu_grid.sh): batch 256, 51k steps, evaluation every 5k, bf16.
    "A-gpu": sum(
        (
            runs(
                m,
                "maze2d-umaze",
                (0, 1, 2),
                51_000,
                5_000,
                batch_size=256,
                device="cuda",
                bf16=True,
            )
            for m in ("qdc", "dc", "dc-select", "qt")
        ),
        [],
    )
    + sum(
        (
            runs(
                "qdc",
                "maze2d-umaze",
                (0,),
                51_000,
                5_000,
                tag=f"-eta{eta:g}",
                eta=eta,
                batch_size=256,
                device="cuda",
                bf16=True,
            )
            for eta in (0.5, 1, 2)
        ),
        [],
    ),
    # M's maze2d-medium at QT's budget on one GPU (scripts/gpu_grid.sh): qdc and dc, batch 256, 51k steps, bf16.
    "M-gpu": sum(
        (
            runs(
                m,
                "maze2d-medium",
                (0, 1, 2),
                51_000,
                5_000,
                batch_size=256,
                device="cuda",
                bf16=True,
                holdout=0.0,
            )
            for m in ("qdc", "dc")
        ),
        [],
    ),
    # Issue 9's probe (c): qdc at QT's batch 256 on as many windows as A's 20k steps of 64.
    "A-b256": runs("qdc", "maze2d-umaze", (0,), 5_000, 500, tag="-b256", batch_size=256),
    # Issue 9's probe of QT's training code: QDC at seed 0 for 4k steps with QT code's ways of training
    # (qt_code.QT_CODE) all on, then each alone; the last run is QDC as it is (A's qdc-s0 to 4k, again).
    # QT's transformer with all of them on is the nearest this repo comes to QT's own trainer.
    "qt-code": runs("qdc", "maze2d-umaze", (0,), 4_000, 2_000, tag="-qt-all", qt_code="all")
    + runs("qt", "maze2d-umaze", (0,), 4_000, 2_000, tag="-qt-all", qt_code="all")
    + sum(
        (
            runs("qdc", "maze2d-umaze", (0,), 4_000, 2_000, tag=f"-qt-{c}", qt_code=c)
            for c in ("q-norm", "state-loss", "init", "target-policy", "adam-l2")
        ),
        [],
    )
    + runs("qdc", "maze2d-umaze", (0,), 4_000, 2_000, tag="-4k"),
    # Probes of B's gap at seed 0: the inference rule alone (dc-select) and QDC with a smaller η.
    "B-probe": runs("dc-select", "hopper-medium-replay", (0,), 20_000, 4_000)
    + sum(
        (
            runs("qdc", "hopper-medium-replay", (0,), 20_000, 4_000, tag=f"-eta{eta:g}", eta=eta)
            for eta in (1, 0.3)
        ),
        [],
    ),
    # B, locomotion with terminals: rebuilt hopper-medium-replay, QDC and DC, 2 seeds, 20k steps.
    "B": [
        r
        for seed in (0, 1)
        for m in ("qdc", "bc")
        for r in runs(
            m, "hopper-medium-replay", (seed,), 20_000, 4_000, named="dc" if m == "bc" else None
        )
    ],
    # M, stitching where behaviour cloning fails (Table 2: DT 8.2 / 2.3, QDC 172.8 / 238.5): rebuilt
    # maze2d-medium, then maze2d-large; qdc (QT's η), dc (DC's own recipe), bc (qdc without the critic),
    # seed-major (M_AB); then qdc at η = 1 and qt on both (M_C). Evaluation start states fixed per seed
    # (qdc.eval_seed); no held-out trajectories (the paper trains on all). QT is evaluated every 4k (its
    # attention is slowest).
    # Each line still rising at 20k (rises) goes on to 50k at seed 0: (a) and (b)'s before (c) starts.
    "M": M_AB
    + [extended(line, 50_000) for line in lines(M_AB)]
    + M_C
    + [extended(line, 50_000) for line in lines(M_C)]
    # dc at DC's own budget (100k steps; issue 39): trained from step 0, its rows to 20k must equal
    # the 20k runs' digit for digit (the schedule does not depend on --steps; `repeats`)
    + [
        dict(r, repeats=f"maze2d-medium-dc-s{r['seed']}")
        for r in runs("dc", "maze2d-medium", (0, 1, 2), 100_000, 2_000, tag="-100k", holdout=0.0)
    ],
    # G, the Gym half at this CPU's budget (issue 37): qdc, dc (DC's recipe, with DC's own K and width
    # where its README gives them: hopper-medium) and bc, 20k steps of batch 64, an evaluation every 2k,
    # seed-major; walker2d-medium-replay (Table 1's widest QDC-DC gap) and hopper-medium (the design
    # card's command) first, halfcheetah-medium last.
    "G": [
        r
        for env in ("walker2d-medium-replay", "hopper-medium", "halfcheetah-medium")
        for seed in (0, 1, 2)
        for m in ("qdc", "dc", "bc")
        for r in runs(m, env, (seed,), 20_000, 2_000)
    ],
    # K, Fig. 2 at this CPU's budget: qdc at K = 10, 20, 40, 80 and qt at K = 10, 20, 40 on
    # walker2d-medium-replay, 20k steps, seed 0 first, then seeds 1 and 2; qt at K = 80 (about 22
    # core-hours a run) last.
    # qdc at K = 20, walker2d-medium-replay's own K, is grid G's qdc run, lent to K (run_dir): the same
    # training, since an evaluation changes no training step, read at G's evaluations (every 2k).
    # bc (qdc's actor without its critic) at K = 10, beside G's bc lent the same way: does qdc's fall
    # at K = 10 come from the shorter context (bc falls too) or from Eq. (8)'s critic (it does not)?
    "K": [
        r
        for seed in (0, 1, 2)
        for m, Ks in (("qdc", (10, 20, 40, 80)), ("qt", (10, 20, 40)), ("bc", (10, 20)))
        for K in Ks
        for r in (
            [
                dict(g, label=f"{m}-K20", lent_by="G")
                for g in runs(m, "walker2d-medium-replay", (seed,), 20_000, 2_000)
            ]
            if K == 20 and m != "qt"
            else runs(m, "walker2d-medium-replay", (seed,), 20_000, 4_000, tag=f"-K{K}", K=K)
        )
    ]
    + runs("qt", "walker2d-medium-replay", (0, 1, 2), 20_000, 4_000, tag="-K80", K=80),
    # The paper's ablations at its budget (about 100k steps; QT stops Maze2D at 51k), 3 seeds:
    # Table 2, stitching: the eight Maze2D datasets, QDC and QT.
    "stitching": [
        r
        for maze in ("open", "umaze", "medium", "large")
        for dense in ("", "-dense")
        for m in ("qdc", "qt")
        for r in runs(m, f"maze2d-{maze}{dense}", (0, 1, 2), 51_000, 5_000)
    ],
    # Fig. 2, long horizons: K in {10, 20, 40, 60, 80} on walker2d-medium-replay, QDC and QT.
    "horizon": [
        r
        for K in (10, 20, 40, 60, 80)
        for m in ("qdc", "qt")
        for r in runs(m, "walker2d-medium-replay", (0, 1, 2), 100_000, 10_000, tag=f"-K{K}", K=K)
    ],
    # DC against QDC (Table 1's DC column) on the Gym datasets of Table 1.
    "gym": [
        r
        for env in ("halfcheetah", "hopper", "walker2d")
        for kind in ("medium", "medium-replay", "medium-expert")
        for m in ("qdc", "dc")
        for r in runs(m, f"{env}-{kind}", (0, 1, 2), 100_000, 10_000)
    ],
}


def run_dir(root, grid, r):
    """A run's folder: ROOT/GRID/NAME, or the folder of the grid it is lent from (`lent_by`)."""
    return os.path.join(root, r.get("lent_by", grid), r["name"])


# An extension (`extended`) not yet started: waiting for its line to finish, not run because its line
# no longer rises, or not run because its run's checkpoint is not on this machine.
NOT_RUN = ("flat", "gone")


def state(root, grid, r):
    """('done' | 'partial' | 'new', step reached), or for an extension not started yet, 'wait' or
    one of NOT_RUN."""
    d = run_dir(root, grid, r)
    summary = os.path.join(d, "summary.json")
    if os.path.isfile(summary):
        with open(summary) as f:
            steps = json.load(f).get("steps", 0)
        if steps >= r["steps"]:
            return "done", steps
        return "partial", steps
    rows = read_log(d)
    if os.path.isfile(os.path.join(d, "checkpoint.pt")):
        return "partial", int(rows[-1]["step"]) if rows else 0
    if not rows:  # no folder here: finished on a machine that is gone, its rows committed?
        reached = max((o["step"] for o in committed(grid).get(r["name"], [])), default=0)
        if reached >= r["steps"]:
            return "done", reached
    if r.get("extends"):
        return extension_state(root, grid, r)
    return "new", 0


def standard_error_of(v) -> float:
    """A recorded standard error; one not recorded counts as 0."""
    return float(v) if v not in ("", None) else 0.0


def committed_evals(rows):
    """{step: (score, s.e.)} of a run's committed rows (committed(grid)[run])."""
    return {o["step"]: (o["score"], standard_error_of(o.get("score_se"))) for o in rows}


def evals(root, grid, r):
    """{step: (score, its standard error over the episodes)} of a run's evaluations: its log here,
    else its committed rows (an error not recorded counts as 0)."""
    rows = read_log(run_dir(root, grid, r))
    if rows:
        return {
            int(o["step"]): (float(o["eval_score"]), standard_error_of(o.get("eval_score_se")))
            for o in rows
            if o.get("eval_score") not in ("", None)
        }
    return committed_evals(committed(grid).get(r["name"], []))


def rises(curves, steps):
    """Whether a line (curves: one {step: (score, s.e.)} per seed) still rises at `steps`: its mean
    over seeds, at the evaluations all seeds have from steps / 2 on, has a least-squares line that
    rises across that half by more than the noise of one of its points (the mean, over those
    points, of the mean's standard error √(Σ s.e.²) / n from the evaluations' own errors). It leans
    toward extending: a needless extension costs core-hours, a missed one judges a method that
    learns slowly before it has learned."""
    at = sorted(step for step in set.intersection(*(set(c) for c in curves)) if step >= steps / 2)
    if len(at) < 2:
        return False
    n = len(curves)
    mean = [(step, sum(c[step][0] for c in curves) / n) for step in at]
    noise = sum(math.sqrt(sum(c[step][1] ** 2 for c in curves)) / n for step in at) / len(at)
    return trend(mean, steps) * (at[-1] - at[0]) / 1000 > noise


def extension_state(root, grid, r):
    """An extension not started: 'wait' until every run of its line is done, then 'new' if the
    line still rises at its last step (rises), else 'flat'; 'gone' if the run it continues has
    no checkpoint here to continue from."""
    base, line = r["extends"], r["decided_by"]
    if any(state(root, grid, o)[0] != "done" for o in line):
        return "wait", 0
    if not os.path.isfile(os.path.join(run_dir(root, grid, base), "checkpoint.pt")):
        return "gone", 0
    return ("new" if rises([evals(root, grid, o) for o in line], base["steps"]) else "flat"), 0


def committed(grid):
    """{run: its rows} in results/<grid>.csv (step int, score float). A new machine keeps only what
    is committed, so these stand for runs whose folders are gone: such a run is done if its rows
    reach its last step, and collect keeps its rows."""
    path = os.path.join(RESULTS, f"{grid}.csv")
    by = defaultdict(list)
    if os.path.isfile(path):
        with open(path) as f:
            for o in csv.DictReader(f):
                by[o["run"]].append(dict(o, step=int(o["step"]), score=float(o["score"])))
    return by


def read_log(d):
    path = os.path.join(d, "log.csv")
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def command(root, grid, r):
    d = run_dir(root, grid, r)
    # qdc.py's loop with timed checkpoints and pending rows; QT code's switches through their subclass
    script = "qt_code.py" if r["options"].get("qt_code") else "durable.py"
    args = [sys.executable, os.path.join(REPO, "scripts", script)]
    kind, _ = state(root, grid, r)
    if kind == "new" and r.get("extends"):  # continue the finished run from a copy of its folder
        os.makedirs(d, exist_ok=True)
        for name in ("log.csv", "checkpoint.pt"):
            tmp = os.path.join(d, f"{name}.{os.getpid()}.tmp")
            shutil.copyfile(os.path.join(run_dir(root, grid, r["extends"]), name), tmp)
            os.replace(
                tmp, os.path.join(d, name)
            )  # the checkpoint last: a copy cut short starts again
        kind = "partial"
    if kind == "partial":
        return args + ["--resume", d, "--steps", str(r["steps"])]
    if kind == "new" and os.path.isdir(d):  # started but stopped before its first checkpoint: again
        for name in os.listdir(d):
            os.remove(os.path.join(d, name))
    args += [
        "--method",
        r["method"],
        "--env",
        r["env"],
        "--seed",
        str(r["seed"]),
        "--steps",
        str(r["steps"]),
        "--eval-every",
        str(r["eval_every"]),
        "--eval-episodes",
        str(r["eval_episodes"]),
        "--out-dir",
        os.path.join(root, grid),
        "--run-name",
        r["name"],
    ]
    for k, v in r["options"].items():
        flag = k.replace("_", "-")
        args += (
            [f"--{flag}" if v is True else f"--no-{flag}"]
            if isinstance(v, bool)
            else [f"--{flag}", str(v)]
        )
    return args


def unrepeated(r, rows, grid) -> str:
    """Why run r, entered as a repeat of another run of the grid (`repeats`: trained again from step
    0 on a schedule that does not depend on --steps), does not repeat it: the first committed row of
    that run whose score r's rows (`rows`, as collect makes them) do not give to the last digit;
    '' when every row both have agrees."""
    mine = {o["step"]: o["score"] for o in rows}
    for o in committed(grid).get(r.get("repeats"), []):
        if o["step"] in mine and mine[o["step"]] != o["score"]:
            return (
                f"at step {o['step']} it scores {mine[o['step']]!r}, {r['repeats']} {o['score']!r}"
            )
    return ""


def inherited(r, step) -> bool:
    """Whether a row at `step` of run r's log is an extension's copy of its run's row (counted there)."""
    return bool(r.get("extends")) and step <= r["extends"]["steps"]


def run_seconds(root, grid, r):
    """(seconds, steps they cover, whether every evaluation was timed) of one run on its core: the
    training time of each log interval (its steps over its steps/s) plus each evaluation's
    eval_seconds. An extension's rows up to the step it continues from are its run's, counted there."""
    seconds, steps, prev, timed = 0.0, 0, 0, True
    for row in read_log(run_dir(root, grid, r)):
        step = int(row["step"])
        if inherited(r, step):
            prev = step
            continue
        if row.get("steps_per_s") and float(row["steps_per_s"]) > 0:
            seconds += (step - prev) / float(row["steps_per_s"])
            steps += step - prev
        if row.get("eval_score") not in ("", None):
            if row.get("eval_seconds") in ("", None):
                timed = False
            else:
                seconds += float(row["eval_seconds"])
        prev = step
    return seconds, steps, timed


def core_hours(root, grid, entries):
    """(hours, runs whose evaluations were not timed), one core per run (run_seconds)."""
    measured = [run_seconds(root, grid, r) for r in entries]
    return sum(m[0] for m in measured) / 3600, sum(not m[2] for m in measured)


def cost_keys(r):
    return ((r["env"], r["method"]), (None, r["method"]), (None, None))  # nearest first


def seconds_per_step(root, grid, entries):
    """{(env, method): seconds a step, evaluations included}, measured on the entries' logs, with
    (None, method) over all envs and (None, None) over all runs: what a run not yet started will
    cost is read from the nearest of these."""
    tot = defaultdict(lambda: [0.0, 0])
    for r in entries:
        sec, steps, _ = run_seconds(root, grid, r)
        for key in cost_keys(r):
            tot[key][0] += sec
            tot[key][1] += steps
    return {k: sec / steps for k, (sec, steps) in tot.items() if steps}


def running(root, grid, r) -> bool:
    """Whether a task runs r now: its NAME.out moved in the last 4 heartbeats (a live task touches
    it every HEARTBEAT seconds, and its run prints there)."""
    out = run_dir(root, grid, r) + ".out"
    return os.path.isfile(out) and time.time() - os.path.getmtime(out) < 4 * HEARTBEAT


def status(root, grid, entries, jobs=1):
    """Print done / running / waiting and an ETA, `jobs` runs at a time, each run's steps left at
    the cost a step measured so far of its method on its env (seconds_per_step, evaluations included).
    A run not done counts as running while its task lives (running: from its folder's NAME.out, so
    any machine that sees the run folders can tell). An extension whose line is still running is
    shown as 'if rising' and left out of the ETA; one its line's trend ruled out, as 'not run'."""
    counts, left, maybe, cost = (
        defaultdict(int),
        [0, 0.0],
        [0, 0.0],
        seconds_per_step(root, grid, entries),
    )
    for r in entries:
        kind, step = state(root, grid, r)
        busy = kind != "done" and running(root, grid, r)
        kind = (
            "running"
            if busy
            else {
                "done": "done",
                "partial": "waiting",
                "new": "waiting",
                "wait": "if rising",
                "flat": "not run",
                "gone": "not run",
            }[kind]
        )
        counts[kind] += 1
        rows = [x for x in read_log(run_dir(root, grid, r)) if x.get("steps_per_s")]
        if rows:
            step = int(rows[-1]["step"])
        elif r.get("extends"):
            step = r["extends"]["steps"]
        spp = next((cost[k] for k in cost_keys(r) if k in cost), 0.0)
        for total, counted in (
            (maybe, kind == "if rising"),
            (left, kind not in ("done", "not run", "if rising")),
        ):
            if counted:
                total[0] += r["steps"] - step
                total[1] += (r["steps"] - step) * spp
        if kind != "done":
            print(f"  {kind:<9} {r['name']:<40} step {step:>6}/{r['steps']}")

    def h(t):
        return (
            f"about {t[1] / 3600 / max(1, jobs):.1f} h of {jobs} process(es)"
            if cost
            else "time unknown"
        )

    print(
        f"grid {grid}: {counts['done']} done, {counts['running']} running, {counts['waiting']} waiting; "
        f"{left[0]} steps left, {h(left)} at the cost of a step measured so far (evaluations included)"
        + (
            f"; {counts['if rising']} extension(s) await their lines ({maybe[0]} steps, {h(maybe)}, if all run)"
            if maybe[0]
            else ""
        )
        + (f"; {counts['not run']} extension(s) not run" if counts["not run"] else "")
    )
    hours, untimed = core_hours(root, grid, entries)
    print(
        f"{time.strftime('%Y-%m-%d %H:%M')}: {hours:.2f} core-hours so far"
        + (
            f" ({untimed} run(s) logged no evaluation times: their evaluations are not counted)"
            if untimed
            else ""
        )
    )


PR_SET_PDEATHSIG = 1  # linux/prctl.h
HEARTBEAT = 30  # seconds between a live task's touches of its run's NAME.out (status reads them)


def linux_prctl():
    """libc's prctl on Linux, None elsewhere; found before a fork, so the child only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    return ctypes.CDLL(None, use_errno=True).prctl


def child_setup(prctl, parent):
    """A training process's preexec_fn (in the child, before exec). It unblocks every signal: a Ray
    worker blocks SIGINT, and a child inherits the mask, so qdc.py would never hear the stop. With
    `prctl` (Linux) it asks for SIGKILL when the thread that started it exits, so a Ray worker
    killed mid-run leaves no process writing into the run folder while its retry starts; a parent
    gone before the request was made is not waited for."""
    signal.pthread_sigmask(signal.SIG_SETMASK, ())
    if prctl is None:
        return
    prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
    if os.getppid() != parent:
        os._exit(1)


def train_one(root, grid, r):
    """One run as a Ray task: its training process (command(): a new run, or --resume from its
    checkpoint, which is what a retry after a lost worker does), its output appended to
    ROOT/<grid>/<name>.out, which the task touches every HEARTBEAT seconds while the run lives.
    A cancel (the driver stopped) passes SIGINT on: the run finishes its step, checkpoints and
    exits. Returns the run's exit status; 0 for a run found finished (a retry after it ended).
    The run dies with the task: by PR_SET_PDEATHSIG on Linux, by the `finally` on an exception."""
    if state(root, grid, r)[0] == "done":
        return 0
    # Python's SIGINT handler, which a worker of start_ray's Ray lacks: a cancel raises through it
    signal.signal(signal.SIGINT, signal.default_int_handler)
    cmd = command(root, grid, r)
    out = run_dir(root, grid, r) + ".out"
    os.makedirs(os.path.dirname(out), exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    setup = functools.partial(child_setup, linux_prctl(), os.getpid())
    with open(out, "a") as log:
        p = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO, preexec_fn=setup
        )
    try:
        beat = time.time()
        while p.poll() is None:
            time.sleep(1)
            if time.time() - beat >= HEARTBEAT:
                os.utime(out)
                beat = time.time()
        return p.returncode
    except KeyboardInterrupt:  # ray.cancel: the driver was stopped
        p.send_signal(signal.SIGINT)  # qdc.py: finish the step, checkpoint, exit 130
        return p.wait()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def outcome(ray, ref):
    """How a finished task ended, in words."""
    try:
        code = ray.get(ref)
        return f"exit {code}" + (" (stopped; `run` again continues it)" if code == 130 else "")
    except ray.exceptions.TaskCancelledError:
        return "stopped (its checkpoint continues it)"
    except ray.exceptions.RayError as e:
        why = str(e).strip().splitlines()[0]
        return f"failed ({why}); run again to continue it from its checkpoint"


def start_ray(ray, address, cpus):
    """Join the Ray cluster at `address` (else $RAY_ADDRESS), or start a local Ray with `cpus` CPUs.
    The local Ray's processes start with SIGINT ignored, so a Ctrl-C (or `timeout`'s signal to its
    process group) reaches the driver alone, which stops the runs in order; its workers inherit
    that, and train_one gives its worker Python's handler back, through which ray.cancel works.
    Its workers run at the driver's priority: Ray starts them at nice 15 unless RAY_worker_niceness
    says otherwise, and a run at nice 15 gets about 3 % of a core beside any ordinary process (a
    tiny run trained 20 times slower beside two training processes). A cluster's nodes take it
    from the environment of their `ray start`."""
    address = address or os.environ.get("RAY_ADDRESS", "")
    if address:
        ray.init(address=address)
        return
    os.environ.setdefault("RAY_worker_niceness", str(os.getpriority(os.PRIO_PROCESS, 0)))
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ray.init(address="local", num_cpus=cpus, include_dashboard=False)
    finally:
        signal.signal(signal.SIGINT, before)


def run(root, grid, entries, gpus_per_run=0.0, address="", cpus=None, retries=3):
    """Run the grid's unfinished runs as Ray tasks (train_one), each on one CPU and `gpus_per_run`
    of a GPU, until every one is done (True) or a signal stops them (False). Ray is the one already
    started in this process, the cluster at `address` (or $RAY_ADDRESS), or a local Ray of `cpus`
    CPUs (all cores if None). A task whose worker dies is retried up to `retries` times; its run
    resumes from its checkpoint. Finished runs are skipped, so a driver started again resumes the
    rest. An extension waits for its line; one whose line this driver will not finish is left for
    a later `run`. SIGINT / SIGTERM cancel the tasks: each passes SIGINT on to its run, which
    checkpoints and exits; a second signal stops the driver at once (its runs are killed and
    resume from their last checkpoints)."""
    if not 0 <= gpus_per_run <= 1:
        raise ValueError(
            f"--gpus-per-run {gpus_per_run:g}: a run takes a share of one GPU, in [0, 1]"
        )
    cuda = [r["name"] for r in entries if str(r["options"].get("device", "")).startswith("cuda")]
    if cuda and not gpus_per_run:
        raise ValueError(
            f"grid {grid}'s runs train on cuda ({cuda[0]}, ...): give --gpus-per-run F, the share "
            "of a GPU each run takes (0.125: eight runs a GPU)"
        )
    # a run lent by another grid is trained by that grid's driver only
    todo = [
        r
        for r in entries
        if r.get("lent_by", grid) == grid and state(root, grid, r)[0] not in ("done",) + NOT_RUN
    ]
    if not todo:
        collect(root, grid, entries)
        return True
    import ray

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = not ray.is_initialized()
    if started:
        start_ray(ray, address, cpus)
    stop = []

    def request(signum, frame):
        if stop:
            raise KeyboardInterrupt
        print("stopping: each run checkpoints and exits (again to stop at once)", flush=True)
        stop.append(signum)

    try:
        have = ray.cluster_resources()
        if gpus_per_run and not have.get("GPU"):
            raise ValueError(
                f"--gpus-per-run {gpus_per_run:g}: the Ray cluster has no GPU; "
                "join one that has with --address, or run a CPU grid without it"
            )
        slots = int(have.get("CPU", 1))
        if gpus_per_run:
            slots = min(slots, int(have["GPU"] / gpus_per_run + 1e-9))
        # imported (by a test), not run: the workers get this module's code as the driver has it
        if __name__ != "__main__":
            ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        task = ray.remote(
            num_cpus=1, num_gpus=gpus_per_run, max_retries=retries, retry_exceptions=False
        )
        task = task(train_one)
        os.makedirs(os.path.join(root, grid), exist_ok=True)
        for sig in before:
            signal.signal(sig, request)
        pending, waiting = {}, []

        def submit(r):
            pending[task.options(name=r["name"]).remote(root, grid, r)] = r

        for r in todo:
            if state(root, grid, r)[0] == "wait":
                waiting.append(r)
            else:
                submit(r)
        print(f"grid {grid}: {len(pending)} runs submitted, {slots} at a time", flush=True)
        t_status, cancelled = time.time(), False
        while pending:
            if stop and not cancelled:
                for ref in pending:
                    ray.cancel(ref)
                cancelled = True
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=2.0)
            for ref in ready:
                r = pending.pop(ref)
                print(f"{r['name']}: {outcome(ray, ref)}", flush=True)
            rechecked = waiting if ready and not stop else []
            for r in list(rechecked):
                kind = state(root, grid, r)[0]  # an extension whose line may have finished now
                if kind == "wait":
                    continue
                waiting.remove(r)
                if kind in NOT_RUN:
                    print(f"{r['name']}: not run ({kind})", flush=True)
                elif kind != "done":
                    submit(r)
            if time.time() - t_status > 600:
                status(root, grid, entries, jobs=slots)
                t_status = time.time()
        if waiting and not stop:  # nothing left here that could finish their lines
            names = ", ".join(r["name"] for r in waiting)
            print(f"not run, their lines unfinished: {names}", flush=True)
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
        if started:
            ray.shutdown()
    collect(root, grid, entries)
    return not stop


def write_rows(path, fields, rows):
    """A CSV file, written atomically (through a temporary file of this process's own)."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def add_row(path, fields, row, key):
    """Add `row` to the CSV at `path` (replacing a row of the same `key`), reading the file again
    under an exclusive lock: two `final` processes evaluating side by side keep each other's rows."""
    with open(path + ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        rows = list(csv.DictReader(open(path))) if os.path.isfile(path) else []
        rows = [o for o in rows if key(o) != key(row)] + [row]
        write_rows(path, fields, rows)


# results/<grid>.csv's columns (collect); scripts/peers.py's rows start with them
FIELDS = [
    "grid",
    "run",
    "label",
    "method",
    "env",
    "seed",
    "step",
    "score",
    "score_se",
    "return",
    "success_rate",
    "length",
    "steps_to_goal",
    "chosen",
    "bc",
    "q_data",
    "q_pi",
    "td_heldout",
    "alpha",
    "eta",
    "mixer",
    "K",
    "batch_size",
    "lr_period",
    "qt_code",
    "steps",
    "data",
    "origin",
    "build",
]


def collect(root, grid, entries):
    """results/<grid>.csv (every evaluation of every run, with its settings), drawn by report.py.
    A run's rows are replaced only by its own log on disk: the committed rows of runs not among
    `entries`, or whose folders are gone, are kept, and so are those past the reach of a rerun
    that has reproduced the committed scores before them."""
    os.makedirs(RESULTS, exist_ok=True)
    out = []
    for r in entries:
        d = run_dir(root, grid, r)
        summary = {}
        if os.path.isfile(os.path.join(d, "summary.json")):
            with open(os.path.join(d, "summary.json")) as f:
                summary = json.load(f)
        elif os.path.isfile(os.path.join(d, "checkpoint.pt")):  # a run still going: its checkpoint
            import torch

            data = repo_module("data")
            try:
                ckpt = torch.load(
                    os.path.join(d, "checkpoint.pt"), map_location="cpu", weights_only=True
                )
                summary = dict(
                    settings=ckpt.get("settings", {}),
                    config=ckpt["config"],
                    origin=ckpt["source"]["origin"],
                    source=data.Source(**ckpt["source"]).describe(),
                )  # as its summary.json will say
            except (
                Exception
            ) as e:  # being replaced right now, or not a qdc checkpoint: settings unknown
                print(f"{d}: settings not read from its checkpoint ({type(e).__name__})")
        config = summary.get("config", {})
        settings = (
            summary.get("settings") or config
        )  # one resolved config; older runs: a settings dict
        for row in read_log(d):
            if row.get("eval_score") in ("", None) or inherited(r, int(row["step"])):
                continue
            out.append(
                dict(
                    grid=grid,
                    run=r["name"],
                    label=r["label"],
                    method=r["method"],
                    env=r["env"],
                    seed=r["seed"],
                    step=int(row["step"]),
                    score=float(row["eval_score"]),
                    score_se=row.get("eval_score_se", ""),
                    **{"return": float(row["eval_return"])},
                    success_rate=row.get("eval_success", ""),
                    length=row.get("eval_length", ""),
                    steps_to_goal=row.get("eval_steps_to_goal", ""),
                    chosen=row.get("eval_chosen", ""),
                    bc=row.get("bc", ""),
                    q_data=row.get("q_mean", ""),
                    q_pi=row.get("q_pi", ""),
                    td_heldout=row.get("td_heldout", ""),
                    alpha=row.get("alpha", ""),
                    eta=settings.get("eta", ""),
                    mixer=config.get("mixer", ""),
                    K=settings.get("K", ""),
                    batch_size=config.get("batch_size", ""),
                    lr_period=settings.get("lr_period", ""),
                    qt_code=config.get("qt_code", ""),
                    steps=r["steps"],
                    data=summary.get("source", ""),
                    origin=summary.get("origin", ""),
                    build=recorded_build(summary),
                )
            )
    for r in entries:
        why = unrepeated(r, [o for o in out if o["run"] == r["name"]], grid)
        if why:
            out = [o for o in out if o["run"] != r["name"]]
            print(
                f"{r['name']}: not collected, it does not repeat {r['repeats']} ({why}); "
                "was it trained by other code or on other data?"
            )
    path = os.path.join(RESULTS, f"{grid}.csv")
    new = defaultdict(dict)
    for o in out:
        new[o["run"]][o["step"]] = o["score"]
    kept = []
    # a lent run's committed rows are its lender's (under this grid's name and label), so a new
    # machine, which has none of the lender's folders, still collects them
    owned = committed(grid)
    for lender in {r["lent_by"] for r in entries if r.get("lent_by", grid) != grid}:
        theirs = committed(lender)
        for r in entries:
            if r.get("lent_by") == lender and r["name"] in theirs:
                owned[r["name"]] = [dict(o, grid=grid, label=r["label"]) for o in theirs[r["name"]]]
    for run, rows in owned.items():
        mine = new.get(run, {})
        # A run run again on a new machine that has so far reproduced its committed scores keeps
        # the committed rows it has not reached yet; one that scores differently replaces them all.
        if all(abs(mine[o["step"]] - o["score"]) < 1e-3 for o in rows if o["step"] in mine):
            kept += [o for o in rows if o["step"] > max(mine, default=-1)]
    out += kept
    write_rows(path, FIELDS, out)
    print(
        f"{path}: {len(out)} evaluations of {len({o['run'] for o in out})} runs"
        + (
            f" (committed rows kept for {len({o['run'] for o in kept})} runs past where their logs here reach)"
            if kept
            else ""
        )
    )
    print(f"python scripts/report.py figures draws results/{grid}.svg and .png from it")


# `final`'s evaluation seeds: 1e6·(seed + 1), so no two training seeds share a start state, and
# every method of a seed is evaluated on the same states. (Grids A and B's own evaluations used
# seed + 10000 + step, where seeds s and s + 1 share 9 of 10 start states at each step; from grid M
# on they use 10000 + 1000·seed at every step.)
FINAL_SEED = 1_000_000


def final_reset_seed(seed: int, episode: int = 0) -> int:
    """The env seed that episode `episode` of `final`'s evaluation of a run at training seed
    `seed` resets from, whichever program evaluates it: 1e6·(seed + 1) + episode. This file's
    `final` passes episode 0's to qdc.py's --eval-only --seed, which resets episode i from it + i;
    scripts/peers.py's `final` resets each episode from it. A -final.csv row's eval_seed is its
    episode 0's."""
    return FINAL_SEED * (seed + 1) + episode


FINAL_FIELDS = [
    "grid",
    "run",
    "label",
    "method",
    "env",
    "seed",
    "step",
    "episodes",
    "eval_seed",
    "score",
    "score_se",
    "return",
    "length",
    "success_rate",
    "steps_to_goal",
    "origin",
    "build",
]


def recorded_build(summary: dict) -> str:
    """The build of the data a run trained on, as its summary.json's source line names it
    (data.build_in); "" for a run from before builds were recorded, never one guessed."""
    return repo_module("data").build_in(summary.get("source", ""))


def run_build(root, grid, r) -> str:
    """recorded_build of run `r`'s summary.json ("" while it has none)."""
    path = os.path.join(run_dir(root, grid, r), "summary.json")
    if not os.path.isfile(path):
        return ""
    with open(path) as f:
        return recorded_build(json.load(f))


def eval_only(checkpoint, episodes, seed, inference=()) -> dict:
    """`--eval-only` (through scripts/durable.py, which reads older checkpoints too) in a one-thread
    process, with `inference`'s extra options (--n-candidates 1 …); its JSON line."""
    p = subprocess.run(
        [
            sys.executable,
            os.path.join(REPO, "scripts", "durable.py"),
            "--eval-only",
            checkpoint,
            "--eval-episodes",
            str(episodes),
            "--seed",
            str(seed),
            *inference,
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"),
    )
    lines = [line for line in p.stdout.splitlines() if line.startswith("{")]
    if p.returncode or not lines:
        raise RuntimeError(f"--eval-only {checkpoint} failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(lines[-1])


def eval_row(grid, r, ev, episodes, seed, **extra):
    """A CSV row of an --eval-only evaluation `ev` of run `r`'s checkpoint, `episodes` from env seed `seed`."""
    return dict(
        grid=grid,
        run=r["name"],
        label=r["label"],
        method=r["method"],
        env=r["env"],
        seed=r["seed"],
        step=ev["step"],
        episodes=episodes,
        eval_seed=seed,
        score=ev.get("score", ""),
        score_se=ev.get("score_se", ""),
        **{"return": ev["return_mean"]},
        length=ev["length_mean"],
        success_rate=ev.get("success_rate", ""),
        steps_to_goal=ev.get("steps_to_goal", ""),
        origin=ev["origin"],
        **extra,
    )


def final(root, grid, entries, episodes):
    """results/<grid>-final.csv: each finished run's last checkpoint evaluated again on `episodes`
    episodes, episode i from env seed final_reset_seed(seed, i). Runs already there (at that episode
    count) are kept."""
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{grid}-final.csv")

    def key(o):
        return (o["run"], int(o["episodes"]))  # one row per run and episode count

    have = {key(o) for o in csv.DictReader(open(path))} if os.path.isfile(path) else set()
    for r in entries:
        ckpt = os.path.join(run_dir(root, grid, r), "checkpoint.pt")
        if (
            state(root, grid, r)[0] != "done"
            or (r["name"], episodes) in have
            or not os.path.isfile(ckpt)
        ):
            continue  # unfinished, evaluated already, or finished on a machine that is gone
        seed = final_reset_seed(r["seed"])  # episode 0's; --eval-only adds i for episode i
        ev = eval_only(ckpt, episodes, seed)
        row = eval_row(grid, r, ev, episodes, seed, build=run_build(root, grid, r))
        add_row(path, FINAL_FIELDS, row, key)
        print(
            f"{r['name']}: {episodes} episodes from seed {seed}: score {ev.get('score', float('nan')):.1f}",
            flush=True,
        )


CROSS_FIELDS = FINAL_FIELDS[:7] + ["start_seed"] + FINAL_FIELDS[7:]


def repo_module(name):
    """A module of the repository (qdc, data), imported with the repository on sys.path."""
    if REPO not in sys.path:
        sys.path.insert(0, REPO)
    return __import__(name)


def cross(root, grid, entries):
    """results/<grid>-cross.csv: each finished run's last checkpoint evaluated from the evaluation start
    states of every seed of its line (its method on its dataset; qdc.eval_seed), its own included,
    which replays the run's last evaluation. Whether a seed's score is its start states or its
    training. Rows already there are kept; extensions (-50k) are left out (the same runs, further on)."""
    qdc = repo_module("qdc")
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{grid}-cross.csv")

    def key(o):
        return (o["run"], int(o["start_seed"]))

    have = {key(o) for o in csv.DictReader(open(path))} if os.path.isfile(path) else set()
    entries = [r for r in entries if not r.get("extends")]
    for r in entries:
        ckpt = os.path.join(run_dir(root, grid, r), "checkpoint.pt")
        if state(root, grid, r)[0] != "done" or not os.path.isfile(ckpt):
            continue
        build = run_build(root, grid, r)
        for s in sorted(
            {o["seed"] for o in entries if (o["env"], o["label"]) == (r["env"], r["label"])}
        ):
            if (r["name"], s) in have:
                continue
            ev = eval_only(ckpt, r["eval_episodes"], qdc.eval_seed(s))
            add_row(
                path,
                CROSS_FIELDS,
                eval_row(
                    grid, r, ev, r["eval_episodes"], qdc.eval_seed(s), start_seed=s, build=build
                ),
                key,
            )
            print(
                f"{r['name']} from seed {s}'s start states: score {ev.get('score', float('nan')):.1f}",
                flush=True,
            )


RULE_FIELDS = FINAL_FIELDS + [
    "rule",
    "critic_share",
]  # critic_share: steps acting on the critic's own R̂


def bc_rule(env):
    """bc's inference rule as --eval-only options: the one target return bc acts on (its dataset family's
    first in qdc.ENV_SETTINGS), one candidate, no critic-estimated R̂."""
    qdc = repo_module("qdc")
    family = env.split("-")[0]
    if family not in qdc.ENV_SETTINGS:
        raise ValueError(
            f"alone: {env} has no target returns in qdc.ENV_SETTINGS, so bc's one target is not "
            f"defined for it; leave its runs out with --skip {env}"
        )
    return f"--n-candidates 1 --no-critic-rtg --targets {qdc.ENV_SETTINGS[family].targets[0]:g}"


def alone(root, grid, entries, episodes, rules=()):
    """results/<grid>-alone.csv: each finished run whose actor was trained with the Q term (η ≠ 0), its
    last checkpoint acting by bc's rule (bc_rule: one target, no candidates, no critic at inference).
    Twice: from its own evaluation start states on its own episode count (beside its last evaluation
    and bc's at that seed), and from `final`'s `episodes` (beside <grid>-final.csv). What the Q term
    taught the actor, apart from the critic's choice of R̂. Each of `rules` (more --eval-only options,
    "--n-candidates 7 --critic-rtg" …) is evaluated from the own start states of every finished run of
    `entries`, with a Q term or not (choose them with --only): which part of the rule does the work,
    and whether another target alone would lift bc. Rows already there are kept; extensions (-50k) are
    left out."""
    qdc = repo_module("qdc")
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{grid}-alone.csv")

    def key(o):
        return (o["run"], int(o["eval_seed"]), int(o["episodes"]), o["rule"])

    have = {key(o) for o in csv.DictReader(open(path))} if os.path.isfile(path) else set()
    for r in entries:
        preset = qdc.METHODS[r["method"]] | r["options"]
        ckpt = os.path.join(run_dir(root, grid, r), "checkpoint.pt")
        if r.get("extends") or state(root, grid, r)[0] != "done" or not os.path.isfile(ckpt):
            continue
        own, fresh, bc = qdc.eval_seed(r["seed"]), final_reset_seed(r["seed"]), bc_rule(r["env"])
        q_term = preset.get("eta", -1.0) != 0 and preset.get("critic") is not False
        plan = [(bc, r["eval_episodes"], own), (bc, episodes, fresh)] * q_term + [
            (x, r["eval_episodes"], own) for x in rules
        ]
        build = run_build(root, grid, r)
        for rule, n, seed in plan:
            if (r["name"], seed, n, rule) in have:
                continue
            ev = eval_only(ckpt, n, seed, rule.split())
            add_row(
                path,
                RULE_FIELDS,
                eval_row(
                    grid,
                    r,
                    ev,
                    n,
                    seed,
                    rule=rule,
                    critic_share=ev["chosen"]["critic"],
                    build=build,
                ),
                key,
            )
            have.add((r["name"], seed, n, rule))
            print(
                f"{r['name']} by {rule}, {n} episodes from seed {seed}: score {ev.get('score', float('nan')):.1f}",
                flush=True,
            )


# a claim that sets each method at its own runs' last step (a budget claim: qdc at 20k against dc
# at 100k), not both at their last common evaluation
OWN_STEPS = "each at its own last step"


# The paper's claims that grids A and B test: (grid, env, method a, relation, method b, the paper's numbers).
CLAIMS = (
    [
        (
            "A",
            "maze2d-umaze",
            "qdc",
            ">",
            "dc",
            "stitching: the Q term lifts the DC actor on Maze2D (Table 2, mean ± s.d. of 3 seeds: QDC 160.8 ± 9.1, "
            "DT 31.0 ± 21.3; DC not reported there)",
        ),
        (
            "A",
            "maze2d-umaze",
            "qdc",
            ">",
            "qt",
            "the convolution beats attention under the Q term (Table 2: QDC 160.8, QT 105.4)",
        ),
        (
            "A",
            "maze2d-umaze",
            "qdc",
            ">",
            "dc-select",
            "the Q term, not only the critic's choice of R̂, does the stitching "
            "(no number in the paper; its method section claims it)",
        ),
        (
            "A",
            "maze2d-umaze",
            "qdc-eta1",
            ">",
            "dc-select",
            "not the paper's claim, its η sweep: QDC with η = 1 (QT's table "
            "gives 5) beats the same actor trained without the Q term",
        ),
        (
            "B",
            "hopper-medium-replay",
            "qdc",
            "≈",
            "dc",
            "locomotion with terminals: QDC ≈ DC (Table 1: QDC 99.6 ± 0.6, DC 94.2)",
        ),
    ]
    + [
        row
        for maze, dt, qt, qdc in (
            ("medium", "8.2", "172.0", "172.8"),
            ("large", "2.3", "240.1", "238.5"),
        )
        for row in (
            (
                "M",
                f"maze2d-{maze}",
                "qdc",
                ">",
                "dc",
                f"stitching where behaviour cloning fails: QDC far above DC's sequence model "
                f"(Table 2, maze2d-{maze}: QDC {qdc}, DT {dt}; DC not reported there); dc as DC's repository trains it",
            ),
            (
                "M",
                f"maze2d-{maze}",
                "qdc",
                ">",
                "bc",
                f"the Q term itself: QDC above the same actor and recipe without the critic "
                f"(maze2d-{maze})",
            ),
        )
        + (
            (
                (
                    "M",
                    f"maze2d-{maze}",
                    "qdc",
                    ">",
                    "dc-100k",
                    f"the same at DC's own budget: QDC at 20k steps above DC as its repository "
                    f"trains it for 100k (maze2d-{maze})",
                    OWN_STEPS,
                ),
            )
            if maze == "medium"
            else ()
        )
        + (
            (
                "M-alone",
                f"maze2d-{maze}",
                "qdc by bc's rule",
                ">",
                "bc",
                f"the Q term in training, not the critic's choice at "
                f"inference: QDC's actor acting by bc's rule (one target, no critic) above bc (maze2d-{maze}; no number in the "
                f"paper)",
                "M",
            ),
            (
                "M",
                f"maze2d-{maze}",
                "qdc",
                ">",
                "qt",
                f"the convolution beats attention under the Q term (Table 2, maze2d-{maze}: "
                f"QDC {qdc}, QT {qt})",
            ),
        )
        # the peer's DT runs on maze2d-medium only (scripts/peers.py PLAN): about 6 core-hours a run here
        + (
            (
                (
                    "M",
                    f"maze2d-{maze}",
                    "qdc",
                    ">",
                    "d3rlpy-dt",
                    f"QDC above a peer's Decision Transformer, d3rlpy's own code "
                    f"and defaults (Table 2, maze2d-{maze}: DT {dt})",
                    "peers",
                ),
                (
                    "M",
                    f"maze2d-{maze}",
                    "qdc",
                    ">",
                    "d3rlpy-dt-repro",
                    "the same, with d3rlpy's DT as its reproduction script trains it",
                    "peers",
                ),
            )
            if maze == "medium"
            else ()
        )
    ]
    # grid G, Table 1's Gym half at this CPU's budget (its DC column: DC's own code)
    + [
        row
        for env, rel, qdc, dc in (
            ("walker2d-medium-replay", ">", "99.4", "76.6"),
            ("hopper-medium", "≈", "92.8", "92.5"),
            ("halfcheetah-medium", ">", "47.4", "43"),
        )
        for row in (
            (
                "G",
                env,
                "qdc",
                rel,
                "dc",
                f"QDC {'≈' if rel == '≈' else 'above'} DC as DC's repository trains it "
                f"(Table 1, {env}: QDC {qdc}, DC {dc})",
            ),
            (
                "G",
                env,
                "qdc",
                ">",
                "bc",
                f"the Q term itself: QDC above the same actor and recipe without the critic "
                f"({env}; no number in the paper)",
            ),
        )
    ]
    + [
        (
            "B",
            "hopper-medium-replay",
            "qdc",
            ">",
            "d3rlpy-dt-repro",
            "QDC above a peer's Decision Transformer, d3rlpy's DT as "
            "its reproduction script trains it (Table 1, hopper-medium-replay: QDC 99.6 ± 0.6, DT 82.7)",
            "peers",
        )
    ]
)


def scores_at(rows, env, label, step=None):
    """({seed: score} at `step`, that step). step None: the last step that two seeds have reached
    (one, if there is one seed), so a seed just started does not pull finished ones back to its 2k."""
    by_seed = defaultdict(dict)
    for o in rows:
        if o["env"] == env and o["label"] == label:
            by_seed[int(o["seed"])][int(o["step"])] = float(o["score"])
    if not by_seed:
        return {}, 0
    if step is None:
        reach = sorted((max(v) for v in by_seed.values()), reverse=True)
        step = reach[min(2, len(reach)) - 1]
    return {seed: v[step] for seed, v in by_seed.items() if step in v}, step


def mean_se(v):
    """Mean and standard error of the mean (nan for a single value)."""
    m = sum(v) / len(v)
    return m, (
        math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1) / len(v))
        if len(v) > 1
        else float("nan")
    )


# The verdicts' test, stated over their tables.
ALPHA = 0.05
RULE = (
    "Each verdict is Welch's t-test (unequal variances) of the two methods' scores over seeds, "
    'two or more a side, at 5 %, two-sided: a claim "a > b" holds when the difference of the '
    "means is significant and positive, goes the other way when it is significant and negative, "
    'and is not shown at this budget otherwise; "a ≈ b" does not hold when the test finds a '
    "difference, and is only not rejected when it finds none (which does not show that there is "
    "none: with so few seeds only a large gap can be found). ± is the standard error over seeds; t, its "
    "Welch–Satterthwaite degrees of freedom (df) and p are the test's. An earlier rule took a "
    "difference beyond twice its standard error as shown; a verdict where the two disagree says so. "
    "The K row (Fig. 2) asks instead whether the score depends on K: a one-way ANOVA of each "
    "method's scores over its K values, at 5 %, where QT's dependence is a finding and QDC's "
    "stability, like a tie, only an effect not found. On rebuilt Gym data each row also gives the "
    "calibration of its dataset (results/calibration.csv)."
)


def welch(a, b):
    """Welch's t-test of mean(a) − mean(b), two-sided (scipy.stats.ttest_ind, equal_var=False):
    (t, df, p). t = (m_a − m_b) / sqrt(v_a/n_a + v_b/n_b), v the sample variances (over n − 1);
    df = (v_a/n_a + v_b/n_b)² / ((v_a/n_a)² / (n_a − 1) + (v_b/n_b)² / (n_b − 1)), Welch and
    Satterthwaite's. None when neither side has any spread (t is not defined)."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"welch: {len(a)} and {len(b)} values; the test needs two or more a side")
    if len(set(a)) == 1 and len(set(b)) == 1:
        return None
    import warnings

    from scipy import stats

    with warnings.catch_warnings():  # scipy warns of precision loss if a side has no spread
        warnings.simplefilter("ignore", RuntimeWarning)
        r = stats.ttest_ind(a, b, equal_var=False)
    return float(r.statistic), float(r.df), float(r.pvalue)


def verdict_text(rel, d, ed, na, nb, test):
    """The verdict of a finished comparison of na seeds against nb: `rel` the claim's relation
    (">" or "≈"), d ± ed the difference of the means and its standard error, `test` welch's
    (t, df, p) or None. Where the earlier rule (|d| > 2·ed) and the test disagree, it says so."""
    if min(na, nb) < 2:
        return "too few seeds for the test (one seed): no verdict"
    if test is None:
        return "no spread over seeds: no test, no verdict"
    p = test[2]
    beyond = abs(d) > 2 * ed
    if rel == "≈":
        # a test of difference cannot show a tie: finding none leaves the claim standing, no more
        if p < ALPHA:
            return "does not hold at this budget"
        if beyond:
            return "not rejected at this budget (the test finds no difference; beyond 2 s.e.)"
        return "not rejected at this budget (the test finds no difference)"
    if p < ALPHA:
        return "holds" if d > 0 else "goes the other way"
    if beyond:
        old = "holds" if d > 0 else "goes the other way"
        return f"not shown at this budget (it {old} by the earlier rule, 2 s.e., not by the test)"
    return "not shown at this budget"


def welch_cell(test):
    """Welch's t, df and p for the table; empty where there is no test."""
    if test is None:
        return ""
    t, df, p = test
    return f"t = {t:.2f}, df {df:.1f}, " + ("p < 0.001" if p < 0.001 else f"p = {p:.3f}")


def on_final_states(rows):
    """-final.csv rows in two lists: those whose episode 0 started from final_reset_seed(seed)
    (their eval_seed), and those that started elsewhere (an earlier rule's), which verdicts pairs
    with none."""
    same, elsewhere = [], []
    for o in rows:
        if int(o["eval_seed"]) == final_reset_seed(int(o["seed"])):
            same.append(o)
        else:
            elsewhere.append(o)
    return same, elsewhere


def alone_rows(grid, final_evals=False):
    """results/<grid>-alone.csv's evaluations by bc's rule, as verdicts reads rows: labelled "<label> by
    bc's rule", with the run's batch size and length from results/<grid>.csv; those from the run's own
    start states, or with final_evals those from `final`'s."""
    path, runs_path = (os.path.join(RESULTS, f"{grid}{x}.csv") for x in ("-alone", ""))
    if not os.path.isfile(path) or not os.path.isfile(runs_path):
        return []
    of = {o["run"]: o for o in csv.DictReader(open(runs_path))}
    return [
        dict(
            o,
            label=f"{o['label']} by bc's rule",
            batch_size=of[o["run"]]["batch_size"],
            steps=of[o["run"]]["steps"],
        )
        for o in csv.DictReader(open(path))
        if o["rule"] == bc_rule(o["env"])
        and o["run"] in of
        and (int(o["eval_seed"]) >= FINAL_SEED) == final_evals
    ]


def calibration_note(env, build=""):
    """'; data: <the calibration's verdict> (...)' for a dataset in results/calibration.csv with a
    measured row of d3rlpy's DT, '' for any other: the gap beside each verdict on rebuilt data.
    Where the peers' rows of `env` name two builds, the calibration has a row per build
    (ENV@BUILD, ENV@? for rows that record none), and the verdict's rows take the one of their
    own build (`build`, '' for none recorded), which the note names."""
    path = os.path.join(RESULTS, "calibration.csv")
    if not os.path.isfile(path):
        return ""
    split = f"{env}@{build or '?'}"
    for r in csv.DictReader(open(path)):
        if r["label"] == "d3rlpy-dt-repro" and r["dataset"] in (env, split) and r["rebuilt"]:
            step = int(r["step"]) // 1000
            where = ""
            if r["dataset"] == split:
                where = f" on build {build}" if build else " on rows that record no build"
            return (
                f"; data: {r['verdict']} (d3rlpy's DT at {step}k{where}: "
                f"{float(r['rebuilt']):.1f} here, {float(r['anchor']):.1f} on D4RL's file, "
                f"{float(r['difference']):+.1f})"
            )
    return ""


# Fig. 2's claim, tested by grid K: (grid, env, method that stays stable, method that varies)
K_CLAIM = ("K", "walker2d-medium-replay", "qdc", "qt")


def k_scores(rows, env, method):
    """{K: {seed: score}} of `method`'s runs labelled METHOD-K<n> on env, each K at the last step
    its seeds reached (scores_at), and {K: the runs' planned steps, the step read}."""
    scores, steps = {}, {}
    for label in dict.fromkeys(o["label"] for o in rows if o["env"] == env):
        if label.startswith(f"{method}-K") and label[len(method) + 2 :].isdigit():
            k = int(label[len(method) + 2 :])
            scores[k], step = scores_at(rows, env, label)
            steps[k] = (runs_length(rows, env, label), step)
    return dict(sorted(scores.items())), steps


def k_verdict(rows):
    """The verdict table's row for Fig. 2: each method's mean score at each K; the range of those
    means over the K that both methods ran; one-way ANOVA of the scores on K for each method
    (scipy.stats.f_oneway), where every K has two or more seeds. "QDC stays stable across K; QT
    varies more" holds for QT when its scores show an effect of K at 5 %, and QDC's stability is
    only not rejected when its scores show none (no effect found does not show that there is
    none), so the verdict says the two halves apart."""
    grid, env, stable, varies = K_CLAIM
    claim = (
        "QDC stays stable across K; QT varies more (Fig. 2, walker2d-medium-replay, K from 10 to "
        "80: a picture, no numbers)"
    )
    by = {m: k_scores(rows, env, m) for m in (stable, varies)}
    if any(len(by[m][0]) < 2 for m in by):
        short = [m for m in by if len(by[m][0]) < 2]
        return (
            f"| {claim} | grid {grid}: {', '.join(short)} at fewer than two K | | | not measured |"
        )
    running = [
        f"{m} at K {k}" for m in by for k, (planned, step) in by[m][1].items() if step < planned
    ]
    means = {m: {k: sum(v.values()) / len(v) for k, v in by[m][0].items()} for m in by}
    shared = sorted(set(means[stable]) & set(means[varies]))
    cells = []
    for m in by:
        fewest = min(len(v) for v in by[m][0].values())
        most = max(len(v) for v in by[m][0].values())
        seeds = f"{fewest}" if fewest == most else f"{fewest} to {most}"
        at = ", ".join(f"K {k} {x:.1f}" for k, x in means[m].items())
        cells.append(f"{m} ({seeds} seed{'s' if most > 1 else ''} at each K): {at}")
    spread = {m: max(means[m][k] for k in shared) - min(means[m][k] for k in shared) for m in by}
    span = f"K {shared[0]} to {shared[-1]}"
    diff = f"range of the means over {span}: {stable} {spread[stable]:.1f}, {varies} {spread[varies]:.1f}"
    measured = f"{env}: " + "; ".join(cells) + calibration_note(env)
    if running:
        verdict = f"running ({', '.join(running)}): no verdict before the runs' last step"
        return f"| {claim} | {measured} | {diff} | | {verdict} |"
    if any(len(v) < 2 for m in by for v in by[m][0].values()):
        return f"| {claim} | {measured} | {diff} | | one seed at some K: no test, no verdict |"
    from scipy import stats

    p = {}
    tests = []
    for m in by:
        r = stats.f_oneway(*[list(v.values()) for v in by[m][0].values()])
        p[m] = float(r.pvalue)
        shown = "p < 0.001" if p[m] < 0.001 else f"p = {p[m]:.3f}"
        tests.append(f"{m}: F = {float(r.statistic):.2f}, {shown}")
    if p[stable] >= ALPHA and p[varies] < ALPHA:
        # only QT's half is a finding; QDC's stability is an effect not found
        verdict = f"holds for {varies} (its scores depend on K); for {stable} no effect of K found"
    elif p[stable] < ALPHA and p[varies] >= ALPHA:
        verdict = "goes the other way"
    else:
        verdict = "not shown at this budget"
    return (
        f"| {claim} | {measured} | {diff} | one-way ANOVA over K, {'; '.join(tests)} | {verdict} |"
    )


def runs_length(rows, env, label):
    """The `steps` its runs were planned for (0 when no row gives it)."""
    planned = [
        int(o["steps"]) for o in rows if o["env"] == env and o["label"] == label and o.get("steps")
    ]
    return max(planned, default=0)


def verdicts(final_evals=False):
    """The README's table: for each claim, both methods' scores at their last common evaluation
    (of the seeds that reach it: scores_at), mean ± s.e. over seeds, Welch's test of the difference
    and the verdict by it (RULE, printed over the table; verdict_text). No verdict before the runs'
    last step (their `steps` column). final_evals: from results/<grid>-final.csv (`final`) instead
    of the runs' own evaluations, and of those only the rows whose episodes started from
    final_reset_seed (on_final_states): rows from other start states are set beside no others."""
    print(RULE + "\n")
    print("| claim (paper) | measured here | difference | Welch's test | verdict |")
    print("|---|---|---|---|---|")
    for grid, env, a, rel, b, paper, *other in CLAIMS:  # other: the grid of b's rows, when not a's
        own = OWN_STEPS in other  # each method at its own last step, not at their last common one
        other = [g for g in other if g != OWN_STEPS]

        def read(g):
            return (
                alone_rows(g[: -len("-alone")], final_evals)
                if g.endswith("-alone")
                else list(csv.DictReader(open(p)))
                if os.path.isfile(
                    p := os.path.join(RESULTS, f"{g}-final.csv" if final_evals else f"{g}.csv")
                )
                else []
            )

        rows = read(grid) + (read(other[0]) if other else [])
        elsewhere = []
        if final_evals:
            rows, elsewhere = on_final_states(rows)
        apart = {}  # label: the seeds whose `final` started elsewhere
        for m in (a, b):
            seeds = {int(o["seed"]) for o in elsewhere if o["env"] == env and o["label"] == m}
            if seeds:
                apart[m] = sorted(seeds)
        builds = {o.get("build") or "" for o in rows if o["env"] == env and o["label"] in (a, b)}
        if len(builds) > 1:  # no verdict sets rows of two builds of the data side by side
            named = ", ".join(sorted(x or "not recorded" for x in builds))
            print(f"| {paper} | {env}: {a} and {b} ran on builds {named} | | | not measured |")
            continue
        (sa, step_a), (sb, step_b) = scores_at(rows, env, a), scores_at(rows, env, b)
        if not sa or not sb:
            missing = a if not sa else b
            what = "no finished run re-evaluated (`final`)" if final_evals else "not run yet"
            if missing in apart:
                seeds = ", ".join(str(s) for s in apart[missing])
                beside = b if missing == a else a
                what = (
                    f"its `final` rows (seeds {seeds}) started from other start states than "
                    f"{beside}'s (an earlier rule), so they are set beside none"
                )
            where = other[0] if other and missing == b else f"grid {grid}"
            print(f"| {paper} | {where}: {missing}: {what} | | | not measured |")
            continue
        reached = {a: step_a, b: step_b}
        step = min(step_a, step_b)
        # the runs' own length: no verdict from a grid still running
        planned = max(runs_length(rows, env, a), runs_length(rows, env, b))
        if step < planned:  # running: the furthest evaluation both have, on any seeds
            step = max(
                step,
                min(
                    max(int(o["step"]) for o in rows if o["env"] == env and o["label"] == m)
                    for m in (a, b)
                ),
            )
        at = {a: step, b: step}
        if own:  # each at its own runs' length once both have reached it, else at its furthest
            ends = {m: runs_length(rows, env, m) for m in (a, b)}
            at = ends if all(reached[m] >= ends[m] for m in (a, b)) else reached
            step = planned if at == ends else min(reached.values())
        sa, sb = scores_at(rows, env, a, at[a])[0], scores_at(rows, env, b, at[b])[0]
        (ma, ea), (mb, eb) = mean_se(list(sa.values())), mean_se(list(sb.values()))
        d, ed = ma - mb, math.sqrt(ea**2 + eb**2)
        test = None
        if min(len(sa), len(sb)) > 1 and step >= planned:
            test = welch(list(sa.values()), list(sb.values()))
        if step < planned:
            verdict = f"running: no verdict before {planned // 1000}k"
        else:
            verdict = verdict_text(rel, d, ed, len(sa), len(sb), test)
        o = next(o for o in rows if o["env"] == env and o["label"] == a)

        def pm(m, e, n):
            return f"{m:.1f} ({n} seed)" if n == 1 else f"{m:.1f} ± {e:.1f} ({n} seeds)"

        how = (
            f"{step // 1000}k steps, final checkpoints, {o['episodes']} episodes each on seeds no other seed shares"
            if final_evals
            else f"{step // 1000}k steps of batch {o['batch_size']}"
        )
        if own:
            how = f"{a} at {at[a] // 1000}k steps, {b} at {at[b] // 1000}k, batch {o['batch_size']}"
        left = "; ".join(
            f"{m} seed {', '.join(str(s) for s in seeds)} started elsewhere, left out"
            for m, seeds in apart.items()
        )
        measured = f"{a} {pm(ma, ea, len(sa))}, {b} {pm(mb, eb, len(sb))}"
        if left:
            measured += f" ({left})"
        measured += calibration_note(env, o.get("build", ""))
        diff = f"{d:+.1f}" if math.isnan(ed) else f"{d:+.1f} ± {ed:.1f}"
        print(
            f"| {paper} | {env} ({o['origin']} data), {how}: {measured} | {diff} | "
            f"{welch_cell(test)} | {verdict} |"
        )
    k_path = os.path.join(RESULTS, f"{K_CLAIM[0]}{'-final' if final_evals else ''}.csv")
    print(k_verdict(list(csv.DictReader(open(k_path))) if os.path.isfile(k_path) else []))


class Recorder:
    """An env that keeps every observation it returns (reset's, then each step's)."""

    def __init__(self, env):
        self.env, self.seen = env, []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.seen.append(obs.copy())
        return obs, info

    def step(self, action):
        obs, *rest = self.env.step(action)
        self.seen.append(obs.copy())
        return (obs, *rest)

    def close(self):
        self.env.close()


def paths_file(grid, env, seed):
    """results/<grid>-paths-<env>.jsonl for seed 0 (the README's pictures), -s<seed>.jsonl for another
    seed; report.py draws each beside it (same name, .svg and .png)."""
    return os.path.join(RESULTS, f"{grid}-paths-{env}{f'-s{seed}' if seed else ''}.jsonl")


def write_paths(path, panels):
    """A paths file, atomically: a JSON line per evaluation episode, its panel's fields (grid, env,
    label, seed, step, score, success_rate, origin), its index and its xy ([[x, y]] in PointMaze's
    frame, to 0.001). panels: [(fields, [xy [T, 2]])]."""
    lines = []
    for head, episodes in panels:
        for i, xy in enumerate(episodes):
            points = [[round(float(x), 3), round(float(y), 3)] for x, y in xy]
            lines.append(json.dumps(dict(head, episode=i, xy=points)))
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(tmp, path)


def paths(root, grid, entries, labels=("qdc", "dc"), seed=0):
    """results/<grid>-paths-<maze>.jsonl (-s<seed>.jsonl for a seed other than 0): the evaluation paths of
    `labels`' last checkpoints at `seed`, on the run's own evaluation start states, for each Maze2D
    dataset of the grid; `python scripts/report.py figures` draws them on the maze."""
    import torch

    sys.path.insert(0, REPO)
    sys.path.insert(0, os.path.join(REPO, "scripts"))
    import durable
    import numpy as np

    import qdc

    torch.set_num_threads(1)
    for env in sorted({r["env"] for r in entries if r["env"].startswith("maze2d")}):
        panels = []
        for label in labels:
            r = next(
                (
                    r
                    for r in entries
                    if r["env"] == env and r["label"] == label and r["seed"] == seed
                ),
                None,
            )
            ckpt_path = r and os.path.join(run_dir(root, grid, r), "checkpoint.pt")
            if not r or not os.path.isfile(ckpt_path):
                print(f"{env} {label} seed {seed}: no checkpoint here; its panel is left out")
                continue
            ckpt, agent, source, stats = durable.load_agent(ckpt_path, "cpu")
            envs = []

            def recorded():  # each env's observations, the reset's first (what rollout feeds the actor)
                envs.append(Recorder(source.make_env()))
                return envs[-1]

            out = qdc.rollout(agent, recorded, stats, r["eval_episodes"], qdc.eval_seed(seed))
            ev = qdc.score(out, source, agent.cfg.targets)
            reach = ev.get("success_rate")
            head = dict(
                grid=grid,
                env=env,
                label=label,
                seed=seed,
                step=int(ckpt["step"]),
                score=float(ev.get("score", float("nan"))),
                success_rate=None if reach is None else float(reach),
                origin=source.origin,
            )
            panels.append((head, [np.stack(e.seen)[:, :2] for e in envs]))
        if panels:
            target = paths_file(grid, env, seed)
            write_paths(target, panels)
            names = ", ".join(h["label"] for h, _ in panels)
            print(f"{target}: {names}; python scripts/report.py figures draws it")


def holds(text, fragments) -> bool:
    """Whether `text` holds one of the comma-separated `fragments`."""
    return any(k in text for k in fragments.split(",") if k)


def select(entries, only="", skip=""):
    """The entries whose names hold a fragment of `only` (all if empty) and none of `skip`."""
    return [
        r for r in entries if (not only or holds(r["name"], only)) and not holds(r["name"], skip)
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "action",
        choices=(
            "run",
            "status",
            "collect",
            "list",
            "verdicts",
            "final",
            "paths",
            "cross",
            "alone",
        ),
    )
    ap.add_argument("grid", choices=sorted(GRIDS), nargs="?", default="A")
    ap.add_argument(
        "--root", default=os.path.expanduser("~/qdc-runs"), help="where run folders live"
    )
    ap.add_argument(
        "-j",
        type=int,
        default=os.cpu_count() or 1,
        help="run: the CPUs of the local Ray, one run each (a cluster's own decide); "
        "status: runs at once, for the ETA",
    )
    ap.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        metavar="F",
        help="run: the share of a GPU each run takes (0.125: eight runs a GPU; Ray counts in "
        "units of 0.0001, so 1/6 is 0.1666); 0: CPU runs",
    )
    ap.add_argument(
        "--address",
        default="",
        help="run: join the Ray cluster there (default $RAY_ADDRESS, else start a local Ray); "
        "--root must then be storage every node sees",
    )
    ap.add_argument(
        "--retries", type=int, default=3, help="run: times a run whose worker died is retried"
    )
    ap.add_argument("--only", default="", help="comma-separated run-name fragments to keep")
    ap.add_argument(
        "--skip", default="", help="comma-separated run-name fragments to leave out (after --only)"
    )
    ap.add_argument(
        "--episodes", type=int, default=50, help="final, alone: episodes per checkpoint"
    )
    ap.add_argument("--final", action="store_true", help="verdicts: from results/<grid>-final.csv")
    ap.add_argument(
        "--seed", type=int, default=0, help="paths: the training seed whose checkpoints to draw"
    )
    ap.add_argument(
        "--rule",
        action="append",
        default=[],
        help="alone: more --eval-only options to act by, from "
        "each selected run's own start states (repeatable), e.g. --rule='--n-candidates 7 --critic-rtg'",
    )
    a = ap.parse_args(argv)
    entries = select(GRIDS[a.grid], a.only, a.skip)
    if a.action == "verdicts":  # from results/*.csv: the README's "Does it reproduce?" table
        verdicts(a.final)
    elif a.action == "paths":
        paths(a.root, a.grid, entries, seed=a.seed)
    elif a.action == "cross":
        cross(a.root, a.grid, entries)
    elif a.action == "alone":
        alone(a.root, a.grid, entries, a.episodes, a.rule)
    elif a.action == "final":
        final(a.root, a.grid, entries, a.episodes)
    elif a.action == "list":
        for r in entries:
            print(
                " ".join(command(a.root, a.grid, r)[1:])
                if state(a.root, a.grid, r)[0] != "new"
                else r["name"]
            )
    elif a.action == "status":
        status(a.root, a.grid, entries, jobs=a.j)
    elif a.action == "collect":
        collect(a.root, a.grid, entries)
    else:
        try:
            finished = run(a.root, a.grid, entries, a.gpus_per_run, a.address, a.j, a.retries)
        except ValueError as e:
            sys.exit(f"error: {e}")
        if not finished:
            sys.exit(130)  # stopped by a signal: a chain `run B && run A` stops here too


if __name__ == "__main__":
    main()
