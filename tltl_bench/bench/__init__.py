"""Benchmarking: runs, evaluation, leaderboards and figures, computed from recorded results."""
