"""The true robot of the simulation: a disc that executes noisy controls and stops at walls.

The robot (:class:`TrueRobot`) executes a noisy version of the commanded control,
drawn from the density of :mod:`jaxslam.motion` (same formula, NumPy draws). It is a disc
of radius ``radius`` (default :data:`ROBOT_RADIUS_DEFAULT`). Turning in place never
collides; the straight part is checked every ``resolution / 4``: if any point of it would
bring the disc closer than ``radius`` to an occupied cell (or outside the map), the robot
stops at the last point that keeps its clearance, the move counts as a collision, and the
second half-turn is still executed. ``TrueRobot.executed`` records the control actually
carried out, so ``apply_control(pose_before, executed) == pose_after``, and
``TrueRobot.fraction`` the fraction of the straight part done before the stop (a bumper
and the wheel encoders tell a real robot as much).
"""

from __future__ import annotations

import math

import numpy as np

from experiments.sim.world import ROBOT_RADIUS_DEFAULT, World
from jaxslam.se2_np import apply_control as apply_control_np
from jaxslam.spec import MOTION_NOISE_DEFAULT

__all__ = ["TrueRobot", "sample_executed_control"]


def sample_executed_control(rng: np.random.Generator, control, motion_noise=MOTION_NOISE_DEFAULT):
    """Draw the executed control ``[d', dphi']`` for a commanded one (:mod:`jaxslam.motion`).

    ``d' = d + (a0 |d| + a1 |dphi|) e1``, ``dphi' = dphi + (a2 |d| + a3 |dphi|) e2``.

    Args:
        rng: NumPy generator.
        control: ``(..., 2)`` commanded ``[d, dphi]``.
        motion_noise: ``(4,)`` coefficients.

    Returns:
        ``(..., 2)`` float64.
    """
    control = np.asarray(control, dtype=np.float64)
    a = np.asarray(motion_noise, dtype=np.float64)
    ad, aphi = np.abs(control[..., 0]), np.abs(control[..., 1])
    std = np.stack([a[0] * ad + a[1] * aphi, a[2] * ad + a[3] * aphi], axis=-1)
    return control + std * rng.standard_normal(control.shape)



class TrueRobot:
    """The robot moving on the true map (collision rule in the module docstring).

    Args:
        world: the ground truth.
        pose: ``(3,)`` start pose (world frame); must be free for ``radius``.
        motion_noise: ``(4,)`` coefficients of :mod:`jaxslam.motion`.
        radius: disc radius (a.u.).

    Attributes:
        pose: current ``(3,)`` float64 pose.
        collisions: number of moves that hit a wall so far.
        executed: the last executed control ``(2,)``.
        fraction: the fraction of the last move's straight part that was carried out before
            a wall stopped it (1.0 when it did not collide): what a bumper and the wheel
            encoders tell the robot.
    """

    def __init__(self, world: World, pose, motion_noise=MOTION_NOISE_DEFAULT,
                 radius: float = ROBOT_RADIUS_DEFAULT):
        self.world = world
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        if self.pose.shape != (3,):
            raise ValueError(f"pose must have shape (3,), got {self.pose.shape}")
        self.motion_noise = np.asarray(motion_noise, dtype=np.float64)
        self.radius = float(radius)
        if not world.is_free(self.pose[0], self.pose[1], self.radius):
            raise ValueError(f"start pose {self.pose.tolist()} is not free for a robot of "
                             f"radius {self.radius}")
        self.collisions = 0
        self.executed = np.zeros(2)
        self.fraction = 1.0

    def move(self, rng: np.random.Generator, control) -> bool:
        """Execute ``control`` with motion noise; return whether it collided."""
        control = np.asarray(control, dtype=np.float64)
        d, dphi = sample_executed_control(rng, control, self.motion_noise)
        return self.move_exact(np.array([d, dphi]))

    def move_exact(self, executed) -> bool:
        """Execute a control exactly (no noise), stopping at a wall; return whether it hit."""
        d, dphi = float(executed[0]), float(executed[1])
        x, y, phi = self.pose
        mid = phi + 0.5 * dphi
        n = max(1, int(math.ceil(abs(d) / (self.world.resolution / 4))))
        s = np.arange(1, n + 1) / n * d
        ok = self.world.is_free(x + s * math.cos(mid), y + s * math.sin(mid), self.radius)
        collided = not bool(np.all(ok))
        self.fraction = 1.0
        if collided:
            first_bad = int(np.argmin(ok))
            d_cut = 0.0 if first_bad == 0 else float(s[first_bad - 1])
            self.fraction = d_cut / d if d != 0.0 else 0.0
            d = d_cut
            self.collisions += 1
        self.executed = np.array([d, dphi])
        self.pose = apply_control_np(self.pose, self.executed)
        return collided
