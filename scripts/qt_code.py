"""QT's code's ways of training that the paper does not write, as a subclass of qdc.QDC: the qt-code
probe (scripts/experiments.py, grid qt-code; results/qt-code.csv). qdc.py follows the paper's
equations; this file measures what each of QT's departures (QT's ql_trainer.py, ql_DT.py) changes.

    python scripts/qt_code.py --qt-code all [qdc.py's options]
    python scripts/qt_code.py --qt-code q-norm,init --env maze2d-umaze --steps 4000
"""

from __future__ import annotations

import dataclasses
import os
import sys

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import durable  # noqa: E402

import qdc  # noqa: E402

QT_CODE = {
    "q-norm": "the Q term from a random head Q_j(s, π), over the other head's E|Q(s, π)| (Eq. 10: E|Q(s, a)|)",
    "state-loss": "a next-state prediction MSE, from the action tokens, added to the actor's loss",
    "init": "GPT-2 initialization of the blocks' linear layers: weights N(0, 0.02), biases 0",
    "adam-l2": "the actor's optimizer Adam with the weight decay as L2 (DC code: AdamW)",
    "target-policy": "π_θ' keeps its initial weights before ema_start, and its dropout on",
}


def names(text: str) -> set:
    """The names in --qt-code ('all' = every one)."""
    given = {n.strip() for n in text.split(",") if n.strip()}
    return set(QT_CODE) if "all" in given else given


@dataclasses.dataclass
class QTCodeConfig(durable.DurableConfig):
    qt_code: str = qdc.option(
        "", "QT code's ways of training: all, or some of " + ", ".join(QT_CODE)
    )

    def __post_init__(self):
        super().__post_init__()
        if unknown := names(self.qt_code) - set(QT_CODE):
            raise ValueError(
                f"--qt-code {self.qt_code!r}: unknown {', '.join(sorted(unknown))}; use all or a "
                f"comma-separated list of {', '.join(QT_CODE)}"
            )


def next_state_loss(s_pred, states, mask) -> torch.Tensor:
    """QT's auxiliary loss: mean of (s_{i+1} - ŝ_{i+1})² over the real steps i < K-1 and state dims."""
    return qdc.masked_mean(((s_pred[:, :-1] - states[:, 1:]) ** 2).mean(-1), mask[:, :-1])


class QTActor(qdc.ConvFormer):
    """The actor with QT's init in its blocks and QT's next-state head on the action tokens."""

    def __init__(self, *args, gpt2=False, state_head=False, **kw):
        super().__init__(*args, **kw)
        if gpt2:
            for m in self.blocks.modules():
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, 0.0, 0.02)
                    nn.init.zeros_(m.bias)
        self.predict_state = (
            nn.Linear(self.head.in_features, self.state_dim) if state_head else None
        )

    def forward(self, rtg, states, actions, timesteps, mask, last_only=False, next_states=False):
        """next_states: (actions [B, K, act], the predicted s_{i+1} at each a_i token [B, K, state])."""
        if not next_states:
            return super().forward(rtg, states, actions, timesteps, mask, last_only)
        token_mask = mask.repeat_interleave(3, dim=1)[..., None]
        x = self.drop(self.embed(rtg, states, actions, timesteps))
        for block in self.blocks:
            x = block(x, token_mask)
        h = self.ln_f(x)
        return torch.tanh(self.head(h[:, 1::3])), self.predict_state(h[:, 2::3])


class QTCodeQDC(qdc.QDC):
    def __init__(self, cfg, state_dim, act_dim, max_ep_len, device):
        self.qt = names(getattr(cfg, "qt_code", ""))
        super().__init__(cfg, state_dim, act_dim, max_ep_len, device)
        if "adam-l2" in self.qt:  # QT's code: Adam, its weight decay an L2 term in the gradient
            factor = self.actor_sched.lr_lambdas[0]  # the schedule qdc.QDC chose (cosine or warmup)
            self.actor_opt = torch.optim.Adam(
                self.actor.parameters(), cfg.lr, weight_decay=cfg.weight_decay, foreach=True
            )
            self.actor_sched = torch.optim.lr_scheduler.LambdaLR(self.actor_opt, factor)

    def make_actor(self, state_dim, act_dim, max_ep_len):
        gpt2 = "init" in self.qt
        state_head = "state-loss" in self.qt
        return QTActor(self.cfg, state_dim, act_dim, max_ep_len, gpt2=gpt2, state_head=state_head)

    def critic_targets(self, b):
        self.actor_target.train("target-policy" in self.qt)  # QT's code: dropout on in π_θ'
        try:
            return super().critic_targets(b)
        finally:
            self.actor_target.eval()

    def actor_update(self, b, q):
        if not self.qt & {"q-norm", "state-loss"}:
            return super().actor_update(b, q)
        with self.autocast:
            pred = self.actor(
                b["rtg"],
                b["states"],
                b["actions"],
                b["timesteps"],
                b["mask"],
                next_states="state-loss" in self.qt,
            )
        pred, s_pred = pred if isinstance(pred, tuple) else (pred, None)
        if self.cfg.eta > 0 and "q-norm" in self.qt:
            # QT's code: Q_j(s, π) of a random head j, over the other head's E|Q(s, π)|
            with self.autocast:
                q_both = self.critic(b["states"], pred).float()  # [2, B, K]
            j = int(torch.randint(2, ()))
            alpha, q_pi = qdc.q_alpha(self.cfg.eta, q_both[1 - j], b["mask"]), q_both[j]
        elif self.cfg.eta > 0:
            alpha = qdc.q_alpha(self.cfg.eta, q[0], b["mask"])
            with self.autocast:
                q_pi = self.critic(b["states"], pred, heads=1)[0].float()
        else:
            alpha, q_pi = torch.zeros((), device=pred.device), torch.zeros_like(b["mask"])
        loss, l_dc, l_q = qdc.actor_loss(pred.float(), b, q_pi, alpha)
        if s_pred is not None:
            loss = loss + next_state_loss(s_pred.float(), b["states"], b["mask"])
        self.descend(self.actor_opt, loss, self.actor)
        return l_dc, l_q, alpha, qdc.masked_mean(q_pi.detach(), b["mask"])

    def update_targets(self):
        if (
            "target-policy" in self.qt and self.step_count < self.cfg.ema_start
        ):  # QT's code: never synced
            if self.cfg.critic:
                qdc.polyak_update(self.critic_target, self.critic, self.cfg.tau)
            return
        super().update_targets()


class QTCodeRun(durable.DurableRun):
    """durable.py's run, training QTCodeQDC."""

    def make_agent(self) -> QTCodeQDC:
        max_ep_len = max(self.ds.max_len, 1000)
        return QTCodeQDC(self.cfg, self.ds.state_dim, self.ds.act_dim, max_ep_len, self.device)


def cli(argv=None) -> dict:
    return durable.cli(argv, config_type=QTCodeConfig, agent_type=QTCodeQDC, run_type=QTCodeRun)


if __name__ == "__main__":
    qdc.run_cli(cli)
