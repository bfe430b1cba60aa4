"""Replay: episode store, sampling and goal labels, rate limiting, segments, run totals."""
