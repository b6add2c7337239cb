"""Tests of the dataset registry (data/__init__.py) and data/sources.py.

The recipes (data/locomotion.py, data/maze2d.py) are replaced by fakes that
write tiny files, so these tests need neither the recipes nor the network.
"""

from __future__ import annotations

import dataclasses
import functools
import http.server
import inspect
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import types

import h5py
import numpy as np
import pytest

import data
from data import sources
from data._io import remove_stale_tmp, write_d4rl

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_arrays(n=10, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, bool)
    timeouts[n // 2 - 1] = True
    return {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
    }


@pytest.fixture
def env_dirs(tmp_path, monkeypatch):
    """Empty Minari and D4RL folders, so that no real local data is picked up."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl_home"))
    d = tmp_path / "data"
    d.mkdir()
    return d


@pytest.fixture
def fake_recipes(monkeypatch):
    """Fake data.locomotion / data.maze2d modules; returns the list of calls they saw."""
    calls = []

    def make(family, refs):
        mod = types.ModuleType(f"data.{family}")

        def build(name, path, *, seed=0, progress=True, **kw):
            calls.append(("build", family, name, path))
            write_d4rl(path, tiny_arrays(), {"source": "fake", **refs})

        def make_env(name, **kw):
            calls.append(("make_env", family, name, kw))
            return ("env", family, name, kw)

        mod.build, mod.make_env = build, make_env
        monkeypatch.setitem(sys.modules, f"data.{family}", mod)
        monkeypatch.setattr(data, family, mod, raising=False)

    make("locomotion", {})
    make("maze2d", {"ref_min_score": 1.5, "ref_max_score": 99.0})
    return calls


# ---------------------------------------------------------------------------
# names and table
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "given,expected",
    [
        ("hopper-medium", "hopper-medium"),
        ("hopper-medium-v2", "hopper-medium"),
        ("Hopper-Medium-V2", "hopper-medium"),
        ("maze2d-umaze-v1", "maze2d-umaze"),
        ("pen-human-v1", "pen-human"),
        ("walker2d_medium_replay", "walker2d-medium-replay"),
        ("halfcheetah_medium_expert-v2.hdf5", "halfcheetah-medium-expert"),
        ("maze2d-umaze-sparse-v1", "maze2d-umaze"),
        ("MAZE2D-OPEN-DENSE-v0", "maze2d-open-dense"),
        ("door_cloned", "door-cloned"),
    ],
)
def test_canonical_accepts_variants(given, expected):
    assert data.canonical(given) == expected


def test_canonical_unknown_name_suggests_and_explains():
    with pytest.raises(ValueError) as e:
        data.canonical("hoper-meduim")
    msg = str(e.value)
    assert "hopper-medium" in msg.split("Known names")[0]  # among the closest names
    assert "--dataset PATH" in msg
    with pytest.raises(ValueError):
        data.canonical("antmaze-umaze-v2")


def test_names_cover_the_paper_tables():
    gym = {
        f"{e}-{d}"
        for e in ("halfcheetah", "hopper", "walker2d")
        for d in ("medium", "medium-replay", "medium-expert", "expert")
    }
    maze = {f"maze2d-{m}{r}" for m in ("open", "umaze", "medium", "large") for r in ("", "-dense")}
    adroit = {f"{t}-{d}" for t in ("pen", "hammer", "door") for d in ("human", "cloned")}
    assert set(data.NAMES) == gym | maze | adroit
    assert len(data.NAMES) == len(set(data.NAMES)) == 26


def test_table_urls_and_scores():
    for i in data.TABLE.values():
        assert i.d4rl_url.startswith(data.D4RL_BASE_URL) and i.d4rl_url.endswith("/" + i.d4rl_file)
        assert i.ref_max > i.ref_min
        assert i.rebuildable == (i.family != "adroit")
    # spot checks against d4rl/infos.py
    base = "http://rail.eecs.berkeley.edu/datasets/offline_rl/"
    assert (
        data.info("hopper-medium-replay").d4rl_url
        == base + "gym_mujoco_v2/hopper_medium_replay-v2.hdf5"
    )
    assert data.info("maze2d-open").d4rl_url == base + "maze2d/maze2d-open-sparse.hdf5"
    assert data.info("maze2d-large-dense").d4rl_url == base + "maze2d/maze2d-large-dense-v1.hdf5"
    assert data.info("pen-human").d4rl_url == base + "hand_dapg_v1/pen-human-v1.hdf5"
    assert (data.info("maze2d-open").ref_min, data.info("maze2d-open").ref_max) == (0.01, 20.66)
    assert data.info("door-cloned").ref_max == 2880.5693087298737
    assert data.info("hopper-medium-replay").minari_id is None  # Minari has no medium-replay
    assert data.info("pen-cloned").horizon == 100 and data.info("maze2d-large").horizon == 800


def test_import_is_light():
    code = (
        "import sys, data; bad = [m for m in ('torch', 'gymnasium', 'h5py', 'mujoco') "
        "if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


# ---------------------------------------------------------------------------
# validate_h5
# ---------------------------------------------------------------------------
def test_validate_h5_accepts_a_good_file(tmp_path):
    p = write_d4rl(str(tmp_path / "ok.hdf5"), tiny_arrays(n=7, obs_dim=4, act_dim=2))
    assert data.validate_h5(p) == {
        "n": 7,
        "obs_dim": 4,
        "act_dim": 2,
        "keys": ["actions", "observations", "rewards", "terminals", "timeouts"],
    }


def test_validate_h5_missing_key(tmp_path):
    p = str(tmp_path / "hopper_medium-v2.hdf5")
    with h5py.File(p, "w") as f:
        for k, v in tiny_arrays().items():
            if k != "rewards":
                f[k] = v
    with pytest.raises(ValueError) as e:
        data.validate_h5(p)
    assert p in str(e.value) and "missing key 'rewards'" in str(e.value)
    assert "download it again" in str(e.value)


def test_validate_h5_mismatched_lengths(tmp_path):
    p = str(tmp_path / "hopper-medium-rebuilt.hdf5")
    arrays = tiny_arrays(n=10)
    with h5py.File(p, "w") as f:
        for k, v in arrays.items():
            f[k] = v[:9] if k == "terminals" else v
    with pytest.raises(ValueError) as e:
        data.validate_h5(p)
    assert "key 'terminals' has 9 rows, observations has 10" in str(e.value)
    assert "rebuilt" in str(e.value) and "delete" in str(e.value)


@pytest.mark.parametrize(
    "case, message",
    [
        ("minari", "this is a Minari main_data.hdf5"),
        ("group", "'actions' is a group, not an array"),
        ("empty", "observations has no rows"),
        ("timeouts", "key 'timeouts' has 9 rows, observations has 10"),
        ("next_observations", "key 'next_observations' has 11 rows, observations has 10"),
    ],
)
def test_validate_h5_names_each_other_problem(tmp_path, case, message):
    """The other layouts validate_h5 refuses, each with its own message before any reading: a
    Minari file of episode groups, a required key that is a group, a file of no rows, and the
    optional per-row keys (timeouts, next_observations) of another length than observations."""
    p = str(tmp_path / "file.hdf5")
    arrays = tiny_arrays(n=10)
    with h5py.File(p, "w") as f:
        if case == "minari":
            f.create_group("episode_0")["observations"] = np.zeros((3, 2), np.float32)
        else:
            for k, v in arrays.items():
                if case == "group" and k == "actions":
                    f.create_group("actions")["0"] = v
                elif case == "empty":
                    f[k] = v[:0]
                elif case == "timeouts" and k == "timeouts":
                    f[k] = v[:9]
                else:
                    f[k] = v
            if case == "next_observations":
                f["next_observations"] = np.zeros((11, arrays["observations"].shape[1]), np.float32)
    with pytest.raises(ValueError, match=re.escape(message)) as e:
        data.validate_h5(p)
    assert p in str(e.value)


def test_validate_h5_not_hdf5(tmp_path):
    p = tmp_path / "pen-human-v1.hdf5"
    p.write_text("<html>404 Not Found</html>")
    with pytest.raises(ValueError) as e:
        data.validate_h5(str(p))
    assert "not an HDF5 file" in str(e.value) and str(p) in str(e.value)


# ---------------------------------------------------------------------------
# resolve
# ---------------------------------------------------------------------------
def test_every_name_resolves(env_dirs, fake_recipes):
    for name in data.NAMES:
        i = data.info(name)
        if i.family == "adroit":
            with pytest.raises(FileNotFoundError) as e:
                data.resolve(name, data_dir=str(env_dirs), progress=False)
            msg = str(e.value)
            assert "human demonstrations" in msg and "cannot be rebuilt offline" in msg
            assert "--download" in msg and i.d4rl_file in msg and i.minari_id in msg
            continue
        src = data.resolve(name, data_dir=str(env_dirs), progress=False)
        assert (src.name, src.origin, src.family) == (name, "rebuilt", i.family)
        assert src.path == str(env_dirs / f"{name}-rebuilt.hdf5") and os.path.isfile(src.path)
        assert src.n_transitions == 10 and src.env_id == i.env_id
        assert name in src.describe() and "rebuilt" in src.describe()
        if i.family == "maze2d":  # refs measured by the recipe, stored in the file
            assert (src.ref_min, src.ref_max) == (1.5, 99.0) and "measured" in src.ref_note
        else:
            assert (src.ref_min, src.ref_max) == (
                i.ref_min,
                i.ref_max,
            ) and "approximate" in src.ref_note
    builds = [c for c in fake_recipes if c[0] == "build"]
    assert len(builds) == 20
    data.resolve("hopper-medium-v2", data_dir=str(env_dirs), progress=False)  # already built
    assert len([c for c in fake_recipes if c[0] == "build"]) == 20


def test_build_prints_where(env_dirs, fake_recipes, capsys):
    data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    out = capsys.readouterr().out
    assert "building maze2d-umaze" in out and str(env_dirs / "maze2d-umaze-rebuilt.hdf5") in out


def write_minari(root, dataset_id, episodes, meta_extra=None):
    """A Minari-layout dataset: <root>/<dataset_id>/data/{main_data.hdf5, metadata.json}."""
    d = os.path.join(root, *dataset_id.split("/"), "data")
    os.makedirs(d, exist_ok=True)
    with h5py.File(os.path.join(d, "main_data.hdf5"), "w") as f:
        for k, ep in enumerate(episodes):
            g = f.create_group(f"episode_{k}")
            for key, v in ep.items():
                if isinstance(v, dict):
                    og = g.create_group(key)
                    for kk, vv in v.items():
                        og[kk] = vv
                else:
                    g[key] = v
    meta = {
        "dataset_id": dataset_id,
        "total_episodes": len(episodes),
        "env_spec": json.dumps({"id": "PointMaze_UMaze-v3", "max_episode_steps": 300}),
    }
    meta.update(meta_extra or {})
    with open(os.path.join(d, "metadata.json"), "w") as fh:
        json.dump(meta, fh)
    return os.path.dirname(d)


def pointmaze_episodes():
    """Two episodes (T = 3 and T = 2) with Dict observations whose values are easy to read."""

    def ep(T, base, term_last, trunc_last):
        obs = np.arange((T + 1) * 4, dtype=np.float64).reshape(T + 1, 4) + base
        goal = np.full((T + 1, 2), base + 0.5)
        term = np.zeros(T, bool)
        trunc = np.zeros(T, bool)
        term[-1], trunc[-1] = term_last, trunc_last
        return {
            "observations": {"observation": obs, "desired_goal": goal, "achieved_goal": obs[:, :2]},
            "actions": np.full((T, 2), base / 1000),
            "rewards": np.arange(T) + base,
            "terminations": term,
            "truncations": trunc,
        }

    return [ep(3, 0.0, False, True), ep(2, 100.0, False, False)]


def test_minari_to_d4rl_pointmaze(tmp_path):
    ds = write_minari(
        str(tmp_path / "m"),
        "D4RL/pointmaze/umaze-v2",
        pointmaze_episodes(),
        {
            "ref_min_score": 2.0,
            "ref_max_score": 40.0,
            "eval_env_spec": json.dumps({"id": "PointMaze_UMaze-v3"}),
        },
    )
    out = sources.minari_to_d4rl(ds, str(tmp_path / "out.hdf5"))
    with h5py.File(out, "r") as f:
        obs, nxt = f["observations"][:], f["next_observations"][:]
        assert obs.shape == (5, 4)  # observation only, T rows per episode (3 + 2)
        np.testing.assert_array_equal(obs[0], [0, 1, 2, 3])
        np.testing.assert_array_equal(obs[2], [8, 9, 10, 11])
        np.testing.assert_array_equal(nxt[2], [12, 13, 14, 15])  # the dropped T+1-th row
        np.testing.assert_array_equal(obs[3], [100, 101, 102, 103])
        np.testing.assert_array_equal(nxt[4], [108, 109, 110, 111])
        np.testing.assert_array_equal(f["rewards"][:], [0, 1, 2, 100, 101])
        np.testing.assert_array_equal(f["terminals"][:], [0, 0, 0, 0, 0])
        # episode 0 truncated at its end; episode 1 has no flag there, so it gets one
        np.testing.assert_array_equal(f["timeouts"][:], [0, 0, 1, 0, 1])
        np.testing.assert_allclose(f["infos/goal"][:, 0], [0.5] * 3 + [100.5] * 2)
        np.testing.assert_allclose(f["actions"][:, 0], [0, 0, 0, 0.1, 0.1])
        a = dict(f.attrs)
    assert a["obs_keys"] == "observation" and a["env_id"] == "PointMaze_UMaze-v3"
    assert (a["ref_min_score"], a["ref_max_score"]) == (2.0, 40.0) and a["source"] == "minari"


def test_minari_to_d4rl_generic_dict_is_sorted_concat(tmp_path):
    eps = [
        {
            "observations": {
                "b": np.array([[1.0], [2.0], [3.0]]),
                "a": np.array([[10.0, 11.0], [20.0, 21.0], [30.0, 31.0]]),
            },
            "actions": np.zeros((2, 1)),
            "rewards": np.array([1.0, 2.0]),
            "terminations": np.array([False, True]),
            "truncations": np.array([False, False]),
        }
    ]
    ds = write_minari(str(tmp_path / "m"), "test/thing-v0", eps, {"env_spec": None})
    out = sources.minari_to_d4rl(ds, str(tmp_path / "out.hdf5"))
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["observations"][:], [[10, 11, 1], [20, 21, 2]])
        np.testing.assert_array_equal(f["next_observations"][1], [30, 31, 3])
        np.testing.assert_array_equal(f["terminals"][:], [0, 1])
        np.testing.assert_array_equal(f["timeouts"][:], [0, 0])
        assert f.attrs["obs_keys"] == "a,b" and "env_id" not in f.attrs


def test_preference_order(env_dirs, fake_recipes, capsys):
    d = str(env_dirs)
    # only the recipe: rebuilt
    assert data.resolve("maze2d-umaze", data_dir=d, progress=False).origin == "rebuilt"
    # a local Minari dataset beats the rebuilt file; converted once to the cache
    write_minari(
        os.environ["MINARI_DATASETS_PATH"],
        "D4RL/pointmaze/umaze-v2",
        pointmaze_episodes(),
        {"ref_min_score": 2.0, "ref_max_score": 40.0},
    )
    src = data.resolve("maze2d-umaze-v1", data_dir=d, progress=False)
    assert src.origin == "minari" and src.path == os.path.join(
        d, "cache", "D4RL_pointmaze_umaze-v2.hdf5"
    )
    assert (src.ref_min, src.ref_max, src.n_transitions) == (2.0, 40.0, 5)
    mtime = os.path.getmtime(src.path)
    assert data.resolve("maze2d-umaze", data_dir=d, progress=False).path == src.path
    assert os.path.getmtime(src.path) == mtime  # not converted again
    # a real D4RL file beats both
    official = write_d4rl(
        os.path.join(d, "maze2d-umaze-sparse-v1.hdf5"), tiny_arrays(n=12, obs_dim=4)
    )
    src = data.resolve("maze2d-umaze", data_dir=d, progress=False)
    assert (src.origin, src.path, src.n_transitions) == ("d4rl", official, 12)
    assert (src.ref_min, src.ref_max) == (23.85, 161.86) and "D4RL constants" in src.ref_note
    assert "origin d4rl" in src.describe()
    # env conventions follow the origin: D4RL coordinates only for D4RL's file
    assert src.make_env() == ("env", "maze2d", "maze2d-umaze", {"d4rl_coords": True})
    rebuilt = data.resolve(os.path.join(d, "maze2d-umaze-rebuilt.hdf5"), progress=False)
    assert rebuilt.origin == "rebuilt" and rebuilt.make_env() == (
        "env",
        "maze2d",
        "maze2d-umaze",
        {},
    )


def test_d4rl_file_preferred_for_locomotion_and_by_id_name(env_dirs, fake_recipes):
    d = str(env_dirs)
    write_d4rl(os.path.join(d, "hopper-medium-rebuilt.hdf5"), tiny_arrays(n=10))
    p = write_d4rl(
        os.path.join(d, "hopper-medium-v2.hdf5"), tiny_arrays(n=11)
    )  # named by its D4RL id
    src = data.resolve("hopper_medium", data_dir=d, progress=False)
    assert (src.origin, src.path, src.n_transitions) == ("d4rl", p, 11)
    assert not [c for c in fake_recipes if c[0] == "build"]


def test_broken_d4rl_file_is_reported_not_skipped(env_dirs, fake_recipes):
    (env_dirs / "walker2d_medium-v2.hdf5").write_bytes(b"\0" * 100)
    with pytest.raises(ValueError) as e:
        data.resolve("walker2d-medium", data_dir=str(env_dirs), progress=False)
    assert "walker2d_medium-v2.hdf5" in str(e.value) and "not an HDF5 file" in str(e.value)


def test_adroit_found_as_d4rl_file_and_as_minari(env_dirs):
    d = str(env_dirs)
    write_d4rl(os.path.join(d, "door-human-v1.hdf5"), tiny_arrays(n=8, obs_dim=39, act_dim=28))
    src = data.resolve("door-human-v1", data_dir=d, progress=False)
    assert (src.origin, src.family, src.env_id) == ("d4rl", "adroit", "AdroitHandDoor-v1")
    eps = [
        {
            "observations": np.zeros((4, 45)),
            "actions": np.zeros((3, 24)),
            "rewards": np.ones(3),
            "terminations": np.zeros(3, bool),
            "truncations": np.array([0, 0, 1], bool),
        }
    ]
    write_minari(
        os.environ["MINARI_DATASETS_PATH"],
        "D4RL/pen/human-v2",
        eps,
        {
            "env_spec": json.dumps({"id": "AdroitHandPen-v1"}),
            "ref_min_score": 0.0,
            "ref_max_score": 1.0,
        },
    )
    src = data.resolve("pen-human", data_dir=d, progress=False)
    assert src.origin == "minari" and src.n_transitions == 3
    assert (src.ref_min, src.ref_max) == (
        96.262799,
        3076.8331017826877,
    )  # D4RL's: eval uses D4RL's reward


def test_from_path(tmp_path):
    p = write_d4rl(
        str(tmp_path / "mine.hdf5"),
        tiny_arrays(n=6, obs_dim=4),
        {
            "ref_min_score": -1.0,
            "ref_max_score": 3.0,
            "env_id": "PointMaze_UMaze-v3",
            "obs_keys": "observation",
        },
    )
    src = data.from_path(p)
    assert (src.origin, src.name, src.ref_min, src.ref_max, src.n_transitions) == (
        "file",
        "mine",
        -1.0,
        3.0,
        6,
    )
    assert src.normalized(1.0) == 50.0
    env = src.make_env()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and env.observation_space.shape == (4,)
    env.close()
    assert data.from_path(p, env_id="none").make_env() is None
    bare = data.from_path(write_d4rl(str(tmp_path / "bare.hdf5"), tiny_arrays()))
    assert bare.ref_min is None and bare.normalized(5.0) is None and bare.make_env() is None
    assert data.resolve(p).origin == "file"  # a path given to resolve
    assert "rebuilt" not in src.describe()
    # a rebuilt file copied elsewhere and given by path says what it is in every run's data line
    copy = write_d4rl(
        str(tmp_path / "copy.hdf5"),
        tiny_arrays(n=6, obs_dim=4),
        {"source": "rebuilt", "ref_min_score": -1.0, "ref_max_score": 3.0},
    )
    told = data.from_path(copy)
    assert (
        told.origin == "file" and "rebuilt by data/'s recipes, not D4RL's data" in told.describe()
    )


# ---------------------------------------------------------------------------
# Minari cache: keyed by its source file
# ---------------------------------------------------------------------------
UMAZE = "D4RL/pointmaze/umaze-v2"
UMAZE_CACHE = "D4RL_pointmaze_umaze-v2.hdf5"


def count_conversions(monkeypatch):
    """Wrap sources.minari_to_d4rl; returns the list of its calls."""
    calls, real = [], sources.minari_to_d4rl
    monkeypatch.setattr(sources, "minari_to_d4rl", lambda *a: calls.append(a) or real(*a))
    return calls


def cache_rewards(path):
    with h5py.File(path, "r") as f:
        return f["rewards"][:].tolist()


def test_minari_cache_not_served_for_the_same_id_under_another_root(
    env_dirs, tmp_path, monkeypatch
):
    d = str(env_dirs)
    root_a, root_b = str(tmp_path / "minari_a"), str(tmp_path / "minari_b")
    write_minari(root_a, UMAZE, pointmaze_episodes())  # 5 steps, rewards 0 1 2 100 101
    ds_b = write_minari(
        root_b, UMAZE, pointmaze_episodes()[1:]
    )  # 2 steps, rewards 100 101; older than A's cache
    monkeypatch.setenv("MINARI_DATASETS_PATH", root_a)
    src = data.resolve("maze2d-umaze", data_dir=d, progress=False)
    assert src.n_transitions == 5 and cache_rewards(src.path) == [0, 1, 2, 100, 101]
    monkeypatch.setenv("MINARI_DATASETS_PATH", root_b)
    src_b = data.resolve("maze2d-umaze", data_dir=d, progress=False)
    assert src_b.path == src.path == os.path.join(d, "cache", UMAZE_CACHE)
    assert src_b.n_transitions == 2 and cache_rewards(src_b.path) == [100, 101]
    assert data._read_attrs(src_b.path)["minari_dir"] == os.path.abspath(ds_b)


def test_minari_cache_reconverted_when_a_copy_keeps_the_mtime(env_dirs, tmp_path):
    ds = write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    main = os.path.join(ds, "data", "main_data.hdf5")
    src = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    assert src.n_transitions == 5
    other = write_minari(str(tmp_path / "elsewhere"), UMAZE, pointmaze_episodes()[:1])  # 3 steps
    before = os.stat(main)
    shutil.copyfile(os.path.join(other, "data", "main_data.hdf5"), main)
    os.utime(main, ns=(before.st_atime_ns, before.st_mtime_ns))  # as cp -p / rsync -a leave it
    after = os.stat(main)
    assert after.st_mtime_ns == before.st_mtime_ns < os.stat(src.path).st_mtime_ns
    assert after.st_size != before.st_size
    src = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    assert src.n_transitions == 3 and cache_rewards(src.path) == [0, 1, 2]


def test_minari_cache_reused_while_the_source_is_unchanged(env_dirs, monkeypatch):
    ds = write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    calls = count_conversions(monkeypatch)
    paths = {
        data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False).path for _ in range(3)
    }
    assert len(calls) == 1 and paths == {os.path.join(str(env_dirs), "cache", UMAZE_CACHE)}
    main, meta = (os.path.join(ds, "data", f) for f in ("main_data.hdf5", "metadata.json"))
    key = json.loads(data._read_attrs(paths.pop())["source_key"])
    assert key == {
        f: [os.path.abspath(p), os.stat(p).st_size, os.stat(p).st_mtime_ns]
        for f, p in (("main_data.hdf5", main), ("metadata.json", meta))
    }


@pytest.mark.parametrize("damage", ["no key", "key of another file", "not HDF5"])
def test_minari_cache_without_its_key_is_converted_again(env_dirs, monkeypatch, damage):
    write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    cache = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False).path
    if damage == "not HDF5":
        with open(cache, "w") as fh:
            fh.write("half a copy")
    else:
        with h5py.File(cache, "a") as f:
            if damage == "no key":  # a cache made before caches were keyed
                del f.attrs["source_key"]
            else:
                f.attrs["source_key"] = '{"main_data.hdf5": ["/elsewhere/main_data.hdf5", 1, 2]}'
    calls = count_conversions(monkeypatch)
    src = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    assert len(calls) == 1 and src.n_transitions == 5 and "source_key" in data._read_attrs(cache)


def _write_text(main):
    with open(main, "w") as fh:
        fh.write("<html>503 Service Unavailable</html>\n")


def _truncate(main):
    with open(main, "r+b") as fh:
        fh.truncate(os.path.getsize(main) // 2)


def _edit(path_in_file, value=None):
    def edit(main):
        with h5py.File(main, "a") as f:
            if value is None:
                del f[path_in_file]
            else:
                ds, idx = path_in_file
                f[ds][idx] = value

    return edit


# (how the dataset is broken, what the message must say); episode_1 has T = 2 steps.
MALFORMED = {
    "text file": (_write_text, "main_data.hdf5: not an HDF5 file"),
    "truncated": (_truncate, "main_data.hdf5: not a readable HDF5 file"),
    **{
        f"no {k}": (_edit(f"episode_1/{k}"), f"episode_1 lacks '{k}'")
        for k in sources.MINARI_EPISODE_KEYS
    },
    "NaN observation": (
        _edit(("episode_1/observations/observation", (1, 2)), np.nan),
        "episode_1 has NaN/inf in observations (1 of 3 rows, first at step 1)",
    ),
    "inf action": (
        _edit(("episode_1/actions", (0, 0)), np.inf),
        "episode_1 has NaN/inf in actions (1 of 2 rows, first at step 0)",
    ),
    "NaN reward": (
        _edit(("episode_1/rewards", 1), np.nan),
        "episode_1 has NaN/inf in rewards (1 of 2 rows, first at step 1)",
    ),
    "-inf reward": (
        _edit(("episode_1/rewards", 0), -np.inf),
        "episode_1 has NaN/inf in rewards (1 of 2 rows, first at step 0)",
    ),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_minari_dataset_one_clear_line_and_no_cache(env_dirs, case):
    breaker, problem = MALFORMED[case]
    ds = write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    main = os.path.join(ds, "data", "main_data.hdf5")
    breaker(main)
    with pytest.raises(ValueError) as e:
        data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(main + ": ")
    assert problem in msg
    assert (
        f"re-download it with `minari download {UMAZE}`" in msg and f"delete the folder {ds}" in msg
    )
    assert [
        f for _, _, files in os.walk(str(env_dirs)) for f in files
    ] == []  # no cache, no temporary file


def test_malformed_minari_dataset_removes_the_old_cache(env_dirs):
    ds = write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    main = os.path.join(ds, "data", "main_data.hdf5")
    cache = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False).path
    _edit("episode_0/terminations")(main)
    st = os.stat(main)
    os.utime(
        main, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9)
    )  # the edit's mtime, whatever the clock's grain
    with pytest.raises(ValueError, match="episode_0 lacks 'terminations'"):
        data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    assert not os.path.exists(cache) and os.listdir(os.path.dirname(cache)) == []


def test_minari_metadata_not_json_is_one_clear_line(env_dirs):
    ds = write_minari(os.environ["MINARI_DATASETS_PATH"], UMAZE, pointmaze_episodes())
    meta = os.path.join(ds, "data", "metadata.json")
    with open(meta, "w") as fh:
        fh.write('{"dataset_id": ')
    with pytest.raises(ValueError) as e:
        data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(meta + ": not valid JSON")
    assert f"minari download {UMAZE}" in msg
    assert [f for _, _, files in os.walk(str(env_dirs)) for f in files] == []


# ---------------------------------------------------------------------------
# stale temporary files (<path>.tmp-<PID> of writers killed with kill -9)
# ---------------------------------------------------------------------------
def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    with pytest.raises(ProcessLookupError):
        os.kill(p.pid, 0)
    return p.pid


def touch(*paths):
    for p in paths:
        with open(p, "w") as fh:
            fh.write("partial")


def test_write_d4rl_removes_tmp_of_a_dead_writer_only(tmp_path):
    p = str(tmp_path / "x.hdf5")
    dead = dead_pid()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        keep = [
            f"{p}.tmp-{live.pid}",
            f"{p}.tmp-abc",
            f"{p}.tmp-{dead}.part",
            f"{p}.tmp-",
            f"{p}.tmp--{dead}",
            str(tmp_path / f"y.hdf5.tmp-{dead}"),
            str(tmp_path / "x.hdf5.bak"),
        ]
        touch(f"{p}.tmp-{dead}", *keep)
        write_d4rl(p, tiny_arrays(n=4))
    finally:
        live.kill()
        live.wait()
    assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(f) for f in keep + [p])
    assert data.validate_h5(p)["n"] == 4


def test_remove_stale_tmp_keeps_a_live_process_and_unrelated_files(tmp_path):
    p = str(tmp_path / "ckpt.pt")
    dead = dead_pid()
    keep = [
        p,
        f"{p}.tmp-{os.getpid()}",
        f"{p}.tmp-0",
        f"{p}.tmp-{dead}x",
        f"{p}.tmp-{10**30}",
        str(tmp_path / f"ckpt.pt.tmp-{dead}.tmp"),
        str(tmp_path / f"other.pt.tmp-{dead}"),
    ]
    touch(f"{p}.tmp-{dead}", *keep)
    os.mkdir(f"{p}.tmp-{dead_pid()}")  # a folder of that name is not a writer's file
    assert remove_stale_tmp(p) == [f"{p}.tmp-{dead}"]
    assert all(os.path.exists(f) for f in keep) and len(os.listdir(tmp_path)) == len(keep) + 1
    assert remove_stale_tmp(p) == []
    assert remove_stale_tmp(str(tmp_path / "no_such_folder" / "ckpt.pt")) == []


def test_remove_stale_tmp_takes_permission_error_as_alive(tmp_path, monkeypatch):
    p = str(tmp_path / "ckpt.pt")
    touch(f"{p}.tmp-4242")

    def kill(pid, sig):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "kill", kill)
    assert remove_stale_tmp(p) == [] and os.path.exists(f"{p}.tmp-4242")


def test_write_atomic_replaces_the_file_whole_and_clears_a_dead_writers_copy(tmp_path):
    """Text and bytes both land as given; the file is replaced, not appended to; a dead writer's
    <path>.tmp-<PID> is removed and this writer leaves none of its own."""
    p = str(tmp_path / "log.csv")
    touch(f"{p}.tmp-{dead_pid()}")
    assert data.write_atomic(p, "step,bc\r\n1,0.5\r\n") == p
    assert open(p, "rb").read() == b"step,bc\r\n1,0.5\r\n"
    data.write_atomic(p, b"\x00\x01")
    assert open(p, "rb").read() == b"\x00\x01" and os.listdir(tmp_path) == ["log.csv"]


def test_io_module_imports_no_torch():
    code = (
        "import sys, data._io; assert callable(data._io.remove_stale_tmp); "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


# ---------------------------------------------------------------------------
# download, against a local HTTP server
# ---------------------------------------------------------------------------
@pytest.fixture
def http_root(tmp_path):
    root = tmp_path / "www"
    root.mkdir()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    yield root, f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()


def leftovers(d):
    return sorted(os.listdir(d)) if os.path.isdir(d) else []


def test_download_ok(tmp_path, http_root):
    root, base = http_root
    write_d4rl(str(root / "served.hdf5"), tiny_arrays(n=9))
    dest_dir = str(tmp_path / "dl")
    p = sources.download("hopper-medium", dest_dir, url=base + "served.hdf5", progress=False)
    assert p == os.path.join(dest_dir, "hopper_medium-v2.hdf5")
    assert data.validate_h5(p)["n"] == 9 and leftovers(dest_dir) == ["hopper_medium-v2.hdf5"]


def test_resolve_download_true_uses_the_file(env_dirs, http_root, monkeypatch, fake_recipes):
    root, base = http_root
    write_d4rl(str(root / "x.hdf5"), tiny_arrays(n=9))
    real = sources.download
    monkeypatch.setattr(
        sources,
        "download",
        lambda name, d, progress=True: real(name, d, url=base + "x.hdf5", progress=False),
    )
    src = data.resolve("hopper-medium", data_dir=str(env_dirs), download=True, progress=False)
    assert src.origin == "d4rl" and src.path == str(env_dirs / "hopper_medium-v2.hdf5")
    assert not [c for c in fake_recipes if c[0] == "build"]


def test_download_removes_tmp_of_a_dead_download(tmp_path, http_root):
    root, base = http_root
    write_d4rl(str(root / "served.hdf5"), tiny_arrays(n=9))
    dest_dir = tmp_path / "dl"
    dest_dir.mkdir()
    touch(str(dest_dir / f"hopper_medium-v2.hdf5.tmp-{dead_pid()}"))
    sources.download("hopper-medium", str(dest_dir), url=base + "served.hdf5", progress=False)
    assert leftovers(str(dest_dir)) == ["hopper_medium-v2.hdf5"]


def test_download_404_leaves_nothing(tmp_path, http_root):
    _, base = http_root
    dest_dir = str(tmp_path / "dl")
    with pytest.raises(sources.DownloadError) as e:
        sources.download("maze2d-umaze", dest_dir, url=base + "missing.hdf5", progress=False)
    msg = str(e.value)
    assert "404" in msg and "without --download" in msg and "rebuilt" in msg
    assert os.path.join(dest_dir, "maze2d-umaze-sparse-v1.hdf5") in msg
    assert leftovers(dest_dir) == []


def test_download_unreachable_host(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    dest_dir = str(tmp_path / "dl")
    with pytest.raises(sources.DownloadError) as e:
        sources.download(
            "pen-human",
            dest_dir,
            url=f"http://127.0.0.1:{port}/pen-human-v1.hdf5",
            timeout=5,
            progress=False,
        )
    msg = str(e.value)
    assert "unreachable" in msg and "cannot be rebuilt" in msg and "D4RL/pen/human-v2" in msg
    assert os.path.join(dest_dir, "pen-human-v1.hdf5") in msg
    assert leftovers(dest_dir) == []


def test_download_of_a_non_hdf5_page_leaves_nothing(tmp_path, http_root):
    root, base = http_root
    (root / "page.html").write_text("<html>moved</html>")
    dest_dir = str(tmp_path / "dl")
    with pytest.raises(sources.DownloadError) as e:
        sources.download("hopper-medium", dest_dir, url=base + "page.html", progress=False)
    assert "not a valid D4RL file" in str(e.value) and leftovers(dest_dir) == []


# ---------------------------------------------------------------------------
# Adroit wrapper, on the real gymnasium-robotics envs
# ---------------------------------------------------------------------------
def _env_has_plus_sign(env) -> bool:
    """Does the installed v1 env add +0.1*distance (the sign slip) rather than D4RL's -0.1?"""
    return "reward = 0.1 * np.linalg.norm(palm_pos" in inspect.getsource(type(env.unwrapped).step)


@pytest.mark.parametrize("name", ["door-human", "hammer-cloned"])
def test_adroit_reward_correction(name):
    import gymnasium as gym

    wrapped = sources.adroit_env(name)
    raw = gym.make(wrapped.unwrapped.spec.id)
    wrapped.reset(seed=3)
    raw.reset(seed=3)
    factor = -0.2 if _env_has_plus_sign(raw) else 0.0
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, size=wrapped.action_space.shape)
        obs, r, term, trunc, info = wrapped.step(a)
        obs_raw, r_raw, *_ = raw.step(a)
        np.testing.assert_allclose(obs, obs_raw)  # same simulation
        assert info["env_reward"] == pytest.approx(r_raw)
        if name.startswith("door"):
            dist = np.linalg.norm(obs[35:38])  # obs 35:38 = palm - handle
        else:
            dist = np.linalg.norm(obs[33:36] - obs[36:39])  # palm position, hammer position
        u = raw.unwrapped
        palm = u.data.site_xpos[u.grasp_site_id if name.startswith("door") else u.S_grasp_site_id]
        other = (
            u.data.site_xpos[u.handle_site_id]
            if name.startswith("door")
            else u.data.xpos[u.obj_body_id]
        )
        assert dist == pytest.approx(np.linalg.norm(palm - other))  # the env's own distance
        assert r - r_raw == pytest.approx(factor * dist, abs=1e-9)
        assert not term
    assert wrapped.spec.max_episode_steps == 200


