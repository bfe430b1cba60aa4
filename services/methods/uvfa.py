"""UVFA: the same network conditioned on the end goal for the whole episode, trained
without relabelling (the ``Method`` defaults)."""

from __future__ import annotations

from services.methods.base import Method


class Uvfa(Method):
    """Universal value function approximator on the end goal."""

    name = "uvfa"
