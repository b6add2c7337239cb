"""scripts/durable.py: the grid's runs lose at most --checkpoint-minutes of training to a kill, and a run
killed during an evaluation resumes with that evaluation's row, as if it had never stopped."""

import copy
import csv
import dataclasses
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
    base = dict(
        dataset=tiny_maze,
        steps=20,
        batch_size=8,
        K=5,
        embed_dim=32,
        n_layers=1,
        eval_every=10,
        eval_episodes=1,
        log_every=5,
        n_candidates=8,
        out_dir=str(tmp_path),
        run_name=name,
    )
    return [f"--{k.replace('_', '-')}={v}" for k, v in (base | kw).items()]


def dies(*a, **k):
    raise RuntimeError("the eval env crashed")


def dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, name):
    """Run `name` until its evaluation at step 10 crashes (after the checkpoint saved before it)."""
    real = qdc.evaluate
    monkeypatch.setattr(qdc, "evaluate", dies)
    with pytest.raises(RuntimeError, match="crashed"):
        durable.cli(args(tiny_maze, tmp_path, name))
    monkeypatch.setattr(qdc, "evaluate", real)


def rows(path):
    return [
        {k: v for k, v in r.items() if k not in ("steps_per_s", "eval_seconds")}
        for r in csv.DictReader(open(os.path.join(path, "log.csv")))
    ]


def test_a_run_that_dies_during_a_midway_evaluation_resumes_with_that_row(
    tmp_path, tiny_maze, monkeypatch
):
    """20 steps, a row every 5, evaluations at 10 and 20. Run b dies during the evaluation at 10 (after
    the checkpoint saved before it); run c dies after writing step 10's row but before the checkpoint
    after it. Each resumes at step 10 without training again: it evaluates, writes that row once, and
    both logs then equal uninterrupted run a's in every loss and score (a positive steps/s in the row)."""
    durable.cli(args(tiny_maze, tmp_path, "a"))
    real_ckpt, real_step = qdc.Run.checkpoint, qdc.QDC.train_step
    dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, "b")

    def killed_after_the_row(self, step):
        if step == 10 and not self.pending:
            raise RuntimeError("killed")
        real_ckpt(self, step)

    monkeypatch.setattr(qdc.Run, "checkpoint", killed_after_the_row)
    with pytest.raises(RuntimeError, match="killed"):
        durable.cli(args(tiny_maze, tmp_path, "c"))
    monkeypatch.setattr(qdc.Run, "checkpoint", real_ckpt)
    assert [r["step"] for r in rows(tmp_path / "c")] == ["5", "10"]
    steps = []
    monkeypatch.setattr(
        qdc.QDC,
        "train_step",
        lambda self, b: (steps.append(self.step_count), real_step(self, b))[1],
    )
    busy = {}
    for name in "bc":
        busy[name] = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["pending"]
        # steps 6-10 and their training time
        assert busy[name]["n_sum"] == 5 and busy[name]["seconds"] > 0
        durable.cli(["--resume", str(tmp_path / name)])
    assert steps == list(range(10, 20)) * 2  # steps 11-20, twice: nothing trained again
    a, b, c = (rows(tmp_path / r) for r in "abc")
    assert [r["step"] for r in a] == ["5", "10", "15", "20"] and a[1]["eval_score"] != ""
    assert a == b == c
    # the row b made on resuming, timed before it died
    restored = list(csv.DictReader(open(tmp_path / "b" / "log.csv")))[1]
    assert float(restored["steps_per_s"]) == pytest.approx(5 / busy["b"]["seconds"], rel=0.5)


