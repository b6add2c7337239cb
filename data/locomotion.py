"""Locomotion datasets (hopper, halfcheetah, walker2d) rebuilt with D4RL's recipe on gymnasium v5.

D4RL's recipe: train SAC (actor and twin critics 256x256 ReLU, tanh-Gaussian actor) online;
  * medium        = 1M transitions sampled (stochastic actions) from a policy stopped early at
                    roughly a third of expert return;
  * medium-replay = the replay buffer of that run up to the point it was stopped;
  * expert        = 1M transitions from the fully trained policy;
  * medium-expert = medium and expert concatenated.
Episodes are cut at 1000 steps (timeouts=True); terminals=True only on a real termination.

What is done here, and what differs:
  * Envs are Hopper-v5 / HalfCheetah-v5 / Walker2d-v5 (D4RL used the v2 envs of gym/mujoco-py).
    Dynamics and rewards differ slightly (e.g. Walker2d-v5 foot friction), so normalized scores
    computed with D4RL's constants are approximate on v5 and labelled so.
  * `train` runs SAC and every CKPT_EVERY env steps evaluates the stochastic and deterministic
    policy (10 episodes each), logs data/behaviour_curves.csv (which `python scripts/report.py
    figures` draws into data/behaviour_curves.svg and .png) and stores the actor (float16) in
    data/policies/<run>/step_<N>.pt. "medium" is the first checkpoint whose stochastic mean return
    falls in D4RL's band (MEDIUM_BAND) on those 10 episodes and again on MEDIUM_CONFIRM_EPISODES
    more; "expert" is the best checkpoint so far. Both are recorded
    in data/policies/<run>/chosen.json. A run is named by its env at seed 0 (data/policies/hopper,
    the one the datasets are built from unless DATASET_RUNS names another) and <env>-s<seed> at
    another seed, so a second run keeps its own checkpoints, curve rows and training state;
    `build --run` builds from it.
  * The replay buffer itself is not committed (too large). medium-replay is *re-generated*: the
    training stream is replayed by rolling out the committed checkpoints in order, each for the
    env steps it was trained over ([0, warm-up): uniform random actions; [s_i, s_i+1): checkpoint
    s_i, sampling its own actions), up to the medium checkpoint. The original buffer came from a
    policy that changed every gradient step, so this is a piecewise-constant approximation of it
    (same size, same policy schedule, different samples; each piece is slightly behind the policy
    that actually acted).
  * Rollouts run N_ENVS envs in lockstep with one batched (single-thread torch) actor forward; each
    env gets whole 1000-step blocks of the total, its stream is stored contiguously and its last
    transition is marked as a timeout (as D4RL's final, cut-off trajectory).
  * Training state (nets, targets, optimizers, log-alpha, RNG states, step count) is saved every
    SAVE_EVERY steps to data/train_state/<env>/state.pt, the replay buffer lives there as .npy memmaps;
    data/policies/<env>/resume.pt (float16 actor + critics, log-alpha, step) is committed so that a
    new machine resumes from it with an empty buffer.
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import glob
import io
import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from data._io import write_atomic, write_d4rl  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
POLICY_DIR = os.path.join(HERE, "policies")
STATE_DIR = os.path.join(HERE, "train_state")
CURVES = os.path.join(HERE, "behaviour_curves.csv")
ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
MEDIUM_BAND = {"hopper": (1300, 1700), "halfcheetah": (4400, 5200), "walker2d": (2800, 3600)}
# A checkpoint in the band on 10 episodes is evaluated again on this many before it becomes the
# medium policy: walker2d's 220k checkpoint averaged 3105 on 10 stochastic episodes, and 2059 over
# the 1,620 episodes of the walker2d-medium file rolled out from it (results/README.md,
# "Calibration"). The chosen.json files made before this rule record no medium_confirm_return.
MEDIUM_CONFIRM_EPISODES = 50
REF_SCORES = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
}
D4RL_SIZES = {
    "medium": 1_000_000,
    "expert": 1_000_000,
    "medium-expert": 2_000_000,
    "medium-replay": {"hopper": 402_000, "halfcheetah": 202_000, "walker2d": 302_000},
}
MAX_STEPS, WARMUP, CKPT_EVERY, SAVE_EVERY, BUFFER = 1000, 10_000, 20_000, 10_000, 1_000_000
N_ENVS, LOG_STD = 16, (-20.0, 2.0)
# The SAC run a dataset is built from where it is not its env's seed-0 run (data/policies/<run>).
# hopper-medium from seed 0's medium checkpoint is split between falls and full-length episodes,
# and d3rlpy's DT scored it far below D4RL's file; from seed 1's it calibrates (data/README.md,
# results/calibration.csv). medium-expert takes its medium and its expert from the same run.
DATASET_RUNS = {"hopper-medium": "hopper-s1", "hopper-medium-expert": "hopper-s1"}
TRAIN_HINT = (
    "train it with `python data/locomotion.py train --env {env}` (resumable; on one core SAC makes "
    "~50-100 env steps/s and typically reaches the medium band within 100k-500k env steps, "
    "i.e. about 0.5-3 hours; expert level needs ~1M+ steps, several hours)"
)


def make_env(name: str) -> gym.Env:
    """Evaluation env for 'hopper', 'hopper-medium', ... : gymnasium v5 with the 1000-step TimeLimit."""
    return gym.make(ENV_IDS[name.split("-")[0]], max_episode_steps=MAX_STEPS)


# ----------------------------------------------------------------------------- networks
class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2 * act_dim),
        )

    def forward(self, obs):
        """Sampled tanh-Gaussian action and its log-probability."""
        mu, log_std = self.net(obs).chunk(2, -1)
        std = log_std.clamp(*LOG_STD).exp()
        u = mu + std * torch.randn_like(mu)
        logp = (-0.5 * ((u - mu) / std) ** 2 - std.log() - 0.9189385332).sum(-1)
        logp = logp - (2 * (0.6931471806 - u - F.softplus(-2 * u))).sum(-1)  # log|d tanh(u)/du|
        return torch.tanh(u), logp


class TwinQ(nn.Module):
    """Both critics in one module: weights stacked on a leading axis of 2 and applied with baddbmm."""

    def __init__(self, in_dim: int, hidden: int = 256):
        super().__init__()
        dims = [in_dim, hidden, hidden, 1]
        self.w = nn.ParameterList()
        self.b = nn.ParameterList()
        for i, o in zip(dims[:-1], dims[1:]):
            bound = 1 / np.sqrt(i)  # nn.Linear's default init
            self.w.append(nn.Parameter(torch.empty(2, i, o).uniform_(-bound, bound)))
            self.b.append(nn.Parameter(torch.empty(2, 1, o).uniform_(-bound, bound)))

    def forward(self, x, detach: bool = False):
        h = x.unsqueeze(0).expand(2, -1, -1)
        for k, (w, b) in enumerate(zip(self.w, self.b)):
            if detach:
                w, b = w.detach(), b.detach()
            h = torch.baddbmm(b, h, w)
            if k < len(self.w) - 1:
                h = F.relu(h)
        return h.squeeze(-1)  # (2, batch)


def actor_layers(state: dict):
    """Float32 [(W^T, b), ...] tensors from an actor state_dict (any dtype), for `act`."""
    return [
        (state[f"net.{i}.weight"].float().T.contiguous(), state[f"net.{i}.bias"].float())
        for i in (0, 2, 4)
    ]


def act(layers, obs, noise=None):
    """Actor forward on numpy obs (one or a batch); noise=None gives the deterministic (mean) action.

    Done in torch, not numpy: numpy's OpenBLAS threads small matmuls and, on a busy machine, makes
    them ~50x slower; callers run this with torch.set_num_threads(1)."""
    with torch.no_grad():
        h = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        for k, (w, b) in enumerate(layers):
            h = h @ w + b
            if k < 2:
                h = h.relu_()
        mu, log_std = h.chunk(2, -1)
        if noise is not None:
            mu = mu + log_std.clamp(*LOG_STD).exp() * torch.from_numpy(noise)
        return torch.tanh(mu).numpy()


# ----------------------------------------------------------------------------- SAC
class SAC:
    def __init__(self, obs_dim, act_dim, lr=3e-4, gamma=0.99, tau=0.005):
        self.actor, self.q = Actor(obs_dim, act_dim), TwinQ(obs_dim + act_dim)
        self.q_targ = TwinQ(obs_dim + act_dim)
        self.q_targ.load_state_dict(self.q.state_dict())
        self.q_targ.requires_grad_(False)
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.gamma, self.tau, self.target_entropy = gamma, tau, -float(act_dim)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=lr, fused=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=lr)
        self._src, self._dst = list(self.q.parameters()), list(self.q_targ.parameters())

    def update(self, o, a, r, o2, d):
        """One SAC step on a batch (tensors); d = 1 on termination only (truncation bootstraps)."""
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            a2, logp2 = self.actor(o2)
            q2 = self.q_targ(torch.cat([o2, a2], -1)).min(0).values
            y = r + self.gamma * (1 - d) * (q2 - alpha * logp2)
        q = self.q(torch.cat([o, a], -1))
        loss_q = (q - y).pow(2).mean(1).sum()
        self.opt_q.zero_grad(set_to_none=True)
        loss_q.backward()
        self.opt_q.step()
        pa, logp = self.actor(o)
        loss_a = (alpha * logp - self.q(torch.cat([o, pa], -1), detach=True).min(0).values).mean()
        self.opt_a.zero_grad(set_to_none=True)
        loss_a.backward()
        self.opt_a.step()
        loss_alpha = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.opt_alpha.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._dst, self._src, self.tau)
        return loss_q, loss_a

    def state(self):
        return {
            k: getattr(self, k).state_dict()
            for k in ("actor", "q", "q_targ", "opt_a", "opt_q", "opt_alpha")
        } | {"log_alpha": self.log_alpha.detach().clone()}

    def load(self, st):
        for k in ("actor", "q", "q_targ", "opt_a", "opt_q", "opt_alpha"):
            if k in st:
                getattr(self, k).load_state_dict(st[k])
        with torch.no_grad():
            self.log_alpha.copy_(st["log_alpha"])


# ----------------------------------------------------------------------------- evaluation and bookkeeping
def evaluate(env: str, layers, episodes=10, seed=0):
    """Mean/std return of the stochastic and the mean return of the deterministic policy."""
    out = rollout(
        env,
        [(0, layers)],
        episodes * 2 * MAX_STEPS,
        seed=seed,
        n_envs=2 * episodes,
        episodes=1,
        deterministic_envs=episodes,
    )
    stoch, det = out["ep_returns"][:episodes], out["ep_returns"][episodes:]
    return float(np.mean(stoch)), float(np.std(stoch)), float(np.mean(det))


def save_actor(actor: Actor, path: str):
    torch.save({k: v.half() for k, v in actor.state_dict().items()}, buffer := io.BytesIO())
    write_atomic(path, buffer.getvalue())


def run_name(env: str, seed: int) -> str:
    """The folder of a SAC run under data/policies and data/train_state: the env at seed 0."""
    return env if seed == 0 else f"{env}-s{seed}"


def run_parts(run: str) -> tuple[str, int]:
    """(env, seed) of a run's folder name, run_name's inverse."""
    env, _, seed = run.partition("-s")
    return env, int(seed or 0)


def row_run(row: dict) -> str:
    """A curve row's run; rows written before runs were named have only their env."""
    return row.get("run") or row["env"]


