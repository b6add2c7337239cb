"""Fast tests of data/locomotion.py: tiny datasets from random actors saved to a temporary policy folder."""

import json
import os
import sys

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from data import locomotion as L  # noqa: E402


def _save(pdir, step, obs_dim, act_dim, seed, log_std_bias=None):
    torch.manual_seed(seed)
    actor = L.Actor(obs_dim, act_dim)
    if log_std_bias is not None:  # near-deterministic actor: action = tanh(mean)
        with torch.no_grad():
            actor.net[4].bias[act_dim:] = log_std_bias
            actor.net[4].weight[act_dim:] = 0
    L.save_actor(actor, os.path.join(pdir, f"step_{step}.pt"))
    return L.actor_layers(actor.state_dict())


def _policies(
    tmp_path,
    env="hopper",
    obs_dim=11,
    act_dim=3,
    steps=(100, 200, 300),
    medium=300,
    expert=300,
    **kw,
):
    pdir = tmp_path / env
    pdir.mkdir(parents=True, exist_ok=True)
    layers = {s: _save(str(pdir), s, obs_dim, act_dim, seed=s, **kw) for s in steps}
    json.dump(
        {
            "env_id": L.ENV_IDS[env],
            "warmup": steps[0],
            "ckpt_every": 100,
            "medium_step": medium,
            "expert_step": expert,
        },
        open(pdir / "chosen.json", "w"),
    )
    return str(pdir), layers


def _read(path):
    with h5py.File(path, "r") as f:
        return {
            k: f[k][:]
            for k in (
                "observations",
                "actions",
                "rewards",
                "terminals",
                "timeouts",
                "next_observations",
                "infos/qpos",
                "infos/qvel",
            )
        }, dict(f.attrs)


def _built(tmp_path, name, pdir, **kw):
    """_read of dataset `name` built quietly from the policies in pdir into tmp_path."""
    return _read(
        L.build(name, str(tmp_path / f"{name}.hdf5"), policy_dir=pdir, progress=False, **kw)
    )


def test_layout_shapes_dtypes(tmp_path):
    pdir, _ = _policies(tmp_path)
    out = L.build(
        "hopper-medium",
        str(tmp_path / "m.hdf5"),
        n_transitions=300,
        policy_dir=pdir,
        progress=False,
    )
    d, attrs = _read(out)
    assert d["observations"].shape == (300, 11) and d["next_observations"].shape == (300, 11)
    assert d["actions"].shape == (300, 3) and d["rewards"].shape == (300,)
    assert d["infos/qpos"].shape == (300, 6) and d["infos/qvel"].shape == (300, 6)
    assert d["observations"].dtype == np.float32 and d["actions"].dtype == np.float32
    assert d["terminals"].dtype == bool and d["timeouts"].dtype == bool
    assert np.abs(d["actions"]).max() <= 1
    assert attrs["source"] == "rebuilt" and attrs["env_id"] == "Hopper-v5" and attrs["seed"] == 0
    assert attrs["medium_policy_step"] == 300 and "recipe" in attrs
    # a random hopper falls over quickly: real terminations, and next_observations chain within episodes
    assert d["terminals"].any()
    ends = np.logical_or(d["terminals"], d["timeouts"])
    assert not (d["terminals"] & d["timeouts"]).any()
    assert (
        d["timeouts"][-1] or d["terminals"][-1]
    )  # a stream's last transition always ends an episode
    cont = ~ends[:-1]
    np.testing.assert_array_equal(d["next_observations"][:-1][cont], d["observations"][1:][cont])


def test_episodes_cut_at_1000_steps(tmp_path):
    pdir, _ = _policies(tmp_path, env="halfcheetah", obs_dim=17, act_dim=6)
    out = L.build(
        "halfcheetah-expert",
        str(tmp_path / "e.hdf5"),
        n_transitions=3300,
        policy_dir=pdir,
        progress=False,
        n_envs=2,
    )
    d, _ = _read(out)
    assert not d["terminals"].any()  # halfcheetah never terminates
    # quotas in whole 1000-step blocks: env 0 streams 2000 steps, env 1 1000 plus the 300-step rest, stored in turn
    assert list(np.flatnonzero(d["timeouts"])) == [999, 1999, 2999, 3299]
    rets = L.episode_returns(d["rewards"], d["terminals"], d["timeouts"])
    assert len(rets) == 4 and np.isclose(rets.sum(), d["rewards"].sum(), rtol=1e-5)


