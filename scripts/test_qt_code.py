"""scripts/qt_code.py: each of QT's code's departures from the paper's equations does what it says,
and none of them is on in qdc.py (the paper)."""

import functools
import math
import os
import sys

import pytest
import torch
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
import qt_code  # noqa: E402

import qdc  # noqa: E402
import test_qdc  # noqa: E402
from test_qdc import constant_critic, params, tiny_arrays, window_batch  # noqa: E402

# test_qdc's tiny agent, with QT code's config and agent
make_agent = functools.partial(
    test_qdc.make_agent, config_type=qt_code.QTCodeConfig, agent_type=qt_code.QTCodeQDC
)


def test_qt_code_names_parse_and_unknown_ones_are_refused():
    assert qt_code.names("") == set()
    assert (
        qt_code.names("all")
        == set(qt_code.QT_CODE)
        == {"q-norm", "state-loss", "init", "adam-l2", "target-policy"}
    )
    assert qt_code.names(" init, adam-l2 ") == {"init", "adam-l2"}
    qt_code.QTCodeConfig(qt_code="all")
    with pytest.raises(ValueError, match="--qt-code 'init,adam'.*unknown adam; use all or"):
        qt_code.QTCodeConfig(qt_code="init,adam")


def test_qt_q_norm_takes_one_head_over_the_other_heads_mean_abs_q_at_pi():
    """Online Q1 ≡ 2, Q2 ≡ -4 at every (s, a); η = 3. QT code: head j at π over the other's E|Q(s, π)|:
    j = 1: α = 3/4, L_Q = -¾·2 = -1.5;  j = 2: α = 3/2, L_Q = -1.5·(-4) = 6.
    (Eq. 10 at the data's Q1 ≡ 2 gives α = 1.5 and L_Q = -3 every time.) The head is drawn
    from torch's generator: over 40 steps both heads come up."""
    b = window_batch([[1.0, 2, 4, 8]], [False])
    agent = make_agent(3.0, qt_code="q-norm")
    constant_critic(agent.critic, 2.0, -4.0)
    q = torch.full((2, 1, 4), 2.0)  # the data's Q: unused by this form
    seen = set()
    torch.manual_seed(0)
    for _ in range(40):
        constant_critic(agent.critic, 2.0, -4.0)
        _, l_q, alpha, q_pi = agent.actor_update(b, q)
        seen.add((alpha.item(), l_q.item(), q_pi.item()))
    assert seen == {(0.75, -1.5, 2.0), (1.5, 6.0, -4.0)}


def test_qt_state_loss_predicts_the_next_state_from_the_action_token():
    """next_state_loss, K = 3, one state dim, mask (0, 1, 1): only i = 1 has a real s_{i+1}:
    (ŝ_2 - s_2)² = (2 - 3)² = 1 (the padded i = 0 and the last i = 2 are left out; s_1 = 0 in
    the place of s_2 would give 4)."""
    s_pred = torch.tensor([[[100.0], [2.0], [-50.0]]])
    states = torch.tensor([[[7.0], [0.0], [3.0]]])
    assert qt_code.next_state_loss(s_pred, states, torch.tensor([[0.0, 1, 1]])).item() == 1.0
    # The prediction at step i comes from the a_i token: it sees s_i, a_i, not s_{i+1}
    torch.manual_seed(0)
    cfg = qdc.Config(embed_dim=16, n_layers=2, conv_window=3, dropout=0.0, K=4)
    net = qt_code.QTActor(cfg, 2, 1, 50, state_head=True)
    b = window_batch([[1.0, 2, 4, 8]], [False])

    def args(st, ac):
        return (b["rtg"], st, ac, b["timesteps"], b["mask"])

    a, s_next = net(*args(b["states"], b["actions"]), next_states=True)
    assert a.shape == (1, 4, 1) and s_next.shape == (1, 4, 2)
    assert torch.equal(a, net(*args(b["states"], b["actions"])))  # the actions are unchanged by it
    st, ac = b["states"].clone(), b["actions"].clone()
    st[:, 2] += 1.0
    assert torch.equal(net(*args(st, ac), next_states=True)[1][:, :2], s_next[:, :2])
    ac[:, 1] += 1.0
    assert not torch.equal(net(*args(b["states"], ac), next_states=True)[1][:, 1], s_next[:, 1])
    # and the actor's step trains the state head only with state-loss on
    for on in (False, True):
        agent = make_agent(1.0, qt_code="state-loss" if on else "")
        assert (agent.actor.predict_state is not None) == on
        if on:
            w = agent.actor.predict_state.weight.clone()
            agent.actor_update(b, agent.critic(b["states"], b["actions"]).detach())
            assert not torch.equal(w, agent.actor.predict_state.weight)


