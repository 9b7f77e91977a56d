"""Running: the scheduler that claims and records nodes, the executors that run them, and the job a node runs."""
