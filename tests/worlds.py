"""Small hand-made worlds shared by several test modules."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.sim.world import World

SMALL_ROOM = str(Path(__file__).parent / "data" / "small_room.yaml")
"""A ROS map of a small room (tests/data), for missions that must be quick."""


def box_world() -> World:
    """A 1.4 x 1.2 a.u. box (0.02 cells, two-cell walls) with one block inside."""
    occ = np.zeros((60, 70), bool)
    occ[:2] = occ[-2:] = True
    occ[:, :2] = occ[:, -2:] = True
    occ[25:32, 35:42] = True
    return World(occ, 0.02, (0.0, 0.0), "box")
