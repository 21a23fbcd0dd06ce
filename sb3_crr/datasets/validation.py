"""Checks of a dataset against the critic: rewards that its support cannot represent."""

from __future__ import annotations

import warnings

from sb3_crr.datasets.dataset import OfflineDataset


def support_holds(v_min: float, v_max: float, need_min: float, need_max: float) -> bool:
    """
    :return: whether the support ``[v_min, v_max]`` holds ``[need_min, need_max]``, up to float32 rounding (a
        support sized to exactly those ends is stored in float32)
    """
    slack = 1e-6 * max(1.0, abs(need_min), abs(need_max))
    return v_min <= need_min + slack and v_max >= need_max - slack


def implied_support(dataset: OfflineDataset, gamma: float) -> tuple[float, float]:
    """
    The value range the rewards can produce: ``[min(0, r_min), max(0, r_max)]`` times the horizon factor
    ``1 / (1 - γ)``; when every episode terminates (nothing bootstraps past the data), the factor is the finite
    geometric sum ``(1 - γ^T) / (1 - γ)`` over the longest episode's ``T`` steps.

    :param dataset: the dataset
    :param gamma: discount factor, ``0 <= gamma < 1``
    :return: ``(v_min, v_max)`` that covers every discounted return
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma: {gamma} must lie in [0, 1) for a bounded value support.")
    r_min, r_max = float(dataset.rewards.min()), float(dataset.rewards.max())
    horizon = 1.0 / (1.0 - gamma)
    if dataset.episode_terminated.all():
        horizon = (1.0 - gamma ** int(dataset.episode_lengths.max())) / (1.0 - gamma)
    return min(0.0, r_min) * horizon, max(0.0, r_max) * horizon


def check_reward_support(dataset: OfflineDataset, gamma: float, v_min: float, v_max: float) -> bool:
    """
    Warn when the critic's support ``[v_min, v_max]`` cannot hold the values the dataset's rewards imply
    (``v_max >= r_max / (1 - γ)``, ``v_min <= r_min / (1 - γ)``); the warning names the support that would fit.

    :param dataset: the dataset
    :param gamma: discount factor
    :param v_min: lower end of the categorical critic's support
    :param v_max: upper end of the support
    :return: ``True`` when the support fits
    """
    need_min, need_max = implied_support(dataset, gamma)
    if support_holds(v_min, v_max, need_min, need_max):
        return True
    r_min, r_max = float(dataset.rewards.min()), float(dataset.rewards.max())
    warnings.warn(
        f"rewards: in [{r_min:.4g}, {r_max:.4g}] with gamma={gamma} they imply values in [{need_min:.4g}, {need_max:.4g}], "
        f"outside the critic's support [v_min={v_min:.4g}, v_max={v_max:.4g}] (values there are clipped by the "
        f"projection). Use policy_kwargs=dict(v_min={need_min:.4g}, v_max={need_max:.4g}), or scale the rewards."
    )
    return False
