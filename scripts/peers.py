"""Peer baselines: a peer library's own algorithms (d3rlpy 2.8.1: DecisionTransformer, TD3PlusBC,
IQL, each with d3rlpy's default settings; the same as d3rlpy's own reproduction scripts for D4RL
train them, dt-repro, td3bc-repro and iql-repro (CHANGES); and plain BC by its defaults, bc) trained
on this project's datasets and evaluated with this project's eval env, eval seeds and score
normalization. Rows go to results/peers.csv.

    python scripts/peers.py run --env maze2d-medium --algo td3bc --seed 0 --steps 20000 --eval-every 2000
    python scripts/peers.py run-all            # the planned set, one run after another
    python scripts/peers.py run-all --dry-run  # what it would run, and what is already in the CSV
    python scripts/peers.py final --env maze2d-medium --algo dt --seed 0   # 20k checkpoint, final's 50 episodes
    python scripts/peers.py repeat --from SCRATCH.csv   # a run trained again from step 0, set against its rows
    python scripts/peers.py resume-check --algo dt --env hopper-medium-replay --steps 30 --eval-every 10 --kill-at 20

Process layout. d3rlpy pins gymnasium 1.0.0, the project needs 1.4, so they live apart:
  * this file, run by the project's python, resolves the dataset (data.resolve), makes the eval
    envs (Source.make_env), scores returns (Source.ref_min / ref_max) and writes the CSV;
  * it spawns the same file under a venv of its own (made from scripts/peers-requirements.txt on
    first use, default ~/.cache/qdc-peers-venv) as a worker: `peers.py worker`. The worker reads the
    HDF5 file, builds d3rlpy's MDPDataset(observations, actions, rewards, terminals, timeouts) and
    trains with algo.fit(...); its per-step callback stops training at each evaluation step and
    serves actions over a pipe until the parent says the evaluation is over;
  * the pipe (two os.pipe()s, multiprocessing Connection framing) carries a JSON header and, where
    there is one, a raw float32 array: the parent sends the observations of the live episodes (and,
    for DT, each one's last reward and whether it is its first step), the worker answers greedy
    actions: algo.predict for TD3+BC / IQL, one d3rlpy StatefulTransformerWrapper per episode for DT
    (as_stateful_wrapper(target_return), d3rlpy's default identity action sampler).
Evaluation, the project's rule: at training seed s, every evaluation runs episodes i = 0..E-1 (E = 10)
from env.reset(seed=10000 + 1000*s + i), all in lockstep, greedy; score = 100 (R - ref_min) /
(ref_max - ref_min), mean and standard error over the E episodes.
`final` scores a finished run's last checkpoint again, as scripts/experiments.py's `final` does the
grids' runs and from the same start states: 50 episodes, episode i of training seed s from env seed
1e6*(s + 1) + i (experiments.final_reset_seed), into results/peers-final.csv. (Rows made before that
rule reset from 10000 + 1000*1e6*(s + 1) + i; their eval_seed, episode 0's seed, says so.)
DT's target return: the top inference target of QT's table (qdc.py ENV_SETTINGS): maze2d 300,
hopper 3600, halfcheetah 12000, walker2d 5000, in raw reward units (d3rlpy's DT has no reward scaler
by default); --dt-target NUMBER or --dt-target best (the dataset's best episode return) override it.

Cost, measured on this project's 2-core CPU machine while its grid ran on both cores (one thread):
TD3+BC ~80 ms a step (d3rlpy's sampler ~20 ms of it), IQL about the same, beside two grid processes, and
18 ms (TD3+BC), 24 ms (IQL) and 6 ms (BC) beside one DT process (20k steps in 365, 478 and 124 s); DT with d3rlpy's
defaults (default encoder: embed 256, 3 layers, context 20, batch 64; 2.7 M parameters, ~50 GFLOP an
update) 0.96 s a step on maze2d-medium with one process per core (seed 1's first 2,000 in 1,920 s),
1.26 s beside two or three other processes (seed 0's), 2.6 to 6 s measured earlier beside more (a
profile: 58 % backward, 40 % forward, 0.3 % sampling), and an evaluation of 10 episodes of 600
steps in 45 to 79 s: a 20k-step DT run takes about 6 h of a core here, across sessions' stops (see Resuming);
`run-all --algos td3bc,iql` leaves DT out. dt-repro's narrower model (width 128) trains at 0.32 s a step
on hopper-medium-replay beside one DT process on the other core (1,866 steps in its first 600 s).

Resuming: a row is one evaluation of a run at one length and episode count (run, steps, episodes,
step), so a 20k grid run and a 100k calibration run of one name keep their own rows; one already in
the CSV is not evaluated again; a run that has all its rows is skipped. A checkpoint is named by its
run alone, so a run given other --steps than a checkpoint there was trained for stops before
training and asks for a --log-dir of its own (the 100k calibration runs beside the grid's 20k ones,
say). The worker checkpoints after each evaluation and every 10 minutes (LOG_DIR/<run>.ckpt.pt:
d3rlpy's modules and optimizers as its own save_model writes them, its gradient-step count, and the
numpy, random and torch RNG states, so a resumed run draws the batches it would have drawn). A run
stopped without warning continues from its checkpoint when every evaluation it lacks comes after it;
otherwise it is trained again from its start (d3rlpy.seed(seed), one CPU thread), up to its last
missing evaluation. Every row is also kept in LOG_DIR/rows.csv, and a run first puts back into the
CSV the rows of its own that the CSV lacks (restore_rows): a checkout laid anew, its peers.csv back
at the last commit, does not send a run whose checkpoint has moved past those evaluations back to
step 0. A run whose checkpoint went with a machine trains again from step 0; given `run --again
SCRATCH.csv`, it then evaluates every step into that file (so does a finished run whose last
checkpoint is gone, to give `final` one), and `repeat` checks that each step both CSVs hold agrees
to the last digit and adds the new steps (their notes say so), or refuses (`repeat --replace`: the
new rows replace all of the old run's). The CSV is rewritten under a lock via a temp file and
os.replace, so two peers.py processes, or a rerun, lose no rows; a run trains under a lock of its
own (on its checkpoint's path), so a second process given the same run waits for the first and then
finds nothing left to do.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import hashlib
import io
import json
import math
import os
import random
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
if HERE not in sys.path:
    sys.path.insert(0, HERE)
import experiments  # noqa: E402  (its columns and `final`'s start states; stdlib imports only)

CSV_PATH = os.path.join(REPO, "results", "peers.csv")
REQUIREMENTS = os.path.join(HERE, "peers-requirements.txt")
VENV = os.path.expanduser("~/.cache/qdc-peers-venv")
LOG_DIR = os.path.expanduser("~/qdc-runs/peers")
LIBRARY = "d3rlpy 2.8.1"
D3RLPY_VERSION = "2.8.1"

# algo flag -> d3rlpy config class (created with no arguments: d3rlpy's defaults, unless CHANGES says otherwise)
ALGOS = {
    "dt": "DecisionTransformerConfig",
    "td3bc": "TD3PlusBCConfig",
    "iql": "IQLConfig",
    "dt-repro": "DecisionTransformerConfig",
    "td3bc-repro": "TD3PlusBCConfig",
    "iql-repro": "IQLConfig",
    "bc": "BCConfig",
}  # plain behaviour cloning: no critic, no return-to-go (d3rlpy has no reproduction script)
# algo flag -> the fields it sets on its config, in d3rlpy's own serialized form (config.serialize()), put over
# the defaults' and read back by Config.deserialize in the worker. X-repro is X as d3rlpy's own reproduction
# script for D4RL trains it, reproductions/offline/*.py at v2.8.1 (commit 4e7bba7); the fields equal to the
# defaults are listed too, so that the whole of each script's call is pinned here.
#  * dt-repro, decision_transformer.py lines 29-51: AdamW with weight decay 1e-4, gradient-norm clip 0.25 and a
#    10k-step linear warmup; a one-layer linear state embedding of width 128 (the defaults' encoder is an MLP of
#    width 256, which sets the transformer's width too); states standardized over the dataset; rewards and
#    returns-to-go times 0.001.
#  * td3bc-repro, td3_plus_bc.py lines 20-30: states standardized over the dataset (as TD3+BC's paper does).
#  * iql-repro, iql.py lines 20-38: rewards scaled by 1000 / (the data's best - worst episode return), and a
#    cosine schedule of the actor's learning rate over 500k steps (the script's length).
CHANGES = {
    "dt-repro": {
        "batch_size": 64,
        "learning_rate": 1e-4,
        "context_size": 20,
        "num_heads": 1,
        "num_layers": 3,
        "max_timestep": 1000,
        "position_encoding_type": "simple",
        "optim_factory": {
            "type": "adam_w",
            "params": {
                "weight_decay": 1e-4,
                "clip_grad_norm": 0.25,
                "lr_scheduler_factory": {"type": "warmup", "params": {"warmup_steps": 10000}},
            },
        },
        "encoder_factory": {
            "type": "vector",
            "params": {"hidden_units": [128], "exclude_last_activation": True},
        },
        "observation_scaler": {"type": "standard", "params": {}},
        "reward_scaler": {"type": "multiply", "params": {"multiplier": 0.001}},
    },
    "td3bc-repro": {
        "actor_learning_rate": 3e-4,
        "critic_learning_rate": 3e-4,
        "batch_size": 256,
        "target_smoothing_sigma": 0.2,
        "target_smoothing_clip": 0.5,
        "alpha": 2.5,
        "update_actor_interval": 2,
        "observation_scaler": {"type": "standard", "params": {}},
    },
    "iql-repro": {
        "actor_learning_rate": 3e-4,
        "critic_learning_rate": 3e-4,
        "batch_size": 256,
        "weight_temp": 3.0,
        "max_weight": 100.0,
        "expectile": 0.7,
        "actor_optim_factory": {
            "type": "adam",
            "params": {
                "lr_scheduler_factory": {"type": "cosine_annealing", "params": {"T_max": 500000}}
            },
        },
        "reward_scaler": {"type": "return", "params": {"multiplier": 1000.0}},
    },
}


def is_dt(algo: str) -> bool:
    return ALGOS[algo] == "DecisionTransformerConfig"


def settings(algo: str) -> str:
    """How a run's config was made, for its rows' notes."""
    how = {
        "dt-repro": (
            "decision_transformer.py",
            "AdamW wd 1e-4, clip 0.25, 10k warmup, linear embedding 128, "
            "standardized states, rewards x 0.001",
        ),
        "td3bc-repro": ("td3_plus_bc.py", "standardized states"),
        "iql-repro": (
            "iql.py",
            "rewards x 1000 / (best - worst episode return), actor lr cosine over 500k",
        ),
    }
    if algo in how:
        script, what = how[algo]
        return f"{ALGOS[algo]} as d3rlpy's reproductions/offline/{script} (v2.8.1) sets it: {what}"
    return f"{ALGOS[algo]}() defaults"


# DT's target return: QT's table (qdc.py ENV_SETTINGS), its first (highest) target, by name prefix
DT_TARGETS = {"maze2d": 300.0, "hopper": 3600.0, "halfcheetah": 12000.0, "walker2d": 5000.0}
EPISODES = 10
# `final` (scripts/experiments.py's, and this file's): a finished run's last checkpoint scored again on
# 50 episodes, episode i of training seed s from env seed experiments.final_reset_seed(s, i): the
# start states grid M's own final checkpoints were scored on, and no other seed's (final_resets)
FINAL_CSV = os.path.join(REPO, "results", "peers-final.csv")
FINAL_EPISODES = 50
CHECKPOINT_S = 600  # a worker checkpoints after each evaluation and at least this often (seconds)


def eval_seed(seed: int, i: int) -> int:
    """The env seed of episode i of every evaluation of a run at training seed `seed`."""
    return 10000 + 1000 * seed + i


def final_resets(seed: int, episodes: int) -> list[int]:
    """The env seeds of `final`'s `episodes` episodes at training seed `seed`, one per episode: the
    rule of scripts/experiments.py's `final` (final_reset_seed), imported from it, not copied."""
    return [experiments.final_reset_seed(seed, i) for i in range(episodes)]


