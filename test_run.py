"""The run's plumbing around the algorithm: the data loader's checks, the CLI, run folders,
checkpoints, --resume and --eval-only, bad options. The equations are in test_qdc.py.

Run: pytest -q test_run.py
"""
import dataclasses
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

import data
import qdc
from test_qdc import HERE, tiny_arrays, tiny_config

def test_actions_outside_the_tanh_range_are_refused(tmp_path):
    import types
    p = tmp_path / "d.hdf5"
    arrays = tiny_arrays([1.0, 2.0, 3.0], ends=[2])
    arrays["actions"] = arrays["actions"] * 10                      # 0, 1, 2
    with h5py.File(p, "w") as f:
        for k, v in arrays.items():
            f[k] = v
    with pytest.raises(ValueError, match=r"actions reach 2 .*into \[-1, 1\]"):
        qdc.build(qdc.Config(), types.SimpleNamespace(path=str(p), name="d"), torch.device("cpu"))


def test_loader_reads_a_hand_written_file(tmp_path):
    """A file with 3 transitions (terminal at row 1) loads with float32 arrays, missing
    timeouts read as all False, and windows built from it."""
    p = tmp_path / "d.hdf5"
    with h5py.File(p, "w") as f:
        f["observations"] = np.array([[0.0], [1.0], [2.0]])
        f["actions"] = np.array([[0.5], [0.5], [-0.5]])
        f["rewards"] = np.array([1.0, 2.0, 3.0])
        f["terminals"] = np.array([False, True, False])
    arr = data.load_d4rl(str(p))
    assert arr["observations"].dtype == np.float32 and arr["timeouts"].tolist() == [False] * 3
    assert qdc.Dataset(arr).rtg.tolist() == [3, 2, 3]


@pytest.mark.parametrize("problem, message", [
    ("missing_key", "missing key 'rewards'"), ("nan", "'observations' holds 1 NaN/inf value.*first at row 1"),
    ("lengths", "key 'actions' has 2 rows, observations has 3"), ("not_h5", "not an HDF5 file")])
def test_loader_rejects_bad_files_with_a_clear_message(tmp_path, problem, message):
    p = tmp_path / "bad.hdf5"
    arrays = tiny_arrays([1.0, 2.0, 3.0], ends=[2])
    if problem == "not_h5":
        p.write_text("not hdf5")
    else:
        with h5py.File(p, "w") as f:
            for k, v in arrays.items():
                if problem == "missing_key" and k == "rewards":
                    continue
                if problem == "nan" and k == "observations":
                    v = v.copy()
                    v[1, 0] = np.nan
                if problem == "lengths" and k == "actions":
                    v = v[:2]
                f[k] = v
    with pytest.raises(ValueError, match=message):
        data.load_d4rl(str(p))


def test_missing_file_and_unknown_env_name():
    with pytest.raises(FileNotFoundError, match="no such file; check the path, or use --env NAME"):
        data.load_d4rl("/nonexistent/x.hdf5")
    with pytest.raises(ValueError, match="hopper-medium"):
        data.canonical("hoper-medium")


def test_help_lists_every_config_field(capsys):
    with pytest.raises(SystemExit):
        qdc.parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for f in dataclasses.fields(qdc.Config):
        assert "--" + f.name.replace("_", "-") in out


