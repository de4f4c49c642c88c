"""Offline-RL learners on one shared core: IQL and the paper's baselines (TD3-BC, DARA, BOSA, MOBODY), and SB3 zip I/O."""
