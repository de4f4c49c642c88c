"""Devices named one way everywhere, and random states carried across device kinds.

``torch.device("cuda") != torch.device("cuda:0")``, so every device a user names is made
canonical at the edge (:func:`canonical_device`) before anything compares devices. CPU and CUDA
generators keep states of different kinds: a checkpoint resumed on another kind of device continues with a fresh, seeded stream
(:func:`restore_generator`), with a warning, instead of crashing.
"""

from __future__ import annotations

import warnings

import torch

STATE_BYTES = {"cpu": 5056, "cuda": 16}  # a generator's saved state: mt19937 on CPUs, Philox (seed, offset) on GPUs


def canonical_device(device: str | torch.device) -> torch.device:
    """``cuda`` -> ``cuda:<current device>`` (``cuda:0`` unless set); every other device as torch names it."""
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        return torch.device("cuda", torch.cuda.current_device() if torch.cuda.is_available() else 0)
    return dev


def restore_generator(gen: torch.Generator, state: torch.Tensor, reseed: int, where: str) -> bool:
    """Load a saved random state into ``gen``; True if it fits. A state saved on another kind of
    device does not: ``gen`` is seeded with ``reseed`` instead, with a warning naming ``where``."""
    state = torch.as_tensor(state).detach().cpu().to(torch.uint8)
    if state.numel() == gen.get_state().numel():
        gen.set_state(state)
        return True
    if state.numel() not in STATE_BYTES.values():
        raise ValueError(f"{where}: its random state has {state.numel()} bytes, which no generator writes; the file "
                         "is damaged: delete it to start this training over")
    gen.manual_seed(int(reseed))
    warnings.warn(f"{where}: its random state was saved on another kind of device than {gen.device.type}; "
                  f"resuming with a fresh stream seeded {int(reseed)} (the weights and optimizer resume exactly, "
                  "the batches drawn from here on differ from an uninterrupted run)", RuntimeWarning, stacklevel=2)
    return False
