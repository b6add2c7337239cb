"""report.py's calibration table: a peer's score on a rebuilt file beside its anchor on D4RL's."""

import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import report  # noqa: E402


def peer(seed, score, se, env="hopper-medium-replay", label="d3rlpy-dt-repro", step=20000):
    return dict(
        label=label,
        env=env,
        step=str(step),
        seed=str(seed),
        score=str(score),
        score_se=str(se),
        episodes="10",
        data="rebuilt file",
    )


ANCHORS = [
    dict(
        label="d3rlpy-dt-repro",
        dataset="hopper-medium-replay",
        step="20000",
        d4rl_file="v2",
        score="65.2",
        score_se="8.4",
    ),
    dict(
        label="d3rlpy-td3bc-repro",
        dataset="hopper-medium",
        step="100000",
        d4rl_file="v0",
        score="29.8",
        score_se="0.6",
    ),
]


def test_threshold_is_15_or_twice_the_combined_standard_error():
    """se 3 and 4 combine to 5: 2 × 5 = 10 < 15, so the threshold is 15 and a difference of 15.0
    is calibrated, 15.1 not; se 12 and 5 combine to 13: the threshold is 26."""
    assert report.calibrated(15.0, 3.0, 4.0) == (15.0, "calibrated")
    assert report.calibrated(-15.1, 3.0, 4.0) == (15.0, "not calibrated")
    threshold, verdict = report.calibrated(25.9, 12.0, 5.0)
    assert math.isclose(threshold, 26.0) and verdict == "calibrated"


def test_two_seeds_give_the_mean_and_the_standard_error_over_seeds():
    """Seeds 75.4 and 44.8: mean 60.1, s.e. |75.4 - 44.8| / 2 = 15.3; against 65.2 ± 8.4 the
    difference is -5.1 and the threshold 2·√(15.3² + 8.4²) = 34.9."""
    rows = report.calibration_rows([peer(0, 75.4, 7.0), peer(1, 44.8, 7.5)], ANCHORS)
    r = next(
        r
        for r in rows
        if r["dataset"] == "hopper-medium-replay" and r["label"] == "d3rlpy-dt-repro"
    )
    assert math.isclose(r["rebuilt"], 60.1) and math.isclose(r["rebuilt_se"], 15.3)
    assert math.isclose(r["difference"], -5.1, abs_tol=1e-9)
    assert math.isclose(r["threshold"], 2 * math.sqrt(15.3**2 + 8.4**2))
    assert r["verdict"] == "calibrated" and r["seeds"] == 2


def test_one_seed_uses_its_evaluations_error_and_a_v0_anchor_says_so():
    """One TD3+BC seed at 100k, 50.0 ± 2.0 over its episodes, against 29.8 ± 0.6 on the v0 file:
    difference 20.2 > 15: not calibrated, marked as set beside a v0 file; a dataset with no run
    is 'not measured yet', a step other than the plan's is not used."""
    rows = report.calibration_rows(
        [
            peer(0, 50.0, 2.0, "hopper-medium", "d3rlpy-td3bc-repro", 100000),
            peer(0, 60.0, 1.0, step=16000),
        ],
        ANCHORS,
    )
    r = next(
        r for r in rows if r["label"] == "d3rlpy-td3bc-repro" and r["dataset"] == "hopper-medium"
    )
    assert (r["rebuilt_se"], round(r["difference"], 6)) == (2.0, 20.2)
    assert r["verdict"] == "not calibrated (anchor on D4RL's v0 file)"
    dt = next(
        r
        for r in rows
        if r["label"] == "d3rlpy-dt-repro" and r["dataset"] == "hopper-medium-replay"
    )
    assert dt["verdict"] == "not measured yet" and dt["seeds"] == 0


