"""Inspection of a run's factor-graph snapshot: summary, DOT graph, plots, residual images."""
