"""report.py's figures, drawn from rows and paths written by hand: what each line is named, the
numbers it is drawn through, text that does not overlap, and files that come out the same twice."""

import csv
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments as ex  # noqa: E402
import report  # noqa: E402

FIELDS = ["grid", "run", "label", "method", "env", "seed", "step", "score", "K", "steps", "origin"]


@pytest.fixture(autouse=True)
def own_results(tmp_path, monkeypatch):
    """Every test gets its own results/ and SAC curves: the committed files must not leak in."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    monkeypatch.setattr(report, "BEHAVIOUR", str(tmp_path / "behaviour_curves"))
    os.makedirs(tmp_path / "results")


def row(grid, env, label, seed, step, score, K=20, steps=20_000):
    method = label.split("-")[0]
    run = f"{env}-{label}-s{seed}"
    return {
        "grid": grid,
        "run": run,
        "label": label,
        "method": method,
        "env": env,
        "seed": str(seed),
        "step": str(step),
        "score": str(score),
        "K": str(K),
        "steps": str(steps),
        "origin": "rebuilt",
    }


def write_grid(grid, rows):
    with open(os.path.join(ex.RESULTS, f"{grid}.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)


# qdc on maze2d-medium scores 10, 20, 60 at 2k (seeds 0-2) and 30, 40 at 4k (seeds 0, 1); one seed
# of dc there, and one seed of each on maze2d-large.
M_ROWS = (
    [row("M", "maze2d-medium", "qdc", s, 2000, v) for s, v in enumerate((10, 20, 60))]
    + [row("M", "maze2d-medium", "qdc", s, 4000, v) for s, v in enumerate((30, 40))]
    + [
        row("M", "maze2d-medium", "dc", 0, 2000, 5),
        row("M", "maze2d-large", "qdc", 0, 2000, 1),
        row("M", "maze2d-large", "dc", 0, 2000, 2),
    ]
)


def legend_texts(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_curves_are_drawn_through_the_mean_and_standard_error_over_seeds():
    """At 2k the mean of 10, 20, 60 is 30; the deviations -20, -10, 30 give a variance of
    (400 + 100 + 900) / 2 = 700, a standard error of √(700 / 3) = 15.275. At 4k: mean 35, variance
    (25 + 25) / 1 = 50, standard error √(50 / 2) = 5. The line passes through the means; its band
    spans mean ± standard error."""
    points = report.mean_curves(M_ROWS)
    medium = points[("maze2d-medium", "qdc")]
    assert [(s, n) for s, _, _, n in medium] == [(2000, 3), (4000, 2)]
    assert medium[0][1] == pytest.approx(30.0) and medium[0][2] == pytest.approx(math.sqrt(700 / 3))
    assert medium[1][1] == pytest.approx(35.0) and medium[1][2] == pytest.approx(5.0)
    assert points[("maze2d-medium", "dc")] == [(2000, 5.0, 0.0, 1)]
    fig = report.curves_figure("M", M_ROWS)
    ax = fig.axes[0]
    line = next(ln for ln in ax.get_lines() if ln.get_label().startswith("qdc "))
    assert list(line.get_xdata()) == [2000, 4000]
    assert list(line.get_ydata()) == pytest.approx([30, 35])
    band = ax.collections[0].get_paths()[0].vertices
    at_2k = band[band[:, 0] == 2000, 1]
    assert (min(at_2k), max(at_2k)) == pytest.approx((30 - 15.2753, 30 + 15.2753), abs=1e-3)
    at_4k = band[band[:, 0] == 4000, 1]
    assert (min(at_4k), max(at_4k)) == pytest.approx((30.0, 40.0))


def test_each_line_is_named_once_by_method_and_dataset_and_no_text_overlaps():
    """Two datasets, two methods each: a panel per dataset, titled by it, and four legend entries in
    all, one per (method, dataset), each naming both and its number of seeds. Grid A's "dc" (today's
    bc) is named as the tables name it."""
    fig = report.curves_figure("M", M_ROWS)
    assert [ax.get_title() for ax in fig.axes] == [
        "maze2d-medium (rebuilt data)",
        "maze2d-large (rebuilt data)",
    ]
    entries = [t for ax in fig.axes for t in legend_texts(ax)]
    assert entries == [
        "qdc on maze2d-medium (3 seeds)",
        "dc on maze2d-medium (1 seed)",
        "qdc on maze2d-large (1 seed)",
        "dc on maze2d-large (1 seed)",
    ]
    drawn = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
    assert drawn == entries
    assert report.text_overlaps(fig) == []
    assert report.texts_outside(fig) == []
    a = report.curves_figure("A", [row("A", "maze2d-umaze", "dc", 0, 2000, 1.0)])
    assert legend_texts(a.axes[0]) == ['bc ("dc") on maze2d-umaze (1 seed)']


def test_text_overlaps_finds_two_texts_drawn_over_each_other():
    """The check that the figures pass must fail on a figure whose texts collide: two titles set at
    the same place overlap; tick labels of ticks outside the view are not drawn, so not counted."""
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.text(0.5, 0.5, "score 95.9, 100 % reach the goal")
    ax.text(0.5, 0.5, "score 12.2, 60 % reach the goal")
    ax.set_xticks([-5, 0, 1])
    ax.set_xlim(0, 1)
    assert report.text_overlaps(fig) == [
        ("score 95.9, 100 % reach the goal", "score 12.2, 60 % reach the goal")
    ]
    assert "−5" not in [t.get_text() for t in report.drawn_texts(fig)]
    plt.close(fig)
    # a point's note drawn over a legend's frame collides with it; the legend's own entries do not
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [0, 1], label="qdc")
    ax.legend(loc="upper left")
    assert report.text_overlaps(fig) == []
    ax.annotate("3 seeds", (0.05, 0.95), xycoords="axes fraction")
    assert report.text_overlaps(fig) == [("3 seeds", "legend")]
    plt.close(fig)


def test_texts_outside_finds_a_title_wider_than_its_figure():
    """A title wider than its figure is cut off at both edges in the file; the check must say so,
    and pass once it fits."""
    plt = report.pyplot()
    fig, ax = plt.subplots(figsize=(3, 2), layout="constrained")
    ax.set_title("walker2d-medium-replay: each K's score at the last step that two seeds reached")
    assert report.texts_outside(fig) == [ax.get_title()]
    ax.set_title("walker2d-medium-replay")
    assert report.texts_outside(fig) == []
    plt.close(fig)


def test_the_same_rows_give_the_same_bytes():
    """Drawn twice, a figure's SVG and PNG are byte for byte the same (the SVG ids' salt fixed), and
    neither holds a date or the plotting package's version."""
    first = report.picture_bytes(report.curves_figure("M", M_ROWS))
    second = report.picture_bytes(report.curves_figure("M", M_ROWS))
    assert first == second
    svg, png = first
    assert svg.startswith(b"<?xml") and png.startswith(b"\x89PNG")
    assert b"<dc:date>" not in svg and b"Matplotlib v" not in svg and b"Software" not in png


