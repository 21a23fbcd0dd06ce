"""
What the policies of every offline algorithm share: observation normalisation by the dataset's statistics, the split
of ``net_arch`` between networks, one optimiser per trained network, frozen target copies, and ``predict`` with an
explicit acting mode.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

NetArch = list[int] | str | dict[str, list[int] | str]

#: The paper's support of the categorical critic (A.4.2: 21 atoms on [0, 100]): a policy's ``v_min`` and ``v_max``
#: when it is built with them unset and no dataset sized them (``OfflinePolicy.support_from_rewards``).
PAPER_SUPPORT = (0.0, 100.0)


def critic_support(v_min: float | None, v_max: float | None) -> tuple[float, float]:
    """:return: ``(v_min, v_max)``, each of :data:`PAPER_SUPPORT` where not given"""
    return PAPER_SUPPORT[0] if v_min is None else float(v_min), PAPER_SUPPORT[1] if v_max is None else float(v_max)


class ObservationNormalizer(nn.Module):
    """``(obs - mean) / std`` with statistics computed from the dataset; identity until they are set."""

    def __init__(self, observation_space: spaces.Space) -> None:
        super().__init__()
        shape = observation_space.shape if isinstance(observation_space, spaces.Box) else ()
        self.register_buffer("mean", th.zeros(shape))
        self.register_buffer("std", th.ones(shape))
        self.register_buffer("enabled", th.tensor(False))
        # A host copy of ``enabled`` (the buffer is what is saved): reading the buffer in forward would be a
        # device-host sync in every forward pass of the train step.
        self._enabled = False

    def set_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.std.copy_(th.as_tensor(std, dtype=th.float32))
        self.enabled.fill_(True)
        self._enabled = True

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._enabled = bool(self.enabled)

    def forward(self, obs: PyTorchObs) -> PyTorchObs:
        if isinstance(obs, dict) or not self._enabled:
            return obs
        return (obs - self.mean) / self.std


class NormalizedModel(BaseModel):
    """A features extractor with the dataset's observation normalisation in front of it."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        features_extractor: BaseFeaturesExtractor | None,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.normalizer = ObservationNormalizer(observation_space)

    def features(self, obs: PyTorchObs) -> th.Tensor:
        return self.extract_features(self.normalizer(obs), self.features_extractor)


#: The smallest frame side SB3's NatureCNN takes: 8x8 stride 4, then 4x4 stride 2, then 3x3 (36 → 8 → 3 → 1).
NATURE_CNN_MIN_SIZE = 36


def _frame_size(space: spaces.Box) -> tuple[int, int]:
    """:return: ``(height, width)`` of an image space, channel-first or channel-last"""
    shape = space.shape
    return (shape[1], shape[2]) if is_image_space_channels_first(space) else (shape[0], shape[1])