def test_pen_horizon_100_and_drop_terminates():
    env = sources.adroit_env("pen-human-v1")
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    for t in range(1, 101):
        _, _, term, trunc, _ = env.step(zero)  # the hand holds the pen still
        assert not term
        assert trunc == (t == 100)
    env.reset(seed=0)
    u = env.unwrapped
    qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()
    qpos[24] += 0.2  # pen slide joint OBJTx moves the pen along world -z: from z 0.25 to 0.05
    u.set_state(qpos, qvel)
    _, r, term, trunc, info = env.step(zero)
    assert u.data.xpos[u.obj_body_id][2] < sources.PEN_DROP_Z
    assert term and not trunc and r == info["env_reward"]  # pen's reward is D4RL's already


def test_rebuilt_file_storing_d4rl_constants_is_labelled_as_such(env_dirs, fake_recipes):
    i = data.info("walker2d-expert")
    write_d4rl(
        str(env_dirs / "walker2d-expert-rebuilt.hdf5"),
        tiny_arrays(),
        {"ref_min_score": i.ref_min, "ref_max_score": i.ref_max, "env_id": "Walker2d-v5"},
    )
    src = data.resolve("walker2d-expert", data_dir=str(env_dirs), progress=False)
    assert src.ref_note == "D4RL constants; approximate on Walker2d-v5"
    assert src.make_env() == ("env", "locomotion", "walker2d-expert", {})