def test_checkpoints_are_also_saved_on_a_timer_at_logged_steps(tmp_path, tiny_maze, monkeypatch):
    """A run killed without warning keeps the work of its last timed checkpoint. The clock here advances
    one minute per training step; 9 steps, no evaluation, --checkpoint-minutes 3. A row every step:
    checkpoints at 3, 6 and the last, 9 (and qdc.py's at step 0). A row every 2 steps: the timer is read
    only at logged steps (2, 4, 6, 8), so 4 and 8 (a checkpoint between rows would make a resumed row
    average fewer steps), and 9. Timer off (0): only the last."""
    saved, clock = [], [0.0]
    real_ckpt, real_step = qdc.Run.checkpoint, qdc.QDC.train_step
    monkeypatch.setattr(
        qdc.Run,
        "checkpoint",
        lambda self, step, **k: (saved.append(step), real_ckpt(self, step, **k)),
    )
    monkeypatch.setattr(
        qdc.QDC,
        "train_step",
        lambda self, b: (clock.__setitem__(0, clock[0] + 60), real_step(self, b))[1],
    )
    monkeypatch.setattr(durable, "time", types.SimpleNamespace(time=lambda: clock[0]))
    for minutes, every, expected in (
        (3.0, 1, [0, 3, 6, 9]),
        (3.0, 2, [0, 4, 8, 9]),
        (0.0, 1, [0, 9]),
    ):
        saved.clear()
        durable.cli(
            args(
                tiny_maze,
                tmp_path,
                f"t{minutes:g}-{every}",
                steps=9,
                log_every=every,
                eval_episodes=0,
            )
            + ["--checkpoint-minutes", str(minutes)]
        )
        assert sorted(set(saved)) == expected, (minutes, every)
    with pytest.raises(ValueError, match="--checkpoint-minutes -1.0: must be 0 or more"):
        durable.cli(["--checkpoint-minutes", "-1"])


def test_a_checkpoint_of_the_previous_format_resumes_with_the_same_losses(tmp_path, tiny_maze):
    """qdc-checkpoint-2 kept η, clip, K, the period, scale and targets in a `settings` dict beside a config
    that said "from the table" (η -1, K 0, ...). Such a checkpoint (made here from a new one at step 10)
    resumes to step 20 with the losses and scores of a run that never stopped."""
    durable.cli(args(tiny_maze, tmp_path, "a"))
    durable.cli(args(tiny_maze, tmp_path, "old", steps=10))
    path = tmp_path / "old" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    c = ckpt["config"]
    ckpt["settings"] = dict(
        eta=c["eta"],
        grad_clip=c["grad_clip"],
        K=c["K"],
        lr_period=c["lr_period"],
        rtg_scale=c["rtg_scale"],
        targets=list(c["targets"]),
    )
    ckpt["config"] = c | dict(
        eta=-1.0,
        grad_clip=-1.0,
        K=0,
        lr_period=0,
        rtg_scale=0.0,
        targets="",
        qt_code="",
        checkpoint_minutes=10.0,
    )
    ckpt["format"] = "qdc-checkpoint-2"
    torch.save(ckpt, path)
    assert durable.load_checkpoint(str(path))["config"]["K"] == c["K"]  # upgraded as it is read
    durable.cli(["--resume", str(tmp_path / "old"), "--steps", "20"])
    assert rows(tmp_path / "a") == rows(tmp_path / "old")


def test_a_pending_row_once_written_is_not_made_again(tmp_path, tiny_maze, monkeypatch):
    """Run b dies during its evaluation at step 10. Its resume makes that evaluation, writes the row,
    saves a checkpoint that no longer holds a pending row, and is killed before its next step. Resumed
    again, it evaluates only at step 20 (not at 10 a second time) and its log holds each row once."""
    real_train = qdc.train
    dies_in_its_first_evaluation(monkeypatch, tiny_maze, tmp_path, "b")
    monkeypatch.setattr(qdc, "train", lambda *a, **k: dies())
    with pytest.raises(RuntimeError, match="crashed"):
        durable.cli(["--resume", str(tmp_path / "b")])
    monkeypatch.setattr(qdc, "train", real_train)
    assert not torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True).get("pending")
    assert [r["step"] for r in rows(tmp_path / "b")] == ["5", "10"] and rows(tmp_path / "b")[1][
        "eval_score"
    ] != ""
    evaluated, real_run_eval = [], qdc.Run.evaluate
    monkeypatch.setattr(
        qdc.Run,
        "evaluate",
        lambda self, step: (evaluated.append(step), real_run_eval(self, step))[1],
    )
    durable.cli(["--resume", str(tmp_path / "b")])
    assert evaluated == [20] and [r["step"] for r in rows(tmp_path / "b")] == [
        "5",
        "10",
        "15",
        "20",
    ]


