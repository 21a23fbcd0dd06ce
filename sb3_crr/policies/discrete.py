"""
CRR's policy for Discrete actions: a categorical actor, a critic Q(s, ·) over all actions (categorical per action,
or scalar), and their targets. CRR's ``MlpPolicy`` (and ``CnnPolicy``, ``MultiInputPolicy``) pick it for a
Discrete action space.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_crr import losses
from sb3_crr.acting import ACTING_MODES, choose_discrete_actions
from sb3_crr.distributions import Categorical
from sb3_crr.networks import make_body
from sb3_crr.policies.base import PAPER_SUPPORT, NetArch, NormalizedModel, OfflinePolicy, critic_support
from sb3_crr.settings import check_count


class CategoricalActor(NormalizedModel):
    """
    π(a|s) over ``n`` actions: the body and a linear layer of logits, initialised small (a near-uniform start).

    :param net_arch: hidden layers, or ``"paper"``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        self.body = make_body(features_dim, net_arch, activation_fn, torso_dim=300)
        self.logits = nn.Linear(self.body.output_dim, int(action_space.n))
        nn.init.uniform_(self.logits.weight, -1e-2, 1e-2)
        nn.init.zeros_(self.logits.bias)

    def forward(self, obs: PyTorchObs) -> Categorical:
        return Categorical(self.logits(self.body(self.features(obs))).float())  # float32 under autocast too


class DiscreteCritic(NormalizedModel):
    """
    An ensemble of ``n_critics`` critics Z(s, ·) over all actions at once, each categorical over ``n_atoms`` atoms
    on [v_min, v_max], or scalar Q(s, ·) when ``n_atoms == 1``.

    :param net_arch: hidden layers, or ``"paper"``
    :param n_atoms: atoms of the support (1: a scalar critic)
    :param v_min: lowest atom
    :param v_max: highest atom
    :param n_critics: ensemble size (the target uses the member with the lowest mean)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_atoms: int = 21,
        v_min: float = PAPER_SUPPORT[0],
        v_max: float = PAPER_SUPPORT[1],
        n_critics: int = 1,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, normalize_images)
        n_atoms, n_critics = check_count("n_atoms", n_atoms), check_count("n_critics", n_critics)
        if n_atoms > 1 and not v_max > v_min:
            raise ValueError(f"the critic's support needs v_max > v_min, got [{v_min}, {v_max}]")
        self.n_actions = int(action_space.n)
        self.n_atoms = n_atoms
        self.n_critics = n_critics
        self.register_buffer("support", th.linspace(v_min, v_max, n_atoms) if n_atoms > 1 else th.zeros(1))
        self.q_networks = nn.ModuleList()
        for _ in range(n_critics):
            body = make_body(features_dim, net_arch, activation_fn, torso_dim=400)
            self.q_networks.append(nn.Sequential(body, nn.Linear(body.output_dim, self.n_actions * n_atoms)))

    @property
    def distributional(self) -> bool:
        return self.n_atoms > 1

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """:return: ``(n_critics, B, n_actions, n_atoms)`` logits of every action."""
        features = self.features(obs)
        shape = (features.shape[0], self.n_actions, self.n_atoms)
        return th.stack([q_net(features).float().view(shape) for q_net in self.q_networks])  # float32 under autocast too

    def values(self, logits: th.Tensor) -> th.Tensor:
        """:return: the mean of each distribution: ``logits`` without its last dimension."""
        if not self.distributional:
            return logits.squeeze(-1)
        return (F.softmax(logits, dim=-1) * self.support).sum(dim=-1)

    def q_values(self, obs: PyTorchObs) -> th.Tensor:
        """:return: ``(B, n_actions)`` Q(s, ·), the minimum over the ensemble of the distributions' means."""
        return self.values(self(obs)).min(dim=0).values

    def td_target(self, next_obs: PyTorchObs, next_probs: th.Tensor, rewards: th.Tensor, discounts: th.Tensor) -> th.Tensor:
        """
        The policy-evaluation target r + γ Z(s', a'), a' ~ π(·|s'), with the exact expectation over a': the mixture
        Σ_a' π(a'|s') Z(s', a') (categorical) or Σ_a' π(a'|s') Q(s', a') (scalar), without gradient.

        :param next_obs: the ``B`` next observations
        :param next_probs: ``(B, n_actions)`` π(·|s')
        :param rewards: ``(B,)``
        :param discounts: ``(B,)`` γ^k (1 − terminal)
        :return: ``(B, n_atoms)`` projected probabilities (categorical) or ``(B,)`` values (scalar)
        """
        with th.no_grad():
            logits = self(next_obs)  # (n_critics, B, n_actions, n_atoms)
            if self.distributional:
                mixture = (F.softmax(logits, dim=-1) * next_probs[None, :, :, None]).sum(dim=2)  # (n_critics, B, n_atoms)
                return losses.categorical_td_target(mixture, rewards, discounts, self.support)
            return losses.scalar_td_target((logits.squeeze(-1) * next_probs).sum(dim=-1), rewards, discounts)


