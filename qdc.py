"""QDC: Q-value Regularized Decision ConvFormer, the whole algorithm and its run in one file.

Paper: Yan, Ruan, Cai, Han, Li, Zhang, "Q-value Regularized Decision ConvFormer for Offline
Reinforcement Learning". A Decision ConvFormer (DC) actor learns by behaviour cloning plus a Q term
from twin critics with n-step targets (QT's framework, Hu et al. 2024); at inference the critic
picks among the actor's actions for candidate returns-to-go.

The file follows the paper:
    §2.1 Eq. (1)        returns-to-go and K-step windows     Dataset
    §3.2 Eq. (3)-(6)    the ConvFormer actor                 CausalConvMixer, Block, ConvFormer
                        (QT's attention, --method qt)        CausalSelfAttention
    §3.1 Eq. (2)        the behaviour-cloning loss           bc_loss
    §3.3 Eq. (7)-(8)    twin critics and n-step targets      TwinQ, nstep_targets, critic_loss
    §3.3 Eq. (9)-(10)   the α-normalized actor loss          q_alpha, actor_loss, QDC
    §3.3 (end)          inference with candidate R̂           candidate_rtgs, select_actions,
                                                             inference_step, rollout
    §4                  the run                              Run, train, main

    python qdc.py --env hopper-medium --steps 1000    # --method qt | dc | bc | dc-select; --help

Resume, --eval-only and timed checkpoints live in scripts/durable.py, which imports this file.
Data: D4RL or Minari files when present, else rebuilt by data/'s recipes (not D4RL's data; every
score says which).
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import io
import json
import math
import os
import re
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import data

CKPT_FORMAT = "qdc-checkpoint-3"


# ── Configuration: one dataclass; its help strings are the --help
def option(default, help: str, type=None):
    """A Config field whose `help` becomes its flag's --help; None means "from the tables below"."""
    return dataclasses.field(default=default, metadata={"help": help, "type": type})


def float_tuple(text: str) -> tuple:
    """'300,200' → (300.0, 200.0): the --targets flag."""
    return tuple(float(t) for t in text.split(","))


@dataclasses.dataclass
class Config:
    method: str = option("qdc", "qdc | qt | dc | bc | dc-select: a preset (METHODS)")
    env: str = option("maze2d-umaze", "dataset name, e.g. hopper-medium, maze2d-umaze-dense")
    dataset: str = option("", "train on any D4RL-layout HDF5 file instead of a named dataset")
    eval_env: str = option("", "with --dataset: gymnasium id of the eval env, or 'none'")
    download: bool = option(False, "fetch D4RL's file when it is not on disk (needs network)")
    steps: int = option(100_000, "gradient steps (QT: about 100k)")
    seed: int = option(0, "training seed; evaluation episode i resets to 10000+1000·seed+i")
    batch_size: int = option(64, "windows per step (DC: 64; QT: 256)")
    K: int | None = option(None, "context length in timesteps (default: DATASET_SETTINGS)", int)
    embed_dim: int = option(128, "hidden size d (DC: 128; QT: 256)")
    n_layers: int = option(3, "blocks N (DC: 3; QT: 4)")
    conv_window: int = option(6, "token-mixer window L (DC: 6)")
    mixer: str = option("conv", "token mixer: conv (DC's, so QDC) or attention (QT's)")
    n_heads: int = option(4, "heads of the attention mixer (QT: 4)")
    dropout: float = option(0.1, "dropout on embeddings and MLP outputs (DC, QT: 0.1)")
    init: str = option("torch", "actor init: torch (PyTorch's) or dc (DC's, GPT-2's in the blocks)")
    lr: float = option(3e-4, "actor learning rate (QT: 3e-4; DC: 1e-4)")
    critic_lr: float = option(3e-4, "critic learning rate (QT: 3e-4)")
    weight_decay: float = option(1e-4, "actor AdamW weight decay (DC, QT: 1e-4)")
    lr_schedule: str = option("cosine", "cosine (QT's) or warmup (DC's: linear, then constant)")
    lr_period: int | None = option(None, "cosine period T (default: DATASET_SETTINGS)", int)
    warmup_steps: int = option(10_000, "steps of the linear warmup (DC: 10k)")
    eta: float | None = option(None, "η of Eq. (10) (default: DATASET_SETTINGS); 0 = BC", float)
    grad_clip: float | None = option(None, "gradient-norm clip, 0 off (DATASET_SETTINGS)", float)
    gamma: float = option(0.99, "discount γ of Eq. (8)")
    tau: float = option(0.005, "Polyak rate of the target critics")
    ema_decay: float = option(0.995, "EMA decay of the target policy π_θ'")
    ema_every: int = option(5, "update π_θ' every this many steps (QT: 5)")
    ema_start: int = option(1000, "before this step π_θ' is a plain copy of the actor")
    rtg_scale: float | None = option(None, "R̂ divisor (default: ENV_SETTINGS)", float)
    targets: tuple | None = option(None, "target returns, as 300,200 (ENV_SETTINGS)", float_tuple)
    n_candidates: int = option(50, "candidate R̂ rows scored per env step (QT: 50)")
    rtg_noise: float = option(0.1, "std of the noise on noisy candidates' R̂ (scaled; QT: 0.1)")
    critic_rtg: bool = option(True, "add one candidate whose current R̂ the critic estimates")
    eval_actor: str = option("target", "acting actor: target (π_θ') or online (eval mode)")
    critic: bool = option(True, "train the twin critics (off: BC on one target return)")
    eval_every: int = option(5000, "evaluate every this many steps (0 = only at the end)")
    eval_episodes: int = option(10, "episodes per evaluation, run in lockstep (at most 1000)")
    log_every: int = option(100, "progress line and log.csv row every this many steps")
    device: str = option("auto", "auto, cpu, cuda or cuda:N")
    bf16: bool = option(False, "bfloat16 autocast for the forward passes (CUDA or recent CPUs)")
    out_dir: str = option("runs", "runs go to OUT_DIR/<env>-<method>-s<seed>-<time>/")
    run_name: str = option("", "name of the run folder instead")

    @classmethod
    def arg_parser(cls) -> argparse.ArgumentParser:
        """One flag per field, its help the field's; only the flags given reach the namespace."""
        p = argparse.ArgumentParser(description="Train and evaluate QDC.")
        for f in dataclasses.fields(cls):
            kind = {"type": f.metadata["type"] or type(f.default)}
            if isinstance(f.default, bool):
                kind = {"action": argparse.BooleanOptionalAction}
            default = "" if f.default is None else f" ({f.default!r})"
            flag = "--" + f.name.replace("_", "-")
            p.add_argument(
                flag, default=argparse.SUPPRESS, help=f.metadata["help"] + default, **kind
            )
        return p


BC = {"eta": 0.0, "critic": False, "n_candidates": 1, "critic_rtg": False}
METHODS = {
    # conv mixer, η from the table, candidates scored by the critic
    "qdc": {},
    # the same framework with QT's attention mixer
    "qt": {"mixer": "attention"},
    # DC as its authors train it (beanie00/Decision-ConvFormer; each value's file and line:
    # walkthrough.md)
    "dc": BC
    | {
        "lr": 1e-4,
        "weight_decay": 1e-4,
        "lr_schedule": "warmup",
        "warmup_steps": 10_000,
        "grad_clip": 0.25,
        "init": "dc",
        "eval_actor": "online",
    },
    # QDC's recipe without the critic: the ablation of the Q term
    "bc": BC,
    # bc's actor; the critic trained only to choose among candidates
    "dc-select": {"eta": 0.0},
}
# DC's per-dataset settings: readme-gym.md line 30 (its hopper-medium command)
DC_DATASETS = {"hopper-medium": {"K": 8, "embed_dim": 256}}


def method_config(method: str, **options) -> Config:
    """The Config of a method's preset, `options` on top (check_config checks `method`)."""
    return Config(**(preset(method, options.get("env", "")) | options))


