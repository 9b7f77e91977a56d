"""Planning: from a validated configuration to the run graph (nodes of work, their content keys, segments)."""
