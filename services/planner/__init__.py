"""Planner: graph search over the goal graph (next subgoal, full plan)."""