def test_determinism(tmp_path):
    pdir, _ = _policies(tmp_path)

    def built(name, seed=0):
        path = str(tmp_path / name)
        L.build(
            "hopper-medium-expert",
            path,
            n_transitions=150,
            policy_dir=pdir,
            progress=False,
            seed=seed,
        )
        return _read(path)[0]

    a = built("a.hdf5")
    b = built("b.hdf5")
    c = built("c.hdf5", seed=1)
    assert len(a["rewards"]) == 300  # medium then expert
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["actions"], c["actions"])
    # the expert half uses a different seed from the medium half (not a copy of it)
    assert not np.array_equal(a["actions"][:150], a["actions"][150:])


def test_medium_expert_is_the_medium_set_then_the_expert_checkpoints_own(tmp_path):
    """medium-expert with medium checkpoint 100 and expert 300 (near-deterministic actors), 150
    transitions a half: rows 0-149 act by checkpoint 100 and are hopper-medium's own rows at the
    same seed, the first half's last row ends its episode, and rows 150-299 act by checkpoint 300
    (the expert half rolls out again at seed + 1, from other start states)."""
    pdir, layers = _policies(tmp_path, medium=100, expert=300, log_std_bias=-20.0)
    d, attrs = _built(tmp_path, "hopper-medium-expert", pdir, n_transitions=150, n_envs=1)
    medium, _ = _built(tmp_path, "hopper-medium", pdir, n_transitions=150, n_envs=1)
    o, a = d["observations"], d["actions"]
    assert len(a) == 300
    np.testing.assert_allclose(a[:150], L.act(layers[100], o[:150]), atol=1e-4)
    np.testing.assert_allclose(a[150:], L.act(layers[300], o[150:]), atol=1e-4)
    assert not np.allclose(a[150:], L.act(layers[100], o[150:]), atol=1e-2)
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        assert np.array_equal(d[k][:150], medium[k]), k
    assert d["terminals"][149] or d["timeouts"][149]
    assert (attrs["medium_policy_step"], attrs["expert_policy_step"]) == (100, 300)


def test_reference_scores_are_d4rls_in_both_tables():
    """D4RL's locomotion reference returns (its infos.py: REF_MIN_SCORE, REF_MAX_SCORE), which the
    rebuilt files carry in their attrs and the registry normalizes with: the two tables agree
    with each other and with the literals. A return of 1000 on hopper normalizes to
    100·(1000 + 20.272305)/3254.572305 = 31.349; 1607.0138 is hopper's 50."""
    import data

    d4rl = {
        "hopper": (-20.272305, 3234.3),
        "halfcheetah": (-280.178953, 12135.0),
        "walker2d": (1.629008, 4592.3),
    }
    assert L.REF_SCORES == d4rl
    for env, (lo, hi) in d4rl.items():
        for kind in ("medium", "medium-replay", "medium-expert"):
            ds = data.info(f"{env}-{kind}")
            assert (ds.ref_min, ds.ref_max) == (lo, hi), (env, kind)
    hopper = data.info("hopper-medium")
    assert 100 * (1000 - hopper.ref_min) / (hopper.ref_max - hopper.ref_min) == pytest.approx(
        31.349, abs=1e-3
    )
    assert 100 * (1607.0138 - hopper.ref_min) / (hopper.ref_max - hopper.ref_min) == pytest.approx(
        50.0, abs=1e-4
    )


def test_policy_data_sample_the_actors_actions(tmp_path):
    """D4RL's medium data act with the SAC policy's sampled actions, not its mean. The actor's
    log-std set to log ½: each action is tanh(μ + ½·z), so z = 2·(artanh a - μ) must look like a
    standard normal over the 300 × 3 draws (its spread 1 within 15 %: the estimate's own error is
    about 1/√1800 = 2.4 %, and the mean action would give 0)."""
    pdir, layers = _policies(tmp_path, log_std_bias=float(np.log(0.5)))
    d, _ = _built(tmp_path, "hopper-medium", pdir, n_transitions=300, n_envs=1)
    mean = np.arctanh(np.clip(L.act(layers[300], d["observations"]), -1 + 1e-6, 1 - 1e-6))
    z = 2 * (np.arctanh(np.clip(d["actions"], -1 + 1e-6, 1 - 1e-6)) - mean)
    assert 0.85 < z.std() < 1.15 and abs(z.mean()) < 0.15


