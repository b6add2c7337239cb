"""Mutation check of QDC's test suites: do the tests notice plausible bugs in the code?

MUTANTS below lists one-line bugs, each a small record: a name, the file it mutates (`file`: qdc.py by
default; scripts/durable.py, scripts/qt_code.py, scripts/experiments.py, data/__init__.py), the exact
text to find there (`old`, which must occur in that file exactly once), its replacement (`new`), a
note on the bug it models, and the test file that must catch it (`tests`: test_qdc.py by default for
the equations, the model, the losses, the agent's wiring, inference and what evaluation feeds the
actor; test_run.py for qdc.py's run plumbing; scripts/test_durable.py, scripts/test_qt_code.py,
scripts/test_experiments.py for those scripts). For each mutant the script builds a temporary copy
of the repository with that one edit applied and runs

    python -m pytest -x -q -p no:cacheprovider TESTS

in it. A failing (or timed-out) suite KILLS the mutant; a passing one lets it SURVIVE. A surviving
mutant is a missing test, unless its note explains why the mutant is equivalent (behaves exactly
like the original code).

A mutant whose `old` text occurs zero or several times in its file, or whose mutated file no longer
compiles, is STALE: the code changed under the list and the entry needs updating. Stale mutants are
counted separately and make the script exit 1; survivors are reported but do not change the exit status.

Run (from the repository root):

    python scripts/mutants.py -j 2              # all mutants, two pytest processes at a time
    python scripts/mutants.py --list            # each mutant, whether it applies, its note
    python scripts/mutants.py --only target_max_q,select_argmin
    python scripts/mutants.py --timeout 300     # seconds per mutant (default 600)
    python scripts/mutants.py --only qt_init_skipped -k qt_   # against a subset of the tests only

Each temporary copy holds COPIED (test_qdc.py, which test_run.py and scripts/test_qt_code.py import
from, test_run.py, walkthrough.md, requirements.txt), data/ and scripts/ from one snapshot
(scripts/*.py copied, the rest linked), and a conftest.py: the repository's own (the tiny_maze
fixture) with a hook appended that re-applies OMP_NUM_THREADS after test_qdc.py is imported (the
module itself asks torch for up to 2 threads). Each pytest process runs with OMP_NUM_THREADS=1
unless the environment sets it.
The unmutated copy runs first, as a baseline, once per test file: if one fails, nothing else runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import NamedTuple

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGET = "qdc.py"
# small files the tests read: copied into every work dir
COPIED = ("test_qdc.py", "test_run.py", "walkthrough.md", "requirements.txt")
# the repository's fixtures (tiny_maze); CONFTEST is appended to it
CONFTEST_SRC = "conftest.py"
# packages/folders: one snapshot, linked from every work dir
SNAPSHOT_DIRS = ("data", "scripts")
# their files ending so are copied, not linked (see make_workdir)
COPIED_IN_DIRS = {"scripts": ".py"}
# + the mutant's test file
PYTEST = ["-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
CONFTEST = """\


# ---- added by scripts/mutants.py ----
import os as _os


def pytest_collection_finish(session):
    # test_qdc.py calls torch.set_num_threads(2) at import; keep the thread count the caller asked for.
    import torch
    torch.set_num_threads(max(1, int(_os.environ.get("OMP_NUM_THREADS", "1") or 1)))
