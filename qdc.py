"""QDC: Q-value Regularized Decision ConvFormer, the full algorithm in one file.

Paper: Yan, Ruan, Cai, Han, Li, Zhang, "Q-value Regularized Decision ConvFormer
for Offline Reinforcement Learning". QDC trains a Decision ConvFormer (DC) actor
on (return-to-go, state, action) windows with a behaviour-cloning loss plus a
Q-value term from twin critics learned with n-step targets, the training
framework of QT (Hu et al. 2024); at inference it scores actions proposed for
several candidate returns-to-go and keeps the one the critic values most.

Map from the paper to this file, in order:
  §2.1 Eq. (1)      returns_to_go, Dataset (K-step windows)
  §3.2 Eq. (3)-(4)  ConvFormer.embed            token order R̂_t, s_t, a_t
  §3.2 Eq. (5)      CausalConvMixer             per-type causal depthwise conv
                    CausalSelfAttention         QT's mixer instead (--mixer attention: QT's method)
  §3.2 Eq. (6)      Block                        LN → mixer → +, LN → MLP → +
  §3.1 Eq. (2)      bc_loss                      masked action MSE (L_DC)
  §3.3              TwinQ, polyak_update, ema_update
  §3.3 Eq. (7)-(8)  nstep_targets, critic_loss, QDC.critic_targets (terminals: Q(s_t, a_t) = r_t)
  §3.3 Eq. (9)-(10) q_alpha, actor_loss
  §3.3 (inference)  candidate_rtgs, select_actions   batched candidate-RTG scoring
  §3.3 (training)   QDC.train_step               critic_update, actor_update, update_targets
  §4-5              evaluate, build, train, main    (plumbing: scripts/run_io.py; speed: scripts/bench.py)

Run:   python qdc.py --env maze2d-umaze --steps 1000
       python qdc.py --env hopper-medium --steps 100000 --eval-every 5000
       python qdc.py --env maze2d-umaze --mixer attention   # QT: the same framework, attention
       python qdc.py --eval-only runs/<run>/checkpoint.pt
       python qdc.py --bench                 # speed table + one JSON line
Test:  pytest -q
Datasets come from data/ (real D4RL or Minari files when present, otherwise
rebuilt locally by D4RL's recipes); see README.md.
"""
from __future__ import annotations

import copy
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.abspath(__file__))
CKPT_FORMAT = "qdc-checkpoint-2"   # 2: two nn.Sequential critics, the mixer recorded


# ============================================================================
# Configuration: one dataclass; its help strings become --help
# ============================================================================
def opt(default, help):
    return field(default=default, metadata={"help": help})


@dataclass
class Config:
    method: str = opt("qdc", "qdc | qt | dc | bc | dc-select: presets of the options below (METHODS); "
                             "options given explicitly override them")
    env: str = opt("maze2d-umaze", "dataset name, e.g. hopper-medium, maze2d-umaze-dense, pen-human (see data/)")
    dataset: str = opt("", "train on any D4RL-layout HDF5 file instead of a named dataset")
    eval_env: str = opt("", "with --dataset: gymnasium id of the eval env, or 'none'")
    download: bool = opt(False, "fetch the official D4RL file when it is not on disk (needs network)")
    steps: int = opt(100_000, "gradient steps (QT: about 100k)")
    seed: int = opt(0, "seed of training; every evaluation's episode i starts from seed 10000 + 1000·seed + i")
    batch_size: int = opt(64, "windows per step (DC: 64; QT: 256)")
    K: int = opt(0, "context length in timesteps; 0 = per-dataset table (QT: 20, halfcheetah-medium* 5)")
    embed_dim: int = opt(128, "hidden size d (DC gym default 128; QT 256)")
    n_layers: int = opt(3, "ConvFormer blocks N (DC default 3; QT uses 4 attention layers)")
    conv_window: int = opt(6, "token-mixer window L (DC default 6)")
    mixer: str = opt("conv", "token mixer: conv (DC's, so QDC) or attention (QT's causal self-attention, so QT)")
    n_heads: int = opt(4, "attention heads with --mixer attention (QT: 4)")
    dropout: float = opt(0.1, "dropout on embeddings and MLP outputs (DC, QT: 0.1)")
    lr: float = opt(3e-4, "actor learning rate (QT: 3e-4)")
    critic_lr: float = opt(3e-4, "critic learning rate (QT: 3e-4)")
    weight_decay: float = opt(1e-4, "actor AdamW weight decay (DC, QT: 1e-4)")
    lr_schedule: str = opt("cosine", "cosine (QT: over --lr-period) or warmup (DC: linear warmup over "
                                     "--warmup-steps, then constant)")
    lr_period: int = opt(0, "steps of the cosine LR period T; 0 = per-dataset table (QT: 500k, 100k on some)")
    warmup_steps: int = opt(10_000, "steps of the linear LR warmup of --lr-schedule warmup (DC: 10k)")
    init: str = opt("torch", "actor init: torch (PyTorch's defaults) or dc (DC code: N(0, 0.02) weights and zero "
                             "biases for the blocks' linear layers, PyTorch's Conv1d default for the mixer)")
    eta: float = opt(-1.0, "η of Eq. (10); < 0 = per-dataset table; 0 = pure behaviour cloning")
    grad_clip: float = opt(-1.0, "gradient-norm clip for actor and critic; < 0 = per-dataset table")
    gamma: float = opt(0.99, "discount γ of Eq. (8)")
    tau: float = opt(0.005, "Polyak rate of the target critics")
    ema_decay: float = opt(0.995, "EMA decay of the target policy π_θ'")
    ema_every: int = opt(5, "update π_θ' every this many steps (QT: 5)")
    ema_start: int = opt(1000, "before this step π_θ' is a plain copy of the actor")
    rtg_scale: float = opt(0.0, "R̂ divisor; 0 = per-env table (QT: 1000 gym, 10 maze2d, 100 door)")
    targets: str = opt("", "comma-separated target returns for inference; empty = per-env table")
    n_candidates: int = opt(50, "candidate RTG rows scored per env step (QT: 50)")
    rtg_noise: float = opt(0.1, "std of the noise on noisy candidates' current R̂ (scaled units, QT: 0.1)")
    critic_rtg: bool = opt(True, "add one candidate whose current R̂ is estimated by the critic")
    eval_actor: str = opt("target", "the actor evaluation acts with: target (π_θ', the EMA actor the critic's "
                                    "targets use) or online (QT code: the actor being trained, without dropout)")
    critic: bool = opt(True, "train the twin critics (off: plain DC, with η = 0 and one target return)")
    qt_code: str = opt("", "QT code's ways of training that the paper does not write, to switch on "
                           "(comma-separated names of QT_CODE, or all); empty = the paper's equations")
    holdout: float = opt(0.02, "fraction of trajectories kept out of training; the critic's TD error on "
                               "a fixed set of their windows is logged as td_heldout (0 = train on all)")
    eval_every: int = opt(5000, "evaluate every this many steps (0 = only at the end)")
    eval_episodes: int = opt(10, "episodes per evaluation, run in lockstep")
    log_every: int = opt(100, "progress line and CSV row every this many steps")
    checkpoint_minutes: float = opt(10.0, "also save a checkpoint at the first logged step after this many "
                                          "minutes, so a run killed without warning loses at most that (0 = off)")
    device: str = opt("auto", "auto, cpu or cuda")
    bf16: bool = opt(False, "bfloat16 autocast for the forward passes (CUDA or recent CPUs)")
    compile: bool = opt(False, "torch.compile the actor and critics")
    out_dir: str = opt("runs", "runs are written to OUT_DIR/<env>-<method>-s<seed>-<time>/")
    run_name: str = opt("", "name of the run folder (default: <env>-<method>-s<seed>-<time>)")


