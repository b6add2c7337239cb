"""Where a Maze2D dataset's states lie, cell by cell: each free cell's share of the dataset's states,
printed as the maze, and for a set of cells (--region) how often the data enter and leave it; with
--starts, the cells that evaluation episodes start in.

    python scripts/maze_cells.py maze2d-large
    python scripts/maze_cells.py maze2d-large --region 5,1 5,2 6,2 7,1 7,2
    python scripts/maze_cells.py maze2d-large --region 5,1 5,2 6,2 7,1 7,2 --starts 12000 10

--starts SEED N (repeatable): the start cells of N episodes, episode i reset from env seed SEED + i,
as `qdc.py --eval-only --seed SEED` starts them: 10000 + 1000·s for seed s's own evaluations
(qdc.eval_seed), 1e6·(s + 1) for `final`'s (scripts/experiments.py final_reset_seed).

Cells are (row, col) of D4RL's map (data/maze2d.py MAZES), row 0 at the top. A state is in the cell
its PointMaze xy lies in: cell (r, c) spans x in [c − W/2, c + 1 − W/2) and y in (H/2 − r − 1, H/2 − r]
(a D4RL file's qpos is turned into PointMaze's frame first). The Maze2D data are one stream of
physical steps (a goal change does not reset the ball), so each pair of consecutive rows is a move.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import data  # noqa: E402
from data import maze2d  # noqa: E402


def cells_of(xy, shape) -> np.ndarray:
    """[N, 2] int (row, col) of each PointMaze xy [N, 2] in a maze of shape (H, W)."""
    H, W = shape
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack(
        [np.floor(H / 2 - xy[:, 1]).astype(int), np.floor(xy[:, 0] + W / 2).astype(int)], axis=1
    )


def shares(cells, shape) -> np.ndarray:
    """[H, W]: the fraction of the rows whose state lies in each cell."""
    H, W = shape
    counts = np.bincount(cells[:, 0] * W + cells[:, 1], minlength=H * W)[: H * W]
    return counts.reshape(H, W) / len(cells)


def start_cells(env, first: int, n: int, shape) -> list:
    """The (row, col) cell of each of n episodes' start states, episode i reset from env seed
    first + i (the observation's first two entries are PointMaze's xy)."""
    xy = np.array([np.asarray(env.reset(seed=first + i)[0])[:2] for i in range(n)])
    return [(int(r), int(c)) for r, c in cells_of(xy, shape)]


def crossings(cells, region) -> tuple:
    """(entries, exits): consecutive rows that move from outside `region` (a set of (row, col)) into it,
    and from inside it out."""
    inside = np.array([(int(r), int(c)) in region for r, c in cells])
    return int((~inside[:-1] & inside[1:]).sum()), int((inside[:-1] & ~inside[1:]).sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("env", help="a Maze2D dataset name, e.g. maze2d-large")
    ap.add_argument(
        "--region",
        nargs="*",
        default=[],
        metavar="ROW,COL",
        help="cells whose entries and exits to count",
    )
    ap.add_argument(
        "--starts",
        nargs=2,
        type=int,
        action="append",
        default=[],
        metavar=("SEED", "N"),
        help="the start cells of N episodes from env seeds SEED + i (repeatable)",
    )
    a = ap.parse_args(argv)
    maze, _ = maze2d.parse_name(a.env)
    source = data.resolve(a.env)
    obs = data.load_d4rl(source.path)["observations"]
    xy = maze2d.d4rl_to_pm_xy(obs[:, :2], maze.shape) if source.origin == "d4rl" else obs[:, :2]
    cells = cells_of(xy, maze.shape)
    share = shares(cells, maze.shape)
    free = len(maze.free_cells)
    print(
        f"{source.name} ({source.origin} data, {len(cells):,} states): % of the states in each cell "
        f"('#' a wall; {free} free cells, {100 / free:.2f} % each if spread evenly)"
    )
    for r, row in enumerate(maze.rows):
        print(
            " ".join(
                "   #  " if ch == "#" else f"{100 * share[r, c]:6.2f}" for c, ch in enumerate(row)
            )
        )
    if a.region:
        region = {tuple(int(v) for v in cell.split(",")) for cell in a.region}
        bad = sorted(cell for cell in region if cell not in set(maze.free_cells))
        if bad:
            raise SystemExit(
                f"--region: {bad} are walls or outside the {maze.key} maze; give free (row,col) cells"
            )
        entries, exits = crossings(cells, region)
        print(
            f"region {sorted(region)}: {100 * sum(share[r, c] for r, c in region):.2f} % of the states, "
            f"{entries} entries, {exits} exits"
        )
    if a.starts:
        env = source.make_env()
        for first, n in a.starts:
            starts = start_cells(env, first, n, maze.shape)
            listed = " ".join(f"{r},{c}" for r, c in starts)
            line = f"{n} starts from env seeds {first} + i: {listed}"
            if a.region:
                inside = [cell for cell in starts if cell in region]
                line += f"; {len(inside)} in the region: " + " ".join(f"{r},{c}" for r, c in inside)
            print(line)
        env.close()


if __name__ == "__main__":
    main()
