"""``jaxslam evaluate``: score a trajectory by the relations metric or by RPE against a
reference (:mod:`experiments.evaluation`); the options and their handling are in
:mod:`experiments.evaluation.cli_evaluate`."""

from __future__ import annotations

from experiments.evaluation import cli_evaluate


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="score a trajectory: relations metric (Kuemmerle et al.) or RPE",
        description="Score an estimated trajectory against ground-truth relations (the "
                    "metric of Kuemmerle et al. 2009, as the Intel data set gives them) or "
                    "against a reference trajectory (relative pose error over pose pairs).")
    cli_evaluate.add_arguments(p)
    p.set_defaults(func=cli_evaluate.run)
