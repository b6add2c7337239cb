"""The tables of the READMEs, generated: from results/*.csv, and from the datasets built on disk.

    python scripts/report.py                 # rewrite the result blocks of README.md and results/README.md
    python scripts/report.py --check         # exit 1 where a block is out of date (writes nothing)
    python scripts/report.py data [FILE ...] # data/README.md's tables, from built data/*.hdf5 files
    python scripts/report.py show "scores A" # print one block

A block is the text between a line `<!-- generated: NAME -->` and the next `<!-- end generated -->`;
NAME says what goes there (BLOCKS below), e.g. `scores A` (grid A's scores at its last step) or
`curve A seed=0 labels=qdc,dc-select` (scores against steps). Text outside the blocks is never touched.
The data tables read the hdf5 files themselves; a dataset whose file is not on disk keeps the row
an earlier build wrote, or says it has not been built.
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
BLOCK = re.compile(r"^(<!-- generated: ([^\n]+?) -->\n)(.*?)^(<!-- end generated -->)$", re.S | re.M)
# Grids run before grid M named today's bc preset "dc" (QDC's recipe without the critic, one target).
OLD_DC = ("A", "A-final", "A-b256", "A-b256-final", "B", "B-final", "B-probe", "qt-code")


def rows_of(grid):
    path = os.path.join(ex.RESULTS, f"{grid}.csv")
    return list(csv.DictReader(open(path))) if os.path.isfile(path) else []


def shown(grid, label):
    return "bc (\"dc\")" if label == "dc" and grid in OLD_DC else label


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
    return sorted(seen, key=lambda l: (rank(l), l not in ORDER, seen.index(l)))


# ---- blocks from results/*.csv -------------------------------------------------------------------
def verdicts(final=False):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        ex.verdicts(final)
    return out.getvalue().rstrip("\n") + (
        "\n\nIn grids A and B, `dc` is today's `bc` preset (QDC's recipe without the critic, one target); "
        "from grid M on, `dc` is DC as its authors' repository trains it.")


def scores(grid):
    """Each label's score at its last step: per seed, and mean ± s.e. over seeds."""
    rows = rows_of(grid)
    if not rows:
        return f"results/{grid}.csv does not exist yet."
    final = "episodes" in rows[0]
    out = [f"| run | data | step | {'episodes' if final else 'batch'} | score per seed | mean ± s.e. |",
           "|---|---|---|---|---|---|"]
    for env in dict.fromkeys(o["env"] for o in rows):
        for label in labels_in([o for o in rows if o["env"] == env]):
            by, step = ex.scores_at(rows, env, label)
            o = next(o for o in rows if o["env"] == env and o["label"] == label)
            seeds = ", ".join(f"{by[s]:.1f} (s{s})" for s in sorted(by))
            how = o["episodes"] if final else o.get("batch_size") or "?"
            out.append(f"| {shown(grid, label)} | {env} ({o.get('origin') or '?'}) | {step} | {how} | {seeds} | "
                       f"{pm(list(by.values()))} |")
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
        if not by:     # no run of it on any data: an algorithm with no reproduction script (bc)
            return "not run yet" if any(o["label"] == label for o in rows) else "–"
        return ", ".join(f"{by[s]:.1f} (s{s})" for s in sorted(by)) + f" at {step // 1000}k" + (
            f"; {pm(list(by.values()))}" if len(by) > 1 else "")
    out = ["| algorithm | data | d3rlpy's defaults | its reproduction script's settings |", "|---|---|---|---|"]
    for env in dict.fromkeys(o["env"] for o in rows):
        here = [o for o in rows if o["env"] == env]
        for base in sorted(dict.fromkeys(o["label"].removesuffix("-repro") for o in here)):
            origin = next(o["origin"] for o in here if o["label"].removesuffix("-repro") == base)
            out.append(f"| {base} | {env} ({origin}) | {cell(env, base)} | {cell(env, base + '-repro')} |")
    return "\n".join(out)


