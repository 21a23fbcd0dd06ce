"""
Recurrent CRR's policies (RCRR, paper section 5): the actor and the critic read the observation history through an
LSTM; ``MlpLstmPolicy``, ``CnnLstmPolicy`` and ``MultiInputLstmPolicy``.

Layout (sb3-contrib's ``RecurrentPPO`` conventions): features extractor → LSTM → ``net_arch`` → heads, sequences
time-major ``(T, B, ...)``, a state ``(h, c)`` of ``(n_lstm_layers, B, lstm_hidden_size)`` per LSTM. With
``net_arch="paper"`` each network is the paper's torso and neck, 2 x LSTM(1024), then the heads (the layout of
DeepMind's reference networks).

One difference from the reference, for speed: its critic feeds the action into its LSTM, so its state follows the
dataset's actions; here the critic's LSTM reads the observations and the action joins after it (as in Ni et al.
2022, "Recurrent model-free RL can be a strong baseline for many POMDPs"). A whole window is then one fused LSTM
call, and the dataset action, the m advantage samples and the target sample all go through the critic's head from
the same hidden state in one batched call, instead of m + 1 LSTM steps per step in a Python loop over time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_crr.acting import check_acting_mode, choose_actions
from sb3_crr.networks import PAPER, LstmCore, LstmState, MlpNetwork, PaperNetwork, Torso, make_body
from sb3_crr.policies.base import check_finite_observations
from sb3_crr.policies.feedforward import CRRPolicy, DistributionalCritic, MixtureActor, NetArch


def map_obs(fn: Callable[[th.Tensor], th.Tensor], obs: PyTorchObs) -> PyTorchObs:
    """:return: ``fn`` applied to the observation tensor, or to each tensor of a Dict observation."""
    if isinstance(obs, dict):
        return {key: fn(value) for key, value in obs.items()}
    return fn(obs)


class LstmStates(NamedTuple):
    """The states of the actor's LSTM and of the critic's (None when the critic reads the actor's)."""

    pi: LstmState
    qf: LstmState | None


class _RecurrentModel:
    """What the recurrent actor and critic share: the LSTM core over the features of a sequence of observations."""

    core: LstmCore | None
    features: Callable[[PyTorchObs], th.Tensor]

    def _step_features(self, observations: PyTorchObs) -> th.Tensor:
        """:return: ``(T, B, F)`` the features of ``(T, B, ...)`` observations, extracted in one call."""
        leading = next(iter(observations.values())) if isinstance(observations, dict) else observations
        horizon, batch = leading.shape[:2]
        return self.features(map_obs(lambda x: x.flatten(0, 1), observations)).view(horizon, batch, -1)

    def unroll(self, observations: PyTorchObs, state: LstmState) -> tuple[th.Tensor, LstmState]:
        """
        :param observations: ``(T, B, ...)``
        :param state: the state before the first step
        :return: the LSTM's outputs ``(T, B, lstm_hidden_size)`` and the state after the last step
        """
        assert self.core is not None, "this network reads the other one's LSTM (shared_lstm=True)"
        return self.core(self._step_features(observations), state)

    def burn_in(self, observations: PyTorchObs, valid: th.Tensor, state: LstmState) -> LstmState:
        """The state after a prefix of ``(T_b, B, ...)`` observations, without gradient (see ``LstmCore.burn_in``)."""
        assert self.core is not None, "this network reads the other one's LSTM (shared_lstm=True)"
        with th.no_grad():
            return self.core.burn_in(self._step_features(observations), valid, state)


def _lstm_core(
    features_dim: int, hidden: int, n_layers: int, net_arch: NetArch, torso_dim: int, lstm_kwargs: dict | None
) -> LstmCore:
    # The paper's torso and neck come before its LSTMs (reference networks); otherwise the LSTM reads the features.
    pre = PaperNetwork(features_dim, torso_dim=torso_dim) if net_arch == PAPER else None
    return LstmCore(features_dim, hidden, n_layers, pre=pre, lstm_kwargs=lstm_kwargs)


class RecurrentMixtureActor(_RecurrentModel, MixtureActor):
    """
    π(a | history): the LSTM's output through ``net_arch``, then the mixture head of ``MixtureActor``.

    :param features_dim: the features extractor's output size
    :param net_arch: hidden layers after the LSTM, or ``"paper"`` (the paper's torso and neck before it, nothing after)
    :param lstm_hidden_size: units of each LSTM layer
    :param n_lstm_layers: stacked LSTM layers
    :param lstm_kwargs: further keyword arguments of ``torch.nn.LSTM``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | str,
        lstm_hidden_size: int,
        n_lstm_layers: int,
        lstm_kwargs: dict | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, lstm_hidden_size, net_arch, **kwargs)
        self.core = _lstm_core(features_dim, lstm_hidden_size, n_lstm_layers, net_arch, 300, lstm_kwargs)

    def _make_body(self, input_dim: int, net_arch: list[int] | str, activation_fn: type[nn.Module]) -> nn.Module:
        return MlpNetwork(input_dim, [], activation_fn) if net_arch == PAPER else make_body(input_dim, net_arch, activation_fn)


class RecurrentCritic(_RecurrentModel, DistributionalCritic):
    """
    Z(history, a): the LSTM's output and the action through ``net_arch``, then the atoms' logits; the ensemble's
    members share the features extractor and the LSTM and each has its own head.

    :param features_extractor: None when the critic reads the actor's LSTM (``shared_lstm``)
    :param features_dim: the features extractor's output size
    :param net_arch: hidden layers after the LSTM, or ``"paper"`` (the paper's torso and neck before it; after it,
        the paper critic's first layer, Linear(400) → LayerNorm → tanh, on the LSTM's output and the action)
    :param lstm_hidden_size: units of each LSTM layer
    :param n_lstm_layers: stacked LSTM layers
    :param lstm_kwargs: further keyword arguments of ``torch.nn.LSTM``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor | None,
        features_dim: int,
        net_arch: list[int] | str,
        lstm_hidden_size: int,
        n_lstm_layers: int,
        lstm_kwargs: dict | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor, lstm_hidden_size, net_arch, **kwargs)  # type: ignore[arg-type]
        self.core = None
        if features_extractor is not None:
            self.core = _lstm_core(features_dim, lstm_hidden_size, n_lstm_layers, net_arch, 400, lstm_kwargs)

    def _make_body(self, input_dim: int, net_arch: list[int] | str, activation_fn: type[nn.Module]) -> nn.Module:
        if net_arch == PAPER:
            return Torso(input_dim, 400)
        return make_body(input_dim, net_arch, activation_fn, layer_norm=self.layer_norm)

    def forward(self, obs: PyTorchObs, actions: th.Tensor, n_members: int | None = None) -> th.Tensor:
        raise TypeError("a recurrent critic reads a history: unroll() the observations, then head(hidden, actions)")