def test_medium_replay_follows_checkpoint_schedule(tmp_path):
    pdir, layers = _policies(tmp_path, log_std_bias=-20.0)
    d, attrs = _built(tmp_path, "hopper-medium-replay", pdir, n_envs=1)
    assert len(d["rewards"]) == 300  # stream length = medium checkpoint step
    assert json.loads(attrs["policy_steps"]) == [100, 200]
    o, a = d["observations"], d["actions"]
    for lo, hi, step in ((100, 200, 100), (200, 300, 200)):
        np.testing.assert_allclose(a[lo:hi], L.act(layers[step], o[lo:hi]), atol=1e-4)
    assert not np.allclose(a[100:200], L.act(layers[200], o[100:200]), atol=1e-2)
    assert not np.allclose(
        a[:100], L.act(layers[100], o[:100]), atol=1e-2
    )  # warm-up: uniform random


def test_medium_replay_schedule_counts_the_steps_of_all_envs(tmp_path):
    """D4RL's schedule over lockstep envs: the policy at each moment is the checkpoint of the
    steps taken so far by all envs together. Checkpoints 1000, 2000 (warm-up to 1000), medium
    3000, two envs: env 0 gets two 1000-step blocks, env 1 one. While both run, the count grows by
    2 a step: rows [0, 500) of each env are uniform random, [500, 1000) checkpoint 1000; then
    env 0 alone takes [1000, 2000) by checkpoint 2000. Stored env by env: rows 0-1999 are env 0's,
    2000-2999 env 1's, so each policy acts 1000 times, as in a single stream."""
    pdir, layers = _policies(
        tmp_path, steps=(1000, 2000, 3000), medium=3000, expert=3000, log_std_bias=-20.0
    )
    d, attrs = _built(tmp_path, "hopper-medium-replay", pdir, n_envs=2)
    o, a = d["observations"], d["actions"]
    assert len(a) == 3000 and json.loads(attrs["policy_steps"]) == [1000, 2000]
    for lo, hi, step in ((500, 1000, 1000), (1000, 2000, 2000), (2500, 3000, 1000)):
        np.testing.assert_allclose(a[lo:hi], L.act(layers[step], o[lo:hi]), atol=1e-4)
    for lo, hi in ((0, 500), (2000, 2500)):  # uniform random warm-up
        assert not np.allclose(a[lo:hi], L.act(layers[1000], o[lo:hi]), atol=1e-2)
        # U(-1, 1): mean 0, E|a| = ½ (its 1500 draws' s.e. 0.0075)
        assert abs(a[lo:hi].mean()) < 0.05 and abs(np.abs(a[lo:hi]).mean() - 0.5) < 0.04


def test_missing_checkpoint_error(tmp_path):
    with pytest.raises(RuntimeError, match="python data/locomotion.py train --env walker2d"):
        L.build(
            "walker2d-medium",
            str(tmp_path / "x.hdf5"),
            policy_dir=str(tmp_path / "none"),
            progress=False,
        )
    pdir, _ = _policies(tmp_path)
    os.remove(os.path.join(pdir, "step_300.pt"))
    with pytest.raises(RuntimeError, match="step_300.pt"):
        L.build(
            "hopper-expert",
            str(tmp_path / "x.hdf5"),
            n_transitions=10,
            policy_dir=pdir,
            progress=False,
        )
    pdir, _ = _policies(tmp_path / "b")
    os.remove(os.path.join(pdir, "step_100.pt"))
    with pytest.raises(RuntimeError, match="checkpoints before step 300"):
        L.build("hopper-medium-replay", str(tmp_path / "x.hdf5"), policy_dir=pdir, progress=False)
    assert not os.path.exists(tmp_path / "x.hdf5")