def test_upgrade_folds_the_old_settings_into_the_config():
    """qdc-checkpoint-2 kept η, clip, K, the period, scale and targets in `settings`, the config saying
    "from the table" (η -1, K 0, ...). upgrade() writes them into the config (targets a tuple), drops
    checkpoint_minutes and an empty qt_code, and renames "dc" written before DC's own recipe (no
    lr_schedule in its config: today's bc) to bc; one with lr_schedule stays dc. A checkpoint trained
    with --qt-code is refused; one of today's format is returned as it is."""
    settings = dict(
        eta=5.0, grad_clip=20, K=20, lr_period=100_000, rtg_scale=10.0, targets=[300.0, 20.0]
    )
    config = dict(
        method="dc",
        eta=-1.0,
        grad_clip=-1.0,
        K=0,
        lr_period=0,
        rtg_scale=0.0,
        targets="",
        qt_code="",
        checkpoint_minutes=10.0,
        lr=3e-4,
    )
    old = dict(format="qdc-checkpoint-2", step=7, settings=settings, config=config)
    new = durable.upgrade(old)
    c = new["config"]
    assert new["format"] == qdc.CKPT_FORMAT and new["step"] == 7 and old["config"]["method"] == "dc"
    assert (c["eta"], c["grad_clip"], c["K"], c["lr_period"], c["rtg_scale"], c["targets"]) == (
        5.0,
        20,
        20,
        100_000,
        10.0,
        (300.0, 20.0),
    )
    assert c["method"] == "bc" and "qt_code" not in c and "checkpoint_minutes" not in c
    assert durable.config_from(c).targets == (300.0, 20.0)
    assert (
        durable.upgrade(dict(old, config=config | {"lr_schedule": "warmup"}))["config"]["method"]
        == "dc"
    )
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

    def episode(b):
        return set(
            (b["states"][:, -1, 1] * ds.state_std[1] + ds.state_mean[1])
            .div(10)
            .round()
            .long()
            .tolist()
        )

    train = episode(ds.sample(2000, 1, torch.Generator().manual_seed(0)))
    held_out = copy.copy(ds)
    held_out.train_rows = held_rows
    held = episode(held_out.sample(300, 1, torch.Generator().manual_seed(0)))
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
    durable.cli(args(tiny_maze, tmp_path, "h", holdout=0.1))
    assert all(float(r["td_heldout"]) > 0 for r in rows(tmp_path / "h"))

    def cfg(seed):
        return durable.DurableConfig(
            dataset=tiny_maze,
            K=5,
            embed_dim=32,
            n_layers=1,
            eval_episodes=0,
            holdout=0.2,
            seed=seed,
            out_dir=str(tmp_path),
            run_name=f"w{seed}",
        )

    r0, r1 = (durable.DurableRun(cfg(seed)) for seed in (0, 1))
    assert r0.held["mask"].shape == (512, 5) and all(
        torch.equal(r0.held[k], r1.held[k]) for k in r0.held
    )
    with pytest.raises(ValueError, match=r"--holdout 0.7: must lie in \[0, 0.5\]"):
        durable.cli(args(tiny_maze, tmp_path, "h2", holdout=0.7))


# ── resume, signals, --eval-only (moved here from test_run.py with the code they test) ────────
from test_qdc import tiny_config  # noqa: E402


