"""
How a trained policy acts: the acting modes of the paper (section 3.3, appendix A.6, A.7), defined here once.

The feed-forward and the recurrent policies both call :func:`choose_actions` (a Gaussian mixture over Box actions),
the Discrete policy :func:`choose_discrete_actions` (the same modes over all actions); ``predict`` and evaluation
name a mode instead of setting flags.
"""

from __future__ import annotations

from collections.abc import Callable

import torch as th

from sb3_crr.distributions import Categorical, GaussianMixture
from sb3_crr.losses import cwp_probabilities

#: Every acting mode, with what it does.
ACTING_MODES: dict[str, str] = {
    "deterministic": "noise off: the mean of the most likely mixture component",
    "densest": "noise off: the component mean where the mixture's density is highest (a narrow component beats a "
    "broad one of a larger weight)",
    "stochastic": "a sample of the policy (component drawn by its weight, Gaussian noise on)",
    "cwp": "Critic Weighted Policy with the noise off (A.6, A.7): m samples of the policy, each the mean of a "
    "component drawn by its mixture weight, one chosen with probability softmax(Q/beta)",
    "cwp_stochastic": "Critic Weighted Policy (section 3.3): m samples of the policy with the noise on, one chosen "
    "with probability softmax(Q/beta)",
    "cwp_components": "softmax(Q/beta) over the means of all components, whatever their mixture weights",
    "cwp_greedy": "cwp's greedy limit, no randomness: the component mean that maximises log w_k + Q(s, mu_k)/beta, the "
    "most probable action of cwp when its candidates are many (what an exported cwp policy does)",
}

#: CRR's default acting mode for Box actions: the paper's CWP with the noise off (A.6, A.7). On our benchmark
#: (benchmarks/results/learning_curves/) the four rules deterministic, stochastic, cwp and cwp_stochastic change
#: order with the task and the budget, mostly within noise; cwp is the paper's rule among them.
DEFAULT_ACTING_MODE = "cwp"
#: ... and for Discrete actions: π's most likely action (their "cwp" would ignore π, see DISCRETE_ACTING_MODES).
DEFAULT_DISCRETE_ACTING_MODE = "deterministic"
#: ... and for BC (``filter="bc"``), as the tables' BC column: its policy's most likely action (CWP would need a critic,
#: which BC trains only when its acting mode uses one).
DEFAULT_BC_ACTING_MODE = "deterministic"

#: What each mode means for Discrete actions (a categorical policy and a critic Q(s, ·) over all actions).
DISCRETE_ACTING_MODES: dict[str, str] = {
    "deterministic": "the most likely action of the policy",
    "densest": "the same as deterministic: the most likely action of the policy",
    "stochastic": "a sample of the policy",
    "cwp": "Critic Weighted Policy over all actions: one chosen with probability softmax(Q(s, ·)/beta), whatever the "
    "policy's probabilities (every action is a candidate, as every component is for cwp_components)",
    "cwp_stochastic": "Critic Weighted Policy as in section 3.3: m samples of the policy, one chosen with probability "
    "softmax(Q/beta) among them",
    "cwp_components": "the same as cwp: a categorical's components are its actions",
    "cwp_greedy": "cwp's greedy limit, no randomness: the action of the largest Q(s, ·), whatever the policy's "
    "probabilities (what an exported cwp policy does)",
}

_CANDIDATES: dict[str, Callable[[GaussianMixture, int], th.Tensor]] = {
    "cwp": lambda dist, m: dist.sample(m, noise=False),
    "cwp_stochastic": lambda dist, m: dist.sample(m),
    "cwp_components": lambda dist, m: dist.component_means(),
}
#: The modes that are another CWP mode's greedy limit.
_GREEDY_LIMITS = {"cwp_greedy": "cwp"}


def check_acting_mode(mode: str) -> str:
    """:return: ``mode`` if it is one of :data:`ACTING_MODES`; raises ``ValueError`` naming the choices otherwise."""
    if mode not in ACTING_MODES:
        raise ValueError(f"acting mode must be one of {list(ACTING_MODES)}, got {mode!r}")
    return mode


def needs_critic(mode: str) -> bool:
    """Whether acting ``mode`` ranks actions with the critic (the CWP modes)."""
    return check_acting_mode(mode) in _CANDIDATES or mode in _GREEDY_LIMITS


