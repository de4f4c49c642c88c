"""CEDGE: cross-domain energy-guided diffusion generation for off-dynamics offline RL."""

__version__ = "0.1.0"

from cedge_agent.sampling.planner import CEDGEPlanner  # noqa: E402

__all__ = ["CEDGEPlanner", "__version__"]
