"""Single-process runner: the whole method in one process (trainer, evaluation driver)."""
