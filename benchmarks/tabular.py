"""
Tabular CRR (appendix A.1, Algorithm 2) on a small gridworld with a poor behaviour policy.

Makes ``benchmarks/results/tabular_improvement.png`` (the true-MDP return of π_i over iterations, for both rules, against
the behaviour policy and the optimal policy) and ``benchmarks/results/tabular_prop4_gap.png`` (proposition 4's gap
sup |Q^π − Q_B^π| against the dataset size), and prints the numbers as a markdown table.

Usage: ``python -m benchmarks.tabular [--out benchmarks/results]``
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from sb3_crr.cli import count_type
from sb3_crr.tabular import EmpiricalMDP, TabularCRR, gridworld_mdp, mdp_gap, sample_dataset

HEIGHT, WIDTH = 5, 5
PITS = ((2, 1), (2, 3))
GAMMA = 0.95
MAX_EPISODE_STEPS = 50
# up, right, down, left: drifts away from the goal in the bottom right corner
BEHAVIOUR_PROBS = np.array([0.3, 0.2, 0.2, 0.3])
RULES = {
    "binary (eq. 7)": dict(filter="binary"),
    "exp, β = 0.1 (eq. 8)": dict(filter="exp", beta=0.1),
    "exp, β = 1 (eq. 8)": dict(filter="exp", beta=1.0),
    "exp, KL ≤ 1 (eq. 6)": dict(filter="exp", kl_epsilon=1.0),
}


def improvement_curves(n_transitions: int, n_iterations: int, seed: int) -> dict[str, list[float]]:
    """True-MDP returns of π_0 … π_n for every rule, plus the reference policies."""
    mdp = gridworld_mdp(HEIGHT, WIDTH, pits=PITS, slip=0.1, gamma=GAMMA)
    behaviour = np.tile(BEHAVIOUR_PROBS, (mdp.n_states, 1))
    dataset = sample_dataset(mdp, behaviour, n_transitions, np.random.default_rng(seed), MAX_EPISODE_STEPS)
    emp = EmpiricalMDP.from_dataset(dataset, mdp.n_states, mdp.n_actions, GAMMA)
    curves = {}
    for name, kwargs in RULES.items():
        algo = TabularCRR(emp, **kwargs).learn(n_iterations)
        returns = [mdp.expected_return(policy) for policy in algo.policies]
        curves[name] = returns + [returns[-1]] * (n_iterations + 1 - len(returns))  # converged: flat
    optimal, _ = mdp.optimal()
    in_support, _ = emp.mdp.optimal(allowed=emp.mu > 0)
    curves["behaviour"] = [mdp.expected_return(behaviour)]
    curves["optimal (true MDP)"] = [mdp.expected_return(optimal)]
    curves["optimal in M_B within supp μ_B"] = [mdp.expected_return(in_support)]
    curves["coverage"] = [float(emp.state_seen.mean()), float(len(dataset))]
    return curves


def gap_curves(sizes: list[int], n_seeds: int) -> dict[str, np.ndarray]:
    """Proposition 4's gap for the behaviour policy and for CRR-binary's final policy, ``(len(sizes), n_seeds)``."""
    mdp = gridworld_mdp(HEIGHT, WIDTH, pits=PITS, slip=0.1, gamma=GAMMA)
    behaviour = np.tile(BEHAVIOUR_PROBS, (mdp.n_states, 1))
    gaps = {"π = behaviour": np.zeros((len(sizes), n_seeds)), "π = CRR binary on B": np.zeros((len(sizes), n_seeds))}
    for i, n in enumerate(sizes):
        for k in range(n_seeds):
            dataset = sample_dataset(mdp, behaviour, n, np.random.default_rng([n, k]), MAX_EPISODE_STEPS)
            emp = EmpiricalMDP.from_dataset(dataset, mdp.n_states, mdp.n_actions, GAMMA)
            gaps["π = behaviour"][i, k] = mdp_gap(mdp, emp, behaviour)
            gaps["π = CRR binary on B"][i, k] = mdp_gap(mdp, emp, TabularCRR(emp, "binary").learn(50).policy)
    return gaps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    parser.add_argument("--n-transitions", type=count_type(1), default=2000)
    parser.add_argument("--n-iterations", type=count_type(1), default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-seeds", type=count_type(1), default=10)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(args.out, exist_ok=True)
    curves = improvement_curves(args.n_transitions, args.n_iterations, args.seed)
    coverage, size = curves.pop("coverage")
    references = {name: curves.pop(name)[0] for name in list(curves) if len(curves[name]) == 1}
    fig, ax = plt.subplots(figsize=(7.5, 4))
    for name, returns in curves.items():
        ax.plot(range(len(returns)), returns, marker="o", markersize=3, label=name)
    for (name, value), style in zip(references.items(), ("k:", "k--", "g-."), strict=True):
        ax.axhline(value, linestyle=style[1:], color=style[0], label=name)
    ax.set_xlabel("iteration i")
    ax.set_ylabel("return of π_i in the true MDP")
    ax.set_title(f"Tabular CRR, {HEIGHT}x{WIDTH} gridworld, |B| = {int(size)}")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "tabular_improvement.png"), dpi=120)

    sizes = [100, 300, 1000, 3000, 10000, 30000, 100000]
    gaps = gap_curves(sizes, args.n_seeds)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, values in gaps.items():
        low, median, high = np.percentile(values, [25, 50, 75], axis=1)
        ax.errorbar(sizes, median, yerr=[median - low, high - median], marker="o", capsize=3, label=name)
    ax.plot(sizes, np.median(gaps["π = behaviour"][0]) * np.sqrt(sizes[0] / np.array(sizes)), "k:", label="∝ 1/√|B|")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("|B| (transitions)")
    ax.set_ylabel("sup |Q^π − Q_B^π| over supp d_B × supp π")
    ax.set_title(f"Proposition 4: median and quartiles over {args.n_seeds} datasets")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "tabular_prop4_gap.png"), dpi=120)

    print(f"|B| = {int(size)} transitions, {coverage:.0%} of the cells visited\n")
    print("| iteration | " + " | ".join(curves) + " |")
    print("|---" * (len(curves) + 1) + "|")
    for i in range(args.n_iterations + 1):
        print(f"| {i} | " + " | ".join(f"{returns[i]:.4f}" for returns in curves.values()) + " |")
    print()
    for name, value in references.items():
        print(f"- {name}: {value:.4f}")
    print("\n| |B| | " + " | ".join(f"{name}: median [25%, 75%]; mean" for name in gaps) + " |")
    print("|---" * (len(gaps) + 1) + "|")
    for i, n in enumerate(sizes):
        cells = [
            f"{np.median(v[i]):.4f} [{np.percentile(v[i], 25):.4f}, {np.percentile(v[i], 75):.4f}]; {v[i].mean():.4f}"
            for v in gaps.values()
        ]
        print(f"| {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
