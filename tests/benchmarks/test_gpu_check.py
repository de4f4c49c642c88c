"""benchmarks/gpu_check.py on the CPU: every method's smoke pipeline passes and the speed table prints."""

import os
import sys

import pytest
from helpers import REPO

sys.path.insert(0, os.path.join(REPO, "benchmarks"))

import gpu_check  # noqa: E402


@pytest.mark.slow
def test_the_quick_cpu_check_passes_and_prints_one_table(capsys):
    assert gpu_check.main(["--device", "cpu", "--quick"]) == 0
    out = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("| ")]
    assert table[0] == "| check | result | figure |"
    assert sum("smoke pipeline" in line and "| ok |" in line for line in table) == len(gpu_check.METHODS)
    assert any("env-decisions/s" in line for line in table) and any("updates/s" in line for line in table)


def test_a_missing_gpu_is_named_with_the_cpu_command(capsys):
    if gpu_check.torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert gpu_check.main(["--device", "cuda"]) == 2
    assert "--device cpu --quick" in capsys.readouterr().err
