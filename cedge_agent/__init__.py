"""CEDGE: cross-domain energy-guided diffusion generation for off-dynamics offline RL."""

__version__ = "0.1.0"