"""


class Mutant(NamedTuple):
    name: str
    old: str
    new: str
    note: str
    # qdc.py, scripts/durable.py, scripts/qt_code.py, the driver (or data/__init__.py)
    file: str = TARGET
    # the test file that must catch it (test_run.py, scripts/test_*.py)
    tests: str = "test_qdc.py"


M = Mutant
MUTANTS = [
    # ---- §2.1 Eq. (1): returns-to-go, trajectory split -------------------------------------
    M(
        "rtg_suffix_off_by_one",
        "rtg = suffix[:n] - suffix[ends[traj_of]]",
        "rtg = suffix[1:n + 1] - suffix[ends[traj_of]]",
        "Eq. (1) suffix sum starts one row late: the dataset's R̂_t leaves out r_t",
    ),
    M(
        "rtg_end_off_by_one",
        "suffix[:n] - suffix[ends[traj_of]]",
        "suffix[:n] - suffix[ends[traj_of] - 1]",
        "Eq. (1) suffix sum stops one row early: R̂_t leaves out the trajectory's last reward",
    ),
    M(
        "split_ignores_timeouts",
        'np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool))',
        'np.flatnonzero(arrays["terminals"].astype(bool))',
        "trajectories split at terminals only: a timeout joins two episodes into one",
    ),
    M(
        "state_std_no_eps",
        "(obs.std(0) + 1e-6)",
        "obs.std(0)",
        "state std without QT's +1e-6; may be equivalent: it differs only where a state dimension is "
        "constant in the data (0/0 gives NaN states, and NumPy only warns)",
    ),
    M(
        "train_states_unnormalized",
        "self.states = to_tensor((obs - self.state_mean) / self.state_std, device)",
        "self.states = to_tensor(obs, device)",
        "training windows hold raw states while evaluation feeds normalized ones",
    ),
    M(
        "timeouts_as_terminals",
        'self.terminal = to_tensor(arrays["terminals"], device, torch.bool)',
        'self.terminal = to_tensor(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool), device, torch.bool)',
        "a timeout is treated as a terminal: the critic stops bootstrapping at time-limit ends",
    ),
    # ---- §3.2 Eq. (3): K-step windows -------------------------------------------------------
    M(
        "sample_skips_last_row",
        "torch.randint(0, len(rows), (batch_size,)",
        "torch.randint(0, len(rows) - 1, (batch_size,)",
        "the last transition of the data is never drawn (wrong upper bound of randint)",
    ),
    M(
        "holdout_trains_on_heldout",
        "torch.as_tensor(np.flatnonzero(~is_held), device=dev)",
        "torch.arange(len(is_held), device=dev)",
        "the held-out trajectories are trained on as well, so td_heldout "
        "is not measured on unseen data",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "holdout_one_too_many",
        "int(fraction * len(starts))",
        "int(fraction * len(starts)) + 1",
        "one trajectory more than floor(holdout · n_traj) is held out",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "heldout_windows_from_training_rows",
        "                held_out.train_rows = rows\n",
        "",
        "the held-out windows are drawn from the training trajectories",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "heldout_windows_not_fixed",
        "gen = torch.Generator(device=self.ds.states.device).manual_seed(0)",
        "gen = torch.Generator(device=self.ds.states.device); gen.seed()",
        "the held-out windows are drawn afresh by every run, so two seeds' td_heldout measure different windows",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "td_error_with_target_critics",
        'q = agent.critic(b["states"], b["actions"]).float()',
        'q = agent.critic_target(b["states"], b["actions"]).float()',
        "the held-out TD error measures the target critics instead of the online ones",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "window_crosses_traj_end",
        "torch.minimum(i + K, self.end_of[i])",
        "torch.minimum(i + K, torch.full_like(i, self.n))",
        "windows are cut at the end of the data (end_of -> n), so they run into the next trajectory",
    ),
    M(
        "window_ends_one_early",
        "idx = last[:, None] - (K - 1) + torch.arange(K, device=dev)",
        "idx = last[:, None] - K + torch.arange(K, device=dev)",
        "window indices shifted by one: position K-1 holds step t-1, not t",
    ),
    M(
        "mask_drops_first_step",
        "mask = idx >= i[:, None]",
        "mask = idx > i[:, None]",
        "the window's first real step is masked as padding",
    ),
    M(
        "pad_states_nonzero",
        "states=self.states[idx] * m[..., None]",
        "states=self.states[idx]",
        "padded states left as copies of s_t instead of zeros (the model and losses mask padding, so only "
        "sample()'s output and the logged q_mean can show it)",
    ),
    M(
        "pad_actions_nonzero",
        "actions=self.actions[idx] * m[..., None]",
        "actions=self.actions[idx]",
        "padded actions left non-zero",
    ),
    M(
        "pad_rewards_nonzero",
        "rewards=self.rewards[idx] * m",
        "rewards=self.rewards[idx]",
        "padded rewards left non-zero; they reach only the targets of padded (masked) positions, since "
        "Q̂_m sums r_j for j >= m, so only a test of sample()'s output sees it",
    ),
    M(
        "pad_rtg_nonzero",
        "rtg=self.rtg[idx] * m",
        "rtg=self.rtg[idx]",
        "padded returns-to-go left non-zero",
    ),
    M(
        "pad_timesteps_nonzero",
        "timesteps=self.timesteps[idx] * mask",
        "timesteps=self.timesteps[idx]",
        "padded timesteps left at t instead of 0",
    ),
    M(
        "terminal_of_first_row",
        "terminal=self.terminal[last]",
        "terminal=self.terminal[i]",
        "the window's terminal flag read at its first row instead of its last step t",
    ),
    # ---- §3.2 Eq. (4)-(6): the ConvFormer -----------------------------------------------
    M(
        "token_order_swapped",
        "tokens = torch.stack([r, s, a], dim=2)",
        "tokens = torch.stack([s, r, a], dim=2)",
        "token order (s, R̂, a) instead of Eq. (3)'s (R̂, s, a)",
    ),
    M(
        "state_token_no_time",
        "self.embed_state(states) + time",
        "self.embed_state(states)",
        "the timestep embedding is not added to the state token",
    ),
    M(
        "no_timestep_clamp",
        "self.embed_time(timesteps.clamp(max=self.max_ep_len - 1))",
        "self.embed_time(timesteps)",
        "timestep clamp removed: an episode longer than max_ep_len indexes past the embedding table",
    ),
    M(
        "no_embed_ln",
        "return self.embed_ln(tokens.reshape(B, 3 * K, -1))",
        "return tokens.reshape(B, 3 * K, -1)",
        "the embedding LayerNorm is dropped",
    ),
    M(
        "mixer_pad_wrong_side",
        "F.pad(x, (0, 0, L - 1, 0))",
        "F.pad(x, (0, 0, 0, L - 1))",
        "the conv mixer pads after the sequence: it reads future tokens (not causal)",
    ),
    M(
        "mixer_types_shifted",
        "types = torch.arange(start, T, device=x.device) % 3",
        "types = (torch.arange(start, T, device=x.device) + 1) % 3",
        "token types shifted by one: R̂ tokens get the state filter, and so on",
    ),
    M(
        "mixer_no_bias",
        "y = self.bias[types] + xp[:, start:T] * w[..., 0]",
        "y = xp[:, start:T] * w[..., 0]",
        "the conv mixer's per-type bias is dropped",
    ),
    M(
        "block_no_ln1",
        "x = x + self.mixer(self.ln1(x), token_mask)",
        "x = x + self.mixer(x, token_mask)",
        "a Block's first LayerNorm (before the mixer) is dropped",
    ),
    M(
        "block_no_ln2",
        "return x + self.mlp(self.ln2(x))",
        "return x + self.mlp(x)",
        "a Block's second LayerNorm (before the FFN) is dropped",
    ),
    M(
        "block_no_token_mask",
        "x = x * token_mask",
        "x = x",
        "padded tokens are not zeroed before mixing: left padding leaks into real steps",
    ),
    M(
        "block_no_mixer_residual",
        "x = x + self.mixer(",
        "x = self.mixer(",
        "the mixer's residual connection is dropped",
    ),
    M(
        "mixer_bias_detached",
        "y = self.bias[types] + xp[:, start:T]",
        "y = self.bias[types].detach() + xp[:, start:T]",
        "the conv mixer's biases get no gradient (a bug of a hand-written backward, now autograd's)",
    ),
    M(
        "mixer_skips_middle_taps",
        "for tap in range(1, L):",
        "for tap in range(L - 1, L):",
        "the conv mixer sums only its oldest and newest taps",
    ),
    M(
        "attention_sees_padding",
        "seen = causal & (token_mask[:, None, :, 0].bool() | itself)",
        "seen = causal",
        "attention's mask ignores padding: padded keys leak into real steps",
    ),
    M(
        "attention_not_causal",
        "seen = causal & (",
        "seen = torch.ones_like(causal) & (",
        "attention sees future tokens",
    ),
    M(
        "attention_no_scale",
        "k, v, seen[:, None], dropout_p=p)",
        "k, v, seen[:, None], dropout_p=p, scale=1.0)",
        "attention scores are not divided by √(d/heads)",
    ),
    M(
        "attention_ffn_gelu",
        "act = nn.ReLU()",
        "act = nn.GELU()",
        "the attention blocks use GELU, not QT's ReLU (a departure from QT, not a crash)",
    ),
    M(
        "context_not_capped_at_K",
        "self.context_needed = min(cfg.K, math.ceil(",
        "self.context_needed = max(cfg.K, math.ceil(",
        "inference feeds more history than the K-step windows training saw",
    ),
    M(
        "no_final_ln",
        "self.ln_f = nn.LayerNorm(d)",
        "self.ln_f = nn.Identity()",
        "the final LayerNorm before the action head is dropped (in both forward paths)",
    ),
    M(
        "no_tanh_head",
        "torch.tanh(self.head(self.ln_f(x)))",
        "self.head(self.ln_f(x))",
        "the tanh on the action head is dropped",
    ),
    M(
        "receptive_field_short",
        "self.receptive_field = cfg.n_layers * (window - 1) + 1",
        "self.receptive_field = cfg.n_layers * (window - 1)",
        "the receptive field counts one token too few, so the crop may cut a token the action "
        "needs",
    ),
    M(
        "crop_ceil_rf_over_3",
        "math.ceil((self.receptive_field + 1) / 3)",
        "math.ceil(self.receptive_field / 3)",
        "receptive-field crop one token short: ceil(rf/3) steps give 3k-1 < rf tokens when rf = 0 mod 3 "
        "(e.g. N=1, L=6 or N=3, L=3); the same number of steps otherwise",
    ),
    M(
        "head_reads_rtg_tokens",
        "keep = slice(1, None, 3) if i == len(self.blocks) - 1",
        "keep = slice(0, None, 3) if i == len(self.blocks) - 1",
        "the head reads the R̂ tokens instead of the state tokens",
    ),
    # ---- §3.1 Eq. (2): L_DC -------------------------------------------------------------------
    M(
        "bc_no_mask",
        "return masked_mean(((pred - target) ** 2).mean(-1), mask)",
        "return ((pred - target) ** 2).mean(-1).mean()",
        "bc_loss forgets the mask: padded steps count in the behaviour-cloning loss",
    ),
    M(
        "masked_mean_counts_padding",
        "return (x * mask).sum() / mask.sum().clamp(min=1)",
        "return (x * mask).sum() / mask.numel()",
        "masked means divide by every position, padding included",
    ),
    M(
        "bc_sum_over_dims",
        "((pred - target) ** 2).mean(-1), mask)",
        "((pred - target) ** 2).sum(-1), mask)",
        "bc_loss sums over action dimensions instead of averaging (η values assume the mean)",
    ),
    # ---- §3.3: twin critics, targets ---------------------------------------------------------
    M(
        "critic_mish_on_output",
        "return nn.Sequential(*layers, nn.Linear(hidden, 1))",
        "return nn.Sequential(*layers, nn.Linear(hidden, 1), nn.Mish())",
        "TwinQ applies Mish to its output layer too",
    ),
    M(
        "critic_two_hidden_layers",
        "for _ in range(2):",
        "for _ in range(1):",
        "the critic MLP has two hidden layers, not QT's three",
    ),
    M(
        "polyak_formula_flipped",
        "list(online.parameters()), tau)",
        "list(online.parameters()), 1.0 - tau)",
        "polyak_update moves the target by 1-τ instead of τ",
    ),
    M(
        "ema_formula_flipped",
        "polyak_update(self.actor_target, self.actor, 1.0 - self.cfg.ema_decay)",
        "polyak_update(self.actor_target, self.actor, self.cfg.ema_decay)",
        "the EMA of π_θ' moves the target by decay instead of 1-decay: π_θ' jumps almost onto the actor",
    ),
    M(
        "polyak_call_one_minus_tau",
        "polyak_update(self.critic_target, self.critic, self.cfg.tau)",
        "polyak_update(self.critic_target, self.critic, 1.0 - self.cfg.tau)",
        "train step passes 1-τ to the Polyak update: target critics jump almost onto the online ones",
    ),
    M(
        "ema_start_off_by_one",
        "if self.step_count < self.cfg.ema_start:",
        "if self.step_count <= self.cfg.ema_start:",
        "π_θ' is still copied at step ema_start",
    ),
    M(
        "no_copy_before_ema_start",
        "polyak_update(self.actor_target, self.actor, 1.0)",
        "pass",
        "π_θ' is not copied before ema_start (stays at its initial weights)",
    ),
    M(
        "ema_every_inverted",
        "% self.cfg.ema_every == 0",
        "% self.cfg.ema_every != 0",
        "the EMA runs on every step except each ema_every-th",
    ),
    M(
        "step_count_not_incremented",
        "self.step_count += 1",
        "pass",
        "step_count never advances: π_θ' is a copy forever, EMA never starts",
    ),
    M(
        "target_policy_dropout",
        "copy.deepcopy(self.actor).requires_grad_(False).eval()",
        "copy.deepcopy(self.actor).requires_grad_(False)",
        "π_θ' left in train mode: dropout in the targets and at evaluation",
    ),
    # ---- §3.3 Eq. (7)-(8): n-step targets, critic loss -----------------------------------------
    M(
        "nstep_gamma_exponent",
        "gamma ** (K - 1 - m)",
        "gamma ** (K - 2 - m)",
        "the bootstrap's discount γ^(t-m) off by one",
    ),
    M(
        "nstep_skips_r_m",
        "G = torch.where(power >= 0,",
        "G = torch.where(power > 0,",
        "n-step sum starts at r_{m+1}: each target leaves out its own reward r_m",
    ),
    M(
        "a_hat_online_actor",
        "a_hat = self.actor_target(",
        "a_hat = self.actor(",
        "â_t for the bootstrap taken from the online actor instead of the target policy π_θ'",
    ),
    M(
        "a_hat_context_one_step",
        "k = -self.actor.context_needed",
        "k = -1",
        "π_θ' sees only step t when proposing â_t (its context is dropped)",
    ),
    M(
        "target_max_q",
        "a_hat.float()).min(0)",
        "a_hat.float()).max(0)",
        "bootstrap with max over the target critics instead of min (clipped double Q lost)",
    ),
    M(
        "bootstrap_wrong_state",
        'self.critic_target(b["states"][:, -1], a_hat',
        'self.critic_target(b["states"][:, -2], a_hat',
        "the bootstrap evaluates â_t at s_{t-1} instead of s_t",
    ),
    M(
        "bootstrap_through_terminal",
        'v_t = torch.where(b["terminal"], b["rewards"][:, -1], q_next)',
        "v_t = q_next",
        "the critic bootstraps past a terminal step instead of using Q(s_t, a_t) = r_t",
    ),
    M(
        "critic_on_policy_actions",
        'q = self.critic(b["states"], b["actions"]).float()  # [2, B, K]',
        'q = self.critic(b["states"], self.actor_target(*(b[n] for n in INPUTS))).float()',
        "the critic is trained at the policy's actions instead of the data's",
    ),
    M(
        "critic_loss_always_last",
        "torch.cat([mask[:, :-1], terminal[:, None].to(mask.dtype)], 1)",
        "torch.cat([mask[:, :-1], torch.ones_like(mask[:, -1:])], 1)",
        "the last window position is always in the critic loss (regressed on its own bootstrap), "
        "not only at terminals",
    ),
    M(
        "critic_loss_never_last",
        "torch.cat([mask[:, :-1], terminal[:, None].to(mask.dtype)], 1)",
        "torch.cat([mask[:, :-1], torch.zeros_like(mask[:, -1:])], 1)",
        "a terminal step t is never trained (its reward r_t is never learned)",
    ),
    M(
        "critic_loss_mask_shifted",
        "torch.cat([mask[:, :-1], terminal",
        "torch.cat([mask[:, 1:], terminal",
        "the critic loss mask is shifted by one: the last padded position is trained",
    ),
    # ---- §3.3 Eq. (9)-(10): α and the actor loss ---------------------------------------------
    M(
        "alpha_eta_times_mean",
        "return eta / masked_mean(",
        "return eta * masked_mean(",
        "α = η·mean|Q| instead of η / mean|Q|",
    ),
    M(
        "alpha_mask_ignored",
        "masked_mean(q.detach().abs(), mask)",
        "q.detach().abs().mean()",
        "q_alpha's masked mean sums padded entries too",
    ),
    M(
        "alpha_no_mask_in_step",
        'alpha = q_alpha(self.cfg.eta, q[0], b["mask"])',
        'alpha = q_alpha(self.cfg.eta, q[0], torch.ones_like(b["mask"]))',
        "the training step computes α without the mask: padded positions count in mean|Q|",
    ),
    M(
        "alpha_from_policy_actions",
        'alpha = q_alpha(self.cfg.eta, q[0], b["mask"])\n'
        "            with self.autocast:\n"
        '                q_pi = self.critic(b["states"], pred, heads=1)[0].float()',
        "with self.autocast:\n"
        '                q_pi = self.critic(b["states"], pred, heads=1)[0].float()\n'
        '            alpha = q_alpha(self.cfg.eta, q_pi, b["mask"])',
        "α's E|Q| taken at the policy's actions (QT's code) instead of the data's, as this file says",
    ),
    M(
        "select_with_online_critic",
        "select_actions(actor, agent.critic_target, ctx,",
        "select_actions(actor, agent.critic, ctx,",
        "inference scores the candidates with the online critics instead of the target critics",
    ),
    M(
        "candidate_noise_squared",
        "cand[:, T:, -1] += noise * noise_std",
        "cand[:, T:, -1] += noise * noise_std**2",
        "the noisy candidates' R̂ noise has the variance where its standard deviation belongs",
    ),
    M(
        "window_rewards_shifted",
        "rewards=self.rewards[idx] * m,",
        "rewards=self.rewards[idx - 1] * m,",
        "a window's rewards read one row early: r_{t-1} stands where r_t belongs in Eq. (8)",
    ),
    M(
        "critic_update_reports_its_targets",
        "return loss, q.detach()",
        "return loss, q_hat.expand_as(q).detach()",
        "the critic's step hands the actor its targets Q̂ as the data's Q, so α and q_mean read Q̂",
    ),
    M(
        "critic_first_layer_relu",
        "layers = [nn.Linear(in_dim, hidden), nn.Mish()]",
        "layers = [nn.Linear(in_dim, hidden), nn.ReLU()]",
        "the critic's first hidden layer uses ReLU, not QT's Mish",
    ),
    M(
        "checkpoint_without_schedulers",
        'keys = self.NETS + ("actor_opt", "critic_opt", "actor_sched", "critic_sched")',
        'keys = self.NETS + ("actor_opt", "critic_opt")',
        "the checkpoint leaves out the LR schedulers: a resumed run restarts its cosine at step 0",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_step_count_lost",
        'self.step_count = sd.get("step_count", self.step_count)',
        "self.step_count = self.step_count",
        "a resumed agent counts its steps from 0: π_θ''s EMA schedule starts again",
        tests="scripts/test_durable.py",
    ),
    M(
        "checkpoint_without_target_policy",
        'NETS = ("actor", "critic", "actor_target", "critic_target")',
        'NETS = ("actor", "critic", "critic_target")',
        "the checkpoint leaves out π_θ': a resumed run's target policy is the initial actor",
        tests="scripts/test_durable.py",
    ),
    M(
        "checkpoint_without_device",
        "            device=self.device.type,\n",
        "",
        "the checkpoint does not say which device type trained it: a resume on another type fails "
        "late or goes on inexactly",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_on_another_device_type",
        "if trained_on != run.device.type:",
        "if False:",
        "a run is resumed on another device type: its random streams cannot continue there",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_may_change_the_seed",
        'RESUMABLE |= {"download"}',
        'RESUMABLE |= {"download", "seed"}',
        "--resume takes another --seed: the resumed run is no longer the one it continues",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_drops_a_field_the_run_lacked",
        "if f.name not in saved and f.name not in RESUMABLE and given != f.default:",
        "if False:",
        "--holdout given on resuming a run plain qdc.py wrote is silently dropped",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "eval_only_seed_ignored",
        'seed = given.pop("seed", None)',
        'seed = given.pop("seed", None) and None',
        "--eval-only --seed S evaluates from the run's own start states, not S's",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "eval_only_beside_resume",
        "if path and resume:",
        "if False:",
        "--eval-only with --resume silently evaluates and ignores the resume",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "stop_between_rows_not_carried",
        'if pending.get("carry"):',
        "if False:",
        "a run stopped between rows writes an off-schedule row when resumed: its log is not the "
        "uninterrupted run's",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "alpha_with_gradient",
        "masked_mean(q.detach().abs()",
        "masked_mean(q.abs()",
        "α is not detached: gradient flows through the normalization",
    ),
    M(
        "actor_q_target_critic",
        'q_pi = self.critic(b["states"], pred, heads=1)[0].float()',
        'q_pi = self.critic_target(b["states"], pred, heads=1)[0].float()',
        "the actor's Q term uses the target critic Q_φ1' instead of the online critic",
    ),
    M(
        "actor_q_from_q2",
        "pred, heads=1)[0].float()",
        "pred)[1].float()",
        "the actor's Q term uses Q_φ2 instead of Q_φ1",
    ),
    M(
        "twinq_heads_share_q1",
        "self.q2 = q_mlp(state_dim + act_dim, hidden)",
        "self.q2 = self.q1",
        "both critic heads are one network",
    ),
    M(
        "twinq_heads_swapped",
        "for q in (self.q1, self.q2)[:heads]",
        "for q in (self.q2, self.q1)[:heads]",
        "Q1 and Q2 swapped: the actor's Q term and heads=1 read Q2",
    ),
    M(
        "actor_q_sign",
        "l_q = -alpha *",
        "l_q = alpha *",
        "the actor minimizes Q instead of maximizing it",
    ),
    M(
        "actor_q_no_mask",
        'l_q = -alpha * masked_mean(q_pi, batch["mask"])',
        "l_q = -alpha * q_pi.mean()",
        "the actor's Q term sums padded steps too",
    ),
    M(
        "bc_term_detached",
        "actor_loss(pred.float(), b, q_pi, alpha)",
        "actor_loss(pred.float().detach(), b, q_pi, alpha)",
        "the behaviour-cloning term carries no gradient: the actor learns from Q alone",
    ),
    # ---- optimization -------------------------------------------------------------------------
    M(
        "no_zero_grad",
        "opt.zero_grad(set_to_none=True)",
        "pass",
        "zero_grad missing: gradients accumulate over steps (actor and critic)",
    ),
    M(
        "no_grad_clip",
        "nn.utils.clip_grad_norm_(module.parameters(), self.cfg.grad_clip)",
        "pass",
        "gradient-norm clipping never applied (actor and critic)",
    ),
    M(
        "actor_sched_not_stepped",
        "self.actor_sched.step()",
        "pass",
        "the actor's LR schedule is never stepped",
    ),
    M(
        "critic_sched_not_stepped",
        "self.critic_sched.step()",
        "pass",
        "the critic's LR schedule is never stepped",
    ),
    M(
        "lr_period_from_steps",
        "T = cfg.lr_period\n",
        "T = max(1, cfg.steps)\n",
        "cosine period taken from --steps instead of the per-dataset table (extending a run "
        "changes its LR)",
    ),
    M(
        "eta_zero_means_table",
        "if getattr(cfg, k) is not None}",
        "if getattr(cfg, k)}",
        "resolve() takes a 0 for 'not given': --eta 0 (pure behaviour cloning) and --grad-clip 0 "
        "are replaced by the table's values",
    ),
    # ---- §3.3 inference ---------------------------------------------------------------------
    M(
        "select_argmin",
        "best = q.argmax(1)",
        "best = q.argmin(1)",
        "inference keeps the candidate the critic values least",
    ),
    M(
        "select_max_q",
        "pred.float()).min(0)",
        "pred.float()).max(0)",
        "inference scores candidates with max(Q1', Q2') instead of min",
    ),
    M(
        "select_first_candidate",
        "return pred[torch.arange(E, device=dev), best], best, q",
        "return pred[torch.arange(E, device=dev), 0], best, q",
        "inference returns candidate 0's action whatever the scores",
    ),
    M(
        "select_scores_oldest_state",
        's_t = ctx["states"][:, None, -1].expand(E, C, -1)',
        's_t = ctx["states"][:, None, -k].expand(E, C, -1)',
        "candidates scored at the oldest state of the context instead of s_t",
    ),
    M(
        "select_crop_one_short",
        "k = min(k, actor.context_needed)",
        "k = min(k, actor.context_needed - 1)",
        "inference crops the history one step shorter than the receptive field",
    ),
    # ---- §3.3 inference: each base history once, R̂_t and s_t per candidate (candidate_actions)
    M(
        "shared_conv_tail_short",
        "tail = min(3 * math.ceil((self.window - 1) / 3), Tp)",
        "tail = min(self.window - 1, Tp)",
        "the conv mixer's window over the shared prefix is cut to L-1 tokens: when L-1 is not a "
        "whole number of steps the window starts on an s or a token, and each filter meets the "
        "wrong token type",
    ),
    M(
        "shared_conv_tail_one_step",
        "tail = min(3 * math.ceil((self.window - 1) / 3), Tp)",
        "tail = min(3, Tp)",
        "the candidates' tokens see one step of the shared prefix, fewer than the L-1 tokens "
        "before them that the mixer reads for L > 4",
    ),
    M(
        "shared_conv_last_all",
        "m.reshape(G * C, tail + n, 1), last=n)",
        "m.reshape(G * C, tail + n, 1))[:, :n]",
        "the candidates' conv outputs are read at the window's first positions, not its last",
    ),
    M(
        "conv_last_types_from_zero",
        "types = torch.arange(start, T, device=x.device) % 3",
        "types = torch.arange(T - start, device=x.device) % 3",
        "the conv mixer's `last` outputs count token types from 0, not from their position",
    ),
    M(
        "shared_attention_sees_other_candidates",
        "own = torch.kron(torch.eye(C, device=dev), torch.ones(n, n, device=dev).tril()).bool()",
        "own = torch.ones(C * n, C * n, device=dev).tril().bool()",
        "a candidate's tokens attend to the earlier candidates' tokens of its group, as if they "
        "were its own history",
    ),
    M(
        "shared_attention_prefix_unmasked",
        "mask = torch.cat([m_p, m_s.reshape(G, C * n, 1)], 1)",
        "mask = torch.cat([torch.ones_like(m_p), m_s.reshape(G, C * n, 1)], 1)",
        "the candidates attend to the shared prefix's padding tokens",
    ),
    M(
        "shared_suffix_mask_from_prefix",
        "m_s = token_mask[:, None, -3:-1].expand(G, C, 2, 1)",
        "m_s = token_mask[:, None, :2].expand(G, C, 2, 1)",
        "the candidates' R̂_t and s_t take the mask of the history's first step (padding on a "
        "short episode) instead of their own",
    ),
    M(
        "shared_reads_rtg_token",
        "return torch.tanh(self.head(self.ln_f(x_s[:, :, 1])))",
        "return torch.tanh(self.head(self.ln_f(x_s[:, :, 0])))",
        "the candidates' action is read at R̂_t, not at s_t",
    ),
    M(
        "shared_block_no_prefix_update",
        "        x_p = x_p + self.mixer(h_p, m_p)\n        return x_p + self.mlp",
        "        return x_p + self.mlp",
        "the shared prefix skips the block's mixer on its way to the next block",
    ),
    M(
        "shared_candidates_mapped_back_wrong",
        "pred = pred[:, c % T, c // T]  # [E, C, a]",
        "pred = pred.reshape(E, T * n, -1)[:, c]  # [E, C, a]",
        "the candidates' actions are read back base-major, so candidate c gets another's action",
    ),
    M(
        "shared_bases_ignored",
        "act, best, _ = select_actions(actor, agent.critic_target, ctx, cand[live], bases=T)",
        "act, best, _ = select_actions(actor, agent.critic_target, ctx, cand[live], bases=1)",
        "inference treats every candidate as one history's, so with two targets the second "
        "target's candidates run under the first's R̂ history",
    ),
    M(
        "candidate_noise_whole_history",
        "cand[:, T:, -1] += noise * noise_std",
        "cand[:, T:] += (noise * noise_std)[..., None]",
        "noise added to the noisy candidates' whole R̂ history, not only the current R̂",
    ),
    M(
        "candidate_critic_row_added",
        "cand[:, -1, -1] = q_estimate",
        "cand[:, -1, -1] += q_estimate",
        "the critic's estimate is added to a noisy R̂ instead of replacing it",
    ),
    M(
        "eval_rtg_added",
        'rtg = hist["rtg"][:, -1] - r[:, None] / cfg.rtg_scale',
        'rtg = hist["rtg"][:, -1] + r[:, None] / cfg.rtg_scale',
        "inference R̂ increased by r/scale after a step instead of decreased (inference_step)",
    ),
    M(
        "eval_rtg_unscaled",
        'rtg = hist["rtg"][:, -1] - r[:, None] / cfg.rtg_scale',
        'rtg = hist["rtg"][:, -1] - r[:, None]',
        "inference R̂ drops by the unscaled reward r, not r / scale (inference_step)",
    ),
    M(
        "eval_target_unscaled",
        "(torch.tensor(cfg.targets, device=dev) / cfg.rtg_scale)",
        "(torch.tensor(cfg.targets, device=dev))",
        "inference starts from the unscaled target return",
    ),
    M(
        "eval_no_state_norm",
        "(torch.as_tensor(obs, device=dev) - mean) / std",
        "torch.as_tensor(obs, device=dev)",
        "evaluation skips state normalization",
    ),
    M(
        "eval_online_actor",
        'actor = agent.actor if cfg.eval_actor == "online" else agent.actor_target',
        "actor = agent.actor",
        "evaluation acts with the online actor by default instead of π_θ'",
    ),
    M(
        "eval_no_action_history",
        'hist["actions"][live, -1] = act.float()',
        "pass",
        "the actions taken are never written into the history (the actor sees zeros)",
    ),
    M(
        "eval_timesteps_zero",
        "torch.full((E,), t, device=dev)",
        "torch.full((E,), 0, device=dev)",
        "evaluation feeds timestep 0 at every step",
    ),
    M(
        "eval_history_reversed",
        "torch.cat([x[:, 1:], new[:, None]], 1)",
        "torch.cat([new[:, None], x[:, :-1]], 1)",
        "evaluation history shifted the wrong way: the newest step lands first",
    ),
    M(
        "eval_q_est_keeps_reward",
        "return rtg, (q_sa - r) / cfg.rtg_scale, best, critic_row",
        "return rtg, q_sa / cfg.rtg_scale, best, critic_row",
        "the critic-derived candidate forgets to subtract the reward just received "
        "(inference_step)",
    ),
    M(
        "eval_se_population_std",
        "x.std(ddof=1)",
        "x.std()",
        "standard error from the population std (ddof 0) instead of the sample std",
    ),
    M(
        "eval_score_ignores_ref_min",
        "100 * (returns - source.ref_min) / (source.ref_max - source.ref_min)",
        "100 * returns / source.ref_max",
        "normalized score ignores REF_MIN (right only when REF_MIN = 0)",
    ),
    # ---- the run (qdc.py §4), caught by test_run.py unless said -----------------------------
    M(
        "build_rtg_unscaled",
        "ds.rtg = ds.rtg / cfg.rtg_scale",
        "ds.rtg = ds.rtg",
        "build() does not divide the training R̂ by the scale (inference still does)",
    ),
    M(
        "resume_sample_rng_lost",
        'self.gen.set_state(ckpt["rng"]["sample"])',
        "pass",
        "a resumed run does not restore the window sampler's RNG",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_torch_rng_lost",
        'torch.set_rng_state(ckpt["rng"]["torch"])',
        "pass",
        "a resumed run does not restore torch's RNG (dropout draws differ)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_steps_can_shorten",
        'if cfg.steps < ckpt["step"]:',
        "if False:",
        "--resume with a smaller --steps is accepted",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "second_signal_ignored",
        "        if stop:\n            raise KeyboardInterrupt",
        "        if False:\n            raise KeyboardInterrupt",
        "a second Ctrl-C does not abort: a stuck step can only be killed",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "signal_handlers_kept",
        "            signal.signal(sig, handler)",
        "            pass",
        "the loop's signal handlers stay installed after it returns",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_config_unchecked",
        "    if diff:\n",
        "    if False:\n",
        "a run trained with another config is resumed (check_resumable)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "run_folder_overwritten",
        "if os.path.isdir(path) and os.listdir(path):",
        "if False:",
        "a --run-name that already holds a run is reused (qdc.new_run_dir)",
        tests="test_run.py",
    ),
    M(
        "default_names_collide",
        "            os.makedirs(path)\n",
        "            os.makedirs(path, exist_ok=True)\n",
        "two runs started in the same second share a folder (durable.new_run_dir)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "eval_env_size_unchecked",
        "        if cfg.eval_episodes > 0:\n            data.check_env(",
        "        if False:\n            data.check_env(",
        "the eval env is not built and sized against the data before training (Run.__init__; the "
        "check itself, data.check_env, lives in data/__init__.py)",
        tests="test_run.py",
    ),
    M(
        "option_check_skipped",
        "    check_config(cfg)\n",
        "    pass\n",
        "options are not checked before the run starts",
        tests="test_run.py",
    ),
    M(
        "rule_positive_allows_zero",
        "if getattr(cfg, k) < 1:",
        "if getattr(cfg, k) < 0:",
        "--steps 0 and the like pass the option check",
        tests="test_run.py",
    ),
    M(
        "rule_nonnegative_strict",
        "if getattr(cfg, k) is not None and getattr(cfg, k) < 0:",
        "if getattr(cfg, k) is not None and getattr(cfg, k) <= 0:",
        "the option check refuses 0 where 0 is meant (--eta 0, --eval-episodes 0)",
        tests="test_run.py",
    ),
    M(
        "atomic_write_keeps_dead_copies",
        '    remove_stale_tmp(path)\n    tmp = f"{path}.tmp-{os.getpid()}"\n    try:\n        with open(tmp, "wb")',
        '    tmp = f"{path}.tmp-{os.getpid()}"\n    try:\n        with open(tmp, "wb")',
        "write_atomic leaves the temporary copies of killed writers beside checkpoints and logs",
        file="data/_io.py",
        tests="data/test_sources.py",
    ),
    M(
        "rule_positive_allows_zero_lr",
        "if getattr(cfg, k) is not None and getattr(cfg, k) <= 0:",
        "if getattr(cfg, k) is not None and getattr(cfg, k) < 0:",
        "--lr 0 passes the option check: a run that never learns",
        tests="test_run.py",
    ),
    M(
        "rule_dropout_allows_one",
        'inside = 0 < x <= 1 if interval == "(0, 1]" else 0 <= x < 1',
        'inside = 0 < x <= 1 if interval == "(0, 1]" else 0 <= x <= 1',
        "--dropout 1 passes the option check: every activation dropped",
        tests="test_run.py",
    ),
    M(
        "official_file_settings_dropped",
        'if source.origin == "file":',
        "if True:",
        "an officially named D4RL file given with --dataset loses its reference scores and settings "
        "(data.open_source, moved from run_io.py to data/__init__.py)",
        "data/__init__.py",
        "test_run.py",
    ),
    M(
        "log_rows_after_ckpt_kept",
        "self.write_log(self.start)\n",
        "self.write_log(10**9)\n",
        "a resumed run keeps log rows written after its checkpoint (reopen)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "eval_only_inference_ignored",
        'cfg = dataclasses.replace(config_from(ckpt["config"], qdc.Config), **inference)',
        'cfg = config_from(ckpt["config"], qdc.Config)',
        "--eval-only ignores the inference options it was given (load_agent)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "eval_only_seed_not_replayed",
        "seed = qdc.eval_seed(agent.cfg.seed)",
        'seed = qdc.eval_seed(ckpt["step"])',
        "--eval-only's default start states are not the run's own: the step taken for the seed",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    # ---- scripts/durable.py: pending rows, timed checkpoints, the previous checkpoint format ---
    M(
        "pending_row_kept_twice",
        "self.write_log(self.start - 1)",
        "self.write_log(self.start)",
        "a run killed after its evaluation's row, before the checkpoint after it, writes that row twice",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "pending_not_saved",
        "        self.pending = dict(sums=sums, n_sum=self.n_sum, seconds=seconds, **kind)\n",
        "        self.unused = dict(sums=sums, n_sum=self.n_sum, seconds=seconds, **kind)\n",
        "the checkpoint before an evaluation forgets its row: a run that dies in that evaluation skips it",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "resume_build_unchecked",
        "        if build and build != run.source.build:\n",
        "        if False:\n",
        "a run resumes on another build of its data, and its log joins two datasets' curves",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "pending_kept",
        "        finally:\n            self.pending = None\n",
        "        finally:\n            pass\n",
        "every later checkpoint keeps the pre-evaluation row: a resume from one writes that row again",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "pending_ignored",
        "        if not pending:\n",
        "        if True:\n",
        "a run that died during an evaluation resumes past it: that step's evaluation and row are "
        "lost",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "pending_eval_skipped",
        "self.evaluate(self.start, pending=False) if evaluates else None",
        "None",
        "the pending row is written without its evaluation",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "pending_sums_dropped",
        "sums = {k: float(v) for k, v in self.sums.items()}",
        "sums = {}",
        "the pending row is written without its losses",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "pending_seconds_zero",
        "seconds = time.time() - self.t_row\n",
        "seconds = 0.0\n",
        "the pending row's steps/s is 1e9 times its step count",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "ckpt_timer_in_seconds",
        "time.time() - self.t_ckpt >= 60 * self.minutes",
        "time.time() - self.t_ckpt >= self.minutes",
        "--checkpoint-minutes read as seconds: a checkpoint at nearly every logged step",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "ckpt_timer_not_reset",
        "        super().checkpoint(step)\n        self.t_ckpt = time.time()",
        "        super().checkpoint(step)\n        pass",
        "after the first timed checkpoint, one at every logged step",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "ckpt_timer_off_ignored",
        "if self.minutes > 0 and",
        "if self.minutes >= 0 and",
        "--checkpoint-minutes 0 does not turn the timer off",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "ckpt_timer_strict",
        "time.time() - self.t_ckpt >= 60",
        "time.time() - self.t_ckpt > 60",
        "the timer waits a logged step longer than its period",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    # ---- scripts/qt_code.py: QT code's ways of training, each off by default ------------------
    M(
        "qt_code_all_is_nothing",
        'return set(QT_CODE) if "all" in given else given',
        "return given",
        "--qt-code all switches nothing on",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_qnorm_ignored",
        'if self.cfg.eta > 0 and "q-norm" in self.qt:',
        "if False:",
        "--qt-code q-norm trains with Eq. (10)'s form all the same",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_qnorm_same_head",
        'qdc.q_alpha(self.cfg.eta, q_both[1 - j], b["mask"]), q_both[j]',
        'qdc.q_alpha(self.cfg.eta, q_both[j], b["mask"]), q_both[j]',
        "QT's Q term normalized by its own head's |Q(s, π)| instead of the other head's",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_qnorm_fixed_head",
        "j = int(torch.randint(2, ()))",
        "j = 0",
        "QT's Q term always from Q1 (QT draws the head at random)",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_state_loss_current_state",
        "(s_pred[:, :-1] - states[:, 1:])",
        "(s_pred[:, :-1] - states[:, :-1])",
        "the state head is trained toward s_i, which its token already holds, not s_{i+1}",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_state_loss_last_step",
        "mask[:, :-1])\n",
        "mask[:, 1:])\n",
        "the next-state loss counts a padded step and leaves out a real one",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_state_loss_not_added",
        'loss = loss + next_state_loss(s_pred.float(), b["states"], b["mask"])',
        "loss = loss",
        "--qt-code state-loss builds the head but never trains it",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_state_head_on_state_token",
        "self.predict_state(h[:, 2::3])",
        "self.predict_state(h[:, 1::3])",
        "s_{i+1} predicted from the s_i token (QT: from the a_i token, which has seen a_i)",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_state_path_actions_from_rtg_tokens",
        "torch.tanh(self.head(h[:, 1::3]))",
        "torch.tanh(self.head(h[:, 0::3]))",
        "with the state head on, the actions are read from the R̂ tokens",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_init_skipped",
        "        if gpt2:",
        "        if False:",
        "--qt-code init keeps PyTorch's init",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_init_bias_kept",
        "nn.init.zeros_(m.bias)",
        "pass",
        "GPT-2 init leaves the biases as PyTorch drew them",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_adam_l2_ignored",
        'if "adam-l2" in self.qt:',
        "if False:",
        "--qt-code adam-l2 keeps AdamW",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_target_synced",
        '"target-policy" in self.qt and self.step_count < self.cfg.ema_start\n        ):',
        "False\n        ):",
        "--qt-code target-policy still copies the actor into π_θ' before ema_start",
        file="scripts/qt_code.py",
        tests="scripts/test_qt_code.py",
    ),
    M(
        "qt_target_dropout_off",
        'self.actor_target.train("target-policy" in self.qt)',
        "self.actor_target.train(False)",
        "--qt-code target-policy leaves π_θ's dropout off in the critic's target",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "qt_target_left_training",
        "            self.actor_target.eval()",
        "            pass",
        "π_θ' is left with dropout on after a target, so evaluation acts with dropout",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    M(
        "eval_actor_ignored",
        'actor = agent.actor if cfg.eval_actor == "online" else agent.actor_target',
        "actor = agent.actor_target",
        "--eval-actor online still acts with π_θ'",
    ),
    M(
        "eval_online_with_dropout",
        "was_training = actor.training\n    actor.eval()\n",
        "was_training = actor.training\n",
        "the online actor acts with its dropout on",
    ),
    M(
        "eval_online_left_in_eval",
        "    actor.train(was_training)",
        "    pass",
        "after an evaluation with it, the online actor trains on with its dropout off",
    ),
    # ---- new in qdc.py: DC's own recipe (--method dc), resolve(), eval seeds, rollout/score ----
    M("dc_lr", '"lr": 1e-4,', '"lr": 3e-4,', "--method dc trains at QT's lr 3e-4, not DC's 1e-4"),
    M(
        "dc_warmup_steps",
        '"warmup_steps": 10_000,',
        '"warmup_steps": 1_000,',
        "--method dc warms up over 1k steps, not DC's 10k",
    ),
    M(
        "dc_clip_from_table",
        '        "grad_clip": 0.25,\n',
        "",
        "--method dc clips at the table's norm (e.g. 9), not DC's 0.25",
    ),
    M(
        "dc_init_torch",
        '"init": "dc",',
        '"init": "torch",',
        "--method dc keeps PyTorch's init, not DC's",
    ),
    M(
        "dc_eval_actor_target",
        '"eval_actor": "online",',
        '"eval_actor": "target",',
        "--method dc acts with π_θ' (an EMA DC never has), not with its online model",
    ),
    M(
        "warmup_factor_t",
        "return min((step + 1) / cfg.warmup_steps, 1.0)",
        "return min(step / cfg.warmup_steps, 1.0)",
        "the warmup's first step trains at LR 0 (DC's LambdaLR: (t+1)/W)",
    ),
    M(
        "dc_init_bound",
        "bound = 1 / math.sqrt(window)",
        "bound = 1 / math.sqrt(3 * window)",
        "DC init's mixer bound counts the three filters' taps as the fan-in (Conv1d's is L for a depthwise filter)",
    ),
    M(
        "dc_init_mixer_bias_zero",
        "nn.init.uniform_(m.bias, -bound, bound)",
        "nn.init.zeros_(m.bias)",
        "DC init leaves the mixer's biases at 0 (Conv1d draws them U(±1/√L))",
    ),
    M(
        "resolve_targets_not_truncated",
        "targets = targets[:1]",
        "targets = targets",
        "without the critic, every target return is a candidate though nothing can choose among "
        "them",
    ),
    M(
        "resolve_given_targets_ignored",
        "(cfg.targets or family.targets)",
        "(family.targets)",
        "--targets is replaced by the table's target returns",
    ),
    M(
        "eval_seed_ignores_seed",
        "return 10_000 + 1_000 * seed",
        "return 10_000",
        "every training seed evaluates from the same start states",
    ),
    M(
        "eval_seed_from_step",
        "eval_seed(self.cfg.seed))\n",
        "eval_seed(self.cfg.seed) + step)\n",
        "each evaluation of a run starts from other states (grids A and B's rule): --eval-only no "
        "longer replays it",
        tests="scripts/test_durable.py",
    ),
    M(
        "score_se_over_n",
        "x.std(ddof=1) / math.sqrt(len(x))",
        "x.std(ddof=1) / len(x)",
        "standard error divides the std by n instead of √n",
    ),
    M(
        "score_steps_to_goal_counts_failures",
        'res["steps_to_goal"] = float(hits.mean()) if len(hits) else None',
        'res["steps_to_goal"] = float(reached.mean()) if len(hits) else None',
        "steps to the goal averaged over all episodes, the failures' -1 included",
    ),
    M(
        "score_success_without_success_info",
        "reached = reached if success_seen else None",
        "reached = reached",
        "an env that reports no success (locomotion) gets a success rate of 0 in every row",
    ),
    M(
        "log_row_sums_not_means",
        "        return {k: float(v) / self.n_sum for k, v in self.sums.items()}\n",
        "        return {k: float(v) for k, v in self.sums.items()}\n",
        "log.csv's losses are sums over the steps since the last row, not their means",
        tests="test_run.py",
    ),
    M(
        "progress_line_shows_no_losses",
        "for k in self.SHOWN if k in losses)",
        "for k in () if k in losses)",
        "the progress line drops the losses it shows (bc, q, critic)",
        tests="test_run.py",
    ),
    M(
        "checkpoint_step_zero",
        "            step=step,\n            agent=self.agent.state_dict(),",
        "            step=0,\n            agent=self.agent.state_dict(),",
        "every checkpoint says step 0: a resume starts the run again",
        tests="scripts/test_durable.py",
    ),
    M(
        "step0_checkpoint_not_written",
        "        self.checkpoint(0)\n",
        "        pass\n",
        "a new run has no checkpoint before its first evaluation: one killed earlier cannot be "
        "resumed (Run.begin)",
        tests="scripts/test_durable.py",
    ),
    M(
        "resume_keeps_rows_after_checkpoint",
        'r for r in csv.DictReader(log.read_text().splitlines()) if int(r["step"]) <= last\n',
        "r for r in csv.DictReader(log.read_text().splitlines())\n",
        "a resumed run keeps the rows logged after its checkpoint: its log holds them twice "
        "(write_log)",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "pending_row_made_again",
        "self.checkpoint(self.start)  # the row is written",
        "pass  #",
        "after writing a pending row, no checkpoint says so: a run killed again before its next "
        "checkpoint makes that evaluation a second time",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "upgrade_targets_not_folded",
        'c.update(rtg_scale=s["rtg_scale"], targets=tuple(s["targets"]))',
        'c.update(rtg_scale=s["rtg_scale"])',
        "an old checkpoint's target returns are not folded into its config: it resumes and "
        "evaluates with the table's, not with the --targets it was trained with",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "upgrade_dc_not_renamed",
        'if "lr_schedule" not in c and c["method"] == "dc":',
        "if False:",
        "an old 'dc' checkpoint (today's bc) resumes labelled dc, DC's own recipe",
        "scripts/durable.py",
        "scripts/test_durable.py",
    ),
    M(
        "qt_adam_l2_lr_not_scheduled",
        "            self.actor_sched = torch.optim.lr_scheduler.LambdaLR(self.actor_opt, factor)",
        "            self.unused_sched = torch.optim.lr_scheduler.LambdaLR(self.actor_opt, factor)",
        "with adam-l2 the LR schedule keeps stepping the discarded AdamW: Adam trains at a constant LR",
        "scripts/qt_code.py",
        "scripts/test_qt_code.py",
    ),
    # ---- new with the rewrite (issue 38): inference_step, the time left, append_line, durable.py ----
    M(
        "critic_row_at_first_step",
        "and cfg.critic_rtg and t > 0 and",
        "and cfg.critic_rtg and t >= 0 and",
        "inference_step offers the critic's row at t = 0, before any reward (rollout passes no "
        "estimate then, so only a direct call shows it)",
    ),
    M(
        "eval_q_est_previous_state",
        'q_sa = agent.critic_target(hist["states"][:, -1], hist["actions"][:, -1])',
        'q_sa = agent.critic_target(hist["states"][:, -2], hist["actions"][:, -1])',
        "the critic's estimate of the return to come reads Q'(s_{t-1}, a_t) instead of Q'(s_t, "
        "a_t)",
    ),
    M(
        "time_left_ignores_resume_start",
        "/ (step - self.start) *",
        "/ step *",
        "a resumed run's time left counts the steps before its start as made at its pace",
        tests="test_run.py",
    ),
    M(
        "time_left_at_the_resume_step",
        "if step > self.start:",
        "if step >= self.start:",
        "the row at the step a run resumed from divides by its zero steps made since",
        tests="test_run.py",
    ),
    M(
        "time_left_counts_all_steps",
        "* (self.cfg.steps - step)",
        "* self.cfg.steps",
        "the time left is that of all the run's steps, not of those still to make",
        tests="test_run.py",
    ),
    M(
        "append_not_cut_back",
        "os.ftruncate(fd, size)",
        "pass",
        "a log row that a full disk cut short stays in the file: the next row continues it",
        file="data/_io.py",
        tests="test_run.py",
    ),
    M(
        "stop_checked_after_the_step",
        "        if self.stop:\n            step = self.agent.step_count\n            if self.n_sum:\n                self.checkpoint_pending(step, carry=True)\n            else:\n                self.checkpoint(step)\n            raise Stopped(step)\n        super().step()\n",
        "        super().step()\n        if self.stop:\n            step = self.agent.step_count\n            if self.n_sum:\n                self.checkpoint_pending(step, carry=True)\n            else:\n                self.checkpoint(step)\n            raise Stopped(step)\n",
        "a stop asked during a step is acted on before that step's row, evaluation and "
        "checkpoint: an evaluation step stops without its evaluation",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    M(
        "default_name_no_suffix",
        '[stem] + [f"{stem}-{i}" for i in range(2, 1000)]',
        "[stem]",
        "a second run started in the same second finds no folder: no NAME-2, -3, ... is tried",
        file="scripts/durable.py",
        tests="scripts/test_durable.py",
    ),
    # ---- the experiment driver (scripts/experiments.py), caught by scripts/test_experiments.py ----
    M(
        "committed_runs_dropped",
        "    out += kept\n",
        "    pass\n",
        "collect on a new machine drops the committed rows of runs whose folders are gone",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "committed_runs_rerun",
        '        if reached >= r["steps"]:',
        "        if False:",
        "a run finished on a machine that is gone is run again from step 0",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "committed_rows_win",
        'if o["step"] > max(mine, default=-1)]',
        "]",
        "a run's committed rows are kept beside its own fresher log",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "rerun_keeps_rows_it_did_not_reproduce",
        'if all(abs(mine[o["step"]] - o["score"]) < 1e-3 for o in rows if o["step"] in mine):',
        "if True:",
        "a rerun that scores differently still keeps the committed rows past its reach",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "rerun_drops_rows_past_its_reach",
        'kept += [o for o in rows if o["step"] > max(mine, default=-1)]',
        "kept += [o for o in rows if not mine]",
        "a rerun that reproduces its committed scores drops the rows it has not reached yet",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "committed_short_run_done",
        '        if reached >= r["steps"]:',
        "        if reached > 0:",
        "a run whose committed rows stop short of its last step counts as done",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "final_seed_shared",
        "return FINAL_SEED * (seed + 1) + episode",
        "return FINAL_SEED + episode",
        "the re-evaluations of all seeds share their start states",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "tie_holds_when_no_difference_is_found",
        'return "not rejected at this budget (the test finds no difference)"',
        'return "holds"',
        "a claim of a tie reads 'holds' where the test only failed to find a difference",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "verdict_ignores_the_sign",
        'return "holds" if d > 0 else "goes the other way"',
        'return "holds"',
        "a significant difference against the claim reads as the claim holding",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "welch_pooled_variance",
        "stats.ttest_ind(a, b, equal_var=False)",
        "stats.ttest_ind(a, b, equal_var=True)",
        "Student's pooled-variance t-test in place of Welch's",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "k_stability_read_as_a_finding",
        'verdict = f"holds for {varies} (its scores depend on K); for {stable} no effect of K found"',
        'verdict = "holds"',
        "Fig. 2's row reads 'holds' where only QT's half is a finding",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "k_row_hides_uneven_seeds",
        'seeds = f"{fewest}" if fewest == most else f"{fewest} to {most}"',
        'seeds = f"{fewest}"',
        "Fig. 2's row gives the fewest seeds at any K as every K's count",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "verdict_while_running",
        '        if step < planned:\n            verdict = f"running',
        '        if False:\n            verdict = f"running',
        "a grid still running gets a verdict from its early steps",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "trend_whole_curve",
        "for s, v in points if s >= steps / 2]",
        "for s, v in points if s >= 0]",
        "the still-rising rule fits the early climb as well, so every line that learned at all is extended",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_before_its_line_ends",
        'if any(state(root, grid, o)[0] != "done" for o in line):',
        "if False:",
        "an extension is decided (and started) before all the seeds of its line have finished",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_when_level",
        "return trend(mean, steps) * (at[-1] - at[0]) / 1000 > noise",
        "return trend(mean, steps) * (at[-1] - at[0]) / 1000 >= noise",
        "a level, noiseless line is extended as if it still rose",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "rise_within_noise",
        "return trend(mean, steps) * (at[-1] - at[0]) / 1000 > noise",
        "return trend(mean, steps) * (at[-1] - at[0]) / 1000 > 0",
        "a line whose rise is smaller than its evaluations' noise is extended",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "noise_not_of_the_mean",
        "noise = sum(math.sqrt(sum(c[step][1] ** 2 for c in curves)) / n for step in at)",
        "noise = sum(math.sqrt(sum(c[step][1] ** 2 for c in curves)) for step in at)",
        "the noise of a point of the mean over seeds is taken as that of their sum",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_decided_by_one_seed",
        'rises([evals(root, grid, o) for o in line], base["steps"])',
        'rises([evals(root, grid, base)], base["steps"])',
        "the extension follows seed 0's curve, not the method's mean over seeds",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_without_checkpoint",
        'if not os.path.isfile(os.path.join(run_dir(root, grid, base), "checkpoint.pt")):',
        "if False:",
        "an extension whose run left no checkpoint here is started (from nothing to copy)",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_not_copied",
        'for name in ("log.csv", "checkpoint.pt"):',
        "for name in ():",
        "an extension resumes a folder it never filled from its run's",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_rows_doubled",
        'if row.get("eval_score") in ("", None) or inherited(r, int(row["step"])):',
        'if row.get("eval_score") in ("", None):',
        "an extension's copied rows up to 20k are collected again, as a second copy of its run's",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_hours_doubled",
        "        if inherited(r, step):\n",
        "        if False:\n",
        "an extension's copied rows count its run's core-hours a second time",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_dropped_while_waiting",
        "                waiting.append(r)\n",
        "                pass\n",
        "an extension that found its line running is dropped, not tried again when the line finishes",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "extension_waited_on_forever",
        "        while pending:\n",
        "        while pending or waiting:\n",
        "a driver whose extensions wait on runs it does not run never returns (the Ray driver's "
        "loop waits on its extensions too)",
        file="scripts/experiments.py",
        tests="scripts/test_grid.py",
    ),
    M(
        "peer_resumes_at_a_missing_evaluation",
        "return saved if needed and saved < min(needed) else 0",
        "return saved if needed and saved <= min(needed) else 0",
        "a peer run continues from a checkpoint at an evaluation whose row never reached the CSV, and never makes it",
        "scripts/peers.py",
        "scripts/test_peers.py",
    ),
    M(
        "peer_resumes_another_runs_checkpoint",
        'return state["step"] if same_run(state.get("key") or {}, key) else 0',
        'return state.get("step", 0)',
        "a peer run continues from a checkpoint of another run or length",
        "scripts/peers.py",
        "scripts/test_peers.py",
    ),
    M(
        "peer_checkpoint_of_a_file_without_build_anywhere",
        'if theirs.get("build") and theirs.get("build") == key.get("build"):',
        'if theirs.get("build") == key.get("build"):',
        "a checkpoint trained on a file that records no build counts for any file of that name,"
        " wherever it lies",
        "scripts/peers.py",
        "scripts/test_peers.py",
    ),
    M(
        "peer_checkpoint_known_by_its_path",
        'theirs = dict(theirs, data=key.get("data"))',
        "theirs = dict(theirs)",
        "a checkpoint of a rebuilt file is known by its path, so final from main refuses a run"
        " trained in a frozen copy",
        "scripts/peers.py",
        "scripts/test_peers.py",
    ),
    M(
        "eta_at_the_grids_mean_cost",
        "spp = next((cost[k] for k in cost_keys(r) if k in cost), 0.0)",
        "spp = cost.get((None, None), 0.0)",
        "the ETA prices every run at the grid's mean cost of a step, not its method's",
        "scripts/experiments.py",
        "scripts/test_experiments.py",
    ),
    M(
        "goal_stay_counts_episodes_never_arriving",
        'float(o["return"]) / (reach * (n - t))',
        'float(o["return"]) / (n - t)',
        "the share of time at the goal counts the episodes that never arrive as ones that left it",
        file="scripts/report.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "goal_row_of_an_unfinished_step",
        'if env in (None, o["env"]) and int(o["step"]) == int(o.get("steps") or o["step"])\n',
        'if env in (None, o["env"])\n',
        "the goal table reads every evaluation of a run, not its last step's",
        file="scripts/report.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "running_row_shows_early_step",
        "            step = max(\n                step,\n                min(",
        "            step = min(\n                step,\n                min(",
        "a running grid's row shows the step its newest seed reached, not the furthest both "
        "methods have",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "repeat_not_dropped",
        '        if why:\n            out = [o for o in out if o["run"] != r["name"]]',
        "        if why:\n            out = list(out)",
        "a run that does not repeat the run it was trained again for is collected all the same",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "repeat_within_a_tolerance",
        'if o["step"] in mine and mine[o["step"]] != o["score"]:',
        'if o["step"] in mine and abs(mine[o["step"]] - o["score"]) > 1e-3:',
        "a repeat is judged with collect's 1e-3 tolerance, not to the last digit",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "recorded_stream_from_a_resumed_buffer",
        'if t < n or t > BUFFER or saved.get("size") != t:',
        "if t < n or t > BUFFER:",
        "medium-replay is read from a buffer that a run resumed from committed weights began at its "
        "step t: the stream misses steps 0 to t and ends in zero rows",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "checkpoint_evaluation_halves_swapped",
        'stoch, det = out["ep_returns"][:episodes], out["ep_returns"][episodes:]',
        'det, stoch = out["ep_returns"][:episodes], out["ep_returns"][episodes:]',
        "a checkpoint's evaluation reads the mean-action episodes as the sampled ones: the medium "
        "band is judged on the wrong policy",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "deterministic_envs_first",
        "acts[n_envs - deterministic_envs :] = act(",
        "acts[:deterministic_envs] = act(",
        "the first envs act with the mean action instead of the last, so evaluation's halves swap",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_bootstraps_past_a_terminal",
        "y = r + self.gamma * (1 - d) * (q2 - alpha * logp2)",
        "y = r + self.gamma * (q2 - alpha * logp2)",
        "the behaviour SAC bootstraps past a fall (its target ignores the terminal flag)",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "replay_schedule_counts_one_env",
        "        c += len(live)",
        "        c += 1",
        "medium-replay's schedule counts lockstep steps, not the steps of all envs: with 16 envs "
        "the late checkpoints act far too little",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "medium_expert_without_its_expert",
        'parts = [("medium", seed), ("expert", seed + 1)]',
        'parts = [("medium", seed), ("medium", seed + 1)]',
        "medium-expert's second half rolls out the medium checkpoint again, not the expert",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "rebuilt_reference_score_typo",
        '"walker2d": (1.629008, 4592.3),\n}\nD4RL_SIZES',
        '"walker2d": (1.629008, 4529.3),\n}\nD4RL_SIZES',
        "a typo in the rebuilt files' reference returns: their scores are normalized with a "
        "walker2d expert that is not D4RL's",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "policy_data_act_with_the_mean",
        "acts = act(layers, obs, noise)",
        "acts = act(layers, obs)",
        "the medium, expert and medium-replay data act with the policy's mean action, not a sample "
        "(D4RL's are sampled)",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_buffer_truncation_as_terminal",
        "            term,\n        )",
        "            term or trunc,\n        )",
        "SAC's buffer marks a time-limit cut as a terminal: it stops bootstrapping there, and a recorded "
        "medium-replay turns timeouts into terminals",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "rebuilt_file_by_path_unlabelled",
        'if attrs.get("source") == "rebuilt":',
        "if False:",
        "a rebuilt file given by path (--dataset) is described as any file: its scores no longer "
        "say that the data are not D4RL's",
        file="data/__init__.py",
        tests="data/test_sources.py",
    ),
    M(
        "maze_medium_horizon",
        "        600,\n        2_000_000,",
        "        500,\n        2_000_000,",
        "maze2d-medium's episodes and eval time limit of 500 steps, not D4RL's 600",
        file="data/maze2d.py",
        tests="data/test_maze2d.py",
    ),
    M(
        "maze_large_size",
        "        4_000_000,",
        "        2_000_000,",
        "maze2d-large rebuilt at 2M steps, not D4RL's 4M",
        file="data/maze2d.py",
        tests="data/test_maze2d.py",
    ),
    M(
        "validate_skips_optional_row_keys",
        "for k in REQUIRED_KEYS[1:] + OPTIONAL_ROW_KEYS:",
        "for k in REQUIRED_KEYS[1:]:",
        "a file whose timeouts or next_observations have another length passes validation and "
        "fails later with an unclear reshape error",
        file="data/__init__.py",
        tests="data/test_sources.py",
    ),
    M(
        "locomotion_build_replaces_a_dataset",
        "        if os.path.exists(a.out):\n",
        "        if False:\n",
        "`locomotion.py build --out FILE` writes over a dataset that runs' rows may name",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "maze_build_replaces_a_dataset",
        "        if os.path.exists(out):\n",
        "        if False:\n",
        "`maze2d.py build --out FILE` writes over a dataset that runs' rows may name",
        file="data/maze2d.py",
        tests="data/test_maze2d.py",
    ),
    M(
        "build_id_ignores_timeouts",
        'BUILD_KEYS = REQUIRED_KEYS + ("timeouts",)',
        "BUILD_KEYS = REQUIRED_KEYS",
        "a dataset's build id does not change when only its timeouts do",
        file="data/__init__.py",
        tests="data/test_sources.py",
    ),
    M(
        "sac_second_run_in_seed0s_folder",
        'return env if seed == 0 else f"{env}-s{seed}"',
        "return env",
        "a SAC run at another seed writes its checkpoints and chosen.json over seed 0's, the run the "
        "datasets are built from",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_acts_with_the_checkpoints_copy",
        "snapshot = actor_layers(sac.actor.state_dict())",
        "layers = snapshot = actor_layers(sac.actor.state_dict())",
        "after each checkpoint SAC samples from a frozen copy of the actor until the next one",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_medium_without_its_confirmation",
        "if lo <= confirmed <= hi:",
        "if True:",
        "a checkpoint in the band on ten episodes becomes the medium policy although the 50 more "
        "put it outside (walker2d's 220k: 3105 on ten, 2059 over its file)",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_confirms_after_the_medium_is_chosen",
        'if ch.get("medium_step") is None and lo <= stoch <= hi and confirm is not None:',
        "if confirm is not None:",
        "every checkpoint pays for 50 more episodes, and a later one in the band replaces the medium",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_curve_rows_keyed_by_env",
        'if (row_run(r), int(r["env_steps"])) != (row["run"], row["env_steps"])',
        'if (r["env"], int(r["env_steps"])) != (row["env"], row["env_steps"])',
        "a second SAC run's curve row replaces seed 0's row at the same step",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "sac_recorded_stream_of_seed0",
        "stream = recorded_stream(os.path.basename(pdir), end, state_dir)",
        "stream = recorded_stream(env, end, state_dir)",
        "medium-replay built from a second run reads seed 0's replay buffer",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "report_counts_a_two_length_evaluation_twice",
        'rows = one_row_per_evaluation(read_csv(grid), f"results/{grid}.csv")',
        "rows = read_csv(grid)",
        "a peer run trained to 20k and to 100k under one name has its 20k evaluation counted twice in "
        "every mean over seeds",
        file="scripts/report.py",
        tests="scripts/test_calibration.py",
    ),
    M(
        "report_two_length_scores_never_compared",
        'elif seen["score"] != o["score"]:',
        "elif False:",
        "two runs of one name whose common evaluations differ (not one training) pass silently, one "
        "of them dropped",
        file="scripts/report.py",
        tests="scripts/test_calibration.py",
    ),
    M(
        "calibration_lists_builds_unmeasured_at_the_step",
        "if (m, k) == (label, step) and",
        "if m == label and",
        "the calibration table gives a build measured only at another step a 'not measured yet' row "
        "beside the build that has the step",
        file="scripts/report.py",
        tests="scripts/test_calibration.py",
    ),
    M(
        "progress_reads_lent_runs_in_their_own_grid",
        'return max((o["step"] for o in rows[r.get("lent_by", grid)].get(r["name"], [])), default=0)',
        'return max((o["step"] for o in rows[grid].get(r["name"], [])), default=0)',
        "the progress table counts grid K's qdc-K20, whose rows are grid G's, as not started",
        file="scripts/report.py",
        tests="scripts/test_figures.py",
    ),
    M(
        "progress_extension_verdict_inverted",
        '"its line rises: to run" if ex.rises(',
        '"its line rises: to run" if not ex.rises(',
        "the progress table says a rising line's extension will not run, and a flat one's will",
        file="scripts/report.py",
        tests="scripts/test_figures.py",
    ),
    M(
        "progress_lists_unstarted_runs_as_partway",
        'if 0 < reached(r) < r["steps"]:',
        'if reached(r) < r["steps"]:',
        "the progress table lists runs with no rows as partway at 0k",
        file="scripts/report.py",
        tests="scripts/test_figures.py",
    ),
    M(
        "report_drops_rows_of_one_length",
        'if seen is o or seen["steps"] == o["steps"]:',
        "if seen is o:",
        "rows of one run and step at the same length (M-alone's conditions) are dropped as repeats",
        file="scripts/report.py",
        tests="scripts/test_calibration.py",
    ),
    M(
        "peer_rows_keyed_without_length",
        'return row["run"], row.get("build") or "", steps, episodes',
        'return row["run"], row.get("build") or "", "", ""',
        "a 100k calibration run's 20k row replaces the 20k grid run's row of the same name, and the "
        "grid run looks unfinished",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "dataset_ignores_its_sac_run",
        "pdir = policy_dir or os.path.join(POLICY_DIR, DATASET_RUNS.get(name, env))",
        "pdir = policy_dir or os.path.join(POLICY_DIR, env)",
        "hopper-medium is rebuilt from seed 0's medium policy, the build that does not calibrate",
        file="data/locomotion.py",
        tests="data/test_locomotion.py",
    ),
    M(
        "peer_final_keeps_the_earlier_rules_row",
        "add_rows(final_csv, [row], FINAL_FIELDS, final_key, replaces=earlier)",
        "add_rows(final_csv, [row], FINAL_FIELDS, final_key)",
        "a final row from an earlier start-state rule that records no build stays beside the new one",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_rows_keyed_without_build",
        'return row["run"], row.get("build") or "", steps, episodes',
        'return row["run"], "", steps, episodes',
        "a run's row on a new build of its dataset replaces the old build's row of the same step",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_rows_of_another_build_count",
        'return build is None or (row.get("build") or "") in ("", build)',
        "return True",
        "a run on a new build of its dataset finds the old build's evaluations done and trains nothing",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_unrecorded_build_rows_do_not_count",
        'return build is None or (row.get("build") or "") in ("", build)',
        'return build is None or (row.get("build") or "") == build',
        "a run trained again over rows from before builds were recorded is not set against them",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_checkpoint_key_without_build",
        "return dict(run=name, data=src.path, build=src.build, library=LIBRARY, steps=steps)",
        "return dict(run=name, data=src.path, library=LIBRARY, steps=steps)",
        "a checkpoint trained on one build of a dataset resumes on another",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_final_key_without_build",
        'return row["run"], row.get("build") or "", int(row["step"]), int(row["episodes"])',
        'return row["run"], "", int(row["step"]), int(row["episodes"])',
        "a run's final row on a new build replaces the old build's",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_repeat_compares_another_length",
        'old = {int(r["step"]): r for r in rows if same_training(r, length)}',
        'old = {int(r["step"]): r for r in rows if r["run"] == run}',
        "a rerun is set against rows of the same name at another length, a different training",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_replace_drops_another_length",
        "kept = [r for r in rows if not same_training(r, length)]",
        'kept = [r for r in rows if r["run"] != run]',
        "--replace drops the rows of the same name at another length along with the run's own",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "calibration_note_ignores_builds",
        'r["dataset"] in (env, split) and r["rebuilt"]',
        'r["dataset"] == env and r["rebuilt"]',
        "a verdict on a dataset whose peers' rows name two builds loses its calibration note",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "calibration_note_takes_the_unrecorded_build",
        "split = f\"{env}@{build or '?'}\"",
        'split = f"{env}@?"',
        "a verdict on rows of a recorded build is given the calibration of the rows that record none",
        file="scripts/experiments.py",
        tests="scripts/test_experiments.py",
    ),
    M(
        "peer_run_writes_over_another_build",
        'build = theirs.get("build", key["build"])',
        'build = key["build"]',
        "a peer run on a new build of its dataset trains into the old build's checkpoint file and "
        "writes over the finished run's checkpoint, which that run's final needs",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_run_writes_over_another_length",
        "    check_no_other_length(ckpt, key)\n    if again:",
        "    if again:",
        "a peer run given other --steps trains into the same checkpoint file and writes over the "
        "finished run's checkpoint, which that run's final needs",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_other_length_by_data_path",
        'other = (theirs.get("steps"), build) != (key["steps"], key["build"])',
        "other = theirs != key",
        "a checkpoint of the same run and length, written from another checkout's data path, blocks "
        "the run instead of being trained over from step 0",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_finished_never_trained_again",
        "retrain = checkpoint_step(ckpt, key) != steps",
        "retrain = False",
        "a finished peer run whose last checkpoint went with a machine cannot be trained again for "
        "final, so its final row stays on an earlier rule's start states",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
    M(
        "peer_finished_trained_again_at_any_checkpoint",
        "retrain = checkpoint_step(ckpt, key) != steps",
        "retrain = checkpoint_step(ckpt, key) == 0",
        "a finished peer run with a checkpoint short of its last step is not trained again, and final "
        "refuses it",
        file="scripts/peers.py",
        tests="scripts/test_peers.py",
    ),
]


def count(source: str, old: str) -> int:
    return source.count(old)


def check(sources: dict, mutant: Mutant) -> str | None:
    """None when the mutant applies cleanly; else why it is stale."""
    n = count(sources[mutant.file], mutant.old)
    if n != 1:
        return f"`old` occurs {n} times in {mutant.file}"
    mutated = sources[mutant.file].replace(mutant.old, mutant.new)
    try:
        compile(mutated, mutant.file, "exec")
    except SyntaxError as e:
        return f"the mutated {mutant.file} does not compile (line {e.lineno}: {e.msg})"
    return None


def snapshot_copy(src: str, dst: str):
    """Copy a file, but link the big generated datasets instead (the tests build their own)."""
    if src.endswith(".hdf5"):
        os.symlink(os.path.abspath(src), dst)
    else:
        shutil.copy2(src, dst)


def make_snapshot(root: str):
    """Copies of the files and folders the tests read, taken once so every mutant sees the same ones."""
    snap = os.path.join(root, "snapshot")
    os.makedirs(snap)
    ignore = shutil.ignore_patterns(
        "__pycache__", "*.pyc", "cache", "train_state", "*.tmp*", ".pytest_cache"
    )
    for d in SNAPSHOT_DIRS:
        if os.path.isdir(os.path.join(REPO, d)):
            shutil.copytree(
                os.path.join(REPO, d),
                os.path.join(snap, d),
                ignore=ignore,
                copy_function=snapshot_copy,
                symlinks=True,
            )
    for f in COPIED + (CONFTEST_SRC,):
        shutil.copy2(os.path.join(REPO, f), os.path.join(snap, f))
    return snap


def make_workdir(root: str, snap: str, tag: str, sources: dict) -> str:
    """A work dir with `sources` ({relative path: text}) written in and the snapshot linked around them."""
    work = os.path.join(root, tag)
    os.makedirs(work)
    for name in COPIED:
        shutil.copy2(os.path.join(snap, name), os.path.join(work, name))
    for d in SNAPSHOT_DIRS:
        if not os.path.isdir(os.path.join(snap, d)):
            continue
        copied = COPIED_IN_DIRS.get(d)
        mutated = any(path.startswith(d + "/") for path in sources)
        if copied or mutated:
            # A real folder: scripts/test_*.py put their own folder and its parent first on sys.path,
            # so a test file linked into the snapshot (were a link resolved) would import the
            # unmutated code.
            os.makedirs(os.path.join(work, d))
            for name in os.listdir(os.path.join(snap, d)):
                if f"{d}/{name}" in sources:
                    continue
                src, dst = os.path.join(snap, d, name), os.path.join(work, d, name)
                if copied and name.endswith(copied) and os.path.isfile(src):
                    shutil.copy2(src, dst)
                else:
                    os.symlink(src, dst)
        else:
            os.symlink(os.path.join(snap, d), os.path.join(work, d))
    for path, text in sources.items():
        with open(os.path.join(work, path), "w") as f:
            f.write(text)
    with open(os.path.join(snap, CONFTEST_SRC)) as f:
        fixtures = f.read()
    with open(os.path.join(work, "conftest.py"), "w") as f:
        f.write(fixtures + CONFTEST)
    return work


_procs: set = set()
_procs_lock = threading.Lock()


def run_pytest(
    work: str, timeout: float, tests: str = "test_qdc.py", select: str = ""
) -> tuple[int | None, str, float]:
    """(exit code or None on timeout, combined output, seconds)."""
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MKL_NUM_THREADS", env["OMP_NUM_THREADS"])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.pop("PYTHONPATH", None)
    t0 = time.time()
    proc = subprocess.Popen(
        [sys.executable, *PYTEST, tests] + (["-k", select] if select else []),
        cwd=work,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    with _procs_lock:
        _procs.add(proc)
    try:
        out, _ = proc.communicate(timeout=timeout)
        rc = proc.returncode
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, _ = proc.communicate()
        rc = None
    finally:
        with _procs_lock:
            _procs.discard(proc)
    return rc, out or "", time.time() - t0


def kill_group(proc: subprocess.Popen):
    """Kill the process group this script started for one pytest run (its id is the child's pid)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


FAIL_RE = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.M)


