"""QDC speed benchmark: `python scripts/bench.py [--bf16] [--device cuda]`;
`python scripts/bench.py --devices` measures what each speed device of qdc.py buys;
`python scripts/bench.py --suite` times test_qdc.py against 40 default-size training steps.

Measures in one process, and prints as a table and then one JSON line: full training
steps/s at the default sizes (1 and 2 threads, conv = QDC and attention = QT) and at QT's
sizes (both mixers), the FLOPs of a step
(counted by torch.utils.flop_counter), the matmul peak of this process for the
precision in use, MFU, and evaluation env steps/s against plain simulation.
"""

import dataclasses
import json
import os
import sys
import time

import h5py
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import qdc  # noqa: E402
from qdc import QDC, Config, Dataset, evaluate, pick_device  # noqa: E402

QT_SECONDS_PER_STEP = (
    3.5  # QT's official code, batch 256, K 20, embed 256, 4 layers, this 2-core machine
)
QT_EVAL_STEPS_PER_S = 7.0  # QT's official evaluation, one episode, 50 candidates (shared notes)


def resolved(cfg: Config) -> Config:
    """cfg with what the dataset tables would fill in set as for a HalfCheetah-shaped dataset (η 1, clip 9)."""
    return dataclasses.replace(
        cfg,
        eta=1.0 if cfg.eta is None else cfg.eta,
        grad_clip=cfg.grad_clip or 9.0,
        rtg_scale=1000.0,
        targets=cfg.targets or (3600.0,),
        lr_period=qdc.T_QT,
    )


def bench(cfg: Config, seconds: float = 20.0) -> dict:
    """Training steps/s (default and QT sizes), counted FLOPs, measured matmul peak, MFU,
    and evaluation vs simulation env steps/s on HalfCheetah-v5, all in this process."""
    import tempfile

    from torch.utils.flop_counter import FlopCounterMode

    import data

    dev = pick_device(cfg.device)
    dtype = torch.bfloat16 if cfg.bf16 else torch.float32
    # Synthetic HalfCheetah-shaped data (speed does not depend on the values): 100 episodes of 1000 steps.
    rng = np.random.default_rng(0)
    n, S, A = 100_000, 17, 6
    arrays = dict(
        observations=rng.standard_normal((n, S), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, A)).astype(np.float32),
        rewards=rng.random(n, dtype=np.float32),
        terminals=np.zeros(n, bool),
        timeouts=np.arange(n) % 1000 == 999,
    )
    ds = Dataset(arrays, device=dev)

    def time_fn(fn, budget):
        fn(), fn()  # warm-up (and compile)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0, k = time.perf_counter(), 0
        while time.perf_counter() - t0 < budget or k < 3:
            fn()
            k += 1
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return k / (time.perf_counter() - t0)

    a = torch.randn(4096, 4096, device=dev, dtype=dtype)
    peak = 2 * 4096**3 * time_fn(lambda: a @ a, 3.0)  # FLOP/s of a large matmul
    res, rows = (
        dict(
            device=str(dev),
            dtype=str(dtype).replace("torch.", ""),
            threads=torch.get_num_threads(),
            matmul_peak_flops=peak,
        ),
        [],
    )
    threads0 = torch.get_num_threads()
    cases = [
        (f"_{mixer}_{t}t", t, dict(mixer=mixer))
        for mixer in ("conv", "attention")
        for t in sorted({1, min(2, threads0)})
    ]
    cases += [
        (
            f"_qt_size_{mixer}",
            threads0,
            dict(mixer=mixer, batch_size=256, K=20, embed_dim=256, n_layers=4),
        )
        for mixer in ("conv", "attention")
    ]
    for tag, threads, over in cases:
        torch.set_num_threads(threads)
        c = resolved(dataclasses.replace(cfg, **({"K": cfg.K or 20} | over)))
        agent = QDC(c, S, A, 1000, dev)
        g = torch.Generator(device=dev).manual_seed(0)

        def step():
            return agent.train_step(ds.sample(c.batch_size, c.K, g))

        with FlopCounterMode(display=False) as fc:
            step()
        sps = time_fn(step, seconds / len(cases) * 2)
        flops = fc.get_total_flops()
        res |= {
            f"train_steps_per_s{tag}": sps,
            f"train_flops_per_step{tag}": flops,
            f"train_mfu{tag}": flops * sps / peak,
        }
        rows.append(
            (
                f"train{tag} (B {c.batch_size}, K {c.K}, d {c.embed_dim}, N {c.n_layers})",
                f"{sps:8.2f} steps/s",
                f"{flops / 1e9:7.1f} GFLOP/step",
                f"MFU {flops * sps / peak:.2f}",
            )
        )
    torch.set_num_threads(threads0)
    res["train_steps_per_s"] = res[f"train_steps_per_s_conv_{min(2, threads0)}t"]  # the default run
    res["train_steps_per_s_qt_size"] = res["train_steps_per_s_qt_size_conv"]
    res["train_speedup_vs_qt"] = res["train_steps_per_s_qt_size"] * QT_SECONDS_PER_STEP
    res["train_speedup_vs_qt_attention"] = (
        res["train_steps_per_s_qt_size_attention"] * QT_SECONDS_PER_STEP
    )
    # Evaluation: 10 HalfCheetah-v5 episodes (never terminate; cut at 200 steps) in lockstep, 50 candidates
    # each, vs random actions on the same env.
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.hdf5")
        with h5py.File(path, "w") as f:
            for k, v in arrays.items():
                f[k] = v[:2000]
        src = data.from_path(path, "HalfCheetah-v5")
        import gymnasium as gym

        src.make_env = lambda: gym.make("HalfCheetah-v5", max_episode_steps=200)
        agent = QDC(
            resolved(
                dataclasses.replace(cfg, n_candidates=50, K=cfg.K or 20, targets=(3600.0, 1800.0))
            ),
            S,
            A,
            1000,
            dev,
        )
        t0 = time.perf_counter()
        ev = evaluate(agent, src, (ds.state_mean, ds.state_std), 10, 0)
        eval_sps = ev["length_mean"] * 10 / (time.perf_counter() - t0)
        env, steps, t0 = src.make_env(), 0, time.perf_counter()
        env.reset(seed=0)
        while steps < max(2000, ev["length_mean"] * 10):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            steps += 1
            if term or trunc:
                env.reset()
        sim_sps = steps / (time.perf_counter() - t0)
    res |= dict(
        eval_env_steps_per_s=eval_sps,
        sim_env_steps_per_s=sim_sps,
        eval_speedup_vs_qt=eval_sps / QT_EVAL_STEPS_PER_S,
    )
    rows += [
        (
            "eval (10 episodes in lockstep, 50 candidates)",
            f"{eval_sps:8.1f} env steps/s",
            f"{eval_sps / QT_EVAL_STEPS_PER_S:.0f}x QT's {QT_EVAL_STEPS_PER_S:g}",
            "",
        ),
        ("simulation alone (random actions)", f"{sim_sps:8.1f} env steps/s", "", ""),
        (f"matmul peak ({res['dtype']})", f"{peak / 1e9:8.1f} GFLOP/s", "", ""),
    ]
    print(
        f"device {dev}, {res['threads']} threads, {res['dtype']}; QT's code: {QT_SECONDS_PER_STEP} s/step"
    )
    for r in rows:
        print(f"  {r[0]:<52} {r[1]:>20} {r[2]:>18} {r[3]}")
    print(
        f"  at QT's sizes, against QT's code: QDC {res['train_speedup_vs_qt']:.1f}x, "
        f"this code's QT (attention) {res['train_speedup_vs_qt_attention']:.1f}x"
    )
    print(json.dumps(res))
    return res


