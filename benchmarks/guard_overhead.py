"""
What the divergence guard costs per gradient step: CRR's train step with the guard (``on_nonfinite="raise"``, the
default; ``"skip"`` with fused Adam, which skips on the device; ``"skip"`` with foreach Adam, which needs one host
check per step) against the same step without any check (``_optimize`` and ``_record_step`` as they were before the
guard). Same dataset, networks and timing as ``benchmarks/speed.py`` (interleaved rounds, median steps/s).

    python -m benchmarks.guard_overhead                  # CPU, 1 thread, writes results/guard_overhead.md
    python -m benchmarks.guard_overhead --device cuda    # on a GPU, where a host check per step stalls the queue
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.logger import configure

from benchmarks import speed
from sb3_crr import CRR

HERE = Path(__file__).resolve().parent

RESULTS = HERE / "results" / "guard_overhead.md"


class UnguardedCRR(CRR):
    """CRR's step without the guard: no gradient norms, no finiteness flags, a host counter (the code before it)."""

    def _optimize(self, loss: th.Tensor) -> None:
        owners = [getattr(self, owner) for owner in self.optimizer_owners]
        for model in owners:
            model.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for model in owners:
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(model.parameters(), self.max_grad_norm)
            model.optimizer.step()

    def _record_step(self, stats: th.Tensor) -> None:
        self._stats_sum += stats
        self._unguarded_count = getattr(self, "_unguarded_count", 0) + 1


def runner(cls: type[CRR], dataset: object, batch_size: int, device: th.device, **kwargs: object) -> speed.Runner:
    model = cls(
        "MlpPolicy",
        speed.SpacesEnv(),
        dataset=dataset,
        batch_size=batch_size,
        learning_rate=speed.LR,
        filter="exp",
        advantage="mean",
        n_action_samples=speed.N_SAMPLES,
        n_step=1,  # one-step TD, like speed.py's like-for-like runs
        target_update_interval=speed.TARGET_INTERVAL,
        device=device,
        seed=0,
        **kwargs,  # type: ignore[arg-type]
    )
    model.set_logger(configure(None, []))
    return lambda n: model.train(gradient_steps=n, batch_size=batch_size)


def guard_microseconds(device: th.device, batch_size: int, repeats: int = 2000) -> tuple[float, float, float]:
    """
    What the guard adds to a step, timed alone on a trained model: the gradient norms, the stacking of the step's
    values and ``NonFiniteGuard.record`` (``_record_step`` with the guard, minus the unguarded accumulation).

    :return: microseconds per step of the guarded bookkeeping, of the unguarded one, and of a whole train step
    """
    model = CRR(
        "MlpPolicy", speed.SpacesEnv(), dataset=speed.make_dataset(n_episodes=10), batch_size=batch_size, device=device,
        seed=0, n_step=1, policy_kwargs=dict(speed.LIKE_FOR_LIKE),
    )  # fmt: skip
    model.set_logger(configure(None, []))
    model.train(gradient_steps=3, batch_size=batch_size)  # gradients, optimiser states, stats in place
    stats = model._stats_sum.clone()
    owners = [model.actor, model.critic]
    loss = stats[0]

    def guarded() -> None:
        norms = th.cat([model._gradient_norms(owners), loss.detach().float()[None]])
        model._step_norms = norms
        model._record_step(stats)

    def unguarded() -> None:
        model._stats_sum += stats

    def whole_step() -> None:
        model.train(gradient_steps=1, batch_size=batch_size)

    times = {}
    for name, function, n in (("guarded", guarded, repeats), ("unguarded", unguarded, repeats), ("step", whole_step, 20)):
        speed.sync(device)
        start = time.perf_counter()
        for _ in range(n):
            function()
        speed.sync(device)
        times[name] = (time.perf_counter() - start) / n * 1e6
    return times["guarded"], times["unguarded"], times["step"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--work", type=int, default=8192, help="transitions per round: steps = max(3, work // batch)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    device = th.device(args.device)
    th.set_num_threads(args.threads)
    dataset = speed.make_dataset()
    load = os.getloadavg()[0]
    tables = []
    for batch_size in args.batch_sizes:
        steps = max(3, args.work // batch_size)
        heads = dict(policy_kwargs=dict(speed.LIKE_FOR_LIKE))
        foreach = dict(policy_kwargs=dict(speed.LIKE_FOR_LIKE, optimizer_kwargs=dict(foreach=True)))
        runners = {
            "no guard (before)": runner(UnguardedCRR, dataset, batch_size, device, **heads),
            "raise (default)": runner(CRR, dataset, batch_size, device, **heads),
            "skip, fused Adam (device flag)": runner(CRR, dataset, batch_size, device, on_nonfinite="skip", **heads),
            "no guard, foreach Adam": runner(UnguardedCRR, dataset, batch_size, device, **foreach),
            "skip, foreach Adam (host check)": runner(CRR, dataset, batch_size, device, on_nonfinite="skip", **foreach),
        }
        print(f"batch {batch_size}: {args.rounds} rounds of {steps} steps", flush=True)
        configs = [speed.Config("guard", name, "fp32", run) for name, run in runners.items()]
        clock = time.process_time if device.type == "cpu" else time.perf_counter  # as speed.py times CPU rows
        timed = speed.time_configs(configs, device, steps, args.rounds, args.warmup, clock)
        rates = {config.name: timed[config.label] for config in configs}
        tables.append(table(batch_size, steps, rates))
        print(tables[-1], flush=True)
        parts = [guard_microseconds(device, batch_size) for _ in range(5)]
        guarded, unguarded, step = (statistics.median(values) for values in zip(*parts))
        tables.append(
            f"Timed alone (median of 5 runs of 2000 calls): the guard's bookkeeping costs {guarded:.0f} µs per step "
            f"against {unguarded:.0f} µs for the unguarded accumulation, i.e. {guarded - unguarded:.0f} µs added to a "
            f"step of {step / 1e3:.1f} ms: {100 * (guarded - unguarded) / step:.1f}% of the step, with no host "
            "synchronisation.\n"
        )
        print(tables[-1], flush=True)
    command = " ".join(["python", "-m", "benchmarks.guard_overhead", *map(shlex.quote, sys.argv[1:])])
    text = "\n".join(
        [
            "# Cost of the divergence guard",
            "",
            f"Written by `{command}`.",
            "",
            f"- machine: {speed.machine()}; device {device}, {args.threads} torch threads; load average {load:.2f}",
            f"- torch {th.__version__}, Python {platform.python_version()}; 256x256 networks, Gaussian policy, scalar "
            "critic (the like-for-like configuration of speed.md)",
            f"- median steps/s over {args.rounds} interleaved rounds (min-max); cost = 1 - guarded / unguarded of "
            "the same optimiser",
            "",
            *tables,
        ]
    )
    args.out.write_text(text + "\n")
    print(f"written to {args.out}")


def table(batch_size: int, steps: int, rates: dict[str, list[float]]) -> str:
    median = {name: statistics.median(values) for name, values in rates.items()}
    lines = [f"## batch {batch_size} ({steps} steps per round)", "", "| step | steps/s | cost |", "|---|---:|---:|"]
    for name, values in rates.items():
        baseline = median["no guard, foreach Adam" if "foreach" in name else "no guard (before)"]
        cost = "" if name.startswith("no guard") else f"{100 * (1 - median[name] / baseline):+.1f}%"
        lines.append(f"| {name} | {median[name]:.1f} ({min(values):.1f}-{max(values):.1f}) | {cost} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