def cwp_candidates(
    dist: GaussianMixture, mode: str, clip: Callable[[th.Tensor], th.Tensor], n_candidates: int = 4
) -> th.Tensor:
    """
    The actions a CWP mode chooses among.

    :param dist: the policy at a batch of ``B`` states
    :param mode: a CWP mode that chooses among candidates: ``"cwp"``, ``"cwp_stochastic"`` or ``"cwp_components"``
    :param clip: clips actions to the action bounds
    :param n_candidates: m, the policy samples of ``"cwp"`` and ``"cwp_stochastic"``
    :return: ``(m, B, A)`` candidates (``(K, B, A)``, the component means, for ``"cwp_components"``)
    """
    if check_acting_mode(mode) not in _CANDIDATES:
        raise ValueError(f"acting mode {mode!r} has no CWP candidates; CWP modes with candidates: {list(_CANDIDATES)}")
    return clip(_CANDIDATES[mode](dist, n_candidates))


def choose_actions(
    dist: GaussianMixture,
    q_value: Callable[[th.Tensor], th.Tensor],
    mode: str,
    clip: Callable[[th.Tensor], th.Tensor],
    n_candidates: int = 4,
    beta: float = 1.0,
    greedy: bool = False,
) -> th.Tensor:
    """
    The actions of ``dist`` under acting ``mode``.

    :param dist: the policy at a batch of ``B`` states
    :param q_value: maps ``(m, B, A)`` candidate actions to their ``(m, B)`` values (only called by the CWP modes)
    :param mode: one of :data:`ACTING_MODES`
    :param clip: clips actions to the action bounds (the mixture is unsquashed: paper section 5)
    :param n_candidates: m, the policy samples CWP chooses among
    :param beta: CWP's temperature
    :param greedy: CWP without randomness, where randomness is unwanted (an exported policy): the most probable
        action of the CWP distribution instead of a draw from it (``"cwp_greedy"`` is ``"cwp"`` with ``greedy``).
        For ``"cwp"`` that is the limit of many candidates, argmax over the components of log w_k + Q(s, mu_k)/beta
        (noise-free samples of the policy reweighted by exp(Q/beta)); for ``"cwp_components"`` argmax_k Q(s, mu_k);
        ``"cwp_stochastic"`` takes the best of its (random) candidates
    :return: ``(B, A)`` actions
    """
    if check_acting_mode(mode) in _GREEDY_LIMITS:
        mode, greedy = _GREEDY_LIMITS[mode], True
    if mode == "deterministic":
        return clip(dist.mode())
    if mode == "densest":
        return clip(dist.densest_mean())
    if mode == "stochastic":
        return clip(dist.sample(1)[0])
    if greedy and mode == "cwp":
        candidates = clip(dist.component_means())  # (K, B, A)
        score = dist.log_weights().T + q_value(candidates) / beta  # (K, B)
    else:
        candidates = cwp_candidates(dist, mode, clip, n_candidates)  # (m, B, A)
        score = q_value(candidates)  # (m, B)
    if greedy:
        choice = score.argmax(dim=0)
    else:
        choice = th.multinomial(cwp_probabilities(score, beta), 1).squeeze(1)  # (B,)
    return candidates[choice, th.arange(candidates.shape[1], device=candidates.device)]


def choose_discrete_actions(
    dist: Categorical,
    q_values: Callable[[], th.Tensor],
    mode: str,
    n_candidates: int = 4,
    beta: float = 1.0,
    greedy: bool = False,
) -> th.Tensor:
    """
    The actions of a categorical policy under acting ``mode`` (see :data:`DISCRETE_ACTING_MODES`).

    :param dist: the policy at a batch of ``B`` states
    :param q_values: gives the ``(B, n_actions)`` values Q(s, ·) (only called by the CWP modes)
    :param mode: one of :data:`ACTING_MODES`
    :param n_candidates: m, the policy samples ``cwp_stochastic`` chooses among
    :param beta: CWP's temperature
    :param greedy: CWP takes the highest-valued candidate instead of sampling one (``"cwp_greedy"`` is ``"cwp"`` with
        ``greedy``)
    :return: ``(B,)`` int64 actions
    """
    if check_acting_mode(mode) in _GREEDY_LIMITS:
        mode, greedy = _GREEDY_LIMITS[mode], True
    if mode in ("deterministic", "densest"):
        return dist.mode()
    if mode == "stochastic":
        return dist.sample(1)[0]
    q_all = q_values()  # (B, n_actions)
    if mode == "cwp_stochastic":
        candidates = dist.sample(n_candidates)  # (m, B)
        q = q_all.T.gather(0, candidates)  # (m, B)
    else:
        candidates = th.arange(q_all.shape[1], device=q_all.device)[:, None].expand(-1, q_all.shape[0])  # (n, B)
        q = q_all.T
    choice = q.argmax(dim=0) if greedy else th.multinomial(cwp_probabilities(q, beta), 1).squeeze(1)
    return candidates[choice, th.arange(candidates.shape[1], device=candidates.device)]