def devices(cfg: Config, reps: int = 8) -> dict:
    """What each speed device of qdc.py buys: steps/s with all on over steps/s with one switched
    off, steps of the variants interleaved in this one process (so machine drift cancels)."""
    rng = np.random.default_rng(0)
    n, S, A = 100_000, 17, 6
    ds = Dataset(
        dict(
            observations=rng.standard_normal((n, S), dtype=np.float32),
            actions=rng.uniform(-1, 1, (n, A)).astype(np.float32),
            rewards=rng.random(n, dtype=np.float32),
            terminals=np.zeros(n, bool),
            timeouts=np.arange(n) % 1000 == 999,
        )
    )
    block_fwd = qdc.Block.forward

    def ffn_all_tokens(
        self, x, token_mask, keep=None
    ):  # the last block's FFN on every token, then keep
        x = x + self.mixer(self.ln1(x), token_mask)
        x = x + self.mlp(self.ln2(x))
        return x if keep is None else x[:, keep]

    variants = {
        "all on": {},
        "receptive-field crop off": {},
        "state-token FFN off": dict(block=ffn_all_tokens),
    }
    c = resolved(dataclasses.replace(cfg, K=cfg.K or 20))
    agents, g = {}, torch.Generator().manual_seed(0)
    for k in variants:
        torch.manual_seed(0)
        agents[k] = QDC(c, S, A, 1000, pick_device(c.device))
    for m in (
        agents["receptive-field crop off"].actor,
        agents["receptive-field crop off"].actor_target,
    ):
        m.context_needed = c.K  # â_t (and inference) from the whole window
    batches = [ds.sample(c.batch_size, c.K, g) for _ in range(5)]
    times = {k: [] for k in variants}
    for rep in range(reps + 1):
        for k, ag in agents.items():
            qdc.Block.forward = variants[k].get("block", block_fwd)
            t0 = time.perf_counter()
            for b in batches:
                ag.train_step(b)
            if rep:  # rep 0 warms up
                times[k].append(len(batches) / (time.perf_counter() - t0))
    qdc.Block.forward = block_fwd
    med = {k: float(np.median(v)) for k, v in times.items()}
    out = {k: med["all on"] / med[k] for k in variants if k != "all on"}
    print(
        f"{torch.get_num_threads()} threads, B {c.batch_size} d {c.embed_dim} N {c.n_layers}: all on "
        f"{med['all on']:.2f} steps/s; "
        + ", ".join(f"{k}: the device buys {v:.2f}x" for k, v in out.items())
    )
    for mixer in ("conv", "attention"):
        out |= candidate_scoring(dataclasses.replace(c, mixer=mixer), S, A, reps)
    return out


