"""
Dataset generation like RL Unplugged: log the whole replay of an SB3 behaviour agent trained online, or roll out a
saved SB3 model at several noise levels.

``python -m sb3_crr collect --env dm_control/walker-walk-v0 --steps 200000 --out data/walker_walk``
``python -m sb3_crr collect --env CartPole-v1 --algo DQN --steps 50000 --out data/cartpole`` (Discrete actions)

On the locomotion tasks, where an online agent from pixels is out of reach of a CPU, a scripted behaviour
(``sb3_crr.datasets.scripted``), collected in resumable chunks (``sb3_crr.datasets.chunked``):
``python -m sb3_crr collect --env dm_control/RodentRunGaps-v0 --behaviour rodent_gaits --episodes 100 --out data/rodent``
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib.metadata
import os
import pathlib
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import DQN, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFreq

from sb3_crr.datasets.card import return_statistics
from sb3_crr.datasets.dataset import SUCCESS_KEYS, OfflineDataset
from sb3_crr.datasets.sb3_buffer import from_replay_buffer

BEHAVIOUR_ALGOS: dict[str, type[OffPolicyAlgorithm]] = {"SAC": SAC, "TD3": TD3, "DQN": DQN}
#: the action space each behaviour algorithm acts in
_ACTION_SPACES: dict[str, type[spaces.Space]] = {"SAC": spaces.Box, "TD3": spaces.Box, "DQN": spaces.Discrete}
#: what DQN explores with, recorded in the dataset card
_EXPLORATION = ("exploration_initial_eps", "exploration_final_eps", "exploration_fraction", "target_update_interval")
_VERSIONED = ("sb3-crr", "stable-baselines3", "torch", "gymnasium", "shimmy", "dm-control", "mujoco", "numpy")


def package_versions() -> dict[str, str]:
    """The versions of the packages that shape a generated dataset (``"absent"`` when one is not installed)."""
    versions = {}
    for name in _VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


class _SuccessLog(BaseCallback):
    """The success the env reports after each step (``info["success"]`` / ``info["is_success"]``), in replay order."""

    def __init__(self) -> None:
        super().__init__()
        self.values: dict[str, list[bool]] = {}

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.record(info)
        return True

    def record(self, info: dict[str, Any]) -> None:
        key = next((key for key in SUCCESS_KEYS if key in info), None)
        if key is not None:
            self.values.setdefault(key, []).append(bool(info[key]))

    def infos(self, n_transitions: int) -> dict[str, np.ndarray]:
        """:return: the logged successes as ``OfflineDataset.infos`` (none when the env reports no success)."""
        counts = {key: len(values) for key, values in self.values.items()}
        if any(count != n_transitions for count in counts.values()):
            raise RuntimeError(f"info: success reported at {counts} of {n_transitions} steps; it must come with every step.")
        return {key: np.asarray(values) for key, values in self.values.items()}


def _make_env(env_id: str, seed: int, env_kwargs: dict[str, Any] | None) -> gym.Env:
    from sb3_crr.envs import make_env

    env = make_env(env_id, **(env_kwargs or {}))
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def collect_replay(
    env_id: str,
    steps: int,
    algo: str = "SAC",
    seed: int = 0,
    action_noise: float = 0.0,
    hyperparams: dict[str, Any] | None = None,
    progress_bar: bool = True,
    verbose: int = 0,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[OfflineDataset, OffPolicyAlgorithm]:
    """
    Train a behaviour agent online for ``steps`` env steps and return its whole replay as a dataset.

    The replay mixes the random warm-up (``learning_starts``), the poor early policy and the good late one, as RL
    Unplugged's D4PG logs do. The success the env reports after each step (goal envs, Adroit hands) is kept in
    ``infos``. The buffer keeps every step (``buffer_size >= steps``) and records time limits
    (``handle_timeout_termination=True``), so terminations and truncations stay apart.

    :param env_id: e.g. ``"dm_control/cartpole-swingup-v0"``
    :param steps: env steps (= transitions in the dataset)
    :param algo: behaviour algorithm, ``"SAC"`` or ``"TD3"`` (Box actions), or ``"DQN"`` (Discrete actions; it
        explores epsilon-greedily, set by its ``exploration_*`` hyperparameters)
    :param seed: seed of the env and the agent
    :param action_noise: std of Gaussian exploration noise added to the agent's actions, as a fraction of the
        half-range of the action bounds (0 for none; TD3 without noise explores not at all); SAC and TD3 only
    :param hyperparams: keyword arguments of the algorithm (``learning_rate``, ``policy_kwargs``, ...)
    :param progress_bar: show SB3's progress bar
    :param verbose: SB3 verbosity
    :param env_kwargs: keyword arguments of ``make_env`` (e.g. ``max_episode_steps``)
    :return: the dataset (with its card in ``metadata``) and the trained agent
    """
    if algo not in BEHAVIOUR_ALGOS:
        raise ValueError(f"algo: {algo!r} is not a behaviour algorithm; choose one of {sorted(BEHAVIOUR_ALGOS)}.")
    if steps < 1:
        raise ValueError(f"steps: {steps} must be at least 1.")
    hyperparams = copy.deepcopy(dict(hyperparams or {}))  # SB3 writes into policy_kwargs
    for fixed in ("buffer_size", "optimize_memory_usage", "replay_buffer_kwargs"):
        if fixed in hyperparams:
            raise ValueError(f"hyperparams: {fixed!r} is set by collect_replay (it must keep every step); remove it.")
    env = _make_env(env_id, seed, env_kwargs)
    if not isinstance(env.action_space, _ACTION_SPACES[algo]):
        raise ValueError(
            f"algo: {algo} acts in {_ACTION_SPACES[algo].__name__} action spaces and {env_id} has {env.action_space}; "
            f"choose {[name for name, space in _ACTION_SPACES.items() if isinstance(env.action_space, space)]}."
        )
    if algo == "DQN" and action_noise > 0:
        raise ValueError("action_noise: DQN explores epsilon-greedily (its exploration_* hyperparameters); pass 0.")
    noise: dict[str, Any] = {}
    if action_noise > 0:
        # SB3 adds the noise to the actions rescaled to [-1, 1], so its std is a fraction of the half-range.
        shape = tuple(env.action_space.shape or ())
        noise = dict(action_noise=NormalActionNoise(np.zeros(shape), action_noise * np.ones(shape)))
    model = BEHAVIOUR_ALGOS[algo](
        "MlpPolicy",
        env,
        buffer_size=steps,
        optimize_memory_usage=False,
        replay_buffer_kwargs=dict(handle_timeout_termination=True),
        **noise,
        seed=seed,
        verbose=verbose,
        **hyperparams,
    )
    start = time.perf_counter()
    successes = _SuccessLog()
    model.learn(total_timesteps=steps, progress_bar=progress_bar, callback=successes)
    elapsed = time.perf_counter() - start
    assert model.replay_buffer is not None and isinstance(model.train_freq, TrainFreq)  # both set up by learn
    dataset = from_replay_buffer(model.replay_buffer)
    dataset = dataclasses.replace(dataset, infos=successes.infos(dataset.n_transitions))
    dataset.metadata = {
        "env_id": env_id,
        "env_kwargs": _jsonable(env_kwargs or {}),
        "generation": "replay of a behaviour agent trained online (RL Unplugged style)",
        "behaviour_algo": algo,
        "behaviour_hyperparams": _jsonable(
            {
                **hyperparams,
                "learning_rate": model.learning_rate,
                "batch_size": model.batch_size,
                "gamma": model.gamma,
                "tau": model.tau,
                "learning_starts": model.learning_starts,
                "train_freq": [model.train_freq.frequency, model.train_freq.unit.value],
                "gradient_steps": model.gradient_steps,
                "policy_kwargs": model.policy_kwargs,
                **{name: getattr(model, name) for name in _EXPLORATION if hasattr(model, name)},
            }
        ),
        "action_noise_std": action_noise,
        "steps": int(steps),
        "n_transitions": dataset.n_transitions,
        "n_episodes": dataset.n_episodes,
        "episode_returns": return_statistics(dataset),
        "seed": seed,
        "collection_seconds": round(elapsed, 1),
        "package_versions": package_versions(),
    }
    env.close()
    return dataset, model


def rollout_policy(
    policy: str | os.PathLike | BaseAlgorithm,
    env_id: str,
    steps: int,
    noise_levels: Sequence[float] = (0.0,),
    seed: int = 0,
    deterministic: bool = True,
    progress_bar: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> OfflineDataset:
    """
    Roll out a saved SB3 model, with Gaussian action noise, to make medium or expert datasets.

    The steps are split evenly between the noise levels; each level runs whole episodes until its share is reached
    (so the dataset may hold a few more steps than asked).

    :param policy: an SB3 model or the path of its ``.zip`` (SAC, TD3, DDPG, PPO, A2C, DQN, TQC, or one of this
        package's models, loaded as the class its file names); Discrete actions take noise level 0 only
    :param env_id: the env to roll out on
    :param steps: total env steps
    :param noise_levels: std of the Gaussian noise added to the actions, as a fraction of the half-range of the
        action bounds; actions are then clipped to the bounds (the executed action is what is logged)
    :param seed: seed of the env and the noise
    :param deterministic: use the model's deterministic action before adding noise
    :param progress_bar: show a tqdm progress bar
    :param env_kwargs: keyword arguments of ``make_env`` (e.g. ``max_episode_steps``)
    :return: the dataset with its card in ``metadata``
    """
    if not noise_levels:
        raise ValueError("noise_levels: give at least one noise level (0.0 for the policy as it is).")
    model = _load_model(policy) if not isinstance(policy, BaseAlgorithm) else policy
    env = _make_env(env_id, seed, env_kwargs)
    if not isinstance(env.action_space, spaces.Box) and any(level > 0 for level in noise_levels):
        env.close()
        raise ValueError(
            f"noise_levels {list(noise_levels)}: Gaussian action noise needs Box actions, {env_id} has "
            f"{env.action_space}; roll out with noise level 0 only (--noise-levels 0), or collect epsilon-greedily "
            "(python -m sb3_crr collect --algo DQN)."
        )
    space = env.action_space
    bounds = (space.low, space.high) if isinstance(space, spaces.Box) else None  # Discrete: actions as predicted
    rng = np.random.default_rng(seed)
    observations, actions, rewards, terminations, truncations, levels = [], [], [], [], [], []
    success_log = _SuccessLog()
    share = int(np.ceil(steps / len(noise_levels)))
    from tqdm.auto import tqdm

    bar = tqdm(total=share * len(noise_levels), disable=not progress_bar, desc=f"rollout {env_id}")
    for level in noise_levels:
        done_steps = 0
        while done_steps < share:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            ended = False
            while not ended:
                action, _ = model.predict(obs, deterministic=deterministic)
                if bounds is not None:
                    low, high = bounds
                    if level > 0:
                        action = action + rng.normal(0.0, level, size=action.shape) * (high - low) / 2.0
                    action = np.clip(action, low, high).astype(space.dtype)
                next_obs, reward, terminated, truncated, info = env.step(action)
                success_log.record(info)
                observations.append(obs)
                actions.append(action)
                rewards.append(reward)
                terminations.append(terminated)
                truncations.append(truncated and not terminated)
                levels.append(level)
                obs, ended = next_obs, terminated or truncated
                done_steps += 1
                bar.update(1)
            observations.append(obs)
    bar.close()
    env.close()
    dataset = OfflineDataset(
        _stack_observations(observations),
        np.asarray(actions),
        np.asarray(rewards, dtype=np.float32),
        np.asarray(terminations),
        np.asarray(truncations),
        observation_space=env.observation_space,
        action_space=env.action_space,
        infos=success_log.infos(len(actions)),
    )
    dataset.metadata = {
        "env_id": env_id,
        "env_kwargs": _jsonable(env_kwargs or {}),
        "generation": "rollouts of a saved SB3 model with Gaussian action noise",
        "behaviour_algo": type(model).__name__,
        "behaviour_policy": str(policy) if not isinstance(policy, BaseAlgorithm) else "in-memory model",
        "noise_levels": [float(level) for level in noise_levels],
        "deterministic": deterministic,
        "steps": int(dataset.n_transitions),
        "n_transitions": dataset.n_transitions,
        "n_episodes": dataset.n_episodes,
        "episode_returns": return_statistics(dataset),
        "seed": seed,
        "package_versions": package_versions(),
    }
    return dataset


def _load_model(path: str | os.PathLike) -> BaseAlgorithm:
    import zipfile

    from stable_baselines3 import A2C, DDPG, DQN, PPO

    from sb3_crr.offline import load_model, saved_algorithm

    candidates: list[type[BaseAlgorithm]] = [SAC, TD3, DDPG, PPO, A2C, DQN]
    try:
        from sb3_contrib import TQC

        candidates.append(TQC)
    except ImportError:
        pass
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--policy {path}: no such model file; pass the .zip written by model.save().")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"--policy {path}: not an SB3 model .zip (written by model.save()).")
    if saved_algorithm(path) is not None:  # this package's models name their class (SB3's do not)
        model = load_model(path, device="cpu")
        if getattr(model, "recurrent", False):
            raise ValueError(
                f"--policy {path}: a recurrent policy acts from its memory of the episode, which these rollouts do not "
                "carry; roll out a feed-forward model."
            )
        return model
    errors = []
    for algo in candidates:
        try:
            return algo.load(path, device="cpu")
        except Exception as error:  # a model of another class fails in SB3's own checks
            errors.append(f"{algo.__name__}: {type(error).__name__}")
    raise ValueError(f"--policy {path}: no SB3 algorithm could load it ({'; '.join(errors)}).")


def _stack_observations(observations: list[Any]) -> Any:
    """:return: the observations as one array, or one array per key for Dict observations (``flatten=False``)."""
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.asarray(observations)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(key): _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    if callable(value) and hasattr(value, "__name__"):
        return value.__name__
    return repr(value)


def _parse_hyperparams(items: Sequence[str]) -> dict[str, Any]:
    """:return: ``KEY=VALUE`` items as keywords, each value read as a Python literal (or kept as a string)."""
    import ast

    parsed: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--hyperparams: {item!r} is not KEY=VALUE (e.g. learning_rate=0.001)")
        try:
            parsed[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            parsed[key] = value
    return parsed


def main(argv: Sequence[str] | None = None) -> OfflineDataset:
    """``python -m sb3_crr collect``: generate a dataset and write it with ``OfflineDataset.save``."""
    from sb3_crr.cli import OneLineParser

    summary = __doc__.strip().split("\n\n")[0].replace("\n", " ")  # the docstring's first paragraph
    parser = OneLineParser(prog="python -m sb3_crr collect", description=summary)
    parser.add_argument("--env", required=True, help="env id, e.g. dm_control/walker-walk-v0")
    parser.add_argument("--steps", type=int, default=None, help="env steps to log (not with --behaviour)")
    parser.add_argument("--out", default=None, help="output path (.npz is appended when missing)")
    parser.add_argument(
        "--minari-id", default=None, help="also (or only) write a Minari dataset with this id into the local store"
    )
    parser.add_argument("--algo", default="SAC", choices=sorted(BEHAVIOUR_ALGOS), help="behaviour algorithm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--action-noise", type=float, default=0.0, help="exploration noise std while training")
    parser.add_argument("--net-arch", type=int, nargs="+", default=None, help="hidden sizes of the behaviour agent")
    parser.add_argument("--learning-starts", type=int, default=None)
    parser.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="more keywords of the behaviour algorithm, values as Python literals (e.g. exploration_fraction=0.2)",
    )
    parser.add_argument("--policy", default=None, help="roll out this saved SB3 model (.zip) instead of training")
    parser.add_argument("--noise-levels", type=float, nargs="+", default=[0.0], help="with --policy: noise stds")
    parser.add_argument("--no-progress-bar", action="store_true")
    _add_scripted_arguments(parser)
    args = parser.parse_args(argv)
    if args.out is None and args.minari_id is None:
        parser.error("give --out PATH, --minari-id ID, or both")
    progress = not args.no_progress_bar
    if (args.behaviour is None) == (args.steps is None):
        parser.error("give --steps (a behaviour agent or --policy) or --behaviour with --episodes, not both")
    if args.behaviour is not None and args.out is None:
        parser.error("--behaviour writes its resumable chunks beside the dataset file: give --out PATH")
    out = None if args.out is None else pathlib.Path(args.out)
    if out is not None and out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")
    if args.behaviour is not None:
        assert out is not None
        dataset = _collect_scripted(args, out, progress)
    elif args.policy is not None:
        dataset = rollout_policy(args.policy, args.env, args.steps, args.noise_levels, args.seed, progress_bar=progress)
    else:
        hyperparams: dict[str, Any] = {}
        if args.net_arch:
            hyperparams["policy_kwargs"] = dict(net_arch=args.net_arch)
        if args.learning_starts is not None:
            hyperparams["learning_starts"] = args.learning_starts
        hyperparams.update(_parse_hyperparams(args.hyperparams))
        dataset, _ = collect_replay(
            args.env, args.steps, args.algo, args.seed, args.action_noise, hyperparams, progress_bar=progress
        )
    stats = dataset.metadata["episode_returns"]
    summary = (
        f"{dataset.n_transitions} transitions, {dataset.n_episodes} episodes, return min/mean/max "
        f"{stats['min']:.1f}/{stats['mean']:.1f}/{stats['max']:.1f}"
    )
    if out is not None:
        if args.behaviour is None:  # a scripted collection has written its file from its chunks
            out.parent.mkdir(parents=True, exist_ok=True)
            dataset.save(out)
        print(f"wrote {out} ({out.stat().st_size / 2**20:.2f} MiB): {summary}")
    if args.minari_id is not None:
        from sb3_crr.datasets.minari_format import minari_store, write_minari

        write_minari(dataset, args.minari_id)  # with the env's spec: recover_environment() rebuilds it
        print(f"wrote Minari dataset {args.minari_id} into {minari_store()}: {summary}")
    return dataset


def _add_scripted_arguments(parser: argparse.ArgumentParser) -> None:
    from sb3_crr.datasets.scripted import BEHAVIOURS

    group = parser.add_argument_group("scripted behaviour, in resumable chunks (the locomotion tasks)")
    group.add_argument("--behaviour", choices=sorted(BEHAVIOURS), default=None, help="roll out this scripted behaviour")
    group.add_argument("--episodes", type=int, default=100, help="episodes to log")
    group.add_argument("--chunk-episodes", type=int, default=10, help="episodes per resumable chunk")
    group.add_argument("--max-episode-steps", type=int, default=None, help="cut episodes to this length")
    group.add_argument("--image-size", type=int, default=None, help="camera images of this size (locomotion)")


def _collect_scripted(args: argparse.Namespace, out: pathlib.Path, progress: bool) -> OfflineDataset:
    from sb3_crr.datasets.chunked import collect_scripted
    from sb3_crr.datasets.scripted import BEHAVIOURS

    env_kwargs: dict[str, Any] = {}
    if args.max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = args.max_episode_steps
    if args.image_size is not None:
        env_kwargs["image_size"] = args.image_size
    behaviour = BEHAVIOURS[args.behaviour]()
    return collect_scripted(args.env, behaviour, args.episodes, out, args.chunk_episodes, args.seed, env_kwargs, progress)
