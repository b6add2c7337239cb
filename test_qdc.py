"""QDC's executable specification: each equation of the paper on a case small enough to work out
by hand, in the paper's order; the wiring of a training step; what evaluation feeds the actor; the
properties the algorithm must have; and one smoke run per mixer. The run's plumbing (CLI, run
folders, checkpoints, resume) is checked in test_run.py.

Run: pytest -q test_qdc.py
"""

import ast
import copy
import math
import os
import re

import h5py
import numpy as np
import pytest
import torch
import torch.nn as nn

import qdc

if "OMP_NUM_THREADS" not in os.environ:  # OMP_NUM_THREADS=1 when other work shares the cores
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
HERE = os.path.dirname(os.path.abspath(__file__))


def tiny_arrays(rewards, ends, state_dim=2, act_dim=1, timeouts=()):
    """A D4RL-style stream: state = (t, 10·episode), action = t/10, terminals at `ends`."""
    n = len(rewards)
    ep = np.cumsum(np.isin(np.arange(n) - 1, list(ends) + list(timeouts)))
    obs = np.zeros((n, state_dim), np.float32)
    obs[:, 0], obs[:, 1] = np.arange(n), 10 * ep
    term, tout = np.zeros(n, bool), np.zeros(n, bool)
    term[list(ends)], tout[list(timeouts)] = True, True
    return dict(
        observations=obs,
        actions=np.arange(n, dtype=np.float32)[:, None] / 10 * np.ones(act_dim, np.float32),
        rewards=np.asarray(rewards, np.float32),
        terminals=term,
        timeouts=tout,
    )


def make_agent(
    eta=1.0,
    seed=0,
    critic_seed=None,
    method="qdc",
    dims=(2, 1, 50),
    config_type=qdc.Config,
    agent_type=qdc.QDC,
    **fields,
):
    """The one tiny agent of every test suite, on the CPU, its weights drawn from torch seed `seed`.
    Its config, each layer over the one before: a width-16 actor of 2 blocks of window 3, K 4,
    dropout off; what resolve() would take from the tables, set here (η = eta, clip 9, QT's
    period, R̂ scale 10, one target 5); `method`'s preset (qdc.preset: bc's and dc's η 0, dc's
    clip 0.25, ...); `fields`. dims: (state_dim, act_dim, max_ep_len). critic_seed: the online
    critics drawn afresh from that seed. config_type, agent_type: a subclass's (qt_code.py's)."""
    tiny = dict(steps=10, dropout=0.0, embed_dim=16, n_layers=2, conv_window=3, K=4)
    table = dict(eta=eta, grad_clip=9.0, lr_period=qdc.T_QT, rtg_scale=10.0, targets=(5.0,))
    cfg = config_type(**(tiny | table | qdc.preset(method, "") | fields))
    cfg = qdc.resolve(cfg, "tiny", 0.0)  # only the targets change: cut to one without the critic
    torch.manual_seed(seed)
    agent = agent_type(cfg, *dims, torch.device("cpu"))
    if critic_seed is not None:
        torch.manual_seed(critic_seed)
        agent.critic.load_state_dict(qdc.TwinQ(dims[0], dims[1]).state_dict())
    return agent


# the agent of the 1-d test envs below (CountingEnv, SeedRewardEnv, HalfSuccessEnv)
ONE_D = dict(dims=(1, 1, 10), n_layers=1, conv_window=2)


# --------------------------------------------------------------------------
# §2.1 Eq. (1): returns-to-go
# --------------------------------------------------------------------------
def test_eq1_returns_to_go_hand_computed():
    """R̂_t = Σ_{t'≥t} r_t', undiscounted: rewards (1, 2, 3) → (1+2+3, 2+3, 3) = (6, 5, 3); (2, -1) → (1, -1)."""
    assert qdc.Dataset(tiny_arrays([1, 2, 3], ends=[])).rtg.tolist() == [6, 5, 3]
    assert qdc.Dataset(tiny_arrays([2, -1], ends=[1])).rtg.tolist() == [1, -1]


def test_eq1_dataset_splits_at_terminals_and_timeouts():
    """Stream r = (1, 2, 3 | 4, 5 | 6), terminal after row 2, timeout after row 4, open end:
    trajectories (1,2,3), (4,5), (6) → R̂ = (6, 5, 3, 9, 5, 6), timesteps (0,1,2, 0,1, 0)."""
    ds = qdc.Dataset(tiny_arrays([1, 2, 3, 4, 5, 6], ends=[2], timeouts=[4]))
    assert ds.rtg.tolist() == [6, 5, 3, 9, 5, 6]
    assert ds.timesteps.tolist() == [0, 1, 2, 0, 1, 0]
    assert ds.n_traj == 3 and ds.max_len == 3
    assert ds.traj_returns.tolist() == [6, 9, 6]


# --------------------------------------------------------------------------
# §3.2 Eq. (3): K-step windows, left padding and mask
# --------------------------------------------------------------------------
def test_eq3_windows_left_padded_with_mask():
    """One trajectory of 2 steps (rewards 1, 2 → R̂ = 3, 2), K = 4. The window starting at
    step 0 is [pad, pad, s_0, s_1]; the one starting at step 1 is [pad, pad, pad, s_1].
    Padding is zero everywhere and masked out."""
    ds = qdc.Dataset(tiny_arrays([1, 2], ends=[1]))
    b = ds.sample(64, 4, torch.Generator().manual_seed(0))
    seen = set()
    for i in range(64):
        mask = b["mask"][i].tolist()
        seen.add(tuple(mask))
        real = [j for j in range(4) if mask[j]]
        assert real == list(range(4 - len(real), 4))  # padding only on the left
        rtg = b["rtg"][i].tolist()
        assert rtg == ([0, 0, 3, 2] if len(real) == 2 else [0, 0, 0, 2])
        # r_t and a_t at their own step (actions are t/10), not shifted by one
        assert b["rewards"][i].tolist() == ([0, 0, 1, 2] if len(real) == 2 else [0, 0, 0, 2])
        assert b["actions"][i, :, 0].tolist() == pytest.approx([0, 0, 0, 0.1])
        # both windows end at step 1 (t = 1), the padding's timestep is 0
        assert b["timesteps"][i].tolist() == [0, 0, 0, 1]
        for key in ("actions", "states", "rewards"):
            assert b[key][i, : 4 - len(real)].abs().sum() == 0, key
    assert seen == {(0, 0, 1, 1), (0, 0, 0, 1)}


def test_eq3_terminal_flag_marks_windows_ending_at_a_terminal():
    """Stream of 6 rows: terminal at row 2, timeout at row 4, the stream stops after row 5.
    One-step windows end at every row; only those ending at row 2 end at a terminal (a timeout
    or the stream's end does not end the MDP, so those still bootstrap)."""
    ds = qdc.Dataset(tiny_arrays([1, 2, 3, 4, 5, 6], ends=[2], timeouts=[4]))
    b = ds.sample(200, 1, torch.Generator().manual_seed(0))
    last = (b["states"][:, -1, 0] * ds.state_std[0] + ds.state_mean[0]).round().long()  # row of s_t
    for row in range(6):
        flags = set(b["terminal"][last == row].tolist())
        assert flags == {row == 2}, row
    # K = 3: windows from rows 0, 1 and 2 all end at row 2 (their step t), so all three carry the
    # flag, read at t and not at the window's first row
    b = ds.sample(200, 3, torch.Generator().manual_seed(0))
    last = (b["states"][:, -1, 0] * ds.state_std[0] + ds.state_mean[0]).round().long()
    first = b["mask"].argmax(1)
    start = (b["states"][torch.arange(200), first, 0] * ds.state_std[0] + ds.state_mean[0]).round()
    assert set(start[last == 2].long().tolist()) == {0, 1, 2}
    # the steps t that windows end at: 2, and the other episodes' last rows 4 and 5
    assert set(last.tolist()) == {2, 4, 5}
    for row in (2, 4, 5):
        assert set(b["terminal"][last == row].tolist()) == {row == 2}, row


def test_eq3_windows_start_only_at_the_rows_given():
    """sample draws window starts from the training rows alone (train_rows; all rows unless
    durable.py's --holdout keeps some out). With train_rows (1, 4) and K = 1, every window's state
    is s_1 or s_4, and both occur in 200 draws."""
    ds = qdc.Dataset(tiny_arrays([1, 2, 3, 4, 5, 6], ends=[2]))
    ds.train_rows = torch.tensor([1, 4])
    b = ds.sample(200, 1, torch.Generator().manual_seed(0))
    assert set(
        (b["states"][:, -1, 0] * ds.state_std[0] + ds.state_mean[0]).round().long().tolist()
    ) == {1, 4}


def test_eq3_window_stops_at_trajectory_end():
    """A 5-step trajectory, K = 3, start at step 1: the window is steps (1, 2, 3), no padding;
    start at step 4: (pad, pad, 4). A window never crosses into the next trajectory."""
    ds = qdc.Dataset(tiny_arrays([0] * 8, ends=[4]))
    b = ds.sample(256, 3, torch.Generator().manual_seed(1))
    for i in range(256):
        # 10·episode, un-normalized
        steps = b["states"][i, :, 1] * ds.state_std[1] + ds.state_mean[1]
        ep = {round(float(x)) for x, m in zip(steps, b["mask"][i]) if m}
        assert len(ep) == 1
        t = [int(x) for x, m in zip(b["timesteps"][i], b["mask"][i]) if m]
        assert t == list(range(t[0], t[0] + len(t)))


def test_eq3_trajectories_drawn_in_proportion_to_length():
    """Lengths 1 and 3: a uniformly drawn transition lands in the second trajectory with
    probability 3/4 (QT's rule: P(traj) ∝ length, start uniform within it)."""
    ds = qdc.Dataset(tiny_arrays([0, 0, 0, 0], ends=[0, 3]))
    b = ds.sample(20000, 1, torch.Generator().manual_seed(2))
    frac = (b["states"][:, 0, 1] > 0).float().mean().item()  # episode 1 has state[1] = 10
    assert abs(frac - 0.75) < 0.015


# --------------------------------------------------------------------------
# §3.2 Eq. (4)-(6): the ConvFormer
# --------------------------------------------------------------------------
def test_eq4_token_order_rtg_state_action():
    """With d = 3, R̂ embeds to (c, 0, 0), s to (0, c, 0), a to (0, 0, c). LayerNorm maps
    (c, 0, 0), c > 0, to (2, -1, -1)/√2 = (1.414, -0.707, -0.707). Token 3t is R̂_t, 3t+1 is s_t,
    3t+2 is a_t: the 1.414 sits in component 0, 1, 2 in turn."""
    m = make_actor(1, 1, 10, embed_dim=3, n_layers=1, conv_window=2, dropout=0.0)
    with torch.no_grad():
        for lin, j in ((m.embed_rtg, 0), (m.embed_state, 1), (m.embed_action, 2)):
            lin.weight.zero_(), lin.bias.zero_()
            lin.weight[j, 0] = 1.0
        m.embed_time.weight.zero_()
    x = m.embed(
        torch.tensor([[1.0, 2.0]]),
        torch.tensor([[[3.0], [4.0]]]),
        torch.tensor([[[5.0], [6.0]]]),
        torch.tensor([[0, 1]]),
    )
    assert x.shape == (1, 6, 3)
    big = 2 / math.sqrt(2)
    for p in range(6):
        expected = [-big / 2] * 3
        expected[p % 3] = big
        assert torch.allclose(x[0, p], torch.tensor(expected), atol=1e-4), p


