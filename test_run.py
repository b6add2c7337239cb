"""The run's plumbing around the algorithm: the data loader's checks, the CLI, run folders, bad
options, OS errors, standing alone. The equations are in test_qdc.py; --resume, --eval-only and
signals, which live in scripts/durable.py, are tested in scripts/test_durable.py.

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
        qdc.load_dataset(qdc.Config(), types.SimpleNamespace(path=str(p), name="d"), torch.device("cpu"))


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
        qdc.Config.arg_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for f in dataclasses.fields(qdc.Config):
        assert "--" + f.name.replace("_", "-") in out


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


def test_a_run_folder_is_never_overwritten(tmp_path, tiny_maze, capsys):
    """A run without evaluation still prints its folder; a second run named like an existing one
    is refused with the fix, and the first run's files are untouched."""
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    assert f"without evaluation | data: rebuilt | run: {tmp_path / 'x'}" in capsys.readouterr().out
    before = (tmp_path / "x" / "log.csv").read_text()
    with pytest.raises(ValueError, match=r"already holds a run; choose another --run-name, or continue"):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    assert (tmp_path / "x" / "log.csv").read_text() == before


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


