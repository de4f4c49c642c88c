"""Yardsticks for generated data: a prior's physical error against the true simulator."""