def test_eq4_timestep_embedding_is_added_to_all_three_tokens():
    """With the R̂, s and a embeddings zeroed, every token of step t is LN(time[t]); time[1] =
    (c, 0, 0) gives (1.414, -0.707, -0.707) at all three tokens of step 1, and time[0] = 0 gives
    0 at the tokens of step 0."""
    m = make_actor(1, 1, 10, embed_dim=3, n_layers=1, conv_window=2, dropout=0.0)
    with torch.no_grad():
        for lin in (m.embed_rtg, m.embed_state, m.embed_action):
            lin.weight.zero_(), lin.bias.zero_()
        m.embed_time.weight.zero_()
        m.embed_time.weight[1, 0] = 5.0
    x = m.embed(torch.ones(1, 2), torch.ones(1, 2, 1), torch.ones(1, 2, 1), torch.tensor([[0, 1]]))
    big = 2 / math.sqrt(2)
    assert torch.allclose(x[0, 3:], torch.tensor([big, -big / 2, -big / 2]).expand(3, 3), atol=1e-4)
    assert torch.allclose(x[0, :3], torch.zeros(3, 3))


def test_actions_are_tanh_of_the_head():
    """Head weights zeroed, biases (3, -0.5): every action is (tanh 3, tanh -0.5) = (0.9951, -0.4621)."""
    m, w = small_actor(), random_window()
    with torch.no_grad():
        m.head.weight.zero_(), m.head.bias.copy_(torch.tensor([3.0, -0.5]))
    assert torch.allclose(m(**w), torch.tensor([0.99505, -0.46212]).expand(2, 6, 2), atol=1e-5)


def test_final_layernorm_makes_the_action_ignore_the_stream_scale():
    """One block whose mixer and FFN add nothing: the stream reaching the head is the embedding
    LN's output. Scaling that LN's weight and bias by 10 scales the stream by 10, and ln_f
    undoes it: the actions do not move."""
    m, w = small_actor(n_layers=1), random_window()
    with torch.no_grad():
        blk = m.blocks[0]
        (
            blk.mixer.weight.zero_(),
            blk.mixer.bias.zero_(),
            blk.mlp[2].weight.zero_(),
            blk.mlp[2].bias.zero_(),
        )
        base = m(**w)
        m.embed_ln.weight.mul_(10), m.embed_ln.bias.mul_(10)
        assert torch.allclose(m(**w), base, atol=1e-5)


def test_eq4_timestep_above_max_ep_len_is_clamped():
    """max_ep_len = 10: timesteps 9, 10 and 500 all use the last embedding row (9); 3 uses row 3."""
    m = small_actor(max_ep_len=10)

    def one(t):
        return m.embed(
            torch.zeros(1, 1), torch.zeros(1, 1, 3), torch.zeros(1, 1, 2), torch.tensor([[t]])
        )

    assert torch.equal(one(10), one(9)) and torch.equal(one(500), one(9))
    assert not torch.equal(one(3), one(9))


def test_eq5_conv_mixer_hand_set_weights():
    """d = 1, L = 2, tokens x = (1, 2, 3, 4, 5, 6) = (R̂_0, s_0, a_0, R̂_1, s_1, a_1).
    Filters (oldest tap, newest tap): R̂ (1, 2) bias 0.5, s (3, 4) bias 0, a (5, 6) bias -1.
    y_p = b + w_0·x_{p-1} + w_1·x_p with x_{-1} = 0:
      y_0 = 0.5 + 1·0 + 2·1 = 2.5     y_1 = 3·1 + 4·2 = 11       y_2 = -1 + 5·2 + 6·3 = 27
      y_3 = 0.5 + 1·3 + 2·4 = 11.5    y_4 = 3·4 + 4·5 = 32       y_5 = -1 + 5·5 + 6·6 = 60"""
    mix = qdc.CausalConvMixer(d=1, window=2)
    with torch.no_grad():
        mix.weight.copy_(torch.tensor([[[1.0, 2.0]], [[3.0, 4.0]], [[5.0, 6.0]]]))
        mix.bias.copy_(torch.tensor([[0.5], [0.0], [-1.0]]))
    y = mix(torch.arange(1.0, 7.0).reshape(1, 6, 1))
    assert y.flatten().tolist() == [2.5, 11, 27, 11.5, 32, 60]
    # Gradients of Σ_p y_p: ∂/∂b_k = number of type-k positions = 2; ∂/∂w[k, l] = Σ_{p of type k} x_{p-1+l}:
    #   R̂ (p = 0, 3): (0 + 3, 1 + 4) = (3, 5);  s (p = 1, 4): (1 + 4, 2 + 5) = (5, 7);  a: (2 + 5, 3 + 6) = (7, 9)
    y.sum().backward()
    assert mix.bias.grad.flatten().tolist() == [2, 2, 2]
    assert mix.weight.grad.reshape(3, 2).tolist() == [[3, 5], [5, 7], [7, 9]]


def test_eq5_state_token_sees_exactly_the_last_six_tokens():
    """L = 6: the mixer output at s_t depends on a_{t-2}, R̂_{t-1}, s_{t-1}, a_{t-1}, R̂_t, s_t,
    i.e. input positions p-5 … p, and on nothing else (DC's receptive field)."""
    torch.manual_seed(0)
    mix = qdc.CausalConvMixer(d=4, window=6)
    x = torch.randn(1, 24, 4, requires_grad=True)
    p = 3 * 5 + 1  # s_5
    mix(x)[0, p].sum().backward()
    touched = (x.grad[0].abs().sum(-1) > 0).nonzero().flatten().tolist()
    assert touched == list(range(p - 5, p + 1))


def test_attention_mixer_hand_set_weights():
    """QT's mixer, one head, d = 2, q = k = v = x and an identity output (weights set by hand).
    Tokens x = (1, 0), (0, 1), (1, 1); scores q·k/√2; causal softmax:
      y_0 = x_0 = (1, 0)
      y_1: scores (0, 1)/√2 → weights (1, e^0.7071)/(1 + e^0.7071) = (0.3302, 0.6698) → (0.3302, 0.6698)
      y_2: scores (1, 1, 2)/√2 → e^(0.7071, 0.7071, 1.4142) = (2.0281, 2.0281, 4.1133), sum 8.1695
           → weights (0.2483, 0.2483, 0.5035) → (0.2483 + 0.5035, 0.2483 + 0.5035) = (0.7517, 0.7517)
    With token 0 padded, token 1 sees only itself: y_1 = (0, 1)."""
    att = qdc.CausalSelfAttention(d=2, n_heads=1, dropout=0.0)
    with torch.no_grad():
        att.qkv.weight.copy_(torch.eye(2).repeat(3, 1)), att.qkv.bias.zero_()
        att.proj.weight.copy_(torch.eye(2)), att.proj.bias.zero_()
    x = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    y = att(x, torch.ones(1, 3, 1))
    assert torch.allclose(
        y, torch.tensor([[[1.0, 0.0], [0.3302, 0.6698], [0.7517, 0.7517]]]), atol=1e-4
    )
    y = att(x, torch.tensor([[[0.0], [1.0], [1.0]]]))
    assert torch.allclose(y[0, 1], torch.tensor([0.0, 1.0]), atol=1e-6)


def test_eq6_block_residual_structure():
    """Z1 = Conv(LN(τ)) + τ, Z2 = FFN(LN(Z1)) + Z1. With every conv weight and the FFN's
    output layer zeroed, Conv(·) ≡ bias b_k and FFN(·) ≡ c, so Z2 = τ + b_{type} + c:
    τ = 0 gives (b_R + c, b_s + c, b_a + c) = (1+10, 2+10, 3+10) = (11, 12, 13)."""
    blk = qdc.Block(d=1, window=2, dropout=0.0)
    with torch.no_grad():
        blk.mixer.weight.zero_()
        blk.mixer.bias.copy_(torch.tensor([[1.0], [2.0], [3.0]]))
        blk.mlp[2].weight.zero_()
        blk.mlp[2].bias.fill_(10.0)
    out = blk(torch.zeros(1, 3, 1), torch.ones(1, 3, 1))
    assert out.flatten().tolist() == [11, 12, 13]
    x = torch.tensor([[[5.0], [6.0], [7.0]]])
    assert blk(x, torch.ones(1, 3, 1)).flatten().tolist() == [16, 18, 20]


def test_eq6_ffn_activation_is_gelu_for_conv_and_relu_for_attention():
    """d = 1, mixer silenced, LN2's output set to -1 (its bias), FFN weights 1, biases 0: each of
    the 4 hidden units sees -1, so the block adds 4·act(-1): GELU(-1) = -0.1587 → -0.6346 (DC);
    ReLU(-1) = 0 → 0 (QT's GPT-2 blocks)."""
    for mixer, added in (("conv", -0.6346), ("attention", 0.0)):
        blk = qdc.Block(d=1, window=2, dropout=0.0, mixer=mixer, n_heads=1)
        with torch.no_grad():
            for p in blk.mixer.parameters():
                p.zero_()
            blk.ln2.bias.fill_(-1.0)
            (
                blk.mlp[0].weight.fill_(1.0),
                blk.mlp[0].bias.zero_(),
                blk.mlp[2].weight.fill_(1.0),
                blk.mlp[2].bias.zero_(),
            )
        x = torch.full((1, 3, 1), 2.0)
        assert torch.allclose(
            blk(x, torch.ones(1, 3, 1)) - x, torch.full((1, 3, 1), added), atol=1e-4
        ), mixer


def test_eq6_each_layernorm_makes_its_branch_scale_invariant():
    """LN(c·x) = LN(x) for c > 0, so each sub-block's branch ignores the input's scale:
    with the FFN silenced, block(x) - x = Conv(LN1(x)) is the same for x and 10·x; with the
    mixer silenced, block(x) - x = FFN(LN2(x)) is too. Without either LN they would differ."""
    torch.manual_seed(0)
    x, mask = torch.randn(2, 6, 8), torch.ones(2, 6, 1)
    for silence in ("ffn", "mixer"):
        blk = qdc.Block(d=8, window=3, dropout=0.0)
        with torch.no_grad():
            if silence == "ffn":
                blk.mlp[2].weight.zero_(), blk.mlp[2].bias.zero_()
            else:
                blk.mixer.weight.zero_(), blk.mixer.bias.zero_()

        def branch(v):
            return blk(v, mask) - v

        assert branch(x).abs().max() > 0.1
        assert torch.allclose(branch(10 * x), branch(x), atol=1e-4), silence


def small_actor(seed=0, max_ep_len=50, window=3, **kw):
    """A 2-block actor of width 16 (state 3, action 2), dropout off, in eval mode."""
    torch.manual_seed(seed)
    args = dict(embed_dim=16, n_layers=2, conv_window=window, dropout=0.0) | kw
    return make_actor(3, 2, max_ep_len, **args).eval()


def make_actor(state_dim, act_dim, max_ep_len, **fields):
    """A ConvFormer of the Config with `fields` (K = 20 unless given)."""
    return qdc.ConvFormer(qdc.Config(**({"K": 20} | fields)), state_dim, act_dim, max_ep_len)


