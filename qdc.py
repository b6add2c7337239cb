"""QDC: Q-value Regularized Decision ConvFormer, the whole algorithm and its run in one file.

Paper: Yan, Ruan, Cai, Han, Li, Zhang, "Q-value Regularized Decision ConvFormer for Offline Reinforcement
Learning". A Decision ConvFormer (DC) actor learns by behaviour cloning plus a Q term from twin critics with n-step
targets (QT's framework, Hu et al. 2024); at inference the critic picks among its actions for candidate returns-to-go.
In the paper's order: §2.1 Eq. (1) Dataset · §3.2 Eq. (3)-(6) ConvFormer (QT's attention: --method qt) ·
§3.1 Eq. (2) bc_loss · §3.3 Eq. (7)-(10) TwinQ, nstep_targets, critic_loss, q_alpha, actor_loss, QDC ·
inference: candidate_rtgs, select_actions, rollout · §4 the run: setup_run, train, main, cli.

    python qdc.py --env hopper-medium --steps 1000      # --method qt | dc | bc | dc-select; --help
    python qdc.py --resume runs/<run>                   # python qdc.py --eval-only runs/<run>/checkpoint.pt
Data: D4RL or Minari files when present, else rebuilt by data/'s recipes (not D4RL's; every score says which).
"""
from __future__ import annotations

import argparse, contextlib, copy, csv, dataclasses, io, json, math, os, pathlib, re, signal, sys, threading, time  # noqa

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import data

CKPT_FORMAT = "qdc-checkpoint-3"

# ── Configuration: one dataclass, its help strings the --help; None = from the tables below ──────────────
opt = lambda default, help, type=None: dataclasses.field(default=default, metadata={"help": help, "type": type})

@dataclasses.dataclass
class Config:
    method: str = opt("qdc", "qdc | qt | dc | bc | dc-select: a preset of the options below (METHODS)")
    env: str = opt("maze2d-umaze", "dataset name, e.g. hopper-medium, maze2d-umaze-dense, pen-human (see data/)")
    dataset: str = opt("", "train on any D4RL-layout HDF5 file instead of a named dataset")
    eval_env: str = opt("", "with --dataset: gymnasium id of the eval env, or 'none'")
    download: bool = opt(False, "fetch the official D4RL file when it is not on disk (needs network)")
    steps: int = opt(100_000, "gradient steps (QT: about 100k)")
    seed: int = opt(0, "training seed; episode i of every evaluation starts from env seed 10000 + 1000·seed + i")
    batch_size: int = opt(64, "windows per step (DC: 64; QT: 256)")
    K: int | None = opt(None, "context length in timesteps (default: DATASET_SETTINGS, QT's)", int)
    embed_dim: int = opt(128, "hidden size d (DC: 128; QT: 256)")
    n_layers: int = opt(3, "blocks N (DC: 3; QT: 4)")
    conv_window: int = opt(6, "token-mixer window L (DC: 6)")
    mixer: str = opt("conv", "token mixer: conv (DC's, so QDC) or attention (QT's)")
    n_heads: int = opt(4, "heads of the attention mixer (QT: 4)")
    dropout: float = opt(0.1, "dropout on embeddings and MLP outputs (DC, QT: 0.1)")
    init: str = opt("torch", "actor init: torch (PyTorch's) or dc (DC's: GPT-2's in the blocks, Conv1d's in the mixer)")
    lr: float = opt(3e-4, "actor learning rate (QT: 3e-4; DC: 1e-4)")
    critic_lr: float = opt(3e-4, "critic learning rate (QT: 3e-4)")
    weight_decay: float = opt(1e-4, "actor AdamW weight decay (DC, QT: 1e-4)")
    lr_schedule: str = opt("cosine", "cosine (QT's, period --lr-period) or warmup (DC's: linear, then constant)")
    lr_period: int | None = opt(None, "steps of the cosine period T (default: DATASET_SETTINGS)", int)
    warmup_steps: int = opt(10_000, "steps of the linear warmup (DC: 10k)")
    eta: float | None = opt(None, "η of Eq. (10) (default: DATASET_SETTINGS); 0 = behaviour cloning", float)
    grad_clip: float | None = opt(None, "gradient-norm clip, actor and critic (default: DATASET_SETTINGS; 0 off)", float)
    gamma: float = opt(0.99, "discount γ of Eq. (8)")
    tau: float = opt(0.005, "Polyak rate of the target critics")
    ema_decay: float = opt(0.995, "EMA decay of the target policy π_θ'")
    ema_every: int = opt(5, "update π_θ' every this many steps (QT: 5)")
    ema_start: int = opt(1000, "before this step π_θ' is a plain copy of the actor")
    rtg_scale: float | None = opt(None, "R̂ divisor (default: ENV_SETTINGS; QT: 1000 gym, 10 maze2d)", float)
    targets: tuple | None = opt(None, "comma-separated target returns for inference (default: ENV_SETTINGS)",
                                lambda s: tuple(float(t) for t in s.split(",")))
    n_candidates: int = opt(50, "candidate R̂ rows scored per env step (QT: 50)")
    rtg_noise: float = opt(0.1, "std of the noise on noisy candidates' current R̂ (scaled units; QT: 0.1)")
    critic_rtg: bool = opt(True, "add one candidate whose current R̂ is estimated by the critic")
    eval_actor: str = opt("target", "the actor evaluation acts with: target (π_θ') or online (without dropout)")
    critic: bool = opt(True, "train the twin critics (off: behaviour cloning on one target return)")
    eval_every: int = opt(5000, "evaluate every this many steps (0 = only at the end)")
    eval_episodes: int = opt(10, "episodes per evaluation, run in lockstep (at most 1000)")
    log_every: int = opt(100, "progress line and log.csv row every this many steps")
    device: str = opt("auto", "auto, cpu, cuda or cuda:N")
    bf16: bool = opt(False, "bfloat16 autocast for the forward passes (CUDA or recent CPUs)")
    out_dir: str = opt("runs", "runs are written to OUT_DIR/<env>-<method>-s<seed>-<time>/")
    run_name: str = opt("", "name of the run folder instead")

BC = {"eta": 0.0, "critic": False, "n_candidates": 1, "critic_rtg": False}
METHODS = {
    "qdc": {},                          # conv mixer, η from the table, candidates scored by the critic
    "qt": {"mixer": "attention"},       # the same framework with QT's attention mixer
    # DC as its authors train it (beanie00/Decision-ConvFormer; each value's file and line: walkthrough.md)
    "dc": BC | {"lr": 1e-4, "weight_decay": 1e-4, "lr_schedule": "warmup", "warmup_steps": 10_000,
                "grad_clip": 0.25, "init": "dc", "eval_actor": "online"},
    "bc": BC,                           # QDC's recipe without the critic: the ablation of the Q term
    "dc-select": {"eta": 0.0}}          # bc's actor; the critic trained only to choose among candidates
DC_DATASETS = {"hopper-medium": {"K": 8, "embed_dim": 256}}   # DC's readme-gym.md line 29

