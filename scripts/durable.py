"""qdc.py's run, made to lose as little as possible to a kill -9: what the grid driver runs.

    python scripts/durable.py [qdc.py's options] [--checkpoint-minutes 10]
    python scripts/durable.py --resume RUN_DIR            # also a run written by an older qdc.py
    python scripts/durable.py --eval-only CKPT [...]

It is qdc.py's own training loop (qdc.train) with two additions, through its before_eval and
after_row hooks:
- timed checkpoints: after a logged row, a checkpoint when the last one is older than
  --checkpoint-minutes, so a run killed without warning loses at most that much training;
- pending rows: the checkpoint saved just before an evaluation (and before the last step's row)
  holds that row's loss sums. A run killed during the evaluation resumes by making it and writing
  the row, so its log equals an uninterrupted run's; plain qdc.py would redo the steps since
  the last evaluation instead, which gives the same rows at more cost.
Checkpoints of qdc.py's previous format (qdc-checkpoint-2, with a separate `settings` dict) are
read too, so runs started by an older copy resume or evaluate here.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import qdc  # noqa: E402


def upgrade(ckpt: dict) -> dict:
    """A qdc-checkpoint-2 checkpoint as qdc-checkpoint-3: its settings folded into its one config."""
    if ckpt.get("format") != "qdc-checkpoint-2":
        return ckpt
    c, s = dict(ckpt["config"]), ckpt["settings"]
    if c.pop("qt_code", ""):
        raise ValueError("this checkpoint trained with --qt-code; continue it with scripts/qt_code.py's own copy")
    c.pop("checkpoint_minutes", None)
    if "lr_schedule" not in c and c["method"] == "dc":   # before DC's own recipe, "dc" was today's bc
        c["method"] = "bc"
    c.update(eta=s["eta"], grad_clip=s["grad_clip"], K=s["K"], lr_period=s["lr_period"], rtg_scale=s["rtg_scale"],
             targets=tuple(s["targets"]))
    return dict(ckpt, format=qdc.CKPT_FORMAT, config=c)


def load(path: str) -> dict:
    """qdc.load_checkpoint, also for the previous format."""
    p = qdc.ckpt_path_of(path)
    if os.path.isfile(p):
        raw = torch.load(p, map_location="cpu", weights_only=True)
        if isinstance(raw, dict) and raw.get("format") == "qdc-checkpoint-2":
            return upgrade(raw)
    return qdc.load_checkpoint(path)


class Durable:
    """The two hooks: a pending row before each evaluation, a timed checkpoint after other rows."""

    def __init__(self, minutes: float):
        self.minutes, self.t_ckpt = minutes, time.time()

    def before_eval(self, run: qdc.Run, step: int, evaluate: bool):
        busy = time.time() - run.t_row - (run.eval_seconds - run.eval_at_row)
        run.checkpoint(step, pending=dict(sums={k: float(v) for k, v in run.sums.items()}, n_sum=run.n_sum,
                                          seconds=busy, evaluate=evaluate))
        self.t_ckpt = time.time()          # qdc.train checkpoints again after the evaluation's row

    def after_row(self, run: qdc.Run, step: int):
        """At a logged step only, so a resumed run's rows average the same steps as the uninterrupted run's."""
        if self.minutes > 0 and time.time() - self.t_ckpt >= 60 * self.minutes:
            run.checkpoint(step)
            self.t_ckpt = time.time()


def write_pending_row(run: qdc.Run, pending: dict):
    """The row of a run that stopped between its pre-evaluation checkpoint and that row: made now, as
    the uninterrupted run made it (a copy written before the kill is dropped first)."""
    log = os.path.join(run.run_dir, "log.csv")
    qdc.write_log(log, [r for r in csv.DictReader(open(log)) if int(r["step"]) < run.start])
    held = run.ds.heldout_windows(512, run.cfg.K) if run.cfg.critic else None
    run.write_row(run.start, run.evaluate(run.start) if pending["evaluate"] else None, held,
                  sums=pending["sums"], n_sum=pending["n_sum"], seconds=pending["seconds"])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--checkpoint-minutes", type=float, default=10.0)
    own, rest = ap.parse_known_args(argv)
    if own.checkpoint_minutes < 0:
        raise ValueError(f"--checkpoint-minutes {own.checkpoint_minutes}: must be 0 or more")
    given, extra = qdc.parse_args(rest)
    if extra["eval_only"]:
        inference = {k: v for k, v in given.items() if k not in ("eval_episodes", "device", "seed")}
        return qdc.evaluate_checkpoint(extra["eval_only"], given.get("eval_episodes", 10), given.get("seed"),
                                       given.get("device", "auto"), inference=inference, ckpt=load(extra["eval_only"]))
    ckpt = None
    if extra["resume"] and os.path.isfile(qdc.ckpt_path_of(extra["resume"])):
        ckpt = load(extra["resume"])
        cfg = qdc.config_from(ckpt["config"] | given)
    elif extra["resume"]:
        cfg = qdc.config_from(qdc.saved_config(extra["resume"]) | given)
    else:
        cfg = qdc.method_config(given.pop("method", "qdc"), **given)
    if not cfg.dataset:
        cfg.env = qdc.data.canonical(cfg.env)
    run = qdc.setup_run(cfg, extra["resume"], ckpt=ckpt)
    t0, ev0 = time.time(), run.eval_seconds
    if ckpt and ckpt.get("pending"):
        write_pending_row(run, ckpt["pending"])
        run.checkpoint(run.start)          # the row is written: a later resume must not make it again
    hooks = Durable(own.checkpoint_minutes)
    stopped = qdc.train(run, hooks.before_eval, hooks.after_row)
    if stopped is not None:
        print(f"stopped at step {stopped}; continue with:  python scripts/durable.py --resume {run.run_dir}")
        return dict(interrupted=True, step=stopped, run_dir=run.run_dir)
    return qdc.finish(run, time.time() - t0 - (run.eval_seconds - ev0))


if __name__ == "__main__":
    try:
        result = main()
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        sys.exit(f"error: {e}")
    if isinstance(result, dict) and result.get("interrupted"):
        sys.exit(130)