def random_window(B=2, K=6, S=3, A=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(
        rtg=torch.randn(B, K, generator=g),
        states=torch.randn(B, K, S, generator=g),
        actions=torch.rand(B, K, A, generator=g) * 2 - 1,
        timesteps=torch.arange(K).repeat(B, 1),
        mask=torch.ones(B, K),
    )


@pytest.mark.parametrize("mixer", ["conv", "attention"])
def test_causality_future_tokens_never_change_earlier_actions(mixer):
    """Changing R̂_j, s_j or a_j leaves π(τ)_i unchanged for every i < j; changing s_j does
    change π(τ)_j, and a_j (the token after s_j) does not. For both token mixers."""
    m, w = small_actor(mixer=mixer), random_window()
    base = m(**w)
    for key in ("rtg", "states", "actions"):
        for j in range(6):
            w2 = {k: v.clone() for k, v in w.items()}
            w2[key][:, j] += 3.0
            out = m(**w2)
            assert torch.equal(out[:, :j], base[:, :j]), (key, j)
            if key == "actions":
                assert torch.equal(out[:, j], base[:, j])
            if key == "states":
                assert not torch.allclose(out[:, j], base[:, j])


@pytest.mark.parametrize("mixer", ["conv", "attention"])
def test_left_padding_is_invisible_to_real_steps(mixer):
    """A window of 2 real steps padded to K = 6 (any values in the padding) gives those steps
    the same actions as the 2 steps fed alone. For both token mixers."""
    m, w = small_actor(mixer=mixer), random_window(K=6)
    w["mask"][:, :4] = 0
    w["timesteps"] = torch.tensor([[0, 0, 0, 0, 0, 1]] * 2)
    padded = m(**w)[:, 4:]
    short = m(**{k: v[:, 4:] for k, v in w.items()})
    assert torch.allclose(padded, short, atol=1e-6)


# --------------------------------------------------------------------------
# §3.1 Eq. (2): L_DC
# --------------------------------------------------------------------------
def test_eq2_masked_action_mse():
    """Two steps, the first padded: (a - π)² per dimension of the real step is (1², 3²) → mean 5.
    The padded step's error (100²) is ignored."""
    pred = torch.tensor([[[100.0, 0.0], [1.0, 3.0]]])
    target = torch.zeros(1, 2, 2)
    assert qdc.bc_loss(pred, target, torch.tensor([[0.0, 1.0]])).item() == 5.0


def test_eq2_and_eq10_average_over_the_batchs_real_steps_at_once():
    """Eq. (2)'s E_τ[1/K Σ_i] over padded windows is taken as DT's and QT's code take it: one mean
    over every real step of the batch, so a window weighs by its real steps. Window A has one
    real step (error 2² = 4), window B two (errors 1, 1): (4 + 1 + 1)/3 = 2.0, where a mean of the
    windows' means would give (4 + 1)/2 = 2.5. α's E|Q| the same way: |Q| = (3) and (1, 1), η = 3:
    α = 3 / (5/3) = 1.8 (per window: 3 / 2 = 1.5)."""
    mask = torch.tensor([[0.0, 1.0], [1.0, 1.0]])
    target = torch.tensor([[[9.0], [2.0]], [[1.0], [1.0]]])
    assert qdc.bc_loss(torch.zeros(2, 2, 1), target, mask).item() == 2.0
    q = torch.tensor([[100.0, 3.0], [1.0, -1.0]])
    assert qdc.q_alpha(3.0, q, mask).item() == pytest.approx(1.8)


# --------------------------------------------------------------------------
# §3.3 Eq. (7)-(8): n-step targets, critic loss
# --------------------------------------------------------------------------
def test_eq8_nstep_targets_gamma_half():
    """K = 4, r = (1, 2, 4, 8), V_t = 16, γ = 1/2. The last step's reward r_3 is not summed:
      Q̂_0 = 1 + ½·2 + ¼·4 + ⅛·16 = 5,   Q̂_1 = 2 + ½·4 + ¼·16 = 8,   Q̂_2 = 4 + ½·16 = 12,  Q̂_3 = V_t = 16.
    Second row r = (0, 0, 3, 1), V_t = 2: Q̂_2 = 3 + ½·2 = 4, Q̂_1 = ½·3 + ¼·2 = 2, Q̂_0 = 1."""
    out = qdc.nstep_targets(
        torch.tensor([[1.0, 2, 4, 8], [0, 0, 3, 1]]), torch.tensor([16.0, 2.0]), 0.5
    )
    assert out.tolist() == [[5, 8, 12, 16], [1, 2, 4, 2]]


def constant_critic(critic, q1, q2):
    """Make a TwinQ output Q1 ≡ q1 and Q2 ≡ q2 whatever (s, a): zero last layer, biases set."""
    with torch.no_grad():
        for head, q in ((critic.q1, q1), (critic.q2, q2)):
            head[-1].weight.zero_(), head[-1].bias.fill_(q)
    return critic


def window_batch(rewards, terminal, S=2, A=1):
    """One batch of full windows with the given rewards [B, K] and terminal flags [B]."""
    r = torch.tensor(rewards)
    B, K = r.shape
    g = torch.Generator().manual_seed(0)
    return dict(
        states=torch.randn(B, K, S, generator=g),
        actions=torch.rand(B, K, A, generator=g) * 2 - 1,
        rewards=r,
        rtg=torch.randn(B, K, generator=g),
        timesteps=torch.arange(K).repeat(B, 1),
        mask=torch.ones(B, K),
        terminal=torch.tensor(terminal),
    )


def test_eq8_bootstrap_is_the_min_of_the_target_critics_or_r_at_a_terminal():
    """γ = ½, r = (1, 2, 4, 8). Target critics Q1' ≡ 3, Q2' ≡ 7 (the online ones ≡ 50, 60, unused):
    going on, V_t = min(3, 7) = 3:   Q̂ = (1 + 1 + 1 + ⅛·3, 2 + 2 + ¼·3, 4 + ½·3, 3) = (3.375, 4.75, 5.5, 3).
    At a terminal there is no bootstrap, r_t counts: Q̂_m = Σ_{j=m}^{3} γ^{j-m} r_j
      = (1 + 1 + 1 + 1, 2 + 2 + 2, 4 + 4, 8) = (4, 6, 8, 8).
    Swapping the target heads (7, 3) changes nothing: it is a min, not Q1' alone."""
    b = window_batch([[1.0, 2, 4, 8], [1.0, 2, 4, 8]], [False, True])
    for q1, q2 in ((3.0, 7.0), (7.0, 3.0)):
        agent = make_agent(1.0, gamma=0.5)
        constant_critic(agent.critic_target, q1, q2), constant_critic(agent.critic, 50.0, 60.0)
        assert agent.critic_targets(b).tolist() == [[3.375, 4.75, 5.5, 3.0], [4, 6, 8, 8]]


def test_eq8_bootstrap_is_the_target_critics_at_s_t_and_the_target_policys_action():
    """Eq. (8)'s bootstrap is min_i Q'_i(s_t, â_t) with â_t = π_θ'(τ_t)_t for the whole window:
    with γ = 1 and zero rewards every target equals it. The cropped π_θ' call must give the
    same â_t as the full window, and Q' must be read at s_t (not s_{t-1}).
    By hand: π_θ''s head zeroed with bias 0.5, so â_t = tanh 0.5 = 0.46212; Q1' = 10·s + a, Q2' =
    Q1' + 1; s_t = 2, s_{t-1} = 1, the data's a_t = -0.3: every Q̂ = 10·2 + 0.46212 = 20.46212
    (s_{t-1} would give 10.46, the data's a_t 19.7)."""
    b = window_batch([[0.0] * 8] * 3, [False] * 3)
    b["mask"][0, :5] = 0
    agent = make_agent(1.0, gamma=1.0)
    by_hand = copy.deepcopy(agent)
    by_hand.critic_target = StateCritic()
    with torch.no_grad():
        by_hand.actor_target.head.weight.zero_()
        by_hand.actor_target.head.bias.fill_(0.5)
    hand = {k: v.clone() for k, v in b.items()}
    hand["states"][:, -1, 0], hand["states"][:, -2, 0], hand["actions"][:, -1, 0] = 2.0, 1.0, -0.3
    assert torch.allclose(by_hand.critic_targets(hand), torch.full((3, 8), 20.46212), atol=1e-4)
    with torch.no_grad():
        a_hat = agent.actor_target(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])[
            :, -1
        ]
        want = agent.critic_target(b["states"][:, -1], a_hat).min(0).values
    assert torch.allclose(agent.critic_targets(b), want[:, None].expand(3, 8), atol=1e-5)


def test_eq7_critic_loss_skips_last_step_and_padding():
    """K = 3, mask (0, 1, 1): only m = 1 is trained (m = 0 is padding, m = 2 = t is excluded).
    Q1 = (9, 2, 9), Q2 = (9, 5, 9), Q̂ = (0, 3, 6): (2-3)² + (5-3)² = 1 + 4 = 5, over 1 position.
    When s_t is terminal, position t is trained too: + (9-6)² + (9-6)² = 18 → (5 + 18) / 2 = 11.5."""
    q = torch.tensor([[[9.0, 2, 9]], [[9.0, 5, 9]]])
    q_hat, mask = torch.tensor([[0.0, 3.0, 6.0]]), torch.tensor([[0.0, 1, 1]])
    assert qdc.critic_loss(q, q_hat, mask, torch.tensor([False])).item() == 5.0
    assert qdc.critic_loss(q, q_hat, mask, torch.tensor([True])).item() == 11.5