# The methods the paper compares, as presets over the options above.
METHODS = {
    "qdc": {},                            # conv mixer, table η, candidate R̂s scored by the critic
    "qt": {"mixer": "attention"},         # the same framework with QT's attention mixer
    # DC as its authors train it (beanie00/Decision-ConvFormer, gym/): behaviour cloning on one target R̂,
    # lr 1e-4 (readme-gym.md line 29; experiment.py line 222's 1e-3 is only the default), AdamW with
    # weight decay 1e-4 (experiment.py 223; utils.py 96), a linear warmup over 10k steps, then constant
    # (experiment.py 224; utils.py 101-103), gradient-norm clip 0.25 (training/dc_trainer.py 23), GPT-2's
    # init in the blocks, Conv1d's default in the mixer (models/decision_convformer.py 123-133, 49-52),
    # and evaluation of the online model in eval mode (training/trainer.py 43-46).
    # Batch 64, 3 layers, embed 128, window 6, dropout 0.1, K 20: DC's defaults (experiment.py 213-234), ours too.
    "dc": {"eta": 0.0, "critic": False, "n_candidates": 1, "critic_rtg": False, "lr": 1e-4,
           "weight_decay": 1e-4, "lr_schedule": "warmup", "warmup_steps": 10_000, "grad_clip": 0.25,
           "init": "dc", "eval_actor": "online"},
    # QDC's recipe with no critic and one target R̂: the clean ablation of the Q term.
    "bc": {"eta": 0.0, "critic": False, "n_candidates": 1, "critic_rtg": False},
    "dc-select": {"eta": 0.0},            # bc's actor; the critic trained only to choose among candidates
}
# DC's K and width where its repository states them for a dataset: hopper-medium's command in
# readme-gym.md line 29 (--K 8 --embed_dim 256). Elsewhere DC's defaults above.
DC_DATASETS = {"hopper-medium": {"K": 8, "embed_dim": 256}}


# The ways QT's code (ql_trainer.py, ql_DT.py) trains differently from the paper's equations.
# --qt-code turns them on, one by one or all, so a run can measure what each changes
# (scripts/experiments.py, grid qt-code). Off, this file follows the paper.
QT_CODE = {
    "q-norm": "the Q term from a random head Q_j(s, π), over the other head's E|Q(s, π)| (Eq. 10: E|Q(s, a)|)",
    "state-loss": "a next-state prediction MSE, from the action tokens, added to the actor's loss",
    "init": "GPT-2 initialization of the blocks' linear layers: weights N(0, 0.02), biases 0",
    "adam-l2": "the actor's optimizer Adam with the weight decay as L2 (DC code: AdamW)",
    "target-policy": "π_θ' keeps its initial weights before ema_start, and its dropout on",
}


def qt_code(cfg: Config) -> set:
    """The names in --qt-code ('all' = every one)."""
    names = {n.strip() for n in cfg.qt_code.split(",") if n.strip()}
    return set(QT_CODE) if "all" in names else names


def method_config(method: str, **options) -> Config:
    """The Config of a method's preset, with `options` given explicitly on top."""
    if method not in METHODS:
        raise ValueError(f"--method {method!r}: use one of {', '.join(METHODS)}")
    preset = METHODS[method] | (DC_DATASETS.get(options.get("env", ""), {}) if method == "dc" else {})
    return Config(**(preset | {"method": method} | options))


# Per-dataset settings of QT's code (run.sh): (η, grad clip, K, cosine period T in steps).
# QT steps CosineAnnealingLR(T_max = max_iters) once per iteration of 1000 steps and
# early-stops near 100k steps (51k on Maze2D), so on most datasets its LR ends near
# 0.9x the start, 0.5x on maze2d-umaze/-medium, and 0 on halfcheetah-medium-expert.
T_QT = 500_000
DATASET_SETTINGS = {
    "halfcheetah-medium": (5.0, 15, 5), "halfcheetah-medium-replay": (5.0, 15, 5),
    "halfcheetah-medium-expert": (0.4, 15, 20, 100_000),
    "hopper-medium": (1.0, 9, 20), "hopper-medium-expert": (1.0, 9, 20),
    "hopper-medium-replay": (3.0, 9, 20),
    "walker2d-medium": (2.0, 5, 20), "walker2d-medium-replay": (2.0, 5, 20),
    "walker2d-medium-expert": (2.0, 5, 20),
    "pen-human": (0.1, 9, 20), "pen-cloned": (0.1, 9, 20),
    "hammer-human": (0.1, 5, 20), "hammer-cloned": (0.01, 9, 20),
    "door-human": (0.005, 9, 20), "door-cloned": (0.001, 9, 20),
    "maze2d-open": (0.01, 9, 20), "maze2d-open-dense": (0.01, 9, 20),
    "maze2d-umaze": (5.0, 20, 20, 100_000), "maze2d-umaze-dense": (3.0, 5, 20),
    "maze2d-medium": (5.0, 9, 20, 100_000), "maze2d-medium-dense": (5.0, 9, 20, 100_000),
    "maze2d-large": (4.0, 9, 20), "maze2d-large-dense": (4.0, 9, 20),
}
# Per-env R̂ scale and inference target returns of QT's code, by name prefix.
ENV_SETTINGS = {
    "hopper": (1000.0, (3600, 1800)), "halfcheetah": (1000.0, (12000, 9000, 6000)),
    "walker2d": (1000.0, (5000, 4000, 2500)), "pen": (1000.0, (12000, 6000)),
    "hammer": (1000.0, (12000, 6000, 3000)), "door": (100.0, (2000, 1000, 500)),
    "maze2d": (10.0, (300, 200, 150, 100, 50, 20)),
}
DEFAULT_SETTINGS = (1.0, 9, 20)  # datasets outside QT's table (e.g. *-expert, files)


