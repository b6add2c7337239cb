"""qdc.py's run made to lose as little as possible: resume, --eval-only, signals, timed checkpoints.

    python scripts/durable.py [qdc.py's options] [--holdout 0.02] [--checkpoint-minutes 10]
    python scripts/durable.py --resume RUN_DIR [options]   # also a run written by an older qdc.py
    python scripts/durable.py --eval-only CKPT [--n-candidates 1 ...] [--seed S]

It is qdc.py's own training loop (qdc.train) on a subclass of its qdc.Run, with these additions:
- --resume RUN_DIR continues a run from its checkpoint with identical losses: the weights,
  optimizers, RNG states, step and last evaluation come back, and log.csv loses the rows after
  the checkpoint. The run's saved config is used; flags given on top may change only RESUMABLE
  fields, and a run whose data now resolve to another source is refused;
- Ctrl-C or SIGTERM finish the step, write a row, save a checkpoint and exit 130 (a second signal
  aborts at once);
- timed checkpoints: after a logged row, a checkpoint when the last one is older than
  --checkpoint-minutes, so a run killed without warning loses at most that much training;
- pending rows: the checkpoint saved just before an evaluation holds that row's loss sums. A run
  killed during the evaluation resumes by making it and writing the row, so its log equals an
  uninterrupted run's;
- a new run's folder is claimed atomically, so two runs started in the same second never share
  one;
- --holdout F: floor(F · n_traj) trajectories (the same for every seed) are kept out of training,
  and the critic's TD error on 512 fixed windows of them is logged as td_heldout at every row. A
  diagnostic of the critic (grids A, B and qt-code ran with 0.02); the paper trains on all data;
- --eval-only CKPT: one JSON line, the checkpoint's policy evaluated from the run's own start
  states (or --seed S), its inference rule changed by INFERENCE_FIELDS' flags.
Checkpoints of qdc.py's previous format (qdc-checkpoint-2, with a separate `settings` dict) are
read too, so runs started by an older copy resume or evaluate here.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import io
import json
import os
import pathlib
import signal
import sys
import threading
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import data  # noqa: E402
import qdc  # noqa: E402

# fields a resumed run may take from the command line; the rest must equal the saved config
RESUMABLE = {"steps", "eval_every", "eval_episodes", "log_every", "device", "out_dir", "run_name"}
RESUMABLE |= {"download"}
# fields --eval-only may change: the inference rule
INFERENCE_FIELDS = ("n_candidates", "critic_rtg", "rtg_noise", "targets", "eval_actor")


@dataclasses.dataclass
class DurableConfig(qdc.Config):
    holdout: float = qdc.option(0.0, "fraction of trajectories kept out of training (paper: 0)")

    def __post_init__(self):
        if not 0 <= self.holdout <= 0.5:
            raise ValueError(f"--holdout {self.holdout}: must lie in [0, 0.5] (a fraction)")


# ── checkpoints ───────────────────────────────────────────────────────────────────────────────
def upgrade(ckpt: dict) -> dict:
    """A qdc-checkpoint-2 checkpoint as qdc-checkpoint-3: its settings folded into its config."""
    if ckpt.get("format") != "qdc-checkpoint-2":
        return ckpt
    c = dict(ckpt["config"])
    s = ckpt["settings"]
    if c.pop("qt_code", ""):
        raise ValueError(
            "this checkpoint trained with --qt-code; continue it with scripts/qt_code.py"
        )
    c.pop("checkpoint_minutes", None)
    if "lr_schedule" not in c and c["method"] == "dc":  # before DC's own recipe, "dc" was bc
        c["method"] = "bc"
    c.update(eta=s["eta"], grad_clip=s["grad_clip"], K=s["K"], lr_period=s["lr_period"])
    c.update(rtg_scale=s["rtg_scale"], targets=tuple(s["targets"]))
    return dict(ckpt, format=qdc.CKPT_FORMAT, config=c)


def load_checkpoint(path: str) -> dict:
    """The checkpoint in run folder `path`, or in the file `path` (either format)."""
    if os.path.isdir(path):
        path = os.path.join(path, "checkpoint.pt")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}; pass a run folder holding checkpoint.pt")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(
            f"{path} is not a readable qdc checkpoint ({type(e).__name__}: {e})"
        ) from None
    if isinstance(ckpt, dict):
        ckpt = upgrade(ckpt)
    if not isinstance(ckpt, dict) or ckpt.get("format") != qdc.CKPT_FORMAT:
        raise ValueError(
            f"{path} is not a {qdc.CKPT_FORMAT} checkpoint (another program or version)"
        )
    return ckpt


def config_from(d: dict, config_type=DurableConfig):
    """A config from a saved dict (a checkpoint's); fields it does not know are dropped."""
    c = config_type(**{k: v for k, v in d.items() if k in config_type.__dataclass_fields__})
    if c.targets is not None:
        c.targets = tuple(c.targets)
    return c


# ── the run ───────────────────────────────────────────────────────────────────────────────────
def hold_out(ds: qdc.Dataset, fraction: float) -> torch.Tensor:
    """Keep floor(fraction · n_traj) trajectories (at most all but one; the same for every seed)
    out of ds's training rows; returns the held-out rows."""
    starts = torch.unique(ds.start_of).cpu().numpy()
    traj_of = np.searchsorted(starts, ds.start_of.cpu().numpy())  # [N] trajectory of each row
    n_held = min(int(fraction * len(starts)), len(starts) - 1)
    held = np.random.default_rng(0).permutation(len(starts))[:n_held]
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


class Stopped(Exception):
    """Raised by DurableRun.step after a signal, once the checkpoint (and the losses since the last
    row, which it carries) are saved."""


class DurableRun(qdc.Run):
    """qdc.Run with stop requests, timed checkpoints, pending rows and the held-out TD error."""

    LOSSES = qdc.Run.LOSSES + ("td_heldout",)
    SHOWN = qdc.Run.SHOWN + ("td_heldout",)
    minutes = 10.0  # --checkpoint-minutes

    def __init__(self, cfg):
        super().__init__(cfg)
        self.t_ckpt = time.time()
        self.held = None
        self.stop = []  # filled by stop_requests()
        self.pending = None  # the next checkpoint's pending row
        if getattr(self.cfg, "holdout", 0) > 0:
            rows = hold_out(self.ds, self.cfg.holdout)
            if len(rows) and self.cfg.critic:
                gen = torch.Generator(device=self.ds.states.device).manual_seed(0)
                # the same data, its windows starting in the held-out trajectories only
                held_out = copy.copy(self.ds)
                held_out.train_rows = rows
                self.held = held_out.sample(512, self.cfg.K, gen)

    def step(self):
        """qdc.Run.step, unless a signal asked to stop: then a checkpoint is saved at the last step
        made, carrying the losses summed since the last row, and Stopped is raised. The resumed
        run adds its steps to them, so its next row is the one the uninterrupted run writes (no
        row off the schedule). The step before has had its scheduled row, evaluation and
        checkpoint."""
        if self.stop:
            step = self.agent.step_count
            if self.n_sum:
                self.checkpoint_pending(step, carry=True)
            else:
                self.checkpoint(step)
            raise Stopped(step)
        super().step()

    def checkpoint_contents(self, step: int) -> dict:
        contents = super().checkpoint_contents(step)
        if self.pending:
            contents["pending"] = self.pending
        return contents

    def checkpoint(self, step: int):
        super().checkpoint(step)
        self.t_ckpt = time.time()

    def start_clock(self):
        super().start_clock()
        # the training time of steps carried over a stop counts in the next row's steps/s
        self.t_row -= getattr(self, "carried_seconds", 0.0)
        self.carried_seconds = 0.0

    def checkpoint_pending(self, step: int, **kind):
        """A checkpoint at `step` that carries the losses summed since the last row (its pending
        row, of `kind`: carry=True for a stop between rows), and only this one."""
        sums = {k: float(v) for k, v in self.sums.items()}
        seconds = time.time() - self.t_row
        self.pending = dict(sums=sums, n_sum=self.n_sum, seconds=seconds, **kind)
        try:
            self.checkpoint(step)
        finally:
            self.pending = None

    def evaluate(self, step: int, pending: bool = True) -> dict:
        """The row's losses are saved first: a run killed during the evaluation resumes with it."""
        if pending:
            self.checkpoint_pending(step)
        return super().evaluate(step)

    def mean_losses(self) -> dict:
        losses = super().mean_losses()
        if self.held is not None:
            losses["td_heldout"] = float(td_error(self.agent, self.held))
        return losses

    def write_row(self, step: int, ev: dict | None):
        super().write_row(step, ev)
        if self.minutes > 0 and time.time() - self.t_ckpt >= 60 * self.minutes:
            self.checkpoint(step)

    def write_log(self, last: int):
        """log.csv anew: its header, then the old log's rows up to step `last`."""
        log = pathlib.Path(self.run_dir, "log.csv")
        rows = []
        if log.exists():
            rows = [
                r for r in csv.DictReader(log.read_text().splitlines()) if int(r["step"]) <= last
            ]
        text = io.StringIO()
        writer = csv.DictWriter(text, self.fields)
        writer.writeheader()
        writer.writerows(rows)
        data.write_atomic(str(log), text.getvalue())

    def reopen(self, run_dir: str, ckpt: dict):
        """Continue from checkpoint `ckpt` of the run in run_dir (weights, optimizers, RNG states,
        step, last evaluation); log rows after it go. A run that stopped between its
        pre-evaluation checkpoint and that row makes the row now, as the uninterrupted run did."""
        self.run_dir = run_dir
        self.agent.load_state_dict(ckpt["agent"])
        self.gen.set_state(ckpt["rng"]["sample"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if "cuda" in ckpt["rng"]:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], self.device)
        self.start = ckpt["step"]
        self.last_eval = ckpt["last_eval"] or None
        self.write_log(self.start)
        pending = ckpt.get("pending")
        if not pending:
            return
        if pending.get("carry"):
            # a stop between rows: its steps' losses go on into the next scheduled row, and
            # their training time into that row's steps/s (start_clock)
            self.sums = pending["sums"]
            self.n_sum = pending["n_sum"]
            self.carried_seconds = pending["seconds"]
            return
        self.write_log(self.start - 1)  # a copy of the row written before the kill goes
        self.sums = pending["sums"]
        self.n_sum = pending["n_sum"]
        self.t_row = time.time() - pending["seconds"]
        evaluates = pending.get("evaluate", True) and self.can_eval  # older rows say so
        self.write_row(self.start, self.evaluate(self.start, pending=False) if evaluates else None)
        self.checkpoint(self.start)  # the row is written: a later resume must not make it again


@contextlib.contextmanager
def stop_requests(stop: list):
    """Ctrl-C or SIGTERM fill `stop`: training stops after its step. A second signal aborts."""

    def request(signum, frame):
        if stop:
            raise KeyboardInterrupt
        print("\nstopping after this step; a checkpoint will be saved (again to abort)", flush=True)
        stop.append(signum)

    old = {}
    if threading.current_thread() is threading.main_thread():  # signals reach only it
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, request)
    try:
        yield stop
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def new_run_dir(cfg) -> str:
    """A fresh run folder: a --run-name that holds a run is refused; a default name gets -2, -3, …
    when another run claimed it first (os.makedirs fails on a folder that exists)."""
    if cfg.run_name:
        return qdc.new_run_dir(cfg)
    stem = os.path.join(
        cfg.out_dir, f"{os.path.basename(cfg.dataset) or cfg.env}-{cfg.method}-s{cfg.seed}"
    )
    stem += time.strftime("-%Y%m%d-%H%M%S")
    for path in [stem] + [f"{stem}-{i}" for i in range(2, 1000)]:
        with contextlib.suppress(FileExistsError):
            os.makedirs(path)
            return path
    raise ValueError(f"no free run folder named {stem}-N; pass --run-name")


