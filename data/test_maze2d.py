"""Tests of data/maze2d.py: planner, controller, frames, the rebuilt stream, the eval env."""

import os
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from data import maze2d as m  # noqa: E402

# 5x5, one wall in the middle: two shortest paths of 4 moves from (1, 1) to (3, 3)
RING = np.array([[c == "#" for c in row] for row in ("#####", "#OOO#", "#O#O#", "#OOO#", "#####")])


def test_maps_are_gymnasium_robotics_maps():
    """D4RL's open/umaze/medium/large strings have the walls of gymnasium-robotics' maps."""
    from gymnasium_robotics.envs.maze import maps

    for key, pm in (
        ("open", maps.OPEN),
        ("umaze", maps.U_MAZE),
        ("medium", maps.MEDIUM_MAZE),
        ("large", maps.LARGE_MAZE),
    ):
        assert np.array_equal(m.MAZES[key].walls, np.array(pm) == 1), key
    assert [m.MAZES[k].goal_cell for k in m.MAZES] == [(2, 3), (1, 1), (6, 6), (7, 9)]
    assert m.MAZES["open"].shape == (5, 7)


def test_q_iteration_hand_worked_values():
    """γ = .99, 50 sweeps. (1,1) is 4 moves from (3,3); V_k(d) = γ^d (1 − γ^(k−d)) / (1 − γ).
    Q(target, NOOP) = (1 − γ^50)/(1 − γ) = 39.49939; Q((1,1), DOWN → (1,2), d=3) = γ^4 (1 − γ^46)/(1 − γ)
    = 35.55899; Q((1,1), NOOP) = Q((1,1), UP: blocked) = γ^5 (1 − γ^45)/(1 − γ) = 34.59840."""
    Q = m.q_iteration(RING, (3, 3))
    assert Q[3 * 5 + 3, 0] == pytest.approx(39.49939, abs=1e-5)
    s = 1 * 5 + 1
    assert Q[s, 2] == pytest.approx(35.55899, abs=1e-5) and Q[s, 4] == pytest.approx(
        35.55899, abs=1e-5
    )
    assert Q[s, 0] == pytest.approx(34.59840, abs=1e-5) and Q[s, 1] == pytest.approx(
        34.59840, abs=1e-5
    )


def test_greedy_path_hand_worked_and_jitter():
    """Tie DOWN (col+1) vs RIGHT (row+1) at (1,1): argmax keeps DOWN (index 2), so the path goes
    (1,2) (1,3) then row-wise (2,3) (3,3). Jitter: non-final waypoints in [cell − 0.2, cell]."""
    wps = m.plan_waypoints(RING, (1, 1), (3, 3))
    assert wps.tolist() == [[1, 2], [1, 3], [2, 3], [3, 3]]
    j = m.plan_waypoints(RING, (1, 1), (3, 3), rng=np.random.default_rng(0))
    d = wps - j
    assert np.all((d[:-1] > 0) & (d[:-1] < 0.2)) and np.all(d[-1] == 0)
    assert m.plan_waypoints(RING, (3, 3), (3, 3)).tolist() == [
        [3, 3]
    ]  # already there: one waypoint


def test_pd_controller_hand_numbers():
    """a = clip(10·(w − p) − v): w=(1, 2), p=(0.95, 2.1), v=(0.3, −0.4)
    → (0.5 − 0.3, −1 + 0.4) = (0.2, −0.6)."""
    assert m.pd_action(1.0, 2.0, 0.95, 2.1, 0.3, -0.4) == pytest.approx((0.2, -0.6))
    assert m.pd_action(3.0, -1.0, 0.0, 0.0, 0.0, 0.0) == (1.0, -1.0)  # saturates at ±1


