"""The batch engine on Dask: killed workers, raising runs, interrupts, resumption, clusters.

One file, over 400 lines, because every test here drives the one engine through its clusters and
faults with the same task functions, which spawned workers import from this module by name.

Cheap tasks (sleeps, files) stand in for missions, except in the end-to-end test. The task
functions live at module level: the local cluster's worker processes are spawned with this
process's ``sys.path`` and import this module by name.
"""

import collections
import contextlib
import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import procs
import pytest
from worlds import SMALL_ROOM

from experiments import cli
from experiments.batch import engine, montecarlo
from experiments.batch.engine import Task, run_tasks
from experiments.batch.montecarlo import (
    BatchFailed,
    finished_metrics,
    mc_runs,
    run_batch,
    write_run_folder,
)
from experiments.errors import UserError
from experiments.mission import METRIC_KEYS, TIMING_KEYS, MissionConfig

ROOM = SMALL_ROOM
LINUX = procs.HAS_PROC


@pytest.fixture(autouse=True)
def _own_core_locks(tmp_path, monkeypatch):
    """Workers of these tests claim cores in a lock folder of their own (inherited by the
    spawned workers), not beside other batches running on the machine."""
    monkeypatch.setenv(engine.LOCK_DIR_ENV, str(tmp_path / "core-locks"))


# ---------------------------------------------------------------- tasks run by the workers

def _log(log_dir, name):
    with open(Path(log_dir) / "attempts.log", "a") as f:
        f.write(f"{name} {os.getpid()}\n")


def _attempts(log_dir):
    lines = (Path(log_dir) / "attempts.log").read_text().split()
    return collections.Counter(lines[::2]), list(zip(lines[::2], map(int, lines[1::2])))


def nap(name, log_dir, seconds=0.2):
    _log(log_dir, name)
    time.sleep(seconds)
    return dict(name=name, pid=os.getpid(),
                cores=sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                else None)


def die_first_time(name, log_dir):
    """The first attempt writes its pid and waits to be killed; the next one finishes."""
    _log(log_dir, name)
    pid_file = Path(log_dir) / f"{name}.pid"
    if not pid_file.exists():
        tmp = pid_file.with_suffix(".tmp")
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, pid_file)
        time.sleep(60)  # the test kills this process here
    return dict(name=name, pid=os.getpid())


def raise_for(name, log_dir):
    _log(log_dir, name)
    raise ValueError(f"{name} cannot be done")


def kill_own_worker(name, log_dir):
    _log(log_dir, name)
    os.kill(os.getpid(), signal.SIGKILL)


def _killer(pid_file, killed, timeout=60.0):
    """Thread: SIGKILL the process whose pid appears in ``pid_file``."""
    t_end = time.time() + timeout
    while time.time() < t_end:
        if pid_file.exists():
            pid = int(pid_file.read_text())
            time.sleep(0.3)  # well into its task
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.05)


# ---------------------------------------------------------------- faults

def test_a_worker_killed_mid_run_has_its_run_redone_and_every_run_comes_once(tmp_path):
    tasks = [Task("t0", ("t0", str(tmp_path))), Task("t1", ("t1", str(tmp_path))),
             Task("t2", ("t2", str(tmp_path))), Task("t3", ("t3", str(tmp_path)))]
    seen = collections.Counter()
    killed = []
    th = threading.Thread(target=_killer, args=(tmp_path / "t1.pid", killed), daemon=True)
    th.start()

    def keep(task, value):
        seen[task.name] += 1
        return value

    out = run_tasks(_dispatch, [Task(t.name, ("fn_for",) + t.args) for t in tasks], keep,
                    workers=2, progress=False)
    th.join(timeout=5)
    assert len(killed) == 1, "the test did not kill the worker running t1"
    assert out.failures == []
    assert sorted(out.results) == ["t0", "t1", "t2", "t3"]
    assert seen == {"t0": 1, "t1": 1, "t2": 1, "t3": 1}  # each result handed on once
    counts, attempts = _attempts(tmp_path)
    assert counts["t1"] == 2  # killed once, run again
    assert next(pid for n, pid in attempts if n == "t1") == killed[0]
    assert out.results["t1"]["pid"] != killed[0]  # the result comes from the second attempt
    assert all(counts[n] == 1 for n in ("t0", "t2", "t3"))