def append_curve(row: dict):
    """Add (or replace) one row of behaviour_curves.csv, keyed by run and env steps; the trainers
    share the file, hence the lock."""
    os.makedirs(STATE_DIR, exist_ok=True)
    with open(os.path.join(STATE_DIR, "curves.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        rows = []
        if os.path.exists(CURVES):
            with open(CURVES) as f:
                rows = [
                    dict(r, run=row_run(r))
                    for r in csv.DictReader(f)
                    if (row_run(r), int(r["env_steps"])) != (row["run"], row["env_steps"])
                ]
        w = csv.DictWriter(text := io.StringIO(), fieldnames=list(row))
        w.writeheader()
        w.writerows(rows + [row])
        write_atomic(CURVES, text.getvalue())


def curves(run: str):
    """The curve rows of one run (see run_name)."""
    if not os.path.exists(CURVES):
        return []
    with open(CURVES) as f:
        return [r for r in csv.DictReader(f) if row_run(r) == run]


def update_choice(env: str, step: int, stoch: float, det: float, run: str = "", confirm=None):
    """Update the run's chosen.json after an evaluation (run: the env's own by default); prune
    checkpoints no longer needed. Returns the choice. `confirm()` gives the stochastic mean return
    on MEDIUM_CONFIRM_EPISODES more episodes; it is called only where no medium is chosen yet and
    `stoch` is in the band, and the checkpoint is the medium one when its value is too (never
    without a `confirm`)."""
    d = os.path.join(POLICY_DIR, run or env)
    path = os.path.join(d, "chosen.json")
    ch = (
        json.load(open(path))
        if os.path.exists(path)
        else {
            "env_id": ENV_IDS[env],
            "warmup": WARMUP,
            "ckpt_every": CKPT_EVERY,
            "medium_band": MEDIUM_BAND[env],
        }
    )
    lo, hi = MEDIUM_BAND[env]
    if ch.get("medium_step") is None and lo <= stoch <= hi and confirm is not None:
        confirmed = confirm()
        if lo <= confirmed <= hi:
            ch.update(
                medium_step=step,
                medium_return=stoch,
                medium_det_return=det,
                medium_confirm_return=confirmed,
            )
    if ch.get("expert_return") is None or stoch > ch["expert_return"]:
        ch.update(expert_step=step, expert_return=stoch, expert_det_return=det)
    ch["last_step"] = step
    write_atomic(path, json.dumps(ch, indent=1))
    # keep every checkpoint up to medium and up to D4RL's medium-replay size (the stream
    # medium-replay re-rolls), and the expert
    kept = max(ch.get("medium_step") or 0, D4RL_SIZES["medium-replay"][env])
    for f in glob.glob(os.path.join(d, "step_*.pt")):
        s = int(os.path.basename(f)[5:-3])
        if ch.get("medium_step") is not None and s > kept and s != ch["expert_step"]:
            os.remove(f)
    return ch


# ----------------------------------------------------------------------------- training
def train(env_name: str, steps: int = 1_000_000, seed: int = 0):
    torch.set_num_threads(1)
    run = run_name(env_name, seed)
    sdir, pdir = os.path.join(STATE_DIR, run), os.path.join(POLICY_DIR, run)
    os.makedirs(sdir, exist_ok=True)
    os.makedirs(pdir, exist_ok=True)
    logf = open(os.path.join(sdir, "train.log"), "a")

    def log(msg):
        logf.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
        logf.flush()

    env = make_env(env_name)
    od, ad = env.observation_space.shape[0], env.action_space.shape[0]
    # the seed sets the networks' initial weights too
    torch.manual_seed(seed)
    sac = SAC(od, ad)
    bufp = {k: os.path.join(sdir, f"buf_{k}.npy") for k in ("o", "a", "r", "o2", "d")}
    shapes = {
        "o": (BUFFER, od),
        "a": (BUFFER, ad),
        "r": (BUFFER,),
        "o2": (BUFFER, od),
        "d": (BUFFER,),
    }
    st_path, t, size, wall0, warm_until = os.path.join(sdir, "state.pt"), 0, 0, 0.0, WARMUP
    have_buf = all(os.path.exists(p) for p in bufp.values())
    buf = {
        k: np.lib.format.open_memmap(
            bufp[k], mode="r+" if have_buf else "w+", dtype=np.float32, shape=shapes[k]
        )
        for k in bufp
    }
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    if os.path.exists(st_path) and have_buf:
        st = torch.load(st_path, weights_only=False)
        sac.load(st["sac"])
        t, size, wall0 = st["t"], st["size"], st["wall"]
        rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
        log(f"resumed {env_name} from {st_path} at env step {t} (buffer {size} transitions)")
    elif os.path.exists(os.path.join(pdir, "resume.pt")):
        st = torch.load(os.path.join(pdir, "resume.pt"), weights_only=True)
        sac.load(
            {k: {n: v.float() for n, v in st[k].items()} for k in ("actor", "q")}
            | {"log_alpha": st["log_alpha"]}
        )
        sac.q_targ.load_state_dict(sac.q.state_dict())
        t, wall0, warm_until = st["t"], float(st["wall"]), st["t"] + WARMUP
        log(
            f"NO replay buffer/state in {sdir}: resuming {env_name} from committed weights {pdir}/resume.pt at "
            f"env step {t} with an EMPTY buffer and fresh optimizers; collecting {WARMUP} steps with the current "
            f"policy before updates restart"
        )
    else:
        log(f"starting {env_name} from scratch (seed {seed})")
    layers = [
        (m.weight.detach().T, m.bias.detach()) for m in sac.actor.net if isinstance(m, nn.Linear)
    ]  # live views
    ptr = size % BUFFER if size < BUFFER else t % BUFFER
    o, _ = env.reset(seed=seed + t)
    ep_ret, ep_len, ep_rets, t0, t_start = 0.0, 0, [], time.time(), t
    t_last = t0
    resumed_at = t
    while t < steps:
        if t < WARMUP and resumed_at < WARMUP:
            a = rng.uniform(-1, 1, ad).astype(np.float32)
        else:
            a = act(layers, o, rng.standard_normal(ad, dtype=np.float32))
        o2, r, term, trunc, _ = env.step(a)
        buf["o"][ptr], buf["a"][ptr], buf["r"][ptr], buf["o2"][ptr], buf["d"][ptr] = (
            o,
            a,
            r,
            o2,
            term,
        )
        ptr, size, t = (ptr + 1) % BUFFER, min(size + 1, BUFFER), t + 1
        ep_ret += r
        ep_len += 1
        o = o2
        if term or trunc:
            ep_rets.append(ep_ret)
            o, _ = env.reset()
            ep_ret, ep_len = 0.0, 0
        if t >= warm_until:
            idx = rng.integers(0, size, 256)
            sac.update(*(torch.from_numpy(buf[k][idx]) for k in ("o", "a", "r", "o2", "d")))
        if t == WARMUP or t % CKPT_EVERY == 0:
            save_actor(sac.actor, os.path.join(pdir, f"step_{t}.pt"))
        if t % CKPT_EVERY == 0:
            te = time.time()
            # a float32 copy of this checkpoint's actor; `layers` stays the live views that act
            snapshot = actor_layers(sac.actor.state_dict())
            s_mean, s_std, d_mean = evaluate(env_name, snapshot, seed=10_000 + t)
            wall = wall0 + time.time() - t0
            append_curve(
                {
                    "env": env_name,
                    "run": run,
                    "env_steps": t,
                    "wall_s": round(wall, 1),
                    "stochastic_mean": round(s_mean, 1),
                    "stochastic_std": round(s_std, 1),
                    "deterministic_mean": round(d_mean, 1),
                }
            )

            def confirm():
                return evaluate(
                    env_name, snapshot, episodes=MEDIUM_CONFIRM_EPISODES, seed=1_000_000 + t
                )[0]

            ch = update_choice(env_name, t, s_mean, d_mean, run, confirm)
            tmp = os.path.join(pdir, "resume.pt.tmp")
            torch.save(
                {
                    "actor": {k: v.half() for k, v in sac.actor.state_dict().items()},
                    "q": {k: v.half() for k, v in sac.q.state_dict().items()},
                    "log_alpha": sac.log_alpha.detach().clone(),
                    "t": t,
                    "wall": wall,
                },
                tmp,
            )
            os.replace(tmp, os.path.join(pdir, "resume.pt"))
            log(
                f"step {t}: eval stochastic {s_mean:.0f}±{s_std:.0f} deterministic {d_mean:.0f} "
                f"(eval {time.time() - te:.0f}s) alpha {sac.log_alpha.exp().item():.3f} "
                f"train-ep {np.mean(ep_rets[-10:]) if ep_rets else float('nan'):.0f} "
                f"medium@{ch.get('medium_step')} expert@{ch.get('expert_step')}"
            )
        if t % SAVE_EVERY == 0:
            for m in buf.values():
                m.flush()
            wall = wall0 + time.time() - t0
            torch.save(
                {
                    "sac": sac.state(),
                    "t": t,
                    "size": size,
                    "wall": wall,
                    "np_rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(),
                },
                st_path + ".tmp",
            )
            os.replace(st_path + ".tmp", st_path)
            log(
                f"step {t}: saved state; {SAVE_EVERY / (time.time() - t_last):.1f} env steps/s over the last "
                f"{SAVE_EVERY} (incl. evaluation), {(t - t_start) / (time.time() - t0):.1f} since start"
            )
            t_last = time.time()
    log(f"reached {steps} steps")


# ----------------------------------------------------------------------------- dataset building
def rollout(
    env_name,
    schedule,
    n,
    *,
    seed=0,
    n_envs=N_ENVS,
    episodes=None,
    deterministic_envs=0,
    progress=False,
    record=False,
):
    """Roll out n transitions over n_envs lockstep envs. schedule = [(start_step, layers or None=uniform random)]
    sorted by start; the policy used at global transition count c is the last entry with start <= c.
    episodes=k stops each env after k episodes (evaluation). Envs >= n_envs - deterministic_envs act greedily."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matmuls: threads only cost; restored for the caller
    try:
        return _rollout(
            env_name, schedule, n, seed, n_envs, episodes, deterministic_envs, progress, record
        )
    finally:
        torch.set_num_threads(threads)


def _rollout(env_name, schedule, n, seed, n_envs, episodes, deterministic_envs, progress, record):
    envs = [make_env(env_name) for _ in range(n_envs)]
    rng = np.random.default_rng(seed)
    ad = envs[0].action_space.shape[0]
    blocks, rem = divmod(
        n, MAX_STEPS
    )  # per-env quotas in whole 1000-step blocks: fewer cut-off episodes
    quota = [
        MAX_STEPS * (blocks // n_envs + (i < blocks % n_envs)) + rem * (i == blocks % n_envs)
        for i in range(n_envs)
    ]
    obs = np.stack([e.reset(seed=seed * 1000 + i)[0] for i, e in enumerate(envs)])
    od = obs.shape[1]
    keys = {
        "observations": od,
        "actions": ad,
        "next_observations": od,
        "rewards": 0,
        "terminals": 0,
        "timeouts": 0,
    }
    if record:
        keys |= {
            "infos/qpos": envs[0].unwrapped.data.qpos.size,
            "infos/qvel": envs[0].unwrapped.data.qvel.size,
        }
        buf = {
            k: np.zeros(
                (n_envs, max(quota)) + ((d,) if d else ()),
                np.bool_ if k in ("terminals", "timeouts") else np.float32,
            )
            for k, d in keys.items()
        }
    count, done_eps = np.zeros(n_envs, int), np.zeros(n_envs, int)
    ep_ret, ep_rets = np.zeros(n_envs), [[] for _ in range(n_envs)]
    seg, c, t0, next_print = 0, 0, time.time(), 100_000
    while True:
        live = [
            i
            for i in range(n_envs)
            if count[i] < quota[i] and (episodes is None or done_eps[i] < episodes)
        ]
        if not live:
            break
        while seg + 1 < len(schedule) and schedule[seg + 1][0] <= c:
            seg += 1
        layers = schedule[seg][1]
        noise = rng.standard_normal(
            (n_envs, ad), dtype=np.float32
        )  # drawn for all envs: keeps streams aligned
        if layers is None:
            acts = rng.uniform(-1, 1, (n_envs, ad)).astype(np.float32)
        else:
            acts = act(layers, obs, noise)
            if deterministic_envs:
                acts[n_envs - deterministic_envs :] = act(
                    layers, obs[n_envs - deterministic_envs :]
                )
        for i in live:
            e, k = envs[i], count[i]
            if record:
                buf["infos/qpos"][i, k], buf["infos/qvel"][i, k] = (
                    e.unwrapped.data.qpos,
                    e.unwrapped.data.qvel,
                )
            o2, r, term, trunc, _ = e.step(acts[i])
            if record:
                buf["observations"][i, k], buf["actions"][i, k], buf["next_observations"][i, k] = (
                    obs[i],
                    acts[i],
                    o2,
                )
                buf["rewards"][i, k], buf["terminals"][i, k] = r, term
                buf["timeouts"][i, k] = (trunc or k == quota[i] - 1) and not term
            ep_ret[i] += r
            count[i] += 1
            if term or trunc:
                ep_rets[i].append(ep_ret[i])
                ep_ret[i] = 0.0
                done_eps[i] += 1
                o2, _ = e.reset()
            obs[i] = o2
        c += len(live)
        if progress and c >= next_print:
            print(
                f"  {env_name}: {c}/{n} transitions, {c / (time.time() - t0):.0f} steps/s",
                flush=True,
            )
            next_print += 100_000
    out = {"ep_returns": [x for r in ep_rets for x in r]}
    if record:
        out |= {
            k: np.concatenate([v[i, : count[i]] for i in range(n_envs)]) for k, v in buf.items()
        }
    return out


def _load_choice(name, env, kind, pdir):
    path = os.path.join(pdir, "chosen.json")
    ch = json.load(open(path)) if os.path.exists(path) else {}
    step = ch.get(f"{kind}_step")
    f = os.path.join(pdir, f"step_{step}.pt")
    if step is None or not os.path.exists(f):
        what = f"{pdir}/step_{step}.pt" if step is not None else f"a {kind} checkpoint in {path}"
        raise RuntimeError(
            f"{name}: the {kind} behaviour policy is missing ({what} does not exist; "
            f"training has not reached it yet) -- " + TRAIN_HINT.format(env=env)
        )
    return ch, step


def _layers(pdir, step):
    return actor_layers(torch.load(os.path.join(pdir, f"step_{step}.pt"), weights_only=True))


def stream_end(env: str, medium_step: int, checkpoints: list) -> int:
    """How far medium-replay's stream runs: to D4RL's medium-replay size where this SAC run kept
    every checkpoint up to it (D4RL's SAC reached its medium level at about that size; this one
    reaches the band sooner or later), else to the medium checkpoint."""
    size = D4RL_SIZES["medium-replay"][env]
    needed = range(CKPT_EVERY, size, CKPT_EVERY)
    if medium_step < size and set(needed) <= set(checkpoints):
        return size
    return medium_step


def recorded_stream(run: str, n: int, state_dir: str) -> dict | None:
    """The first n transitions SAC's training collected, in D4RL's layout: D4RL's own
    medium-replay. `train` keeps them in data/train_state/<env>/ (not committed: a run from
    scratch at the same seed collects them again). An episode ends at a terminal, or where the
    next row does not start from this row's next observation (a reset after 1000 steps: a
    timeout); the last row is a timeout unless terminal. None when the buffer is not on this
    machine, holds fewer than n, has wrapped around, or does not start at env step 0 (a run
    resumed from committed weights begins an empty buffer at its step t: its rows are the stream
    from t, and its rows past `size` are zeros). state_dir: the train_state folder beside the
    policies folder of the same run; run: its folder name there (see run_name)."""
    sdir = os.path.join(state_dir, run)
    names = dict(o="observations", a="actions", r="rewards", o2="next_observations", d="terminals")
    paths = {k: os.path.join(sdir, f"buf_{k}.npy") for k in names}
    state = os.path.join(sdir, "state.pt")
    if not os.path.exists(state) or not all(os.path.exists(p) for p in paths.values()):
        return None
    saved = torch.load(state, weights_only=False)
    t = saved["t"]
    # every transition since env step 0 is in the buffer only if it holds t of them
    if t < n or t > BUFFER or saved.get("size") != t:
        return None
    out = {names[k]: np.array(np.load(p, mmap_mode="r")[:n]) for k, p in paths.items()}
    out["terminals"] = out["terminals"] > 0.5
    reset = np.any(out["observations"][1:] != out["next_observations"][:-1], axis=1)
    out["timeouts"] = np.append(reset, True) & ~out["terminals"]
    return out


def build(
    name: str,
    path: str,
    *,
    seed: int = 0,
    progress: bool = True,
    n_transitions: int | None = None,
    policy_dir: str | None = None,
    n_envs: int = N_ENVS,
) -> str:
    """Build <env>-{medium,medium-replay,expert,medium-expert} in D4RL layout at `path`; returns path.

    policy_dir (default data/policies/<run>, the run DATASET_RUNS names, else the env's seed-0 run)
    and n_envs (lockstep envs) are for tests and experiments; the arrays depend on seed, n_envs and
    the checkpoints only. The file's `sac_run` attr names the run."""
    env, _, kind = name.partition("-")
    if env not in ENV_IDS or kind not in ("medium", "medium-replay", "expert", "medium-expert"):
        raise ValueError(f"unknown locomotion dataset {name!r}")
    pdir = policy_dir or os.path.join(POLICY_DIR, DATASET_RUNS.get(name, env))
    t0 = time.time()
    if kind == "medium-expert":
        parts = [("medium", seed), ("expert", seed + 1)]
    else:
        parts = [(kind, seed)]
    chunks, steps = [], {}
    for k, s in parts:
        ch, step = _load_choice(name, env, "medium" if k == "medium-replay" else k, pdir)
        if k == "medium-replay":
            ckpts = sorted(
                int(os.path.basename(f)[5:-3]) for f in glob.glob(os.path.join(pdir, "step_*.pt"))
            )
            ckpts = [c for c in ckpts if ch.get("warmup", WARMUP) <= c]
            if not ckpts or ckpts[0] != ch.get("warmup", WARMUP):
                raise RuntimeError(
                    f"{name}: checkpoints before step {step} are missing in {pdir} -- "
                    + TRAIN_HINT.format(env=env)
                )
            end = n_transitions or stream_end(env, step, ckpts)
            # the run's buffer, kept by `train` in the tree that holds its policies
            state_dir = os.path.join(os.path.dirname(os.path.dirname(pdir)), "train_state")
            stream = recorded_stream(os.path.basename(pdir), end, state_dir)
            steps["stream_end"] = end
            if stream is not None:
                steps["stream"] = "recorded: the SAC run's own replay buffer"
                chunks.append(stream)
                continue
            steps["stream"] = "re-rolled from the run's checkpoints"
            ckpts = [c for c in ckpts if c < end]
            schedule = [(0, None)] + [(c, _layers(pdir, c)) for c in ckpts]
            n, steps["policy_steps"] = end, json.dumps(ckpts)
        else:
            schedule, n = [(0, _layers(pdir, step))], n_transitions or 1_000_000
            steps[f"{k}_policy_step"] = step
        if progress:
            print(f"building {name} ({k}, {n} transitions, seed {s}) from {pdir}", flush=True)
        chunks.append(
            rollout(env, schedule, n, seed=s, n_envs=n_envs, progress=progress, record=True)
        )
    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0] if k != "ep_returns"}
    recipe = {
        "medium": "1M sampled-action transitions from the first SAC checkpoint in D4RL's medium band",
        "expert": "1M sampled-action transitions from the best SAC checkpoint",
        "medium-expert": "medium then expert, concatenated",
        "medium-replay": "SAC's training stream: uniform random warm-up, then the policy as it "
        "trained, to D4RL's size where the run's checkpoints reach it, else to the medium "
        "checkpoint (attrs: stream, stream_end)",
    }[kind]
    attrs = {
        "source": "rebuilt",
        "recipe": f"D4RL-style SAC on gymnasium v5: {recipe}",
        "seed": seed,
        "env_id": ENV_IDS[env],
        "dataset": name,
        "sac_run": os.path.basename(pdir),
        "ref_min_score": REF_SCORES[env][0],
        "ref_max_score": REF_SCORES[env][1],
    } | steps
    write_d4rl(path, arrays, attrs)
    if progress:
        print(
            f"wrote {path}: {len(arrays['rewards'])} transitions in {time.time() - t0:.0f}s",
            flush=True,
        )
    return path


