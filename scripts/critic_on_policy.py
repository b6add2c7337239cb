"""Does the critic know what the policy's own actions are worth, and what does it ask for? The actor's Q term (Eq. 9)
climbs Q(s, π(s)); that helps only where the critic is right about the actions π takes, which
the data need not contain. This runs a checkpoint's policy with its own inference rule (as
`--eval-only` does, on the same evaluation seeds), records every step, and compares the
critic's Q on the actions taken with the discounted return the episode then collected:

    G_t = Σ_{k=t}^{T-1} γ^{k-t} r_k                           (the rewards seen)
    B_t = G_t + γ^{T-t} · min Q'(s_{T-1}, a_{T-1})            (a time-limit cut, tail bootstrapped)

An episode that ends in a terminal has B_t = G_t exactly. One cut by the time limit would have
gone on, so G_t is a lower bound there; B_t fills the missing tail with the critic's own last
value, whose error is damped by γ^{T-t}. Only positions with T - t >= --min-tail (default
200, γ^200 = 0.13) of a cut episode are counted. Printed: Q1 (what the Q term maximizes) and
min Q' (what scores the candidates) against G and B, their mean bias and their correlation;
and, for any checkpoint (one trained without a critic too), the return and the discounted
return G_0 from the start: what the critic's objective sees against what the score counts.
Where the env reports `success` (Maze2D), also when the episodes reach the goal and how they
behave after it: the fraction of the remaining steps at the goal, the mean action norm |a| and
the mean speed |v| (the observation's last two entries) after arrival.

    python scripts/critic_on_policy.py RUN/checkpoint.pt [--episodes 10] [--min-tail 200] [--per-episode]
"""

import argparse
import json
import os
import sys

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import durable  # noqa: E402

import qdc  # noqa: E402


def discounted_tails(rewards, gamma: float) -> np.ndarray:
    """G_t = Σ_{k>=t} γ^{k-t} r_k for every t of one episode."""
    out, g = np.zeros(len(rewards)), 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def targets(rewards, terminated: bool, q_last: float, gamma: float, min_tail: int):
    """(positions counted, G_t, B_t) of one episode; see the module's docstring."""
    T = len(rewards)
    g = discounted_tails(np.asarray(rewards, np.float64), gamma)
    if terminated:
        return np.arange(T), g, g
    keep = np.arange(max(T - min_tail + 1, 0))
    return keep, g[keep], g[keep] + gamma ** (T - keep) * q_last


def after_arrival(success, actions, speeds):
    """One episode: (first step at the goal, or None; the fraction of the steps from there on that are
    at the goal; mean |a| and mean speed over those steps). success[t] is the info after step t."""
    hit = np.flatnonzero(np.asarray(success, bool))
    if not len(hit):
        return None, float("nan"), float("nan"), float("nan")
    t = int(hit[0])
    rest = slice(t, len(success))
    return (
        t,
        float(np.mean(np.asarray(success, bool)[rest])),
        float(np.linalg.norm(np.asarray(actions)[rest], axis=-1).mean()),
        float(np.mean(np.asarray(speeds)[rest])),
    )


class Recorder(gym.Wrapper):
    """Keeps each step's observation, action, reward, and how the episode ended."""

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.obs, self.actions, self.rewards, self.terminated, self.success = (
            [obs],
            [],
            [],
            False,
            [],
        )
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.actions.append(np.asarray(action, np.float32))
        self.rewards.append(float(r))
        self.terminated = bool(term)
        if "success" in info:
            self.success.append(bool(info["success"]))
        self.obs.append(obs)
        return obs, r, term, trunc, info


