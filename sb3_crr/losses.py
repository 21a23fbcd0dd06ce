"""
CRR's losses as pure functions of tensors, with their shapes asserted.

``B`` is the batch size, ``m`` the number of policy samples, ``n_atoms`` the size of the critic's support.
Two public CRR implementations broadcast a ``(B, 1)`` value against a ``(B,)`` one in exactly these places; every
function here checks its inputs' shapes so that such a bug raises instead of silently averaging a ``(B, B)`` matrix.
"""

from __future__ import annotations

import math

import torch as th
import torch.nn.functional as F

FILTERS = ("exp", "binary", "bc")
ADVANTAGES = ("mean", "max")


def _check(name: str, tensor: th.Tensor, shape: tuple[int, ...]) -> None:
    if tuple(tensor.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(tensor.shape)}")


def advantage(q_data: th.Tensor, q_samples: th.Tensor, kind: str = "mean") -> th.Tensor:
    """
    Advantage of the dataset action over the policy (paper table 1).

    :param q_data: ``(B,)`` Q(s, a) for the dataset action
    :param q_samples: ``(m, B)`` Q(s, a_j) for a_j ~ π(·|s)
    :param kind: ``"mean"``: Q(s,a) − mean_j Q(s,a_j); ``"max"``: Q(s,a) − max_j Q(s,a_j)
    :return: ``(B,)``
    """
    _check("q_data", q_data, (q_data.shape[0],))
    _check("q_samples", q_samples, (q_samples.shape[0], q_data.shape[0]))
    if kind == "mean":
        baseline = q_samples.mean(dim=0)
    elif kind == "max":
        baseline = q_samples.max(dim=0).values
    else:
        raise ValueError(f"advantage must be one of {ADVANTAGES}, got {kind!r}")
    return q_data - baseline


def kstep_return(rewards: th.Tensor, discounts: th.Tensor, q_bootstrap_samples: th.Tensor) -> th.Tensor:
    """
    The K-step estimate of Q(s_t, a_t) in appendix A.3: Σ_{i<k} γ^i r_{t+i} + γ^k mean_j Q(s_{t+k}, ã_j).
    Passed to :func:`advantage` in place of ``q_data``, it gives the paper's K-step advantage (with ``"mean"``).

    :param rewards: ``(B,)`` discounted sum of the k rewards
    :param discounts: ``(B,)`` γ^k, or 0 where the episode terminated within the k steps
    :param q_bootstrap_samples: ``(m, B)`` Q(s_{t+k}, ã_j), ã_j ~ π(·|s_{t+k})
    :return: ``(B,)``
    """
    batch = rewards.shape[0]
    _check("rewards", rewards, (batch,))
    _check("discounts", discounts, (batch,))
    _check("q_bootstrap_samples", q_bootstrap_samples, (q_bootstrap_samples.shape[0], batch))
    return rewards + discounts * q_bootstrap_samples.mean(dim=0)


def filter_weights(adv: th.Tensor, kind: str, beta: float = 1.0, max_weight: float = 20.0) -> th.Tensor:
    """
    The filter f of the policy update (paper eq. 3 and table 1).

    :param adv: ``(B,)`` advantage estimates (no gradient flows through the weights)
    :param kind: ``"exp"``: min(exp(A/β), max_weight); ``"binary"``: 1[A > 0]; ``"bc"``: 1
    :param beta: temperature of the exp filter
    :param max_weight: upper clip of the exp filter
    :return: ``(B,)`` weights
    """
    _check("adv", adv, (adv.shape[0],))
    adv = adv.detach()
    if kind == "exp":
        # clamp the exponent first: exp(A/β) may overflow to inf before the min
        return th.exp(th.clamp(adv / beta, max=math.log(max_weight))).clamp(max=max_weight)
    if kind == "binary":
        return (adv > 0).to(adv.dtype)
    if kind == "bc":
        return th.ones_like(adv)
    raise ValueError(f"filter must be one of {FILTERS}, got {kind!r}")


