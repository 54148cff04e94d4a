"""Batches of missions: Monte Carlo runs and sweeps, resumable, summarised."""
