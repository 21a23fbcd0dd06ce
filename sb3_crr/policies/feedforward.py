"""CRR's policy: a mixture-of-Gaussians actor, a categorical (or scalar) critic ensemble, and their targets."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_crr import losses
from sb3_crr.acting import ACTING_MODES, choose_actions
from sb3_crr.distributions import GaussianMixture
from sb3_crr.networks import PAPER, make_body
from sb3_crr.policies.base import PAPER_SUPPORT, NetArch, NormalizedModel, OfflinePolicy, critic_support
from sb3_crr.settings import check_count


class MixtureActor(NormalizedModel):
    """
    π(a|s): a mixture of ``n_components`` diagonal Gaussians, unsquashed (paper section 5).

    :param net_arch: hidden layers, or ``"paper"`` for the LayerNorm residual network
    :param n_components: mixture components (1: a plain Gaussian)
    :param init_std: the components' standard deviation at initialisation
    :param min_std: added to the softplus scale (paper: 1e-4)
    :param tanh_means: the components' means are tanh(μ) scaled to the action bounds, as d3rlpy's Gaussian
        locates itself; the paper's are unbounded (False). The Gaussians themselves stay unsquashed either way
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_components: int = 5,
        init_std: float = 0.5,
        min_std: float = 1e-4,
        tanh_means: bool = False,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        if not 0 < min_std < init_std:
            raise ValueError(f"the mixture needs 0 < min_std < init_std, got min_std={min_std}, init_std={init_std}")
        self.action_dim = int(np.prod(action_space.shape))
        self.n_components = check_count("n_components", n_components, hint=" (the mixture's Gaussians; 1: a plain Gaussian)")
        self.min_std = min_std
        self.tanh_means = tanh_means
        if tanh_means:
            low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ValueError(f"tanh_means needs finite action bounds, got low={low}, high={high}")
            # not saved: rebuilt from the action space, so models saved without tanh_means load unchanged
            self.register_buffer("action_center", th.as_tensor((high + low) / 2, dtype=th.float32), persistent=False)
            self.register_buffer("action_half_range", th.as_tensor((high - low) / 2, dtype=th.float32), persistent=False)
        self.body = self._make_body(features_dim, net_arch, activation_fn)
        hidden = self.body.output_dim
        self.logits = nn.Linear(hidden, n_components)
        self.means = nn.Linear(hidden, n_components * self.action_dim)
        self.scales = nn.Linear(hidden, n_components * self.action_dim)
        # Small initial weights (paper section 5): the initial policy is broad and centred, its components
        # distinguished only by their (small, random) mean weights.
        for layer in (self.logits, self.means, self.scales):
            nn.init.uniform_(layer.weight, -1e-2, 1e-2)
            nn.init.zeros_(layer.bias)
        nn.init.uniform_(self.means.bias, -0.1, 0.1)
        self.scale_offset = float(np.log(np.expm1(init_std - min_std)))  # softplus(offset) + min_std = init_std

    def _make_body(self, input_dim: int, net_arch: list[int] | str, activation_fn: type[nn.Module]) -> nn.Module:
        return make_body(input_dim, net_arch, activation_fn, torso_dim=300)

    def forward(self, obs: PyTorchObs) -> GaussianMixture:
        return self.distribution(self.features(obs))

    def distribution(self, features: th.Tensor) -> GaussianMixture:
        """:return: the policy at a batch of ``(N, features_dim)`` features (the part after the features extractor)."""
        hidden = self.body(features)
        shape = (-1, self.n_components, self.action_dim)
        # The heads' outputs in float32 (a no-op outside autocast): the mixture's softmax, scales and log-density
        # are computed in full precision whatever precision the layers ran in (sb3_crr.precision).
        stds = F.softplus(self.scales(hidden).float().view(shape) + self.scale_offset) + self.min_std
        means = self.means(hidden).float().view(shape)
        if self.tanh_means:
            means = self.action_center + self.action_half_range * th.tanh(means)
        if self.n_components == 1:
            # one Gaussian's weight is 1 whatever its logit (a softmax over one term): the logits head is not run
            logits = means.new_zeros(means.shape[:2])
        else:
            logits = self.logits(hidden).float()
        return GaussianMixture(logits, means, stds)


