"""Write the project's notebooks (no outputs stored): ``python notebooks/make_notebooks.py``.

* ``01_mission_step_by_step.ipynb``: one mission by hand: the map, the frontiers and the
  candidates' rewards at a decision, then the rest of the mission and its Figure 3.
* ``02_monte_carlo.ipynb``: a small Monte Carlo batch and the note's Figures 4a, 4b, 5a, 5b.
* ``03_alpha_sweep.ipynb``: missions over a few alpha values, a table and a figure.

Each notebook's first cell reads ``JAXSLAM_NOTEBOOK_SMALL``: when it is ``1`` (the tests) the
notebook runs on a small room written to a temporary folder, with 16 particles and a tiny
reward; otherwise on the ``paper-office`` scenario with the note's settings.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = '''\
import os, tempfile, dataclasses
from pathlib import Path
import numpy as np
import matplotlib.pyplot as plt

SMALL = os.environ.get("JAXSLAM_NOTEBOOK_SMALL", "0") == "1"
WORK = Path(tempfile.mkdtemp(prefix="jaxslam_nb_"))

from experiments.mission import MissionConfig, Mission, enable_compilation_cache
enable_compilation_cache()

if SMALL:
    # A 2.4 x 1.5 a.u. room with a partition (the tests' room), written as a ROS map.
    from experiments.sim.scenarios import rasterise
    from experiments.io.mapio import save_map
    rects = ((0, 0, 2.4, 0.1), (0, 1.4, 2.4, 1.5), (0, 0, 0.1, 1.5), (2.3, 0, 2.4, 1.5),
             (1.16, 0.1, 1.24, 0.8))
    world_yaml = save_map(WORK / "room", rasterise((2.4, 1.5), rects), 0.02)
    BASE = MissionConfig(world=str(world_yaml), start=(0.6, 0.6, 0.0), particles=16, draws=2,
                         eval_steps=2, max_steps=120, decision_figures=0)
else:
    BASE = MissionConfig(scenario="paper-office", particles=40, alpha=0.5, decision_figures=0)
BASE
'''


def mission_notebook():
    cells = [
        new_markdown_cell(
            "# One autonomous mission, step by step\n\n"
            "The loop of `experiments.mission`: scan, filter step, and at each decision the "
            "candidates (frontier paths and place re-visits), their rewards and the choice. "
            "Set `JAXSLAM_NOTEBOOK_SMALL=1` for a quick run on a small room."),
        new_code_cell(SETUP),
        new_markdown_cell("## The first decision\n\nThe robot has taken one scan. The map "
                          "estimate (grey: occupancy, black = 1), the frontier cells "
                          "(magenta) and the candidate paths:"),
        new_code_cell('''\
mission = Mission(BASE, keep_decisions=True)
d = mission.decide()
c = d.candidates
print(f"{c.n} candidates, {len(mission.frontiers.kept)} frontier clusters; {d.termination.reason}")
from experiments.figures.decision import plot_decision
plot_decision(WORK / "decision0.png", d.prob, mission.grid, d.pose, c, chosen=d.chosen,
              title="first decision")
from IPython.display import Image
Image(str(WORK / "decision0.png"))
'''),
        new_markdown_cell("## The candidates' rewards\n\nThe planner's score of each candidate "
                          "(for `renyi`: the expected Renyi divergence of the path, eq. 5-7, "
                          "summed over its steps) beside its kind, length and cluster size."),
        new_code_cell('''\
for k in range(c.n):
    mark = "<- chosen" if k == d.chosen else ""
    print(f"{k:2d} {c.kinds[k]:8s} length {c.path_lengths[k]:5.2f} a.u. "
          f"cluster {c.cluster_sizes[k]:4d} cells  score {d.scores[k]:9.3f} {mark}")
fig, ax = plt.subplots(figsize=(5, 3))
ax.scatter(c.path_lengths, d.scores[: c.n])
ax.set_xlabel("path length (a.u.)"); ax.set_ylabel("score"); ax.grid(alpha=0.3)
'''),
        new_markdown_cell("## A few steps by hand\n\nEach `advance()` executes one control "
                          "closed-loop on the estimated pose and returns the re-planning "
                          "trigger that holds, if any."),
        new_code_cell('''\
for _ in range(10):
    trigger = mission.advance()
    print(f"step {mission.t:3d}: entropy {mission.entropy:.4f}, "
          f"{len(mission.frontiers.kept)} clusters, trigger {trigger}")
    if trigger is not None:
        break
'''),
        new_markdown_cell("## The rest of the mission\n\n`run()` goes on from here until the "
                          "termination test holds (or the step cap)."),
        new_code_cell('''\
if trigger is not None:
    mission.end_plan(trigger)
result = mission.run()
m = result.metrics
print({k: m[k] for k in ("steps", "terminated", "termination_reason", "final_entropy",
                         "coverage", "mean_position_error", "collisions", "decisions")})
from experiments.figures.batch import plot_final_map
plot_final_map(WORK / "final.png", result)
Image(str(WORK / "final.png"))
'''),
        new_code_cell('''\
fig, ax = plt.subplots(1, 2, figsize=(9, 3))
ax[0].plot(result.entropy); ax[0].set_xlabel("step"); ax[0].set_ylabel("entropy (bits/cell)")
ax[1].plot(result.pos_err); ax[1].set_xlabel("step"); ax[1].set_ylabel("position error (a.u.)")
fig.tight_layout()
'''),
        new_markdown_cell("## Check\n\nThe mission ended by the note's criterion or the step cap, "
                          "mapped more than it knew at the start, and drove no step into a wall."),
        new_code_cell('''\
m = result.metrics
assert m["termination_reason"] in ("frontier", "blacklisted", "step_cap"), m["termination_reason"]
assert m["steps"] == len(result.entropy) - 1 >= mission.decisions[0].step
assert result.entropy[-1] < result.entropy[0], "the map's entropy did not fall"
assert m["coverage"] > 0.5, m["coverage"]
assert m["collisions"] == 0, m["collisions"]
print("CHECK OK")
'''),
    ]
    return new_notebook(cells=cells)


def mc_notebook():
    cells = [
        new_markdown_cell("# A small Monte Carlo batch\n\n`experiments.batch.montecarlo.run_batch` "
                          "runs missions with derived seeds (resumable), then the note's "
                          "Figures 4a, 4b, 5a and 5b."),
        new_code_cell(SETUP),
        new_code_cell('''\
from experiments.batch.montecarlo import mc_runs
from experiments.batch.montecarlo import run_batch, mc_figures, statistics, fmt_stat
from experiments.mission import resolve_world
N_RUNS = 2 if SMALL else 10
WORKERS = 1 if SMALL else 2
runs = mc_runs(BASE, N_RUNS)
metrics = run_batch(runs, WORK / "mc", workers=WORKERS, progress=False)
st = statistics(metrics)
print(f"{st['terminated']}/{st['runs']} ended by the frontier criterion, "
      f"{st['collisions_total']} collisions")
for k in ("steps", "final_entropy", "coverage", "mean_position_error", "mean_heading_error_deg"):
    print(f"{k:24s} {fmt_stat(st[k], digits=4)}")
'''),
        new_code_cell('''\
world, _, _ = resolve_world(BASE)
figs = mc_figures(WORK / "mc", runs, metrics, world)
from IPython.display import Image, display
for k in ("4a", "4b", "5a", "5b"):
    display(Image(figs[k]))
'''),
        new_markdown_cell("Running the batch again finds every run finished and redoes none:"),
        new_code_cell('''\
again = run_batch(runs, WORK / "mc", workers=1, progress=False)
assert [m["wall_time_s"] for m in again] == [m["wall_time_s"] for m in metrics]
assert len(metrics) == N_RUNS and len({m["seed"] for m in metrics}) == N_RUNS
assert all(Path(f).is_file() for f in figs.values())
print("CHECK OK")
'''),
    ]
    return new_notebook(cells=cells)


def sweep_notebook():
    cells = [
        new_markdown_cell("# An alpha sweep\n\nThe Renyi planner at a few orders alpha, with "
                          "the nearest-frontier baseline beside it. Alpha is a traced "
                          "parameter of the reward, so every alpha shares one compiled reward."),
        new_code_cell(SETUP),
        new_code_cell('''\
from experiments.batch.sweep import sweep_runs
from experiments.batch.montecarlo import run_batch, statistics
from experiments.figures.batch import plot_sweep
ALPHAS = (0.5, 2.0) if SMALL else (0.25, 0.5, 1.0, 2.0)
N_RUNS = 1 if SMALL else 3
groups = sweep_runs(BASE, ALPHAS, ("renyi", "nearest"), N_RUNS)
table = []
for planner, alpha, runs in groups:
    ms = run_batch(runs, WORK / "sweep", workers=1, progress=False)
    table.append(dict(planner=planner, alpha=alpha, **statistics(ms)))
for g in table:
    print(f"{g['planner']:8s} alpha {g['alpha']}: steps {g['steps']['mean']:.1f}, "
          f"entropy {g['final_entropy']['mean']:.4f}, coverage {g['coverage']['mean']:.3f}, "
          f"position error {g['mean_position_error']['mean']:.3f}")
'''),
        new_code_cell('''\
plot_sweep(WORK / "sweep.png", table)
from IPython.display import Image
Image(str(WORK / "sweep.png"))
'''),
        new_code_cell('''\
assert [(g["planner"], g["alpha"]) for g in table] == [(p, a) for p, a, _ in groups]
assert all(g["runs"] == N_RUNS for g in table)
assert (WORK / "sweep.png").stat().st_size > 0
print("CHECK OK")
'''),
    ]
    return new_notebook(cells=cells)


NOTEBOOKS = {
    "01_mission_step_by_step.ipynb": mission_notebook,
    "02_monte_carlo.ipynb": mc_notebook,
    "03_alpha_sweep.ipynb": sweep_notebook,
}


def main() -> None:
    for name, build in NOTEBOOKS.items():
        nb = build()
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                     "language": "python"}
        nbformat.validate(nb)
        nbformat.write(nb, HERE / name)
        print(HERE / name)


if __name__ == "__main__":
    main()