# The planned set: (env, algo, seed, steps, eval_every), in the order run-all runs it.
# The set (d3rlpy's defaults) first; then the same algorithms as d3rlpy's reproduction scripts train them.
PLAN = (
    [("maze2d-medium", a, s, 20000, 2000) for s in (0, 1) for a in ("dt", "td3bc")]
    + [("hopper-medium-replay", a, s, 20000, 4000) for s in (0, 1) for a in ("dt", "td3bc", "iql")]
    + [
        ("hopper-medium-replay", a, s, 20000, 4000)
        for s in (0, 1)
        for a in ("dt-repro", "td3bc-repro", "iql-repro")
    ]
    + [("maze2d-medium", a, s, 20000, 2000) for s in (0, 1) for a in ("dt-repro", "td3bc-repro")]
    + [("hopper-medium-replay", "bc", s, 20000, 4000) for s in (0, 1)]
)

# The grid CSVs' columns (scripts/experiments.py collect()), then this file's own.
FIELDS = experiments.FIELDS + ["episodes", "target_return", "train_s", "eval_s", "library", "notes"]
# results/peers-final.csv's: the grids' -final.csv columns (scripts/experiments.py FINAL_FIELDS), then these
FINAL_FIELDS = experiments.FINAL_FIELDS + ["target_return", "library", "notes"]


# ---------------------------------------------------------------------------------------------
# names, steps, checks
# ---------------------------------------------------------------------------------------------
def run_name(env: str, algo: str, seed: int) -> str:
    return f"{env}-d3rlpy-{algo}-s{seed}"


def label(algo: str) -> str:
    return f"d3rlpy-{algo}"


def eval_steps(steps: int, every: int) -> list[int]:
    """Every `every` steps, and at the end."""
    return sorted(set(range(every, steps + 1, every)) | {steps})


def check_args(algo: str, seed: int, steps: int, every: int, episodes: int, dt_target) -> None:
    """ValueError for bad input, before anything is built or trained."""
    if algo not in ALGOS:
        raise ValueError(f"--algo {algo!r}: use one of {', '.join(ALGOS)}")
    if seed < 0:
        raise ValueError(f"--seed {seed}: must be >= 0")
    if steps < 1:
        raise ValueError(f"--steps {steps}: must be >= 1")
    if every < 1:
        raise ValueError(f"--eval-every {every}: must be >= 1")
    if not 1 <= episodes <= 1000:
        raise ValueError(
            f"--episodes {episodes}: must be in 1..1000 (env seeds 10000 + 1000*seed + i)"
        )
    if dt_target is not None and dt_target != "best":
        try:
            float(dt_target)
        except ValueError:
            raise ValueError(f"--dt-target {dt_target!r}: a number, or 'best'") from None