# QT's run.sh: (η, grad clip, K, cosine period T) per dataset; (R̂ scale, target returns) by the name's first word
T_QT = 500_000
DATASET_SETTINGS = {
    "halfcheetah-medium": (5.0, 15, 5), "halfcheetah-medium-replay": (5.0, 15, 5), "hopper-medium": (1.0, 9, 20),
    "halfcheetah-medium-expert": (0.4, 15, 20, 100_000), "hopper-medium-expert": (1.0, 9, 20),
    "hopper-medium-replay": (3.0, 9, 20), "walker2d-medium": (2.0, 5, 20), "walker2d-medium-replay": (2.0, 5, 20),
    "walker2d-medium-expert": (2.0, 5, 20), "pen-human": (0.1, 9, 20), "pen-cloned": (0.1, 9, 20),
    "hammer-human": (0.1, 5, 20), "hammer-cloned": (0.01, 9, 20), "door-human": (0.005, 9, 20),
    "door-cloned": (0.001, 9, 20), "maze2d-open": (0.01, 9, 20), "maze2d-open-dense": (0.01, 9, 20),
    "maze2d-umaze": (5.0, 20, 20, 100_000), "maze2d-umaze-dense": (3.0, 5, 20), "maze2d-medium": (5.0, 9, 20, 100_000),
    "maze2d-medium-dense": (5.0, 9, 20, 100_000), "maze2d-large": (4.0, 9, 20), "maze2d-large-dense": (4.0, 9, 20)}
ENV_SETTINGS = {"hopper": (1000.0, (3600, 1800)), "halfcheetah": (1000.0, (12000, 9000, 6000)),
    "walker2d": (1000.0, (5000, 4000, 2500)), "pen": (1000.0, (12000, 6000)), "hammer": (1000.0, (12000, 6000, 3000)),
    "door": (100.0, (2000, 1000, 500)), "maze2d": (10.0, (300, 200, 150, 100, 50, 20))}
DEFAULT_SETTINGS = (1.0, 9, 20)  # datasets outside QT's table (e.g. *-expert, files)

def method_config(method: str, cls=Config, **options) -> Config:
    """The Config of a method's preset, with `options` given explicitly on top (check_config checks `method`)."""
    preset = METHODS.get(method, {}) | (DC_DATASETS.get(options.get("env", ""), {}) if method == "dc" else {})
    return cls(**(preset | {"method": method} | options))

def resolve(cfg: Config, name: str, max_return: float) -> Config:
    """cfg with every field left at None filled from the tables for dataset `name`."""
    eta, clip, K, period = (DATASET_SETTINGS.get(name, DEFAULT_SETTINGS) + (T_QT,))[:4]
    # a file outside the tables targets the best return in the data, scaled to about 1
    scale, targets = ENV_SETTINGS.get(name.split("-")[0], (max(1.0, abs(max_return)), (max_return,)))
    targets = tuple(float(t) for t in (cfg.targets or targets))[:None if cfg.critic else 1]  # no critic: one
    pick = lambda given, table: table if given is None else given
    return dataclasses.replace(cfg, eta=pick(cfg.eta, eta), grad_clip=pick(cfg.grad_clip, clip), K=pick(cfg.K, K),
                               lr_period=pick(cfg.lr_period, period), rtg_scale=pick(cfg.rtg_scale, scale), targets=targets)

# ── §2.1 Eq. (1), §3.2 Eq. (3): returns-to-go and K-step windows ─────────────────────────────────────────
class Dataset:
    """Trajectories split at terminals | timeouts, stored flat on the device. A window starts at a row drawn
    uniformly (QT's rule), covers start … min(start+K, end)-1, left-padded to K steps: its last real step t is
    always position K-1. `terminal`: s_t is a terminal row (the episode ended there, not by a timeout)."""
    def __init__(self, arrays: dict, device="cpu"):
        obs, act, rew, n = arrays["observations"], arrays["actions"], arrays["rewards"], len(arrays["rewards"])
        ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)) + 1
        ends = np.unique(np.append(ends, n))                     # a stream may end mid-episode
        starts = np.concatenate([[0], ends[:-1]])
        lengths = ends - starts
        traj_of = np.repeat(np.arange(len(lengths)), lengths)    # [N] trajectory of each row
        # Eq. (1), R̂_t = Σ_{t'=t}^{T} r_t' undiscounted, for all trajectories at once: suffix sums within each
        suffix = np.concatenate([np.cumsum(rew[::-1].astype(np.float64))[::-1], [0.0]])
        rtg = suffix[:n] - suffix[ends[traj_of]]
        self.traj_returns = rtg[starts]                          # [n_traj] undiscounted returns
        self.state_mean, self.state_std = obs.mean(0).astype(np.float32), (obs.std(0) + 1e-6).astype(np.float32)
        self.n, self.n_traj, self.max_len = n, len(lengths), int(lengths.max())
        self.state_dim, self.act_dim = obs.shape[1], act.shape[1]
        t = lambda x, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(x), dtype=dt, device=device)
        self.states, self.actions, self.rewards = t((obs - self.state_mean) / self.state_std), t(act), t(rew)
        self.rtg = t(rtg)                                        # unscaled; build() divides by the scale
        self.terminal = t(arrays["terminals"], torch.bool)       # [N] a terminal row ends its trajectory
        self.timesteps = t(np.arange(n) - starts[traj_of], torch.long)
        self.start_of, self.end_of = t(starts[traj_of], torch.long), t(ends[traj_of], torch.long)
        self.train_rows = torch.arange(n, device=device)         # window starts (scripts/durable.py: --holdout)

    def sample(self, batch_size: int, K: int, generator: torch.Generator, rows=None) -> dict:
        """Eq. (3): B windows of K steps from rows drawn uniformly from `rows` (default: the training rows);
        every tensor is [B, K, ...]; mask 1 = real step."""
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

# ── §3.2 Eq. (4)-(6): the Decision ConvFormer (and QT's transformer, one flag away) ──────────────────────
class CausalConvMixer(nn.Module):
    """Eq. (5) token mixer: a causal depthwise convolution of window L over the interleaved sequence,
    with a separate filter (and bias) for R̂, s and a tokens. At position p, of token type k = p mod 3,
        y[p, c] = b[k, c] + Σ_{l=0}^{L-1} w[k, c, l] · x[p-L+1+l, c],   x[<0] = 0,
    so s_t sees a_{t-2}, R̂_{t-1}, s_{t-1}, a_{t-1}, R̂_t, s_t for L = 6: a sum of L shifted copies."""
    def __init__(self, d: int, window: int):
        super().__init__()
        self.window, self.weight = window, nn.Parameter(torch.randn(3, d, window) / math.sqrt(window))  # [type, d, L]
        self.bias = nn.Parameter(torch.zeros(3, d))

    def forward(self, x, token_mask=1.0):                 # x [B, T, d], T = 3k tokens from an R̂ token; mask [B, T, 1]
        x = x * token_mask    # padding zeroed: real tokens mix as if nothing came before (DC's code: no mask)
        T, L = x.shape[1], self.window
        types = torch.arange(T, device=x.device) % 3                     # 0 R̂, 1 s, 2 a
        w, xp = self.weight[types], F.pad(x, (0, 0, L - 1, 0))           # [T, d, L]; zeros before the start
        y = self.bias[types] + xp[:, :T] * w[..., 0]
        for l in range(1, L):                                           # L taps, not a loop over samples
            y = y + xp[:, l:l + T] * w[..., l]
        return y

