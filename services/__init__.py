"""gspl services: actor, learner, replay, planner, and the command line."""
