"""The experiment orchestrator, in the rooms one experiment walks: config → planning → running → results → report,
with the store beside them, the command line on top and `secrets`/`stats` at the bottom (docs/ARCHITECTURE.md)."""