class CausalSelfAttention(nn.Module):
    """QT's token mixer (GPT-2's): causal multi-head self-attention over the 3K tokens, dropout on the weights and
    the output, padded keys hidden (a padded query sees itself, so no row is empty); no position but the timestep."""
    def __init__(self, d: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads, self.p = n_heads, dropout
        self.qkv, self.proj, self.drop = nn.Linear(d, 3 * d), nn.Linear(d, d), nn.Dropout(dropout)

    def forward(self, x, token_mask):                               # x [B, T, d]
        B, T, d = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        causal = torch.ones(T, T, dtype=torch.bool, device=x.device).tril()
        seen = causal & (token_mask[:, None, :, 0].bool() | torch.eye(T, dtype=torch.bool, device=x.device))  # [B, Tq, Tk]
        y = F.scaled_dot_product_attention(q, k, v, seen[:, None], dropout_p=self.p if self.training else 0.0)
        return self.drop(self.proj(y.transpose(1, 2).reshape(B, T, d)))

class Block(nn.Module):
    """Eq. (6): Z = Mix(LN(τ)) + τ, then Z + FFN(LN(Z)); FFN = Linear(d,4d) → act → Linear(4d,d).
    Mix is the conv mixer with GELU in the FFN (DC), or attention with ReLU (QT's GPT-2 blocks)."""
    def __init__(self, d: int, window: int, dropout: float, mixer: str = "conv", n_heads: int = 4):
        super().__init__()
        self.ln1, self.ln2, conv = nn.LayerNorm(d), nn.LayerNorm(d), mixer == "conv"
        self.mixer = CausalConvMixer(d, window) if conv else CausalSelfAttention(d, n_heads, dropout)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU() if conv else nn.ReLU(), nn.Linear(4 * d, d),
                                 nn.Dropout(dropout))

    def forward(self, x, token_mask, keep=None):  # x [B, T, d]; token_mask [B, T, 1]
        x = x + self.mixer(self.ln1(x), token_mask)
        if keep is not None:  # positions whose output is needed later; the FFN acts per token
            x = x[:, keep]
        return x + self.mlp(self.ln2(x))

class ConvFormer(nn.Module):
    """The actor π_θ: (R̂, s, a) windows → actions at the state tokens; mixer="attention": QT's transformer."""
    def __init__(self, state_dim, act_dim, max_ep_len, d=128, n_layers=3, window=6, dropout=0.1, K=20,
                 mixer="conv", n_heads=4, init="torch"):
        super().__init__()
        self.state_dim, self.act_dim, self.max_ep_len, self.mixer = state_dim, act_dim, max_ep_len, mixer
        self.embed_rtg, self.embed_state = nn.Linear(1, d), nn.Linear(state_dim, d)
        self.embed_action, self.embed_time = nn.Linear(act_dim, d), nn.Embedding(max_ep_len, d)
        self.embed_ln, self.drop = nn.LayerNorm(d), nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(d, window, dropout, mixer, n_heads) for _ in range(n_layers))
        self.ln_f, self.head = nn.LayerNorm(d), nn.Linear(d, act_dim)
        if init == "dc":   # DC's: GPT-2's init in the blocks; embeddings and head keep PyTorch's
            bound = 1 / math.sqrt(window)                  # nn.Conv1d's default U(±1/√fan_in), fan_in = L
            for m in self.blocks.modules():
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, 0.0, 0.02), nn.init.zeros_(m.bias)
                elif isinstance(m, CausalConvMixer):
                    nn.init.uniform_(m.weight, -bound, bound), nn.init.uniform_(m.bias, -bound, bound)
        self.receptive_field = n_layers * (window - 1) + 1  # tokens the last output can see (conv)
        # Timesteps inference feeds: the 3k-1 tokens up to s_t cover the field, never more than K.
        self.context_needed = min(K, math.ceil((self.receptive_field + 1) / 3)) if mixer == "conv" else K

    def embed(self, rtg, states, actions, timesteps):
        """Eq. (3)-(4): [B, K] R̂, [B, K, s], [B, K, a], [B, K] t → [B, 3K, d] as (R̂_0, s_0, a_0, R̂_1, ...)."""
        B, K = timesteps.shape
        time = self.embed_time(timesteps.clamp(max=self.max_ep_len - 1))
        tokens = torch.stack([self.embed_rtg(rtg[..., None]) + time, self.embed_state(states) + time,
                              self.embed_action(actions) + time], dim=2)         # [B, K, 3, d]
        return self.embed_ln(tokens.reshape(B, 3 * K, -1))

    def forward(self, rtg, states, actions, timesteps, mask, last_only=False):
        """Actions π(τ)_i at every state token [B, K, act] (last_only: at s_t, [B, act]); mask [B, K].
        The final a_t token cannot reach s_t through the causal mixer, so these 3K tokens give the
        paper's 3K-1 tokens' actions. Only state tokens feed the head: the last FFN runs on them alone."""
        token_mask = mask.repeat_interleave(3, dim=1)[..., None]                 # [B, 3K, 1]
        x = self.drop(self.embed(rtg, states, actions, timesteps))              # [B, 3K, d]
        for i, block in enumerate(self.blocks):
            x = block(x, token_mask, keep=slice(1, None, 3) if i == len(self.blocks) - 1 else None)
        a = torch.tanh(self.head(self.ln_f(x)))                                 # [B, K, act]
        return a[:, -1] if last_only else a

# ── §3.1 Eq. (2): the behaviour-cloning loss L_DC ────────────────────────────────────────────────────────
def masked_mean(x, mask) -> torch.Tensor:   # mean of x where mask = 1 (mask broadcasts on the left)
    return (x * mask).sum() / mask.sum().clamp(min=1)

def bc_loss(pred, target, mask) -> torch.Tensor:
    """Eq. (2): mean of (a_i - π(τ)_i)² over real steps and action dimensions. The paper's 1/K becomes
    1 / (real steps) on padded windows; the mean over action dimensions follows DC and QT, whose η values
    this file uses. (QT's code adds a next-state prediction loss; Eq. (2) has none.)"""
    return masked_mean(((pred - target) ** 2).mean(-1), mask)

# ── §3.3 Eq. (7)-(8): twin critics, their targets, n-step targets and the critic loss ────────────────────
class TwinQ(nn.Module):
    """Q_φ1, Q_φ2 on (normalized s, a) at every timestep, each QT's MLP: s+a → h → h → h → 1, Mish between."""
    def __init__(self, state_dim, act_dim, hidden=256):
        super().__init__()
        mlp = lambda: nn.Sequential(nn.Linear(state_dim + act_dim, hidden), nn.Mish(), nn.Linear(hidden, hidden),
                                    nn.Mish(), nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, 1))
        self.q1, self.q2 = mlp(), mlp()

    def forward(self, states, actions, heads: int = 2):
        """[..., s], [..., a] → [heads, ...]: Q1 and Q2 (heads=1: Q1 alone) at every leading index."""
        x = torch.cat([states, actions], -1)
        return torch.stack([q(x)[..., 0] for q in (self.q1, self.q2)[:heads]])

@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float):
    """φ' ← (1 - τ) φ' + τ φ for every parameter (π_θ''s EMA with decay d: τ = 1 - d)."""
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)

