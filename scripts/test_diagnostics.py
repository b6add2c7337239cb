"""The diagnostic scripts' arithmetic: grad_balance.py on a tiny agent (the Q term is α·Q̄ with
α = η / mean|Q|, Eq. 10, so its gradient is linear in η while BC's does not depend on it), and
critic_on_policy.py's discounted returns by hand, maze_cells.py's cells, shares and crossings by hand."""

import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import critic_on_policy  # noqa: E402
import grad_balance  # noqa: E402
import maze_cells  # noqa: E402

import qdc  # noqa: E402


def test_doubling_eta_doubles_the_gradient_ratio_and_keeps_the_cosine():
    """Same weights, batches and dropout draws, η 1 then 2: every |∇ Q term| / |∇ L_DC| doubles
    and every cosine stays. (A script that took both gradients from one term would give ratio 1
    and cosine 1 at every η.)"""
    n, ends = 24, (11, 23)
    obs = np.stack([np.arange(n), 10 * (np.arange(n) > 11)], 1).astype(np.float32)
    ds = qdc.Dataset(
        dict(
            observations=obs,
            actions=(np.arange(n, dtype=np.float32)[:, None] % 7) / 10,
            rewards=np.ones(n, np.float32),
            terminals=np.isin(np.arange(n), ends),
            timeouts=np.zeros(n, bool),
        )
    )
    out = {}
    for eta in (1.0, 2.0):
        cfg = qdc.Config(
            embed_dim=16,
            n_layers=1,
            conv_window=3,
            eta=eta,
            grad_clip=9.0,
            K=4,
            rtg_scale=10.0,
            targets=(5.0,),
            lr_period=qdc.T_QT,
        )
        torch.manual_seed(0)
        agent = qdc.QDC(cfg, 2, 1, 50, torch.device("cpu"))
        out[eta] = grad_balance.balance(agent, ds, cfg, batch_size=8, batches=3, seed=1)
    (r1, c1), (r2, c2) = out[1.0], out[2.0]
    assert len(r1) == 3 and all(r > 0 for r in r1) and any(abs(r - 1) > 1e-3 for r in r1)
    assert r2 == pytest.approx([2 * r for r in r1], rel=1e-5)
    assert c2 == pytest.approx(c1, abs=1e-5) and all(-1 <= c <= 1 for c in c1)


def test_saturation_counts_components_at_the_bounds_on_kept_steps_only():
    """Two windows of two steps, two action components: the kept steps hold 1.0, 0.5, -0.995,
    0.2, 0.99, -1.0 (the last step of window 2 is padding, its 1.0s not counted). |a| > 0.99:
    1.0, -0.995 and -1.0 (0.99 itself is not beyond it): 3 of 6."""
    actions = torch.tensor([[[1.0, 0.5], [-0.995, 0.2]], [[0.99, -1.0], [1.0, 1.0]]])
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    assert grad_balance.saturated(actions, mask) == pytest.approx(0.5)
    assert grad_balance.saturated(actions, mask, at=0.4) == pytest.approx(5 / 6)


def test_on_policy_returns_by_hand():
    """Rewards (1, 0, 2), γ = ½. Ended in a terminal: G = (1 + 0 + ½·½·2, 0 + ½·2, 2) = (1.5, 1, 2),
    every position counted, B = G. Cut by the time limit, critic's last value 4, --min-tail 2:
    only t with T - t >= 2 (t = 0, 1), B_t = G_t + γ^(3-t)·4 = (1.5 + 0.5, 1 + 1) = (2, 2)."""
    keep, g, b = critic_on_policy.targets([1.0, 0.0, 2.0], True, 4.0, 0.5, 2)
    assert keep.tolist() == [0, 1, 2] and g.tolist() == [1.5, 1.0, 2.0] == b.tolist()
    keep, g, b = critic_on_policy.targets([1.0, 0.0, 2.0], False, 4.0, 0.5, 2)
    assert keep.tolist() == [0, 1] and g.tolist() == [1.5, 1.0] and b.tolist() == [2.0, 2.0]
    keep, _, _ = critic_on_policy.targets(
        [1.0, 0.0, 2.0], False, 4.0, 0.5, 5
    )  # no position has the tail
    assert keep.tolist() == []


def test_after_arrival_by_hand():
    """At the goal after steps 2, 4 and 5 of six (not 3): it arrives at step 2, and of the four steps
    from there it is at the goal in 3 (75 %). Their actions have norms 1, 0, 0.5, 1 (mean 0.625)
    and their speeds are 1, 2, 3, 4 (mean 2.5); the two steps before arrival do not count."""
    success = [False, False, True, False, True, True]
    actions = [[9.0, 9.0], [9.0, 9.0], [0.6, 0.8], [0.0, 0.0], [0.3, 0.4], [0.0, 1.0]]
    speeds = [9.0, 9.0, 1.0, 2.0, 3.0, 4.0]
    t, held, act, speed = critic_on_policy.after_arrival(success, actions, speeds)
    assert (
        t == 2
        and held == pytest.approx(0.75)
        and act == pytest.approx(0.625)
        and speed == pytest.approx(2.5)
    )
    t, held, _, _ = critic_on_policy.after_arrival([False] * 3, actions[:3], speeds[:3])
    assert t is None and np.isnan(held)


def test_maze_cells_puts_each_state_in_its_cell_and_counts_moves_across_a_region():
    """umaze is 5 × 5: cell (r, c) spans x in [c − 2.5, c − 1.5), y in (1.5 − r, 2.5 − r]. So (−1.2, 1.3)
    is cell (1, 1), (−0.5, 1.5) lies on the left edge of column 2 and the top edge of row 1: (1, 2),
    (0.2, 0.6) is (1, 2) and (0.9, 0.1) is (2, 3). The four rows visit (1, 1), (1, 2), (1, 2), (2, 3):
    shares 1/4, 1/2, 1/4; the region {(1, 2)} is entered once and left once, {(1, 1), (2, 3)} left
    once (row 0 to 1) and entered once (row 2 to 3)."""
    from data import maze2d

    shape = maze2d.MAZES["umaze"].shape
    cells = maze_cells.cells_of([[-1.2, 1.3], [-0.5, 1.5], [0.2, 0.6], [0.9, 0.1]], shape)
    assert cells.tolist() == [[1, 1], [1, 2], [1, 2], [2, 3]]
    share = maze_cells.shares(cells, shape)
    assert share[1, 1] == 0.25 and share[1, 2] == 0.5 and share[2, 3] == 0.25 and share.sum() == 1.0
    assert maze_cells.crossings(cells, {(1, 2)}) == (1, 1)
    assert maze_cells.crossings(cells, {(1, 1), (2, 3)}) == (1, 1)
    assert maze_cells.crossings(cells, {(3, 3)}) == (0, 0)


def test_maze_cells_start_cells_reset_episode_i_from_seed_plus_i():
    """--starts 100 2: episodes 0 and 1 reset from env seeds 100 and 101; a stand-in env starts them
    at (−1.2, 1.3) and (0.9, 0.1), umaze's cells (1, 1) and (2, 3) (the test above)."""
    from data import maze2d

    seen = []
    xy = {100: [-1.2, 1.3, 0.0, 0.0], 101: [0.9, 0.1, 0.0, 0.0]}

    class Env:
        def reset(self, seed):
            seen.append(seed)
            return np.array(xy[seed]), {}

    shape = maze2d.MAZES["umaze"].shape
    assert maze_cells.start_cells(Env(), 100, 2, shape) == [(1, 1), (2, 3)]
    assert seen == [100, 101]
