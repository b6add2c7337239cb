"""The tables of the READMEs, generated: from results/*.csv, and from the datasets built on disk.

    python scripts/report.py                 # rewrite the result blocks of README.md and results/README.md
                                             # and draw the figures (below)
    python scripts/report.py figures         # only the figures: SVG and PNG, drawn by matplotlib
    python scripts/report.py --check         # exit 1 where a block or figure is out of date (writes nothing)
    python scripts/report.py data [FILE ...] # data/README.md's tables, from built data/*.hdf5 files
    python scripts/report.py show "scores A" # print one block

A block is the text between a line `<!-- generated: NAME -->` and the next `<!-- end generated -->`;
NAME says what goes there (BLOCKS below), e.g. `scores A` (grid A's scores at its last step) or
`curve A seed=0 labels=qdc,dc-select` (scores against steps). Text outside the blocks is never touched.
The data tables read the hdf5 files themselves; a dataset whose file is not on disk keeps the row
an earlier build wrote, or says it has not been built. data/README.md's policies block reads only
data/policies/*/chosen.json, so the default action (and --check) redraws it too.

The figures (`figures` below): each grid's score against steps (results/<grid>.svg and .png, from
results/<grid>.csv), its score against context length K where a line has runs at several K
(results/<grid>-K), the Maze2D evaluation paths that `experiments.py paths` wrote
(results/<grid>-paths-<maze>.jsonl, drawn beside it), and the SAC runs behind the locomotion
datasets (data/behaviour_curves, from its .csv). One input gives the same bytes, so drawing again
changes no file that git holds unless its input changed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob
import io
import json
import math
import os
import re
import sys
import time
from collections import defaultdict

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, REPO)
import experiments as ex  # noqa: E402

DOCS = [os.path.join(REPO, "README.md"), os.path.join(REPO, "results", "README.md")]
DATA_DOC = os.path.join(REPO, "data", "README.md")
BLOCK = re.compile(
    r"^(<!-- generated: ([^\n]+?) -->\n)(.*?)^(<!-- end generated -->)$", re.S | re.M
)
# Grids run before grid M named today's bc preset "dc" (QDC's recipe without the critic, one target).
OLD_DC = ("A", "A-final", "A-b256", "A-b256-final", "B", "B-final", "B-probe", "qt-code")


def read_csv(grid):
    path = os.path.join(ex.RESULTS, f"{grid}.csv")
    return list(csv.DictReader(open(path))) if os.path.isfile(path) else []


# A grid's CSVs (results/<grid>.csv, -final, -cross, -alone) hold rows of the same runs, so rows_of
# sets their datasets' builds apart alike; APART holds its notes, which render prints under a block.
SIBLINGS = ("", "-final", "-cross", "-alone")
APART = {}


def one_row_per_evaluation(rows, where):
    """`rows` with each evaluation once. A run trained to two lengths (peers.py's grid run of 20k
    steps and a 100k calibration run of the same name, say) has two rows at each step both
    evaluated: its training does not depend on --steps, so they must agree to the last digit, and
    the first is kept; two that differ stop the report, naming them. Rows of one run and step at
    the same length (M-alone's conditions) are not the same evaluation and stay."""
    first, out = {}, []
    for o in rows:
        key = (o.get("run"), o.get("step"), o.get("episodes"))
        if not o.get("steps") or key[0] is None or key[1] is None:
            out.append(o)
            continue
        seen = first.setdefault(key, o)
        if seen is o or seen["steps"] == o["steps"]:
            out.append(o)
        elif seen["score"] != o["score"]:
            raise SystemExit(
                f"{where}: {o['run']} at step {o['step']} scores {seen['score']} in its "
                f"{seen['steps']}-step run and {o['score']} in its {o['steps']}-step run; one "
                f"training gives both, so one of them is not this run's: give it a run name of its own"
            )
    return out


def rows_of(grid):
    """results/<grid>.csv's rows, each evaluation once (one_row_per_evaluation). Where the rows of
    one dataset in its grid's CSVs name two or more builds (a build not recorded counting as one),
    each such row's env reads ENV@BUILD (ENV@? for none recorded), so no table, curve or figure
    averages rows of two builds; APART notes it."""
    rows = one_row_per_evaluation(read_csv(grid), f"results/{grid}.csv")
    base = re.sub(r"-(final|cross|alone)$", "", grid)
    builds = defaultdict(lambda: defaultdict(int))
    for o in (o for tail in SIBLINGS for o in read_csv(base + tail)):
        if o.get("env"):
            builds[o["env"]][o.get("build") or "?"] += 1
    apart = {o["env"] for o in rows if len(builds.get(o.get("env"), ())) > 1}
    for o in rows:
        if o.get("env") in apart:
            o["env"] = f"{o['env']}@{o.get('build') or '?'}"
    for env in sorted(apart):
        counts = ", ".join(f"{n} of {env}@{b}" for b, n in sorted(builds[env].items()))
        unknown = "; @? records no build" if "?" in builds[env] else ""
        APART[(base, env)] = (
            f"The rows of {env} in results/{base}*.csv name {len(builds[env])} builds of its data "
            f"({counts}{unknown}): each is shown as a dataset of its own, none averaged with another."
        )
    return rows


def shown(grid, label):
    return 'bc ("dc")' if label == "dc" and grid in OLD_DC else label


def fmt(v, digits=1):
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def pm(values):
    m, se = ex.mean_se(values)
    return fmt(m) if math.isnan(se) else f"{m:.1f} ± {se:.1f}"


ORDER = ("qdc", "qt", "dc", "bc", "dc-select")


def rank(label):
    """Index in ORDER of the method that `label` is, or is a variant of (the longest match: dc-select, not dc)."""
    hits = [m for m in ORDER if label == m or label.startswith(m + "-")]
    return ORDER.index(max(hits, key=len)) if hits else len(ORDER)


def labels_in(rows):
    """The labels of `rows`: the methods in ORDER, each followed by its variants (qdc-eta1, ...)."""
    seen = list(dict.fromkeys(o["label"] for o in rows))
    return sorted(seen, key=lambda name: (rank(name), name not in ORDER, seen.index(name)))


# ---- blocks from results/*.csv -------------------------------------------------------------------
def verdicts(final=False):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        ex.verdicts(final)
    return out.getvalue().rstrip("\n") + (
        "\n\nIn grids A and B, `dc` is today's `bc` preset (QDC's recipe without the critic, one target); "
        "from grid M on, `dc` is DC as its authors' repository trains it."
    )


def scores(grid):
    """Each label's score at its last step: per seed, and mean ± s.e. over seeds."""
    rows = rows_of(grid)
    if not rows:
        return f"results/{grid}.csv does not exist yet."
    final = "episodes" in rows[0]
    out = [
        f"| run | data | step | {'episodes' if final else 'batch'} | score per seed | mean ± s.e. |",
        "|---|---|---|---|---|---|",
    ]
    for env in dict.fromkeys(o["env"] for o in rows):
        for label in labels_in([o for o in rows if o["env"] == env]):
            by, step = ex.scores_at(rows, env, label)
            o = next(o for o in rows if o["env"] == env and o["label"] == label)
            seeds = ", ".join(f"{by[s]:.1f} (s{s})" for s in sorted(by))
            how = o["episodes"] if final else o.get("batch_size") or "?"
            out.append(
                f"| {shown(grid, label)} | {env} ({o.get('origin') or '?'}) | {step} | {how} | {seeds} | "
                f"{pm(list(by.values()))} |"
            )
    return "\n".join(out)


def peers():
    """results/peers.csv: each d3rlpy algorithm and dataset, by its defaults and by its reproduction script's
    settings (labels ending -repro) side by side, each at its last step that two seeds reached (scores_at);
    – where no data has a run of it."""
    rows = rows_of("peers")
    if not rows:
        return "results/peers.csv does not exist yet."

    def cell(env, label):
        by, step = ex.scores_at(rows, env, label)
        if not by:  # no run of it on any data: an algorithm with no reproduction script (bc)
            return "not run yet" if any(o["label"] == label for o in rows) else "–"
        return (
            ", ".join(f"{by[s]:.1f} (s{s})" for s in sorted(by))
            + f" at {step // 1000}k"
            + (f"; {pm(list(by.values()))}" if len(by) > 1 else "")
        )

    out = [
        "| algorithm | data | d3rlpy's defaults | its reproduction script's settings |",
        "|---|---|---|---|",
    ]
    for env in dict.fromkeys(o["env"] for o in rows):
        here = [o for o in rows if o["env"] == env]
        for base in sorted(dict.fromkeys(o["label"].removesuffix("-repro") for o in here)):
            origin = next(o["origin"] for o in here if o["label"].removesuffix("-repro") == base)
            out.append(
                f"| {base} | {env} ({origin}) | {cell(env, base)} | {cell(env, base + '-repro')} |"
            )
    return "\n".join(out)


def curve(grid, seed=None, labels=None, by_seed=False, skip="", only=""):
    """Score against steps: the mean over seeds (with the number of seeds where fewer than all), one
    seed's scores (`seed`), or a row for each seed (`by_seed`); labels holding a `skip` fragment
    (comma-separated) left out with their steps, and with `only`, all labels but those holding one."""
    rows = [
        o
        for o in rows_of(grid)
        if (seed is None or int(o["seed"]) == int(seed))
        and not ex.holds(o["label"], skip)
        and (not only or ex.holds(o["label"], only))
    ]
    if not rows:
        return (
            f"results/{grid}.csv has no rows"
            + (f" at seed {seed}" if seed is not None else "")
            + (f" of labels holding {only}" if only else "")
            + " yet."
        )
    steps = sorted({int(o["step"]) for o in rows})
    head = f"seed {seed}" if seed is not None else "run, seed" if by_seed else "mean over seeds"
    out = [
        f"| {head} | " + " | ".join(f"{s / 1000:g}k" for s in steps) + " |",
        "|---" * (len(steps) + 1) + "|",
    ]
    many_envs = len({o["env"] for o in rows}) > 1
    for env in dict.fromkeys(o["env"] for o in rows):
        envrows = [o for o in rows if o["env"] == env]
        for label in labels or labels_in(envrows):
            mine = [o for o in envrows if o["label"] == label]
            groups = (
                [
                    (f" s{s}", [o for o in mine if int(o["seed"]) == s])
                    for s in sorted({int(o["seed"]) for o in mine})
                ]
                if by_seed
                else [("", mine)]
            )
            for tag, group in groups:
                at = defaultdict(list)
                for o in group:
                    at[int(o["step"])].append(float(o["score"]))
                if not at:
                    continue
                n = max(len(v) for v in at.values())
                cells = [
                    ""
                    if s not in at
                    else fmt(sum(at[s]) / len(at[s]))
                    + (f" ({len(at[s])})" if len(at[s]) < n else "")
                    for s in steps
                ]
                name = shown(grid, label) + tag + (f", {env}" if many_envs else "")
                if seed is None and not by_seed:
                    name += f" ({n} seed{'s' * (n > 1)})"
                out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def stay_share(o):
    """The share of the steps left after arrival that a Maze2D evaluation's arriving episodes spend at the
    goal: return / (reach · (length − arrival)), the sparse reward paying 1 a step there."""
    t, n, reach = float(o["steps_to_goal"]), float(o["length"]), float(o["success_rate"])
    return float(o["return"]) / (reach * (n - t))


def goal(grid, env=None):
    """Maze2D evaluations of finished runs at their last step: when the ball arrives (mean steps to the goal, over
    the episodes that reach it) and how much of the rest it stays there. The sparse reward pays 1 a
    step at the goal, so the return summed over episodes, over the steps left after arrival summed
    over the episodes that arrive, is that share: return / (reach · (length − arrival))."""
    # a grid's rows at their run's last step (`steps`); a re-evaluation's only row
    rows = [
        o
        for o in rows_of(grid)
        if env in (None, o["env"]) and int(o["step"]) == int(o.get("steps") or o["step"])
    ]
    if not rows:
        return f"results/{grid}.csv has no finished {env or 'run'} yet."
    seeds = sorted({int(o["seed"]) for o in rows})
    out = [
        "| run | " + " | ".join(f"seed {s}: arrives after | stays | reach" for s in seeds) + " |",
        "|---" * (1 + 3 * len(seeds)) + "|",
    ]
    for label in labels_in(rows):
        cells = []
        for s in seeds:
            o = next((o for o in rows if o["label"] == label and int(o["seed"]) == s), None)
            if o is None:
                cells += ["", "", ""]
                continue
            if o.get("steps_to_goal") in ("", None):  # no episode arrived: nothing to average
                cells += ["–", "–", f"{100 * float(o['success_rate']):.0f} %"]
                continue
            cells += [
                fmt(float(o["steps_to_goal"])),
                f"{100 * stay_share(o):.0f} %",
                f"{100 * float(o['success_rate']):.0f} %",
            ]
        out.append(f"| {shown(grid, label)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def cross(grid, env, label):
    """Each checkpoint (a row per seed) from each seed's evaluation start states (a column each): its score
    and how many of its episodes reach the goal, from results/<grid>-cross.csv."""
    rows = [o for o in rows_of(f"{grid}-cross") if o["env"] == env and o["label"] == label]
    if not rows:
        return f"results/{grid}-cross.csv has no {label} rows on {env} yet."
    starts = sorted({int(o["start_seed"]) for o in rows})
    out = [
        "| checkpoint | " + " | ".join(f"seed {s}'s start states" for s in starts) + " |",
        "|---" * (len(starts) + 1) + "|",
    ]
    for seed in sorted({int(o["seed"]) for o in rows}):
        cells = []
        for s in starts:
            o = next(
                (o for o in rows if int(o["seed"]) == seed and int(o["start_seed"]) == s), None
            )
            arrive = (
                ""
                if o is None or o["success_rate"] in ("", None)
                else f" ({round(float(o['success_rate']) * int(o['episodes']))} of {o['episodes']} arrive)"
            )
            cells.append("" if o is None else fmt(float(o["score"])) + arrive)
        out.append(f"| {shown(grid, label)} s{seed} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def last_evaluations(grid, env):
    """{(label, seed): row} of each run's evaluation at its last step in results/<grid>.csv."""
    return {
        (o["label"], int(o["seed"])): o
        for o in rows_of(grid)
        if o["env"] == env and int(o["step"]) == int(o.get("steps") or o["step"])
    }


def arrive_cell(o, n):
    """A score, with how many of its n episodes reach the goal and what share of the steps after arrival
    they stay there (stay_share), where the env reports success."""
    if o is None:
        return ""
    if o.get("success_rate") in ("", None):
        return fmt(float(o["score"]))
    reach = float(o["success_rate"])
    stays = (
        ""
        if o.get("steps_to_goal") in ("", None) or not reach
        else f", stay {100 * stay_share(o):.0f} %"
    )
    return fmt(float(o["score"])) + f" ({round(reach * n)} of {n} arrive{stays})"


def rules(grid, env, label):
    """`label`'s runs on `env` by each inference rule of results/<grid>-alone.csv from their own start
    states (a row per rule, a column per seed), after the rule they ran with (their last evaluation in
    results/<grid>.csv), with the share of steps that acted on the critic's own estimate of R̂."""
    rows = [
        o
        for o in rows_of(f"{grid}-alone")
        if o["env"] == env and o["label"] == label and int(o["eval_seed"]) < ex.FINAL_SEED
    ]
    if not rows:
        return f"results/{grid}-alone.csv has no {label} rows on {env} yet."
    seeds = sorted({int(o["seed"]) for o in rows})
    own = last_evaluations(grid, env)
    n = int(rows[0]["episodes"])
    out = [
        "| rule | " + " | ".join(f"seed {s}" for s in seeds) + " | critic's R̂ acted on |",
        "|---" * (len(seeds) + 2) + "|",
    ]
    out.append(
        "| its own (the run's last evaluation) | "
        + " | ".join(arrive_cell(own.get((label, s)), n) for s in seeds)
        + " | |"
    )
    for rule in dict.fromkeys(o["rule"] for o in rows):
        by = {int(o["seed"]): o for o in rows if o["rule"] == rule}
        shares = [
            float(o["critic_share"]) for o in by.values() if o.get("critic_share") not in ("", None)
        ]
        lo, hi = (f"{100 * f(shares):.0f}" for f in (min, max)) if shares else ("", "")
        share = (
            ""
            if not shares
            else "none"
            if hi == "0"
            else f"{lo} % of steps"
            if lo == hi
            else f"{lo}–{hi} % of steps"
        )
        out.append(
            f"| `{rule}` | "
            + " | ".join(arrive_cell(by.get(s), n) for s in seeds)
            + f" | {share} |"
        )
    return "\n".join(out)


def alone(grid, env, base="bc"):
    """Each run of results/<grid>-alone.csv (a row per run): its score by its own rule, its actor's score by
    `base`'s rule, and `base`'s score at the same seed, from the same start states: first the run's own
    last evaluation's (<grid>.csv), then `final`'s fresh ones (<grid>-final.csv); with, where the env
    reports success, how many episodes reach the goal and what share of the steps after arrival they
    stay there (stay_share)."""
    rows = [o for o in rows_of(f"{grid}-alone") if o["env"] == env and o["rule"] == ex.bc_rule(env)]
    if not rows:
        return f"results/{grid}-alone.csv has no rows on {env} yet."
    own = last_evaluations(grid, env)
    fin = {
        (o["label"], int(o["seed"]), int(o["episodes"])): o
        for o in rows_of(f"{grid}-final")
        if o["env"] == env
    }
    out = [
        f"| run | own rule, its last evaluation | {base}'s rule | {base} | own rule, `final`'s episodes | "
        f"{base}'s rule | {base} |",
        "|---" * 7 + "|",
    ]
    for label in labels_in(rows):
        for seed in sorted({int(o["seed"]) for o in rows if o["label"] == label}):
            mine = [o for o in rows if o["label"] == label and int(o["seed"]) == seed]
            near = next((o for o in mine if int(o["eval_seed"]) < ex.FINAL_SEED), None)
            fresh = next((o for o in mine if int(o["eval_seed"]) >= ex.FINAL_SEED), None)
            n, m = (int(o["episodes"]) if o else 0 for o in (near, fresh))
            cells = [
                arrive_cell(own.get((label, seed)), n),
                arrive_cell(near, n),
                arrive_cell(own.get((base, seed)), n),
                arrive_cell(fin.get((label, seed, m)), m),
                arrive_cell(fresh, m),
                arrive_cell(fin.get((base, seed, m)), m),
            ]
            out.append(f"| {shown(grid, label)} s{seed} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def qt_official():
    rows = rows_of("qt-official")
    if not rows:
        return "results/qt-official.csv does not exist."
    steps = sorted({int(o["step"]) for o in rows})
    out = [
        "| QT's own code | " + " | ".join(f"{s / 1000:g}k" for s in steps) + " |",
        "|---" * (len(steps) + 1) + "|",
    ]
    for seed in sorted({int(o["seed"]) for o in rows}):
        by = {int(o["step"]): float(o["score"]) for o in rows if int(o["seed"]) == seed}
        out.append(f"| seed {seed} | " + " | ".join(fmt(by.get(s)) for s in steps) + " |")
    return "\n".join(out)


# ---- calibration: a peer's own code on the rebuilt data beside its scores on D4RL's files ---------
TABLE1 = [
    f"{env}-{kind}"
    for env in ("halfcheetah", "hopper", "walker2d")
    for kind in ("medium", "medium-replay", "medium-expert")
]
# (peer label, dataset, step): d3rlpy's DT at 20k on Table 1's nine; TD3+BC and IQL at 100k on three
CALIBRATION = [("d3rlpy-dt-repro", env, 20_000) for env in TABLE1]
CALIBRATION += [
    (label, env, 100_000)
    for label in ("d3rlpy-td3bc-repro", "d3rlpy-iql-repro")
    for env in ("hopper-medium", "hopper-medium-replay", "walker2d-medium-replay")
]
CALIBRATION_FIELDS = [
    "label",
    "dataset",
    "step",
    "seeds",
    "rebuilt",
    "rebuilt_se",
    "anchor_file",
    "anchor",
    "anchor_se",
    "difference",
    "threshold",
    "verdict",
    "data",
]


def calibrated(diff, se_rebuilt, se_anchor):
    """(threshold, verdict): a rebuilt dataset agrees with D4RL's when |difference| is within
    max(15, 2 × the combined standard error), the error combining both sides."""
    threshold = max(15.0, 2 * math.sqrt(se_rebuilt**2 + se_anchor**2))
    return threshold, ("calibrated" if abs(diff) <= threshold else "not calibrated")


def calibration_rows(peer_rows=None, anchor_rows=None):
    """One row per CALIBRATION entry: the peer's mean score over its seeds at that step on the
    rebuilt file (the s.e. over seeds; with one seed, that evaluation's own s.e. over episodes),
    beside the anchor at the same step on D4RL's file, and the verdict."""
    peer_rows = rows_of("peers") if peer_rows is None else peer_rows
    anchor_rows = rows_of("anchors") if anchor_rows is None else anchor_rows
    # a dataset whose rows name two builds (rows_of): a row for each build measured at that step
    runs = list(dict.fromkeys((o["label"], o["env"], int(o["step"])) for o in peer_rows))
    entries = [
        (label, env, step)
        for label, base, step in CALIBRATION
        for env in sorted(
            e for m, e, k in runs if (m, k) == (label, step) and e.split("@")[0] == base
        )
        or [base]
    ]
    out = []
    for label, env, step in entries:
        anchor = [
            a
            for a in anchor_rows
            if (a["label"], a["dataset"], int(a["step"])) == (label, env.split("@")[0], step)
        ]
        here = [
            o
            for o in peer_rows
            if (o["label"], o["env"], int(o["step"])) == (label, env, step)
            and int(o.get("episodes") or 10) == 10
        ]
        row = dict(label=label, dataset=env, step=step, seeds=len(here))
        if anchor:
            row.update(
                anchor_file=anchor[0]["d4rl_file"],
                anchor=float(anchor[0]["score"]),
                anchor_se=float(anchor[0]["score_se"]),
            )
        if not here or not anchor:
            out.append(row | dict(verdict="not measured yet" if anchor else "no anchor"))
            continue
        scores = [float(o["score"]) for o in here]
        mean, se = ex.mean_se(scores)
        if len(scores) == 1:
            se = float(here[0]["score_se"])
        diff = mean - row["anchor"]
        threshold, verdict = calibrated(diff, se, row["anchor_se"])
        if row["anchor_file"] == "v0":
            verdict += " (anchor on D4RL's v0 file)"
        data = sorted({o["data"] for o in here})
        out.append(
            row
            | dict(
                rebuilt=mean,
                rebuilt_se=se,
                difference=diff,
                threshold=threshold,
                verdict=verdict,
                data=" / ".join(data),
            )
        )
    return out


def calibration_csv():
    text = io.StringIO()
    writer = csv.DictWriter(text, CALIBRATION_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in calibration_rows():
        writer.writerow({k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in r.items()})
    return text.getvalue()


def calibration():
    """The calibration table (results/calibration.csv as text)."""
    out = [
        "| peer, step | dataset | rebuilt file: mean ± s.e. (seeds) | D4RL's file (10 seeds) | "
        "difference | within | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in calibration_rows():
        peer = f"{r['label'].removeprefix('d3rlpy-')}, {r['step'] // 1000}k"
        anchor = (
            f"{r['anchor']:.1f} ± {r['anchor_se']:.1f} ({r['anchor_file']})"
            if "anchor" in r
            else "–"
        )
        if "rebuilt" not in r:
            out.append(f"| {peer} | {r['dataset']} | – | {anchor} | | | {r['verdict']} |")
            continue
        rebuilt = f"{r['rebuilt']:.1f} ± {r['rebuilt_se']:.1f} ({r['seeds']})"
        out.append(
            f"| {peer} | {r['dataset']} | {rebuilt} | {anchor} | {r['difference']:+.1f} | "
            f"±{r['threshold']:.1f} | {r['verdict']} |"
        )
    return "\n".join(out)


def progress(grid):
    """How far grid GRID's plan has come, from the committed CSVs alone (a new machine has nothing
    else): per dataset and label, the seeds whose rows reach the run's last step out of the seeds
    planned, the seeds partway at their furthest step, and the seeds with a `final` row. An
    extension (label -50k) runs only if its line's mean still rises at the line's last step."""
    entries = ex.GRIDS[grid]
    rows = {g: ex.committed(g) for g in {grid} | {r.get("lent_by", grid) for r in entries}}
    finals = {o["run"] for g in rows for o in read_csv(f"{g}-final")}

    def reached(r):
        return max((o["step"] for o in rows[r.get("lent_by", grid)].get(r["name"], [])), default=0)

    def line_state(r):
        line = r["decided_by"]
        if any(reached(o) < o["steps"] for o in line):
            return "its line has not finished"
        curves = [ex.committed_evals(rows[grid][x["name"]]) for x in line]
        return (
            "its line rises: to run" if ex.rises(curves, r["extends"]["steps"]) else "flat: not run"
        )

    out = [
        "| dataset | at the last step: seeds / planned | partway (furthest step) | `final` rows |",
        "|---|---|---|---|",
    ]
    for env in dict.fromkeys(r["env"] for r in entries):
        done, partway, final = [], [], []
        for label in dict.fromkeys(r["label"] for r in entries if r["env"] == env):
            mine = [r for r in entries if (r["env"], r["label"]) == (env, label)]
            n = sum(reached(r) >= r["steps"] for r in mine)
            cell = f"{label} {n}/{len(mine)} to {mine[0]['steps'] // 1000}k"
            if mine[0].get("extends") and n == 0:
                cell += f" ({line_state(mine[0])})"
            done.append(cell)
            for r in mine:
                if 0 < reached(r) < r["steps"]:
                    partway.append(f"{label} s{r['seed']} at {reached(r) // 1000}k")
            ended = sum(r["name"] in finals for r in mine)
            if ended:
                final.append(f"{label} {ended}")
        out.append(f"| {env} | {', '.join(done)} | {', '.join(partway)} | {', '.join(final)} |")
    return "\n".join(out)


def render(name):
    """The text of the block called `name` (a kind, then a grid and key=value options), and under
    it the notes of the datasets whose builds rows_of set apart in the rows it read."""
    APART.clear()
    text = block(name)
    notes = [APART[k] for k in sorted(APART)]
    return "\n\n".join([text.rstrip("\n")] + notes) if notes else text


def block(name):
    """The text of the block called `name`, before render adds its notes."""
    kind, *args = name.split()
    opts = dict(a.split("=", 1) for a in args if "=" in a)
    pos = [a for a in args if "=" not in a]
    if kind == "verdicts":
        return verdicts(final="--final" in pos)
    if kind == "scores":
        return scores(pos[0])
    if kind == "peers":
        return peers()
    if kind == "calibration":
        return calibration()
    if kind == "curve":
        return curve(
            pos[0],
            opts.get("seed"),
            opts["labels"].split(",") if "labels" in opts else None,
            opts.get("by") == "seed",
            opts.get("skip", ""),
            opts.get("only", ""),
        )
    if kind == "goal":
        return goal(pos[0], opts.get("env"))
    if kind == "cross":
        return cross(pos[0], opts["env"], opts["label"])
    if kind == "rules":
        return rules(pos[0], opts["env"], opts["label"])
    if kind == "alone":
        return alone(pos[0], opts["env"], opts.get("base", "bc"))
    if kind == "qt-official":
        return qt_official()
    if kind == "progress":
        return progress(pos[0])
    raise ValueError(f"unknown block {name!r}")


def rewrite(text, render=render):
    """`text` with every block's body replaced by render(its name)."""
    return BLOCK.sub(
        lambda m: m.group(1) + render(m.group(2).strip()).rstrip("\n") + "\n" + m.group(4), text
    )


# ---- data/README.md: tables of the built datasets --------------------------------------------------
def dataset_row(path):
    """(name, family, cells) of one built or downloaded hdf5 file."""
    import h5py
    import numpy as np

    import data

    with h5py.File(path, "r") as f:
        a = dict(f.attrs)
        r, term = f["rewards"][:], f["terminals"][:].astype(bool)
        tout = f["timeouts"][:].astype(bool) if "timeouts" in f else np.zeros_like(term)
    name = str(
        a.get("dataset")
        or a.get("name")
        or data.canonical(os.path.basename(path).replace("-rebuilt", ""))
    )
    i = data.info(name)
    ends = np.flatnonzero(term | tout)
    rets = np.array([s.sum() for s in np.split(r, ends + 1) if len(s)])
    built = time.strftime("%Y-%m-%d", time.gmtime(os.path.getmtime(path)))
    origin = str(a.get("source", "d4rl"))
    if i.family == "maze2d":
        lo, hi = float(a.get("ref_min_score", i.ref_min)), float(a.get("ref_max_score", i.ref_max))
        cells = [
            f"{len(r):,}",
            f"{len(rets):,}",
            f"{rets.mean():.1f} ± {rets.std():.1f}",
            f"{lo:.2f} / {hi:.2f}",
            f"{i.ref_min:.2f} / {i.ref_max:.2f}",
            f"{origin}, {built}",
        ]
    else:
        from data.locomotion import D4RL_SIZES

        env, _, kind = name.partition("-")
        d4rl = D4RL_SIZES[kind][env] if kind == "medium-replay" else D4RL_SIZES[kind]
        norm = 100 * (rets - i.ref_min) / (i.ref_max - i.ref_min)
        cells = [
            f"{len(r):,}",
            f"{len(rets):,}",
            f"{rets.mean():.0f} ± {rets.std():.0f}",
            f"{norm.mean():.1f} ± {norm.std():.1f}",
            f"{d4rl:,}",
            f"{origin}, {built}",
        ]
    return name, i.family, cells


DATA_HEAD = {
    "maze2d": [
        "| dataset | transitions | segments | return per segment, mean ± s.d. | REF_MIN / REF_MAX of the file "
        "| D4RL's REF_MIN / REF_MAX | source, built |",
        "|---|---|---|---|---|---|---|",
    ],
    "locomotion": [
        "| dataset | transitions | episodes | return, mean ± s.d. | normalized with D4RL's constants "
        "| D4RL's transitions | source, built |",
        "|---|---|---|---|---|---|---|",
    ],
}


def data_table(family, paths, old=""):
    """Markdown table of one family's datasets, a row for each name of the registry: from the file in
    `paths` if there is one, else the row `old` holds for it, else 'not built'."""
    import data

    found = {}
    for p in paths:
        try:
            name, fam, cells = dataset_row(p)
        except (KeyError, ValueError, OSError):
            continue  # not a dataset of the registry
        if fam == family:
            found[name] = cells
    kept = {line.split("|")[1].strip(): line for line in old.splitlines() if line.startswith("| ")}
    width = len(DATA_HEAD[family][0].split("|")) - 3
    out = list(DATA_HEAD[family])
    for name in (n for n, i in data.TABLE.items() if i.family == family):
        if name in found:
            out.append(f"| {name} | " + " | ".join(found[name]) + " |")
        elif name in kept and "not built" not in kept[name] and kept[name].count("|") == width + 2:
            out.append(kept[name])
        else:
            out.append(f"| {name} | not built when this table was made" + " |" * width)
    return "\n".join(out)


def policies():
    """The behaviour policies' chosen checkpoints (data/policies/<run>/chosen.json), a row per SAC run."""
    out = [
        "| env | SAC run | medium: checkpoint (env steps), mean return | expert: checkpoint, mean return | trained to |",
        "|---|---|---|---|---|",
    ]

    from data import locomotion

    def run_of(path):
        return os.path.basename(os.path.dirname(path))

    found = glob.glob(os.path.join(REPO, "data", "policies", "*", "chosen.json"))
    for p in sorted(found, key=lambda path: locomotion.run_parts(run_of(path))):
        c = json.load(open(p))
        run = run_of(p)
        seed = locomotion.run_parts(run)[1]
        medium = (
            f"{c['medium_step'] // 1000}k, {c['medium_return']:.0f}"
            if c.get("medium_step") is not None
            else "none in the band yet"
        )
        out.append(
            f"| {c['env_id']} | {run} (seed {seed}) | {medium} | "
            f"{c['expert_step'] // 1000}k, {c['expert_return']:.0f} | {c['last_step'] // 1000}k |"
        )
    return "\n".join(out)


def policies_doc():
    """data/README.md with its policies block drawn again from the chosen.json files and every
    other block as it stands (those are drawn from dataset files, which `data` reads)."""
    text = open(DATA_DOC).read()
    bodies = {m.group(2).strip(): m.group(3) for m in BLOCK.finditer(text)}
    return rewrite(text, lambda name: policies() if name == "policies" else bodies[name])


def data_doc(paths):
    text = open(DATA_DOC).read()

    def one(name):
        kind, *rest = name.split()
        if kind == "policies":
            return policies()
        old = next((m.group(3) for m in BLOCK.finditer(text) if m.group(2).strip() == name), "")
        return data_table(rest[0], paths, old)

    return rewrite(text, one)


# ---- figures: matplotlib on Agg, from results/*.csv, results/*-paths-*.jsonl and the SAC curves --
BEHAVIOUR = os.path.join(REPO, "data", "behaviour_curves")  # .svg and .png, from its .csv
FIGURE_DPI = 110
# A fixed salt for the SVG's ids and no date or version in either file: one input, the same bytes.
# Glyphs drawn as paths: the SVG shows the fonts used here in every viewer, so text that clears its
# neighbours here clears them there.
STYLE = {
    "svg.hashsalt": "qdc",
    "svg.fonttype": "path",
    "font.size": 9,
    "axes.titlesize": 9,
    "figure.titlesize": 10,
    "legend.fontsize": 8,
}
K_TAG = re.compile(r"-K\d+")


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display), in STYLE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(STYLE)
    return plt


def picture_bytes(fig):
    """(SVG, PNG) bytes of `fig`, without the date and version that would change them; closes `fig`."""
    plt = pyplot()
    out = []
    for kind, metadata in (("svg", {"Date": None, "Creator": None}), ("png", {"Software": None})):
        buf = io.BytesIO()
        fig.savefig(buf, format=kind, dpi=FIGURE_DPI, metadata=metadata)
        out.append(buf.getvalue())
    plt.close(fig)
    return out[0], out[1]


def drawn_texts(fig):
    """The texts that drawing `fig` shows: visible and not empty, tick labels only those of ticks in
    their axis' view, and no text of an axes drawn without its axes (set_axis_off)."""
    from matplotlib.text import Text

    fig.canvas.draw()
    hidden = set()
    for ax in fig.axes:
        for axis, limits in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = min(limits), max(limits)
            slack = 1e-9 * (hi - lo)
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not ax.axison or not lo - slack <= tick.get_loc() <= hi + slack:
                    hidden.update((tick.label1, tick.label2))
            if not ax.axison:
                hidden.update((axis.label, axis.get_offset_text()))
    shown_texts = []
    for t in fig.findobj(Text):
        if t.get_visible() and t.get_text().strip() and t not in hidden:
            shown_texts.append(t)
    return shown_texts


def overlap(a, b):
    """Whether two boxes (in pixels) overlap by more than a pixel each way."""
    wide = min(a.x1, b.x1) - max(a.x0, b.x0)
    high = min(a.y1, b.y1) - max(a.y0, b.y0)
    return wide > 1 and high > 1


def text_overlaps(fig):
    """[(text, text)] of the pairs of drawn texts of `fig` whose boxes overlap by more than a pixel,
    then [(text, "legend")] of each text drawn over a legend's frame that is not its own entry."""
    renderer = fig.canvas.get_renderer()
    texts = drawn_texts(fig)
    boxes = [t.get_window_extent(renderer) for t in texts]
    out = []
    for i in range(len(texts)):
        for j in range(i + 1, len(texts)):
            if overlap(boxes[i], boxes[j]):
                out.append((texts[i].get_text(), texts[j].get_text()))
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    for legend in legends:
        frame = legend.get_window_extent(renderer)
        own = set(legend.get_texts()) | {legend.get_title()}
        for t, box in zip(texts, boxes):
            if t not in own and overlap(box, frame):
                out.append((t.get_text(), "legend"))
    return out


def texts_outside(fig):
    """The drawn texts of `fig` that reach more than a pixel past its edges (cut off in the file)."""
    renderer = fig.canvas.get_renderer()
    edge = fig.bbox
    out = []
    for t in drawn_texts(fig):
        b = t.get_window_extent(renderer)
        if b.x0 < edge.x0 - 1 or b.y0 < edge.y0 - 1 or b.x1 > edge.x1 + 1 or b.y1 > edge.y1 + 1:
            out.append(t.get_text())
    return out


def kilo(value, _position=None):
    """A tick label of steps: 5000 -> 5k."""
    return f"{value / 1000:g}k"


def line_label(grid, label, env, seeds):
    """A line's name in a legend: its method (with its options), its dataset and its number of seeds."""
    return f"{shown(grid, label)} on {env} ({seeds} seed{'s' * (seeds > 1)})"


def mean_curves(rows):
    """{(env, label): [(step, mean, s.e., seeds)]}: each line's scores at each step, their mean and
    standard error over the seeds that reached it (s.e. 0 for one seed)."""
    at = defaultdict(lambda: defaultdict(list))
    for o in rows:
        at[(o["env"], o["label"])][int(o["step"])].append(float(o["score"]))
    out = {}
    for key, steps in at.items():
        points = []
        for step in sorted(steps):
            m, se = ex.mean_se(steps[step])
            points.append((step, m, 0.0 if math.isnan(se) else se, len(steps[step])))
        out[key] = points
    return out


def k_points(rows):
    """{(env, label less its -K<n> tag): [(K, mean, s.e., seeds)]}: each K's scores as the scores table
    reads them (the last step that two seeds reached), their mean and standard error over seeds."""
    out = defaultdict(list)
    for env, label, k in dict.fromkeys((o["env"], o["label"], o["K"]) for o in rows if o.get("K")):
        mine = [o for o in rows if o["K"] == k]
        by, _ = ex.scores_at(mine, env, label)
        m, se = ex.mean_se(list(by.values()))
        out[(env, K_TAG.sub("", label))].append((int(k), m, 0.0 if math.isnan(se) else se, len(by)))
    return {key: sorted(points) for key, points in out.items()}


def panels(plt, n, width, height, across=False):
    """A figure of n panels, one under another (or side by side), laid out so that no text overlaps."""
    shape = (1, n) if across else (n, 1)
    size = (width * n, height) if across else (width, height * n + 0.5)
    fig, axes = plt.subplots(*shape, figsize=size, squeeze=False, layout="constrained")
    return fig, list(axes.flat)


def curves_figure(grid, rows):
    """Score against gradient steps: a panel per dataset, a line per label with its mean over seeds
    and a band of ± one standard error, each named in the legend by method, dataset and seeds."""
    plt = pyplot()
    lines = mean_curves(rows)
    envs = list(dict.fromkeys(o["env"] for o in rows))
    colour = {label: f"C{i % 10}" for i, label in enumerate(labels_in(rows))}
    fig, axes = panels(plt, len(envs), 7.5, 2.8)
    for ax, env in zip(axes, envs):
        here = [o for o in rows if o["env"] == env]
        for label in labels_in(here):
            step, mean, se, seeds = zip(*lines[(env, label)])
            low = [m - e for m, e in zip(mean, se)]
            high = [m + e for m, e in zip(mean, se)]
            c = colour[label]
            ax.fill_between(step, low, high, color=c, alpha=0.2, linewidth=0)
            name = line_label(grid, label, env, max(seeds))
            ax.plot(step, mean, color=c, linewidth=1.6, marker="o", markersize=2.5, label=name)
        ax.set_title(f"{env} ({here[0].get('origin') or '?'} data)")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalized score")
        ax.xaxis.set_major_formatter(kilo)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle(f"grid {grid}: normalized score against gradient steps, mean ± s.e. over seeds")
    return fig


def k_figure(grid, rows):
    """Score against the context length K: a panel per dataset, a line per label (less its -K<n> tag),
    mean ± s.e. over seeds at each K (k_points), each named by method, dataset and seeds."""
    plt = pyplot()
    lines = k_points(rows)
    envs = list(dict.fromkeys(env for env, _ in lines))
    fig, axes = panels(plt, len(envs), 7.0, 2.8)
    for ax, env in zip(axes, envs):
        ks = set()
        for i, label in enumerate(label for e, label in lines if e == env):
            k, mean, se, seeds = zip(*lines[(env, label)])
            ks.update(k)
            name = line_label(grid, label, env, max(seeds))
            c = f"C{i % 10}"
            ax.errorbar(k, mean, yerr=se, color=c, marker="o", capsize=3, label=name)
            for x, y, n in zip(k, mean, seeds):  # each point's own seeds: K's lines differ in them
                seed_word = "seed" if n == 1 else "seeds"
                ax.annotate(f"{n} {seed_word}", (x, y), (6, 4), textcoords="offset points", color=c)
        ax.set_xticks(sorted(ks))
        # room right of the last K for its point's seed count, short of the legend
        ax.margins(x=0.2)
        ax.set_title(env)
        ax.set_xlabel("context length K")
        ax.set_ylabel("normalized score")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle(
        f"grid {grid}: normalized score against context length K, mean ± s.e. over seeds\n"
        "at the last step that two seeds reached"
    )
    return fig


def read_paths(path):
    """A results/<grid>-paths-<maze>.jsonl file's panels in its order, [(head, [xy])]: its lines are one
    evaluation episode each (label, seed, step, score, success_rate, origin, episode; xy: [[x, y]])."""
    out = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                o = json.loads(line)
                key = (o["env"], o["label"], o["seed"], o["step"])
                out.setdefault(key, (o, []))[1].append(o["xy"])
            except (ValueError, KeyError) as e:
                fix = "write it again with python scripts/experiments.py paths"
                sys.exit(f"{path}:{n}: not a path line ({type(e).__name__}: {e}); {fix}")
    return list(out.values())


def maze_figure(paths):
    """The maze's walls and goal, and each panel's evaluation paths from their starts (dots), panels
    side by side; xy in PointMaze's frame, cell (r, c) centred at (c + 0.5 - W/2, H/2 - r - 0.5)."""
    from matplotlib.patches import Circle, Rectangle

    from data import maze2d

    plt = pyplot()
    env = paths[0][0]["env"]
    maze = maze2d.parse_name(env)[0]
    h, w = maze.shape
    fig, axes = panels(plt, len(paths), 3.8, 0.8 + 3.8 * h / w, across=True)
    for ax, (o, episodes) in zip(axes, paths):
        for r, row in enumerate(maze.rows):
            for c, ch in enumerate(row):
                if ch == "#":
                    wall = Rectangle((c - w / 2, h / 2 - r - 1), 1, 1, color="0.6", linewidth=0)
                    ax.add_patch(wall)
        goal = Circle(tuple(maze.eval_goal), 0.5, facecolor="C2", alpha=0.3, edgecolor="black")
        ax.add_patch(goal)
        for j, xy in enumerate(episodes):
            x = [p[0] for p in xy]
            y = [p[1] for p in xy]
            ax.plot(x, y, color=f"C{j % 10}", linewidth=0.9, alpha=0.85)
            ax.plot(x[:1], y[:1], "o", color=f"C{j % 10}", markersize=3.5)
        ax.set_xlim(-w / 2, w / 2)
        ax.set_ylim(-h / 2, h / 2)
        ax.set_aspect("equal")
        ax.set_axis_off()
        reach = o.get("success_rate")
        reach = "" if reach is None else f", {100 * reach:.0f} % reach the goal"
        ax.set_title(
            f"{o['label']} on {env}, step {o['step']}, seed {o['seed']}\n"
            f"score {o['score']:.1f}{reach}"
        )
    n = max(len(episodes) for _, episodes in paths)
    origin = paths[0][0].get("origin") or "?"
    what = f"{n} evaluation paths of each run, from the dots; the goal circled"
    fig.suptitle(f"{env} ({origin} data): {what}")
    return fig


def behaviour_figure():
    """The SAC runs that the locomotion datasets come from: the return of sampled actions against env
    steps (data/behaviour_curves.csv), a panel per env, a line per run (seed 0's first), with
    D4RL's medium band shaded."""
    from data import locomotion

    plt = pyplot()
    with open(BEHAVIOUR + ".csv") as f:
        every = list(csv.DictReader(f))
    fig, axes = panels(plt, len(locomotion.ENV_IDS), 3.6, 3.4, across=True)
    for ax, (env, env_id) in zip(axes, locomotion.ENV_IDS.items()):
        lo, hi = locomotion.MEDIUM_BAND[env]
        ax.axhspan(lo, hi, color="0.85", linewidth=0, label=f"medium band, {lo}–{hi}")
        mine = [o for o in every if o["env"] == env]
        runs = sorted({locomotion.row_run(o) for o in mine}, key=lambda r: (r != env, r))
        for colour, run in enumerate(runs):
            rows = sorted(
                (o for o in mine if locomotion.row_run(o) == run), key=lambda o: int(o["env_steps"])
            )
            steps = [int(o["env_steps"]) for o in rows]
            returns = [float(o["stochastic_mean"]) for o in rows]
            name = f"SAC run {run}, sampled actions"
            ax.plot(steps, returns, color=f"C{colour}", marker="o", markersize=2.5, label=name)
        ax.set_title(env_id)
        ax.set_xlabel("env steps")
        ax.set_ylabel("return, mean of 10 episodes")
        ax.xaxis.set_major_formatter(kilo)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)
    fig.suptitle("the behaviour policies' training: return of sampled actions against env steps")
    return fig


def figure_files(base, fig):
    """{base.svg: its bytes, base.png: its bytes} of `fig`; a line on stderr for each pair of texts that
    overlap (text_overlaps), which a person must then fix."""
    for a, b in text_overlaps(fig):
        print(f"{os.path.relpath(base, REPO)}: {a!r} overlaps {b!r}", file=sys.stderr)
    svg, png = picture_bytes(fig)
    return {base + ".svg": svg, base + ".png": png}


def figures():
    """{file: bytes} of every figure: each grid's curves (results/<grid>.svg and .png, from its .csv),
    its K picture (results/<grid>-K) where a line has runs at two or more K, each
    results/<grid>-paths-<maze>.jsonl's maze (same name, .svg and .png), and data/behaviour_curves."""
    out = {}
    for grid in sorted(ex.GRIDS):
        rows = rows_of(grid)
        if not rows:
            continue
        out.update(figure_files(os.path.join(ex.RESULTS, grid), curves_figure(grid, rows)))
        if any(len(points) > 1 for points in k_points(rows).values()):
            out.update(figure_files(os.path.join(ex.RESULTS, f"{grid}-K"), k_figure(grid, rows)))
    for path in sorted(glob.glob(os.path.join(ex.RESULTS, "*-paths-*.jsonl"))):
        out.update(figure_files(path.removesuffix(".jsonl"), maze_figure(read_paths(path))))
    if os.path.isfile(BEHAVIOUR + ".csv"):
        out.update(figure_files(BEHAVIOUR, behaviour_figure()))
    return out


def holds_already(path, new):
    """Whether the file at `path` holds `new` (text or bytes) already."""
    if not os.path.isfile(path):
        return False
    with open(path, "rb" if isinstance(new, bytes) else "r") as f:
        return f.read() == new


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "action", nargs="?", default="results", choices=("results", "figures", "data", "show")
    )
    ap.add_argument(
        "args", nargs="*", help="data: hdf5 files (default: data/*.hdf5); show: a block's name"
    )
    ap.add_argument("--check", action="store_true", help="only report which files are out of date")
    a = ap.parse_args(argv)
    if a.action == "show":
        print(render(" ".join(a.args)))
        return 0
    if a.action == "data":
        paths = a.args or sorted(glob.glob(os.path.join(REPO, "data", "*.hdf5")))
        todo = {DATA_DOC: data_doc(paths)}
    else:
        todo = {}
        if a.action == "results":
            todo = {p: rewrite(open(p).read()) for p in DOCS if os.path.isfile(p)}
            if os.path.isfile(DATA_DOC):
                todo[DATA_DOC] = policies_doc()
            todo[os.path.join(ex.RESULTS, "calibration.csv")] = calibration_csv()
        todo.update(figures())
    stale = [p for p, new in todo.items() if not holds_already(p, new)]
    for p in stale:
        if a.check:
            print(
                f"{os.path.relpath(p, REPO)} is out of date: run python scripts/report.py {a.action}"
            )
        else:
            binary = isinstance(todo[p], bytes)
            with open(p + ".tmp", "wb" if binary else "w") as f:
                f.write(todo[p])
            os.replace(p + ".tmp", p)
            print(f"rewrote {os.path.relpath(p, REPO)}")
    return 1 if a.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
