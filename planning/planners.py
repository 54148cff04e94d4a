"""Choosing among the candidates of a decision: the note's Renyi planner and four baselines.

Every planner sees the same :class:`planning.candidates.Candidates` (same paths, same padded
controls) and the same filter; only the choice differs. A planner is a callable

    planner(key, state, candidates, prob, params) -> Choice

returning the scores of all ``K`` slots, which slots it may pick (``eligible``) and the index
it picked (the first maximum of the score among the eligible slots,
:func:`planning.reward.select`).

* ``renyi`` (the note, default): the expected Renyi divergence reward of each path (eq. 5-7,
  :func:`planning.reward.make_reward`), over every candidate, exploration and re-visiting.
* ``nearest`` (Yamauchi 1997): the exploration candidate with the shortest path.
* ``explore_lite`` (the ROS package's frontier cost): minimise
  ``potential_scale * path_length - gain_scale * cluster_size * resolution``, i.e. the score is
  its negative, with explore_lite's defaults ``potential_scale = 3``, ``gain_scale = 1``
  (explore_lite takes the straight distance to the nearest frontier cell; we take the path
  length to the destination, which the candidates give and which is what the robot drives).
* ``shannon``: a map-only information gain. For each exploration path, the cells visible
  (within ``R_max``, occluded by cells above ``occupied_above``) from its destination and from
  up to ``view_points - 1`` points spaced along its path are found on the map estimate ``p``;
  observing a cell is taken to make it certain, so its expected entropy reduction is its
  binary entropy ``H_b(p_n)`` (bits), and the gain is the sum over the union of those cells.
  The utility is ``gain * exp(-distance_weight * path_length)`` (Gonzalez-Banos and Latombe
  2002), so a far frontier must promise proportionally more.
* ``random``: a uniformly random exploration candidate (drawn from ``key``).

The frontier baselines pick exploration candidates only (re-visiting actions have no frontier
to score); the Renyi planner may pick either kind.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import raycast
from jaxslam.filter import FilterState
from jaxslam.spec import FilterSpec, GridSpec, Params, SensorSpec
from planning.candidates import Candidates
from planning.reward import make_reward, select
from planning.reward_settings import RewardSettings

__all__ = [
    "PLANNERS",
    "BaselineSettings",
    "Choice",
    "gains_at_points",
    "make_planner",
    "renyi_choice",
    "renyi_decide",
    "shannon_gains",
    "view_points",
]

PLANNERS = ("renyi", "nearest", "explore_lite", "shannon", "random")
"""The planner names accepted by :func:`make_planner` (and ``--planner``)."""


@dataclasses.dataclass(frozen=True)
class BaselineSettings:
    """Numbers of the baseline planners.

    Attributes:
        potential_scale: explore_lite's weight of the distance (its default 3.0).
        gain_scale: explore_lite's weight of the frontier size in a.u. (its default 1.0).
        distance_weight: ``lambda`` of the Shannon utility ``gain * exp(-lambda * length)``,
            per a.u.
        view_points: points per path whose visible cells count for the Shannon gain (the
            destination and ``view_points - 1`` more, evenly spaced along the path).
        occupied_above: cells above this occupancy stop the Shannon gain's rays.
        vis_bins: bearing bins of the Shannon gain's depth buffers.
    """

    potential_scale: float = 3.0
    gain_scale: float = 1.0
    distance_weight: float = 0.5
    view_points: int = 4
    occupied_above: float = 0.7
    vis_bins: int = 512

    def __post_init__(self):
        for name in ("potential_scale", "gain_scale", "distance_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"BaselineSettings.{name} must be finite and >= 0, got {v!r}")
        if self.view_points < 1:
            raise ValueError(f"BaselineSettings.view_points must be >= 1, got {self.view_points}")
        if not 0.0 < self.occupied_above < 1.0:
            raise ValueError(f"BaselineSettings.occupied_above must be in (0, 1), "
                             f"got {self.occupied_above}")
        if self.vis_bins < 4:
            raise ValueError(f"BaselineSettings.vis_bins must be >= 4, got {self.vis_bins}")


class Choice(NamedTuple):
    """A planner's decision.

    Attributes:
        scores: the planner's score of every slot (higher is better; -inf where ineligible).
            shape=(K,), float64
        eligible: the slots it could pick.                           shape=(K,), bool
        index: the chosen slot.
        tied: the Renyi planner's tie set (:func:`tied_slots`); None for the others.
            shape=(K,), bool
    """

    scores: np.ndarray
    eligible: np.ndarray
    index: int
    tied: np.ndarray | None = None


def _explore_slots(c: Candidates) -> np.ndarray:
    """``(K,)`` bool: the valid slots holding exploration candidates."""
    k = c.valid.shape[0]
    out = np.zeros(k, dtype=bool)
    for slot, kind in enumerate(c.kinds):
        out[slot] = kind == "explore"
    return out & c.valid


def _per_slot(c: Candidates, values) -> np.ndarray:
    """Pad per-candidate values ``(n,)`` to ``(K,)`` (zeros in padding)."""
    out = np.zeros(c.valid.shape[0], dtype=np.float64)
    out[: c.n] = np.asarray(values, dtype=np.float64)[: c.n]
    return out


def _choose(scores, eligible) -> Choice:
    s = np.where(eligible, np.asarray(scores, dtype=np.float64), -np.inf)
    return Choice(scores=s, eligible=np.asarray(eligible, bool), index=select(s, eligible))


def tied_slots(scores, valid, tolerance: float, draws=None, tie_se: float = 0.0,
               paired: bool = True) -> np.ndarray:
    """The Renyi planner's tie set: the valid slots whose score is within ``tolerance`` of the
    best (relative to the best's magnitude, at least 1) or, with ``draws`` and ``tie_se > 0``,
    below it by at most ``tie_se`` standard errors of the Monte Carlo difference.

    The rewards are means over ``J`` draws (``draws[k, j]``, :class:`planning.reward.Reward`
    ``evaluate_draws``). With common random numbers (``paired``) draw ``j`` shares its random
    inputs across the candidates, so the standard error of ``best - k`` is that of the mean of
    the paired differences ``draws[best, j] - draws[k, j]``; otherwise it is
    ``sqrt(var_best / J + var_k / J)``. A candidate tied this way is one the estimator cannot
    tell from the best: preferring the best would act on sampling noise.

    Args:
        scores: ``(K,)``; valid: ``(K,)`` bool; tolerance: ``RewardSettings.tie_tolerance``;
        draws: ``(K, J)`` or None; tie_se: ``RewardSettings.tie_se``;
        paired: ``RewardSettings.common_random_numbers``.

    Returns:
        ``(K,)`` bool.
    """
    scores = np.asarray(scores, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    masked = np.where(valid, scores, -np.inf)
    b = int(np.argmax(masked))
    best = masked[b]
    tied = valid & (scores >= best - tolerance * max(abs(best), 1.0))
    if draws is not None and tie_se > 0.0:
        x = np.asarray(draws, dtype=np.float64)
        j = x.shape[1]
        if j < 2:
            raise ValueError(f"the tie test needs at least 2 draws, got {j}")
        if paired:
            se = np.std(x[b][None, :] - x, axis=1, ddof=1) / np.sqrt(j)
        else:
            var = np.var(x, axis=1, ddof=1)
            se = np.sqrt((var[b] + var) / j)
        tied |= valid & (best - scores <= tie_se * se)
    return tied


def renyi_choice(rewards, valid, kinds, path_lengths, tolerance: float, draws=None,
                 tie_se: float = 0.0, paired: bool = True) -> Choice:
    """The Renyi planner's rule: the best reward; ties (:func:`tied_slots`: within
    ``tolerance``, or within ``tie_se`` Monte Carlo standard errors given the per-draw
    ``draws``) go to the shortest exploration path (a re-visit only if no exploration path
    ties), not to whichever slot comes first.

    Args:
        rewards: ``(K,)`` the reward of each slot.
        valid: ``(K,)`` bool, the real candidates.
        kinds: ``'explore'``/``'revisit'`` of the first ``n`` slots.
        path_lengths: ``(n,)`` a.u.
        tolerance: ``RewardSettings.tie_tolerance``.
        draws: ``(K, J)`` per-draw path rewards, or None.
        tie_se, paired: ``RewardSettings.tie_se`` and ``common_random_numbers``.
    """
    valid = np.asarray(valid, dtype=bool)
    choice = _choose(rewards, valid)
    tied = tied_slots(choice.scores, valid, tolerance, draws, tie_se, paired)
    if tied.sum() > 1:
        n = len(kinds)
        explore = np.zeros(valid.shape[0], dtype=bool)
        explore[:n] = [k == "explore" for k in kinds]
        explore &= tied
        pool = explore if explore.any() else tied
        lengths = np.zeros(valid.shape[0], dtype=np.float64)
        lengths[:n] = np.asarray(path_lengths, dtype=np.float64)[:n]
        choice = choice._replace(index=int(np.argmin(np.where(pool, lengths, np.inf))))
    return choice._replace(tied=tied)


def renyi_decide(reward_fn, settings: RewardSettings, key, state, controls, mask, params,
                 valid, kinds, path_lengths) -> Choice:
    """Score candidates with ``reward_fn`` and apply :func:`renyi_choice` under ``settings``
    (with ``tie_se > 0`` the per-draw rewards of ``reward_fn.evaluate_draws`` feed the tie
    test): the Renyi planner's decision, shared by the planner and by the decision study
    (:mod:`experiments.study.rescore`)."""
    if settings.tie_se > 0.0:
        rewards, draws = reward_fn.evaluate_draws(key, state, controls, mask, params)
        draws = np.asarray(draws, dtype=np.float64)
    else:
        rewards, draws = reward_fn(key, state, controls, mask, params), None
    return renyi_choice(np.asarray(rewards, dtype=np.float64), valid, kinds, path_lengths,
                        settings.tie_tolerance, draws, settings.tie_se,
                        settings.common_random_numbers)


def view_points(c: Candidates, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Points whose views count for the Shannon gain, per slot.

    Args:
        c: the candidates.
        n_points: P, points per path: the destination first, then ``P - 1`` points evenly
            spaced by arc length along the path (excluding its start).

    Returns:
        ``(points (K, P, 2) float32, mask (K, P) bool)``; padding slots are all masked.
    """
    k = c.valid.shape[0]
    pts = np.zeros((k, n_points, 2), dtype=np.float32)
    mask = np.zeros((k, n_points), dtype=bool)
    for slot in range(c.n):
        path = np.asarray(c.paths[slot], dtype=np.float64).reshape(-1, 2)
        pts[slot, 0] = c.destinations[slot]
        mask[slot, 0] = True
        if n_points > 1 and len(path) > 1:
            seg = np.hypot(*np.diff(path, axis=0).T)
            arc = np.concatenate([[0.0], np.cumsum(seg)])
            where = arc[-1] * np.arange(1, n_points) / n_points
            idx = np.searchsorted(arc, where)
            pts[slot, 1:] = path[np.clip(idx, 0, len(path) - 1)]
            mask[slot, 1:] = True
    return pts, mask