def test_controller_advances_solves_and_keeps_plan_for_same_goal():
    """RING maze, start at the centre of (1,1) = PointMaze (−1, 1) → D4RL (0.8, 0.8) → start cell (1,1).
    Waypoint (1,2) is PointMaze (2 − 2.5 + .5 + .2, 2.5 − .5 − .2 − 1) = (0.2, 0.8);
    target (3,3) is (1.2, −1.2).
    A waypoint is passed only within 0.1 of it AND after a step that moved < 0.1 (D4RL)."""
    ring = m.Maze(
        "ring", "PointMaze_UMaze-v3", ("#####", "#OOO#", "#O#O#", "#OOO#", "#####"), 50, 100
    )
    c = m.WaypointController(ring, rng=None)
    c.set_goal((3, 3), -1.0, 1.0)
    assert np.allclose(c.wps, [[0.2, 0.8], [1.2, 0.8], [1.2, -0.2], [1.2, -1.2]])
    assert (
        c.act(0.15, 0.8, 0.0, 0.0) == pytest.approx((0.5, 0.0, False)) and c.idx == 0
    )  # moved 0.95
    assert c.act(0.15, 0.8, 0.0, 0.0) == pytest.approx((0.5, 0.0, False)) and c.idx == 1
    assert c.act(1.15, -1.2, 0.0, 0.0) == pytest.approx(
        (0.5, 1.0, False)
    )  # towards (1.2, 0.8), clipped
    assert c.act(1.15, -1.2, 0.0, 0.0) == pytest.approx(
        (0.5, 0.0, True)
    )  # solved: towards the target
    wps = c.wps
    c.set_goal((3, 3), -1.0, -1.0)  # same goal cell: D4RL keeps the plan
    assert c.wps is wps and c.idx == 1
    c.set_goal((1, 1), 1.2, -1.2)
    assert np.allclose(c.wps[-1], [-0.8, 0.8]) and c.idx == 0


def test_frames_cell_centre_and_round_trip():
    """umaze (H = W = 5): centre of cell (1,1) is (1 + .5 − 2.5, 2.5 − 1 − .5) = (−1, 1) in PointMaze,
    D4RL qpos (2.5 − .5 − .2 − 1, −1 + 2.5 − .5 − .2) = (0.8, 0.8); D4RL's target (1,1) is (−0.8, 0.8)."""
    shape = (5, 5)
    assert m.cell_center((1, 1), shape).tolist() == [-1.0, 1.0]
    assert m.pm_to_d4rl_xy([-1.0, 1.0], shape) == pytest.approx([0.8, 0.8])
    assert m.d4rl_to_pm_xy([1.0, 1.0], shape) == pytest.approx([-0.8, 0.8])
    assert m.MAZES["umaze"].eval_goal == pytest.approx([-0.8, 0.8])
    # moving east (+x, along columns) is +q_y in D4RL; moving north (+y) is −q_x (rows count down)
    assert m.pm_to_d4rl_vec([1.0, 0.0]).tolist() == [0.0, 1.0]
    assert m.pm_to_d4rl_vec([0.0, 1.0]).tolist() == [-1.0, 0.0]
    obs = np.random.default_rng(0).normal(size=(7, 4))
    for sh in ((5, 7), (9, 12)):
        assert np.allclose(m.d4rl_to_pm_obs(m.pm_to_d4rl_obs(obs, sh), sh), obs, atol=1e-12)
        assert np.allclose(m.pm_to_d4rl_obs(m.d4rl_to_pm_obs(obs, sh), sh), obs, atol=1e-12)


def test_fast_physics_step_equals_pointmaze_step():
    """physics_step (used for the stream) gives bit-identical states to PointEnv.step, |v| clip included."""
    kw = dict(maze_map=m.MAZES["open"].pm_map(), continuing_task=True, reset_target=False)
    a_env, b_env = (gym.make("PointMaze_Open-v3", **kw).unwrapped for _ in range(2))
    a_env.reset(seed=1)
    b_env.reset(seed=1)
    rng, vmax = np.random.default_rng(0), 0.0
    for t in range(300):
        u = (
            np.array([1.0, -1.0]) if t < 60 else rng.uniform(-1, 1, 2)
        )  # full push first: |v| reaches 5
        m.physics_step(a_env.model, a_env.data, float(u[0]), float(u[1]))
        b_env.point_env.step(u)
        assert np.array_equal(a_env.data.qpos, b_env.data.qpos) and np.array_equal(
            a_env.data.qvel, b_env.data.qvel
        )
        vmax = max(vmax, np.abs(b_env.data.qvel).max())
    assert vmax > 5.0  # the velocity clip was exercised


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("maze2d")
    out = {}
    for name in ("maze2d-umaze", "maze2d-umaze-dense"):
        path = m.build(
            name, str(d / f"{name}.hdf5"), n_steps=2000, seed=3, progress=False, ref_episodes=2
        )
        with h5py.File(path, "r") as f:
            out[name] = (
                {
                    k: f[k][()]
                    for k in ("observations", "actions", "rewards", "terminals", "timeouts")
                }
                | {k: f["infos"][k][()] for k in ("goal", "qpos", "qvel")},
                dict(f.attrs),
            )
    return out