_STATELESS = "a recurrent policy acts with a state: predict(obs, state, episode_start) or act_step(obs, state, mode)"


class RecurrentCRRPolicy(CRRPolicy):
    """
    CRRPolicy with an LSTM in the actor and in the critic (RCRR). ``predict`` takes and returns the LSTM states.

    The state given to and returned by ``predict`` is a tuple of numpy arrays of shape ``(n_lstm_layers, n_envs,
    lstm_hidden_size)``: ``(h_pi, c_pi, h_qf, c_qf)``, or ``(h, c)`` with ``shared_lstm`` (the critic's state is
    carried too, so that CWP can value the candidates at every step).

    :param net_arch: hidden layers after the LSTM, shared by actor and critic (``[256]`` by default), a dict
        ``dict(pi=[...], qf=[...])``, or ``"paper"``: the paper's torso and neck, then the LSTMs (2 x 1024 unless
        ``lstm_hidden_size`` / ``n_lstm_layers`` say otherwise), then the heads
    :param lstm_hidden_size: units of each LSTM layer (256; 1024 with ``net_arch="paper"``)
    :param n_lstm_layers: stacked LSTM layers (1; 2 with ``net_arch="paper"``)
    :param shared_lstm: the critic reads the actor's LSTM instead of having its own. As in sb3-contrib's
        ``RecurrentPPO``, the shared LSTM (and features extractor) is trained by the actor's loss only; the critic
        sees its output as a constant
    :param lstm_kwargs: further keyword arguments of ``torch.nn.LSTM``
    :param kwargs: the other keywords of ``CRRPolicy``
    """

    actor: RecurrentMixtureActor
    critic: RecurrentCritic
    actor_target: RecurrentMixtureActor
    critic_target: RecurrentCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: NetArch | None = None,
        lstm_hidden_size: int | None = None,
        n_lstm_layers: int | None = None,
        shared_lstm: bool = False,
        lstm_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        paper = net_arch == PAPER
        self.lstm_hidden_size = lstm_hidden_size if lstm_hidden_size is not None else (1024 if paper else 256)
        self.n_lstm_layers = n_lstm_layers if n_lstm_layers is not None else (2 if paper else 1)
        self.shared_lstm = shared_lstm
        self.lstm_kwargs = dict(lstm_kwargs or {})
        if self.lstm_kwargs.get("batch_first"):
            raise ValueError("lstm_kwargs: batch_first is not supported; sequences are time-major (T, B, ...)")
        net_arch = [256] if net_arch is None else net_arch
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch, **kwargs)

    def _lstm_kwargs(self) -> dict[str, Any]:
        return dict(lstm_hidden_size=self.lstm_hidden_size, n_lstm_layers=self.n_lstm_layers, lstm_kwargs=self.lstm_kwargs)

    def make_actor(self) -> RecurrentMixtureActor:  # type: ignore[override]
        extractor = self.make_features_extractor()
        return RecurrentMixtureActor(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            extractor,
            extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            **self._lstm_kwargs(),
            **self.actor_kwargs,  # type: ignore[arg-type]
        )

    def make_critic(self) -> RecurrentCritic:  # type: ignore[override]
        extractor = None if self.shared_lstm else self.make_features_extractor()
        return RecurrentCritic(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            extractor,
            0 if extractor is None else extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            **self._lstm_kwargs(),
            **self.critic_kwargs,  # type: ignore[arg-type]
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(shared_lstm=self.shared_lstm, **self._lstm_kwargs())
        return data

    # ------------------------------------------------------------------ unrolling
    def initial_state(self, batch_size: int) -> LstmStates:
        """:return: the zero states of ``batch_size`` sequences."""
        assert self.actor.core is not None
        critic = None if self.critic.core is None else self.critic.core.initial_state(batch_size, self.device)
        return LstmStates(self.actor.core.initial_state(batch_size, self.device), critic)

    def _networks(self, target: bool) -> tuple[RecurrentMixtureActor, RecurrentCritic]:
        return (self.actor_target, self.critic_target) if target else (self.actor, self.critic)

    def unroll(
        self, observations: PyTorchObs, state: LstmStates, target: bool = False
    ) -> tuple[th.Tensor, th.Tensor, LstmStates]:
        """
        Run the actor's and the critic's LSTMs (or the targets') over ``(T, B, ...)`` observations.

        :return: the actor's and the critic's hidden states ``(T, B, lstm_hidden_size)``, and the states after
            the last step (with ``shared_lstm`` the critic's hidden states are the actor's, detached)
        """
        actor, critic = self._networks(target)
        actor_hidden, pi_state = actor.unroll(observations, state.pi)
        if state.qf is None:
            return actor_hidden, actor_hidden.detach(), LstmStates(pi_state, None)
        critic_hidden, qf_state = critic.unroll(observations, state.qf)
        return actor_hidden, critic_hidden, LstmStates(pi_state, qf_state)

    def burn_in(self, observations: PyTorchObs, valid: th.Tensor, target: bool = False) -> LstmStates:
        """:return: the states after a ``(T_b, B, ...)`` prefix from zero, without gradient (R2D2's burn-in)."""
        state = self.initial_state(valid.shape[1])
        if valid.shape[0] == 0:
            return state
        actor, critic = self._networks(target)
        critic_state = None if state.qf is None else critic.burn_in(observations, valid, state.qf)
        return LstmStates(actor.burn_in(observations, valid, state.pi), critic_state)

    # ------------------------------------------------------------------ acting
    def act_step(
        self, observation: PyTorchObs, state: LstmStates, mode: str, greedy: bool = False
    ) -> tuple[th.Tensor, LstmStates]:
        """
        One step of acting: advance the states by the observation, then act by ``mode`` (see ``choose_actions``).

        :param observation: a batch of ``B`` observations (tensors), one per env
        :param state: the states before this step (reset by the caller where an episode starts)
        :return: ``(B, A)`` actions within the action bounds, and the states after this step
        """
        actor_hidden, critic_hidden, state = self.unroll(map_obs(lambda x: x[None], observation), state)
        features = critic_hidden[0]
        actions = choose_actions(
            self.actor.distribution(actor_hidden[0]),
            lambda candidates: self.critic.values(self.critic.head(features, candidates)).min(dim=0).values,
            mode,
            self.clip_actions,
            n_candidates=self.n_action_samples,
            beta=self.cwp_beta,
            greedy=greedy,
        )
        return actions, state

    def act(self, observation: PyTorchObs, mode: str, greedy: bool = False) -> th.Tensor:
        raise TypeError(_STATELESS)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        raise TypeError(_STATELESS)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        mode: str | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's recurrent ``predict`` (as sb3-contrib's ``RecurrentPPO``), with the acting mode as an explicit choice.

        :param observation: the observation (one, or a batch from a VecEnv)
        :param state: the LSTM states returned by the previous call, or None at the start (zero states)
        :param episode_start: ``(n_envs,)``, true where an episode starts with this observation: its states are reset
        :param deterministic: ``True``: act by the policy's ``acting_mode``; ``False``: sample the policy
        :param mode: act by this mode instead (one of ``sb3_crr.acting.ACTING_MODES``); overrides ``deterministic``
        :return: the actions and the states after this step
        """
        mode = check_acting_mode(mode) if mode is not None else (self.acting_mode if deterministic else "stochastic")
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        check_finite_observations(obs_tensor)
        n_envs = next(iter(obs_tensor.values())).shape[0] if isinstance(obs_tensor, dict) else obs_tensor.shape[0]
        states = self._states_from_numpy(state, n_envs)
        if episode_start is not None:
            keep = 1.0 - th.as_tensor(np.asarray(episode_start), dtype=th.float32, device=self.device).reshape(1, n_envs, 1)
            states = LstmStates(*(None if s is None else (s[0] * keep, s[1] * keep) for s in states))
        with th.no_grad():
            actions, states = self.act_step(obs_tensor, states, mode)
        actions_np = actions.cpu().numpy().reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        flat = [t.cpu().numpy() for s in states if s is not None for t in s]
        return (actions_np if vectorized_env else actions_np.squeeze(axis=0)), tuple(flat)

    def _states_from_numpy(self, state: tuple[np.ndarray, ...] | None, n_envs: int) -> LstmStates:
        if state is None:
            return self.initial_state(n_envs)
        expected = (self.n_lstm_layers, n_envs, self.lstm_hidden_size)
        count = 2 if self.shared_lstm else 4
        if len(state) != count or any(np.shape(s) != expected for s in state):
            raise ValueError(
                f"state must be the {count} arrays of shape {expected} that predict returned "
                f"({'(h, c)' if self.shared_lstm else '(h_pi, c_pi, h_qf, c_qf)'}), got "
                f"{[np.shape(s) for s in state]}; pass state=None at the start of the episodes"
            )
        tensors = [th.as_tensor(np.asarray(s), dtype=th.float32, device=self.device) for s in state]
        return LstmStates((tensors[0], tensors[1]), None if self.shared_lstm else (tensors[2], tensors[3]))


MlpLstmPolicy = RecurrentCRRPolicy


class CnnLstmPolicy(RecurrentCRRPolicy):
    """RecurrentCRRPolicy with a NatureCNN features extractor, for image observations."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputLstmPolicy(RecurrentCRRPolicy):
    """RecurrentCRRPolicy with a CombinedExtractor, for Dict observations (e.g. egocentric camera + proprioception)."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any
    ) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


__all__ = [
    "CnnLstmPolicy",
    "LstmStates",
    "MlpLstmPolicy",
    "MultiInputLstmPolicy",
    "RecurrentCRRPolicy",
    "RecurrentCritic",
    "RecurrentMixtureActor",
    "map_obs",
]