def test_resume_gives_the_same_losses_as_an_uninterrupted_run(tmp_path, tiny_maze, monkeypatch):
    """Run A: 30 steps straight. Run B: the same config, stopped by a SIGINT during step 20
    (the step finishes, a checkpoint is saved), then resumed to 30 (a stray log row written after
    the checkpoint, as a kill -9 would leave, is dropped). Run C: 20 steps, finished,
    then extended to 30 (the LR schedule does not depend on --steps). Same seed, CPU: every
    logged loss of B and C equals A's. Resuming with another config is refused; the options the table
    filled in (η, K, ...) need not be given again."""
    import signal
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="a", eval_episodes=0))
    real_step = qdc.QDC.train_step

    def step_then_interrupt(self, batch):
        out = real_step(self, batch)
        if self.step_count == 20:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(qdc.QDC, "train_step", step_then_interrupt)
    stopped = qdc.main(tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0))
    monkeypatch.setattr(qdc.QDC, "train_step", real_step)
    assert stopped["interrupted"] and stopped["step"] == 20
    with open(tmp_path / "b" / "log.csv", "a") as f:      # a row logged after the checkpoint (then kill -9)
        f.write("25,9,9,9,9,9,9,9,,,,\n")
    with pytest.raises(ValueError, match="another config"):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0, lr=1e-3), resume=str(tmp_path / "b"))
    with pytest.raises(ValueError, match=r"mixer='conv' \(given 'attention'\)"):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0, mixer="attention"),
                 resume=str(tmp_path / "b"))
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="b", eval_episodes=0), resume=str(tmp_path / "b"))
    # Run C: a finished 20-step run, extended to 30 by --resume with a larger --steps
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0, steps=20))
    with pytest.raises(ValueError, match="cannot shorten"):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0, steps=10), resume=str(tmp_path / "c"))
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="c", eval_episodes=0), resume=str(tmp_path / "c"))
    a, b, c = ((tmp_path / r / "log.csv").read_text().splitlines() for r in "abc")
    losses = lambda rows: [r.split(",")[:6] for r in rows]       # step, critic, bc, q, alpha, q_mean
    assert len(a) == 4 and losses(a) == losses(b) == losses(c)


def qdc_cli(*args, timeout=120):
    """Run `python qdc.py ARGS` as a user would; returns (exit code, stdout, stderr)."""
    import subprocess
    import sys
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, os.path.join(HERE, "qdc.py"), *args], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=HERE)
    return p.returncode, p.stdout, p.stderr


def test_bad_options_are_refused_before_anything_starts(tmp_path, tiny_maze):
    """Every bad option gets one line naming it and the fix; exit code 1, no traceback, no run folder."""
    code, out, err = qdc_cli("--dataset", tiny_maze, "--steps", "0", "--batch-size", "0", "--K", "-3",
                             "--log-every", "0", "--eta", "-1", "--device", "foo", "--lr", "0", "--gamma", "1.5",
                             "--dropout", "1.0",
                             "--eval-episodes", "1001", "--lr-schedule", "step", "--init", "xavier",
                             "--out-dir", str(tmp_path / "runs"))
    assert code == 1 and "Traceback" not in err
    for line in ("--steps 0: must be a positive integer", "--batch-size 0: must be a positive integer",
                 "--log-every 0: must be a positive integer", "--K -3: a window needs at least 2 steps",
                 "--eta -1.0: must be 0 or more", "--lr 0.0: must be > 0", "--gamma 1.5: must lie in (0, 1]",
                 "--dropout 1.0: must lie in [0, 1)",
                 "--device 'foo': use auto, cpu, cuda or cuda:N", "--eval-episodes 1001: at most 1000",
                 "--lr-schedule 'step': use cosine or warmup", "--init 'xavier': use torch or dc"):
        assert line in err, line
    assert not (tmp_path / "runs").exists()


def test_an_eval_env_that_does_not_fit_the_data_is_refused_before_training(tmp_path, tiny_maze):
    """A plain file (4-d maze observations, 2-d actions) with --eval-env Hopper-v5 (11, 3), or with
    a misspelt id, fails before the first step and writes no run folder."""
    import shutil
    plain = str(tmp_path / "my-maze.hdf5")
    shutil.copy(tiny_maze, plain)
    with pytest.raises(ValueError, match="observations of size 11 and actions of size 3, the data 4 and 2"):
        qdc.main(tiny_config(tmp_path / "runs", plain, eval_env="Hopper-v5"))
    with pytest.raises(ValueError, match="cannot build the eval env 'Hoper-v5'"):
        qdc.main(tiny_config(tmp_path / "runs", plain, eval_env="Hoper-v5"))
    assert not (tmp_path / "runs").exists()