def candidate_scoring(c: Config, S: int, A: int, reps: int) -> dict:
    """One env step of inference for 10 envs and 50 candidates (one base target), three ways, in
    turn in this process: select_actions with each base history shared by its candidates (qdc.py's
    way), with nothing shared (bases = C), and every candidate's whole window through the plain
    forward, then the critic. Prints env steps/s and what sharing buys over each."""
    torch.manual_seed(0)
    agent = QDC(dataclasses.replace(c, n_candidates=50), S, A, 1000, pick_device(c.device))
    actor = agent.actor_target
    E, C, k = 10, 50, actor.context_needed
    g = torch.Generator().manual_seed(0)
    ctx = dict(
        states=torch.randn(E, k, S, generator=g),
        actions=torch.rand(E, k, A, generator=g) * 2 - 1,
        timesteps=torch.arange(k).repeat(E, 1),
        mask=torch.ones(E, k),
    )
    cand = qdc.candidate_rtgs(torch.randn(E, 1, k, generator=g), torch.randn(E), 0.1, C, g)

    @torch.no_grad()
    def plain():
        rows = {n: ctx[n].repeat_interleave(C, dim=0) for n in ctx}
        pred = actor(**rows, rtg=cand.reshape(E * C, k), last_only=True)
        s_t = ctx["states"][:, -1].repeat_interleave(C, dim=0)
        return agent.critic_target(s_t, pred).min(0).values.reshape(E, C).argmax(1)

    ways = {
        "shared": lambda: qdc.select_actions(actor, agent.critic_target, ctx, cand, bases=1),
        "nothing shared": lambda: qdc.select_actions(actor, agent.critic_target, ctx, cand),
        "plain forward": plain,
    }
    times = {w: [] for w in ways}
    for rep in range(reps + 1):
        for w, fn in ways.items():
            t0 = time.perf_counter()
            fn()
            if rep:  # rep 0 warms up
                times[w].append(E / (time.perf_counter() - t0))
    med = {w: float(np.median(v)) for w, v in times.items()}
    print(
        f"candidate scoring, {c.mixer}, K {c.K} (context {k}), 10 envs x 50 candidates: shared "
        f"{med['shared']:.1f} env steps/s; it buys {med['shared'] / med['nothing shared']:.2f}x "
        f"over nothing shared, {med['shared'] / med['plain forward']:.2f}x over the plain forward"
    )
    return {f"candidate sharing, {c.mixer}": med["shared"] / med["plain forward"]}


def suite(steps: int = 40) -> dict:
    """The spec's time against training's, in one run on one thread: `pytest test_qdc.py` over `steps`
    default-size training steps (batch 64, K 20, d 128, 3 blocks, a maze2d-umaze-shaped state), each in a
    fresh process. The goal: test_qdc.py at most twice as long as 40 steps."""
    import subprocess

    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = (
        "import sys, time; sys.path.insert(0, '.'); sys.path.insert(0, 'scripts'); import bench, qdc, torch; "
        "import numpy as np; rng = np.random.default_rng(0); n = 100_000; "
        "ds = qdc.Dataset(dict(observations=rng.standard_normal((n, 4), dtype=np.float32), "
        "actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32), rewards=rng.random(n, dtype=np.float32), "
        "terminals=np.zeros(n, bool), timeouts=np.arange(n) % 300 == 299)); "
        "cfg = bench.resolved(qdc.Config(K=20, eta=5.0)); torch.manual_seed(0); "
        "agent = qdc.QDC(cfg, 4, 2, 1000, torch.device('cpu')); g = torch.Generator().manual_seed(0); "
        f"agent.train_step(ds.sample(64, 20, g)); t0 = time.perf_counter(); "
        f"[agent.train_step(ds.sample(64, 20, g)) for _ in range({steps})]; print(time.perf_counter() - t0)"
    )
    train = float(
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            env=env,
            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        ).stdout.split()[-1]
    )
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_qdc.py"],
        capture_output=True,
        text=True,
        env=env,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    spec = time.perf_counter() - t0
    res = dict(
        train_seconds=train,
        train_steps=steps,
        spec_seconds=spec,
        ratio=spec / train,
        spec_result=p.stdout.strip().splitlines()[-1] if p.stdout.strip() else p.stderr[-200:],
    )
    print(
        f"{steps} default-size training steps: {train:.1f} s; pytest test_qdc.py: {spec:.1f} s "
        f"({res['spec_result']}); ratio {res['ratio']:.2f} (goal: at most 2), one thread each"
    )
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    if "--suite" in sys.argv:
        suite()
        sys.exit()
    args = [a for a in sys.argv[1:] if a != "--devices"]
    given = vars(Config.arg_parser().parse_args(args))
    devices(Config(**given)) if "--devices" in sys.argv else bench(Config(**given))
