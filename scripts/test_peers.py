"""Fast checks of scripts/peers.py that need neither its venv nor the network nor a dataset."""

import csv
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import peers  # noqa: E402


def row(run, step, score, **kw):
    return dict(
        grid="peers",
        run=run,
        label="d3rlpy-td3bc",
        env="maze2d-medium",
        seed=0,
        step=step,
        score=score,
        steps=20000,
        episodes=10,
        **kw,
    )


def dt_run_without_venv(tmp_path, monkeypatch):
    """maze2d-medium's DT seed 1 on a stand-in dataset, its log folder made; building the venv raises
    "reached the venv", so a test sees how far a command gets without installing anything.
    Returns (run name, source, log folder)."""
    import types

    log = str(tmp_path / "log")
    os.makedirs(log)
    src = types.SimpleNamespace(
        name="maze2d-medium",
        path="/d/maze2d-medium-rebuilt.hdf5",
        origin="rebuilt",
        build="0123456789ab",
    )
    monkeypatch.setattr(peers, "resolve_source", lambda env: src)

    def no_venv(venv):
        raise RuntimeError("reached the venv")

    monkeypatch.setattr(peers, "ensure_venv", no_venv)
    return "maze2d-medium-d3rlpy-dt-s1", src, log


def test_eval_steps_and_seeds():
    assert peers.eval_steps(20000, 4000) == [4000, 8000, 12000, 16000, 20000]
    assert peers.eval_steps(300, 200) == [200, 300]
    assert peers.eval_steps(300, 4000) == [300]
    assert [peers.eval_seed(1, i) for i in (0, 9)] == [11000, 11009]


def test_merge_replaces_same_run_and_step_and_keeps_the_rest():
    old = [row("a", 2000, 1.0), row("a", 4000, 2.0), row("b", 2000, 3.0)]
    out = peers.merge_rows(old, [row("a", 4000, 9.0), row("a", 6000, 4.0)])
    assert [(r["run"], int(r["step"]), r["score"]) for r in out] == [
        ("a", 2000, 1.0),
        ("a", 4000, 9.0),
        ("a", 6000, 4.0),
        ("b", 2000, 3.0),
    ]


def test_add_rows_is_atomic_and_done_steps(tmp_path):
    path = str(tmp_path / "peers.csv")
    peers.add_rows(path, [row("a", 2000, 1.0)])
    peers.add_rows(path, [row("a", 4000, 2.0), row("a", 2000, 1.5)])
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == peers.FIELDS
    assert [(r["step"], r["score"]) for r in rows] == [("2000", "1.5"), ("4000", "2.0")]
    assert peers.done_steps(path, "a", 20000, 10, None) == {2000, 4000}
    assert (
        peers.done_steps(path, "a", 300, 10, None) == set()
    )  # another length of run: not the same rows
    assert peers.done_steps(path, "a", 20000, 2, None) == set()
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_rows_of_two_builds_of_a_dataset_are_two_trainings(tmp_path, capsys):
    """A run trained on build B1 (steps 2000, 4000) and on B2 (2000), and a row from before builds
    were recorded (6000): B2's 2000 keeps B1's beside it. Done steps count a build's own rows and
    the unrecorded one, never another build's. `repeat` sets a training on B2 against B2's rows
    and the unrecorded row only: equal to B2's 2000 and unlike B1's, it adds its 4000; one unlike
    the unrecorded 6000 is refused."""
    path, scratch = str(tmp_path / "peers.csv"), str(tmp_path / "again.csv")
    b1, b2 = "111111111111", "222222222222"
    peers.add_rows(path, [row("a", 2000, 1.0, build=b1), row("a", 4000, 2.0, build=b1)])
    peers.add_rows(path, [row("a", 2000, 7.0, build=b2), row("a", 6000, 3.0)])
    got = [(r["step"], r["build"], r["score"]) for r in peers.read_rows(path)]
    assert got == [
        ("2000", b1, "1.0"),
        ("2000", b2, "7.0"),
        ("4000", b1, "2.0"),
        ("6000", "", "3.0"),
    ]
    assert peers.done_steps(path, "a", 20000, 10, b1) == {2000, 4000, 6000}
    assert peers.done_steps(path, "a", 20000, 10, b2) == {2000, 6000}
    assert peers.done_steps(path, "a", 20000, 10, "333333333333") == {6000}
    assert peers.done_steps(path, "a", 20000, 10, None) == {2000, 4000, 6000}
    peers.add_rows(scratch, [row("a", 2000, 7.0, build=b2), row("a", 4000, 5.0, build=b2)])
    peers.add_rows(scratch, [row("a", 6000, 3.0, build=b2)])
    assert peers.repeat_rows(scratch, path) == [4000]
    got = [(r["step"], r["build"], r["score"]) for r in peers.read_rows(path)]
    assert ("4000", b2, "5.0") in got and ("4000", b1, "2.0") in got and len(got) == 5
    peers.add_rows(scratch, [row("a", 6000, 3.5, build=b2)])
    with pytest.raises(ValueError, match="differs from .* at step 6000"):
        peers.repeat_rows(scratch, path)
    capsys.readouterr()