def dataset_settings(cfg: Config, name: str, max_return: float) -> dict:
    """Fill the per-dataset fields left at their 'from the table' value."""
    eta, clip, K, period = (DATASET_SETTINGS.get(name, DEFAULT_SETTINGS) + (T_QT,))[:4]
    prefix = name.split("-")[0]
    # A file outside the table: target the best return in the data, scaled to about 1.
    scale, targets = ENV_SETTINGS.get(prefix, (max(1.0, abs(max_return)), (max_return,)))
    if cfg.targets:
        targets = tuple(float(t) for t in cfg.targets.split(","))
    if not cfg.critic:   # nothing scores candidates: DC conditions on one target, the first (highest)
        targets = targets[:1]
    return dict(eta=cfg.eta if cfg.eta >= 0 else eta, grad_clip=cfg.grad_clip if cfg.grad_clip >= 0 else clip,
                K=cfg.K or K, lr_period=cfg.lr_period or period, rtg_scale=cfg.rtg_scale or scale,
                targets=tuple(float(t) for t in targets))


# ============================================================================
# §2.1 Eq. (1), §3.2 Eq. (3): data, returns-to-go, K-step windows
# ============================================================================
def returns_to_go(rewards) -> np.ndarray:
    """Eq. (1): R̂_t = Σ_{t'=t}^{T} r_t', undiscounted, for one trajectory.

    returns_to_go([1, 2, 3]) -> [6, 5, 3]
    """
    r = np.asarray(rewards, dtype=np.float64)
    return np.cumsum(r[::-1])[::-1].copy()


class Dataset:
    """Trajectories split at terminals | timeouts, stored flat on the device.

    A window is drawn by picking one transition uniformly at random: that picks
    trajectory j with probability len_j / N and a start uniform in [0, len_j-1],
    QT's rule (QT's last commit draws hopper-medium* starts from [0, len-K-1] only,
    so those windows are always full and never reach an episode's last row; not
    followed here). The window covers start … min(start+K, end)-1 and is left-padded
    to K steps, so its last real step t is always position K-1. `terminal` says
    whether s_t is a terminal row (the episode ended there, not by a timeout).

    `holdout` keeps floor(holdout · n_traj) trajectories out of training, the same ones for
    every seed and method; `heldout_windows` draws a fixed set of windows from them.
    """

    def __init__(self, arrays: dict, device="cpu", holdout: float = 0.0):
        obs, act, rew = arrays["observations"], arrays["actions"], arrays["rewards"]
        n = len(obs)
        ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)) + 1
        ends = np.unique(np.append(ends, n))                     # a stream may end mid-episode
        starts = np.concatenate([[0], ends[:-1]])
        lengths = ends - starts
        traj_of = np.repeat(np.arange(len(lengths)), lengths)    # [N] trajectory of each row
        # Eq. (1) for all trajectories at once: suffix sums within each trajectory
        suffix = np.concatenate([np.cumsum(rew[::-1].astype(np.float64))[::-1], [0.0]])
        rtg = suffix[:n] - suffix[ends[traj_of]]
        self.traj_returns = rtg[starts]                          # [n_traj] undiscounted returns
        self.state_mean = obs.mean(0).astype(np.float32)
        self.state_std = (obs.std(0) + 1e-6).astype(np.float32)  # QT: std + 1e-6
        self.n, self.n_traj, self.max_len = n, len(lengths), int(lengths.max())
        self.state_dim, self.act_dim = obs.shape[1], act.shape[1]
        t = lambda x, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(x), dtype=dt, device=device)
        self.states = t((obs - self.state_mean) / self.state_std)
        self.actions, self.rewards = t(act), t(rew)
        self.rtg = t(rtg)                                        # unscaled; build() divides by the scale
        self.terminal = t(arrays["terminals"], torch.bool)       # [N] a terminal row ends its trajectory
        self.timesteps = t(np.arange(n) - starts[traj_of], torch.long)
        self.start_of, self.end_of = t(starts[traj_of], torch.long), t(ends[traj_of], torch.long)
        held = np.random.default_rng(0).permutation(len(lengths))[:min(int(holdout * len(lengths)), len(lengths) - 1)]
        is_held = np.isin(traj_of, held)
        self.train_rows, self.heldout_rows = t(np.flatnonzero(~is_held), torch.long), t(np.flatnonzero(is_held), torch.long)

    def sample(self, batch_size: int, K: int, generator: torch.Generator, rows=None) -> dict:
        """Eq. (3): B windows of K steps; every tensor is [B, K, ...]; mask 1 = real step.
        The windows start at rows drawn uniformly from `rows` (default: the training rows)."""
        dev = self.states.device
        rows = self.train_rows if rows is None else rows
        i = rows[torch.randint(0, len(rows), (batch_size,), device=dev, generator=generator)]
        last = torch.minimum(i + K, self.end_of[i]) - 1                    # [B] index of step t
        idx = last[:, None] - (K - 1) + torch.arange(K, device=dev)        # [B, K]
        mask = idx >= i[:, None]                                           # left padding
        idx = torch.where(mask, idx, last[:, None])                        # any valid row; masked below
        m = mask.float()
        return dict(states=self.states[idx] * m[..., None], actions=self.actions[idx] * m[..., None],
                    rewards=self.rewards[idx] * m, rtg=self.rtg[idx] * m,
                    timesteps=self.timesteps[idx] * mask, mask=m, terminal=self.terminal[last])

    def heldout_windows(self, n: int, K: int) -> dict | None:
        """A fixed set of n windows from the held-out trajectories (None when none are held out)."""
        if len(self.heldout_rows) == 0:
            return None
        gen = torch.Generator(device=self.states.device).manual_seed(0)
        return self.sample(n, K, gen, rows=self.heldout_rows)


# ============================================================================
# §3.2 Eq. (4)-(6): the Decision ConvFormer (and QT's transformer, one flag away)
# ============================================================================
class CausalConvMixer(nn.Module):
    """Eq. (5) token mixer: a causal depthwise convolution of window L over the
    interleaved sequence, with a separate filter (and bias) for R̂, s and a tokens.

    Output at position p (token type k = p mod 3) is
        y[p, c] = b[k, c] + Σ_{l=0}^{L-1} w[k, c, l] · x[p-L+1+l, c],   x[<0] = 0,
    so s_t sees a_{t-2}, R̂_{t-1}, s_{t-1}, a_{t-1}, R̂_t, s_t for L = 6.
    DC code: runs all three filters over every position and keeps one in three;
    here each position is computed once, as a sum of L shifted copies.
    """

    def __init__(self, d: int, window: int):
        super().__init__()
        self.window = window
        self.weight = nn.Parameter(torch.randn(3, d, window) / math.sqrt(window))  # [type, d, L]
        self.bias = nn.Parameter(torch.zeros(3, d))

    def forward(self, x, token_mask=None):                # x [B, T, d], T = 3k tokens from an R̂ token
        # Padded tokens are zeroed before mixing, so a window padded on the left gives its
        # real tokens the outputs they would have with nothing before them. DC code: no mask.
        if token_mask is not None:
            x = x * token_mask
        T, L = x.shape[1], self.window
        types = torch.arange(T, device=x.device) % 3                       # 0 R̂, 1 s, 2 a
        w, xp = self.weight[types], F.pad(x, (0, 0, L - 1, 0))           # [T, d, L]; zeros before the start
        y = self.bias[types] + xp[:, :T] * w[..., 0]
        for l in range(1, L):                                           # L taps, not a loop over samples
            y = y + xp[:, l:l + T] * w[..., l]
        return y