@functools.lru_cache(maxsize=8)
def _gain_fn(grid: GridSpec, sensor: SensorSpec):
    """Jitted ``(prob (H, W), opaque (H, W), points (K, P, 2), mask (K, P)) -> gains (K,)``."""

    def visible(point, opaque):
        depth = raycast.depth_buffer(point, opaque, grid, sensor)
        return raycast.cell_visibility(point, depth, grid, sensor)

    def gains(prob, opaque, points, mask):
        p = jnp.clip(prob, 1e-7, 1.0 - 1e-7)
        h = -(p * jnp.log2(p) + (1.0 - p) * jnp.log2(1.0 - p))  # (H, W) bits

        def one(pts, m):
            vis = jax.vmap(visible, in_axes=(0, None))(pts, opaque)  # (P, H, W)
            seen = jnp.any(vis & m[:, None, None], axis=0)
            return jnp.sum(jnp.where(seen, h, 0.0))

        return jax.lax.map(lambda a: one(*a), (points, mask))

    return jax.jit(gains)


def gains_at_points(prob, spec: GridSpec, points, mask, sensor: SensorSpec,
                    settings: BaselineSettings = BaselineSettings()) -> np.ndarray:
    """Entropy (bits) of the union of the cells visible from each row of points.

    Args:
        prob: ``(H, W)`` the map estimate (map frame).
        spec: its grid.
        points: ``(K, P, 2)`` view points (map frame).
        mask: ``(K, P)`` bool, the real points.
        sensor: provides ``r_max``.
        settings: ``occupied_above`` (opaque cells) and ``vis_bins``.

    Returns:
        ``(K,)`` float64: ``sum_n H_b(p_n)`` over the cells within ``r_max`` of, and visible
        from, at least one real point of the row.
    """
    p = np.asarray(prob, dtype=np.float32)
    if p.shape != spec.shape:
        raise ValueError(f"map estimate has shape {p.shape} but the grid says {spec.shape}")
    pts = np.asarray(points, dtype=np.float32)
    m = np.asarray(mask, dtype=bool)
    if pts.ndim != 3 or pts.shape[-1] != 2 or m.shape != pts.shape[:2]:
        raise ValueError(f"need points (K, P, 2) and mask (K, P), got {pts.shape}, {m.shape}")
    vis_sensor = dataclasses.replace(sensor, n_vis_bins=settings.vis_bins)
    fn = _gain_fn(spec, vis_sensor)
    return np.asarray(fn(jnp.asarray(p), jnp.asarray(p > settings.occupied_above),
                         jnp.asarray(pts), jnp.asarray(m)), dtype=np.float64)


