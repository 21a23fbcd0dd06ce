"""
Mixed precision for the train step: which precisions there are, whether this hardware has units for them, and the
autocast context that runs the networks in them.

The networks' matrix products run in bfloat16 (or float16 on a GPU); the weights, the optimiser's state, and
everything after the networks' outputs (softmax, log-probabilities, the categorical projection, the losses) stay in
float32. bfloat16 is only worth it on hardware with bfloat16 matrix units: CPUs with AMX or AVX512-BF16, GPUs of
compute capability 8.0 or more. Elsewhere the model warns and trains in float32.

``"bf16"`` autocasts: activations are stored in bfloat16 and every layer casts its weights, inputs and outputs.
``"bf16-matmul"`` (CPU) keeps every tensor in float32 and lets oneDNN compute the matrix products in bfloat16 with
float32 accumulation (``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``, TF32's analogue), set during the
train step only: no cast operations, so it pays where a step is bound by its number of operations (256x256 networks
at batch 256: 1.3x over autocast on one core), while autocast wins on large products (benchmarks/results/speed.md).
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch as th

#: The precisions of the train step, with what they do.
PRECISIONS: dict[str, str] = {
    "fp32": "float32 everywhere",
    "bf16": "the networks in bfloat16 (autocast), float32 weights, optimiser state and losses",
    "fp16": "the networks in float16 (autocast, CUDA only) with a gradient scaler; float32 weights and losses",
    "bf16-matmul": "float32 tensors; the matrix products in bfloat16 with float32 accumulation (oneDNN, CPU only)",
}
_DTYPES = {"bf16": th.bfloat16, "fp16": th.float16}


def check_precision(precision: str) -> str:
    """:return: ``precision`` if it is one of :data:`PRECISIONS`; raises ``ValueError`` naming the choices otherwise."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return precision


@functools.cache
def cpu_has_bf16_units() -> bool:
    """Whether this CPU multiplies bfloat16 matrices natively (the ``amx_bf16`` or ``avx512_bf16`` flag, Linux)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def unsupported_reason(precision: str, device: th.device) -> str | None:
    """:return: why this hardware cannot train in ``precision`` (one of :data:`PRECISIONS`), or None where it can"""
    if precision == "fp32":
        return None
    if device.type == "cuda":
        if precision == "bf16-matmul":
            return "bf16-matmul is oneDNN's (CPU); on CUDA use bf16 or fp16"
        if precision == "bf16" and not th.cuda.is_bf16_supported(including_emulation=False):
            return f"GPU {th.cuda.get_device_name(device)} has no bfloat16 units"
        return None
    if device.type == "cpu":
        if precision == "fp16":
            return "fp16 is for CUDA devices (on CPU use bf16)"
        if not cpu_has_bf16_units():
            return "this CPU has no bfloat16 matrix units (no amx_bf16 or avx512_bf16 flag in /proc/cpuinfo)"
        return None
    return f"mixed precision is not supported on device type {device.type!r}"


def autocast_dtype(precision: str, device: th.device) -> th.dtype | None:
    """
    :param precision: one of :data:`PRECISIONS`
    :param device: where the networks run
    :return: the dtype the networks run in, or None for float32 (with a warning when ``precision`` asked for
        another one that this hardware does not support)
    """
    check_precision(precision)
    reason = unsupported_reason(precision, device)
    if reason is not None:
        warnings.warn(f"precision={precision!r} is not used: {reason}; training in fp32.", stacklevel=3)
        return None
    return _DTYPES.get(precision)


def matmul_math(precision: str, device: th.device) -> str | None:
    """
    :return: the ``fp32_precision`` oneDNN's float32 matrix products take in the train step (``"bf16"`` for a
        supported ``"bf16-matmul"``), or None to leave torch's setting as it is (no warning: ``autocast_dtype`` warns)
    """
    if precision != "bf16-matmul" or unsupported_reason(precision, device) is not None:
        return None
    return "bf16"


@contextlib.contextmanager
def fp32_matmul_math(setting: str | None) -> Iterator[None]:
    """
    oneDNN's float32 matrix products in ``setting`` (see :func:`matmul_math`) while active; torch's own setting
    before and after (a process-wide flag: other threads' products follow it meanwhile). A no-op for None.
    """
    if setting is None:
        yield
        return
    matmul = th.backends.mkldnn.matmul  # type: ignore[attr-defined]  # a runtime attribute, absent from torch's stubs
    previous = matmul.fp32_precision
    matmul.fp32_precision = setting
    try:
        yield
    finally:
        matmul.fp32_precision = previous


def autocast(device: th.device, dtype: th.dtype | None) -> contextlib.AbstractContextManager:
    """The autocast context of the networks' forward pass; a no-op for float32 (``dtype`` None)."""
    if dtype is None:
        return contextlib.nullcontext()
    return th.autocast(device.type, dtype=dtype)


def full_precision(device: th.device) -> contextlib.AbstractContextManager:
    """Autocast off: for the backward pass and the optimiser step, which must not re-enter a lower precision."""
    return th.autocast(device.type, enabled=False)
