"""The network's arithmetic: which precision a run uses, and the parts that always run in float32.

A run resolves its precision once (:func:`resolve_precision`) and enters :func:`autocast` around the network:
under bf16 or fp16 the convolutions run in the low precision. Four kinds of quantities are kept in float32
whatever the run's precision, each through one helper of this module (so the exceptions are named, not
scattered ``.float()`` casts):

- the geometry: the warping's sampling coordinates and the features it samples (:func:`geometry_region`,
  where autocast is off, and :func:`fp32`): sub-pixel positions need the mantissa;
- the cost maps C(d): squared differences of float32 features (:func:`fp32`), and their view weights
  (:func:`cost_region`);
- the recurrent state: the LSTM gates' non-linearities, the cell state c, the depth attention's gates and
  the block state B(t) (:func:`fp32`): they accumulate over hundreds of planes;
- the logits handed to the winner-take-all (:func:`fp32`).

What goes back into a convolution (the hidden state h, B(t-1) as an input) is cast to the dtype of the
convolution's other input (:func:`like`), so that under autocast the convolution stays in low precision.
:class:`mvs.model.nr2net.NR2Net` and :class:`mvs.model.fast_sweep.FastSweep` both follow this policy.
"""

from __future__ import annotations

import contextlib

import torch

from mvs.errors import ConfigError
from mvs.params import PRECISION

STATE_DTYPE = torch.float32
"""The dtype of the geometry, the cost maps, the recurrent state and the logits."""


def fp32(x: torch.Tensor) -> torch.Tensor:
    """``x`` in :data:`STATE_DTYPE` (no copy when it already is)."""
    return x.to(STATE_DTYPE)


def like(x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``x`` in the dtype of ``other``: a state handed back to a convolution whose input is ``other``."""
    return x.to(other.dtype)


def geometry_region(device_type: str) -> contextlib.AbstractContextManager:
    """Autocast off: the warping runs in float32 inside it."""
    return torch.autocast(device_type=device_type, enabled=False)


def cost_region(device_type: str) -> contextlib.AbstractContextManager:
    """Autocast off: the view-weight network of the cost maps runs in float32 inside it.

    Its convolutions are tiny (C -> 4 channels) but read the squared differences, the largest tensor of a
    plane: under autocast each block's squared differences would first be cast to the low precision, which
    costs more than the convolution saves (measured on CPU), and the weights are then of float32 quality.
    """
    return torch.autocast(device_type=device_type, enabled=False)


def cpu_flags() -> set[str]:
    """The instruction-set flags of this CPU (Linux ``/proc/cpuinfo``; empty elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


def cpu_has_bf16() -> bool:
    """True when this CPU runs bf16 natively (AVX512-BF16 or AMX), where bf16 autocast pays off."""
    return bool({"avx512_bf16", "amx_bf16"} & cpu_flags())


def resolve_precision(precision: str, device: torch.device) -> str:
    """"auto" -> bf16 on CPUs with native bf16 and on CUDA with bf16 support, else fp16 on CUDA, else fp32."""
    PRECISION.check("precision", precision)
    if precision != "auto":
        if precision == "fp16" and device.type == "cpu":
            raise ConfigError("precision fp16 is for CUDA; use bf16 on the CPU")
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if cpu_has_bf16() else "fp32"


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """The autocast context for a resolved precision ("fp32" disables it)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)
