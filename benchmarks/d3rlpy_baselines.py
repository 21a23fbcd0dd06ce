"""
d3rlpy baselines for the paper-tables benchmark: our ``OfflineDataset`` as d3rlpy's ``MDPDataset``, d3rlpy's CRR,
BC and BCQ configured like our runs (256x256 networks, same batch size, learning rate and discount), and an adapter
that lets ``sb3_crr.evaluation.evaluate`` run a d3rlpy policy with the same protocol as ours.

d3rlpy is a ``benchmark`` extra: only this module imports it, and sb3_crr never does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_crr.datasets import OfflineDataset

# d3rlpy's CRR on raw observations (its default) and with its StandardObservationScaler (as our CRR's default)
D3RLPY_CRRS = ("d3rlpy_crr", "d3rlpy_crr_standardized")
D3RLPY_ALGOS = (*D3RLPY_CRRS, "d3rlpy_bc", "d3rlpy_bcq")


def to_mdp_dataset(dataset: OfflineDataset) -> Any:
    """
    Convert an ``OfflineDataset`` to d3rlpy's ``MDPDataset``, keeping terminals and timeouts apart.

    d3rlpy stores one observation per transition, so each episode's final observation (which our layout keeps) is
    dropped; for an episode cut by a time limit d3rlpy then also drops its last transition (its next observation is
    unknown), one transition per 1000-step episode in the dm-control datasets.

    :param dataset: a dataset with Box observations
    :return: the ``d3rlpy.dataset.MDPDataset``
    """
    import d3rlpy

    if isinstance(dataset.observations, dict):
        raise ValueError("the d3rlpy baselines support Box observations only")
    observations = np.asarray(dataset.observations[dataset.observation_rows()], dtype=np.float32)
    return d3rlpy.dataset.MDPDataset(
        observations=observations,
        actions=np.asarray(dataset.actions, dtype=np.float32),
        rewards=np.asarray(dataset.rewards, dtype=np.float32),
        terminals=dataset.terminations.astype(np.float32),
        timeouts=dataset.truncations.astype(np.float32),
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )


def make_algo(
    name: str,
    batch_size: int = 256,
    learning_rate: float = 1e-4,
    gamma: float = 0.99,
    net_arch: tuple[int, ...] = (256, 256),
    crr_kwargs: dict[str, Any] | None = None,
) -> Any:
    """
    A d3rlpy algorithm configured like our CRR runs.

    :param name: one of ``D3RLPY_ALGOS`` (``"d3rlpy_crr_standardized"``: its CRR with observations standardised by
        the dataset's statistics, d3rlpy's ``StandardObservationScaler``, as our CRR's default)
    :param batch_size: minibatch size
    :param learning_rate: every optimiser's learning rate (ours: 1e-4 for actor and critic)
    :param gamma: discount
    :param net_arch: hidden layers of every network
    :param crr_kwargs: d3rlpy ``CRRConfig`` keywords (``weight_type``, ``advantage_type``, ...)
    :return: the algorithm, on the CPU
    """
    import d3rlpy

    encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=list(net_arch))
    if name in D3RLPY_CRRS:
        scaler = d3rlpy.preprocessing.StandardObservationScaler() if name == "d3rlpy_crr_standardized" else None
        config: Any = d3rlpy.algos.CRRConfig(
            observation_scaler=scaler,
            batch_size=batch_size,
            gamma=gamma,
            actor_learning_rate=learning_rate,
            critic_learning_rate=learning_rate,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            target_update_type="hard",
            target_update_interval=100,
            **(crr_kwargs or {}),
        )
    elif name == "d3rlpy_bc":
        config = d3rlpy.algos.BCConfig(
            batch_size=batch_size, gamma=gamma, learning_rate=learning_rate, encoder_factory=encoder
        )
    elif name == "d3rlpy_bcq":
        config = d3rlpy.algos.BCQConfig(
            batch_size=batch_size,
            gamma=gamma,
            actor_learning_rate=learning_rate,
            critic_learning_rate=learning_rate,
            imitator_learning_rate=learning_rate,
            actor_encoder_factory=encoder,
            critic_encoder_factory=encoder,
            imitator_encoder_factory=encoder,
        )
    else:
        raise KeyError(f"unknown d3rlpy baseline {name!r}; known: {D3RLPY_ALGOS}")
    return config.create(device=False)


# The acting mode that runs d3rlpy's own ``predict`` (CRR: CWP over 4 samples of its Gaussian, noise on; BC: its
# deterministic policy), beside the ``sb3_crr.acting`` names it also understands.
PREDICT = "predict"


class D3rlpyAgent:
    """
    An SB3-like face for a d3rlpy algorithm, so that SB3's ``evaluate_policy`` (and ``sb3_crr.evaluation.evaluate``)
    can run it, in one of three acting modes: ``None`` or ``PREDICT``: d3rlpy's own ``predict``;
    ``"deterministic"``: the policy's noise-off mean (tanh(μ) of its Gaussian, whose location is tanh(μ); the
    action itself for a deterministic policy); ``"stochastic"``: d3rlpy's ``sample_action``.

    :param algo: a built d3rlpy algorithm
    """

    modes = (PREDICT, "deterministic", "stochastic")

    def __init__(self, algo: Any) -> None:
        self.algo = algo

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        mode: str | None = None,
    ) -> tuple[np.ndarray, None]:
        """:return: the actions for a batch of observations in acting ``mode`` (see the class), and no state"""
        observation = np.asarray(observation, dtype=np.float32)
        if mode is None or mode == PREDICT:
            return np.asarray(self.algo.predict(observation)), None
        if mode == "deterministic":
            return self.noise_off_action(observation), None
        if mode == "stochastic":
            return np.asarray(self.algo.sample_action(observation)), None
        raise ValueError(f"a d3rlpy policy acts in one of the modes {self.modes}, got {mode!r}")

    def noise_off_action(self, observation: np.ndarray) -> np.ndarray:
        """:return: ``(B, A)`` the policy's squashed mean tanh(μ), the observation scaled as ``predict`` scales it"""
        import torch

        impl = self.algo.impl
        with torch.no_grad():
            x = torch.as_tensor(observation, device=impl.device)
            if self.algo.observation_scaler is not None:
                x = self.algo.observation_scaler.transform(x)
            action = impl.policy(x).squashed_mu
            if self.algo.action_scaler is not None:
                action = self.algo.action_scaler.reverse_transform(action)
        return action.cpu().numpy()


