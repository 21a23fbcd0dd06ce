"""
Rollouts of a scripted behaviour written in resumable chunks of whole episodes, then merged into one dataset.

Episode ``i`` is seeded by ``(seed, i)`` alone (the env's reset and the behaviour's draws), so a collection that is
interrupted and rerun with the same arguments skips the chunks already on disk and ends with the same dataset as
one uninterrupted run.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import time
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_crr.datasets.dataset import DatasetError, OfflineDataset
from sb3_crr.datasets.scripted import ScriptedBehaviour

CARD_GENERATION = "rollouts of a scripted behaviour"


def rollout_episode(env: gym.Env, act: Any, seed: int) -> dict[str, Any]:
    """
    One episode: ``act()`` gives each action; the episode's ``T + 1`` observations are kept (its last one included).

    :return: ``observations`` (a dict of ``(T + 1, ...)`` arrays, or one array), ``actions``, ``rewards``,
        ``terminations``, ``truncations`` (``(T, ...)``)
    """
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
    ended = False
    while not ended:
        action = act()
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated and not terminated)
        ended = terminated or truncated
    if isinstance(observations[0], dict):
        stacked: Any = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    else:
        stacked = np.stack(observations)
    return dict(
        observations=stacked,
        actions=np.stack(actions).astype(np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        terminations=np.asarray(terminations, dtype=bool),
        truncations=np.asarray(truncations, dtype=bool),
    )


def concatenate(parts: list[OfflineDataset], metadata: dict[str, Any]) -> OfflineDataset:
    """Episodes of several datasets with the same spaces, in order, as one dataset."""
    first = parts[0]

    def join(name: str) -> Any:
        values = [getattr(part, name) for part in parts]
        if isinstance(values[0], dict):
            return {key: np.concatenate([value[key] for value in values]) for key in values[0]}
        return np.concatenate(values)

    return OfflineDataset(
        join("observations"),
        join("actions"),
        join("rewards"),
        join("terminations"),
        join("truncations"),
        observation_space=first.observation_space,
        action_space=first.action_space,
        metadata=metadata,
    )


def collect_scripted(
    env_id: str,
    behaviour: ScriptedBehaviour,
    episodes: int,
    out: str | pathlib.Path,
    chunk_episodes: int = 10,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    progress_bar: bool = True,
) -> OfflineDataset:
    """
    Roll out ``behaviour`` for ``episodes`` episodes on ``env_id`` and write the dataset to ``out`` (``.npz``).

    Every ``chunk_episodes`` episodes are saved to ``<out>.chunks/`` as soon as they are done; a rerun with the
    same arguments loads those and collects only the rest. The chunks are removed once ``out`` is written.

    :param env_id: the env (``sb3_crr.make_env``; e.g. ``"dm_control/RodentRunGaps-v0"``)
    :param behaviour: the scripted behaviour
    :param episodes: episodes to collect
    :param out: the output ``.npz`` file
    :param chunk_episodes: episodes per chunk
    :param seed: seed of the whole collection
    :param env_kwargs: keyword arguments of ``make_env`` (``image_size``, ``max_episode_steps``, ...)
    :param progress_bar: show a tqdm progress bar (episodes)
    :return: the dataset, with its card in ``metadata``
    """
    from tqdm.auto import tqdm

    from sb3_crr.datasets.collect import _jsonable, package_versions, return_statistics
    from sb3_crr.envs import make_env

    if episodes < 1 or chunk_episodes < 1:
        raise ValueError(f"episodes ({episodes}) and chunk_episodes ({chunk_episodes}) must be >= 1.")
    out = pathlib.Path(out)
    chunk_dir = out.with_name(out.name + ".chunks")
    config = _jsonable(
        dict(env_id=env_id, env_kwargs=env_kwargs or {}, behaviour=behaviour.card(), seed=seed, chunk_episodes=chunk_episodes)
    )
    env = make_env(env_id, **(env_kwargs or {}))
    low, high = getattr(env.action_space, "low", None), getattr(env.action_space, "high", None)
    if low is None or not (np.all(low == -1) and np.all(high == 1)):
        raise ValueError(f"env {env_id}: the scripted behaviours act in [-1, 1]; its action space is {env.action_space}.")
    actuators = _actuator_names(env)
    parts, start = [], time.perf_counter()
    bar = tqdm(total=episodes, disable=not progress_bar, desc=f"collect {env_id}", unit="episode")
    for first in range(0, episodes, chunk_episodes):
        indices = range(first, min(first + chunk_episodes, episodes))
        path = chunk_dir / f"chunk_{first:06d}.npz"
        part = _load_chunk(path, config, indices) if path.exists() else None
        if part is None:
            part = _collect_chunk(env, behaviour, actuators, indices, seed, config)
            chunk_dir.mkdir(parents=True, exist_ok=True)
            part.save(path)
        parts.append(part)
        bar.update(len(indices))
        bar.set_postfix(mean_return=f"{np.mean([p.episode_returns.mean() for p in parts]):.1f}")
    bar.close()
    env.close()
    dataset = concatenate(parts, metadata={})
    dataset.metadata = {
        **config,
        "generation": f"{CARD_GENERATION}: online learning from pixels is out of reach of a 2-core CPU budget",
        "n_transitions": dataset.n_transitions,
        "n_episodes": dataset.n_episodes,
        "episode_returns": return_statistics(dataset),
        "collection_seconds_this_run": round(time.perf_counter() - start, 1),
        "package_versions": package_versions(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    dataset.save(out)
    shutil.rmtree(chunk_dir, ignore_errors=True)
    return dataset


def _collect_chunk(
    env: gym.Env, behaviour: ScriptedBehaviour, actuators: list[str], indices: range, seed: int, config: dict[str, Any]
) -> OfflineDataset:
    parts = []
    for index in indices:
        # each episode's draws depend on (seed, index) only: a resumed collection repeats them exactly
        sequence = np.random.SeedSequence([seed, index])
        policy = behaviour.episode(np.random.default_rng(sequence), actuators)
        episode = rollout_episode(env, policy.act, seed=int(sequence.generate_state(1)[0]))
        parts.append(OfflineDataset(**episode, observation_space=env.observation_space, action_space=env.action_space))
    return concatenate(parts, metadata={"chunk_config": config, "episodes": [indices.start, indices.stop]})


def _load_chunk(path: pathlib.Path, config: dict[str, Any], indices: range) -> OfflineDataset | None:
    """The chunk on disk, or None where it holds other episodes than ``indices`` (``episodes`` changed: collect again)."""
    part = OfflineDataset.load(path)
    if part.metadata.get("chunk_config") != json.loads(json.dumps(config)):
        raise DatasetError(
            f"{path}: this chunk was collected with other arguments ({part.metadata.get('chunk_config')}); rerun with "
            f"those, or remove {path.parent} to start over."
        )
    if part.metadata.get("episodes") != [indices.start, indices.stop]:
        return None  # e.g. the last chunk of a run asked for fewer episodes: its episodes are collected again
    return part


def _actuator_names(env: gym.Env) -> list[str]:
    """The actuators in action order: a dm-control task's names, else ``action_0, action_1, ...``."""
    task_env = getattr(env.unwrapped, "_env", None)
    physics = getattr(task_env, "physics", None)
    if physics is None:
        return [f"action_{i}" for i in range(int(np.prod(env.action_space.shape or ())))]
    return [physics.model.id2name(i, "actuator") for i in range(physics.model.nu)]
