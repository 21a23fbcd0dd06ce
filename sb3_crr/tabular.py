"""
Tabular Critic Regularized Regression (paper appendix A.1, Algorithm 2), in NumPy.

States and actions are indices ``0..S-1`` and ``0..A-1``. Every MDP here, true or empirical, has one extra absorbing
terminal state ``s_term`` with index ``S`` and value 0: its transitions have shape ``(S, A, S + 1)`` and column ``S`` is
the probability of terminating. Policies are ``(S, A)`` arrays whose rows sum to 1.

The empirical MDP follows appendix A.1 (and section 4.1 of Fujimoto et al., BCQ): P_B(s'|s,a) = N(s,a,s') / N(s,a);
unseen (s, a) and terminal transitions go to ``s_term``; μ_B(a|s) = N(s,a) / N(s), uniform on unseen states;
d_B(s) = N(s) / |B|.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from sb3_crr.settings import check_count, check_positive, check_real

FilterFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""A custom improvement rule ``(q, v, mu, policy) -> new policy``, all ``(S, A)`` but ``v`` ``(S,)``."""

BetaType = float | np.ndarray

# Above this many state-action pairs, ``evaluate(method="auto")`` iterates instead of solving (S·A)² linear systems.
EXACT_EVALUATION_MAX_PAIRS = 3000


