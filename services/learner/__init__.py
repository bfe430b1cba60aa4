"""Learner: the agent both runners build (``agent``), double DQN updates, target sync,
checkpoints, the precision choice, the run record and the learner service."""