@pytest.mark.parametrize(
    "args, what",
    [
        (("sac", 0, 100, 50, 10, None), "--algo"),
        (("dt", -1, 100, 50, 10, None), "--seed"),
        (("dt", 0, 0, 50, 10, None), "--steps"),
        (("dt", 0, 100, 0, 10, None), "--eval-every"),
        (("dt", 0, 100, 50, 0, None), "--episodes"),
        (("dt", 0, 100, 50, 10, "high"), "--dt-target"),
    ],
)
def test_bad_arguments_are_refused(args, what):
    with pytest.raises(ValueError, match=what):
        peers.check_args(*args)


def test_dt_targets():
    assert peers.dt_target_for("maze2d-medium", None) == (300.0, "QT's table target")
    assert peers.dt_target_for("hopper-medium-replay", None)[0] == 3600.0
    assert peers.dt_target_for("hopper-medium-replay", "1234")[0] == 1234.0
    assert peers.dt_target_for("pen-human", None)[0] is None


def test_cli_refuses_bad_input_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit):
        peers.main(
            [
                "run",
                "--env",
                "maze2d-medium",
                "--algo",
                "td3bc",
                "--steps",
                "-5",
                "--csv",
                str(tmp_path / "x.csv"),
                "--venv",
                str(tmp_path / "venv"),
            ]
        )
    assert "--steps" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "venv") and not os.path.exists(tmp_path / "x.csv")


def test_plan_is_the_issues_set_then_the_same_as_d3rlpys_reproduction_scripts_train_them():
    assert len(peers.PLAN) == 22
    assert [(e, a, s) for e, a, s, *_ in peers.PLAN[20:]] == [
        ("hopper-medium-replay", "bc", 0),
        ("hopper-medium-replay", "bc", 1),
    ]
    assert peers.PLAN[0][0] == "maze2d-medium"
    issue = {
        ("maze2d-medium", "dt"),
        ("maze2d-medium", "td3bc"),
        ("hopper-medium-replay", "dt"),
        ("hopper-medium-replay", "td3bc"),
        ("hopper-medium-replay", "iql"),
    }
    assert {(e, a) for e, a, *_ in peers.PLAN[:10]} == issue
    assert sorted((e, a, s) for e, a, s, *_ in peers.PLAN[10:20]) == sorted(
        (e, a + "-repro", s) for e, a in issue for s in (0, 1) if (e, a) != ("maze2d-medium", "iql")
    )
    assert {(e, every) for e, _, _, steps, every in peers.PLAN if steps == 20000} == {
        ("maze2d-medium", 2000),
        ("hopper-medium-replay", 4000),
    }
    assert all(steps == 20000 for _, _, _, steps, _ in peers.PLAN)


def test_dt_repro_is_dt_with_d3rlpys_reproduction_settings_and_says_so():
    """reproductions/offline/decision_transformer.py, lines 29-51 at d3rlpy v2.8.1, transcribed by hand."""
    ch = peers.CHANGES["dt-repro"]
    opt = ch["optim_factory"]
    assert (opt["type"], opt["params"]["weight_decay"], opt["params"]["clip_grad_norm"]) == (
        "adam_w",
        1e-4,
        0.25,
    )
    assert opt["params"]["lr_scheduler_factory"] == {
        "type": "warmup",
        "params": {"warmup_steps": 10000},
    }
    assert ch["encoder_factory"] == {
        "type": "vector",
        "params": {"hidden_units": [128], "exclude_last_activation": True},
    }
    assert ch["observation_scaler"]["type"] == "standard"
    assert ch["reward_scaler"] == {"type": "multiply", "params": {"multiplier": 0.001}}
    assert [
        ch[k]
        for k in (
            "batch_size",
            "learning_rate",
            "context_size",
            "num_heads",
            "num_layers",
            "max_timestep",
            "position_encoding_type",
        )
    ] == [64, 1e-4, 20, 1, 3, 1000, "simple"]
    assert set(peers.CHANGES) == {
        "dt-repro",
        "td3bc-repro",
        "iql-repro",
    }  # the rest: d3rlpy's defaults
    assert not peers.is_dt("td3bc-repro") and peers.ALGOS["iql-repro"] == "IQLConfig"
    assert peers.is_dt("dt") and peers.is_dt("dt-repro") and not peers.is_dt("td3bc")
    assert (
        peers.run_name("hopper-medium-replay", "dt-repro", 1)
        == "hopper-medium-replay-d3rlpy-dt-repro-s1"
    )
    assert (
        peers.dt_target_for("hopper-medium-replay", None)[0] == 3600.0
    )  # the script's hopper target too
    import types

    src = types.SimpleNamespace(
        name="hopper-medium-replay",
        describe=lambda: "rebuilt",
        origin="rebuilt",
        build="0123456789ab",
    )
    res = dict(score=1.0, score_se=0.5, return_mean=40.0, length=100.0)
    hello = dict(
        d3rlpy="2.8.1",
        torch="2.13.0",
        n_episodes=3,
        rows_in_episodes=30,
        n_rows=30,
        best_return=50.0,
    )

    def row(algo, cfg):
        return peers.make_row(
            src,
            algo,
            0,
            4000,
            20000,
            10,
            res,
            dict(hello, config=cfg),
            3600.0,
            "QT's table target",
            1.0,
            1.0,
        )

    repro, dt = (
        row("dt-repro", {"batch_size": 64, "context_size": 20} | ch),
        row("dt", {"batch_size": 64, "context_size": 20}),
    )
    assert (repro["label"], repro["K"], repro["target_return"], repro["mixer"]) == (
        "d3rlpy-dt-repro",
        20,
        3600.0,
        "attention",
    )
    assert (
        "reproductions/offline/decision_transformer.py" in repro["notes"]
        and "times 0.001" in repro["notes"]
    )
    assert (
        "DecisionTransformerConfig() defaults" in dt["notes"] and "no reward scaler" in dt["notes"]
    )
    assert repro["build"] == dt["build"] == "0123456789ab"  # the build of the data it trained on