def test_critic_learns_that_a_terminal_ends_the_episode():
    """A 30-step chain (one-hot states, reward 1 per step, terminal at the end), γ = 0.99.
    The true Q at the terminal row is its reward, 1.0; one step before it, 1 + 0.99·1 = 1.99.
    Bootstrapping through the terminal would never train Q(s_29) at all. After 150 critic
    steps (lr 3e-3) both are within 0.1 of their true values."""
    n = 30
    ds = qdc.Dataset(
        dict(
            observations=np.eye(n, dtype=np.float32),
            actions=np.zeros((n, 1), np.float32),
            rewards=np.ones(n, np.float32),
            terminals=np.arange(n) == n - 1,
            timeouts=np.zeros(n, bool),
        )
    )
    agent = make_agent(1.0, dims=(n, 1, 50), n_layers=1, conv_window=2, critic_lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(150):
        agent.critic_update(ds.sample(32, 4, g))
        agent.update_targets()
    q = agent.critic(ds.states, ds.actions).min(0).values
    assert abs(q[29].item() - 1.0) < 0.1 and abs(q[28].item() - 1.99) < 0.1, q[-2:]


# --------------------------------------------------------------------------
# §3.3 Eq. (9)-(10): α and the combined loss
# --------------------------------------------------------------------------
def test_eq10_alpha_normalization_without_gradient():
    """α = η / mean|Q|: η = 3, Q = (1, -3, 2) → mean|Q| = 2 → α = 1.5, and α carries no gradient."""
    q = torch.tensor([1.0, -3.0, 2.0], requires_grad=True)
    alpha = qdc.q_alpha(3.0, q, torch.ones(3))
    assert alpha.item() == 1.5 and not alpha.requires_grad
    # padded entries do not count: mask (1, 1, 0) → mean|Q| = (1 + 3)/2 = 2 → α = 1.5 again with Q_3 = 100
    q = torch.tensor([1.0, -3.0, 100.0])
    assert qdc.q_alpha(3.0, q, torch.tensor([1.0, 1.0, 0.0])).item() == 1.5


def test_eq9_combined_loss():
    """L = L_DC - α·mean Q(s_i, π(τ)_i) over real steps. Real steps 1 and 2 of 3:
    L_DC = mean((1², 1²)) = 1; mean Q = (4 + 8)/2 = 6; α = 0.5 → L = 1 - 3 = -2."""
    batch = dict(actions=torch.zeros(1, 3, 1), mask=torch.tensor([[0.0, 1, 1]]))
    pred = torch.tensor([[[7.0], [1.0], [-1.0]]])
    q_pi = torch.tensor([[100.0, 4.0, 8.0]])
    loss, l_dc, l_q = qdc.actor_loss(pred, batch, q_pi, torch.tensor(0.5))
    assert (loss.item(), l_dc.item(), l_q.item()) == (-2.0, 1.0, -3.0)


def test_polyak_and_ema_arithmetic():
    """Polyak: φ' = 0, φ = 1, τ = 0.005 → φ' = 0.005. EMA: θ' = 2, θ = 4, decay 0.995 →
    0.995·2 + 0.005·4 = 2.01."""
    t, o = nn.Linear(1, 1, bias=False), nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        t.weight.fill_(0.0), o.weight.fill_(1.0)
    qdc.polyak_update(t, o, 0.005)
    assert math.isclose(t.weight.item(), 0.005, rel_tol=1e-6)
    with torch.no_grad():
        t.weight.fill_(2.0), o.weight.fill_(4.0)
    qdc.polyak_update(t, o, 1 - 0.995)  # update_targets' EMA of π_θ': τ = 1 - decay
    assert math.isclose(t.weight.item(), 2.01, rel_tol=1e-6)


def test_twin_critics_are_two_independent_mlps():
    """Q1 and Q2 differ (separate weights); heads=1 is Q1 alone. Each is QT's MLP of 3 hidden
    layers with Mish, mish(x) = x·tanh(ln(1 + eˣ)). By hand, width 1, every weight 1 and bias 0,
    input (s, a) = (1, 0): mish three times, 1 → 0.86510 → 0.72548 → 0.58595, then the output
    layer, so Q1 = 0.58595 (ReLU would give 1, one hidden layer fewer 0.72548). Q2's last bias
    set to 1 gives 1.58595 and leaves Q1 alone."""
    torch.manual_seed(0)
    c = qdc.TwinQ(3, 2, hidden=8)
    s, a = torch.randn(5, 3), torch.randn(5, 2)
    q = c(s, a)
    assert q.shape == (2, 5) and not torch.allclose(q[0], q[1])
    assert torch.equal(c(s, a, heads=1), q[:1])
    tiny = qdc.TwinQ(1, 1, hidden=1)
    with torch.no_grad():
        for name, p in tiny.named_parameters():
            p.fill_(1.0 if name.endswith("weight") else 0.0)
        tiny.q2[-1].bias.fill_(1.0)
    q = tiny(torch.tensor([[1.0]]), torch.tensor([[0.0]]))[:, 0]
    assert q.tolist() == pytest.approx([0.58595, 1.58595], abs=1e-5)


# --------------------------------------------------------------------------
# Training properties
# --------------------------------------------------------------------------


def test_eta_zero_is_pure_behaviour_cloning():
    """η = 0 ⇒ α = 0 ⇒ the actor's update ignores the critic: two agents that differ only in
    their critic weights end with identical actors. With η = 1 they do not."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    for eta, same in ((0.0, True), (1.0, False)):
        a1, a2 = make_agent(eta, critic_seed=1), make_agent(eta, critic_seed=2)
        for agent in (a1, a2):
            agent.train_step(ds.sample(8, 4, torch.Generator().manual_seed(0)))
        p1 = torch.cat([p.flatten() for p in a1.actor.parameters()])
        p2 = torch.cat([p.flatten() for p in a2.actor.parameters()])
        assert torch.equal(p1, p2) == same
    # L_DC is what moves the actor: 30 steps on one batch with η = 0 more than halve it
    agent, b = make_agent(0.0), ds.sample(8, 4, torch.Generator().manual_seed(0))
    first = agent.train_step(b)["bc"].item()
    for _ in range(29):
        last = agent.train_step(b)["bc"].item()
    assert last < first / 2, (first, last)
    # --eta 0 is kept as 0, not replaced by the table's η (5 for maze2d-umaze); None means the table
    assert qdc.resolve(qdc.Config(eta=0.0), "maze2d-umaze", 0.0).eta == 0.0
    assert qdc.resolve(qdc.Config(), "maze2d-umaze", 0.0).eta == 5.0


def test_gradient_norm_clipping_applies_to_actor_and_critic():
    """Adam's first step moves each parameter by about lr·g/(|g| + 1e-8) = ±lr when |g| ≫ 1e-8.
    Clipping the gradient norm to 1e-12 makes every |g| ≪ 1e-8, so nothing moves by more than
    1e-3·lr; with clipping off (0) the largest move is lr."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    for clip, small in ((1e-12, True), (0.0, False)):
        agent = make_agent(1.0, lr=1e-3, critic_lr=1e-3, grad_clip=clip)
        before = {k: params(getattr(agent, k)) for k in ("actor", "critic")}
        agent.train_step(ds.sample(8, 4, torch.Generator().manual_seed(0)))
        for k in ("actor", "critic"):
            move = (params(getattr(agent, k)) - before[k]).abs().max().item()
            assert (move < 1e-6) if small else math.isclose(move, 1e-3, rel_tol=1e-2), (
                clip,
                k,
                move,
            )


def test_methods_are_presets_that_explicit_options_override():
    """qt is qdc with attention; bc has η = 0, no critic and one candidate; dc-select keeps the critic;
    dc is bc trained as DC's repository trains it. An option given explicitly wins over the preset;
    a bad combination is refused before training."""
    assert qdc.method_config("qt").mixer == "attention" and qdc.method_config("qdc").mixer == "conv"
    bc = qdc.method_config("bc")
    assert (bc.eta, bc.critic, bc.n_candidates, bc.critic_rtg) == (0.0, False, 1, False)
    assert (bc.lr, bc.lr_schedule, bc.grad_clip, bc.init, bc.eval_actor) == (
        3e-4,
        "cosine",
        None,
        "torch",
        "target",
    )
    assert qdc.method_config("dc-select").eta == 0.0 and qdc.method_config("dc-select").critic
    assert qdc.method_config("qt", n_heads=2).n_heads == 2
    with pytest.raises(ValueError, match="--no-critic leaves nothing"):
        qdc.check_config(qdc.method_config("dc", eta=1.0))
    with pytest.raises(ValueError, match="--method 'td3': use qdc or qt or dc or bc or dc-select"):
        qdc.check_config(qdc.method_config("td3"))
    # bc and dc condition on one target return: the first (highest) of the table
    assert qdc.resolve(bc, "maze2d-umaze", 0.0).targets == (300.0,)
    assert qdc.resolve(qdc.method_config("dc"), "maze2d-umaze", 0.0).targets == (300.0,)


# DC's recipe as beanie00/Decision-ConvFormer (commit 3db9b9e) writes it, in its folder gym/:
# (field, value, file:line). walkthrough.md and qdc.py's comments cite the same lines.
DC_RECIPE = (
    (
        "lr",
        1e-4,
        "readme-gym.md:30, the dc command's --learning_rate 0.0001 (experiment.py:222's 1e-3 "
        "is the argparse default)",
    ),
    (
        "weight_decay",
        1e-4,
        "experiment.py:223 --weight_decay 1e-4, handed to AdamW at utils.py:96-100",
    ),
    ("lr_schedule", "warmup", "utils.py:101-104, LambdaLR with min((steps+1)/warmup_steps, 1)"),
    ("warmup_steps", 10_000, "experiment.py:224 --warmup_steps 10000"),
    ("grad_clip", 0.25, "training/dc_trainer.py:23, clip_grad_norm_(..., .25)"),
    (
        "init",
        "dc",
        "models/decision_convformer.py:49-52 (nn.Conv1d mixers), 123-133 (_init_weights)",
    ),
    ("eval_actor", "online", "training/trainer.py:43-46, self.model.eval() before the eval fns"),
    ("batch_size", 64, "experiment.py:215 --batch_size 64"),
    ("mixer", "conv", "experiment.py:216 --model_type dc"),
    ("embed_dim", 128, "experiment.py:217 --embed_dim 128"),
    ("n_layers", 3, "experiment.py:218 --n_layer 3"),
    ("dropout", 0.1, "experiment.py:221 --dropout 0.1"),
    ("conv_window", 6, "experiment.py:234 --conv_window_size 6"),
    ("eta", 0.0, "training/dc_trainer.py:19, the loss is the action error alone: no Q term"),
    ("critic", False, "training/dc_trainer.py:19, the loss is the action error alone: no critic"),
)
# readme-gym.md:30, the dc command on hopper-medium: --K 8 --embed_dim 256
DC_HOPPER_MEDIUM = (("K", 8), ("embed_dim", 256))
# experiment.py:213 --K 20, DC's context elsewhere
DC_K = 20


def test_dc_is_trained_with_dc_repositorys_recipe():
    """--method dc's every setting equals the value DC's repository gives at the line DC_RECIPE
    cites; K is its default 20 (also the table's for maze2d-medium) except on hopper-medium, where
    its README's command takes K 8 and width 256. Without a critic nothing scores candidates: one
    candidate, the first target, no critic row. An explicit option still wins; bc keeps the table's K."""
    dc = qdc.method_config("dc", env="maze2d-medium")
    s = qdc.resolve(dc, "maze2d-medium", 0.0)
    for field, value, where in DC_RECIPE:
        assert getattr(s, field) == value, (
            f"{field}: {getattr(s, field)!r}, DC's {value!r} ({where})"
        )
    assert s.K == DC_K
    assert (s.n_candidates, s.critic_rtg, s.targets) == (1, False, (300.0,))
    hop = qdc.method_config("dc", env="hopper-medium")
    for field, value in DC_HOPPER_MEDIUM:
        assert getattr(qdc.resolve(hop, "hopper-medium", 0.0), field) == value, field
    assert qdc.method_config("dc", env="hopper-medium", K=20).K == 20
    bc = qdc.method_config("bc", env="hopper-medium")
    assert bc.K is None and qdc.resolve(bc, "hopper-medium", 0.0).K == 20
    qdc.check_config(dc)


def test_dc_learning_rate_warms_up_linearly_then_stays():
    """DC's schedule: step t (from 0) trains at lr·min((t+1)/W, 1). With W = 4 and lr 1e-4 the first
    six steps use 0.25, 0.5, 0.75, 1, 1, 1 × 1e-4; the cosine schedule at the same steps stays near 1e-4."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(0.0, lr=1e-4, lr_schedule="warmup", warmup_steps=4, critic=False)
    used = []
    for _ in range(6):
        used.append(agent.actor_opt.param_groups[0]["lr"])
        agent.train_step(ds.sample(8, 4, torch.Generator().manual_seed(0)))
    assert used == pytest.approx([0.25e-4, 0.5e-4, 0.75e-4, 1e-4, 1e-4, 1e-4], rel=1e-12)
    cos = make_agent(0.0, lr=1e-4)
    assert cos.actor_opt.param_groups[0]["lr"] == 1e-4


def test_dc_init_is_gpt2_in_the_blocks_and_conv1d_default_in_the_mixer():
    """init dc: the blocks' linear weights are N(0, 0.02) (std ≈ 0.02 over 8192 draws) with zero biases,
    the mixer's weights and biases U(±1/√L) (nn.Conv1d's default for a depthwise filter of L taps);
    the embeddings and head keep PyTorch's init, the same as init torch's from the same seed."""

    def actor(init):
        torch.manual_seed(0)
        return make_actor(3, 2, 50, embed_dim=32, n_layers=2, conv_window=4, init=init)

    dc, plain = actor("dc"), actor("torch")
    lin = dc.blocks[0].mlp[0]
    assert abs(lin.weight.std().item() - 0.02) < 0.001 and torch.count_nonzero(lin.bias) == 0
    mix = dc.blocks[1].mixer
    assert (
        mix.weight.abs().max() <= 0.5
        and mix.bias.abs().max() <= 0.5
        and torch.count_nonzero(mix.bias) > 0
    )
    assert abs(mix.weight.std().item() - 0.5 / math.sqrt(3)) < 0.02  # U(±b) has std b/√3, b = 1/√4
    assert (
        torch.count_nonzero(plain.blocks[1].mixer.bias) == 0
        and plain.blocks[0].mlp[0].weight.std() > 0.05
    )
    assert torch.equal(dc.embed_state.weight, plain.embed_state.weight)


def test_dc_trains_no_critic_at_all():
    """--method dc: a step leaves both critics and their targets untouched and reports no critic loss,
    while the actor learns; its α and Q term are 0."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(method="dc")
    before = {k: params(getattr(agent, k)) for k in ("critic", "critic_target", "actor")}
    out = agent.train_step(ds.sample(8, 4, torch.Generator().manual_seed(0)))
    assert (out["critic"].item(), out["q"].item(), out["alpha"].item()) == (0.0, 0.0, 0.0)
    assert torch.equal(params(agent.critic), before["critic"])
    assert torch.equal(params(agent.critic_target), before["critic_target"])
    assert not torch.equal(params(agent.actor), before["actor"])