class DiscreteCRRPolicy(OfflinePolicy):
    """
    CRR's policy for Discrete actions: the categorical actor, the critic over all actions and their targets, one
    Adam optimiser each for actor and critic. Its acting modes are :data:`sb3_crr.acting.DISCRETE_ACTING_MODES`.

    :param observation_space: observation space
    :param action_space: a Discrete action space (at least 2 actions)
    :param lr_schedule: learning rate schedule (the same for actor and critic)
    :param net_arch: hidden layers, shared by actor and critic (``[256, 256]`` by default), a dict
        ``dict(pi=[...], qf=[...])``, or ``"paper"``
    :param activation_fn: activation of the MLPs
    :param n_atoms: atoms of each action's categorical critic (1: a scalar critic)
    :param v_min: lowest atom; None (the default): the paper's 0, unless the paper's [0, 100] cannot hold the values
        the dataset's rewards imply (``sb3_crr.datasets.implied_support``), which the algorithm then sizes it to
    :param v_max: highest atom; None (the default): the paper's 100, or sized the same way
    :param n_critics: critics in the ensemble
    :param acting_mode: how ``predict(deterministic=True)`` acts (``predict(deterministic=False)`` samples π)
    :param cwp_beta: temperature of CWP's softmax over Q
    :param n_action_samples: m, the samples of π that ``cwp_stochastic`` chooses among
    :param features_extractor_class: features extractor (actor and critic each get their own)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimiser (Adam)
    :param optimizer_kwargs: its keyword arguments
    """

    trained_networks = ("actor", "critic")
    acting_modes: ClassVar[tuple[str, ...]] = tuple(ACTING_MODES)
    sampling_mode = "stochastic"
    support_from_rewards = True
    actor: CategoricalActor
    critic: DiscreteCritic
    actor_target: CategoricalActor
    critic_target: DiscreteCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: NetArch | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_atoms: int = 21,
        v_min: float | None = None,
        v_max: float | None = None,
        n_critics: int = 1,
        acting_mode: str = "deterministic",
        cwp_beta: float = 1.0,
        n_action_samples: int = 4,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Discrete) or action_space.n < 2 or action_space.start != 0:
            raise ValueError(f"{type(self).__name__} needs a Discrete(n >= 2) action space starting at 0, got {action_space}")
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
        v_min, v_max = critic_support(v_min, v_max)
        self.critic_kwargs = dict(n_atoms=n_atoms, v_min=v_min, v_max=v_max, n_critics=n_critics)
        self.cwp_beta = cwp_beta
        self.n_action_samples = n_action_samples
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        common = dict(activation_fn=self.activation_fn, normalize_images=self.normalize_images)
        spaces_ = (self.observation_space, self.action_space)
        extractor = self.make_features_extractor()
        self.actor = CategoricalActor(*spaces_, extractor, extractor.features_dim, self.arch("pi"), **common)
        extractor = self.make_features_extractor()
        self.critic = DiscreteCritic(
            *spaces_, extractor, extractor.features_dim, self.arch("qf"), **common, **self.critic_kwargs
        )
        self.actor_target = self.make_target(self.actor)
        self.critic_target = self.make_target(self.critic)
        self.actor.optimizer = self.make_optimizer(self.actor, lr_schedule)
        self.critic.optimizer = self.make_optimizer(self.critic, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.critic_kwargs, cwp_beta=self.cwp_beta, n_action_samples=self.n_action_samples)
        return data

    def act(self, observation: PyTorchObs, mode: str, greedy: bool = False) -> th.Tensor:
        """
        :param observation: a batch of observations (tensors)
        :param mode: one of ``acting_modes`` (their meanings here: ``sb3_crr.acting.DISCRETE_ACTING_MODES``)
        :param greedy: CWP takes its best candidate instead of sampling one
        :return: ``(B,)`` int64 actions
        """
        return choose_discrete_actions(
            self.actor(observation),
            lambda: self.critic.q_values(observation),
            mode,
            n_candidates=self.n_action_samples,
            beta=self.cwp_beta,
            greedy=greedy,
        )


class DiscreteCnnPolicy(DiscreteCRRPolicy):
    """DiscreteCRRPolicy with a NatureCNN features extractor, for image observations."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class DiscreteMultiInputPolicy(DiscreteCRRPolicy):
    """DiscreteCRRPolicy with a CombinedExtractor, for Dict observations."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any
    ) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
