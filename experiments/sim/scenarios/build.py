"""Regenerate the built-in scenario files: ``python -m experiments.sim.scenarios.build [DIR]``."""

import sys

from experiments.sim.scenarios import build_all

if __name__ == "__main__":
    for path in build_all(sys.argv[1] if len(sys.argv) > 1 else None):
        print(path)
