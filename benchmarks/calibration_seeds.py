"""The README's calibration on several simulated seeds: fitted values beside the truth.

For each seed: ``jaxslam simulate --scenario paper-office --seed S --steps 30`` and then the
README's ``jaxslam calibrate --log .../log.npz --steps 30 --init
p_d=0.5,clutter_rate=2,sigma_r=0.03`` (``--method`` and ``--particles`` as given), in this
process. Prints one row per seed: the fitted ``P_d``, ``lambda``, ``sigma_r``, ``sigma_b``,
each one's relative error against the simulator's value, the values the log realised (the
clutter count per scan, the detected fraction of the detectable beams: what a fit from the
true poses lands on) and the seconds per iteration; then whether all three of ``P_d``,
``lambda``, ``sigma_r`` are within ``--bound`` on every seed. ``--json`` prints the rows as
one JSON list on the last line.

    python benchmarks/calibration_seeds.py [--seeds 0-4] [--method laplace] [--particles N]
        [--iterations 60] [--bound 0.2] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
from pathlib import Path

import numpy as np

from experiments.cli import main as cli
from experiments.sim.simlog import load_log

TRUTH = {"p_d": 0.8, "clutter_rate": 8.0, "sigma_r": 0.01}


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def realised(log_path) -> dict:
    """The log's realised clutter count per scan and detected fraction of detectable beams."""
    log = load_log(log_path)
    mask = np.asarray(log.scans.mask)
    b = log.sensor.n_beams
    world = log.world()
    detectable = sum(int(world.visible_cells(p, log.sensor)[0].sum()) for p in log.true_poses)
    return {"clutter_rate": float(mask[:, b:].sum() / len(mask)),
            "p_d": float(mask[:, :b].sum() / detectable)}


def one_seed(seed: int, work: Path, method: str, particles: int | None, iterations: int) -> dict:
    sim = work / f"sim{seed}"
    out = work / f"cal{seed}"
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli(["simulate", "--scenario", "paper-office", "--seed", str(seed), "--steps", "30",
                  "--out", str(sim)])
        if rc != 0:
            raise SystemExit(f"simulate failed for seed {seed}")
        args = ["calibrate", "--log", str(sim / "log.npz"), "--steps", "30", "--init",
                "p_d=0.5,clutter_rate=2,sigma_r=0.03", "--out", str(out), "--method", method,
                "--iterations", str(iterations)]
        if particles is not None:
            args += ["--particles", str(particles)]
        rc = cli(args)
    if rc != 0:
        raise SystemExit(f"calibrate failed for seed {seed}")
    fitted = json.loads((out / "params.json").read_text())
    row = {"seed": seed, **{k: fitted[k] for k in ("p_d", "clutter_rate", "sigma_r", "sigma_b")},
           "seconds_per_iteration": fitted["_calibration"]["seconds_per_iteration"],
           "particles": fitted["_calibration"]["particles"]}
    row["realised"] = realised(sim / "log.npz")
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--method", default="laplace", choices=["laplace", "filter"])
    ap.add_argument("--particles", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--bound", type=float, default=0.2)
    ap.add_argument("--work", default=None, help="keep the logs and fits here")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="calseeds"))
    rows = []
    print(f"method {a.method}, particles {a.particles or 'default'}, {a.iterations} iterations; "
          f"truth P_d 0.8, lambda 8, sigma_r 0.01")
    head = (f"{'seed':>4} {'P_d':>8} {'err':>7} {'lambda':>8} {'err':>7} {'sigma_r':>9} {'err':>7}"
            f" {'sigma_b':>9} {'real. P_d':>9} {'real. lam':>9} {'s/it':>6}")
    print(head, flush=True)
    ok = True
    for s in _seeds(a.seeds):
        r = one_seed(s, work, a.method, a.particles, a.iterations)
        errs = {k: r[k] / TRUTH[k] - 1.0 for k in TRUTH}
        ok &= all(abs(e) <= a.bound for e in errs.values())
        rows.append({**r, "relative_error": errs})
        print(f"{s:>4} {r['p_d']:>8.4f} {errs['p_d']:>+7.1%} {r['clutter_rate']:>8.3f} "
              f"{errs['clutter_rate']:>+7.1%} {r['sigma_r']:>9.5f} {errs['sigma_r']:>+7.1%} "
              f"{r['sigma_b']:>9.5f} {r['realised']['p_d']:>9.4f} "
              f"{r['realised']['clutter_rate']:>9.3f} {r['seconds_per_iteration']:>6.2f}",
              flush=True)
    print(f"P_d, lambda, sigma_r within {a.bound:.0%} on every seed: {'yes' if ok else 'no'}")
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
