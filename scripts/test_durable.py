"""scripts/durable.py: the grid's runs lose at most --checkpoint-minutes of training to a kill, and a run
killed during an evaluation resumes with that evaluation's row, as if it had never stopped."""
import csv
import os
import sys
import types

import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
import durable  # noqa: E402
import qdc  # noqa: E402


def args(tiny_maze, tmp_path, name, **kw):
    base = dict(dataset=tiny_maze, steps=20, batch_size=8, K=5, embed_dim=32, n_layers=1, eval_every=10,
                eval_episodes=1, log_every=5, n_candidates=8, out_dir=str(tmp_path), run_name=name)
    return [f"--{k.replace('_', '-')}={v}" for k, v in (base | kw).items()]


def dies(*a, **k):
    raise RuntimeError("the eval env crashed")


def dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, name):
    """Run `name` until its evaluation at step 10 crashes (after the checkpoint saved before it)."""
    real = qdc.evaluate
    monkeypatch.setattr(qdc, "evaluate", dies)
    with pytest.raises(RuntimeError, match="crashed"):
        durable.main(args(tiny_maze, tmp_path, name))
    monkeypatch.setattr(qdc, "evaluate", real)


def rows(path):
    return [{k: v for k, v in r.items() if k not in ("steps_per_s", "eval_seconds")}
            for r in csv.DictReader(open(os.path.join(path, "log.csv")))]


def test_a_run_that_dies_during_a_midway_evaluation_resumes_with_that_row(tmp_path, tiny_maze, monkeypatch):
    """20 steps, a row every 5, evaluations at 10 and 20. Run b dies during the evaluation at 10 (after
    the checkpoint saved before it); run c dies after writing step 10's row but before the checkpoint
    after it. Each resumes at step 10 without training again: it evaluates, writes that row once, and
    both logs then equal uninterrupted run a's in every loss and score (a positive steps/s in the row)."""
    durable.main(args(tiny_maze, tmp_path, "a"))
    real_ckpt, real_step = qdc.Run.checkpoint, qdc.QDC.train_step
    dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, "b")

    def killed_after_the_row(self, step, **extra):
        if step == 10 and not extra:
            raise RuntimeError("killed")
        real_ckpt(self, step, **extra)

    monkeypatch.setattr(qdc.Run, "checkpoint", killed_after_the_row)
    with pytest.raises(RuntimeError, match="killed"):
        durable.main(args(tiny_maze, tmp_path, "c"))
    monkeypatch.setattr(qdc.Run, "checkpoint", real_ckpt)
    assert [r["step"] for r in rows(tmp_path / "c")] == ["5", "10"]
    steps = []
    monkeypatch.setattr(qdc.QDC, "train_step", lambda self, b: (steps.append(self.step_count), real_step(self, b))[1])
    busy = {}
    for name in "bc":
        busy[name] = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["pending"]
        assert busy[name]["n_sum"] == 5 and busy[name]["seconds"] > 0    # steps 6-10 and their training time
        durable.main(["--resume", str(tmp_path / name)])
    assert steps == list(range(10, 20)) * 2                    # steps 11-20, twice: nothing trained again
    a, b, c = (rows(tmp_path / r) for r in "abc")
    assert [r["step"] for r in a] == ["5", "10", "15", "20"] and a[1]["eval_score"] != ""
    assert a == b == c
    restored = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))[1]      # the row b made on resuming
    assert float(restored["steps_per_s"]) == pytest.approx(5 / busy["b"]["seconds"], rel=0.5)  # timed before it died


def test_checkpoints_are_also_saved_on_a_timer_at_logged_steps(tmp_path, tiny_maze, monkeypatch):
    """A run killed without warning keeps the work of its last timed checkpoint. The clock here advances
    one minute per training step; 9 steps, no evaluation, --checkpoint-minutes 3. A row every step:
    checkpoints at 3, 6 and the last, 9 (and qdc.py's at step 0). A row every 2 steps: the timer is read
    only at logged steps (2, 4, 6, 8), so 4 and 8 (a checkpoint between rows would make a resumed row
    average fewer steps), and 9. Timer off (0): only the last."""
    saved, clock = [], [0.0]
    real_ckpt, real_step = qdc.Run.checkpoint, qdc.QDC.train_step
    monkeypatch.setattr(qdc.Run, "checkpoint", lambda self, step, **k: (saved.append(step), real_ckpt(self, step, **k)))
    monkeypatch.setattr(qdc.QDC, "train_step", lambda self, b: (clock.__setitem__(0, clock[0] + 60), real_step(self, b))[1])
    monkeypatch.setattr(durable, "time", types.SimpleNamespace(time=lambda: clock[0]))
    for minutes, every, expected in ((3.0, 1, [0, 3, 6, 9]), (3.0, 2, [0, 4, 8, 9]), (0.0, 1, [0, 9])):
        saved.clear()
        durable.main(args(tiny_maze, tmp_path, f"t{minutes:g}-{every}", steps=9, log_every=every, eval_episodes=0)
                     + ["--checkpoint-minutes", str(minutes)])
        assert sorted(set(saved)) == expected, (minutes, every)
    with pytest.raises(ValueError, match="--checkpoint-minutes -1.0: must be 0 or more"):
        durable.main(["--checkpoint-minutes", "-1"])


