"""Small hand-made worlds shared by several test modules."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.sim.world import World

SMALL_ROOM = str(Path(__file__).parent / "data" / "small_room.yaml")
"""A ROS map of a small room (tests/data), for missions that must be quick."""


def walled_room(shape, resolution, blocks=(), name="room") -> World:
    """A room of ``shape`` cells with two-cell outer walls and solid ``blocks`` (row and
    column slices, ``(r0, r1, c0, c1)``), origin at 0."""
    occ = np.zeros(shape, bool)
    occ[:2] = occ[-2:] = True
    occ[:, :2] = occ[:, -2:] = True
    for r0, r1, c0, c1 in blocks:
        occ[r0:r1, c0:c1] = True
    return World(occ, resolution, (0.0, 0.0), name)


def box_world() -> World:
    """A 1.4 x 1.2 a.u. box (0.02 cells, two-cell walls) with one block inside."""
    return walled_room((60, 70), 0.02, [(25, 32, 35, 42)], "box")