def dt_target_for(env: str, dt_target, best_return: float | None = None):
    """(target return, where it comes from) for DT on `env`; None where no rule gives one."""
    if dt_target == "best":
        return (
            None if best_return is None else float(best_return)
        ), "dataset's best episode return"
    if dt_target is not None:
        return float(dt_target), "--dt-target"
    prefix = env.split("-")[0]
    if prefix in DT_TARGETS:
        return DT_TARGETS[prefix], "QT's table target"
    return None, "none"


# ---------------------------------------------------------------------------------------------
# the CSV
# ---------------------------------------------------------------------------------------------
def read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def training(row: dict) -> tuple:
    """The training a row comes from: its run, the build of the data it trained on ('' where the row
    records none), its length and its episodes per evaluation. A run name trained to 20k and to
    100k, or on two builds of its dataset, is two trainings of one recipe."""
    steps, episodes = str(row.get("steps", "")), str(row.get("episodes", ""))
    return row["run"], row.get("build") or "", steps, episodes


def _key(row: dict):
    """A row's evaluation: its training (run, build, length, episodes) and its step."""
    return training(row) + (int(row["step"]),)


def same_data(row: dict, build: str | None) -> bool:
    """Whether `row` may count as an evaluation on data of `build` (None: any): its own build, or
    none recorded. Rows from before builds were recorded count, because a run trained again over
    them must repeat them to the last digit (repeat_rows); a row of another build never counts."""
    return build is None or (row.get("build") or "") in ("", build)


def same_training(row: dict, length: tuple) -> bool:
    """Whether `row` belongs to the training `length` (training()'s tuple): the same run, steps
    and episodes, on the same data by same_data."""
    run, build, steps, episodes = length
    its_run, _, its_steps, its_episodes = training(row)
    same = (its_run, its_steps, its_episodes) == (run, steps, episodes)
    return same and same_data(row, build)


def merge_rows(old: list[dict], new: list[dict], key=_key) -> list[dict]:
    """old's rows with new's added; a new row replaces the old one of the same key (run, length,
    episodes, step). Sorted by env, label, seed, run, step, length."""
    by = {key(r): r for r in old}
    for r in new:
        by[key(r)] = r

    def order(r):
        try:
            seed = int(r.get("seed", 0))
        except ValueError:
            seed = 0
        length = int(r.get("steps") or 0)
        return r.get("env", ""), r.get("label", ""), seed, r["run"], int(r["step"]), length

    return sorted(by.values(), key=order)