# ---------------------------------------------------------------------------
# build ids
# ---------------------------------------------------------------------------
def test_a_build_is_its_arrays_in_any_file_and_one_value_changes_it(env_dirs, fake_recipes):
    """The same arrays give the same build id whether a recipe wrote them with its attrs or a file
    of an older writer holds them with none and an extra key; a rebuilt file, a D4RL file and a
    --dataset file of them resolve to it. One float nudged to its next value, a row past the first
    16 MB block of observations, two rows swapped, one terminal or one timeout flipped, or the
    same bytes cut into arrays of other widths give another."""
    d = str(env_dirs)
    arrays = tiny_arrays(n=(1 << 20) + 3, obs_dim=4)  # 16 MB of observations and 3 rows more
    ours = write_d4rl(os.path.join(d, "mine.hdf5"), arrays, {"source": "rebuilt", "seed": 0})
    old = os.path.join(d, "hopper-medium-rebuilt.hdf5")
    with h5py.File(old, "w") as f:  # no attrs at all, and a key the build leaves out
        for k, v in arrays.items():
            f[k] = v
        f["infos/qpos"] = np.ones((len(arrays["rewards"]), 2), np.float32)
    build = data.build_id(ours)
    assert len(build) == 12 and set(build) <= set("0123456789abcdef")
    assert data.build_id(old) == build
    shutil.copy(old, os.path.join(d, "hopper_medium-v2.hdf5"))
    rebuilt = data.resolve(old, progress=False)
    official = data.resolve("hopper-medium", data_dir=d, progress=False)
    plain = data.from_path(ours)
    assert (rebuilt.origin, official.origin, plain.origin) == ("rebuilt", "d4rl", "file")
    assert rebuilt.build == official.build == plain.build == build
    changed = []
    for k, row, col in (("rewards", 3, None), ("observations", -1, 2)):
        other = {key: v.copy() for key, v in arrays.items()}
        at = (row,) if col is None else (row, col)
        other[k][at] = np.nextafter(other[k][at], np.float32(np.inf))
        changed.append(data.build_id(write_d4rl(os.path.join(d, f"{k}.hdf5"), other)))
    swapped = {key: v.copy() for key, v in arrays.items()}
    swapped["actions"][[0, 1]] = swapped["actions"][[1, 0]]
    changed.append(data.build_id(write_d4rl(os.path.join(d, "swapped.hdf5"), swapped)))
    # where episodes end is part of the data: one terminal or one timeout flipped is another build
    for k in ("terminals", "timeouts"):
        other = {key: v.copy() for key, v in arrays.items()}
        other[k][0] = not other[k][0]
        changed.append(data.build_id(write_d4rl(os.path.join(d, f"{k}.hdf5"), other)))
    assert len({build, *changed}) == 6
    # the same bytes cut into other arrays: observations a column wider, actions one narrower
    small = tiny_arrays(n=6, obs_dim=4, act_dim=2)
    stream = np.concatenate([small["observations"].ravel(), small["actions"].ravel()])
    moved = dict(small, observations=stream[:30].reshape(6, 5), actions=stream[30:].reshape(6, 1))
    ids = [
        data.build_id(write_d4rl(os.path.join(d, f"{i}.hdf5"), a))
        for i, a in enumerate((small, moved))
    ]
    assert ids[0] != ids[1]


def test_every_description_names_its_build(env_dirs, fake_recipes):
    """describe() ends with the build, which build_in reads back; a Source of a checkpoint written
    before builds were recorded (no build key) loads, and its line says so and gives build_in ""."""
    src = data.resolve("maze2d-umaze", data_dir=str(env_dirs), progress=False)
    line = src.describe()
    assert line.endswith(f", build {src.build}") and data.build_in(line) == src.build
    before = {k: v for k, v in dataclasses.asdict(src).items() if k != "build"}
    old = data.Source(**before)
    assert old.build == "" and old.describe().endswith(", build not recorded")
    assert data.build_in(old.describe()) == "" and data.build_in("maze2d-umaze") == ""
