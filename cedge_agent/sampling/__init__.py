"""Guided reverse diffusion (the paper's Algorithm 3), the CEDGEPlanner behind predict(), process shards, synthetic data."""
