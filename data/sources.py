"""Getting data in from outside: D4RL downloads, local Minari datasets, Adroit eval envs.

- download(name, data_dir): fetch D4RL's official file (urllib), check it, move it into place.
- minari_to_d4rl(dataset_dir, out_path): a local Minari dataset -> one D4RL-layout file (h5py only).
- adroit_env(name): AdroitHand*-v1 with D4RL's reward and horizon.
- make_flat_env(env_id, obs_keys): gym.make with Dict observations concatenated.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
import urllib.error
import urllib.request

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import data as _registry
from data._io import remove_stale_tmp, write_d4rl


# ---------------------------------------------------------------------------
# D4RL download
# ---------------------------------------------------------------------------
class DownloadError(RuntimeError):
    """A D4RL download failed; the message says what to do instead."""


def _offline_advice(i, url: str, dest: str) -> str:
    by_hand = f"on a machine with network access, fetch {url} and copy the file to {dest}"
    if i.rebuildable:
        return (
            "What to do offline: run without --download and the dataset is rebuilt here by the "
            f"project's {i.family} recipe automatically (data/{i.name}-rebuilt.hdf5); or, to use "
            f"D4RL's own data, {by_hand}."
        )
    return (
        f"What to do offline: {i.name} cannot be rebuilt (human demonstrations); {by_hand}, "
        f"or place a Minari dataset {i.minari_id} under $MINARI_DATASETS_PATH."
    )


def download(
    name: str, data_dir: str, url: str | None = None, timeout: float = 60, progress: bool = True
) -> str:
    """Download D4RL's file for `name` to data_dir/<official file name>; return that path.

    The bytes go to a temporary file beside the destination, are checked with
    data.validate_h5, and are moved into place with os.replace, so no partial
    file is ever left under the final name (nor the temporary one). `url`
    overrides the official URL (tests, mirrors); the destination name does not change.
    """
    i = _registry.info(name)
    url = url or i.d4rl_url
    os.makedirs(data_dir, exist_ok=True)
    dest = os.path.join(data_dir, i.d4rl_file)
    remove_stale_tmp(dest)  # left by a download killed with kill -9
    tmp = f"{dest}.tmp-{os.getpid()}"
    advice = _offline_advice(i, url, dest)
    try:
        try:
            resp = urllib.request.urlopen(url, timeout=timeout)
        except urllib.error.HTTPError as e:
            raise DownloadError(
                f"cannot download {i.name}: {url} answered HTTP {e.code} {e.reason}. " + advice
            ) from None
        except (
            urllib.error.URLError,
            OSError,
        ) as e:  # refused, DNS, timeout (TimeoutError is an OSError)
            reason = getattr(e, "reason", e)
            raise DownloadError(
                f"cannot download {i.name}: the host of {url} is unreachable from this "
                f"machine ({reason}). " + advice
            ) from None
        with resp, open(tmp, "wb") as out:
            total = int(resp.headers.get("Content-Length") or 0)
            got, last = 0, 0.0
            try:
                while True:
                    chunk = resp.read(1 << 20)
                    if not chunk:
                        break
                    out.write(chunk)
                    got += len(chunk)
                    if progress and time.monotonic() - last > 0.5:
                        last = time.monotonic()
                        of = f" / {total / 1e6:.1f}" if total else ""
                        print(
                            f"\rdownloading {i.d4rl_file}: {got / 1e6:.1f}{of} MB",
                            end="",
                            file=sys.stderr,
                            flush=True,
                        )
            except OSError as e:
                raise DownloadError(
                    f"cannot download {i.name}: the connection to {url} broke after "
                    f"{got} bytes ({e}). " + advice
                ) from None
            if progress:
                print(
                    f"\rdownloaded {i.d4rl_file}: {got / 1e6:.1f} MB", file=sys.stderr, flush=True
                )
        if total and got != total:
            raise DownloadError(
                f"cannot download {i.name}: got {got} of {total} bytes from {url}. " + advice
            )
        try:
            _registry.validate_h5(tmp)
        except ValueError as e:
            raise DownloadError(
                f"downloaded {url}, but it is not a valid D4RL file ({e}). " + advice
            ) from None
        os.replace(tmp, dest)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return dest


# ---------------------------------------------------------------------------
# Minari -> D4RL layout
# ---------------------------------------------------------------------------
# What a Minari episode group must hold (minari/dataset/_storages/hdf5_storage.py).
MINARI_EPISODE_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


def _minari_main(dataset_dir: str) -> str:
    """The main_data.hdf5 of a local Minari dataset (data/main_data.hdf5, or beside data/)."""
    for p in (
        os.path.join(dataset_dir, "data", "main_data.hdf5"),
        os.path.join(dataset_dir, "main_data.hdf5"),
    ):
        if os.path.isfile(p):
            return p
    raise FileNotFoundError(f"{dataset_dir}: no data/main_data.hdf5; not a Minari dataset folder")


def _minari_meta_path(dataset_dir: str) -> str | None:
    for p in (
        os.path.join(dataset_dir, "data", "metadata.json"),
        os.path.join(dataset_dir, "metadata.json"),
    ):
        if os.path.isfile(p):
            return p
    return None


def _minari_id(dataset_dir: str, meta: dict | None = None) -> str:
    """The dataset's Minari id: metadata's dataset_id, else its path under minari_root(), else its folder name."""
    if meta and meta.get("dataset_id"):
        return str(meta["dataset_id"])
    rel = os.path.relpath(os.path.abspath(dataset_dir), os.path.abspath(_registry.minari_root()))
    if not rel.startswith(".."):
        return rel.replace(os.sep, "/")
    return os.path.basename(os.path.normpath(dataset_dir))


def _minari_fix(dataset_dir: str, dataset_id: str) -> str:
    return (
        f"fix: re-download it with `minari download {dataset_id}` on a networked machine and copy it "
        f"over, or delete the folder {dataset_dir} (resolve() then uses the next source)"
    )


def minari_source_key(dataset_dir: str) -> str:
    """What a converted cache of `dataset_dir` is keyed by; stored in its root attr `source_key`.

    The absolute path, size and mtime (ns) of main_data.hdf5 and of metadata.json
    (refs and env id come from it). A content hash was judged too dear: it would
    read the whole file (hundreds of MB to GB) on every resolve(). The stat key
    catches another Minari root, a replaced file, and a copy that keeps
    timestamps (cp -p, rsync -a) but not the size; a same-size rewrite that
    also restores the mtime to the nanosecond is not caught (delete the cache).
    """
    key = {}
    for name, p in (
        ("main_data.hdf5", _minari_main(dataset_dir)),
        ("metadata.json", _minari_meta_path(dataset_dir)),
    ):
        if p is not None:
            st = os.stat(p)
            p = [os.path.abspath(p), st.st_size, st.st_mtime_ns]
        key[name] = p
    return json.dumps(key, sort_keys=True)


def read_minari_metadata(dataset_dir: str) -> dict:
    """metadata.json of a local Minari dataset (data/metadata.json, or beside data/), or {}."""
    p = _minari_meta_path(dataset_dir)
    if p is None:
        return {}
    try:
        with open(p) as fh:
            meta = json.load(fh)
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(
            f"{p}: not valid JSON ({e}); {_minari_fix(dataset_dir, _minari_id(dataset_dir))}"
        ) from None
    if not isinstance(meta, dict):
        raise ValueError(
            f"{p}: not a JSON object; {_minari_fix(dataset_dir, _minari_id(dataset_dir))}"
        )
    return meta


def _spec_id(spec) -> str | None:
    """The env id of a Minari env_spec / eval_env_spec (a JSON string or a dict)."""
    if isinstance(spec, (bytes, str)):
        try:
            spec = json.loads(spec)
        except ValueError:
            return None
    return spec.get("id") if isinstance(spec, dict) else None


def _leaves(node, prefix=""):
    """(path, dataset) pairs under an h5py group, keys sorted at every level."""
    import h5py

    if isinstance(node, h5py.Dataset):
        return [(prefix, node)]
    out = []
    for k in sorted(node.keys()):
        out += _leaves(node[k], f"{prefix}/{k}" if prefix else k)
    return out


def minari_to_d4rl(dataset_dir: str, out_path: str) -> str:
    """Convert a local Minari dataset to one D4RL-layout HDF5 file; return out_path.

    `dataset_dir` is <root>/<namespace>/<name>-vN, holding data/main_data.hdf5
    (groups episode_0, episode_1, ...) and data/metadata.json. Episodes are
    concatenated in episode-number order. Per episode of T steps:
      observations       = obs[0:T]      (Minari stores T+1 rows)
      next_observations  = obs[1:T+1]
      actions, rewards   = as stored
      terminals          = terminations
      timeouts           = truncations; also True at the last step of an episode
                           that has neither flag there, so that the episode still
                           ends in the flat D4RL stream.
    Dict observations become one vector:
      - PointMaze (id or env id says pointmaze): `observation` only, i.e.
        (x, y, vx, vy) as in D4RL's maze2d; `desired_goal` goes to infos/goal.
      - otherwise: every leaf concatenated, keys sorted at every level.
    The keys used are stored in the root attr `obs_keys` (comma separated).
    Root attrs also carry: source="minari", minari_id, env_id (eval_env_spec's,
    else env_spec's), total_episodes, source_key (minari_source_key), and
    ref_min_score / ref_max_score when metadata.json has them. Written
    atomically (data/_io.write_d4rl).

    A malformed dataset (main_data.hdf5 not HDF5 or unreadable, an episode
    lacking one of MINARI_EPISODE_KEYS or of the wrong length, NaN / inf in
    observations, actions or rewards) raises a one-line ValueError naming the
    file, the episode, the problem and the fix; nothing is written then.
    """
    main = _minari_main(dataset_dir)
    source_key = minari_source_key(
        dataset_dir
    )  # before reading: a change meanwhile shows next time
    meta = read_minari_metadata(dataset_dir)
    fix = _minari_fix(dataset_dir, _minari_id(dataset_dir, meta))

    def bad(problem: str, ep: str | None = None) -> ValueError:
        return ValueError(f"{main}: {ep + ' ' if ep else ''}{problem}; {fix}")

    from data._io import open_h5

    f = open_h5(main, bad)
    try:
        with f:
            cols, goals, obs_keys, episodes, dataset_id, env_id = _read_minari(
                f, meta, dataset_dir, bad
            )
    except OSError as e:  # h5py read errors: truncated file, corrupt chunk
        raise bad(f"cannot be read ({' '.join(str(e).split())}; a truncated copy?)") from None
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    if goals and len(goals) == len(episodes):
        arrays["infos/goal"] = np.concatenate(goals)
    attrs = {
        "source": "minari",
        "minari_id": dataset_id,
        "minari_dir": os.path.abspath(dataset_dir),
        "source_key": source_key,
        "total_episodes": len(episodes),
        "obs_keys": ",".join(obs_keys),
    }
    if env_id:
        attrs["env_id"] = env_id
    for k in ("ref_min_score", "ref_max_score"):
        if meta.get(k) is not None:
            attrs[k] = float(meta[k])
    return write_d4rl(out_path, arrays, attrs)


def _read_minari(f, meta: dict, dataset_dir: str, bad):
    """minari_to_d4rl's reading of an open main_data.hdf5: (cols, goals, obs_keys, episodes, id, env id)."""
    import h5py

    if not meta:  # older Minari versions kept the metadata as root attrs
        meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    dataset_id = str(meta.get("dataset_id") or os.path.basename(dataset_dir))
    env_id = _spec_id(meta.get("eval_env_spec")) or _spec_id(meta.get("env_spec"))
    pointmaze = "pointmaze" in dataset_id.lower() or (env_id or "").startswith("PointMaze")
    episodes = sorted(
        (k for k in f.keys() if re.fullmatch(r"episode_\d+", k)), key=lambda k: int(k[8:])
    )
    if not episodes:
        raise bad("has no episode_N groups; not a Minari main_data.hdf5")
    cols = {
        k: []
        for k in (
            "observations",
            "next_observations",
            "actions",
            "rewards",
            "terminals",
            "timeouts",
        )
    }
    goals, obs_keys = [], None
    for ep in episodes:
        g = f[ep]
        if not isinstance(g, h5py.Group):
            raise bad("is an array, not a group", ep)
        missing = [k for k in MINARI_EPISODE_KEYS if k not in g]
        if missing:
            raise bad(
                f"lacks {', '.join(repr(k) for k in missing)} (a Minari episode has "
                f"{', '.join(MINARI_EPISODE_KEYS)})",
                ep,
            )
        acts = np.asarray(g["actions"])
        T = len(acts) if acts.ndim else 0
        node = g["observations"]
        if isinstance(node, h5py.Dataset):
            keys, obs = ["observations"], np.asarray(node).reshape(len(node), -1)
        else:
            leaves = _leaves(node)
            if pointmaze and "observation" in node:
                leaves = [(p, d) for p, d in leaves if p == "observation"]
                if "desired_goal" in node:
                    goals.append(np.asarray(node["desired_goal"])[:T])
            keys = [p for p, _ in leaves]
            if not leaves:
                raise bad("has an empty observations group", ep)
            obs = np.concatenate([np.asarray(d).reshape(len(d), -1) for _, d in leaves], axis=1)
        if obs_keys is None:
            obs_keys = keys
        elif keys != obs_keys:
            raise bad(f"has observation keys {keys}, {episodes[0]} has {obs_keys}", ep)
        if len(obs) != T + 1:
            raise bad(f"has {len(obs)} observation rows for {T} actions (Minari stores T+1)", ep)
        flags = {k: np.asarray(g[k]) for k in ("rewards", "terminations", "truncations")}
        for k, v in flags.items():
            if v.size != T:
                raise bad(f"has {v.size} {k} for {T} actions", ep)
        rew = flags["rewards"].reshape(T)
        for k, v in (("observations", obs), ("actions", acts), ("rewards", rew)):
            if v.dtype.kind not in "biuf":
                raise bad(f"has {k} of dtype {v.dtype}, not numbers", ep)
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                rows = np.flatnonzero(~np.isfinite(v.reshape(len(v), -1)).all(axis=1))
                raise bad(
                    f"has NaN/inf in {k} ({len(rows)} of {len(v)} rows, first at step {rows[0]})",
                    ep,
                )
        term = flags["terminations"].astype(bool).reshape(T)
        trunc = flags["truncations"].astype(bool).reshape(T).copy()
        if T and not (term[-1] or trunc[-1]):
            trunc[-1] = True
        cols["observations"].append(obs[:-1])
        cols["next_observations"].append(obs[1:])
        cols["actions"].append(acts.reshape(T, -1))
        cols["rewards"].append(rew)
        cols["terminals"].append(term)
        cols["timeouts"].append(trunc)
    return cols, goals, obs_keys, episodes, dataset_id, env_id


# ---------------------------------------------------------------------------
# Eval envs
# ---------------------------------------------------------------------------
def _ensure_registered(env_id: str) -> None:
    if env_id not in gym.registry:
        try:
            from data._io import import_robotics

            gym.register_envs(import_robotics())
        except ImportError:
            pass


class FlattenDictObs(gym.ObservationWrapper):
    """Concatenate chosen leaves of a Dict observation (paths "a" or "a/b"), in the given order."""

    def __init__(self, env: gym.Env, keys=None):
        super().__init__(env)
        space = env.observation_space
        self.keys = list(keys) if keys else [k for k in sorted(space.spaces)]
        subs = [self._walk(space, k) for k in self.keys]
        flat = [spaces.flatten_space(s) for s in subs]
        self._subs = subs
        self.observation_space = spaces.Box(
            np.concatenate([b.low for b in flat]).astype(np.float32),
            np.concatenate([b.high for b in flat]).astype(np.float32),
            dtype=np.float32,
        )

    @staticmethod
    def _walk(node, path):
        for part in path.split("/"):
            node = node[part]
        return node

    def observation(self, obs):
        parts = [spaces.flatten(s, self._walk(obs, k)) for s, k in zip(self._subs, self.keys)]
        return np.concatenate(parts).astype(np.float32)


def make_flat_env(env_id: str, obs_keys=None) -> gym.Env:
    """gym.make(env_id); a Dict observation is flattened (obs_keys, or all keys sorted)."""
    _ensure_registered(env_id)
    env = gym.make(env_id)
    if isinstance(env.observation_space, spaces.Dict):
        env = FlattenDictObs(env, obs_keys)
    return env


# D4RL's Adroit tasks as gymnasium-robotics envs. Horizons: D4RL's registrations
# (d4rl/hand_manipulation_suite/__init__.py): pen 100, door 200, hammer 200.
ADROIT = {
    "pen": ("AdroitHandPen-v1", 100),
    "door": ("AdroitHandDoor-v1", 200),
    "hammer": ("AdroitHandHammer-v1", 200),
}
PEN_DROP_Z = 0.075  # D4RL pen_v0.py: the pen has fallen when its body z < 0.075


class D4RLAdroit(gym.Wrapper):
    """AdroitHand*-v1 (dense reward) made to follow D4RL's Adroit envs.

    Differences restored (D4RL: d4rl/hand_manipulation_suite/{door,hammer,pen}_v0.py;
    gymnasium-robotics: envs/adroit_hand/adroit_{door,hammer,pen}.py):
    - door: D4RL's get-to-handle term is -0.1*||palm - handle|| (sites S_grasp,
      S_handle); gymnasium-robotics 1.4.2's v1 uses +0.1*||.|| (a sign slip,
      Gymnasium-Robotics PR #220; the sign of v1 differs between releases). The
      wrapper computes D4RL's whole door reward from the simulator state, so it
      does not depend on which sign the installed env uses. With 1.4.2:
      r_d4rl = r_env - 0.2*||palm - handle||.
    - hammer: the same for -0.1*||palm - hammer|| (site S_grasp, body Object);
      with 1.4.2: r_d4rl = r_env - 0.2*||palm - hammer||.
    - pen: the reward is D4RL's already; D4RL ends the episode (terminated)
      when the pen falls (Object body z < 0.075), the v1 env never terminates.
    - horizon: pen 100 steps (v1 default 200); door, hammer 200 (same as v1).
    The env's own reward stays in info["env_reward"].
    """

    def __init__(self, env: gym.Env, task: str):
        super().__init__(env)
        if task not in ADROIT:
            raise ValueError(f"unknown Adroit task {task!r}; expected one of {sorted(ADROIT)}")
        if getattr(env.unwrapped, "sparse_reward", False):
            raise ValueError(
                "D4RL's Adroit rewards are the dense ones; use the dense env (reward_type='dense')"
            )
        self.task = task

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info, env_reward=reward)
        u = self.env.unwrapped
        if self.task == "door":
            reward = _door_reward_d4rl(u)
        elif self.task == "hammer":
            reward = _hammer_reward_d4rl(u)
        elif u.data.xpos[u.obj_body_id][2] < PEN_DROP_Z:  # pen dropped: D4RL's done
            terminated = True
        return obs, float(reward), bool(terminated), bool(truncated), info