def test_tiny_build_layout(tiny):
    arr, attrs = tiny["maze2d-umaze"]
    shapes = {
        "observations": (2000, 4),
        "actions": (2000, 2),
        "rewards": (2000,),
        "terminals": (2000,),
        "timeouts": (2000,),
        "goal": (2000, 2),
        "qpos": (2000, 2),
        "qvel": (2000, 2),
    }
    for k, shp in shapes.items():
        assert arr[k].shape == shp, k
        assert arr[k].dtype == (np.bool_ if k in ("terminals", "timeouts") else np.float32), k
    assert not arr["terminals"].any() and arr["timeouts"].sum() >= 5
    assert np.array_equal(arr["observations"], np.concatenate([arr["qpos"], arr["qvel"]], 1))
    assert np.abs(arr["actions"]).max() <= 1.0
    assert (
        attrs["source"] == "rebuilt"
        and attrs["recipe"] == "d4rl-maze2d-planner"
        and attrs["coords"] == "pointmaze"
    )
    assert (
        attrs["seed"] == 3
        and attrs["horizon"] == 300
        and attrs["ref_max_score"] > attrs["ref_min_score"]
    )
    assert np.allclose(attrs["eval_goal"], [-0.8, 0.8])


def test_tiny_build_goals_change_exactly_at_timeouts(tiny):
    """The moving goal changes right after each timeout and never elsewhere; a timeout short of the
    horizon is a reached goal: xy within 0.1 of the target, which is within 0.1·√2 of the noisy goal."""
    arr, _ = tiny["maze2d-umaze"]
    changed = np.any(arr["goal"][1:] != arr["goal"][:-1], axis=1)
    assert np.array_equal(changed, arr["timeouts"][:-1])
    ends = np.nonzero(arr["timeouts"])[0]
    lengths = np.diff(np.r_[-1, ends])
    assert lengths.max() <= 300
    reached = ends[lengths < 300]
    assert len(reached) and np.all(
        np.linalg.norm(arr["qpos"][reached] - arr["goal"][reached], axis=1) < 0.25
    )


def test_tiny_build_rewards_relabelled_on_fixed_goal(tiny):
    """Sparse = 1[‖xy − g‖ ≤ 0.5], dense = exp(−‖xy − g‖), g = (−0.8, 0.8) fixed;
    both files hold the same trajectories."""
    (sp, _), (de, _) = tiny["maze2d-umaze"], tiny["maze2d-umaze-dense"]
    d = np.linalg.norm(sp["observations"][:, :2].astype(np.float64) - [-0.8, 0.8], axis=1)
    assert np.array_equal(sp["rewards"], (d <= 0.5).astype(np.float32))
    assert np.array_equal(de["rewards"], np.exp(-d).astype(np.float32))
    for k in ("observations", "actions", "timeouts", "goal"):
        assert np.array_equal(sp[k], de[k]), k


def test_stream_marks_the_horizon_step():
    """open: horizon 150, so some goals are not reached in time; such an episode is exactly 150 rows."""
    arr = m.simulate(m.MAZES["open"], 3000, seed=0, progress=False)
    lengths = np.diff(np.r_[-1, np.nonzero(arr["timeouts"])[0]])
    assert lengths.max() == 150


