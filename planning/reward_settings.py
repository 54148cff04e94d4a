"""The reward's static settings (:class:`RewardSettings`), which steps of a candidate path it
evaluates (:func:`eval_schedule`) and the visibility resolution it casts at
(:func:`reward_spec`, :func:`footprint_bins`).

Which steps are evaluated (``eval_every``, ``max_eval_steps``): a path of ``n`` real controls is
evaluated at steps ``n-1, n-1-s, n-1-2s, ...`` (0-based, counted back from the last real step,
which is always evaluated) while they are ``>= 0``, with stride
``s = max(eval_every, ceil(n / max_eval_steps))``, so at most ``E = max_eval_steps`` steps.
With ``step_weights="stride"`` (default) each evaluated step stands for the ``s`` steps before
it (the earliest for the rest), so the path reward estimates the sum over *all* its steps and
paths evaluated with different strides stay comparable; ``"one"`` sums the evaluated steps;
``"mean"`` averages them (the information per step, so a short path is not out-scored by a
long one merely for having more steps to evaluate).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from jaxslam.spec import FilterSpec

__all__ = ["PREDICTIONS", "STEP_WEIGHTS", "RewardSettings", "eval_schedule", "footprint_bins",
           "reward_spec"]


STEP_WEIGHTS = ("stride", "one", "mean")
"""How a path's evaluated steps make its reward (:class:`RewardSettings` ``step_weights``)."""

PREDICTIONS = ("open_loop", "one_step")
"""How the particles are predicted to an evaluated step (:class:`RewardSettings` ``prediction``)."""