def actor_loss(log_prob: th.Tensor, weights: th.Tensor) -> th.Tensor:
    """
    Weighted regression: −mean(f · log π(a|s)) (paper eq. 3).

    :param log_prob: ``(B,)`` log π(a|s) summed over action dimensions
    :param weights: ``(B,)`` filter weights (treated as constants)
    :return: scalar loss
    """
    _check("log_prob", log_prob, (log_prob.shape[0],))
    _check("weights", weights, (log_prob.shape[0],))
    return -(weights.detach() * log_prob).mean()


def categorical_projection(next_probs: th.Tensor, rewards: th.Tensor, discounts: th.Tensor, support: th.Tensor) -> th.Tensor:
    """
    Project the distribution of r + discount · Z(s', a') onto the fixed support (C51's L2 projection).

    :param next_probs: ``(B, n_atoms)`` probabilities of Z(s', a') over ``support``
    :param rewards: ``(B,)``
    :param discounts: ``(B,)`` γ^k · (1 − terminal)
    :param support: ``(n_atoms,)`` evenly spaced atoms z_0 < ... < z_{n-1}
    :return: ``(B, n_atoms)`` target probabilities (rows sum to 1)
    """
    n_atoms = support.shape[0]
    batch = rewards.shape[0]
    _check("support", support, (n_atoms,))
    _check("next_probs", next_probs, (batch, n_atoms))
    _check("rewards", rewards, (batch,))
    _check("discounts", discounts, (batch,))
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (n_atoms - 1)
    target_atoms = (rewards[:, None] + discounts[:, None] * support[None, :]).clamp(v_min, v_max)  # (B, n_atoms)
    # Each shifted atom Tz_j splits its mass between its two neighbours on the support, in proportion to the
    # distance: atom i gets max(0, 1 − |Tz_j − z_i| / Δ). Two scatters into (B, n_atoms), rather than a
    # (B, n_atoms, n_atoms) table of distances: 6x faster at 21 atoms.
    position = (target_atoms - v_min) / delta  # in [0, n_atoms - 1]
    lower = position.floor().clamp(max=n_atoms - 2)  # the upper neighbour lower + 1 stays on the support
    upper_share = position - lower  # in [0, 1]; 0 where Tz_j is an atom
    lower = lower.long()
    projected = th.zeros_like(next_probs)
    projected.scatter_add_(1, lower, next_probs * (1.0 - upper_share))
    return projected.scatter_add_(1, lower + 1, next_probs * upper_share)


def categorical_critic_loss(logits: th.Tensor, target_probs: th.Tensor) -> th.Tensor:
    """
    Cross-entropy between the projected target and the critic's distribution.

    :param logits: ``(B, n_atoms)``
    :param target_probs: ``(B, n_atoms)`` (treated as constants)
    :return: scalar loss (mean over the batch)
    """
    _check("target_probs", target_probs, tuple(logits.shape))
    return -(target_probs.detach() * F.log_softmax(logits, dim=-1)).sum(dim=-1).mean()


def scalar_critic_loss(q: th.Tensor, target: th.Tensor) -> th.Tensor:
    """
    Mean squared TD error.

    :param q: ``(B,)`` Q(s, a)
    :param target: ``(B,)`` r + discount · Q_target(s', a') (treated as constants)
    :return: scalar loss
    """
    _check("q", q, (q.shape[0],))
    _check("target", target, (q.shape[0],))
    return F.mse_loss(q, target.detach())


def cwp_probabilities(q_candidates: th.Tensor, beta: float = 1.0) -> th.Tensor:
    """
    Critic Weighted Policy (paper section 3.3): probability of each candidate action ∝ exp(Q(s, a_j)/β).

    :param q_candidates: ``(m, B)`` Q of each candidate action
    :param beta: temperature
    :return: ``(B, m)`` probabilities (rows sum to 1)
    """
    if q_candidates.ndim != 2:
        raise ValueError(f"q_candidates must have shape (m, B), got {tuple(q_candidates.shape)}")
    return th.softmax(q_candidates.T / beta, dim=-1)