def _door_reward_d4rl(u) -> float:
    """DoorEnvV0.step's reward (D4RL, ADD_BONUS_REWARDS=True), from the current state."""
    handle = u.data.site_xpos[u.handle_site_id]
    palm = u.data.site_xpos[u.grasp_site_id]
    door = float(u.data.qpos[u.door_hinge_addrs])
    r = -0.1 * np.linalg.norm(palm - handle)  # get to handle
    r += -0.1 * (door - 1.57) * (door - 1.57)  # open door
    r += -1e-5 * np.sum(u.data.qvel**2)  # velocity cost
    r += 2 * (door > 0.2) + 8 * (door > 1.0) + 10 * (door > 1.35)
    return float(r)


def _hammer_reward_d4rl(u) -> float:
    """HammerEnvV0.step's reward (D4RL, ADD_BONUS_REWARDS=True), from the current state."""
    hammer = u.data.xpos[u.obj_body_id]
    palm = u.data.site_xpos[u.S_grasp_site_id]
    head = u.data.site_xpos[u.tool_site_id]
    nail = u.data.site_xpos[u.target_obj_site_id]
    goal = u.data.site_xpos[u.goal_site_id]
    nail_depth = np.linalg.norm(nail - goal)
    r = -0.1 * np.linalg.norm(palm - hammer)  # get to hammer
    r -= np.linalg.norm(head - nail)  # hammer head to nail
    r -= 10 * nail_depth  # nail into the board
    r -= 1e-2 * np.linalg.norm(u.data.qvel.ravel())  # velocity penalty
    r += 2 * (hammer[2] > 0.04 and head[2] > 0.04)  # hammer lifted
    r += 25 * (nail_depth < 0.020) + 75 * (nail_depth < 0.010)
    return float(r)


def adroit_env(name: str, **make_kwargs) -> gym.Env:
    """The eval env for an Adroit dataset (pen/door/hammer, any name form): see D4RLAdroit."""
    task = name.strip().lower().split("-")[0].split("_")[0]
    if task not in ADROIT:
        task = _registry.canonical(name).split("-")[0]
    env_id, horizon = ADROIT[task]
    _ensure_registered(env_id)
    return D4RLAdroit(gym.make(env_id, max_episode_steps=horizon, **make_kwargs), task)
