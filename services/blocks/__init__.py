"""The PyBullet block domain: geometry, scene, heightmaps, layouts, the simulated env, the
scripted oracle and the privileged abstraction rules (docs/reference.md)."""