def test_td3bc_and_iql_repro_are_d3rlpys_reproduction_scripts_settings():
    """td3_plus_bc.py lines 20-30 and iql.py lines 20-38 at d3rlpy v2.8.1, transcribed by hand."""
    t, i = peers.CHANGES["td3bc-repro"], peers.CHANGES["iql-repro"]
    assert t == {
        "actor_learning_rate": 3e-4,
        "critic_learning_rate": 3e-4,
        "batch_size": 256,
        "target_smoothing_sigma": 0.2,
        "target_smoothing_clip": 0.5,
        "alpha": 2.5,
        "update_actor_interval": 2,
        "observation_scaler": {"type": "standard", "params": {}},
    }
    assert i["reward_scaler"] == {"type": "return", "params": {"multiplier": 1000.0}}
    assert i["actor_optim_factory"]["params"]["lr_scheduler_factory"] == {
        "type": "cosine_annealing",
        "params": {"T_max": 500000},
    }
    assert [
        i[k]
        for k in (
            "actor_learning_rate",
            "critic_learning_rate",
            "batch_size",
            "weight_temp",
            "max_weight",
            "expectile",
        )
    ] == [3e-4, 3e-4, 256, 3.0, 100.0, 0.7]
    assert "td3_plus_bc.py" in peers.settings("td3bc-repro") and "iql.py" in peers.settings(
        "iql-repro"
    )
    assert (
        peers.settings("iql") == "IQLConfig() defaults"
        and peers.settings("bc") == "BCConfig() defaults"
    )


