"""``jaxslam scenarios``: list the built-in scenarios with their size and start pose."""

from __future__ import annotations

import math

from experiments.sim.routes import route_length
from experiments.sim.scenarios import DEFAULT_SCENARIO, SCENARIOS, load_scenario


def register(subparsers) -> None:
    p = subparsers.add_parser("scenarios", help="list the built-in scenarios",
                              description="List the built-in scenarios: map size, start pose, "
                                          "route length and map file.")
    p.set_defaults(func=run)


def run(args) -> int:
    header = (f"{'name':<14} {'size (a.u.)':<12} {'cells':<10} {'start [x, y, heading]':<24} "
              f"{'route':>8}  description")
    print(header)
    print("-" * len(header))
    for name in SCENARIOS:
        sc = load_scenario(name)
        x0, x1, y0, y1 = sc.world.extent
        h, w = sc.world.shape
        x, y, phi = sc.start_pose
        start = f"[{x:.2f}, {y:.2f}, {math.degrees(phi):.0f} deg]"
        default = " (default)" if name == DEFAULT_SCENARIO else ""
        print(f"{name:<14} {f'{x1 - x0:g} x {y1 - y0:g}':<12} {f'{w} x {h}':<10} {start:<24} "
              f"{route_length(sc.start_pose, sc.route):>6.1f} a.u.  {sc.description}{default}")
        print(f"{'':<14} map: {sc.yaml_path}  route: {sc.route_path.name}")
    return 0