def test_checkpoint_evaluation_splits_sampled_and_mean_action_episodes(tmp_path, monkeypatch):
    """A checkpoint's evaluation (which picks the medium and expert checkpoints) runs 2k envs
    for one episode each: the last k act with the mean action, the first k sample. So with the
    episodes' returns 0, 1, ..., 19 in env order, k = 10 gives the sampled mean 4.5, their
    standard deviation √8.25 = 2.8723 and the mean-action mean 14.5; and in a real rollout of 4
    envs, 2 of them deterministic, envs 2-3 act exactly tanh(μ) and envs 0-1 do not."""
    _, layers = _policies(tmp_path, log_std_bias=0.0)
    out = L.rollout(
        "hopper",
        [(0, layers[300])],
        4 * L.MAX_STEPS,
        n_envs=4,
        episodes=1,
        deterministic_envs=2,
        record=True,
    )
    o, a = out["observations"], out["actions"]
    ends = np.cumsum(
        [0]
        + [
            len(r)
            for r in np.split(
                out["rewards"], np.flatnonzero(out["terminals"] | out["timeouts"]) + 1
            )
            if len(r)
        ]
    )
    mean = [
        np.allclose(a[lo:hi], L.act(layers[300], o[lo:hi]), atol=1e-5)
        for lo, hi in zip(ends[:-1], ends[1:])
    ]
    assert mean == [False, False, True, True]
    calls = []

    def fake(env, schedule, n, **kw):
        calls.append(kw)
        return {"ep_returns": list(range(20))}

    monkeypatch.setattr(L, "rollout", fake)
    s_mean, s_std, d_mean = L.evaluate("hopper", layers[300], episodes=10, seed=3)
    assert (s_mean, d_mean) == (4.5, 14.5) and s_std == pytest.approx(8.25**0.5)
    assert calls[0] | {"seed": 3} == dict(seed=3, n_envs=20, episodes=1, deterministic_envs=10)


def test_sac_target_stops_at_a_terminal_and_bootstraps_otherwise():
    """SAC's target y = r + γ·(1 - d)·(min Q'(s', a') - α·log π(a'|s')). Online critics ≡ 3,
    targets ≡ 100, r = 3: with d = 1 every y is r = 3 and the critic loss is exactly 0; with d = 0
    each y is 3 + 0.99·(100 - α·log π), about 102, and the loss (a sum over the two heads) about
    2·99² = 19602."""
    import copy

    torch.manual_seed(0)
    sac = L.SAC(5, 2)
    with torch.no_grad():
        sac.q.w[-1].zero_()
        sac.q.b[-1].fill_(3.0)
        sac.q_targ.w[-1].zero_()
        sac.q_targ.b[-1].fill_(100.0)
    g = torch.Generator().manual_seed(1)
    o, o2 = torch.randn(8, 5, generator=g), torch.randn(8, 5, generator=g)
    a, r = torch.rand(8, 2, generator=g) * 2 - 1, torch.full((8,), 3.0)
    lq, _ = copy.deepcopy(sac).update(o, a, r, o2, torch.ones(8))
    assert lq.item() == 0.0
    lq, _ = sac.update(o, a, r, o2, torch.zeros(8))
    assert 15_000 < lq.item() < 25_000


def test_sac_update_changes_weights():
    torch.manual_seed(0)
    sac = L.SAC(5, 2)
    before = {
        k: [p.detach().clone() for p in getattr(sac, k).parameters()]
        for k in ("actor", "q", "q_targ")
    }
    alpha0 = sac.log_alpha.item()
    g = torch.Generator().manual_seed(1)
    batch = (
        torch.randn(8, 5, generator=g),
        torch.rand(8, 2, generator=g) * 2 - 1,
        torch.randn(8, generator=g),
        torch.randn(8, 5, generator=g),
        (torch.rand(8, generator=g) < 0.3).float(),
    )
    lq, la = sac.update(*batch)
    assert torch.isfinite(lq) and torch.isfinite(la)
    for k, ps in before.items():
        assert all(not torch.equal(a, b) for a, b in zip(ps, getattr(sac, k).parameters())), k
    assert sac.log_alpha.item() != alpha0
    # target moved by tau towards the critic, no further
    for t0, q, t in zip(before["q_targ"], sac.q.parameters(), sac.q_targ.parameters()):
        torch.testing.assert_close(t, t0 + 0.005 * (q.detach() - t0))