# The K sweep: qdc at K = 10 scores 40 and 50 at 20k (seeds 0, 1); at K = 20, 60 and 70 at 20k and a
# third seed only at 10k (left out: the last step that two seeds reached is 20k); qt at K = 10, one
# seed, 20.
K_ROWS = [
    row("horizon", "walker2d-medium-replay", "qdc-K10", 0, 10_000, 5, K=10),
    row("horizon", "walker2d-medium-replay", "qdc-K10", 0, 20_000, 40, K=10),
    row("horizon", "walker2d-medium-replay", "qdc-K10", 1, 10_000, 7, K=10),
    row("horizon", "walker2d-medium-replay", "qdc-K10", 1, 20_000, 50, K=10),
    row("horizon", "walker2d-medium-replay", "qdc-K20", 0, 20_000, 60, K=20),
    row("horizon", "walker2d-medium-replay", "qdc-K20", 1, 20_000, 70, K=20),
    row("horizon", "walker2d-medium-replay", "qdc-K20", 2, 10_000, 99, K=20),
    row("horizon", "walker2d-medium-replay", "qt-K10", 0, 20_000, 20, K=10),
]


def test_k_picture_draws_each_methods_score_against_k():
    """qdc: (40 + 50) / 2 = 45 ± √(50 / 2) = 5 at K = 10, (60 + 70) / 2 = 65 ± 5 at K = 20; qt:
    20 at K = 10, one seed. One line per method and dataset, its -K<n> tag dropped from its name."""
    points = report.k_points(K_ROWS)
    assert points == {
        ("walker2d-medium-replay", "qdc"): [(10, 45.0, 5.0, 2), (20, 65.0, 5.0, 2)],
        ("walker2d-medium-replay", "qt"): [(10, 20.0, 0.0, 1)],
    }
    fig = report.k_figure("horizon", K_ROWS)
    ax = fig.axes[0]
    assert legend_texts(ax) == [
        "qdc on walker2d-medium-replay (2 seeds)",
        "qt on walker2d-medium-replay (1 seed)",
    ]
    qdc = ax.containers[0]
    assert list(qdc.lines[0].get_xdata()) == [10, 20] and list(qdc.lines[0].get_ydata()) == [
        45.0,
        65.0,
    ]
    assert list(ax.get_xticks()) == [10, 20] and ax.get_xlabel() == "context length K"
    assert ax.get_title() == "walker2d-medium-replay"
    # each point says how many seeds it has: the lines of one picture differ in them
    assert [t.get_text() for t in ax.texts] == ["2 seeds", "2 seeds", "1 seed"]
    assert report.text_overlaps(fig) == []
    assert report.texts_outside(fig) == []
    report.pyplot().close(fig)


