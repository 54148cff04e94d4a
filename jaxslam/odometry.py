"""The odometry motion model: rotation, translation, rotation (Probabilistic Robotics, table 5.6).

A recorded log gives odometry poses, not commands. Between two of them the odometry increment
``u = odom_a^-1 (+) odom_b = (dx, dy, dtheta)`` (in the frame of the earlier odometry pose,
:func:`increment`) is decomposed into a first rotation, a translation and a second rotation

    rot1 = atan2(dy, dx),   trans = sqrt(dx^2 + dy^2),   rot2 = dtheta - rot1,

and each is perturbed by zero-mean Gaussian noise with the variances of Thrun, Burgard and Fox
(*Probabilistic Robotics*, table 5.6, ``alphas = (a1, a2, a3, a4)``):

    var_rot1  = a1 rot1^2 + a2 trans^2
    var_trans = a3 trans^2 + a4 (rot1^2 + rot2^2)
    var_rot2  = a1 rot2^2 + a2 trans^2

(a1: rad^2 of rotation noise per rad^2 turned; a2: rad^2 per m^2 travelled; a3: m^2 per m^2;
a4: m^2 per rad^2). The new pose is ``x + trans' cos(theta + rot1')``, ``y + trans'
sin(theta + rot1')``, ``theta + rot1' + rot2'``.

Two departures from the table, both standard in odometry-driven filters (AMCL's ``diff``
model does the same) and neither changing a forward move:

* a robot that backs up moves by a negative ``trans`` along ``rot1 - pi`` (``rot1`` is taken
  in ``(-pi/2, pi/2]``), so reversing is not a half-turn, a move and a half-turn back, whose
  rotation noise would be ``a1 pi^2``;
* below ``min_trans`` of translation the rotations' share of the noise is computed as if the
  whole turn were ``rot2`` (``rot1 = 0``): the direction of a sub-millimetre displacement is
  odometry jitter and must not inflate ``var_rot1``. The noise-free motion is unchanged.

A zero increment is exactly noise-free. Every function is pure JAX, works on any leading batch
shape and is differentiable in the pose, the increment, the alphas and the normals (the
square roots are guarded where a variance is 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam import se2

__all__ = [
    "MIN_TRANS",
    "decompose",
    "increment",
    "log_density",
    "sample",
    "sample_from_normals",
    "variances",
]

MIN_TRANS = 1e-3
"""Translation (m) below which the rotations' noise treats the turn as ``rot2`` alone."""


def increment(odom_from, odom_to):
    """The odometry increment ``odom_from^-1 (+) odom_to``: ``(..., 3), (..., 3) -> (..., 3)``."""
    return se2.between(odom_from, odom_to)


def decompose(inc):
    """``(rot1, trans, rot2)`` of an increment, each ``(...)``; ``trans < 0`` when reversing.

    Args:
        inc: ``(..., 3)`` odometry increments ``(dx, dy, dtheta)``.
    """
    inc = jnp.asarray(inc)
    dx, dy, dth = inc[..., 0], inc[..., 1], inc[..., 2]
    dist = jnp.sqrt(jnp.maximum(dx * dx + dy * dy, 1e-30))
    moved = dx * dx + dy * dy > 0
    heading = jnp.arctan2(jnp.where(moved, dy, 0.0), jnp.where(moved, dx, 1.0))
    back = jnp.abs(heading) > 0.5 * jnp.pi
    rot1 = jnp.where(back, se2.wrap_angle(heading - jnp.pi), heading)
    trans = jnp.where(moved, jnp.where(back, -dist, dist), 0.0)
    rot2 = se2.wrap_angle(dth - rot1)
    return rot1, trans, rot2


