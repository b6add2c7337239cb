"""Run plumbing for qdc.py: option checks, run folders, checkpoints, logs, resuming and
--eval-only. Not the algorithm (that is qdc.py, in the paper's order) and not a script:
qdc.py imports it when a run starts. Everything here checks before training starts or
writes atomically, so a run fails early and loses nothing.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import signal
import time
from dataclasses import dataclass

import numpy as np
import torch

import qdc
from qdc import CKPT_FORMAT, QDC, Config, Dataset, build

# Fields that may differ when a run is resumed (they do not change the training done so far;
# a larger --steps extends the run, and the LR schedule does not depend on it).
RESUMABLE_FIELDS = {"steps", "eval_every", "eval_episodes", "log_every", "device", "out_dir", "run_name",
                    "download", "checkpoint_minutes"}
# Options added after some checkpoints were written, each with the value that trains exactly as
# the code before it did: a checkpoint without one resumes as if given that value.
ADDED_OPTIONS = {"qt_code": "", "eval_actor": "target", "lr_schedule": "cosine", "warmup_steps": 10_000, "init": "torch"}
LOG_FIELDS = ["step", "critic", "bc", "q", "alpha", "q_mean", "q_pi", "td_heldout", "steps_per_s", "eval_score", "eval_return",
              "eval_success", "eval_length", "eval_steps_to_goal", "eval_chosen", "eval_score_se", "eval_seconds"]
# log.csv column <- key of the evaluation's result (eval_chosen is written from its "chosen" shares)
EVAL_COLUMNS = dict(eval_score="score", eval_return="return_mean", eval_success="success_rate", eval_length="length_mean",
                    eval_steps_to_goal="steps_to_goal", eval_score_se="score_se", eval_seconds="seconds")


def eval_seed(cfg: Config, step: int) -> int:
    """The seed of a run's evaluations (their episodes use this + 0, 1, ...): the same start states at
    every step, so a curve's changes are the policy's and not its start states'; distinct across training
    seeds (up to 1000 episodes) and shared across methods at one seed. `step` is unused since grids M on;
    grids A and B used seed + 10000 + step."""
    return 10_000 + 1_000 * cfg.seed


def check_config(cfg: Config):
    """Every option is checked before anything is built: one line per problem, naming the fix."""
    bad = []
    for k in ("steps", "batch_size", "log_every", "embed_dim", "n_layers", "conv_window", "n_candidates",
              "ema_every"):
        if getattr(cfg, k) < 1:
            bad.append(f"--{k.replace('_', '-')} {getattr(cfg, k)}: must be a positive integer")
    for k in ("eval_every", "eval_episodes", "lr_period", "ema_start", "checkpoint_minutes", "warmup_steps"):
        if getattr(cfg, k) < 0:
            bad.append(f"--{k.replace('_', '-')} {getattr(cfg, k)}: must be 0 or more")
    if cfg.K < 0 or cfg.K == 1:
        bad.append(f"--K {cfg.K}: a window needs at least 2 steps for Eq. (7); give K >= 2, or 0 for the table")
    for k, lo, hi in (("gamma", 0, 1), ("tau", 0, 1)):
        if not lo < getattr(cfg, k) <= hi:
            bad.append(f"--{k} {getattr(cfg, k)}: must lie in ({lo}, {hi}]")
    if not 0 <= cfg.holdout <= 0.5:
        bad.append(f"--holdout {cfg.holdout}: must lie in [0, 0.5] (a fraction of the trajectories)")
    if not 0 <= cfg.ema_decay < 1 or not 0 <= cfg.dropout < 1:
        bad.append(f"--ema-decay {cfg.ema_decay} / --dropout {cfg.dropout}: each must lie in [0, 1)")
    if cfg.lr <= 0 or cfg.critic_lr <= 0 or cfg.weight_decay < 0 or cfg.rtg_noise < 0:
        bad.append("--lr and --critic-lr must be > 0; --weight-decay and --rtg-noise >= 0")
    if not (cfg.device in ("auto", "cpu", "cuda") or (cfg.device.startswith("cuda:") and cfg.device[5:].isdigit())):
        bad.append(f"--device {cfg.device!r}: use auto, cpu, cuda or cuda:N")
    if cfg.method not in qdc.METHODS:
        bad.append(f"--method {cfg.method!r}: use one of {', '.join(qdc.METHODS)}")
    if not cfg.critic and (cfg.eta != 0 or cfg.n_candidates != 1 or cfg.critic_rtg):
        bad.append("--no-critic leaves nothing to compute the Q term or score candidates: it needs --eta 0, "
                   "--n-candidates 1 and --no-critic-rtg (or --method dc or bc)")
    if cfg.eval_episodes > 1000:
        bad.append(f"--eval-episodes {cfg.eval_episodes}: at most 1000 (seed s's episodes would reach seed s + 1's)")
    if cfg.lr_schedule not in ("cosine", "warmup"):
        bad.append(f"--lr-schedule {cfg.lr_schedule!r}: use cosine (QT) or warmup (DC)")
    if cfg.lr_schedule == "warmup" and cfg.warmup_steps < 1:
        bad.append(f"--warmup-steps {cfg.warmup_steps}: --lr-schedule warmup needs at least 1")
    if cfg.init not in ("torch", "dc"):
        bad.append(f"--init {cfg.init!r}: use torch or dc")
    if cfg.mixer not in ("conv", "attention"):
        bad.append(f"--mixer {cfg.mixer!r}: use conv (QDC) or attention (QT)")
    elif cfg.mixer == "attention" and (cfg.n_heads < 1 or cfg.embed_dim % cfg.n_heads):
        bad.append(f"--n-heads {cfg.n_heads}: must divide --embed-dim {cfg.embed_dim}")
    if cfg.eval_actor not in ("target", "online"):
        bad.append(f"--eval-actor {cfg.eval_actor!r}: use target (π_θ') or online (the actor being trained)")
    unknown = qdc.qt_code(cfg) - set(qdc.QT_CODE)
    if unknown:
        bad.append(f"--qt-code {cfg.qt_code!r}: unknown {', '.join(sorted(unknown))}; use all or a "
                   f"comma-separated list of {', '.join(qdc.QT_CODE)}")
    if cfg.eval_env and not cfg.dataset:
        bad.append("--eval-env is for --dataset FILE; a named --env brings its own eval env")
    if bad:
        raise ValueError("invalid options:\n  " + "\n  ".join(bad))


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name} was asked for but torch sees no CUDA device; use --device cpu")
    return torch.device(name)


def save_checkpoint(path: str, payload: dict):
    """Atomic: written beside its destination, then moved over it; a killed writer's leftovers go."""
    from data._io import remove_stale_tmp
    remove_stale_tmp(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}; pass a run folder holding checkpoint.pt, or the file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path} is not a readable qdc checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path} is not a {CKPT_FORMAT} checkpoint (written by another program or version)")
    return ckpt