def test_an_official_d4rl_file_keeps_its_reference_scores_and_settings(tmp_path, tiny_maze):
    """A file named as D4RL names maze2d-umaze-dense is that dataset, with or without --eval-env:
    D4RL's REF_MIN 68.537689, QT's η = 3 and clip 5 for it. Another env for it is refused."""
    import shutil
    official = str(tmp_path / "maze2d-umaze-dense-v1.hdf5")
    shutil.copy(tiny_maze, official)
    for eval_env in ("", "PointMaze_UMazeDense-v3", "none"):
        src = data.open_source("", official, eval_env)
        s = qdc.resolve(qdc.Config(), src.name, 0.0)
        assert (src.name, src.origin, src.ref_min, s.eta, s.grad_clip) == \
            ("maze2d-umaze-dense", "d4rl", 68.537689, 3.0, 5), eval_env
        assert src.env_id == (None if eval_env == "none" else "PointMaze_UMazeDense-v3")
    with pytest.raises(ValueError, match="drop --eval-env Hopper-v5"):
        data.open_source("", official, "Hopper-v5")


def test_a_run_folder_is_never_overwritten(tmp_path, tiny_maze, monkeypatch, capsys):
    """A run without evaluation still prints its folder. A second run named like an existing one
    is refused with the fix; two runs with default names started in the same second get two folders."""
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    assert f"without evaluation | data: rebuilt | run: {tmp_path / 'x'}" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"already holds a run; choose another --run-name, or continue"):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    monkeypatch.setattr(qdc.time, "strftime", lambda *a: "20260101-000000")
    one = qdc.main(tiny_config(tmp_path, tiny_maze, steps=2, eval_episodes=0))["run_dir"]
    two = qdc.main(tiny_config(tmp_path, tiny_maze, steps=2, eval_episodes=0))["run_dir"]
    assert one != two and os.path.basename(two) == os.path.basename(one) + "-2"


def test_a_failing_final_evaluation_loses_nothing(tmp_path, tiny_maze, monkeypatch, capsys):
    """20 steps, evaluations at 10 and 20; the evaluation at 20 fails. The checkpoint of step 10 is kept,
    so --resume trains steps 11-20 again and evaluates: the log then equals an uninterrupted run's in
    every loss and score, and the last progress line shows the final score."""
    import csv
    conf = lambda name: tiny_config(tmp_path, tiny_maze, run_name=name, steps=20, eval_every=10, log_every=5)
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
    out = qdc.main(conf("r"), resume=str(tmp_path / "r"))
    last = [r for r in capsys.readouterr().out.splitlines() if r.startswith("step")][-1]
    assert f"eval@20 {out['final']['score']:.1f}" in last
    a, r = (list(csv.DictReader(open(tmp_path / n / "log.csv"))) for n in "ar")
    same = lambda rows: [{k: v for k, v in x.items() if k not in ("steps_per_s", "eval_seconds")} for x in rows]
    assert [x["step"] for x in r] == ["5", "10", "15", "20"] and same(a) == same(r)


def test_an_interrupted_run_exits_130_and_says_how_to_resume(tmp_path, tiny_maze):
    """SIGINT during training: the step finishes, a checkpoint is saved, the exit status is 130."""
    import signal
    import subprocess
    import sys
    args = [sys.executable, os.path.join(HERE, "qdc.py"), "--dataset", tiny_maze, "--steps", "100000",
            "--batch-size", "8", "--K", "5", "--embed-dim", "32", "--n-layers", "1", "--eval-episodes", "0",
            "--log-every", "1", "--out-dir", str(tmp_path), "--run-name", "r"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    for line in p.stdout:
        if line.startswith("step"):
            p.send_signal(signal.SIGINT)
            break
    rest, _ = p.communicate(timeout=120)
    assert p.returncode == 130 and f"--resume {tmp_path / 'r'}" in rest
    assert torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)["step"] >= 1


def test_a_second_signal_aborts_at_once_and_the_handlers_come_back():
    """The first SIGINT asks the loop to stop after its step; a second raises KeyboardInterrupt there and
    then. Outside the block, the handlers that were there before are back."""
    import signal
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with qdc.stop_requests() as stop:
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop == [signal.SIGTERM]
            os.kill(os.getpid(), signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_checkpoint_from_another_program_is_refused(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"weights": torch.zeros(1)}, p)
    with pytest.raises(ValueError, match="not a qdc-checkpoint"):
        qdc.load_checkpoint(str(p))


