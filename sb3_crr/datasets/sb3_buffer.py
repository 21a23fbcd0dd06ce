"""Reader for Stable-Baselines3 replay buffers: a ``ReplayBuffer`` object or a file written by ``save_replay_buffer``."""

from __future__ import annotations

import os
import pathlib
import pickle
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl

from sb3_crr.datasets.dataset import DatasetError, ObsArray, OfflineDataset


def load_replay_buffer_file(path: str | os.PathLike, unscale_actions: bool = True) -> OfflineDataset:
    """
    Read a replay buffer written by ``model.save_replay_buffer(path)``.

    :param path: the ``.pkl`` file (optionally compressed, as SB3 writes it)
    :param unscale_actions: see :func:`from_replay_buffer`
    :return: the dataset
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such replay buffer file.")
    try:
        buffer = load_from_pkl(path)
    except (pickle.UnpicklingError, EOFError, ValueError, OSError, AttributeError, ImportError, IndexError) as error:
        raise DatasetError(
            f"{path}: not a readable SB3 replay buffer pickle ({type(error).__name__}: {error}); the file is truncated, "
            "corrupt or of another format. Save it again with `model.save_replay_buffer(path)`."
        ) from error
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(
            f"{path}: the pickle holds a {type(buffer).__name__}, not an SB3 ReplayBuffer (written by an online SB3 "
            "model's `save_replay_buffer`); an offline model of this package writes its dataset instead "
            "(`model.save_replay_buffer(path)` or `model.dataset.save(path)`, a .npz file)."
        )
    dataset = from_replay_buffer(buffer, unscale_actions=unscale_actions)
    dataset.metadata["source"] = str(path)
    return dataset


def from_replay_buffer(buffer: ReplayBuffer, unscale_actions: bool = True) -> OfflineDataset:
    """
    Convert an SB3 ``ReplayBuffer`` (or ``DictReplayBuffer``) into an ``OfflineDataset``.

    Each of the buffer's ``n_envs`` columns is one stream of consecutive steps (oldest first when the buffer has wrapped
    around); the streams are concatenated. A step is a truncation where SB3 recorded ``timeouts``
    (``handle_timeout_termination=True``) and a termination where it recorded ``dones`` without a timeout. The last
    stored step of each stream, and the first step of a wrapped stream, cut an episode: the former is marked truncated.

    :param buffer: the replay buffer, e.g. ``model.replay_buffer`` after ``learn``
    :param unscale_actions: SB3's off-policy algorithms store Box actions rescaled to [-1, 1]; map them back to the
        buffer's action-space bounds (a no-op for [-1, 1] bounds). Pass ``False`` for buffers filled by hand with
        env actions.
    :return: the dataset
    """
    if not isinstance(buffer, ReplayBuffer | DictReplayBuffer):
        raise DatasetError(f"buffer: a {type(buffer).__name__} is not an SB3 ReplayBuffer or DictReplayBuffer.")
    size = buffer.buffer_size if buffer.full else buffer.pos
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    if optimize:
        # Step i's next observation is row i + 1. Not full, the row at ``pos`` holds the last step's (step pos - 1 is a
        # whole transition, as SB3 samples it); full, the row at ``pos`` was overwritten by the step before it, so the
        # oldest step is dropped (SB3 never samples it either).
        if buffer.full:
            steps = (np.arange(1, buffer.buffer_size) + buffer.pos) % buffer.buffer_size
            next_index = (steps + 1) % buffer.buffer_size
        else:
            steps = np.arange(size)
            next_index = steps + 1
    else:
        steps = (np.arange(buffer.buffer_size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
        next_index = steps
    if len(steps) == 0:
        raise DatasetError("buffer: the replay buffer holds no transitions (pos == 0, not full); fill it with learn() first.")

    dones = buffer.dones[steps].astype(bool)
    if buffer.handle_timeout_termination:
        timeouts = buffer.timeouts[steps].astype(bool)
        terminations, truncations = dones & ~timeouts, dones & timeouts
    else:
        if dones.any():
            warnings.warn(
                "buffer: handle_timeout_termination=False, so SB3 did not record which episode ends were time limits; "
                "every `done` is read as a termination (no bootstrap). Collect with handle_timeout_termination=True "
                "to keep truncations apart."
            )
        terminations, truncations = dones, np.zeros_like(dones)

    actions = buffer.actions[steps]
    action_space = buffer.action_space
    if isinstance(action_space, spaces.Box):
        actions = actions.reshape(len(steps), buffer.n_envs, *action_space.shape)
        if unscale_actions and np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all():
            low, high = action_space.low, action_space.high
            actions = (low + (0.5 * (actions + 1.0) * (high - low))).astype(actions.dtype)
        if action_space.dtype != actions.dtype:
            # SB3's buffer stores float64 actions as float32; the dataset's space describes the stored data.
            action_space = spaces.Box(
                action_space.low.astype(actions.dtype), action_space.high.astype(actions.dtype), dtype=actions.dtype
            )
    elif isinstance(action_space, spaces.Discrete):
        actions = actions.reshape(len(steps), buffer.n_envs).astype(np.int64)

    def gather(store: Any, index: np.ndarray) -> ObsArray:
        if isinstance(store, dict):
            return {key: value[index] for key, value in store.items()}
        return store[index]

    observations = gather(buffer.observations, steps)
    if optimize:
        next_observations = gather(buffer.observations, next_index)
    else:
        next_observations = gather(buffer.next_observations, next_index)

    streams = []
    for env in range(buffer.n_envs):

        def column(data: ObsArray, env: int = env) -> ObsArray:
            if isinstance(data, dict):
                return {key: value[:, env] for key, value in data.items()}
            return data[:, env]

        term, trunc = terminations[:, env], truncations[:, env].copy()
        obs, next_obs = column(observations), column(next_observations)
        if optimize:
            # SB3 writes a finished episode's final observation into the row that the reset observation then
            # overwrites: it is lost. SB3 forbids optimize_memory_usage with handle_timeout_termination, so every end
            # here is read as terminal, which never bootstraps: its own observation is an exact stand-in.
            lost = np.flatnonzero(term[:-1])
            _set_rows(next_obs, lost, obs)
        if not term[-1]:
            trunc[-1] = True  # the stream stops mid-episode (or at a truncation): cut, bootstrap from its last state
        streams.append((obs, actions[:, env], buffer.rewards[steps, env], next_obs, term, trunc))
    obs = _concat([s[0] for s in streams])
    next_obs = _concat([s[3] for s in streams])
    metadata = {
        "source": "stable_baselines3 ReplayBuffer",
        "n_envs": int(buffer.n_envs),
        "optimize_memory_usage": optimize,
        "handle_timeout_termination": bool(buffer.handle_timeout_termination),
        "actions_unscaled_from_unit_box": bool(unscale_actions and isinstance(action_space, spaces.Box)),
    }
    return OfflineDataset.from_transitions(
        obs,
        np.concatenate([s[1] for s in streams]),
        np.concatenate([s[2] for s in streams]),
        next_obs,
        np.concatenate([s[4] for s in streams]),
        np.concatenate([s[5] for s in streams]),
        observation_space=buffer.observation_space,
        action_space=action_space,
        metadata=metadata,
    )


def _set_rows(target: ObsArray, rows: np.ndarray, source: ObsArray) -> None:
    if isinstance(target, dict):
        for key in target:
            target[key][rows] = source[key][rows]
    else:
        target[rows] = source[rows]  # type: ignore[index]


def _concat(parts: list[ObsArray]) -> ObsArray:
    if isinstance(parts[0], dict):
        return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    return np.concatenate(parts)  # type: ignore[arg-type]