class CausalSelfAttention(nn.Module):
    """QT's token mixer (GPT-2): causal multi-head self-attention over the 3K tokens, dropout on
    the attention weights and the output. Padded keys are hidden, as QT's attention mask does
    (a padded query sees itself only, so no row is empty). No positional embedding but the
    timestep embedding, as in QT and DT."""

    def __init__(self, d: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads, self.p = n_heads, dropout
        self.qkv, self.proj, self.drop = nn.Linear(d, 3 * d), nn.Linear(d, d), nn.Dropout(dropout)

    def forward(self, x, token_mask):                               # x [B, T, d]
        B, T, d = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        eye = torch.eye(T, dtype=torch.bool, device=x.device)
        causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()
        seen = causal & (token_mask[:, None, :, 0].bool() | eye)               # [B, T query, T key]
        y = F.scaled_dot_product_attention(q, k, v, seen[:, None], dropout_p=self.p if self.training else 0.0)
        return self.drop(self.proj(y.transpose(1, 2).reshape(B, T, d)))


class Block(nn.Module):
    """Eq. (6): Z = Mix(LN(τ)) + τ, then Z + FFN(LN(Z)); FFN = Linear(d,4d) → act → Linear(4d,d).
    Mix is the conv mixer with GELU in the FFN (DC), or attention with ReLU (QT's GPT-2 blocks)."""

    def __init__(self, d: int, window: int, dropout: float, mixer: str = "conv", n_heads: int = 4):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        conv = mixer == "conv"
        self.mixer = CausalConvMixer(d, window) if conv else CausalSelfAttention(d, n_heads, dropout)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU() if conv else nn.ReLU(), nn.Linear(4 * d, d),
                                 nn.Dropout(dropout))

    def forward(self, x, token_mask, keep=None):  # x [B, T, d]; token_mask [B, T, 1]
        x = x + self.mixer(self.ln1(x), token_mask)
        if keep is not None:  # positions whose output is needed later; the FFN acts per token
            x = x[:, keep]
        return x + self.mlp(self.ln2(x))


class ConvFormer(nn.Module):
    """The actor π_θ: (R̂, s, a) windows → actions at the state tokens. mixer="attention"
    makes it QT's transformer; everything else is shared."""

    def __init__(self, state_dim, act_dim, max_ep_len, d=128, n_layers=3, window=6, dropout=0.1, K=20,
                 mixer="conv", n_heads=4, state_head=False, init="torch"):
        super().__init__()
        self.state_dim, self.act_dim, self.max_ep_len, self.mixer = state_dim, act_dim, max_ep_len, mixer
        self.embed_rtg, self.embed_state = nn.Linear(1, d), nn.Linear(state_dim, d)
        self.embed_action, self.embed_time = nn.Linear(act_dim, d), nn.Embedding(max_ep_len, d)
        self.embed_ln, self.drop = nn.LayerNorm(d), nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(d, window, dropout, mixer, n_heads) for _ in range(n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, act_dim)
        if init in ("gpt2", "dc"):   # GPT-2's init inside the blocks (embeddings and heads keep PyTorch's)
            for m in self.blocks.modules():
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, 0.0, 0.02)
                    nn.init.zeros_(m.bias)
                elif isinstance(m, CausalConvMixer) and init == "dc":   # DC code: nn.Conv1d's default,
                    bound = 1 / math.sqrt(window)                      # U(±1/√fan_in), fan_in = L (depthwise)
                    nn.init.uniform_(m.weight, -bound, bound)
                    nn.init.uniform_(m.bias, -bound, bound)
        # QT code predicts s_{i+1} from the a_i token and trains it beside the actions (--qt-code state-loss)
        self.predict_state = nn.Linear(d, state_dim) if state_head else None
        self.receptive_field = n_layers * (window - 1) + 1  # tokens the last output can see (conv)
        # Timesteps of context inference needs: 3k-1 tokens up to s_t must cover the field, and
        # never more than the K steps training windows hold. Attention sees the whole window.
        # Feeding only these (â_t, inference) makes a default-size step 1.24x (bench --devices).
        self.context_needed = min(K, math.ceil((self.receptive_field + 1) / 3)) if mixer == "conv" else K

    def embed(self, rtg, states, actions, timesteps):
        """Eq. (3)-(4): [B, K] R̂, [B, K, s], [B, K, a], [B, K] t → [B, 3K, d] as (R̂_0, s_0, a_0, R̂_1, ...)."""
        B, K = timesteps.shape
        time = self.embed_time(timesteps.clamp(max=self.max_ep_len - 1))
        tokens = torch.stack([self.embed_rtg(rtg[..., None]) + time, self.embed_state(states) + time,
                              self.embed_action(actions) + time], dim=2)         # [B, K, 3, d]
        return self.embed_ln(tokens.reshape(B, 3 * K, -1))

    def forward(self, rtg, states, actions, timesteps, mask, last_only=False, next_states=False):
        """Actions π(τ)_i at every state token: [B, K, act_dim]; last_only: the one at s_t, [B, act_dim].
        mask [B, K]: 1 = real step. next_states: also the predicted s_{i+1} [B, K, state_dim] (QT code).

        The final a_t token of the 3K sequence cannot reach s_t through the causal
        mixer, so the paper's 3K-1 tokens and these 3K give the same actions. Only
        state tokens feed the head, so the last block runs its FFN on them alone
        (1.17x a default-size step on one thread: scripts/bench.py --devices).
        """
        token_mask = mask.repeat_interleave(3, dim=1)[..., None]                 # [B, 3K, 1]
        x = self.drop(self.embed(rtg, states, actions, timesteps))              # [B, 3K, d]
        keep = None if next_states else slice(1, None, 3)
        for i, block in enumerate(self.blocks):
            x = block(x, token_mask, keep=keep if i == len(self.blocks) - 1 else None)
        if next_states:
            h = self.ln_f(x)
            return torch.tanh(self.head(h[:, 1::3])), self.predict_state(h[:, 2::3])
        a = torch.tanh(self.head(self.ln_f(x)))                                 # [B, K, act]
        return a[:, -1] if last_only else a


# ============================================================================
# §3.1 Eq. (2): behaviour-cloning loss L_DC
# ============================================================================
def masked_mean(x, mask) -> torch.Tensor:
    """Mean of x over the entries where mask = 1 (real steps; mask broadcasts over x's leading dims)."""
    return (x * mask).sum() / mask.sum().clamp(min=1)