def curve(grid, seed=None, labels=None, by_seed=False, skip="", only=""):
    """Score against steps: the mean over seeds (with the number of seeds where fewer than all), one
    seed's scores (`seed`), or a row for each seed (`by_seed`); labels holding a `skip` fragment
    (comma-separated) left out with their steps, and with `only`, all labels but those holding one."""
    rows = [o for o in rows_of(grid) if (seed is None or int(o["seed"]) == int(seed))
            and not ex.holds(o["label"], skip) and (not only or ex.holds(o["label"], only))]
    if not rows:
        return f"results/{grid}.csv has no rows" + (f" at seed {seed}" if seed is not None else "") + (
            f" of labels holding {only}" if only else "") + " yet."
    steps = sorted({int(o["step"]) for o in rows})
    head = f"seed {seed}" if seed is not None else "run, seed" if by_seed else "mean over seeds"
    out = [f"| {head} | " + " | ".join(f"{s / 1000:g}k" for s in steps) + " |", "|---" * (len(steps) + 1) + "|"]
    many_envs = len({o["env"] for o in rows}) > 1
    for env in dict.fromkeys(o["env"] for o in rows):
        envrows = [o for o in rows if o["env"] == env]
        for label in labels or labels_in(envrows):
            mine = [o for o in envrows if o["label"] == label]
            groups = [(f" s{s}", [o for o in mine if int(o["seed"]) == s])
                      for s in sorted({int(o["seed"]) for o in mine})] if by_seed else [("", mine)]
            for tag, group in groups:
                at = defaultdict(list)
                for o in group:
                    at[int(o["step"])].append(float(o["score"]))
                if not at:
                    continue
                n = max(len(v) for v in at.values())
                cells = ["" if s not in at else fmt(sum(at[s]) / len(at[s]))
                         + (f" ({len(at[s])})" if len(at[s]) < n else "") for s in steps]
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
    rows = [o for o in rows_of(grid) if env in (None, o["env"]) and int(o["step"]) == int(o.get("steps") or o["step"])]
    if not rows:
        return f"results/{grid}.csv has no finished {env or 'run'} yet."
    seeds = sorted({int(o["seed"]) for o in rows})
    out = ["| run | " + " | ".join(f"seed {s}: arrives after | stays | reach" for s in seeds) + " |",
           "|---" * (1 + 3 * len(seeds)) + "|"]
    for label in labels_in(rows):
        cells = []
        for s in seeds:
            o = next((o for o in rows if o["label"] == label and int(o["seed"]) == s), None)
            if o is None:
                cells += ["", "", ""]
                continue
            if o.get("steps_to_goal") in ("", None):      # no episode arrived: nothing to average
                cells += ["–", "–", f"{100 * float(o['success_rate']):.0f} %"]
                continue
            cells += [fmt(float(o["steps_to_goal"])), f"{100 * stay_share(o):.0f} %", f"{100 * float(o['success_rate']):.0f} %"]
        out.append(f"| {shown(grid, label)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def cross(grid, env, label):
    """Each checkpoint (a row per seed) from each seed's evaluation start states (a column each): its score
    and how many of its episodes reach the goal, from results/<grid>-cross.csv."""
    rows = [o for o in rows_of(f"{grid}-cross") if o["env"] == env and o["label"] == label]
    if not rows:
        return f"results/{grid}-cross.csv has no {label} rows on {env} yet."
    starts = sorted({int(o["start_seed"]) for o in rows})
    out = ["| checkpoint | " + " | ".join(f"seed {s}'s start states" for s in starts) + " |", "|---" * (len(starts) + 1) + "|"]
    for seed in sorted({int(o["seed"]) for o in rows}):
        cells = []
        for s in starts:
            o = next((o for o in rows if int(o["seed"]) == seed and int(o["start_seed"]) == s), None)
            arrive = "" if o is None or o["success_rate"] in ("", None) else \
                f" ({round(float(o['success_rate']) * int(o['episodes']))} of {o['episodes']} arrive)"
            cells.append("" if o is None else fmt(float(o["score"])) + arrive)
        out.append(f"| {shown(grid, label)} s{seed} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def last_evaluations(grid, env):
    """{(label, seed): row} of each run's evaluation at its last step in results/<grid>.csv."""
    return {(o["label"], int(o["seed"])): o for o in rows_of(grid)
            if o["env"] == env and int(o["step"]) == int(o.get("steps") or o["step"])}


def arrive_cell(o, n):
    """A score, with how many of its n episodes reach the goal and what share of the steps after arrival
    they stay there (stay_share), where the env reports success."""
    if o is None:
        return ""
    if o.get("success_rate") in ("", None):
        return fmt(float(o["score"]))
    reach = float(o["success_rate"])
    stays = "" if o.get("steps_to_goal") in ("", None) or not reach else f", stay {100 * stay_share(o):.0f} %"
    return fmt(float(o["score"])) + f" ({round(reach * n)} of {n} arrive{stays})"


def rules(grid, env, label):
    """`label`'s runs on `env` by each inference rule of results/<grid>-alone.csv from their own start
    states (a row per rule, a column per seed), after the rule they ran with (their last evaluation in
    results/<grid>.csv), with the share of steps that acted on the critic's own estimate of R̂."""
    rows = [o for o in rows_of(f"{grid}-alone") if o["env"] == env and o["label"] == label
            and int(o["eval_seed"]) < ex.FINAL_SEED]
    if not rows:
        return f"results/{grid}-alone.csv has no {label} rows on {env} yet."
    seeds = sorted({int(o["seed"]) for o in rows})
    own = last_evaluations(grid, env)
    n = int(rows[0]["episodes"])
    out = ["| rule | " + " | ".join(f"seed {s}" for s in seeds) + " | critic's R̂ acted on |", "|---" * (len(seeds) + 2) + "|"]
    out.append("| its own (the run's last evaluation) | " + " | ".join(arrive_cell(own.get((label, s)), n) for s in seeds)
               + " | |")
    for rule in dict.fromkeys(o["rule"] for o in rows):
        by = {int(o["seed"]): o for o in rows if o["rule"] == rule}
        shares = [float(o["critic_share"]) for o in by.values() if o.get("critic_share") not in ("", None)]
        lo, hi = (f"{100 * f(shares):.0f}" for f in (min, max)) if shares else ("", "")
        share = "" if not shares else "none" if hi == "0" else f"{lo} % of steps" if lo == hi else f"{lo}–{hi} % of steps"
        out.append(f"| `{rule}` | " + " | ".join(arrive_cell(by.get(s), n) for s in seeds) + f" | {share} |")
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
    fin = {(o["label"], int(o["seed"]), int(o["episodes"])): o for o in rows_of(f"{grid}-final") if o["env"] == env}
    out = [f"| run | own rule, its last evaluation | {base}'s rule | {base} | own rule, `final`'s episodes | "
           f"{base}'s rule | {base} |", "|---" * 7 + "|"]
    for label in labels_in(rows):
        for seed in sorted({int(o["seed"]) for o in rows if o["label"] == label}):
            mine = [o for o in rows if o["label"] == label and int(o["seed"]) == seed]
            near = next((o for o in mine if int(o["eval_seed"]) < ex.FINAL_SEED), None)
            fresh = next((o for o in mine if int(o["eval_seed"]) >= ex.FINAL_SEED), None)
            n, m = (int(o["episodes"]) if o else 0 for o in (near, fresh))
            cells = [arrive_cell(own.get((label, seed)), n), arrive_cell(near, n), arrive_cell(own.get((base, seed)), n),
                     arrive_cell(fin.get((label, seed, m)), m), arrive_cell(fresh, m), arrive_cell(fin.get((base, seed, m)), m)]
            out.append(f"| {shown(grid, label)} s{seed} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def qt_official():
    rows = rows_of("qt-official")
    if not rows:
        return "results/qt-official.csv does not exist."
    steps = sorted({int(o["step"]) for o in rows})
    out = ["| QT's own code | " + " | ".join(f"{s / 1000:g}k" for s in steps) + " |", "|---" * (len(steps) + 1) + "|"]
    for seed in sorted({int(o["seed"]) for o in rows}):
        by = {int(o["step"]): float(o["score"]) for o in rows if int(o["seed"]) == seed}
        out.append(f"| seed {seed} | " + " | ".join(fmt(by.get(s)) for s in steps) + " |")
    return "\n".join(out)


def render(name):
    """The text of the block called `name`: a kind, then a grid and key=value options."""
    kind, *args = name.split()
    opts = dict(a.split("=", 1) for a in args if "=" in a)
    pos = [a for a in args if "=" not in a]
    if kind == "verdicts":
        return verdicts(final="--final" in pos)
    if kind == "scores":
        return scores(pos[0])
    if kind == "peers":
        return peers()
    if kind == "curve":
        return curve(pos[0], opts.get("seed"), opts["labels"].split(",") if "labels" in opts else None,
                     opts.get("by") == "seed", opts.get("skip", ""), opts.get("only", ""))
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
    raise ValueError(f"unknown block {name!r}")


def rewrite(text, render=render):
    """`text` with every block's body replaced by render(its name)."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group(2).strip()).rstrip("\n") + "\n" + m.group(4), text)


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
    name = str(a.get("dataset") or a.get("name") or data.canonical(os.path.basename(path).replace("-rebuilt", "")))
    i = data.info(name)
    ends = np.flatnonzero(term | tout)
    rets = np.array([s.sum() for s in np.split(r, ends + 1) if len(s)])
    built = time.strftime("%Y-%m-%d", time.gmtime(os.path.getmtime(path)))
    origin = str(a.get("source", "d4rl"))
    if i.family == "maze2d":
        lo, hi = float(a.get("ref_min_score", i.ref_min)), float(a.get("ref_max_score", i.ref_max))
        cells = [f"{len(r):,}", f"{len(rets):,}", f"{rets.mean():.1f} ± {rets.std():.1f}",
                 f"{lo:.2f} / {hi:.2f}", f"{i.ref_min:.2f} / {i.ref_max:.2f}", f"{origin}, {built}"]
    else:
        from data.locomotion import D4RL_SIZES
        env, _, kind = name.partition("-")
        d4rl = D4RL_SIZES[kind][env] if kind == "medium-replay" else D4RL_SIZES[kind]
        norm = 100 * (rets - i.ref_min) / (i.ref_max - i.ref_min)
        cells = [f"{len(r):,}", f"{len(rets):,}", f"{rets.mean():.0f} ± {rets.std():.0f}",
                 f"{norm.mean():.1f} ± {norm.std():.1f}", f"{d4rl:,}", f"{origin}, {built}"]
    return name, i.family, cells


DATA_HEAD = {
    "maze2d": ["| dataset | transitions | segments | return per segment, mean ± s.d. | REF_MIN / REF_MAX of the file "
               "| D4RL's REF_MIN / REF_MAX | source, built |", "|---|---|---|---|---|---|---|"],
    "locomotion": ["| dataset | transitions | episodes | return, mean ± s.d. | normalized with D4RL's constants "
                   "| D4RL's transitions | source, built |", "|---|---|---|---|---|---|---|"],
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
            continue                       # not a dataset of the registry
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
    """The behaviour policies' chosen checkpoints (data/policies/<env>/chosen.json)."""
    out = ["| env | medium: checkpoint (env steps), mean return | expert: checkpoint, mean return | trained to |",
           "|---|---|---|---|"]
    for p in sorted(glob.glob(os.path.join(REPO, "data", "policies", "*", "chosen.json"))):
        c = json.load(open(p))
        out.append(f"| {c['env_id']} | {c['medium_step'] // 1000}k, {c['medium_return']:.0f} | "
                   f"{c['expert_step'] // 1000}k, {c['expert_return']:.0f} | {c['last_step'] // 1000}k |")
    return "\n".join(out)


def data_doc(paths):
    text = open(DATA_DOC).read()

    def one(name):
        kind, *rest = name.split()
        if kind == "policies":
            return policies()
        old = next((m.group(3) for m in BLOCK.finditer(text) if m.group(2).strip() == name), "")
        return data_table(rest[0], paths, old)
    return rewrite(text, one)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", nargs="?", default="results", choices=("results", "data", "show"))
    ap.add_argument("args", nargs="*", help="data: hdf5 files (default: data/*.hdf5); show: a block's name")
    ap.add_argument("--check", action="store_true", help="only report which files are out of date")
    a = ap.parse_args(argv)
    if a.action == "show":
        print(render(" ".join(a.args)))
        return 0
    if a.action == "data":
        paths = a.args or sorted(glob.glob(os.path.join(REPO, "data", "*.hdf5")))
        todo = {DATA_DOC: data_doc(paths)}
    else:
        todo = {p: rewrite(open(p).read()) for p in DOCS if os.path.isfile(p)}
    stale = [p for p, new in todo.items() if open(p).read() != new]
    for p in stale:
        if a.check:
            print(f"{os.path.relpath(p, REPO)} is out of date: run python scripts/report.py {a.action}")
        else:
            with open(p + ".tmp", "w") as f:
                f.write(todo[p])
            os.replace(p + ".tmp", p)
            print(f"rewrote {os.path.relpath(p, REPO)}")
    return 1 if a.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