def test_maze_paths_read_back_as_written_and_drawn_in_pointmazes_frame(tmp_path):
    """experiments.write_paths keeps xy to 0.001; read_paths gives each panel its episodes in order.
    maze2d-medium is 8 × 8 cells with 38 walls ('#'); the wall at row r, column c is the unit
    square from (c - 4, 4 - r - 1): row 0, column 0 from (-4, 3), row 1, column 3 from (-1, 2);
    row 1, column 1 is free, so nothing is drawn from (-3, 2). Each episode is a line and a dot at
    its start; the goal is a circle of the sparse reward's radius 0.5 at the maze's goal."""
    from data import maze2d

    path = tmp_path / "results" / "M-paths-maze2d-medium.jsonl"
    head = {"grid": "M", "env": "maze2d-medium", "seed": 0, "step": 20_000, "origin": "rebuilt"}
    qdc = dict(head, label="qdc", score=95.87, success_rate=1.0)
    dc = dict(head, label="dc", score=12.24, success_rate=0.6)
    episodes = [np.array([[0.12345, -1.0], [1.5, 2.25]]), np.array([[-2.0, 0.5]])]
    ex.write_paths(str(path), [(qdc, episodes), (dc, [np.array([[3.0, -3.0], [2.0, -2.0]])])])
    panels = report.read_paths(str(path))
    assert [(o["label"], o["episode"]) for o, _ in panels] == [("qdc", 0), ("dc", 0)]
    assert panels[0][1] == [[[0.123, -1.0], [1.5, 2.25]], [[-2.0, 0.5]]]
    fig = report.maze_figure(panels)
    maze = maze2d.parse_name("maze2d-medium")[0]
    ax = fig.axes[0]
    walls = [p for p in ax.patches if type(p).__name__ == "Rectangle"]
    assert len(walls) == 38 == sum(r.count("#") for r in maze.rows)
    corners = {(w.get_x(), w.get_y()) for w in walls}
    assert (-4, 3) in corners and (-1, 2) in corners and (-3, 2) not in corners
    goal = next(p for p in ax.patches if type(p).__name__ == "Circle")
    assert tuple(goal.center) == pytest.approx(tuple(maze.eval_goal)) and goal.radius == 0.5
    lines = ax.get_lines()
    assert (
        len(lines) == 4
        and list(lines[0].get_xdata()) == [0.123, 1.5]
        and list(lines[1].get_xdata()) == [0.123]
    )
    assert (
        ax.get_title()
        == "qdc on maze2d-medium, step 20000, seed 0\nscore 95.9, 100 % reach the goal"
    )
    assert fig.axes[1].get_title().endswith("score 12.2, 60 % reach the goal")
    assert report.text_overlaps(fig) == []
    assert report.texts_outside(fig) == []
    report.pyplot().close(fig)
    path.write_text('{"label": "qdc"}\n')
    with pytest.raises(SystemExit, match="M-paths-maze2d-medium.jsonl:1: not a path line"):
        report.read_paths(str(path))


