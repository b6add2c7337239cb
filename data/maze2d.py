"""D4RL's Maze2D datasets, rebuilt by D4RL's own recipe on gymnasium-robotics PointMaze v3.

    python data/maze2d.py build --name maze2d-umaze --out data/maze2d-umaze-rebuilt.hdf5 [--steps N]
    python data/maze2d.py refs --name maze2d-umaze        # or --name all

D4RL's recipe (d4rl/pointmaze: waypoint_controller.py, q_iteration.py, gridcraft/;
scripts/generation/generate_maze2d_datasets.py, relabel_maze2d_rewards.py), as done here:
- Planner: the maze grid (walls included as states), 5 moves NOOP, UP, DOWN, LEFT, RIGHT
  on (row, col) (a blocked move stays put), reward 1 for being in the target cell, 50
  sweeps of Q-iteration, γ 0.99. The greedy rollout (≤ 100 moves; np.argmax takes the first
  of equal Q, so the move order breaks ties) gives one waypoint per cell; every waypoint
  but the target is jittered by −U(0,1)·0.2 on both D4RL axes.
- Controller: a = clip(10·(w − p) − 1·v, −1, 1) towards the current waypoint w, then
  a = clip(a + N(0, 0.5²), −1, 1). The next waypoint is taken once ‖p − w‖ < 0.1; the goal
  counts as reached at ‖p − target‖ < 0.1 (D4RL also asks the position change of one step
  to be < 0.1, which always holds at |v| ≤ 5, dt 0.01; kept). The start cell of a plan is
  round(qpos) in D4RL's frame; D4RL replans only when the goal cell changes (kept).
- One continuing stream: at the goal, or at the horizon (open 150, umaze 300, medium 600,
  large 800), the step is marked and a new goal cell is drawn uniformly over all free cells
  (the recorded goal gets U(−0.1, 0.1) noise per axis, as D4RL's set_target). Sizes:
  1M (open, umaze), 2M (medium), 4M (large).
- Rewards relabelled on the stored observation s_t (not s_{t+1}) against the FIXED
  evaluation goal (the 'G' of D4RL's map: open (2,3), umaze (1,1), medium (6,6), large (7,9),
  as (row, col)): sparse 1[‖xy − g‖ ≤ 0.5], dense exp(−‖xy − g‖). Sparse and dense files
  hold the same trajectories (one simulation, cached in memory between the two builds).

How this differs from D4RL's maze2d, and from PointMaze v3:
1. Frame. PointMaze is centred, x along columns, y up: cell (r, c) has its centre at
   (c + 0.5 − W/2, H/2 − r − 0.5). D4RL's qpos runs along (row, col) and its particle body
   sits at (1.2, 1.2) while the wall of cell (r, c) is centred at (r + 1, c + 1): qpos (r, c)
   is 0.2 PAST the cell centre on both axes. Hence (H rows, W columns, OFFSET = 0.2):
       q_x = H/2 − 0.5 − OFFSET − y,   q_y = x + W/2 − 0.5 − OFFSET,
       (q_vx, q_vy) = (−v_y, v_x),      actions rotate the same way (both frames gear 100).
   This is a rotation by 90° plus a shift, so distances, the PD law and per-axis clipping
   are the same in both frames. The recipe is run physically as D4RL did: waypoints, the
   targets and the evaluation goal are D4RL's integer qpos, i.e. 0.2 off the cell centre
   (the eval goal in PointMaze is centre + (0.2, −0.2)). OFFSET is read from D4RL's XML,
   not checked against a D4RL file (none reachable); with OFFSET = 0 everything is centred.
2. Episodes. D4RL's script marks the (H+1)-th step of a goal and stores the flag under
   `terminals`; here the H-th step is marked, under `timeouts`; `terminals` are all False.
   D4RL also records the pre-switch observation twice after each goal change (its loop
   does not advance `s` on done); here every row is the true state.
3. Noise. Like D4RL, noise is added after the controller's clip; Minari's remake adds it
   before its only clip, and jitters waypoints in PointMaze axes (not rotated).
4. Start. The stream starts once, from PointMaze's reset (cell centre ± 0.25, zero velocity,
   not in the first goal cell). The eval env (make_env) starts likewise, never in the goal
   cell; D4RL's started anywhere, goal cell included, ± 0.1 and N(0, 0.1²) velocity.
5. Reward. Sparse radius 0.5 (D4RL), not PointMaze's 0.45; PointMaze's own reward is unused.
6. Physics: same point.xml values (dt 0.01, damping 1, gear 100, |v| clipped to 5), but
   MuJoCo 3 rather than mujoco-py/MuJoCo 2, and different wall heights (no effect).
7. Reference scores. D4RL's REF_* do not transfer; REF_MAX is the mean return of the
   noise-free planner + controller on make_env's env, REF_MIN that of uniform random actions
   (Minari's method), stored in the file attrs. D4RL's reference script kept one controller
   across episodes, so it never replanned after the first episode (same goal cell).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

if __package__ in (None, ""):  # run as a script: make `data` importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from data._io import import_robotics, write_d4rl  # noqa: E402

gym.register_envs(import_robotics())

OFFSET = 0.2  # D4RL qpos (r, c) lies 0.2 past the centre of cell (r, c) on both axes (see 1.)
SOLVE_RADIUS = 0.1  # D4RL WaypointController solve_thresh
SPARSE_RADIUS = 0.5  # D4RL MazeEnv sparse reward radius
NOISE_STD = 0.5  # generate_maze2d_datasets.py --noisy
JITTER = 0.2  # waypoint jitter −U(0,1)·0.2
MOVES = (
    (0, 0),
    (0, -1),
    (0, 1),
    (-1, 0),
    (1, 0),
)  # gridcraft NOOP, UP, DOWN, LEFT, RIGHT on (row, col)


@dataclass(frozen=True)
class Maze:
    key: str
    env_id: str
    rows: tuple  # D4RL's map string, one row each; 'G' is the evaluation goal
    horizon: int  # D4RL max_episode_steps (v1; open: v0)
    n_steps: int  # D4RL dataset size

    @property
    def walls(self) -> np.ndarray:  # [H, W] bool
        return np.array([[ch == "#" for ch in row] for row in self.rows])

    @property
    def shape(self) -> tuple:
        return len(self.rows), len(self.rows[0])

    @property
    def goal_cell(self) -> tuple:
        return next(
            (r, c) for r, row in enumerate(self.rows) for c, ch in enumerate(row) if ch == "G"
        )

    @property
    def free_cells(self) -> list:  # row-major, as D4RL's sorted reset locations (+ goal)
        return [(int(r), int(c)) for r, c in zip(*np.nonzero(~self.walls))]

    @property
    def eval_goal(self) -> np.ndarray:  # PointMaze xy of D4RL's target qpos = goal cell
        return d4rl_to_pm_xy(np.array(self.goal_cell, dtype=np.float64), self.shape)

    def pm_map(self, with_goal: bool = False) -> list:
        """PointMaze map list: 1 wall, 0 free; with_goal marks the eval cell 'g' (fixed goal)."""
        return [
            [1 if ch == "#" else ("g" if ch == "G" and with_goal else 0) for ch in row]
            for row in self.rows
        ]


MAZES = {  # maps: d4rl/pointmaze/maze_model.py OPEN, U_MAZE, MEDIUM_MAZE, LARGE_MAZE
    "open": Maze(
        "open",
        "PointMaze_Open-v3",
        ("#######", "#OOOOO#", "#OOGOO#", "#OOOOO#", "#######"),
        150,
        1_000_000,
    ),
    "umaze": Maze(
        "umaze", "PointMaze_UMaze-v3", ("#####", "#GOO#", "###O#", "#OOO#", "#####"), 300, 1_000_000
    ),
    "medium": Maze(
        "medium",
        "PointMaze_Medium-v3",
        (
            "########",
            "#OO##OO#",
            "#OO#OOO#",
            "##OOO###",
            "#OO#OOO#",
            "#O#OO#O#",
            "#OOO#OG#",
            "########",
        ),
        600,
        2_000_000,
    ),
    "large": Maze(
        "large",
        "PointMaze_Large-v3",
        (
            "############",
            "#OOOO#OOOOO#",
            "#O##O#O#O#O#",
            "#OOOOOO#OOO#",
            "#O####O###O#",
            "#OO#O#OOOOO#",
            "##O#O#O#O###",
            "#OO#OOO#OGO#",
            "############",
        ),
        800,
        4_000_000,
    ),
}
NAMES = tuple(f"maze2d-{m}{d}" for m in MAZES for d in ("", "-dense"))


def parse_name(name: str) -> tuple:
    """'maze2d-umaze-dense[-v1]' -> (MAZES['umaze'], dense=True); unknown names raise ValueError."""
    base = re.sub(r"-v\d+$", "", name)
    if base not in NAMES:
        raise ValueError(f"unknown Maze2D dataset {name!r}; valid names: {', '.join(NAMES)}")
    return MAZES[base.split("-")[1]], base.endswith("-dense")


# ---- frames: PointMaze (x, y) <-> D4RL qpos (≈ row, col) --------------------------------------
def cell_center(cell, shape) -> np.ndarray:
    """PointMaze xy of the centre of cell (row, col): (c + 0.5 − W/2, H/2 − r − 0.5)."""
    (H, W), (r, c) = shape, cell
    return np.array([c + 0.5 - W / 2, H / 2 - r - 0.5])


def pm_to_d4rl_xy(xy, shape) -> np.ndarray:
    """q = (H/2 − 0.5 − OFFSET − y, x + W/2 − 0.5 − OFFSET); works on [..., 2]."""
    (H, W), xy = shape, np.asarray(xy, dtype=np.float64)
    return np.stack([H / 2 - 0.5 - OFFSET - xy[..., 1], xy[..., 0] + W / 2 - 0.5 - OFFSET], axis=-1)


def d4rl_to_pm_xy(q, shape) -> np.ndarray:
    """Inverse of pm_to_d4rl_xy: (x, y) = (q_y − W/2 + 0.5 + OFFSET, H/2 − 0.5 − OFFSET − q_x)."""
    (H, W), q = shape, np.asarray(q, dtype=np.float64)
    return np.stack([q[..., 1] - W / 2 + 0.5 + OFFSET, H / 2 - 0.5 - OFFSET - q[..., 0]], axis=-1)


def pm_to_d4rl_vec(v) -> np.ndarray:
    """Velocities and actions (free vectors): (v_x, v_y) -> (−v_y, v_x)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def d4rl_to_pm_vec(u) -> np.ndarray:
    """Inverse of pm_to_d4rl_vec: (u_x, u_y) -> (u_y, −u_x)."""
    u = np.asarray(u, dtype=np.float64)
    return np.stack([u[..., 1], -u[..., 0]], axis=-1)