def interrupted(monkeypatch, at: int, train):
    """train() with a SIGINT sent during training step `at` (the step finishes; the run stops as a
    signal would stop it); what train returns."""
    import signal

    real_step = qdc.QDC.train_step

    def step_then_interrupt(self, batch):
        out = real_step(self, batch)
        if self.step_count == at:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(qdc.QDC, "train_step", step_then_interrupt)
    try:
        return train()
    finally:
        monkeypatch.setattr(qdc.QDC, "train_step", real_step)


def test_resume_gives_the_same_losses_as_an_uninterrupted_run(tmp_path, tiny_maze, monkeypatch):
    """Run A: 30 steps straight. Run B: the same config, stopped by a SIGINT during step 20
    (the step finishes, a checkpoint is saved), then resumed to 30 (a stray log row written after
    the checkpoint, as a kill -9 would leave, is dropped). Run C: 20 steps, finished,
    then extended to 30 (the LR schedule does not depend on --steps). Same seed, CPU: every
    logged loss of B and C equals A's. Resuming with another config is refused; the options the table
    filled in (η, K, ...) need not be given again."""

    durable.main(tiny_config(tmp_path, tiny_maze, run_name="a", eval_episodes=0))
    stopped = interrupted(
        monkeypatch,
        20,
        lambda: durable.main(tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0)),
    )
    assert stopped["interrupted"] and stopped["step"] == 20
    with open(
        tmp_path / "b" / "log.csv", "a"
    ) as f:  # a row logged after the checkpoint (then kill -9)
        f.write("25,9,9,9,9,9,9,9,,,,\n")
    with pytest.raises(ValueError, match="another config"):
        durable.main(
            tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0, lr=1e-3),
            resume=str(tmp_path / "b"),
        )
    with pytest.raises(ValueError, match=r"mixer='conv' \(given 'attention'\)"):
        durable.main(
            tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0, mixer="attention"),
            resume=str(tmp_path / "b"),
        )
    durable.main(
        tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0), resume=str(tmp_path / "b")
    )
    # Run C: a finished 20-step run, extended to 30 by --resume with a larger --steps
    durable.main(tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0, steps=20))
    with pytest.raises(ValueError, match="cannot shorten"):
        durable.main(
            tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0, steps=10),
            resume=str(tmp_path / "c"),
        )
    durable.main(
        tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0), resume=str(tmp_path / "c")
    )
    a, b, c = ((tmp_path / r / "log.csv").read_text().splitlines() for r in "abc")

    def losses(rows):
        return [r.split(",")[:6] for r in rows]  # step, critic, bc, q, alpha, q_mean

    assert len(a) == 4 and losses(a) == losses(b) == losses(c)


def test_a_stop_between_rows_resumes_into_the_uninterrupted_runs_rows(
    tmp_path, tiny_maze, monkeypatch
):
    """A row every 10 steps, 30 steps, QT's cosine period 40 and the target policy's EMA from
    step 5 every 2 (so the LR schedulers, the step count and π_θ' each change what a resumed run
    trains). Run B stops on a SIGINT during step 17: its checkpoint is at 17 and carries the
    losses of steps 11-17, no row is written at 17, and resumed it writes rows 20 and 30 equal
    to uninterrupted run A's (the row at 20 averaging steps 11-20, as A's does). After the
    reload the schedulers and step count stand at 17: the actor's LR is lr·½(1 + cos(17π/40)) =
    0.616723·lr."""

    def config(name):
        return tiny_config(
            tmp_path,
            tiny_maze,
            run_name=name,
            eval_episodes=0,
            lr_period=40,
            ema_start=5,
            ema_every=2,
        )

    durable.main(config("a"))
    stopped = interrupted(monkeypatch, 17, lambda: durable.main(config("b")))
    assert stopped["interrupted"] and stopped["step"] == 17
    assert [r["step"] for r in rows(tmp_path / "b")] == ["10"]
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 17 and ckpt["pending"]["n_sum"] == 7 and ckpt["pending"]["carry"]
    run = durable.DurableRun(config("b"))
    run.reopen(str(tmp_path / "b"), ckpt)
    lr = run.agent.actor_opt.param_groups[0]["lr"]
    assert run.agent.step_count == 17 and run.agent.actor_sched.last_epoch == 17
    assert lr == pytest.approx(3e-4 * 0.616723, rel=1e-6)  # cos(17π/40) = 0.233445
    durable.main(config("b"), resume=str(tmp_path / "b"))
    assert rows(tmp_path / "b") == rows(tmp_path / "a")


