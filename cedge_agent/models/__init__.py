"""The learned pieces: networks, segments and their normalizer, the diffusion prior, the energies, the reward model."""