def nstep_targets(rewards, v_t, gamma: float) -> torch.Tensor:
    """Eq. (8) at every position m of a window whose last step is t = K-1:
        Q̂_m = Σ_{j=m}^{t-1} γ^{j-m} r_j + γ^{t-m} · V_t,   m = 0 … t   (Q̂_t = V_t)
    rewards [B, K], v_t [B] → [B, K]. V_t is the bootstrap min_i Q'_i(s_t, â_t) while the episode goes
    on; at a terminal s_t nothing follows a_t, so Q(s_t, a_t) = r_t and the caller passes V_t = r_t
    (QT's code zeroes the bootstrap and r_t there, so it never learns r_t). One matmul with G[m, j] = γ^{j-m}."""
    K = rewards.shape[1]
    m = torch.arange(K, device=rewards.device, dtype=torch.float32)
    power = m[None, :-1] - m[:, None]                                     # [m, j] = j - m, j < t
    G = torch.where(power >= 0, gamma ** power.clamp(min=0), torch.zeros_like(power))   # [K, K-1]
    return rewards[:, :K - 1].float() @ G.T + v_t.float()[:, None] * gamma ** (K - 1 - m)

def critic_loss(q, q_hat, mask, terminal) -> torch.Tensor:
    """Eq. (7): Σ_i mean over real positions m ≤ t-1 of (Q̂_m - Q_φi(s_m, a_m))². q [2, B, K], q_hat
    [B, K], mask [B, K], terminal [B]. Position t is trained only where s_t is terminal (toward r_t)."""
    m = torch.cat([mask[:, :-1], terminal[:, None].to(mask.dtype)], 1)
    return masked_mean((q - q_hat[None]) ** 2, m)             # a sum over the two heads of their means

# ── §3.3 Eq. (9)-(10): the α-normalized combined actor loss, and one training step ───────────────────────
def q_alpha(eta: float, q, mask) -> torch.Tensor:
    """Eq. (10): α = η / E|Q_φ(s, a)| over the entries where mask = 1; no gradient through α (TD3+BC's)."""
    return eta / masked_mean(q.detach().abs(), mask).clamp(min=1e-6)

def actor_loss(pred, batch, q_pi, alpha):
    """Eq. (9): L(θ) = L_DC(θ) - α · E_{s_i ∈ τ} Q_φ(s_i, π(τ)_i), both over real steps.
    q_pi [B, K] = Q_φ1(s_i, π(τ)_i): the paper writes one Q_φ (QT's code picks Q1 or Q2 at random)."""
    l_dc = bc_loss(pred, batch["actions"], batch["mask"])
    l_q = -alpha * masked_mean(q_pi, batch["mask"])
    return l_dc + l_q, l_dc, l_q

class QDC:
    """The actor, twin critics, their targets and optimizers, and one training step (cfg resolved)."""
    NETS = ("actor", "critic", "actor_target", "critic_target")

    def __init__(self, cfg: Config, state_dim, act_dim, max_ep_len, device):
        self.cfg, self.device = cfg, device
        self.actor = self.make_actor(state_dim, act_dim, max_ep_len).to(device)
        self.critic = TwinQ(state_dim, act_dim).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False).eval()  # π_θ', no dropout
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)   # Q_φ1', Q_φ2'
        self.actor_opt = torch.optim.AdamW(self.actor.parameters(), cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), cfg.critic_lr, foreach=True)
        # QT's cosine over T = lr_period steps whatever --steps is (QT's code: every 1000 steps), or DC's warmup
        T, W = cfg.lr_period, cfg.warmup_steps
        cosine = lambda step: 0.5 * (1 + math.cos(math.pi * min(step, T) / T))
        factor = (lambda step: min((step + 1) / W, 1.0)) if cfg.lr_schedule == "warmup" else cosine
        self.actor_sched, self.critic_sched = (torch.optim.lr_scheduler.LambdaLR(o, factor) for o in
                                               (self.actor_opt, self.critic_opt))
        self.step_count, self.autocast = 0, torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16)

    def make_actor(self, state_dim, act_dim, max_ep_len) -> ConvFormer:   # scripts/qt_code.py: QT's variant
        c = self.cfg
        return ConvFormer(state_dim, act_dim, max_ep_len, c.embed_dim, c.n_layers, c.conv_window, c.dropout, c.K,
                          c.mixer, c.n_heads, c.init)

    @torch.no_grad()
    def critic_targets(self, b: dict) -> torch.Tensor:
        """Eq. (8): Q̂ [B, K] at every window position, in fp32 (also under --bf16)."""
        k = -self.actor.context_needed   # â_t at the last state needs only the receptive field
        with self.autocast:
            a_hat = self.actor_target(b["rtg"][:, k:], b["states"][:, k:], b["actions"][:, k:],
                                      b["timesteps"][:, k:], b["mask"][:, k:], last_only=True)
        q_next = self.critic_target(b["states"][:, -1], a_hat.float()).min(0).values             # [B]
        v_t = torch.where(b["terminal"], b["rewards"][:, -1], q_next)    # terminal: Q(s_t, a_t) = r_t
        return nstep_targets(b["rewards"], v_t, self.cfg.gamma)

    def descend(self, opt, loss, module):
        """One clipped gradient step of `module` on `loss` (gradients into module only)."""
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=list(module.parameters()))
        if self.cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(module.parameters(), self.cfg.grad_clip)
        opt.step()

    def critic_update(self, b: dict):
        """Eq. (7): regress Q_φ1, Q_φ2 at the data's (s_m, a_m) on Q̂_m. Returns (loss, Q [2, B, K])."""
        q_hat = self.critic_targets(b)
        with self.autocast:
            q = self.critic(b["states"], b["actions"]).float()                            # [2, B, K]
        loss = critic_loss(q, q_hat, b["mask"], b["terminal"])
        self.descend(self.critic_opt, loss, self.critic)
        return loss, q.detach()

    def actor_update(self, b: dict, q):
        """Eq. (9)-(10) with the online critic; q [2, B, K]: the critics at the data's actions.
        Returns (L_DC, L_Q, α, mean Q1(s, π(τ)) over real steps)."""
        with self.autocast:
            pred = self.actor(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])
        if self.cfg.eta > 0:
            alpha = q_alpha(self.cfg.eta, q[0], b["mask"])   # E|Q(s, a)| at the data's actions (QT's code: at π's)
            with self.autocast:
                q_pi = self.critic(b["states"], pred, heads=1)[0].float()    # [B, K]: Q1 only
        else:   # η = 0: α·Q is 0, so the critic's forward and backward here would be wasted
            alpha, q_pi = torch.zeros((), device=pred.device), torch.zeros_like(b["mask"])
        loss, l_dc, l_q = actor_loss(pred.float(), b, q_pi, alpha)
        self.descend(self.actor_opt, loss, self.actor)
        return l_dc, l_q, alpha, masked_mean(q_pi.detach(), b["mask"])

    def update_targets(self):
        """Q_φ' by Polyak every step; π_θ' a copy of the actor before ema_start (QT's code: its init), then an EMA."""
        if self.cfg.critic:
            polyak_update(self.critic_target, self.critic, self.cfg.tau)
        if self.step_count < self.cfg.ema_start:
            polyak_update(self.actor_target, self.actor, 1.0)
        elif self.step_count % self.cfg.ema_every == 0:
            polyak_update(self.actor_target, self.actor, 1.0 - self.cfg.ema_decay)

    def train_step(self, b: dict) -> dict:
        """One update of the critics (Eq. 7-8), the actor (Eq. 9-10) and the targets; nothing waits for the device."""
        zero = torch.zeros((), device=b["mask"].device)
        l_critic, q = self.critic_update(b) if self.cfg.critic else (zero, None)   # bc, dc: no critic at all
        l_dc, l_q, alpha, q_pi = self.actor_update(b, q)
        self.actor_sched.step()
        if self.cfg.critic:
            self.critic_sched.step()
        self.step_count += 1
        self.update_targets()
        q_data = zero if q is None else masked_mean(q[0], b["mask"])
        return dict(critic=l_critic.detach(), bc=l_dc.detach(), q=l_q.detach(), alpha=alpha, q_mean=q_data, q_pi=q_pi)

    def state_dict(self) -> dict:
        keys = self.NETS + ("actor_opt", "critic_opt", "actor_sched", "critic_sched")
        return {k: getattr(self, k).state_dict() for k in keys} | {"step_count": self.step_count}

    def load_state_dict(self, sd: dict):
        self.step_count = sd.get("step_count", self.step_count)
        for k in (k for k in sd if k != "step_count"):
            getattr(self, k).load_state_dict(sd[k])

