"""How hard does the Q term pull against behaviour cloning? At a checkpoint, the gradients of
the actor's two loss terms (Eq. 9: L_DC and -α·Q) on the actor's weights, over a few batches:
the ratio of their norms and their cosine. A ratio near 1 with a cosine near -1 means the
actor sits where the Q term's pull away from the data's actions balances BC's pull back.
It also prints how often the acting actor (π_θ', eval mode) puts an action component at the
tanh head's bounds on the data's windows, against the data's own actions (any η, 0 too).

    python scripts/grad_balance.py RUN/checkpoint.pt [--batches 20] [--seed 1]
"""

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import durable  # noqa: E402

import data  # noqa: E402
import qdc  # noqa: E402


def balance(agent, ds, cfg, batch_size: int, batches: int, seed: int):
    """Per batch, |∇ Q term| / |∇ L_DC| and their cosine, on the actor's weights (dropout on, as in
    training; the online critic). Same seed, same batches and dropout draws."""
    torch.manual_seed(seed)  # the dropout draws
    gen, params = torch.Generator().manual_seed(seed), list(agent.actor.parameters())

    def flat(gs):
        return torch.cat([g.flatten() for g in gs if g is not None])

    ratios, cosines = [], []
    for _ in range(batches):
        b = ds.sample(batch_size, cfg.K, gen)
        pred = agent.actor(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])
        alpha = qdc.q_alpha(cfg.eta, agent.critic(b["states"], b["actions"])[0], b["mask"])
        _, l_dc, l_q = qdc.actor_loss(pred, b, agent.critic(b["states"], pred, heads=1)[0], alpha)
        g_dc = flat(torch.autograd.grad(l_dc, params, retain_graph=True, allow_unused=True))
        g_q = flat(torch.autograd.grad(l_q, params, allow_unused=True))
        ratios.append(float(g_q.norm() / g_dc.norm()))
        cosines.append(float(torch.nn.functional.cosine_similarity(g_dc, g_q, 0)))
    return ratios, cosines


def saturated(actions, mask, at: float = 0.99) -> float:
    """The fraction of action components with |a| > at, over the steps that mask keeps."""
    keep = mask.bool()
    return float((actions[keep].abs() > at).float().mean())


def saturation(agent, ds, cfg, batch_size: int, batches: int, seed: int):
    """(π_θ' in eval mode, the data): saturated() over the same batches."""
    gen, actor, was = (
        torch.Generator().manual_seed(seed),
        agent.actor_target,
        agent.actor_target.training,
    )
    actor.eval()
    pol, dat = [], []
    with torch.no_grad():
        for _ in range(batches):
            b = ds.sample(batch_size, cfg.K, gen)
            pred = actor(b["rtg"], b["states"], b["actions"], b["timesteps"], b["mask"])
            pol.append(saturated(pred, b["mask"]))
            dat.append(saturated(b["actions"], b["mask"]))
    actor.train(was)
    return sum(pol) / len(pol), sum(dat) / len(dat)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    ckpt = durable.load_checkpoint(a.checkpoint)
    cfg = durable.config_from(ckpt["config"], qdc.Config)
    device = torch.device("cpu")
    ds, cfg = qdc.load_dataset(cfg, data.Source(**ckpt["source"]), device)
    agent = qdc.QDC(cfg, ds.state_dim, ds.act_dim, ckpt["max_ep_len"], device)
    agent.load_state_dict(ckpt["agent"])
    pol, dat = saturation(agent, ds, cfg, cfg.batch_size, a.batches, a.seed)
    print(
        f"{a.checkpoint} (step {ckpt['step']}, η {cfg.eta:g}): action components at |a| > 0.99 on the data's "
        f"windows: π_θ' {100 * pol:.1f} %, the data {100 * dat:.1f} %"
    )
    if cfg.eta <= 0:
        print("η = 0: the actor has no Q term to balance")
        return
    ratios, cosines = balance(agent, ds, cfg, cfg.batch_size, a.batches, a.seed)
    n = len(ratios)
    print(
        f"|∇ Q term| / |∇ L_DC| = {sum(ratios) / n:.2f} "
        f"(min {min(ratios):.2f}, max {max(ratios):.2f}), cosine {sum(cosines) / n:.2f}, over {n} batches"
    )


if __name__ == "__main__":
    main()