def test_twin_critics_are_independent():
    q = L.TwinQ(4)
    x = torch.randn(3, 4)
    out = q(x)
    assert out.shape == (2, 3) and not torch.allclose(out[0], out[1])


def test_choice_and_pruning(tmp_path, monkeypatch):
    """Medium: the first checkpoint in hopper's band (1300-1700) on its 10 episodes and on the
    confirming ones: 10 is in the band on 10 but not on the confirming 50 (1200), so 20 is the
    medium; expert: the best, 60. Kept: every checkpoint up to D4RL's medium-replay size (here
    30) and the expert."""
    monkeypatch.setattr(L, "POLICY_DIR", str(tmp_path))
    sizes = dict(L.D4RL_SIZES, **{"medium-replay": {"hopper": 30}})
    monkeypatch.setattr(L, "D4RL_SIZES", sizes)
    pdir = tmp_path / "hopper"
    pdir.mkdir()
    evals = ((10, 1350, 1200), (20, 1500, 1450), (30, 2500, None), (40, 1400, None))
    evals += ((50, 2000, None), (60, 3000, None))
    for step, ret, confirm in evals:
        (pdir / f"step_{step}.pt").write_bytes(b"x")
        ch = L.update_choice("hopper", step, ret, ret, confirm=lambda c=confirm: c)
        assert (ch.get("medium_step") is not None) == (step >= 20)
    assert ch["medium_step"] == 20 and ch["medium_confirm_return"] == 1450
    assert ch["expert_step"] == 60 and ch["expert_return"] == 3000
    kept = ["chosen.json", "step_10.pt", "step_20.pt", "step_30.pt", "step_60.pt"]
    assert sorted(os.listdir(pdir)) == kept


def test_medium_needs_its_confirmation(tmp_path, monkeypatch):
    """In the band on 10 episodes but with no confirming evaluation, or one above the band,
    a checkpoint is not the medium one."""
    monkeypatch.setattr(L, "POLICY_DIR", str(tmp_path))
    (tmp_path / "hopper").mkdir()
    assert L.update_choice("hopper", 10, 1500, 1500).get("medium_step") is None
    assert (
        L.update_choice("hopper", 20, 1500, 1500, confirm=lambda: 1701).get("medium_step") is None
    )
    assert L.update_choice("hopper", 30, 1500, 1500, confirm=lambda: 1700)["medium_step"] == 30


def test_make_env_time_limit():
    env = L.make_env("walker2d-medium")
    assert env.spec.id == "Walker2d-v5" and env.spec.max_episode_steps == 1000


def test_curves_rows_replace_same_step_of_the_same_run(tmp_path, monkeypatch):
    """A row replaces the one of its run at its step; another env's, or another run's of the same
    env (hopper-s1), stays. A row written before runs were named (no run) is its env's seed 0."""
    monkeypatch.setattr(L, "CURVES", str(tmp_path / "c.csv"))
    monkeypatch.setattr(L, "STATE_DIR", str(tmp_path / "state"))
    (tmp_path / "c.csv").write_text(
        "env,env_steps,wall_s,stochastic_mean,stochastic_std,deterministic_mean\n"
        "hopper,10000,1.0,3.0,1.0,3.0\n"
    )
    row = dict(
        env="hopper",
        run="hopper",
        env_steps=20000,
        wall_s=1.0,
        stochastic_mean=5.0,
        stochastic_std=1.0,
        deterministic_mean=6.0,
    )
    L.append_curve(row)
    L.append_curve(row | {"env": "walker2d", "run": "walker2d"})
    L.append_curve(row | {"run": "hopper-s1", "stochastic_mean": 9.0})
    L.append_curve(
        row | {"stochastic_mean": 7.0}
    )  # a resumed run re-evaluating the same step replaces its row
    rows = L.curves("hopper")
    assert [(r["env_steps"], r["stochastic_mean"]) for r in rows] == [
        ("10000", "3.0"),
        ("20000", "7.0"),
    ]
    assert [r["stochastic_mean"] for r in L.curves("hopper-s1")] == ["9.0"]
    assert len(L.curves("walker2d")) == 1
    assert {r["run"] for r in L.curves("hopper")} == {"hopper"}  # the old row named as it is read


