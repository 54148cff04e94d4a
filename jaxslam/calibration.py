"""The differentiable filter: log marginal likelihood of a log, its gradient, and calibration.

The filter's replay (:func:`jaxslam.filter.run`, one ``lax.scan``) gives at every step the log
normaliser of the weights, ``log sum_i w_{k-1,i} f(Z_k | r_{k-1,i}, theta_{k,i})`` with ``f``
the note's eq. 4. Their sum over the steps is the particle estimate of the log marginal
likelihood ``log p(Z_{1:T} | u_{1:T}; params)`` (:func:`log_marginal_likelihood`), and
``jax.grad`` of it with respect to :class:`~jaxslam.spec.Params` is the gradient estimate that
:func:`calibrate` follows with optax's Adam.

What is differentiated, and what is not (and why):

* **Motion noise** enters through reparameterised normals
  (:func:`jaxslam.motion.sample_from_normals`): ``theta_k = theta_{k-1} (+) (u + sigma(u) e)``
  with ``e`` fixed by the key, so the particles' poses are smooth functions of the noise
  coefficients and gradients flow through every pose-dependent quantity that is continuous.
* **The refined proposal** (``FilterSpec.refine_steps > 0``) is straight-through: the
  forward pass uses the refined poses, the gradient treats the refinement as a fixed shift of
  the sampled poses (the Newton steps' own derivatives, through an eigen-decomposition and a
  discrete step choice, came out non-finite).
* **Eq. 3 / eq. 2 (map update)** is differentiated through: ``S_n`` depends smoothly on the
  pose, ``sigma_r``, ``sigma_b`` and ``lambda``; ``log(1 - d + d S_n)`` on those and on ``P_d``.
  The log-odds clamp (``|l| <= logodds_clamp``) is piecewise linear: a clamped cell passes no
  gradient (its derivative is 0 there, which is the derivative of the clamped function).
* **Eq. 4 (weights)** is differentiated in ``P_d``, ``lambda``, ``sigma_r``, ``sigma_b``, the
  map and the pose. With ``FilterSpec(likelihood="bilinear")`` it is continuous in the pose;
  with ``"nearest"`` the choice of cell jumps when a return's end point crosses a cell
  boundary, and the gradient sees only the smooth part between jumps.
* **Not differentiated** (piecewise constant, derivative zero almost everywhere, which JAX
  returns): the discrete choices - which cell is nearest a return, which cells a stencil
  covers, the visibility of cells (depth buffer on thresholded occupancy), the opacity test
  ``l > opaque_logodds``, the decision to resample (``ESS < threshold * S``) and the
  resampled indices. The true log-likelihood jumps where these switch; the pathwise gradient
  ignores the jumps, a bias that is small while few particles sit near a switch.
* **Resampling** uses the Scibior & Wood (2021) construction already in
  :func:`jaxslam.filter.step`: after resampling the log weights are
  ``lw[a] - stop_gradient(lw[a]) - log S``, equal to ``-log S`` in value (forward pass
  unchanged) while their gradient carries the score of the ancestors, so the gradient of the
  summed log normalisers is an unbiased-in-the-limit estimate of the score.
* No ``log(0)``: eq. 4's bracket is ``lambda c`` times a sum of at least ``1 - P_d > 0``
  (:func:`jaxslam.measurement.log_likelihood_terms`), and the filter guards its other logs
  with ``maximum(., 1e-30)`` inside ``where``; :func:`value_and_grad` checks finiteness in the
  tests.

Caution on what the objective can identify. Eq. 4 is the note's likelihood *up to a
proportionality constant* (it is the particle weight); its normaliser omits the Poisson
clutter factor ``exp(-lambda)`` and the missed-detection factor ``prod_n (1 - d_n r_n)`` of
the RFS model, both of which depend on the parameters. The sum of eq. 4 normalisers is
therefore not maximised at the simulator's values: on a 16-scan log (180 beams, known poses)
it rose monotonically in ``lambda`` (4 -> 32) and ``P_d`` (0.5 -> 0.97) and preferred
``sigma_r`` = 0.005 to the true 0.01, so it cannot calibrate them. ``poisson_clutter=True`` adds the exact Poisson factor
``-lambda`` per step (the same for every particle, so the filter is unchanged); the
missed-detection factor would change the weights and belongs in the filter. The sensor's
spreads (``sigma_b``) and the motion noise have interior maxima and are fitted well.

What does identify them: ``FilterSpec(likelihood="rfs", update_map=False)`` with the known
map as ``init_logodds`` (``jaxslam calibrate --method filter``). The particles localise in the fixed
map and are weighted by the normalised Poisson likelihood of
:func:`jaxslam.measurement.rfs_log_likelihood` (clutter ``exp(-lambda)``, expected detections
``exp(-P_d N)``, returns scored against the cells the beams meet). On simulated logs it lands on
the realised clutter rate and detection fraction with the true poses, and within 20 % of the
true ``lambda``, ``P_d`` and ``sigma_r`` with 32 particles under the default motion noise
(``tests/jaxslam/test_rfs_calibration.py``). With the map unknown (SLAM from an empty map) the
likelihood of a return from a not-yet-mapped wall is the clutter's, which biases ``lambda``
upward; that set-up is not a calibration this library supports.

``jaxslam calibrate``'s default is :mod:`jaxslam.laplace_replay` instead (through :func:`fit`):
this module's replay draws particles from the motion model, and when a scan is far sharper
than the motion noise its best particle misses the likelihood's peak by a distance the fit
then explains with a wider ``sigma_r``, more clutter and a higher ``P_d`` (25 % off on
``paper-office`` seed 5 with 32 particles). The Laplace replay draws each particle from a
Gaussian fitted to its move's posterior, and its likelihood restricted to the known part of a
map makes the built-map (SLAM) calibration well posed too.

Constrained parameterisation for the optimiser (:data:`FITTABLE`): ``P_d`` through a logit,
``lambda``, ``sigma_r``, ``sigma_b`` and the motion-noise coefficients through logs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxslam import filter as F
from jaxslam.spec import FilterSpec, Params, Scan

__all__ = [
    "FITTABLE",
    "CalibrationResult",
    "calibrate",
    "fit",
    "from_unconstrained",
    "log_marginal_likelihood",
    "make_loss",
    "to_unconstrained",
]

# Fittable Params fields and their link: "logit" maps (0, 1), "log" maps (0, inf).
FITTABLE = {
    "p_d": "logit",
    "clutter_rate": "log",
    "sigma_r": "log",
    "sigma_b": "log",
    "motion_noise": "log",
}

# Motion-noise coefficients may be 0 (exact turns, say); the log link needs them positive,
# so a zero is lifted to this floor before taking the log.
_MOTION_FLOOR = 1e-6


def log_marginal_likelihood(key, params: Params, controls, scans: Scan, spec: FilterSpec,
                            init_pose=None, poisson_clutter: bool = False, init_logodds=None):
    """Particle estimate of ``log p(Z_{1:T} | u_{1:T}; params)``: the summed log normalisers.

    Runs :func:`jaxslam.filter.run` (one ``lax.scan``) from equal weights, every particle at
    ``init_pose`` and all cells at 0.5, and sums ``StepInfo.log_marginal`` (the logsumexp of
    the previous log weights plus eq. 4). Jittable (``spec`` static) and differentiable in
    ``params`` (see the module docstring for what the gradient covers). The state is built in
    the dtype of ``params.p_d``, so float64 params (under ``jax.enable_x64``) give a float64
    replay (except where the filter fixes float32 itself).

    Args:
        key: PRNG key; the same key gives the same normals and resampling uniforms (common
            random numbers across parameter values).
        params: model parameters.
        controls: ``(T, 2)`` controls; step ``k`` moves by ``controls[k]``, then weighs
            ``scans[k]`` (give a zero control first to use a scan taken at the start pose).
        scans: :class:`Scan` of ``(T, M)`` arrays.
        spec: filter spec.
        init_pose: ``(3,)`` initial pose of every particle (default the zero pose).
        poisson_clutter: add the Poisson clutter factor ``-lambda`` per step, which eq. 4's
            normaliser omits (the ``"rfs"`` likelihood already has it).
        init_logodds: ``(H, W)`` initial map of every particle (default all 0, unknown); a
            known map for ``FilterSpec(update_map=False)``.

    Returns:
        Scalar log marginal likelihood.
    """
    if poisson_clutter and spec.likelihood == "rfs":
        raise ValueError("poisson_clutter would count -lambda twice: the 'rfs' likelihood "
                         "already contains it")
    dtype = jnp.result_type(params.p_d)
    state = F.init_state(spec, init_pose)
    if init_logodds is not None:
        state = state._replace(logodds=jnp.broadcast_to(
            jnp.asarray(init_logodds, jnp.float32), state.logodds.shape))
    state = jax.tree_util.tree_map(lambda a: a.astype(dtype), state)
    controls = jnp.asarray(controls, dtype)
    _, infos, _ = F.run(key, state, controls, scans, params, spec)
    total = jnp.sum(infos.log_marginal)
    if poisson_clutter:
        total = total - params.clutter_rate * controls.shape[0]
    return total


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    unknown = [n for n in names if n not in FITTABLE]
    if unknown:
        raise ValueError(f"cannot fit {unknown}; fittable parameters: {sorted(FITTABLE)}")
    if len(set(names)) != len(names):
        raise ValueError(f"parameter names repeated in {list(names)}")
    if not names:
        raise ValueError("nothing to fit: give at least one parameter name")
    return names


def to_unconstrained(params: Params, names: Sequence[str]) -> dict:
    """The fitted fields of ``params`` on the optimiser's unconstrained scale.

    Args:
        params: a valid :class:`Params`.
        names: fields to fit, from :data:`FITTABLE`.

    Returns:
        ``{name: array}``, logit for ``p_d``, log for the others (motion-noise coefficients
        lifted to at least 1e-6 first).
    """
    out = {}
    for n in _check_names(names):
        v = jnp.asarray(getattr(params, n))
        if FITTABLE[n] == "logit":
            out[n] = jnp.log(v) - jnp.log1p(-v)
        else:
            if n == "motion_noise":
                v = jnp.maximum(v, _MOTION_FLOOR)
            out[n] = jnp.log(v)
    return out


def from_unconstrained(theta: dict, base: Params) -> Params:
    """``base`` with the fields in ``theta`` mapped back (sigmoid / exp). Differentiable."""
    updates = {}
    for n, u in theta.items():
        updates[n] = jax.nn.sigmoid(u) if FITTABLE[n] == "logit" else jnp.exp(u)
    return base._replace(**updates)


def make_loss(controls, scans: Scan, spec: FilterSpec, base: Params, init_pose=None,
              poisson_clutter: bool = False, init_logodds=None) -> Callable:
    """``loss(theta, key) = -log_marginal_likelihood / T`` on the unconstrained scale (jitted).

    Args:
        controls, scans, spec, init_pose, poisson_clutter, init_logodds: as
            :func:`log_marginal_likelihood`.
        base: the parameters not being fitted.

    Returns:
        A jitted ``value_and_grad`` function ``(theta, key) -> (loss, grads)``.
    """
    t = int(np.shape(controls)[0])

    def loss(theta, key):
        params = from_unconstrained(theta, base)
        return -log_marginal_likelihood(key, params, controls, scans, spec, init_pose,
                                        poisson_clutter, init_logodds) / t

    return jax.jit(jax.value_and_grad(loss))


class CalibrationResult(NamedTuple):
    """What :func:`calibrate` returns.

    Attributes:
        params: the fitted parameters (after the last update).
        losses: ``(iterations,)`` loss ``-log p / T`` at each iteration (before its update).
        history: ``{name: (iterations, ...)}`` constrained value of each fitted field at
            each iteration (before its update).
    """

    params: Params
    losses: np.ndarray
    history: dict


def calibrate(key, controls, scans: Scan, spec: FilterSpec, init: Params,
              names: Sequence[str], iterations: int = 100, lr: float = 0.05,
              init_pose=None, poisson_clutter: bool = False, init_logodds=None,
              callback: Callable[[int, float, Params], None] | None = None) -> CalibrationResult:
    """Fit ``names`` by maximising the filter's log marginal likelihood with Adam.

    The same ``key`` is used at every iteration (common random numbers), so the objective is
    one deterministic function of the parameters and the loss curve is not masked by the
    particle filter's Monte Carlo noise.

    Args:
        key: PRNG key (used at every iteration).
        controls: ``(T, 2)``; scans: ``(T, M)`` (as :func:`log_marginal_likelihood`).
        spec: filter spec.
        init: starting parameters (the unfitted fields stay as given).
        names: fields to fit (:data:`FITTABLE`).
        iterations: Adam steps.
        lr: initial Adam learning rate on the unconstrained scale (0.05 = about 5 % per
            step), decayed by a cosine schedule to ``lr / 20`` at the last iteration.
        init_pose: ``(3,)`` initial particle pose.
        poisson_clutter, init_logodds: see :func:`log_marginal_likelihood`.
        callback: ``callback(i, loss, params)`` after each iteration (a progress bar).

    Returns:
        :class:`CalibrationResult`.

    Raises:
        FloatingPointError: if the loss or a gradient becomes NaN or infinite.
    """

    def objective(k, params):
        return log_marginal_likelihood(k, params, controls, scans, spec, init_pose,
                                       poisson_clutter, init_logodds)

    return fit(key, objective, int(np.shape(controls)[0]), init, names, iterations, lr,
               callback)


def fit(key, objective: Callable, n_steps: int, init: Params, names: Sequence[str],
        iterations: int = 100, lr: float = 0.05,
        callback: Callable[[int, float, Params], None] | None = None) -> CalibrationResult:
    """Maximise ``objective(key, params)`` (a log-likelihood of ``n_steps`` scans) with Adam.

    What :func:`calibrate` does for the filter's replay, for any differentiable objective
    (e.g. :func:`jaxslam.laplace_replay.log_marginal_likelihood`). The loss is
    ``-objective / n_steps``; the same ``key`` at every iteration (common random numbers).

    Args:
        key: PRNG key.
        objective: ``(key, Params) -> scalar``, jittable, differentiable in the params.
        n_steps: the number of scans it sums over (the loss's scale).
        init, names, iterations, lr, callback: as :func:`calibrate`.

    Returns:
        :class:`CalibrationResult`.

    Raises:
        FloatingPointError: if the loss or a gradient becomes NaN or infinite.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be a positive number, got {lr}")
    names = _check_names(names)

    def loss(theta, k):
        return -objective(k, from_unconstrained(theta, init)) / n_steps

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    theta = to_unconstrained(init, names)
    # Cosine decay to lr / 20: Adam at a constant rate keeps oscillating by about lr around
    # the optimum; the decay lets the last iterations settle.
    opt = optax.adam(optax.cosine_decay_schedule(lr, iterations, alpha=0.05))
    opt_state = opt.init(theta)

    @jax.jit
    def update(theta, opt_state, grads):
        upd, opt_state = opt.update(grads, opt_state, theta)
        return optax.apply_updates(theta, upd), opt_state

    losses = []
    history = {n: [] for n in names}
    for i in range(iterations):
        loss, grads = value_and_grad(theta, key)
        loss = float(loss)
        finite = math.isfinite(loss) and all(
            bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
        if not finite:
            raise FloatingPointError(f"calibration iteration {i}: loss {loss} or its gradient "
                                     f"is not finite")
        current = from_unconstrained(theta, init)
        losses.append(loss)
        for n in names:
            history[n].append(np.asarray(getattr(current, n), dtype=np.float64))
        theta, opt_state = update(theta, opt_state, grads)
        if callback is not None:
            callback(i, loss, current)
    fitted = from_unconstrained(theta, init)
    return CalibrationResult(params=fitted, losses=np.asarray(losses),
                             history={n: np.stack(v) for n, v in history.items()})