def test_a_resume_refuses_every_changed_field_but_the_schedules_and_places():
    """Only the length, the evaluation and logging schedule, the device, the output place and
    --download may change on --resume; any other field given with another value (every one of
    them, each alone) is refused, naming it, and a field left at None (from the tables) is not."""
    assert durable.RESUMABLE == {
        "steps",
        "eval_every",
        "eval_episodes",
        "log_every",
        "device",
        "out_dir",
        "run_name",
        "download",
    }
    base = durable.DurableConfig(
        K=20, eta=1.0, grad_clip=9.0, lr_period=100, rtg_scale=10.0, targets=(300.0,)
    )
    saved = dataclasses.asdict(base)
    for f in dataclasses.fields(durable.DurableConfig):
        v = getattr(base, f.name)
        if isinstance(v, bool):
            other = not v
        elif isinstance(v, (int, float)):
            other = (v / 2 if v else 0.25) if isinstance(v, float) else v + 1
        elif isinstance(v, tuple):
            other = (1.0,)
        else:
            other = f"{v}-x"
        given = dataclasses.replace(base, **{f.name: other})
        if f.name in durable.RESUMABLE:
            durable.check_resumable(given, saved, {"step": 0}, "RUN")
            continue
        with pytest.raises(ValueError, match=f"another config: {f.name}="):
            durable.check_resumable(given, saved, {"step": 0}, "RUN")
    # a field the table filled in need not be given again
    durable.check_resumable(dataclasses.replace(base, eta=None), saved, {"step": 0}, "RUN")
    # a run plain qdc.py wrote has no holdout: asking for one now is refused, not dropped
    plain = {k: v for k, v in saved.items() if k != "holdout"}
    durable.check_resumable(base, plain, {"step": 0}, "RUN")
    with pytest.raises(ValueError, match=r"another config: holdout unset \(given 0.25\)"):
        durable.check_resumable(dataclasses.replace(base, holdout=0.25), plain, {"step": 0}, "RUN")


def test_a_run_resumes_only_on_the_device_type_it_trained_on(tmp_path, tiny_maze):
    """The checkpoint records the device type the run trained on (cpu here); a resume that would
    land on another type stops before training, naming the type and the flag that resumes it
    (the sampling generator's state and dropout's stream belong to one device type)."""
    durable.main(tiny_config(tmp_path, tiny_maze, run_name="d", eval_episodes=0, steps=10))
    ckpt = torch.load(tmp_path / "d" / "checkpoint.pt", weights_only=True)
    assert ckpt["device"] == "cpu" and "cuda" not in ckpt["rng"]
    ckpt["device"] = "cuda"
    more = tiny_config(tmp_path, tiny_maze, run_name="d", eval_episodes=0, steps=20)
    with pytest.raises(ValueError, match="trained on cuda, .* resume it with --device cuda"):
        durable.main(more, resume=str(tmp_path / "d"), ckpt=ckpt)
    assert [r["step"] for r in rows(tmp_path / "d")][-1] == "10"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cuda_run_resumes_its_dropout_stream(tmp_path, tiny_maze, monkeypatch):
    """On CUDA dropout draws from the device's generator: the checkpoint holds its state, and a
    run stopped at step 20 and resumed logs what an uninterrupted one does."""

    def config(name):
        return tiny_config(tmp_path, tiny_maze, run_name=name, eval_episodes=0, device="cuda")

    durable.main(config("a"))
    interrupted(monkeypatch, 20, lambda: durable.main(config("b")))
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ckpt["device"] == "cuda" and "cuda" in ckpt["rng"]
    durable.main(config("b"), resume=str(tmp_path / "b"))
    assert rows(tmp_path / "b") == rows(tmp_path / "a")