def test_dc_select_trains_the_same_actor_as_bc():
    """With η = 0 the trained critic cannot reach the actor: bc and dc-select, from the same seed and
    batches (dropout on), end with bit-identical actors, so dc-select's rows differ from bc's (grid A's dc) by
    the inference rule alone. qdc (η = 5) from the same start does not."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    actors = {}
    for method in ("bc", "dc-select", "qdc"):
        agent = make_agent(5.0, method=method, dropout=0.1, ema_start=2)
        g = torch.Generator().manual_seed(0)
        for _ in range(4):
            agent.train_step(ds.sample(8, 4, g))
        actors[method] = params(agent.actor)
    assert torch.equal(actors["bc"], actors["dc-select"])
    assert not torch.equal(actors["bc"], actors["qdc"])


def test_target_policy_is_a_copy_then_an_ema():
    """Before ema_start, π_θ' equals the actor after every step; afterwards it moves by EMA
    only every ema_every steps, so it lags the actor."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(1.0, ema_start=3, ema_every=2)
    g = torch.Generator().manual_seed(0)

    def same():
        return all(
            torch.equal(p, q)
            for p, q in zip(agent.actor.parameters(), agent.actor_target.parameters())
        )

    agent.train_step(ds.sample(8, 4, g)), agent.train_step(ds.sample(8, 4, g))
    assert same()  # steps 1, 2 < ema_start: copies
    before = [p.clone() for p in agent.actor_target.parameters()]
    agent.train_step(ds.sample(8, 4, g))  # step 3: odd, no EMA update
    assert all(torch.equal(p, q) for p, q in zip(before, agent.actor_target.parameters()))
    agent.train_step(ds.sample(8, 4, g))  # step 4: EMA
    assert not same() and not all(
        torch.equal(p, q) for p, q in zip(before, agent.actor_target.parameters())
    )


def params(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def zero_(module):
    with torch.no_grad():
        for p in module.parameters():
            p.zero_()
    return module


def test_train_step_moves_the_targets_by_polyak_and_ema():
    """τ = 0.25, EMA decay 0.75 from step 1 on. From all-zero targets, one train_step leaves
    φ' = (1-τ)·0 + τ·φ = 0.25·φ and θ' = 0.75·0 + (1-0.75)·θ = 0.25·θ, with φ, θ after the step
    (1-τ or 1-decay in their place would give 0.75·φ, 0.75·θ)."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(1.0, tau=0.25, ema_decay=0.75, ema_start=1, ema_every=1)
    zero_(agent.critic_target), zero_(agent.actor_target)
    agent.train_step(ds.sample(8, 4, torch.Generator().manual_seed(0)))
    assert torch.allclose(params(agent.critic_target), 0.25 * params(agent.critic), atol=1e-7)
    assert torch.allclose(params(agent.actor_target), 0.25 * params(agent.actor), atol=1e-7)


def test_critic_update_bootstraps_from_the_target_policy_and_the_data_actions():
    """The critic's step depends on π_θ' (through â_t) and on the data's actions, never on the
    online actor: perturbing the online actor leaves the updated critic bit-identical;
    perturbing π_θ' changes it; the critics are evaluated at the batch's own actions."""
    b = window_batch([[1.0, 2, 4, 8], [0.0, 1, 0, 1]], [False, False])

    def critic_after(perturb=None):
        agent = make_agent(1.0, gamma=0.5)
        if perturb:
            with torch.no_grad():
                for p in getattr(agent, perturb).parameters():
                    p.add_(0.5)
        calls = []
        real = agent.critic.forward
        agent.critic.forward = lambda s, a, heads=2: calls.append(a) or real(s, a, heads)
        agent.critic_update(b)
        assert len(calls) == 1 and torch.equal(calls[0], b["actions"])
        return params(agent.critic)

    base = critic_after()
    assert torch.equal(critic_after("actor"), base)
    assert not torch.equal(critic_after("actor_target"), base)


def test_actor_q_term_uses_the_online_q1_and_alpha_over_the_data():
    """Online critics Q1 ≡ 2, Q2 ≡ 4; targets Q1' ≡ 3, Q2' ≡ 7; η = 3. Eq. (10):
    α = η / mean|Q1(s, a)| = 3 / 2 = 1.5; Eq. (9): L_Q = -α · mean Q1(s, π(τ)) = -1.5 · 2 = -3.
    (Q2 would give -6, the target critic -4.5.)"""
    b = window_batch([[1.0, 2, 4, 8]], [False])
    agent = make_agent(3.0)
    constant_critic(agent.critic, 2.0, 4.0), constant_critic(agent.critic_target, 3.0, 7.0)
    with torch.no_grad():
        q = agent.critic(b["states"], b["actions"])
    l_dc, l_q, alpha, _ = agent.actor_update(b, q)
    assert (alpha.item(), l_q.item()) == (1.5, -3.0)
    assert l_dc.item() > 0
    # α reads Q1 at the data's actions (QT's code: at π's), over real steps only: mask
    # (0, 1, 1, 1), Q1 at the data = (100, 3, -3, 3) → mean|Q1| = 9/3 = 3 → α = 3/3 = 1.0; at
    # π's actions (Q1 ≡ 2) it would be 1.5, with the padded 100 3 / 27.25
    b["mask"][0, 0] = 0
    q = torch.tensor([[[100.0, 3, -3, 3]], [[0.0, 0, 0, 0]]])
    assert agent.actor_update(b, q)[2].item() == 1.0


def test_train_step_reports_alpha_and_q_of_the_critic_before_its_step():
    """A whole step with online critics Q1 ≡ 2, Q2 ≡ 4 and η = 3: α and the data's mean Q1 are
    read from the critic before its own update (α = 3 / 2 = 1.5, q_mean = 2.0, exactly), and the
    actor's Q term after it: Adam's first step has moved Q1 by about its learning rate, so
    mean Q1(s, π(τ)) is no longer exactly 2 (the critic updates first, then the actor, as QT)."""
    b = window_batch([[1.0, 2, 4, 8]], [False])
    agent = make_agent(3.0)
    constant_critic(agent.critic, 2.0, 4.0)
    out = agent.train_step(b)
    assert out["alpha"].item() == 1.5 and out["q_mean"].item() == 2.0
    assert out["q_pi"].item() != 2.0 and abs(out["q_pi"].item() - 2.0) < 0.05


def test_actor_update_changes_only_the_actor():
    """The actor's step leaves both critics and both targets untouched (no gradient reaches
    the critic through Q(s, π(τ)))."""
    b = window_batch([[1.0, 2, 4, 8]], [False])
    agent = make_agent(1.0)
    before = {
        k: params(getattr(agent, k)) for k in ("critic", "critic_target", "actor_target", "actor")
    }
    with torch.no_grad():
        q = agent.critic(b["states"], b["actions"])
    agent.actor_update(b, q)
    for k in ("critic", "critic_target", "actor_target"):
        assert torch.equal(params(getattr(agent, k)), before[k]), k
    assert not torch.equal(params(agent.actor), before["actor"])


def test_training_lr_follows_qts_cosine_period():
    """lr_period T = 8: after n steps the LR is lr · ½(1 + cos(π·n/T)): n = 4 → ½·lr, n = 8 → 0,
    n = 12 → still 0 (min(n, T)). It does not depend on --steps."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(1.0, lr=1e-3, critic_lr=2e-3, lr_period=8)
    g = torch.Generator().manual_seed(0)
    for n in range(1, 13):
        agent.train_step(ds.sample(8, 4, g))
        # ½(1 + cos(π·min(n, 8)/8)) worked out: n = 2 → (1 + 1/√2)/2, 4 → ½, 8 and 12 → 0
        want = {2: 0.8535533905932737, 4: 0.5, 8: 0.0, 12: 0.0}.get(n)
        if want is not None:
            assert math.isclose(
                agent.actor_opt.param_groups[0]["lr"], 1e-3 * want, abs_tol=1e-12
            ), n
            assert math.isclose(
                agent.critic_opt.param_groups[0]["lr"], 2e-3 * want, abs_tol=1e-12
            ), n