def bc_loss(pred, target, mask) -> torch.Tensor:
    """Eq. (2): mean of (a_i - π(τ)_i)² over real steps and action dimensions.

    The paper's 1/K becomes 1 / (number of real steps) on padded windows; the mean
    over action dimensions follows DC and QT, whose η values this file uses.
    QT code adds a next-state prediction loss (weight 1) to this; Eq. (2) has none
    (--qt-code state-loss: next_state_loss).
    """
    se = ((pred - target) ** 2).mean(-1)                                   # [B, K]
    return masked_mean(se, mask)


def next_state_loss(s_pred, states, mask) -> torch.Tensor:
    """QT code's auxiliary loss: mean of (s_{i+1} - ŝ_{i+1})² over the real steps i < K-1 and state dims."""
    return masked_mean(((s_pred[:, :-1] - states[:, 1:]) ** 2).mean(-1), mask[:, :-1])


# ============================================================================
# §3.3: twin critics, their targets, the target policy
# ============================================================================
class TwinQ(nn.Module):
    """Q_φ1, Q_φ2 on (normalized s, a), applied per timestep; QT's MLP, one for each:
    Linear(s+a, h) → Mish → Linear(h, h) → Mish → Linear(h, h) → Mish → Linear(h, 1).
    (Batching the two into one bmm per layer was measured: no faster, so it is not done.)
    """

    def __init__(self, state_dim, act_dim, hidden=256):
        super().__init__()
        mlp = lambda: nn.Sequential(nn.Linear(state_dim + act_dim, hidden), nn.Mish(), nn.Linear(hidden, hidden),
                                    nn.Mish(), nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, 1))
        self.q1, self.q2 = mlp(), mlp()

    def forward(self, states, actions, heads: int = 2):
        """[..., s], [..., a] → [heads, ...]: Q1 and Q2 (heads=1: Q1 alone) for every leading index."""
        x = torch.cat([states, actions], -1)
        return torch.stack([q(x)[..., 0] for q in (self.q1, self.q2)[:heads]])


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float):
    """φ' ← (1 - τ) φ' + τ φ for every parameter."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, decay: float):
    """θ' ← decay · θ' + (1 - decay) · θ (the same rule as Polyak, with τ = 1 - decay)."""
    polyak_update(target, online, 1.0 - decay)


# ============================================================================
# §3.3 Eq. (7)-(8): n-step targets and the critic loss
# ============================================================================
def nstep_targets(rewards, v_t, gamma: float) -> torch.Tensor:
    """Eq. (8) for every position m of a window whose last step is t = K-1:
        Q̂_m = Σ_{j=m}^{t-1} γ^{j-m} r_j + γ^{t-m} · V_t,   m = 0 … t   (Q̂_t = V_t)
    rewards [B, K], v_t [B] → [B, K]. V_t is Eq. (8)'s bootstrap min_i Q'_i(s_t, â_t)
    while the episode goes on. At a terminal s_t the episode ends after a_t, so
    Q(s_t, a_t) is exactly r_t: the caller passes V_t = r_t, which makes
    Q̂_m = Σ_{j=m}^{t} γ^{j-m} r_j, Eq. (8) with its bootstrap replaced by the known
    value (nothing comes after a terminal). QT code instead multiplies the bootstrap
    by (1 - done_t) and zeroes r_t, so a terminal step's reward is never learned.
    One matmul with the upper-triangular matrix G[m, j] = γ^{j-m}, j ≤ t-1.
    """
    K = rewards.shape[1]
    m = torch.arange(K, device=rewards.device, dtype=torch.float32)
    power = m[None, :-1] - m[:, None]                                     # [m, j] = j - m, j < t
    G = torch.where(power >= 0, gamma ** power.clamp(min=0), torch.zeros_like(power))   # [K, K-1]
    return rewards[:, :K - 1].float() @ G.T + v_t.float()[:, None] * gamma ** (K - 1 - m)


def critic_loss(q, q_hat, mask, terminal) -> torch.Tensor:
    """Eq. (7): Σ_i mean over real positions m ≤ t-1 of (Q̂_m - Q_φi(s_m, a_m))².
    q [2, B, K], q_hat [B, K], mask [B, K], terminal [B]. Position t is trained only
    where s_t is terminal (toward r_t); elsewhere Q̂_t would be its own bootstrap."""
    m = torch.cat([mask[:, :-1], terminal[:, None].to(mask.dtype)], 1)
    return masked_mean((q - q_hat[None]) ** 2, m)             # a sum over the two heads of their means


# ============================================================================
# §3.3 Eq. (9)-(10): the α-normalized combined actor loss
# ============================================================================
def q_alpha(eta: float, q, mask=None) -> torch.Tensor:
    """Eq. (10): α = η / E|Q_φ(s, a)|, with no gradient through α (TD3+BC's normalization).
    With a mask, the mean runs over the entries where mask = 1."""
    a = q.detach().abs()
    mean = a.mean() if mask is None else masked_mean(a, mask)
    return eta / mean.clamp(min=1e-6)


def actor_loss(pred, batch, q_pi, alpha):
    """Eq. (9): L(θ) = L_DC(θ) - α · E_{s_i ∈ τ} Q_φ(s_i, π(τ)_i), both over real steps.
    q_pi [B, K] = Q_φ1(s_i, π(τ)_i). QT code picks Q1 or Q2 at random each step;
    the paper writes one Q_φ, so this uses Q_φ1."""
    mask = batch["mask"]
    l_dc = bc_loss(pred, batch["actions"], mask)
    l_q = -alpha * masked_mean(q_pi, mask)
    return l_dc + l_q, l_dc, l_q


class QDC:
    """The actor, twin critics, their targets and optimizers, and one training step."""

    def __init__(self, cfg: Config, s: dict, state_dim, act_dim, max_ep_len, device):
        self.cfg, self.s, self.device = cfg, s, device
        self.qt = qt_code(cfg)
        self.actor = ConvFormer(state_dim, act_dim, max_ep_len, cfg.embed_dim, cfg.n_layers, cfg.conv_window,
                                cfg.dropout, s["K"], cfg.mixer, cfg.n_heads, state_head="state-loss" in self.qt,
                                init="gpt2" if "init" in self.qt else cfg.init).to(device)
        self.critic = TwinQ(state_dim, act_dim).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False).eval()  # π_θ', no dropout
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)   # Q_φ1', Q_φ2'
        # DC code: AdamW; QT code: Adam with L2 weight decay. QT's cosine schedule over
        # T = lr_period steps, which does not depend on --steps (so a resumed run can be
        # extended without changing the LR it already used); QT steps it every 1000 steps.
        # foreach: the same arithmetic as the per-parameter loop (bit-identical), 6 % faster a step on one thread
        adam = torch.optim.Adam if "adam-l2" in self.qt else torch.optim.AdamW
        self.actor_opt = adam(self.actor.parameters(), cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), cfg.critic_lr, foreach=True)
        T, W = s.get("lr_period", T_QT), cfg.warmup_steps
        cosine = lambda step: 0.5 * (1 + math.cos(math.pi * min(step, T) / T))
        warmup = lambda step: min((step + 1) / W, 1.0)           # DC: LambdaLR min((t+1)/warmup, 1)
        factor = warmup if cfg.lr_schedule == "warmup" else cosine
        self.actor_sched = torch.optim.lr_scheduler.LambdaLR(self.actor_opt, factor)
        self.critic_sched = torch.optim.lr_scheduler.LambdaLR(self.critic_opt, factor)
        self.step_count = 0
        self.autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
        self.actor_fwd, self.critic_fwd = self.actor, self.critic
        if cfg.compile:
            self.actor_fwd, self.critic_fwd = torch.compile(self.actor), torch.compile(self.critic)

    @torch.no_grad()
    def critic_targets(self, b: dict) -> torch.Tensor:
        """Eq. (8): Q̂ [B, K] for every window position, in fp32 (also under --bf16)."""
        k = -self.actor.context_needed   # â_t at the last state needs only the receptive field
        self.actor_target.train("target-policy" in self.qt)    # QT code: dropout on in π_θ'
        with self.autocast:
            a_hat = self.actor_target(b["rtg"][:, k:], b["states"][:, k:], b["actions"][:, k:],
                                      b["timesteps"][:, k:], b["mask"][:, k:], last_only=True)
        self.actor_target.eval()                                # evaluation acts with it
        q_next = self.critic_target(b["states"][:, -1], a_hat.float()).min(0).values             # [B]
        v_t = torch.where(b["terminal"], b["rewards"][:, -1], q_next)    # terminal: Q(s_t, a_t) = r_t
        return nstep_targets(b["rewards"], v_t, self.cfg.gamma)

    @torch.no_grad()
    def td_error(self, b: dict) -> torch.Tensor:
        """Eq. (7)'s loss on windows without a gradient step: the TD error on held-out data."""
        with self.autocast:
            q = self.critic_fwd(b["states"], b["actions"]).float()
        return critic_loss(q, self.critic_targets(b), b["mask"], b["terminal"])

    def descend(self, opt, loss, module):
        """One clipped gradient step of `module` on `loss` (gradients into module only)."""
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=list(module.parameters()))
        if self.s["grad_clip"] > 0:
            nn.utils.clip_grad_norm_(module.parameters(), self.s["grad_clip"])
        opt.step()

    def critic_update(self, b: dict):
        """Eq. (7): regress Q_φ1, Q_φ2 at the data's (s_m, a_m) on Q̂_m. Returns (loss, Q [2, B, K])."""
        q_hat = self.critic_targets(b)
        with self.autocast:
            q = self.critic_fwd(b["states"], b["actions"]).float()                            # [2, B, K]
        loss = critic_loss(q, q_hat, b["mask"], b["terminal"])
        self.descend(self.critic_opt, loss, self.critic)
        return loss, q.detach()

    def actor_update(self, b: dict, q):
        """Eq. (9)-(10) with the online critic. q [2, B, K]: the critics at the data's actions.
        Returns (L_DC, L_Q, α, mean Q1(s, π(τ)) over real steps)."""
        with self.autocast:
            pred = self.actor_fwd(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"],
                                  next_states="state-loss" in self.qt)
        pred, s_pred = pred if isinstance(pred, tuple) else (pred, None)
        if self.s["eta"] > 0 and "q-norm" in self.qt:
            # QT code: Q_j(s, π) of a random head j, over the other head's E|Q(s, π)|
            with self.autocast:
                q_both = self.critic_fwd(b["states"], pred).float()                # [2, B, K]
            j = int(torch.randint(2, ()))      # the CPU generator: no device sync; saved with the run
            alpha, q_pi = q_alpha(self.s["eta"], q_both[1 - j], b["mask"]), q_both[j]
        elif self.s["eta"] > 0:
            # Eq. (10) averages |Q_φ(s, a)| over the window's (s, a) pairs: the data's actions,
            # already evaluated in critic_update. QT and TD3+BC code use |Q| at the policy's actions.
            alpha = q_alpha(self.s["eta"], q[0], b["mask"])      # masked mean: no host sync
            with self.autocast:
                q_pi = self.critic_fwd(b["states"], pred, heads=1)[0].float()    # [B, K]: Q1 only
        else:   # η = 0: α·Q is 0, so the critic's forward and backward here would be wasted
            alpha, q_pi = torch.zeros((), device=pred.device), torch.zeros_like(b["mask"])
        loss, l_dc, l_q = actor_loss(pred.float(), b, q_pi, alpha)
        if s_pred is not None:
            loss = loss + next_state_loss(s_pred.float(), b["states"], b["mask"])
        self.descend(self.actor_opt, loss, self.actor)
        return l_dc, l_q, alpha, masked_mean(q_pi.detach(), b["mask"])

    def update_targets(self):
        """Q_φ' by Polyak every step; π_θ' a copy before ema_start, then an EMA every ema_every steps."""
        if self.cfg.critic:
            polyak_update(self.critic_target, self.critic, self.cfg.tau)
        if self.step_count < self.cfg.ema_start:
            # QT code never syncs π_θ' before step 1000 (it stays at the initial weights).
            if "target-policy" not in self.qt:
                polyak_update(self.actor_target, self.actor, 1.0)
        elif self.step_count % self.cfg.ema_every == 0:
            ema_update(self.actor_target, self.actor, self.cfg.ema_decay)

    def train_step(self, b: dict) -> dict:
        """One update of the critics (Eq. 7-8), the actor (Eq. 9-10) and the targets.
        Returns detached loss tensors; nothing here waits for the device."""
        zero = torch.zeros((), device=b["mask"].device)
        l_critic, q = self.critic_update(b) if self.cfg.critic else (zero, None)   # DC: no critic at all
        l_dc, l_q, alpha, q_pi = self.actor_update(b, q)
        self.actor_sched.step()
        if self.cfg.critic:
            self.critic_sched.step()
        self.step_count += 1
        self.update_targets()
        q_data = zero if q is None else masked_mean(q[0], b["mask"])
        return dict(critic=l_critic.detach(), bc=l_dc.detach(), q=l_q.detach(), alpha=alpha,
                    q_mean=q_data, q_pi=q_pi)

    def state_dict(self) -> dict:
        return {k: getattr(self, k).state_dict() for k in
                ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt",
                 "actor_sched", "critic_sched")} | {"step_count": self.step_count}

    def load_state_dict(self, sd: dict):
        for k, v in sd.items():
            if k == "step_count":
                self.step_count = v
            else:
                getattr(self, k).load_state_dict(v)