@dataclasses.dataclass(frozen=True)
class RewardSettings:
    """Static settings of the reward (shapes and structural options).

    Attributes:
        n_draws: J, hypothetical scans per evaluated step.
        max_eval_steps: E, the most evaluated steps of one path.
        eval_every: the smallest stride between evaluated steps (1 = every step).
        step_weights: ``"stride"`` (each evaluated step counts for the steps it stands for,
            default), ``"one"`` (each evaluated step once) or ``"mean"`` (their average).
        tie_tolerance: the Renyi planner (:func:`planning.planners.make_planner`) counts
            candidates within this fraction of the best reward (of at least 1) as tied and
            takes the shortest exploration path among them.
        tie_se: the Renyi planner also counts as tied the candidates whose reward is below
            the best's by at most this many standard errors of the Monte Carlo estimate of
            the difference (over the ``J`` draws, paired when the draws are common to the
            candidates; :func:`planning.planners.tied_slots`); 0 (default) turns the test off.
        estimator: ``"mean"`` (default, the plain mean over draws) or ``"eq6"`` (the note's
            printed eq. 6 with ``gamma_1`` normalised over the draws).
        likelihood: ``"eq7"`` (default, as printed) or ``"joint"`` (pose-and-map divergence).
        prediction: how each particle reaches an evaluated step ``k`` of the path:
            ``"open_loop"`` (default, the note's single-step rewards read literally) draws the
            motion noise of every control from the decision up to ``k``, so the particles
            spread as dead reckoning would, with no scan in between; ``"one_step"`` moves each
            particle noise-free through the controls before ``k`` and draws the noise of
            control ``k`` only: the spread the filter will hold at step ``k``, when every
            step before it will have had its scan (the particles' present spread, carried
            along the path, plus one step of motion noise). See :mod:`planning.reward`.
        joint_base: the joint form's scan-independent part (the visible cells without a
            return, summed over the window within ``R_max``): ``"particle"`` (default) for each
            particle at its own pose in its own map, as the model has it; ``"shared"`` that of
            the highest-weight particle for all of them (one window per step instead of S:
            faster, and exact when the particles agree; it drops the part of the pose
            information that the cells *without* returns carry).
        vis_bins: bearing bins of the reward's depth buffers (the filter uses 1024).
        vis_ray_step: sample spacing of the reward's visibility rays, in cells.
        scan_ray_step: sample spacing of the hypothetical scans' beams, in cells.
        common_random_numbers: the same draws for every candidate (default True).
        candidate_batch: candidates evaluated together inside the ``lax.map`` over candidates
            (more is faster until memory runs out).
    """

    n_draws: int = 10
    max_eval_steps: int = 10
    eval_every: int = 1
    step_weights: str = "stride"  # one of STEP_WEIGHTS
    tie_tolerance: float = 1e-4
    tie_se: float = 0.0
    estimator: str = "mean"
    likelihood: str = "eq7"
    prediction: str = "open_loop"  # one of PREDICTIONS
    joint_base: str = "particle"
    vis_bins: int = 256
    vis_ray_step: float = 1.0
    scan_ray_step: float = 1.0
    common_random_numbers: bool = True
    candidate_batch: int = 1

    def __post_init__(self):
        def bad(name, what):
            raise ValueError(f"RewardSettings.{name} must be {what}, got {getattr(self, name)!r}")

        for name in ("n_draws", "max_eval_steps", "eval_every", "vis_bins", "candidate_batch"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                bad(name, "an integer >= 1")
        if self.step_weights not in STEP_WEIGHTS:
            bad("step_weights", f"one of {', '.join(STEP_WEIGHTS)}")
        if not (math.isfinite(self.tie_tolerance) and 0.0 <= self.tie_tolerance < 1.0):
            bad("tie_tolerance", "in [0, 1)")
        if not (isinstance(self.tie_se, (int, float)) and math.isfinite(self.tie_se)
                and self.tie_se >= 0.0):
            bad("tie_se", "a finite number >= 0")
        if self.tie_se > 0.0 and self.n_draws < 2:
            raise ValueError(f"RewardSettings.tie_se = {self.tie_se} needs n_draws >= 2 (a "
                             f"standard error from the draws), got n_draws = {self.n_draws}")
        if self.estimator not in ("mean", "eq6"):
            bad("estimator", "'mean' or 'eq6'")
        if self.likelihood not in ("eq7", "joint"):
            bad("likelihood", "'eq7' or 'joint'")
        if self.prediction not in PREDICTIONS:
            bad("prediction", f"one of {', '.join(PREDICTIONS)}")
        if self.joint_base not in ("particle", "shared"):
            bad("joint_base", "'particle' or 'shared'")
        for name in ("vis_ray_step", "scan_ray_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "a finite number > 0")


def eval_schedule(mask, settings: RewardSettings):
    """The evaluated steps of every candidate and their weights (module docstring).

    Args:
        mask: ``(K, L)`` bool, real controls first.
        settings: ``max_eval_steps``, ``eval_every``, ``step_weights``.

    Returns:
        ``(steps (K, E) int32, weights (K, E) float32)``; unused slots have step 0, weight 0.
    """
    e_max = settings.max_eval_steps
    n = jnp.sum(mask.astype(jnp.int32), axis=-1)  # (K,)
    stride = jnp.maximum(settings.eval_every, (n + e_max - 1) // e_max)
    e = jnp.arange(e_max, dtype=jnp.int32)
    steps = n[:, None] - 1 - stride[:, None] * e[None, :]
    valid = steps >= 0
    if settings.step_weights == "one":
        weights = valid.astype(jnp.float32)
    elif settings.step_weights == "mean":
        n_eval = jnp.sum(valid.astype(jnp.float32), axis=-1, keepdims=True)
        weights = valid.astype(jnp.float32) / jnp.maximum(n_eval, 1.0)
    else:
        n_eval = jnp.sum(valid.astype(jnp.int32), axis=-1)
        last = n - stride * (n_eval - 1)  # steps the earliest evaluated one stands for
        w = jnp.where(e[None, :] == (n_eval - 1)[:, None], last[:, None], stride[:, None])
        weights = jnp.where(valid, w, 0).astype(jnp.float32)
    return jnp.where(valid, steps, 0).astype(jnp.int32), weights


def footprint_bins(spec: FilterSpec, settings: RewardSettings) -> int:
    """The filter's depth-buffer widening (``FilterSpec.beam_footprint_bins``, in bins of the
    filter's ``n_vis_bins``) at the reward's ``vis_bins``: one beam spacing when unset, else
    the same angle rescaled."""
    bins = getattr(spec, "beam_footprint_bins", None)
    if bins is None:
        vspec = reward_spec(spec, settings)
        if hasattr(vspec, "footprint_bins"):
            return int(vspec.footprint_bins)
        spacing = vspec.sensor.fov / vspec.sensor.n_beams
        return int(math.ceil(spacing / (2.0 * math.pi / settings.vis_bins) - 1e-9))
    return int(round(bins * settings.vis_bins / spec.sensor.n_vis_bins))


def reward_spec(spec: FilterSpec, settings: RewardSettings) -> FilterSpec:
    """The filter spec with the reward's own visibility resolution."""
    sensor = dataclasses.replace(spec.sensor, n_vis_bins=settings.vis_bins,
                                 ray_step=settings.vis_ray_step)
    return dataclasses.replace(spec, sensor=sensor)
