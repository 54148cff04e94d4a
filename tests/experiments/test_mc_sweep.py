"""Monte Carlo batches and sweeps: resumption, distrust of partial folders, summaries, and the
local cluster's workers dying with a killed command. The engine's faults (killed workers,
raising runs, Ctrl-C) and the two-worker end-to-end check are in ``test_batch_engine.py``."""

import csv
import json
import os
from pathlib import Path

import numpy as np
import procs
import pytest
from worlds import SMALL_ROOM

from experiments import cli
from experiments.batch.montecarlo import (
    derive_seed,
    finished_metrics,
    mc_runs,
    run_batch,
    statistics,
)
from experiments.mission import TIMING_KEYS, Mission, MissionConfig
from experiments.mission.loop import _reward_engine

ROOM = SMALL_ROOM
BASE = ["--world", ROOM, "--start", "0.6,0.6,0", "--particles", "16", "--planner", "nearest",
        "--no-figures"]


def _mtimes(root):
    return {p.parent.name: p.stat().st_mtime_ns for p in Path(root).glob("run_*/metrics.json")}


def _summary_rows(root):
    with open(Path(root) / "summary.csv") as f:
        return list(csv.DictReader(f))


def test_mc_resumes_without_losing_or_redoing_runs(tmp_path, capsys):
    out = tmp_path / "mc"
    # "Killed after two runs": the same command with --runs 2 leaves exactly those folders.
    assert cli.main(["mc", *BASE, "--runs", "2", "--seed", "7", "--out", str(out)]) == 0
    first = _mtimes(out)
    assert sorted(first) == ["run_000", "run_001"]
    assert cli.main(["mc", *BASE, "--runs", "3", "--seed", "7", "--out", str(out)]) == 0
    second = _mtimes(out)
    assert sorted(second) == ["run_000", "run_001", "run_002"]
    assert {k: second[k] for k in first} == first  # finished runs were not redone
    rows = _summary_rows(out)
    assert [r["run"] for r in rows] == ["run_000", "run_001", "run_002"]
    assert [int(r["seed"]) for r in rows] == [derive_seed(7, i) for i in range(3)]
    summary = json.loads((out / "summary.json").read_text())
    st = summary["statistics"]
    steps = np.array([float(r["steps"]) for r in rows])
    assert st["steps"]["mean"] == pytest.approx(steps.mean())
    assert st["steps"]["std"] == pytest.approx(steps.std(ddof=1))
    assert st["steps"]["median"] == pytest.approx(np.median(steps))
    assert st["runs"] == 3
    for f in ("fig4a_pose_errors.png", "fig4b_entropy_vs_duration.png", "fig5a_mean_map.png",
              "fig5b_map_variance.png"):
        assert (out / f).is_file()
    stats = np.load(out / "map_stats.npz")
    maps = np.stack([np.load(out / f"run_{i:03d}" / "map_prob.npz")["prob_world"]
                     for i in range(3)]).astype(np.float64)
    np.testing.assert_allclose(stats["mean"], maps.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["variance"], maps.var(0), atol=1e-6)
    # A third call finds everything finished and redoes nothing.
    assert cli.main(["mc", *BASE, "--runs", "3", "--seed", "7", "--out", str(out)]) == 0
    assert _mtimes(out) == second


