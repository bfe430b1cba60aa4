"""Central inference (``cluster.inference = "central"``): the actors' network, served from
the learner's process on its device."""