def pm_to_d4rl_obs(obs, shape) -> np.ndarray:
    """(x, y, vx, vy) in PointMaze -> D4RL maze2d observation (qpos, qvel), over [..., 4]."""
    obs = np.asarray(obs, dtype=np.float64)
    return np.concatenate(
        [pm_to_d4rl_xy(obs[..., :2], shape), pm_to_d4rl_vec(obs[..., 2:4])], axis=-1
    )


def d4rl_to_pm_obs(obs, shape) -> np.ndarray:
    """Inverse of pm_to_d4rl_obs."""
    obs = np.asarray(obs, dtype=np.float64)
    return np.concatenate(
        [d4rl_to_pm_xy(obs[..., :2], shape), d4rl_to_pm_vec(obs[..., 2:4])], axis=-1
    )


def maze_reward(xy, goal, dense: bool) -> np.ndarray:
    """Sparse 1[‖xy − g‖ ≤ 0.5] or dense exp(−‖xy − g‖), float32 over [..., 2]."""
    d = np.linalg.norm(
        np.asarray(xy, dtype=np.float64) - np.asarray(goal, dtype=np.float64), axis=-1
    )
    return (np.exp(-d) if dense else (d <= SPARSE_RADIUS).astype(np.float64)).astype(np.float32)


# ---- planner: Q-iteration on the grid, greedy rollout, jittered waypoints ---------------------
def transitions(walls: np.ndarray) -> np.ndarray:
    """next[s, a] for s = r·W + c: the move is taken unless it leaves the grid or enters a wall."""
    H, W = walls.shape
    nxt = np.empty((H * W, len(MOVES)), dtype=np.int64)
    for r in range(H):
        for c in range(W):
            for a, (dr, dc) in enumerate(MOVES):
                r2, c2 = r + dr, c + dc
                ok = 0 <= r2 < H and 0 <= c2 < W and not walls[r2, c2]
                nxt[r * W + c, a] = r2 * W + c2 if ok else r * W + c
    return nxt