def preset(method: str, env: str) -> dict:
    """A method's preset fields for dataset `env` (DC's own K and width where DC gives them)."""
    fields = dict(METHODS.get(method, {}))
    if method == "dc":
        fields |= DC_DATASETS.get(env, {})
    return fields | {"method": method}


# ── Per-dataset settings, read by name
# QT's cosine period unless its run.sh says otherwise
T_QT = 500_000


@dataclasses.dataclass(frozen=True)
class DatasetSettings:
    """QT's run.sh for one dataset."""

    eta: float  # η of Eq. (10)
    grad_clip: float  # gradient-norm clip, actor and critic
    K: int  # context length
    lr_period: int = T_QT  # cosine period T


@dataclasses.dataclass(frozen=True)
class FamilySettings:
    """QT's run.sh for a family of datasets (the name's first word)."""

    rtg_scale: float  # R̂ is divided by this in training and inference
    targets: tuple  # the base target returns of inference


S = DatasetSettings
DATASET_SETTINGS = {
    "halfcheetah-medium": S(eta=5.0, grad_clip=15, K=5),
    "halfcheetah-medium-replay": S(eta=5.0, grad_clip=15, K=5),
    "halfcheetah-medium-expert": S(eta=0.4, grad_clip=15, K=20, lr_period=100_000),
    "hopper-medium": S(eta=1.0, grad_clip=9, K=20),
    "hopper-medium-replay": S(eta=3.0, grad_clip=9, K=20),
    "hopper-medium-expert": S(eta=1.0, grad_clip=9, K=20),
    "walker2d-medium": S(eta=2.0, grad_clip=5, K=20),
    "walker2d-medium-replay": S(eta=2.0, grad_clip=5, K=20),
    "walker2d-medium-expert": S(eta=2.0, grad_clip=5, K=20),
    "pen-human": S(eta=0.1, grad_clip=9, K=20),
    "pen-cloned": S(eta=0.1, grad_clip=9, K=20),
    "hammer-human": S(eta=0.1, grad_clip=5, K=20),
    "hammer-cloned": S(eta=0.01, grad_clip=9, K=20),
    "door-human": S(eta=0.005, grad_clip=9, K=20),
    "door-cloned": S(eta=0.001, grad_clip=9, K=20),
    "maze2d-open": S(eta=0.01, grad_clip=9, K=20),
    "maze2d-open-dense": S(eta=0.01, grad_clip=9, K=20),
    "maze2d-umaze": S(eta=5.0, grad_clip=20, K=20, lr_period=100_000),
    "maze2d-umaze-dense": S(eta=3.0, grad_clip=5, K=20),
    "maze2d-medium": S(eta=5.0, grad_clip=9, K=20, lr_period=100_000),
    "maze2d-medium-dense": S(eta=5.0, grad_clip=9, K=20, lr_period=100_000),
    "maze2d-large": S(eta=4.0, grad_clip=9, K=20),
    "maze2d-large-dense": S(eta=4.0, grad_clip=9, K=20),
}
# datasets outside QT's table (*-expert, files)
DEFAULT_SETTINGS = S(eta=1.0, grad_clip=9, K=20)
ENV_SETTINGS = {
    "hopper": FamilySettings(rtg_scale=1000.0, targets=(3600, 1800)),
    "halfcheetah": FamilySettings(rtg_scale=1000.0, targets=(12000, 9000, 6000)),
    "walker2d": FamilySettings(rtg_scale=1000.0, targets=(5000, 4000, 2500)),
    "pen": FamilySettings(rtg_scale=1000.0, targets=(12000, 6000)),
    "hammer": FamilySettings(rtg_scale=1000.0, targets=(12000, 6000, 3000)),
    "door": FamilySettings(rtg_scale=100.0, targets=(2000, 1000, 500)),
    "maze2d": FamilySettings(rtg_scale=10.0, targets=(300, 200, 150, 100, 50, 20)),
}


def resolve(cfg: Config, name: str, max_return: float) -> Config:
    """cfg with every field left at None filled from the tables for dataset `name`."""
    table = DATASET_SETTINGS.get(name, DEFAULT_SETTINGS)
    # a file outside the tables targets the best return in its data, scaled to about 1
    family = ENV_SETTINGS.get(name.split("-")[0])
    if family is None:
        family = FamilySettings(rtg_scale=max(1.0, abs(max_return)), targets=(max_return,))
    targets = tuple(float(t) for t in (cfg.targets or family.targets))
    if not cfg.critic:
        # nothing scores candidates: the first target alone
        targets = targets[:1]
    filled = dict(
        eta=table.eta,
        grad_clip=table.grad_clip,
        K=table.K,
        lr_period=table.lr_period,
        rtg_scale=family.rtg_scale,
    )
    given = {k: getattr(cfg, k) for k in filled if getattr(cfg, k) is not None}
    return dataclasses.replace(cfg, **(filled | given), targets=targets)


# ── §2.1 Eq. (1), §3.2 Eq. (3): returns-to-go and K-step windows
def to_tensor(x, device, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)


class Dataset:
    """Trajectories split at terminals | timeouts, stored flat on the device. A window starts at a
    row drawn uniformly (QT's rule) and covers start ... min(start+K, end)-1, left-padded to K:
    its last real step t is always position K-1. `terminal`: s_t is a terminal row (the episode
    ended there, not by a timeout)."""

    def __init__(self, arrays: dict, device="cpu"):
        obs = arrays["observations"]
        rew = arrays["rewards"]
        n = len(rew)
        ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool))
        # a stream may end mid-episode
        ends = np.unique(np.append(ends + 1, n))
        starts = np.concatenate([[0], ends[:-1]])
        lengths = ends - starts
        traj_of = np.repeat(np.arange(len(lengths)), lengths)  # [N] trajectory of each row
        # Eq. (1), R̂_t = Σ_{t'=t}^{T} r_t' undiscounted, all trajectories at once: suffix sums
        suffix = np.concatenate([np.cumsum(rew[::-1].astype(np.float64))[::-1], [0.0]])
        rtg = suffix[:n] - suffix[ends[traj_of]]
        self.traj_returns = rtg[starts]  # [n_traj] undiscounted returns
        self.state_mean = obs.mean(0).astype(np.float32)
        self.state_std = (obs.std(0) + 1e-6).astype(np.float32)
        self.n = n
        self.n_traj = len(lengths)
        self.max_len = int(lengths.max())
        self.state_dim = obs.shape[1]
        self.act_dim = arrays["actions"].shape[1]
        self.states = to_tensor((obs - self.state_mean) / self.state_std, device)
        self.actions = to_tensor(arrays["actions"], device)
        self.rewards = to_tensor(rew, device)
        # unscaled; Run divides it by the scale
        self.rtg = to_tensor(rtg, device)
        self.terminal = to_tensor(arrays["terminals"], device, torch.bool)  # [N]
        self.timesteps = to_tensor(np.arange(n) - starts[traj_of], device, torch.long)
        self.start_of = to_tensor(starts[traj_of], device, torch.long)
        self.end_of = to_tensor(ends[traj_of], device, torch.long)
        # window starts (durable.py: --holdout)
        self.train_rows = torch.arange(n, device=device)

    def sample(self, batch_size: int, K: int, generator: torch.Generator) -> dict:
        """Eq. (3): B windows of K steps from rows drawn uniformly from the training rows; every
        tensor is [B, K, ...]; mask 1 = real step."""
        dev = self.states.device
        rows = self.train_rows
        draw = torch.randint(0, len(rows), (batch_size,), device=dev, generator=generator)
        i = rows[draw]
        last = torch.minimum(i + K, self.end_of[i]) - 1  # [B] index of step t
        idx = last[:, None] - (K - 1) + torch.arange(K, device=dev)  # [B, K]
        # left padding
        mask = idx >= i[:, None]
        # any valid row; masked below
        idx = torch.where(mask, idx, last[:, None])
        m = mask.float()
        return dict(
            states=self.states[idx] * m[..., None],
            actions=self.actions[idx] * m[..., None],
            rewards=self.rewards[idx] * m,
            rtg=self.rtg[idx] * m,
            timesteps=self.timesteps[idx] * mask,
            mask=m,
            terminal=self.terminal[last],
        )


