"""Results: what the store holds read as results (stored), the ranking rule (ranking), the current plan's results
(current), the budget strategies (budget) and what a run would cost (dryrun)."""
