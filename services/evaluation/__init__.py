"""Greedy evaluation of a Q-network on simulators: from a live run (``RunEvaluator``, both
runners) or from a checkpoint file (``gspl eval``)."""
