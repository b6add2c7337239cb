"""experiments.py run: the grid's runs as Ray tasks on a local Ray of two CPUs. A worker killed
mid-run is retried and its run resumes from its checkpoint, with the rows of a run never stopped;
a stopped driver stops its runs in order; extensions wait for their lines."""

import contextlib
import csv
import os
import shutil
import signal
import sys
import threading
import time

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments as ex  # noqa: E402
from test_experiments import dc_line, write_run  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module, two CPUs and no GPU, as on a busy 2-core machine. Ray's own
    killing of a dead worker's children (its process group, or all it spawned) is off, so a test
    sees what train_one does about them, as on a cluster whose Ray does not."""
    ray = pytest.importorskip(
        "ray", reason="ray is not installed: pip install -r scripts/requirements.txt"
    )
    own = (
        "RAY_process_group_cleanup_enabled",
        "RAY_kill_child_processes_on_worker_exit",
        "RAY_kill_child_processes_on_worker_exit_with_raylet_subreaper",
    )
    before = {k: os.environ.get(k) for k in own + ("RAY_worker_niceness",)}
    os.environ.update({k: "false" for k in own})
    os.environ["RAY_worker_niceness"] = (
        "0"  # as start_ray: workers beside busy cores get their share
    )
    ray.init(address="local", num_cpus=2, num_gpus=0, include_dashboard=False)
    yield ray
    ray.shutdown()
    for k, v in before.items():
        if v is None:
            os.environ.pop(k)
        else:
            os.environ[k] = v


@pytest.fixture(autouse=True)
def own_results(tmp_path, monkeypatch):
    """Every test gets its own results/: the repo's committed results must not leak in."""
    monkeypatch.setattr(ex, "RESULTS", str(tmp_path / "results"))


@contextlib.contextmanager
def within(seconds, why):
    """Fail with `why` after `seconds` (SIGALRM), so a driver that waits forever fails here. The
    limits are generous: on 2 cores busy with training runs a tiny run's start alone (Ray's worker,
    torch, the data) has taken over 50 s."""

    def too_long(signum, frame):
        raise TimeoutError(f"after {seconds} s the driver still waits: {why}")

    old = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def rows(d):
    """A run's log.csv rows without its timings (which differ between any two runs)."""
    with open(os.path.join(d, "log.csv")) as f:
        return [
            {k: v for k, v in o.items() if k not in ("steps_per_s", "eval_seconds")}
            for o in csv.DictReader(f)
        ]


def cmdline(pid):
    """A process's arguments ([] once it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().decode().split("\0")
    except OSError:
        return []


def alive(pid) -> bool:
    """Whether a process exists and is not a zombie (one nobody reaped yet has finished)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def training_process(root, name):
    """The PID of the durable.py process training run `name` under `root` (None if none does)."""
    for pid in os.listdir("/proc"):
        args = cmdline(pid) if pid.isdigit() else []
        if any(a.endswith("durable.py") for a in args) and name in args and root in " ".join(args):
            return int(pid)
    return None


def kill_its_worker(root, d, seen):
    """Once run d has logged its evaluation at step 15 (its checkpoint saved before it), SIGKILL the
    Ray worker whose task trains it; note in `seen` what was killed and whether its run died too."""
    deadline = time.time() + 240
    while time.time() < deadline:
        if os.path.isfile(os.path.join(d, "log.csv")) and any(
            o["step"] == "15" and o["eval_score"] for o in rows(d)
        ):
            break
        time.sleep(0.05)
    child = training_process(root, os.path.basename(d))
    if child is None:
        return
    with open(f"/proc/{child}/stat") as f:
        worker = int(f.read().rsplit(")", 1)[1].split()[1])
    seen["worker"] = cmdline(worker)[0]
    seen["step"] = int(rows(d)[-1]["step"])
    os.kill(worker, signal.SIGKILL)
    t0 = time.time()
    while alive(child) and time.time() - t0 < 10:
        time.sleep(0.05)
    seen["run died"] = not alive(child)


