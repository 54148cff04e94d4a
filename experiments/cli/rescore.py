"""``jaxslam rescore``: re-score saved decisions at several alphas under both reward variants.

Reads mission folders run with ``--save-decisions N`` (a batch folder stands for its runs),
writes ``rescore.json`` (every row and the summary), ``rescore.csv`` (the summary) and
``rescore.png`` into ``--out``, and prints the summary.
"""

from __future__ import annotations

from pathlib import Path

from experiments.errors import UserError
from experiments.mission.config import REWARD_VARIANTS
from experiments.mission.outputs import write_json_atomic
from experiments.study.rescore import load_decisions, rescore, summarise


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--alphas: expected comma-separated numbers, got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "rescore", help="re-score saved decisions at other alphas and reward variants",
        description="Evaluate the reward of saved decisions again at each alpha and reward "
                    "variant (same hypothetical scans) and report how often the choice "
                    "changes and how often a re-visit wins.")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR",
                   help="mission folders with decisions/ (a batch folder: its run_* folders)")
    p.add_argument("--alphas", default="0.25,0.5,1,2,5", help="comma-separated (default "
                   "0.25,0.5,1,2,5)")
    p.add_argument("--variants", default=",".join(REWARD_VARIANTS),
                   help=f"comma-separated reward variants (default {','.join(REWARD_VARIANTS)})")
    p.add_argument("--out", default="runs/rescore", help="output folder (default runs/rescore)")
    p.set_defaults(func=run)


def _expand(paths) -> list[Path]:
    out = []
    for p in map(Path, paths):
        if (p / "decisions").is_dir():
            out.append(p)
        elif p.is_dir() and any(p.glob("*/decisions")):
            out.extend(sorted(q.parent for q in p.glob("*/decisions")))
        else:
            raise UserError(f"{p}: no saved decisions (run the mission with --save-decisions N)")
    return out


def run(args) -> int:
    alphas = _floats(args.alphas)
    variants = [v for v in args.variants.split(",") if v]
    decisions = load_decisions(_expand(args.runs))
    rows = rescore(decisions, alphas, variants)
    summary = summarise(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "rescore.json", dict(summary=summary, rows=rows))
    from experiments.batch.montecarlo import write_rows_csv
    from experiments.figures.study import plot_rescore

    keys = ("variant", "alpha", "decisions", "changed", "revisit_wins", "ties", "reference")
    write_rows_csv(out / "rescore.csv", summary, keys)
    plot_rescore(out / "rescore.png", summary)
    print(f"{len(decisions)} decisions; choice changed against {summary[0]['reference']}:")
    print(f"{'variant':8s} {'alpha':>6s} {'changed':>8s} {'revisit':>8s} {'ties':>6s}")
    for s in summary:
        print(f"{s['variant']:8s} {s['alpha']:6g} {100 * s['changed']:7.1f}% "
              f"{100 * s['revisit_wins']:7.1f}% {100 * s['ties']:5.1f}%")
    print(f"wrote {out / 'rescore.json'}, rescore.csv and rescore.png")
    return 0
