"""The particle set's pose moments and the Gaussian region test of its uncertainty.

:func:`pose_moments` is what :class:`jaxslam.filter.StepInfo` reports after each step
(``pose_mean``, ``pose_cov``); :func:`pose_in_region` asks whether a true pose lies inside
the particles' region of a given probability, which ``pose_coverage_95`` counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam.se2 import wrap_angle

__all__ = ["mean_pose", "pose_in_region", "pose_moments"]


def mean_pose(poses, log_weights):
    """Weighted mean position and circular mean heading of poses ``(S, 3)``, ``(3,)``."""
    w = jnp.exp(log_weights - jax.scipy.special.logsumexp(log_weights))
    xy = jnp.sum(w[:, None] * poses[:, :2], axis=0)
    c = jnp.sum(w * jnp.cos(poses[:, 2]))
    sn = jnp.sum(w * jnp.sin(poses[:, 2]))
    return jnp.concatenate([xy, jnp.arctan2(sn, c)[None]])


def pose_moments(poses, log_weights):
    """Weighted mean and covariance of particle poses.

    The mean is :func:`mean_pose` (weighted position, circular mean heading, as
    :func:`jaxslam.filter.pose_estimate`); the covariance is of ``(x, y, wrap(phi - mean_phi))`` under the normalised weights.

    Args:
        poses: ``(S, 3)``.
        log_weights: ``(S,)`` (need not be normalised).

    Returns:
        ``(mean (3,), cov (3, 3))``.
    """
    w = jnp.exp(log_weights - jax.scipy.special.logsumexp(log_weights))
    mean = mean_pose(poses, log_weights)
    dev = jnp.concatenate([poses[:, :2] - mean[None, :2],
                           wrap_angle(poses[:, 2:] - mean[2])], axis=1)
    cov = (w[:, None] * dev).T @ dev
    return mean, cov


_CHI2 = {(0.95, 2): 5.991464547107979, (0.95, 3): 7.814727903251178}


def pose_in_region(mean, cov, true_pose, level: float = 0.95, dims: int = 3):
    """Whether a true pose lies inside the particles' ``level`` region (Gaussian, Mahalanobis).

    The region is ``{x : (x - mean)^T cov^-1 (x - mean) <= chi2_dims(level)}`` over
    ``(x, y, phi)`` (``dims=3``, the heading difference wrapped) or over the position alone
    (``dims=2``). A covariance with a zero direction (particles all alike after
    resampling) is floored at ``1e-12`` (a.u.^2, rad^2) on its diagonal, so such a region holds
    the mean only. Any leading batch shape (e.g. ``(T, ...)`` from :func:`run`'s infos).

    Args:
        mean: ``(..., 3)`` from :func:`pose_moments` (or :class:`StepInfo` ``pose_mean``).
        cov: ``(..., 3, 3)``.
        true_pose: ``(..., 3)`` in the same (map) frame.
        level: the region's probability; 0.95 (default) with ``dims`` 2 or 3, or any level
            when SciPy is importable.
        dims: 3 (pose) or 2 (position).

    Returns:
        ``(...)`` bool.
    """
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 (position) or 3 (pose), got {dims!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    q = _CHI2.get((level, dims))
    if q is None:
        from scipy.stats import chi2

        q = float(chi2.ppf(level, dims))
    mean = jnp.asarray(mean)
    true_pose = jnp.asarray(true_pose)
    dev = jnp.concatenate([true_pose[..., :2] - mean[..., :2],
                           wrap_angle(true_pose[..., 2:] - mean[..., 2:])], axis=-1)[..., :dims]
    c = jnp.asarray(cov)[..., :dims, :dims] + 1e-12 * jnp.eye(dims)
    m2 = jnp.sum(dev * jnp.linalg.solve(c, dev[..., None])[..., 0], axis=-1)
    return m2 <= q