def episode_returns(rewards, terminals, timeouts):
    ends = np.flatnonzero(np.logical_or(terminals, timeouts))
    return np.array([s.sum() for s in np.split(rewards, ends + 1) if len(s)])


def table(paths):
    """Markdown table of built datasets: size, episodes, returns, approximate normalized score."""
    import h5py

    lines = [
        "| dataset (gymnasium v5) | transitions | episodes | return mean ± std | normalized, approx. on v5 "
        "| D4RL v2 transitions |",
        "|---|---|---|---|---|---|",
    ]
    for p in paths:
        with h5py.File(p, "r") as f:
            if f.attrs.get("source") != "rebuilt" or "dataset" not in f.attrs:
                continue
            name, n = str(f.attrs["dataset"]), len(f["rewards"])
            rets = episode_returns(f["rewards"][:], f["terminals"][:], f["timeouts"][:])
        env, _, kind = name.partition("-")
        lo, hi = REF_SCORES[env]
        norm = 100 * (rets - lo) / (hi - lo)
        ref = D4RL_SIZES[kind][env] if kind == "medium-replay" else D4RL_SIZES[kind]
        lines.append(
            f"| {name} | {n} | {len(rets)} | {rets.mean():.0f} ± {rets.std():.0f} | "
            f"{norm.mean():.1f} ± {norm.std():.1f} | {ref} |"
        )
    return "\n".join(lines)