def shannon_gains(prob, spec: GridSpec, c: Candidates, sensor: SensorSpec,
                  settings: BaselineSettings = BaselineSettings()) -> np.ndarray:
    """The Shannon baseline's gain of each candidate path (module docstring).

    Args:
        prob: ``(H, W)`` the map estimate (map frame).
        spec: its grid.
        c: the candidates.
        sensor: provides ``r_max``.
        settings: ``view_points``, ``occupied_above``, ``vis_bins``.

    Returns:
        ``(K,)`` float64 gains in bits, 0 in padding slots.
    """
    pts, mask = view_points(c, settings.view_points)
    g = gains_at_points(prob, spec, pts, mask, sensor, settings)
    g[~c.valid] = 0.0
    return g


def make_planner(name: str, spec: FilterSpec, reward_settings: RewardSettings | None = None,
                 baseline: BaselineSettings | None = None, reward_fn: Callable | None = None):
    """Build a planner by name (see the module docstring).

    Args:
        name: one of :data:`PLANNERS`.
        spec: the filter's spec (grid, sensor, S).
        reward_settings: for ``renyi`` (default ``RewardSettings()``).
        baseline: for the baselines (default ``BaselineSettings()``).
        reward_fn: for ``renyi``, an already built :class:`planning.reward.Reward` (from
            :func:`planning.reward.make_reward`) to reuse, so several missions share one
            compiled reward; any callable with its signature
            ``(key, state, controls, mask, params) -> (K,)`` will do. Built from ``spec`` and
            ``reward_settings`` when None.

    Returns:
        ``planner(key, state, candidates, prob, params) -> Choice``; ``key`` a PRNG key,
        ``state`` the :class:`jaxslam.filter.FilterState` (not consumed), ``candidates`` the
        decision's :class:`Candidates` (at least one valid; the frontier baselines need one
        exploration candidate), ``prob`` the ``(H, W)`` map estimate, ``params`` the
        :class:`jaxslam.spec.Params` (``alpha`` for ``renyi``).

    Raises:
        ValueError: an unknown name.
    """
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; known: {', '.join(PLANNERS)}")
    res = spec.grid.resolution
    reward_settings = RewardSettings() if reward_settings is None else reward_settings
    baseline = BaselineSettings() if baseline is None else baseline

    if name == "renyi":
        fn = reward_fn if reward_fn is not None else make_reward(spec, reward_settings)

        if reward_settings.tie_se > 0.0 and getattr(fn, "evaluate_draws", None) is None:
            raise ValueError("RewardSettings.tie_se > 0 needs a reward_fn with evaluate_draws "
                             "(planning.reward.make_reward builds one)")

        def renyi(key, state: FilterState, c: Candidates, prob, params: Params) -> Choice:
            return renyi_decide(fn, reward_settings, key, state, c.controls, c.mask, params,
                                c.valid, c.kinds, c.path_lengths)

        return renyi

    if name == "nearest":
        def nearest(key, state, c: Candidates, prob, params) -> Choice:
            return _choose(-_per_slot(c, c.path_lengths), _explore_slots(c))

        return nearest

    if name == "explore_lite":
        def explore_lite(key, state, c: Candidates, prob, params) -> Choice:
            cost = (baseline.potential_scale * _per_slot(c, c.path_lengths)
                    - baseline.gain_scale * _per_slot(c, c.cluster_sizes) * res)
            return _choose(-cost, _explore_slots(c))

        return explore_lite

    if name == "shannon":
        def shannon(key, state, c: Candidates, prob, params) -> Choice:
            gain = shannon_gains(prob, spec.grid, c, spec.sensor, baseline)
            utility = gain * np.exp(-baseline.distance_weight * _per_slot(c, c.path_lengths))
            return _choose(utility, _explore_slots(c))

        return shannon

    def random_frontier(key, state, c: Candidates, prob, params) -> Choice:
        u = np.asarray(jax.random.uniform(key, (c.valid.shape[0],)), dtype=np.float64)
        return _choose(u, _explore_slots(c))

    return random_frontier