def _dispatch(which, name, log_dir):
    """Route a task to the behaviour the test asked for (picklable by reference)."""
    if which == "fn_for":
        return die_first_time(name, log_dir) if name == "t1" else nap(name, log_dir)
    return globals()[which](name, log_dir)


def test_a_raising_run_is_reported_with_its_label_and_the_others_finish(tmp_path):
    tasks = [Task(f"r{i}", ("raise_for" if i == 1 else "nap", f"r{i}", str(tmp_path)),
                  f"seed {100 + i}") for i in range(4)]
    out = run_tasks(_dispatch, tasks, workers=2, progress=False)
    assert sorted(out.results) == ["r0", "r2", "r3"]
    assert len(out.failures) == 1
    f = out.failures[0]
    assert (f.name, f.label) == ("r1", "seed 101")
    assert f.error == "ValueError: r1 cannot be done"
    assert "raise_for" in f.traceback
    assert f.line() == "r1 (seed 101): ValueError: r1 cannot be done"
    counts, _ = _attempts(tmp_path)
    assert counts["r1"] == 1  # an exception is not retried


def test_a_run_that_keeps_killing_its_worker_is_a_failure(tmp_path):
    import dask

    tasks = [Task(f"k{i}", ("kill_own_worker" if i == 0 else "nap", f"k{i}", str(tmp_path)),
                  f"seed {i}") for i in range(3)]
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        out = run_tasks(_dispatch, tasks, workers=2, progress=False)
    assert sorted(out.results) == ["k1", "k2"]
    assert [f.name for f in out.failures] == ["k0"]
    assert out.failures[0].error.startswith("KilledWorker: 2 workers died")
    counts, _ = _attempts(tmp_path)
    assert counts["k0"] == 2


_INTERRUPTED = """
import os, sys, time
from experiments.batch.engine import Task, run_tasks

def busy(i, d):
    open(os.path.join(d, f"busy_{os.getpid()}_{i}"), "w").close()
    t = time.time()
    while time.time() - t < 120:
        sum(range(1000))
    return i

if __name__ == "__main__":
    # A process started in the background by a non-interactive shell inherits SIGINT ignored;
    # Ctrl-C at a terminal is what this test stands for, so take SIGINT as Python does there.
    import signal
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        run_tasks(busy, [Task(f"t{i}", (i, sys.argv[2])) for i in range(4)],
                  workers=int(sys.argv[1]), progress=False)
    except KeyboardInterrupt:
        sys.exit(130)
    sys.exit(0)
"""


@pytest.mark.skipif(not LINUX, reason="needs Linux /proc")
@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_the_batch_and_its_workers(tmp_path, workers):
    script = tmp_path / "interrupted.py"
    script.write_text(_INTERRUPTED)
    proc = subprocess.Popen([sys.executable, str(script), str(workers), str(tmp_path)])
    try:
        t_end = time.time() + 60
        while time.time() < t_end and len(list(tmp_path.glob("busy_*"))) < workers:
            time.sleep(0.1)
        busy = [int(p.name.split("_")[1]) for p in tmp_path.glob("busy_*")]
        assert len(busy) == workers, "the tasks did not start"
        time.sleep(0.5)
        t0 = time.time()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
        assert time.time() - t0 < 15  # not the 120 s the tasks would take
        t_end = time.time() + 10
        while time.time() < t_end and any(procs.alive(p) for p in busy):
            time.sleep(0.1)
        assert not any(procs.alive(p) for p in busy)
        # the running tasks were stopped, the queued ones never started
        assert len(list(tmp_path.glob("busy_*"))) == workers
    finally:
        if proc.poll() is None:  # reap it, so that a failure here does not leak into the next test
            proc.kill()
            proc.wait()
        for p in tmp_path.glob("busy_*"):
            with contextlib.suppress(OSError):
                os.kill(int(p.name.split("_")[1]), signal.SIGKILL)