class DistributionalCritic(NormalizedModel):
    """
    An ensemble of ``n_critics`` critics Z(s, a), each categorical over ``n_atoms`` atoms on [v_min, v_max]
    (C51; paper section 3 and A.4.2), or scalar Q(s, a) when ``n_atoms == 1``.

    :param net_arch: hidden layers, or ``"paper"``
    :param n_atoms: atoms of the support (1: a scalar critic)
    :param v_min: lowest atom
    :param v_max: highest atom
    :param n_critics: ensemble size (the target uses the minimum over the ensemble)
    :param layer_norm: LayerNorm and tanh after the first layer (Acme's ``LayerNormMLP``, see ``make_body``)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_atoms: int = 21,
        v_min: float = PAPER_SUPPORT[0],
        v_max: float = PAPER_SUPPORT[1],
        n_critics: int = 1,
        layer_norm: bool = False,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        n_atoms, n_critics = check_count("n_atoms", n_atoms), check_count("n_critics", n_critics)
        if n_atoms > 1 and not v_max > v_min:
            raise ValueError(f"the critic's support needs v_max > v_min, got [{v_min}, {v_max}]")
        self.action_dim = int(np.prod(action_space.shape))
        self.n_atoms = n_atoms
        self.n_critics = n_critics
        self.register_buffer("support", th.linspace(v_min, v_max, n_atoms) if n_atoms > 1 else th.zeros(1))
        self.layer_norm = layer_norm
        self.q_networks = nn.ModuleList()
        for _ in range(n_critics):
            body = self._make_body(features_dim + self.action_dim, net_arch, activation_fn)
            self.q_networks.append(nn.Sequential(body, nn.Linear(body.output_dim, n_atoms)))

    def _make_body(self, input_dim: int, net_arch: list[int] | str, activation_fn: type[nn.Module]) -> nn.Module:
        return make_body(input_dim, net_arch, activation_fn, torso_dim=400, layer_norm=self.layer_norm)

    @property
    def distributional(self) -> bool:
        return self.n_atoms > 1

    def forward(self, obs: PyTorchObs, actions: th.Tensor, n_members: int | None = None) -> th.Tensor:
        """
        :param obs: a batch of ``B`` observations
        :param actions: ``(B, A)``, or ``(m, B, A)`` for m actions per observation (one batched call)
        :param n_members: run only the first ``n_members`` critics of the ensemble (None: all)
        :return: ``(n_critics, B, n_atoms)`` logits, or ``(n_critics, m, B, n_atoms)``
        """
        return self.head(self.features(obs), actions, n_members)

    def head(self, features: th.Tensor, actions: th.Tensor, n_members: int | None = None) -> th.Tensor:
        """
        The critic after its features extractor, so that one extraction serves several action batches.

        :param features: ``(*S, F)`` from :meth:`features` (``S``: ``(B,)``, or ``(T, B)`` for sequences)
        :param actions: ``(*S, A)`` or ``(m, *S, A)``
        :param n_members: run only the first ``n_members`` critics of the ensemble (None: all)
        :return: ``(n_critics, *S, n_atoms)`` or ``(n_critics, m, *S, n_atoms)`` logits (``n_members`` of them)
        """
        if actions.ndim == features.ndim + 1:
            features = features.expand(actions.shape[0], *features.shape)
        inputs = th.cat([features, actions], dim=-1)
        members = self.q_networks if n_members is None else self.q_networks[:n_members]
        # Logits in float32 (a no-op outside autocast): softmax, projection and losses run in full precision.
        if len(members) == 1:
            return members[0](inputs).float().unsqueeze(0)  # a view: no copy into a stacked tensor
        return th.stack([q_net(inputs).float() for q_net in members])

    def values(self, logits: th.Tensor) -> th.Tensor:
        """:return: the mean of each distribution: ``logits`` without its last dimension."""
        if not self.distributional:
            return logits.squeeze(-1)
        return (F.softmax(logits, dim=-1) * self.support).sum(dim=-1)

    def q_value(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: ``(B,)`` or ``(m, B)``: Q(s, a), the minimum over the ensemble of the distributions' means."""
        return self.values(self(obs, actions)).min(dim=0).values

    def td_target(self, next_obs: PyTorchObs, next_actions: th.Tensor, rewards: th.Tensor, discounts: th.Tensor) -> th.Tensor:
        """
        The policy-evaluation target r + γ Z(s', a') (section 3) of this (target) critic, without gradient.

        :param next_obs: the ``B`` next observations
        :param next_actions: ``(B, A)`` a' at each of them
        :param rewards: ``(B,)``
        :param discounts: ``(B,)`` γ^k (1 − terminal)
        :return: ``(B, n_atoms)`` projected probabilities (categorical) or ``(B,)`` values (scalar)
        """
        with th.no_grad():
            logits = self(next_obs, next_actions)  # (n_critics, B, n_atoms)
            if self.distributional:
                return losses.categorical_td_target(F.softmax(logits, dim=-1), rewards, discounts, self.support)
            return losses.scalar_td_target(logits.squeeze(-1), rewards, discounts)