def test_rows_of_two_builds_are_calibrated_apart(tmp_path, monkeypatch):
    """peers.csv's DT seeds 0 and 1 ran on build a…, seed 2 on a build not recorded: two rows, never
    the mean of all three (43.4). Build a…: 60.1 ± 15.3 against 65.2 ± 8.4, -5.1 within 34.9:
    calibrated. The other: one seed, 10.0 ± 1.0, -55.2 beyond max(15, 2·√(1 + 8.4²)) = 16.9: not
    calibrated. The block says under it that the builds were set apart."""
    import csv

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    peers = [
        dict(peer(0, 75.4, 7.0), build="a" * 12),
        dict(peer(1, 44.8, 7.5), build="a" * 12),
        dict(peer(2, 10.0, 1.0), build=""),
    ]
    for name, rows in (("peers", peers), ("anchors", ANCHORS)):
        with open(tmp_path / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    got = {
        r["dataset"]: r
        for r in report.calibration_rows()
        if r["label"] == "d3rlpy-dt-repro" and r["dataset"].startswith("hopper-medium-replay")
    }
    assert sorted(got) == ["hopper-medium-replay@?", "hopper-medium-replay@aaaaaaaaaaaa"]
    a, unknown = got["hopper-medium-replay@aaaaaaaaaaaa"], got["hopper-medium-replay@?"]
    assert (a["seeds"], a["verdict"]) == (2, "calibrated") and math.isclose(a["rebuilt"], 60.1)
    assert math.isclose(a["rebuilt_se"], 15.3) and math.isclose(a["threshold"], 34.9, abs_tol=0.05)
    assert (unknown["seeds"], unknown["rebuilt"], unknown["verdict"]) == (1, 10.0, "not calibrated")
    assert math.isclose(unknown["threshold"], 2 * math.sqrt(1 + 8.4**2))
    assert report.render("calibration").endswith(
        "The rows of hopper-medium-replay in results/peers*.csv name 2 builds of its data (1 of "
        "hopper-medium-replay@?, 2 of hopper-medium-replay@aaaaaaaaaaaa; @? records no build): "
        "each is shown as a dataset of its own, none averaged with another."
    )


def test_a_run_trained_to_two_lengths_counts_each_evaluation_once(tmp_path, monkeypatch):
    """TD3+BC seed 0 on hopper-medium-replay, a 20k grid run and a 100k calibration run of the same
    name, both evaluated at 20k with the same score: seed 0's 20k row is read once (the grid
    run's), so no mean counts it twice; the 100k run's 100k row stays. Two rows of one
    run and step at one length (M-alone's conditions) both stay. A 20k score that differs between
    the two lengths stops the report, naming the run and both scores."""
    import csv

    import pytest

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))

    def td3bc(seed, step, score, steps):
        run = f"hopper-medium-replay-d3rlpy-td3bc-repro-s{seed}"
        o = peer(seed, score, 0.1, label="d3rlpy-td3bc-repro", step=step)
        return dict(o, run=run, steps=str(steps))

    def write(rows):
        with open(tmp_path / "peers.csv", "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)

    rows = [
        td3bc(0, 20000, 11.8, 20000),
        td3bc(1, 20000, 10.9, 20000),
        td3bc(0, 20000, 11.8, 100000),
        td3bc(0, 100000, 30.1, 100000),
        td3bc(1, 20000, 10.9, 20000),  # a second condition of seed 1's run, as M-alone has
    ]
    write(rows[:4])
    got = report.rows_of("peers")
    assert [(o["seed"], o["step"], o["steps"]) for o in got] == [
        ("0", "20000", "20000"),
        ("1", "20000", "20000"),
        ("0", "100000", "100000"),
    ]
    by, step = report.ex.scores_at(got, "hopper-medium-replay", "d3rlpy-td3bc-repro", 20000)
    assert by == {0: 11.8, 1: 10.9}
    write(rows)
    assert len(report.rows_of("peers")) == 4
    write(rows[:2] + [td3bc(0, 20000, 12.0, 100000)])
    with pytest.raises(
        SystemExit, match="s0 at step 20000 scores 11.8 in its 20000-step run and 12.0"
    ):
        report.rows_of("peers")


def test_a_build_with_no_row_at_the_step_is_not_listed(tmp_path, monkeypatch):
    """Build a… has TD3+BC at 100k, the unrecorded build only at 20k: the 100k entry is a…'s alone
    (33.6 against 29.8, +3.8), with no 'not measured yet' row for the other build; a step that no
    build reached is one row under the plain name (here with no anchor either)."""
    import csv

    monkeypatch.setattr(report.ex, "RESULTS", str(tmp_path))
    td3 = dict(label="d3rlpy-td3bc-repro")
    peers = [
        dict(peer(0, 33.6, 0.3, "hopper-medium", step=100000), build="a" * 12, **td3),
        dict(peer(0, 12.0, 1.0, "hopper-medium", step=20000), build="", **td3),
    ]
    for name, rows in (("peers", peers), ("anchors", ANCHORS)):
        with open(tmp_path / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    rows = report.calibration_rows()
    got = [
        r for r in rows if r["label"] == "d3rlpy-td3bc-repro" and "hopper-medium" in r["dataset"]
    ]
    mine = [r for r in got if r["dataset"].startswith("hopper-medium@")]
    assert [r["dataset"] for r in mine] == ["hopper-medium@aaaaaaaaaaaa"]
    assert math.isclose(mine[0]["difference"], 3.8, abs_tol=1e-9)
    replay = [r for r in got if r["dataset"].startswith("hopper-medium-replay")]
    assert [(r["dataset"], r["verdict"]) for r in replay] == [("hopper-medium-replay", "no anchor")]
