"""The run's plumbing around the algorithm: the data loader's checks, the CLI, run folders, bad
options, OS errors, standing alone. The equations are in test_qdc.py; --resume, --eval-only and
signals, which live in scripts/durable.py, are tested in scripts/test_durable.py.

Run: pytest -q test_run.py
"""

import contextlib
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
    arrays["actions"] = arrays["actions"] * 10  # 0, 1, 2
    with h5py.File(p, "w") as f:
        for k, v in arrays.items():
            f[k] = v
    with pytest.raises(ValueError, match=r"actions reach 2 .*into \[-1, 1\]"):
        qdc.load_dataset(
            qdc.Config(), types.SimpleNamespace(path=str(p), name="d"), torch.device("cpu")
        )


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


@pytest.mark.parametrize(
    "problem, message",
    [
        ("missing_key", "missing key 'rewards'"),
        ("nan", "'observations' holds 1 NaN/inf value.*first at row 1"),
        ("lengths", "key 'actions' has 2 rows, observations has 3"),
        ("not_h5", "not an HDF5 file"),
    ],
)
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
    p = subprocess.run(
        [sys.executable, os.path.join(HERE, "qdc.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=HERE,
    )
    return p.returncode, p.stdout, p.stderr


def test_bad_options_are_refused_before_anything_starts(tmp_path, tiny_maze):
    """Every bad option gets one line naming it and the fix; exit code 1, no traceback, no run folder."""
    code, out, err = qdc_cli(
        "--dataset",
        tiny_maze,
        "--steps",
        "0",
        "--batch-size",
        "0",
        "--K",
        "-3",
        "--log-every",
        "0",
        "--eta",
        "-1",
        "--device",
        "foo",
        "--lr",
        "0",
        "--gamma",
        "1.5",
        "--dropout",
        "1.0",
        "--eval-episodes",
        "1001",
        "--lr-schedule",
        "step",
        "--init",
        "xavier",
        "--out-dir",
        str(tmp_path / "runs"),
    )
    assert code == 1 and "Traceback" not in err
    for line in (
        "--steps 0: must be a positive integer",
        "--batch-size 0: must be a positive integer",
        "--log-every 0: must be a positive integer",
        "--K -3: a window needs at least 2 steps",
        "--eta -1.0: must be 0 or more",
        "--lr 0.0: must be > 0",
        "--gamma 1.5: must lie in (0, 1]",
        "--dropout 1.0: must lie in [0, 1)",
        "--device 'foo': use auto, cpu, cuda or cuda:N",
        "--eval-episodes 1001: at most 1000",
        "--lr-schedule 'step': use cosine or warmup",
        "--init 'xavier': use torch or dc",
    ):
        assert line in err, line
    assert not (tmp_path / "runs").exists()


def test_an_eval_env_that_does_not_fit_the_data_is_refused_before_training(tmp_path, tiny_maze):
    """A plain file (4-d maze observations, 2-d actions) with --eval-env Hopper-v5 (11, 3), or with
    a misspelt id, fails before the first step and writes no run folder."""
    import shutil

    plain = str(tmp_path / "my-maze.hdf5")
    shutil.copy(tiny_maze, plain)
    with pytest.raises(
        ValueError, match="observations of size 11 and actions of size 3, the data 4 and 2"
    ):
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
        assert (src.name, src.origin, src.ref_min, s.eta, s.grad_clip) == (
            "maze2d-umaze-dense",
            "d4rl",
            68.537689,
            3.0,
            5,
        ), eval_env
        assert src.env_id == (None if eval_env == "none" else "PointMaze_UMazeDense-v3")
    with pytest.raises(ValueError, match="drop --eval-env Hopper-v5"):
        data.open_source("", official, "Hopper-v5")


def test_a_run_folder_is_never_overwritten(tmp_path, tiny_maze, capsys):
    """A run without evaluation still prints its folder; a second run named like an existing one
    is refused with the fix, and the first run's files are untouched."""
    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    assert f"without evaluation | data: rebuilt | run: {tmp_path / 'x'}" in capsys.readouterr().out
    before = (tmp_path / "x" / "log.csv").read_text()
    with pytest.raises(
        ValueError, match=r"already holds a run; choose another --run-name, or continue"
    ):
        qdc.main(tiny_config(tmp_path, tiny_maze, run_name="x", steps=2, eval_episodes=0))
    assert (tmp_path / "x" / "log.csv").read_text() == before


def test_the_progress_line_gives_the_time_left_at_the_runs_own_pace(
    tmp_path, tiny_maze, monkeypatch, capsys
):
    """A run of 50 steps continued from step 10 reaches step 20 100 s (its clock's) later: 10 steps
    in 100 s, so the 30 steps left take 300 s, '5m00s left' (from step 0 it would say 20 steps in
    100 s, 150 s; for all 50 steps, 500 s). Its row: 10 steps whose bc losses sum to 2, 0.2 each, at
    0.1 steps/s."""
    run = qdc.Run(tiny_config(tmp_path, tiny_maze, steps=50, eval_episodes=0))
    os.makedirs(tmp_path / "r")
    run.begin(str(tmp_path / "r"))
    run.start = 10
    clock = [1000.0]
    monkeypatch.setattr(qdc.time, "time", lambda: clock[0])
    run.start_clock()
    clock[0] = 1100.0
    run.sums = {"bc": torch.tensor(2.0)}
    run.n_sum = 10
    capsys.readouterr()
    run.write_row(20, None)
    line = capsys.readouterr().out.strip()
    assert line == "step      20/50 | bc 0.2 |    0.1 steps/s | 5m00s left", line
    row = (tmp_path / "r" / "log.csv").read_text().splitlines()[-1].split(",")
    assert (row[0], row[2], row[7]) == ("20", "0.2", "0.1")
    # a row at the step it resumed from (durable.py's pending row) has no pace yet: no time left
    run.sums = {"bc": torch.tensor(2.0)}
    run.n_sum = 10
    clock[0] = 1150.0
    run.write_row(10, None)
    assert capsys.readouterr().out.strip() == "step      10/50 | bc 0.2 |    0.2 steps/s"


def test_requirements_txt_installs_every_library_qdc_and_data_import():
    """A newcomer's `pip install -r requirements.txt` must bring every third-party module that
    qdc.py and data/ import, with torch pinned to the CPU build's 2.13.0 (an unpinned torch pulls
    a CUDA build). Read off the sources' own import statements, so a new import is checked too."""
    import ast
    import importlib.metadata
    import re

    sources = [os.path.join(HERE, "qdc.py")] + [
        os.path.join(HERE, "data", f)
        for f in sorted(os.listdir(os.path.join(HERE, "data")))
        if f.endswith(".py") and not f.startswith("test_")
    ]
    modules = set()

    def visit(node):
        # an import guarded by `except ImportError` is optional; every other one is required
        if isinstance(node, ast.Try) and any(
            isinstance(h.type, ast.Name) and h.type.id == "ImportError" for h in node.handlers
        ):
            return
        if isinstance(node, ast.Import):
            modules.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules.add(node.module.split(".")[0])
        for child in ast.iter_child_nodes(node):
            visit(child)

    for path in sources:
        with open(path) as f:
            visit(ast.parse(f.read()))
    third_party = sorted(modules - set(sys.stdlib_module_names) - {"data", "qdc"})
    assert {"torch", "gymnasium", "numpy", "h5py"} <= set(third_party), third_party

    def canonical(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    with open(os.path.join(HERE, "requirements.txt")) as f:
        lines = [ln.split("#")[0].strip() for ln in f]
    listed = {canonical(re.split(r"[\[<>=!~ ;]", ln)[0]): ln for ln in lines if ln}
    distributions = importlib.metadata.packages_distributions()
    for module in third_party:
        names = {canonical(d) for d in distributions.get(module, [module])}
        assert names & set(listed), (
            f"requirements.txt lists none of {sorted(names)}, which provide `import {module}`"
        )
    assert listed.get("torch") == "torch==2.13.0", listed.get("torch")
    assert "pytest" in listed, "the README's test command needs pytest"


def test_qdc_py_runs_from_a_folder_holding_only_it_and_data(tmp_path, tiny_maze):
    """Copied into an empty folder with data/ (its Python files only), qdc.py imports and trains
    and evaluates from its own CLI: it reaches into nothing else of the repository."""
    shutil.copy(os.path.join(HERE, "qdc.py"), tmp_path)
    shutil.copytree(
        os.path.join(HERE, "data"),
        tmp_path / "data",
        ignore=shutil.ignore_patterns(
            "*.hdf5",
            "cache",
            "train_state",
            "__pycache__",
            "policies",
            "test_*",
            "*.csv",
            "*.svg",
            "*.md",
        ),
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    p = subprocess.run(
        [
            sys.executable,
            "-c",
            "import qdc, sys; assert 'scripts' not in ' '.join(sys.modules); print(qdc.__file__)",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    assert p.returncode == 0 and p.stdout.strip() == str(tmp_path / "qdc.py"), p.stderr
    p = subprocess.run(
        [
            sys.executable,
            "qdc.py",
            "--dataset",
            tiny_maze,
            "--steps",
            "4",
            "--batch-size",
            "4",
            "--K",
            "3",
            "--embed-dim",
            "16",
            "--n-layers",
            "1",
            "--eval-episodes",
            "1",
            "--log-every",
            "2",
            "--n-candidates",
            "2",
            "--out-dir",
            "runs",
            "--run-name",
            "r",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    assert "finished 4 steps (1 episodes" in p.stdout and "data: rebuilt" in p.stdout
    assert "Adroit" not in p.stderr  # gymnasium-robotics' import notice about Adroit v1 rewards
    assert {"log.csv", "checkpoint.pt", "summary.json"} <= set(os.listdir(tmp_path / "runs" / "r"))


# --------------------------------------------------------------------------
# OS errors: a full disk, a read-only folder, a file removed under a run
# --------------------------------------------------------------------------
@contextlib.contextmanager
def tmpfs(path, size: str):
    """A real small filesystem at `path` (a tmpfs; needs root), unmounted afterwards."""
    os.makedirs(path, exist_ok=True)
    p = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if p.returncode:
        pytest.skip(
            f"cannot mount a tmpfs here ({p.stderr.decode().strip()}); the write-failure tests "
            "below cover the same code by making the write fail"
        )
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def remount(path, options: str):
    subprocess.run(["mount", "-o", f"remount,{options}", str(path)], check=True)


TINY_RUN = [
    "--steps",
    "20",
    "--eval-every",
    "10",
    "--eval-episodes",
    "1",
    "--log-every",
    "5",
    "--batch-size",
    "8",
    "--K",
    "5",
    "--embed-dim",
    "32",
    "--n-layers",
    "1",
    "--n-candidates",
    "8",
]


def rows_without_timing(path):
    import csv

    skip = ("steps_per_s", "eval_seconds", "td_heldout")
    return [{k: v for k, v in r.items() if k not in skip} for r in csv.DictReader(open(path))]


def test_a_full_disk_ends_in_one_line_and_loses_nothing(tmp_path, tiny_maze):
    """The run folder on an 8 MB tmpfs: the checkpoints of step 0 (1.7 MB: no optimizer state yet)
    and step 10 (5 MB) fit, the one of step 20 (another 5 MB beside it) does not. qdc.py ends with
    one line naming checkpoint.pt and the problem, exit status 1; no temporary file is left;
    checkpoint.pt is step 10's, whole. With the disk grown, durable.py --resume ends with the rows
    of a run that never stopped."""
    code, _, err = qdc_cli(
        "--dataset", tiny_maze, *TINY_RUN, "--out-dir", str(tmp_path), "--run-name", "a"
    )
    assert code == 0, err
    small = tmp_path / "small"
    with tmpfs(small, "8m"):
        code, out, err = qdc_cli(
            "--dataset", tiny_maze, *TINY_RUN, "--out-dir", str(small), "--run-name", "r"
        )
        last = err.strip().splitlines()[-1]
        assert code == 1 and "Traceback" not in err, err
        assert last == (
            f"error: {small / 'r' / 'checkpoint.pt'}: cannot write: No space left on device "
            "(free some space, then continue the run with scripts/durable.py --resume)"
        )
        assert sorted(os.listdir(small / "r")) == ["checkpoint.pt", "log.csv"]
        assert torch.load(small / "r" / "checkpoint.pt", weights_only=True)["step"] == 10
        remount(small, "size=64m")
        p = subprocess.run(
            [
                sys.executable,
                os.path.join(HERE, "scripts", "durable.py"),
                "--resume",
                str(small / "r"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        assert p.returncode == 0, p.stderr
        assert rows_without_timing(small / "r" / "log.csv") == rows_without_timing(
            tmp_path / "a" / "log.csv"
        )


@pytest.mark.parametrize("problem", ["read-only", "removed"])
def test_a_read_only_folder_or_a_removed_log_ends_in_one_line(
    tmp_path, tiny_maze, monkeypatch, capsys, problem
):
    """After step 7 the run folder turns read-only (a tmpfs remounted ro), or its log.csv is
    deleted; the row of step 10 cannot be written. The run ends with one line naming log.csv and
    the problem, exit status 1, no temporary file; checkpoint.pt still holds step 0, and once the
    folder is writable again durable.py --resume gives the rows of a run that never stopped."""
    sys.path.insert(0, os.path.join(HERE, "scripts"))
    import durable

    qdc.main(tiny_config(tmp_path, tiny_maze, run_name="a", steps=20, eval_every=10, log_every=5))
    disk = tmp_path / "disk"
    with tmpfs(disk, "64m"):
        real_step = qdc.QDC.train_step

        def breaks_at_step_7(self, batch):
            out = real_step(self, batch)
            if self.step_count == 7 and problem == "read-only":
                remount(disk, "ro")
            elif self.step_count == 7:
                os.remove(disk / "r" / "log.csv")
            return out

        monkeypatch.setattr(qdc.QDC, "train_step", breaks_at_step_7)
        conf = tiny_config(disk, tiny_maze, run_name="r", steps=20, eval_every=10, log_every=5)
        with pytest.raises(SystemExit) as stop:
            qdc.run_cli(lambda: qdc.main(conf))
        why = (
            "cannot write: Read-only file system"
            if problem == "read-only"
            else "was removed while the run wrote it"
        )
        assert stop.value.code == f"error: {disk / 'r' / 'log.csv'}: {why}"
        monkeypatch.setattr(qdc.QDC, "train_step", real_step)
        remount(disk, "rw")
        assert not [f for f in os.listdir(disk / "r") if ".tmp-" in f]
        assert torch.load(disk / "r" / "checkpoint.pt", weights_only=True)["step"] == 0
        durable.main(conf, resume=str(disk / "r"))
        assert rows_without_timing(disk / "r" / "log.csv") == rows_without_timing(
            tmp_path / "a" / "log.csv"
        )


def test_a_dataset_build_on_a_full_disk_keeps_the_old_file(tmp_path):
    """A 1000-step maze file (about 60 KB) on a 200 KB tmpfs; rebuilding it with 3000 steps (about
    170 KB more beside it) fills the disk. The build fails with an OSError naming the file, leaves
    no temporary file, and the old dataset still loads as it was."""
    from data import maze2d

    disk = tmp_path / "disk"
    with tmpfs(disk, "200k"):
        path = str(disk / "maze2d-umaze-dense-rebuilt.hdf5")
        maze2d.build(
            "maze2d-umaze-dense", path, n_steps=1000, seed=0, progress=False, ref_episodes=1
        )
        before = data.load_d4rl(path)["rewards"].copy()
        with pytest.raises(OSError) as e:
            maze2d.build(
                "maze2d-umaze-dense", path, n_steps=3000, seed=0, progress=False, ref_episodes=1
            )
        assert e.value.filename == path and "cannot write" in e.value.strerror
        assert os.listdir(disk) == ["maze2d-umaze-dense-rebuilt.hdf5"]
        assert np.array_equal(data.load_d4rl(path)["rewards"], before)


def test_write_atomic_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch):
    """Without a small filesystem: fsync raising ENOSPC mid-write leaves the old content, no
    temporary file, and an error naming the file (not its temporary copy)."""
    import errno

    from data import _io

    path = tmp_path / "f.txt"
    path.write_text("old")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_io.os, "fsync", full)
    with pytest.raises(OSError) as e:
        data.write_atomic(str(path), "new content")
    assert e.value.filename == str(path) and e.value.strerror.startswith(
        "cannot write: No space left"
    )
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["f.txt"]


def test_append_line_cuts_a_partial_write_back_off(tmp_path, monkeypatch):
    """A row of 10 bytes of which the disk takes 4: the file is cut back to its 6 bytes before the
    row, and the error names the file; a file that is gone is an error, not created anew."""
    from data import _io

    path = tmp_path / "log.csv"
    path.write_text("a,b,c\n")
    real_write = _io.os.write
    monkeypatch.setattr(_io.os, "write", lambda fd, b: real_write(fd, b[:4]))
    with pytest.raises(OSError, match="partial write") as e:
        data.append_line(str(path), "1,2,3,4,5\n")
    assert e.value.filename == str(path) and path.read_text() == "a,b,c\n"
    monkeypatch.setattr(_io.os, "write", real_write)
    os.remove(path)
    with pytest.raises(FileNotFoundError, match="was removed while the run wrote it"):
        data.append_line(str(path), "1,2,3\n")
    assert not path.exists()