# ---------------------------------------------------------------- clusters

def test_a_running_scheduler_by_address_client_or_cluster_object(tmp_path):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_kwargs=dict(
                          dashboard=False, dashboard_address="127.0.0.1:0")) as cluster:
        tasks = [Task(f"e{i}", ("nap", f"e{i}", str(tmp_path))) for i in range(4)]
        by_address = run_tasks(_dispatch, tasks, scheduler=cluster.scheduler_address,
                               progress=False)
        assert sorted(by_address.results) == ["e0", "e1", "e2", "e3"]
        pids = {r["pid"] for r in by_address.results.values()}
        assert os.getpid() not in pids and 1 <= len(pids) <= 2
        if len(os.sched_getaffinity(0)) >= 2:
            # each worker process pinned to a core of its own
            cores = {r["pid"]: tuple(r["cores"]) for r in by_address.results.values()}
            assert all(len(c) == 1 for c in cores.values())
            assert len(set(cores.values())) == len(cores)
        with Client(cluster, set_as_default=False) as client:
            again = run_tasks(_dispatch, tasks[:2], scheduler=client, progress=False)
            assert client.status == "running"  # a client given is not closed
        assert sorted(again.results) == ["e0", "e1"]
        assert sorted(run_tasks(_dispatch, tasks[:1], scheduler=cluster,
                                progress=False).results) == ["e0"]


def test_two_batches_on_one_machine_at_once(tmp_path):
    # Each cluster's scheduler serves HTTP on a free port: a second batch while one runs (two
    # commands, or the tests beside a batch) neither fails nor warns about port 8787 (the
    # tests turn warnings into errors). The port is taken first, as a running batch would.
    blocker = socket.socket()
    try:
        blocker.bind(("127.0.0.1", 8787))
    except OSError:
        pass  # something (a running batch) already holds it: the case itself
    try:
        with engine.open_client(workers=1) as a, engine.open_client(workers=1) as b:
            assert a.client.scheduler.address != b.client.scheduler.address
            tasks = [Task("e0", ("nap", "e0", str(tmp_path)))]
            assert list(run_tasks(_dispatch, tasks, scheduler=a.client,
                                  progress=False).results) == ["e0"]
    finally:
        blocker.close()