def train_d3rlpy(
    name: str,
    dataset: OfflineDataset,
    total_steps: int,
    snapshot_interval: int,
    on_snapshot: Callable[[int, D3rlpyAgent], None],
    seed: int = 0,
    **algo_kwargs: Any,
) -> None:
    """
    Train a d3rlpy baseline for ``total_steps`` gradient steps, calling ``on_snapshot(step, agent)`` every
    ``snapshot_interval`` steps (d3rlpy's epochs are made ``snapshot_interval`` steps long).

    :param name: one of ``D3RLPY_ALGOS``
    :param dataset: the dataset
    :param total_steps: gradient steps
    :param snapshot_interval: gradient steps between snapshots
    :param on_snapshot: the evaluation of a snapshot
    :param seed: seed of d3rlpy's generators
    :param algo_kwargs: passed to ``make_algo``
    """
    import logging

    import d3rlpy
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))  # d3rlpy's info lines
    d3rlpy.seed(seed)
    algo = make_algo(name, **algo_kwargs)
    agent = D3rlpyAgent(algo)

    def epoch_callback(_algo: Any, _epoch: int, total_step: int) -> None:
        on_snapshot(total_step, agent)

    algo.fit(
        to_mdp_dataset(dataset),
        n_steps=total_steps,
        n_steps_per_epoch=snapshot_interval,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        show_progress=False,
        save_interval=10**9,
        epoch_callback=epoch_callback,
    )
