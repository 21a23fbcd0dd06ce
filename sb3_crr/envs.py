"""
Environments: dm-control through shimmy and gymnasium-robotics, with observations in the policies' layout (flat
float32 vectors for ``MlpPolicy``, Dicts one level deep with float32 arrays for ``MultiInputPolicy``).
"""

from __future__ import annotations

import contextlib
import io
import json
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.preprocessing import is_image_space

from sb3_crr.observations import flatten_dict_observation, is_policy_layout, policy_space

if TYPE_CHECKING:
    from sb3_crr.datasets import OfflineDataset

DM_CONTROL = "dm_control/"


class Float32FlatObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Flatten a (possibly Dict) observation into one ``float32`` vector, as an MLP policy wants it."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)  # the env spec then names this wrapper (Minari recovers it)
        gym.ObservationWrapper.__init__(self, env)
        flat = spaces.flatten_space(env.observation_space)
        assert isinstance(flat, spaces.Box)
        self.observation_space = spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32), dtype=np.float32)

    def observation(self, observation: Any) -> np.ndarray:
        flat = spaces.flatten(self.env.observation_space, observation)
        assert isinstance(flat, np.ndarray)  # Box and Dict spaces (the ones wrapped) flatten to an array
        return flat.astype(np.float32)


class Float32Observation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """
    Keep the observation's structure for ``MultiInputPolicy``: floating arrays become float32, and a Dict inside
    the Dict (Franka Kitchen's goals) becomes keys ``"outer/inner"`` (see ``sb3_crr.observations``).
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.observation_space = policy_space(env.observation_space)

    def observation(self, observation: Any) -> Any:
        if isinstance(self.observation_space, spaces.Dict):
            leaves = flatten_dict_observation(observation)
            return {key: np.asarray(leaves[key], dtype=space.dtype) for key, space in self.observation_space.spaces.items()}
        return np.asarray(observation, dtype=self.observation_space.dtype)


def dm_control_env(dm_control_id: str, **kwargs: Any) -> gym.Env:
    """
    A module-level entry point for shimmy's dm-control envs. Shimmy registers its ids with a ``functools.partial``,
    which an ``EnvSpec`` cannot write to JSON; the specs of ``make_env``'s dm-control envs name this function
    instead, so Minari's ``recover_environment`` (and ``gym.make(spec)``) rebuild them.

    :param dm_control_id: shimmy's id, e.g. ``"dm_control/cartpole-swingup-v0"``
    :param kwargs: passed to shimmy's constructor (``render_mode``, ``task_kwargs``, ...)
    :return: the env, without gymnasium's standard wrappers (``gym.make`` adds them)
    """
    from sb3_crr.headless import choose_headless_gl

    choose_headless_gl()  # before shimmy imports dm-control, which picks its GL backend at import
    import shimmy

    gym.register_envs(shimmy)
    creator = gym.spec(dm_control_id).entry_point
    assert callable(creator), f"{dm_control_id}: shimmy registers a callable entry point"
    return creator(**kwargs)


def register_robotics() -> bool:
    """
    Register gymnasium-robotics' envs in gymnasium's registry, if it is installed.

    Its import prints a notice on stderr that the Adroit ``...Dense-v1`` rewards changed in its release 1.2.1 (see
    README, "Robotics"); that notice is kept off stderr, where it would read as an error of our commands.

    :return: whether gymnasium-robotics is installed
    """
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics
    except ImportError:
        return False
    gym.register_envs(gymnasium_robotics)
    return True


def env_spec(env_id: str) -> EnvSpec:
    """
    The spec ``make_env`` builds ``env_id`` from. ``dm_control/...`` ids get a spec that names
    :func:`dm_control_env`; gymnasium-robotics is registered on first use, when ``env_id`` is not registered otherwise.

    :param env_id: a gymnasium id
    :return: its spec, writable to JSON when its entry point is a string
    """
    if env_id.startswith(DM_CONTROL):
        import shimmy

        gym.register_envs(shimmy)
        registered = gym.spec(env_id)
        return EnvSpec(
            id=env_id,
            entry_point=f"{__name__}:dm_control_env",
            max_episode_steps=registered.max_episode_steps,
            nondeterministic=registered.nondeterministic,
            kwargs={"dm_control_id": env_id, **registered.kwargs},
        )
    try:
        return gym.spec(env_id)
    except gym.error.UnregisteredEnv as error:
        if not register_robotics():
            raise gym.error.NameNotFound(
                f"{error} If {env_id!r} is a gymnasium-robotics env (Fetch, Adroit, mazes, Franka Kitchen), install "
                'it: `pip install "sb3-crr[robotics]"`.'
            ) from error
        return gym.spec(env_id)


def policy_observations(env: gym.Env, flatten: bool = True) -> gym.Env:
    """
    Wrap ``env`` so that its observations are in the policies' layout; an env already in it is returned as it is.

    :param env: the env
    :param flatten: one flat float32 vector (``MlpPolicy``); False keeps Dicts (one level deep) for ``MultiInputPolicy``.
        Image observations (a uint8 Box) stay images either way, for ``CnnPolicy``
    :return: the env, wrapped when needed
    """
    space = env.observation_space
    if isinstance(space, spaces.Box) and is_image_space(space, check_channels=False):
        return env  # SB3 transposes them to channel-first itself (VecTransposeImage)
    if flatten and (isinstance(space, spaces.Dict) or space.dtype != np.float32):
        if isinstance(space, (spaces.Dict, spaces.Box)):
            return Float32FlatObservation(env)
    if not flatten and not is_policy_layout(space):
        return Float32Observation(env)
    return env


def make_env(env_id: str, flatten: bool = True, **kwargs: Any) -> gym.Env:
    """
    Make a gymnasium env: ``dm_control/...`` ids from shimmy, gymnasium-robotics ids registered when first used.

    :param env_id: e.g. ``"dm_control/cartpole-swingup-v0"``, ``"FetchPush-v4"``
    :param flatten: flatten observations into one float32 vector (for ``MlpPolicy``); False keeps Dict observations
        (nested Dicts flattened one level into ``key/subkey``, float32 arrays) for ``MultiInputPolicy``
    :param kwargs: passed to ``gym.make``
    :return: the env
    """
    from sb3_crr.headless import choose_headless_gl
    from sb3_crr.locomotion import LOCOMOTION_IDS, make_locomotion_env

    if env_id in LOCOMOTION_IDS:  # egocentric cameras, Dict observations: sb3_crr.locomotion
        return make_locomotion_env(env_id, **kwargs)  # its observation options are its own (not flatten)

    choose_headless_gl()  # before shimmy imports dm-control, which picks its GL backend at import
    return policy_observations(gym.make(env_spec(env_id), **kwargs), flatten)


def env_for_dataset(dataset: OfflineDataset, eval_env: bool = False) -> gym.Env | None:
    """
    The env a dataset was logged on, with observations in the dataset's layout (flat, or a Dict for
    ``MultiInputPolicy``): from the env spec a Minari dataset carries (``metadata["env_spec"]``, or
    ``metadata["eval_env_spec"]`` with ``eval_env=True`` when the dataset has one), else from the card's
    ``env_id`` and ``env_kwargs`` (written by ``collect``).

    :param dataset: the dataset
    :param eval_env: the env meant for evaluation, where the dataset names one
    :return: the env, or None when the dataset names no env
    """
    metadata = dataset.metadata
    flatten = not isinstance(dataset.observation_space, spaces.Dict)
    spec = (metadata.get("eval_env_spec") if eval_env else None) or metadata.get("env_spec")
    if spec:
        # a string entry point is imported by gym.make: no registration is needed
        return policy_observations(gym.make(EnvSpec.from_json(spec if isinstance(spec, str) else json.dumps(spec))), flatten)
    if metadata.get("env_id"):
        return make_env(metadata["env_id"], flatten=flatten, **(metadata.get("env_kwargs") or {}))
    return None
