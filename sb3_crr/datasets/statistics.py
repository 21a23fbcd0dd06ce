"""Observation normalisation statistics computed from the dataset (VecNormalize cannot learn them offline)."""

from __future__ import annotations

import numpy as np

from sb3_crr.datasets.checks import BLOCK_BYTES
from sb3_crr.datasets.dataset import OfflineDataset
from sb3_crr.datasets.mapped import is_mapped, release_rows


def observation_statistics(dataset: OfflineDataset, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray] | tuple[dict, dict]:
    """
    Mean and standard deviation of the observations over every row (final observations included), per feature.

    :param dataset: the dataset
    :param eps: a feature whose standard deviation is below ``eps`` is constant in the data: its std is set to 1, so
        that it is centred only (as scikit-learn's ``StandardScaler`` treats zero-variance features), not divided by
        ~0, which would multiply any departure from its one value at evaluation by ~1/eps
    :return: ``(mean, std)`` as float32 arrays of the observation shape; dicts of them for Dict observations
    """

    def stats(array: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # by blocks of rows, in float64: bounded memory for a memory-mapped dataset, no float32 round-off drift
        total, squares = np.zeros(array.shape[1:]), np.zeros(array.shape[1:])
        step = max(1, BLOCK_BYTES // max(1, array[:1].nbytes))
        for start in range(0, len(array), step):
            block = array[start : start + step].astype(np.float64)
            total += block.sum(axis=0)
            squares += np.square(block).sum(axis=0)
            if is_mapped(array):
                release_rows(array, start, start + step)
        mean = total / len(array)
        std = np.sqrt(np.maximum(squares / len(array) - np.square(mean), 0.0))
        return mean.astype(np.float32), np.where(std < eps, 1.0, std).astype(np.float32)

    if isinstance(dataset.observations, dict):
        pairs = {key: stats(value) for key, value in dataset.observations.items()}
        return {key: pair[0] for key, pair in pairs.items()}, {key: pair[1] for key, pair in pairs.items()}
    return stats(dataset.observations)


def scale_rewards(dataset: OfflineDataset, scale: float, shift: float = 0.0) -> OfflineDataset:
    """
    A copy of the dataset with rewards ``scale * r + shift`` (e.g. to fit the critic's support); the change is
    recorded in ``metadata["reward_transform"]`` so that reported returns can be mapped back.

    :param dataset: the dataset (left unchanged)
    :param scale: multiplier of the rewards, ``> 0`` (a negative one would turn the task around)
    :param shift: added after scaling
    :return: the new dataset, sharing the other arrays (and ``infos``) with ``dataset``; integer rewards become float32
    """
    if not scale > 0:
        raise ValueError(f"scale: {scale} must be > 0.")
    metadata = dict(dataset.metadata)
    previous = metadata.get("reward_transform", {"scale": 1.0, "shift": 0.0})
    metadata["reward_transform"] = {"scale": previous["scale"] * scale, "shift": previous["shift"] * scale + shift}
    # integer rewards become float32: scaled in their own dtype they would be truncated (0.5 * 1 -> 0)
    dtype = dataset.rewards.dtype if np.issubdtype(dataset.rewards.dtype, np.floating) else np.float32
    return OfflineDataset(
        dataset.observations,
        dataset.actions,
        (dataset.rewards * scale + shift).astype(dtype),
        dataset.terminations,
        dataset.truncations,
        observation_space=dataset.observation_space,
        action_space=dataset.action_space,
        metadata=metadata,
        infos=dataset.infos,
    )
