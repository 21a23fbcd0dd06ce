"""
Tabular CRR (appendix A.1, Algorithm 2): propositions 1-4 as property tests, and a bridge to ``sb3_crr.losses``.

Tolerances: Q values here are bounded by max|r| / (1 − γ) = 10, and the linear solves are accurate to ~1e-13, so
"≥" between Q functions is checked up to ``TOL = 1e-9``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sb3_crr import losses
from sb3_crr.tabular import (
    EmpiricalMDP,
    FiniteMDP,
    TabularCRR,
    TabularDataset,
    binary_improvement,
    exp_improvement,
    greedy_violation,
    gridworld_mdp,
    improvement_violation,
    kl_divergence,
    mdp_gap,
    random_mdp,
    random_policy,
    sample_dataset,
    support_violation,
)

th.set_num_threads(1)

TOL = 1e-9
GAMMA = 0.9
PROPERTY_SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def make_problem(
    seed: int, n_states: int, n_actions: int, n_transitions: int, support_prob: float
) -> tuple[FiniteMDP, np.ndarray, EmpiricalMDP]:
    """A random MDP, a behaviour policy with some actions never taken, and the empirical MDP of a sampled dataset."""
    rng = np.random.default_rng(seed)
    mdp = random_mdp(n_states, n_actions, rng, gamma=GAMMA, terminal_prob=0.2)
    behaviour = random_policy(n_states, n_actions, rng, support_prob=support_prob)
    dataset = sample_dataset(mdp, behaviour, n_transitions, rng)
    return mdp, behaviour, EmpiricalMDP.from_dataset(dataset, n_states, n_actions, GAMMA)


problems = st.builds(
    make_problem,
    seed=st.integers(0, 2**32 - 1),
    n_states=st.integers(1, 6),
    n_actions=st.integers(1, 4),
    n_transitions=st.integers(1, 300),
    support_prob=st.floats(0.2, 1.0),
)


def run_crr(empirical_mdp: EmpiricalMDP, rule: str, n_iterations: int = 30) -> TabularCRR:
    if rule == "binary":
        return TabularCRR(empirical_mdp, "binary").learn(n_iterations)
    if rule == "exp_kl":
        return TabularCRR(empirical_mdp, "exp", kl_epsilon=0.3).learn(n_iterations)
    if rule == "exp_state_beta":
        beta = np.linspace(0.2, 2.0, empirical_mdp.mdp.n_states)
        return TabularCRR(empirical_mdp, "exp", beta=beta).learn(n_iterations)
    return TabularCRR(empirical_mdp, "exp", beta=float(rule.removeprefix("exp_"))).learn(n_iterations)


# The empirical MDP and the sampler


@PROPERTY_SETTINGS
@given(problem=problems)
def test_empirical_mdp(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP]) -> None:
    mdp, behaviour, emp = problem
    n_states = mdp.n_states
    np.testing.assert_allclose(emp.mu.sum(-1), 1.0)
    np.testing.assert_allclose(emp.d.sum(), 1.0)
    # μ_B is uniform on unseen states, and only ever takes actions of the behaviour policy
    np.testing.assert_allclose(emp.mu[~emp.state_seen], 1.0 / mdp.n_actions)
    assert support_violation(emp.mu, behaviour, emp.state_seen) == 0.0
    # unseen (s, a) go to s_term; seen ones keep the true rewards (deterministic r)
    np.testing.assert_array_equal(emp.mdp.transitions[~emp.seen, n_states], 1.0)
    np.testing.assert_allclose(emp.mdp.rewards[emp.seen], mdp.rewards[emp.seen])
    # P_B only moves where the true MDP can move
    assert np.all(emp.mdp.transitions[emp.seen] <= (mdp.transitions[emp.seen] > 0))
    # coherence: every non-terminal successor of a seen pair is a seen state
    successors = (emp.mdp.transitions[emp.seen][:, :n_states] > 0).any(0)
    assert np.all(emp.state_seen[successors])


def test_sampler_coherent_with_time_limit() -> None:
    rng = np.random.default_rng(0)
    mdp = random_mdp(8, 3, rng, terminal_prob=0.0)
    behaviour = random_policy(8, 3, rng)
    for n in (1, 5, 50):
        dataset = sample_dataset(mdp, behaviour, n, rng, max_episode_steps=3)
        assert len(dataset) >= n and dataset.is_coherent()
        assert not dataset.terminals.any()
    broken = TabularDataset(np.array([0]), np.array([0]), np.array([0.0]), np.array([1]), np.array([False]))
    assert not broken.is_coherent()
    # a non-terminal transition into index S (the terminal state's) is not a state of the MDP
    beyond = TabularDataset(np.array([0]), np.array([0]), np.array([0.0]), np.array([8]), np.array([False]))
    with pytest.raises(ValueError, match=r"next_states \(of non-terminal transitions\) must be indices in \[0, 8\)"):
        EmpiricalMDP.from_dataset(beyond, 8, 3, 0.9)


@pytest.mark.parametrize("seed", range(3))
def test_iterative_evaluation_matches_exact(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_mdp(20, 4, rng, gamma=0.95)
    policy = random_policy(20, 4, rng, support_prob=0.5)
    q_exact, v_exact = mdp.evaluate(policy, "exact")
    q_iter, v_iter = mdp.evaluate(policy, "iterative", tol=1e-10)
    assert np.abs(q_exact - q_iter).max() <= 1e-10
    assert np.abs(v_exact - v_iter).max() <= 1e-10
    # Bellman equation Q = r + γ P V
    np.testing.assert_allclose(q_exact, mdp.rewards + mdp.gamma * mdp.transitions[:, :, :20] @ v_exact, atol=1e-12)


# Proposition 1: supp π_i ⊆ supp μ_B


@PROPERTY_SETTINGS
@given(problem=problems, rule=st.sampled_from(["binary", "exp_1.0", "exp_0.05", "exp_kl", "exp_state_beta"]))
def test_proposition_1_support(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP], rule: str) -> None:
    _, _, emp = problem
    algo = run_crr(emp, rule)
    for policy in algo.policies:
        assert support_violation(policy, emp.mu, emp.state_seen) == 0.0


def leaky_exp(q: np.ndarray, v: np.ndarray, mu: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """A broken rule: eq. 8 mixed with 1% of the uniform policy, which leaves the support."""
    return 0.99 * exp_improvement(q, v, mu, 1.0) + 0.01 / mu.shape[1]


def test_proposition_1_check_catches_leaky_rule() -> None:
    _, _, emp = make_problem(seed=3, n_states=5, n_actions=4, n_transitions=200, support_prob=0.4)
    assert (emp.mu[emp.state_seen] == 0).any()  # some seen state has an action outside the support
    algo = TabularCRR(emp, leaky_exp).learn(3)
    assert support_violation(algo.policies[1], emp.mu, emp.state_seen) >= 0.01 / 4 - 1e-12


# Propositions 2 and 3: Q_B^{π_{i+1}} ≥ Q_B^{π_i}


@PROPERTY_SETTINGS
@given(problem=problems, rule=st.sampled_from(["binary", "exp_kl"]))
def test_propositions_2_3_monotone_improvement(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP], rule: str) -> None:
    _, _, emp = problem
    algo = run_crr(emp, rule)
    assert improvement_violation(algo.q_values) <= TOL
    if rule == "exp_kl":
        # eq. 6's constraint holds at every iterate
        assert all(kl_divergence(policy, emp.mu).max() <= 0.3 + 1e-9 for policy in algo.policies)


@PROPERTY_SETTINGS
@given(problem=problems, rule=st.sampled_from(["exp_1.0", "exp_0.05", "exp_state_beta"]))
def test_proposition_3_first_step_fixed_beta(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP], rule: str) -> None:
    # With a fixed β, π_1 maximises E_π Q_0 − β KL(π ‖ μ_B) and π_0 = μ_B has KL 0, so the first step improves.
    _, _, emp = problem
    algo = run_crr(emp, rule, n_iterations=1)
    assert improvement_violation(algo.q_values) <= TOL


def test_proposition_3_fails_with_fixed_beta() -> None:
    # Proposition 3's proof needs every π_i inside the KL ball of eq. 6, i.e. β_i(s) re-solved at every iteration.
    # With one fixed β the prior stays μ_B while Q changes, and a later step can lower Q: the check finds such a case
    # among a few random problems, while the KL-constrained rule stays monotone on the same problems.
    found = None
    for seed in range(300):
        rng = np.random.default_rng(seed)
        problem = make_problem(seed, int(rng.integers(2, 7)), int(rng.integers(2, 5)), int(rng.integers(5, 200)), 0.6)
        fixed = run_crr(problem[2], "exp_1.0")
        if improvement_violation(fixed.q_values) > 1e-3:
            found = problem
            break
    assert found is not None, "expected fixed-β eq. 8 to break monotonicity on some random problem"
    assert improvement_violation(run_crr(found[2], "exp_kl").q_values) <= TOL
    assert improvement_violation(run_crr(found[2], "binary").q_values) <= TOL


def anti_binary(q: np.ndarray, v: np.ndarray, mu: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """A broken rule: keeps the actions *below* the value, 1[Q ≤ V] μ_B."""
    return binary_improvement(-q, -v, mu)


def test_propositions_2_3_check_catches_worsening_rule() -> None:
    _, _, emp = make_problem(seed=1, n_states=5, n_actions=3, n_transitions=300, support_prob=1.0)
    algo = TabularCRR(emp, anti_binary).learn(5)
    assert support_violation(algo.policy, emp.mu, emp.state_seen) == 0.0  # safe, but...
    assert improvement_violation(algo.q_values) > 1e-2  # ...not an improvement


# Fixed points: binary is greedy within the support; exp approaches it as β → 0


@PROPERTY_SETTINGS
@given(problem=problems)
def test_binary_fixed_point_is_greedy_in_support(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP]) -> None:
    _, _, emp = problem
    algo = TabularCRR(emp, "binary").learn(200)
    assert algo.converged
    assert greedy_violation(algo.q_values[-1], algo.policy, emp.mu) <= TOL
    # and so it is optimal in M_B among the policies that stay in the support
    _, q_star = emp.mdp.optimal(allowed=emp.mu > 0)
    v_star = np.where(emp.mu > 0, q_star, -np.inf).max(-1)
    assert np.abs(algo.v_values[-1] - v_star).max() <= 1e-8


@settings(max_examples=20, deadline=None)
@given(problem=problems)
def test_exp_approaches_greedy_as_beta_shrinks(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP]) -> None:
    _, _, emp = problem
    _, q_star = emp.mdp.optimal(allowed=emp.mu > 0)
    v_star = np.where(emp.mu > 0, q_star, -np.inf).max(-1)
    gaps = []
    for beta in (1.0, 0.1, 0.01, 0.001):
        algo = TabularCRR(emp, "exp", beta=beta).learn(200)
        gaps.append(np.abs(algo.v_values[-1] - v_star).max())
    # rewards lie in [-1, 1]: at β = 1e-3 the exp policy's value is that of the greedy-in-support fixed point
    assert gaps[-1] <= 1e-2
    assert gaps[-1] <= gaps[0] + TOL


# Proposition 4: sup |Q^π − Q_B^π| over the data's support → 0 as |B| grows


@pytest.mark.parametrize("mdp_seed", range(3))
def test_proposition_4_gap_shrinks(mdp_seed: int) -> None:
    n_states, n_actions, sizes, n_datasets = 5, 3, (30, 100, 300, 1000, 3000, 10000), 6
    rng = np.random.default_rng(1000 + mdp_seed)
    mdp = random_mdp(n_states, n_actions, rng, gamma=0.8, terminal_prob=0.2)
    behaviour = random_policy(n_states, n_actions, rng, support_prob=0.7)
    # a fixed policy inside the behaviour's support (outside it S(s, a) stays empty and Q_B(s, a) arbitrary)
    policy = random_policy(n_states, n_actions, rng) * (behaviour > 0)
    policy /= policy.sum(-1, keepdims=True)
    mean_gaps = []
    for n in sizes:
        gaps = []
        for k in range(n_datasets):
            dataset = sample_dataset(mdp, behaviour, n, np.random.default_rng([mdp_seed, n, k]))
            gaps.append(mdp_gap(mdp, EmpiricalMDP.from_dataset(dataset, n_states, n_actions, 0.8), policy))
        mean_gaps.append(np.mean(gaps))
    assert np.all(np.diff(mean_gaps) < 0), mean_gaps
    assert mean_gaps[-1] <= 0.25 * mean_gaps[0], mean_gaps


@PROPERTY_SETTINGS
@given(problem=problems, seed=st.integers(0, 2**32 - 1))
def test_proposition_4_bound(problem: tuple[FiniteMDP, np.ndarray, EmpiricalMDP], seed: int) -> None:
    # The proof's Hölder step: where every pair of supp d_B × supp π is seen (so r_B = r there),
    # sup |Q^π − Q_B^π| ≤ γ max|r| / (1 − γ)² · sup ‖P(·|s,a) − P_B(·|s,a)‖₁ (the paper's bound without its γ < 1).
    mdp, behaviour, emp = problem
    policy = random_policy(mdp.n_states, mdp.n_actions, np.random.default_rng(seed)) * (emp.mu > 0)
    policy /= policy.sum(-1, keepdims=True)
    pairs = emp.state_seen[:, None] & (policy > 0)
    assert np.all(emp.seen[pairs])
    l1 = np.abs(mdp.transitions - emp.mdp.transitions).sum(-1)[pairs].max()
    bound = GAMMA * np.abs(mdp.rewards).max() / (1 - GAMMA) ** 2 * l1
    assert mdp_gap(mdp, emp, policy) <= bound + TOL


# Bridge to the deep implementation: sb3_crr.losses gives the same one-step improvement


def deep_step(
    emp: EmpiricalMDP, dataset: TabularDataset, q: np.ndarray, policy: np.ndarray, kind: str, advantage: str, beta: float
) -> tuple[np.ndarray, np.ndarray]:
    """
    The policy that maximises CRR's weighted regression E_{(s,a)~B}[f(s,a) log π(a|s)] for a tabular π.

    The deep estimator averages Q over m samples a_j ~ π(·|s); to get the exact expectation V(s) = Σ_a π(a|s) Q(s,a) we
    pass every action as a "sample", importance-weighted: mean_j [A π(a_j|s) Q(s,a_j)] = V(s). For the max estimator,
    actions outside supp π get −inf. The optimum of Σ_k w_k log π(a_k|s_k) over tabular π is
    π(a|s) = Σ_{k: s_k=s, a_k=a} w_k / Σ_{k: s_k=s} w_k; returns it and the per-state total weight.
    """
    n_states, n_actions = q.shape
    states, actions = th.as_tensor(dataset.states), th.as_tensor(dataset.actions)
    q_t, pi_t = th.as_tensor(q), th.as_tensor(policy)
    q_data = q_t[states, actions]
    if advantage == "mean":
        q_samples = (n_actions * pi_t[states] * q_t[states]).T  # (m = A, B)
    else:
        q_samples = th.where(pi_t[states] > 0, q_t[states], -th.inf).T
    adv = losses.advantage(q_data, q_samples, advantage)
    weights = losses.filter_weights(adv, kind, beta=beta, max_weight=float("inf"))
    totals = th.zeros(n_states, n_actions, dtype=th.float64).index_put_((states, actions), weights, accumulate=True)
    per_state = totals.sum(-1, keepdim=True)
    improved = th.where(per_state > 0, totals / per_state.clamp(min=1e-300), th.as_tensor(emp.mu))
    # the closed form is a stationary point of losses.actor_loss (its gradient w.r.t. the logits vanishes)
    logits = th.log(improved.clamp(min=1e-300)).requires_grad_(True)
    loss = losses.actor_loss(th.log_softmax(logits, dim=-1)[states, actions], weights)
    (grad,) = th.autograd.grad(loss, logits)
    assert grad.abs().max() <= 1e-10 * (1.0 + weights.max())
    return improved.numpy(), per_state.squeeze(-1).numpy()


def bridge_problem(seed: int, n_states: int, n_actions: int, n_transitions: int) -> tuple[EmpiricalMDP, TabularDataset]:
    rng = np.random.default_rng(seed)
    mdp = random_mdp(n_states, n_actions, rng, gamma=GAMMA, terminal_prob=0.2)
    behaviour = random_policy(n_states, n_actions, rng, support_prob=0.7)
    dataset = sample_dataset(mdp, behaviour, n_transitions, rng)
    emp = EmpiricalMDP.from_dataset(dataset, n_states, n_actions, GAMMA)
    return emp, dataset


bridge_args = dict(
    seed=st.integers(0, 2**32 - 1),
    n_states=st.integers(1, 6),
    n_actions=st.integers(1, 4),
    n_transitions=st.integers(1, 200),
    n_steps=st.integers(0, 3),
)


@settings(max_examples=30, deadline=None)
@given(**bridge_args, beta=st.floats(0.1, 3.0), advantage=st.sampled_from(["mean", "max"]))
def test_bridge_exp(
    seed: int, n_states: int, n_actions: int, n_transitions: int, n_steps: int, beta: float, advantage: str
) -> None:
    emp, dataset = bridge_problem(seed, n_states, n_actions, n_transitions)
    algo = TabularCRR(emp, "exp", beta=beta).learn(n_steps)
    q, v, policy = algo.q_values[-1], algo.v_values[-1], algo.policies[-1]
    deep, _ = deep_step(emp, dataset, q, policy, "exp", advantage, beta)
    # exp's baseline is constant per state, so "mean" and "max" give the same normalised policy (eq. 8)
    seen = emp.state_seen
    np.testing.assert_allclose(deep[seen], algo.improve(q, v, policy)[seen], atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(**bridge_args)
def test_bridge_binary(seed: int, n_states: int, n_actions: int, n_transitions: int, n_steps: int) -> None:
    emp, dataset = bridge_problem(seed, n_states, n_actions, n_transitions)
    algo = TabularCRR(emp, "binary").learn(n_steps)
    q, v, policy = algo.q_values[-1], algo.v_values[-1], algo.policies[-1]
    deep, total_weight = deep_step(emp, dataset, q, policy, "binary", "mean", 1.0)
    tabular = algo.improve(q, v, policy)
    # losses.filter_weights uses 1[A > 0], the tabular rule 1[Q ≥ V]: they differ only on ties A = 0.
    adv = q - v[:, None]
    near_tie = ((np.abs(adv) <= 1e-9 * (1 + np.abs(v[:, None]))) & (emp.mu > 0)).any(-1)
    clean = emp.state_seen & ~near_tie
    np.testing.assert_allclose(deep[clean], tabular[clean], atol=1e-12)
    # Ties are not rare: at a state with one logged action, or wherever every action of supp π_i has the same Q, A = 0
    # exactly in exact arithmetic, and the deep side's sign of A is round-off. There 1[A > 0] keeps a subset of the
    # tabular rule's actions, or none at all: then every weight of the state is 0, its data drop out of the deep loss
    # and its policy is left undetermined (this test falls back to μ_B), while the tabular rule keeps the tied actions.
    dropped = emp.state_seen & (total_weight == 0)
    tie_states = emp.state_seen & near_tie & ~dropped
    assert np.all((deep[tie_states] > 0) <= (tabular[tie_states] > 0))
    scale = 1e-9 * (1.0 + np.abs(v).max())
    assert np.all(np.abs(adv[dropped][policy[dropped] > 0]) <= scale)  # only all-tie states can be dropped


def test_gridworld_is_a_valid_mdp() -> None:
    mdp = gridworld_mdp(4, 4, pits=((1, 1),), slip=0.2)
    policy, q = mdp.optimal()
    assert mdp.expected_return(policy) > mdp.expected_return(np.full((16, 4), 0.25))
    assert 0 < mdp.expected_return(policy) < 1


def test_bad_tabular_inputs_are_refused_naming_the_field():
    ok = dict(states=[0, 1], actions=[1, 0], rewards=[0.5, 1.0], next_states=[1, 0], terminals=[False, True])
    assert TabularDataset(**{**ok, "states": [0.0, 1.0]}).states.dtype == np.int64  # whole numbers as floats: the same
    for change, message in (
        (dict(states=[0.7, 1]), "states: indices must be whole numbers"),
        (dict(rewards=[np.nan, 1.0]), "rewards: must be finite"),
        (dict(actions=[1, 0, 1]), r"actions: shape \(3,\); every field is a 1-d array with one entry per transition \(2\)"),
        (dict(terminals=[0.5, 1]), "terminals: must be booleans"),
    ):
        with pytest.raises(ValueError, match=message):
            TabularDataset(**{**ok, **change})
    empirical = EmpiricalMDP.from_dataset(TabularDataset(**ok), n_states=2, n_actions=2, gamma=0.9)
    for beta in (np.inf, np.nan, -1.0):
        with pytest.raises(ValueError, match="beta must be finite and > 0"):
            TabularCRR(empirical, beta=beta)
    with pytest.raises(ValueError, match="kl_epsilon must be a finite number > 0"):
        TabularCRR(empirical, kl_epsilon=-1.0)
    with pytest.raises(ValueError, match="n_iterations must be a whole number >= 0"):
        TabularCRR(empirical).learn(-3)
    with pytest.raises(ValueError, match=r"goal: cells \[\(7, 7\)\] lie outside the 5x5 grid"):
        gridworld_mdp(goal=(7, 7))
    with pytest.raises(ValueError, match="start: cells"):
        gridworld_mdp(start=(-1, 0))
    mdp = gridworld_mdp()
    with pytest.raises(ValueError, match="n_transitions must be a whole number >= 1"):
        sample_dataset(mdp, np.full((25, 4), 0.25), 0, np.random.default_rng(0))
