"""`gspl report`: learning curves, per-goal tables and goal pictures from run folders."""