# ============================================================================
# §3.3 (end): inference with candidate returns-to-go
# ============================================================================
@torch.no_grad()
def select_actions(actor, critic_target, ctx: dict, cand_rtg, crop: bool = True):
    """Score every candidate's action with min(Q1', Q2')(s_t, â) and keep the best.

    ctx holds the shared history of E envs: states [E, k, s], actions [E, k, a],
    timesteps [E, k], mask [E, k]; cand_rtg [E, C, k] is each candidate's R̂ history.
    All E·C rows go through the actor in ONE forward pass. With crop, only the last
    `actor.context_needed` steps are fed: the receptive field N·(L-1)+1 tokens.
    QT code samples a row from softmax(Q); the paper selects the highest Q.
    Returns (actions [E, a], chosen candidate index [E], Q of all candidates [E, C]).
    """
    E, C, k = cand_rtg.shape
    if crop:
        k = min(k, actor.context_needed)
    rep = lambda x: x[:, None].expand(E, C, *x.shape[1:]).reshape(E * C, *x.shape[1:])
    s, a = ctx["states"][:, -k:], ctx["actions"][:, -k:]
    args = (cand_rtg[:, :, -k:].reshape(E * C, k), rep(s), rep(a), rep(ctx["timesteps"][:, -k:]),
            rep(ctx["mask"][:, -k:]))
    pred = actor(*args, last_only=True)                                                # [E·C, act]
    with torch.autocast(pred.device.type, enabled=False):   # fp32 scores: bf16 would tie close Q's
        q = critic_target(rep(s[:, -1]).float(), pred.float()).min(0).values.reshape(E, C)
    best = q.argmax(1)
    return pred.reshape(E, C, -1)[torch.arange(E), best], best, q