def open_source(cfg: Config):
    """The dataset and its eval env: a named dataset through data/, or any file by path.
    A file with an official D4RL (or rebuilt) name keeps that dataset's reference scores and
    per-dataset settings; --eval-env then only replaces the eval env."""
    import data  # the recipes and readers in ./data (kept out of this file)
    if not cfg.dataset:
        return data.resolve(cfg.env, download=cfg.download)
    source = data.resolve(cfg.dataset)
    if source.origin == "file":
        return data.from_path(cfg.dataset, cfg.eval_env or None)
    if cfg.eval_env.lower() == "none":
        return dataclasses.replace(source, env_id=None)
    if cfg.eval_env and cfg.eval_env != source.env_id:
        raise ValueError(f"{cfg.dataset} is the {source.origin} file of {source.name}, evaluated in "
                         f"{source.env_id} against its reference scores; drop --eval-env {cfg.eval_env} "
                         "(or rename the file to train on it as a plain file)")
    return source



def check_eval_env(source, ds):
    """Build the eval env once before training: a wrong id or size fails now, not after the run."""
    try:
        env = source.make_env()
    except Exception as e:
        raise ValueError(f"cannot build the eval env {source.env_id!r} ({type(e).__name__}: {e}); give a "
                         "gymnasium id with --eval-env, or --eval-env none to train without evaluation") from None
    if env is None:
        return
    sizes = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    env.close()
    if sizes != (ds.state_dim, ds.act_dim):
        raise ValueError(f"the eval env {source.env_id} has observations of size {sizes[0]} and actions of size "
                         f"{sizes[1]}, the data {ds.state_dim} and {ds.act_dim}; pass the env the data came "
                         "from with --eval-env (or --eval-env none)")


def new_run_dir(cfg: Config) -> str:
    """A fresh run folder. A --run-name that holds a run is refused; default names never collide."""
    if cfg.run_name:
        path = os.path.join(cfg.out_dir, cfg.run_name)
        if os.path.isdir(path) and os.listdir(path):
            raise ValueError(f"{path} already holds a run; choose another --run-name, or continue that run "
                             f"with --resume {path}")
        os.makedirs(path, exist_ok=True)
        return path
    stem = f"{cfg.env if not cfg.dataset else os.path.basename(cfg.dataset)}-{cfg.method}-s{cfg.seed}-" \
           f"{time.strftime('%Y%m%d-%H%M%S')}"
    for i in range(1, 10_000):
        path = os.path.join(cfg.out_dir, stem if i == 1 else f"{stem}-{i}")
        try:
            os.makedirs(path)         # fails if it exists: two runs started in the same second differ
            return path
        except FileExistsError:
            continue
    raise ValueError(f"no free run folder named {stem}-N in {cfg.out_dir}; pass --run-name")