def first_failure(rc: int | None, out: str) -> str:
    if rc is None:
        return "(timeout)"
    m = FAIL_RE.search(out)
    if m:
        return m.group(1)
    return f"(exit {rc})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description="Mutation check of the test suites against one-line bugs in the code."
    )
    p.add_argument(
        "-j", type=int, default=1, metavar="N", help="parallel pytest processes (default 1)"
    )
    p.add_argument("--only", default="", metavar="NAME[,NAME]", help="run only these mutants")
    p.add_argument(
        "--list", action="store_true", help="print the mutants and whether each applies, then exit"
    )
    p.add_argument(
        "--timeout", type=float, default=600, help="seconds per pytest run (default 600)"
    )
    p.add_argument(
        "-k",
        default="",
        metavar="EXPR",
        help="run only the tests pytest -k EXPR selects: a quick "
        "check of new mutants against the tests written for them (a survivor may still die to the rest)",
    )
    args = p.parse_args(argv)

    names = [m.name for m in MUTANTS]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        print(f"error: duplicate mutant names {dup}", file=sys.stderr)
        return 2
    chosen = MUTANTS
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in wanted if n not in names]
        if unknown:
            print(f"error: unknown mutant(s) {unknown}; see --list", file=sys.stderr)
            return 2
        chosen = [m for m in MUTANTS if m.name in wanted]

    sources = {}
    for path in sorted({TARGET} | {m.file for m in MUTANTS}):
        with open(os.path.join(REPO, path)) as f:
            sources[path] = f.read()  # read once: every mutant is made from these texts
    stale = {m.name: why for m in chosen if (why := check(sources, m)) is not None}

    if args.list:
        width = max(len(m.name) for m in chosen)
        for m in chosen:
            state = "STALE  " if m.name in stale else "applies"
            print(
                f"{state}  {m.name:<{width}}  {m.note}"
                + (f"  [{stale[m.name]}]" if m.name in stale else "")
            )
        print(f"\n{len(chosen)} mutants, {len(chosen) - len(stale)} apply, {len(stale)} stale")
        return 1 if stale else 0

    t_start = time.time()
    root = tempfile.mkdtemp(prefix="qdc-mutants-")
    results = {}
    try:
        snap = make_snapshot(root)
        print(f"baseline: running the unmutated suite in {root} ...", flush=True)
        base = make_workdir(root, snap, "baseline", {TARGET: sources[TARGET]})
        for tests in sorted({m.tests for m in chosen}):
            rc, out, secs = run_pytest(base, args.timeout, tests, args.k)
            if rc != 0:
                print(out[-4000:])
                why = (
                    "timed out"
                    if rc is None
                    else f"failed (exit {rc}, first failure {first_failure(rc, out)})"
                )
                print(
                    f"error: the unmutated {tests} {why}; fix the code or the tests before checking mutants",
                    file=sys.stderr,
                )
                return 2
            print(f"baseline: {tests} passed in {secs:.1f}s", flush=True)

        for m in chosen:
            if m.name in stale:
                results[m.name] = ("STALE", 0.0, stale[m.name])
                print(f"STALE     {m.name}  {stale[m.name]}", flush=True)
        todo = [(i, m) for i, m in enumerate(chosen) if m.name not in stale]

        def one(item):
            i, m = item
            work = make_workdir(
                root,
                snap,
                f"m{i:03d}-{m.name}",
                {TARGET: sources[TARGET], m.file: sources[m.file].replace(m.old, m.new)},
            )
            rc, out, secs = run_pytest(work, args.timeout, m.tests, args.k)
            shutil.rmtree(work, ignore_errors=True)
            return m, rc, out, secs

        done = 0
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, args.j)) as pool:
            for m, rc, out, secs in map(
                lambda f: f.result(),
                concurrent.futures.as_completed([pool.submit(one, t) for t in todo]),
            ):
                done += 1
                if rc == 0:
                    results[m.name] = ("SURVIVED", secs, "")
                    line = f"SURVIVED  {m.name}  {secs:.1f}s"
                else:
                    results[m.name] = ("KILLED", secs, first_failure(rc, out))
                    line = f"KILLED    {m.name}  {secs:.1f}s  {results[m.name][2]}"
                print(f"[{done:>3}/{len(todo)}] {line}", flush=True)
    except KeyboardInterrupt:
        with _procs_lock:
            for proc in list(_procs):
                kill_group(proc)
        print("\ninterrupted", file=sys.stderr)
        return 130
    finally:
        shutil.rmtree(root, ignore_errors=True)

    killed = [n for n, r in results.items() if r[0] == "KILLED"]
    survived = [m for m in chosen if results.get(m.name, ("",))[0] == "SURVIVED"]
    stale_list = [m for m in chosen if m.name in stale]
    tested = len(killed) + len(survived)
    print(
        f"\n{len(chosen)} mutants: {len(killed)} killed, {len(survived)} survived, {len(stale_list)} stale"
        f" | wall time {time.time() - t_start:.0f}s"
    )
    if tested:
        print(f"kill rate: {len(killed)}/{tested} = {100 * len(killed) / tested:.1f}%")
    if survived:
        print("survivors (a missing test, unless the note says the mutant is equivalent):")
        for m in survived:
            print(f"  {m.name}: {m.note}")
    if stale_list:
        print("stale (the list needs updating for the current code):")
        for m in stale_list:
            print(f"  {m.name}: {stale[m.name]}")
    return 1 if stale_list else 0


if __name__ == "__main__":
    sys.exit(main())
