"""Dataset registry: which D4RL datasets QDC is run on, and where their data comes from.

`import data` is light: it imports no torch, no gymnasium, no h5py and builds
no environment. Everything heavy is imported inside the function that needs it.

    src = data.resolve("hopper-medium-v2")   # -> Source
    print(src.describe())                    # one line for the log
    env = src.make_env()                     # eval env matching the data's conventions

`resolve` prefers, in this order:
  1. a real D4RL file in `data_dir` (official file name, e.g. hopper_medium-v2.hdf5,
     maze2d-umaze-sparse-v1.hdf5, pen-human-v1.hdf5; also `<d4rl id>.hdf5`, or the
     same file in $D4RL_DATASET_DIR, D4RL's own download folder, default ~/.d4rl/datasets);
  2. with download=True, that file fetched from D4RL's site (data/sources.py);
  3. a local Minari dataset under $MINARI_DATASETS_PATH (default ~/.minari/datasets),
     converted once to a D4RL-layout cache file data_dir/cache/<minari id>.hdf5
     (again whenever main_data.hdf5 / metadata.json differ in path, size or mtime);
  4. data_dir/<name>-rebuilt.hdf5, built by the project's recipe when missing
     (data/locomotion.py, data/maze2d.py);
  5. Adroit (human demonstrations, not rebuildable): FileNotFoundError saying how to get it.

A file the user names by path bypasses all this: `resolve(path)` / `from_path(path)`.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import math
import os
import re
from dataclasses import dataclass
from typing import NamedTuple

DATA_DIR = os.path.dirname(os.path.abspath(__file__))

# D4RL's dataset site (d4rl/infos.py, DATASET_URLS). Every URL used below is
# D4RL_BASE_URL + folder + "/" + file; the file names are D4RL's own.
D4RL_BASE_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/"

# Keys a D4RL-layout file must have. `timeouts` is checked when present but not
# required: D4RL's own loader (OfflineEnv.get_dataset) does not require it and
# old v0 files lack it; a reader should then take it as all False.
REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
OPTIONAL_ROW_KEYS = ("timeouts", "next_observations")

FAMILIES = ("locomotion", "maze2d", "adroit")


class DatasetInfo(NamedTuple):
    name: str  # canonical name, no version: "hopper-medium-replay"
    family: str  # "locomotion" | "maze2d" | "adroit"
    env_id: str  # gymnasium id of the eval env (PointMaze: the built env fixes the goal)
    horizon: int  # D4RL's max_episode_steps for evaluation
    d4rl_id: str  # D4RL's dataset / env id, with version
    d4rl_file: str  # D4RL's file name (basename of the URL; what d4rl itself saves)
    d4rl_url: str
    ref_min: float  # D4RL REF_MIN_SCORE (d4rl/infos.py)
    ref_max: float  # D4RL REF_MAX_SCORE
    minari_id: str | None  # Minari dataset id, or None where Minari has none
    rebuildable: bool  # can the project rebuild it offline by a recipe?


# ---------------------------------------------------------------------------
# The table. Sources of the facts:
# - URLs, file names, REF_MIN/REF_MAX: Farama-Foundation/D4RL d4rl/infos.py
#   (DATASET_URLS, REF_MIN_SCORE, REF_MAX_SCORE, and its loops that add the
#   gym_mujoco_v2 and hand_dapg_v1 entries); maze2d entries cross-checked with
#   d4rl/pointmaze/__init__.py, Adroit with d4rl/hand_manipulation_suite/__init__.py.
# - horizons: max_episode_steps in those registrations (gym locomotion: 1000).
# - Minari ids: the farama-minari dataset listings (D4RL/pointmaze/*-v2,
#   D4RL/<task>/<human|cloned>-v2, mujoco/<env>/<medium|expert>-v0). Minari's
#   mujoco datasets are NOT D4RL's data (made on the v5 envs with other policies)
#   and have no medium-replay or medium-expert.
# Columns: name, env_id, horizon, d4rl_id, folder/file, ref_min, ref_max, minari_id
# ---------------------------------------------------------------------------
_HOPPER = (-20.272305, 3234.3)
_HALFCHEETAH = (-280.178953, 12135.0)
_WALKER2D = (1.629008, 4592.3)
_PEN = (96.262799, 3076.8331017826877)
_HAMMER = (-274.856578, 12794.134825156867)
_DOOR = (-56.512833, 2880.5693087298737)

_ROWS = {
    "locomotion": [
        (
            "halfcheetah-medium",
            "HalfCheetah-v5",
            1000,
            "halfcheetah-medium-v2",
            "gym_mujoco_v2/halfcheetah_medium-v2.hdf5",
            *_HALFCHEETAH,
            "mujoco/halfcheetah/medium-v0",
        ),
        (
            "halfcheetah-medium-replay",
            "HalfCheetah-v5",
            1000,
            "halfcheetah-medium-replay-v2",
            "gym_mujoco_v2/halfcheetah_medium_replay-v2.hdf5",
            *_HALFCHEETAH,
            None,
        ),
        (
            "halfcheetah-medium-expert",
            "HalfCheetah-v5",
            1000,
            "halfcheetah-medium-expert-v2",
            "gym_mujoco_v2/halfcheetah_medium_expert-v2.hdf5",
            *_HALFCHEETAH,
            None,
        ),
        (
            "halfcheetah-expert",
            "HalfCheetah-v5",
            1000,
            "halfcheetah-expert-v2",
            "gym_mujoco_v2/halfcheetah_expert-v2.hdf5",
            *_HALFCHEETAH,
            "mujoco/halfcheetah/expert-v0",
        ),
        (
            "hopper-medium",
            "Hopper-v5",
            1000,
            "hopper-medium-v2",
            "gym_mujoco_v2/hopper_medium-v2.hdf5",
            *_HOPPER,
            "mujoco/hopper/medium-v0",
        ),
        (
            "hopper-medium-replay",
            "Hopper-v5",
            1000,
            "hopper-medium-replay-v2",
            "gym_mujoco_v2/hopper_medium_replay-v2.hdf5",
            *_HOPPER,
            None,
        ),
        (
            "hopper-medium-expert",
            "Hopper-v5",
            1000,
            "hopper-medium-expert-v2",
            "gym_mujoco_v2/hopper_medium_expert-v2.hdf5",
            *_HOPPER,
            None,
        ),
        (
            "hopper-expert",
            "Hopper-v5",
            1000,
            "hopper-expert-v2",
            "gym_mujoco_v2/hopper_expert-v2.hdf5",
            *_HOPPER,
            "mujoco/hopper/expert-v0",
        ),
        (
            "walker2d-medium",
            "Walker2d-v5",
            1000,
            "walker2d-medium-v2",
            "gym_mujoco_v2/walker2d_medium-v2.hdf5",
            *_WALKER2D,
            "mujoco/walker2d/medium-v0",
        ),
        (
            "walker2d-medium-replay",
            "Walker2d-v5",
            1000,
            "walker2d-medium-replay-v2",
            "gym_mujoco_v2/walker2d_medium_replay-v2.hdf5",
            *_WALKER2D,
            None,
        ),
        (
            "walker2d-medium-expert",
            "Walker2d-v5",
            1000,
            "walker2d-medium-expert-v2",
            "gym_mujoco_v2/walker2d_medium_expert-v2.hdf5",
            *_WALKER2D,
            None,
        ),
        (
            "walker2d-expert",
            "Walker2d-v5",
            1000,
            "walker2d-expert-v2",
            "gym_mujoco_v2/walker2d_expert-v2.hdf5",
            *_WALKER2D,
            "mujoco/walker2d/expert-v0",
        ),
    ],
    "maze2d": [
        # open exists only as v0 in D4RL, whose files carry no "-v0" in their names.
        (
            "maze2d-open",
            "PointMaze_Open-v3",
            150,
            "maze2d-open-v0",
            "maze2d/maze2d-open-sparse.hdf5",
            0.01,
            20.66,
            "D4RL/pointmaze/open-v2",
        ),
        (
            "maze2d-open-dense",
            "PointMaze_OpenDense-v3",
            150,
            "maze2d-open-dense-v0",
            "maze2d/maze2d-open-dense.hdf5",
            11.17817,
            27.166538620695782,
            "D4RL/pointmaze/open-dense-v2",
        ),
        (
            "maze2d-umaze",
            "PointMaze_UMaze-v3",
            300,
            "maze2d-umaze-v1",
            "maze2d/maze2d-umaze-sparse-v1.hdf5",
            23.85,
            161.86,
            "D4RL/pointmaze/umaze-v2",
        ),
        (
            "maze2d-umaze-dense",
            "PointMaze_UMazeDense-v3",
            300,
            "maze2d-umaze-dense-v1",
            "maze2d/maze2d-umaze-dense-v1.hdf5",
            68.537689,
            193.66285642381482,
            "D4RL/pointmaze/umaze-dense-v2",
        ),
        (
            "maze2d-medium",
            "PointMaze_Medium-v3",
            600,
            "maze2d-medium-v1",
            "maze2d/maze2d-medium-sparse-v1.hdf5",
            13.13,
            277.39,
            "D4RL/pointmaze/medium-v2",
        ),
        (
            "maze2d-medium-dense",
            "PointMaze_MediumDense-v3",
            600,
            "maze2d-medium-dense-v1",
            "maze2d/maze2d-medium-dense-v1.hdf5",
            44.264742,
            297.4552547777125,
            "D4RL/pointmaze/medium-dense-v2",
        ),
        (
            "maze2d-large",
            "PointMaze_Large-v3",
            800,
            "maze2d-large-v1",
            "maze2d/maze2d-large-sparse-v1.hdf5",
            6.7,
            273.99,
            "D4RL/pointmaze/large-v2",
        ),
        (
            "maze2d-large-dense",
            "PointMaze_LargeDense-v3",
            800,
            "maze2d-large-dense-v1",
            "maze2d/maze2d-large-dense-v1.hdf5",
            30.569041,
            303.4857382709002,
            "D4RL/pointmaze/large-dense-v2",
        ),
    ],
    "adroit": [
        (
            "pen-human",
            "AdroitHandPen-v1",
            100,
            "pen-human-v1",
            "hand_dapg_v1/pen-human-v1.hdf5",
            *_PEN,
            "D4RL/pen/human-v2",
        ),
        (
            "pen-cloned",
            "AdroitHandPen-v1",
            100,
            "pen-cloned-v1",
            "hand_dapg_v1/pen-cloned-v1.hdf5",
            *_PEN,
            "D4RL/pen/cloned-v2",
        ),
        (
            "hammer-human",
            "AdroitHandHammer-v1",
            200,
            "hammer-human-v1",
            "hand_dapg_v1/hammer-human-v1.hdf5",
            *_HAMMER,
            "D4RL/hammer/human-v2",
        ),
        (
            "hammer-cloned",
            "AdroitHandHammer-v1",
            200,
            "hammer-cloned-v1",
            "hand_dapg_v1/hammer-cloned-v1.hdf5",
            *_HAMMER,
            "D4RL/hammer/cloned-v2",
        ),
        (
            "door-human",
            "AdroitHandDoor-v1",
            200,
            "door-human-v1",
            "hand_dapg_v1/door-human-v1.hdf5",
            *_DOOR,
            "D4RL/door/human-v2",
        ),
        (
            "door-cloned",
            "AdroitHandDoor-v1",
            200,
            "door-cloned-v1",
            "hand_dapg_v1/door-cloned-v1.hdf5",
            *_DOOR,
            "D4RL/door/cloned-v2",
        ),
    ],
}

TABLE: dict[str, DatasetInfo] = {}
for _family, _rows in _ROWS.items():
    for _name, _env, _h, _id, _rel, _lo, _hi, _minari in _rows:
        TABLE[_name] = DatasetInfo(
            name=_name,
            family=_family,
            env_id=_env,
            horizon=_h,
            d4rl_id=_id,
            d4rl_file=_rel.split("/")[-1],
            d4rl_url=D4RL_BASE_URL + _rel,
            ref_min=_lo,
            ref_max=_hi,
            minari_id=_minari,
            rebuildable=_family in ("locomotion", "maze2d"),
        )
del _family, _rows, _name, _env, _h, _id, _rel, _lo, _hi, _minari

NAMES: tuple[str, ...] = tuple(TABLE)
_BY_D4RL_FILE = {i.d4rl_file: i for i in TABLE.values()}


# ---------------------------------------------------------------------------
# names
# ---------------------------------------------------------------------------
def canonical(name: str) -> str:
    """Canonical dataset name: lower case, '-' separated, no version, no '.hdf5'.

    hopper-medium-v2, Hopper_Medium, walker2d_medium_replay, maze2d-umaze-v1,
    maze2d-umaze-sparse-v1 (D4RL's file name), pen-human-v1 all map to a NAMES
    entry. Unknown names raise ValueError naming the closest known ones.
    """
    s = str(name).strip().lower()
    for ext in (".hdf5", ".h5"):
        if s.endswith(ext):
            s = s[: -len(ext)]
    s = re.sub(r"[\s_]+", "-", s)
    s = re.sub(r"-v\d+$", "", s)
    s = s.replace("-sparse", "")  # D4RL's maze2d file names say "sparse"; the ids do not
    if s in TABLE:
        return s
    close = difflib.get_close_matches(s, NAMES, n=3, cutoff=0.5)
    raise ValueError(
        f"unknown dataset {name!r}. "
        + (f"Closest known names: {', '.join(close)}. " if close else "")
        + f"Known names: {', '.join(NAMES)} (a version suffix such as -v2 is optional). "
        "To train on any other D4RL-layout HDF5 file (keys observations, actions, "
        "rewards, terminals, timeouts), pass its path instead: --dataset PATH."
    )


def info(name: str) -> DatasetInfo:
    """The table row of a dataset name (any form canonical() accepts)."""
    return TABLE[canonical(name)]


def d4rl_download_dir() -> str:
    """D4RL's own download folder ($D4RL_DATASET_DIR, default ~/.d4rl/datasets)."""
    return os.environ.get("D4RL_DATASET_DIR") or os.path.expanduser("~/.d4rl/datasets")


def minari_root() -> str:
    """Minari's local dataset folder ($MINARI_DATASETS_PATH, default ~/.minari/datasets)."""
    return os.environ.get("MINARI_DATASETS_PATH") or os.path.expanduser("~/.minari/datasets")


# ---------------------------------------------------------------------------
# file checks
# ---------------------------------------------------------------------------
def _fix_hint(path: str) -> str:
    base = os.path.basename(path)
    if base.endswith("-rebuilt.hdf5"):
        return f"fix: delete {path}; it is rebuilt by the recipe on the next run"
    if os.path.basename(os.path.dirname(os.path.abspath(path))) == "cache":
        return f"fix: delete {path}; it is converted again from the Minari dataset on the next run"
    if base in _BY_D4RL_FILE:
        i = _BY_D4RL_FILE[base]
        return (
            f"fix: delete {path} and download it again (--download, or fetch {i.d4rl_url} "
            f"by hand)"
            + ("; or delete it and let the recipe rebuild the data" if i.rebuildable else "")
        )
    return (
        f"fix: replace {path} with a complete D4RL-layout HDF5 file (or re-download / rebuild it)"
    )


def validate_h5(path: str) -> dict:
    """Check that `path` is a D4RL-layout HDF5 file; return {"n", "obs_dim", "act_dim", "keys"}.

    Checks: the file is HDF5; observations, actions, rewards, terminals exist as
    datasets; those and timeouts / next_observations (when present) have the same
    number of rows; there is at least one row. Raises ValueError naming the file,
    the problem and the fix. (NaN / inf checks are the reader's job.)
    """
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{path}: no such file; check the path, or use --env NAME to have data/ "
            "rebuild or fetch a named dataset"
        )
    import h5py

    def bad(problem: str):
        return ValueError(f"{path}: {problem}; {_fix_hint(path)}")

    from data._io import open_h5

    with open_h5(path, bad) as f:
        if "observations" not in f and any(k.startswith("episode_") for k in f):
            raise ValueError(
                f"{path}: this is a Minari main_data.hdf5 (episode groups), not a D4RL-layout file; "
                "fix: place the Minari dataset under $MINARI_DATASETS_PATH so resolve() converts it, "
                "or convert it with data.sources.minari_to_d4rl(dataset_dir, out_path)"
            )
        for k in REQUIRED_KEYS:
            if k not in f:
                raise bad(
                    f"missing key '{k}' (a D4RL file needs {', '.join(REQUIRED_KEYS)}, timeouts)"
                )
            if not isinstance(f[k], h5py.Dataset):
                raise bad(f"'{k}' is a group, not an array")
        n = f["observations"].shape[0] if f["observations"].ndim else 0
        if n == 0:
            raise bad("observations has no rows")
        for k in REQUIRED_KEYS[1:] + OPTIONAL_ROW_KEYS:
            if k in f:
                m = f[k].shape[0] if f[k].ndim else 0
                if m != n:
                    raise bad(f"key '{k}' has {m} rows, observations has {n}")
        obs_shape, act_shape = f["observations"].shape, f["actions"].shape
        keys = sorted(k for k in f if isinstance(f[k], h5py.Dataset))
    return {
        "n": int(n),
        "obs_dim": int(obs_shape[1]) if len(obs_shape) > 1 else 1,
        "act_dim": int(act_shape[1]) if len(act_shape) > 1 else 1,
        "keys": keys,
    }