# ── §3.3 (end): inference with candidate returns-to-go ───────────────────────────────────────────────────
@torch.no_grad()
def select_actions(actor, critic_target, ctx: dict, cand_rtg):
    """Score every candidate's action with min(Q1', Q2')(s_t, â) and keep the best (QT's code samples a
    row from softmax(Q); the paper takes the highest). ctx: the shared history of E envs, states [E, k, s],
    actions [E, k, a], timesteps [E, k], mask [E, k]; cand_rtg [E, C, k]: each candidate's R̂ history.
    All E·C rows go through the actor in ONE forward pass, fed only the last context_needed steps.
    Returns (actions [E, a], chosen candidate [E], Q of all candidates [E, C])."""
    E, C, k = cand_rtg.shape
    k = min(k, actor.context_needed)
    rep = lambda x: x.repeat_interleave(C, dim=0)                                  # [E·C, ...]: each env's C times
    pred = actor(cand_rtg[:, :, -k:].reshape(E * C, k), *(rep(ctx[n][:, -k:]) for n in ("states", "actions", "timesteps",
                 "mask")), last_only=True)                                              # [E·C, act]
    with torch.autocast(pred.device.type, enabled=False):   # fp32 scores: bf16 would tie close Q's
        q = critic_target(rep(ctx["states"][:, -1]).float(), pred.float()).min(0).values.reshape(E, C)
    best = q.argmax(1)
    return pred.reshape(E, C, -1)[torch.arange(E), best], best, q

def candidate_rtgs(base_hist, q_estimate, noise_std: float, n_candidates: int, gen) -> torch.Tensor:
    """[E, C, k] candidate R̂ histories from the base targets' [E, T, k]: rows 0..T-1 the targets, then
    noisy copies cycling through them, whose current R̂ gets N(0, noise_std²); with q_estimate [E], the
    last row's current R̂ is that critic-derived estimate. (QT's code also adds N(0, 1) histories.)"""
    E, T, k = base_hist.shape
    C = max(n_candidates, T)
    cand = base_hist[:, torch.arange(C, device=base_hist.device) % T].clone()           # [E, C, k]
    cand[:, T:, -1] += torch.randn(E, C - T, generator=gen, device=gen.device).to(cand.device) * noise_std
    if q_estimate is not None and C > T:
        cand[:, -1, -1] = q_estimate
    return cand

def eval_seed(seed: int) -> int:
    """Env seed of episode 0 (episode i: + i) of every evaluation at training seed `seed`, for every method."""
    return 10_000 + 1_000 * seed

@torch.no_grad()
def rollout(agent: QDC, make_env, stats, episodes: int, seed: int) -> dict:
    """`episodes` episodes in lockstep, every candidate of every env in one forward pass per step. Each base
    target R̂ starts at target / scale and drops by r / scale after each step (Eq. 1 run forwards). Acts with
    π_θ' (QT's code: the online actor in eval mode, cfg.eval_actor online). Returns per-episode returns,
    lengths, the step each first reported success (-1 never; None when the env reports none) and the picks
    per base target and of the critic's row."""
    cfg, dev, critic_t = agent.cfg, agent.device, agent.critic_target          # Q_φ'
    actor = agent.actor if cfg.eval_actor == "online" else agent.actor_target
    was_training, envs = actor.training, [make_env() for _ in range(episodes)]
    actor.eval()
    mean, std = (torch.as_tensor(x, device=dev, dtype=torch.float32) for x in stats)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
    E, k = episodes, actor.context_needed
    shift = lambda x, new: torch.cat([x[:, 1:], new[:, None]], 1)         # drop the oldest step, append
    cur = (torch.tensor(cfg.targets, device=dev) / cfg.rtg_scale).expand(E, -1).clone()  # [E, T] base targets' R̂
    T, gen = cur.shape[1], torch.Generator().manual_seed(seed)
    hist = dict(states=torch.zeros(E, k, actor.state_dim, device=dev), actions=torch.zeros(E, k, actor.act_dim, device=dev),
                timesteps=torch.zeros(E, k, dtype=torch.long, device=dev), mask=torch.zeros(E, k, device=dev),
                rtg=torch.zeros(E, k, T, device=dev))                     # the last k steps; rtg: the base targets'
    returns, lengths, active, reached = np.zeros(E), np.zeros(E, int), np.ones(E, bool), np.full(E, -1)
    chosen, q_est, t, success_seen = np.zeros(T + 1), None, 0, False
    while active.any():
        new = dict(states=(torch.as_tensor(obs, device=dev) - mean) / std, actions=torch.zeros(E, actor.act_dim,
                   device=dev), timesteps=torch.full((E,), t, device=dev), mask=torch.ones(E, device=dev), rtg=cur)
        hist = {key: shift(x, new[key]) for key, x in hist.items()}
        critic_row = q_est is not None and cfg.critic_rtg and t > 0 and cfg.n_candidates > T
        q_row = q_est if critic_row else None                             # the critic's own candidate R̂, if any
        cand = candidate_rtgs(hist["rtg"].transpose(1, 2), q_row, cfg.rtg_noise, cfg.n_candidates, gen)
        live = torch.as_tensor(live_np := np.flatnonzero(active), device=dev)
        with agent.autocast:
            act, best, _ = select_actions(actor, critic_t, {key: v[live] for key, v in hist.items()}, cand[live])
        hist["actions"][live, -1] = act.float()                          # a_t's slot held 0 until now
        r, act_np, best = np.zeros(E), act.float().cpu().numpy(), best.cpu().numpy()   # host copies
        np.add.at(chosen, np.where(critic_row & (best == cand.shape[1] - 1), T, best % T), 1)
        for j, i in enumerate(live_np):
            obs[i], r[i], term, trunc, info = envs[i].step(act_np[j])
            returns[i], lengths[i], active[i] = returns[i] + r[i], lengths[i] + 1, not (term or trunc)
            success_seen |= "success" in info
            if info.get("success") and reached[i] < 0:
                reached[i] = lengths[i]
        r_t = torch.as_tensor(r, device=dev, dtype=torch.float32)
        cur = cur - r_t[:, None] / cfg.rtg_scale
        if cfg.critic_rtg:
            # Q(s_t, a_t) ≈ r_t + γ·V(s_{t+1}): Q - r_t estimates the return to come (QT's code: Q - r_t / scale)
            q_sa = critic_t(hist["states"][:, -1], hist["actions"][:, -1]).min(0).values
            q_est = (q_sa - r_t) / cfg.rtg_scale
        t += 1
    for env in envs:
        env.close()
    actor.train(was_training)                  # the online actor goes back to training, dropout on
    return dict(returns=returns, lengths=lengths, reached=reached if success_seen else None, chosen=chosen)

