"""The motion model pi(theta_k | theta_{k-1}, u_k) (``docs/model.md``, "Simulated world").

A control ``u = [d, dphi]`` turns by ``dphi / 2``, moves ``d`` and turns by ``dphi / 2``. The
executed distance and turn are Gaussian around the commanded ones,

    d'    = d    + sigma_d    * e1,  sigma_d    = a_dd * |d| + a_dphi_to_d * |dphi|
    dphi' = dphi + sigma_dphi * e2,  sigma_dphi = a_d_to_phi * |d| + a_phiphi * |dphi|

with ``e1, e2 ~ N(0, 1)`` independent and ``a = params.motion_noise``. The simulator and the
filter use this same density (the note assumes it known). A zero control is exactly
noise-free, so a robot that stands still stays put.

:func:`move` dispatches on ``FilterSpec.motion_model``: ``"note"`` is this module's model,
``"odometry"`` the rotation-translation-rotation model of :mod:`jaxslam.odometry` (a control is
then an odometry increment ``(dx, dy, dtheta)`` and ``motion_noise`` its four alphas).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam import se2

__all__ = ["check_control", "control_dim", "heading_noise_index", "log_density", "move",
           "noise_dim", "noise_std", "sample", "sample_from_normals"]

_DIMS = {"note": (2, 2), "odometry": (3, 3)}  # (control, noise) dimensions per model


def _dims(model: str) -> tuple[int, int]:
    if model not in _DIMS:
        raise ValueError(f"motion_model must be one of {', '.join(_DIMS)}, got {model!r}")
    return _DIMS[model]


def control_dim(model: str) -> int:
    """Length of a control under a motion model: 2 for ``"note"``, 3 for ``"odometry"``."""
    return _dims(model)[0]


def noise_dim(model: str) -> int:
    """Standard normals per move under a motion model: 2 for ``"note"``, 3 for ``"odometry"``."""
    return _dims(model)[1]


def heading_noise_index(model: str) -> int:
    """Which standard normal of a move turns the heading without moving the position's mean:
    ``dphi'``'s (1) for ``"note"``, the second rotation's (2) for ``"odometry"``."""
    _dims(model)
    return 1 if model == "note" else 2


def check_control(control, model: str) -> None:
    """Raise ``ValueError`` unless ``control``'s last axis fits the motion model (static check)."""
    want = control_dim(model)
    shape = tuple(jnp.shape(control))
    if not shape or shape[-1] != want:
        what = "(d, dphi)" if model == "note" else "an odometry increment (dx, dy, dtheta)"
        raise ValueError(f"motion_model {model!r} takes a control of length {want}, {what}; "
                         f"got shape {shape}")


def move(pose, control, motion_noise, normals, model: str = "note"):
    """Move poses under the chosen motion model with given standard normals.

    Args:
        pose: ``(..., 3)``.
        control: ``(..., C)``: ``(d, dphi)`` for ``"note"`` (C = 2), an odometry increment
            ``(dx, dy, dtheta)`` for ``"odometry"`` (C = 3).
        motion_noise: ``(4,)`` the model's coefficients.
        normals: ``(..., noise_dim(model))`` standard normal draws.
        model: ``"note"`` or ``"odometry"`` (``FilterSpec.motion_model``).

    Returns:
        ``(..., 3)``.
    """
    _dims(model)
    if model == "note":
        return sample_from_normals(pose, control, motion_noise, normals)
    from jaxslam import odometry

    return odometry.sample_from_normals(pose, control, motion_noise, normals)


def noise_std(control, motion_noise):
    """Standard deviations ``(sigma_d, sigma_dphi)`` of a control. ``(..., 2) -> (..., 2)``."""
    control = jnp.asarray(control)
    a = jnp.asarray(motion_noise)
    ad, aphi = jnp.abs(control[..., 0]), jnp.abs(control[..., 1])
    return jnp.stack([a[0] * ad + a[1] * aphi, a[2] * ad + a[3] * aphi], axis=-1)


def sample_from_normals(pose, control, motion_noise, normals):
    """Move a pose with given standard normals (reparameterised; differentiable in the noise).

    Args:
        pose: ``(..., 3)``.
        control: ``(..., 2)``.
        motion_noise: ``(4,)`` coefficients.
        normals: ``(..., 2)`` standard normal draws.

    Returns:
        ``(..., 3)``.
    """
    noisy = jnp.asarray(control) + noise_std(control, motion_noise) * normals
    return se2.apply_control(pose, noisy)


def sample(key, pose, control, motion_noise):
    """Draw ``theta_k ~ pi(. | pose, control)``. Shapes as :func:`sample_from_normals`."""
    normals = jax.random.normal(key, jnp.shape(control), dtype=jnp.float32)
    return sample_from_normals(pose, control, motion_noise, normals)


def log_density(executed, control, motion_noise):
    """Log density of the executed ``[d', dphi']`` given the commanded control.

    The density is over the executed control (a 2-D Gaussian), which is what the pose
    density reduces to on its 2-D support. A zero-variance component is treated as exact.

    Args:
        executed: ``(..., 2)``.
        control: ``(..., 2)``.
        motion_noise: ``(4,)``.

    Returns:
        ``(...,)``.
    """
    std = noise_std(control, motion_noise)
    err = jnp.asarray(executed) - jnp.asarray(control)
    safe = jnp.where(std > 0, std, 1.0)
    terms = -0.5 * (err / safe) ** 2 - jnp.log(safe) - 0.5 * jnp.log(2 * jnp.pi)
    return jnp.sum(jnp.where(std > 0, terms, 0.0), axis=-1)