def test_the_target_policy_is_built_without_dropout_even_where_no_critic_uses_it():
    """π_θ' is built in eval mode. DC has no critic, so nothing in training sets π_θ''s mode:
    after two steps at dropout 0.5 it still gives one action twice; the online actor, in
    train mode, does not (the dropout is live)."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(0.0, critic=False, dropout=0.5)
    g = torch.Generator().manual_seed(0)
    agent.train_step(ds.sample(8, 4, g)), agent.train_step(ds.sample(8, 4, g))
    b = ds.sample(8, 4, g)

    def act(m):
        return m(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])

    with torch.no_grad():
        assert torch.equal(act(agent.actor_target), act(agent.actor_target))
        assert agent.actor.training and not torch.equal(act(agent.actor), act(agent.actor))


def test_build_divides_training_rtg_by_the_scale(tmp_path):
    """Rewards (1, 2, 3), one episode: R̂ = (6, 5, 3); with --rtg-scale 4 the actor is trained on
    (1.5, 1.25, 0.75)."""
    import types

    p = tmp_path / "d.hdf5"
    with h5py.File(p, "w") as f:
        for k, v in tiny_arrays([1.0, 2.0, 3.0], ends=[2]).items():
            f[k] = v
    cfg = qdc.Config(rtg_scale=4.0, embed_dim=16, n_layers=1)
    ds, cfg = qdc.load_dataset(
        cfg, types.SimpleNamespace(path=str(p), name="d"), torch.device("cpu")
    )
    assert cfg.rtg_scale == 4.0 and ds.rtg.tolist() == [1.5, 1.25, 0.75]


# --------------------------------------------------------------------------
# §3.3 inference: candidate returns-to-go
# --------------------------------------------------------------------------
class RtgActor(nn.Module):
    """Stub actor whose action is tanh(current R̂): each candidate proposes a different action."""

    state_dim, act_dim, context_needed = 1, 1, 1

    def candidate_actions(self, rtg, states, actions, timesteps, mask, rtg_now):
        return torch.tanh(rtg_now)[..., None]


class KnownCritic(nn.Module):
    """Q1(s, a) = a, Q2(s, a) = 1 - a, so min(Q1, Q2) peaks at a = 0.5."""

    def forward(self, s, a):
        return torch.stack([a[..., 0], 1 - a[..., 0]])


def test_inference_picks_the_candidate_with_highest_min_q():
    """Candidates R̂ = (0.2, 0.55, 1.5) → actions tanh(·) = (0.197, 0.501, 0.905) →
    min(Q1, Q2) = (0.197, 0.499, 0.095): the second wins (Q1 alone would pick the third)."""
    ctx = dict(
        states=torch.zeros(1, 1, 1),
        actions=torch.zeros(1, 1, 1),
        timesteps=torch.zeros(1, 1, dtype=torch.long),
        mask=torch.ones(1, 1),
    )
    act, best, q = qdc.select_actions(
        RtgActor(), KnownCritic(), ctx, torch.tensor([[[0.2], [0.55], [1.5]]])
    )
    assert best.tolist() == [1]
    assert math.isclose(act.item(), math.tanh(0.55), rel_tol=1e-6)
    assert torch.allclose(
        q, torch.tensor([[math.tanh(0.2), 1 - math.tanh(0.55), 1 - math.tanh(1.5)]])
    )


def test_candidate_rtgs_targets_noise_and_critic_row():
    """Targets with current R̂ (3, 1) and history (5, 3), (2, 1); 5 candidates: rows 0-1 are the
    targets, rows 2-3 noisy copies of targets 0, 1 (only the current R̂ moves), row 4 the
    critic's estimate 7 (its history is target 0's)."""
    base = torch.tensor([[[5.0, 3.0], [2.0, 1.0]]])
    c = qdc.candidate_rtgs(base, torch.tensor([7.0]), 0.1, 5, torch.Generator().manual_seed(0))
    assert c.shape == (1, 5, 2)
    assert c[0, :2].tolist() == [[5, 3], [2, 1]]
    assert c[0, 2, 0] == 5 and c[0, 3, 0] == 2 and c[0, 2, 1] != 3 and c[0, 3, 1] != 1
    assert abs(c[0, 2, 1] - 3) < 0.5 and abs(c[0, 3, 1] - 1) < 0.5
    assert c[0, 4].tolist() == [5, 7]
    # the noise's standard deviation is noise_std: the same draws scale with it (0.2 gives twice
    # 0.1's deviation, 0 none), and over 10,000 noisy copies their spread is 0.1 within 5 %
    # (the estimate's own relative error is about 1/√(2·10⁴) = 0.7 %)

    def deviation(std, n=4):
        c = qdc.candidate_rtgs(base, None, std, n, torch.Generator().manual_seed(0))
        return c[0, 2:, 1] - base[0, :, 1].repeat(n // 2 - 1)

    assert torch.allclose(deviation(0.2), 2 * deviation(0.1))
    assert deviation(0.0).tolist() == [0, 0]
    assert deviation(0.1, n=10_002).std().item() == pytest.approx(0.1, rel=0.05)


@pytest.mark.parametrize(
    "n_layers, window, K", [(2, 3, 8), (3, 6, 20), (1, 2, 3), (4, 6, 10), (1, 6, 8), (2, 2, 5)]
)
def test_last_state_only_forward_equals_the_full_forward(n_layers, window, K):
    """last_only=True returns the full forward's action at the last state, padding included."""
    m = small_actor(n_layers=n_layers, window=window)
    w = random_window(B=3, K=K, seed=K)
    w["mask"][0, : K - 1] = 0  # one window with a single real step
    full = m(**w)[:, -1]
    assert torch.allclose(m(**w, last_only=True), full, atol=1e-5)


def candidate_windows(w, now):
    """Each history of window w [G, k] once per candidate, its current R̂ set to now [G, C]:
    the candidates' whole windows [G·C, k, ...] for the plain forward."""
    G, C = now.shape
    rows = {key: v.repeat_interleave(C, dim=0) for key, v in w.items()}
    rows["rtg"] = rows["rtg"].clone()
    rows["rtg"][:, -1] = now.reshape(G * C)
    return rows


@pytest.mark.parametrize("mixer", ["conv", "attention"])
@pytest.mark.parametrize(
    "n_layers, window, K", [(2, 3, 8), (3, 6, 6), (1, 2, 3), (2, 4, 5), (1, 6, 1), (2, 5, 2)]
)
def test_candidate_actions_are_each_candidates_last_state_action(mixer, n_layers, window, K):
    """candidate_actions runs the tokens before R̂_t once per history and R̂_t, s_t once per
    candidate; the result must be the plain last-state action of every candidate's own window,
    for either mixer, windows L whose L-1 is or is not a whole number of steps, a single-step
    context, and padded histories."""
    m = small_actor(mixer=mixer, n_layers=n_layers, window=window)
    w = random_window(B=3, K=K, seed=K + window)
    w["mask"][0, : K - 1] = 0  # one real step
    w["mask"][1, : K // 2] = 0
    now = torch.randn(3, 4, generator=torch.Generator().manual_seed(1))
    shared = m.candidate_actions(**w, rtg_now=now)
    plain = m(**candidate_windows(w, now), last_only=True).reshape(3, 4, -1)
    assert shared.shape == (3, 4, 2)
    assert torch.allclose(shared, plain, atol=1e-6)
    # and the candidates do differ: each one's own R̂_t reaches its action
    assert not torch.allclose(shared[:, 0], shared[:, 1], atol=1e-4)


def test_conv_mixer_last_positions_are_the_full_outputs_tail():
    """The conv mixer at its `last` positions only gives the full output's last positions (the
    token types counted from the window's start), for every split of 7 tokens."""
    torch.manual_seed(0)
    mix = qdc.CausalConvMixer(4, 5)
    nn.init.normal_(mix.bias)
    x, m = torch.randn(2, 7, 4), (torch.rand(2, 7, 1) > 0.3).float()
    full = mix(x, m)
    for last in range(1, 8):
        assert torch.equal(mix(x, m, last=last), full[:, 7 - last :])


@pytest.mark.parametrize("mixer", ["conv", "attention"])
@pytest.mark.parametrize("targets, C", [(1, 6), (2, 5), (3, 8), (2, 2)])
def test_shared_histories_change_no_choice(mixer, targets, C):
    """select_actions with candidate_rtgs' layout (candidate c continues base c % T) and
    bases = T gives the same actions, picks and Q's as with nothing shared, including C not a
    multiple of T (the padded slots are dropped) and C = T (no noisy copies)."""
    m = small_actor(mixer=mixer, n_layers=2, window=6, K=4)
    w = random_window(B=2, K=4, seed=9)
    w["mask"][1, :2] = 0
    ctx = {key: w[key] for key in ("states", "actions", "timesteps", "mask")}
    g = torch.Generator().manual_seed(2)
    base = torch.randn(2, targets, 4, generator=g)
    cand = qdc.candidate_rtgs(base, torch.tensor([0.3, -0.4]), 0.5, C, g)
    critic = qdc.TwinQ(3, 2)
    a0, best0, q0 = qdc.select_actions(m, critic, ctx, cand)
    a1, best1, q1 = qdc.select_actions(m, critic, ctx, cand, bases=targets)
    assert q1.shape == (2, C) and torch.allclose(q0, q1, atol=1e-6)
    assert torch.equal(best0, best1) and torch.allclose(a0, a1, atol=1e-6)
    # the scores are the critic's at each candidate's plain action
    plain = m(
        **candidate_windows(w, cand[:, :, -1]) | {"rtg": cand.reshape(2 * C, 4)}, last_only=True
    )
    s_t = w["states"][:, -1].repeat_interleave(C, dim=0)
    assert torch.allclose(q1, critic(s_t, plain).min(0).values.reshape(2, C), atol=1e-6)


def uncropped(actor, K):
    """A copy of `actor` that select_actions feeds the whole K-step history (its crop off)."""
    (actor := copy.deepcopy(actor)).context_needed = K
    return actor


@pytest.mark.parametrize(
    "n_layers, window, steps", [(2, 3, 2), (1, 6, 3), (2, 2, 2), (4, 3, 4), (1, 2, 1)]
)
def test_receptive_field_crop_gives_the_full_window_action(n_layers, window, steps):
    """N blocks of window L see N·(L-1)+1 tokens; the 3k-1 tokens up to s_t must cover them, so
    k = ⌈(N·(L-1)+2)/3⌉ steps: N=2, L=3 → 5 tokens, 2 steps; N=1, L=6 → 6 tokens, 3 steps (a
    multiple of 3 needs the extra step); N=2, L=2 → 3 tokens, 2 steps; N=4, L=3 → 9, 4; N=1, L=2 → 2, 1.
    Feeding only those steps gives the same action as the whole 8-step history."""
    m = small_actor(n_layers=n_layers, window=window)
    assert m.receptive_field == n_layers * (window - 1) + 1 and m.context_needed == steps
    torch.manual_seed(3)
    w = random_window(B=2, K=8)
    ctx = {k: w[k] for k in ("states", "actions", "timesteps", "mask")}
    cand = torch.randn(2, 4, 8)
    critic = qdc.TwinQ(3, 2)
    full, _, qf = qdc.select_actions(uncropped(m, 8), critic, ctx, cand)
    crop, _, qc = qdc.select_actions(m, critic, ctx, cand)
    assert torch.allclose(full, crop, atol=1e-5) and torch.allclose(qf, qc, atol=1e-5)


def test_context_never_exceeds_the_training_window_and_attention_sees_it_all():
    """K = 5 training steps: the conv crop (N = 3, L = 6 → 6 steps) is cut to the 5 steps training
    windows hold; attention always takes the whole window. Attention's last_only action is its
    full forward's last action, and select_actions gives the same with or without the crop."""
    assert small_actor(n_layers=3, window=6, K=5).context_needed == 5
    m = small_actor(mixer="attention", K=8)
    assert m.context_needed == 8
    w = random_window(B=2, K=8, seed=4)
    w["mask"][0, :5] = 0
    assert torch.allclose(m(**w, last_only=True), m(**w)[:, -1], atol=1e-6)
    ctx = {k: w[k] for k in ("states", "actions", "timesteps", "mask")}
    cand, critic = torch.randn(2, 4, 8), qdc.TwinQ(3, 2)
    full, _, _ = qdc.select_actions(uncropped(m, 8), critic, ctx, cand)
    crop, _, _ = qdc.select_actions(m, critic, ctx, cand)
    assert torch.allclose(full, crop, atol=1e-6)


class SeedRewardEnv:
    """Two-step episodes whose every reward equals the seed of their reset."""

    import gymnasium as _gym

    observation_space = _gym.spaces.Box(-1, 1, (1,))
    action_space = _gym.spaces.Box(-1, 1, (1,))

    def reset(self, seed=None):
        self.r, self.t = float(seed), 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), self.r, False, self.t == 2, {}

    def close(self):
        pass


class CountingEnv:
    """obs_t = (3 + t,), reward r_t = 2t + 1 (1, 3, 5, ...), episodes of 3 steps."""

    import gymnasium as _gym

    observation_space = _gym.spaces.Box(-10, 10, (1,))
    action_space = _gym.spaces.Box(-1, 1, (1,))

    def reset(self, seed=None):
        self.t = 0
        return np.array([3.0], np.float32), {}

    def step(self, action):
        r, self.t = 2 * self.t + 1, self.t + 1
        return (
            np.array([3.0 + self.t], np.float32),
            float(r),
            False,
            self.t == 3,
            {"success": self.t >= 2},
        )

    def close(self):
        pass