def status():
    print(f"{'run':12s} {'steps':>8s} {'wall_h':>7s} {'stoch':>14s} {'det':>7s}  checkpoint")
    runs = sorted(r for r in os.listdir(POLICY_DIR) if os.path.isdir(os.path.join(POLICY_DIR, r)))
    for run in runs:
        band = MEDIUM_BAND[run_parts(run)[0]]
        pdir = os.path.join(POLICY_DIR, run)
        ch = (
            json.load(open(os.path.join(pdir, "chosen.json")))
            if os.path.exists(os.path.join(pdir, "chosen.json"))
            else {}
        )
        for r in curves(run):
            s = int(r["env_steps"])
            tag = " ".join(
                x
                for x, k in (("MEDIUM", "medium_step"), ("EXPERT", "expert_step"))
                if ch.get(k) == s
            )
            kept = "kept" if os.path.exists(os.path.join(pdir, f"step_{s}.pt")) else ""
            print(
                f"{run:12s} {s:8d} {float(r['wall_s']) / 3600:7.2f} {float(r['stochastic_mean']):7.0f} ± "
                f"{float(r['stochastic_std']):4.0f} {float(r['deterministic_mean']):7.0f}  {kept} {tag}"
            )
        print(
            f"{run:12s} medium band {band}: medium step {ch.get('medium_step')}, "
            f"expert step {ch.get('expert_step')} ({ch.get('expert_return')})\n"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("train")
    p.add_argument("--env", required=True, choices=list(ENV_IDS))
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("build")
    p.add_argument("--name", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=None)
    p.add_argument(
        "--run",
        default="",
        help="the SAC run to build from: its folder in data/policies (default: the one "
        "DATASET_RUNS names for the dataset, else the env's own, seed 0)",
    )
    p = sub.add_parser(
        "table", help="README table of built datasets (default: data/*.hdf5, data/cache/**/*.hdf5)"
    )
    p.add_argument("paths", nargs="*")
    sub.add_parser("status")
    a = ap.parse_args(argv)
    if a.cmd == "train":
        train(a.env, a.steps, a.seed)
    elif a.cmd == "build":
        pdir = os.path.join(POLICY_DIR, a.run) if a.run else None
        if pdir and not os.path.isdir(pdir):
            ap.error(
                f"--run {a.run}: no such run in {POLICY_DIR} (`train --seed S` makes <env>-sS)"
            )
        if os.path.exists(a.out):
            # runs' rows name the build they trained on: a rebuild must not replace it unasked
            ap.error(
                f"{a.out} already holds a dataset; give another --out, or delete it to rebuild"
            )
        build(a.name, a.out, seed=a.seed, n_transitions=a.n, policy_dir=pdir)
    elif a.cmd == "table":
        found = glob.glob(os.path.join(HERE, "*.hdf5")) + glob.glob(
            os.path.join(HERE, "cache", "**", "*.hdf5"), recursive=True
        )
        print(table(a.paths or sorted(found)))
    else:
        status()


if __name__ == "__main__":
    main()