def check_resumable(cfg, saved: dict, ckpt: dict, resume: str):
    """Refuse a resume that would change the run: flags outside RESUMABLE that differ from the
    saved config, or fewer steps than it has made."""
    diff = []
    for k, v in saved.items():
        if k not in RESUMABLE and getattr(cfg, k, v) not in (None, v):
            diff.append(f"{k}={v!r} (given {getattr(cfg, k)!r})")
    # a field the saved run did not have (--holdout on a run plain qdc.py wrote) can only be off
    for f in dataclasses.fields(cfg):
        given = getattr(cfg, f.name)
        if f.name not in saved and f.name not in RESUMABLE and given != f.default:
            diff.append(f"{f.name} unset (given {given!r})")
    if diff:
        raise ValueError(
            f"the run in {resume} was trained with another config: {', '.join(sorted(diff))}; "
            "resume it as it was or start anew"
        )
    if cfg.steps < ckpt["step"]:
        raise ValueError(
            f"the run in {resume} is at step {ckpt['step']}; --steps {cfg.steps} cannot shorten it"
        )


def main(cfg, resume: str = "", ckpt: dict | None = None, run_type=DurableRun) -> dict:
    """Train cfg (or continue the run in folder `resume`) with DurableRun: summary.json's contents,
    or {"interrupted": True, ...} when a signal stopped it."""
    if resume:
        ckpt = ckpt or load_checkpoint(resume)
        saved = ckpt["config"]
        check_resumable(cfg, saved, ckpt, resume)
        cfg = config_from(saved | {k: getattr(cfg, k) for k in RESUMABLE}, type(cfg))
    run = run_type(cfg)
    if resume:
        # the sampling generator and dropout's draws belong to one device type
        trained_on = ckpt.get("device", run.device.type)
        if trained_on != run.device.type:
            raise ValueError(
                f"the run in {resume} trained on {trained_on}, and --device {cfg.device} gives "
                f"{run.device.type}: its random streams cannot continue there; resume it with "
                f"--device {trained_on}"
            )
        was = (ckpt["source"]["name"], ckpt["source"]["origin"])
        if was != (run.source.name, run.source.origin):
            raise ValueError(
                f"the run in {resume} was trained on {was[0]} ({was[1]} data) but "
                f"{run.source.name} now resolves to {run.source.origin} data; restore that data"
            )
        build = ckpt["source"].get("build", "")
        if build and build != run.source.build:
            raise ValueError(
                f"the run in {resume} was trained on build {build} of {was[0]}, but "
                f"{run.source.path} now holds build {run.source.build}; restore the file it was "
                "trained on, or start a new run"
            )
        run_dir = resume if os.path.isdir(resume) else os.path.dirname(os.path.abspath(resume))
        run.reopen(run_dir, ckpt)
    else:
        run.begin(new_run_dir(cfg))
    with stop_requests(run.stop):
        try:
            return qdc.train(run)
        except Stopped as stopped:
            step = stopped.args[0]
    print(
        f"stopped at step {step}; continue with:  python scripts/durable.py --resume {run.run_dir}"
    )
    return dict(interrupted=True, step=step, run_dir=run.run_dir)