def test_qdc_py_runs_from_a_folder_holding_only_it_and_data(tmp_path, tiny_maze):
    """Copied into an empty folder with data/ (its Python files only), qdc.py imports and trains
    and evaluates from its own CLI: it reaches into nothing else of the repository."""
    shutil.copy(os.path.join(HERE, "qdc.py"), tmp_path)
    shutil.copytree(os.path.join(HERE, "data"), tmp_path / "data", ignore=shutil.ignore_patterns(
        "*.hdf5", "cache", "train_state", "__pycache__", "policies", "test_*", "*.csv", "*.svg", "*.md"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", "import qdc, sys; assert 'scripts' not in ' '.join(sys.modules)"
                        "; print(qdc.__file__)"], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert p.returncode == 0 and p.stdout.strip() == str(tmp_path / "qdc.py"), p.stderr
    p = subprocess.run([sys.executable, "qdc.py", "--dataset", tiny_maze, "--steps", "4", "--batch-size", "4",
                        "--K", "3", "--embed-dim", "16", "--n-layers", "1", "--eval-episodes", "1", "--log-every", "2",
                        "--n-candidates", "2", "--out-dir", "runs", "--run-name", "r"], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "finished 4 steps (1 episodes" in p.stdout and "data: rebuilt" in p.stdout
    assert "Adroit" not in p.stderr          # gymnasium-robotics' import notice about Adroit v1 rewards
    assert {"log.csv", "checkpoint.pt", "summary.json"} <= set(os.listdir(tmp_path / "runs" / "r"))


def test_a_run_killed_before_its_first_checkpoint_resumes_from_step_0(tmp_path, tiny_maze, monkeypatch):
    """A run dies at step 3, long before its first evaluation (like a kill -9 in its first seconds): its
    folder holds the checkpoint made at step 0 and the rows so far. --resume starts it again from step 0
    in that folder, with the saved config, and its log equals an uninterrupted run's; a new run of that
    name is refused."""
    import csv
    conf = lambda name, **kw: tiny_config(tmp_path, tiny_maze, run_name=name, steps=10, log_every=1, eval_episodes=0,
                                          **kw)
    qdc.main(conf("a"))
    real_step = qdc.QDC.train_step

    def dies(self, b):
        if self.step_count == 3:
            raise RuntimeError("killed")
        return real_step(self, b)

    monkeypatch.setattr(qdc.QDC, "train_step", dies)
    with pytest.raises(RuntimeError, match="killed"):
        qdc.main(conf("b"))
    monkeypatch.setattr(qdc.QDC, "train_step", real_step)
    assert sorted(os.listdir(tmp_path / "b")) == ["checkpoint.pt", "log.csv"]
    with pytest.raises(ValueError, match="already holds a run"):
        qdc.main(conf("b"))
    saved = qdc.load_checkpoint(str(tmp_path / "b"))
    assert saved["step"] == 0 and (saved["config"]["K"], saved["config"]["eta"]) == (5, 3.0)
    assert tuple(saved["config"]["targets"]) == (300.0, 200.0, 150.0, 100.0, 50.0, 20.0)
    qdc.cli(["--resume", str(tmp_path / "b")])                         # nothing else given: the saved config
    a, b = (list(csv.DictReader(open(tmp_path / r / "log.csv"))) for r in "ab")
    same = lambda rows: [{k: v for k, v in r.items() if k != "steps_per_s"} for r in rows]
    assert len(a) == 10 and same(a) == same(b)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        qdc.cli(["--resume", str(tmp_path)])


def test_eval_only_replays_the_runs_evaluation_and_may_change_only_the_inference_rule(tmp_path, tiny_maze):
    """--eval-only on a checkpoint starts from the run's own evaluation states (10000 + 1000·seed), so it
    replays the final evaluation's return; it may change the inference rule (one target, no critic row:
    every pick is that target), and nothing else."""
    out = qdc.main(tiny_config(tmp_path, tiny_maze, run_name="r", steps=4, log_every=2))
    ckpt = str(tmp_path / "r" / "checkpoint.pt")
    again = qdc.evaluate_checkpoint(ckpt, episodes=1)
    assert again["return_mean"] == out["final"]["return_mean"] > 0
    dc_rule = qdc.evaluate_checkpoint(ckpt, episodes=1, n_candidates=1, critic_rtg=False, targets=(77.0,))
    assert dc_rule["chosen"] == {"77": 1.0, "critic": 0.0}
    with pytest.raises(ValueError, match="can change only"):
        qdc.evaluate_checkpoint(ckpt, episodes=1, lr=1.0)
