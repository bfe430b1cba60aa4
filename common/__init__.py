"""Shared library code: goal graph, configuration, wire format, model, metrics."""