def test_stream_is_deterministic():
    a = m.simulate(m.MAZES["medium"], 1500, seed=7, progress=False)
    b = m.simulate(m.MAZES["medium"], 1500, seed=7, progress=False)
    c = m.simulate(m.MAZES["medium"], 1500, seed=8, progress=False)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["observations"], c["observations"])


def test_eval_env_spaces_reward_and_horizon():
    env = m.make_env("maze2d-umaze-dense")
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    o1, _ = env.reset(seed=5)
    o2, _ = env.reset(seed=5)
    assert np.array_equal(o1, o2) and o1.dtype == np.float32
    rng = np.random.default_rng(0)
    for t in range(1, 301):
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
        assert r == pytest.approx(np.exp(-np.linalg.norm(obs[:2] - [-0.8, 0.8])), rel=1e-5)
        assert not term and trunc == (t == 300)
    sparse = m.make_env("maze2d-umaze")
    for seed in range(20):  # PointMaze never starts in the goal cell (the upper-left one)
        obs, _ = sparse.reset(seed=seed)
        assert np.linalg.norm(obs[:2] - m.cell_center((1, 1), (5, 5))) > 0.5
        obs, r, *_ = sparse.step([0.0, 0.0])
        assert r == float(np.linalg.norm(obs[:2] - [-0.8, 0.8]) <= 0.5)


def test_eval_env_d4rl_coords_drive_to_d4rl_goal():
    """A PD law written in D4RL's frame, towards D4RL's goal qpos (2, 3), reaches it through the
    d4rl_coords env: observations and actions are converted consistently."""
    env = m.make_env("maze2d-open", d4rl_coords=True)
    assert env.goal.tolist() == [2.0, 3.0]
    obs, _ = env.reset(seed=0)
    total = 0.0
    for _ in range(150):
        obs, r, *_ = env.step(m.pd_action(2.0, 3.0, *obs.tolist()))
        total += r
    assert np.linalg.norm(obs[:2] - [2.0, 3.0]) < 0.05 and total > 100


def test_reference_scores_order():
    lo, hi = m.reference_scores("maze2d-open", episodes=2)
    assert 0 <= lo < hi <= 150
    lo_d, hi_d = m.reference_scores("maze2d-open-dense-v0", episodes=2)
    assert lo_d < hi_d <= 150


def test_unknown_name_lists_valid_names():
    for bad in ("maze2d-tiny", "antmaze-umaze", "maze2d-umaze-sparse"):
        with pytest.raises(
            ValueError, match="valid names: maze2d-open, maze2d-open-dense, maze2d-umaze"
        ):
            m.make_env(bad)
    with pytest.raises(ValueError, match="maze2d-large-dense"):
        m.build("maze2d-huge", "/nonexistent/x.hdf5", n_steps=10)


def test_mazes_have_d4rls_sizes_and_horizons():
    """D4RL's Maze2D datasets: 1M steps on open and umaze, 2M on medium, 4M on large; episodes
    (and the eval env's time limit) of 150, 300, 600 and 800 steps (its max_episode_steps: v1,
    open's v0). The registry's horizon of every maze name, sparse or dense, is its maze's."""
    import data

    d4rl = {"open": (1_000_000, 150), "umaze": (1_000_000, 300)}
    d4rl |= {"medium": (2_000_000, 600), "large": (4_000_000, 800)}
    assert {k: (maze.n_steps, maze.horizon) for k, maze in m.MAZES.items()} == d4rl
    for k, (_, horizon) in d4rl.items():
        for name in (f"maze2d-{k}", f"maze2d-{k}-dense"):
            assert data.info(name).horizon == horizon, name


def test_build_refuses_to_replace_a_dataset(tmp_path, capsys):
    """`maze2d.py build --out FILE` where FILE exists stops before simulating anything, names the
    file and the way out, and leaves the file as it was: runs' rows name the build they used."""
    out = tmp_path / "maze2d-umaze-rebuilt.hdf5"
    out.write_bytes(b"a build")
    with pytest.raises(SystemExit):
        m.main(["build", "--name", "maze2d-umaze", "--out", str(out)])
    assert "already holds a dataset; give another --out, or delete it" in capsys.readouterr().err
    assert out.read_bytes() == b"a build"
