"""Re-score saved decisions at other Renyi orders and reward variants: does alpha matter?

A mission run with ``--save-decisions N`` keeps, for each of its first ``N`` decisions, the
filter state (poses, log weights, per-particle log-odds), the padded candidate controls, the
candidates' kinds and path lengths and the planner key (``decisions/decision_<n>.npz``).
:func:`rescore` evaluates the reward of every saved decision again for each ``(variant, alpha)``
with the same key (so the same hypothetical scans), applies the Renyi planner's rule
(:func:`planning.planners.renyi_choice`) and reports, per ``(variant, alpha)``: how often the
choice differs from the choice at the reference (the first variant at alpha 1, or the one
given), how often a re-visit wins, and how often the best rewards tie.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from experiments.errors import UserError
from experiments.mission.config import REWARD_VARIANTS, MissionConfig, resolve_world
from experiments.sim.world import filter_grid_spec
from jaxslam.filter import FilterState
from planning.planners import renyi_decide
from planning.reward import make_reward

__all__ = ["SavedDecision", "load_decisions", "rescore", "summarise"]


@dataclasses.dataclass(frozen=True, eq=False)
class SavedDecision:
    """One saved decision (arrays as :class:`experiments.mission.loop.Decision` saved them)."""

    run: str
    index: int
    config: MissionConfig
    state: FilterState
    controls: np.ndarray  # (K, L, 2)
    mask: np.ndarray      # (K, L)
    valid: np.ndarray     # (K,)
    kinds: list           # n
    path_lengths: np.ndarray  # (n,)
    key: np.ndarray       # raw key data
    chosen: int


def load_decisions(run_dirs: Sequence) -> list[SavedDecision]:
    """The saved decisions of mission folders (each with ``metrics.json`` and ``decisions/``).

    Raises:
        UserError: a folder without ``metrics.json`` or without saved decisions.
    """
    out = []
    for run in run_dirs:
        run = Path(run)
        try:
            metrics = json.loads((run / "metrics.json").read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{run}: no readable metrics.json ({exc})") from None
        files = sorted((run / "decisions").glob("decision_*.npz"))
        if not files:
            raise UserError(f"{run}: no saved decisions (run the mission with --save-decisions N)")
        config = MissionConfig.from_dict(metrics["config"])
        for f in files:
            with np.load(f) as z:
                state = FilterState(log_weights=jnp.asarray(z["log_weights"]),
                                    poses=jnp.asarray(z["poses"]),
                                    logodds=jnp.asarray(z["logodds"]))
                out.append(SavedDecision(
                    run=str(run), index=int(f.stem.split("_")[-1]), config=config, state=state,
                    controls=z["controls"], mask=z["mask"], valid=z["valid"],
                    kinds=[str(k) for k in z["kinds"]], path_lengths=z["path_lengths"],
                    key=z["key"], chosen=int(z["chosen"])))
    return out


def rescore(decisions: Sequence[SavedDecision], alphas: Sequence[float],
            variants: Sequence[str] = REWARD_VARIANTS, progress: bool = True) -> list[dict]:
    """Every decision's choice under each ``(variant, alpha)``.

    Returns:
        One row per decision and ``(variant, alpha)``: ``run``, ``decision``, ``variant``,
        ``alpha``, ``chosen``, ``chosen_kind``, ``tie``, ``n_tied``, ``rewards`` (valid slots).

    Raises:
        UserError: an unknown variant or a negative alpha.
    """
    for v in variants:
        if v not in REWARD_VARIANTS:
            raise UserError(f"--variants: unknown variant {v!r}; known: "
                            f"{', '.join(REWARD_VARIANTS)}")
    for a in alphas:
        if not (np.isfinite(a) and a >= 0):
            raise UserError(f"--alphas must be finite and >= 0, got {a}")
    rows = []
    engines: dict = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(decisions) * len(variants), desc="rescore", unit="decision",
                   disable=None)
    for d in decisions:
        cfg = d.config
        world, start, _ = resolve_world(cfg)
        spec = cfg.filter_spec(filter_grid_spec(world, start))
        for variant in variants:
            settings = dataclasses.replace(cfg.reward_settings(), likelihood=variant)
            if (spec, settings) not in engines:
                engines[(spec, settings)] = make_reward(spec, settings)
            fn = engines[(spec, settings)]
            for alpha in alphas:
                params = dataclasses.replace(cfg, alpha=float(alpha)).params()
                choice = renyi_decide(fn, settings, jnp.asarray(d.key), d.state, d.controls,
                                      d.mask, params, d.valid, d.kinds, d.path_lengths)
                rewards, tied = choice.scores, choice.tied
                n = len(d.kinds)
                rows.append(dict(run=d.run, decision=d.index, variant=variant,
                                 alpha=float(alpha), chosen=int(choice.index),
                                 chosen_kind=d.kinds[choice.index],
                                 tie=bool(tied.sum() > 1), n_tied=int(tied.sum()),
                                 rewards=[float(r) for r in rewards[:n]]))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return rows


def summarise(rows: list[dict], reference: tuple[str, float] | None = None) -> list[dict]:
    """Per ``(variant, alpha)``: decisions, how often the choice differs from the reference's
    (default: the first variant at alpha 1, else at the first alpha), re-visit wins, ties."""
    keys = list(dict.fromkeys((r["variant"], r["alpha"]) for r in rows))
    if reference is None:
        first = keys[0][0]
        alphas = [a for v, a in keys if v == first]
        reference = (first, 1.0 if 1.0 in alphas else alphas[0])
    ref = {(r["run"], r["decision"]): r["chosen"] for r in rows
           if (r["variant"], r["alpha"]) == tuple(reference)}
    out = []
    for v, a in keys:
        sel = [r for r in rows if (r["variant"], r["alpha"]) == (v, a)]
        n = len(sel)
        out.append(dict(
            variant=v, alpha=a, decisions=n,
            changed=sum(r["chosen"] != ref.get((r["run"], r["decision"]), r["chosen"])
                        for r in sel) / n,
            revisit_wins=sum(r["chosen_kind"] == "revisit" for r in sel) / n,
            ties=sum(r["tie"] for r in sel) / n,
            reference=f"{reference[0]} alpha {reference[1]:g}"))
    return out
