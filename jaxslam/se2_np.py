"""SE(2) on the host: float64 NumPy twins of :mod:`jaxslam.se2`.

For host code that must not go through JAX: the simulator's true robot, the planner's
control roll-outs, log readers and metrics. Poses are ``(..., 3)`` ``[x, y, phi]`` arrays;
angles are wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np

__all__ = ["apply_control", "between", "compose", "inverse", "wrap_angle"]


def wrap_angle(a):
    """Angles wrapped to (-pi, pi] (float64, any shape)."""
    w = np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def compose(a, b):
    """``a (+) b``: pose ``b`` given in the frame of pose ``a``. ``(..., 3), (..., 3)``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                     a[..., 1] + s * b[..., 0] + c * b[..., 1],
                     wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a):
    """``(-) a``, so that ``compose(a, inverse(a))`` is the identity. ``(..., 3)``."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([-(c * a[..., 0] + s * a[..., 1]), s * a[..., 0] - c * a[..., 1],
                     wrap_angle(-a[..., 2])], axis=-1)


def between(a, b):
    """``(-) a (+) b``: pose ``b`` in the frame of pose ``a``. ``(..., 3), (..., 3)``."""
    return compose(inverse(a), b)


def apply_control(pose, control):
    """Noise-free motion of a control ``[d, dphi]``: turn ``dphi/2``, move ``d``, turn
    ``dphi/2`` (as :func:`jaxslam.se2.apply_control`). ``(..., 3), (..., 2) -> (..., 3)``."""
    pose = np.asarray(pose, dtype=np.float64)
    control = np.asarray(control, dtype=np.float64)
    mid = pose[..., 2] + 0.5 * control[..., 1]
    return np.stack([pose[..., 0] + control[..., 0] * np.cos(mid),
                     pose[..., 1] + control[..., 0] * np.sin(mid),
                     wrap_angle(pose[..., 2] + control[..., 1])], axis=-1)