class OfflinePolicy(BasePolicy):
    """
    The networks of an offline algorithm, their frozen target copies and one optimiser per trained network.

    A subclass names its trained networks in ``trained_networks`` and its acting modes in ``acting_modes``, builds
    the networks in ``_build`` (with :meth:`make_optimizer` and :meth:`make_target`) and acts in :meth:`act`.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden layers shared by every network, or a dict of them by network (its keys: the subclass's)
    :param activation_fn: activation of the MLPs
    :param acting_mode: how ``predict(deterministic=True)`` acts, one of ``acting_modes``
    :param features_extractor_class: features extractor (each network gets its own)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimiser (Adam)
    :param optimizer_kwargs: its keyword arguments (Adam gets ``fused=True`` unless ``fused`` or ``foreach`` is given)
    """

    #: the networks that have an optimiser and are put in training mode by ``set_training_mode``
    trained_networks: ClassVar[tuple[str, ...]] = ()
    #: the modes :meth:`act` understands (names and meanings: ``sb3_crr.acting.ACTING_MODES``)
    acting_modes: ClassVar[tuple[str, ...]] = ("deterministic",)
    #: the mode of ``predict(deterministic=False)``
    sampling_mode: ClassVar[str] = "deterministic"
    #: whether the policy takes a categorical critic's ``v_min`` and ``v_max`` that, left None, the algorithm sizes
    #: to the dataset's rewards before building it (``OfflineAlgorithm``)
    support_from_rewards: ClassVar[bool] = False

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: NetArch,
        activation_fn: type[nn.Module] = nn.ReLU,
        acting_mode: str = "deterministic",
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=False,
            normalize_images=normalize_images,
        )
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.acting_mode = self.check_mode(acting_mode)

    def arch(self, network: str) -> list[int] | str:
        """:return: the hidden layers of ``network`` (a key of a ``net_arch`` dict, or the shared list)."""
        if not isinstance(self.net_arch, dict):
            return self.net_arch
        if network not in self.net_arch:
            raise ValueError(f"net_arch: the dict needs a {network!r} entry for {type(self).__name__}, got {self.net_arch}")
        return self.net_arch[network]

    def check_mode(self, mode: str) -> str:
        """:return: ``mode`` if this policy acts in it; a ``ValueError`` naming the modes it has otherwise."""
        if mode not in self.acting_modes:
            raise ValueError(f"acting mode must be one of {list(self.acting_modes)} for {type(self).__name__}, got {mode!r}")
        return mode

    def make_features_extractor(self) -> BaseFeaturesExtractor:
        """SB3's, refusing frames too small for SB3's NatureCNN (``CnnPolicy``'s default) with the fix."""
        if self.features_extractor_class in (NatureCNN, CombinedExtractor):
            subspaces = (
                self.observation_space.spaces
                if isinstance(self.observation_space, spaces.Dict)
                else {"": self.observation_space}
            )
            for key, space in subspaces.items():
                if is_image_space(space, check_channels=False) and min(_frame_size(space)) < NATURE_CNN_MIN_SIZE:
                    where = f"observation[{key!r}]" if key else "observation"
                    raise ValueError(
                        f"{where}: frames of {_frame_size(space)} pixels are smaller than SB3's NatureCNN takes "
                        f"({NATURE_CNN_MIN_SIZE}x{NATURE_CNN_MIN_SIZE}, its three strided convolutions); use "
                        "policy_kwargs=dict(features_extractor_class=sb3_crr.encoders.PixelEncoder), which takes "
                        "frames of any size, or larger frames."
                    )
        return super().make_features_extractor()

    def make_optimizer(self, module: nn.Module, lr_schedule: Schedule) -> th.optim.Optimizer:
        """:return: the optimiser of ``module``'s parameters."""
        optimizer_kwargs = self.optimizer_kwargs
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(optimizer_kwargs):
            # One fused kernel per step instead of a dozen ops per parameter: about 3x faster than the default
            # for-loop Adam on CPU (95 vs 270 us for a 256x256 critic). The same update rule; only the
            # floating-point evaluation order differs.
            optimizer_kwargs = {**optimizer_kwargs, "fused": True}
        return self.optimizer_class(module.parameters(), lr=lr_schedule(1), **optimizer_kwargs)

    @staticmethod
    def make_target(module: BaseModel) -> Any:
        """:return: a frozen copy of ``module``, updated only by the algorithm's target updates."""
        target = copy.deepcopy(module)
        target.set_training_mode(False)
        target.requires_grad_(False)
        return target

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            acting_mode=self.acting_mode,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
        )
        return data

    def _normalizers(self) -> list[ObservationNormalizer]:
        return [module for module in self.modules() if isinstance(module, ObservationNormalizer)]

    def set_observation_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Normalise observations by the dataset's statistics in every network (saved with the model)."""
        for normalizer in self._normalizers():
            normalizer.set_statistics(mean, std)

    def observation_statistics_set(self) -> bool:
        """Whether the networks normalise observations by the dataset's statistics."""
        return all(bool(normalizer.enabled) for normalizer in self._normalizers())

    def act(self, observation: PyTorchObs, mode: str, greedy: bool = False) -> th.Tensor:
        """
        :param observation: a batch of observations (tensors)
        :param mode: one of ``acting_modes``
        :param greedy: act without randomness where the mode allows it (an exported policy)
        :return: the actions under acting ``mode``
        """
        raise NotImplementedError

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self.act(observation, self.acting_mode if deterministic else self.sampling_mode)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        mode: str | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``, with the acting mode as an explicit choice.

        :param observation: the observation (one, or a batch from a VecEnv)
        :param state: unused (no memory): returned as it is
        :param episode_start: unused
        :param deterministic: ``True``: act by the policy's ``acting_mode``; ``False``: by its ``sampling_mode``
        :param mode: act by this mode instead (one of ``acting_modes``); overrides ``deterministic``
        :return: the actions and ``state``
        """
        mode = self.check_mode(mode) if mode is not None else (self.acting_mode if deterministic else self.sampling_mode)
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        check_finite_observations(obs_tensor)
        with th.no_grad():
            actions = self.act(obs_tensor, mode).cpu().numpy().reshape((-1, *self.action_space.shape))
        return (actions if vectorized_env else actions.squeeze(axis=0)), state

    def set_training_mode(self, mode: bool) -> None:
        for name in self.trained_networks:
            getattr(self, name).set_training_mode(mode)
        self.training = mode


def check_finite_observations(observations: PyTorchObs) -> None:
    """:raise ValueError: a float observation holds NaN or inf (its action would be NaN or arbitrary), naming where"""
    items = observations.items() if isinstance(observations, dict) else [("observation", observations)]
    for name, tensor in items:
        if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
            rows = (~th.isfinite(tensor)).reshape(len(tensor), -1).any(dim=1).nonzero().flatten().tolist()
            where = "observation" if not isinstance(observations, dict) else f"observation[{name!r}]"
            raise ValueError(
                f"{where}: NaN or inf in the observation(s) at batch rows {rows[:5]}; a policy cannot act on them. "
                "Check the env or its preprocessing (e.g. a wrapper that divides by zero)."
            )
