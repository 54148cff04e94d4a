"""One filter step for a real laser with odometry, on any grid (a window or a whole map).

**The step** (:func:`core_step`; :mod:`jaxslam.window` runs it on a window of tiled maps,
:func:`full_step` on one whole grid per particle):

1. motion: the odometry model (:mod:`jaxslam.odometry`) moves every particle's *robot* pose by
   the odometry increment; the particles carry the *laser* pose (the filter's ray origin), so
   ``laser = robot (+) mount`` before and after (the mount moves the beam origin, not the
   robot);
2. the filter's refined proposal (:func:`jaxslam.filter.refine_pose`, after an optional
   coarse scan-matching search, :func:`jaxslam.scan_match.search_pose`) and eq. 4's weights
   (:func:`jaxslam.measurement.log_likelihood`): what :func:`jaxslam.filter.step` does with a
   zero control and no map update (with ``visibility="filter"`` the filter's step itself runs,
   with no resampling);
3. the map update, eq. 2 with eq. 3's sums (:func:`jaxslam.grid.update_logodds`,
   :func:`jaxslam.measurement.ratio_stencil`), on the cells a real laser sees
   (``visibility="beams"``, the default, :mod:`jaxslam.beams`, evaluated at those cells only,
   :func:`jaxslam.beams.seen_values`): the cells each beam crosses
   up to its return, the return's own cell, and for a beam without a return the cells up to
   ``R_max`` or the first occupied cell of the prior map. ``visibility="filter"`` keeps the
   filter's own update (its polar depth buffer over a full circle, the simulated sensor's),
   with the cells outside the field of view given their prior log-odds back. The depth buffer
   hides the far cells of a wall seen at a grazing angle (the bin's ray meets the wall before
   the cell), so on a real log down a corridor the walls are never mapped (docs/decisions.md);
4. new weights ``w * f(Z | r, theta)^(1 / temperature)`` (``temperature`` 1: eq. 4 itself) and
   systematic resampling when the ESS falls below ``resample_threshold * S``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxslam import beams as B
from jaxslam import filter as F
from jaxslam import measurement, odometry, resampling, se2
from jaxslam.scan_match import search_pose
from jaxslam.spec import FilterSpec, Params, Scan, _static_pytree

__all__ = ["VISIBILITIES", "StepSpec", "core_step", "full_step"]


VISIBILITIES = ("beams", "filter")
"""Which cells a scan updates (:class:`StepSpec` ``visibility``), default first."""


@_static_pytree
@dataclasses.dataclass(frozen=True)
class StepSpec:
    """Static model of one step (:func:`core_step`) on any grid.

    Attributes:
        filter: the filter spec (grid, sensor, particles, proposal).
        mount: ``(x, y, theta)`` of the laser on the robot.
        fov: ``(lo, hi)`` bearings (rad, laser frame) bounding the cells a scan updates with
            ``visibility="filter"``, or ``None`` for the full circle.
        temperature: the weights use ``loglik / temperature`` (1: eq. 4 as it is).
        visibility: ``"beams"`` or ``"filter"`` (module docstring).
        search: ``(heading_half, heading_step, xy_half, xy_step)`` (rad, rad, m, m) of the
            scan-matching search before the filter's refinement
            (:func:`jaxslam.scan_match.search_pose`), or ``None`` for none.
        search_sigma: the search score's kernel width (m).
    """

    filter: FilterSpec
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fov: tuple[float, float] | None = None
    temperature: float = 1.0
    visibility: str = "beams"
    search: tuple[float, float, float, float] | None = None
    search_sigma: float = 0.05

    def __post_init__(self):
        if self.search is not None and (len(self.search) != 4 or not all(
                v > 0 and math.isfinite(v) for v in self.search)):
            raise ValueError(f"search must be four positive numbers, got {self.search}")
        if self.visibility not in VISIBILITIES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITIES)}, got "
                             f"{self.visibility!r}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.filter.update_miss_band > 0 and self.visibility == "beams":
            raise ValueError(f"the filter's update_miss_band ({self.filter.update_miss_band}) "
                             f"is an option of its own map update (visibility='filter'); the "
                             f"beams update (visibility='beams') has none")
        if self.fov is not None and not (self.fov[0] < self.fov[1] < self.fov[0] + 2 * math.pi):
            raise ValueError(f"fov must be (lo, hi) with lo < hi < lo + 2 pi, got {self.fov}")


def _refine_and_weigh(key, state: F.FilterState, control, scan: Scan, params: Params,
                      fspec: FilterSpec):
    """The filter's step without its map update: refined proposal and eq. 4, ``(poses, loglik)``.

    :func:`jaxslam.filter.step` with ``update_map=False`` computes the same, but passes the
    ``(S, H, W)`` maps through its resampling ``cond``, a copy of every map per step (a third
    of the step at Intel's window); eq. 4 without the occlusion test needs no depth buffer, so
    its pieces are called directly. With the occlusion test (``likelihood_vis_sigmas``) or
    the ``"rfs"`` likelihood the filter's own step is used.
    """
    if fspec.likelihood == "rfs" or fspec.likelihood_vis_sigmas is not None:
        stepped, info = F.step(key, state, control, scan, params,
                               dataclasses.replace(fspec, update_map=False))
        return stepped.poses, info.log_likelihoods
    poses = state.poses
    if fspec.refine_steps > 0:
        refine = F.refine_pose_bhhh if fspec.refine_method == "bhhh" else F.refine_pose
        refined = jax.vmap(refine, in_axes=(0, 0, None, None, None))(
            poses, state.logodds, scan, params, fspec)
        poses = jax.lax.stop_gradient(refined) + (poses - jax.lax.stop_gradient(poses))
    depth = jnp.zeros((fspec.sensor.n_vis_bins,), jnp.float32)
    loglik = jax.vmap(measurement.log_likelihood, in_axes=(0, 0, None, None, None, None))(
        poses, state.logodds, depth, scan, params, fspec)
    return poses, loglik


def core_step(key, state: F.FilterState, inc, scan: Scan, beams: B.Beams, params: Params,
              spec: StepSpec):
    """One step on a grid (the window, or a whole grid): motion, filter, map update, weights.

    Args:
        key: PRNG key (split into motion, filter and resampling keys).
        state: particles (laser poses) with maps on ``spec.filter.grid``.
        inc: ``(3,)`` the robot's odometry increment since the last step.
        scan: the padded scan (bearings in the laser frame).
        beams: the beams' reach (used with ``visibility="beams"``).
        params: model parameters; ``motion_noise`` holds the odometry model's four alphas.
        spec: the step's model.

    Returns:
        ``(log_weights, poses, update, info, ancestors, poses_before)``: the new log weights
        ``(S,)`` and laser poses ``(S, 3)`` (resampled), the map update *not* resampled
        (particle ``i``'s map is that of ``ancestors[i]``): the ``(S, H, W)`` maps with
        ``visibility="filter"``, a :class:`~jaxslam.beams.MapUpdate` with ``"beams"``
        (:func:`~jaxslam.beams.apply_update`), a :class:`~jaxslam.filter.StepInfo` (its
        ``log_likelihoods`` untempered, its ESS and marginal of the tempered weights), the
        ``(S,)`` ancestors and the ``(S, 3)`` poses after the update and before resampling.
    """
    k_motion, k_filter, k_resample = jax.random.split(key, 3)
    fspec = spec.filter
    s = fspec.n_particles
    mount = jnp.asarray(spec.mount, jnp.float32)
    robot = se2.compose(state.poses, se2.inverse(mount))
    robot = odometry.sample(k_motion, robot, jnp.asarray(inc, jnp.float32), params.motion_noise)
    moved = state._replace(poses=se2.compose(robot, mount))
    if spec.search is not None:
        searched = jax.vmap(search_pose, in_axes=(0, 0, None, None))(
            moved.poses, state.logodds, scan, spec)
        moved = moved._replace(poses=searched)
    no_resampling = params._replace(resample_threshold=jnp.zeros((), jnp.float32))
    zero = jnp.zeros((2,), jnp.float32)
    if spec.visibility == "filter":
        stepped, finfo = F.step(k_filter, moved, zero, scan, no_resampling, fspec)
        loglik = finfo.log_likelihoods
        logodds = stepped.logodds
        if spec.fov is not None:
            logodds = jnp.where(B.fov_mask(stepped.poses, fspec.grid, spec.fov), logodds,
                                state.logodds)
    else:
        poses, loglik = _refine_and_weigh(k_filter, moved, zero, scan, no_resampling, fspec)
        stepped = moved._replace(poses=poses)
        seen, prior = jax.vmap(B.seen_cells_and_prior, in_axes=(0, 0, None, None, None, None))(
            poses, state.logodds, scan, beams, params, fspec)
        values = B.seen_values(state.logodds.reshape(s, -1), seen, poses, scan, params, fspec,
                               prior=prior)
        logodds = B.MapUpdate(seen, values)
    lw, log_marginal = resampling.normalise(state.log_weights + loglik / spec.temperature)
    ess = resampling.effective_sample_size(lw)
    threshold = params.resample_threshold
    do = (ess < threshold * s) | (threshold >= 1.0)
    idx = jnp.where(do, resampling.systematic(k_resample, jnp.exp(lw), s),
                    jnp.arange(s, dtype=jnp.int32))
    a = lw[idx]
    new_lw = jnp.where(do, a - jax.lax.stop_gradient(a) - math.log(s), lw)
    new_poses = stepped.poses[idx]
    n_unique = resampling.distinct(idx)
    mean, cov = F.pose_moments(jax.lax.stop_gradient(new_poses),
                               jax.lax.stop_gradient(new_lw))
    info = F.StepInfo(ess=ess, resampled=do, log_marginal=log_marginal, log_likelihoods=loglik,
                      unique_ancestors=n_unique, pose_mean=mean, pose_cov=cov)
    return new_lw, new_poses, logodds, info, idx, stepped.poses


def full_step(key, state: F.FilterState, inc, scan: Scan, beams: B.Beams, params: Params,
              spec: StepSpec):
    """:func:`core_step` on one whole grid per particle (no window, no tiles).

    The reference the windowed step is tested against, and a plain step for small maps.

    Returns:
        ``(state, info, ancestors, poses_before)`` with the maps resampled.
    """
    lw, poses, update, info, idx, before = core_step(key, state, inc, scan, beams, params, spec)
    maps = resampling.take_particles(B.apply_update(state.logodds, update), idx)
    return F.FilterState(lw, poses, maps), info, idx, before