def test_a_killed_worker_is_retried_and_its_run_resumes_with_an_unstopped_runs_rows(
    tmp_path, tiny_maze, local_ray
):
    """Two runs of one config under two names, 30 steps, a row every 5, evaluations at 15 and 30.
    Run a's worker is killed by SIGKILL after its evaluation at 15: its training process dies with
    it, Ray retries the task, and the run resumes from its checkpoint (step 5's row is printed once,
    the data line twice: two starts, the second no earlier than step 15). Both finish, and a's rows
    equal b's, which never stopped, in every loss and score. The driver started again finds both
    done and starts nothing."""
    root = str(tmp_path)
    tiny = dict(
        batch_size=8, K=5, embed_dim=32, n_layers=1, log_every=5, n_candidates=8, dataset=tiny_maze
    )
    (r,) = ex.runs("qdc", "maze2d-umaze-dense", (0,), 30, 15, episodes=1, **tiny)
    grid = [dict(r, name=f"tiny-{x}", label=f"tiny-{x}") for x in "ab"]
    a, b = (ex.run_dir(root, "T", o) for o in grid)
    seen = {}
    killer = threading.Thread(target=kill_its_worker, args=(root, a, seen), daemon=True)
    killer.start()
    with within(360, "for a task whose worker was killed"):
        assert ex.run(root, "T", grid)
    killer.join()
    assert (
        seen.get("worker", "").startswith("ray::") and 15 <= seen["step"] < 30 and seen["run died"]
    ), seen
    with open(os.path.join(root, "T", "tiny-a.out")) as f:
        out = f.read().splitlines()
    starts = [line for line in out if line.startswith("data: ")]
    assert len(starts) == 2 and out.count(out[2]) == 1 and out[2].startswith("step       5/30 |"), (
        out
    )
    assert [ex.state(root, "T", o) for o in grid] == [("done", 30), ("done", 30)]
    assert [o["step"] for o in rows(a)] == ["5", "10", "15", "20", "25", "30"]
    assert rows(a) == rows(b) and rows(a)[-1]["eval_score"] != ""
    with open(tmp_path / "results" / "T.csv") as f:
        assert [(o["run"], o["step"]) for o in csv.DictReader(f)] == [
            (f"tiny-{x}", str(s)) for x in "ab" for s in (15, 30)
        ]
    size = os.path.getsize(os.path.join(root, "T", "tiny-a.out"))
    assert (
        ex.run(root, "T", grid) and os.path.getsize(os.path.join(root, "T", "tiny-a.out")) == size
    )


def test_a_stopped_driver_passes_the_signal_on_and_reports_it(tmp_path, monkeypatch, local_ray):
    """SIGTERM to the driver: its run's task is cancelled and passes SIGINT on (qdc.py's cue to
    checkpoint and exit), and run() returns False, so `experiments.py run` exits 130 and a chain
    `run B && run A` stops there. The driver's signal handlers are given back."""
    started, stopped = tmp_path / "started", tmp_path / "stopped"
    code = (
        "import signal, sys, time\n"
        "def stop(signum, frame):\n"
        f"    open({str(stopped)!r}, 'w').write(signal.Signals(signum).name)\n"
        "    sys.exit(130)\n"
        "signal.signal(signal.SIGINT, stop)\n"
        f"open({str(started)!r}, 'w').close()\n"
        "time.sleep(60)\n"
    )
    monkeypatch.setattr(ex, "command", lambda *a: [sys.executable, "-c", code])
    monkeypatch.setattr(ex, "collect", lambda *a: None)

    def stop_the_driver():
        t0 = time.time()
        while not started.exists() and time.time() - t0 < 40:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    threading.Thread(target=stop_the_driver, daemon=True).start()
    with within(240, "for a run told to stop"):
        assert ex.run(str(tmp_path), "A", ex.GRIDS["A"][:1]) is False
    assert stopped.read_text() == "SIGINT"
    assert signal.getsignal(signal.SIGTERM) == before


def test_ctrl_c_to_a_drivers_process_group_stops_its_runs_in_order(tmp_path):
    """A driver that starts its own local Ray, in a process group of its own as a shell job is, gets
    SIGINT sent to the whole group (a Ctrl-C; `timeout` does the same): the local Ray's processes
    live on, the run's task is cancelled and passes SIGINT on to its run; the driver exits 130."""
    pytest.importorskip(
        "ray", reason="ray is not installed: pip install -r scripts/requirements.txt"
    )
    started, stopped = tmp_path / "started", tmp_path / "stopped"
    run = (
        "import signal, sys, time\n"
        "def stop(signum, frame):\n"
        f"    open({str(stopped)!r}, 'w').write(signal.Signals(signum).name)\n"
        "    sys.exit(130)\n"
        "signal.signal(signal.SIGINT, stop)\n"
        f"open({str(started)!r}, 'w').close()\n"
        "time.sleep(60)\n"
    )
    driver = (
        f"import sys; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})\n"
        "import experiments as ex\n"
        f"ex.RESULTS = {str(tmp_path / 'results')!r}\n"
        f"ex.command = lambda *a: [sys.executable, '-c', {run!r}]\n"
        f"sys.exit(0 if ex.run({str(tmp_path)!r}, 'A', ex.GRIDS['A'][:1], cpus=1) else 130)\n"
    )
    p = __import__("subprocess").Popen([sys.executable, "-c", driver], start_new_session=True)
    t0 = time.time()
    while not started.exists() and time.time() - t0 < 60 and p.poll() is None:
        time.sleep(0.05)
    assert started.exists(), "the run never started"
    os.killpg(p.pid, signal.SIGINT)
    assert p.wait(timeout=60) == 130
    assert stopped.read_text() == "SIGINT"


