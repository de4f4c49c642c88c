"""Fixtures shared by the test modules; plain builders of test data are in helpers.py."""

import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))  # helpers.py, for test modules in subfolders


@pytest.fixture(scope="module")
def single_thread():
    """One intra-op thread for the module (small ops contend with other work on few cores), restored after."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
