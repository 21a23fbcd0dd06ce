"""
Linear layers of K stacked models as one fused product under ``torch.func.vmap``.

``vmap`` maps ``F.linear`` with stacked weights to a batched product, a multiplication by 1 and a separate bias
addition: three passes over the ``(K, rows, out)`` output, returned in float32 under bf16 autocast (where a single
model's layer returns bfloat16). ``torch.baddbmm`` adds the bias inside the product. On
one CPU core, with K = 8 models of 256x256 layers on 256 rows, a layer takes 3.3 ms through vmap and 2.3 ms as
``baddbmm`` in float32, 0.79 ms and 0.47 ms in bfloat16 (``sb3_crr.multirun`` steps 1.1-1.6x faster with it in
bfloat16, benchmarks/results/speed.md).

:func:`batched_linears` routes a module's ``nn.Linear`` layers through the custom operator ``sb3_crr::linear``,
whose batching rule is that ``baddbmm``, while it is active; outside ``vmap`` the operator is ``F.linear``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn


@th.library.custom_op("sb3_crr::linear", mutates_args=())
def linear(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
    """``F.linear(x, weight, bias)``, with a fused batching rule for stacked weights (see the module)."""
    return F.linear(x, weight, bias)


@linear.register_fake
def _(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
    return x.new_empty((*x.shape[:-1], weight.shape[0]))


def _setup_context(ctx: Any, inputs: tuple, output: th.Tensor) -> None:
    x, weight, bias = inputs
    ctx.save_for_backward(x, weight)
    ctx.has_bias = bias is not None


def _backward(ctx: Any, grad: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
    x, weight = ctx.saved_tensors
    rows = grad.reshape(-1, grad.shape[-1])
    grad_bias = rows.sum(dim=0) if ctx.has_bias else None
    return grad @ weight, rows.T @ x.reshape(-1, x.shape[-1]), grad_bias


linear.register_autograd(_backward, setup_context=_setup_context)


@linear.register_vmap
def _(info: Any, in_dims: tuple, x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> tuple[th.Tensor, int]:
    """K models at once: ``(K, ..., in)`` inputs, ``(K, out, in)`` weights and ``(K, out)`` biases, one ``baddbmm``."""
    x_dim, weight_dim, bias_dim = in_dims
    models = info.batch_size

    def stacked(tensor: th.Tensor, dim: int | None) -> th.Tensor:
        return tensor.expand(models, *tensor.shape) if dim is None else tensor.movedim(dim, 0)

    x, weight = stacked(x, x_dim), stacked(weight, weight_dim)
    rows = x.reshape(models, -1, x.shape[-1])
    if bias is None:
        out = th.bmm(rows, weight.transpose(1, 2))
    else:
        out = th.baddbmm(stacked(bias, bias_dim)[:, None, :], rows, weight.transpose(1, 2))
    if x.ndim == 3:  # (K, rows, in): the product's own tensor, not a view (an in-place ReLU on a view of it would
        return out, 0  # make autograd copy the whole output back into its base)
    return out.view(*x.shape[:-1], weight.shape[1]), 0


def _forward(layer: nn.Linear, x: th.Tensor) -> th.Tensor:
    return linear(x, layer.weight, layer.bias)


@contextlib.contextmanager
def batched_linears(module: nn.Module) -> Iterator[None]:
    """While active, ``module``'s ``nn.Linear`` layers compute through :func:`linear` (a no-op outside ``vmap``)."""
    layers = [layer for layer in module.modules() if type(layer) is nn.Linear]
    for layer in layers:
        layer.forward = _forward.__get__(layer)  # type: ignore[method-assign]
    try:
        yield
    finally:
        for layer in layers:
            del layer.forward
