"""Single-process runner: `gspl train` drives the agent, replay core and actor 0 in turn."""
