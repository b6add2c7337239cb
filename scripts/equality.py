"""Does a change to qdc.py change a number? Fixed-seed short runs of every method here and in a frozen
copy of the repository, compared row by row.

    git clone -q . /tmp/frozen && git -C /tmp/frozen checkout <commit>     # the copy to compare with
    python scripts/equality.py --frozen /tmp/frozen [--steps 300] [--only qdc,dc] [-j 2]
    python scripts/equality.py --compare FROZEN_RUNS HERE_RUNS    # two folders of runs made already

Each method (qdc, qt, dc, bc, dc-select, and QT code's switches all on) trains --steps steps on rebuilt
maze2d-umaze at seed 0 with --holdout 0.02 (so the held-out TD error is compared too), logging every 50
steps and evaluating 2 episodes at the middle and the end, once with each copy. Every logged loss and
evaluation must be equal to the last digit; speeds and times are not compared. A copy's own entry point
is used for it: qdc.py (scripts/durable.py where qdc.py has no --holdout), or for QT code's switches
`qdc.py --qt-code all` (a copy from before scripts/qt_code.py) or scripts/qt_code.py. Exit 0 when all
are equal.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import os
import re
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ("qdc", "qt", "dc", "bc", "dc-select", "qt-code")
SKIP = {"steps_per_s", "eval_seconds"}


def command(copy: str, method: str, steps: int, out: str) -> list:
    args = [
        "--env",
        "maze2d-umaze",
        "--seed",
        "0",
        "--steps",
        str(steps),
        "--holdout",
        "0.02",
        "--log-every",
        "50",
        "--eval-every",
        str(steps // 2),
        "--eval-episodes",
        "2",
        "--out-dir",
        out,
        "--run-name",
        method,
    ]
    if method != "qt-code":  # a copy whose qdc.py has no --holdout keeps it in scripts/durable.py
        own = re.search(r"^    holdout: ", open(os.path.join(copy, "qdc.py")).read(), re.M)
        entry = os.path.join(copy, "qdc.py") if own else os.path.join(copy, "scripts", "durable.py")
        return [sys.executable, entry, "--method", method] + args
    script = os.path.join(copy, "scripts", "qt_code.py")
    entry = [script] if os.path.isfile(script) else [os.path.join(copy, "qdc.py")]
    return [sys.executable] + entry + ["--method", "qdc", "--qt-code", "all"] + args


def run(copy: str, method: str, steps: int, out: str) -> list:
    p = subprocess.run(
        command(copy, method, steps, out),
        capture_output=True,
        text=True,
        cwd=copy,
        env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"),
    )
    if p.returncode:
        raise RuntimeError(f"{method} in {copy} failed: {p.stderr.strip().splitlines()[-3:]}")
    with open(os.path.join(out, method, "log.csv")) as f:
        return list(csv.DictReader(f))


def compare(a: list, b: list, prefix: bool = False) -> list:
    """The differences between two logs, as text lines (none: equal); prefix: only the rows both reached."""
    if prefix:
        a, b = a[: min(len(a), len(b))], b[: min(len(a), len(b))]
    if len(a) != len(b):
        return [f"{len(a)} rows against {len(b)}"]
    out = []
    for ra, rb in zip(a, b):
        for k in sorted((set(ra) | set(rb)) - SKIP):
            if ra.get(k, "") != rb.get(k, ""):
                out.append(f"step {ra.get('step')}: {k} {ra.get(k)!r} against {rb.get(k)!r}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frozen", default="", help="the repository copy to compare with")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--only", default="", help="comma-separated methods (default: all)")
    ap.add_argument("-j", type=int, default=1, help="runs at once (one thread each)")
    ap.add_argument(
        "--frozen-logs",
        default="",
        help="a folder of the frozen copy's finished runs (METHOD/log.csv) "
        "from an earlier call, read instead of running them again",
    )
    ap.add_argument(
        "--compare",
        nargs=2,
        metavar=("FROZEN_DIR", "HERE_DIR"),
        help="only compare two folders of "
        "runs (METHOD/log.csv) already made, on the rows both reached (runs stopped early)",
    )
    a = ap.parse_args(argv)
    if a.compare:
        for m in METHODS:
            logs = [
                list(csv.DictReader(open(os.path.join(d, m, "log.csv"))))
                if os.path.isfile(os.path.join(d, m, "log.csv"))
                else []
                for d in a.compare
            ]
            n = min(map(len, logs))
            diff = compare(*logs, prefix=True)
            print(
                f"{m:<10} {'equal' if not diff else 'DIFFERENT'} on the {n} rows both reached (to step "
                f"{logs[0][n - 1]['step'] if n else 0}), {sum(1 for r in logs[1][:n] if r.get('eval_score'))} "
                "evaluations" + "".join(f"\n    {d}" for d in diff[:10])
            )
        return 0
    if not a.frozen:
        ap.error("--frozen DIR: the repository copy to compare with")
    methods = [m for m in METHODS if not a.only or m in a.only.split(",")]
    tmp = tempfile.mkdtemp(prefix="qdc-equality-")
    copies = (("here", REPO),) if a.frozen_logs else (("frozen", a.frozen), ("here", REPO))
    jobs = {
        (copy, m): (copy, m, a.steps, os.path.join(tmp, name))
        for name, copy in copies
        for m in methods
    }
    with concurrent.futures.ThreadPoolExecutor(a.j) as pool:
        logs = dict(zip(jobs, pool.map(lambda args: run(*args), jobs.values())))
    for m in methods if a.frozen_logs else ():
        with open(os.path.join(a.frozen_logs, m, "log.csv")) as f:
            logs[(a.frozen, m)] = list(csv.DictReader(f))
    bad = 0
    for m in methods:
        diff = compare(logs[(a.frozen, m)], logs[(REPO, m)])
        rows = len(logs[(REPO, m)])
        evals = sum(1 for r in logs[(REPO, m)] if r.get("eval_score"))
        print(
            f"{m:<10} {'equal' if not diff else 'DIFFERENT'}: {rows} rows, {evals} evaluations"
            + "".join(f"\n    {d}" for d in diff[:10])
        )
        bad += bool(diff)
    print(f"runs in {tmp}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
