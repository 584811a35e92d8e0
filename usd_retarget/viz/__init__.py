"""Plots and preview pictures of a run."""