def test_corrupt_partial_or_foreign_run_folders_are_redone(tmp_path):
    base = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, planner="nearest",
                         seed=11, decision_figures=0, figures=False)
    runs = mc_runs(base, 4)
    good = run_batch(runs, tmp_path, progress=False)
    before = _mtimes(tmp_path)
    r0, r1, r2 = (tmp_path / runs[i].name for i in range(3))
    text = (r0 / "metrics.json").read_text()
    (r0 / "metrics.json").write_text(text[: len(text) // 2])           # truncated JSON
    (r1 / "metrics.json").unlink()                                     # killed before the end
    m2 = json.loads((r2 / "metrics.json").read_text())
    m2["config"]["particles"] = 32                                     # another configuration
    (r2 / "metrics.json").write_text(json.dumps(m2))
    (r1 / "stale.txt").write_text("left over")
    for i, r in enumerate((r0, r1, r2)):
        assert finished_metrics(r, runs[i].config) is None
    assert finished_metrics(tmp_path / runs[3].name, runs[3].config) is not None
    again = run_batch(runs, tmp_path, progress=False)
    after = _mtimes(tmp_path)
    assert after["run_003"] == before["run_003"]                       # the good one is kept
    for name in ("run_000", "run_001", "run_002"):
        assert name in after and after[name] != before.get(name)
    assert not (r1 / "stale.txt").exists()                             # redone from scratch
    drop = TIMING_KEYS
    for a, b in zip(good, again):                                      # and identical again
        assert {k: v for k, v in a.items() if k not in drop} == \
            {k: v for k, v in b.items() if k not in drop}


def test_a_run_from_before_a_new_option_stays_finished(tmp_path):
    """A finished run whose saved config predates a field (it lacks the key) is still the run
    of a config with that field at its default; at another value, or with a field the code
    does not know, it is not."""
    from experiments.mission.outputs import METRIC_KEYS

    config = MissionConfig(scenario="loop", seed=5)
    saved = json.loads(json.dumps(config.to_dict()))
    del saved["reward_prediction"]  # written before the option existed
    folder = tmp_path / "run_000"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps(dict(dict.fromkeys(METRIC_KEYS, 0),
                                                         config=saved)))
    assert finished_metrics(folder, config) is not None
    other = MissionConfig(scenario="loop", seed=5, reward_prediction="one_step")
    assert finished_metrics(folder, other) is None
    (folder / "metrics.json").write_text(json.dumps(dict(dict.fromkeys(METRIC_KEYS, 0),
                                                         config=dict(saved, warp_drive=1))))
    assert finished_metrics(folder, config) is None


def test_statistics_by_hand():
    ms = [dict(steps=s, terminated=t, collisions=c, final_entropy=e)
          for s, t, c, e in ((10, True, 0, 0.5), (20, True, 1, 0.7), (60, False, 0, None))]
    st = statistics(ms, keys=("steps", "final_entropy"))
    assert st["steps"] == dict(mean=30.0, std=pytest.approx(26.457513110645905), median=20.0, n=3)
    assert st["final_entropy"]["mean"] == pytest.approx(0.6)
    assert st["final_entropy"]["n"] == 2  # the undefined value is left out
    assert st["final_entropy"]["std"] == pytest.approx(np.std([0.5, 0.7], ddof=1))
    assert (st["runs"], st["terminated"], st["collisions_total"]) == (3, 2, 1)


def test_derive_seed_is_stable_and_distinct():
    seeds = [derive_seed(0, i) for i in range(100)]
    assert len(set(seeds)) == 100
    assert all(0 <= s < 2**31 for s in seeds)
    assert seeds == [derive_seed(0, i) for i in range(100)]
    assert derive_seed(1, 0) != derive_seed(0, 0)


def test_sweep_shares_one_compiled_reward_and_resumes(tmp_path):
    out = tmp_path / "sw"
    argv = ["sweep", "--world", ROOM, "--start", "0.6,0.6,0", "--particles", "16", "--draws",
            "2", "--eval-steps", "2", "--alpha", "0.5", "2", "--planner", "renyi", "nearest",
            "--runs", "1", "--no-figures", "--out", str(out)]
    assert cli.main(argv) == 0
    with open(out / "sweep_table.csv") as f:
        table = list(csv.DictReader(f))
    assert [(r["planner"], r["alpha"]) for r in table] == [("renyi", "0.5"), ("renyi", "2.0"),
                                                          ("nearest", "")]
    for name in ("renyi/alpha_0.5/run_000", "renyi/alpha_2/run_000", "nearest/run_000"):
        m = json.loads((out / name / "metrics.json").read_text())
        assert m["terminated"]
    assert json.loads((out / "renyi/alpha_2/run_000/metrics.json").read_text())["alpha"] == 2.0
    assert (out / "sweep.png").is_file()
    effect = json.loads((out / "sweep_summary.json").read_text())["alpha_effect"]
    assert effect["alphas"] == [0.5, 2.0] and effect["runs"] == 1
    same = ((out / "renyi/alpha_0.5/run_000/trajectory_true.tum").read_bytes()
            == (out / "renyi/alpha_2/run_000/trajectory_true.tum").read_bytes())
    assert effect["distinct_missions"] == [1 if same else 2]
    # Both alphas went through one trace of the reward (alpha is a traced parameter).
    cfg = MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0), particles=16, draws=2, eval_steps=2)
    spec = Mission(cfg).spec
    assert _reward_engine(spec, cfg.reward_settings()).trace_count() == 1
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("metrics.json")}
    assert cli.main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in out.rglob("metrics.json")} == stamp
    assert os.path.getsize(out / "sweep_runs.csv") > 0






