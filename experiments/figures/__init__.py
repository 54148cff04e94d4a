"""Figures (matplotlib, Agg): maps, decisions, batches and sweeps."""