# ── --eval-only ───────────────────────────────────────────────────────────────────────────────
def load_agent(path: str, device="auto", ckpt=None, agent_type=qdc.QDC, **inference):
    """(checkpoint, agent ready to act, source, state stats), the rule changed by `inference`."""
    ckpt = ckpt or load_checkpoint(path)
    bad = sorted(set(inference) - set(INFERENCE_FIELDS))
    if bad:
        raise ValueError(
            f"--eval-only can change only {', '.join(INFERENCE_FIELDS)}, not {', '.join(bad)}"
        )
    cfg = dataclasses.replace(config_from(ckpt["config"], qdc.Config), **inference)
    sd = ckpt["agent"]["actor"]
    state_dim = sd["embed_state.weight"].shape[1]
    act_dim = sd["embed_action.weight"].shape[1]
    agent = agent_type(cfg, state_dim, act_dim, ckpt["max_ep_len"], qdc.pick_device(device))
    agent.load_state_dict({k: ckpt["agent"][k] for k in qdc.QDC.NETS})
    source = data.Source(**ckpt["source"])
    if source.env_id is None:
        raise ValueError(f"{path}: its dataset {source.name} has no evaluation env")
    stats = (ckpt["state_mean"].numpy(), ckpt["state_std"].numpy())
    return ckpt, agent, source, stats