def test_a_failing_final_evaluation_loses_nothing(tmp_path, tiny_maze, monkeypatch, capsys):
    """qdc.py, 20 steps, evaluations at 10 and 20; the evaluation at 20 fails. The checkpoint of step 10
    is kept, so durable.py's --resume trains steps 11-20 again and evaluates: the log then equals an
    uninterrupted run's in every loss and score (durable.py's td_heldout column aside, empty without
    --holdout), and the last progress line shows the final score."""
    import csv

    def conf(name):
        return tiny_config(tmp_path, tiny_maze, run_name=name, steps=20, eval_every=10, log_every=5)

    qdc.main(conf("a"))
    real, calls = qdc.evaluate, []

    def second_fails(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("the eval env crashed")
        return real(*a, **k)

    monkeypatch.setattr(qdc, "evaluate", second_fails)
    with pytest.raises(RuntimeError, match="crashed"):
        qdc.main(conf("r"))
    assert torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)["step"] == 10
    monkeypatch.setattr(qdc, "evaluate", real)
    capsys.readouterr()
    out = durable.main(conf("r"), resume=str(tmp_path / "r"))
    last = [r for r in capsys.readouterr().out.splitlines() if r.startswith("step")][-1]
    assert f"eval@20 {out['final']['score']:.1f}" in last
    a, r = (list(csv.DictReader(open(tmp_path / n / "log.csv"))) for n in "ar")
    skip = ("steps_per_s", "eval_seconds", "td_heldout")

    def same(rows):
        return [{k: v for k, v in x.items() if k not in skip} for x in rows]

    assert [x["step"] for x in r] == ["5", "10", "15", "20"] and same(a) == same(r)


def test_an_interrupted_run_exits_130_and_says_how_to_resume(tmp_path, tiny_maze):
    """SIGINT during training: the step finishes, a checkpoint is saved, the exit status is 130."""
    import signal
    import subprocess
    import sys

    args = [
        sys.executable,
        os.path.join(HERE, "durable.py"),
        "--dataset",
        tiny_maze,
        "--steps",
        "100000",
        "--batch-size",
        "8",
        "--K",
        "5",
        "--embed-dim",
        "32",
        "--n-layers",
        "1",
        "--eval-episodes",
        "0",
        "--log-every",
        "1",
        "--out-dir",
        str(tmp_path),
        "--run-name",
        "r",
    ]
    p = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    for line in p.stdout:
        if line.startswith("step"):
            p.send_signal(signal.SIGINT)
            break
    rest, _ = p.communicate(timeout=120)
    assert p.returncode == 130 and f"--resume {tmp_path / 'r'}" in rest
    assert torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)["step"] >= 1


def test_a_stop_asked_during_an_evaluation_step_keeps_that_evaluation(
    tmp_path, tiny_maze, monkeypatch
):
    """SIGINT arrives during step 10, which the loop follows with its row, evaluation and checkpoint:
    those are made as scheduled and the run stops before step 11, at step 10. Resumed, it logs what
    uninterrupted run a logs, step 10's evaluation included."""

    durable.cli(args(tiny_maze, tmp_path, "a"))
    stopped = interrupted(monkeypatch, 10, lambda: durable.cli(args(tiny_maze, tmp_path, "b")))
    assert stopped["interrupted"] and stopped["step"] == 10
    assert [r["step"] for r in rows(tmp_path / "b")] == ["5", "10"] and rows(tmp_path / "b")[1][
        "eval_score"
    ] != ""
    durable.cli(["--resume", str(tmp_path / "b")])
    assert rows(tmp_path / "b") == rows(tmp_path / "a")


