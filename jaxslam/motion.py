"""The motion model pi(theta_k | theta_{k-1}, u_k) (MODEL.md, "Motion").

A control ``u = [d, dphi]`` turns by ``dphi / 2``, moves ``d`` and turns by ``dphi / 2``. The
executed distance and turn are Gaussian around the commanded ones,

    d'    = d    + sigma_d    * e1,  sigma_d    = a_dd * |d| + a_dphi_to_d * |dphi|
    dphi' = dphi + sigma_dphi * e2,  sigma_dphi = a_d_to_phi * |d| + a_phiphi * |dphi|

with ``e1, e2 ~ N(0, 1)`` independent and ``a = params.motion_noise``. The simulator and the
filter use this same density (the note assumes it known). A zero control is exactly
noise-free, so a robot that stands still stays put.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam import se2

__all__ = ["noise_std", "sample", "sample_from_normals", "log_density"]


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
