"""
ABM's policy (Siegel et al., ICLR 2020): CRR's actor (a Gaussian head) and critic, a prior of the same shape (the
advantage-weighted behaviour model) and the dual variables of the MPO step that improves the actor within the prior;
and its recurrent form (RABM): the same on RCRR's recurrent policy, the prior with an LSTM of its own.
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_crr.policies.feedforward import CRRPolicy, MixtureActor
from sb3_crr.policies.recurrent import RecurrentCRRPolicy, RecurrentMixtureActor

# softplus(raw) + this keeps every dual variable positive (Acme's MPO: _MPO_FLOAT_EPSILON)
_POSITIVE = 1e-8


class MPODuals(nn.Module):
    """
    The temperature η of the E-step and the Lagrange multipliers α_μ, α_Σ of the M-step, each softplus(raw) + 1e-8.

    :param init_temperature: raw η at initialisation (Acme's TF MPO: 1, i.e. η = 1.31)
    :param init_alpha_mean: raw α_μ (Acme: 1)
    :param init_alpha_std: raw α_Σ (Acme: 10)
    """

    def __init__(self, init_temperature: float = 1.0, init_alpha_mean: float = 1.0, init_alpha_std: float = 10.0) -> None:
        super().__init__()
        self.raw = nn.Parameter(th.tensor([init_temperature, init_alpha_mean, init_alpha_std]))

    def forward(self) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:return: η, α_μ and α_Σ, scalars with gradient."""
        temperature, alpha_mean, alpha_std = F.softplus(self.raw) + _POSITIVE
        return temperature, alpha_mean, alpha_std


class ABMPolicy(CRRPolicy):
    """
    CRR's actor and critic with their targets, the prior π_prior and the MPO dual variables; Adam for each network
    (the prior at the actor's learning rate, paper appendix A.4) and for the duals at ``dual_learning_rate``.

    Every argument of ``CRRPolicy``, with ``n_components=1`` (ABM's Gaussian head: its M-step constrains a Gaussian's
    mean and covariance), and:

    :param dual_learning_rate: Adam's learning rate of η, α_μ and α_Σ (Acme's MPO: 1e-2); not scheduled
    :param init_temperature: raw η at initialisation (see :class:`MPODuals`)
    :param init_alpha_mean: raw α_μ at initialisation
    :param init_alpha_std: raw α_Σ at initialisation
    """

    trained_networks = ("actor", "critic", "prior")
    prior: MixtureActor
    duals: MPODuals

    def __init__(
        self,
        *args: Any,
        n_components: int = 1,
        dual_learning_rate: float = 1e-2,
        init_temperature: float = 1.0,
        init_alpha_mean: float = 1.0,
        init_alpha_std: float = 10.0,
        **kwargs: Any,
    ) -> None:
        if n_components != 1:
            raise ValueError(f"n_components: ABM's policy and prior are Gaussian (1 component), got {n_components}")
        if dual_learning_rate <= 0:
            raise ValueError(f"dual_learning_rate must be > 0, got {dual_learning_rate}")
        self.dual_kwargs = dict(
            init_temperature=init_temperature, init_alpha_mean=init_alpha_mean, init_alpha_std=init_alpha_std
        )
        self.dual_learning_rate = dual_learning_rate
        super().__init__(*args, n_components=n_components, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.prior = self.make_actor()
        self.prior.optimizer = self.make_optimizer(self.prior, lr_schedule)
        self.duals = MPODuals(**self.dual_kwargs)
        self.duals.optimizer = self.optimizer_class(self.duals.parameters(), lr=self.dual_learning_rate)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), **self.dual_kwargs, "dual_learning_rate": self.dual_learning_rate}


class RecurrentABMPolicy(ABMPolicy, RecurrentCRRPolicy):
    """
    RABM's policy: ``ABMPolicy`` on ``RecurrentCRRPolicy`` (every keyword of both). The prior is built as the actor
    is, with its own features extractor and LSTM, and is unrolled over the training windows alone: acting reads the
    actor (and the critic, for CWP), so ``predict``'s state holds theirs, as RCRR's does.
    """

    prior: RecurrentMixtureActor