@pytest.mark.skipif(
    not os.path.exists(os.path.join(peers.VENV, "bin", "python")),
    reason="needs the d3rlpy venv, which peers.py makes on first use",
)
def test_the_worker_builds_d3rlpys_reproduction_config_from_changes():
    """What the worker does with CHANGES (deserialize over the defaults) gives the script's objects."""
    import json
    import subprocess

    code = (
        "import json, sys, d3rlpy; cls = d3rlpy.algos.DecisionTransformerConfig; "
        "c = cls.deserialize(json.dumps(json.loads(cls().serialize()) | json.loads(sys.argv[1]))); "
        "o, e = c.optim_factory, c.encoder_factory; print(json.dumps([type(o).__name__, o.weight_decay, "
        "o.clip_grad_norm, type(o.lr_scheduler_factory).__name__, o.lr_scheduler_factory.warmup_steps, "
        "type(e).__name__, e.hidden_units, e.exclude_last_activation, type(c.observation_scaler).__name__, "
        "type(c.reward_scaler).__name__, c.reward_scaler.multiplier, c.position_encoding_type.value]))"
    )
    out = subprocess.run(
        [
            os.path.join(peers.VENV, "bin", "python"),
            "-c",
            code,
            json.dumps(peers.CHANGES["dt-repro"]),
        ],
        capture_output=True,
        text=True,
        check=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert json.loads(out.stdout.splitlines()[-1]) == [
        "AdamWFactory",
        1e-4,
        0.25,
        "WarmupSchedulerFactory",
        10000,
        "VectorEncoderFactory",
        [128],
        True,
        "StandardObservationScaler",
        "MultiplyRewardScaler",
        0.001,
        "simple",
    ]
    code = (
        "import json, sys, d3rlpy; ch = json.loads(sys.argv[1]); made = lambda cls, a: cls.deserialize("
        "json.dumps(json.loads(cls().serialize()) | ch[a])); t = made(d3rlpy.algos.TD3PlusBCConfig, 'td3bc-repro'); "
        "i = made(d3rlpy.algos.IQLConfig, 'iql-repro'); s = i.actor_optim_factory.lr_scheduler_factory; "
        "print(json.dumps([type(t.observation_scaler).__name__, t.alpha, type(i.reward_scaler).__name__, "
        "i.reward_scaler.multiplier, type(s).__name__, s.T_max, i.critic_optim_factory.lr_scheduler_factory]))"
    )
    out = subprocess.run(
        [os.path.join(peers.VENV, "bin", "python"), "-c", code, json.dumps(peers.CHANGES)],
        capture_output=True,
        text=True,
        check=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert json.loads(out.stdout.splitlines()[-1]) == [
        "StandardObservationScaler",
        2.5,
        "ReturnBasedRewardScaler",
        1000.0,
        "CosineAnnealingLRFactory",
        500000,
        None,
    ]


def test_a_run_continues_from_its_checkpoint_only_if_no_missing_evaluation_comes_before_it():
    """Checkpoint at 200: with 300 and 400 missing it continues from 200; with 100 missing (an
    evaluation the model has moved past) or 200 itself (a row lost between the evaluation and the
    CSV) it starts again; with no checkpoint (0) or nothing missing, from 0."""
    assert peers.start_step(200, [300, 400]) == 200
    assert peers.start_step(200, [100, 300]) == 0
    assert peers.start_step(200, [200, 300]) == 0
    assert peers.start_step(0, [100]) == 0
    assert peers.start_step(200, []) == 0


def test_rows_lost_with_a_checkout_laid_anew_come_back_from_the_side_file(tmp_path):
    """The CSV as committed holds seed 0's 2k; the side file beside the checkpoints also has its 4k
    (made after the commit), another score for 2k, and seed 1's 2k. Putting back seed 0's rows adds
    its 4k only: the CSV's own 2k stays, seed 1's row waits for seed 1's run; a second time, nothing."""
    csv_path, side = str(tmp_path / "peers.csv"), str(tmp_path / "runs" / "rows.csv")
    s0, s1 = "maze2d-medium-d3rlpy-dt-s0", "maze2d-medium-d3rlpy-dt-s1"
    peers.add_rows(csv_path, [row(s0, 2000, 1.7)])
    peers.add_rows(side, [row(s0, 2000, 9.9), row(s0, 4000, 2.7), row(s1, 2000, -1.0)])
    assert peers.restore_rows(csv_path, side, s0) == [4000]
    assert [(r["run"], r["step"], r["score"]) for r in peers.read_rows(csv_path)] == [
        (s0, "2000", "1.7"),
        (s0, "4000", "2.7"),
    ]
    assert peers.done_steps(csv_path, s0, 20000, 10, None) == {2000, 4000}
    assert peers.restore_rows(csv_path, side, s0) == []
    assert peers.restore_rows(str(tmp_path / "none.csv"), str(tmp_path / "no-side.csv"), s0) == []


def test_a_checkpoint_counts_only_for_its_own_run(tmp_path):
    """The step of a checkpoint written for this run; 0 for another run's, a torn file, or none."""
    import types

    import torch

    key = dict(
        run="maze2d-medium-d3rlpy-dt-s0", data="/d/m.hdf5", library=peers.LIBRARY, steps=20000
    )
    path = str(tmp_path / "run.ckpt.pt")
    assert peers.checkpoint_step(path, key) == 0
    torch.save(dict(step=6000, key=key, modules=b""), path)
    assert peers.checkpoint_step(path, key) == 6000
    assert peers.checkpoint_step(path, dict(key, steps=50000)) == 0
    assert peers.checkpoint_step(path, dict(key, run="maze2d-medium-d3rlpy-dt-s1")) == 0
    # run_key's checkpoint trained on one build of the data does not resume on another
    src = types.SimpleNamespace(path="/d/m.hdf5", build="0123456789ab")
    ours = peers.run_key("maze2d-medium-d3rlpy-dt-s0", src, 20000)
    torch.save(dict(step=6000, key=ours, modules=b""), path)
    assert peers.checkpoint_step(path, ours) == 6000
    rebuilt = types.SimpleNamespace(path="/d/m.hdf5", build="fedcba987654")
    assert (
        peers.checkpoint_step(path, peers.run_key("maze2d-medium-d3rlpy-dt-s0", rebuilt, 20000))
        == 0
    )
    # the same build read from another folder (a frozen copy's data/, main's symlink) is the
    # same data; a file without a build is known only by its path
    elsewhere = types.SimpleNamespace(path="/frozen/data/m.hdf5", build="0123456789ab")
    moved = peers.run_key("maze2d-medium-d3rlpy-dt-s0", elsewhere, 20000)
    assert peers.checkpoint_step(path, moved) == 6000
    assert peers.checkpoint_step(path, dict(moved, steps=50000)) == 0
    torch.save(dict(step=6000, key=dict(ours, build=None), modules=b""), path)
    assert peers.checkpoint_step(path, dict(ours, build=None)) == 6000
    assert peers.checkpoint_step(path, dict(moved, build=None)) == 0
    with open(path, "r+b") as f:
        f.truncate(10)
    assert peers.checkpoint_step(path, key) == 0


def test_a_run_trained_to_two_lengths_keeps_both_lengths_rows(tmp_path, capsys):
    """A 20k grid run and a 100k calibration run of one name, both evaluated at 20k: adding the
    100k run's 20k row keeps the grid run's (so the grid run still counts as finished), and
    adding a row of the same length and step replaces it. repeat_rows sets a scratch CSV of the
    100k run against the 100k run's rows only: the grid run's different 20k score is no
    disagreement, and the grid run's rows are neither replaced nor added to."""
    csv_path, scratch = str(tmp_path / "peers.csv"), str(tmp_path / "again.csv")
    name = "hopper-medium-replay-d3rlpy-td3bc-repro-s0"
    grid = [row(name, 4000, 20.1), row(name, 20000, 11.8)]
    peers.add_rows(csv_path, grid)
    peers.add_rows(csv_path, [dict(row(name, 20000, 11.8), steps=100000)])
    assert peers.done_steps(csv_path, name, 20000, 10, None) == {4000, 20000}
    assert peers.done_steps(csv_path, name, 100000, 10, None) == {20000}
    peers.add_rows(csv_path, [dict(row(name, 20000, 11.9), steps=100000)])
    got = [(r["step"], r["steps"], r["score"]) for r in peers.read_rows(csv_path)]
    assert got == [
        ("4000", "20000", "20.1"),
        ("20000", "20000", "11.8"),
        ("20000", "100000", "11.9"),
    ]
    peers.add_rows(
        scratch,
        [dict(row(name, 20000, 11.9), steps=100000), dict(row(name, 30000, 10.9), steps=100000)],
    )
    assert peers.repeat_rows(scratch, csv_path) == [30000]
    got = [(r["step"], r["steps"], r["score"]) for r in peers.read_rows(csv_path)]
    assert got == [
        ("4000", "20000", "20.1"),
        ("20000", "20000", "11.8"),
        ("20000", "100000", "11.9"),
        ("30000", "100000", "10.9"),
    ]
    grid_again = str(tmp_path / "grid-again.csv")
    peers.add_rows(grid_again, [row(name, 20000, 11.8)])
    assert (
        peers.repeat_rows(grid_again, csv_path) == []
    )  # set against 11.8, not the 100k run's 11.9
    peers.add_rows(scratch, [dict(row(name, 20000, 5.0), steps=100000)])
    with pytest.raises(ValueError, match="differs from .* at step 20000"):
        peers.repeat_rows(scratch, csv_path)
    assert peers.repeat_rows(scratch, csv_path, replace=True) == [20000, 30000]
    got = [(r["step"], r["steps"], r["score"]) for r in peers.read_rows(csv_path)]
    assert got[:2] == [("4000", "20000", "20.1"), ("20000", "20000", "11.8")]
    peers.add_rows(scratch, [dict(row(name, 40000, 1.0), steps=50000)])
    with pytest.raises(
        ValueError, match=r"holds rows of 2 runs .*\(100000 steps, 10 episodes, build \?\)"
    ):
        peers.repeat_rows(scratch, csv_path)
    capsys.readouterr()


def test_a_run_of_another_length_never_writes_over_a_checkpoint(tmp_path, monkeypatch):
    """A 6000-step run's checkpoint in the log folder: the same run asked for 10000 steps, or on
    another build, stops, naming --log-dir, before anything trains; at 6000 steps, or with another
    log folder, it goes on (as far as the venv here). The checkpoint is untouched. One of the same length from another
    checkout's data path is no other run's work: that goes on too."""
    import torch

    name, src, log = dt_run_without_venv(tmp_path, monkeypatch)
    ckpt = os.path.join(log, f"{name}.ckpt.pt")
    key = peers.run_key(name, src, 6000)
    torch.save(dict(step=6000, key=key), ckpt)
    before = open(ckpt, "rb").read()
    csv_path = str(tmp_path / "peers.csv")

    def call(steps, log_dir):
        peers.run_one("maze2d-medium", "dt", 1, steps, 2000, 10, csv_path, "v", log_dir)

    with pytest.raises(ValueError, match=r"--steps 6000 on build 0123456789ab \(at step 6000\)"):
        call(10000, log)
    # the same length on another build of the dataset: refused alike
    torch.save(dict(step=6000, key=dict(key, build="fedcba987654")), ckpt)
    with pytest.raises(ValueError, match=r"on build fedcba987654 .*--log-dir of its own"):
        call(6000, log)
    torch.save(dict(step=6000, key=key), ckpt)
    for steps, log_dir in [(6000, log), (10000, str(tmp_path / "other"))]:
        with pytest.raises(RuntimeError, match="reached the venv"):
            call(steps, log_dir)
    assert open(ckpt, "rb").read() == before
    torch.save(dict(step=6000, key=dict(key, data="/elsewhere/maze2d-medium-rebuilt.hdf5")), ckpt)
    with pytest.raises(RuntimeError, match="reached the venv"):
        # the same length from another checkout's data path: trained over, as before
        call(6000, log)


def test_a_second_process_given_the_same_run_waits_for_the_first(tmp_path, capsys):
    """While one holder has the run's lock, a second enters only after the first leaves, and says
    why it waits; another run's lock does not hold it up. (run_one holds the lock on the run's
    checkpoint path while it trains.)"""
    import threading

    s0 = str(tmp_path / "maze2d-medium-d3rlpy-dt-s0.ckpt.pt")
    order = []
    first_in, release = threading.Event(), threading.Event()

    def first():
        with peers.locked(
            s0, waiting="peers: maze2d-medium-d3rlpy-dt-s0 is running in another process"
        ):
            order.append("first in")
            first_in.set()
            release.wait(5)
            order.append("first out")

    t = threading.Thread(target=first)
    t.start()
    first_in.wait(5)
    with peers.locked(str(tmp_path / "maze2d-medium-d3rlpy-dt-s1.ckpt.pt")):  # another run: no wait
        order.append("other run")

    def again():
        with peers.locked(
            s0, waiting="peers: maze2d-medium-d3rlpy-dt-s0 is running in another process"
        ):
            order.append("second in")

    second = threading.Thread(target=again)
    second.start()
    second.join(0.3)
    assert second.is_alive(), "the second holder entered while the first held the lock"
    release.set()
    t.join(5)
    second.join(5)
    assert order == ["first in", "other run", "first out", "second in"]
    assert "maze2d-medium-d3rlpy-dt-s0 is running in another process" in capsys.readouterr().out


def test_final_scores_a_finished_run_only_and_once(tmp_path, monkeypatch, capsys):
    """`final` re-scores a run's last checkpoint on final's start states. Refused before anything is
    built: a run whose last evaluation (20k) is not in peers.csv, and a run whose checkpoint is
    missing or at another step. Skipped: a run already in peers-final.csv at that step and episode
    count (another episode count or step is a new row). A finished run with its checkpoint at 20k
    gets as far as the venv."""
    import torch

    csv_path, final_csv = str(tmp_path / "peers.csv"), str(tmp_path / "peers-final.csv")
    name, src, log = dt_run_without_venv(tmp_path, monkeypatch)

    def call(**kw):
        return peers.final_one(
            "maze2d-medium",
            "dt",
            1,
            20000,
            kw.get("episodes", 50),
            csv_path,
            final_csv,
            str(tmp_path / "venv"),
            log,
        )

    peers.add_rows(
        csv_path, [dict(row(name, 18000, 4.0), seed=1, label="d3rlpy-dt", target_return=300.0)]
    )
    with pytest.raises(
        ValueError, match="no evaluation of maze2d-medium-d3rlpy-dt-s1 at its last step 20000"
    ):
        call()
    peers.add_rows(
        csv_path, [dict(row(name, 20000, 5.0), seed=1, label="d3rlpy-dt", target_return=300.0)]
    )
    with pytest.raises(ValueError, match="is missing or of another run"):
        call()
    ckpt = os.path.join(log, f"{name}.ckpt.pt")
    key = peers.run_key(name, src, 20000)
    torch.save(dict(step=18000, key=key, modules=b""), ckpt)
    with pytest.raises(
        ValueError, match="is at step 18000, not at maze2d-medium-d3rlpy-dt-s1's last step 20000"
    ):
        call()
    torch.save(dict(step=20000, key=key, modules=b""), ckpt)
    with pytest.raises(RuntimeError, match="reached the venv"):
        call()
    peers.add_rows(
        final_csv,
        [dict(grid="peers", run=name, step=20000, episodes=50, eval_seed=2_000_000, score=9.0)],
        peers.FINAL_FIELDS,
        peers.final_key,
    )
    call()  # already there: nothing to do
    assert "50 final episodes are in" in capsys.readouterr().out
    with pytest.raises(RuntimeError, match="reached the venv"):
        call(episodes=100)
    assert not os.path.exists(tmp_path / "venv")
    with open(final_csv, newline="") as f:
        assert next(csv.reader(f)) == peers.FINAL_FIELDS


def test_a_final_row_names_the_build_its_run_trained_on_and_refuses_another(tmp_path, monkeypatch):
    """`final`'s row carries the build its checkpoint trained on (run_key holds it), also over a
    last evaluation row from before builds were recorded; a final row of another build is kept
    beside it; a run whose last evaluation is of another build than the file's now is refused
    before anything is built."""
    import torch

    name, src, log = dt_run_without_venv(tmp_path, monkeypatch)
    monkeypatch.setattr(peers, "ensure_venv", lambda venv: "python")

    def fake_evaluate(to_w, from_w, source, seeds):
        return dict(score=5.0, score_se=1.0, return_mean=20.0, length=600.0)

    def fake_drive(name, spec, py, log_path, algo, dt_target, target, why, on_eval, t0):
        on_eval(dict(step=spec["start"], train_s=0.0), {}, target, None, None)

    monkeypatch.setattr(peers, "evaluate", fake_evaluate)
    monkeypatch.setattr(peers, "drive", fake_drive)
    csv_path, final_csv = str(tmp_path / "peers.csv"), str(tmp_path / "peers-final.csv")
    key = peers.run_key(name, src, 20000)
    torch.save(dict(step=20000, key=key), os.path.join(log, f"{name}.ckpt.pt"))

    def final(build, episodes, csv_path=csv_path):
        last = dict(row(name, 20000, 4.0), seed=1, label="d3rlpy-dt", target_return=300.0)
        peers.add_rows(csv_path, [dict(last, build=build)])
        venv = str(tmp_path / "venv")
        peers.final_one("maze2d-medium", "dt", 1, 20000, episodes, csv_path, final_csv, venv, log)
        return sorted((int(r["episodes"]), r["build"]) for r in peers.read_rows(final_csv))

    other = dict(grid="peers", run=name, step=20000, episodes=50, eval_seed=2000000, score=1.0)
    peers.add_rows(
        final_csv, [dict(other, build="fedcba987654")], peers.FINAL_FIELDS, peers.final_key
    )
    b, old = "0123456789ab", "fedcba987654"
    assert final(b, 50) == [(50, b), (50, old)]
    assert final("", 60, str(tmp_path / "unrecorded.csv")) == [(50, b), (50, old), (60, b)]
    with pytest.raises(
        ValueError,
        match="was trained on build fedcba987654 of maze2d-medium, and "
        "/d/maze2d-medium-rebuilt.hdf5 is now build 0123456789ab",
    ):
        final(old, 70, str(tmp_path / "another.csv"))


def test_evaluate_resets_episode_i_from_the_ith_env_seed(monkeypatch):
    """evaluate plays one episode per env seed given, episode i reset from the i-th: here final's
    at training seed 2 (3000000, 3000001, 3000002), each episode one step long, returns 1, 2, 3
    (normalized over ref 0 to 10: scores 10, 20, 30, mean 20)."""
    import types

    import numpy as np

    seen = []

    class Env:
        def reset(self, seed):
            seen.append(seed)
            self.r = float(len(seen))
            return np.zeros(2), {}

        def step(self, action):
            return np.zeros(2), self.r, True, False, {}

        def close(self):
            pass

    src = types.SimpleNamespace(make_env=Env, ref_min=0.0, ref_max=10.0)
    monkeypatch.setattr(peers, "send", lambda conn, header, arr=None: None)
    actions = np.zeros((3, 1), np.float32)
    monkeypatch.setattr(peers, "recv", lambda conn: ({"type": "actions"}, actions))
    out = peers.evaluate(None, None, src, peers.final_resets(2, 3))
    assert seen == [3000000, 3000001, 3000002]
    assert out["score"] == 20.0 and out["length"] == 1.0


def test_final_resets_episode_i_of_seed_s_from_one_env_seed_in_both_programs(tmp_path, monkeypatch):
    """Episode i of `final` at training seed s starts from env seed 1e6·(s + 1) + i whichever
    program evaluates it, by hand: s = 0, i = 3 → 1000003; s = 2, i = 0 → 3000000; s = 2, i = 49 →
    3000049. experiments.py's `final` passes episode 0's to qdc.py's --eval-only --seed, which
    resets episode i from it + i (qdc.rollout); peers.py's `final` resets episode i from
    final_resets' i-th, and its row's eval_seed is episode 0's, as in M-final.csv. A row from the
    earlier rule's seeds (10000 + 1000·1e6·(s + 1) + i) is evaluated again. peers-final.csv's
    columns begin as the grids' -final.csv's, so `verdicts --final` reads both files alike."""
    import types

    import experiments
    import torch

    # experiments.py's final, at seeds 0 and 2 of grid M's qdc on maze2d-medium
    monkeypatch.setattr(experiments, "RESULTS", str(tmp_path / "results"))
    monkeypatch.setattr(experiments, "state", lambda root, grid, r: ("done", 20000))
    monkeypatch.setattr(experiments, "run_dir", lambda root, grid, r: str(tmp_path / r["name"]))
    passed = {}

    def fake_eval(checkpoint, episodes, seed):
        passed[os.path.basename(os.path.dirname(checkpoint))] = seed
        return dict(
            step=20000,
            score=1.0,
            score_se=0.0,
            return_mean=1.0,
            length_mean=600.0,
            origin="rebuilt",
        )

    monkeypatch.setattr(experiments, "eval_only", fake_eval)
    names = ("maze2d-medium-qdc-s0", "maze2d-medium-qdc-s2")
    entries = [r for r in experiments.GRIDS["M"] if r["name"] in names]
    for r in entries:
        os.makedirs(tmp_path / r["name"])
        open(tmp_path / r["name"] / "checkpoint.pt", "w").close()
    experiments.final(str(tmp_path), "M", entries, 50)
    first = [passed[n] for n in names]  # episode 0's seed; --eval-only adds i
    grid_reset = {(0, 3): first[0] + 3, (2, 0): first[1] + 0, (2, 49): first[1] + 49}
    assert grid_reset == {(0, 3): 1000003, (2, 0): 3000000, (2, 49): 3000049}

    # peers.py's final, at seeds 0 and 2 of d3rlpy's DT: no worker, its episodes' env seeds kept
    src = types.SimpleNamespace(
        name="maze2d-medium",
        path="/d/maze2d-medium-rebuilt.hdf5",
        origin="rebuilt",
        build="0123456789ab",
    )
    monkeypatch.setattr(peers, "resolve_source", lambda env: src)
    monkeypatch.setattr(peers, "ensure_venv", lambda venv: "python")
    resets = {}

    def fake_evaluate(to_w, from_w, source, seeds):
        resets[len(resets)] = list(seeds)
        return dict(score=5.0, score_se=1.0, return_mean=20.0, length=600.0)

    def fake_drive(name, spec, py, log_path, algo, dt_target, target, why, on_eval, t0):
        on_eval(dict(step=spec["start"], train_s=0.0), {}, target, None, None)

    monkeypatch.setattr(peers, "evaluate", fake_evaluate)
    monkeypatch.setattr(peers, "drive", fake_drive)
    csv_path, final_csv, log = (str(tmp_path / x) for x in ("peers.csv", "peers-final.csv", "log"))
    os.makedirs(log)
    for s in (0, 2):
        name = peers.run_name("maze2d-medium", "dt", s)
        last = dict(row(name, 20000, 4.0), seed=s, label="d3rlpy-dt", target_return=300.0)
        peers.add_rows(csv_path, [last])
        key = peers.run_key(name, src, 20000)
        torch.save(dict(step=20000, key=key), os.path.join(log, f"{name}.ckpt.pt"))
    old = dict(
        grid="peers",
        run=peers.run_name("maze2d-medium", "dt", 2),
        step=20000,
        episodes=50,
        eval_seed=3_000_010_000,
        score=9.0,
    )  # seed 2's row by the earlier rule
    peers.add_rows(final_csv, [old], peers.FINAL_FIELDS, peers.final_key)
    for s in (0, 2):
        venv = str(tmp_path / "venv")
        peers.final_one("maze2d-medium", "dt", s, 20000, 50, csv_path, final_csv, venv, log)
    peer_reset = {(0, 3): resets[0][3], (2, 0): resets[1][0], (2, 49): resets[1][49]}
    assert peer_reset == grid_reset
    assert len(resets[0]) == 50 and resets[0] == list(range(1_000_000, 1_000_050))
    rows = {int(r["seed"]): r for r in peers.read_rows(final_csv)}
    assert (rows[0]["eval_seed"], rows[2]["eval_seed"]) == ("1000000", "3000000")
    assert rows[2]["score"] == "5.0"  # the earlier rule's row replaced
    assert rows[2]["notes"].endswith("env seeds 3000000+i")
    assert peers.FINAL_FIELDS[: len(experiments.FINAL_FIELDS)] == experiments.FINAL_FIELDS


def test_a_run_trained_again_adds_its_rows_only_where_it_repeats_the_old_ones(tmp_path):
    """`repeat`: the run trained again from step 0 wrote steps 2000 and 4000 to a scratch CSV; the
    committed CSV has 2000 (and another run). Equal to the last digit at 2000: 4000 is added, its
    notes saying so, the rest untouched. A return off by 0.1 at 2000 is refused, naming the step and
    the column, and nothing is written; --replace then puts the new run's rows in place of the old."""
    name, other = "maze2d-medium-d3rlpy-dt-s1", "maze2d-medium-d3rlpy-dt-s0"
    csv_path, scratch = str(tmp_path / "peers.csv"), str(tmp_path / "again.csv")
    peers.add_rows(
        csv_path,
        [
            row(name, 2000, -1.028363705935811, **{"return": 1.7}, notes="n"),
            row(other, 2000, 1.7, notes="n"),
        ],
    )
    peers.add_rows(
        scratch,
        [
            row(name, 2000, -1.028363705935811, **{"return": 1.7}, notes="n"),
            row(name, 4000, 4.9, notes="n"),
        ],
    )
    assert peers.repeat_rows(scratch, csv_path) == [4000]
    rows = {(r["run"], r["step"]): r for r in peers.read_rows(csv_path)}
    assert sorted(rows) == [(other, "2000"), (name, "2000"), (name, "4000")]
    assert rows[(name, "4000")]["score"] == "4.9"
    assert rows[(name, "4000")]["notes"].startswith("n; trained again from step 0")
    assert "steps 2000 repeated" in rows[(name, "4000")]["notes"]
    assert rows[(name, "2000")]["notes"] == "n" and rows[(other, "2000")]["notes"] == "n"
    assert peers.repeat_rows(scratch, csv_path) == []  # again: all agree, nothing to add

    peers.add_rows(scratch, [row(name, 2000, -1.028363705935811, **{"return": 1.8}, notes="m")])
    before = open(csv_path).read()
    with pytest.raises(ValueError, match=r"differs from .* at step 2000 \(return\)"):
        peers.repeat_rows(scratch, csv_path)
    assert open(csv_path).read() == before
    assert peers.repeat_rows(scratch, csv_path, replace=True) == [2000, 4000]
    rows = {(r["run"], r["step"]): r for r in peers.read_rows(csv_path)}
    assert (
        rows[(name, "2000")]["return"] == "1.8"
        and "replace the earlier training's" in rows[(name, "2000")]["notes"]
    )
    assert rows[(other, "2000")]["notes"] == "n"

    peers.add_rows(scratch, [row(other, 6000, 1.0)])
    with pytest.raises(ValueError, match="holds rows of 2 runs"):
        peers.repeat_rows(scratch, csv_path)


def test_a_run_whose_checkpoint_is_gone_trains_again_into_the_scratch_csv_only(
    tmp_path, monkeypatch, capsys
):
    """must_train_again: rows in the CSV and the rest to make from step 0 (no checkpoint here, or one
    past a missing evaluation). A checkpoint at 2000 with 4000 missing continues instead; a run with
    every row, or none, trains nothing again. run --again then sends such a run to the scratch CSV
    (here it gets as far as the venv), and so a finished run whose checkpoint is not at its last
    step (final needs that one); a finished run with it does nothing."""
    import torch

    csv_path, again = str(tmp_path / "peers.csv"), str(tmp_path / "again.csv")
    name, src, log = dt_run_without_venv(tmp_path, monkeypatch)
    ckpt = os.path.join(log, f"{name}.ckpt.pt")
    key = peers.run_key(name, src, 6000)

    def again_needed():
        return peers.must_train_again(csv_path, name, 6000, 2000, 10, ckpt, key)

    assert not again_needed()  # no rows: a first training
    peers.add_rows(csv_path, [dict(row(name, 2000, 1.0), steps=6000)])
    assert again_needed()  # rows, no checkpoint
    torch.save(dict(step=2000, key=key), ckpt)
    assert not again_needed()  # continues from 2000
    torch.save(dict(step=4000, key=key), ckpt)
    peers.add_rows(csv_path, [dict(row(name, 6000, 3.0), steps=6000)])
    assert again_needed()  # 4000 missing, checkpoint past it
    torch.save(dict(step=2000, key=dict(key, run="another")), ckpt)
    assert again_needed()  # the checkpoint is another run's

    def call():
        return peers.run_one(
            "maze2d-medium",
            "dt",
            1,
            6000,
            2000,
            10,
            csv_path,
            str(tmp_path / "venv"),
            log,
            None,
            again,
        )

    with pytest.raises(RuntimeError, match="reached the venv"):
        call()
    assert f"every evaluation goes to {again}" in capsys.readouterr().out
    peers.add_rows(csv_path, [dict(row(name, 4000, 2.0), steps=6000)])
    with pytest.raises(RuntimeError, match="reached the venv"):
        call()  # finished, its checkpoint another run's: trained again, for final's checkpoint
    assert f"every evaluation goes to {again}" in capsys.readouterr().out
    torch.save(dict(step=4000, key=key), ckpt)
    with pytest.raises(RuntimeError, match="reached the venv"):
        call()  # finished, its checkpoint short of the last step: the same
    capsys.readouterr()
    torch.save(dict(step=6000, key=key), ckpt)
    open(again, "w").close()
    call()  # finished, with its last checkpoint: nothing to do, scratch or not
    out = capsys.readouterr().out
    assert (
        "nothing to do" in out
        and "every evaluation goes to" not in out
        and os.path.getsize(again) == 0
    )