def candidate_rtgs(base_hist, q_estimate, cfg_noise: float, n_candidates: int, gen) -> torch.Tensor:
    """Build [E, C, k] candidate R̂ histories from the base targets' histories [E, T, k].

    Rows 0..T-1: the base targets. Then noisy copies cycling through the targets,
    whose current R̂ gets N(0, noise²). If q_estimate [E] is given, the last row's
    current R̂ is that critic-derived estimate. QT code also fills rows with
    N(0, 1) histories; those are left out here.
    """
    E, T, k = base_hist.shape
    C = max(n_candidates, T)
    rows = torch.arange(C, device=base_hist.device) % T
    cand = base_hist[:, rows].clone()                                       # [E, C, k]
    noise = torch.randn(E, C - T, generator=gen, device=gen.device).to(cand.device) * cfg_noise
    cand[:, T:, -1] += noise
    if q_estimate is not None and C > T:
        cand[:, -1, -1] = q_estimate
    return cand


def evaluate(agent: QDC, source, s: dict, stats, episodes: int, seed: int, cfg: Config) -> dict:
    """Run `episodes` episodes in lockstep; all their candidates share one forward pass per env step.

    Each base target R̂ starts at target / scale and is decremented by r / scale
    after every step (Eq. 1 run forwards). Returns raw and normalized scores,
    mean ± standard error over episodes, which base target each chosen candidate came
    from (fractions; "critic" for the critic's row) and, where the env reports
    `success` (Maze2D), the fraction of episodes that reach the goal and their mean
    steps to it. Acts with π_θ' (the EMA actor the critic's targets use); QT code
    acts with the online actor in eval mode (--eval-actor online).
    """
    actor = agent.actor if cfg.eval_actor == "online" else agent.actor_target
    critic_t, dev, was_training = agent.critic_target, agent.device, actor.training   # Q_φ'
    actor.eval()
    envs = [source.make_env() for _ in range(episodes)]
    mean, std = (torch.as_tensor(x, device=dev, dtype=torch.float32) for x in stats)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
    E, k = episodes, actor.context_needed
    shift = lambda x, new: torch.cat([x[:, 1:], new[:, None]], 1)         # drop oldest step, append newest
    hist = dict(states=torch.zeros(E, k, actor.state_dim, device=dev),
                actions=torch.zeros(E, k, actor.act_dim, device=dev),
                timesteps=torch.zeros(E, k, dtype=torch.long, device=dev), mask=torch.zeros(E, k, device=dev))
    cur = (torch.tensor(s["targets"], device=dev) / s["rtg_scale"]).expand(E, -1).clone()  # [E, T]
    base = torch.zeros(E, k, cur.shape[1], device=dev)                                   # R̂ history
    gen = torch.Generator().manual_seed(seed)
    returns, lengths, active = np.zeros(E), np.zeros(E, int), np.ones(E, bool)
    reached, success_seen = np.full(E, -1), False                  # step at which each episode hit the goal
    T = cur.shape[1]
    chosen = np.zeros(T + 1)                                       # picks per base target, then the critic row
    q_est, t = None, 0
    while active.any():
        hist["states"] = shift(hist["states"], (torch.as_tensor(obs, device=dev) - mean) / std)
        hist["actions"] = shift(hist["actions"], torch.zeros(E, actor.act_dim, device=dev))  # a_t slot
        hist["timesteps"] = shift(hist["timesteps"], torch.full((E,), t, device=dev))
        hist["mask"] = shift(hist["mask"], torch.ones(E, device=dev))
        base = shift(base, cur)
        critic_row = q_est is not None and cfg.critic_rtg and t > 0 and cfg.n_candidates > T
        cand = candidate_rtgs(base.transpose(1, 2), q_est if critic_row else None,
                              cfg.rtg_noise, cfg.n_candidates, gen)
        live_np = np.flatnonzero(active)
        live = torch.as_tensor(live_np, device=dev)
        with agent.autocast:
            act, best, _ = select_actions(actor, critic_t, {key: v[live] for key, v in hist.items()}, cand[live])
        hist["actions"][live, -1] = act.float()
        r, act_np, best = np.zeros(E), act.float().cpu().numpy(), best.cpu().numpy()   # host copies
        np.add.at(chosen, np.where(critic_row & (best == cand.shape[1] - 1), T, best % T), 1)
        for j, i in enumerate(live_np):
            obs[i], r[i], term, trunc, info = envs[i].step(act_np[j])
            returns[i] += r[i]
            lengths[i] += 1
            active[i] = not (term or trunc)
            if "success" in info:
                success_seen = True
                if info["success"] and reached[i] < 0:
                    reached[i] = lengths[i]
        r_t = torch.as_tensor(r, device=dev, dtype=torch.float32)
        cur = cur - r_t[:, None] / s["rtg_scale"]
        if cfg.critic_rtg:
            # Q(s_t, a_t) ≈ r_t + γ·V(s_{t+1}), so Q - r_t estimates the return still to come.
            # Q is discounted and R̂ is not: a rough, critic-derived candidate. QT code: Q - r_t / scale,
            # raw Q less a scaled reward (and it scores one at t = 0 too, from the zero padding).
            q_sa = critic_t(hist["states"][:, -1], hist["actions"][:, -1]).min(0).values
            q_est = (q_sa - r_t) / s["rtg_scale"]
        t += 1
    for env in envs:
        env.close()
    se = lambda x: float(x.std(ddof=1) / math.sqrt(E)) if E > 1 else 0.0   # standard error of the mean
    actor.train(was_training)                  # the online actor goes back to training, dropout on
    out = dict(return_mean=float(returns.mean()), return_se=se(returns), length_mean=float(lengths.mean()),
               episodes=E, chosen={**{f"{g:g}": float(c) for g, c in zip(s["targets"], chosen[:T] / chosen.sum())},
                                   "critic": float(chosen[T] / chosen.sum())})
    if success_seen:
        out.update(success_rate=float((reached >= 0).mean()),
                   steps_to_goal=float(reached[reached >= 0].mean()) if (reached >= 0).any() else None)
    if source.ref_min is not None and source.ref_max is not None:
        norm = 100 * (returns - source.ref_min) / (source.ref_max - source.ref_min)
        out.update(score=float(norm.mean()), score_se=se(norm))
    return out


