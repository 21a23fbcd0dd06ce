"""
The losses of CRR and of the baselines (offline D4PG, ABM, BCQ) as pure functions of tensors, with their shapes
asserted.

``B`` is the batch size, ``m`` the number of policy samples, ``n_atoms`` the size of the critic's support.
Per-step quantities have the batch shape ``S``: ``(B,)`` for transitions, or ``(T, B)`` for ``B`` sequences of
``T`` steps (recurrent CRR, time-major). The same functions serve both: a sequence is a batch with a leading time
axis, and where a mean is taken a ``mask`` of shape ``S`` (1 on real steps, 0 on padding past an episode's end)
weights it, so padded steps give no loss.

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


def _batch_shape(name: str, tensor: th.Tensor) -> tuple[int, ...]:
    """:return: the batch shape ``S`` of a per-step tensor: ``(B,)`` or ``(T, B)``."""
    if tensor.ndim not in (1, 2):
        raise ValueError(f"{name} must have shape (B,) or (T, B), got {tuple(tensor.shape)}")
    return tuple(tensor.shape)


def masked_mean(values: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
    """
    The mean of ``values`` over the steps where ``mask`` is 1 (all of them when ``mask`` is None).

    :param values: ``S``
    :param mask: ``S`` of 0/1, or None
    :return: scalar; 0 when the mask is empty (no host sync to check it)
    """
    if mask is None:
        return values.mean()
    _check("mask", mask, tuple(values.shape))
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def advantage(q_data: th.Tensor, q_samples: th.Tensor, kind: str = "mean") -> th.Tensor:
    """
    Advantage of the dataset action over the policy (paper table 1).

    :param q_data: ``S`` Q(s, a) for the dataset action
    :param q_samples: ``(m, *S)`` Q(s, a_j) for a_j ~ π(·|s)
    :param kind: ``"mean"``: Q(s,a) − mean_j Q(s,a_j); ``"max"``: Q(s,a) − max_j Q(s,a_j)
    :return: ``S``
    """
    shape = _batch_shape("q_data", q_data)
    _check("q_samples", q_samples, (q_samples.shape[0], *shape))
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

    :param rewards: ``S`` discounted sum of the k rewards
    :param discounts: ``S`` γ^k, or 0 where the episode terminated within the k steps
    :param q_bootstrap_samples: ``(m, *S)`` Q(s_{t+k}, ã_j), ã_j ~ π(·|s_{t+k})
    :return: ``S``
    """
    shape = _batch_shape("rewards", rewards)
    _check("discounts", discounts, shape)
    _check("q_bootstrap_samples", q_bootstrap_samples, (q_bootstrap_samples.shape[0], *shape))
    return rewards + discounts * q_bootstrap_samples.mean(dim=0)


