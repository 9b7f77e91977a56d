"""Results: which stored results the current plan owns, the ranking rule over them, and the budget strategies."""
