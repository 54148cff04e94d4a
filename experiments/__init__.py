"""experiments: worlds, missions, Monte Carlo runs, sweeps and the command line."""