def variances(inc, alphas, min_trans: float = MIN_TRANS):
    """The noise variances ``(var_rot1, var_trans, var_rot2)`` of an increment, each ``(...)``.

    Args:
        inc: ``(..., 3)`` odometry increments.
        alphas: ``(4,)`` ``(a1, a2, a3, a4)``.
        min_trans: see the module docstring.
    """
    a = jnp.asarray(alphas)
    rot1, trans, rot2 = decompose(inc)
    short = jnp.abs(trans) < min_trans
    r1 = jnp.where(short, 0.0, rot1)
    r2 = jnp.where(short, se2.wrap_angle(rot1 + rot2), rot2)
    t2 = trans * trans
    return (a[0] * r1 * r1 + a[1] * t2,
            a[2] * t2 + a[3] * (r1 * r1 + r2 * r2),
            a[0] * r2 * r2 + a[1] * t2)


def _std(var):
    """``sqrt(var)`` with a finite gradient (0) where ``var`` is 0."""
    pos = var > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, var, 1.0)), 0.0)


def _move(pose, rot1, trans, rot2):
    pose = jnp.asarray(pose)
    a = pose[..., 2] + rot1
    return jnp.stack([pose[..., 0] + trans * jnp.cos(a), pose[..., 1] + trans * jnp.sin(a),
                      se2.wrap_angle(a + rot2)], axis=-1)


def sample_from_normals(pose, inc, alphas, normals, min_trans: float = MIN_TRANS):
    """Move poses by an odometry increment with given standard normals (reparameterised).

    Args:
        pose: ``(..., 3)`` poses before the move.
        inc: ``(..., 3)`` odometry increments (broadcast against ``pose``).
        alphas: ``(4,)`` noise parameters.
        normals: ``(..., 3)`` standard normal draws for ``(rot1, trans, rot2)``.
        min_trans: see the module docstring.

    Returns:
        ``(..., 3)`` the poses after the move.
    """
    rot1, trans, rot2 = decompose(inc)
    v1, vt, v2 = variances(inc, alphas, min_trans)
    normals = jnp.asarray(normals)
    return _move(pose, rot1 + _std(v1) * normals[..., 0], trans + _std(vt) * normals[..., 1],
                 rot2 + _std(v2) * normals[..., 2])


def sample(key, pose, inc, alphas, min_trans: float = MIN_TRANS):
    """Draw poses after the increment; shapes as :func:`sample_from_normals`."""
    shape = jnp.broadcast_shapes(jnp.shape(pose), jnp.shape(inc))
    normals = jax.random.normal(key, shape, dtype=jnp.result_type(pose, inc, jnp.float32))
    return sample_from_normals(pose, inc, alphas, normals, min_trans)


def log_density(pose, new_pose, inc, alphas, min_trans: float = MIN_TRANS):
    """Log density of the executed motion from ``pose`` to ``new_pose`` given the increment.

    The executed motion is decomposed like the increment (:func:`decompose` of
    ``pose^-1 (+) new_pose``) and scored by the three Gaussians of the module docstring, whose
    variances come from the odometry increment (table 5.5 with the variances of table 5.6,
    consistent with :func:`sample_from_normals`). It is the density over ``(rot1, trans,
    rot2)``; the pose density differs by the Jacobian ``1 / |trans|``. A zero-variance
    component is treated as exact (it adds nothing).

    Args:
        pose: ``(..., 3)`` poses before the move.
        new_pose: ``(..., 3)`` poses after it.
        inc: ``(..., 3)`` odometry increments.
        alphas: ``(4,)``.
        min_trans: see the module docstring.

    Returns:
        ``(...)`` log densities.
    """
    r1, t, r2 = decompose(inc)
    e1, et, e2 = decompose(se2.between(pose, new_pose))
    errs = (se2.wrap_angle(e1 - r1), et - t, se2.wrap_angle(e2 - r2))
    total = 0.0
    for err, var in zip(errs, variances(inc, alphas, min_trans)):
        pos = var > 0
        safe = jnp.where(pos, var, 1.0)
        term = -0.5 * err * err / safe - 0.5 * jnp.log(2.0 * jnp.pi * safe)
        total = total + jnp.where(pos, term, 0.0)
    return total