def load_d4rl(path: str) -> dict:
    """Read a D4RL-layout file after validate_h5's checks: float32 observations [N, s], actions
    [N, a] and rewards [N], bool terminals and timeouts (all False when the file has none).
    NaN or inf in the float arrays is refused, naming the first bad row."""
    import h5py
    import numpy as np

    validate_h5(path)
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in REQUIRED_KEYS + ("timeouts",) if k in f}
    n = len(out["observations"])
    out["timeouts"] = out.get("timeouts", np.zeros(n, bool)).astype(bool).reshape(n)
    out["terminals"] = out["terminals"].astype(bool).reshape(n)
    for k in ("observations", "actions", "rewards"):
        out[k] = (
            out[k].astype(np.float32).reshape(n, -1)
            if k != "rewards"
            else out[k].astype(np.float32).reshape(n)
        )
        bad = ~np.isfinite(out[k])
        if bad.any():
            raise ValueError(
                f"{path}: '{k}' holds {int(bad.sum())} NaN/inf value(s), first at row "
                f"{int(np.argwhere(bad)[0][0])}; {_fix_hint(path)}"
            )
    return out


def _read_attrs(path: str) -> dict:
    import h5py

    out = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            if isinstance(v, bytes):
                v = v.decode()
            elif hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
                v = v.item()
            out[k] = v
    return out


