"""The demo: a procedural corpus standing in for the paper's datasets, so the whole flow runs on a laptop."""