# the inputs of the actor's forward, also the keys of a batch
INPUTS = ("rtg", "states", "actions", "timesteps", "mask")


# ── §3.2 Eq. (4)-(6): the Decision ConvFormer (and QT's transformer, one flag away)
class CausalConvMixer(nn.Module):
    """Eq. (5) token mixer: a causal depthwise convolution of window L over the interleaved
    sequence, with a separate filter (and bias) for R̂, s and a tokens. At position p, of token
    type k = p mod 3,
        y[p, c] = b[k, c] + Σ_{l=0}^{L-1} w[k, c, l] · x[p-L+1+l, c],   x[<0] = 0,
    so s_t sees a_{t-2}, R̂_{t-1}, s_{t-1}, a_{t-1}, R̂_t, s_t for L = 6: L shifted copies."""

    def __init__(self, d: int, window: int):
        super().__init__()
        self.window = window
        self.weight = nn.Parameter(torch.randn(3, d, window) / math.sqrt(window))  # [type, d, L]
        self.bias = nn.Parameter(torch.zeros(3, d))

    def forward(self, x, token_mask=1.0, last=None):
        """x [B, T, d], T = 3k from an R̂ token; token_mask [B, T, 1]. Returns y at every
        position [B, T, d], or at the `last` positions only."""
        # padding zeroed: real tokens mix as if nothing came before (DC's code masks nothing)
        x = x * token_mask
        T, L = x.shape[1], self.window
        start = T - (last or T)
        types = torch.arange(start, T, device=x.device) % 3  # 0 R̂, 1 s, 2 a
        w = self.weight[types]  # [T - start, d, L]
        # zeros before the start
        xp = F.pad(x, (0, 0, L - 1, 0))
        y = self.bias[types] + xp[:, start:T] * w[..., 0]
        # L taps, not a loop over samples
        for tap in range(1, L):
            y = y + xp[:, start + tap : T + tap] * w[..., tap]
        return y

    def extend(self, h_p, m_p, h_s, m_s):
        """The output at each candidate's own tokens h_s [G, C, n, d] (mask m_s [G, C, n, 1]) that
        follow its group's shared prefix h_p [G, Tp, d] (m_p [G, Tp, 1], Tp a multiple of 3).
        Only the prefix's last L-1 tokens reach them; whole steps of it are taken, so that the
        window starts at an R̂ token and each filter meets its own token type."""
        G, C, n, d = h_s.shape
        Tp = h_p.shape[1]
        tail = min(3 * math.ceil((self.window - 1) / 3), Tp)
        x = torch.cat([h_p[:, None, Tp - tail :].expand(G, C, tail, d), h_s], 2)
        m = torch.cat([m_p[:, None, Tp - tail :].expand(G, C, tail, 1), m_s], 2)
        y = self(x.reshape(G * C, tail + n, d), m.reshape(G * C, tail + n, 1), last=n)
        return y.reshape(G, C, n, d)


class CausalSelfAttention(nn.Module):
    """QT's token mixer (GPT-2's): causal multi-head self-attention over the 3K tokens, dropout on
    the weights and the output, padded keys hidden (a padded query sees itself, so no row is
    empty); no position but the timestep."""

    def __init__(self, d: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.p = dropout
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x, token_mask):  # x [B, T, d]
        T = x.shape[1]
        causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()
        return self.attend(self.qkv(x), token_mask, causal)

    def attend(self, qkv, token_mask, causal):
        """The last Tq positions of qkv [B, Tk, 3d] attend to the keys that causal [Tq, Tk] and
        the keys' token_mask [B, Tk, 1] allow; each query also sees itself, so no row is empty."""
        B, Tk, d = qkv.shape[0], qkv.shape[1], qkv.shape[2] // 3
        Tq = causal.shape[0]
        qkv = qkv.view(B, Tk, 3, self.n_heads, d // self.n_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each [B, heads, Tk, d / heads]
        itself = torch.eye(Tk, dtype=torch.bool, device=qkv.device)[Tk - Tq :]
        seen = causal & (token_mask[:, None, :, 0].bool() | itself)  # [B, Tq, Tk]
        p = self.p if self.training else 0.0
        y = F.scaled_dot_product_attention(q[:, :, Tk - Tq :], k, v, seen[:, None], dropout_p=p)
        return self.drop(self.proj(y.transpose(1, 2).reshape(B, Tq, d)))

    def extend(self, h_p, m_p, h_s, m_s):
        """The output at each candidate's own tokens h_s [G, C, n, d] (mask m_s [G, C, n, 1]) that
        follow its group's shared prefix h_p [G, Tp, d] (m_p [G, Tp, 1]). One attention per group:
        its C·n queries see the prefix and their own candidate's earlier tokens, never another
        candidate's, so the prefix's keys are computed once."""
        G, C, n, d = h_s.shape
        Tp = h_p.shape[1]
        qkv = torch.cat([self.qkv(h_p), self.qkv(h_s).reshape(G, C * n, 3 * d)], 1)
        dev = h_s.device
        own = torch.kron(torch.eye(C, device=dev), torch.ones(n, n, device=dev).tril()).bool()
        causal = torch.cat([torch.ones(C * n, Tp, dtype=torch.bool, device=dev), own], 1)
        mask = torch.cat([m_p, m_s.reshape(G, C * n, 1)], 1)
        return self.attend(qkv, mask, causal).reshape(G, C, n, d)


class Block(nn.Module):
    """Eq. (6): Z = Mix(LN(τ)) + τ, then Z + FFN(LN(Z)); FFN = Linear(d,4d), act, Linear(4d,d).
    Mix is the conv mixer with GELU in the FFN (DC), or attention with ReLU (QT's GPT-2 blocks)."""

    def __init__(self, d: int, window: int, dropout: float, mixer: str = "conv", n_heads: int = 4):
        super().__init__()
        self.ln1 = nn.LayerNorm(d)
        self.ln2 = nn.LayerNorm(d)
        if mixer == "conv":
            self.mixer = CausalConvMixer(d, window)
            act = nn.GELU()
        else:
            self.mixer = CausalSelfAttention(d, n_heads, dropout)
            act = nn.ReLU()
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), act, nn.Linear(4 * d, d), nn.Dropout(dropout))

    def forward(self, x, token_mask, keep=None):  # x [B, T, d]; token_mask [B, T, 1]
        x = x + self.mixer(self.ln1(x), token_mask)
        # positions whose output is needed later; the FFN acts per token
        if keep is not None:
            x = x[:, keep]
        return x + self.mlp(self.ln2(x))

    def extend(self, x_p, m_p, x_s, m_s):
        """The block on a prefix x_p [G, Tp, d] shared by C candidates and on each candidate's own
        tokens after it, x_s [G, C, n, d]; returns both. The mixer is causal, so nothing flows
        from x_s back into x_p."""
        h_p = self.ln1(x_p)
        x_s = x_s + self.mixer.extend(h_p, m_p, self.ln1(x_s), m_s)
        x_p = x_p + self.mixer(h_p, m_p)
        return x_p + self.mlp(self.ln2(x_p)), x_s + self.mlp(self.ln2(x_s))