def write_rows_atomic(path: str, rows: list[dict], fields: list[str] = FIELDS) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".peers-", suffix=".csv.tmp", dir=d)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k, "")) for k in fields})
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def locked(path: str, waiting: str = ""):
    """An exclusive lock for `path`, held in a lock file outside the repository; `waiting`, if given,
    is printed when another process holds it."""
    h = hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:12]
    with open(os.path.join(tempfile.gettempdir(), f"qdc-peers-{h}.lock"), "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting:
                print(waiting, flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def add_rows(path: str, new: list[dict], fields: list[str] = FIELDS, key=_key, replaces=()) -> None:
    """Add `new` to the CSV at `path` under its lock; rows of the same key, and those whose keys
    `replaces` lists, give way to it."""
    with locked(path):
        drop = set(replaces)
        kept = [r for r in read_rows(path) if key(r) not in drop]
        write_rows_atomic(path, merge_rows(kept, new, key), fields)


def restore_rows(csv_path: str, side: str, run: str) -> list[int]:
    """Put back into the CSV the rows of `run` that the side file has and the CSV lacks; the steps put
    back. The side file keeps every row beside the checkpoints, outside the checkout: a checkout laid
    anew has peers.csv as of its last commit, and an evaluation missing from before the checkpoint
    would send the run back to step 0 (start_step)."""
    with locked(csv_path):
        rows = read_rows(csv_path)
        have = {_key(r) for r in rows}
        lost = [r for r in read_rows(side) if r["run"] == run and _key(r) not in have]
        if lost:
            write_rows_atomic(csv_path, merge_rows(rows, lost))
    return sorted(int(r["step"]) for r in lost)


def done_steps(path: str, run: str, steps: int, episodes: int, build: str | None) -> set[int]:
    """Steps of `run` already in the CSV with the same total steps and episodes per evaluation, on
    data of `build` (same_data; None: any build)."""
    length = (run, build, str(steps), str(episodes))
    rows = read_rows(path)
    return {int(r["step"]) for r in rows if same_training(r, length) and r.get("score", "") != ""}


def saved_state(path: str, say: bool = True) -> dict:
    """The key and step of the run checkpoint at `path` ({} if there is none, or it is unreadable:
    cut short on a full disk, say, and the run starts again, which `say` prints)."""
    if not os.path.exists(path):
        return {}
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        if say:
            print(
                f"peers: {path} unreadable ({type(e).__name__}); the run starts again", flush=True
            )
        return {}
    return dict(key=state.get("key") or {}, step=int(state["step"]))


def same_run(theirs: dict, key: dict) -> bool:
    """Whether a checkpoint's key `theirs` is this run's `key`: the same name, length, library and
    data. A file with a build is known by it, wherever it lies (a frozen copy's data/ or main's
    symlink to it); one without a build, by its path."""
    if theirs.get("build") and theirs.get("build") == key.get("build"):
        theirs = dict(theirs, data=key.get("data"))
    return theirs == key


def checkpoint_step(path: str, key: dict) -> int:
    """The step of the run checkpoint at `path`, if there is one of this run (`key`), else 0."""
    state = saved_state(path)
    return state["step"] if same_run(state.get("key") or {}, key) else 0


def check_no_other_length(path: str, key: dict) -> None:
    """Refuse a run whose checkpoint file holds the same run at another length (--steps) or on
    another build of its dataset: training would write over that run's checkpoint, which its
    `final` needs. A torn file, one of another run or data path, or one that records no build, is
    left to checkpoint_step."""
    state = saved_state(path, say=False)
    theirs = state.get("key", {})
    build = theirs.get("build", key["build"])
    other = (theirs.get("steps"), build) != (key["steps"], key["build"])
    if theirs.get("run") == key["run"] and other:
        raise ValueError(
            f"{path} holds {key['run']} trained for --steps {theirs.get('steps')} on build {build} "
            f"(at step {state['step']}); this run of --steps {key['steps']} on build "
            f"{key['build']} would write over it: give it a --log-dir of its own"
        )


def start_step(saved: int, needed: list[int]) -> int:
    """Where a run continues: its checkpoint's step if every evaluation it still lacks comes after it
    (those before were made, and the model has moved on); else 0, from the start."""
    return saved if needed and saved < min(needed) else 0


# ---------------------------------------------------------------------------------------------
# the venv
# ---------------------------------------------------------------------------------------------
def venv_python(venv: str) -> str:
    return os.path.join(venv, "bin", "python")


def ensure_venv(venv: str, requirements: str = REQUIREMENTS) -> str:
    """venv's python, after making the venv from `requirements` if it is missing or was made from
    another version of the file: torch's pin first (so that nothing pulls an unpinned torch), then
    the whole file."""
    with open(requirements, "rb") as f:
        text = f.read()
    want = hashlib.sha256(text).hexdigest()
    py, stamp = venv_python(venv), os.path.join(venv, ".peers-requirements.sha256")
    os.makedirs(os.path.dirname(os.path.abspath(venv)), exist_ok=True)
    with locked(venv):
        if os.path.exists(py) and os.path.exists(stamp) and open(stamp).read().strip() == want:
            return py
        print(f"peers: making the d3rlpy venv {venv} from {requirements}", flush=True)
        if not os.path.exists(py):
            subprocess.run([sys.executable, "-m", "venv", venv], check=True)
        pins = [ln.split("#")[0].strip() for ln in text.decode().splitlines()]
        torch_pin = [p for p in pins if p.lower().startswith("torch==")]
        if not torch_pin:
            raise RuntimeError(f"{requirements}: no torch==VERSION line")
        subprocess.run([py, "-m", "pip", "install", torch_pin[0]], check=True)
        subprocess.run([py, "-m", "pip", "install", "-r", requirements], check=True)
        subprocess.run(
            [
                py,
                "-c",
                f"import d3rlpy, torch; assert d3rlpy.__version__ == '{D3RLPY_VERSION}', "
                "d3rlpy.__version__",
            ],
            check=True,
        )
        with open(stamp, "w") as f:
            f.write(want + "\n")
    return py


# ---------------------------------------------------------------------------------------------
# the pipe: a JSON header, then (when the header says so) one raw float32 array
# ---------------------------------------------------------------------------------------------
def send(conn, header: dict, arr=None) -> None:
    if arr is not None:
        header = dict(header, shape=list(arr.shape))
    conn.send_bytes(json.dumps(header).encode())
    if arr is not None:
        conn.send_bytes(arr.astype("float32").tobytes())


def recv(conn):
    header = json.loads(conn.recv_bytes().decode())
    arr = None
    if "shape" in header:
        import numpy as np

        arr = np.frombuffer(conn.recv_bytes(), dtype=np.float32).reshape(header["shape"]).copy()
    return header, arr


# ---------------------------------------------------------------------------------------------
# the worker (runs under the venv's python)
# ---------------------------------------------------------------------------------------------
def worker(spec: dict, fd_in: int, fd_out: int) -> None:
    from multiprocessing.connection import Connection

    import d3rlpy
    import h5py
    import numpy as np
    import torch
    from d3rlpy.logging import NoopAdapterFactory

    torch.set_num_threads(1)
    cin, cout = Connection(fd_in, writable=False), Connection(fd_out, readable=False)
    with h5py.File(spec["data"], "r") as f:
        n = f["observations"].shape[0]
        arrays = dict(
            observations=f["observations"][()].astype(np.float32).reshape(n, -1),
            actions=f["actions"][()].astype(np.float32).reshape(n, -1),
            rewards=f["rewards"][()].astype(np.float32).reshape(n),
            terminals=f["terminals"][()].astype(np.float32).reshape(n),
            timeouts=(f["timeouts"][()] if "timeouts" in f else np.zeros(n))
            .astype(np.float32)
            .reshape(n),
        )
    d3rlpy.seed(spec["seed"])
    dataset = d3rlpy.dataset.MDPDataset(**arrays)  # (its constructor draws no random numbers)
    returns = [float(ep.compute_return()) for ep in dataset.episodes]
    in_episodes = sum(int(ep.size()) for ep in dataset.episodes)
    cls, changes = getattr(d3rlpy.algos, spec["config_class"]), spec.get("changes") or {}
    config = (
        cls.deserialize(json.dumps(json.loads(cls().serialize()) | changes)) if changes else cls()
    )
    algo = config.create(device=False)
    transformer = is_dt(spec["algo"])
    evals, last, start = set(spec["eval_steps"]), max(spec["eval_steps"]), spec.get("start", 0)
    clock = dict(train=0.0, since=time.time(), saved=time.time())
    if start:
        # continue from the checkpoint: d3rlpy's modules and optimizers, its step, every RNG state
        state = torch.load(spec["checkpoint"], map_location="cpu", weights_only=False)
        if state["step"] != start or not same_run(state["key"], spec["key"]):
            raise RuntimeError(
                f"worker: {spec['checkpoint']} holds step {state['step']} of {state['key']}, "
                f"not step {start} of {spec['key']}"
            )
        algo.build_with_dataset(dataset)
        algo._impl.load_model(io.BytesIO(state["modules"]))
        if (
            changes
        ):  # fit() fits the scalers on the data; `final` does not call it (no random numbers drawn)
            from d3rlpy.algos.utility import (
                build_scalers_with_trajectory_slicer,
                build_scalers_with_transition_picker,
            )

            (
                build_scalers_with_trajectory_slicer
                if transformer
                else build_scalers_with_transition_picker
            )(algo, dataset)
        algo._grad_step = state["grad_step"]  # TD3+BC's delayed actor updates count it
        np.random.set_state(state["numpy"])  # d3rlpy samples batches with numpy's global RNG
        random.setstate(state["random"])
        torch.set_rng_state(state["torch"])
        clock["train"] = state["train_s"]

    def save(step):
        """The checkpoint, atomically: a run stopped without warning continues from its last one."""
        buf = io.BytesIO()
        algo._impl.save_model(buf)
        train_s = clock["train"] + time.time() - clock["since"]
        tmp = f"{spec['checkpoint']}.{os.getpid()}.tmp"
        torch.save(
            dict(
                step=step,
                key=spec["key"],
                modules=buf.getvalue(),
                grad_step=algo._grad_step,
                numpy=np.random.get_state(),
                random=random.getstate(),
                torch=torch.get_rng_state(),
                train_s=train_s,
            ),
            tmp,
        )
        os.replace(tmp, spec["checkpoint"])
        clock["saved"] = time.time()

    # the fields it was made from (a scaler not yet fit to the data cannot be serialized)
    fields = json.loads(cls().serialize()) | changes if changes else json.loads(config.serialize())
    send(
        cout,
        dict(
            type="hello",
            d3rlpy=d3rlpy.__version__,
            torch=torch.__version__,
            config=fields,
            n_rows=int(n),
            n_episodes=len(returns),
            rows_in_episodes=in_episodes,
            best_return=max(returns),
            mean_return=float(np.mean(returns)),
        ),
    )
    h, _ = recv(cin)  # the parent's go, with DT's target return (it may depend on best_return)
    target = h.get("target_return")
    clock["since"] = time.time()

    def serve(a):
        wrappers = {}
        while True:
            h, obs = recv(cin)
            if h["type"] == "end_eval":
                return
            if h["type"] != "act":
                raise RuntimeError(f"worker: unexpected message {h['type']!r}")
            if transformer:
                out = []
                for j, (i, first, r) in enumerate(zip(h["ids"], h["first"], h["rewards"])):
                    if first:
                        wrappers[i] = a.as_stateful_wrapper(target_return=target)
                    out.append(np.asarray(wrappers[i].predict(obs[j], float(r)), np.float32))
                acts = np.stack(out)
            else:
                acts = np.asarray(a.predict(obs), np.float32)
            send(cout, dict(type="actions"), acts)

    parent = os.getppid()

    def callback(a, epoch, step):
        step += start  # fit counts from 1 again after a resume
        if step % 100 == 0 and os.getppid() != parent:
            raise SystemExit("worker: the parent peers.py has gone; stopping")
        if step not in evals:
            if time.time() - clock["saved"] > spec["checkpoint_s"]:
                save(step)
            return
        clock["train"] += time.time() - clock["since"]
        send(cout, dict(type="eval", step=step, train_s=clock["train"]))
        serve(a)
        clock["since"] = time.time()
        save(step)

    if spec.get("eval_only"):  # `final`: the checkpoint's model, evaluated once, no training
        send(cout, dict(type="eval", step=start, train_s=clock["train"]))
        serve(algo)
    else:
        algo.fit(
            dataset,
            n_steps=last - start,
            n_steps_per_epoch=last - start,
            experiment_name=spec["run"],
            with_timestamp=False,
            logger_adapter=NoopAdapterFactory(),
            show_progress=False,
            callback=callback,
        )
    send(cout, dict(type="done", train_s=clock["train"]))


# ---------------------------------------------------------------------------------------------
# the parent (project side): evaluation and rows
# ---------------------------------------------------------------------------------------------
def evaluate(to_w, from_w, source, resets: list[int]) -> dict:
    """One greedy episode per env seed of `resets` (episode i resets from resets[i]), in lockstep,
    actions from the worker; the project's metrics."""
    import numpy as np

    envs = [source.make_env() for _ in resets]
    obs = np.stack([np.asarray(env.reset(seed=r)[0], np.float32) for r, env in zip(resets, envs)])
    E = len(resets)
    rew, first = np.zeros(E), np.ones(E, bool)
    returns, lengths, active = np.zeros(E), np.zeros(E, int), np.ones(E, bool)
    reached, success_seen = np.full(E, -1), False
    while active.any():
        live = np.flatnonzero(active)
        send(
            to_w,
            dict(
                type="act",
                ids=live.tolist(),
                first=first[live].tolist(),
                rewards=rew[live].tolist(),
            ),
            obs[live],
        )
        h, acts = recv(from_w)
        if h["type"] != "actions" or acts.shape[0] != len(live):
            raise RuntimeError(f"worker answered {h} to an act message for {len(live)} episodes")
        for j, i in enumerate(live):
            o, r, term, trunc, info = envs[i].step(acts[j])
            obs[i], rew[i] = np.asarray(o, np.float32), float(r)
            returns[i] += r
            lengths[i] += 1
            active[i] = not (term or trunc)
            if "success" in info:
                success_seen = True
                if info["success"] and reached[i] < 0:
                    reached[i] = lengths[i]
        first[live] = False
    send(to_w, dict(type="end_eval"))
    for env in envs:
        env.close()

    def se(x):
        return float(x.std(ddof=1) / math.sqrt(E)) if E > 1 else 0.0

    out = dict(
        return_mean=float(returns.mean()), return_se=se(returns), length=float(lengths.mean())
    )
    if success_seen:
        out.update(
            success_rate=float((reached >= 0).mean()),
            steps_to_goal=float(reached[reached >= 0].mean()) if (reached >= 0).any() else "",
        )
    norm = 100 * (returns - source.ref_min) / (source.ref_max - source.ref_min)
    out.update(score=float(norm.mean()), score_se=se(norm))
    return out


def make_row(
    source, algo, seed, step, steps, episodes, res, hello, target, target_why, train_s, eval_s
) -> dict:
    cfg = hello["config"]
    notes = (
        f"{settings(algo)} (d3rlpy {hello['d3rlpy']}, torch {hello['torch']}, cpu, 1 thread); "
        f"MDPDataset(observations, actions, rewards, terminals, timeouts): {hello['n_episodes']} episodes, "
        f"{hello['rows_in_episodes']}/{hello['n_rows']} rows (a trailing unfinished episode is dropped); "
        f"eval: {episodes} greedy episodes, env seeds 10000+1000*{seed}+i"
    )
    if is_dt(algo):
        scaled = (
            "times 0.001 by its reward scaler"
            if cfg.get("reward_scaler", {}).get("type") == "multiply"
            else "no reward scaler"
        )
        notes += (
            f"; DT target return {target:g} ({target_why}; raw reward units, {scaled}) via "
            f"as_stateful_wrapper, identity action sampler; dataset best return {hello['best_return']:g}"
        )
    return {
        "grid": "peers",
        "run": run_name(source.name, algo, seed),
        "label": label(algo),
        "method": label(algo),
        "env": source.name,
        "seed": seed,
        "step": step,
        "score": res["score"],
        "score_se": res["score_se"],
        "return": res["return_mean"],
        "success_rate": res.get("success_rate", ""),
        "length": res["length"],
        "steps_to_goal": res.get("steps_to_goal", ""),
        "alpha": cfg.get("alpha", "") if ALGOS[algo] == "TD3PlusBCConfig" else "",
        "mixer": "attention" if is_dt(algo) else "",
        "K": cfg.get("context_size", "") if is_dt(algo) else "",
        "batch_size": cfg.get("batch_size", ""),
        "steps": steps,
        "data": source.describe(),
        "origin": source.origin,
        "build": source.build,
        "episodes": episodes,
        "target_return": target if is_dt(algo) else "",
        "train_s": round(train_s, 1),
        "eval_s": round(eval_s, 1),
        "library": LIBRARY,
        "notes": notes,
    }


def canonical_env(env: str) -> str:
    """The dataset's canonical name (data.canonical), or a ValueError that names the known ones."""
    if REPO not in sys.path:
        sys.path.insert(0, REPO)
    import data

    try:
        return data.canonical(env)
    except ValueError as e:
        raise ValueError(f"--env: {e}") from None


def resolve_source(env: str):
    canonical_env(env)
    import data

    src = data.resolve(env)
    if src.env_id is None or src.ref_min is None or src.ref_max is None:
        raise ValueError(f"--env {env}: {src.describe()}: needs an eval env and reference scores")
    return src


def run_key(name: str, src, steps: int) -> dict:
    """What a checkpoint must hold to be this run's: a checkpoint resumes only the run of this
    name and length, trained on this file and build of the data by this library."""
    return dict(run=name, data=src.path, build=src.build, library=LIBRARY, steps=steps)


def must_train_again(
    csv_path: str, name: str, steps: int, every: int, episodes: int, ckpt: str, key: dict
) -> bool:
    """Whether the run has evaluations in the CSV and yet would train from step 0 to make the rest
    (its checkpoint is missing, of another run, or past a missing evaluation)."""
    have = done_steps(csv_path, name, steps, episodes, key["build"])
    needed = [s for s in eval_steps(steps, every) if s not in have]
    return bool(have) and bool(needed) and start_step(checkpoint_step(ckpt, key), needed) == 0


def run_one(
    env: str,
    algo: str,
    seed: int,
    steps: int,
    every: int,
    episodes: int = EPISODES,
    csv_path: str = CSV_PATH,
    venv: str = VENV,
    log_dir: str = LOG_DIR,
    dt_target=None,
    again: str = "",
    side_file: bool = True,
) -> None:
    """One run: train, evaluate at each step of eval_steps that the CSV lacks, write the rows. With
    `again` (a scratch CSV's path): a run that must train from step 0 over rows the CSV already has
    (must_train_again), or whose scratch CSV exists from such a training cut short, or a finished
    run whose checkpoint is not at its last step (for `final`), writes every evaluation to `again`
    instead and is then set against the CSV by repeat_rows; that training keeps no side file
    (side_file=False), so its rows reach the CSV through repeat_rows alone."""
    check_args(algo, seed, steps, every, episodes, dt_target)
    target, why = dt_target_for(env, dt_target)
    if is_dt(algo) and target is None and dt_target != "best":
        raise ValueError(
            f"--algo {algo} on {env}: no target return in QT's table for it; give --dt-target"
        )
    src = resolve_source(env)
    name = run_name(src.name, algo, seed)
    ckpt = os.path.join(log_dir, f"{name}.ckpt.pt")
    side = os.path.join(log_dir, "rows.csv")  # every row this machine made, beside the checkpoints
    key = run_key(name, src, steps)
    planned = eval_steps(steps, every)
    check_no_other_length(ckpt, key)
    if again:
        restore_rows(csv_path, side, name)
        if set(planned) <= done_steps(csv_path, name, steps, episodes, src.build):
            # finished, but its last checkpoint went with a machine: trained again only so that
            # `final` has that checkpoint, and its rows are set against the CSV's all the same
            retrain = checkpoint_step(ckpt, key) != steps
        else:
            retrain = os.path.exists(again) or must_train_again(
                csv_path, name, steps, every, episodes, ckpt, key
            )
        if retrain:
            print(
                f"peers: {name}: training again from step 0, over rows that {csv_path} holds; every evaluation "
                f"goes to {again}, then `repeat` sets them against those rows",
                flush=True,
            )
            run_one(
                env,
                algo,
                seed,
                steps,
                every,
                episodes,
                again,
                venv,
                log_dir,
                dt_target,
                side_file=False,
            )
            repeat_rows(again, csv_path)
            return
    # one process trains a run at a time: a second given the same run (a driver and a hand-started
    # copy, say) waits here, then reads the CSV the first has filled and has nothing left to do
    with locked(ckpt, waiting=f"peers: {name} is running in another process; waiting for it"):
        back = restore_rows(csv_path, side, name) if side_file else []
        if back:
            print(f"peers: {name}: steps {back} put back into {csv_path} from {side}", flush=True)
        have = done_steps(csv_path, name, steps, episodes, src.build)
        needed = [s for s in planned if s not in have]
        if not needed:
            print(
                f"peers: {name}: all {len(planned)} evaluations are in {csv_path}; nothing to do",
                flush=True,
            )
            return
        py = ensure_venv(venv)
        os.makedirs(log_dir, exist_ok=True)
        log_path = os.path.join(log_dir, f"{name}.log")
        saved = checkpoint_step(ckpt, key)
        start = start_step(saved, needed)
        spec = dict(
            run=name,
            algo=algo,
            config_class=ALGOS[algo],
            seed=seed,
            data=src.path,
            eval_steps=needed,
            checkpoint=ckpt,
            key=key,
            start=start,
            checkpoint_s=CHECKPOINT_S,
            changes=CHANGES.get(algo, {}),
        )
        t0 = time.time()
        print(
            f"peers: {name}: training {steps} steps ({settings(algo)})"
            + (
                f" from its checkpoint at step {start}"
                if start
                else f" from the start (its checkpoint at step {saved} is past a missing evaluation)"
                if saved
                else ""
            )
            + f", evaluating at {needed}"
            + (f" (already in the CSV: {sorted(have)})" if have else "")
            + f"; worker log {log_path}",
            flush=True,
        )

        def on_eval(h, hello, target, to_w, from_w):
            t = time.time()
            res = evaluate(to_w, from_w, src, [eval_seed(seed, i) for i in range(episodes)])
            eval_s = time.time() - t
            row = make_row(
                src,
                algo,
                seed,
                h["step"],
                steps,
                episodes,
                res,
                hello,
                target,
                why,
                h["train_s"],
                eval_s,
            )
            add_rows(csv_path, [row])
            if side_file:
                add_rows(side, [row])
            return res, eval_s

        drive(name, spec, py, log_path, algo, dt_target, target, why, on_eval, t0)


def drive(name, spec, py, log_path, algo, dt_target, target, why, on_eval, t0) -> None:
    """Spawn the worker for `spec` under the venv's python `py`, give it DT's target, and call
    on_eval(header, hello, target, to_w, from_w) at each evaluation it stops at, with the pipe's two
    ends; on_eval returns (the evaluation's metrics, its seconds)."""
    from multiprocessing.connection import Connection

    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    with open(log_path, "a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {name}: {json.dumps(spec)}\n")
        log.flush()
        environ = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            [
                py,
                os.path.abspath(__file__),
                "worker",
                "--fd-in",
                str(r1),
                "--fd-out",
                str(w2),
                "--spec",
                json.dumps(spec),
            ],
            pass_fds=(r1, w2),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=environ,
            cwd=os.path.dirname(log_path),
        )
    os.close(r1)
    os.close(w2)
    to_w, from_w = Connection(w1, readable=False), Connection(r2, writable=False)
    finished = False
    try:
        hello, _ = recv(from_w)
        if is_dt(algo) and dt_target == "best":
            target = hello["best_return"]
        with open(log_path, "a") as log:
            log.write(
                f"peers: {name}: dataset {hello['n_episodes']} episodes, best return {hello['best_return']:g}; "
                f"config {json.dumps(hello['config'])}; DT target {target} ({why})\n"
            )
        send(to_w, dict(type="go", target_return=target))
        while True:
            h, _ = recv(from_w)
            if h["type"] == "done":
                break
            if h["type"] != "eval":
                raise RuntimeError(f"worker sent {h['type']!r}")
            res, eval_s = on_eval(h, hello, target, to_w, from_w)
            msg = (
                f"peers: {name} step {h['step']}: score {res['score']:.1f} ± {res['score_se']:.1f}, return "
                f"{res['return_mean']:.1f}, length {res['length']:.0f}"
                + (f", success {res['success_rate']:.2f}" if "success_rate" in res else "")
                + f" (train {h['train_s']:.0f}s, eval {eval_s:.0f}s, wall {time.time() - t0:.0f}s)"
            )
            print(msg, flush=True)
            with open(log_path, "a") as log:
                log.write(msg + "\n")
        finished = True
    except (EOFError, BrokenPipeError) as e:
        proc.wait()
        tail = open(log_path).read()[-3000:]
        raise RuntimeError(
            f"{name}: the worker stopped ({type(e).__name__}, exit {proc.returncode}); "
            f"its log {log_path} ends:\n{tail}"
        ) from None
    finally:
        to_w.close()
        from_w.close()
        if proc.poll() is None and not finished:
            proc.kill()  # this side failed: the worker would wait on the pipe for ever
            proc.wait()
    rc = proc.wait()
    if rc != 0:
        raise RuntimeError(f"{name}: worker exit {rc}; see {log_path}")
    msg = f"peers: {name}: done in {time.time() - t0:.0f}s wall"
    print(msg, flush=True)
    with open(log_path, "a") as log:
        log.write(msg + "\n")


# what an evaluation measured: equal to the last digit when a run trained again repeats it
MEASURED = ["score", "score_se", "return", "success_rate", "length", "steps_to_goal"]


def repeat_rows(scratch: str, csv_path: str = CSV_PATH, replace: bool = False) -> list[int]:
    """Rows of a run trained again from step 0 (its checkpoint lost with a machine) into `scratch`,
    set against the run's rows in `csv_path`: every step both have must agree in MEASURED to the
    last digit (same total steps and episodes); then the steps only `scratch` has are added to
    `csv_path`, their notes saying so, and the steps added are returned. A disagreement is refused
    with the steps that differ, and nothing is written; replace=True then puts the new run's rows in
    place of all of the old run's, so that every row of a run comes from one training."""
    new = read_rows(scratch)
    runs = {training(r) for r in new}
    if len(runs) != 1:
        names = ", ".join(
            sorted(f"{n} ({s} steps, {e} episodes, build {b or '?'})" for n, b, s, e in runs)
        )
        raise ValueError(
            f"{scratch}: holds rows of {len(runs)} runs ({names or 'none'}); "
            "give the scratch CSV of one run"
        )
    length = runs.pop()
    run = length[0]
    with locked(csv_path):
        rows = read_rows(csv_path)
        # the same run at another length or on another build is another training: its rows are
        # neither compared nor replaced
        old = {int(r["step"]): r for r in rows if same_training(r, length)}
        diff, same = [], []
        for r in new:
            o = old.get(int(r["step"]))
            if o is None:
                continue
            keys = [
                k
                for k in ("steps", "episodes") + tuple(MEASURED)
                if str(o.get(k, "")) != str(r.get(k, ""))
            ]
            (diff if keys else same).append((int(r["step"]), keys))
        if diff and not replace:
            raise ValueError(
                f"{run}: the run trained again differs from {csv_path} at "
                + "; ".join(f"step {s} ({', '.join(k)})" for s, k in sorted(diff))
                + ". It is another training: --replace puts its rows in place of all of the old "
                "run's; nothing was written"
            )
        if diff:
            kept = [r for r in rows if not same_training(r, length)]
            note = "; trained again from step 0: these rows replace the earlier training's, which differed"
            write_rows_atomic(
                csv_path, merge_rows(kept, [dict(r, notes=r.get("notes", "") + note) for r in new])
            )
            return sorted(int(r["step"]) for r in new)
        added = [r for r in new if int(r["step"]) not in old]
        note = "; trained again from step 0 (its checkpoint was lost)" + (
            f"; its evaluations at steps {', '.join(str(s) for s, _ in sorted(same))} repeated the earlier "
            "training's to the last digit"
            if same
            else ""
        )
        if added:
            write_rows_atomic(
                csv_path,
                merge_rows(rows, [dict(r, notes=r.get("notes", "") + note) for r in added]),
            )
    print(
        f"peers: {run}: {len(same)} evaluations agree to the last digit with {csv_path} "
        f"(steps {', '.join(str(s) for s, _ in sorted(same)) or 'none'}); "
        + (
            f"added steps {', '.join(str(int(r['step'])) for r in added)}"
            if added
            else "nothing to add"
        ),
        flush=True,
    )
    return sorted(int(r["step"]) for r in added)


def final_key(row: dict):
    """A final row's evaluation: its run, the build it trained on, its step and its episodes."""
    return row["run"], row.get("build") or "", int(row["step"]), int(row["episodes"])


def final_one(
    env: str,
    algo: str,
    seed: int,
    steps: int,
    episodes: int = FINAL_EPISODES,
    csv_path: str = CSV_PATH,
    final_csv: str = FINAL_CSV,
    venv: str = VENV,
    log_dir: str = LOG_DIR,
) -> None:
    """A finished run's last checkpoint evaluated again on `episodes` episodes from `final`'s start
    states (final_resets), into `final_csv`, as experiments.py's `final` scores the grids' runs. DT
    acts on the target its run was evaluated with (the CSV's target_return). A run already in
    `final_csv` at that step and episode count from those start states is skipped (a row from other
    start states, made by an earlier rule, is evaluated again and replaced); one without its last
    evaluation in `csv_path`, or whose checkpoint is not at its last step, is refused before
    anything is built."""
    check_args(algo, seed, steps, 1, episodes, None)
    name = run_name(canonical_env(env), algo, seed)
    resets = final_resets(seed, episodes)
    src = resolve_source(env)
    # the run's final rows on this build, or from before builds were recorded
    there = [
        r
        for r in read_rows(final_csv)
        if r["run"] == name
        and int(r["step"]) == steps
        and int(r["episodes"]) == episodes
        and same_data(r, src.build)
    ]
    if any(int(r["eval_seed"]) == resets[0] for r in there):
        print(
            f"peers: {name}: {episodes} final episodes are in {final_csv}; nothing to do",
            flush=True,
        )
        return
    if there:
        print(
            f"peers: {name}: its row in {final_csv} started from env seed "
            f"{there[0]['eval_seed']} (an earlier rule), not {resets[0]}: evaluating it again",
            flush=True,
        )
    last = [
        r
        for r in read_rows(csv_path)
        if r["run"] == name
        and str(r.get("steps")) == str(steps)
        and int(r["step"]) == steps
        and r.get("score", "") != ""
    ]
    if not last:
        raise ValueError(
            f"final: {csv_path} has no evaluation of {name} at its last step {steps}: finish the run "
            f"first (peers.py run --env {env} --algo {algo} --seed {seed} --steps {steps})"
        )
    ours = [r for r in last if same_data(r, src.build)]
    if not ours:
        builds = ", ".join(sorted({r["build"] for r in last}))
        raise ValueError(
            f"final: {name} was trained on build {builds} of {src.name}, and {src.path} is now "
            f"build {src.build}: put that build's file back to evaluate its checkpoint"
        )
    target = float(ours[0]["target_return"]) if is_dt(algo) else None
    ckpt = os.path.join(log_dir, f"{name}.ckpt.pt")
    with locked(ckpt, waiting=f"peers: {name} is running in another process; waiting for it"):
        # the checkpoint trained on this build (its key says so), so its final row names it
        key = run_key(name, src, steps)
        saved = checkpoint_step(ckpt, key)
        if saved != steps:
            raise ValueError(
                f"final: {ckpt} "
                + (f"is at step {saved}" if saved else "is missing or of another run")
                + f", not at {name}'s last step {steps}: the run finished on another machine, or "
                f"was trained again; `run --again SCRATCH.csv` trains it again from step 0 to make it"
            )
        py = ensure_venv(venv)
        log_path = os.path.join(log_dir, f"{name}.log")
        spec = dict(
            run=name,
            algo=algo,
            config_class=ALGOS[algo],
            seed=seed,
            data=src.path,
            eval_steps=[steps],
            checkpoint=ckpt,
            key=key,
            start=steps,
            checkpoint_s=CHECKPOINT_S,
            eval_only=True,
            changes=CHANGES.get(algo, {}),
        )
        print(
            f"peers: {name}: its checkpoint at step {steps}, {episodes} episodes from env seeds "
            f"{resets[0]} + i; worker log {log_path}",
            flush=True,
        )

        def on_eval(h, hello, target, to_w, from_w):
            t = time.time()
            res = evaluate(to_w, from_w, src, resets)
            row = {
                "grid": "peers",
                "run": name,
                "label": label(algo),
                "method": label(algo),
                "env": src.name,
                "seed": seed,
                "step": h["step"],
                "episodes": episodes,
                "eval_seed": resets[0],
                "score": res["score"],
                "score_se": res["score_se"],
                "return": res["return_mean"],
                "length": res["length"],
                "success_rate": res.get("success_rate", ""),
                "steps_to_goal": res.get("steps_to_goal", ""),
                "origin": src.origin,
                "build": src.build,
                "target_return": target if is_dt(algo) else "",
                "library": LIBRARY,
                "notes": f"{settings(algo)}, the run's checkpoint at its last step; {episodes} greedy "
                f"episodes, env seeds {resets[0]}+i",
            }
            # in place of the run's rows of an earlier start-state rule (`there`)
            earlier = [final_key(r) for r in there]
            add_rows(final_csv, [row], FINAL_FIELDS, final_key, replaces=earlier)
            return res, time.time() - t

        drive(
            name,
            spec,
            py,
            log_path,
            algo,
            None,
            target,
            "the run's own target",
            on_eval,
            time.time(),
        )


def resume_check(
    env: str, algo: str, steps: int, every: int, kill_at: int, venv: str = VENV
) -> float:
    """Train one run straight through, and the same run killed (SIGKILL, no warning) once its
    checkpoint reaches `kill_at`, then continued; return the largest difference between the two
    final checkpoints' tensors (d3rlpy's modules and optimizer states). 0 means exact."""
    import signal

    import torch

    work = tempfile.mkdtemp(prefix="qdc-peers-resume-")

    def cli(tag):
        return [
            "run",
            "--env",
            env,
            "--algo",
            algo,
            "--seed",
            "0",
            "--steps",
            str(steps),
            "--eval-every",
            str(every),
            "--episodes",
            "2",
            "--csv",
            os.path.join(work, f"{tag}.csv"),
            "--venv",
            venv,
            "--log-dir",
            os.path.join(work, tag),
        ]

    main(cli("straight"))
    name = run_name(resolve_source(env).name, algo, 0)
    ckpt = os.path.join(work, "killed", f"{name}.ckpt.pt")
    p = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__)] + cli("killed"),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
    )
    while not (os.path.exists(ckpt) and torch.load(ckpt, weights_only=False)["step"] >= kill_at):
        if p.poll() is not None:
            raise RuntimeError(
                f"the run to be killed ended first (exit {p.returncode}): lower --kill-at"
            )
        time.sleep(1)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    main(cli("killed"))

    def tensors(path):
        out, todo = (
            {},
            [
                (
                    "",
                    torch.load(
                        io.BytesIO(torch.load(path, weights_only=False)["modules"]),
                        weights_only=False,
                    ),
                )
            ],
        )
        while todo:
            pre, d = todo.pop()
            for key, val in d.items():
                if isinstance(val, dict):
                    todo.append((f"{pre}{key}.", val))
                elif torch.is_tensor(val):
                    out[f"{pre}{key}"] = val.double()
        return out

    ta, tb = tensors(os.path.join(work, "straight", f"{name}.ckpt.pt")), tensors(ckpt)
    assert ta.keys() == tb.keys(), "the two checkpoints hold different modules"
    diff = max(float((ta[key] - tb[key]).abs().max()) for key in ta)
    print(
        f"peers: {name}, {steps} steps, killed at {kill_at} and continued: {len(ta)} tensors, "
        f"largest difference from the run straight through {diff:g} ({work})",
        flush=True,
    )
    return diff


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--csv", default=CSV_PATH, help="rows go here (default results/peers.csv)")
    common.add_argument("--venv", default=VENV, help="the d3rlpy venv (made on first use)")
    common.add_argument("--log-dir", default=LOG_DIR, help="worker logs, one per run")
    common.add_argument(
        "--episodes", type=int, default=EPISODES, help="episodes per evaluation (default 10)"
    )
    r = sub.add_parser("run", parents=[common], help="one run")
    r.add_argument(
        "--env", required=True, help="dataset name, e.g. maze2d-medium, hopper-medium-replay"
    )
    r.add_argument("--algo", required=True, choices=sorted(ALGOS))
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--steps", type=int, default=20000)
    r.add_argument("--eval-every", type=int, default=4000)
    r.add_argument(
        "--dt-target",
        default=None,
        help="DT's target return: a number or 'best' (default: QT's table)",
    )
    r.add_argument(
        "--again",
        default="",
        metavar="SCRATCH.csv",
        help="if the run must train from step 0 over rows the CSV has, evaluate every step into this "
        "file, then add its new steps only if the rest agree (repeat)",
    )
    a = sub.add_parser("run-all", parents=[common], help="the planned set, one run at a time")
    a.add_argument(
        "--dry-run", action="store_true", help="list the runs and what the CSV already has"
    )
    a.add_argument(
        "--algos",
        default=",".join(ALGOS),
        help="only these algos of the plan, comma separated "
        "(default: all; on 2 busy CPU cores DT's defaults cost seconds a step)",
    )
    c = sub.add_parser(
        "resume-check", help="a run killed and continued against the same run straight through"
    )
    c.add_argument("--env", default="maze2d-medium")
    c.add_argument("--algo", default="td3bc", choices=sorted(ALGOS))
    c.add_argument("--steps", type=int, default=300)
    c.add_argument("--eval-every", type=int, default=100)
    c.add_argument(
        "--kill-at", type=int, default=200, help="kill once the checkpoint reaches this step"
    )
    c.add_argument("--venv", default=VENV, help="the d3rlpy venv (made on first use)")
    f = sub.add_parser(
        "final", help="a finished run's last checkpoint on final's 50 fresh start states"
    )
    f.add_argument("--env", required=True)
    f.add_argument("--algo", required=True, choices=sorted(ALGOS))
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--steps", type=int, default=20000, help="the run's length")
    f.add_argument("--episodes", type=int, default=FINAL_EPISODES, help="episodes (default 50)")
    f.add_argument("--csv", default=CSV_PATH, help="the runs' rows (default results/peers.csv)")
    f.add_argument(
        "--final-csv", default=FINAL_CSV, help="rows go here (default results/peers-final.csv)"
    )
    f.add_argument("--venv", default=VENV, help="the d3rlpy venv (made on first use)")
    f.add_argument("--log-dir", default=LOG_DIR, help="the runs' checkpoints and worker logs")
    e = sub.add_parser(
        "repeat", help="a run trained again from step 0 into a scratch CSV, set against its rows"
    )
    e.add_argument(
        "--from", dest="scratch", required=True, help="the scratch CSV the run trained again wrote"
    )
    e.add_argument("--csv", default=CSV_PATH, help="the run's rows (default results/peers.csv)")
    e.add_argument(
        "--replace",
        action="store_true",
        help="where they differ, the new rows replace all of the old",
    )
    w = sub.add_parser("worker", help=argparse.SUPPRESS)
    w.add_argument("--fd-in", type=int, required=True)
    w.add_argument("--fd-out", type=int, required=True)
    w.add_argument("--spec", required=True)
    args = p.parse_args(argv)
    if args.cmd == "worker":
        worker(json.loads(args.spec), args.fd_in, args.fd_out)
        return 0
    try:
        if args.cmd == "resume-check":
            check_args(args.algo, 0, args.steps, args.eval_every, 2, None)
            if not 0 < args.kill_at < args.steps:
                raise ValueError(
                    f"--kill-at {args.kill_at}: must be between 0 and --steps {args.steps}"
                )
            return (
                0
                if resume_check(
                    args.env, args.algo, args.steps, args.eval_every, args.kill_at, args.venv
                )
                == 0
                else 1
            )
        if args.cmd == "repeat":
            repeat_rows(args.scratch, args.csv, args.replace)
            return 0
        if args.cmd == "final":
            final_one(
                args.env,
                args.algo,
                args.seed,
                args.steps,
                args.episodes,
                args.csv,
                args.final_csv,
                args.venv,
                args.log_dir,
            )
            return 0
        if args.cmd == "run":
            check_args(
                args.algo, args.seed, args.steps, args.eval_every, args.episodes, args.dt_target
            )
            run_one(
                args.env,
                args.algo,
                args.seed,
                args.steps,
                args.eval_every,
                args.episodes,
                args.csv,
                args.venv,
                args.log_dir,
                args.dt_target,
                args.again,
            )
        else:
            if args.episodes < 1:
                raise ValueError(f"--episodes {args.episodes}: must be >= 1")
            algos = [x for x in args.algos.split(",") if x]
            bad = [x for x in algos if x not in ALGOS]
            if bad or not algos:
                raise ValueError(f"--algos {args.algos!r}: use some of {', '.join(ALGOS)}")
            for env, algo, seed, steps, every in PLAN:
                if algo not in algos:
                    continue
                name = run_name(env, algo, seed)
                # any build: run_one counts again on the build it finds
                have = done_steps(args.csv, name, steps, args.episodes, None)
                todo = [s for s in eval_steps(steps, every) if s not in have]
                if args.dry_run:
                    print(
                        f"{name}: {steps} steps, eval every {every}: "
                        + (f"to evaluate {todo}" if todo else "done")
                    )
                    continue
                run_one(
                    env, algo, seed, steps, every, args.episodes, args.csv, args.venv, args.log_dir
                )
    except ValueError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
