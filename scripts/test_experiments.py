"""The experiment driver's bookkeeping, on run folders written by hand (no training)."""
import csv
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments as ex  # noqa: E402

FIELDS = ["step", "critic", "bc", "eval_score", "eval_return", "eval_success", "eval_score_se", "steps_per_s"]


def fake_run(root, name, evals, steps=None, checkpoint=True):
    """A run folder: log.csv with evaluations {step: score}, a checkpoint, a summary if `steps`."""
    d = os.path.join(root, "A", name)
    os.makedirs(d)
    with open(os.path.join(d, "log.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for step, score in evals.items():
            w.writerow(dict(step=step, critic=1, bc=1, eval_score=score, eval_return=2 * score, eval_success=0.5,
                            steps_per_s=4.0))
    if checkpoint:
        open(os.path.join(d, "checkpoint.pt"), "w").close()
    if steps:
        with open(os.path.join(d, "summary.json"), "w") as f:
            json.dump(dict(steps=steps, settings=dict(eta=5.0, K=20, lr_period=100000),
                           config=dict(mixer="conv", batch_size=64), origin="rebuilt", source="maze2d-umaze"), f)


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
    assert cmd[-4:] == ["--resume", os.path.join(root, "A", "maze2d-umaze-qdc-s1"), "--steps", "20000"]
    cmd = ex.command(root, "A", grid["maze2d-umaze-dc-s0"])
    assert "--method" in cmd and cmd[cmd.index("--method") + 1] == "dc"
    assert os.listdir(os.path.join(root, "A", "maze2d-umaze-dc-s0")) == []     # cleared for a fresh start
    longer = dict(grid["maze2d-umaze-qdc-s0"], steps=50_000)
    assert ex.state(root, "A", longer) == ("partial", 20_000)
    ex.collect(root, "A", [grid["maze2d-umaze-qdc-s0"], grid["maze2d-umaze-qdc-s1"]])
    with open(tmp_path / "results" / "A.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["run"], r["step"], r["score"]) for r in rows] == [
        ("maze2d-umaze-qdc-s0", "2000", "10.0"), ("maze2d-umaze-qdc-s0", "4000", "30.0"),
        ("maze2d-umaze-qdc-s1", "2000", "20.0")]
    assert rows[0]["eta"] == "5.0" and rows[0]["origin"] == "rebuilt" and rows[2]["eta"] == ""
    pts = ex.curves([dict(r, score=float(r["score"]), step=int(r["step"])) for r in rows])[("maze2d-umaze", "qdc")]
    assert pts[0][:2] == (2000, 15.0) and abs(pts[0][2] - 5.0) < 1e-9 and pts[1] == (4000, 30.0, 0.0, 1)
    assert (tmp_path / "results" / "A.svg").read_text().startswith("<svg")
