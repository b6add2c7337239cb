"""qdc.py's run, made to lose as little as possible to a kill -9: what the grid driver runs.

    python scripts/durable.py [qdc.py's options] [--holdout 0.02] [--checkpoint-minutes 10]
    python scripts/durable.py --resume RUN_DIR            # also a run written by an older qdc.py
    python scripts/durable.py --eval-only CKPT [...]

It is qdc.py's own training loop (qdc.train) on a subclass of its qdc.Run, with three additions:
- timed checkpoints: after a logged row, a checkpoint when the last one is older than
  --checkpoint-minutes, so a run killed without warning loses at most that much training;
- pending rows: the checkpoint saved just before an evaluation holds that row's loss sums. A run
  killed during the evaluation resumes by making it and writing the row, so its log equals an
  uninterrupted run's; plain qdc.py would redo the steps since the last checkpoint instead, which
  gives the same rows at more cost;
- --holdout F: floor(F · n_traj) trajectories (the same for every seed) are kept out of training,
  and the critic's TD error on 512 fixed windows of them is logged as td_heldout at every row. A
  diagnostic of the critic (grids A, B and qt-code ran with 0.02); the paper trains on all data.
Checkpoints of qdc.py's previous format (qdc-checkpoint-2, with a separate `settings` dict) are
read too, so runs started by an older copy resume or evaluate here.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import qdc  # noqa: E402


@dataclasses.dataclass
class DurableConfig(qdc.Config):
    holdout: float = qdc.opt(0.0, "fraction of trajectories kept out of training; the critic's TD error on "
                                  "their windows is logged as td_heldout (the paper: 0)")

    def __post_init__(self):
        if not 0 <= self.holdout <= 0.5:
            raise ValueError(f"--holdout {self.holdout}: must lie in [0, 0.5] (a fraction of the trajectories)")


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
    p = os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path
    if os.path.isfile(p):
        raw = torch.load(p, map_location="cpu", weights_only=True)
        if isinstance(raw, dict) and raw.get("format") == "qdc-checkpoint-2":
            return upgrade(raw)
    return qdc.load_checkpoint(path)


def hold_out(ds: qdc.Dataset, fraction: float) -> torch.Tensor:
    """Keep floor(fraction · n_traj) trajectories (at most all but one; the same for every seed) out of
    ds's training rows; returns the held-out rows."""
    starts = torch.unique(ds.start_of).cpu().numpy()
    traj_of = np.searchsorted(starts, ds.start_of.cpu().numpy())                # [N] trajectory of each row
    held = np.random.default_rng(0).permutation(len(starts))[:min(int(fraction * len(starts)), len(starts) - 1)]
    is_held = np.isin(traj_of, held)
    dev = ds.states.device
    ds.train_rows = torch.as_tensor(np.flatnonzero(~is_held), device=dev)
    return torch.as_tensor(np.flatnonzero(is_held), device=dev)


@torch.no_grad()
def td_error(agent: qdc.QDC, b: dict) -> torch.Tensor:
    """Eq. (7)'s loss without a step: the critic's TD error on windows `b`."""
    with agent.autocast:
        q = agent.critic(b["states"], b["actions"]).float()
    return qdc.critic_loss(q, agent.critic_targets(b), b["mask"], b["terminal"])


class DurableRun(qdc.Run):
    """qdc.Run with timed checkpoints (every `minutes`, after a row), pending rows and the held-out TD error."""
    LOSSES = qdc.Run.LOSSES + ("td_heldout",)
    minutes = 10.0

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.t_ckpt, self.held = time.time(), None
        if getattr(self.cfg, "holdout", 0) > 0 and len(rows := hold_out(self.ds, self.cfg.holdout)):
            gen = torch.Generator(device=self.ds.states.device).manual_seed(0)
            self.held = self.ds.sample(512, self.cfg.K, gen, rows=rows) if self.cfg.critic else None

    def checkpoint(self, step: int, **extra):
        super().checkpoint(step, **extra)
        self.t_ckpt = time.time()

    def evaluate(self, step: int, pending: bool = True) -> dict:
        """The row's losses are saved first: a run killed during the evaluation resumes with this row."""
        if pending:
            self.checkpoint(step, pending=dict(sums={k: float(v) for k, v in self.sums.items()}, n_sum=self.n_sum,
                                               seconds=time.time() - self.t_row))
        return super().evaluate(step)

    def write_row(self, step: int, ev: dict | None, **extra):
        if self.held is not None:
            extra["td_heldout"] = float(td_error(self.agent, self.held))
        super().write_row(step, ev, **extra)
        if self.minutes > 0 and time.time() - self.t_ckpt >= 60 * self.minutes:
            self.checkpoint(step)

    def reopen(self, ckpt: dict):
        """A run that stopped between its pre-evaluation checkpoint and that row makes the row now, as the
        uninterrupted run made it (a copy written before the kill is dropped first)."""
        super().reopen(ckpt)
        if not (pending := ckpt.get("pending")):
            return
        self.write_log(self.start - 1)
        self.sums, self.n_sum, self.t_row = pending["sums"], pending["n_sum"], time.time() - pending["seconds"]
        evaluates = pending.get("evaluate", True) and self.can_eval     # older pending rows say whether they do
        self.write_row(self.start, self.evaluate(self.start, pending=False) if evaluates else None)
        self.checkpoint(self.start)          # the row is written: a later resume must not make it again


def main(argv=None, cls=DurableConfig, agent_cls=None):
    """qdc.py's command line on DurableRun; --checkpoint-minutes belongs to the process, not to the run."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--checkpoint-minutes", type=float, default=10.0)
    own, rest = ap.parse_known_args(sys.argv[1:] if argv is None else argv)
    if own.checkpoint_minutes < 0:
        raise ValueError(f"--checkpoint-minutes {own.checkpoint_minutes}: must be 0 or more")
    DurableRun.minutes = own.checkpoint_minutes
    return qdc.cli(rest, cls=cls, agent_cls=agent_cls, load=load, main=functools.partial(qdc.main, run_cls=DurableRun))


if __name__ == "__main__":
    qdc.run_cli(main)
