"""Replay: episode store, sampling, relabelling, rate limiting."""