def write_csv(path: str, rows: list):
    """Atomic rewrite of a log file."""
    with open(path + ".tmp", "w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(path + ".tmp", path)


def progress_line(step, total, losses, sps, last_eval) -> str:
    eta = (total - step) / max(sps, 1e-9)
    ev = "" if last_eval is None else f" | eval@{last_eval['step']} " + (
        f"{last_eval['score']:.1f}±{last_eval['score_se']:.1f}" if "score" in last_eval
        else f"R {last_eval['return_mean']:.1f}")
    ls = " ".join(f"{k} {losses[k]:.4g}" for k in ("bc", "q", "critic", "td_heldout") if k in losses)
    return f"step {step:>7}/{total} | {ls} | {sps:6.1f} steps/s | ETA {time.strftime('%H:%M:%S', time.gmtime(eta))}{ev}"


class StopRequests(list):
    """`with StopRequests() as stop:` Ctrl-C and SIGTERM append their time to `stop` (the training
    loop stops after its step); a second signal more than 2 s after the first raises KeyboardInterrupt
    (one within 2 s is a driver passing the first on). The old handlers come back on exit."""

    def request(self, signum, frame):
        if self and time.time() - self[0] > 2:
            raise KeyboardInterrupt
        if not self:
            self.append(time.time())
            print("\nstopping after this step; a checkpoint will be saved (again to abort)", flush=True)

    def __enter__(self):
        try:
            self.handlers = {sig: signal.signal(sig, self.request) for sig in (signal.SIGINT, signal.SIGTERM)}
        except ValueError:   # not the main thread: no signal handling
            self.handlers = {}
        return self

    def __exit__(self, *exc):
        for sig, h in self.handlers.items():
            signal.signal(sig, h)


@dataclass
class Run:
    """What one training run carries: its data, agent and folder, and its evaluations so far."""
    cfg: Config
    source: object
    ds: Dataset
    s: dict
    agent: QDC
    gen: torch.Generator
    run_dir: str
    start: int = 0
    best: dict | None = None
    last_eval: dict | None = None
    eval_seconds: float = 0.0
    pending: dict | None = None    # a checkpointed step whose log row is not written yet (qdc.train)

    @property
    def can_eval(self) -> bool:
        return self.source.env_id is not None and self.cfg.eval_episodes > 0

    def checkpoint(self, step: int, pending: dict | None = None):
        ds, agent = self.ds, self.agent
        save_checkpoint(os.path.join(self.run_dir, "checkpoint.pt"), dict(
            format=CKPT_FORMAT, config=dataclasses.asdict(self.cfg), step=step, agent=agent.state_dict(),
            state_mean=torch.as_tensor(ds.state_mean), state_std=torch.as_tensor(ds.state_std),
            max_ep_len=agent.actor.max_ep_len, settings=dict(self.s, targets=list(self.s["targets"])),
            source=source_record(self.source), best=self.best or {}, last_eval=self.last_eval or {},
            pending=pending or {}, rng=dict(sample=self.gen.get_state(), torch=torch.get_rng_state())))

    def evaluate(self, step: int) -> dict:
        t0, cfg = time.time(), self.cfg
        ev = qdc.evaluate(self.agent, self.source, self.s, (self.ds.state_mean, self.ds.state_std),
                      cfg.eval_episodes, eval_seed(cfg, step), cfg)
        dt = time.time() - t0
        self.last_eval, self.eval_seconds = dict(ev, step=step, seconds=round(dt, 1)), self.eval_seconds + dt
        key = "score" if "score" in ev else "return_mean"
        if self.best is None or ev[key] > self.best[key]:
            self.best = dict(self.last_eval)
        return self.last_eval

    def log(self, step: int, losses: dict, sps: float, ev: dict | None):
        """A progress line and a log.csv row (with the evaluation made at this step, if any)."""
        print(progress_line(step, self.cfg.steps, losses, sps, self.last_eval), flush=True)
        ev = ev or {}
        evals = {column: "" if ev.get(key) is None else ev[key] for column, key in EVAL_COLUMNS.items()}
        evals["eval_chosen"] = " ".join(f"{k}:{v:.3f}" for k, v in ev.get("chosen", {}).items())
        with open(os.path.join(self.run_dir, "log.csv"), "a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow(dict(losses, step=step, steps_per_s=round(sps, 2), **evals))


def setup_run(cfg: Config, resume: str = "") -> Run:
    """Check everything, then load the data, build the agent and open the run folder (or resume one)."""
    check_config(cfg)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    ckpt = load_checkpoint(ckpt_path_of(resume)) if resume else None
    if ckpt is not None:
        diff = sorted(k for k, v in ckpt["config"].items()
                      if k not in RESUMABLE_FIELDS and getattr(cfg, k, None) != v)
        unknown = sorted(k for k in set(dataclasses.asdict(cfg)) - set(ckpt["config"]) - RESUMABLE_FIELDS
                         if k not in ADDED_OPTIONS or getattr(cfg, k) != ADDED_OPTIONS[k])
        if unknown:   # options added to qdc.py after the checkpoint was written
            raise ValueError(f"the checkpoint in {resume} predates the option(s) "
                             + ", ".join("--" + k.replace("_", "-") for k in unknown)
                             + "; finish it with the qdc.py that wrote it, or start a new run")
        if diff:
            raise ValueError(f"the checkpoint in {resume} was trained with another config: "
                             + ", ".join(f"{k}={ckpt['config'][k]!r} (given {getattr(cfg, k)!r})" for k in diff)
                             + "; resume with the checkpoint's settings or start a new run")
        if cfg.steps < ckpt["step"]:
            raise ValueError(f"the run in {resume} is at step {ckpt['step']}; --steps {cfg.steps} cannot shorten "
                             "it (give a larger --steps to extend it)")
    source = open_source(cfg)
    if ckpt is not None and (ckpt["source"]["name"], ckpt["source"]["origin"]) != (source.name, source.origin):
        raise ValueError(f"the checkpoint in {resume} was trained on {ckpt['source']['name']} "
                         f"({ckpt['source']['origin']} data) but {source.name} now resolves to {source.origin} "
                         "data; restore that data or start a new run")
    ds, s, agent = build(cfg, source, device)
    if cfg.eval_episodes > 0:
        check_eval_env(source, ds)
    print(f"data: {source.describe()} | {ds.n} transitions, {ds.n_traj} trajectories")
    print(f"settings: method {cfg.method} (mixer {cfg.mixer}, critic {'on' if cfg.critic else 'off'}) | "
          f"eta={s['eta']} clip={s['grad_clip']} K={s['K']} lr_period={s['lr_period']} "
          f"rtg_scale={s['rtg_scale']} targets={s['targets']} | device {device}")
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    if ckpt is None:
        run = Run(cfg, source, ds, s, agent, gen, new_run_dir(cfg))
        write_csv(os.path.join(run.run_dir, "log.csv"), [])
        return run
    agent.load_state_dict(ckpt["agent"])
    gen.set_state(ckpt["rng"]["sample"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    run = Run(cfg, source, ds, s, agent, gen, os.path.dirname(os.path.abspath(ckpt_path_of(resume))),
              ckpt["step"], ckpt["best"] or None, ckpt["last_eval"] or None, pending=ckpt.get("pending") or None)
    log_path = os.path.join(run.run_dir, "log.csv")
    rows = []
    if os.path.exists(log_path):   # drop rows written after the checkpoint (and its own, if it is pending)
        with open(log_path) as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) < run.start + (run.pending is None)]
    write_csv(log_path, rows)
    return run



def finish(run: Run, train_seconds: float) -> dict:
    """The final evaluation (if a resumed run still lacks it), summary.json and the closing line."""
    cfg = run.cfg
    if run.can_eval and (run.last_eval or {}).get("step") != cfg.steps:
        run.log(cfg.steps, {}, 0.0, run.evaluate(cfg.steps))
        run.checkpoint(cfg.steps)
    final = run.last_eval if run.can_eval else {}
    summary = dict(method=cfg.method, env=run.source.name, source=run.source.describe(), origin=run.source.origin, seed=cfg.seed,
                   steps=cfg.steps, train_seconds=round(train_seconds, 1),
                   steps_per_s=round((cfg.steps - run.start) / max(train_seconds, 1e-9), 2), final=final,
                   best=run.best, settings=dict(run.s, targets=list(run.s["targets"])),
                   config=dataclasses.asdict(cfg), run_dir=run.run_dir)
    tmp = os.path.join(run.run_dir, "summary.json.tmp")
    with open(tmp, "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(tmp, os.path.join(run.run_dir, "summary.json"))
    if final:
        msg = (f"normalized score {final['score']:.1f} ± {final['score_se']:.1f} | return {final['return_mean']:.1f}"
               if "score" in final else f"return {final['return_mean']:.1f}")
        print(f"final ({final['episodes']} episodes): {msg} | data: {run.source.origin} | run: {run.run_dir}")
    else:
        print(f"finished {cfg.steps} steps without evaluation | data: {run.source.origin} | run: {run.run_dir}")
    return summary



def ckpt_path_of(path: str) -> str:
    return os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path


def source_record(source) -> dict:
    return {f.name: getattr(source, f.name) for f in dataclasses.fields(source)}


# What --eval-only may change: the inference rule, not the trained networks.
INFERENCE_FIELDS = ("n_candidates", "critic_rtg", "rtg_noise", "targets", "eval_actor")


def load_agent(path: str, device="auto", inference: dict | None = None):
    """A checkpoint's agent, ready to act: (ckpt, cfg, settings, agent, source, state stats), with
    `inference` (INFERENCE_FIELDS only) overriding the stored inference options."""
    import data
    ckpt = load_checkpoint(ckpt_path_of(path))
    cfg = Config(**{k: v for k, v in ckpt["config"].items() if k in Config.__dataclass_fields__})
    inference = inference or {}
    bad = sorted(set(inference) - set(INFERENCE_FIELDS))
    if bad:
        raise ValueError(f"--eval-only can change only the inference options ({', '.join(INFERENCE_FIELDS)}), "
                         f"not {', '.join(bad)}")
    cfg = dataclasses.replace(cfg, **inference)
    dev = pick_device(device)
    s = dict(ckpt["settings"], targets=tuple(ckpt["settings"]["targets"]))
    if inference.get("targets"):
        s["targets"] = tuple(float(t) for t in inference["targets"].split(","))
    sd = ckpt["agent"]["actor"]
    agent = QDC(cfg, s, sd["embed_state.weight"].shape[1], sd["embed_action.weight"].shape[1],
                ckpt["max_ep_len"], dev)
    try:
        agent.load_state_dict({k: ckpt["agent"][k] for k in ("actor", "actor_target", "critic", "critic_target")})
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit the config stored with them ({e})") from None
    source = data.Source(**ckpt["source"])
    if source.env_id is None:
        raise ValueError(f"{path}: its dataset {source.name} has no evaluation env")
    stats = (ckpt["state_mean"].numpy(), ckpt["state_std"].numpy())
    return ckpt, cfg, s, agent, source, stats


def evaluate_checkpoint(path: str, episodes: int = 10, seed: int | None = None, device="auto",
                        inference: dict | None = None) -> dict:
    """--eval-only: rebuild the agent from a checkpoint and evaluate its target policy. The
    default seed is the run's own (10000 + 1000·seed), so the run's evaluation
    at the checkpoint's step is replayed; `inference` overrides INFERENCE_FIELDS, e.g.
    n_candidates=1, critic_rtg=False, targets="3600" for DC's rule on a QDC actor."""
    ckpt, cfg, s, agent, source, stats = load_agent(path, device, inference)
    seed = eval_seed(cfg, ckpt["step"]) if seed is None else seed
    out = qdc.evaluate(agent, source, s, stats, episodes, seed, cfg)
    print(json.dumps(dict(checkpoint=path, step=ckpt["step"], env=source.name, origin=source.origin, seed=seed,
                          inference={k: getattr(cfg, k) for k in INFERENCE_FIELDS}, **out)))
    return out


def parse_args(argv=None):
    """The CLI is generated from Config: one flag per field, its help from the field."""
    p = argparse.ArgumentParser(description="Train and evaluate QDC (Q-value Regularized Decision ConvFormer).",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    defaults = Config()
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                           help=f.metadata["help"] + f" (default: {getattr(defaults, f.name)})")
        else:
            typ = type(getattr(defaults, f.name))
            p.add_argument(flag, type=typ, default=argparse.SUPPRESS,
                           help=f.metadata["help"] + f" (default: {getattr(defaults, f.name)!r})")
    p.add_argument("--resume", default="", help="continue the run in this folder from its checkpoint")
    p.add_argument("--eval-only", default="", metavar="CKPT", help="evaluate a checkpoint and exit (it may change "
                   "--n-candidates, --critic-rtg, --rtg-noise, --targets; --seed: default replays the run's own)")
    p.add_argument("--bench", action="store_true", help="measure training and evaluation speed and exit")
    args = vars(p.parse_args(argv))
    extra = {k: args.pop(k) for k in ("resume", "eval_only", "bench")}
    return args, extra