def score(out: dict, source, targets) -> dict:
    """Mean ± s.e. over episodes of the return and (with reference scores) of 100·(R - ref_min)/(ref_max - ref_min);
    where the env reports success (Maze2D) the share of episodes reaching the goal and their mean steps to it;
    the shares of the chosen candidates by base target (and the critic's row)."""
    returns, E, T, reached = out["returns"], len(out["returns"]), len(targets), out["reached"]
    se = lambda x: float(x.std(ddof=1) / math.sqrt(E)) if E > 1 else 0.0
    shares = out["chosen"] / out["chosen"].sum()
    res = dict(return_mean=float(returns.mean()), return_se=se(returns), length_mean=float(out["lengths"].mean()),
               episodes=E, chosen={**{f"{g:g}": float(c) for g, c in zip(targets, shares[:T])}, "critic": float(shares[T])})
    if reached is not None:
        res.update(success_rate=float((reached >= 0).mean()),
                   steps_to_goal=float(reached[reached >= 0].mean()) if (reached >= 0).any() else None)
    if source.ref_min is not None and source.ref_max is not None:
        norm = 100 * (returns - source.ref_min) / (source.ref_max - source.ref_min)
        res.update(score=float(norm.mean()), score_se=se(norm))
    return res

def evaluate(agent: QDC, source, stats, episodes: int, seed: int) -> dict:
    return score(rollout(agent, source.make_env, stats, episodes, seed), source, agent.cfg.targets)

# ── §4: the run: option checks, run folder, training loop, checkpoints, --resume, --eval-only ────────────
def check_config(cfg: Config):
    """Every option is checked before anything is built: one line per problem, naming the fix."""
    v, flag = (lambda k: getattr(cfg, k)), (lambda k: f"--{k.replace('_', '-')} {getattr(cfg, k)!r}")
    rules = (("steps batch_size log_every embed_dim n_layers conv_window n_candidates ema_every warmup_steps",
              "must be a positive integer", lambda x: x >= 1),
             ("eval_every eval_episodes ema_start eta grad_clip weight_decay rtg_noise", "must be 0 or more",
              lambda x: x is None or x >= 0),                                     # None: filled from the tables
             ("lr critic_lr rtg_scale lr_period", "must be > 0", lambda x: x is None or x > 0),
             ("gamma tau", "must lie in (0, 1]", lambda x: 0 < x <= 1),
             ("ema_decay dropout", "must lie in [0, 1)", lambda x: 0 <= x < 1))
    bad = [f"{flag(k)}: {rule}" for keys, rule, ok in rules for k in keys.split() if not ok(v(k))]
    bad += [f"{flag(k)}: use {' or '.join(ok)}" for k, ok in (("method", METHODS), ("mixer", ("conv", "attention")),
            ("lr_schedule", ("cosine", "warmup")), ("init", ("torch", "dc")), ("eval_actor", ("target", "online")))
            if v(k) not in ok]
    bad += [msg for wrong, msg in (
        (cfg.K is not None and cfg.K < 2, f"--K {cfg.K}: a window needs at least 2 steps for Eq. (7); give K >= 2"),
        (cfg.eval_episodes > 1000, f"--eval-episodes {cfg.eval_episodes}: at most 1000 (the next seed's start states)"),
        (not re.fullmatch(r"auto|cpu|cuda(:\d+)?", cfg.device), f"--device {cfg.device!r}: use auto, cpu, cuda or cuda:N"),
        (not cfg.critic and (bool(cfg.eta) or cfg.n_candidates != 1 or cfg.critic_rtg), "--no-critic leaves nothing to "
         "compute the Q term or score candidates: give --eta 0 --n-candidates 1 --no-critic-rtg (or --method bc)"),
        (cfg.mixer == "attention" and (cfg.n_heads < 1 or cfg.embed_dim % cfg.n_heads),
         f"--n-heads {cfg.n_heads}: must divide --embed-dim {cfg.embed_dim}")) if wrong]
    if bad:
        raise ValueError("invalid options:\n  " + "\n  ".join(bad))

def pick_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name} was asked for but torch sees no CUDA device; use --device cpu")
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)

def load_checkpoint(path: str) -> dict:
    """The checkpoint in run folder `path`, or in the file `path`."""
    if not os.path.isfile(path := os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path):
        raise FileNotFoundError(f"no checkpoint at {path}; pass a run folder holding checkpoint.pt, or the file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path} is not a readable qdc checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path} is not a {CKPT_FORMAT} checkpoint (written by another program or version)")
    return ckpt

def config_from(d: dict, cls=Config) -> Config:
    """A Config from a saved dict (a checkpoint's)."""
    c = cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})
    return c if c.targets is None else dataclasses.replace(c, targets=tuple(c.targets))

def build(cfg: Config, source, device, agent_cls=None):
    """Dataset, resolved config and agent; the training R̂ divided by the scale."""
    arrays = data.load_d4rl(source.path)
    if (reach := float(np.abs(arrays["actions"]).max())) > 1 + 1e-4:
        raise ValueError(f"{source.path}: actions reach {reach:.4g} but the actor's tanh head outputs [-1, 1]; "
                         "rescale the file's actions (and the env's) into [-1, 1]")
    ds = Dataset(arrays, device=device)
    cfg = resolve(cfg, source.name, float(ds.traj_returns.max()))
    ds.rtg = ds.rtg / cfg.rtg_scale
    return ds, cfg, (agent_cls or QDC)(cfg, ds.state_dim, ds.act_dim, max(ds.max_len, 1000), device)

@contextlib.contextmanager
def stop_requests():
    """A list that Ctrl-C or SIGTERM fills: training stops after its step. A second signal aborts at once."""
    def request(signum, frame):
        if stop:
            raise KeyboardInterrupt
        print("\nstopping after this step; a checkpoint will be saved (again to abort)", flush=True)
        stop.append(signum)
    stop, main_thread = [], threading.current_thread() is threading.main_thread()   # signals reach only it
    old = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM) if main_thread}
    try:
        yield stop
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)

EVAL_COLUMNS = dict(eval_score="score", eval_return="return_mean", eval_success="success_rate", eval_length=
                    "length_mean", eval_steps_to_goal="steps_to_goal", eval_chosen="chosen", eval_score_se="score_se",
                    eval_seconds="seconds")   # log.csv column <- key of the evaluation's result