# ============================================================================
# §4-5: training and the run (its plumbing — option checks, run folders, checkpoints, logs,
# --eval-only — is in scripts/run_io.py)
# ============================================================================
def plumbing():
    """scripts/run_io.py, the run plumbing, imported on first use."""
    if os.path.join(ROOT, "scripts") not in sys.path:
        sys.path.insert(0, os.path.join(ROOT, "scripts"))
    import run_io
    return run_io


def build(cfg: Config, source, device):
    """Dataset, per-dataset settings and agent for a config."""
    import data
    arrays = data.load_d4rl(source.path)
    reach = float(np.abs(arrays["actions"]).max())
    if reach > 1 + 1e-4:
        raise ValueError(f"{source.path}: actions reach {reach:.4g} but the actor's tanh head outputs [-1, 1]; "
                         "rescale the file's actions (and the env's) into [-1, 1]")
    ds = Dataset(arrays, device=device, holdout=cfg.holdout)
    s = dataset_settings(cfg, source.name, float(ds.traj_returns.max()))
    ds.rtg = ds.rtg / s["rtg_scale"]
    agent = QDC(cfg, s, ds.state_dim, ds.act_dim, max(ds.max_len, 1000), device)
    return ds, s, agent


def train(run) -> int | None:
    """The training loop. A checkpoint is saved before every evaluation and after it, and every
    cfg.checkpoint_minutes at a logged step (a kill -9 loses at most that); Ctrl-C / SIGTERM finish
    the step, save and return its number. The checkpoint before an evaluation holds its row's loss
    sums (`pending`): a run that dies in that evaluation resumes by making it and writing the row."""
    cfg, stop = run.cfg, plumbing().StopRequests()   # Ctrl-C / SIGTERM: stop after this step
    sums, n_sum, t_log, ev_s = {}, 0, time.time(), run.eval_seconds
    t_ckpt = t_log
    held = run.ds.heldout_windows(512, run.s["K"]) if cfg.critic else None   # the same windows all run
    busy = lambda: time.time() - t_log - (run.eval_seconds - ev_s)   # training seconds since the last row

    def write_row(step, ev, sums, n_sum, seconds):
        losses = {k: float(v) / n_sum for k, v in sums.items()}    # the only device sync
        if held is not None:
            losses["td_heldout"] = float(run.agent.td_error(held))
        run.log(step, losses, n_sum / max(seconds, 1e-9), ev)

    with stop:
        if run.pending:   # the run stopped between this step's checkpoint and its row: write the row
            p = run.pending
            write_row(run.start, run.evaluate(run.start) if p["evaluate"] else None, p["sums"], p["n_sum"],
                      p["seconds"])
        for step in range(run.start + 1, cfg.steps + 1):
            out = run.agent.train_step(run.ds.sample(cfg.batch_size, run.s["K"], run.gen))
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + v
            n_sum += 1
            last = step == cfg.steps
            ev = None
            evaluate = run.can_eval and (last or (cfg.eval_every > 0 and step % cfg.eval_every == 0))
            if evaluate or last:
                run.checkpoint(step, pending=dict(sums={k: float(v) for k, v in sums.items()}, n_sum=n_sum,
                                                  seconds=busy(), evaluate=evaluate))
                ev = run.evaluate(step) if evaluate else None
            if step % cfg.log_every == 0 or last or ev or stop:
                write_row(step, ev, sums, n_sum, busy())
                sums, n_sum, t_log, ev_s = {}, 0, time.time(), run.eval_seconds
                # at a logged step, so a resumed run's log rows average the same steps
                due = cfg.checkpoint_minutes > 0 and t_log - t_ckpt >= 60 * cfg.checkpoint_minutes
                if ev or stop or due:
                    run.checkpoint(step)
                    t_ckpt = t_log
            if stop:
                return step
    return None


def main(cfg: Config, resume: str = "") -> dict:
    """Train QDC on cfg.env (or cfg.dataset), evaluating as it goes; returns the summary.

    Writes RUN_DIR/log.csv, summary.json and checkpoint.pt. resume=RUN_DIR continues a
    run from its checkpoint (same config but for run_io.RESUMABLE_FIELDS) with identical losses.
    """
    io = plumbing()
    run = io.setup_run(cfg, resume)
    t0 = time.time()
    stopped = train(run)
    if stopped is not None:
        print(f"stopped at step {stopped}; continue with:  python qdc.py --resume {run.run_dir}")
        return dict(interrupted=True, step=stopped, run_dir=run.run_dir)
    return io.finish(run, time.time() - t0 - run.eval_seconds)


# ============================================================================
# Command line
# ============================================================================
def parse_args(argv=None):
    """The CLI is generated from Config: one flag per field (scripts/run_io.py)."""
    return plumbing().parse_args(argv)


def cli(argv=None):
    given, extra = parse_args(argv)
    io = plumbing()
    if extra["eval_only"]:
        rest = {k: v for k, v in given.items() if k not in ("eval_episodes", "device", "seed")}
        return io.evaluate_checkpoint(extra["eval_only"], given.get("eval_episodes", 10), given.get("seed"),
                                      given.get("device", "auto"), inference=rest)
    if extra["bench"]:   # the benchmark lives beside the algorithm, in scripts/bench.py
        from bench import bench
        return bench(Config(**given))
    if extra["resume"]:  # start from the checkpoint's config; flags given on the command line override it
        saved = io.load_checkpoint(io.ckpt_path_of(extra["resume"]))["config"]
        cfg = Config(**({k: v for k, v in saved.items() if k in Config.__dataclass_fields__} | given))
    else:                # the method's preset, then the flags given
        cfg = method_config(given.pop("method", "qdc"), **given)
    import data
    if not cfg.dataset:
        cfg.env = data.canonical(cfg.env)       # unknown names fail here, with the closest matches
    return main(cfg, resume=extra["resume"])


if __name__ == "__main__":
    sys.modules.setdefault("qdc", sys.modules[__name__])   # run_io's `import qdc` is this module
    try:
        result = cli()
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        sys.exit(f"error: {e}")
    if isinstance(result, dict) and result.get("interrupted"):
        sys.exit(130)   # the shell's code for a run stopped by a signal; it resumes with --resume
