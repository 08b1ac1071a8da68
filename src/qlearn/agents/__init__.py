"""Agents: one algorithm = frozen config + pure init / act / update."""
