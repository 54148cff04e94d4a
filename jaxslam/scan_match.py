"""Scan matching by a coarse search: the pose that best fits a scan to a particle's map.

Between the scans a recorded log's filter integrates, real odometry is off by more than the
filter's refined proposal climbs (about a cell); :func:`search_pose` keeps, per particle, the
best of fixed candidate sets around the sampled pose by a likelihood-field score
(:func:`field_score`, the form of GMapping's matcher). Why and what was measured:
docs/decisions.md, "Recorded logs".
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import measurement, se2
from jaxslam.spec import GridSpec, Scan

if TYPE_CHECKING:
    from jaxslam.laser_step import StepSpec

__all__ = ["field_score", "search_pose"]


def field_score(pose, logodds, scan: Scan, grid: GridSpec, sigma: float):
    """A likelihood-field match score of a scan against one map (the search's objective).

    Each return scores ``exp(-d^2 / (2 sigma^2))``, ``d`` the distance from its end point to
    the nearest centre of an occupied cell (log-odds > 0) among the 3 x 3 cells round it (0
    when none is occupied); the score is their sum (GMapping's matcher scores the same way, a
    sum rather than a product, so that a few unexplained returns do not dominate).

    Args:
        pose: ``(3,)`` the laser pose.
        logodds: ``(H, W)`` the map.
        scan: the padded scan ``(M,)``.
        grid: the map's grid.
        sigma: the kernel width (m).

    Returns:
        The score, a scalar.
    """
    end = measurement.endpoints(pose, scan)
    return _score(_nearest_d2(end[:, 0], end[:, 1], logodds, grid), scan.mask, sigma)


def _nearest_d2(x, y, logodds, grid: GridSpec):
    """Squared distance from points ``(x, y)`` to the nearest occupied cell centre among the
    3 x 3 cells round each (``inf`` when none is occupied)."""
    res = grid.resolution
    fc = (x - grid.origin_x) / res
    fr = (y - grid.origin_y) / res
    col0 = jnp.floor(fc).astype(jnp.int32)
    row0 = jnp.floor(fr).astype(jnp.int32)
    flat_map = logodds.reshape(-1)
    nearest = jnp.full(x.shape, jnp.inf, jnp.float32)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = row0 + dr, col0 + dc
            inside = grid.contains(r, c)
            occ = inside & (flat_map[jnp.where(inside, grid.flat_index(r, c), 0)] > 0.0)
            d2 = ((c.astype(jnp.float32) + 0.5 - fc) ** 2
                  + (r.astype(jnp.float32) + 0.5 - fr) ** 2) * (res * res)
            nearest = jnp.minimum(nearest, jnp.where(occ, d2, jnp.inf))
    return nearest


def _score(nearest_d2, mask, sigma: float):
    """The sum of ``exp(-d^2 / (2 sigma^2))`` over the returns (0 where nothing is occupied).

    One ``exp`` per return, of the nearest distance: the same as the largest of the nine
    cells' kernels, XLA's float32 ``exp`` being monotone (checked on every float32 in
    [-104, 0]; docs/decisions.md), at a ninth of the cost.
    """
    best = jnp.where(nearest_d2 < jnp.inf, jnp.exp(-0.5 * nearest_d2 / (sigma * sigma)), 0.0)
    return jnp.sum(jnp.where(mask, best, 0.0))


def _offsets(half: float, step: float) -> np.ndarray:
    """``0, -step, step, -2 step, ...`` up to ``half``: zero first, so a tie keeps the pose."""
    n = round(half / step)
    k = np.arange(1, n + 1, dtype=np.float64)
    return step * np.concatenate([[0.0], np.stack([-k, k], axis=1).reshape(-1)])


def search_pose(pose, logodds, scan: Scan, spec: StepSpec):
    """Scan matching by a coarse search, for one particle (before the filter's refinement).

    The filter's refined proposal climbs eq. 4 within about a cell of the sampled pose; a real
    robot's odometry between two integrated scans is off by more (Intel: a median of 2.4 deg
    and 6 cm). Three stages, each keeping the best of a fixed set of candidates by
    :func:`field_score` (the pose itself first among them, so the score never falls and a
    tie, as on a map with nothing occupied yet, keeps the pose): the heading in
    ``+-heading_half`` by ``heading_step``; the position on a square grid ``+-xy_half`` by
    ``xy_step`` (in the map frame); the heading again in ``+-heading_step`` by half of it.

    Args:
        pose: ``(3,)`` the sampled laser pose.
        logodds: ``(H, W)`` the particle's prior map.
        scan: the padded scan.
        spec: provides ``search`` and ``search_sigma`` and the grid
            (:class:`~jaxslam.laser_step.StepSpec`).

    Returns:
        ``(3,)`` the best pose found.
    """
    h_half, h_step, xy_half, xy_step = spec.search
    grid = spec.filter.grid

    def best_of(p, deltas):
        cand = p[None, :] + jnp.asarray(deltas, jnp.float32)
        scores = jax.vmap(lambda q: field_score(q, logodds, scan, grid, spec.search_sigma))(cand)
        return cand[jnp.argmax(scores)]

    def best_shift(p, deltas):
        # The heading is the same for every candidate: the beams' directions computed once
        # (the same numbers as field_score's end points of each candidate).
        cand = p[None, :] + jnp.asarray(deltas, jnp.float32)
        a = cand[0, 2] + scan.bearings
        dx_beam, dy_beam = scan.ranges * jnp.cos(a), scan.ranges * jnp.sin(a)
        nearest = jax.vmap(lambda q: _nearest_d2(q[0] + dx_beam, q[1] + dy_beam, logodds,
                                                 grid))(cand)
        scores = jax.vmap(lambda d2: _score(d2, scan.mask, spec.search_sigma))(nearest)
        return cand[jnp.argmax(scores)]

    dh = _offsets(h_half, h_step)
    p = best_of(pose, np.stack([0 * dh, 0 * dh, dh], axis=1))
    dx = _offsets(xy_half, xy_step)
    gx, gy = np.meshgrid(dx, dx, indexing="ij")  # (0, 0) first
    p = best_shift(p, np.stack([gx.ravel(), gy.ravel(), 0 * gx.ravel()], axis=1))
    dh2 = _offsets(h_step, 0.5 * h_step)
    p = best_of(p, np.stack([0 * dh2, 0 * dh2, dh2], axis=1))
    return p.at[2].set(se2.wrap_angle(p[2]))