def test_behaviour_curves_one_line_per_run_in_step_order_beside_the_medium_band():
    """Hopper's rows out of order (20k before 10k) are drawn in step order; each env's panel has a
    line per SAC run, seed 0's (named by its env) before a second run's (hopper-s1, written before
    it), and D4RL's medium band (hopper: 1300 to 1700). A row without a run is seed 0's."""
    with open(report.BEHAVIOUR + ".csv", "w") as f:
        f.write(
            "env,run,env_steps,wall_s,stochastic_mean,stochastic_std,deterministic_mean\n"
            "hopper,hopper-s1,10000,1,50,1,50\n"
            "hopper,hopper,20000,2,900,1,900\nhopper,,10000,1,100,1,100\n"
            "halfcheetah,halfcheetah,10000,1,2000,1,2000\nwalker2d,walker2d,10000,1,300,1,300\n"
        )
    fig = report.behaviour_figure()
    assert [ax.get_title() for ax in fig.axes] == ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
    hopper = fig.axes[0]
    line, second = hopper.get_lines()
    assert list(line.get_xdata()) == [10000, 20000] and list(line.get_ydata()) == [100.0, 900.0]
    assert list(second.get_xdata()) == [10000] and list(second.get_ydata()) == [50.0]
    assert legend_texts(hopper) == [
        "medium band, 1300–1700",
        "SAC run hopper, sampled actions",
        "SAC run hopper-s1, sampled actions",
    ]
    band = hopper.patches[0]
    assert (band.get_y(), band.get_y() + band.get_height()) == (1300, 1700)
    assert report.text_overlaps(fig) == []
    assert report.texts_outside(fig) == []
    report.pyplot().close(fig)