def test_a_fresh_sac_run_starts_from_weights_its_seed_sets(tmp_path, monkeypatch):
    """Two from-scratch runs at seed 3 store the same actor at the end of the warm-up (before any
    update, so: the initial weights), whatever the process drew before, in the run's own folder
    hopper-s3; seed 4 stores another, in hopper-s4."""
    monkeypatch.setattr(L, "WARMUP", 50)
    monkeypatch.setattr(L, "SAVE_EVERY", 50)
    monkeypatch.setattr(L, "BUFFER", 100)
    actors = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        monkeypatch.setattr(L, "POLICY_DIR", str(tmp_path / name / "policies"))
        monkeypatch.setattr(L, "STATE_DIR", str(tmp_path / name / "state"))
        torch.rand(7)  # the global RNG in another state each time
        L.train("hopper", steps=50, seed=seed)
        run = tmp_path / name / "policies" / f"hopper-s{seed}"
        actors.append(torch.load(run / "step_50.pt"))
    assert all(torch.equal(actors[0][k], actors[1][k]) for k in actors[0])
    assert not all(torch.equal(actors[0][k], actors[2][k]) for k in actors[0])


def test_recorded_stream_cuts_episodes_at_terminals_and_resets(tmp_path):
    """Six rows: an episode ending in a terminal at row 2; one cut by the time limit at row 4
    (row 5 starts from a reset, not from row 4's next observation); row 5, the last, unfinished.
    terminals = row 2 only, timeouts = rows 4 and 5. A buffer short of n, or wrapped around
    (t > BUFFER), gives None, as does a missing one, and one that does not hold every step from
    0: a run resumed at step 4 from committed weights has t = 6 but size 2 (rows 0-1 from steps 4
    and 5, the rest zeros)."""
    sdir = tmp_path / "hopper"
    sdir.mkdir()
    o = np.arange(6, dtype=np.float32)[:, None].repeat(2, 1)  # row i observes (i, i)
    o2 = o + 1  # each row's next observation is the next row's own...
    o2[4] = 99  # ...but for row 4, after which the env was reset
    rows = dict(o=o, a=np.zeros((6, 1)), r=np.arange(6.0), o2=o2, d=[0, 0, 1, 0, 0, 0])
    for k, v in rows.items():
        np.save(sdir / f"buf_{k}.npy", np.asarray(v, np.float32))
    torch.save({"t": 6, "size": 6}, sdir / "state.pt")
    out = L.recorded_stream("hopper", 6, str(tmp_path))
    assert out["terminals"].tolist() == [False, False, True, False, False, False]
    assert out["timeouts"].tolist() == [False, False, False, False, True, True]
    assert out["rewards"].tolist() == [0, 1, 2, 3, 4, 5]
    assert L.recorded_stream("hopper", 4, str(tmp_path))["timeouts"].tolist() == [0, 0, 0, 1]
    assert L.recorded_stream("hopper", 7, str(tmp_path)) is None
    torch.save({"t": 6, "size": 2}, sdir / "state.pt")
    assert L.recorded_stream("hopper", 2, str(tmp_path)) is None
    torch.save({"t": L.BUFFER + 1, "size": L.BUFFER}, sdir / "state.pt")
    assert L.recorded_stream("hopper", 6, str(tmp_path)) is None
    assert L.recorded_stream("walker2d", 6, str(tmp_path)) is None


def tiny_sac(tmp_path, monkeypatch):
    """A SAC run of 50 random warm-up steps and a checkpoint every 50, in tmp_path's own folders
    (policies, train_state, curves.csv); D4RL's hopper medium-replay size set to 120; every
    evaluation returns 1500 (in hopper's medium band, so medium is the first checkpoint, 50)."""
    for name, value in (("WARMUP", 50), ("CKPT_EVERY", 50), ("SAVE_EVERY", 50), ("BUFFER", 500)):
        monkeypatch.setattr(L, name, value)
    sizes = dict(L.D4RL_SIZES, **{"medium-replay": {"hopper": 120}})
    monkeypatch.setattr(L, "D4RL_SIZES", sizes)
    monkeypatch.setattr(L, "POLICY_DIR", str(tmp_path / "policies"))
    monkeypatch.setattr(L, "STATE_DIR", str(tmp_path / "train_state"))
    monkeypatch.setattr(L, "CURVES", str(tmp_path / "curves.csv"))
    monkeypatch.setattr(L, "evaluate", lambda *a, **k: (1500.0, 1.0, 1500.0))