class CRRPolicy(OfflinePolicy):
    """
    Actor, critic and their target copies, with one Adam optimiser each for actor and critic.

    :param observation_space: observation space
    :param action_space: a Box action space
    :param lr_schedule: learning rate schedule (the same for actor and critic, paper A.4.2)
    :param net_arch: hidden layers, shared by actor and critic (``[256, 256]`` by default), a dict
        ``dict(pi=[...], qf=[...])``, or ``"paper"`` for the paper's LayerNorm residual networks
    :param activation_fn: activation of the MLPs
    :param n_components: Gaussians in the policy's mixture (paper: 5; 1 gives a plain Gaussian)
    :param init_std: initial standard deviation of the components
    :param min_std: the components' scale floor, added to their softplus scale (paper: 1e-4)
    :param tanh_means: bound the components' means to the action bounds with tanh (d3rlpy's location); the paper's
        means are unbounded, their samples clipped
    :param n_atoms: atoms of the categorical critic (paper: 21; 1 gives a scalar critic trained with MSE)
    :param v_min: lowest atom; None (the default): the paper's 0, unless the paper's [0, 100] cannot hold the values
        the dataset's rewards imply (``sb3_crr.datasets.implied_support``), which the algorithm then sizes it to
    :param v_max: highest atom; None (the default): the paper's 100, or sized the same way
    :param n_critics: critics in the ensemble; the TD target uses the minimum
    :param critic_layer_norm: the critic's first layer is followed by LayerNorm and tanh (Acme's ``LayerNormMLP``;
        an MLP ``net_arch`` only: the paper's network has its own LayerNorm). ``CRR`` sets it (``DEFAULT_CRITIC_LAYER_NORM``)
        when ``policy_kwargs`` leaves it out and the critic is an MLP; a policy built on its own has none
    :param acting_mode: how ``predict(deterministic=True)`` acts, one of ``sb3_crr.acting.ACTING_MODES``
        (``predict(deterministic=False)`` samples the policy)
    :param cwp_beta: temperature of CWP's softmax over Q
    :param n_action_samples: m, the candidates CWP chooses among
    :param features_extractor_class: features extractor (actor and critic each get their own)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimiser (Adam)
    :param optimizer_kwargs: its keyword arguments (Adam gets ``fused=True`` unless ``fused`` or ``foreach`` is given)
    """

    trained_networks = ("actor", "critic")
    acting_modes: ClassVar[tuple[str, ...]] = tuple(ACTING_MODES)
    sampling_mode = "stochastic"
    support_from_rewards = True
    actor: MixtureActor
    critic: DistributionalCritic
    actor_target: MixtureActor
    critic_target: DistributionalCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: NetArch | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_components: int = 5,
        init_std: float = 0.5,
        min_std: float = 1e-4,
        tanh_means: bool = False,
        n_atoms: int = 21,
        v_min: float | None = None,
        v_max: float | None = None,
        n_critics: int = 1,
        critic_layer_norm: bool = False,
        acting_mode: str = "deterministic",
        cwp_beta: float = 1.0,
        n_action_samples: int = 4,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"{type(self).__name__} needs a continuous (Box) action space, got {action_space}; for Discrete "
                "actions use DiscreteCRRPolicy (CRR's MlpPolicy picks it)."
            )
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            [256, 256] if net_arch is None else net_arch,
            activation_fn,
            acting_mode,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )
        self.actor_kwargs = dict(
            net_arch=self.arch("pi"), n_components=n_components, init_std=init_std, min_std=min_std, tanh_means=tanh_means
        )
        if critic_layer_norm and self.arch("qf") == PAPER:
            raise ValueError(
                "critic_layer_norm=True is for an MLP critic; the paper's critic network (net_arch='paper') has its "
                "own LayerNorm: drop critic_layer_norm or give net_arch a list of layer sizes"
            )
        v_min, v_max = critic_support(v_min, v_max)
        self.critic_kwargs = dict(
            net_arch=self.arch("qf"),
            n_atoms=n_atoms,
            v_min=v_min,
            v_max=v_max,
            n_critics=n_critics,
            layer_norm=critic_layer_norm,
        )
        self.cwp_beta = cwp_beta
        self.n_action_samples = n_action_samples
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32))
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        self.actor = self.make_actor()
        self.critic = self.make_critic()
        self.actor_target = self.make_target(self.actor)
        self.critic_target = self.make_target(self.critic)
        self.actor.optimizer = self.make_optimizer(self.actor, lr_schedule)
        self.critic.optimizer = self.make_optimizer(self.critic, lr_schedule)

    def make_actor(self) -> MixtureActor:
        extractor = self.make_features_extractor()
        return MixtureActor(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            extractor,
            extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            **self.actor_kwargs,  # type: ignore[arg-type]
        )

    def make_critic(self) -> DistributionalCritic:
        extractor = self.make_features_extractor()
        return DistributionalCritic(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            extractor,
            extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            **self.critic_kwargs,  # type: ignore[arg-type]
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            n_components=self.actor_kwargs["n_components"],
            init_std=self.actor_kwargs["init_std"],
            min_std=self.actor_kwargs["min_std"],
            tanh_means=self.actor_kwargs["tanh_means"],
            n_atoms=self.critic_kwargs["n_atoms"],
            v_min=self.critic_kwargs["v_min"],
            v_max=self.critic_kwargs["v_max"],
            n_critics=self.critic_kwargs["n_critics"],
            critic_layer_norm=self.critic_kwargs["layer_norm"],
            cwp_beta=self.cwp_beta,
            n_action_samples=self.n_action_samples,
        )
        return data

    def clip_actions(self, actions: th.Tensor) -> th.Tensor:
        """Clip to the action bounds (paper section 5: the mixture is unsquashed, its samples are clipped)."""
        return th.clamp(actions, self.action_low, self.action_high)

    def act(self, observation: PyTorchObs, mode: str, greedy: bool = False) -> th.Tensor:
        """
        :param observation: a batch of observations (tensors)
        :param mode: one of ``sb3_crr.acting.ACTING_MODES``
        :param greedy: CWP takes its best candidate instead of sampling one (see ``choose_actions``)
        :return: ``(B, A)`` actions within the action bounds
        """
        return choose_actions(
            self.actor(observation),
            lambda candidates: self.critic.q_value(observation, candidates),
            mode,
            self.clip_actions,
            n_candidates=self.n_action_samples,
            beta=self.cwp_beta,
            greedy=greedy,
        )


MlpPolicy = CRRPolicy


class CnnPolicy(CRRPolicy):
    """CRRPolicy with a NatureCNN features extractor, for image observations."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputPolicy(CRRPolicy):
    """CRRPolicy with a CombinedExtractor, for Dict observations (e.g. goal-conditioned tasks)."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any
    ) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
