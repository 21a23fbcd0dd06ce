"""
BCQ's policy (Fujimoto et al., ICML 2019): a conditional VAE of the data's actions, a perturbation network, a pair
of critics and the targets of the last two. Sizes are the authors' (github.com/sfujim/BCQ, continuous_BCQ/BCQ.py):
VAE 750-750 with a latent of twice the action dimension, actor and critics 400-300.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_crr.networks import make_body
from sb3_crr.policies.base import NetArch, NormalizedModel, OfflinePolicy
from sb3_crr.policies.feedforward import DistributionalCritic
from sb3_crr.settings import check_count, check_real

BCQ_NET_ARCH: dict[str, list[int] | str] = {"vae": [750, 750], "pi": [400, 300], "qf": [400, 300]}


class _BoundedModel(NormalizedModel):
    """A model whose outputs live within the action bounds."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box, *args: Any) -> None:
        super().__init__(observation_space, action_space, *args)
        self.action_dim = int(np.prod(action_space.shape))
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32))

    def to_bounds(self, unit: th.Tensor) -> th.Tensor:
        """:return: ``unit`` in [-1, 1] mapped linearly onto the action bounds."""
        return self.action_low + 0.5 * (unit + 1.0) * (self.action_high - self.action_low)

    def _with_features(self, obs: PyTorchObs, inputs: th.Tensor) -> th.Tensor:
        """:return: the observation features concatenated with ``inputs`` ``(B, d)`` or ``(m, B, d)``."""
        features = self.features(obs)
        if inputs.ndim == 3:
            features = features.expand(inputs.shape[0], *features.shape)
        return th.cat([features, inputs], dim=-1)


class ActionVAE(_BoundedModel):
    """
    The generative model G(a|s) of the data's actions: an encoder E(s, a) → N(μ, σ) and a decoder D(s, z) → a.

    :param net_arch: hidden layers of the encoder and of the decoder (authors: 750-750)
    :param latent_dim: the latent's dimension (authors: twice the action dimension)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        latent_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        self.latent_dim = latent_dim
        self.encoder = make_body(features_dim + self.action_dim, net_arch, activation_fn)
        self.mean = nn.Linear(self.encoder.output_dim, latent_dim)
        self.log_std = nn.Linear(self.encoder.output_dim, latent_dim)
        decoder = make_body(features_dim + latent_dim, net_arch, activation_fn)
        self.decoder = nn.Sequential(decoder, nn.Linear(decoder.output_dim, self.action_dim), nn.Tanh())

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:return: the ``(B, A)`` reconstruction of ``actions`` through a sampled latent, and its ``(B, Z)`` mean and std."""
        features = self.features(obs)
        hidden = self.encoder(th.cat([features, actions], dim=-1))
        mean = self.mean(hidden).float()  # the KL term in float32, under autocast too
        std = self.log_std(hidden).float().clamp(-4.0, 15.0).exp()  # the authors' clamp, for numerical stability
        latent = mean + std * th.randn_like(std)
        return self.to_bounds(self.decoder(th.cat([features, latent], dim=-1))), mean, std

    def decode(self, obs: PyTorchObs, n: int) -> th.Tensor:
        """
        :return: ``(n, B, A)`` actions of the model, from latents drawn from N(0, 1) clipped to [-0.5, 0.5] (the
            authors' clipping: it keeps the samples near the modes of the data)
        """
        features = self.features(obs)
        latent = th.randn((n, features.shape[0], self.latent_dim), device=features.device).clamp(-0.5, 0.5)
        inputs = th.cat([features.expand(n, *features.shape), latent], dim=-1)
        return self.to_bounds(self.decoder(inputs))


class PerturbationActor(_BoundedModel):
    """
    ξ_φ(s, a, Φ): moves an action by at most Φ times the half-range of the bounds, then clips to the bounds.

    :param net_arch: hidden layers (authors: 400-300)
    :param phi: Φ (authors: 0.05)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        phi: float = 0.05,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        self.phi = phi
        body = make_body(features_dim + self.action_dim, net_arch, activation_fn)
        self.net = nn.Sequential(body, nn.Linear(body.output_dim, self.action_dim), nn.Tanh())

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:param actions: ``(B, A)`` or ``(m, B, A)``; :return: the perturbed actions, the same shape."""
        half_range = 0.5 * (self.action_high - self.action_low)
        perturbation = self.phi * half_range * self.net(self._with_features(obs, actions))
        return th.clamp(actions + perturbation, self.action_low, self.action_high)


