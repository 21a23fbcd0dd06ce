"""
The critic step by step, sb3_crr against d3rlpy: the same dataset, batch, learning rate, networks and target copies
(every 100 steps), CRR binary max; every ``--every`` gradient steps both are measured on one fixed batch of dataset
transitions with the same functions: the mean Q(s, a), the TD error against r + γ Q_target(s', a'), a' ~ π_target
(measured half-way between two target copies, where the critic has had 50 steps to fit its target), and the binary
max filter's kept fraction (the share of the batch with Q(s, a) > max_j Q(s, a_j), a_j ~ π).

``python -m benchmarks.critic_check --steps 3000`` (writes benchmarks/results/critic_check.md)
"""

from __future__ import annotations

import argparse
import pathlib
from collections.abc import Callable
from typing import Any

import torch as th

from benchmarks import d3rlpy_baselines
from sb3_crr import CRR
from sb3_crr.buffers import OfflineReplayBuffer
from sb3_crr.cli import CARTPOLE
from sb3_crr.datasets import load_dataset

HERE = pathlib.Path(__file__).resolve().parent

RESULTS = HERE / "results" / "critic_check.md"
# name -> sb3_crr policy keywords (None: d3rlpy's CRR, whose critic is scalar and trained with MSE)
CRITICS: dict[str, dict[str, Any] | None] = {
    "sb3_crr scalar (n_atoms=1), 1 Gaussian": dict(n_atoms=1, n_components=1),
    "sb3_crr categorical (21 atoms), 1 Gaussian": dict(n_atoms=21, n_components=1),
    "d3rlpy CRR (scalar), its Gaussian": None,
}

# (Q(s, a) for a (m, B, A) or (B, A) action batch, target value of (s', a' ~ π_target), m policy samples)
Probe = tuple[
    Callable[[th.Tensor, th.Tensor], th.Tensor], Callable[[th.Tensor], th.Tensor], Callable[[th.Tensor, int], th.Tensor]
]


def _measure(probe: Probe, batch: Any, gamma: float) -> dict[str, float]:
    q_value, target_value, policy_samples = probe
    with th.no_grad():
        obs, actions = batch.observations, batch.actions
        q = q_value(obs, actions)
        target = batch.rewards.squeeze(1) + gamma * (1 - batch.dones.squeeze(1)) * target_value(batch.next_observations)
        samples = policy_samples(obs, 4)  # (m, B, A)
        q_samples = th.stack([q_value(obs, sample) for sample in samples])
        kept = (q > q_samples.max(dim=0).values).float().mean()
    return {"q_mean": q.mean().item(), "td_mse": ((q - target) ** 2).mean().item(), "kept": kept.item()}


def _sb3_probe(model: CRR) -> Probe:
    policy = model.policy

    def target_value(next_obs: th.Tensor) -> th.Tensor:
        return policy.critic_target.q_value(next_obs, policy.clip_actions(policy.actor_target(next_obs).sample(1)[0]))

    return (
        lambda obs, a: policy.critic.q_value(obs, a),
        target_value,
        lambda obs, m: policy.clip_actions(policy.actor(obs).sample(m)),
    )


def _d3rlpy_probe(algo: Any) -> Probe:
    from d3rlpy.models.torch import build_gaussian_distribution

    impl = algo.impl

    def dist(module: Any, obs: th.Tensor) -> Any:
        return build_gaussian_distribution(module(obs))

    return (
        lambda obs, a: impl._q_func_forwarder.compute_expected_q(obs, a, "min").view(-1),
        lambda next_obs: impl._targ_q_func_forwarder.compute_target(
            next_obs, dist(impl._modules.targ_policy, next_obs).sample(), reduction="min"
        ).view(-1),
        lambda obs, m: dist(impl._modules.policy, obs).sample_n(m).transpose(0, 1),
    )


def run(name: str, steps: int, every: int, seed: int, batch: Any) -> list[dict[str, float]]:
    """Train one critic's CRR and measure it at ``every/2, every/2 + every, ...`` steps (mid-way between copies)."""
    th.manual_seed(seed)
    checkpoints = list(range(every // 2, steps + 1, every))
    kwargs = CRITICS[name]
    common = dict(batch_size=256, learning_rate=3e-4)
    records: list[dict[str, float]] = []
    if kwargs is not None:
        # raw observations, one-step TD and a plain MLP critic, as d3rlpy's critic here and as the committed results were made
        model = CRR(
            "MlpPolicy", CARTPOLE, filter="binary", advantage="max", seed=seed,
            policy_kwargs={"critic_layer_norm": False, **kwargs}, normalize_observations=False, n_step=1, **common,
        )  # fmt: skip
        done = 0
        for step in checkpoints:
            model.learn(step - done, reset_num_timesteps=done == 0)
            done = step
            records.append({"step": step, **_measure(_sb3_probe(model), batch, model.gamma)})
        return records

    def on_epoch(algo: Any, _epoch: int, _step: int) -> None:
        if algo.grad_step in checkpoints:
            records.append({"step": algo.grad_step, **_measure(_d3rlpy_probe(algo), batch, 0.99)})

    import logging

    import d3rlpy
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    d3rlpy.seed(seed)
    algo = d3rlpy_baselines.make_algo("d3rlpy_crr", crr_kwargs=dict(weight_type="binary", advantage_type="max"), **common)
    algo.fit(
        d3rlpy_baselines.to_mdp_dataset(load_dataset(CARTPOLE)),
        n_steps=checkpoints[-1],
        n_steps_per_epoch=every // 2,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        show_progress=False,
        save_interval=10**9,
        epoch_callback=on_epoch,
    )
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    buffer = OfflineReplayBuffer(load_dataset(CARTPOLE), gamma=0.99)
    batch = buffer.get(th.randint(len(buffer), (4096,), generator=th.Generator().manual_seed(123)))
    results = {name: run(name, args.steps, args.every, args.seed, batch) for name in CRITICS}
    steps = [record["step"] for record in next(iter(results.values()))]
    lines = [
        "# The critic step by step: sb3_crr against d3rlpy (cartpole-swingup, CRR binary max)",
        "",
        f"Command: `python -m benchmarks.critic_check --steps {args.steps} --every {args.every} --seed {args.seed}`. "
        "Batch 256, learning rate 3e-4, 256x256 networks, targets copied every 100 steps, raw observations; "
        "measured on one fixed batch of 4096 dataset transitions (the same for all) half-way between target copies.",
        "",
        "| critic | measure | " + " | ".join(str(s) for s in steps) + " |",
        "|---|---|" + "---|" * len(steps),
    ]
    for name, records in results.items():
        for key, label in (("q_mean", "mean Q(s, a)"), ("td_mse", "TD error (MSE)"), ("kept", "kept fraction")):
            lines.append(f"| {name} | {label} | " + " | ".join(f"{r[key]:.3g}" for r in records) + " |")
    rewards = batch.rewards.numpy()
    lines += ["", f"Mean reward of the batch: {rewards.mean():.3f} (r̄ / (1 − γ) = {rewards.mean() / 0.01:.1f}).", ""]
    RESULTS.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
