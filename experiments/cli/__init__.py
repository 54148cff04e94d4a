"""The ``jaxslam`` command line (also ``python -m experiments``).

Each sub-command lives in its own module ``experiments/cli/<name>.py`` exposing
``register(subparsers)``, which adds its parser and sets ``func`` to a callable taking the
parsed arguments. Any :class:`~experiments.errors.UserError` (and ``ValueError`` raised while
reading user input) becomes a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from experiments.errors import UserError

COMMANDS = ["scenarios", "simulate", "map", "evaluate", "explore", "mc", "sweep", "compare",
            "calibrate", "rescore"]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit 2), not the usage."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxslam",
        description="Autonomous exploration and mapping with RFS occupancy-grid SLAM (JAX).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"experiments.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad option (2, its one line already printed)
        return int(exc.code or 0)
    from jaxslam.runtime import retain_freed_memory

    retain_freed_memory()  # large XLA temporaries reused, not page-faulted in every step
    try:
        result = args.func(args)
    except UserError as exc:
        print(f"jaxslam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxslam {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