def test_claim_cores_gives_each_process_cores_of_its_own(tmp_path):
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("no sched_setaffinity")
    locks = tmp_path / "locks"
    n = len(os.sched_getaffinity(0))
    code = ("import json, os, sys, threading\n"
            "from experiments.batch.engine import claim_cores\n"
            "ev = threading.Event(); th = threading.Thread(target=ev.wait); th.start()\n"
            "cores, fds = claim_cores(int(sys.argv[1]), sys.argv[2])\n"
            "tids = os.listdir('/proc/self/task')\n"
            "aff = [sorted(os.sched_getaffinity(int(t))) for t in tids]\n"
            "print(json.dumps([sorted(cores) if cores else None, aff]), flush=True)\n"
            "sys.stdin.readline(); ev.set()\n")

    def start(k):
        p = subprocess.Popen([sys.executable, "-c", code, str(k), str(locks)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        return p, json.loads(p.stdout.readline())

    holder, (cores, aff) = start(n)  # every core
    assert len(cores) == n
    assert len(aff) >= 2 and all(a == cores for a in aff)  # the other thread pinned too
    other, (none, aff) = start(1)
    assert none is None  # no core left: runs unpinned
    assert all(a == sorted(os.sched_getaffinity(0)) for a in aff)
    other.communicate("\n")
    holder.communicate("\n")  # the holder exits: its cores are free again
    again, (one, _) = start(1)
    again.communicate("\n")
    assert one is not None and len(one) == 1


def test_bad_scheduler_and_worker_options_are_one_line_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = ["mc", "--world", ROOM, "--start", "0.6,0.6,0", "--runs", "1", "--out",
            str(tmp_path / "o")]
    cases = [
        (["--scheduler", f"tcp://127.0.0.1:{port}"], "cannot reach a Dask scheduler at"),
        (["--scheduler", "tcp://127.0.0.1"], "not an address like tcp://HOST:PORT"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--scheduler", f"tcp://127.0.0.1:{port}", "--workers", "2"], "--workers is for"),
        (["--slurm-cores", "4"], "--slurm-cores need --cluster slurm"),
        (["--cluster", "slurm", "--scheduler", f"tcp://127.0.0.1:{port}"], "not both"),
        (["--cluster", "slurm", "--cluster-option", "no-equals"], "expected KEY=VALUE"),
        (["--cluster", "slurm", "--slurm-jobs", "0"], "--slurm-jobs must be >= 1"),
    ]
    for extra, msg in cases:
        t0 = time.time()
        assert cli.main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, (extra, err)
        assert time.time() - t0 < 10
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_slurm_without_dask_jobqueue_is_a_clear_error(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "dask_jobqueue", None)  # import fails
    assert cli.main(["mc", "--world", ROOM, "--start", "0.6,0.6,0", "--runs", "1", "--out",
                     str(tmp_path), "--cluster", "slurm"]) == 2
    err = capsys.readouterr().err
    assert "needs dask-jobqueue: pip install 'jaxslam[slurm]'" in err


def test_slurm_job_options_reach_the_job_script():
    pytest.importorskip("dask_jobqueue")
    from experiments.batch.clusters import parse_cluster_options, slurm_cluster

    # The dashboard on a free port: on 8787 (the default) the test failed whenever another
    # Dask process held it ("Port 8787 is already in use", a warning, an error here).
    opts = parse_cluster_options(["account=lab", "job_extra_directives=['--qos=long']",
                                  "scheduler-options={host: 127.0.0.1, dashboard_address: ':0'}"])
    assert opts["scheduler_options"] == {"host": "127.0.0.1", "dashboard_address": ":0"}
    cluster = slurm_cluster(queue="short", cores=4, memory="8GB", walltime="02:00:00",
                            options=opts)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    for line in ("#SBATCH -p short", "#SBATCH -A lab", "#SBATCH --cpus-per-task=4",
                 "#SBATCH --mem=8G", "#SBATCH -t 02:00:00", "#SBATCH --qos=long"):
        assert line in script
    assert "--nthreads 1" in script and "--nworkers 4" in script  # one worker per core
    with pytest.raises(UserError, match="--slurm-cores must be >= 1"):
        slurm_cluster(cores=0, memory="1GB")


class _FakeJob:
    def __init__(self, job_id):
        self.job_id = job_id


class _FakeJobCluster:
    """What JobWatch uses of a dask-jobqueue cluster: its plan, its started jobs, its loop and
    scale (which, as SpecCluster's, fills the plan up to the target and starts what is not
    started, each new job with the next id)."""

    def __init__(self, ids):
        self.worker_spec = {f"job-{i}": {} for i in range(len(ids))}
        self.workers = {f"job-{i}": _FakeJob(j) for i, j in enumerate(ids)}
        self.next_id = 100
        self.scaled = []
        self.loop = self

    def add_callback(self, fn, *args):
        fn(*args)

    def scale(self, jobs):
        self.scaled.append(jobs)
        i = 0
        while len(self.worker_spec) < jobs:
            while f"job-{i}" in self.worker_spec:
                i += 1
            self.worker_spec[f"job-{i}"] = {}  # the name of a lost job may come back
        for name in set(self.worker_spec) - set(self.workers):
            self.workers[name] = _FakeJob(str(self.next_id))
            self.next_id += 1


def test_job_watch_replaces_jobs_that_ended_and_only_those():
    from experiments.batch.clusters import JobWatch

    cluster = _FakeJobCluster(["11", "12", "13"])
    asked = []

    def alive(ids):
        asked.append(sorted(ids))
        return {"11", "13"}  # 12 was cancelled

    watch = JobWatch(cluster, 3, alive=alive)
    assert watch.check() == ["job-1"]
    assert asked == [["11", "12", "13"]]
    assert cluster.scaled == [3]
    assert sorted(j.job_id for j in cluster.workers.values()) == ["100", "11", "13"]
    assert watch.replaced == ["job-1"]
    # squeue could not say: nothing is touched; every job still held: nothing either
    quiet = JobWatch(cluster, 3, alive=lambda ids: None)
    assert quiet.check() == [] and cluster.scaled == [3]
    held = JobWatch(cluster, 3, alive=lambda ids: set(ids))
    assert held.check() == [] and cluster.scaled == [3]


def test_slurm_alive_reads_squeue(monkeypatch):
    from experiments.batch import clusters

    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        if cmd[-1] == "7":
            return subprocess.CompletedProcess(
                cmd, 1, "", "slurm_load_jobs error: Invalid job id specified\n")
        if cmd[-1] == "8":
            return subprocess.CompletedProcess(
                cmd, 1, "", "slurm_load_jobs error: Unable to contact slurm controller\n")
        return subprocess.CompletedProcess(cmd, 0, "5\n", "")

    monkeypatch.setattr(clusters.subprocess, "run", fake_run)
    assert clusters.slurm_alive(["5", "6"]) == {"5"}
    assert calls[0] == ["squeue", "-h", "-o", "%i", "-j", "5,6"]
    assert clusters.slurm_alive(["7"]) == set()  # none known any more: all gone
    assert clusters.slurm_alive(["8"]) is None  # squeue failed: cannot say

    def missing(cmd, **kw):
        raise FileNotFoundError("squeue")

    monkeypatch.setattr(clusters.subprocess, "run", missing)
    assert clusters.slurm_alive(["5"]) is None


def _slurm_usable():
    import shutil

    if shutil.which("sbatch") is None or shutil.which("squeue") is None:
        return "no Slurm on this machine (sbatch, squeue)"
    try:
        import dask_jobqueue  # noqa: F401
    except ImportError:
        return "dask-jobqueue is not installed (the 'slurm' extra)"
    if subprocess.run(["sinfo", "-h"], capture_output=True, timeout=20).returncode != 0:
        return "Slurm's controller does not answer (sinfo)"
    return None


_NO_SLURM = _slurm_usable()  # asked once, at collection


@pytest.mark.slow
@pytest.mark.skipif(_NO_SLURM is not None, reason=str(_NO_SLURM))
def test_real_slurm_batch_survives_its_job_cancelled(tmp_path):
    """On a machine with a working Slurm (a one-node slurmctld + slurmd is enough): the
    ``--cluster slurm`` batch of ``docs/batches.md``, its one job cancelled (``scancel``) when
    the first run is written; the watch submits another, and every run is written once, with
    the ``summary.csv`` of the same batch on a local cluster (27 s on the one-node Slurm)."""
    common = ["--world", ROOM, "--start", "0.6,0.6,0", "--runs", "3", "--max-steps", "40",
              "--particles", "16", "--no-figures", "--decision-figures", "0"]
    assert cli.main(["mc", *common, "--workers", "2", "--out", str(tmp_path / "local")]) == 0
    out = tmp_path / "slurm"
    proc = subprocess.Popen([sys.executable, "-m", "experiments", "mc", *common, "--cluster",
                             "slurm", "--slurm-cores", "2", "--slurm-memory", "4GB",
                             "--slurm-walltime", "00:20:00", "--out", str(out)],
                            stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)  # Slurm writes its job logs (slurm-N.out) here
    try:
        deadline = time.time() + 300
        while not any(out.glob("run_*/metrics.json")):
            assert time.time() < deadline and proc.poll() is None, "no run finished"
            time.sleep(1)
        ids = subprocess.run(["squeue", "-h", "-o", "%i", "-n", "dask-worker"],
                             capture_output=True, text=True).stdout.split()
        assert ids, "the batch's job is not in the queue"
        subprocess.run(["scancel", *ids], check=True)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "ended before the batch; submitting 1 more" in err
    assert sorted(p.name for p in out.glob("run_*")) == ["run_000", "run_001", "run_002"]
    assert (out / "summary.csv").read_text() == (tmp_path / "local" / "summary.csv").read_text()


# ---------------------------------------------------------------- run_batch on cheap runs

def _fake_metrics(config_dict, steps):
    m = {k: 0 for k in METRIC_KEYS}
    m.update(config=config_dict, seed=config_dict["seed"], steps=steps, terminated=True,
             planner=config_dict["planner"], alpha=config_dict["alpha"])
    return m


def test_run_batch_resumes_skips_finished_runs_and_reports_failures(tmp_path, monkeypatch):
    base = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, planner="nearest",
                         seed=3, figures=False)
    runs = mc_runs(base, 4)
    log = tmp_path / "calls.log"
    bad = tmp_path / "bad.txt"
    bad.write_text(str(runs[2].config.seed))

    def fake(config_dict):  # pickled to the worker thread: it reports through files
        with open(log, "a") as f:
            f.write(f"{config_dict['seed']}\n")
        if str(config_dict["seed"]) == bad.read_text():
            raise RuntimeError("the mission broke")
        m = json.dumps(_fake_metrics(config_dict, 10), default=list)
        return {"metrics.json": m.encode(), "sub/extra.txt": b"payload"}

    def calls():
        return sorted(int(s) for s in log.read_text().split()) if log.exists() else []

    monkeypatch.setattr(montecarlo, "run_mission_files", fake)
    with pytest.raises(BatchFailed) as info:
        run_batch(runs, tmp_path, progress=False)
    exc = info.value
    assert [f.name for f in exc.failures] == ["run_002"]
    assert exc.failures[0].label == f"seed {runs[2].config.seed}"
    assert "RuntimeError: the mission broke" in str(exc)
    assert sorted(exc.metrics) == ["run_000", "run_001", "run_003"]
    assert not (tmp_path / "run_002").exists()  # a failed run leaves no folder
    report = json.loads((tmp_path / "failures.json").read_text())
    assert [f["name"] for f in report["failed"]] == ["run_002"]
    assert "the mission broke" in report["failed"][0]["traceback"]
    assert (tmp_path / "run_001" / "sub" / "extra.txt").read_bytes() == b"payload"
    stamps = {r.name: (tmp_path / r.name / "metrics.json").stat().st_mtime_ns
              for r in runs if r.name != "run_002"}
    # A partial folder and a stale temp folder of a killed client are cleaned up and redone.
    (tmp_path / "run_003" / "metrics.json").unlink()
    (tmp_path / ".run_003.partial-deadbeef").mkdir()
    assert calls() == sorted(r.config.seed for r in runs)
    bad.write_text("none")
    log.unlink()
    metrics = run_batch(runs, tmp_path, progress=False)
    assert calls() == sorted([runs[2].config.seed, runs[3].config.seed])  # only those
    assert [m["seed"] for m in metrics] == [r.config.seed for r in runs]
    for r in runs[:2]:  # finished runs were not redone
        assert (tmp_path / r.name / "metrics.json").stat().st_mtime_ns == stamps[r.name]
    assert not (tmp_path / "failures.json").exists()
    assert not list(tmp_path.glob(".*partial*"))
    for r, m in zip(runs, metrics):
        assert finished_metrics(tmp_path / r.name, r.config) == m


def test_mc_lists_failed_runs_with_their_seeds_and_exits_1(tmp_path, monkeypatch, capsys):
    seeds = [r.config.seed for r in mc_runs(MissionConfig(seed=4), 3)]

    def fake(config_dict):
        if config_dict["seed"] == seeds[1]:
            raise RuntimeError("no luck")
        return {"metrics.json": json.dumps(_fake_metrics(config_dict, 7), default=list)
                .encode()}

    monkeypatch.setattr(montecarlo, "run_mission_files", fake)
    out = tmp_path / "mc"
    assert cli.main(["mc", "--world", ROOM, "--start", "0.6,0.6,0", "--runs", "3", "--seed",
                     "4", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "jaxslam mc: 1 run(s) failed (2 finished)" in err
    assert f"  run_001 (seed {seeds[1]}): RuntimeError: no luck" in err.splitlines()
    assert (out / "run_000").is_dir() and (out / "run_002").is_dir()
    assert not (out / "run_001").exists() and not (out / "summary.csv").exists()
    assert (out / "failures.json").is_file()


def test_a_run_folder_is_written_whole_or_not_at_all(tmp_path):
    cfg = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), seed=1, figures=False)
    good = json.dumps(_fake_metrics(cfg.to_dict(), 5)).encode()
    folder = tmp_path / "g" / "run_000"
    write_run_folder(folder, {"metrics.json": good, "a.txt": b"1"}, cfg)
    before = sorted(p.name for p in folder.iterdir())
    # a write that fails half-way (the second file is not bytes) leaves the old folder
    with pytest.raises(TypeError):
        write_run_folder(folder, {"metrics.json": good, "b.txt": 7}, cfg)
    assert sorted(p.name for p in folder.iterdir()) == before
    assert not list(folder.parent.glob(".*partial*"))
    for files, msg in (({"a.txt": b"1"}, "no readable metrics.json"),
                       ({"metrics.json": good, "../x": b"1"}, "outside its folder"),
                       ({"metrics.json": json.dumps(_fake_metrics(
                           MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), seed=2)
                           .to_dict(), 5)).encode()}, "does not match its configuration")):
        with pytest.raises(ValueError, match=msg):
            write_run_folder(tmp_path / "h" / "run_000", files, cfg)
        assert not (tmp_path / "h" / "run_000").exists()
    assert not (tmp_path / "x").exists()


