"""Runs of the pipeline: presets, stages, run records, grids on Ray, reports and their statistics."""
