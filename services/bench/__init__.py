"""Every `gspl bench` command's measurement: wire codec, simulator, learner update, threads,
classifier and the cluster; each prints one JSON document."""