def finishing(order, evals):
    """A stand-in for experiments.command: each "run" is a process that appends its name to the
    file `order`, then writes the log (the evaluations evals(name), {step: score}) and summary.json
    of a finished run."""

    def command(root, grid, r):
        d = ex.run_dir(root, grid, r)
        code = (
            f"import json, os, csv; open({str(order)!r}, 'a').write({r['name']!r} + '\\n'); "
            f"os.makedirs({d!r}, exist_ok=True); "
            f"w = csv.writer(open(os.path.join({d!r}, 'log.csv'), 'w')); "
            f"w.writerow(['step', 'eval_score']); "
            f"w.writerows({sorted(evals(r['name']).items())!r}); "
            f"json.dump(dict(steps={r['steps']}), open(os.path.join({d!r}, 'summary.json'), 'w'))"
        )
        return [sys.executable, "-c", code]

    return command


def test_the_driver_starts_an_extension_once_its_line_finishes_and_skips_a_flat_one(
    tmp_path, monkeypatch, local_ray
):
    """Seed 1 of a rising line runs first (the extension waits behind it, though a CPU is free),
    then the extension. A flat line's extension is never started, and the driver returns with
    nothing left. An extension whose line this driver does not run is left, not waited on."""
    root = str(tmp_path)
    line, ext = dc_line()
    write_run(root, line[0], {10_000: 0.0, 20_000: 10.0}, steps=20_000)
    write_run(root, line[1], {10_000: 4.0})
    order = tmp_path / "order"
    rising = {10_000: 4.0, 20_000: 8.0}
    monkeypatch.setattr(
        ex, "command", finishing(order, lambda name: rising if name == line[1]["name"] else {})
    )
    monkeypatch.setattr(ex, "collect", lambda *a: None)
    with within(240, "for an extension whose line it does not run"):
        assert ex.run(root, "A", [ext] + line)
        assert order.read_text().split() == [line[1]["name"], ext["name"]]
        shutil.rmtree(ex.run_dir(root, "A", ext))
        write_run(root, line[1], {10_000: 20.0, 20_000: 0.0}, steps=20_000)  # now the line falls
        order.unlink()
        assert ex.run(root, "A", [ext] + line) and not order.exists()
        write_run(root, line[1], {10_000: 4.0})  # unfinished, not in `entries`
        assert ex.run(root, "A", [ext]) and not order.exists()


def test_gpu_runs_need_a_share_of_a_gpu_that_the_cluster_has(tmp_path, local_ray):
    """A-gpu's runs train on cuda: without --gpus-per-run they are refused before Ray is asked;
    with it, on a Ray without a GPU, too; a share above one GPU is refused."""
    entries = ex.GRIDS["A-gpu"][:1]
    with pytest.raises(
        ValueError, match=r"train on cuda \(maze2d-umaze-qdc-s0, \.\.\.\): give --gpus-per-run F"
    ):
        ex.run(str(tmp_path), "A-gpu", entries)
    with pytest.raises(ValueError, match="--gpus-per-run 0.125: the Ray cluster has no GPU"):
        ex.run(str(tmp_path), "A-gpu", entries, gpus_per_run=0.125)
    with pytest.raises(
        ValueError, match=r"--gpus-per-run 2: a run takes a share of one GPU, in \[0, 1\]"
    ):
        ex.run(str(tmp_path), "A-gpu", entries, gpus_per_run=2)


def test_a_local_ray_runs_its_workers_at_the_drivers_priority(monkeypatch):
    """Ray starts its workers at nice 15 unless RAY_worker_niceness says otherwise; start_ray sets
    it to the driver's own niceness before it starts a local Ray (a cluster is left as it is)."""
    monkeypatch.delenv("RAY_worker_niceness", raising=False)
    seen = []

    class FakeRay:
        def init(self, **kw):
            seen.append((kw.get("address"), os.environ.get("RAY_worker_niceness")))

    ex.start_ray(FakeRay(), "ray://head:10001", 2)
    assert seen == [("ray://head:10001", None)]
    ex.start_ray(FakeRay(), "", 2)
    assert seen[1] == ("local", str(os.getpriority(os.PRIO_PROCESS, 0)))
