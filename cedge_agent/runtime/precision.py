"""Which float type a device multiplies in fast: bfloat16 where the hardware has it, float32 elsewhere.

The cpu preset's large bfloat16 batches pay off on CPUs with AMX or AVX-512 (oneDNN's bfloat16
kernels) and on GPUs. On a CPU with AVX2 only, bfloat16 matmuls are emulated and many times
slower than float32 (docs/performance.md). Presets therefore pick the dtype per device with
:func:`preset_dtype`, and the sampler (a speed knob only: bfloat16 and float32 first actions differ
by rounding) computes in float32 where bfloat16 is emulated.

``CEDGE_NATIVE_BF16=1`` or ``=0`` overrides the hardware check (for tests, or a CPU the check
misjudges).
"""

from __future__ import annotations

import functools
import os
import warnings

import torch

ENV_OVERRIDE = "CEDGE_NATIVE_BF16"


@functools.cache
def _cpu_native_bfloat16() -> bool:
    try:  # oneDNN's own check: AVX-512 (BW/VL/DQ) or newer, which includes AVX512-BF16 and AMX
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def native_bfloat16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively (not emulated in float32 arithmetic)."""
    env = os.environ.get(ENV_OVERRIDE, "").strip()
    if env in ("0", "1"):
        return env == "1"
    if env:
        raise ValueError(f"{ENV_OVERRIDE}={env!r}: expected 1 (bfloat16 is native), 0 (it is not) or unset")
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if dev.type == "cpu":
        return _cpu_native_bfloat16()
    return False


def preset_dtype(device: str | torch.device = "cpu") -> str:
    """The dtype a preset asks for where it wants bfloat16's speed: 'bfloat16' if native, else 'float32'."""
    return "bfloat16" if native_bfloat16(device) else "float32"


@functools.cache
def _warn_once(what: str, device: str) -> None:
    warnings.warn(f"{what}: bfloat16 is emulated on this {device} (no AVX-512/AMX), about 10x slower than float32; "
                  f"computing in float32 instead (set {ENV_OVERRIDE}=1 to force bfloat16)", RuntimeWarning, stacklevel=3)


def sampling_dtype(requested: str, device: str | torch.device, what: str = "sampling") -> str:
    """The dtype sampling runs in: the requested one, except bfloat16 on hardware that emulates it."""
    if requested == "bfloat16" and not native_bfloat16(device):
        _warn_once(what, torch.device(device).type)
        return "float32"
    return requested


def warn_if_emulated(requested: str, device: str | torch.device, what: str) -> None:
    """Warn (once per ``what``) when training was asked to run in bfloat16 on hardware that emulates it."""
    if requested == "bfloat16" and not native_bfloat16(device):
        warnings.warn(f"{what}: dtype bfloat16 was asked for, but this {torch.device(device).type} emulates it "
                      f"(no AVX-512/AMX): expect it to run about 10x slower than float32; set the dtype to float32",
                      RuntimeWarning, stacklevel=3)