class Run:
    """One training run: data, agent, folder, the losses summed since the last row, the last evaluation."""
    LOSSES = ("critic", "bc", "q", "alpha", "q_mean", "q_pi")     # a subclass may add its own columns

    def __init__(self, cfg: Config, source, ds: Dataset, agent: QDC, gen, run_dir: str):
        self.cfg, self.source, self.ds, self.agent, self.gen, self.run_dir = cfg, source, ds, agent, gen, run_dir
        self.start, self.last_eval, self.eval_seconds, self.sums, self.n_sum, self.t_row = 0, None, 0.0, {}, 0, 0.0
        self.fields = ["step", *self.LOSSES, "steps_per_s", *EVAL_COLUMNS]
        self.can_eval = source.env_id is not None and cfg.eval_episodes > 0

    def write_log(self, last: int = -1):
        """log.csv anew: its header, then the old log's rows up to step `last` (a resumed run keeps those)."""
        log = pathlib.Path(self.run_dir, "log.csv")
        rows = [r for r in csv.DictReader(log.read_text().splitlines()) if int(r["step"]) <= last] if log.exists() else []
        (w := csv.DictWriter(text := io.StringIO(), self.fields)).writeheader()
        w.writerows(rows)
        data.write_atomic(str(log), text.getvalue())

    def reopen(self, ckpt: dict):
        """Continue from checkpoint `ckpt` (weights, optimizers, RNG states, step, last evaluation); rows after it go."""
        self.agent.load_state_dict(ckpt["agent"])
        self.gen.set_state(ckpt["rng"]["sample"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        self.start, self.last_eval = ckpt["step"], ckpt["last_eval"] or None
        self.write_log(self.start)

    def checkpoint(self, step: int, **extra):
        payload = dict(format=CKPT_FORMAT, config=dataclasses.asdict(self.cfg), step=step,
                       agent=self.agent.state_dict(), state_mean=torch.as_tensor(self.ds.state_mean),
                       state_std=torch.as_tensor(self.ds.state_std), max_ep_len=self.agent.actor.max_ep_len,
                       source=dataclasses.asdict(self.source), last_eval=self.last_eval or {},
                       rng=dict(sample=self.gen.get_state(), torch=torch.get_rng_state())) | extra
        torch.save(payload, buffer := io.BytesIO())
        data.write_atomic(os.path.join(self.run_dir, "checkpoint.pt"), buffer.getvalue())

    def evaluate(self, step: int) -> dict:
        t0 = time.time()
        ev = evaluate(self.agent, self.source, (self.ds.state_mean, self.ds.state_std), self.cfg.eval_episodes,
                      eval_seed(self.cfg.seed))
        seconds = time.time() - t0
        self.eval_seconds, self.t_row = self.eval_seconds + seconds, self.t_row + seconds   # steps/s: training only
        self.last_eval = dict(ev, step=step, seconds=round(seconds, 1))
        return self.last_eval

    def write_row(self, step: int, ev: dict | None, **extra):
        """A progress line and a log.csv row: the mean losses since the last row, `extra` columns, evaluation `ev`."""
        losses = {k: float(v) / self.n_sum for k, v in self.sums.items()} | extra      # the only device sync
        sps, e = self.n_sum / max(time.time() - self.t_row, 1e-9), self.last_eval
        print(f"step {step:>7}/{self.cfg.steps} | " + " ".join(f"{k} {losses[k]:.4g}" for k in ("bc", "q", "critic",
              *extra) if k in losses) + f" | {sps:6.1f} steps/s" + ("" if e is None else f" | eval@{e['step']} "
              + (f"{e['score']:.1f}±{e['score_se']:.1f}" if "score" in e else f"R {e['return_mean']:.1f}")), flush=True)
        ev = {c: "" if (ev or {}).get(k) is None else ev[k] for c, k in EVAL_COLUMNS.items()}
        ev["eval_chosen"] = " ".join(f"{k}:{v:.3f}" for k, v in (ev["eval_chosen"] or {}).items())
        with open(os.path.join(self.run_dir, "log.csv"), "a", newline="") as f:
            csv.DictWriter(f, self.fields).writerow(dict(losses, step=step, steps_per_s=round(sps, 2), **ev))
        self.sums, self.n_sum, self.t_row = {}, 0, time.time()

RESUMABLE = {"steps", "eval_every", "eval_episodes", "log_every", "device", "out_dir", "run_name", "download"}

def setup_run(cfg: Config, resume: str = "", agent_cls=None, ckpt: dict | None = None, run_cls=Run) -> Run:
    """Check everything, load the data, build the agent, make the run folder and checkpoint step 0 (so a
    run killed at once can be resumed); or continue the run in folder `resume` from its checkpoint."""
    check_config(cfg)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    if resume:
        saved = (ckpt := ckpt or load_checkpoint(resume))["config"]
        if diff := sorted(k for k, v in saved.items() if k not in RESUMABLE and getattr(cfg, k, v) not in (None, v)):
            raise ValueError(f"the run in {resume} was trained with another config: " + ", ".join(
                f"{k}={saved[k]!r} (given {getattr(cfg, k)!r})" for k in diff) + "; resume it as it was or start anew")
        if cfg.steps < ckpt["step"]:
            raise ValueError(f"the run in {resume} is at step {ckpt['step']}; --steps {cfg.steps} cannot shorten it")
        cfg = config_from(saved | {k: getattr(cfg, k) for k in RESUMABLE}, type(cfg))
    source = data.open_source(cfg.env, cfg.dataset, cfg.eval_env, cfg.download)
    if resume and (ckpt["source"]["name"], ckpt["source"]["origin"]) != (source.name, source.origin):
        raise ValueError(f"the run in {resume} was trained on {ckpt['source']['name']} ({ckpt['source']['origin']} "
                         f"data) but {source.name} now resolves to {source.origin} data; restore that data")
    ds, cfg, agent = build(cfg, source, device, agent_cls)
    if cfg.eval_episodes > 0:
        data.check_env(source, ds.state_dim, ds.act_dim)
    print(f"data: {source.describe()} | {ds.n} transitions, {ds.n_traj} trajectories\nsettings: method {cfg.method} "
          f"(mixer {cfg.mixer}, critic {'on' if cfg.critic else 'off'}) | eta={cfg.eta} clip={cfg.grad_clip} "
          f"K={cfg.K} lr={cfg.lr} {cfg.lr_schedule} rtg_scale={cfg.rtg_scale} targets={cfg.targets} | device {device}")
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    if not resume:
        (run := run_cls(cfg, source, ds, agent, gen, new_run_dir(cfg))).checkpoint(0)
        run.write_log()
    else:
        run_dir = resume if os.path.isdir(resume) else os.path.dirname(os.path.abspath(resume))   # a folder or its file
        (run := run_cls(cfg, source, ds, agent, gen, run_dir)).reopen(ckpt)
    return run

def new_run_dir(cfg: Config) -> str:
    """A fresh run folder: a --run-name that holds a run is refused; default names never collide."""
    if cfg.run_name:
        if os.path.isdir(path := os.path.join(cfg.out_dir, cfg.run_name)) and os.listdir(path):
            raise ValueError(f"{path} already holds a run; choose another --run-name, or continue it with --resume {path}")
        return os.makedirs(path, exist_ok=True) or path
    stem = os.path.join(cfg.out_dir, f"{os.path.basename(cfg.dataset) or cfg.env}-{cfg.method}-s{cfg.seed}-"
                                     f"{time.strftime('%Y%m%d-%H%M%S')}")
    for path in [stem] + [f"{stem}-{i}" for i in range(2, 1000)]:
        with contextlib.suppress(FileExistsError):    # makedirs fails if it exists: two runs in one second differ
            return os.makedirs(path) or path
    raise ValueError(f"no free run folder named {stem}-N; pass --run-name")

def train(run: Run) -> int | None:
    """The training loop: a row every log_every steps; an evaluation every eval_every and at the end, each
    followed by a checkpoint; Ctrl-C / SIGTERM finish the step, log, save and return its number."""
    cfg, run.t_row = run.cfg, time.time()
    with stop_requests() as stop:
        for step in range(run.start + 1, cfg.steps + 1):
            for k, v in run.agent.train_step(run.ds.sample(cfg.batch_size, cfg.K, run.gen)).items():
                run.sums[k] = run.sums.get(k, 0.0) + v
            run.n_sum += 1
            last = step == cfg.steps
            evaluate = run.can_eval and (last or (cfg.eval_every > 0 and step % cfg.eval_every == 0))
            if evaluate or last or stop or step % cfg.log_every == 0:
                run.write_row(step, run.evaluate(step) if evaluate else None)
                if evaluate or last or stop:
                    run.checkpoint(step)
            if stop:
                return step
    return None

def main(cfg: Config, resume: str = "", agent_cls=None, ckpt: dict | None = None, run_cls=Run) -> dict:
    """Train on cfg.env (or cfg.dataset), evaluating as it goes; RUN_DIR/ gets log.csv, checkpoint.pt and at
    the end summary.json, which is returned. resume=RUN_DIR continues a run with identical losses."""
    run = setup_run(cfg, resume, agent_cls, ckpt, run_cls)
    t0, ev0 = time.time(), run.eval_seconds
    if (stopped := train(run)) is not None:
        print(f"stopped at step {stopped}; continue with:  python {sys.argv[0]} --resume {run.run_dir}")
        return dict(interrupted=True, step=stopped, run_dir=run.run_dir)
    train_seconds = time.time() - t0 - (run.eval_seconds - ev0)
    cfg, final, src = run.cfg, run.last_eval if run.can_eval else {}, run.source
    summary = dict(method=cfg.method, env=src.name, source=src.describe(), origin=src.origin, seed=cfg.seed,
                   steps=cfg.steps, train_seconds=round(train_seconds, 1), steps_per_s=round((cfg.steps - run.start)
                   / max(train_seconds, 1e-9), 2), final=final, config=dataclasses.asdict(cfg), run_dir=run.run_dir)
    data.write_atomic(os.path.join(run.run_dir, "summary.json"), json.dumps(summary))
    what = "without evaluation" if not final else f"({final['episodes']} episodes, mean ± s.e.): " + (
        f"normalized score {final['score']:.1f} ± {final['score_se']:.1f} | return {final['return_mean']:.1f}"
        if "score" in final else f"return {final['return_mean']:.1f}")
    print(f"finished {cfg.steps} steps {what} | data: {src.origin} | run: {run.run_dir}")
    return summary

INFERENCE_FIELDS = ("n_candidates", "critic_rtg", "rtg_noise", "targets", "eval_actor")   # --eval-only may change

def load_agent(path: str, device="auto", agent_cls=None, ckpt=None, **inference):
    """(checkpoint, agent ready to act, source, state stats), the inference rule changed by `inference`."""
    ckpt = ckpt or load_checkpoint(path)
    if bad := sorted(set(inference) - set(INFERENCE_FIELDS)):
        raise ValueError(f"--eval-only can change only {', '.join(INFERENCE_FIELDS)}, not {', '.join(bad)}")
    cfg, sd = dataclasses.replace(config_from(ckpt["config"]), **inference), ckpt["agent"]["actor"]
    agent = (agent_cls or QDC)(cfg, sd["embed_state.weight"].shape[1], sd["embed_action.weight"].shape[1],
                               ckpt["max_ep_len"], pick_device(device))
    agent.load_state_dict({k: ckpt["agent"][k] for k in QDC.NETS})
    if (source := data.Source(**ckpt["source"])).env_id is None:
        raise ValueError(f"{path}: its dataset {source.name} has no evaluation env")
    return ckpt, agent, source, (ckpt["state_mean"].numpy(), ckpt["state_std"].numpy())

def evaluate_checkpoint(path: str, episodes: int = 10, seed: int | None = None, **load) -> dict:
    """--eval-only: one JSON line; by default from the run's own start states, replaying its evaluation."""
    ckpt, agent, source, stats = load_agent(path, **load)
    out = evaluate(agent, source, stats, episodes, seed := eval_seed(agent.cfg.seed) if seed is None else seed)
    print(json.dumps(dict(checkpoint=path, step=ckpt["step"], env=source.name, origin=source.origin, seed=seed,
                          inference={k: getattr(agent.cfg, k) for k in INFERENCE_FIELDS}, **out)))
    return out

def parser(cls=Config) -> argparse.ArgumentParser:
    """One flag per Config field, its help the field's; given flags only (no defaults) reach the result."""
    p = argparse.ArgumentParser(description="Train and evaluate QDC (Q-value Regularized Decision ConvFormer).")
    for f in dataclasses.fields(cls):
        p.add_argument("--" + f.name.replace("_", "-"), default=argparse.SUPPRESS, help=f.metadata["help"] + (
            "" if f.default is None else f" ({f.default!r})"), **(dict(action=argparse.BooleanOptionalAction) if
            isinstance(f.default, bool) else dict(type=f.metadata["type"] or type(f.default))))
    p.add_argument("--resume", default="", metavar="RUN_DIR", help="continue the run in this folder")
    p.add_argument("--eval-only", default="", metavar="CKPT", help="evaluate a checkpoint and exit (it may change "
                   + ", ".join("--" + k.replace("_", "-") for k in INFERENCE_FIELDS) + "; --seed other start states)")
    return p

def cli(argv=None, cls=Config, agent_cls=None, load=load_checkpoint, main=main) -> dict:
    """`python qdc.py ...`: a new run takes the method's preset under the flags given; --resume the run's saved
    config under them (scripts/durable.py passes its own `load` and `main`)."""
    given = vars(parser(cls).parse_args(argv))
    resume, path = given.pop("resume"), given.pop("eval_only")
    if path:
        return evaluate_checkpoint(path, given.pop("eval_episodes", 10), given.pop("seed", None), agent_cls=agent_cls,
                                   device=given.pop("device", "auto"), ckpt=load(path), **given)
    ckpt = load(resume) if resume else None
    cfg = config_from(ckpt["config"] | given, cls) if ckpt else method_config(given.pop("method", "qdc"), cls, **given)
    if not cfg.dataset:
        cfg.env = data.canonical(cfg.env)       # unknown names fail here, with the closest matches
    return main(cfg, resume, agent_cls, ckpt)

def run_cli(entry=None):
    """`entry()` (default: cli()) as a command: an error is one line; a stopped run exits 130 (see --resume)."""
    try:
        sys.exit(130 if (entry or cli)().get("interrupted") else 0)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        sys.exit(f"error: {e}")

if __name__ == "__main__":
    run_cli()