@dataclasses.dataclass
class FiniteMDP:
    """
    A finite discounted MDP with an absorbing terminal state of index ``n_states``.

    :param transitions: ``(S, A, S + 1)`` P(s'|s, a); column ``S`` is the probability of terminating
    :param rewards: ``(S, A)`` deterministic reward r(s, a)
    :param gamma: discount factor
    :param initial: ``(S,)`` initial state distribution (used by ``expected_return`` and the sampler)
    """

    transitions: np.ndarray
    rewards: np.ndarray
    gamma: float
    initial: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.transitions = np.asarray(self.transitions, dtype=np.float64)
        self.rewards = np.asarray(self.rewards, dtype=np.float64)
        n_states, n_actions = self.rewards.shape
        if self.transitions.shape != (n_states, n_actions, n_states + 1):
            raise ValueError(
                f"transitions must have shape {(n_states, n_actions, n_states + 1)}, got {self.transitions.shape}"
            )
        if np.any(self.transitions < 0) or not np.allclose(self.transitions.sum(-1), 1.0):
            raise ValueError("each row of transitions must be a probability distribution over S + 1 next states")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.initial is not None:
            self.initial = np.asarray(self.initial, dtype=np.float64)
            if self.initial.shape != (n_states,) or not np.isclose(self.initial.sum(), 1.0):
                raise ValueError(f"initial must be a distribution of shape {(n_states,)}")

    @property
    def n_states(self) -> int:
        return self.rewards.shape[0]

    @property
    def n_actions(self) -> int:
        return self.rewards.shape[1]

    def evaluate(
        self, policy: np.ndarray, method: str = "auto", tol: float = 1e-10, max_iterations: int = 100_000
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Q^π and V^π of a policy.

        :param policy: ``(S, A)``
        :param method: ``"exact"`` (linear solve of (I − γ P Π) q = r), ``"iterative"`` (Bellman backups until the
            sup-norm error bound γ/(1−γ)·‖Q_{k+1} − Q_k‖ is below ``tol``), or ``"auto"`` (exact when S·A is small)
        :param tol: tolerance of the iterative method
        :param max_iterations: cap on Bellman backups
        :return: ``Q`` ``(S, A)`` and ``V`` ``(S,)``
        """
        policy = check_policy(policy, self.n_states, self.n_actions)
        if method == "auto":
            method = "exact" if self.n_states * self.n_actions <= EXACT_EVALUATION_MAX_PAIRS else "iterative"
        n_states, n_actions = self.n_states, self.n_actions
        p_next = self.transitions[:, :, :n_states]  # s_term has value 0
        if method == "exact":
            # Q(s,a) = r(s,a) + γ Σ_{s',a'} P(s'|s,a) π(a'|s') Q(s',a')
            p_pi = (p_next[:, :, :, None] * policy[None, None, :, :]).reshape(n_states * n_actions, n_states * n_actions)
            q = np.linalg.solve(np.eye(n_states * n_actions) - self.gamma * p_pi, self.rewards.reshape(-1))
            q = q.reshape(n_states, n_actions)
        elif method == "iterative":
            q = self.rewards.copy()
            threshold = tol * (1.0 - self.gamma) / max(self.gamma, 1e-12)
            for _ in range(max_iterations):
                q_new = self.rewards + self.gamma * p_next @ (policy * q).sum(-1)
                delta = np.abs(q_new - q).max()
                q = q_new
                if delta <= threshold:
                    break
            else:
                raise RuntimeError(f"iterative evaluation did not reach tol={tol} in {max_iterations} iterations")
        else:
            raise ValueError(f"method must be 'exact', 'iterative' or 'auto', got {method!r}")
        return q, (policy * q).sum(-1)

    def expected_return(self, policy: np.ndarray, method: str = "auto") -> float:
        """
        Expected discounted return E_{s_0 ~ initial} V^π(s_0).

        :param policy: ``(S, A)``
        :param method: see ``evaluate``
        :return: the return
        """
        if self.initial is None:
            raise ValueError("this MDP has no initial state distribution")
        return float(self.initial @ self.evaluate(policy, method)[1])

    def optimal(self, allowed: np.ndarray | None = None, max_iterations: int = 1000) -> tuple[np.ndarray, np.ndarray]:
        """
        An optimal deterministic policy by policy iteration, optionally restricted to a set of allowed actions.

        :param allowed: ``(S, A)`` bool, the actions the policy may take (every state needs one); all when omitted
        :param max_iterations: cap on policy-iteration steps
        :return: the policy ``(S, A)`` and its Q ``(S, A)``
        """
        allowed = np.ones(self.rewards.shape, dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
        if not allowed.any(-1).all():
            raise ValueError("every state needs at least one allowed action")
        first_allowed = allowed.argmax(-1)
        policy = np.eye(self.n_actions)[first_allowed]
        q, v = self.evaluate(policy)
        for _ in range(max_iterations):
            masked = np.where(allowed, q, -np.inf)
            best = masked.max(-1)
            # keep the current action unless another one is strictly (beyond round-off) better
            current = policy.argmax(-1)
            scale = 1e-10 * (1.0 + np.abs(best))
            improve = best > masked[np.arange(self.n_states), current] + scale
            if not improve.any():
                return policy, q
            new_actions = np.where(improve, masked.argmax(-1), current)
            policy = np.eye(self.n_actions)[new_actions]
            q, v = self.evaluate(policy)
        raise RuntimeError(f"policy iteration did not converge in {max_iterations} iterations")


def check_policy(policy: np.ndarray, n_states: int, n_actions: int) -> np.ndarray:
    """
    Check that ``policy`` is an ``(S, A)`` stochastic matrix.

    :param policy: the policy
    :param n_states: S
    :param n_actions: A
    :return: the policy as float64
    """
    policy = np.asarray(policy, dtype=np.float64)
    if policy.shape != (n_states, n_actions):
        raise ValueError(f"policy must have shape {(n_states, n_actions)}, got {policy.shape}")
    if np.any(policy < 0) or not np.allclose(policy.sum(-1), 1.0):
        raise ValueError("each row of the policy must be a probability distribution")
    return policy


@dataclasses.dataclass
class TabularDataset:
    """
    Transitions as index tuples (s, a, r, s', terminal). ``next_states[i]`` is ignored where ``terminals[i]``.

    :param states: ``(N,)`` int
    :param actions: ``(N,)`` int
    :param rewards: ``(N,)`` float
    :param next_states: ``(N,)`` int
    :param terminals: ``(N,)`` bool
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    terminals: np.ndarray

    def __post_init__(self) -> None:
        n = len(np.asarray(self.states))
        for name in ("states", "actions", "next_states"):
            values = _field(name, getattr(self, name), n)
            if values.dtype.kind not in "iu":
                if not (values.dtype.kind == "f" and np.all(values == np.round(values))):
                    raise ValueError(f"{name}: indices must be whole numbers, got {values.dtype} values that are not")
                values = values.astype(np.int64)  # whole numbers stored as floats: the same indices
            setattr(self, name, values)
        rewards = _field("rewards", self.rewards, n)
        if rewards.dtype.kind not in "iuf" or not np.isfinite(rewards).all():
            raise ValueError("rewards: must be finite numbers (NaN or inf would spread through every value)")
        self.rewards = rewards.astype(np.float64)
        terminals = _field("terminals", self.terminals, n)
        if terminals.dtype != bool and not np.isin(terminals, (0, 1)).all():
            raise ValueError(f"terminals: must be booleans (or 0/1), got dtype {terminals.dtype}")
        self.terminals = terminals.astype(bool)

    def __len__(self) -> int:
        return len(self.states)

    def is_coherent(self) -> bool:
        """Appendix A.1: every non-terminal next state is the state of some transition in the dataset."""
        sources = set(np.unique(self.states).tolist())
        dangling = np.unique(self.next_states[~self.terminals]).tolist()
        return all(s in sources for s in dangling)


def _field(name: str, values: np.ndarray, n: int) -> np.ndarray:
    """:return: ``values`` as an array, if it is 1-d of length ``n``; raises ``ValueError`` naming ``name`` otherwise"""
    values = np.asarray(values)
    if values.shape != (n,):
        raise ValueError(f"{name}: shape {values.shape}; every field is a 1-d array with one entry per transition ({n})")
    return values


@dataclasses.dataclass
class EmpiricalMDP:
    """
    The empirical MDP M_B of a dataset (appendix A.1) and the dataset's statistics.

    :param mdp: M_B as a ``FiniteMDP`` (P_B, rewards; unseen (s, a) terminate with ``unseen_reward``)
    :param counts: ``(S, A, S + 1)`` N(s, a, s'); terminal transitions are counted in column ``S``
    :param mu: ``(S, A)`` empirical behaviour policy μ_B
    :param d: ``(S,)`` empirical state distribution d_B
    """

    mdp: FiniteMDP
    counts: np.ndarray
    mu: np.ndarray
    d: np.ndarray

    @classmethod
    def from_dataset(
        cls, dataset: TabularDataset, n_states: int, n_actions: int, gamma: float, unseen_reward: float = 0.0
    ) -> EmpiricalMDP:
        """
        Build M_B from counts.

        :param dataset: the transitions
        :param n_states: S
        :param n_actions: A
        :param gamma: discount factor
        :param unseen_reward: r(s, a) for unseen pairs ("an arbitrary value" in appendix A.1)
        :return: the empirical MDP
        """
        states = np.asarray(dataset.states, dtype=np.int64)
        actions = np.asarray(dataset.actions, dtype=np.int64)
        terminals = np.asarray(dataset.terminals, dtype=bool)
        next_states = np.where(terminals, n_states, np.asarray(dataset.next_states, dtype=np.int64))
        if len(states) == 0:
            raise ValueError("the dataset is empty")
        for name, values, high in (
            ("states", states, n_states),
            ("actions", actions, n_actions),
            ("next_states (of non-terminal transitions)", next_states[~terminals], n_states),  # n_states is s_term's
        ):
            if len(values) == 0:
                continue
            if values.min() < 0 or values.max() >= high:
                raise ValueError(f"{name} must be indices in [0, {high}), got range [{values.min()}, {values.max()}]")
        counts = np.zeros((n_states, n_actions, n_states + 1))
        np.add.at(counts, (states, actions, next_states), 1.0)
        n_sa = counts.sum(-1)
        seen = n_sa > 0
        reward_sums = np.zeros((n_states, n_actions))
        np.add.at(reward_sums, (states, actions), np.asarray(dataset.rewards, dtype=np.float64))
        rewards = np.where(seen, reward_sums / np.maximum(n_sa, 1.0), unseen_reward)
        transitions = np.where(seen[:, :, None], counts / np.maximum(n_sa, 1.0)[:, :, None], 0.0)
        transitions[~seen, n_states] = 1.0  # unseen (s, a) go to s_term
        n_s = n_sa.sum(-1)
        mu = np.where(n_s[:, None] > 0, n_sa / np.maximum(n_s, 1.0)[:, None], 1.0 / n_actions)
        return cls(FiniteMDP(transitions, rewards, gamma), counts, mu, n_s / len(states))

    @property
    def seen(self) -> np.ndarray:
        """``(S, A)`` bool, N(s, a) > 0."""
        return self.counts.sum(-1) > 0

    @property
    def state_seen(self) -> np.ndarray:
        """``(S,)`` bool, s ∈ supp d_B."""
        return self.d > 0


def _per_state_beta(beta: BetaType, n_states: int) -> np.ndarray:
    beta = np.broadcast_to(np.asarray(beta, dtype=np.float64), (n_states,))
    if not np.all((beta > 0) & np.isfinite(beta)):
        raise ValueError(f"beta must be finite and > 0 (in every state), got {beta.min() if beta.size else beta}")
    return beta[:, None]


def exp_improvement(q: np.ndarray, v: np.ndarray, mu: np.ndarray, beta: BetaType) -> np.ndarray:
    """
    Eq. 8: π_{i+1}(a|s) ∝ exp((Q(s,a) − V(s)) / β(s)) μ_B(a|s).

    :param q: ``(S, A)`` Q^{π_i}
    :param v: ``(S,)`` V^{π_i}
    :param mu: ``(S, A)`` μ_B
    :param beta: temperature, a scalar or ``(S,)``
    :return: ``(S, A)`` π_{i+1}
    """
    beta = _per_state_beta(beta, q.shape[0])
    adv = q - v[:, None]
    # subtract the max over the support before exp (it cancels in the normalisation)
    exponent = np.where(mu > 0, adv, -np.inf)
    exponent = (exponent - exponent.max(-1, keepdims=True)) / beta
    weights = np.exp(exponent) * mu
    return weights / weights.sum(-1, keepdims=True)


def binary_improvement(q: np.ndarray, v: np.ndarray, mu: np.ndarray, tie_tol: float = 1e-10) -> np.ndarray:
    """
    Eq. 7's solution (proof of proposition 2): π_{i+1}(a|s) ∝ 1[Q(s,a) ≥ V(s)] μ_B(a|s).

    :param q: ``(S, A)`` Q^{π_i}
    :param v: ``(S,)`` V^{π_i}
    :param mu: ``(S, A)`` μ_B
    :param tie_tol: relative tolerance on ``≥``: V = Σ π Q is computed with round-off, so where every action of
        supp π ties, exact ``≥`` may hold for none of them
    :return: ``(S, A)`` π_{i+1}
    """
    keep = q >= v[:, None] - tie_tol * (1.0 + np.abs(v[:, None]))
    weights = keep * mu
    total = weights.sum(-1, keepdims=True)
    # total > 0 whenever supp π_i ⊆ supp μ_B (some action of supp π_i is ≥ its π_i-average); else keep μ_B
    return np.where(total > 0, weights / np.where(total > 0, total, 1.0), mu)


def kl_divergence(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """
    KL(p ‖ q) per row (``inf`` where p puts mass outside supp q).

    :param p: ``(S, A)``
    :param q: ``(S, A)``
    :return: ``(S,)``
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return terms.sum(-1)


def kl_constrained_improvement(
    q: np.ndarray, mu: np.ndarray, epsilon: float, n_bisections: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """
    Eq. 6: argmax_π Σ_a Q(s,a) π(a|s) s.t. KL(π(·|s) ‖ μ_B(·|s)) ≤ ε, in every state.

    Its solution is eq. 8 with the β(s) at which the constraint is tight (found by bisection on log β), or μ_B restricted
    to the best actions of the support where that policy already satisfies the constraint.

    :param q: ``(S, A)`` Q^{π_i}
    :param mu: ``(S, A)`` μ_B
    :param epsilon: the KL budget ε
    :param n_bisections: bisection steps
    :return: π_{i+1} ``(S, A)`` and the β(s) used ``(S,)`` (``0`` where the greedy-in-support policy is feasible)
    """
    n_states = q.shape[0]
    support = mu > 0
    masked = np.where(support, q, -np.inf)
    best = masked.max(-1, keepdims=True)
    spread = np.where(support, best - q, 0.0).max(-1)
    argmax_set = support & (masked >= best - 1e-12 * (1.0 + np.abs(best)))
    greedy = argmax_set * mu
    greedy /= greedy.sum(-1, keepdims=True)
    feasible_greedy = kl_divergence(greedy, mu) <= epsilon
    # KL(π_β ‖ μ) decreases from −log μ(argmax) to 0 as β grows: bisect for KL = ε, keeping ``hi`` feasible
    scale = np.maximum(spread, 1e-12)
    log_lo = np.log(scale) - 30.0
    log_hi = np.log(scale) + 30.0
    for _ in range(n_bisections):
        mid = 0.5 * (log_lo + log_hi)
        too_far = kl_divergence(exp_improvement(q, np.zeros(n_states), mu, np.exp(mid)), mu) > epsilon
        log_lo = np.where(too_far, mid, log_lo)
        log_hi = np.where(too_far, log_hi, mid)
    beta = np.exp(log_hi)
    policy = exp_improvement(q, np.zeros(n_states), mu, beta)
    policy = np.where(feasible_greedy[:, None], greedy, policy)
    return policy, np.where(feasible_greedy, 0.0, beta)


class TabularCRR:
    """
    Tabular CRR, Algorithm 2: start from π_0 = μ_B, then evaluate Q^{π_i} exactly in M_B and improve, repeatedly.

    :param empirical_mdp: the empirical MDP M_B
    :param filter: ``"exp"`` (eq. 8 with a fixed β, or eq. 6 with ``kl_epsilon``), ``"binary"`` (eq. 7), or a callable
        ``(q, v, mu, policy) -> new policy`` (for testing the property checks against other rules)
    :param beta: temperature of eq. 8, a scalar or an ``(S,)`` array β(s)
    :param kl_epsilon: if given with ``filter="exp"``, solve eq. 6 instead: β_i(s) is re-solved at every iteration so
        that KL(π_{i+1}(·|s) ‖ μ_B(·|s)) = ε (proposition 3's proof assumes this constraint)
    :param policy_tol: stop when max |π_{i+1} − π_i| ≤ policy_tol
    :param evaluation: the ``method`` of ``FiniteMDP.evaluate``
    """

    def __init__(
        self,
        empirical_mdp: EmpiricalMDP,
        filter: str | FilterFn = "exp",
        beta: BetaType = 1.0,
        kl_epsilon: float | None = None,
        policy_tol: float = 1e-10,
        evaluation: str = "auto",
    ) -> None:
        if not callable(filter) and filter not in ("exp", "binary"):
            raise ValueError(f"filter must be 'exp', 'binary' or a callable, got {filter!r}")
        if kl_epsilon is not None and filter != "exp":
            raise ValueError("kl_epsilon only applies to filter='exp'")
        if kl_epsilon is not None:
            check_positive("kl_epsilon", kl_epsilon, hint=" (the KL bound of eq. 6)")
        _per_state_beta(beta, empirical_mdp.mdp.n_states)  # validate
        self.empirical_mdp = empirical_mdp
        self.filter = filter
        self.beta = beta
        self.kl_epsilon = kl_epsilon
        self.policy_tol = policy_tol
        self.evaluation = evaluation
        self.policies: list[np.ndarray] = []
        self.q_values: list[np.ndarray] = []
        self.v_values: list[np.ndarray] = []
        self.betas: list[np.ndarray] = []
        self.converged = False

    @property
    def policy(self) -> np.ndarray:
        """The last policy π_i."""
        return self.policies[-1]

    def improve(self, q: np.ndarray, v: np.ndarray, policy: np.ndarray) -> np.ndarray:
        """
        One improvement step from Q^{π_i}, V^{π_i} and π_i.

        :param q: ``(S, A)``
        :param v: ``(S,)``
        :param policy: ``(S, A)`` π_i
        :return: ``(S, A)`` π_{i+1}
        """
        mu = self.empirical_mdp.mu
        if callable(self.filter):
            return self.filter(q, v, mu, policy)
        if self.filter == "binary":
            return binary_improvement(q, v, mu)
        if self.kl_epsilon is not None:
            new_policy, beta = kl_constrained_improvement(q, mu, self.kl_epsilon)
            self.betas.append(beta)
            return new_policy
        return exp_improvement(q, v, mu, self.beta)  # eq. 8

    def learn(self, n_iterations: int = 100) -> TabularCRR:
        """
        Run Algorithm 2 for ``n_iterations`` improvement steps or until the policy stops changing.

        ``policies[i]`` is π_i (``policies[0]`` = μ_B) and ``q_values[i]``, ``v_values[i]`` its Q and V in M_B.

        :param n_iterations: the most improvement steps
        :return: self
        """
        n_iterations = check_count("n_iterations", n_iterations, minimum=0)
        mdp = self.empirical_mdp.mdp
        if not self.policies:
            self.policies = [self.empirical_mdp.mu.copy()]
            q, v = mdp.evaluate(self.policies[0], self.evaluation)
            self.q_values, self.v_values = [q], [v]
        for _ in range(n_iterations):
            new_policy = self.improve(self.q_values[-1], self.v_values[-1], self.policies[-1])
            change = np.abs(new_policy - self.policies[-1]).max()
            q, v = mdp.evaluate(new_policy, self.evaluation)
            self.policies.append(new_policy)
            self.q_values.append(q)
            self.v_values.append(v)
            if change <= self.policy_tol:
                self.converged = True
                break
        return self


# Property checks (propositions 1-4), reusable by tests and benchmarks.


def support_violation(policy: np.ndarray, mu: np.ndarray, states: np.ndarray | None = None) -> float:
    """
    Proposition 1: the largest mass π(·|s) puts outside supp μ_B(·|s), over the given states.

    :param policy: ``(S, A)``
    :param mu: ``(S, A)`` μ_B
    :param states: ``(S,)`` bool mask (e.g. ``state_seen``); all states when omitted
    :return: 0 when supp π ⊆ supp μ_B
    """
    outside = np.where(mu > 0, 0.0, policy).sum(-1)
    if states is not None:
        outside = outside[np.asarray(states, dtype=bool)]
    return float(outside.max(initial=0.0))


def improvement_violation(q_values: list[np.ndarray]) -> float:
    """
    Propositions 2 and 3: the largest decrease max_{s,a} (Q^{π_i} − Q^{π_{i+1}}) over consecutive iterates.

    :param q_values: Q^{π_0}, Q^{π_1}, ...
    :return: ≤ 0 when the sequence is monotone
    """
    decreases = [float((prev - nxt).max()) for prev, nxt in zip(q_values[:-1], q_values[1:], strict=True)]
    return max(decreases, default=0.0)


def greedy_violation(q: np.ndarray, policy: np.ndarray, mu: np.ndarray, states: np.ndarray | None = None) -> float:
    """
    How far a policy is from greedy within the support: max_s (max_{a ∈ supp μ_B} Q(s,a) − Σ_a π(a|s) Q(s,a)).

    :param q: ``(S, A)`` the policy's own Q
    :param policy: ``(S, A)``
    :param mu: ``(S, A)`` μ_B
    :param states: ``(S,)`` bool mask; all states when omitted
    :return: 0 for a policy greedy within the support
    """
    gap = np.where(mu > 0, q, -np.inf).max(-1) - (policy * q).sum(-1)
    if states is not None:
        gap = gap[np.asarray(states, dtype=bool)]
    return float(gap.max(initial=0.0))


def mdp_gap(true_mdp: FiniteMDP, empirical_mdp: EmpiricalMDP, policy: np.ndarray) -> float:
    """
    Proposition 4: sup |Q^π − Q_B^π| over s ∈ supp d_B, a ∈ supp π(·|s).

    :param true_mdp: the MDP the data came from
    :param empirical_mdp: M_B
    :param policy: ``(S, A)`` π
    :return: the gap
    """
    q_true, _ = true_mdp.evaluate(policy)
    q_data, _ = empirical_mdp.mdp.evaluate(policy)
    mask = empirical_mdp.state_seen[:, None] & (policy > 0)
    return float(np.abs(q_true - q_data)[mask].max(initial=0.0))


# Random MDPs, gridworlds and datasets.


def random_mdp(
    n_states: int,
    n_actions: int,
    rng: np.random.Generator,
    gamma: float = 0.9,
    n_successors: int = 3,
    terminal_prob: float = 0.05,
) -> FiniteMDP:
    """
    A random MDP: each (s, a) moves to ``n_successors`` random states with Dirichlet weights, or terminates.

    :param n_states: S
    :param n_actions: A
    :param rng: random generator
    :param gamma: discount factor
    :param n_successors: number of possible next states of each (s, a)
    :param terminal_prob: largest probability of terminating from each (s, a) (drawn uniformly below it)
    :return: the MDP, with rewards uniform on [-1, 1] and a random initial distribution
    """
    transitions = np.zeros((n_states, n_actions, n_states + 1))
    k = min(n_successors, n_states)
    for s in range(n_states):
        for a in range(n_actions):
            successors = rng.choice(n_states, size=k, replace=False)
            transitions[s, a, successors] = rng.dirichlet(np.ones(k))
    done = rng.uniform(0.0, terminal_prob, size=(n_states, n_actions))
    transitions[:, :, :n_states] *= (1.0 - done)[:, :, None]
    transitions[:, :, n_states] = done
    rewards = rng.uniform(-1.0, 1.0, size=(n_states, n_actions))
    return FiniteMDP(transitions, rewards, gamma, rng.dirichlet(np.ones(n_states)))


def random_policy(n_states: int, n_actions: int, rng: np.random.Generator, support_prob: float = 1.0) -> np.ndarray:
    """
    A random stochastic policy whose actions are each in the support with probability ``support_prob``.

    :param n_states: S
    :param n_actions: A
    :param rng: random generator
    :param support_prob: probability that an action has non-zero probability (at least one always has)
    :return: ``(S, A)``
    """
    support = rng.random((n_states, n_actions)) < support_prob
    support[np.arange(n_states), rng.integers(n_actions, size=n_states)] = True
    weights = rng.dirichlet(np.ones(n_actions), size=n_states) * support
    return weights / weights.sum(-1, keepdims=True)


GRID_MOVES = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)])  # up, right, down, left


def gridworld_mdp(
    height: int = 5,
    width: int = 5,
    start: tuple[int, int] = (0, 0),
    goal: tuple[int, int] | None = None,
    pits: tuple[tuple[int, int], ...] = (),
    slip: float = 0.1,
    goal_reward: float = 1.0,
    pit_reward: float = -1.0,
    step_reward: float = 0.0,
    gamma: float = 0.95,
) -> FiniteMDP:
    """
    A gridworld: actions up, right, down, left; with probability ``slip`` the agent moves in a random direction
    instead; bumping into a wall leaves it in place. Entering the goal or a pit ends the episode.

    State ``r * width + c`` is cell (r, c); the goal and pit cells are states too, but never visited.

    :param height: rows
    :param width: columns
    :param start: start cell
    :param goal: goal cell (bottom right when omitted)
    :param pits: pit cells
    :param slip: probability of a random move
    :param goal_reward: reward for entering the goal
    :param pit_reward: reward for entering a pit
    :param step_reward: reward of every other step
    :param gamma: discount factor
    :return: the MDP, starting in ``start``
    """
    height, width = check_count("height", height), check_count("width", width)
    goal = (height - 1, width - 1) if goal is None else goal
    for name, cells in (("start", [start]), ("goal", [goal]), ("pits", list(pits))):
        outside = [tuple(cell) for cell in cells if not (0 <= cell[0] < height and 0 <= cell[1] < width)]
        if outside:
            raise ValueError(f"{name}: cells {outside} lie outside the {height}x{width} grid (rows and columns from 0)")
    check_real("slip", slip, 0.0, 1.0)
    n_states, n_actions = height * width, len(GRID_MOVES)
    transitions = np.zeros((n_states, n_actions, n_states + 1))
    rewards = np.zeros((n_states, n_actions))
    for row in range(height):
        for col in range(width):
            s = row * width + col
            for a in range(n_actions):
                move_probs = np.full(n_actions, slip / n_actions)
                move_probs[a] += 1.0 - slip
                for move, prob in zip(GRID_MOVES, move_probs, strict=True):
                    r2 = min(max(row + move[0], 0), height - 1)
                    c2 = min(max(col + move[1], 0), width - 1)
                    if (r2, c2) == goal:
                        transitions[s, a, n_states] += prob
                        rewards[s, a] += prob * goal_reward
                    elif (r2, c2) in pits:
                        transitions[s, a, n_states] += prob
                        rewards[s, a] += prob * pit_reward
                    else:
                        transitions[s, a, r2 * width + c2] += prob
                        rewards[s, a] += prob * step_reward
    initial = np.zeros(n_states)
    initial[start[0] * width + start[1]] = 1.0
    return FiniteMDP(transitions, rewards, gamma, initial)


def _cumulative(probs: np.ndarray) -> np.ndarray:
    cum = np.cumsum(probs, axis=-1)
    return cum / cum[..., -1:]  # last entry exactly 1, so a uniform draw in [0, 1) always lands on an outcome


def sample_dataset(
    mdp: FiniteMDP,
    behaviour: np.ndarray,
    n_transitions: int,
    rng: np.random.Generator,
    max_episode_steps: int | None = None,
) -> TabularDataset:
    """
    Roll out a behaviour policy in an MDP and log a coherent dataset of at least ``n_transitions`` transitions.

    Episodes start from ``mdp.initial`` and end on termination (or truncation after ``max_episode_steps``). Since the
    rewards of a ``FiniteMDP`` are expected rewards, r(s, a) is logged. To keep the dataset coherent (appendix A.1), the
    behaviour is then rolled on from every logged non-terminal next state that has no transition of its own, until it
    reaches a logged state or terminates, so a few more transitions than asked may be returned.

    :param mdp: the MDP (with an initial distribution)
    :param behaviour: ``(S, A)`` behaviour policy
    :param n_transitions: dataset size
    :param rng: random generator
    :param max_episode_steps: time limit of an episode (no limit when omitted)
    :return: the dataset
    """
    if mdp.initial is None:
        raise ValueError("sampling needs an MDP with an initial state distribution")
    n_transitions = check_count("n_transitions", n_transitions)
    if max_episode_steps is not None:
        max_episode_steps = check_count("max_episode_steps", max_episode_steps, hint=" (or None for no time limit)")
    behaviour = check_policy(behaviour, mdp.n_states, mdp.n_actions)
    n_states = mdp.n_states
    cum_initial, cum_behaviour, cum_next = _cumulative(mdp.initial), _cumulative(behaviour), _cumulative(mdp.transitions)
    log: list[tuple[int, int, int]] = []
    sources: set[int] = set()

    def step(state: int) -> int:
        action = int(np.searchsorted(cum_behaviour[state], rng.random(), side="right"))
        next_state = int(np.searchsorted(cum_next[state, action], rng.random(), side="right"))
        log.append((state, action, next_state))
        sources.add(state)
        return next_state

    state, t = int(np.searchsorted(cum_initial, rng.random(), side="right")), 0
    while len(log) < n_transitions:
        state, t = step(state), t + 1
        if state == n_states or (max_episode_steps is not None and t >= max_episode_steps):
            state, t = int(np.searchsorted(cum_initial, rng.random(), side="right")), 0
    dangling = {s_next for _, _, s_next in log if s_next != n_states and s_next not in sources}
    while dangling:
        state = dangling.pop()
        while state != n_states and state not in sources:
            state = step(state)
        dangling.discard(state)
    states, actions, next_states = (np.array(column, dtype=np.int64) for column in zip(*log, strict=True))
    terminals = next_states == n_states
    return TabularDataset(states, actions, mdp.rewards[states, actions], next_states, terminals)