def test_a_checkpoint_of_the_previous_format_resumes_with_the_same_losses(tmp_path, tiny_maze):
    """qdc-checkpoint-2 kept η, clip, K, the period, scale and targets in a `settings` dict beside a config
    that said "from the table" (η -1, K 0, ...). Such a checkpoint (made here from a new one at step 10)
    resumes to step 20 with the losses and scores of a run that never stopped."""
    durable.main(args(tiny_maze, tmp_path, "a"))
    durable.main(args(tiny_maze, tmp_path, "old", steps=10))
    path = tmp_path / "old" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    c = ckpt["config"]
    ckpt["settings"] = dict(eta=c["eta"], grad_clip=c["grad_clip"], K=c["K"], lr_period=c["lr_period"],
                            rtg_scale=c["rtg_scale"], targets=list(c["targets"]))
    ckpt["config"] = c | dict(eta=-1.0, grad_clip=-1.0, K=0, lr_period=0, rtg_scale=0.0, targets="", qt_code="",
                              checkpoint_minutes=10.0)
    ckpt["format"] = "qdc-checkpoint-2"
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="not a qdc-checkpoint-3"):
        qdc.load_checkpoint(str(path))
    durable.main(["--resume", str(tmp_path / "old"), "--steps", "20"])
    assert rows(tmp_path / "a") == rows(tmp_path / "old")


def test_a_pending_row_once_written_is_not_made_again(tmp_path, tiny_maze, monkeypatch):
    """Run b dies during its evaluation at step 10. Its resume makes that evaluation, writes the row,
    saves a checkpoint that no longer holds a pending row, and is killed before its next step. Resumed
    again, it evaluates only at step 20 (not at 10 a second time) and its log holds each row once."""
    real_train = qdc.train
    dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, "b")
    monkeypatch.setattr(qdc, "train", lambda *a, **k: dies())
    with pytest.raises(RuntimeError, match="crashed"):
        durable.main(["--resume", str(tmp_path / "b")])
    monkeypatch.setattr(qdc, "train", real_train)
    assert not torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True).get("pending")
    assert [r["step"] for r in rows(tmp_path / "b")] == ["5", "10"] and rows(tmp_path / "b")[1]["eval_score"] != ""
    evaluated, real_run_eval = [], qdc.Run.evaluate
    monkeypatch.setattr(qdc.Run, "evaluate", lambda self, step: (evaluated.append(step), real_run_eval(self, step))[1])
    durable.main(["--resume", str(tmp_path / "b")])
    assert evaluated == [20] and [r["step"] for r in rows(tmp_path / "b")] == ["5", "10", "15", "20"]


def test_upgrade_folds_the_old_settings_into_the_config():
    """qdc-checkpoint-2 kept η, clip, K, the period, scale and targets in `settings`, the config saying
    "from the table" (η -1, K 0, ...). upgrade() writes them into the config (targets a tuple), drops
    checkpoint_minutes and an empty qt_code, and renames "dc" written before DC's own recipe (no
    lr_schedule in its config: today's bc) to bc; one with lr_schedule stays dc. A checkpoint trained
    with --qt-code is refused; one of today's format is returned as it is."""
    settings = dict(eta=5.0, grad_clip=20, K=20, lr_period=100_000, rtg_scale=10.0, targets=[300.0, 20.0])
    config = dict(method="dc", eta=-1.0, grad_clip=-1.0, K=0, lr_period=0, rtg_scale=0.0, targets="", qt_code="",
                  checkpoint_minutes=10.0, lr=3e-4)
    old = dict(format="qdc-checkpoint-2", step=7, settings=settings, config=config)
    new = durable.upgrade(old)
    c = new["config"]
    assert new["format"] == qdc.CKPT_FORMAT and new["step"] == 7 and old["config"]["method"] == "dc"
    assert (c["eta"], c["grad_clip"], c["K"], c["lr_period"], c["rtg_scale"], c["targets"]) == \
        (5.0, 20, 20, 100_000, 10.0, (300.0, 20.0))
    assert c["method"] == "bc" and "qt_code" not in c and "checkpoint_minutes" not in c
    assert qdc.config_from(c).targets == (300.0, 20.0)
    assert durable.upgrade(dict(old, config=config | {"lr_schedule": "warmup"}))["config"]["method"] == "dc"
    with pytest.raises(ValueError, match="trained with --qt-code"):
        durable.upgrade(dict(old, config=config | {"qt_code": "init"}))
    today = dict(format=qdc.CKPT_FORMAT, config=dict(method="dc"))
    assert durable.upgrade(today) is today