class RecordingActor(nn.Module):
    """Stub π_θ' that records what it is fed (the base histories and each base's candidates'
    current R̂) and in which mode, and proposes action 0.25."""

    state_dim, act_dim, context_needed = 1, 1, 2

    def __init__(self):
        super().__init__()
        self.seen = []

    def candidate_actions(self, rtg, states, actions, timesteps, mask, rtg_now):
        fed = dict(rtg=rtg, now=rtg_now, states=states, timesteps=timesteps, actions=actions)
        self.seen.append({key: v.clone() for key, v in fed.items()} | {"training": self.training})
        return torch.full((*rtg_now.shape, 1), 0.25)


def test_evaluation_acts_with_the_target_actor_or_the_online_one_without_dropout():
    """--eval-actor target (default) feeds π_θ' only; online feeds the trained actor, switched to
    eval mode for the episode (QT code) and back to training mode afterwards."""
    import types

    source = types.SimpleNamespace(make_env=CountingEnv, ref_min=None, ref_max=None)
    for who in ("target", "online"):
        agent = make_agent(
            **ONE_D,
            n_candidates=3,
            critic_rtg=False,
            eval_actor=who,
            rtg_scale=5.0,
            targets=(10.0,),
        )
        agent.actor, agent.actor_target = RecordingActor(), RecordingActor()
        qdc.evaluate(agent, source, (np.ones(1), 2 * np.ones(1)), episodes=1, seed=0)
        used, unused = (
            (agent.actor, agent.actor_target)
            if who == "online"
            else (agent.actor_target, agent.actor)
        )
        assert len(used.seen) == 3 and not unused.seen
        assert agent.actor.training and [fed["training"] for fed in used.seen] == [False] * 3
    with pytest.raises(ValueError, match="--eval-actor 'ema'"):
        qdc.check_config(qdc.Config(eval_actor="ema"))


def test_evaluation_feeds_scaled_returns_to_go_and_normalized_states():
    """Target 10, scale 5, state mean 1, std 2. Rewards 1, 3 come after steps 0, 1, so the base
    candidate's current R̂ is 10/5 = 2, then (10-1)/5 = 1.8, then (10-1-3)/5 = 1.2; the current
    state is (obs - 1)/2 = (3-1)/2 = 1, then 1.5, then 2; the timestep 0, 1, 2. The actor sees the
    last context_needed = 2 steps, so step 2 shows the history (1.8, 1.2) and (1.5, 2)."""
    import types

    source = types.SimpleNamespace(make_env=CountingEnv, ref_min=None, ref_max=None)
    agent = make_agent(**ONE_D, n_candidates=3, critic_rtg=False, rtg_scale=5.0, targets=(10.0,))
    agent.actor_target = RecordingActor()
    out = qdc.evaluate(agent, source, (np.ones(1), 2 * np.ones(1)), episodes=1, seed=0)
    assert out["return_mean"] == 1 + 3 + 5
    # the env reports success from its 2nd step on; every pick (ties: the first row) is target 10's
    assert (out["success_rate"], out["steps_to_goal"], out["chosen"]) == (
        1.0,
        2.0,
        {"10": 1.0, "critic": 0.0},
    )
    seen = agent.actor_target.seen
    # the one base history is the target's; its first candidate is the target itself
    assert [round(fed["rtg"][0, -1].item(), 5) for fed in seen] == [2.0, 1.8, 1.2]
    assert [round(fed["now"][0, 0].item(), 5) for fed in seen] == [2.0, 1.8, 1.2]
    assert [fed["states"][0, -1, 0].item() for fed in seen] == [1.0, 1.5, 2.0]
    assert [fed["timesteps"][0, -1].item() for fed in seen] == [0, 1, 2]
    assert seen[2]["rtg"][0].tolist() == pytest.approx([1.8, 1.2])
    assert seen[2]["states"][0, :, 0].tolist() == [1.5, 2.0]
    # the action taken (0.25) is in the history; the slot of the action still to choose is 0
    assert seen[2]["actions"][0, :, 0].tolist() == [0.25, 0.0]


def test_critic_candidate_is_q_minus_the_reward_just_received():
    """Q1' ≡ 7, Q2' ≡ 9: the critic's row (the last candidate) gets the current R̂
    (min Q'(s_{t-1}, a_{t-1}) - r_{t-1}) / scale = (7 - 1)/5 = 1.2 at step 1 and (7 - 3)/5 = 0.8 at step 2."""
    import types

    source = types.SimpleNamespace(make_env=CountingEnv, ref_min=None, ref_max=None)
    agent = make_agent(**ONE_D, n_candidates=3, critic_rtg=True, rtg_scale=5.0, targets=(10.0,))
    agent.actor_target = RecordingActor()
    constant_critic(agent.critic_target, 7.0, 9.0)
    qdc.evaluate(agent, source, (np.ones(1), 2 * np.ones(1)), episodes=1, seed=0)
    # one base, so its candidates are rows 0, 1, 2 and the critic's is the last
    assert [round(fed["now"][0, -1].item(), 5) for fed in agent.actor_target.seen[1:]] == [1.2, 0.8]


class StateCritic(nn.Module):
    """Q1(s, a) = 10·s + a, Q2 = Q1 + 1: min(Q1, Q2) = 10·s + a."""

    def forward(self, s, a):
        q1 = 10 * s[..., 0] + a[..., 0]
        return torch.stack([q1, q1 + 1])


def inference_history():
    """Two envs, k = 2 steps, two base targets. States (1, 3) and (2, 4), the current step last;
    env 0's previous action 0.5; the base targets' R̂ (2, 1) at the previous step, (1.8, 0.8) now."""
    rtg = torch.tensor([[2.0, 1.0], [1.8, 0.8]])
    return dict(
        states=torch.tensor([[[1.0], [3.0]], [[2.0], [4.0]]]),
        actions=torch.tensor([[[0.5], [0.0]], [[0.0], [0.0]]]),
        timesteps=torch.tensor([[0, 1], [0, 1]]),
        mask=torch.ones(2, 2),
        rtg=torch.stack([rtg, rtg]),
    )


def test_inference_step_offers_the_candidates_acts_and_updates_the_returns_to_go():
    """One step of the rule at t = 1 for env 0 (env 1 has finished), 4 candidates, scale 5, critic
    row estimate 0.7, the stub actor proposing 0.25 for every candidate (so the first row wins):
      candidates (R̂ history): (2, 1.8), (1, 0.8), (2, 1.8 + noise), and the critic's row (1, 0.7);
      action 0.25 into env 0's a_t slot, env 1's left at 0; env 0 earns r = 3;
      new base R̂: (1.8 - 3/5, 0.8 - 3/5) = (1.2, 0.2) for env 0, (1.8, 0.8) for env 1 (r = 0);
      new critic estimate (min Q'(s_t, a_t) - r) / 5: env 0 (10·3 + 0.25 - 3)/5 = 5.45,
      env 1 (10·4 + 0)/5 = 8.
    At t = 0 nothing has been earned yet: no critic row, the last row a noisy copy of target 2."""
    agent = make_agent(**ONE_D, n_candidates=4, rtg_scale=5.0, targets=(10.0, 5.0))
    agent.critic_target = StateCritic()
    actor = RecordingActor()
    taken = []

    def step_envs(actions):
        taken.append(actions.tolist())
        return np.array([3.0, 0.0])

    hist = inference_history()
    gen = torch.Generator().manual_seed(0)
    rtg, q_est, best, critic_row = qdc.inference_step(
        agent, actor, hist, torch.tensor([0.7, 0.9]), 1, torch.tensor([0]), step_envs, gen
    )
    fed = actor.seen[0]
    # each base history once (env 0's two), and its candidates' current R̂: base 0 has
    # candidates 0 and 2, base 1 has 1 and 3
    assert torch.allclose(fed["rtg"], torch.tensor([[2, 1.8], [1, 0.8]]))
    now = fed["now"]
    assert now.shape == (2, 2) and torch.isclose(now[0, 0], torch.tensor(1.8))
    assert 0 < abs(now[0, 1] - 1.8) < 0.5
    assert torch.allclose(now[1], torch.tensor([0.8, 0.7]))
    assert fed["states"][:, :, 0].tolist() == [[1, 3]] * 2
    assert fed["timesteps"].tolist() == [[0, 1]] * 2
    assert fed["actions"][:, :, 0].tolist() == [[0.5, 0]] * 2
    assert taken == [[[0.25]]] and hist["actions"][:, -1, 0].tolist() == [0.25, 0]
    assert torch.allclose(rtg, torch.tensor([[1.2, 0.2], [1.8, 0.8]]))
    assert torch.allclose(q_est, torch.tensor([5.45, 8.0]))
    assert best.tolist() == [0] and critic_row
    actor.seen.clear()
    gen = torch.Generator().manual_seed(0)
    out = qdc.inference_step(
        agent,
        actor,
        inference_history(),
        torch.tensor([0.7, 0.9]),
        0,
        torch.tensor([0]),
        step_envs,
        gen,
    )
    # the last candidate (3) is base 1's second: a noisy copy of target 2, not the critic's row
    last = actor.seen[0]["now"][1, 1].item()
    assert not out[3] and last != pytest.approx(0.7) and 0 < abs(last - 0.8) < 0.5


class ActionCritic(nn.Module):
    """Q1(s, a) = Q2(s, a) = a: the larger action always wins."""

    def forward(self, s, a):
        return torch.stack([a[..., 0], a[..., 0]])


def test_inference_step_scores_the_candidates_with_the_target_critics():
    """Two candidates, the base targets alone (n_candidates = T = 2: no noisy copy, no critic
    row), current R̂ (1.8, 0.8) in both envs; the stub actor proposes tanh(R̂) = (0.9468, 0.6640).
    The target critics (min(a, 1 - a): 0.0532, 0.3360) choose the second; the online ones (Q = a)
    would choose the first. So both envs act 0.6640, by Q_φ1', Q_φ2' as §3.3 says."""
    agent = make_agent(**ONE_D, n_candidates=2, rtg_scale=5.0, targets=(10.0, 5.0))
    agent.critic_target = KnownCritic()
    agent.critic = ActionCritic()
    taken = []

    def step_envs(actions):
        taken.append(actions[:, 0].tolist())
        return np.zeros(2)

    gen = torch.Generator().manual_seed(0)
    hist = inference_history()
    _, _, best, critic_row = qdc.inference_step(
        agent, RtgActor(), hist, None, 1, torch.tensor([0, 1]), step_envs, gen
    )
    assert best.tolist() == [1, 1] and not critic_row
    assert taken[0] == pytest.approx([math.tanh(0.8)] * 2)


def test_evaluation_normalized_score_mean_and_standard_error():
    """Episodes seeded 0 and 1 return 0 and 2. With REF_MIN -2 and REF_MAX 4 the normalized
    scores 100·(R + 2)/(4 + 2) are 33.33 and 66.67: mean 50, standard error std/√n = 23.57/√2 = 16.67."""
    import types

    source = types.SimpleNamespace(make_env=SeedRewardEnv, ref_min=-2.0, ref_max=4.0)
    agent = make_agent(**ONE_D, n_candidates=4, rtg_scale=1.0, targets=(1.0,))
    out = qdc.evaluate(agent, source, (np.zeros(1), np.ones(1)), episodes=2, seed=0)
    assert out["return_mean"] == 1.0 and out["length_mean"] == 2
    assert math.isclose(out["score"], 50.0) and math.isclose(out["score_se"], 100 / 6, rel_tol=1e-9)


