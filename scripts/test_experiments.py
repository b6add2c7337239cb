"""The experiment driver's bookkeeping, on run folders written by hand (no training)."""

import csv
import json
import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments as ex  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def own_results(tmp_path, monkeypatch):
    """Every test gets its own results/: the repo's committed results must not leak in."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))


FIELDS = [
    "step",
    "critic",
    "bc",
    "eval_score",
    "eval_return",
    "eval_success",
    "eval_score_se",
    "steps_per_s",
]


def write_csv(path, rows):
    """A results CSV of `rows` (dicts), its header the first row's keys."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def fake_run(root, name, evals, steps=None, checkpoint=True, grid="A"):
    """A run folder: log.csv with evaluations {step: score}, a checkpoint, a summary if `steps`."""
    d = os.path.join(root, grid, name)
    os.makedirs(d)
    with open(os.path.join(d, "log.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for step, score in evals.items():
            w.writerow(
                dict(
                    step=step,
                    critic=1,
                    bc=1,
                    eval_score=score,
                    eval_return=2 * score,
                    eval_success=0.5,
                    steps_per_s=4.0,
                )
            )
    if checkpoint:
        open(os.path.join(d, "checkpoint.pt"), "w").close()
    if steps:
        with open(os.path.join(d, "summary.json"), "w") as f:
            json.dump(
                dict(
                    steps=steps,
                    settings=dict(eta=5.0, K=20, lr_period=100000),
                    config=dict(mixer="conv", batch_size=64),
                    origin="rebuilt",
                    source="maze2d-umaze",
                ),
                f,
            )


def test_states_commands_and_collected_means(tmp_path, monkeypatch):
    """Seeds 0 and 1 of qdc score 10 and 20 at step 2000: mean 15, standard error
    std/√2 = 7.071/√2 = 5. A finished run is done; a stopped one resumes with the grid's --steps;
    one with no checkpoint starts again; a finished run whose entry asks for more steps is extended."""
    root = str(tmp_path)
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    fake_run(root, "maze2d-umaze-qdc-s0", {2000: 10.0, 4000: 30.0}, steps=20_000)
    fake_run(root, "maze2d-umaze-qdc-s1", {2000: 20.0})
    fake_run(root, "maze2d-umaze-dc-s0", {}, checkpoint=False)
    assert ex.state(root, "A", grid["maze2d-umaze-qdc-s0"]) == ("done", 20_000)
    assert ex.state(root, "A", grid["maze2d-umaze-qdc-s1"]) == ("partial", 2000)
    assert ex.state(root, "A", grid["maze2d-umaze-dc-s0"]) == ("new", 0)
    cmd = ex.command(root, "A", grid["maze2d-umaze-qdc-s1"])
    assert cmd[-4:] == [
        "--resume",
        os.path.join(root, "A", "maze2d-umaze-qdc-s1"),
        "--steps",
        "20000",
    ]
    cmd = ex.command(root, "A", grid["maze2d-umaze-dc-s0"])
    assert (
        "--method" in cmd and cmd[cmd.index("--method") + 1] == "bc"
    )  # grid A's "dc" is today's bc
    assert (
        os.listdir(os.path.join(root, "A", "maze2d-umaze-dc-s0")) == []
    )  # cleared for a fresh start
    longer = dict(grid["maze2d-umaze-qdc-s0"], steps=50_000)
    assert ex.state(root, "A", longer) == ("partial", 20_000)
    ex.collect(root, "A", [grid["maze2d-umaze-qdc-s0"], grid["maze2d-umaze-qdc-s1"]])
    with open(tmp_path / "results" / "A.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["run"], r["step"], r["score"]) for r in rows] == [
        ("maze2d-umaze-qdc-s0", "2000", "10.0"),
        ("maze2d-umaze-qdc-s0", "4000", "30.0"),
        ("maze2d-umaze-qdc-s1", "2000", "20.0"),
    ]
    assert rows[0]["eta"] == "5.0" and rows[0]["origin"] == "rebuilt" and rows[2]["eta"] == ""
    import report

    pts = report.mean_curves(rows)[("maze2d-umaze", "qdc")]  # what report.py draws as results/A.svg
    assert (
        pts[0][:2] == (2000, 15.0)
        and abs(pts[0][2] - 5.0) < 1e-9
        and pts[1] == (4000, 30.0, 0.0, 1)
    )


def test_a_running_runs_rows_name_its_data_as_a_finished_runs_do(tmp_path):
    """A run still going has no summary.json: its settings and data come from its checkpoint, and
    its data column must read as the summary.json's will once it finishes (Source.describe)."""
    import torch

    root = str(tmp_path)
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    fake_run(root, "maze2d-umaze-qt-s1", {2000: 5.0}, checkpoint=False)
    source = dict(
        name="maze2d-umaze",
        path="/d/m.hdf5",
        origin="rebuilt",
        family="maze2d",
        ref_min=12.96,
        ref_max=213.3,
        ref_note="planner",
        env_id="PointMaze_UMaze-v3",
        n_transitions=1_000_000,
        obs_keys=None,
        build="0123456789ab",
    )
    torch.save(
        dict(
            settings=dict(eta=5.0, K=20, lr_period=100000),
            config=dict(mixer="attention", batch_size=64),
            source=source,
        ),
        os.path.join(root, "A", "maze2d-umaze-qt-s1", "checkpoint.pt"),
    )
    ex.collect(root, "A", [grid["maze2d-umaze-qt-s1"]])
    with open(tmp_path / "results" / "A.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["data"] == (
        "dataset maze2d-umaze: origin rebuilt, /d/m.hdf5, 1,000,000 transitions, family maze2d, "
        "eval env PointMaze_UMaze-v3, ref [12.96, 213.3] (planner), build 0123456789ab"
    )
    assert (row["origin"], row["mixer"], row["eta"]) == ("rebuilt", "attention", "5.0")
    assert row["build"] == "0123456789ab"


def test_committed_results_outlive_the_machine_their_runs_ran_on(tmp_path, monkeypatch):
    """A new machine has results/A.csv but no run folders. qdc-s0's committed rows reach its last
    step (20000), so it is done and is not run again; dc-s0's stop at 6000, so it starts anew.
    Collecting qdc-s1 (on disk) keeps both committed runs' rows. When dc-s0 runs again and has
    reproduced its 2000-step score (20.0), its committed 6000 row stays until the rerun gets there;
    a rerun that scores 21.0 at 2000 is another run, and its own log replaces all its rows."""
    root = str(tmp_path)
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    fake_run(root, "maze2d-umaze-qdc-s0", {2000: 10.0, 20000: 40.0}, steps=20_000)
    fake_run(root, "maze2d-umaze-dc-s0", {2000: 20.0, 6000: 30.0})
    ex.collect(root, "A", [grid["maze2d-umaze-qdc-s0"], grid["maze2d-umaze-dc-s0"]])
    for name in ("maze2d-umaze-qdc-s0", "maze2d-umaze-dc-s0"):  # the machine is gone
        for f in os.listdir(os.path.join(root, "A", name)):
            os.remove(os.path.join(root, "A", name, f))
        os.rmdir(os.path.join(root, "A", name))
    assert ex.state(root, "A", grid["maze2d-umaze-qdc-s0"]) == ("done", 20_000)
    assert ex.state(root, "A", grid["maze2d-umaze-dc-s0"]) == ("new", 0)
    fake_run(root, "maze2d-umaze-qdc-s1", {2000: 5.0})
    ex.collect(root, "A", [grid["maze2d-umaze-qdc-s1"]])

    def rows():
        with open(tmp_path / "results" / "A.csv") as f:
            return sorted((r["run"][13:], r["step"], r["score"]) for r in csv.DictReader(f))

    assert rows() == [
        ("dc-s0", "2000", "20.0"),
        ("dc-s0", "6000", "30.0"),
        ("qdc-s0", "2000", "10.0"),
        ("qdc-s0", "20000", "40.0"),
        ("qdc-s1", "2000", "5.0"),
    ]
    fake_run(root, "maze2d-umaze-dc-s0", {2000: 20.0})
    ex.collect(root, "A", [grid["maze2d-umaze-dc-s0"]])
    assert rows()[:2] == [("dc-s0", "2000", "20.0"), ("dc-s0", "6000", "30.0")]
    shutil.rmtree(os.path.join(root, "A", "maze2d-umaze-dc-s0"))
    fake_run(root, "maze2d-umaze-dc-s0", {2000: 21.0})
    ex.collect(root, "A", [grid["maze2d-umaze-dc-s0"]])
    assert rows() == [
        ("dc-s0", "2000", "21.0"),
        ("qdc-s0", "2000", "10.0"),
        ("qdc-s0", "20000", "40.0"),
        ("qdc-s1", "2000", "5.0"),
    ]


def test_verdicts_compare_last_common_evaluations(tmp_path, monkeypatch, capsys):
    """qdc seeds score 10, 12, 14 and dc 1, 2, 3 at step 4000 (qdc s0 also has 6000, unused: dc
    stops at 4000). Means 12 and 2, variances 4 and 1, standard errors 2/√3 = 1.155 and
    1/√3 = 0.577, so the difference is +10.0 ± √(4/3 + 1/3) = ±1.291; Welch's t = 10 / 1.291 =
    7.75 on df (5/3)² / ((4/3)²/2 + (1/3)²/2) = 50/17 = 2.94, beyond the 5 % two-sided critical
    t at df 2 (4.30), so far beyond it at 2.94: holds. On B, qdc (50, 60) against dc (52, 58):
    +0.0 ± √(25 + 9) = 5.8, t = 0 (p = 1) on df 34² / (25² + 9²) = 1156/706 = 1.64: QDC ≈ DC
    holds."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path))
    rows = [
        ("A", "maze2d-umaze", m, seed, step, score)
        for m, scores in (("qdc", (10, 12, 14)), ("dc", (1, 2, 3)))
        for seed, score in enumerate(scores)
        for step in (2000, 4000)
    ]
    rows += [("A", "maze2d-umaze", "qdc", 0, 6000, 99.0)]
    rows += [
        ("A", "maze2d-umaze", "qdc-eta1", seed, step, score)
        for seed, step, score in ((0, 4000, 20.0), (1, 4000, 30.0), (2, 2000, 99.0))
    ]
    rows += [("A", "maze2d-umaze", "qt", 0, 4000, 5.0)]
    rows += [
        ("A", "maze2d-umaze", "dc-select", seed, 4000, score)
        for seed, score in enumerate((4.0, 6.0))
    ]
    rows += [
        ("B", "hopper-medium-replay", m, seed, 20000, score)
        for m, scores in (("qdc", (50, 60)), ("dc", (52, 58)))
        for seed, score in enumerate(scores)
    ]
    for grid in "AB":
        mine = [
            dict(env=env, label=m, seed=seed, step=step, score=score)
            for g, env, m, seed, step, score in rows
            if g == grid
        ]
        write_csv(
            tmp_path / f"{grid}.csv", [dict(o, origin="rebuilt", batch_size=64) for o in mine]
        )
    ex.verdicts()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == ex.RULE and lines[0].startswith("Each verdict is Welch's t-test")
    assert lines[2] == "| claim (paper) | measured here | difference | Welch's test | verdict |"
    lines = lines[2:]  # the table, its header first
    assert (
        "qdc 12.0 ± 1.2 (3 seeds), dc 2.0 ± 0.6 (3 seeds) | +10.0 ± 1.3 "
        "| t = 7.75, df 2.9, p = " in lines[2]
    )
    assert lines[2].endswith(" | holds |") and "4k steps of batch 64" in lines[2]
    assert lines[3].endswith(
        "qdc 12.0 ± 1.2 (3 seeds), qt 5.0 (1 seed) | +7.0 |  "
        "| too few seeds for the test (one seed): no verdict |"
    )
    # the η sweep's row: seed 2 has only reached 2000, so seeds 0 and 1 are compared at 4000:
    # (20 + 30)/2 = 25 ± 5 against dc-select's 5 ± 1 is +20 ± √26 = 5.1, beyond twice its error,
    # the earlier rule's "holds"; t = 20/√26 = 3.92 on df 26² / (25² + 1²) = 676/626 = 1.08, below
    # the critical t at df 1 (12.7) and far below it at df 1.08's: not shown by the test
    assert (
        "qdc-eta1 25.0 ± 5.0 (2 seeds), dc-select 5.0 ± 1.0 (2 seeds) | +20.0 ± 5.1 "
        "| t = 3.92, df 1.1, p = " in lines[5]
    )
    assert lines[5].endswith(
        "| not shown at this budget (it holds by the earlier rule, 2 s.e., not by the test) |"
    )
    assert (
        "qdc 55.0 ± 5.0 (2 seeds), dc 55.0 ± 3.0 (2 seeds) | +0.0 ± 5.8 "
        "| t = 0.00, df 1.6, p = 1.000 "
        "| not rejected at this budget (the test finds no difference) |" in lines[6]
    )
    # grid M still running, both methods planned for 20k: two seeds at 4k, and qdc s0 also at 8k. The row
    # shows the furthest evaluation both methods have (4k: dc has no 8k), and no verdict
    with open(tmp_path / "M.csv", "w", newline="") as f:
        w = csv.DictWriter(
            f, ["env", "label", "seed", "step", "score", "origin", "batch_size", "steps"]
        )
        w.writeheader()
        w.writerows(
            dict(
                env="maze2d-medium",
                label=m,
                seed=seed,
                step=step,
                score=score,
                origin="rebuilt",
                batch_size=64,
                steps=20000,
            )
            for m, base in (("qdc", 90), ("dc", 10))
            for seed, score in enumerate((base, base + 2))
            for step in ((4000, 8000) if (m, seed) == ("qdc", 0) else (4000,))
        )
        w.writerow(
            dict(
                env="maze2d-medium",
                label="bc",
                seed=0,
                step=8000,
                score=30,
                origin="rebuilt",
                batch_size=64,
                steps=20000,
            )
        )
    ex.verdicts()
    lines = capsys.readouterr().out.splitlines()[2:]
    assert lines[7].endswith(
        "4k steps of batch 64: qdc 91.0 ± 1.0 (2 seeds), dc 11.0 ± 1.0 (2 seeds) | +80.0 ± 1.4 "
        "|  | running: no verdict before 20k |"
    )  # no test before 20k
    # qdc against bc: bc's one seed is at 8k, where qdc has seed 0 (90): one seed each, still no verdict
    assert lines[8].endswith(
        "8k steps of batch 64: qdc 90.0 (1 seed), bc 30.0 (1 seed) | +60.0 "
        "|  | running: no verdict before 20k |"
    )
    ex.verdicts(final_evals=True)  # no -final.csv yet: nothing re-evaluated, not "not run"
    lines = capsys.readouterr().out.splitlines()[2:]
    assert lines[2].endswith(
        "| grid A: qdc: no finished run re-evaluated (`final`) | | | not measured |"
    )
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "none"))
    ex.verdicts()
    line = capsys.readouterr().out.splitlines()[4]
    assert line.endswith("| grid A: qdc: not run yet | | | not measured |")


def test_core_hours_add_training_intervals_and_evaluation_times(tmp_path):
    """Rows at steps 100 (4 steps/s) and 300 (2 steps/s, with an evaluation of 50 s):
    100/4 + 200/2 + 50 = 175 s. A second run's evaluation has no time: counted as untimed."""
    d = tmp_path / "A" / "maze2d-umaze-qdc-s0"
    d.mkdir(parents=True)
    (d / "log.csv").write_text(
        "step,steps_per_s,eval_score,eval_seconds\n100,4.0,,\n300,2.0,7.5,50\n"
    )
    fake_run(
        str(tmp_path), "maze2d-umaze-qdc-s1", {2000: 1.0}
    )  # 2000 steps at 4 steps/s, eval untimed
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    hours, untimed = ex.core_hours(
        str(tmp_path), "A", [grid["maze2d-umaze-qdc-s0"], grid["maze2d-umaze-qdc-s1"]]
    )
    assert abs(hours * 3600 - (175 + 500)) < 1e-6 and untimed == 1


def test_final_evaluations_use_disjoint_seeds_and_feed_the_verdicts(tmp_path, monkeypatch, capsys):
    """`final`: finished runs only, each evaluated once from seed 1e6·(seed + 1), the same for
    both methods of a seed; a second call evaluates nothing new. qdc 40, 50 and dc 45, 45 on seeds
    0, 1: means 45 and 45, s.e. 7.071/√2 = 5 and 0, so +0.0 ± 5.0; Welch's t = 0 (p = 1) on
    df 25² / (25²/1 + 0) = 1."""
    root = str(tmp_path)
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    scores = {
        "maze2d-umaze-qdc-s0": 40.0,
        "maze2d-umaze-qdc-s1": 50.0,
        "maze2d-umaze-dc-s0": 45.0,
        "maze2d-umaze-dc-s1": 45.0,
    }
    for name in scores:
        fake_run(root, name, {20000: 1.0}, steps=20_000)
    fake_run(root, "maze2d-umaze-qt-s0", {2000: 1.0})  # not finished: not evaluated
    calls = []

    def fake_eval(checkpoint, episodes, seed):
        name = os.path.basename(os.path.dirname(checkpoint))
        calls.append((name, episodes, seed))
        return dict(
            step=20000,
            score=scores[name],
            score_se=1.0,
            return_mean=2 * scores[name],
            length_mean=300.0,
            success_rate=1.0,
            steps_to_goal=80.0,
            origin="rebuilt",
        )

    monkeypatch.setattr(ex, "eval_only", fake_eval)
    entries = [grid[n] for n in scores] + [grid["maze2d-umaze-qt-s0"]]
    ex.final(root, "A", entries, 30)
    ex.final(root, "A", entries, 30)
    assert sorted(calls) == [
        ("maze2d-umaze-dc-s0", 30, 1_000_000),
        ("maze2d-umaze-dc-s1", 30, 2_000_000),
        ("maze2d-umaze-qdc-s0", 30, 1_000_000),
        ("maze2d-umaze-qdc-s1", 30, 2_000_000),
    ]
    with open(tmp_path / "results" / "A-final.csv") as f:
        rows = list(csv.DictReader(f))
    assert (
        len(rows) == 4 and {r["episodes"] for r in rows} == {"30"} and rows[0]["length"] == "300.0"
    )
    capsys.readouterr()
    ex.verdicts(final_evals=True)
    line = capsys.readouterr().out.splitlines()[4]
    assert "20k steps, final checkpoints, 30 episodes each" in line
    assert (
        "qdc 45.0 ± 5.0 (2 seeds), dc 45.0 ± 0.0 (2 seeds) | +0.0 ± 5.0 "
        "| t = 0.00, df 1.0, p = 1.000 | not shown at this budget |"
    ) in line


def test_welch_t_and_df_by_hand():
    """a = (1, 3, 5), b = (0, 2): means 3 and 1, variances (4 + 0 + 4)/2 = 4 and (1 + 1)/1 = 2, so
    v_a/n_a = 4/3 and v_b/n_b = 1: t = 2 / √(7/3) = 1.309307 and df = (7/3)² / ((4/3)²/2 + 1²/1)
    = (49/9) / (17/9) = 49/17 = 2.882353. a = (4, 6), b = (0, 2): variances 2 and 2, v/n = 1 a
    side: t = 4 / √2 = 2√2 = 2.828427 and df = 2² / (1²/1 + 1²/1) = 2; with 2 degrees of freedom
    the two-sided p of t is 1 − t/√(2 + t²) = 1 − 2√2/√10 = 1 − 2/√5 = 0.105573."""
    t, df, p = ex.welch([1.0, 3.0, 5.0], [0.0, 2.0])
    assert t == pytest.approx(1.309307, abs=1e-6)
    assert df == pytest.approx(2.882353, abs=1e-6)
    t, df, p = ex.welch([4.0, 6.0], [0.0, 2.0])
    assert t == pytest.approx(2.828427, abs=1e-6)
    assert df == pytest.approx(2.0, abs=1e-9)
    assert p == pytest.approx(0.105573, abs=1e-6)
    assert ex.welch([0.0, 2.0], [4.0, 6.0])[0] == pytest.approx(-2.828427, abs=1e-6)  # a − b
    assert ex.welch([3.0, 3.0], [1.0, 1.0]) is None  # no spread on either side: no t
    with pytest.raises(ValueError, match="two or more a side"):
        ex.welch([3.0], [1.0, 2.0])


def test_verdict_text_says_where_the_test_and_the_earlier_rule_disagree():
    """(4, 6) against (0, 2): d = 4 ± √2, 2.83 standard errors, which the earlier rule (beyond 2
    s.e.) called "holds"; Welch's p is 0.106 (test_welch_t_and_df_by_hand): not shown, and the text
    says so, either way round. An "≈" claim on them is not rejected by the test, and the text says
    that the earlier rule would have rejected it; finding no difference never reads "holds".
    (10, 12, 14) against (1, 2, 3): t = 7.75 on df 50/17 = 2.94, beyond the 5 % critical t at df 2
    (4.30), which falls as df grows: the claim holds, and swapped it goes the other way. One seed a
    side: no test."""
    test = ex.welch([4.0, 6.0], [0.0, 2.0])
    assert (
        ex.verdict_text(">", 4.0, 2**0.5, 2, 2, test)
        == "not shown at this budget (it holds by the earlier rule, 2 s.e., not by the test)"
    )
    back = ex.welch([0.0, 2.0], [4.0, 6.0])
    assert ex.verdict_text(">", -4.0, 2**0.5, 2, 2, back) == (
        "not shown at this budget (it goes the other way by the earlier rule, 2 s.e., "
        "not by the test)"
    )
    assert (
        ex.verdict_text("≈", 4.0, 2**0.5, 2, 2, test)
        == "not rejected at this budget (the test finds no difference; beyond 2 s.e.)"
    )
    assert (
        ex.verdict_text(
            "≈", 1.0, (2 / 3) ** 0.5, 3, 3, ex.welch([11.0, 12.0, 13.0], [10.0, 11.0, 12.0])
        )
        == "not rejected at this budget (the test finds no difference)"
    )
    far = ex.welch([10.0, 12.0, 14.0], [1.0, 2.0, 3.0])
    se = (5 / 3) ** 0.5
    assert far[0] == pytest.approx(7.745967, abs=1e-6)
    assert far[1] == pytest.approx(50 / 17, abs=1e-9)
    assert ex.verdict_text(">", 10.0, se, 3, 3, far) == "holds"
    # the same gap the other way round: significant against the claim
    against = ex.welch([1.0, 2.0, 3.0], [10.0, 12.0, 14.0])
    assert ex.verdict_text(">", -10.0, se, 3, 3, against) == "goes the other way"
    assert ex.verdict_text("≈", 10.0, se, 3, 3, far) == "does not hold at this budget"
    near = ex.welch([11.0, 12.0, 13.0], [10.0, 11.0, 12.0])  # d = 1 ± √(2/3), within 2 s.e.
    assert ex.verdict_text(">", 1.0, (2 / 3) ** 0.5, 3, 3, near) == "not shown at this budget"
    assert (
        ex.verdict_text(">", 7.0, float("nan"), 3, 1, None)
        == "too few seeds for the test (one seed): no verdict"
    )


def test_final_verdicts_pair_only_rows_from_the_same_start_states(tmp_path, monkeypatch, capsys):
    """M-final.csv: qdc on maze2d-medium at seeds 0 and 1 (90, 94) from final_reset_seed,
    1e6·(s + 1). peers-final.csv: d3rlpy's DT at both seeds from 10000 + 1000·1e6·(s + 1), the
    seeds peers.py's `final` used before the rule was one: set beside nothing. Seed 0 evaluated
    again by the rule (20.0) and seed 1 not: seed 0 alone is compared (92 ± 2 against 20, one
    seed: no test), and the row says seed 1 was left out."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path))
    base = dict(grid="M", env="maze2d-medium", step=20000, episodes=50, origin="rebuilt")
    qdc = [
        dict(base, run=f"qdc-s{s}", label="qdc", seed=s, eval_seed=(s + 1) * 10**6, score=sc)
        for s, sc in ((0, 90.0), (1, 94.0))
    ]
    ex.write_rows(str(tmp_path / "M-final.csv"), ex.FINAL_FIELDS, qdc)
    old = [
        dict(
            base,
            grid="peers",
            run=f"dt-s{s}",
            label="d3rlpy-dt",
            seed=s,
            eval_seed=10000 + 1000 * (s + 1) * 10**6,
            score=sc,
        )
        for s, sc in ((0, 22.5), (1, 9.4))
    ]
    peers_final = str(tmp_path / "peers-final.csv")
    ex.write_rows(peers_final, ex.FINAL_FIELDS, old)
    claim = "d3rlpy's own code and defaults"
    ex.verdicts(final_evals=True)
    line = next(x for x in capsys.readouterr().out.splitlines() if claim in x)
    assert line.endswith(
        "| peers: d3rlpy-dt: its `final` rows (seeds 0, 1) started from other start states than "
        "qdc's (an earlier rule), so they are set beside none | | | not measured |"
    )
    again = dict(old[0], eval_seed=1_000_000, score=20.0)
    ex.write_rows(peers_final, ex.FINAL_FIELDS, [again, old[1]])
    ex.verdicts(final_evals=True)
    line = next(x for x in capsys.readouterr().out.splitlines() if claim in x)
    assert line.endswith(
        "qdc 92.0 ± 2.0 (2 seeds), d3rlpy-dt 20.0 (1 seed) (d3rlpy-dt seed 1 started elsewhere, "
        "left out) | +72.0 |  | too few seeds for the test (one seed): no verdict |"
    )


def test_cross_evaluates_each_checkpoint_once_from_every_seeds_start_states(tmp_path, monkeypatch):
    """`cross M --only large-qdc-s`: the three finished qdc runs on maze2d-large (not the 50k extension,
    not dc's run), each from start states 10000, 11000 and 12000 (qdc.eval_seed), on its own 10
    episodes: 9 evaluations, and none when run again. The table: a row per checkpoint, a column per
    seed's start states; seed 2's start states cost 30 points, seed 2's checkpoint 20, and on its own
    states it arrives in 0.6 of 10 episodes: 6."""
    import report

    root = str(tmp_path)
    names = [f"maze2d-large-qdc-s{k}" for k in range(3)]
    for n in names + ["maze2d-large-dc-s0", "maze2d-large-qdc-s0-50k"]:
        fake_run(root, n, {20000: 1.0}, steps=50_000 if n.endswith("50k") else 20_000, grid="M")
    calls = []

    def fake_eval(checkpoint, episodes, seed):
        name = os.path.basename(os.path.dirname(checkpoint))
        calls.append((name, episodes, seed))
        k, start = int(name[-1]), (seed - 10_000) // 1_000
        return dict(
            step=20000,
            score=99.0 - 30 * (start == 2) - 20 * (k == 2),
            score_se=1.0,
            return_mean=400.0,
            length_mean=800.0,
            success_rate=0.6 if k == start == 2 else 1.0,
            steps_to_goal=300.0,
            origin="rebuilt",
        )

    monkeypatch.setattr(ex, "eval_only", fake_eval)
    entries = ex.select(ex.GRIDS["M"], only="large-qdc-s") + ex.select(
        ex.GRIDS["M"], only="large-dc-s0"
    )
    ex.cross(root, "M", entries)
    ex.cross(root, "M", entries)
    assert sorted(c for c in calls if "qdc" in c[0]) == [
        (n, 10, 10_000 + 1_000 * s) for n in names for s in range(3)
    ]
    assert [c for c in calls if "dc-s0" in c[0] and "qdc" not in c[0]] == [
        ("maze2d-large-dc-s0", 10, 10_000)
    ]
    monkeypatch.setattr(report.ex, "RESULTS", ex.RESULTS)
    table = report.cross("M", "maze2d-large", "qdc").splitlines()
    assert (
        table[0]
        == "| checkpoint | seed 0's start states | seed 1's start states | seed 2's start states |"
    )
    assert table[2:] == [
        "| qdc s0 | 99.0 (10 of 10 arrive) | 99.0 (10 of 10 arrive) | 69.0 (10 of 10 arrive) |",
        "| qdc s1 | 99.0 (10 of 10 arrive) | 99.0 (10 of 10 arrive) | 69.0 (10 of 10 arrive) |",
        "| qdc s2 | 79.0 (10 of 10 arrive) | 79.0 (10 of 10 arrive) | 49.0 (6 of 10 arrive) |",
    ]
    assert "no bc rows" in report.cross("M", "maze2d-large", "bc")


def test_alone_evaluates_the_q_term_actors_by_bcs_rule_on_their_own_and_on_finals_start_states(
    tmp_path, monkeypatch, capsys
):
    """`alone M`: of five finished runs on maze2d-medium at seed 1, only qdc's and qdc-eta1's actors
    were trained with the Q term (bc and dc have no critic; the 50k extension is the same run again).
    Each acts by bc's rule: one target, 300 (Maze2D's first), no candidates, no critic at inference,
    from seed 1's own start states 11000 on its 10 episodes and from final's 2,000,000 on 30: four
    evaluations, none when run again; a further rule (--rule) adds one evaluation per selected run,
    from its own start states, bc's run included. The tables set each beside the run's own score and
    bc's, on the same start states."""
    import report

    root = str(tmp_path)
    names = [
        "maze2d-medium-qdc-s1",
        "maze2d-medium-qdc-eta1-s1",
        "maze2d-medium-bc-s1",
        "maze2d-medium-dc-s1",
    ]
    for n in names + ["maze2d-medium-qdc-s0-50k"]:
        fake_run(root, n, {20000: 1.0}, steps=50_000 if n.endswith("50k") else 20_000, grid="M")
    calls = []

    def fake_eval(checkpoint, episodes, seed, inference=()):
        name = os.path.basename(os.path.dirname(checkpoint))
        calls.append((name, episodes, seed, tuple(inference)))
        critic = "--critic-rtg" in inference  # the critic's own R̂ lifts the score 19 points
        return dict(
            step=20000,
            score=80.0 + (seed > 100_000) + 19 * critic,
            score_se=1.0,
            return_mean=324.0,
            length_mean=600.0,
            success_rate=0.9,
            steps_to_goal=200.0,
            origin="rebuilt",
            chosen={"300": 1 - 0.4 * critic, "critic": 0.4 * critic},
        )  # stays 324 / (0.9 · 400): 90 %

    monkeypatch.setattr(ex, "eval_only", fake_eval)
    entries = [
        r for r in ex.GRIDS["M"] if r["name"] in names or r["name"] == "maze2d-medium-qdc-s0-50k"
    ]
    assert len(entries) == 5
    ex.alone(root, "M", entries, 30)
    qdcs = ex.select(entries, only="qdc")
    ex.alone(root, "M", qdcs, 30, rules=["--n-candidates 7 --critic-rtg"])
    ex.alone(root, "M", qdcs, 30, rules=["--n-candidates 7 --critic-rtg"])
    rule = ("--n-candidates", "1", "--no-critic-rtg", "--targets", "300")
    assert ex.bc_rule("maze2d-large") == " ".join(rule)
    assert sorted(calls) == sorted(
        [(n, e, s, rule) for n in names[:2] for e, s in ((10, 11_000), (30, 2_000_000))]
        + [(n, 10, 11_000, ("--n-candidates", "7", "--critic-rtg")) for n in names[:2]]
    )
    calls.clear()  # another target for bc's actor: a rule for every run selected
    ex.alone(root, "M", ex.select(entries, only="bc-s"), 30, rules=["--targets 20"])
    assert calls == [("maze2d-medium-bc-s1", 10, 11_000, ("--targets", "20"))]
    with pytest.raises(ValueError, match="no target returns"):
        ex.bc_rule("cartpole-replay")  # a family outside qdc.ENV_SETTINGS
    fields = [
        "grid",
        "run",
        "label",
        "method",
        "env",
        "seed",
        "step",
        "score",
        "success_rate",
        "steps",
        "return",
        "length",
        "steps_to_goal",
        "batch_size",
        "origin",
    ]
    ex.write_rows(
        os.path.join(ex.RESULTS, "M.csv"),
        fields,
        [  # qdc's 20k: 380 / (1.0 · 400) stays 95 %
            dict(
                grid="M",
                run=f"maze2d-medium-{m}-s1",
                label=m,
                method=m,
                env="maze2d-medium",
                seed=1,
                step=st,
                score=sc,
                success_rate=sr,
                steps=20000,
                **{"return": ret},
                length=600,
                steps_to_goal=t,
                batch_size=64,
                origin="rebuilt",
            )
            for m, st, sc, sr, ret, t in (
                ("qdc", 18000, 50.0, 0.5, 100, 300),
                ("qdc", 20000, 95.0, 1.0, 380, 200),
                ("bc", 20000, 12.0, 0.7, 56, 400),
            )
        ],
    )  # bc: 56 / (0.7 · 200) = 40 %
    ex.write_rows(
        os.path.join(ex.RESULTS, "M-final.csv"),
        ex.FINAL_FIELDS,
        [
            dict(
                grid="M",
                run=f"maze2d-medium-{m}-s1",
                label=m,
                method=m,
                env="maze2d-medium",
                seed=1,
                step=20000,
                episodes=30,
                eval_seed=2_000_000,
                score=sc,
                success_rate=sr,
            )
            for m, sc, sr in (("qdc", 90.0, 1.0), ("bc", 10.0, 0.5))
        ],
    )
    monkeypatch.setattr(report.ex, "RESULTS", ex.RESULTS)
    table = report.alone("M", "maze2d-medium").splitlines()
    assert table[0].startswith(
        "| run | own rule, its last evaluation | bc's rule | bc | own rule, `final`'s episodes |"
    )
    assert table[2:] == [
        "| qdc s1 | 95.0 (10 of 10 arrive, stay 95 %) | 80.0 (9 of 10 arrive, stay 90 %) | 12.0 (7 of 10 arrive, "
        "stay 40 %) | 90.0 (30 of 30 arrive) | 81.0 (27 of 30 arrive, stay 90 %) | 10.0 (15 of 30 arrive) |",
        "| qdc-eta1 s1 |  | 80.0 (9 of 10 arrive, stay 90 %) | 12.0 (7 of 10 arrive, stay 40 %) |  "
        "| 81.0 (27 of 30 arrive, stay 90 %) | 10.0 (15 of 30 arrive) |",
    ]  # no rows of its own in M.csv or M-final.csv; bc's are the seed's
    assert "no rows on maze2d-large" in report.alone("M", "maze2d-large")
    table = report.rules(
        "M", "maze2d-medium", "qdc"
    ).splitlines()  # the 30 fresh episodes are not here
    assert table[0] == "| rule | seed 1 | critic's R̂ acted on |"
    assert table[2:] == [
        "| its own (the run's last evaluation) | 95.0 (10 of 10 arrive, stay 95 %) | |",
        "| `--n-candidates 1 --no-critic-rtg --targets 300` | 80.0 (9 of 10 arrive, stay 90 %) | none |",
        "| `--n-candidates 7 --critic-rtg` | 99.0 (9 of 10 arrive, stay 90 %) | 40 % of steps |",
    ]
    assert report.rules("M", "maze2d-medium", "bc").splitlines()[2:] == [
        "| its own (the run's last evaluation) | 12.0 (7 of 10 arrive, stay 40 %) | |",
        "| `--targets 20` | 80.0 (9 of 10 arrive, stay 90 %) | none |",
    ]
    assert "no dc rows" in report.rules("M", "maze2d-medium", "dc")
    capsys.readouterr()  # the verdict row: qdc's actor by bc's rule (its own start states) vs bc
    ex.verdicts()
    line = next(x for x in capsys.readouterr().out.splitlines() if "maze2d-medium; no number" in x)
    assert line.endswith(
        "maze2d-medium (rebuilt data), 20k steps of batch 64: qdc by bc's rule 80.0 (1 seed), "
        "bc 12.0 (1 seed) | +68.0 |  "
        "| too few seeds for the test (one seed): no verdict |"
    )
    ex.verdicts(final_evals=True)  # and on final's start states: 81.0 against bc's 10.0
    line = next(x for x in capsys.readouterr().out.splitlines() if "maze2d-medium; no number" in x)
    assert (
        "30 episodes each on seeds no other seed shares: qdc by bc's rule 81.0 (1 seed), bc 10.0 (1 seed) | +71.0 |"
        in line
    )


def test_rows_carry_their_runs_build_and_no_verdict_spans_two_builds(tmp_path, monkeypatch, capsys):
    """collect's and final's rows carry the build that the run's summary.json's source line names,
    and an empty one for a run from before builds were recorded. qdc ran on build a…, dc s0 on b…
    and dc s1 on one not recorded: the claim qdc > dc gets no verdict, its line naming the builds;
    once both dc runs name a…, the claim is tested (qdc 40, 50 against dc 10, 12)."""
    root = str(tmp_path)
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    line = "dataset maze2d-umaze: origin rebuilt, /d/m.hdf5, ref [1, 2] (planner), build "
    builds = {"qdc-s0": "a" * 12, "qdc-s1": "a" * 12, "dc-s0": "b" * 12, "dc-s1": ""}
    scores = {"qdc-s0": 40.0, "qdc-s1": 50.0, "dc-s0": 10.0, "dc-s1": 12.0}

    def record(name, build):
        path = os.path.join(root, "A", f"maze2d-umaze-{name}", "summary.json")
        summary = json.load(open(path))
        summary["source"] = line + build if build else line[: -len(", build ")]
        json.dump(summary, open(path, "w"))

    for name, build in builds.items():
        fake_run(root, f"maze2d-umaze-{name}", {20000: scores[name]}, steps=20_000)
        record(name, build)
    entries = [grid[f"maze2d-umaze-{n}"] for n in builds]
    ex.collect(root, "A", entries)

    def fake_eval(checkpoint, episodes, seed):
        name = os.path.basename(os.path.dirname(checkpoint))[len("maze2d-umaze-") :]
        return dict(step=20000, score=scores[name], return_mean=1.0, length_mean=300.0, origin="")

    monkeypatch.setattr(ex, "eval_only", fake_eval)
    ex.final(root, "A", entries, 30)
    for csv_name in ("A.csv", "A-final.csv"):
        with open(tmp_path / "results" / csv_name) as f:
            got = {o["run"][len("maze2d-umaze-") :]: o["build"] for o in csv.DictReader(f)}
        assert got == builds
    capsys.readouterr()
    ex.verdicts()
    assert (
        capsys.readouterr()
        .out.splitlines()[4]
        .endswith(
            "| maze2d-umaze: qdc and dc ran on builds aaaaaaaaaaaa, bbbbbbbbbbbb, not recorded "
            "| | | not measured |"
        )
    )
    for name in ("dc-s0", "dc-s1"):
        record(name, "a" * 12)
    ex.collect(root, "A", entries)
    capsys.readouterr()
    ex.verdicts()
    assert (
        "qdc 45.0 ± 5.0 (2 seeds), dc 11.0 ± 1.0 (2 seeds) | +34.0 ± 5.1 |"
        in (capsys.readouterr().out.splitlines()[4])
    )


def test_final_keeps_rows_another_final_process_wrote_meanwhile(tmp_path, monkeypatch):
    """Two `final` processes side by side (one per core): while this one evaluates, the other adds
    its row to A-final.csv. Both rows must be there at the end. Holding the rows read at the start
    and writing them back lost the other's row (it happened to QDC's seed 2 on the grid's machine)."""
    root = str(tmp_path)
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    os.makedirs(tmp_path / "results")
    path = str(tmp_path / "results" / "A-final.csv")
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    fake_run(root, "maze2d-umaze-qt-s1", {20000: 1.0}, steps=20_000)
    other = dict.fromkeys(ex.FINAL_FIELDS, "")
    other.update(
        grid="A",
        run="maze2d-umaze-qdc-s2",
        label="qdc",
        method="qdc",
        env="maze2d-umaze",
        seed=2,
        step=20000,
        episodes=50,
        score=54.0,
    )

    def fake_eval(checkpoint, episodes, seed):
        before = list(csv.DictReader(open(path))) if os.path.isfile(path) else []
        ex.write_rows(path, ex.FINAL_FIELDS, before + [other])  # the other process adds its row
        return dict(
            step=20000,
            score=44.9,
            score_se=2.2,
            return_mean=102.9,
            length_mean=300.0,
            success_rate=0.96,
            steps_to_goal=87.3,
            origin="rebuilt",
        )

    monkeypatch.setattr(ex, "eval_only", fake_eval)
    ex.final(root, "A", [grid["maze2d-umaze-qt-s1"]], 50)
    with open(path) as f:
        rows = {o["run"]: o["score"] for o in csv.DictReader(f)}
    assert rows == {"maze2d-umaze-qdc-s2": "54.0", "maze2d-umaze-qt-s1": "44.9"}
    assert sorted(os.listdir(tmp_path / "results")) == [
        "A-final.csv",
        "A-final.csv.lock",
    ]  # no temporary left


def test_report_rewrites_only_its_blocks_from_the_csv(tmp_path):
    """scripts/report.py: qdc scores 10 and 20 at step 2000 (seeds 0 and 1), so `scores A` gives
    15.0 ± 5.0 (std 7.071, over √2); the old grids' "dc" shows as bc ("dc"). Only the text between a
    marker line and `<!-- end generated -->` changes, a marker quoted inside a sentence is left alone,
    and a second rewrite changes nothing. A dataset table keeps the row of a file no longer on disk."""
    import report

    os.makedirs(tmp_path / "results")
    fields = [
        "grid",
        "run",
        "label",
        "method",
        "env",
        "seed",
        "step",
        "score",
        "batch_size",
        "origin",
    ]
    rows = [
        dict(
            grid="A",
            run=f"maze2d-umaze-{m}-s{s}",
            label=m,
            method=m,
            env="maze2d-umaze",
            seed=s,
            step=2000,
            score=v,
            batch_size=64,
            origin="rebuilt",
        )
        for m, s, v in (("qdc", 0, 10.0), ("qdc", 1, 20.0), ("dc", 0, 30.0))
    ]
    ex.write_rows(str(tmp_path / "results" / "A.csv"), fields, rows)
    doc = (
        "Intro, quoting `<!-- generated: NAME -->` in a sentence.\n<!-- generated: scores A -->\nstale\n"
        "<!-- end generated -->\nmiddle\n<!-- generated: curve A by=seed -->\n<!-- end generated -->\nend\n"
    )
    new = report.rewrite(doc)
    assert new.startswith(
        "Intro, quoting `<!-- generated: NAME -->` in a sentence.\n<!-- generated: scores A -->\n"
    )
    assert (
        "stale" not in new and "\nmiddle\n" in new and new.endswith("<!-- end generated -->\nend\n")
    )
    assert "| qdc | maze2d-umaze (rebuilt) | 2000 | 64 | 10.0 (s0), 20.0 (s1) | 15.0 ± 5.0 |" in new
    assert '| bc ("dc") | maze2d-umaze (rebuilt) | 2000 | 64 | 30.0 (s0) | 30.0 |' in new
    assert "| qdc s1 | 20.0 |" in new
    assert report.rewrite(new) == new
    old = "| maze2d-umaze | 1,000,000 | 12,494 | 6.4 ± 13.4 | 12.96 / 213.30 | 23.85 / 161.86 | rebuilt, 2026-12-17 |"
    table = report.data_table("maze2d", [], old=old)
    assert (
        old in table.splitlines()
        and "| maze2d-large | not built when this table was made | | | | | |" in table.splitlines()
    )


def test_paths_draws_the_seed_it_is_given_into_a_file_of_that_seeds_name(monkeypatch, tmp_path):
    """`paths M --seed 2` draws seed 2's checkpoints, beside (not over) seed 0's pictures."""
    got = []
    monkeypatch.setattr(
        ex, "paths", lambda root, grid, entries, seed=0: got.append((grid, seed, len(entries)))
    )
    ex.main(["paths", "M", "--seed", "2", "--only", "maze2d-large-qdc-s2", "--root", str(tmp_path)])
    ex.main(["paths", "M", "--only", "maze2d-large-qdc-s2", "--root", str(tmp_path)])
    assert got == [("M", 2, 1), ("M", 0, 1)]
    assert ex.paths_file("M", "maze2d-large", 0) == os.path.join(
        ex.RESULTS, "M-paths-maze2d-large.jsonl"
    )
    assert ex.paths_file("M", "maze2d-large", 2) == os.path.join(
        ex.RESULTS, "M-paths-maze2d-large-s2.jsonl"
    )


def test_trend_is_the_least_squares_slope_of_the_second_half():
    """Evaluations at 10k, 12k, 14k scoring 0, 2, 4 rise 1 point per 1000 steps; the one at 2k
    (100) is before half of 20k and left out. A level second half has slope 0."""
    assert ex.trend(
        [(2000, 100.0), (10_000, 0.0), (12_000, 2.0), (14_000, 4.0)], 20_000
    ) == pytest.approx(1.0)
    assert ex.trend([(10_000, 5.0), (15_000, 9.0), (20_000, 5.0)], 20_000) == pytest.approx(
        0.0, abs=1e-12
    )
    assert ex.trend([(18_000, 3.0), (20_000, 2.0)], 20_000) == pytest.approx(-0.5)
    assert ex.trend([(2000, 1.0), (20_000, 2.0)], 20_000) != ex.trend(
        [(2000, 1.0), (20_000, 2.0)], 20_000
    )  # nan


def test_a_line_rises_when_its_fitted_rise_beats_the_noise_of_one_point():
    """Seeds at 10k/20k scoring (0, 10) and (4, 8): the mean (2, 9) rises 7 across the half. With
    every evaluation's s.e. 9.8 a point of the mean has √(2·9.8²)/2 = 6.93 of noise: it rises;
    with 10, 7.07: it does not. An evaluation before 10k (2k) or one only seed 0 has (18k) is left out."""

    def line(se):
        return [
            {2000: (90.0, 0.0), 10_000: (0.0, se), 18_000: (50.0, se), 20_000: (10.0, se)},
            {2000: (0.0, 0.0), 10_000: (4.0, se), 20_000: (8.0, se)},
        ]

    assert ex.rises(line(0.0), 20_000) and ex.rises(line(9.8), 20_000)
    assert not ex.rises(line(10.0), 20_000)
    assert not ex.rises([{20_000: (5.0, 0.0)}], 20_000)  # one point: no line


def dc_line():
    """dc's runs at seeds 0 and 1 (20k steps), and the extension of seed 0's to 50k."""
    line = ex.runs("dc", "maze2d-medium", (0, 1), 20_000, 2_000)
    return line, ex.extended(line, 50_000)


def write_run(root, r, evals, steps=None):
    """fake_run again (anew), its checkpoint naming the run."""
    d = os.path.join(root, "A", r["name"])
    if os.path.isdir(d):
        shutil.rmtree(d)
    fake_run(root, r["name"], evals, steps=steps)
    open(os.path.join(d, "checkpoint.pt"), "w").write(f"weights of {r['name']}")


def test_an_extension_waits_for_its_line_then_runs_only_if_the_line_still_rises(tmp_path):
    """dc's seeds 0 and 1 at 10k/20k: (0, 10) and (4, 8), mean (2, 9), slope +0.7 per 1000 steps:
    seed 0 goes on to 50k from a copy of its folder (its own untouched), and only its rows past
    20k are the extension's. With seed 1 at (20, 0) the mean is (10, 5): slope −0.5, not run
    (though seed 0 alone rises); with (10, 0), a level (5, 5), not run either.
    Without seed 0's checkpoint there is nothing to continue: not run either."""
    root = str(tmp_path)
    line, ext = dc_line()
    assert (
        ext["name"] == "maze2d-medium-dc-s0-50k"
        and ext["label"] == "dc-50k"
        and ext["steps"] == 50_000
    )
    write_run(root, line[0], {10_000: 0.0, 20_000: 10.0}, steps=20_000)
    write_run(root, line[1], {10_000: 4.0})  # seed 1 still running
    assert ex.state(root, "A", ext) == ("wait", 0)
    write_run(root, line[1], {10_000: 4.0, 20_000: 8.0}, steps=20_000)
    assert ex.state(root, "A", ext) == ("new", 0)
    cmd = ex.command(root, "A", ext)
    d = os.path.join(root, "A", ext["name"])
    assert cmd[-4:] == ["--resume", d, "--steps", "50000"]
    assert open(os.path.join(d, "checkpoint.pt")).read() == f"weights of {line[0]['name']}"
    assert sorted(os.listdir(d)) == ["checkpoint.pt", "log.csv"]  # no summary.json: not done
    assert ex.state(root, "A", ext) == ("partial", 20_000)
    with open(os.path.join(d, "log.csv"), "a", newline="") as f:  # the extension's first evaluation
        csv.DictWriter(f, FIELDS).writerow(
            dict(
                step=22_000,
                critic=1,
                bc=1,
                eval_score=12.0,
                eval_return=24.0,
                eval_success=0.5,
                steps_per_s=2.0,
            )
        )
    ex.collect(root, "A", line + [ext])
    with open(tmp_path / "results" / "A.csv") as f:
        rows = [(o["label"], o["seed"], o["step"], o["score"]) for o in csv.DictReader(f)]
    assert rows == [
        ("dc", "0", "10000", "0.0"),
        ("dc", "0", "20000", "10.0"),
        ("dc", "1", "10000", "4.0"),
        ("dc", "1", "20000", "8.0"),
        ("dc-50k", "0", "22000", "12.0"),
    ]
    # core-hours: seed 0's 20k and seed 1's 20k at 4 steps/s, the extension's 2k at 2 steps/s only
    assert ex.core_hours(root, "A", line + [ext])[0] * 3600 == pytest.approx(
        2 * 20_000 / 4 + 2000 / 2
    )
    shutil.rmtree(d)
    write_run(root, line[1], {10_000: 20.0, 20_000: 0.0}, steps=20_000)
    assert ex.state(root, "A", ext) == ("flat", 0)
    write_run(
        root, line[1], {10_000: 10.0, 20_000: 0.0}, steps=20_000
    )  # mean (5, 5): level is not rising
    assert ex.state(root, "A", ext) == ("flat", 0)
    write_run(root, line[1], {10_000: 4.0, 20_000: 8.0}, steps=20_000)
    os.remove(os.path.join(root, "A", line[0]["name"], "checkpoint.pt"))
    assert ex.state(root, "A", ext) == ("gone", 0)


def test_the_eta_prices_each_run_at_its_methods_measured_cost_of_a_step(tmp_path, capsys):
    """qdc's seed 0 took 100/4 + 200/2 + 50 = 175 s for 300 steps (evaluation included): 7/12 s a
    step; bc's seed 1 (grid A's "dc") 200 steps at 10 steps/s: 0.1 s. Left: qdc 19700 + 20000
    steps at 7/12 s, bc 19800 + 20000 at 0.1 s: 27138.3 s, 3.77 h on two processes. With no run
    measured the time is unknown."""
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    qdc0, qdc1, bc0, bc1 = (
        grid[f"maze2d-umaze-{n}"] for n in ("qdc-s0", "qdc-s1", "dc-s0", "dc-s1")
    )
    ex.status(str(tmp_path), "A", [qdc1], jobs=2)
    assert "20000 steps left, time unknown" in capsys.readouterr().out
    for r, log in ((qdc0, "100,4.0,,\n300,2.0,7.5,50\n"), (bc1, "200,10.0,,\n")):
        d = tmp_path / "A" / r["name"]
        d.mkdir(parents=True)
        (d / "log.csv").write_text("step,steps_per_s,eval_score,eval_seconds\n" + log)
    cost = ex.seconds_per_step(str(tmp_path), "A", [qdc0, qdc1, bc0, bc1])
    assert cost[("maze2d-umaze", "qdc")] == pytest.approx(7 / 12) and cost[
        ("maze2d-umaze", "bc")
    ] == pytest.approx(0.1)
    ex.status(str(tmp_path), "A", [qdc0, qdc1, bc0, bc1], jobs=2)
    assert (
        f"{19700 + 20000 + 19800 + 20000} steps left, about 3.8 h of 2 process(es)"
        in capsys.readouterr().out
    )


def test_status_counts_a_run_as_running_while_its_task_touches_its_output(tmp_path, capsys):
    """Three unfinished runs: one whose NAME.out moved 10 s ago (a live task touches it every 30 s)
    runs; one whose .out last moved 3 minutes ago (its task is gone) waits, as does one with none.
    A finished run with a fresh .out is done."""
    grid = {r["name"]: r for r in ex.GRIDS["A"]}
    live, gone, new, done = (
        grid[f"maze2d-umaze-{n}"] for n in ("qdc-s0", "dc-s0", "qt-s0", "qdc-s1")
    )
    for r in (live, gone):
        fake_run(str(tmp_path), r["name"], {2000: 1.0})
    fake_run(str(tmp_path), done["name"], {20000: 1.0}, steps=20_000)
    now = __import__("time").time()
    for r, age in ((live, 10), (gone, 180), (done, 10)):
        out = tmp_path / "A" / (r["name"] + ".out")
        out.write_text("step 2000\n")
        os.utime(out, (now - age, now - age))
    assert [ex.running(str(tmp_path), "A", r) for r in (live, gone, new, done)] == [
        True,
        False,
        False,
        True,
    ]
    ex.status(str(tmp_path), "A", [live, gone, new, done], jobs=2)
    out = capsys.readouterr().out
    assert "grid A: 1 done, 1 running, 2 waiting;" in out
    assert f"running   {live['name']}" in out and f"waiting   {gone['name']}" in out


def test_list_leaves_a_finished_runs_folder_as_it_is(tmp_path):
    """`list` prints each run's command; for a finished run that must not clear its folder (only a
    run that stopped before its first checkpoint starts again from an empty one)."""
    (r,) = ex.select(ex.GRIDS["A"], only="maze2d-umaze-qdc-s0")
    fake_run(str(tmp_path), r["name"], {20000: 1.0}, steps=20_000)
    d = tmp_path / "A" / r["name"]
    ex.main(["list", "A", "--root", str(tmp_path), "--only", "maze2d-umaze-qdc-s0"])
    assert sorted(os.listdir(d)) == ["checkpoint.pt", "log.csv", "summary.json"]
    assert ex.state(str(tmp_path), "A", r) == ("done", 20_000)


def test_skip_leaves_out_grid_ms_extensions_and_line_c():
    """--skip=-50k,-100k,-eta1,-qt keeps M's lines (a) and (b): qdc, dc and bc on both mazes, 3
    seeds each; -100k alone is dc at DC's budget on maze2d-medium, 3 seeds."""
    kept = ex.select(ex.GRIDS["M"], skip="-50k,-100k,-eta1,-qt")
    assert len(kept) == 18 and {r["label"] for r in kept} == {"qdc", "dc", "bc"}
    dc = ex.select(ex.GRIDS["M"], only="-100k")
    assert [(r["env"], r["label"], r["seed"], r["steps"]) for r in dc] == [
        ("maze2d-medium", "dc-100k", seed, 100_000) for seed in (0, 1, 2)
    ]
    assert [r["name"] for r in ex.select(ex.GRIDS["M"], only="large-dc", skip="-50k")] == [
        "maze2d-large-dc-s0",
        "maze2d-large-dc-s1",
        "maze2d-large-dc-s2",
    ]
    assert len(ex.select(ex.GRIDS["M"])) == 43


def test_goal_splits_a_maze_score_into_arrival_and_stay(tmp_path, monkeypatch):
    """qdc arrives after 168 steps in every episode and returns 407 of the 600 − 168 = 432 steps
    left: stays 94 %. dc arrives in 6 of 10 episodes, after 329.2 steps, and returns 57.2 on
    average: 572 of 6 · 270.8 = 1624.8 steps left, 35 % (not 57.2 / 270.8 = 21 %, which would count
    the episodes that never arrive). qt's episodes never arrive: no arrival or stay, reach 0 %.
    bc's run has not finished (step 12k of 20k): no row."""
    import report

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    fields = [
        "grid",
        "run",
        "label",
        "method",
        "env",
        "seed",
        "step",
        "score",
        "return",
        "success_rate",
        "length",
        "steps_to_goal",
        "steps",
        "origin",
    ]
    rows = [
        dict(
            grid="M",
            run=f"maze2d-medium-{m}-s0",
            label=m,
            method=m,
            env="maze2d-medium",
            seed=0,
            step=step,
            score=0.0,
            success_rate=reach,
            length=600.0,
            steps_to_goal=t,
            steps=20000,
            origin="rebuilt",
            **{"return": ret},
        )
        for m, step, ret, reach, t in (
            ("qdc", 18000, 1.0, 0.1, 500.0),
            ("qdc", 20000, 407.0, 1.0, 168.0),
            ("dc", 20000, 57.2, 0.6, 329.2),
            ("bc", 12000, 30.0, 0.5, 300.0),
            ("qt", 20000, 0.0, 0.0, ""),
        )
    ]
    ex.write_rows(str(tmp_path / "M.csv"), fields, rows)
    table = report.goal("M", "maze2d-medium").splitlines()
    assert table[2:] == [
        "| qdc | 168.0 | 94 % | 100 % |",
        "| qt | – | – | 0 % |",
        "| dc | 329.2 | 35 % | 60 % |",
    ]
    assert "no finished maze2d-large" in report.goal("M", "maze2d-large")


def test_report_shows_each_build_of_a_dataset_apart(tmp_path, monkeypatch):
    """qdc seeds 0 and 1 ran on build a… (10, 20 at 2k; 30, 50 at 4k), seed 2 on build b… (90, 95):
    the scores table and the curve give a…'s mean, 40.0 ± 10.0 at 4k, and b…'s 95.0 apart, never
    the mean of all three (58.3); bc, on a… alone, keeps its plain name until A-final.csv holds a
    bc row that records no build, and then reads maze2d-umaze@a… and @? too. A note under each
    block says so."""
    import report

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    a, b = "a" * 12, "b" * 12
    fields = ["grid", "run", "label", "env", "seed", "step", "score", "origin", "build"]
    rows = [
        dict(label=label, env=env, seed=seed, step=step, score=score, origin="rebuilt", build=x)
        for label, env, seed, x, scores in (
            ("qdc", "maze2d-umaze", 0, a, (10.0, 30.0)),
            ("qdc", "maze2d-umaze", 1, a, (20.0, 50.0)),
            ("qdc", "maze2d-umaze", 2, b, (90.0, 95.0)),
            ("bc", "maze2d-medium", 0, a, (1.0, 2.0)),
        )
        for step, score in zip((2000, 4000), scores)
    ]
    rows = [dict(o, grid="A", run=f"{o['label']}-s{o['seed']}") for o in rows]
    ex.write_rows(str(tmp_path / "A.csv"), fields, rows)
    table = report.render("scores A").split("\n")
    assert table[2:5] == [
        "| qdc | maze2d-umaze@aaaaaaaaaaaa (rebuilt) | 4000 | ? | 30.0 (s0), 50.0 (s1) | "
        "40.0 ± 10.0 |",
        "| qdc | maze2d-umaze@bbbbbbbbbbbb (rebuilt) | 4000 | ? | 95.0 (s2) | 95.0 |",
        "| bc | maze2d-medium (rebuilt) | 4000 | ? | 2.0 (s0) | 2.0 |",
    ]
    assert table[5:] == [
        "",
        "The rows of maze2d-umaze in results/A*.csv name 2 builds of its data (4 of "
        "maze2d-umaze@aaaaaaaaaaaa, 2 of maze2d-umaze@bbbbbbbbbbbb): each is shown as a dataset "
        "of its own, none averaged with another.",
    ]
    curve = report.render("curve A only=qdc").split("\n")
    assert curve[2:4] == [
        "| qdc, maze2d-umaze@aaaaaaaaaaaa (2 seeds) | 15.0 | 40.0 |",
        "| qdc, maze2d-umaze@bbbbbbbbbbbb (1 seed) | 90.0 | 95.0 |",
    ]
    final = dict(rows[-1], episodes=50, build="")
    ex.write_rows(str(tmp_path / "A-final.csv"), fields + ["episodes"], [final])
    assert [o["env"] for o in report.rows_of("A") if o["label"] == "bc"] == 2 * [
        "maze2d-medium@aaaaaaaaaaaa"
    ]
    assert [o["env"] for o in report.rows_of("A-final")] == ["maze2d-medium@?"]
    assert "(1 of maze2d-medium@?, 2 of maze2d-medium@aaaaaaaaaaaa; @? records no build)" in (
        report.render("scores A-final")
    )


def test_a_curve_can_leave_out_the_extensions_and_their_steps(tmp_path, monkeypatch):
    """`curve M by=seed skip=-50k`: the rows of dc-50k, and its 22k column, are left out;
    `only=-50k` shows them alone."""
    import report

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    fields = ["grid", "run", "label", "method", "env", "seed", "step", "score"]
    rows = [
        dict(
            grid="M",
            run=run,
            label=label,
            method="dc",
            env="maze2d-medium",
            seed=0,
            step=step,
            score=v,
        )
        for run, label, step, v in (
            ("maze2d-medium-dc-s0", "dc", 20000, 12.0),
            ("maze2d-medium-dc-s0-50k", "dc-50k", 22000, 15.0),
        )
    ]
    ex.write_rows(str(tmp_path / "M.csv"), fields, rows)
    assert report.render("curve M by=seed skip=-50k").splitlines() == [
        "| run, seed | 20k |",
        "|---|---|",
        "| dc s0 | 12.0 |",
    ]
    assert "| dc-50k s0 |  | 15.0 |" in report.render("curve M by=seed")
    assert report.render("curve M by=seed only=-50k").splitlines() == [
        "| run, seed | 22k |",
        "|---|---|",
        "| dc-50k s0 | 15.0 |",
    ]
    assert (
        report.render("curve M by=seed only=-eta1")
        == "results/M.csv has no rows of labels holding -eta1 yet."
    )


def test_the_peers_block_sets_each_algorithm_by_its_defaults_beside_its_reproduction_settings(
    tmp_path, monkeypatch
):
    """`peers`: dt's two seeds at 20k give 10 and 20, mean 15 ± 5; dt-repro's one seed at 8k (its 4k row
    is passed over), 80; td3bc has no -repro rows on any data (–); on maze2d-medium, dt-repro alone."""
    import report

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    fields = ["grid", "run", "label", "method", "env", "seed", "step", "score", "origin"]
    rows = [
        dict(
            grid="peers",
            run=f"{env}-{label}-s{seed}",
            label=label,
            method=label,
            env=env,
            seed=seed,
            step=step,
            score=v,
            origin="rebuilt",
        )
        for env, label, seed, step, v in (
            ("hopper-medium-replay", "d3rlpy-dt", 0, 20000, 10.0),
            ("hopper-medium-replay", "d3rlpy-dt", 1, 20000, 20.0),
            ("hopper-medium-replay", "d3rlpy-dt-repro", 0, 4000, 60.0),
            ("hopper-medium-replay", "d3rlpy-dt-repro", 0, 8000, 80.0),
            ("hopper-medium-replay", "d3rlpy-td3bc", 0, 20000, 11.0),
            ("maze2d-medium", "d3rlpy-dt-repro", 0, 2000, 5.0),
        )
    ]
    ex.write_rows(str(tmp_path / "peers.csv"), fields, rows)
    assert report.render("peers").splitlines()[2:] == [
        "| d3rlpy-dt | hopper-medium-replay (rebuilt) | 10.0 (s0), 20.0 (s1) at 20k; 15.0 ± 5.0 | 80.0 (s0) at 8k |",
        "| d3rlpy-td3bc | hopper-medium-replay (rebuilt) | 11.0 (s0) at 20k | – |",
        "| d3rlpy-dt | maze2d-medium (rebuilt) | not run yet | 5.0 (s0) at 2k |",
    ]


def k_rows(scores, steps=20_000, step=20_000):
    """Grid K rows: scores {label: {seed: score}}, each at `step` of a `steps`-step run."""
    return [
        dict(
            env="walker2d-medium-replay",
            label=label,
            seed=str(seed),
            step=str(step),
            score=str(x),
            steps=str(steps),
        )
        for label, by_seed in scores.items()
        for seed, x in by_seed.items()
    ]


def test_the_k_row_tests_each_methods_dependence_on_k_by_one_way_anova():
    """qdc scores 50 and 52 at every K: its group means are equal, so F = 0 and p = 1. qt's means
    are 11, 51 and 91 (seeds 10/12, 50/52, 90/92): between groups 2·(40² + 0 + 40²) = 6400 over
    2 df, 3200; within, 2 per group over 3 df, 2; F = 1600, p far below 5 %. So the claim holds,
    with ranges 0.0 and 80.0 over K 10 to 40 (qdc's K 80 is left out of the shared range)."""
    scores = {
        "qdc-K10": {0: 50, 1: 52},
        "qdc-K20": {0: 50, 1: 52},
        "qdc-K40": {0: 52, 1: 50},
        "qdc-K80": {0: 30, 1: 32},
        "qt-K10": {0: 10, 1: 12},
        "qt-K20": {0: 50, 1: 52},
        "qt-K40": {0: 90, 1: 92},
    }
    row = ex.k_verdict(k_rows(scores))
    assert "range of the means over K 10 to 40: qdc 0.0, qt 80.0" in row
    assert "qt: F = 1600.00, p < 0.001" in row
    assert "qdc (2 seeds at each K): K 10 51.0, K 20 51.0, K 40 51.0, K 80 31.0" in row
    # qdc's K 80 is in its own ANOVA: means 51, 51, 51, 31 around 46 give 2·(3·25 + 225) = 600
    # over 3 df, within 8 over 4 df: F = 100, so both depend on K
    assert "qdc: F = 100.00, p < 0.001" in row
    assert row.endswith("| not shown at this budget |")
    scores.pop("qdc-K80")
    row = ex.k_verdict(k_rows(scores))
    assert "qdc: F = 0.00, p = 1.000" in row
    assert row.endswith("| holds for qt (its scores depend on K); for qdc no effect of K found |")
    flipped = {
        k.replace("qdc", "x").replace("qt", "qdc").replace("x", "qt"): v for k, v in scores.items()
    }
    assert ex.k_verdict(k_rows(flipped)).endswith("| goes the other way |")


def test_the_k_row_gives_no_verdict_on_one_seed_or_before_the_runs_end():
    one = {"qdc-K10": {0: 50}, "qdc-K20": {0: 60}, "qt-K10": {0: 40}, "qt-K20": {0: 70}}
    row = ex.k_verdict(k_rows(one))
    assert "range of the means over K 10 to 20: qdc 10.0, qt 30.0" in row
    assert row.endswith("| one seed at some K: no test, no verdict |")
    assert "qdc (1 seed at each K): K 10 50.0, K 20 60.0" in row
    # a K with more seeds than another: the cell gives both counts, each mean over its own seeds
    uneven = dict(one, **{"qdc-K20": {0: 60, 1: 62, 2: 64}})
    assert "qdc (1 to 3 seeds at each K): K 10 50.0, K 20 62.0" in ex.k_verdict(k_rows(uneven))
    assert ex.k_verdict(k_rows(one, step=8_000)).endswith(
        "(qdc at K 10, qdc at K 20, qt at K 10, qt at K 20): no verdict before the runs' last step |"
    )
    assert ex.k_verdict(k_rows({"qdc-K10": {0: 50}}))[-16:] == "| not measured |"


def test_a_verdict_on_rebuilt_gym_data_states_its_calibration(tmp_path, monkeypatch):
    """calibration_note reads results/calibration.csv: a measured row of d3rlpy's DT gives its
    verdict and numbers; an unmeasured one, another peer's, or another dataset gives nothing. A
    dataset calibrated per build gives the row of the verdict's own build, and says which."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path))
    assert ex.calibration_note("hopper-medium") == ""
    fields = "label,dataset,step,seeds,rebuilt,rebuilt_se,anchor_file,anchor,anchor_se,difference,threshold,verdict,data"
    (tmp_path / "calibration.csv").write_text(
        fields
        + "\nd3rlpy-dt-repro,hopper-medium,20000,1,35.20,1.00,v2,55.90,2.60,-20.70,15.00,not calibrated,x"
        + "\nd3rlpy-dt-repro,walker2d-medium,20000,0,,,v2,71.10,1.10,,,not measured yet,"
        + "\nd3rlpy-iql-repro,walker2d-medium-replay,100000,1,20.00,1.00,v0,11.30,1.50,8.70,15.00,calibrated,x\n"
    )
    assert ex.calibration_note("hopper-medium") == (
        "; data: not calibrated (d3rlpy's DT at 20k: 35.2 here, 55.9 on D4RL's file, -20.7)"
    )
    assert ex.calibration_note("walker2d-medium") == ""
    assert ex.calibration_note("walker2d-medium-replay") == ""
    # peers' rows of hopper-medium-replay on two builds: a row per build, each verdict takes its own
    with open(tmp_path / "calibration.csv", "a") as f:
        f.write(
            "d3rlpy-dt-repro,hopper-medium-replay@?,20000,2,60.10,15.30,v2,65.20,8.40,-5.10,34.90,calibrated,x\n"
            "d3rlpy-dt-repro,hopper-medium-replay@b59115538100,20000,1,20.00,1.00,v2,65.20,8.40,-45.20,16.90,not calibrated,x\n"
        )
    assert ex.calibration_note("hopper-medium-replay") == (
        "; data: calibrated (d3rlpy's DT at 20k on rows that record no build: 60.1 here, 65.2 on "
        "D4RL's file, -5.1)"
    )
    assert ex.calibration_note("hopper-medium-replay", "b59115538100") == (
        "; data: not calibrated (d3rlpy's DT at 20k on build b59115538100: 20.0 here, 65.2 on "
        "D4RL's file, -45.2)"
    )
    assert ex.calibration_note("hopper-medium-replay", "0123456789ab") == ""


def test_a_budget_claim_sets_each_method_at_its_own_last_step(tmp_path, monkeypatch, capsys):
    """qdc's 20k runs score 90, 100, 110 at 20k; dc-100k's score 10, 20, 30 at 20k and 30, 40, 50
    at 100k. The claim "qdc at 20k > dc at 100k" reads 100 against 40: +60.0 ± √(100/3 + 100/3)
    = ±8.2, t = 7.35 on df 4 (equal variances and sizes: 2·(3 - 1)). While dc-100k stands at
    60k, the row gives no verdict and shows both at their furthest (qdc 20k, dc-100k 60k)."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path))
    monkeypatch.setattr(ex, "calibration_note", lambda env, build="": "")
    qdc = [("qdc", s, 20_000, 20_000, x) for s, x in enumerate((90, 100, 110))]
    dc = [("dc-100k", s, 100_000, 20_000, x) for s, x in enumerate((10, 20, 30))]
    dc_end = [("dc-100k", s, 100_000, 100_000, x) for s, x in enumerate((30, 40, 50))]
    dc_mid = [("dc-100k", s, 100_000, 60_000, x) for s, x in enumerate((25, 35, 45))]
    claim = ("M", "maze2d-medium", "qdc", ">", "dc-100k", "budget", ex.OWN_STEPS)
    monkeypatch.setattr(ex, "CLAIMS", [claim])
    for rows, verdict in ((qdc + dc + dc_mid, "running"), (qdc + dc + dc_mid + dc_end, "holds")):
        mine = [
            dict(env="maze2d-medium", label=label, seed=seed, step=step, score=score, steps=steps)
            for label, seed, steps, step, score in rows
        ]
        write_csv(tmp_path / "M.csv", [dict(o, origin="rebuilt", batch_size=64) for o in mine])
        ex.verdicts()
        (row,) = [x for x in capsys.readouterr().out.splitlines() if x.startswith("| budget")]
        if verdict == "running":
            assert "qdc at 20k steps, dc-100k at 60k" in row and "running" in row
            assert "dc-100k 35.0 ± 5.8 (3 seeds)" in row
        else:
            assert "qdc at 20k steps, dc-100k at 100k, batch 64" in row
            assert "qdc 100.0 ± 5.8 (3 seeds), dc-100k 40.0 ± 5.8 (3 seeds)" in row
            assert "+60.0 ± 8.2" in row and "t = 7.35, df 4.0" in row and row.endswith("| holds |")


def test_grid_k_reads_qdc_at_k20_from_grid_gs_runs_and_never_trains_them(tmp_path, monkeypatch):
    """K's qdc and bc at K = 20 are G's runs on walker2d-medium-replay (the same training: G's K
    is the table's 20, and evaluations change no training step): lent by G, their folders are G's,
    `run K` leaves them to G's driver, and `collect K` labels their rows qdc-K20 and bc-K20."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))
    g = {r["name"]: r for r in ex.GRIDS["G"]}
    lent = [r for r in ex.GRIDS["K"] if r.get("lent_by")]
    names = [f"walker2d-medium-replay-{m}-s{s}" for m in ("qdc", "bc") for s in (0, 1, 2)]
    assert sorted(r["name"] for r in lent) == sorted(names)
    for r in lent:
        method = g[r["name"]]["method"]
        assert dict(r, label=method, lent_by=None) == dict(g[r["name"]], lent_by=None)
        assert r["label"] == f"{method}-K20" and r["lent_by"] == "G"
    k10 = {r["name"]: r for r in ex.GRIDS["K"]}["walker2d-medium-replay-bc-K10-s0"]
    assert (k10["method"], k10["options"], k10["label"]) == ("bc", {"K": 10}, "bc-K10")
    root = str(tmp_path)
    fake_run(root, lent[0]["name"], {2000: 1.0, 20000: 7.0}, steps=20_000, grid="G")
    assert ex.run_dir(root, "K", lent[0]) == os.path.join(root, "G", lent[0]["name"])
    assert ex.state(root, "K", lent[0]) == ("done", 20_000)
    ex.collect(root, "K", lent[:1])
    with open(tmp_path / "results" / "K.csv") as f:
        rows = [(o["label"], o["step"], o["score"]) for o in csv.DictReader(f)]
    assert rows == [("qdc-K20", "2000", "1.0"), ("qdc-K20", "20000", "7.0")]
    # not done: still nothing for K's driver to start
    assert ex.run(root, "K", [dict(lent[1])]) is True
    assert not os.path.exists(os.path.join(root, "K", lent[1]["name"]))


def test_collect_takes_a_lent_runs_rows_from_its_lenders_csv_when_its_folder_is_gone(tmp_path):
    """On a new machine G's folders are gone but G.csv is committed: `collect K` takes qdc-K20's
    rows from G.csv (G's scores, K's grid and label), and K's own run from its folder. A lent run
    that G never committed has no rows."""
    root = str(tmp_path)
    lent = [r for r in ex.GRIDS["K"] if r.get("lent_by")]
    g_rows = [
        dict(
            grid="G", run=lent[0]["name"], label="qdc", env=lent[0]["env"], seed=0, step=s, score=v
        )
        for s, v in ((2000, 26.5), (20000, 32.25))
    ]
    os.makedirs(ex.RESULTS)
    write_csv(os.path.join(ex.RESULTS, "G.csv"), g_rows)
    k10 = next(r for r in ex.GRIDS["K"] if r["name"] == "walker2d-medium-replay-qdc-K10-s0")
    fake_run(root, k10["name"], {4000: 11.5}, steps=20_000, grid="K")
    ex.collect(root, "K", [k10, lent[0], lent[1]])
    with open(os.path.join(ex.RESULTS, "K.csv")) as f:
        rows = [(o["grid"], o["run"], o["label"], o["step"], o["score"]) for o in csv.DictReader(f)]
    assert sorted(rows) == [
        ("K", k10["name"], "qdc-K10", "4000", "11.5"),
        ("K", lent[0]["name"], "qdc-K20", "2000", "26.5"),
        ("K", lent[0]["name"], "qdc-K20", "20000", "32.25"),
    ]


def test_a_run_trained_again_must_repeat_the_committed_rows_to_collect(tmp_path, capsys):
    """Grid M's dc-100k runs repeat the 20k dc runs of their seed from step 0. Committed dc s0
    scores 10.5 and 12.25 at 2k and 4k: a dc-100k s0 log giving both to the last digit, then 13.0 at
    6k, is collected whole; one giving 12.2500001 at 4k is left out, and the line says where it
    parts."""
    root = str(tmp_path)
    entries = {r["name"]: r for r in ex.GRIDS["M"]}
    r = entries["maze2d-medium-dc-100k-s0"]
    assert [entries[f"maze2d-medium-dc-100k-s{s}"]["repeats"] for s in (0, 1, 2)] == [
        f"maze2d-medium-dc-s{s}" for s in (0, 1, 2)
    ]
    os.makedirs(ex.RESULTS)
    committed = [
        dict(grid="M", run="maze2d-medium-dc-s0", label="dc", step=step, score=score)
        for step, score in ((2000, 10.5), (4000, 12.25))
    ]
    write_csv(os.path.join(ex.RESULTS, "M.csv"), committed)
    fake_run(root, r["name"], {2000: 10.5, 4000: 12.25, 6000: 13.0}, grid="M")
    ex.collect(root, "M", [r])
    assert [o["step"] for o in ex.committed("M")[r["name"]]] == [2000, 4000, 6000]
    write_csv(os.path.join(ex.RESULTS, "M.csv"), committed)
    shutil.rmtree(os.path.join(root, "M", r["name"]))
    fake_run(root, r["name"], {2000: 10.5, 4000: 12.2500001, 6000: 13.0}, grid="M")
    ex.collect(root, "M", [r])
    assert r["name"] not in ex.committed("M")
    out = capsys.readouterr().out
    assert (
        "maze2d-medium-dc-100k-s0: not collected, it does not repeat maze2d-medium-dc-s0 (at step "
        "4000 it scores 12.2500001, maze2d-medium-dc-s0 12.25)" in out
    )