# --holdout: a diagnostic of the critic, kept out of qdc.py (the paper trains on all the data)
from test_qdc import constant_critic, make_agent, tiny_arrays, window_batch  # noqa: E402


def test_heldout_trajectories_never_enter_training():
    """Ten 3-step trajectories (episode e has state[1] = 10·e), holdout 0.2: floor(0.2·10) = 2 are
    held out. Training windows come from the other 8 only, the held-out rows from those 2 only,
    and the split is the same at every call. holdout 0.05 holds out floor(0.5) = 0; a single
    trajectory is never held out (training needs one)."""
    arrays = tiny_arrays([0.0] * 30, ends=list(range(2, 30, 3)))
    ds = qdc.Dataset(arrays)
    held_rows = durable.hold_out(ds, 0.2)
    episode = lambda b: set((b["states"][:, -1, 1] * ds.state_std[1] + ds.state_mean[1]).div(10).round().long().tolist())
    train = episode(ds.sample(2000, 1, torch.Generator().manual_seed(0)))
    held = episode(ds.sample(300, 1, torch.Generator().manual_seed(0), rows=held_rows))
    assert len(train) == 8 and len(held) == 2 and train | held == set(range(10))
    assert torch.equal(held_rows, durable.hold_out(qdc.Dataset(arrays), 0.2))
    assert len(durable.hold_out(qdc.Dataset(arrays), 0.05)) == 0
    assert len(durable.hold_out(qdc.Dataset(tiny_arrays([0.0] * 5, ends=[4])), 0.5)) == 0


def test_heldout_td_error_is_eq7_without_a_step():
    """Online critics Q1 ≡ 2, Q2 ≡ 4, targets Q1' ≡ 3, Q2' ≡ 7, γ = ½, r = (1, 2, 4, 8): Q̂ = (3.375, 4.75, 5.5, ·).
    Eq. (7) over m = 0, 1, 2: Q1 gives 1.375² + 2.75² + 3.5² = 21.703125, Q2 0.625² + 0.75² + 1.5² = 3.203125;
    (21.703125 + 3.203125) / 3 = 8.3020833. Measuring it changes no weight."""
    agent = make_agent(1.0, gamma=0.5)
    constant_critic(agent.critic_target, 3.0, 7.0), constant_critic(agent.critic, 2.0, 4.0)
    before = [p.clone() for p in agent.critic.parameters()]
    td = durable.td_error(agent, window_batch([[1.0, 2, 4, 8]], [False]))
    assert td.item() == pytest.approx(24.90625 / 3, abs=1e-6)
    assert all(torch.equal(p, q) for p, q in zip(before, agent.critic.parameters()))


def test_holdout_runs_log_the_heldout_td_error_and_check_the_fraction(tmp_path, tiny_maze):
    """A durable run with --holdout 0.1 logs td_heldout > 0 at every row, measured on the same 512 held-out
    windows for every training seed; --holdout 0.7 is refused."""
    durable.main(args(tiny_maze, tmp_path, "h", holdout=0.1))
    assert all(float(r["td_heldout"]) > 0 for r in rows(tmp_path / "h"))
    cfg = lambda seed: durable.DurableConfig(dataset=tiny_maze, K=5, embed_dim=32, n_layers=1, eval_episodes=0,
                                             holdout=0.2, seed=seed, out_dir=str(tmp_path), run_name=f"w{seed}")
    r0, r1 = (qdc.setup_run(cfg(seed), run_cls=durable.DurableRun) for seed in (0, 1))
    assert r0.held["mask"].shape == (512, 5) and all(torch.equal(r0.held[k], r1.held[k]) for k in r0.held)
    with pytest.raises(ValueError, match=r"--holdout 0.7: must lie in \[0, 0.5\]"):
        durable.main(args(tiny_maze, tmp_path, "h2", holdout=0.7))