def test_a_second_signal_aborts_at_once_and_the_handlers_come_back():
    """The first SIGINT asks the loop to stop after its step; a second raises KeyboardInterrupt there and
    then. Outside the block, the handlers that were there before are back."""
    import signal

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with durable.stop_requests([]) as stop:
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop == [signal.SIGTERM]
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_checkpoint_from_another_program_is_refused(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"weights": torch.zeros(1)}, p)
    with pytest.raises(ValueError, match="not a qdc-checkpoint"):
        durable.load_checkpoint(str(p))


def test_a_run_killed_before_its_first_checkpoint_resumes_from_step_0(
    tmp_path, tiny_maze, monkeypatch
):
    """A run dies at step 3, long before its first evaluation (like a kill -9 in its first seconds): its
    folder holds the checkpoint made at step 0 and the rows so far. --resume starts it again from step 0
    in that folder, with the saved config, and its log equals an uninterrupted run's; a new run of that
    name is refused."""
    import csv

    def conf(name, **kw):
        return tiny_config(
            tmp_path, tiny_maze, run_name=name, steps=10, log_every=1, eval_episodes=0, **kw
        )

    durable.main(conf("a"))
    real_step = qdc.QDC.train_step

    def dies(self, b):
        if self.step_count == 3:
            raise RuntimeError("killed")
        return real_step(self, b)

    monkeypatch.setattr(qdc.QDC, "train_step", dies)
    with pytest.raises(RuntimeError, match="killed"):
        durable.main(conf("b"))
    monkeypatch.setattr(qdc.QDC, "train_step", real_step)
    assert sorted(os.listdir(tmp_path / "b")) == ["checkpoint.pt", "log.csv"]
    with pytest.raises(ValueError, match="already holds a run"):
        durable.main(conf("b"))
    saved = durable.load_checkpoint(str(tmp_path / "b"))
    assert saved["step"] == 0 and (saved["config"]["K"], saved["config"]["eta"]) == (5, 3.0)
    assert tuple(saved["config"]["targets"]) == (300.0, 200.0, 150.0, 100.0, 50.0, 20.0)
    durable.cli(["--resume", str(tmp_path / "b")])  # nothing else given: the saved config
    a, b = (list(csv.DictReader(open(tmp_path / r / "log.csv"))) for r in "ab")

    def same(rows):
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]

    assert len(a) == 10 and same(a) == same(b)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        durable.cli(["--resume", str(tmp_path)])


def test_eval_only_replays_the_runs_evaluation_and_may_change_only_the_inference_rule(
    tmp_path, tiny_maze
):
    """--eval-only on a checkpoint starts from the run's own evaluation states (10000 + 1000·seed), so it
    replays the final evaluation's return; it may change the inference rule (one target, no critic row:
    every pick is that target), and nothing else."""
    out = durable.main(tiny_config(tmp_path, tiny_maze, run_name="r", steps=4, log_every=2))
    ckpt = str(tmp_path / "r" / "checkpoint.pt")
    again = durable.evaluate_checkpoint(ckpt, episodes=1)
    assert again["return_mean"] == out["final"]["return_mean"] > 0
    dc_rule = durable.evaluate_checkpoint(
        ckpt, episodes=1, n_candidates=1, critic_rtg=False, targets=(77.0,)
    )
    assert dc_rule["chosen"] == {"77": 1.0, "critic": 0.0}
    with pytest.raises(ValueError, match="can change only"):
        durable.evaluate_checkpoint(ckpt, episodes=1, lr=1.0)


