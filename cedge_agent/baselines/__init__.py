"""The paper's baselines beside IQL (`cedge_agent.iql`) and Diffuser (`--method diffuser`), each
on the shared offline-RL core (`cedge_agent.offline_rl`):

- `td3bc`: TD3-BC (Fujimoto & Gu, 2021), exported as an SB3 TD3 zip;
- `dara`: DARA (Liu et al., 2022), classifier reward augmentation of the source data, then IQL.
"""
