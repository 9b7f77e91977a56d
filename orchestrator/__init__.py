"""The experiment orchestrator: configuration, planning, scheduling, executors, store, ranking, reports, CLI."""