def test_qt_init_is_gpt2s_inside_the_blocks_only():
    """init: every Linear in the blocks N(0, 0.02) with zero bias; embeddings and head as PyTorch's."""
    torch.manual_seed(0)
    cfg = qdc.Config(K=20, embed_dim=64, n_layers=2, mixer="attention")
    plain = qdc.ConvFormer(cfg, 3, 2, 50)
    torch.manual_seed(0)
    gpt2 = qt_code.QTActor(cfg, 3, 2, 50, gpt2=True)
    for name in ("embed_state", "embed_time", "head"):
        assert torch.equal(getattr(plain, name).weight, getattr(gpt2, name).weight), name
    lin = [m for m in gpt2.blocks.modules() if isinstance(m, nn.Linear)]
    assert len(lin) == 2 * 4  # qkv, proj, two FFN layers per block
    w = torch.cat([m.weight.flatten() for m in lin])
    assert abs(w.std().item() - 0.02) < 0.001 and abs(w.mean().item()) < 0.001
    assert all(not m.bias.any() for m in lin)
    assert any(m.bias.any() for m in plain.blocks.modules() if isinstance(m, nn.Linear))


@pytest.mark.parametrize("code", ["", "adam-l2"])
def test_qt_adam_l2_decays_through_the_gradient_and_adamw_beside_it(code):
    """One step with zero loss gradient, lr 0.1, decay 0.5, from θ = 2. AdamW (DC): θ·(1 - lr·λ) = 1.9.
    Adam with L2 (QT): the gradient is λθ = 1, and Adam's first step is lr·sign(g): θ = 1.9 too,
    so θ = -3 tells them apart: AdamW -3·0.95 = -2.85, Adam-L2 -3 + 0.1 = -2.9."""
    agent = make_agent(1.0, qt_code=code, lr=0.1, weight_decay=0.5)
    p = agent.actor.head.bias
    with torch.no_grad():
        p.fill_(-3.0)
    for q in agent.actor.parameters():
        q.grad = torch.zeros_like(q)
    agent.actor_opt.step()
    assert math.isclose(p.item(), -2.9 if code else -2.85, rel_tol=1e-5)


def test_qt_target_policy_keeps_its_initial_weights_and_dropout():
    """target-policy: before ema_start π_θ' stays as built (not a copy of the actor) and its
    dropout is on in the critic's target (two calls differ), off for evaluation afterwards."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    b = window_batch([[1.0, 2, 4, 8]], [False])
    for on in (False, True):
        agent = make_agent(1.0, qt_code="target-policy" if on else "", ema_start=3, dropout=0.5)
        start = params(agent.actor_target)
        g = torch.Generator().manual_seed(0)
        agent.train_step(ds.sample(8, 4, g)), agent.train_step(ds.sample(8, 4, g))
        assert torch.equal(params(agent.actor_target), start if on else params(agent.actor))
        assert torch.equal(agent.critic_targets(b), agent.critic_targets(b)) != on
        assert not agent.actor_target.training


@pytest.mark.parametrize("code", ["", "adam-l2"])
def test_qt_adam_l2s_optimizer_follows_the_cosine_schedule(code):
    """adam-l2 replaces the actor's optimizer; the LR schedule must step the new one: with lr 1e-3 and
    period T = 8, after 4 steps the actor trains at lr·½(1 + cos(π·4/8)) = 0.5e-3, as AdamW does."""
    ds = qdc.Dataset(tiny_arrays(list(range(12)), ends=[5, 11]))
    agent = make_agent(1.0, qt_code=code, lr=1e-3, lr_period=8)
    assert isinstance(agent.actor_opt, torch.optim.AdamW) == (not code)
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        agent.train_step(ds.sample(8, 4, g))
    assert math.isclose(agent.actor_opt.param_groups[0]["lr"], 0.5e-3, rel_tol=1e-9)


def test_qt_adam_l2_keeps_the_schedule_the_config_asks_for():
    """adam-l2 swaps the optimizer, not the schedule: with DC's warmup over 4 steps and lr 1e-4, the
    first step trains at 1e-4 · 1/4 (the cosine would give 1e-4)."""
    agent = make_agent(1.0, qt_code="adam-l2", lr=1e-4, lr_schedule="warmup", warmup_steps=4)
    assert isinstance(agent.actor_opt, torch.optim.Adam) and not isinstance(
        agent.actor_opt, torch.optim.AdamW
    )
    assert agent.actor_opt.param_groups[0]["lr"] == pytest.approx(0.25e-4, rel=1e-12)
