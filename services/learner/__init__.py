"""Learner: double DQN updates, target sync, checkpoints."""