# --------------------------------------------------------------------------
# A smoke run per mixer (the run's plumbing is checked in test_run.py)
# --------------------------------------------------------------------------


def tiny_config(tmp_path, path, **kw):
    args = dict(
        dataset=path,
        steps=30,
        batch_size=8,
        K=5,
        embed_dim=32,
        n_layers=1,
        eval_every=0,
        eval_episodes=1,
        log_every=10,
        n_candidates=8,
        out_dir=str(tmp_path),
    )
    return qdc.Config(**(args | kw))


@pytest.mark.parametrize("mixer", ["conv", "attention"])
def test_smoke_run_trains_evaluates_and_writes(tmp_path, tiny_maze, mixer):
    """30 steps on a tiny rebuilt maze, one evaluation episode, QDC (conv) and QT (attention):
    losses are finite, the run folder holds log.csv, summary.json and a checkpoint loadable with
    weights_only=True, which records the mixer."""
    out = qdc.main(tiny_config(tmp_path, tiny_maze, run_name="smoke", mixer=mixer))
    run = tmp_path / "smoke"
    assert {"log.csv", "summary.json", "checkpoint.pt"} <= set(os.listdir(run))
    assert out["origin"] == "rebuilt" and math.isfinite(out["final"]["score"])
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 30 and ckpt["config"]["steps"] == 30 and ckpt["config"]["mixer"] == mixer
    rows = (run / "log.csv").read_text().splitlines()
    assert len(rows) == 4 and all(math.isfinite(float(r.split(",")[2])) for r in rows[1:])
    last = dict(zip(rows[0].split(","), rows[-1].split(",")))
    # the final evaluation, logged: its score, how long it took, the episodes' mean length and
    # where the chosen candidates came from
    assert float(last["eval_score"]) == pytest.approx(out["final"]["score"])
    assert float(last["eval_seconds"]) > 0
    assert float(last["eval_length"]) == out["final"]["length_mean"] > 0
    shares = dict(kv.split(":") for kv in last["eval_chosen"].split())
    assert set(shares) == {f"{g:g}" for g in out["config"]["targets"]} | {"critic"}
    assert sum(map(float, shares.values())) == pytest.approx(1, abs=0.01)


def test_walkthrough_cites_only_names_that_exist():
    """Every qdc.py::NAME in walkthrough.md is defined in qdc.py, and every test_NAME it cites is a
    test function of the repository's test files (test_*.py here, in scripts/ and in data/)."""
    text = open(os.path.join(HERE, "walkthrough.md")).read()
    names = set(re.findall(r"qdc\.py::([A-Za-z_][A-Za-z_0-9]*)", text))
    assert names, "walkthrough.md cites no qdc.py names"
    missing = sorted(n for n in names if not hasattr(qdc, n))
    assert not missing, f"walkthrough.md cites {missing}, which qdc.py does not define"
    # names in the scripts and data/ (scripts/durable.py::DurableRun): top-level defs of that file
    for path, name in re.findall(r"((?:scripts|data)/\w+\.py)::([A-Za-z_]\w*)", text):
        with open(os.path.join(HERE, path)) as f:
            body = ast.parse(f.read()).body
        defined = {n.name for n in body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        assert name in defined, f"walkthrough.md cites {path}::{name}, which {path} does not define"
    cited = set(re.findall(r"\btest_\w+\b(?!\.py)", text))
    assert cited, "walkthrough.md cites no tests"
    tests = set()
    for folder in (HERE, os.path.join(HERE, "scripts"), os.path.join(HERE, "data")):
        for name in os.listdir(folder):
            if name.startswith("test_") and name.endswith(".py"):
                with open(os.path.join(folder, name)) as f:
                    tests |= set(re.findall(r"(?m)^def (test_\w+)\(", f.read()))
    missing = sorted(cited - tests)
    assert not missing, f"walkthrough.md cites {missing}, which no test file defines"


def test_resolve_keeps_given_options_and_fills_the_rest_from_the_tables():
    """maze2d-umaze in QT's tables: η 5, clip 20, K 20, period 100k, scale 10, targets (300, 200, 150, 100,
    50, 20). Given --targets 7,3 and --K 4 are kept (the targets as floats); without the critic only the
    first target is kept. A file outside the tables whose best return is 250: the default settings
    (η 1, clip 9, K 20, QT's period) and scale 250, target 250."""
    r = qdc.resolve(qdc.Config(), "maze2d-umaze", 0.0)
    assert (r.eta, r.grad_clip, r.K, r.lr_period, r.rtg_scale) == (5.0, 20, 20, 100_000, 10.0)
    assert r.targets == (300.0, 200.0, 150.0, 100.0, 50.0, 20.0)
    given = qdc.resolve(qdc.Config(targets=(7, 3), K=4), "maze2d-umaze", 0.0)
    assert (
        given.targets == (7.0, 3.0)
        and all(type(t) is float for t in given.targets)
        and given.K == 4
    )
    assert qdc.resolve(
        qdc.method_config("bc", targets=(7.0, 3.0)), "maze2d-umaze", 0.0
    ).targets == (7.0,)
    f = qdc.resolve(qdc.Config(), "my-file", 250.0)
    assert (f.eta, f.grad_clip, f.K, f.lr_period, f.rtg_scale, f.targets) == (
        1.0,
        9,
        20,
        qdc.T_QT,
        250.0,
        (250.0,),
    )


class HalfSuccessEnv:
    """Three-step episodes, reward 1 per step; from an even seed the env reports success from its
    2nd step on, from an odd seed never."""

    import gymnasium as _gym

    observation_space = _gym.spaces.Box(-1, 1, (1,))
    action_space = _gym.spaces.Box(-1, 1, (1,))

    def reset(self, seed=None):
        self.t, self.wins = 0, seed % 2 == 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return (
            np.zeros(1, np.float32),
            1.0,
            False,
            self.t == 3,
            {"success": self.wins and self.t >= 2},
        )

    def close(self):
        pass


def test_rollout_records_success_only_where_the_env_reports_it_and_score_summarizes_it():
    """rollout: episodes seeded 0 and 1 of HalfSuccessEnv reach the goal at step 2 and never: reached
    (2, -1); SeedRewardEnv reports no success, so reached is None (no success rate, not a rate of 0).
    score, by hand: returns (1, 3, 5, 7), reached (2, -1, 4, -1), picks (6, 2, 4) over targets (10, 5)
    and the critic's row, REF (1, 9):
      return mean 4, s.e. std(1, 3, 5, 7)/√4 = 2.5820/2 = 1.2910;  success 2/4 = 0.5;  steps to goal
      (2 + 4)/2 = 3 (the failures' -1 left out);  shares 6/12, 2/12, 4/12;  normalized (0, 25, 50, 75):
      mean 37.5, s.e. 32.275/2 = 16.137. Without success (reached None) score has no success keys."""
    agent = make_agent(**ONE_D, n_candidates=4, rtg_scale=1.0, targets=(1.0,))
    stats = (np.zeros(1), np.ones(1))
    out = qdc.rollout(agent, HalfSuccessEnv, stats, episodes=2, seed=0)
    assert out["reached"].tolist() == [2, -1] and out["returns"].tolist() == [3.0, 3.0]
    out = qdc.rollout(agent, SeedRewardEnv, stats, episodes=2, seed=0)
    assert out["reached"] is None and out["returns"].tolist() == [0.0, 2.0]
    import types

    out = dict(
        returns=np.array([1.0, 3.0, 5.0, 7.0]),
        lengths=np.array([3, 3, 3, 3]),
        reached=np.array([2, -1, 4, -1]),
        chosen=np.array([6.0, 2.0, 4.0]),
    )
    res = qdc.score(out, types.SimpleNamespace(ref_min=1.0, ref_max=9.0), (10.0, 5.0))
    assert (res["return_mean"], res["length_mean"], res["episodes"]) == (4.0, 3.0, 4)
    assert res["return_se"] == pytest.approx(1.2910, abs=1e-4)
    assert (res["success_rate"], res["steps_to_goal"]) == (0.5, 3.0)
    assert res["chosen"] == pytest.approx({"10": 0.5, "5": 1 / 6, "critic": 1 / 3})
    assert res["score"] == 37.5 and res["score_se"] == pytest.approx(16.137, abs=1e-3)
    res = qdc.score(
        dict(out, reached=None), types.SimpleNamespace(ref_min=None, ref_max=None), (10.0, 5.0)
    )
    assert not {"success_rate", "steps_to_goal", "score", "score_se"} & set(res)


def test_every_evaluation_of_a_run_starts_from_the_same_states():
    """Episode i of every evaluation of seed s starts from env seed 10000 + 1000·s + i: the same at
    every step (a curve moves with the policy, not with its start states), the same for every method at
    one seed, and no two training seeds share one (up to the 1000 episodes check_config allows)."""
    assert qdc.eval_seed(0) == 10_000 and qdc.eval_seed(2) == 12_000
    firsts = {qdc.eval_seed(s) + i for s in range(3) for i in range(1000)}
    assert len(firsts) == 3000


def test_bf16_losses_match_fp32_within_two_percent():
    """One training step on the same tiny batch from the same weights, with and without bf16
    autocast: the BC and critic losses agree within 2 % (bf16 keeps 8 bits of mantissa)."""
    ds = qdc.Dataset(tiny_arrays(list(range(24)), ends=[11, 23]))
    out = {}
    for bf16 in (False, True):
        agent = make_agent(1.0, bf16=bf16)
        out[bf16] = agent.train_step(ds.sample(16, 4, torch.Generator().manual_seed(0)))
    for key in ("bc", "critic"):
        assert math.isclose(out[True][key].item(), out[False][key].item(), rel_tol=0.02), key


def test_bf16_candidate_scores_and_targets_are_fp32():
    """Under bf16 autocast, Q values near 300 are spaced 2.0 apart. Candidates R̂ = (0.2, 0.55)
    propose tanh(R̂) = (0.197, 0.501); Q(s, a) = 300 + a: in bf16 both round to 300 and tie, in
    fp32 the second wins (300.501). The Eq. (8) target of a bf16 agent keeps V_t = min(300.3, 301)
    = 300.3 exactly (bf16 would give 300)."""

    class LinearCritic(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(1, 2)
            with torch.no_grad():
                self.lin.weight.fill_(1.0), self.lin.bias.copy_(torch.tensor([300.0, 301.0]))

        def forward(self, s, a):
            return self.lin(a).movedim(-1, 0)

    ctx = dict(
        states=torch.zeros(1, 1, 1),
        actions=torch.zeros(1, 1, 1),
        timesteps=torch.zeros(1, 1, dtype=torch.long),
        mask=torch.ones(1, 1),
    )
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a = torch.tanh(torch.tensor([[0.2], [0.55]]))
        assert LinearCritic()(None, a)[0].tolist() == [300.0, 300.0]  # bf16 ties them
        _, best, q = qdc.select_actions(
            RtgActor(), LinearCritic(), ctx, torch.tensor([[[0.2], [0.55]]])
        )
    assert best.tolist() == [1] and q.dtype == torch.float32
    agent = make_agent(1.0, bf16=True, gamma=0.5)
    constant_critic(agent.critic_target, 300.3, 301.0)
    q_hat = agent.critic_targets(window_batch([[0.0, 0, 0, 0]], [False]))
    assert q_hat.dtype == torch.float32 and math.isclose(q_hat[0, -1].item(), 300.3, rel_tol=1e-6)
    assert math.isclose(q_hat[0, 0].item(), 300.3 / 8, rel_tol=1e-6)