def test_medium_replay_is_the_sac_runs_own_buffer_to_d4rls_size(tmp_path, monkeypatch):
    """A tiny SAC run (50 random warm-up steps, checkpoints every 50, 150 steps) keeps its buffer
    beside its policies. With D4RL's size set to 120 and the medium checkpoint at 100, the
    checkpoints cover 50 and 100, so medium-replay is the buffer's first 120 rows, exactly: its
    episodes are contiguous (each row's next observation starts the next row unless the episode
    ended). With the buffer gone it is re-rolled from the checkpoints to the same length."""
    tiny_sac(tmp_path, monkeypatch)
    L.train("hopper", steps=150, seed=0)
    pdir = tmp_path / "policies" / "hopper"
    choice = json.loads((pdir / "chosen.json").read_text())
    choice["medium_step"] = 100
    (pdir / "chosen.json").write_text(json.dumps(choice))
    path = L.build("hopper-medium-replay", str(tmp_path / "a.hdf5"), progress=False, n_envs=2)
    with h5py.File(path) as f:
        got = {k: f[k][()] for k in ("observations", "next_observations", "terminals", "timeouts")}
        assert f.attrs["stream_end"] == 120 and f.attrs["stream"].startswith("recorded")
    buf = np.load(tmp_path / "train_state" / "hopper" / "buf_o.npy")[:120]
    assert np.array_equal(got["observations"], buf)
    ended = got["terminals"] | got["timeouts"]
    same = np.all(got["observations"][1:] == got["next_observations"][:-1], axis=1)
    assert np.array_equal(same, ~ended[:-1]) and ended[-1]
    for f in (tmp_path / "train_state" / "hopper").glob("buf_*.npy"):
        f.unlink()
    path = L.build("hopper-medium-replay", str(tmp_path / "b.hdf5"), progress=False, n_envs=2)
    with h5py.File(path) as f:
        assert len(f["rewards"]) == 120 and f.attrs["stream"].startswith("re-rolled")
        assert json.loads(f.attrs["policy_steps"]) == [50, 100]


def test_sacs_buffer_marks_only_a_fall_as_terminal(tmp_path, monkeypatch):
    """With the time limit at 10 steps, a tiny SAC run's 150 transitions hold episodes cut at 10
    (the random hopper seldom falls that soon) and shorter ones that fell. A cut episode's last
    row has d = 0, so SAC bootstraps there and a recorded medium-replay calls it a timeout; a row
    with d = 1 ends its episode, and every episode shorter than 10 ends in one (a fall)."""
    tiny_sac(tmp_path, monkeypatch)
    monkeypatch.setattr(L, "MAX_STEPS", 10)
    L.train("hopper", steps=150, seed=0)
    sdir = tmp_path / "train_state" / "hopper"
    o, o2, d = (np.load(sdir / f"buf_{k}.npy")[:150] for k in ("o", "o2", "d"))
    reset = np.append(np.any(o[1:] != o2[:-1], axis=1), True)  # the row after starts anew
    last = np.flatnonzero(reset)
    lengths = np.diff(np.append(-1, last))
    assert set(np.flatnonzero(d > 0.5)) <= set(last)
    cut = last[lengths == 10]
    assert len(cut) >= 3 and (d[cut] == 0).mean() > 0.5
    assert (d[last[lengths < 10][:-1]] == 1).all()


