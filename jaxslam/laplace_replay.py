"""A particle replay for calibration: Laplace proposal, RFS likelihood on the known part of a map.

One file, over 400 lines, because the replay's likelihood, map update and Laplace proposal are
one differentiable program whose pieces share the known-map targets; two fifths of it is
documentation.

:func:`jaxslam.calibration.log_marginal_likelihood` replays a log through the filter, whose
particles are drawn from the motion model and weighed by the scan. When the scan is far
sharper than the motion noise (a hundred returns at ``sigma_r`` = 0.01 pin the pose to about
a millimetre, a move's noise spreads it over centimetres) nearly every particle misses the
likelihood's peak; the best one sits off it by a distance that does not shrink with the
parameters, and the summed log normalisers are maximised by a ``sigma_r`` wide enough to
explain that offset, a ``lambda`` that absorbs the returns it misaligns and a ``P_d`` to match
(seed 5 of ``paper-office``: 0.0125, 9.47, 0.822 from 32 particles; the truth 0.01, 8, 0.8).
More particles shrink the offset only as ``S^(-1/3)`` (three pose dimensions).

This replay draws each particle from a Gaussian fitted to the *posterior* of its move instead
(the locally optimal proposal, as GMapping does). In the motion noise's standard normals
``e`` (``D`` of them: :func:`jaxslam.motion.noise_dim`), with ``x(e)`` the moved pose,

    ``t(e) = log f(Z | x(e)) - |e|^2 / 2``,

Newton steps from a motion draw (coarse to fine, ``ReplaySpec.newton_scales``) find the mode ``e*`` and the curvature ``H = -grad^2 t(e*)``
(BHHH: the outer products of the returns' gradients, plus the prior's identity, so
positive definite everywhere; the filter's ``refine_method="bhhh"`` makes the same choice),
the particle is drawn from
``N(e*, H^-1)``, and it is weighed by the Laplace estimate of its move's marginal likelihood

    ``log eta = log int f(Z | x(e)) N(e; 0, I) de  ~=  t(e*) - log det(H) / 2``.

``log p(Z_k | Z_{1:k-1})`` is estimated by ``logsumexp(log w_{k-1} + log eta)``. The motion
noise is identified through ``|e*|^2 / 2`` and ``log det H`` (the odometry error a scan match
implies, against the spread the noise allows).

Gradients (``jax.grad`` of :func:`log_marginal_likelihood` in :class:`~jaxslam.spec.Params`):
at the mode ``grad_e t = 0``, so the total derivative of ``t(e*(params), params)`` is its
partial derivative at fixed ``e*`` (the envelope theorem); the Newton iterations run on
``stop_gradient(params)`` and ``e*`` enters as a constant. What is dropped: ``e*``'s effect
on ``log det H`` (second order), and every path through the particles' earlier poses and maps
(carried with ``stop_gradient``: a scan match fixes a pose to the scan, not to the parameters).
The log weights keep theirs, resampling included (Scibior and Wood's
``lw[a] - stop_gradient(lw[a])``, as :func:`jaxslam.filter.step`).

**The likelihood** (:func:`scan_log_likelihood`) is the normalised Poisson form of
:func:`jaxslam.measurement.rfs_log_likelihood` restricted to the part of the measurement space
the map knows. Each beam is traced to the first cell that is not known free: an occupied cell
is a target, met with probability ``P_d``; an unknown cell ends the beam's known range at its
near side, ``r_end``, and the beam has no target. Returns beyond their beam's ``r_end`` are
left out; the clutter's expected count is ``lambda`` times the fraction of the field of view's
sector inside the known ranges, ``sum_b (r_end_b / R_max)^2 / B``. A Poisson process restricted
to a region is the Poisson process of the restricted intensity, so this is the exact
likelihood of the returns that fall where the map can explain them. With a map known
everywhere it is :func:`~jaxslam.measurement.rfs_log_likelihood` (clutter density
``rho / (R_max^2 fov / 2)``, ``pi R_max^2`` for a full circle); with a map built as the log
goes, a return from a wall not yet mapped is left out instead of being scored as clutter (which
biased ``lambda`` upward).

**The map built as it goes** (``ReplaySpec.build_map``): each particle's log-odds grid gets,
after its step, ``+hit_logodds`` at the cells of the scan's end points and ``-miss_logodds``
along every return's ray before it (sampled every half cell), clamped; a cell is occupied
above ``known_logodds``, free below ``-known_logodds``, unknown between. No-return beams leave
the map alone. The map enters the likelihood only through which cells are occupied or free
(piecewise constant), so it carries no gradient.

Shapes: ``S`` particles, ``B`` beams, ``M`` returns per scan, ``D`` noise dimensions, ``T``
steps, ``H x W`` cells, ``K = 2 beam_window + 1`` beams scored per return.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam import motion, raycast, resampling, se2
from jaxslam.measurement import log_gauss
from jaxslam.spec import GridSpec, Params, Scan, SensorSpec, _static_pytree

__all__ = [
    "ReplaySpec",
    "log_marginal_likelihood",
    "replay",
    "scan_log_likelihood",
    "update_map",
]

_NEG = -1e30  # a finite floor for log terms that are absent (keeps logsumexp's gradient finite)


@_static_pytree
@dataclasses.dataclass(frozen=True)
class ReplaySpec:
    """Static geometry and options of the calibration replay.

    Attributes:
        grid: the map's grid.
        sensor: beams (their bearings: :meth:`SensorSpec.beam_bearings`), ``R_max``, ``fov``.
        n_particles: S.
        motion_model: ``"note"`` (control ``(d, dphi)``) or ``"odometry"`` (increment
            ``(dx, dy, dtheta)``), :mod:`jaxslam.motion`.
        mount: ``(x, y, theta)`` of the sensor on the robot; the particles are robot poses.
        build_map: False: one known map for every particle (``known`` of :func:`replay`).
            True: each particle builds its own map from the scans (module docstring).
        newton_scales: one Newton iteration of the proposal per entry, each on the
            likelihood with ``sigma_r`` and ``sigma_b`` multiplied by the entry (coarse to
            fine: a wide likelihood's basin reaches a mode several ``sigma_b`` away, which a
            big turn's noise puts the motion draws at).
        laplace_curvature: ``"bhhh"`` (default) or ``"hessian"``: the curvature in the Laplace
            weight and the draw (the exact Hessian differed from BHHH by 0.16 nats in a move's
            weight, ``tests/jaxslam/test_laplace_replay.py``).
        heading_starts: offsets (in standard deviations) of the Newton starts along the noise
            coordinate that turns the robot (``dphi`` for ``"note"``, ``rot2`` for
            ``"odometry"``), the best at the coarsest scale kept; ``()``: the draw alone.
        beam_window: a return is scored against the targets of the ``2 beam_window + 1``
            beams nearest its bearing (``None``: all ``B`` beams, as
            :func:`~jaxslam.measurement.rfs_log_likelihood`). A beam ``beam_window`` away is
            ``beam_window * fov / B`` off in bearing, many ``sigma_b``.
        hit_logodds, miss_logodds, known_logodds: the built map's update and thresholds.
        logodds_clamp: bound on the built map's log-odds.
    """

    grid: GridSpec
    sensor: SensorSpec
    n_particles: int
    motion_model: str = "note"
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    build_map: bool = False
    newton_scales: tuple[float, ...] = (32.0, 16.0, 8.0, 4.0, 2.0, 1.0, 1.0, 1.0)
    laplace_curvature: str = "bhhh"
    heading_starts: tuple[float, ...] = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)
    beam_window: int | None = 8
    hit_logodds: float = 2.0
    miss_logodds: float = 0.7
    known_logodds: float = 0.3
    logodds_clamp: float = 7.0

    def __post_init__(self):
        if self.n_particles < 1:
            raise ValueError(f"n_particles must be >= 1, got {self.n_particles}")
        if not all(v >= 1.0 for v in self.newton_scales):
            raise ValueError(f"newton_scales must be >= 1, got {self.newton_scales}")
        if self.beam_window is not None and self.beam_window < 0:
            raise ValueError(f"beam_window must be >= 0 or None, got {self.beam_window}")
        motion.noise_dim(self.motion_model)  # raises on an unknown model

    @property
    def full_circle(self) -> bool:
        return abs(self.sensor.fov - 2.0 * math.pi) < 1e-12


def _beam_index(bearings, spec: ReplaySpec):
    """Index of the beam nearest each bearing, ``(...)`` int32 (beams of ``beam_bearings``)."""
    n = spec.sensor.n_beams
    if spec.full_circle:
        # b_i = -pi + (i + 1) 2 pi / B
        i = jnp.round((bearings + math.pi) * (n / (2.0 * math.pi))).astype(jnp.int32) - 1
        return jnp.mod(i, n)
    if n == 1:
        return jnp.zeros(jnp.shape(bearings), jnp.int32)
    half = spec.sensor.fov / 2.0
    i = jnp.round((bearings + half) * ((n - 1) / spec.sensor.fov)).astype(jnp.int32)
    return jnp.clip(i, 0, n - 1)


class Targets(NamedTuple):
    """What the beams of one sensor pose meet in a map (piecewise constant in the pose).

    Attributes:
        centres: ``(B, 2)`` centre of each beam's first cell that is not known free.
        target: ``(B,)`` bool, that cell is occupied and its centre within ``R_max``.
        r_end: ``(B,)`` the beam's known range: ``R_max`` unless it meets an unknown cell
            first, then the distance to that cell's near side.
    """

    centres: jax.Array
    target: jax.Array
    r_end: jax.Array


def beam_targets(pose, occupied, blocking, grid: GridSpec, sensor: SensorSpec) -> Targets:
    """Trace the beams of a sensor pose to the first cell that is not known free.

    Args:
        pose: ``(3,)`` sensor pose (map frame).
        occupied: ``(H, W)`` bool.
        blocking: ``(H, W)`` bool, occupied or unknown (not known free).
        grid, sensor: geometry.

    Returns:
        :class:`Targets` (no gradient: the cells are piecewise constant in the pose).
    """
    pose = jax.lax.stop_gradient(pose)
    centres, found = raycast.beam_hits(pose, blocking, grid, sensor)
    row, col = grid.cell_of(centres[:, 0], centres[:, 1])
    inside = grid.contains(row, col)
    occ = inside & occupied.reshape(-1)[jnp.where(inside, grid.flat_index(row, col), 0)]
    d = jnp.sqrt(jnp.sum((centres - pose[None, :2]) ** 2, axis=-1))
    target = found & occ
    # An unknown cell's near side: its centre's distance less half a cell (at least 0).
    r_unknown = jnp.maximum(d - 0.5 * grid.resolution, 0.0)
    r_end = jnp.where(found & ~occ, jnp.minimum(r_unknown, sensor.r_max), sensor.r_max)
    return Targets(centres, target, r_end.astype(centres.dtype))


def _return_terms(pose, tg: Targets, scan: Scan, params: Params, spec: ReplaySpec):
    """Each return's term of the restricted RFS log-likelihood (0 for padding and for returns
    outside their beam's known range), ``(M,)``, and the rest, ``-lambda * share - P_d N``.
    Smooth in the pose and the params for fixed targets."""
    n = spec.sensor.n_beams
    r_max = spec.sensor.r_max
    idx = _beam_index(scan.bearings, spec)  # (M,)
    if spec.beam_window is None or 2 * spec.beam_window + 1 >= n:
        win = jnp.broadcast_to(jnp.arange(n), (scan.ranges.shape[0], n))
        ok = jnp.ones(win.shape, bool)
    else:
        win = idx[:, None] + jnp.arange(-spec.beam_window, spec.beam_window + 1)[None, :]
        if spec.full_circle:
            ok = jnp.ones(win.shape, bool)
            win = jnp.mod(win, n)
        else:
            ok = (win >= 0) & (win < n)
            win = jnp.clip(win, 0, n - 1)
    # Range and bearing of each beam's target from the pose, once per beam (B), then gathered.
    dx = tg.centres[:, 0] - pose[0]
    dy = tg.centres[:, 1] - pose[1]
    rho_b = jnp.sqrt(dx * dx + dy * dy)
    brg_b = se2.atan2(dy, dx) - pose[2]
    er = (scan.ranges[:, None] - rho_b[win]) / params.sigma_r
    eb = se2.wrap_angle(scan.bearings[:, None] - brg_b[win]) / params.sigma_b
    lg = jnp.where(ok & tg.target[win], log_gauss(er, eb, params), _NEG)  # (M, K)
    log_det = jnp.log(params.p_d) + jax.scipy.special.logsumexp(lg, axis=1)
    rho = jnp.maximum(scan.ranges, 1e-6)
    log_c = (jnp.log(params.clutter_rate) + jnp.log(rho)
             - math.log(0.5 * spec.sensor.fov * r_max ** 2))
    terms = jnp.logaddexp(log_c, log_det)
    inside = scan.mask & (scan.ranges <= tg.r_end[idx])
    known_share = jnp.sum((tg.r_end / r_max) ** 2) / n
    n_targets = jnp.sum(tg.target.astype(lg.dtype))
    return (jnp.where(inside, terms, 0.0),
            -params.clutter_rate * known_share - params.p_d * n_targets)


def _score(pose, tg: Targets, scan: Scan, params: Params, spec: ReplaySpec):
    """The restricted RFS log-likelihood for fixed targets (a scalar)."""
    terms, rest = _return_terms(pose, tg, scan, params, spec)
    return jnp.sum(terms) + rest


def scan_log_likelihood(pose, occupied, blocking, scan: Scan, params: Params, spec: ReplaySpec):
    """Log-likelihood of a scan on the known part of a map (module docstring), one pose.

    ``-lambda sum_b (r_end_b / R)^2 / B - P_d N + sum_{z inside} log(lambda c(z) + P_d
    sum_b g_{n_b}(z))`` with ``c(rho, b) = rho / (R^2 fov / 2)``, ``N`` the beams with a
    target, and the inner sum over the ``2 beam_window + 1`` beams nearest the return.

    Args:
        pose: ``(3,)`` the sensor's pose.
        occupied: ``(H, W)`` bool.
        blocking: ``(H, W)`` bool, not known free (occupied or unknown).
        scan: ``(M,)`` padded scan, bearings relative to the sensor.
        params: model parameters (``p_d``, ``clutter_rate``, ``sigma_r``, ``sigma_b``).
        spec: replay spec.

    Returns:
        Scalar.
    """
    tg = beam_targets(pose, occupied, blocking, spec.grid, spec.sensor)
    return _score(pose, tg, scan, params, spec)


def _classes(logodds, spec: ReplaySpec):
    """``(occupied, blocking)`` bool grids of a log-odds map."""
    occupied = logodds > spec.known_logodds
    return occupied, ~(logodds < -spec.known_logodds)


def update_map(logodds, pose, scan: Scan, spec: ReplaySpec):
    """One scan into a built map (module docstring). ``(H, W) -> (H, W)``; no gradient.

    Args:
        logodds: ``(H, W)``.
        pose: ``(3,)`` sensor pose.
        scan: ``(M,)``.
        spec: replay spec (``hit_logodds``, ``miss_logodds``, ``logodds_clamp``).
    """
    g = spec.grid
    pose = jax.lax.stop_gradient(pose)
    a = pose[2] + scan.bearings
    c, s = jnp.cos(a), jnp.sin(a)
    n_cells = g.n_cells
    ex, ey = pose[0] + scan.ranges * c, pose[1] + scan.ranges * s
    row, col = g.cell_of(ex, ey)
    ok = scan.mask & g.contains(row, col)
    hit = jnp.zeros((n_cells,), bool).at[jnp.where(ok, g.flat_index(row, col), n_cells)].set(
        True, mode="drop")
    q = math.ceil(2.0 * spec.sensor.r_max / g.resolution)
    t = (jnp.arange(q, dtype=jnp.float32) + 0.5) * (0.5 * g.resolution)  # (Q,)
    px = pose[0] + t[None, :] * c[:, None]
    py = pose[1] + t[None, :] * s[:, None]
    fr, fc = g.cell_of(px, py)
    fok = (scan.mask[:, None] & (t[None, :] < scan.ranges[:, None] - 0.5 * g.resolution)
           & g.contains(fr, fc))
    miss = jnp.zeros((n_cells,), bool).at[jnp.where(fok, g.flat_index(fr, fc), n_cells)
                                          .reshape(-1)].set(True, mode="drop")
    flat = logodds.reshape(-1)
    new = jnp.where(hit, flat + spec.hit_logodds, jnp.where(miss, flat - spec.miss_logodds, flat))
    return jnp.clip(new, -spec.logodds_clamp, spec.logodds_clamp).reshape(g.shape)


def _sensor_pose(robot, spec: ReplaySpec):
    if spec.mount == (0.0, 0.0, 0.0):
        return robot
    return se2.compose(robot, jnp.asarray(spec.mount, robot.dtype))


def _propose(prev, control, e0, n1, occupied, blocking, scan: Scan, params: Params,
             spec: ReplaySpec):
    """One particle's Laplace proposal: ``(new robot pose (3,), log eta ())``."""

    def robot(e, prm):
        return motion.move(prev, control, prm.motion_noise, e, spec.motion_model)

    def targets(e, prm):
        return beam_targets(_sensor_pose(robot(e, prm), spec), occupied, blocking, spec.grid,
                            spec.sensor)

    def terms(e, prm, tg):
        return _return_terms(_sensor_pose(robot(e, prm), spec), tg, scan, prm, spec)

    def t(e, prm, tg):
        per, rest = terms(e, prm, tg)
        return jnp.sum(per) + rest - 0.5 * e @ e

    def curvature(e, prm, tg):
        """BHHH: the outer products of the returns' gradients plus the prior's identity."""
        jac = jax.jacfwd(lambda v: terms(v, prm, tg)[0])(e)  # (M, D)
        return jac, jac.T @ jac + jnp.eye(e.shape[0], dtype=e.dtype)

    fixed = jax.lax.stop_gradient(params)
    steps = jnp.asarray([1.0, 0.5, 0.0], e0.dtype)

    def newton(i, e):
        tg = targets(e, fixed)
        scale = jnp.asarray(spec.newton_scales, e.dtype)[i]
        wide = fixed._replace(sigma_r=fixed.sigma_r * scale, sigma_b=fixed.sigma_b * scale)
        jac, h = curvature(e, wide, tg)
        g = jnp.sum(jac, axis=0) - e
        direction = jnp.linalg.solve(h, g)
        cand = e[None, :] + steps[:, None] * direction[None, :]
        vals = jax.vmap(lambda v: t(v, wide, tg))(cand)
        vals = jnp.where(jnp.isfinite(vals), vals, -jnp.inf)
        return cand[jnp.argmax(vals)]

    if spec.heading_starts:
        # Several starts along the noise coordinate that turns the robot (a heading error
        # moves every return; a 90 deg turn's noise puts the draws several degrees off):
        # the best one at the coarsest scale starts the Newton steps.
        axis = 1 if spec.motion_model == "note" else 2
        offsets = jnp.asarray(spec.heading_starts, e0.dtype)
        starts = e0[None, :] + offsets[:, None] * jax.nn.one_hot(axis, e0.shape[0],
                                                                 dtype=e0.dtype)[None, :]
        coarse = fixed._replace(sigma_r=fixed.sigma_r * spec.newton_scales[0],
                                sigma_b=fixed.sigma_b * spec.newton_scales[0])
        vals = jax.vmap(lambda v: t(v, coarse, targets(v, fixed)))(starts)
        e0 = starts[jnp.argmax(jnp.where(jnp.isfinite(vals), vals, -jnp.inf))]
    e_star = jax.lax.stop_gradient(jax.lax.fori_loop(0, len(spec.newton_scales), newton, e0))
    tg = targets(e_star, fixed)
    if spec.laplace_curvature == "hessian":
        h = -jax.hessian(lambda v, prm: t(v, prm, tg))(e_star, params)
        h_fixed = jax.lax.stop_gradient(h)
        # Positive definite for the draw and the determinant: eigenvalues floored at the
        # prior's curvature share (a mode's curvature is at least about 1).
        w, v = jnp.linalg.eigh(h_fixed)
        floor = jnp.maximum(w, 1e-3)
        log_det = jnp.sum(jnp.log(jnp.maximum(jnp.linalg.eigvalsh(h), 1e-3)))
        chol = jnp.linalg.cholesky((v * floor) @ v.T)
    else:
        _, h = curvature(e_star, params, tg)
        log_det = jnp.linalg.slogdet(h)[1]
        chol = jnp.linalg.cholesky(jax.lax.stop_gradient(h))
    log_eta = t(e_star, params, tg) - 0.5 * log_det
    # Draw from N(e*, H^-1): e* + L^-T n with H = L L^T.
    e_new = e_star + jax.scipy.linalg.solve_triangular(chol.T, n1, lower=False)
    return jax.lax.stop_gradient(robot(e_new, fixed)), log_eta


class ReplayState(NamedTuple):
    """The particles between steps.

    Attributes:
        log_weights: ``(S,)`` normalised.
        poses: ``(S, 3)`` robot poses.
        logodds: ``(S, H, W)`` built maps (``(S, 0, 0)`` with a known map).
    """

    log_weights: jax.Array
    poses: jax.Array
    logodds: jax.Array


def _step(key, state: ReplayState, control, scan: Scan, params: Params, known, spec: ReplaySpec):
    s = spec.n_particles
    d = motion.noise_dim(spec.motion_model)
    k0, k1, k2 = jax.random.split(key, 3)
    dtype = state.poses.dtype
    e0 = jax.random.normal(k0, (s, d), dtype)
    n1 = jax.random.normal(k1, (s, d), dtype)
    if spec.build_map:
        occ, blk = jax.vmap(_classes, in_axes=(0, None))(state.logodds, spec)
        axes = (0, None, 0, 0, 0, 0, None, None, None)
    else:
        occ, blk = _classes(known, spec)
        axes = (0, None, 0, 0, None, None, None, None, None)
    poses, log_eta = jax.vmap(_propose, in_axes=axes)(
        state.poses, control, e0, n1, occ, blk, scan, params, spec)
    log_w, log_marginal = resampling.normalise(state.log_weights + log_eta)
    logodds = state.logodds
    if spec.build_map:
        sensor = jax.vmap(_sensor_pose, in_axes=(0, None))(poses, spec)
        logodds = jax.vmap(update_map, in_axes=(0, 0, None, None))(logodds, sensor, scan, spec)
    ess = resampling.effective_sample_size(log_w)

    def resample(args):
        lw, p, m = args
        idx = resampling.systematic(k2, jnp.exp(jax.lax.stop_gradient(lw)), s)
        a = lw[idx]
        return (a - jax.lax.stop_gradient(a) - math.log(s), p[idx],
                resampling.take_particles(m, idx))

    log_w, poses, logodds = jax.lax.cond(ess < params.resample_threshold * s, resample,
                                         lambda args: args, (log_w, poses, logodds))
    return ReplayState(log_w, poses, logodds), (log_marginal, ess, poses)


def replay(key, params: Params, controls, scans: Scan, spec: ReplaySpec, init_pose=None,
           known=None):
    """Replay a log with the Laplace proposal, one ``lax.scan``.

    Step ``k`` moves every particle by ``controls[k]`` and weighs ``scans[k]`` (a zero first
    control weighs a scan taken at the start pose; with a built map that scan only starts the
    map, as nothing is known yet).

    Args:
        key: PRNG key (common random numbers: the same key, the same draws).
        params: model parameters (differentiable; see the module docstring).
        controls: ``(T, C)``.
        scans: :class:`Scan` of ``(T, M)``.
        spec: replay spec.
        init_pose: ``(3,)`` start pose of every particle (default zero).
        known: ``(H, W)`` log-odds of the known map (``spec.build_map`` False).

    Returns:
        ``(log_marginals (T,), ess (T,), poses (T, S, 3))``.
    """
    dtype = jnp.result_type(params.p_d)
    s = spec.n_particles
    p0 = jnp.zeros((3,), dtype) if init_pose is None else jnp.asarray(init_pose, dtype)
    if spec.build_map:
        maps = jnp.zeros((s,) + spec.grid.shape, jnp.float32)
        known = None
    else:
        if known is None:
            raise ValueError("a replay on a known map needs known=(H, W) log-odds")
        maps = jnp.zeros((s, 0, 0), jnp.float32)
        known = jnp.asarray(known, jnp.float32)
    state = ReplayState(jnp.full((s,), -math.log(s), dtype), jnp.broadcast_to(p0, (s, 3)), maps)
    keys = jax.random.split(key, jnp.shape(controls)[0])

    def body(st, xs):
        k, u, z = xs
        return _step(k, st, u, z, params, known, spec)

    _, (lm, ess, poses) = jax.lax.scan(body, state, (keys, jnp.asarray(controls, dtype), scans))
    return lm, ess, poses


def log_marginal_likelihood(key, params: Params, controls, scans: Scan, spec: ReplaySpec,
                            init_pose=None, known=None):
    """``sum_k log p_hat(Z_k | Z_{1:k-1})`` of :func:`replay`, a scalar (differentiable)."""
    lm, _, _ = replay(key, params, controls, scans, spec, init_pose, known)
    return jnp.sum(lm)

