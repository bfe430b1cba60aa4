"""Actor: the PyBullet block domain, abstraction, policy and episode loop."""