def test_figures_writes_each_figure_and_check_reports_a_stale_one(tmp_path, monkeypatch, capsys):
    """`figures` writes M.svg and .png from M.csv (no K picture: every line has one K), then
    `--check` finds nothing to do; a score changed in M.csv makes M's pair stale, and `--check`
    says so, exits 1 and writes nothing; the horizon grid's rows, at two K, add its K picture."""
    write_grid("M", M_ROWS)
    assert report.main(["figures"]) == 0
    results = tmp_path / "results"
    assert sorted(os.listdir(results)) == ["M.csv", "M.png", "M.svg"]
    svg = (results / "M.svg").read_bytes()
    assert report.main(["figures", "--check"]) == 0
    write_grid("M", [dict(o, score="11") if o["score"] == "10" else o for o in M_ROWS])
    capsys.readouterr()
    assert report.main(["figures", "--check"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert [line.split("results/")[-1] for line in out] == [
        "M.svg is out of date: run python scripts/report.py figures",
        "M.png is out of date: run python scripts/report.py figures",
    ]
    assert (results / "M.svg").read_bytes() == svg
    write_grid("horizon", K_ROWS)
    assert report.main(["figures"]) == 0
    assert {"horizon.svg", "horizon-K.svg", "horizon-K.png"} <= set(os.listdir(results))


def test_the_policies_table_follows_chosen_json_and_keeps_the_dataset_tables(
    tmp_path, monkeypatch, capsys
):
    """data/README.md's policies block is drawn from data/policies/*/chosen.json alone, a row per
    SAC run (hopper-s1, a second run with no medium checkpoint yet, says so), so `results`
    redraws it (and `--check` finds it stale) once a checkpoint is chosen anew; the dataset blocks,
    drawn from files on disk by `data`, stay as they are."""
    import json

    pdir = tmp_path / "data" / "policies" / "hopper"
    pdir.mkdir(parents=True)
    chosen = dict(
        env_id="Hopper-v5",
        medium_step=320_000,
        medium_return=1618.3,
        expert_step=380_000,
        expert_return=3310.49,
        last_step=400_000,
    )
    (pdir / "chosen.json").write_text(json.dumps(chosen))
    second = tmp_path / "data" / "policies" / "hopper-s1"
    second.mkdir()
    early = dict(
        chosen, medium_step=None, expert_step=60_000, expert_return=700.2, last_step=60_000
    )
    (second / "chosen.json").write_text(json.dumps(early))
    doc = tmp_path / "README.md"
    doc.write_text(
        "top\n<!-- generated: policies -->\nold\n<!-- end generated -->\n"
        "mid\n<!-- generated: datasets locomotion -->\n| kept as it is |\n<!-- end generated -->\n"
    )
    monkeypatch.setattr(report, "REPO", str(tmp_path))
    monkeypatch.setattr(report, "DATA_DOC", str(doc))
    assert report.policies_doc() == (
        "top\n<!-- generated: policies -->\n"
        "| env | SAC run | medium: checkpoint (env steps), mean return | expert: checkpoint, mean "
        "return | trained to |\n|---|---|---|---|---|\n"
        "| Hopper-v5 | hopper (seed 0) | 320k, 1618 | 380k, 3310 | 400k |\n"
        "| Hopper-v5 | hopper-s1 (seed 1) | none in the band yet | 60k, 700 | 60k |\n"
        "<!-- end generated -->\n"
        "mid\n<!-- generated: datasets locomotion -->\n| kept as it is |\n<!-- end generated -->\n"
    )
    monkeypatch.setattr(report, "DOCS", [])
    assert report.main(["results", "--check"]) == 1
    assert (
        "README.md is out of date: run python scripts/report.py results" in capsys.readouterr().out
    )
    assert report.main(["results"]) == 0
    assert (
        doc.read_text() == report.policies_doc() and "| hopper (seed 0) | 320k" in doc.read_text()
    )


def test_progress_counts_each_line_from_the_committed_rows_alone(monkeypatch):
    """Grid T plans qdc and bc at seeds 0 and 1 to 20k on hopper-medium, each line's seed 0 to 50k
    if its line still rises, and qdc-K20 lent by grid U. Committed: qdc s0 to 20k, s1 to 6k; bc
    both seeds to 20k, climbing 5 points a 1k with s.e. 1 (it rises); U's run to 20k; a final row
    of qdc s0. So qdc is 1/2 with s1 partway at 6k, bc 2/2, bc-50k's line rises, qdc-50k's has
    not finished, qdc-K20 1/1 from U's CSV; finals: qdc 1."""
    env = "hopper-medium"
    qdc = ex.runs("qdc", env, (0, 1), 20_000, 2_000)
    bc = ex.runs("bc", env, (0, 1), 20_000, 2_000)
    lent = [dict(g, label="qdc-K20", lent_by="U") for g in ex.runs("qdc", env, (2,), 20_000, 2_000)]
    plan = qdc + bc + [ex.extended(qdc, 50_000), ex.extended(bc, 50_000)] + lent
    monkeypatch.setitem(ex.GRIDS, "T", plan)

    def rows(grid, label, seed, last):
        return [
            dict(row(grid, env, label, seed, step, step / 200), score_se="1.0")
            for step in range(2000, last + 1, 2000)
        ]

    t = rows("T", "qdc", 0, 20_000) + rows("T", "qdc", 1, 6000)
    t += rows("T", "bc", 0, 20_000) + rows("T", "bc", 1, 20_000)
    for grid, lines in (("T", t), ("U", rows("U", "qdc", 2, 20_000))):
        with open(os.path.join(ex.RESULTS, f"{grid}.csv"), "w", newline="") as f:
            w = csv.DictWriter(f, FIELDS + ["score_se"])
            w.writeheader()
            w.writerows(lines)
    with open(os.path.join(ex.RESULTS, "T-final.csv"), "w", newline="") as f:
        f.write("run,step,score\nhopper-medium-qdc-s0,20000,50.0\n")
    assert report.progress("T").splitlines()[2] == (
        "| hopper-medium | qdc 1/2 to 20k, bc 2/2 to 20k, qdc-50k 0/1 to 50k (its line has not "
        "finished), bc-50k 0/1 to 50k (its line rises: to run), qdc-K20 1/1 to 20k "
        "| qdc s1 at 6k | qdc 1 |"
    )