class ConvFormer(nn.Module):
    """The actor π_θ: (R̂, s, a) windows → actions at the state tokens. mixer="attention": QT's
    transformer."""

    def __init__(self, cfg: Config, state_dim: int, act_dim: int, max_ep_len: int):
        super().__init__()
        d = cfg.embed_dim
        window = cfg.conv_window
        self.state_dim = state_dim
        self.act_dim = act_dim
        self.max_ep_len = max_ep_len
        self.mixer = cfg.mixer
        self.embed_rtg = nn.Linear(1, d)
        self.embed_state = nn.Linear(state_dim, d)
        self.embed_action = nn.Linear(act_dim, d)
        self.embed_time = nn.Embedding(max_ep_len, d)
        self.embed_ln = nn.LayerNorm(d)
        self.drop = nn.Dropout(cfg.dropout)
        blocks = [
            Block(d, window, cfg.dropout, cfg.mixer, cfg.n_heads) for _ in range(cfg.n_layers)
        ]
        self.blocks = nn.ModuleList(blocks)
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, act_dim)
        if cfg.init == "dc":
            self.init_as_dc(window)
        # tokens the last output can see through the conv mixer
        self.receptive_field = cfg.n_layers * (window - 1) + 1
        # timesteps inference feeds: the 3k-1 tokens up to s_t cover the field, never more than K
        self.context_needed = cfg.K
        if cfg.mixer == "conv":
            self.context_needed = min(cfg.K, math.ceil((self.receptive_field + 1) / 3))

    def init_as_dc(self, window: int):
        """DC's init: GPT-2's N(0, 0.02) in the blocks' linear layers, nn.Conv1d's default
        U(±1/√fan_in) with fan_in = L in the mixer; embeddings and head keep PyTorch's."""
        bound = 1 / math.sqrt(window)
        for m in self.blocks.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, CausalConvMixer):
                nn.init.uniform_(m.weight, -bound, bound)
                nn.init.uniform_(m.bias, -bound, bound)

    def embed(self, rtg, states, actions, timesteps):
        """Eq. (3)-(4): [B, K] R̂, [B, K, s], [B, K, a], [B, K] t → [B, 3K, d] as
        (R̂_0, s_0, a_0, R̂_1, ...)."""
        B, K = timesteps.shape
        time = self.embed_time(timesteps.clamp(max=self.max_ep_len - 1))
        r = self.embed_rtg(rtg[..., None]) + time
        s = self.embed_state(states) + time
        a = self.embed_action(actions) + time
        tokens = torch.stack([r, s, a], dim=2)  # [B, K, 3, d]
        return self.embed_ln(tokens.reshape(B, 3 * K, -1))

    def forward(self, rtg, states, actions, timesteps, mask, last_only=False):
        """Actions π(τ)_i at every state token [B, K, act] (last_only: at s_t, [B, act]); mask
        [B, K]. The final a_t token cannot reach s_t through the causal mixer, so these 3K tokens
        give the paper's 3K-1 tokens' actions. Only state tokens feed the head: the last FFN runs
        on them alone."""
        token_mask = mask.repeat_interleave(3, dim=1)[..., None]  # [B, 3K, 1]
        x = self.drop(self.embed(rtg, states, actions, timesteps))  # [B, 3K, d]
        for i, block in enumerate(self.blocks):
            # the state tokens
            keep = slice(1, None, 3) if i == len(self.blocks) - 1 else None
            x = block(x, token_mask, keep=keep)
        a = torch.tanh(self.head(self.ln_f(x)))  # [B, K, act]
        return a[:, -1] if last_only else a

    def candidate_actions(self, rtg, states, actions, timesteps, mask, rtg_now):
        """forward(..., last_only=True) of C candidate windows per history: candidate c of
        history g is that history (rtg [G, k], states [G, k, s], ...) with its current R̂ set to
        rtg_now[g, c] ([G, C]). All tokens before R̂_t are the history's, so the blocks run on
        them once per history and on R̂_t, s_t once per candidate. Returns [G, C, act]."""
        G, C = rtg_now.shape
        token_mask = mask.repeat_interleave(3, dim=1)[..., None]  # [G, 3k, 1]
        # steps 0 … t-1, shared
        x_p = self.drop(self.embed(rtg, states, actions, timesteps))[:, :-3]
        m_p = token_mask[:, :-3]

        def step_t(x):  # the history's step t, once per candidate: [G·C, 1, ...]
            return x[:, -1:].repeat_interleave(C, dim=0)

        own = self.embed(
            rtg_now.reshape(G * C, 1), step_t(states), step_t(actions), step_t(timesteps)
        )
        # R̂_t and s_t of each candidate
        x_s = self.drop(own[:, :2]).reshape(G, C, 2, -1)
        m_s = token_mask[:, None, -3:-1].expand(G, C, 2, 1)
        for block in self.blocks:
            x_p, x_s = block.extend(x_p, m_p, x_s, m_s)
        return torch.tanh(self.head(self.ln_f(x_s[:, :, 1])))


# ── §3.1 Eq. (2): the behaviour-cloning loss L_DC
def masked_mean(x, mask) -> torch.Tensor:
    """Mean of x where mask = 1 (mask broadcasts on the left)."""
    return (x * mask).sum() / mask.sum().clamp(min=1)


def bc_loss(pred, target, mask) -> torch.Tensor:
    """Eq. (2): mean of (a_i - π(τ)_i)² over real steps and action dimensions. Its E_τ[1/K Σ_i]
    is one mean over every real step of the batch (DT's and QT's code), the paper's own where no
    window is padded; the mean over action dimensions follows DC and QT, whose η values this
    file uses. (QT's code adds a next-state loss; Eq. (2) has none.)"""
    return masked_mean(((pred - target) ** 2).mean(-1), mask)


# ── §3.3 Eq. (7)-(8): twin critics, their targets, n-step targets and the critic loss
def q_mlp(in_dim: int, hidden: int) -> nn.Sequential:
    """QT's critic: in → h → h → h → 1, Mish between."""
    layers = [nn.Linear(in_dim, hidden), nn.Mish()]
    for _ in range(2):
        layers += [nn.Linear(hidden, hidden), nn.Mish()]
    return nn.Sequential(*layers, nn.Linear(hidden, 1))