class BCQPolicy(OfflinePolicy):
    """
    VAE, perturbation actor, twin critics and the targets of actor and critics.

    :param observation_space: observation space
    :param action_space: a bounded Box action space
    :param lr_schedule: learning rate schedule (VAE, actor and critics: the authors use 1e-3 for all)
    :param net_arch: a dict ``dict(vae=[...], pi=[...], qf=[...])`` (default: the authors' 750-750, 400-300 and
        400-300), or one list for all three
    :param activation_fn: activation of the MLPs (ReLU)
    :param phi: Φ, the largest perturbation as a fraction of the half-range of the bounds (authors: 0.05)
    :param n_critics: critics (BCQ: 2, scalar)
    :param n_acting_samples: actions drawn from the VAE and perturbed when acting; the highest-valued one is taken
        (authors: 100)
    :param acting_mode: ``"deterministic"`` (the authors' action selection, the only mode)
    :param features_extractor_class: features extractor (each network gets its own)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimiser (Adam)
    :param optimizer_kwargs: its keyword arguments
    """

    trained_networks = ("vae", "actor", "critic")
    vae: ActionVAE
    actor: PerturbationActor
    critic: DistributionalCritic
    actor_target: PerturbationActor
    critic_target: DistributionalCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: NetArch | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        phi: float = 0.05,
        n_critics: int = 2,
        n_acting_samples: int = 100,
        acting_mode: str = "deterministic",
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Box) or not np.isfinite(np.r_[action_space.low, action_space.high]).all():
            raise ValueError(f"BCQ needs a bounded Box action space (its VAE decodes into the bounds), got {action_space}")
        check_real("phi", phi, 0.0, high_open=True)
        n_critics, n_acting_samples = check_count("n_critics", n_critics), check_count("n_acting_samples", n_acting_samples)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            dict(BCQ_NET_ARCH) if net_arch is None else net_arch,
            activation_fn,
            acting_mode,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )
        self.phi = phi
        self.n_critics = n_critics
        self.n_acting_samples = n_acting_samples
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        spaces_ = (self.observation_space, self.action_space)
        common = dict(activation_fn=self.activation_fn, normalize_images=self.normalize_images)
        extractor = self.make_features_extractor()
        latent_dim = 2 * int(np.prod(self.action_space.shape))
        self.vae = ActionVAE(*spaces_, extractor, extractor.features_dim, self.arch("vae"), latent_dim, **common)
        extractor = self.make_features_extractor()
        self.actor = PerturbationActor(*spaces_, extractor, extractor.features_dim, self.arch("pi"), self.phi, **common)
        extractor = self.make_features_extractor()
        self.critic = DistributionalCritic(
            *spaces_, extractor, extractor.features_dim, self.arch("qf"), n_atoms=1, n_critics=self.n_critics, **common
        )
        self.actor_target = self.make_target(self.actor)
        self.critic_target = self.make_target(self.critic)
        for network in (self.vae, self.actor, self.critic):
            network.optimizer = self.make_optimizer(network, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(phi=self.phi, n_critics=self.n_critics, n_acting_samples=self.n_acting_samples)
        return data

    def act(self, observation: PyTorchObs, mode: str, greedy: bool = False) -> th.Tensor:
        """
        The authors' action selection: ``n_acting_samples`` actions of the VAE, perturbed, and the one the first
        critic values most.

        :param greedy: not available: the candidates are random draws of the VAE's latent
        :return: ``(B, A)`` actions within the bounds
        """
        self.check_mode(mode)
        if greedy:
            raise ValueError("BCQ acts on random draws of its VAE's latent: it has no action without randomness to export")
        candidates = self.actor(observation, self.vae.decode(observation, self.n_acting_samples))  # (n, B, A)
        q = self.critic.values(self.critic(observation, candidates, n_members=1))[0]  # (n, B): the first critic
        return candidates[q.argmax(dim=0), th.arange(candidates.shape[1], device=candidates.device)]


class BCQCnnPolicy(BCQPolicy):
    """BCQPolicy with a NatureCNN features extractor, for image observations."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class BCQMultiInputPolicy(BCQPolicy):
    """BCQPolicy with a CombinedExtractor, for Dict observations."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any
    ) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