class RecordingSource:
    """The checkpoint's data source, whose eval envs record what they see."""

    def __init__(self, source):
        self.source, self.envs = source, []

    def __getattr__(self, name):
        return getattr(self.source, name)

    def make_env(self):
        self.envs.append(Recorder(self.source.make_env()))
        return self.envs[-1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--min-tail", type=int, default=200)
    ap.add_argument(
        "--seed", type=int, default=None, help="default: the run's own evaluation seed at that step"
    )
    ap.add_argument(
        "--per-episode",
        action="store_true",
        help="also a line per episode: its start, when it "
        "reaches the goal, G_0, and the critic's Q1 and min Q' at its first step",
    )
    a = ap.parse_args(argv)
    ckpt, agent, source, (mean, std) = durable.load_agent(a.checkpoint, "cpu")
    cfg = agent.cfg
    seed = qdc.eval_seed(cfg.seed) if a.seed is None else a.seed
    rec = RecordingSource(source)
    ev = qdc.evaluate(agent, rec, (mean, std), a.episodes, seed)
    g0 = [discounted_tails(np.asarray(env.rewards), cfg.gamma)[0] for env in rec.envs]
    out = dict(
        checkpoint=a.checkpoint,
        step=ckpt["step"],
        method=cfg.method,
        env=source.name,
        seed=seed,
        episodes=a.episodes,
        score=ev.get("score"),
        return_mean=ev["return_mean"],
        length_mean=ev["length_mean"],
        g0_mean=float(np.mean(g0)),
        terminated=sum(e.terminated for e in rec.envs),
    )
    line = (
        f"{a.checkpoint} (step {ckpt['step']}, {cfg.method}, {source.name}), {a.episodes} episodes "
        f"({out['terminated']} ended in a terminal): return {out['return_mean']:.1f} in {out['length_mean']:.1f} "
        f"steps, discounted from the start G_0 {out['g0_mean']:.2f}"
    )
    if all(len(env.success) == len(env.actions) > 0 for env in rec.envs):  # Maze2D: the goal
        per = [
            after_arrival(
                env.success, env.actions, np.linalg.norm(np.stack(env.obs[1:])[:, -2:], axis=-1)
            )
            for env in rec.envs
        ]
        got = np.array([p for p in per if p[0] is not None], float).reshape(-1, 4)
        out.update(reached=len(got), arrival=None, held=None, action_after=None, speed_after=None)
        if len(got):
            t, held, act, speed = got.mean(0)
            out.update(
                arrival=float(t + 1),
                held=float(held),
                action_after=float(act),
                speed_after=float(speed),
            )
            line += (
                f" | {len(got)} reached the goal, after {out['arrival']:.1f} steps; from there on at the goal "
                f"{100 * out['held']:.0f} % of the steps, |a| {out['action_after']:.2f}, speed "
                f"{out['speed_after']:.2f}"
            )
    if cfg.critic:
        q1s, qts, gs, bs = [], [], [], []
        for i, env in enumerate(rec.envs):
            states = torch.as_tensor((np.stack(env.obs[:-1]) - mean) / std, dtype=torch.float32)
            actions = torch.as_tensor(np.stack(env.actions))
            with torch.no_grad():
                q1 = agent.critic(states, actions, heads=1)[0].numpy()
                qt = agent.critic_target(states, actions).min(0).values.numpy()
            keep, g, b = targets(env.rewards, env.terminated, float(qt[-1]), cfg.gamma, a.min_tail)
            q1s.append(q1[keep]), qts.append(qt[keep]), gs.append(g), bs.append(b)
            if a.per_episode:
                hit = np.flatnonzero(env.success) if env.success else []
                print(
                    f"episode {i} (env seed {seed + i}): start {np.round(env.obs[0][:2], 2).tolist()}, "
                    + (
                        f"at the goal from step {int(hit[0]) + 1}"
                        if len(hit)
                        else "never at the goal"
                    )
                    + f", return {sum(env.rewards):.0f}, G_0 {g0[i]:.2f}, Q1 {q1[0]:.2f}, min Q' {qt[0]:.2f}"
                )
        q1, qt, g, b = (np.concatenate(x) for x in (q1s, qts, gs, bs))

        def corr(x, y):
            return (
                float(np.corrcoef(x, y)[0, 1])
                if len(x) > 2 and x.std() > 0 and y.std() > 0
                else float("nan")
            )

        out.update(
            positions=len(g),
            q1=float(q1.mean()),
            q_target_min=float(qt.mean()),
            g_seen=float(g.mean()),
            g_bootstrapped=float(b.mean()),
            bias_q1=float((q1 - b).mean()),
            corr_q1=corr(q1, b),
            corr_q_target=corr(qt, b),
        )
        line += (
            f" | {len(g)} positions: Q1 {out['q1']:.2f}, min Q' {out['q_target_min']:.2f}, return seen G "
            f"{out['g_seen']:.2f}, bootstrapped B {out['g_bootstrapped']:.2f} | Q1 - B {out['bias_q1']:+.2f}, "
            f"corr(Q1, B) {out['corr_q1']:.2f}, corr(min Q', B) {out['corr_q_target']:.2f}"
        )
    print(line)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