def sequence_kstep(
    rewards: th.Tensor, terminations: th.Tensor, mask: th.Tensor, gamma: float, k: int
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The K-step sums of appendix A.3 at every step of ``B`` sequences of ``T`` steps, for :func:`kstep_return`:
    step t sums k_t = min(k, steps left in its episode and in its sequence) rewards.

    :param rewards: ``(T, B)`` (0 on padding)
    :param terminations: ``(T, B)`` 1 on an episode's terminal step
    :param mask: ``(T, B)`` 1 on real steps; a sequence's real steps come first
    :param gamma: discount
    :param k: K
    :return: ``(T, B)`` Σ_{i<k_t} γ^i r_{t+i}; ``(T, B)`` γ^{k_t}, or 0 where the episode terminated within the
        k_t steps; ``(T, B)`` int64 t + k_t, the step (in ``0..T``) whose observation the return bootstraps from
    """
    shape = tuple(rewards.shape)
    if len(shape) != 2:
        raise ValueError(f"rewards must have shape (T, B), got {shape}")
    _check("terminations", terminations, shape)
    _check("mask", mask, shape)
    horizon, batch = shape
    left = mask.flip(0).cumsum(0).flip(0)  # real steps from t to the sequence's end
    steps = left.clamp(max=k).long()  # k_t; 0 on padding
    offsets = th.arange(k, device=rewards.device)
    time = th.arange(horizon, device=rewards.device)
    rows = (time[:, None] + offsets).clamp(max=horizon - 1)[:, None, :].expand(horizon, batch, k)  # (T, B, k): t + i
    columns = th.arange(batch, device=rewards.device)[None, :, None].expand_as(rows)
    within = (offsets < steps[..., None]).to(rewards.dtype)  # (T, B, k): i < k_t
    powers = gamma ** offsets.to(rewards.dtype)
    returns = (rewards[rows, columns] * powers * within).sum(dim=-1)
    terminated = (terminations[rows, columns] * within).sum(dim=-1) > 0
    discounts = gamma ** steps.to(rewards.dtype) * (~terminated).to(rewards.dtype)
    return returns, discounts, time[:, None] + steps


def filter_weights(adv: th.Tensor, kind: str, beta: float = 1.0, max_weight: float = 20.0) -> th.Tensor:
    """
    The filter f of the policy update (paper eq. 3 and table 1).

    :param adv: ``S`` advantage estimates (no gradient flows through the weights)
    :param kind: ``"exp"``: min(exp(A/β), max_weight); ``"binary"``: 1[A > 0]; ``"bc"``: 1
    :param beta: temperature of the exp filter
    :param max_weight: upper clip of the exp filter
    :return: ``S`` weights
    """
    _batch_shape("adv", adv)
    adv = adv.detach()
    if kind == "exp":
        # clamp the exponent first: exp(A/β) may overflow to inf before the min
        return th.exp(th.clamp(adv / beta, max=math.log(max_weight))).clamp(max=max_weight)
    if kind == "binary":
        return (adv > 0).to(adv.dtype)
    if kind == "bc":
        return th.ones_like(adv)
    raise ValueError(f"filter must be one of {FILTERS}, got {kind!r}")


def actor_loss(log_prob: th.Tensor, weights: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
    """
    Weighted regression: −mean(f · log π(a|s)) (paper eq. 3), over the real steps.

    :param log_prob: ``S`` log π(a|s) summed over action dimensions
    :param weights: ``S`` filter weights (treated as constants)
    :param mask: ``S``, 0 on padded steps (which then give no loss), or None
    :return: scalar loss
    """
    shape = _batch_shape("log_prob", log_prob)
    _check("weights", weights, shape)
    return -masked_mean(weights.detach() * log_prob, mask)


def categorical_projection(next_probs: th.Tensor, rewards: th.Tensor, discounts: th.Tensor, support: th.Tensor) -> th.Tensor:
    """
    Project the distribution of r + discount · Z(s', a') onto the fixed support (C51's L2 projection).

    :param next_probs: ``(*S, n_atoms)`` probabilities of Z(s', a') over ``support``
    :param rewards: ``S``
    :param discounts: ``S`` γ^k · (1 − terminal)
    :param support: ``(n_atoms,)`` evenly spaced atoms z_0 < ... < z_{n-1}
    :return: ``(*S, n_atoms)`` target probabilities (rows sum to 1)
    """
    n_atoms = support.shape[0]
    shape = _batch_shape("rewards", rewards)
    _check("support", support, (n_atoms,))
    _check("next_probs", next_probs, (*shape, n_atoms))
    _check("discounts", discounts, shape)
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (n_atoms - 1)
    target_atoms = (rewards[..., None] + discounts[..., None] * support).clamp(v_min, v_max)  # (*S, n_atoms)
    # Each shifted atom Tz_j splits its mass between its two neighbours on the support, in proportion to the
    # distance: atom i gets max(0, 1 − |Tz_j − z_i| / Δ). Two scatters into (B, n_atoms), rather than a
    # (B, n_atoms, n_atoms) table of distances: 6x faster at 21 atoms.
    position = (target_atoms - v_min) / delta  # in [0, n_atoms - 1]
    lower = position.floor().clamp(max=n_atoms - 2)  # the upper neighbour lower + 1 stays on the support
    upper_share = position - lower  # in [0, 1]; 0 where Tz_j is an atom
    lower = lower.long()
    projected = th.zeros_like(next_probs)
    projected.scatter_add_(-1, lower, next_probs * (1.0 - upper_share))
    return projected.scatter_add_(-1, lower + 1, next_probs * upper_share)


def categorical_critic_loss(logits: th.Tensor, target_probs: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
    """
    Cross-entropy between the projected target and the critic's distribution.

    :param logits: ``(*S, n_atoms)``
    :param target_probs: ``(*S, n_atoms)`` (treated as constants)
    :param mask: ``S``, 0 on padded steps (which then give no loss), or None
    :return: scalar loss (mean over the real steps)
    """
    _check("target_probs", target_probs, tuple(logits.shape))
    return masked_mean(-(target_probs.detach() * F.log_softmax(logits, dim=-1)).sum(dim=-1), mask)


def scalar_critic_loss(q: th.Tensor, target: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
    """
    Mean squared TD error.

    :param q: ``S`` Q(s, a)
    :param target: ``S`` r + discount · Q_target(s', a') (treated as constants)
    :param mask: ``S``, 0 on padded steps (which then give no loss), or None
    :return: scalar loss
    """
    shape = _batch_shape("q", q)
    _check("target", target, shape)
    if mask is None:
        return F.mse_loss(q, target.detach())
    return masked_mean((q - target.detach()).pow(2), mask)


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


def ensemble_min(values: th.Tensor) -> th.Tensor:
    """:return: the minimum over an ensemble's dimension 0 (a view, without a reduction, for a single member)."""
    return values[0] if values.shape[0] == 1 else values.min(dim=0).values


def categorical_td_target(next_probs: th.Tensor, rewards: th.Tensor, discounts: th.Tensor, support: th.Tensor) -> th.Tensor:
    """
    The target of a categorical critic ensemble: the distribution of the member with the lowest mean at (s', a'),
    per step (pessimism over the ensemble; one member is its own minimum), shifted by r + discount · z and
    projected onto the support (:func:`categorical_projection`).

    :param next_probs: ``(n_critics, *S, n_atoms)`` each target critic's distribution at (s', a')
    :param rewards: ``S`` (``(B,)``, or ``(T, B)`` for sequences)
    :param discounts: ``S`` γ^k · (1 − terminal)
    :param support: ``(n_atoms,)``
    :return: ``(*S, n_atoms)`` target probabilities
    """
    shape = _batch_shape("rewards", rewards)
    _check("next_probs", next_probs, (next_probs.shape[0], *shape, support.shape[0]))
    if next_probs.shape[0] == 1:
        probs = next_probs[0]
    else:
        lowest = (next_probs * support).sum(dim=-1).argmin(dim=0)  # S
        probs = next_probs.gather(0, lowest[None, ..., None].expand(1, *next_probs.shape[1:]))[0]
    return categorical_projection(probs, rewards, discounts, support)


def scalar_td_target(next_q: th.Tensor, rewards: th.Tensor, discounts: th.Tensor) -> th.Tensor:
    """
    r + discount · min_k Q_k(s', a'): the target of a scalar critic ensemble.

    :param next_q: ``(n_critics, *S)``
    :param rewards: ``S`` (``(B,)``, or ``(T, B)`` for sequences)
    :param discounts: ``S`` γ^k · (1 − terminal)
    :return: ``S``
    """
    shape = _batch_shape("rewards", rewards)
    _check("next_q", next_q, (next_q.shape[0], *shape))
    _check("discounts", discounts, shape)
    return rewards + discounts * ensemble_min(next_q)


def ensemble_critic_loss(logits: th.Tensor, target: th.Tensor, mask: th.Tensor | None = None) -> th.Tensor:
    """
    The sum over an ensemble of each member's loss against the same target.

    :param logits: ``(n_critics, *S, n_atoms)`` (``n_atoms = 1`` for scalar critics)
    :param target: ``(*S, n_atoms)`` probabilities (cross-entropy, :func:`categorical_critic_loss`) or ``S``
        values (squared error, :func:`scalar_critic_loss`)
    :param mask: ``S``, 0 on padded steps (which then give no loss), or None
    :return: scalar loss
    """
    if logits.ndim not in (3, 4):
        raise ValueError(f"logits must have shape (n_critics, *S, n_atoms) with S = (B,) or (T, B), got {tuple(logits.shape)}")
    if target.ndim == logits.ndim - 2:  # S: the values of a scalar critic
        _check("logits", logits, (logits.shape[0], *target.shape, 1))
        members = [scalar_critic_loss(member.squeeze(-1), target, mask) for member in logits]
    else:
        if logits.shape[-1] == 1:  # a (B, 1) target of a scalar critic: the broadcasting bug this module guards
            expected = tuple(logits.shape[1:-1])
            raise ValueError(f"target must have shape {expected} for a scalar critic, got {tuple(target.shape)}")
        members = [categorical_critic_loss(member, target, mask) for member in logits]
    loss = members[0]
    for member_loss in members[1:]:
        loss = loss + member_loss
    return loss


def discrete_advantage(
    q_all: th.Tensor, probs: th.Tensor, actions: th.Tensor, kind: str = "mean", q_data: th.Tensor | None = None
) -> th.Tensor:
    """
    The advantage of the dataset action with Discrete actions, exact over all actions instead of sampled (table 1).

    ``"mean"``: Q(s, a) − Σ_a' π(a'|s) Q(s, a'), the exact expectation that the m samples estimate. ``"max"``:
    Q(s, a) − max_{a' ≠ a} Q(s, a'). The other actions only: with continuous actions the m samples never contain
    the dataset action itself (probability 0), and a maximum that did would make the binary filter 1[A > 0] zero
    for every transition. So the binary max filter keeps exactly the transitions whose action is greedy for Q.

    :param q_all: ``(B, n_actions)`` Q(s, ·)
    :param probs: ``(B, n_actions)`` π(·|s)
    :param actions: ``(B,)`` int64 dataset actions
    :param kind: ``"mean"`` or ``"max"``
    :param q_data: ``(B,)`` replaces Q(s, a) (the K-step estimate of appendix A.3), or None
    :return: ``(B,)``
    """
    _check("probs", probs, tuple(q_all.shape))
    _check("actions", actions, (q_all.shape[0],))
    if q_data is None:
        q_data = q_all.gather(1, actions[:, None]).squeeze(1)
    _check("q_data", q_data, (q_all.shape[0],))
    if kind == "mean":
        return q_data - (probs * q_all).sum(dim=-1)
    if kind == "max":
        others = q_all.scatter(1, actions[:, None], float("-inf"))
        return q_data - others.max(dim=-1).values
    raise ValueError(f"advantage must be one of {ADVANTAGES}, got {kind!r}")


def dpg_loss(actions: th.Tensor, dq_da: th.Tensor, clip: float | None = None) -> th.Tensor:
    """
    The deterministic policy gradient as a loss (Silver et al. 2014), as Acme's D4PG writes it (``rlax.dpg_loss``):
    0.5 · ||sg(a + clip(∂Q/∂a)) − a||², whose gradient with respect to a is −clip(∂Q/∂a). Only the actor gets a
    gradient: the critic's parameters are not in the graph of this loss.

    :param actions: ``(B, A)`` μ(s), with gradient to the actor
    :param dq_da: ``(B, A)`` ∂Q(s, a)/∂a at those actions (treated as constants)
    :param clip: clip ∂Q/∂a to [−clip, clip] (Acme's D4PG: 1), or None
    :return: scalar loss (mean over the batch)
    """
    if actions.ndim != 2:
        raise ValueError(f"actions must have shape (B, A), got {tuple(actions.shape)}")
    _check("dq_da", dq_da, tuple(actions.shape))
    dq_da = dq_da.detach()
    if clip is not None:
        dq_da = dq_da.clamp(-clip, clip)
    target = (actions + dq_da).detach()
    return 0.5 * (target - actions).pow(2).sum(dim=-1).mean()


def gaussian_log_prob(actions: th.Tensor, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
    """
    :param actions: ``(..., *S, A)``
    :param mean: ``(*S, A)``
    :param std: ``(*S, A)`` positive
    :return: ``(..., *S)`` log N(a; mean, diag(std²)) summed over action dimensions
    """
    _check("std", std, tuple(mean.shape))
    if tuple(actions.shape[actions.ndim - mean.ndim :]) != tuple(mean.shape):
        raise ValueError(f"actions must have shape (..., {', '.join(map(str, mean.shape))}), got {tuple(actions.shape)}")
    z = (actions - mean) / std
    return (-0.5 * z.pow(2) - std.log() - 0.5 * math.log(2 * math.pi)).sum(dim=-1)


def gaussian_kl(mean_p: th.Tensor, std_p: th.Tensor, mean_q: th.Tensor, std_q: th.Tensor) -> th.Tensor:
    """
    :param mean_p: ``(*S, A)`` (and ``std_p``, ``mean_q``, ``std_q`` the same shape)
    :return: ``S`` KL(N(mean_p, std_p²) || N(mean_q, std_q²)) of diagonal Gaussians, summed over dimensions
    """
    for name, tensor in (("std_p", std_p), ("mean_q", mean_q), ("std_q", std_q)):
        _check(name, tensor, tuple(mean_p.shape))
    ratio = (std_p / std_q).pow(2)
    return 0.5 * (ratio + ((mean_p - mean_q) / std_q).pow(2) - 1.0 - ratio.log()).sum(dim=-1)


def mpo_e_step(
    q_samples: th.Tensor, temperature: th.Tensor, epsilon: float, mask: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """
    MPO's non-parametric E-step (Abdolmaleki et al. 2018): q(a|s) ∝ π_ref(a|s) exp(Q(s, a)/η) on N samples of π_ref,
    with the temperature η from the dual of the bound E_s KL(q || π_ref) < ε.

    :param q_samples: ``(N, *S)`` Q(s, a_j) for a_j ~ π_ref(·|s) (treated as constants)
    :param temperature: scalar η > 0, with gradient (the dual variable)
    :param epsilon: the KL bound ε
    :param mask: ``S``, 0 on padded steps (which then do not enter the expectation over states), or None
    :return: the ``(N, *S)`` weights of the samples (softmax over the N, no gradient) and the scalar dual loss
        g(η) = η ε + η mean_s log mean_j exp(Q(s, a_j)/η), the mean over the real steps
    """
    if q_samples.ndim not in (2, 3) or temperature.ndim != 0:
        raise ValueError(
            f"q_samples must have shape (N, B) or (N, T, B) and temperature be a scalar, got {tuple(q_samples.shape)} "
            f"and {tuple(temperature.shape)}"
        )
    q_samples = q_samples.detach()
    weights = th.softmax(q_samples / temperature.detach(), dim=0)
    log_mean_exp = th.logsumexp(q_samples / temperature, dim=0) - math.log(q_samples.shape[0])  # S
    return weights, temperature * epsilon + temperature * masked_mean(log_mean_exp, mask)


def mpo_m_step(
    actions: th.Tensor,
    weights: th.Tensor,
    mean: th.Tensor,
    std: th.Tensor,
    reference_mean: th.Tensor,
    reference_std: th.Tensor,
    mask: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    MPO's M-step with the decoupled KL constraints (Abdolmaleki et al. 2018, section 4.2): the weighted maximum
    likelihood of the E-step's samples, once with the reference's std (the mean learns) and once with its mean (the
    std learns), and the KL of each of these two Gaussians from the reference, each to be bounded on its own.

    :param actions: ``(N, *S, A)`` the E-step's samples
    :param weights: ``(N, *S)`` their weights (constants; each column sums to 1)
    :param mean: ``(*S, A)`` the Gaussian policy's mean, with gradient
    :param std: ``(*S, A)`` its std, with gradient
    :param reference_mean: ``(*S, A)`` the reference policy's mean (the trust region's centre; constants)
    :param reference_std: ``(*S, A)`` its std (constants)
    :param mask: ``S``, 0 on padded steps (which then give no loss and no KL), or None
    :return: the scalar weighted negative log-likelihood, and the ``()`` means over the real steps KL_μ (reference
        to the fixed-std Gaussian) and KL_Σ (reference to the fixed-mean Gaussian)
    """
    _check("weights", weights, tuple(actions.shape[:-1]))
    reference_mean, reference_std, weights = reference_mean.detach(), reference_std.detach(), weights.detach()
    log_prob_mean = gaussian_log_prob(actions, mean, reference_std)  # (N, *S)
    log_prob_std = gaussian_log_prob(actions, reference_mean, std)
    nll = -masked_mean((weights * (log_prob_mean + log_prob_std)).sum(dim=0), mask)
    kl_mean = masked_mean(gaussian_kl(reference_mean, reference_std, mean, reference_std), mask)
    kl_std = masked_mean(gaussian_kl(reference_mean, reference_std, reference_mean, std), mask)
    return nll, kl_mean, kl_std


def lagrangian(constraint: th.Tensor, multiplier: th.Tensor, bound: float) -> tuple[th.Tensor, th.Tensor]:
    """
    A Lagrange multiplier α ≥ 0 for the constraint c < bound, learnt by gradient descent on its own loss.

    :param constraint: scalar c, with gradient to the policy
    :param multiplier: scalar α > 0, with gradient
    :param bound: the bound
    :return: the policy's penalty sg(α) · c and the multiplier's loss α · (bound − sg(c))
    """
    if constraint.ndim != 0 or multiplier.ndim != 0:
        raise ValueError("constraint and multiplier must be scalars")
    return multiplier.detach() * constraint, multiplier * (bound - constraint.detach())


def soft_clipped_double_q(q_samples: th.Tensor, lmbda: float = 0.75) -> th.Tensor:
    """
    BCQ's value of the next state (Fujimoto et al. 2019, section 4: soft clipped double Q-learning): the maximum
    over the m perturbed samples of λ min_k Q_k + (1 − λ) max_k Q_k over the ensemble.

    :param q_samples: ``(n_critics, m, B)`` Q_k(s', a_j)
    :param lmbda: λ, the weight of the minimum (1: clipped double Q)
    :return: ``(B,)``
    """
    if q_samples.ndim != 3:
        raise ValueError(f"q_samples must have shape (n_critics, m, B), got {tuple(q_samples.shape)}")
    soft = lmbda * q_samples.min(dim=0).values + (1.0 - lmbda) * q_samples.max(dim=0).values  # (m, B)
    return soft.max(dim=0).values


def vae_loss(
    reconstruction: th.Tensor, actions: th.Tensor, mean: th.Tensor, std: th.Tensor, kl_weight: float = 0.5
) -> th.Tensor:
    """
    BCQ's VAE objective (Fujimoto et al. 2019, section 4; the authors' code weighs the KL by 0.5): the squared
    reconstruction error plus the weighted KL(N(mean, std²) || N(0, 1)) of the latent, each averaged over its elements.

    :param reconstruction: ``(B, A)`` decoded actions
    :param actions: ``(B, A)`` dataset actions
    :param mean: ``(B, Z)`` the encoder's mean
    :param std: ``(B, Z)`` the encoder's std
    :param kl_weight: the weight of the KL term
    :return: scalar loss
    """
    _check("reconstruction", reconstruction, tuple(actions.shape))
    _check("std", std, tuple(mean.shape))
    kl = -0.5 * (1.0 + std.pow(2).log() - mean.pow(2) - std.pow(2)).mean()
    return F.mse_loss(reconstruction, actions) + kl_weight * kl