def test_progress_reports_done_failed_and_time_left(capsys):
    from experiments.batch.engine import Failure, _Progress

    p = _Progress(total=5, initial=1, desc="mc", enabled=True)
    p.ok("run_001")
    p.fail(Failure("run_002", "seed 9", "ValueError: x"))
    p.close()
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "mc: 1 of 5 already finished"
    assert err[1].startswith("mc: run_001 done; 2/5 (0 failed), ") and "left" in err[1]
    assert err[2].startswith("mc: FAILED run_002 (seed 9): ValueError: x; 3/5 (1 failed)")

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    p = _Progress(total=5, initial=1, desc="mc", enabled=True, stream=term)
    p.ok("run_001")
    p.fail(Failure("run_002", "seed 9", "ValueError: x"))
    assert p.eta_s() is not None and p.eta_s() >= 0
    p.close()
    bar = term.getvalue()
    assert "FAILED run_002 (seed 9): ValueError: x" in bar
    assert "3/5" in bar and "failed=1" in bar and "skipped=1" in bar and "<" in bar  # time left


# ---------------------------------------------------------------- end to end

def _rows_without_times(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in TIMING_KEYS}
                for r in csv.DictReader(f)]


def test_real_missions_two_local_workers_give_the_summary_of_one(tmp_path):
    argv = ["mc", "--world", ROOM, "--start", "0.6,0.6,0", "--particles", "16", "--planner",
            "random", "--no-figures", "--runs", "3", "--seed", "5"]
    assert cli.main(argv + ["--workers", "2", "--out", str(tmp_path / "two")]) == 0
    assert cli.main(argv + ["--workers", "1", "--out", str(tmp_path / "one")]) == 0
    two = _rows_without_times(tmp_path / "two" / "summary.csv")
    assert len(two) == 3
    # the CSV holds only what the seeds determine: the same file, byte for byte
    assert ((tmp_path / "two" / "summary.csv").read_bytes()
            == (tmp_path / "one" / "summary.csv").read_bytes())
    for name in ("run_000", "run_001", "run_002"):
        a, b = tmp_path / "two" / name, tmp_path / "one" / name
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        for f in ("history.npz", "map_prob.npz"):
            with np.load(a / f) as x, np.load(b / f) as y:
                assert x.files == y.files
                for k in x.files:
                    np.testing.assert_array_equal(x[k], y[k])
        for f in ("trajectory_est.tum", "trajectory_true.tum", "map.pgm"):
            assert (a / f).read_bytes() == (b / f).read_bytes()
