"""
The divergence guard: which gradient step first produced a non-finite loss, gradient or statistic, tracked on the
device so that training pays no host synchronisation per step; the host reads it once per check.
"""

from __future__ import annotations

import math

import torch as th

NONFINITE_ACTIONS = ("raise", "skip")


class DivergenceError(RuntimeError):
    """Training produced a non-finite loss, gradient, statistic or parameter; the message says where and what next."""


class NonFiniteGuard:
    """
    Records, on the device, the first step since the last :meth:`reset` whose values (the step's statistics and
    gradient norms) were not all finite, and those values.

    A step only keeps its values (no device operation); every ``block`` steps, and before each read, the kept steps
    are searched at once: a handful of operations per block instead of several per step.

    :param names: the name of each recorded value
    :param device: the model's device
    :param block: steps kept before they are searched
    """

    def __init__(self, names: tuple[str, ...], device: th.device, block: int = 256) -> None:
        self.names = names
        self.block = block
        self.first_bad = th.full((), -1, dtype=th.int64, device=device)
        self.bad_values = th.zeros(len(names), device=device)
        self.skipped_steps = th.zeros((), dtype=th.int64, device=device)
        self.count = 0  # steps recorded since the last reset
        self.base_step = 0
        self._values: list[th.Tensor] = []  # the kept steps' values, not yet searched
        self._skipped: list[th.Tensor | None] = []  # whether each kept step was skipped (None: it could not be)

    def reset(self, base_step: int) -> None:
        """Start a new interval after gradient step ``base_step``."""
        self.first_bad = th.full_like(self.first_bad, -1)
        self.skipped_steps = th.zeros_like(self.skipped_steps)
        self.count = 0
        self.base_step = base_step
        self._values, self._skipped = [], []

    def record(self, values: th.Tensor, skipped: th.Tensor | None = None) -> None:
        """
        :param values: ``(len(names),)`` the step's values, on the device (kept as they are: pass a fresh tensor)
        :param skipped: a bool scalar: the step's update was skipped (its values are then not a divergence)
        """
        self._values.append(values)
        self._skipped.append(skipped)
        self.count += 1
        if len(self._values) >= self.block:
            self._search()

    def _search(self) -> None:
        """Fold the kept steps into the first non-finite step, its values and the count of skipped steps."""
        if not self._values:
            return
        values = th.stack(self._values).float()  # (n, len(names))
        bad = ~th.isfinite(values).all(dim=1)
        if any(flag is not None for flag in self._skipped):  # on_nonfinite="skip": a skipped step is no divergence
            no = th.zeros((), dtype=th.bool, device=bad.device)
            skipped = th.stack([no if flag is None else flag for flag in self._skipped])
            bad = bad & ~skipped
            self.skipped_steps = self.skipped_steps + skipped.sum()
        row = bad.int().argmax()  # the first bad step of the block (0 when none is)
        first = bad.any() & (self.first_bad < 0)
        offset = self.count - len(self._values)  # steps of the interval before this block
        self.first_bad = th.where(first, row + offset, self.first_bad)
        self.bad_values = th.where(first, values[row], self.bad_values)
        self._values, self._skipped = [], []

    @property
    def skipped(self) -> th.Tensor:
        """The steps of the interval whose update was skipped (a device scalar)."""
        self._search()
        return self.skipped_steps

    def first_nonfinite(self) -> tuple[int, dict[str, float]] | None:
        """:return: the gradient step and the values of the first non-finite step of the interval, or None (one sync)"""
        self._search()
        offset = int(self.first_bad)
        if offset < 0:
            return None
        return self.base_step + offset + 1, dict(zip(self.names, self.bad_values.tolist()))


def describe_values(values: dict[str, float], nonfinite_only: bool = False) -> str:
    """``name=value`` pairs, the non-finite ones only when asked."""
    pairs = [(name, value) for name, value in values.items() if not (nonfinite_only and math.isfinite(value))]
    return ", ".join(f"{name}={value:.4g}" for name, value in pairs)