def evaluate_checkpoint(path: str, episodes: int = 10, seed: int | None = None, **load) -> dict:
    """--eval-only: one JSON line; by default from the run's own start states."""
    ckpt, agent, source, stats = load_agent(path, **load)
    if seed is None:
        seed = qdc.eval_seed(agent.cfg.seed)
    print(
        f"evaluating {path} (step {ckpt['step']}) on {episodes} episodes of {source.env_id}",
        file=sys.stderr,
        flush=True,
    )
    out = qdc.evaluate(agent, source, stats, episodes, seed)
    rule = {k: getattr(agent.cfg, k) for k in INFERENCE_FIELDS}
    head = dict(
        checkpoint=path, step=ckpt["step"], env=source.name, origin=source.origin, seed=seed
    )
    print(json.dumps(head | dict(inference=rule) | out))
    return out


# ── command line ──────────────────────────────────────────────────────────────────────────────
def cli(argv=None, config_type=DurableConfig, agent_type=qdc.QDC, run_type=DurableRun) -> dict:
    """The command line: qdc.py's flags (config_type's fields) plus --resume, --eval-only and
    --checkpoint-minutes. A new run takes the method's preset under the flags given; --resume the
    run's saved config under them. (scripts/qt_code.py passes its own config, agent and run.)"""
    p = config_type.arg_parser()
    p.add_argument(
        "--resume", default="", metavar="RUN_DIR", help="continue the run in this folder"
    )
    fields = ", ".join("--" + k.replace("_", "-") for k in INFERENCE_FIELDS)
    p.add_argument(
        "--eval-only",
        default="",
        metavar="CKPT",
        help=f"evaluate a checkpoint and exit (it may change {fields}; --seed: other start states)",
    )
    p.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=10.0,
        help="a checkpoint after a row when the last is older than this (0: only at evaluations)",
    )
    given = vars(p.parse_args(argv))
    resume = given.pop("resume")
    path = given.pop("eval_only")
    minutes = given.pop("checkpoint_minutes")
    if minutes < 0:
        raise ValueError(f"--checkpoint-minutes {minutes}: must be 0 or more")
    run_type.minutes = minutes
    if path and resume:
        raise ValueError(
            f"--eval-only {path} and --resume {resume}: give one (--eval-only evaluates a "
            "checkpoint and trains nothing)"
        )
    if path:
        episodes = given.pop("eval_episodes", 10)
        seed = given.pop("seed", None)
        device = given.pop("device", "auto")
        ckpt = load_checkpoint(path)
        return evaluate_checkpoint(
            path, episodes, seed, device=device, ckpt=ckpt, agent_type=agent_type, **given
        )
    ckpt = load_checkpoint(resume) if resume else None
    if ckpt:
        cfg = config_from(ckpt["config"] | given, config_type)
    else:
        method = given.pop("method", "qdc")
        cfg = config_type(**(qdc.preset(method, given.get("env", "")) | given))
    if not cfg.dataset:
        cfg.env = data.canonical(cfg.env)  # unknown names fail here, with the closest matches
    return main(cfg, resume, ckpt, run_type)


if __name__ == "__main__":
    qdc.run_cli(cli)
