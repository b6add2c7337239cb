"""Is the critic sound on this data? Train qdc.py's twin critics alone, with the data's own next
actions in the bootstrap (n-step SARSA: â_t := a_t, so Q estimates the behaviour policy's
value, which the data measures directly), and compare Q(s, a) with the discounted Monte-Carlo
returns of windows from trajectories held out of training.

    python scripts/critic_check.py --env maze2d-umaze --steps 3000

Prints, every --every steps: the critic loss, and on held-out positions the mean MC return,
the mean Q, their correlation and the mean absolute error. MC returns run to a terminal, or
through a timeout where the stream goes on without a reset (Maze2D); positions within 200
steps before a reset, or 500 before the stream's end, are left out (γ^200 = 0.13).
"""

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import data  # noqa: E402
import qdc  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="maze2d-umaze")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--K", type=int, default=20)
    ap.add_argument(
        "--held-out", type=float, default=0.05, help="fraction of trajectories held out"
    )
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.manual_seed(a.seed)
    arrays = data.load_d4rl(data.resolve(a.env).path)
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"]) + 1
    ends = np.unique(np.append(ends, len(arrays["rewards"])))
    starts = np.concatenate([[0], ends[:-1]])
    rng = np.random.default_rng(a.seed)
    held = rng.random(len(starts)) < a.held_out

    def rows(sel):
        return np.concatenate([np.arange(s, e) for s, e in zip(starts[sel], ends[sel])])

    train_rows, test_rows = rows(~held), rows(held)
    # Discounted MC return of every row. A terminal ends the sum. A timeout ends it only where
    # the stream jumps to a new episode (a reset); where the next state continues the motion (as
    # in Maze2D, whose timeouts only change the planner's waypoint) the MDP goes on, and so does G.
    r, obs = arrays["rewards"], arrays["observations"]
    step_size = np.median(np.abs(np.diff(obs[:10_000], axis=0)).max(1))
    gamma, mc, keep = 0.99, np.zeros(len(r)), np.ones(len(r), bool)
    g = 0.0
    for j in range(len(r) - 1, -1, -1):
        if arrays["terminals"][j]:
            g = 0.0
        elif (
            arrays["timeouts"][j]
            and j + 1 < len(r)
            and np.abs(obs[j + 1] - obs[j]).max() > 3 * step_size
        ):
            g = 0.0
            keep[max(0, j - 199) : j + 1] = False  # truncated there: MC biased low
        g = r[j] + gamma * g
        mc[j] = g
    keep[-500:] = False  # the stream's own end
    test_rows = test_rows[keep[test_rows]]
    ds = qdc.Dataset({k: v[train_rows] for k, v in arrays.items()})  # train on the rest only
    state_test = torch.as_tensor((arrays["observations"][test_rows] - ds.state_mean) / ds.state_std)
    act_test = torch.as_tensor(arrays["actions"][test_rows])
    critic = qdc.TwinQ(ds.state_dim, ds.act_dim)
    target = qdc.TwinQ(ds.state_dim, ds.act_dim)
    target.load_state_dict(critic.state_dict())
    opt = torch.optim.Adam(critic.parameters(), 3e-4, foreach=True)
    g = torch.Generator().manual_seed(a.seed)
    print(
        f"{a.env}: {len(train_rows)} training rows, {len(test_rows)} held-out positions "
        f"({held.sum()} of {len(starts)} trajectories held out)"
    )
    for step in range(1, a.steps + 1):
        b = ds.sample(a.batch_size, a.K, g)
        with torch.no_grad():  # Eq. (8) with the data's a_t in place of π_θ'(τ)_t: n-step SARSA
            q_next = target(b["states"][:, -1], b["actions"][:, -1]).min(0).values
            v_t = torch.where(b["terminal"], b["rewards"][:, -1], q_next)
            q_hat = qdc.nstep_targets(b["rewards"], v_t, gamma)
        loss = qdc.critic_loss(critic(b["states"], b["actions"]), q_hat, b["mask"], b["terminal"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        qdc.polyak_update(target, critic, 0.005)
        if step % a.every == 0 or step == a.steps:
            with torch.no_grad():
                q = critic(state_test, act_test).min(0).values.numpy()
            m = mc[test_rows]
            print(
                f"step {step:>6} | critic loss {loss.item():.4g} | held-out: MC {m.mean():.2f}, "
                f"Q {q.mean():.2f}, corr {np.corrcoef(q, m)[0, 1]:.3f}, |Q - MC| {np.abs(q - m).mean():.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