class TwinQ(nn.Module):
    """Q_φ1, Q_φ2 on (normalized s, a) at every timestep."""

    def __init__(self, state_dim, act_dim, hidden=256):
        super().__init__()
        self.q1 = q_mlp(state_dim + act_dim, hidden)
        self.q2 = q_mlp(state_dim + act_dim, hidden)

    def forward(self, states, actions, heads: int = 2):
        """[..., s], [..., a] → [heads, ...]: Q1 and Q2 (heads=1: Q1 alone) at every index."""
        x = torch.cat([states, actions], -1)
        return torch.stack([q(x)[..., 0] for q in (self.q1, self.q2)[:heads]])


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float):
    """φ' ← (1 - τ) φ' + τ φ for every parameter (π_θ''s EMA with decay d: τ = 1 - d)."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


def nstep_targets(rewards, v_t, gamma: float) -> torch.Tensor:
    """Eq. (8) at every position m of a window whose last step is t = K-1:
        Q̂_m = Σ_{j=m}^{t-1} γ^{j-m} r_j + γ^{t-m} · V_t,   m = 0 … t   (Q̂_t = V_t)
    rewards [B, K], v_t [B] → [B, K]. V_t is the bootstrap min_i Q'_i(s_t, â_t) while the episode
    goes on; at a terminal s_t nothing follows a_t, so Q(s_t, a_t) = r_t and the caller passes
    V_t = r_t (QT's code zeroes the bootstrap and r_t there, so it never learns r_t). One matmul
    with G[m, j] = γ^{j-m}."""
    K = rewards.shape[1]
    m = torch.arange(K, device=rewards.device, dtype=torch.float32)
    power = m[None, :-1] - m[:, None]  # [m, j] = j - m, j < t
    G = torch.where(power >= 0, gamma ** power.clamp(min=0), torch.zeros_like(power))  # [K, K-1]
    discounted = rewards[:, : K - 1].float() @ G.T  # [B, K]
    return discounted + v_t.float()[:, None] * gamma ** (K - 1 - m)


def critic_loss(q, q_hat, mask, terminal) -> torch.Tensor:
    """Eq. (7): Σ_i mean over real positions m ≤ t-1 of (Q̂_m - Q_φi(s_m, a_m))². q [2, B, K],
    q_hat [B, K], mask [B, K], terminal [B]. Position t is trained only where s_t is terminal
    (toward r_t)."""
    m = torch.cat([mask[:, :-1], terminal[:, None].to(mask.dtype)], 1)
    # a sum over the two heads of their means
    return masked_mean((q - q_hat[None]) ** 2, m)


# ── §3.3 Eq. (9)-(10): the α-normalized combined actor loss, and one training step
def q_alpha(eta: float, q, mask) -> torch.Tensor:
    """Eq. (10): α = η / E|Q_φ(s, a)| over the entries where mask = 1; no gradient through α
    (TD3+BC's)."""
    return eta / masked_mean(q.detach().abs(), mask).clamp(min=1e-6)


def actor_loss(pred, batch, q_pi, alpha):
    """Eq. (9): L(θ) = L_DC(θ) - α · E_{s_i ∈ τ} Q_φ(s_i, π(τ)_i), both over real steps.
    q_pi [B, K] = Q_φ1(s_i, π(τ)_i): the paper writes one Q_φ (QT's code picks Q1 or Q2 at
    random). Returns (L, L_DC, L_Q)."""
    l_dc = bc_loss(pred, batch["actions"], batch["mask"])
    l_q = -alpha * masked_mean(q_pi, batch["mask"])
    return l_dc + l_q, l_dc, l_q


class QDC:
    """The actor, twin critics, their targets and optimizers, and one training step (cfg
    resolved)."""

    NETS = ("actor", "critic", "actor_target", "critic_target")

    def __init__(self, cfg: Config, state_dim, act_dim, max_ep_len, device):
        self.cfg = cfg
        self.device = device
        self.actor = self.make_actor(state_dim, act_dim, max_ep_len).to(device)
        self.critic = TwinQ(state_dim, act_dim).to(device)
        # π_θ' (no dropout) and Q_φ1', Q_φ2'
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False).eval()
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.AdamW(
            self.actor.parameters(), cfg.lr, weight_decay=cfg.weight_decay, foreach=True
        )
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), cfg.critic_lr, foreach=True)

        # QT's cosine over T = lr_period steps whatever --steps is (QT's code: every 1000
        # steps), or DC's linear warmup
        def factor(step: int) -> float:
            if cfg.lr_schedule == "warmup":
                return min((step + 1) / cfg.warmup_steps, 1.0)
            T = cfg.lr_period
            return 0.5 * (1 + math.cos(math.pi * min(step, T) / T))

        self.actor_sched = torch.optim.lr_scheduler.LambdaLR(self.actor_opt, factor)
        self.critic_sched = torch.optim.lr_scheduler.LambdaLR(self.critic_opt, factor)
        self.step_count = 0
        self.autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16)

    def make_actor(self, state_dim, act_dim, max_ep_len) -> ConvFormer:
        return ConvFormer(self.cfg, state_dim, act_dim, max_ep_len)

    @torch.no_grad()
    def critic_targets(self, b: dict) -> torch.Tensor:
        """Eq. (8): Q̂ [B, K] at every window position, in fp32 (also under --bf16)."""
        # â_t at the last state needs only the receptive field
        k = -self.actor.context_needed
        with self.autocast:
            a_hat = self.actor_target(**{n: b[n][:, k:] for n in INPUTS}, last_only=True)
        q_next = self.critic_target(b["states"][:, -1], a_hat.float()).min(0).values  # [B]
        # at a terminal s_t, Q(s_t, a_t) = r_t
        v_t = torch.where(b["terminal"], b["rewards"][:, -1], q_next)
        return nstep_targets(b["rewards"], v_t, self.cfg.gamma)

    def descend(self, opt, loss, module):
        """One clipped gradient step of `module` on `loss` (gradients into module only)."""
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=list(module.parameters()))
        if self.cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(module.parameters(), self.cfg.grad_clip)
        opt.step()

    def critic_update(self, b: dict):
        """Eq. (7): fit Q_φ1, Q_φ2 at the data's (s_m, a_m) to Q̂_m; returns loss, Q [2,B,K]."""
        q_hat = self.critic_targets(b)
        with self.autocast:
            q = self.critic(b["states"], b["actions"]).float()  # [2, B, K]
        loss = critic_loss(q, q_hat, b["mask"], b["terminal"])
        self.descend(self.critic_opt, loss, self.critic)
        return loss, q.detach()

    def actor_update(self, b: dict, q):
        """Eq. (9)-(10) with the online critic; q [2, B, K]: the critics at the data's actions.
        Returns (L_DC, L_Q, α, mean Q1(s, π(τ)) over real steps)."""
        with self.autocast:
            pred = self.actor(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])
        if self.cfg.eta > 0:
            # E|Q(s, a)| at the data's actions (QT's code: at π's)
            alpha = q_alpha(self.cfg.eta, q[0], b["mask"])
            with self.autocast:
                q_pi = self.critic(b["states"], pred, heads=1)[0].float()  # [B, K]: Q1 only
        else:
            # η = 0: α·Q is 0, so the critic's forward and backward here would be wasted
            alpha = torch.zeros((), device=pred.device)
            q_pi = torch.zeros_like(b["mask"])
        loss, l_dc, l_q = actor_loss(pred.float(), b, q_pi, alpha)
        self.descend(self.actor_opt, loss, self.actor)
        return l_dc, l_q, alpha, masked_mean(q_pi.detach(), b["mask"])

    def update_targets(self):
        """Q_φ' by Polyak every step; π_θ' a copy of the actor before ema_start (QT's code: its
        init), then an EMA every ema_every steps."""
        if self.cfg.critic:
            polyak_update(self.critic_target, self.critic, self.cfg.tau)
        if self.step_count < self.cfg.ema_start:
            polyak_update(self.actor_target, self.actor, 1.0)
        elif self.step_count % self.cfg.ema_every == 0:
            polyak_update(self.actor_target, self.actor, 1.0 - self.cfg.ema_decay)

    def train_step(self, b: dict) -> dict:
        """One update of the critics (Eq. 7-8), the actor (Eq. 9-10) and the targets; nothing
        waits for the device."""
        zero = torch.zeros((), device=b["mask"].device)
        # bc, dc: no critic at all
        l_critic, q = zero, None
        if self.cfg.critic:
            l_critic, q = self.critic_update(b)
        l_dc, l_q, alpha, q_pi = self.actor_update(b, q)
        self.actor_sched.step()
        if self.cfg.critic:
            self.critic_sched.step()
        self.step_count += 1
        self.update_targets()
        q_data = zero if q is None else masked_mean(q[0], b["mask"])
        losses = dict(critic=l_critic.detach(), bc=l_dc.detach(), q=l_q.detach())
        return losses | dict(alpha=alpha, q_mean=q_data, q_pi=q_pi)

    def state_dict(self) -> dict:
        keys = self.NETS + ("actor_opt", "critic_opt", "actor_sched", "critic_sched")
        return {k: getattr(self, k).state_dict() for k in keys} | {"step_count": self.step_count}

    def load_state_dict(self, sd: dict):
        self.step_count = sd.get("step_count", self.step_count)
        for k in sd:
            if k != "step_count":
                getattr(self, k).load_state_dict(sd[k])


# ── §3.3 (end): inference with candidate returns-to-go
def candidate_rtgs(base_hist, q_estimate, noise_std: float, n_candidates: int, gen) -> torch.Tensor:
    """[E, C, k] candidate R̂ histories from the base targets' [E, T, k]: rows 0..T-1 the targets,
    then noisy copies cycling through them, whose current R̂ gets N(0, noise_std²); with
    q_estimate [E], the last row's current R̂ is that critic-derived estimate. (QT's code also
    adds N(0, 1) histories.)"""
    E, T, k = base_hist.shape
    C = max(n_candidates, T)
    cand = base_hist[:, torch.arange(C, device=base_hist.device) % T].clone()  # [E, C, k]
    noise = torch.randn(E, C - T, generator=gen, device=gen.device).to(cand.device)
    cand[:, T:, -1] += noise * noise_std
    if q_estimate is not None and C > T:
        cand[:, -1, -1] = q_estimate
    return cand