@pytest.mark.skipif(not procs.HAS_PROC, reason="needs Linux /proc")
def test_alpha_effect_counts_distinct_missions_by_hand(tmp_path):
    """``alpha_effect`` on hand-made run folders: three alphas, three run indices whose true
    trajectories are all equal (1 mission), two equal and one different (2), all different
    (3); the nearest planner's runs do not count."""
    from experiments.batch.sweep import alpha_effect, sweep_runs

    groups = sweep_runs(MissionConfig(world=ROOM, start=(0.6, 0.6, 0.0)), [0.5, 1.0, 2.0],
                        ["renyi", "nearest"], 3)
    texts = {0: ("a", "a", "a"), 1: ("a", "a", "b"), 2: ("a", "b", "c")}
    for (planner, _, rs), k in zip(groups, range(4)):
        for i, r in enumerate(rs):
            f = tmp_path / r.name / "trajectory_true.tum"
            f.parent.mkdir(parents=True)
            f.write_text("0 0 0 0 0 0 0 1\n" + (texts[i][k] if planner == "renyi" else "z"))
    effect = alpha_effect(groups, tmp_path)
    assert effect == dict(alphas=[0.5, 1.0, 2.0], runs=3, distinct_missions=[1, 2, 3],
                          runs_all_distinct=1, runs_any_different=2)
    (tmp_path / groups[1][2][0].name / "trajectory_true.tum").unlink()  # run 0 of alpha 1
    assert alpha_effect(groups, tmp_path)["distinct_missions"] == [2, 3]
    assert alpha_effect(groups[:1] + groups[3:], tmp_path) is None  # one alpha: no effect


def test_workers_die_with_a_killed_mc(tmp_path):
    """SIGKILL the command mid-batch: the local cluster's worker processes must not run on.

    (They watch a pipe from the process that spawned them, ``distributed.process``, and exit
    when it closes; the nannies and the scheduler die with the command, being in it.)"""
    import signal
    import subprocess
    import sys
    import time

    # paper-office missions take minutes: the workers are busy when the parent dies
    cmd = [sys.executable, "-m", "experiments", "mc", "--runs", "4", "--workers", "2",
           "--scenario", "paper-office", "--particles", "8", "--max-steps", "400",
           "--no-figures", "--out", str(tmp_path / "mc")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers = []
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None:
            # the local cluster's two worker processes (the resource tracker is a child too)
            workers = [p for p in procs.children(proc.pid)
                       if "spawn_main" in (Path("/proc") / str(p) / "cmdline").read_bytes()
                       .decode(errors="replace")]
            if len(workers) == 2:
                break
            time.sleep(0.2)
        assert len(workers) == 2, "the batch did not start two workers"
        time.sleep(6.0)  # well into their first missions
        assert all(procs.alive(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.time() + 15
        while time.time() < deadline and any(procs.alive(p) for p in workers):
            time.sleep(0.2)
        assert not any(procs.alive(p) for p in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