def test_eval_only_from_the_command_line(tmp_path, tiny_maze, capsys):
    """`durable.py --eval-only CKPT` with --eval-episodes, --seed and an inference rule: one JSON
    line naming the checkpoint, its start seed (5) and the rule, the picks all the one target
    given; a training flag, or --resume beside it, is refused before anything runs."""
    import json

    durable.main(tiny_config(tmp_path, tiny_maze, run_name="r", steps=4, log_every=2))
    ckpt = str(tmp_path / "r" / "checkpoint.pt")
    capsys.readouterr()
    rule = ["--n-candidates", "1", "--no-critic-rtg", "--targets", "77"]
    out = durable.cli(["--eval-only", ckpt, "--eval-episodes", "1", "--seed", "5", *rule])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["checkpoint"] == ckpt and line["seed"] == 5 and line["episodes"] == 1
    assert line["inference"]["n_candidates"] == 1 and out["chosen"] == {"77": 1.0, "critic": 0.0}
    with pytest.raises(ValueError, match="can change only"):
        durable.cli(["--eval-only", ckpt, "--eval-episodes", "1", "--lr", "0.1"])
    with pytest.raises(ValueError, match="give one"):
        durable.cli(["--eval-only", ckpt, "--resume", str(tmp_path / "r")])


def test_two_runs_with_default_names_in_the_same_second_get_two_folders(
    tmp_path, tiny_maze, monkeypatch
):
    """durable.py claims a default-named folder with os.makedirs, which fails on one that exists:
    the second run started in the same second gets NAME-2, and neither overwrites the other."""
    monkeypatch.setattr(durable.time, "strftime", lambda *a: "-20260101-000000")
    one = durable.main(tiny_config(tmp_path, tiny_maze, steps=2, eval_episodes=0))["run_dir"]
    two = durable.main(tiny_config(tmp_path, tiny_maze, steps=2, eval_episodes=0))["run_dir"]
    assert os.path.basename(one) == "maze2d-umaze-dense-rebuilt.hdf5-qdc-s0-20260101-000000"
    assert os.path.basename(two) == os.path.basename(one) + "-2"


def test_heldout_windows_come_from_the_heldout_trajectories_only(tmp_path, tiny_maze):
    """DurableRun's 512 fixed windows for td_heldout end at a state of a held-out trajectory,
    never of a training one: each window's last state is one of the held-out rows' states (the
    tiny maze's states are real numbers, so no training row repeats one by chance)."""
    cfg = durable.DurableConfig(
        dataset=tiny_maze,
        K=5,
        embed_dim=32,
        n_layers=1,
        eval_episodes=0,
        holdout=0.2,
        out_dir=str(tmp_path),
    )
    run = durable.DurableRun(cfg)
    held = torch.ones(run.ds.n, dtype=torch.bool)
    held[run.ds.train_rows] = False
    held_states = run.ds.states[held]
    last = run.held["states"][:, -1]
    assert 0 < held.sum() < run.ds.n
    assert (last[:, None, :] == held_states[None]).all(-1).any(1).all()


def test_a_run_does_not_resume_on_another_build_of_its_data(tmp_path, tiny_maze):
    """Trained 10 steps on a copy of the tiny maze, whose first reward is then changed: the
    resume is refused before any step, naming both builds; the file restored, it resumes."""
    import shutil

    import h5py

    path = str(tmp_path / "copy.hdf5")
    shutil.copy(tiny_maze, path)
    durable.main(tiny_config(tmp_path, path, run_name="a", eval_episodes=0, steps=10))
    with h5py.File(path, "r+") as f:
        first = float(f["rewards"][0])
        f["rewards"][0] = first + 1.0
    was = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)["source"]["build"]
    more = tiny_config(tmp_path, path, run_name="a", eval_episodes=0, steps=20)
    with pytest.raises(ValueError, match=f"build {was} of .* now holds build [0-9a-f]{{12}};"):
        durable.main(more, resume=str(tmp_path / "a"))
    with h5py.File(path, "r+") as f:
        f["rewards"][0] = first
    assert durable.main(more, resume=str(tmp_path / "a"))["steps"] == 20