@torch.no_grad()
def select_actions(actor, critic_target, ctx: dict, cand_rtg, bases: int | None = None):
    """Score every candidate's action with min(Q1', Q2')(s_t, â) and keep the best (QT's code
    samples a row from softmax(Q); the paper takes the highest). ctx: the shared history of E
    envs, states [E, k, s], actions [E, k, a], timesteps [E, k], mask [E, k]; cand_rtg [E, C, k]:
    each candidate's R̂ history, which before R̂_t is that of candidate c % bases (candidate_rtgs'
    layout; None: C bases, nothing shared). The actor is fed the last context_needed steps and
    runs each base's history once, each candidate's R̂_t and s_t once (candidate_actions).
    Returns (actions [E, a], chosen candidate [E], Q [E, C])."""
    E, C, k = cand_rtg.shape
    k = min(k, actor.context_needed)
    T = bases or C
    dev = cand_rtg.device
    # base j's candidates j, j + T, ...: n slots each, the last ones padded with base j itself
    n = math.ceil(C / T)
    slot = torch.arange(T, device=dev)[:, None] + T * torch.arange(n, device=dev)  # [T, n]
    slot = torch.where(slot < C, slot, slot % T)
    # each env's history once per base: [E·T, k, ...]
    hist = {key: ctx[key][:, -k:].repeat_interleave(T, dim=0) for key in INPUTS if key != "rtg"}
    hist["rtg"] = cand_rtg[:, :T, -k:].reshape(E * T, k)
    now = cand_rtg[:, slot, -1].reshape(E * T, n)
    pred = actor.candidate_actions(**hist, rtg_now=now).reshape(E, T, n, -1)
    c = torch.arange(C, device=dev)
    pred = pred[:, c % T, c // T]  # [E, C, a]
    s_t = ctx["states"][:, None, -1].expand(E, C, -1)  # [E, C, s]
    # fp32 scores: bf16 would tie close Q's
    with torch.autocast(pred.device.type, enabled=False):
        q = critic_target(s_t.float(), pred.float()).min(0).values  # [E, C]
    best = q.argmax(1)
    return pred[torch.arange(E, device=dev), best], best, q


@torch.no_grad()
def inference_step(agent: QDC, actor, hist: dict, q_est, t: int, live, step_envs, gen):
    """One env step of the paper's rule for a batch of E histories (hist: the last k steps of
    each env, hist["rtg"] [E, k, T] the base targets' R̂; the current step's token already in):
      1. the candidates: the base targets' R̂ histories, noisy copies and, from t = 1 on, one row
         whose current R̂ is the critic's own estimate q_est [E];
      2. the critic's choice: the candidate whose action has the highest min(Q1', Q2');
      3. the action, written into a_t's slot, and the envs `live` (indices) step on it:
         step_envs(actions [n_live, a]) → rewards r [E] (0 for the others);
      4. the new R̂: each base target's drops by r / scale (Eq. 1 run forwards), and the critic's
         estimate of the return to come, (min Q'(s_t, a_t) - r_t) / scale.
    Returns (new base R̂ [E, T], new q_est [E] or None, chosen row [E_live], whether a critic row
    was offered)."""
    cfg = agent.cfg
    T = hist["rtg"].shape[2]
    critic_row = q_est is not None and cfg.critic_rtg and t > 0 and cfg.n_candidates > T
    q_row = q_est if critic_row else None
    cand = candidate_rtgs(hist["rtg"].transpose(1, 2), q_row, cfg.rtg_noise, cfg.n_candidates, gen)
    ctx = {key: v[live] for key, v in hist.items()}
    with agent.autocast:
        act, best, _ = select_actions(actor, agent.critic_target, ctx, cand[live], bases=T)
    # a_t's slot held 0 until now
    hist["actions"][live, -1] = act.float()
    r = step_envs(act.float().cpu().numpy())
    r = torch.as_tensor(r, device=agent.device, dtype=torch.float32)
    rtg = hist["rtg"][:, -1] - r[:, None] / cfg.rtg_scale
    if not cfg.critic_rtg:
        return rtg, None, best, critic_row
    # Q(s_t, a_t) ≈ r_t + γ·V(s_{t+1}): Q - r_t estimates the return to come (QT's code:
    # Q - r_t / scale)
    q_sa = agent.critic_target(hist["states"][:, -1], hist["actions"][:, -1]).min(0).values
    return rtg, (q_sa - r) / cfg.rtg_scale, best, critic_row


def eval_seed(seed: int) -> int:
    """Env seed of episode 0 (episode i: + i) of every evaluation at training seed `seed`."""
    return 10_000 + 1_000 * seed


def shift(x, new):
    """Drop the oldest step of history x [E, k, ...] and append `new` [E, ...]."""
    return torch.cat([x[:, 1:], new[:, None]], 1)


@torch.no_grad()
def rollout(agent: QDC, make_env, stats, episodes: int, seed: int) -> dict:
    """`episodes` episodes in lockstep, every candidate of every env in one forward pass per step.
    Each base target's R̂ starts at target / scale. Acts with π_θ' (QT's code: the online actor
    in eval mode; cfg.eval_actor online). Returns per-episode returns, lengths, the step each
    first reported success (-1 never; None when the env reports none) and the picks per base
    target and of the critic's row."""
    cfg = agent.cfg
    dev = agent.device
    actor = agent.actor if cfg.eval_actor == "online" else agent.actor_target
    was_training = actor.training
    actor.eval()
    envs = [make_env() for _ in range(episodes)]
    mean, std = (torch.as_tensor(x, device=dev, dtype=torch.float32) for x in stats)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
    E, k = episodes, actor.context_needed
    rtg = (torch.tensor(cfg.targets, device=dev) / cfg.rtg_scale).expand(E, -1).clone()  # [E, T]
    T = rtg.shape[1]
    gen = torch.Generator().manual_seed(seed)
    # the last k steps of every env; rtg: the base targets' R̂
    hist = dict(
        states=torch.zeros(E, k, actor.state_dim, device=dev),
        actions=torch.zeros(E, k, actor.act_dim, device=dev),
        timesteps=torch.zeros(E, k, dtype=torch.long, device=dev),
        mask=torch.zeros(E, k, device=dev),
        rtg=torch.zeros(E, k, T, device=dev),
    )
    returns = np.zeros(E)
    lengths = np.zeros(E, int)
    active = np.ones(E, bool)
    reached = np.full(E, -1)
    # picks per base target, then the critic's row
    chosen = np.zeros(T + 1)
    success_seen = False
    q_est = None

    def step_envs(actions):
        """The live envs take their actions; their rewards, 0 for the finished ones."""
        nonlocal success_seen
        r = np.zeros(E)
        for j, i in enumerate(np.flatnonzero(active)):
            obs[i], r[i], term, trunc, info = envs[i].step(actions[j])
            returns[i] += r[i]
            lengths[i] += 1
            active[i] = not (term or trunc)
            success_seen |= "success" in info
            if info.get("success") and reached[i] < 0:
                reached[i] = lengths[i]
        return r

    t = 0
    while active.any():
        new = dict(
            states=(torch.as_tensor(obs, device=dev) - mean) / std,
            actions=torch.zeros(E, actor.act_dim, device=dev),
            timesteps=torch.full((E,), t, device=dev),
            mask=torch.ones(E, device=dev),
            rtg=rtg,
        )
        hist = {key: shift(x, new[key]) for key, x in hist.items()}
        live = torch.as_tensor(np.flatnonzero(active), device=dev)
        rtg, q_est, best, critic_row = inference_step(
            agent, actor, hist, q_est, t, live, step_envs, gen
        )
        best = best.cpu().numpy()
        picks = np.where(critic_row & (best == max(cfg.n_candidates, T) - 1), T, best % T)
        np.add.at(chosen, picks, 1)
        t += 1
    for env in envs:
        env.close()
    # the online actor goes back to training, dropout on
    actor.train(was_training)
    reached = reached if success_seen else None
    return dict(returns=returns, lengths=lengths, reached=reached, chosen=chosen)


def standard_error(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def score(out: dict, source, targets) -> dict:
    """Mean ± s.e. over episodes of the return and (with reference scores) of
    100·(R - ref_min)/(ref_max - ref_min); where the env reports success (Maze2D) the share of
    episodes reaching the goal and their mean steps to it; the shares of the chosen candidates
    by base target (and the critic's row)."""
    returns = out["returns"]
    reached = out["reached"]
    T = len(targets)
    shares = out["chosen"] / out["chosen"].sum()
    chosen = {f"{g:g}": float(c) for g, c in zip(targets, shares[:T])}
    res = dict(
        return_mean=float(returns.mean()),
        return_se=standard_error(returns),
        length_mean=float(out["lengths"].mean()),
        episodes=len(returns),
        chosen=chosen | {"critic": float(shares[T])},
    )
    if reached is not None:
        hits = reached[reached >= 0]
        res["success_rate"] = float((reached >= 0).mean())
        res["steps_to_goal"] = float(hits.mean()) if len(hits) else None
    if source.ref_min is not None and source.ref_max is not None:
        norm = 100 * (returns - source.ref_min) / (source.ref_max - source.ref_min)
        res["score"] = float(norm.mean())
        res["score_se"] = standard_error(norm)
    return res


def evaluate(agent: QDC, source, stats, episodes: int, seed: int) -> dict:
    out = rollout(agent, source.make_env, stats, episodes, seed)
    return score(out, source, agent.cfg.targets)


# ── §4: the run: option checks, data, training loop, evaluations, checkpoints
CHOICES = {
    "method": tuple(METHODS),
    "mixer": ("conv", "attention"),
    "lr_schedule": ("cosine", "warmup"),
    "init": ("torch", "dc"),
    "eval_actor": ("target", "online"),
}
POSITIVE = (
    "steps batch_size log_every embed_dim n_layers conv_window n_candidates ema_every warmup_steps"
)
NOT_NEGATIVE = "eval_every eval_episodes ema_start eta grad_clip weight_decay rtg_noise"
RANGES = {"gamma": "(0, 1]", "tau": "(0, 1]", "ema_decay": "[0, 1)", "dropout": "[0, 1)"}


def check_config(cfg: Config):
    """Every option is checked before anything is built: one line per problem, naming the fix."""
    bad = []
    for k in POSITIVE.split():
        if getattr(cfg, k) < 1:
            bad.append(f"{flag(cfg, k)}: must be a positive integer")
    for k in NOT_NEGATIVE.split():
        # None: from the tables
        if getattr(cfg, k) is not None and getattr(cfg, k) < 0:
            bad.append(f"{flag(cfg, k)}: must be 0 or more")
    for k in ("lr", "critic_lr", "rtg_scale", "lr_period"):
        if getattr(cfg, k) is not None and getattr(cfg, k) <= 0:
            bad.append(f"{flag(cfg, k)}: must be > 0")
    for k, interval in RANGES.items():
        x = getattr(cfg, k)
        inside = 0 < x <= 1 if interval == "(0, 1]" else 0 <= x < 1
        if not inside:
            bad.append(f"{flag(cfg, k)}: must lie in {interval}")
    for k, allowed in CHOICES.items():
        if getattr(cfg, k) not in allowed:
            bad.append(f"{flag(cfg, k)}: use {' or '.join(allowed)}")
    if cfg.K is not None and cfg.K < 2:
        bad.append(f"--K {cfg.K}: a window needs at least 2 steps for Eq. (7); give K >= 2")
    if cfg.eval_episodes > 1000:
        bad.append(f"--eval-episodes {cfg.eval_episodes}: at most 1000 (the next seed's starts)")
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", cfg.device):
        bad.append(f"--device {cfg.device!r}: use auto, cpu, cuda or cuda:N")
    if not cfg.critic and (bool(cfg.eta) or cfg.n_candidates != 1 or cfg.critic_rtg):
        bad.append(
            "--no-critic leaves nothing to compute the Q term or score candidates: give --eta 0 "
            "--n-candidates 1 --no-critic-rtg (or --method bc)"
        )
    if cfg.mixer == "attention" and (cfg.n_heads < 1 or cfg.embed_dim % cfg.n_heads):
        bad.append(f"--n-heads {cfg.n_heads}: must divide --embed-dim {cfg.embed_dim}")
    if bad:
        raise ValueError("invalid options:\n  " + "\n  ".join(bad))


def flag(cfg: Config, name: str) -> str:
    return f"--{name.replace('_', '-')} {getattr(cfg, name)!r}"


def pick_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: torch sees no CUDA device; use --device cpu")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def load_dataset(cfg: Config, source, device) -> tuple[Dataset, Config]:
    """The source's Dataset, its training R̂ divided by the scale, and cfg resolved for it."""
    arrays = data.load_d4rl(source.path)
    reach = float(np.abs(arrays["actions"]).max())
    if reach > 1 + 1e-4:
        raise ValueError(
            f"{source.path}: actions reach {reach:.4g} but the actor's tanh head outputs [-1, 1]; "
            "rescale the file's actions (and the env's) into [-1, 1]"
        )
    ds = Dataset(arrays, device=device)
    cfg = resolve(cfg, source.name, float(ds.traj_returns.max()))
    ds.rtg = ds.rtg / cfg.rtg_scale
    return ds, cfg


# log.csv column ← key of an evaluation's result
EVAL_COLUMNS = dict(
    eval_score="score",
    eval_return="return_mean",
    eval_success="success_rate",
    eval_length="length_mean",
    eval_steps_to_goal="steps_to_goal",
    eval_chosen="chosen",
    eval_score_se="score_se",
    eval_seconds="seconds",
)


class Run:
    """One training run: data, agent, folder, the losses summed since the last row, the last
    evaluation. scripts/durable.py and scripts/qt_code.py subclass it."""

    # log.csv's loss columns (a subclass may add some)
    LOSSES = ("critic", "bc", "q", "alpha", "q_mean", "q_pi")
    # the losses the progress line shows
    SHOWN = ("bc", "q", "critic")

    def __init__(self, cfg: Config):
        check_config(cfg)
        self.device = pick_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.source = data.open_source(cfg.env, cfg.dataset, cfg.eval_env, cfg.download)
        self.ds, self.cfg = load_dataset(cfg, self.source, self.device)
        self.agent = self.make_agent()
        if cfg.eval_episodes > 0:
            data.check_env(self.source, self.ds.state_dim, self.ds.act_dim)
        print(
            f"data: {self.source.describe()} | {self.ds.n} transitions, {self.ds.n_traj} episodes"
        )
        print(f"settings: {settings(self.cfg)} | device {self.device}")
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.can_eval = self.source.env_id is not None and cfg.eval_episodes > 0
        self.fields = ["step", *self.LOSSES, "steps_per_s", *EVAL_COLUMNS]
        self.run_dir = None
        self.start = 0
        self.last_eval = None
        self.sums = {}
        self.n_sum = 0
        self.start_clock()

    def make_agent(self) -> QDC:
        """The agent this run trains (scripts/qt_code.py: QT's code's variant)."""
        max_ep_len = max(self.ds.max_len, 1000)
        return QDC(self.cfg, self.ds.state_dim, self.ds.act_dim, max_ep_len, self.device)

    def start_clock(self):
        """Steps/s and the time left count from here; evaluations are kept apart."""
        self.t_start = self.t_row = time.time()
        self.eval_seconds = 0.0

    def begin(self, run_dir: str):
        """Start in the new folder run_dir: log.csv's header, and a checkpoint at step 0."""
        self.run_dir = run_dir
        header = io.StringIO()
        csv.DictWriter(header, self.fields).writeheader()
        data.write_atomic(os.path.join(run_dir, "log.csv"), header.getvalue())
        self.checkpoint(0)

    def step(self):
        """One training step on a fresh batch; the losses are summed on the device."""
        batch = self.ds.sample(self.cfg.batch_size, self.cfg.K, self.gen)
        for k, v in self.agent.train_step(batch).items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.n_sum += 1

    def evaluate(self, step: int) -> dict:
        n = self.cfg.eval_episodes
        print(f"step {step:>7}: evaluating on {n} episodes of {self.source.env_id}", flush=True)
        t0 = time.time()
        stats = (self.ds.state_mean, self.ds.state_std)
        ev = evaluate(self.agent, self.source, stats, n, eval_seed(self.cfg.seed))
        seconds = time.time() - t0
        self.eval_seconds += seconds
        # steps/s counts training only
        self.t_row += seconds
        self.last_eval = dict(ev, step=step, seconds=round(seconds, 1))
        return self.last_eval

    def mean_losses(self) -> dict:
        """The losses summed since the last row, averaged: the one wait for the device."""
        return {k: float(v) / self.n_sum for k, v in self.sums.items()}

    def write_row(self, step: int, ev: dict | None):
        """A progress line and a log.csv row: the mean losses since the last row, evaluation
        `ev`."""
        losses = self.mean_losses()
        now = time.time()
        sps = self.n_sum / max(now - self.t_row, 1e-9)
        shown = " ".join(f"{k} {losses[k]:.4g}" for k in self.SHOWN if k in losses)
        line = f"step {step:>7}/{self.cfg.steps} | {shown} | {sps:6.1f} steps/s"
        if step > self.start:
            # the time left at this run's pace since it started or resumed, evaluations included
            left = (now - self.t_start) / (step - self.start) * (self.cfg.steps - step)
            line += f" | {duration(left)} left"
        print(line + last_score(self.last_eval), flush=True)
        row = {c: "" if (ev or {}).get(k) is None else ev[k] for c, k in EVAL_COLUMNS.items()}
        row["eval_chosen"] = " ".join(f"{k}:{v:.3f}" for k, v in (row["eval_chosen"] or {}).items())
        text = io.StringIO()
        csv.DictWriter(text, self.fields).writerow(
            dict(losses, step=step, steps_per_s=round(sps, 2), **row)
        )
        data.append_line(os.path.join(self.run_dir, "log.csv"), text.getvalue())
        self.sums = {}
        self.n_sum = 0
        self.t_row = now

    def checkpoint_contents(self, step: int) -> dict:
        """All that an exact resume needs (scripts/durable.py resumes): on CUDA also the device's
        generator, which dropout draws from there."""
        rng = dict(sample=self.gen.get_state(), torch=torch.get_rng_state())
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return dict(
            format=CKPT_FORMAT,
            config=dataclasses.asdict(self.cfg),
            step=step,
            agent=self.agent.state_dict(),
            state_mean=torch.as_tensor(self.ds.state_mean),
            state_std=torch.as_tensor(self.ds.state_std),
            max_ep_len=self.agent.actor.max_ep_len,
            source=dataclasses.asdict(self.source),
            last_eval=self.last_eval or {},
            rng=rng,
            device=self.device.type,
        )

    def checkpoint(self, step: int):
        """checkpoint.pt, atomically."""
        buffer = io.BytesIO()
        torch.save(self.checkpoint_contents(step), buffer)
        data.write_atomic(os.path.join(self.run_dir, "checkpoint.pt"), buffer.getvalue())

    def finish(self) -> dict:
        """summary.json, written and returned, and the closing line."""
        cfg = self.cfg
        seconds = time.time() - self.t_start - self.eval_seconds
        final = self.last_eval if self.can_eval else {}
        summary = dict(method=cfg.method, env=self.source.name, source=self.source.describe())
        summary |= dict(origin=self.source.origin, seed=cfg.seed, steps=cfg.steps)
        summary |= dict(train_seconds=round(seconds, 1), final=final, run_dir=self.run_dir)
        summary["steps_per_s"] = round((cfg.steps - self.start) / max(seconds, 1e-9), 2)
        summary["config"] = dataclasses.asdict(cfg)
        data.write_atomic(os.path.join(self.run_dir, "summary.json"), json.dumps(summary))
        what = "without evaluation"
        if final:
            what = f"({final['episodes']} episodes, mean ± s.e.): " + final_score(final)
        print(
            f"finished {cfg.steps} steps {what} | data: {self.source.origin} | run: {self.run_dir}"
        )
        return summary


def settings(c: Config) -> str:
    critic = "on" if c.critic else "off"
    return (
        f"method {c.method} (mixer {c.mixer}, critic {critic}) | eta={c.eta} clip={c.grad_clip} "
        f"K={c.K} lr={c.lr} {c.lr_schedule} rtg_scale={c.rtg_scale} targets={c.targets}"
    )


def last_score(e: dict | None) -> str:
    """' | eval@STEP score±s.e.' (or the mean return, without reference scores); '' if none."""
    if not e:
        return ""
    if "score" in e:
        return f" | eval@{e['step']} {e['score']:.1f}±{e['score_se']:.1f}"
    return f" | eval@{e['step']} R {e['return_mean']:.1f}"


def final_score(e: dict) -> str:
    """'normalized score 61.2 ± 3.4 | return 2001.5' ('return 2001.5' without reference scores)."""
    if "score" in e:
        score = f"normalized score {e['score']:.1f} ± {e['score_se']:.1f}"
        return f"{score} | return {e['return_mean']:.1f}"
    return f"return {e['return_mean']:.1f}"


def duration(seconds: float) -> str:
    """3725 → '1h02m', 125 → '2m05s'."""
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 60}m{s % 60:02d}s"


def train(run: Run) -> dict:
    """The training loop: a row every log_every steps; an evaluation every eval_every and at the
    end, each followed by a checkpoint. Returns summary.json's contents."""
    cfg = run.cfg
    run.start_clock()
    for step in range(run.start + 1, cfg.steps + 1):
        run.step()
        last = step == cfg.steps
        evaluates = run.can_eval and (last or (cfg.eval_every > 0 and step % cfg.eval_every == 0))
        if evaluates or last or step % cfg.log_every == 0:
            run.write_row(step, run.evaluate(step) if evaluates else None)
        if evaluates or last:
            run.checkpoint(step)
    return run.finish()


def new_run_dir(cfg: Config) -> str:
    """OUT_DIR/RUN_NAME, or a name from the run and the time; never a folder that holds a run."""
    name = cfg.run_name or f"{os.path.basename(cfg.dataset) or cfg.env}-{cfg.method}-s{cfg.seed}"
    if not cfg.run_name:
        name += time.strftime("-%Y%m%d-%H%M%S")
    path = os.path.join(cfg.out_dir, name)
    if os.path.isdir(path) and os.listdir(path):
        raise ValueError(
            f"{path} already holds a run; choose another --run-name, or continue it: "
            f"python scripts/durable.py --resume {path}"
        )
    os.makedirs(path, exist_ok=True)
    return path


def main(cfg: Config) -> dict:
    """Train on cfg.env (or cfg.dataset), evaluating as it goes; the run folder gets log.csv,
    checkpoint.pt and at the end summary.json, whose contents are returned."""
    run = Run(cfg)
    run.begin(new_run_dir(cfg))
    return train(run)


def parse_config(argv=None) -> Config:
    """`python qdc.py ...`: the method's preset under the flags given."""
    given = vars(Config.arg_parser().parse_args(argv))
    cfg = method_config(given.pop("method", "qdc"), **given)
    if not cfg.dataset:
        # unknown names fail here, with the closest matches
        cfg.env = data.canonical(cfg.env)
    return cfg


def run_cli(entry):
    """entry() as a command: an error, an OS error among them, is one line and exit status 1;
    Ctrl-C, or a run that durable.py stopped on a signal, exits 130."""
    try:
        result = entry()
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        sys.exit(f"error: {where}{e.strerror or e}")
    except (ValueError, RuntimeError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        print("stopped: checkpoint.pt holds the last evaluation's step", file=sys.stderr)
        sys.exit(130)
    sys.exit(130 if result.get("interrupted") else 0)


if __name__ == "__main__":
    run_cli(lambda: main(parse_config()))