def test_a_second_sac_run_keeps_its_own_folders_and_build_run_builds_from_it(
    tmp_path, monkeypatch, capsys
):
    """A tiny SAC run at seed 1 writes its checkpoints, chosen.json and buffer under hopper-s1 and its
    curve rows as run hopper-s1, leaving seed 0's folder (data/policies/hopper) as it was.
    `build --run hopper-s1` builds medium-replay from that run's own buffer; a run that does not
    exist stops with its name and how to make one."""
    tiny_sac(tmp_path, monkeypatch)
    seed0 = tmp_path / "policies" / "hopper"
    seed0.mkdir(parents=True)
    (seed0 / "chosen.json").write_text('{"medium_step": 7}')
    L.train("hopper", steps=150, seed=1)
    assert (seed0 / "chosen.json").read_text() == '{"medium_step": 7}'
    assert sorted(os.listdir(seed0)) == ["chosen.json"]
    run = tmp_path / "policies" / "hopper-s1"
    assert json.loads((run / "chosen.json").read_text())["medium_step"] == 50
    assert [r["env_steps"] for r in L.curves("hopper-s1")] == ["50", "100", "150"]
    assert L.curves("hopper") == []
    out = str(tmp_path / "a.hdf5")
    L.main(["build", "--name", "hopper-medium-replay", "--out", out, "--run", "hopper-s1"])
    buf = np.load(tmp_path / "train_state" / "hopper-s1" / "buf_o.npy")[:120]
    with h5py.File(out) as f:
        assert f.attrs["stream"].startswith("recorded")
        assert np.array_equal(f["observations"][()], buf)
    with pytest.raises(SystemExit):
        L.main(["build", "--name", "hopper-medium", "--out", out, "--run", "hopper-s2"])
    assert "--run hopper-s2: no such run" in capsys.readouterr().err
    # without --run, a dataset that DATASET_RUNS gives to hopper-s1 is built from hopper-s1, and
    # its file names the run; the others from the env's seed-0 run
    monkeypatch.setattr(L, "DATASET_RUNS", {"hopper-medium-replay": "hopper-s1"})
    # a file already there is a build that rows may name: the command refuses, and it stays
    before = open(out, "rb").read()
    with pytest.raises(SystemExit):
        L.main(["build", "--name", "hopper-medium-replay", "--out", out])
    assert "a.hdf5 already holds a dataset; give another --out" in capsys.readouterr().err
    assert open(out, "rb").read() == before
    other = str(tmp_path / "b.hdf5")
    L.main(["build", "--name", "hopper-medium-replay", "--out", other])
    with h5py.File(other) as f:
        assert f.attrs["sac_run"] == "hopper-s1"
        assert np.array_equal(f["observations"][()], buf)
    with pytest.raises(RuntimeError, match="policies/hopper/step_7.pt does not exist"):
        L.main(["build", "--name", "hopper-medium", "--out", str(tmp_path / "c.hdf5")])


def test_train_confirms_the_medium_checkpoint_on_more_episodes(tmp_path, monkeypatch):
    """Every 10-episode evaluation of the tiny run (checkpoints at 50, 100, 150) is in hopper's
    band; the confirming one (MEDIUM_CONFIRM_EPISODES) scores 1200 at 50 and 1500 at 100, so the
    medium checkpoint is 100, and no confirming evaluation runs once it is chosen."""
    tiny_sac(tmp_path, monkeypatch)
    calls = []

    def evaluate(env, layers, episodes=10, seed=0):
        calls.append(episodes)
        if episodes == 10:
            return 1500.0, 1.0, 1500.0
        return (1200.0 if calls.count(episodes) == 1 else 1500.0), 1.0, 1500.0

    monkeypatch.setattr(L, "evaluate", evaluate)
    L.train("hopper", steps=150, seed=0)
    choice = json.loads((tmp_path / "policies" / "hopper" / "chosen.json").read_text())
    assert choice["medium_step"] == 100 and choice["medium_confirm_return"] == 1500.0
    assert calls == [10, L.MEDIUM_CONFIRM_EPISODES, 10, L.MEDIUM_CONFIRM_EPISODES, 10]


def test_train_acts_with_the_live_actor_between_checkpoints(tmp_path, monkeypatch):
    """After warm-up every env step samples from the actor as it is now: each SAC update moves
    the weights `act` sees, also after a checkpoint's evaluation (which reads a copy of them)."""
    tiny_sac(tmp_path, monkeypatch)
    seen = []
    act = L.act

    def recording_act(layers, obs, noise=None):
        seen.append(layers[0][0].clone())
        return act(layers, obs, noise)

    monkeypatch.setattr(L, "act", recording_act)
    L.train("hopper", steps=150, seed=0)
    assert len(seen) == 100  # env steps 50 to 149, after the 50 random ones
    assert all(not torch.equal(a, b) for a, b in zip(seen, seen[1:]))