def q_iteration(walls: np.ndarray, target, iters: int = 50, gamma: float = 0.99) -> np.ndarray:
    """Q ← R(s) + γ · max_a' Q(next(s, a), a'), from Q = 0; R(s) = 1 in the target cell. [S, 5]"""
    nxt = transitions(walls)
    R = np.zeros(len(nxt))
    R[target[0] * walls.shape[1] + target[1]] = 1.0
    Q = np.zeros(nxt.shape)
    for _ in range(iters):
        Q = R[:, None] + gamma * Q.max(axis=1)[nxt]
    return Q


def greedy_path(
    Q: np.ndarray, walls: np.ndarray, start, target, max_steps: int = 100, nxt=None
) -> list:
    """Cells visited by the greedy rollout after each move, ending at the target (≤ max_steps)."""
    W, nxt = walls.shape[1], transitions(walls) if nxt is None else nxt
    s, goal, path = start[0] * W + start[1], target[0] * W + target[1], []
    for _ in range(max_steps):
        s = int(nxt[s, int(np.argmax(Q[s]))])
        path.append((s // W, s % W))
        if s == goal:
            break
    return path


def plan_waypoints(walls, start, target, rng=None, Q=None, nxt=None) -> np.ndarray:
    """Waypoints in D4RL's frame [n, 2]: path cells, each cell ≠ target minus U(0,1)·0.2 (rng given)."""
    Q = q_iteration(walls, target) if Q is None else Q
    path = greedy_path(Q, walls, start, target, nxt=nxt)
    wps = np.array(path, dtype=np.float64)
    if rng is not None:
        for i, cell in enumerate(path):
            if cell != tuple(target):
                wps[i] -= rng.random(2) * JITTER
    return wps


def pd_action(wx, wy, x, y, vx, vy, kp: float = 10.0, kd: float = 1.0) -> tuple:
    """a = clip(kp·(w − p) − kd·v, −1, 1) per axis (D4RL p_gain 10, d_gain −1)."""
    ax, ay = kp * (wx - x) - kd * vx, kp * (wy - y) - kd * vy
    return min(1.0, max(-1.0, ax)), min(1.0, max(-1.0, ay))


class WaypointController:
    """D4RL's waypoint follower, run in PointMaze coordinates (frame-equivariant, see 1.)."""

    def __init__(self, maze: Maze, rng: np.random.Generator | None):
        self.maze, self.rng, self.walls = maze, rng, maze.walls
        self.cell, self._q, self._nxt = None, {}, transitions(self.walls)

    def set_goal(self, cell, x: float, y: float) -> None:
        cell = tuple(cell)
        if cell == self.cell:  # D4RL replans only when the (gridified) goal changes
            return
        q = pm_to_d4rl_xy((x, y), self.maze.shape)
        H, W = self.maze.shape
        start = (min(H - 1, max(0, int(round(q[0])))), min(W - 1, max(0, int(round(q[1])))))
        if cell not in self._q:
            self._q[cell] = q_iteration(self.walls, cell)
        wps = plan_waypoints(self.walls, start, cell, self.rng, self._q[cell], self._nxt)
        self.wps = d4rl_to_pm_xy(wps, self.maze.shape).tolist()
        self.target = d4rl_to_pm_xy(np.array(cell, dtype=np.float64), self.maze.shape).tolist()
        self.prev = d4rl_to_pm_xy(np.array(start, dtype=np.float64), self.maze.shape).tolist()
        self.cell, self.idx = cell, 0

    def act(self, x: float, y: float, vx: float, vy: float) -> tuple:
        """-> (ax, ay, solved); solved = within 0.1 of the goal (and moved < 0.1 this step)."""
        (tx, ty), (px, py) = self.target, self.prev
        moved = math.hypot(px - x, py - y)
        solved = math.hypot(x - tx, y - ty) < SOLVE_RADIUS and moved < SOLVE_RADIUS
        wx, wy = (tx, ty) if solved else self.wps[self.idx]
        ax, ay = pd_action(wx, wy, x, y, vx, vy)
        if (
            not solved
            and math.hypot(x - wx, y - wy) < SOLVE_RADIUS
            and moved < SOLVE_RADIUS
            and self.idx < len(self.wps) - 1
        ):
            self.idx += 1
        self.prev = [x, y]
        return ax, ay, solved


# ---- the continuing data stream -----------------------------------------------------------
def physics_step(model, data, ax: float, ay: float) -> None:
    """PointEnv.step without the gym plumbing: clip qvel to ±5, set ctrl, one mj_step (dt 0.01)."""
    vx, vy = data.qvel
    if abs(vx) > 5.0 or abs(vy) > 5.0:
        data.qvel[:] = np.clip(data.qvel, -5.0, 5.0)
    data.ctrl[0], data.ctrl[1] = min(1.0, max(-1.0, ax)), min(1.0, max(-1.0, ay))
    mujoco.mj_step(model, data)


def simulate(
    maze: Maze, n_steps: int, seed: int = 0, progress: bool = True, label: str = ""
) -> dict:
    """Run D4RL's noisy planner + controller for n_steps on PointMaze; raw arrays (PointMaze frame)."""
    rng_plan, rng_noise = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    free, H = maze.free_cells, maze.horizon
    env = gym.make(
        maze.env_id, maze_map=maze.pm_map(), continuing_task=True, reset_target=False
    ).unwrapped

    def draw_goal():  # D4RL set_target: uniform free cell, recorded goal ± U(0.1)
        cell = free[int(rng_plan.integers(len(free)))]
        goal = d4rl_to_pm_xy(np.array(cell) + rng_plan.uniform(-0.1, 0.1, 2), maze.shape)
        env.goal = goal.copy()  # a continuing PointMaze (reset_target=False) keeps it
        env.update_target_site_pos()
        return cell, goal.tolist()

    cell, goal = draw_goal()
    env.reset(seed=seed, options={"goal_cell": np.array(cell), "reset_cell": None})
    env.goal = np.array(goal)  # reset added PointMaze's own ± 0.25 goal noise: undo it
    env.update_target_site_pos()
    model, data = env.model, env.data
    ctrl = WaypointController(maze, rng_plan)
    ctrl.set_goal(cell, *data.qpos.tolist())
    rec = np.empty((n_steps, 8), dtype=np.float32)  # x, y, vx, vy, ax, ay, goal_x, goal_y
    timeouts = np.zeros(n_steps, dtype=bool)
    chunk, noise, ts, t0 = 65536, None, 0, time.time()
    for t in range(n_steps):
        if t % chunk == 0:
            noise = (rng_noise.standard_normal((chunk, 2)) * NOISE_STD).tolist()
        x, y = data.qpos.tolist()
        vx, vy = data.qvel.tolist()
        ax, ay, solved = ctrl.act(x, y, vx, vy)
        nx, ny = noise[t % chunk]
        ax, ay = min(1.0, max(-1.0, ax + nx)), min(1.0, max(-1.0, ay + ny))
        done = solved or ts + 1 >= H
        rec[t] = (x, y, vx, vy, ax, ay, goal[0], goal[1])
        timeouts[t] = done
        physics_step(model, data, ax, ay)
        ts += 1
        if done:
            cell, goal = draw_goal()
            ctrl.set_goal(cell, *data.qpos.tolist())
            ts = 0
        if progress and ((t + 1) % 100_000 == 0 or t + 1 == n_steps):
            dt = time.time() - t0
            print(f"{label}: {t + 1}/{n_steps} steps, {(t + 1) / dt:.0f} steps/s", flush=True)
    env.close()
    return {
        "observations": rec[:, :4],
        "actions": rec[:, 4:6],
        "timeouts": timeouts,
        "infos/goal": rec[:, 6:8],
        "infos/qpos": rec[:, :2],
        "infos/qvel": rec[:, 2:4],
    }


_STREAM = {}  # (maze, n_steps, seed) -> raw arrays; one entry, so '-dense' after sparse is free


def _stream(maze: Maze, n_steps: int, seed: int, progress: bool, label: str) -> dict:
    key = (maze.key, n_steps, seed)
    if key not in _STREAM:
        _STREAM.clear()
        _STREAM[key] = simulate(maze, n_steps, seed, progress, label)
    return _STREAM[key]


# ---- evaluation env and reference scores --------------------------------------------------
class Maze2DEnv(gym.Env):
    """PointMaze v3 with D4RL's fixed goal and reward: Box(4) obs, Box(2) actions, no termination."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 100}

    def __init__(self, name: str, d4rl_coords: bool = False, render_mode: str | None = None):
        self.maze, self.dense = parse_name(name)
        self.d4rl_coords, self.horizon, self.render_mode = (
            d4rl_coords,
            self.maze.horizon,
            render_mode,
        )
        self.max_episode_steps = self.horizon
        self.goal_pm = self.maze.eval_goal  # the dataset's relabelling goal, PointMaze frame
        self.goal = np.array(self.maze.goal_cell, float) if d4rl_coords else self.goal_pm.copy()
        self._pm = gym.make(
            self.maze.env_id,
            maze_map=self.maze.pm_map(with_goal=True),
            continuing_task=True,
            reset_target=False,
            render_mode=render_mode,
        ).unwrapped
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._t = 0

    def _obs(self, o) -> np.ndarray:
        return (pm_to_d4rl_obs(o, self.maze.shape) if self.d4rl_coords else o).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        o, _ = self._pm.reset(seed=seed)  # start: a cell other than the goal cell, ± 0.25
        self._pm.goal = self.goal_pm.copy()  # replace PointMaze's noisy goal by the fixed one
        self._pm.update_target_site_pos()
        self._t = 0
        return self._obs(o["observation"]), {"goal": self.goal.copy()}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        o, _, _, _, _ = self._pm.step(d4rl_to_pm_vec(a) if self.d4rl_coords else a)
        self._t += 1
        xy = o["observation"][:2]
        info = {"success": bool(np.linalg.norm(xy - self.goal_pm) <= SPARSE_RADIUS)}
        return (
            self._obs(o["observation"]),
            float(maze_reward(xy, self.goal_pm, self.dense)),
            False,
            self._t >= self.horizon,
            info,
        )

    def render(self):
        return self._pm.render()

    def close(self):
        self._pm.close()


def make_env(name: str, d4rl_coords: bool = False, render_mode: str | None = None) -> gym.Env:
    """The evaluation env of a Maze2D dataset; d4rl_coords=True speaks D4RL's maze2d frame."""
    return Maze2DEnv(name, d4rl_coords=d4rl_coords, render_mode=render_mode)


_REFS = {}  # (maze, episodes, seed) -> {"sparse": (min, max), "dense": (min, max)}


def _ref_returns(maze: Maze, episodes: int, seed: int) -> dict:
    key = (maze.key, episodes, seed)
    if key in _REFS:
        return _REFS[key]
    env, rng = make_env(f"maze2d-{maze.key}"), np.random.default_rng(seed)
    rets = {}
    for policy in ("random", "planner"):
        totals = np.zeros((episodes, 2))  # sparse, dense
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            data = env._pm.data  # exact float64 state (the env's observation is float32)
            ctrl = WaypointController(maze, rng)  # a fresh plan each episode (unlike D4RL's script)
            ctrl.set_goal(maze.goal_cell, *data.qpos.tolist())
            for _ in range(maze.horizon):
                x, y, vx, vy = data.qpos.tolist() + data.qvel.tolist()
                env.step(
                    rng.uniform(-1.0, 1.0, 2) if policy == "random" else ctrl.act(x, y, vx, vy)[:2]
                )
                totals[ep] += (
                    maze_reward(data.qpos, env.goal_pm, False),
                    maze_reward(data.qpos, env.goal_pm, True),
                )
        rets[policy] = totals.mean(axis=0)
    env.close()
    _REFS[key] = {
        k: (float(rets["random"][i]), float(rets["planner"][i]))
        for i, k in enumerate(("sparse", "dense"))
    }
    return _REFS[key]


def reference_scores(name: str, episodes: int = 50, seed: int = 0) -> tuple:
    """(REF_MIN, REF_MAX): mean return of uniform random actions / the noise-free planner on make_env(name)."""
    maze, dense = parse_name(name)
    return _ref_returns(maze, episodes, seed)["dense" if dense else "sparse"]


# ---- build ---------------------------------------------------------------------------------
def build(
    name: str,
    path: str,
    *,
    n_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    ref_episodes: int = 50,
) -> str:
    """Write the rebuilt dataset `name` (D4RL layout, PointMaze frame) to `path`; returns path."""
    maze, dense = parse_name(name)
    n, t0 = int(n_steps or maze.n_steps), time.time()
    raw = _stream(maze, n, seed, progress, name)
    ref_min, ref_max = reference_scores(
        name, episodes=ref_episodes, seed=0
    )  # refs independent of data seed
    arrays = dict(
        raw,
        rewards=maze_reward(raw["observations"][:, :2], maze.eval_goal, dense),
        terminals=np.zeros(n, dtype=bool),
    )
    attrs = dict(
        source="rebuilt",
        recipe="d4rl-maze2d-planner",
        name=name,
        seed=seed,
        env_id=maze.env_id.replace("-v3", "Dense-v3") if dense else maze.env_id,
        ref_note=f"measured on data/maze2d.py make_env ({ref_episodes} episodes each): REF_MAX "
        "noise-free planner + controller, REF_MIN uniform random actions",
        n_steps=n,
        eval_goal=maze.eval_goal,
        eval_goal_cell=np.array(maze.goal_cell),
        horizon=maze.horizon,
        reward_type="dense" if dense else "sparse",
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        ref_episodes=ref_episodes,
        coords="pointmaze",
        d4rl_offset=OFFSET,
    )
    write_d4rl(path, arrays, attrs)
    if progress:
        print(
            f"{name}: wrote {path} ({n} steps, {time.time() - t0:.1f} s; "
            f"REF_MIN {ref_min:.2f}, REF_MAX {ref_max:.2f})",
            flush=True,
        )
    return path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="D4RL Maze2D rebuilt on PointMaze v3")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="simulate and write one dataset")
    b.add_argument("--name", required=True, help=f"one of {', '.join(NAMES)}")
    b.add_argument("--out", default=None, help="output path (default data/<name>-rebuilt.hdf5)")
    b.add_argument(
        "--steps", type=int, default=None, help="number of transitions (default: D4RL's)"
    )
    b.add_argument("--seed", type=int, default=0, help="data seed")
    r = sub.add_parser("refs", help="measure REF_MIN / REF_MAX")
    r.add_argument("--name", required=True, help="a dataset name, or 'all'")
    r.add_argument("--episodes", type=int, default=50, help="episodes per policy")
    r.add_argument("--seed", type=int, default=0, help="evaluation seed")
    args = p.parse_args(argv)
    if args.cmd == "build":
        out = args.out or os.path.join(
            os.path.dirname(os.path.abspath(__file__)), f"{args.name}-rebuilt.hdf5"
        )
        if os.path.exists(out):
            # runs' rows name the build they trained on: a rebuild must not replace it unasked
            p.error(f"{out} already holds a dataset; give another --out, or delete it to rebuild")
        build(args.name, out, n_steps=args.steps, seed=args.seed)
    else:
        for name in NAMES if args.name == "all" else (args.name,):
            lo, hi = reference_scores(name, episodes=args.episodes, seed=args.seed)
            print(
                f"{name}: REF_MIN {lo:.4f}  REF_MAX {hi:.4f}  ({args.episodes} episodes, seed {args.seed})"
            )


if __name__ == "__main__":
    main()