# The arrays a build id covers: those load_d4rl reads, the data a run trains on.
BUILD_KEYS = REQUIRED_KEYS + ("timeouts",)


def build_id(path: str) -> str:
    """A short id of the data in a D4RL-layout file: the first 12 hex digits of the SHA-256 of
    each array of BUILD_KEYS that the file holds, its name, dtype and shape before its bytes. The
    same arrays give the same id whatever file, path or attrs hold them; one value changed gives
    another. Read anew on every open (hopper-medium's 1M transitions: about 0.07 s, arrays that
    load_d4rl reads next), so no stored id can outlive an edit of the data."""
    import hashlib

    import h5py
    import numpy as np

    digest = hashlib.sha256()
    with h5py.File(path, "r") as f:
        for k in BUILD_KEYS:
            if k not in f:
                continue
            a = f[k]
            digest.update(f"{k} {a.dtype.str} {a.shape}\n".encode())
            row_bytes = a.dtype.itemsize * math.prod(a.shape[1:])
            rows = max(1, (1 << 24) // max(1, row_bytes))  # blocks of about 16 MB
            for start in range(0, len(a), rows):
                digest.update(np.ascontiguousarray(a[start : start + rows]).data)
    return digest.hexdigest()[:12]


def build_in(description: str) -> str:
    """The build id that a Source.describe() line names; "" for a line that names none (one
    written before builds were recorded, or one of a checkpoint from then)."""
    found = re.search(r", build ([0-9a-f]{12})$", description or "")
    return found.group(1) if found else ""


def _refs_from_attrs(attrs: dict):
    lo, hi = attrs.get("ref_min_score"), attrs.get("ref_max_score")
    if lo is None or hi is None:
        return None
    return float(lo), float(hi)


# ---------------------------------------------------------------------------
# Source
# ---------------------------------------------------------------------------
@dataclass
class Source:
    """Where a dataset's transitions come from, and how to evaluate a policy trained on them."""

    name: str  # canonical name, or the file's stem for origin "file"
    path: str  # a D4RL-layout HDF5 file
    origin: str  # "d4rl" | "minari" | "rebuilt" | "file"
    family: str  # "locomotion" | "maze2d" | "adroit" | "unknown"
    ref_min: float | None  # normalisation: 100 * (R - ref_min) / (ref_max - ref_min)
    ref_max: float | None
    ref_note: str  # where ref_min / ref_max come from, and how exact they are
    env_id: str | None  # eval env id (None: no eval env)
    n_transitions: int | None = None
    obs_keys: tuple | None = None  # origin "file": which Dict-observation keys to concatenate
    build: str = ""  # build_id of the file's data; "" in checkpoints from before it was recorded

    def make_env(self):
        """The eval env (gymnasium.Env) that matches the data's conventions, or None."""
        if not self.env_id or self.env_id.lower() == "none":
            return None
        if self.origin == "file" or self.family not in FAMILIES:
            from data import sources

            return sources.make_flat_env(self.env_id, self.obs_keys)
        if self.family == "adroit":
            from data import sources

            return sources.adroit_env(self.name)  # D4RL's reward and horizon, for any origin
        recipe = _recipe(self.family)
        if self.family == "maze2d" and self.origin == "d4rl":
            return recipe.make_env(self.name, d4rl_coords=True)  # D4RL files: qpos ~ (row, col)
        return recipe.make_env(self.name)  # rebuilt / Minari: gymnasium's centred coordinates

    def normalized(self, ret: float) -> float | None:
        """D4RL-style normalised score of a raw return (None without reference scores)."""
        if self.ref_min is None or self.ref_max is None:
            return None
        return 100.0 * (ret - self.ref_min) / (self.ref_max - self.ref_min)

    def describe(self) -> str:
        n = (
            f"{self.n_transitions:,} transitions"
            if self.n_transitions is not None
            else "? transitions"
        )
        if self.ref_min is None or self.ref_max is None:
            ref = f"no reference scores ({self.ref_note})"
        else:
            ref = f"ref [{self.ref_min:g}, {self.ref_max:g}] ({self.ref_note})"
        return (
            f"dataset {self.name}: origin {self.origin}, {self.path}, {n}, family {self.family}, "
            f"eval env {self.env_id or 'none'}, {ref}, build {self.build or 'not recorded'}"
        )


def _recipe(family: str):
    mod = {"locomotion": "data.locomotion", "maze2d": "data.maze2d"}[family]
    try:
        return importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name != mod:
            raise
        raise RuntimeError(
            f"the {family} recipe ({mod.replace('.', '/')}.py) is not available in this "
            "checkout; it is needed to rebuild the dataset or to build its eval env"
        ) from None


def _d4rl_note(i: DatasetInfo) -> str:
    if i.family == "locomotion":
        return f"D4RL constants; approximate on {i.env_id}"
    if i.family == "maze2d":
        return "D4RL constants; approximate on PointMaze physics in D4RL coordinates"
    return f"D4RL constants; {i.env_id} with D4RL's reward and horizon restored"


def _is_d4rl_refs(i: DatasetInfo, refs) -> bool:
    """Are these reference scores D4RL's own constants (a file may store them as attrs)?"""
    return all(abs(a - b) <= 1e-6 * max(1.0, abs(b)) for a, b in zip(refs, (i.ref_min, i.ref_max)))


def _source_from_d4rl(i: DatasetInfo, path: str) -> Source:
    n = validate_h5(path)["n"]
    return Source(
        i.name,
        os.path.abspath(path),
        "d4rl",
        i.family,
        i.ref_min,
        i.ref_max,
        _d4rl_note(i),
        i.env_id,
        n,
        build=build_id(path),
    )


def _find_d4rl_file(i: DatasetInfo, data_dir: str) -> str | None:
    candidates = [
        os.path.join(data_dir, i.d4rl_file),
        os.path.join(data_dir, i.d4rl_id + ".hdf5"),
        os.path.join(d4rl_download_dir(), i.d4rl_file),
    ]
    for p in candidates:
        if os.path.isfile(p):
            return p
    return None


def _find_minari(i: DatasetInfo) -> str | None:
    """The local Minari dataset folder for `i`: its own version if present, else the newest."""
    if not i.minari_id:
        return None
    ns, _, leaf = i.minari_id.rpartition("/")
    stem = re.sub(r"-v\d+$", "", leaf)
    folder = os.path.join(minari_root(), *ns.split("/"))
    if not os.path.isdir(folder):
        return None
    found = {}
    for d in os.listdir(folder):
        m = re.fullmatch(re.escape(stem) + r"-v(\d+)", d)
        if m and os.path.isfile(os.path.join(folder, d, "data", "main_data.hdf5")):
            found[d] = int(m.group(1))
    if not found:
        return None
    best = leaf if leaf in found else max(found, key=found.get)
    return os.path.join(folder, best)


def _cached_key(cache: str) -> str | None:
    """The source_key attr of a Minari cache file; None when missing, absent or unreadable."""
    if not os.path.isfile(cache):
        return None
    try:
        key = _read_attrs(cache).get("source_key")
    except OSError:  # not HDF5 (a half-copied or damaged cache): convert again
        return None
    return key if isinstance(key, str) else None


def _source_from_minari(i: DatasetInfo, dataset_dir: str, data_dir: str, progress: bool) -> Source:
    from data import sources

    ns = os.path.relpath(os.path.dirname(dataset_dir), minari_root()).replace(os.sep, "/")
    minari_id = f"{ns}/{os.path.basename(dataset_dir)}"
    cache = os.path.join(data_dir, "cache", minari_id.replace("/", "_") + ".hdf5")
    # The cache serves only the source it was made from: the same id under another
    # Minari root, or a copy that kept its timestamps, has another key (see
    # sources.minari_source_key: path, size and mtime_ns, not a content hash).
    key = sources.minari_source_key(dataset_dir)
    if _cached_key(cache) != key:
        if progress:
            why = "the cache is not from this source" if os.path.exists(cache) else "no cache yet"
            print(
                f"converting Minari dataset {minari_id} to D4RL layout ({why}): {cache}", flush=True
            )
        try:
            sources.minari_to_d4rl(dataset_dir, cache)
        except Exception:
            if os.path.exists(cache) and _cached_key(cache) != key:
                os.remove(cache)  # made from another source: never to be served for this one
            raise
    n = validate_h5(cache)["n"]
    attrs = _read_attrs(cache)
    refs = _refs_from_attrs(attrs)
    if i.family == "adroit":
        # Evaluated with D4RL's reward and horizon (adroit_env), so D4RL's constants apply.
        # Minari replayed D4RL's demonstrations in AdroitHand*-v1; its recorded door/hammer
        # rewards follow that env's version (see sources.adroit_env).
        lo, hi, note = i.ref_min, i.ref_max, _d4rl_note(i) + "; data: Minari replay of D4RL's demos"
    elif refs and not _is_d4rl_refs(i, refs):
        (lo, hi), note = refs, f"Minari metadata of {minari_id}"
    else:
        lo, hi, note = i.ref_min, i.ref_max, f"D4RL constants; approximate on {i.env_id}"
    if i.family == "locomotion":
        note += "; Minari's mujoco data is not D4RL's"
    return Source(
        i.name,
        os.path.abspath(cache),
        "minari",
        i.family,
        lo,
        hi,
        note,
        attrs.get("env_id") or i.env_id,
        n,
        build=build_id(cache),
    )


def _source_from_rebuilt(i: DatasetInfo, path: str, progress: bool) -> Source:
    if not os.path.exists(path):
        recipe = _recipe(i.family)
        print(
            f"building {i.name} with the {i.family} recipe (no D4RL or Minari copy found): {path}",
            flush=True,
        )
        recipe.build(i.name, path, seed=0, progress=progress)
        if not os.path.exists(path):
            raise RuntimeError(f"the {i.family} recipe returned without writing {path}")
    n = validate_h5(path)["n"]
    attrs = _read_attrs(path)
    refs = _refs_from_attrs(attrs)
    if refs and not _is_d4rl_refs(i, refs):
        (lo, hi) = refs
        note = attrs.get("ref_note") or (
            "measured on the rebuilt eval env"
            if i.family == "maze2d"
            else "from the rebuilt file's attributes"
        )
    else:
        lo, hi, note = i.ref_min, i.ref_max, f"D4RL constants; approximate on {i.env_id}"
    return Source(
        i.name,
        os.path.abspath(path),
        "rebuilt",
        i.family,
        lo,
        hi,
        note,
        attrs.get("env_id") or i.env_id,
        n,
        build=build_id(path),
    )


def _adroit_missing(i: DatasetInfo, data_dir: str) -> FileNotFoundError:
    minari_dir = os.path.join(minari_root(), *i.minari_id.split("/")) if i.minari_id else None
    return FileNotFoundError(
        f"no data for {i.name}. Adroit human/cloned data come from human demonstrations (25 per task, "
        "plus a BC policy's rollouts for cloned) and cannot be rebuilt offline. Two ways to get it: "
        f"(1) on a machine with network access, run with --download (fetches {i.d4rl_url}), or fetch "
        f"that URL by hand and place the file as {os.path.join(data_dir, i.d4rl_file)}; "
        f"(2) a Minari dataset {i.minari_id} under $MINARI_DATASETS_PATH "
        f"(here: {minari_dir}, with data/main_data.hdf5), e.g. from `minari download {i.minari_id}` "
        "on a networked machine, copied over."
    )


def resolve(
    name: str, data_dir: str = DATA_DIR, download: bool = False, progress: bool = True
) -> Source:
    """Find (or make) the data for `name`; see the module docstring for the order.

    `name` may also be the path of an existing file: a file with an official D4RL
    name (e.g. /x/hopper_medium-v2.hdf5) is taken as that D4RL dataset, a file
    named <name>-rebuilt.hdf5 as that rebuilt dataset, any other file as from_path(name).
    """
    if os.path.isfile(str(name)):
        path, base = str(name), os.path.basename(str(name))
        if base in _BY_D4RL_FILE:
            return _source_from_d4rl(_BY_D4RL_FILE[base], path)
        if base.endswith("-rebuilt.hdf5") and base[: -len("-rebuilt.hdf5")] in TABLE:
            return _source_from_rebuilt(TABLE[base[: -len("-rebuilt.hdf5")]], path, progress)
        return from_path(path)
    i = TABLE[canonical(name)]
    p = _find_d4rl_file(i, data_dir)
    if p:
        return _source_from_d4rl(i, p)
    if download:
        from data import sources

        return _source_from_d4rl(i, sources.download(i.name, data_dir, progress=progress))
    m = _find_minari(i)
    if m:
        return _source_from_minari(i, m, data_dir, progress)
    if i.rebuildable:
        return _source_from_rebuilt(i, os.path.join(data_dir, f"{i.name}-rebuilt.hdf5"), progress)
    raise _adroit_missing(i, data_dir)


def from_path(path: str, env_id: str | None = None) -> Source:
    """A Source for any D4RL-layout file (origin "file").

    Reference scores come from the root attrs ref_min_score / ref_max_score when
    present. The eval env is `env_id`, else the file's `env_id` attr; "none" (or
    neither) means no eval env. Dict observations of that env are flattened by
    the file's `obs_keys` attr (comma separated) or, without it, all keys sorted.
    """
    n = validate_h5(path)["n"]
    attrs = _read_attrs(path)
    if env_id is None:
        env_id = attrs.get("env_id") or None
    if env_id is not None and str(env_id).lower() == "none":
        env_id = None
    refs = _refs_from_attrs(attrs)
    lo, hi = refs if refs else (None, None)
    note = attrs.get("ref_note") or (
        "from the file's attributes" if refs else "none in the file: raw returns only"
    )
    if attrs.get("source") == "rebuilt":
        # a rebuilt file under another name or folder still says that it is not D4RL's data
        note += "; the file was rebuilt by data/'s recipes, not D4RL's data"
    stem = os.path.splitext(os.path.basename(path))[0]
    name = str(attrs.get("name") or stem)
    family = str(attrs.get("family") or "unknown")
    keys = attrs.get("obs_keys")
    obs_keys = tuple(k for k in str(keys).split(",") if k) if keys else None
    return Source(
        name,
        os.path.abspath(path),
        "file",
        family,
        lo,
        hi,
        note,
        env_id,
        n,
        obs_keys,
        build=build_id(path),
    )


__all__ = [
    "NAMES",
    "TABLE",
    "DatasetInfo",
    "Source",
    "canonical",
    "info",
    "resolve",
    "from_path",
    "validate_h5",
    "load_d4rl",
    "build_id",
    "build_in",
    "minari_root",
    "d4rl_download_dir",
    "DATA_DIR",
    "D4RL_BASE_URL",
]


def open_source(env: str, dataset: str = "", eval_env: str = "", download: bool = False) -> Source:
    """The data of a run and its eval env: a named dataset (`env`, through resolve), or any file by path
    (`dataset`). A file with an official D4RL (or rebuilt) name keeps that dataset's reference scores and
    settings; `eval_env` then may only say 'none' (no evaluation). A plain file is evaluated in `eval_env`."""
    if not dataset:
        if eval_env:
            raise ValueError(
                "--eval-env is for --dataset FILE; a named --env brings its own eval env"
            )
        return resolve(env, download=download)
    source = resolve(dataset)
    if source.origin == "file":
        return from_path(dataset, eval_env or None)
    if eval_env.lower() == "none":
        return dataclasses.replace(source, env_id=None)
    if eval_env and eval_env != source.env_id:
        raise ValueError(
            f"{dataset} is the {source.origin} file of {source.name}, evaluated in "
            f"{source.env_id} against its reference scores; drop --eval-env {eval_env} "
            "(or rename the file to train on it as a plain file)"
        )
    return source


def check_env(source: Source, state_dim: int, act_dim: int) -> None:
    """Build the eval env once before training: a wrong id or size fails now, not after the run."""
    try:
        env = source.make_env()
    except Exception as e:
        raise ValueError(
            f"cannot build the eval env {source.env_id!r} ({type(e).__name__}: {e}); give a "
            "gymnasium id with --eval-env, or --eval-env none to train without evaluation"
        ) from None
    if env is None:
        return
    sizes = math.prod(env.observation_space.shape), math.prod(env.action_space.shape)
    env.close()
    if sizes != (state_dim, act_dim):
        raise ValueError(
            f"the eval env {source.env_id} has observations of size {sizes[0]} and actions of size "
            f"{sizes[1]}, the data {state_dim} and {act_dim}; pass the env the data came "
            "from with --eval-env (or --eval-env none)"
        )


def remove_stale_tmp(path: str) -> list:
    """Leftover temporary copies of `path` from killed writers (see data/_io.py), removed."""
    from data._io import remove_stale_tmp as remove

    return remove(path)


def write_atomic(path: str, content: bytes | str) -> str:
    """`content` written to `path` at once: no reader sees half a file (see data/_io.py)."""
    from data._io import write_atomic as write

    return write(path, content)


def append_line(path: str, text: str) -> str:
    """`text` appended to the existing file `path` whole or not at all (see data/_io.py)."""
    from data._io import append_line as append

    return append(path, text)
