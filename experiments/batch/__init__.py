"""Batches of missions: Monte Carlo runs and sweeps, resumable, summarised, on a Dask cluster.

``engine`` runs a function over named tasks on a local or remote Dask cluster; ``montecarlo``
runs missions on it (``run_batch``) and summarises them; ``sweep`` is the alpha x planner
grid; ``clusters`` turns the command line's cluster options into a scheduler.
"""
