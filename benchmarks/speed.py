"""
Gradient steps per second of CRR's train step, side by side: precisions, many runs in one process, BC, d3rlpy.

All configurations train on one synthetic dataset (100 episodes of 1000 steps, obs dim 17, action dim 6, like
cheetah-run) with the same batch size, m = 4 advantage samples, one target sample, two Adam steps and a hard target
copy every 100 steps:

- ``like-for-like``: a Gaussian policy and a scalar critic, 256x256 (``n_components=1, n_atoms=1``), filter exp,
  advantage mean. ``sb3_crr`` in fp32, bf16 and (CPU) bf16-matmul (``precision=``); ``d3rlpy``: d3rlpy's CRR with
  its default networks and our batch size, timed on its ``update`` calls with batches sampled beforehand
  (``d3rlpy+sample`` adds its own sampling, as its ``fit`` does); ``plain``: ``benchmarks.reference_crr``, the
  paper's CRR in plain PyTorch, doing the same work, in fp32 and under bf16 autocast; ``sb3_crr products alone``:
  the matrix products of one ``sb3_crr`` step (forward and backward, as torch's profiler records them) replayed on
  their own, on random tensors of the same shapes, strides and dtypes, in each precision: a speed that no
  implementation doing this step's arithmetic in that precision can pass on this hardware (the targets' table sets
  it against d3rlpy's ``update``: the most any like-for-like ratio can reach);
- ``paper heads``: the paper's heads (5 mixture components, 21 atoms) on 256x256 networks;
- ``paper networks``: the paper's heads on its LayerNorm residual networks (``net_arch="paper"``, figure 3);
- ``bc``: ``filter="bc"`` on the like-for-like networks (its step skips the critic);
- ``K runs``: K like-for-like models (seeds 0..K-1) trained side by side by ``sb3_crr.multirun.train_many``; one
  step of the row is K model-steps; K = 1 is one model trained alone (8 sequential runs make 8 x its steps);
- ``compiled`` (``--compile``): like-for-like with ``compile_step`` (mode ``reduce-overhead`` on CUDA: CUDA graphs), in
  fp32, bf16 and (CPU) bf16-matmul.

The recurrent step (RCRR), at each ``--recurrent-shapes`` B x L (B windows of L steps; the paper's sequence batch
is 128, RL Unplugged's locomotion windows hold 40 steps), with one 256-unit LSTM and a [256] layer after it in
actor and critic, a Gaussian policy and a scalar critic (like for like), reported as steps/s, sequences/s and
transitions/s:

- ``sb3_crr recurrent``: ``CRR("MlpLstmPolicy", ...)``, windows drawn at any step, padded and masked past episode
  ends, the targets unrolled one step further;
- ``plain recurrent``: ``benchmarks.reference_crr``'s recurrent loop doing the same work.

Precisions this hardware has no units for (bf16 and bf16-matmul on a CPU without AMX or AVX512-BF16, bf16 on a GPU
without bfloat16 units) are not run: their sb3_crr rows would train in fp32 under the precision's label, and the plain loop's
autocast would emulate bfloat16 (on an AVX2 CPU, one thread, a 256x256 bfloat16 product at batch 256 took 4-26 ms
against 0.4 ms in float32); the run's header names them and the targets that need them read "not run".

Configurations are timed in interleaved rounds (the order rotates each round) so that load from other processes hits
all of them alike; the tables give medians over the rounds, and every ratio is a ratio of medians from the same run.
On CPU the clock is the process's CPU time (``--clock cpu``): with one torch thread it counts the work done and not
the time the scheduler gives other processes on a shared machine; ``--clock wall`` measures wall time. On CUDA the
clock is wall time with the device synchronised.

    python -m benchmarks.speed --threads 1                  # CPU: writes results/speed.md (--append: adds a run)
    python -m benchmarks.speed --device cuda --compile      # on a GPU, with CUDA graphs
    python -m benchmarks.speed --batch-sizes --recurrent-shapes 128x40 32x16 --append   # the recurrent step only
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import configure

from benchmarks import reference_crr
from sb3_crr import CRR, OfflineDataset, OfflineReplayBuffer
from sb3_crr import precision as precision_support
from sb3_crr.cli import count_type
from sb3_crr.multirun import train_many

HERE = Path(__file__).resolve().parent

OBS_DIM, ACTION_DIM = 17, 6
GAMMA, BETA, MAX_WEIGHT, N_SAMPLES, TARGET_INTERVAL, LR = 0.99, 1.0, 20.0, 4, 100, 1e-4
# a plain MLP critic (no LayerNorm torso), like d3rlpy's and the plain loop's
LIKE_FOR_LIKE = dict(n_components=1, n_atoms=1, net_arch=[256, 256], critic_layer_norm=False)
PAPER_HEADS = dict(n_components=5, n_atoms=21, net_arch=[256, 256], critic_layer_norm=False)
PAPER_NETWORKS = dict(n_components=5, n_atoms=21, net_arch="paper")
RECURRENT = dict(n_components=1, n_atoms=1, net_arch=[256], lstm_hidden_size=256)
HIDDEN = 256
RESULTS = HERE / "results" / "speed.md"
RUN_COUNTS = (1, 4, 8, 16)

Runner = Callable[[int], None]  # runs n steps


@dataclasses.dataclass
class Config:
    """One row of the table: what it is and how to run it; ``runs`` models advance per step."""

    group: str
    name: str
    precision: str
    runner: Runner
    runs: int = 1

    @property
    def label(self) -> str:
        runs = f" K={self.runs}" if self.group == "K runs" else ""
        return f"{self.group}: {self.name} {self.precision}{runs}"


def make_dataset(n_episodes: int = 100, length: int = 1000, seed: int = 0) -> OfflineDataset:
    """Random episodes, truncated at ``length`` steps (a time limit, like the dm-control suite)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    observations = rng.standard_normal((n_episodes * (length + 1), OBS_DIM)).astype(np.float32)
    actions = rng.uniform(-1.0, 1.0, (n, ACTION_DIM)).astype(np.float32)
    rewards = rng.uniform(0.0, 1.0, n).astype(np.float32)
    terminations = np.zeros(n, bool)
    truncations = np.zeros(n, bool)
    truncations[length - 1 :: length] = True
    return OfflineDataset(observations, actions, rewards, terminations, truncations)


class SpacesEnv(gym.Env):
    """An env with the dataset's spaces only: offline training never steps it."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(OBS_DIM, np.float32), 0.0, False, True, {}


def sync(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


# ---------------------------------------------------------------------- sb3_crr
def make_crr(
    dataset: OfflineDataset,
    batch_size: int,
    device: th.device,
    policy_kwargs: dict,
    seed: int = 0,
    policy: str = "MlpPolicy",
    **kwargs: object,
) -> CRR:
    kwargs = {"filter": "exp", **kwargs}
    model = CRR(
        policy,
        SpacesEnv(),
        dataset=dataset,
        batch_size=batch_size,
        learning_rate=LR,
        gamma=GAMMA,
        advantage="mean",
        beta=BETA,
        max_weight=MAX_WEIGHT,
        n_action_samples=N_SAMPLES,
        n_step=1,  # like d3rlpy's CRR and the plain loop: one-step TD
        target_update_interval=TARGET_INTERVAL,
        normalize_observations=False,  # like d3rlpy's CRR and the plain loop: raw observations
        policy_kwargs=dict(policy_kwargs),
        device=device,
        seed=seed,
        **kwargs,
    )
    model.set_logger(configure(None, []))
    return model


def sb3_crr_runner(
    dataset: OfflineDataset, batch_size: int, device: th.device, policy_kwargs: dict, **kwargs: object
) -> Runner:
    model = make_crr(dataset, batch_size, device, policy_kwargs, **kwargs)

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=batch_size)

    return run


def stacked_runner(dataset: OfflineDataset, batch_size: int, device: th.device, runs: int, precision: str) -> Runner:
    """``runs`` like-for-like models (seeds 0..runs-1) trained side by side; one step advances each of them."""
    models = [make_crr(dataset, batch_size, device, LIKE_FOR_LIKE, seed=seed, precision=precision) for seed in range(runs)]

    def run(n: int) -> None:
        train_many(models, n, log_interval=None, reset_num_timesteps=False)

    return run


# ---------------------------------------------------------------------- the matrix products alone
_PRODUCTS: dict[str, Callable[..., th.Tensor]] = {
    "aten::mm": th.mm,
    "aten::addmm": th.addmm,
    "aten::bmm": th.bmm,
    "aten::baddbmm": th.baddbmm,
}
_PROFILER_DTYPES = {"float": th.float32, "c10::BFloat16": th.bfloat16, "c10::Half": th.float16, "double": th.float64}


def step_products(model: CRR, batch_size: int) -> list[tuple[Callable[..., th.Tensor], list[th.Tensor]]]:
    """
    The matrix products of one train step of ``model`` (forward and backward) as torch's profiler records them: each
    product's function with random tensors of its inputs' shapes, strides and dtypes, on the model's device.
    """
    model.train(gradient_steps=1, batch_size=batch_size)  # the first step may differ (lazy state)
    with th.profiler.profile(activities=[th.profiler.ProfilerActivity.CPU], record_shapes=True) as profile:
        model.train(gradient_steps=1, batch_size=batch_size)
    products = []
    for event in profile.events():
        if event.name not in _PRODUCTS:
            continue
        inputs = zip(event.input_shapes, event.structured_input_strides, event.input_dtypes)
        tensors = [
            th.empty_strided(shape, strides, dtype=_PROFILER_DTYPES[dtype], device=model.device).normal_()
            for shape, strides, dtype in inputs
            if dtype in _PROFILER_DTYPES
        ]
        products.append((_PRODUCTS[event.name], tensors))
    if not products:
        raise RuntimeError("the profiler recorded no matrix product in the train step")
    return products


def products_runner(dataset: OfflineDataset, batch_size: int, device: th.device, precision: str) -> Runner:
    """
    The matrix products of one like-for-like sb3_crr step in ``precision``, replayed alone (nothing between them: no
    element-wise work, losses, optimiser or sampling): what any implementation doing the step's arithmetic in this
    precision on this hardware cannot beat.
    """
    model = make_crr(dataset, batch_size, device, LIKE_FOR_LIKE, precision=precision)
    products = step_products(model, batch_size)
    math_setting = precision_support.matmul_math(precision, device)

    def run(n: int) -> None:
        with th.no_grad(), precision_support.fp32_matmul_math(math_setting):
            for _ in range(n):
                for product, tensors in products:
                    product(*tensors)

    return run


# ---------------------------------------------------------------------- d3rlpy
def d3rlpy_runners(dataset: OfflineDataset, batch_size: int, device: th.device) -> tuple[Runner, Runner]:
    """d3rlpy's CRR (defaults but ``batch_size``); its ``update`` on pre-sampled batches, and sampling + update."""
    import d3rlpy

    from benchmarks.d3rlpy_baselines import to_mdp_dataset

    mdp = to_mdp_dataset(dataset)
    d3_device = f"cuda:{device.index or 0}" if device.type == "cuda" else False
    algo = d3rlpy.algos.CRRConfig(batch_size=batch_size).create(device=d3_device)
    algo.build_with_dataset(mdp)
    pool = [mdp.sample_transition_batch(batch_size) for _ in range(64)]
    counter = [0]

    def update_only(n: int) -> None:
        for _ in range(n):
            algo.update(pool[counter[0] % len(pool)])
            counter[0] += 1

    def sample_and_update(n: int) -> None:
        for _ in range(n):
            algo.update(mdp.sample_transition_batch(batch_size))

    return update_only, sample_and_update


# ---------------------------------------------------------------------- plain PyTorch
# The reference CRR's settings: those of the sb3_crr runs it is timed against.
REFERENCE_SETTINGS = reference_crr.Hyperparameters(
    gamma=GAMMA,
    beta=BETA,
    max_weight=MAX_WEIGHT,
    n_action_samples=N_SAMPLES,
    learning_rate=LR,
    target_update_interval=TARGET_INTERVAL,
)


def plain_runner(dataset: OfflineDataset, batch_size: int, device: th.device, precision: str = "fp32") -> Runner:
    """
    ``benchmarks.reference_crr`` on the like-for-like networks (Gaussian policy, scalar critic, 256x256), exp filter,
    mean advantage, m = 4, with fused Adam (as sb3_crr's); with ``precision="bf16"`` the forward passes under
    autocast, the networks' outputs in float32.
    """
    th.manual_seed(0)
    data = reference_crr.Transitions.from_dataset(dataset, device)
    nets = reference_crr.gaussian_networks(OBS_DIM, ACTION_DIM, device)
    reference = reference_crr.ReferenceCRR(nets, REFERENCE_SETTINGS, fused=True)
    autocast_dtype = th.bfloat16 if precision == "bf16" else None

    def run(n_steps: int) -> None:
        reference.train(data, n_steps, batch_size, autocast_dtype)

    return run


# ---------------------------------------------------------------------- recurrent
def sb3_crr_recurrent_runner(dataset: OfflineDataset, batch_size: int, length: int, device: th.device) -> Runner:
    """RCRR like for like: ``MlpLstmPolicy`` with a Gaussian policy and a scalar critic, exp filter, mean advantage."""
    return sb3_crr_runner(dataset, batch_size, device, RECURRENT, policy="MlpLstmPolicy", sequence_length=length)


def plain_recurrent_runner(dataset: OfflineDataset, batch_size: int, length: int, device: th.device) -> Runner:
    """``benchmarks.reference_crr``'s recurrent step: RCRR's networks, windows, masks, targets, samples, optimisers."""
    th.manual_seed(0)
    sample = reference_crr.window_sampler(dataset, device)
    nets = reference_crr.recurrent_networks(OBS_DIM, ACTION_DIM, HIDDEN, device)
    reference = reference_crr.RecurrentReferenceCRR(nets, REFERENCE_SETTINGS, fused=True)

    def run(n_steps: int) -> None:
        reference.train_windows(sample, n_steps, batch_size, length)

    return run


# ---------------------------------------------------------------------- memory
def memory_rows(dataset: OfflineDataset) -> list[tuple[str, int, float]]:
    """Bytes held per transition by ``OfflineReplayBuffer`` and by SB3's ``ReplayBuffer`` for the same dataset."""
    ours = OfflineReplayBuffer(dataset, device="cpu").nbytes()
    sb3 = ReplayBuffer(dataset.n_transitions, SpacesEnv.observation_space, SpacesEnv.action_space, device="cpu")
    arrays = (sb3.observations, sb3.next_observations, sb3.actions, sb3.rewards, sb3.dones, sb3.timeouts)
    theirs = sum(array.nbytes for array in arrays)
    n = dataset.n_transitions
    return [("sb3_crr OfflineReplayBuffer", ours, ours / n), ("SB3 ReplayBuffer", theirs, theirs / n)]


# ---------------------------------------------------------------------- the configurations
def skipped_precisions(device: th.device) -> dict[str, str]:
    """:return: the precisions of the table that this hardware lacks units for, with why (their rows are not run)"""
    candidates = ("bf16", "fp16") if device.type == "cuda" else ("bf16", "bf16-matmul")
    reasons = {precision: precision_support.unsupported_reason(precision, device) for precision in candidates}
    return {precision: reason for precision, reason in reasons.items() if reason is not None}


def make_configs(dataset: OfflineDataset, batch_size: int, device: th.device, args: SpeedOptions) -> list[Config]:
    # a precision this hardware lacks would train in fp32 under its label (sb3_crr) or emulated, many times slower
    # (the plain loop's autocast): its rows are left out, and the run's header says so
    skipped = skipped_precisions(device)
    precisions = tuple(p for p in ("fp32", "bf16") if p not in skipped)
    # fp16 (with its gradient scaler) is for CUDA; plain and side-by-side runs stay fp32/bf16
    model_precisions = (*precisions, "fp16") if device.type == "cuda" and "fp16" not in skipped else precisions
    # bf16-matmul (float32 tensors, oneDNN's products in bfloat16) is for CPUs: like-for-like and compiled rows
    cpu_matmul = device.type == "cpu" and "bf16-matmul" not in skipped
    step_precisions = (*model_precisions, "bf16-matmul") if cpu_matmul else model_precisions
    configs = []
    for precision in step_precisions:
        configs.append(
            Config(
                "like-for-like",
                "sb3_crr",
                precision,
                sb3_crr_runner(dataset, batch_size, device, LIKE_FOR_LIKE, precision=precision),
            )
        )
    for precision in step_precisions:
        runner = products_runner(dataset, batch_size, device, precision)
        configs.append(Config("like-for-like", "sb3_crr products alone", precision, runner))
    if not args.no_d3rlpy:
        update_only, sample_and_update = d3rlpy_runners(dataset, batch_size, device)
        configs += [
            Config("like-for-like", "d3rlpy", "fp32", update_only),
            Config("like-for-like", "d3rlpy+sample", "fp32", sample_and_update),
        ]
    for precision in precisions:
        configs.append(Config("like-for-like", "plain", precision, plain_runner(dataset, batch_size, device, precision)))
    for group, policy_kwargs in (("paper heads", PAPER_HEADS), ("paper networks", PAPER_NETWORKS)):
        for precision in model_precisions:
            runner = sb3_crr_runner(dataset, batch_size, device, policy_kwargs, precision=precision)
            configs.append(Config(group, "sb3_crr", precision, runner))
    for precision in precisions:
        bc = sb3_crr_runner(dataset, batch_size, device, LIKE_FOR_LIKE, precision=precision, filter="bc")
        configs.append(Config("bc", "sb3_crr bc", precision, bc))
    for precision in precisions:
        for runs in args.runs:
            if runs == 1:
                runner = sb3_crr_runner(dataset, batch_size, device, LIKE_FOR_LIKE, precision=precision)
            else:
                runner = stacked_runner(dataset, batch_size, device, runs, precision)
            configs.append(Config("K runs", "sb3_crr", precision, runner, runs=runs))
    if args.compile:
        mode = "reduce-overhead" if device.type == "cuda" else True
        for precision in (*precisions, "bf16-matmul") if cpu_matmul else precisions:
            runner = sb3_crr_runner(dataset, batch_size, device, LIKE_FOR_LIKE, precision=precision, compile_step=mode)
            configs.append(Config("compiled", f"sb3_crr compile_step={mode!r}", precision, runner))
    return configs


# ---------------------------------------------------------------------- timing
def time_configs(
    configs: list[Config], device: th.device, steps: int, rounds: int, warmup: int, clock: Callable[[], float]
) -> dict[str, list[float]]:
    """Steps/s of each configuration in ``rounds`` interleaved rounds of ``steps`` steps (order rotated each round)."""
    for config in configs:
        config.runner(warmup)
    sync(device)
    rates: dict[str, list[float]] = {config.label: [] for config in configs}
    for round_ in range(rounds):
        shift = round_ % len(configs)
        for config in configs[shift:] + configs[:shift]:
            sync(device)
            start = clock()
            config.runner(steps)
            sync(device)
            rates[config.label].append(steps / (clock() - start))
        print(f"  round {round_ + 1}/{rounds} done", flush=True)
    return rates


def format_table(batch_size: int, steps: int, configs: list[Config], rates: dict[str, list[float]]) -> str:
    median = {label: statistics.median(values) for label, values in rates.items()}
    lines = [
        f"### batch {batch_size} ({steps} steps per round)",
        "",
        "| configuration | precision | K | steps/s | model-steps/s | transitions/s | vs |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for config in configs:
        values, rate = rates[config.label], median[config.label]
        reference = _reference(config, configs)
        versus = ""
        if reference is not None and reference.label in median:
            ratio = rate * config.runs / (median[reference.label] * reference.runs)
            versus = f"{ratio:.2f}x {reference.name} {reference.precision}" + (
                f" K={reference.runs}" if reference.group == "K runs" else ""
            )
        lines.append(
            f"| {config.group}: {config.name} | {config.precision} | {config.runs} | {rate:.1f} "
            f"({min(values):.1f}-{max(values):.1f}) | {rate * config.runs:.1f} | {rate * config.runs * batch_size:.0f} "
            f"| {versus} |"
        )
    return "\n".join(lines) + "\n"


def _reference(config: Config, configs: list[Config]) -> Config | None:
    """What a row is compared with: d3rlpy's update (like-for-like), fp32 (paper rows), one run (K), CRR (BC)."""

    def find(group: str, name: str, precision: str, runs: int = 1) -> Config | None:
        return next((c for c in configs if (c.group, c.name, c.precision, c.runs) == (group, name, precision, runs)), None)

    if config.group in ("like-for-like", "compiled") and config.name != "d3rlpy":
        return find("like-for-like", "d3rlpy", "fp32")
    if config.group in ("paper heads", "paper networks") and config.precision != "fp32":
        return find(config.group, "sb3_crr", "fp32")
    if config.group == "K runs" and config.runs > 1:
        return find("K runs", "sb3_crr", config.precision)
    if config.group == "bc":
        return find("like-for-like", "sb3_crr", config.precision)
    return None


def format_targets(tables: dict[int, tuple[list[Config], dict[str, list[float]]]]) -> str:
    """The speed targets, from the medians of this run."""
    lines = ["### targets (ratios of medians, this run)", "", "| target | " + " | ".join(f"batch {b}" for b in tables) + " |"]
    lines.append("|---|" + "---:|" * len(tables))
    rows: dict[str, list[str]] = {}
    for configs, rates in tables.values():
        med = {c.label: statistics.median(rates[c.label]) for c in configs}
        cuda = any(c.precision == "fp16" for c in configs)

        def rate(group: str, name: str, precision: str, runs: int = 1, med: dict = med) -> float:
            label = Config(group, name, precision, lambda n: None, runs).label
            return med.get(label, float("nan")) * runs

        step_precisions = ("fp32", "bf16", "fp16") if cuda else ("fp32", "bf16", "bf16-matmul")

        def best(name: str, precisions: tuple = step_precisions) -> float:
            """The like-for-like row ``name`` in its fastest precision that ran (nan if none did)."""
            ran = [r for r in (rate("like-for-like", name, p) for p in precisions) if not math.isnan(r)]
            return max(ran, default=math.nan)

        compiled = [med[label] for label in med if label.startswith("compiled: ")]
        d3rlpy = rate("like-for-like", "d3rlpy", "fp32")
        bound = best("sb3_crr products alone")
        entries = {
            "like-for-like sb3_crr (best precision) / d3rlpy update >= 3x": best("sb3_crr") / d3rlpy,
            "the bound on it: sb3_crr's matrix products alone (best precision) / d3rlpy update": bound / d3rlpy,
            "the same with compile_step (best precision)": max(compiled, default=float("nan")) / d3rlpy,
            "paper networks bf16 / fp32 >= 3x": rate("paper networks", "sb3_crr", "bf16")
            / rate("paper networks", "sb3_crr", "fp32"),
            "K=8 in one process / 8 sequential runs (model-steps/s), fp32 >= 2x": rate("K runs", "sb3_crr", "fp32", 8)
            / rate("K runs", "sb3_crr", "fp32", 1),
            "K=8 in one process / 8 sequential runs (model-steps/s), bf16 >= 2x": rate("K runs", "sb3_crr", "bf16", 8)
            / rate("K runs", "sb3_crr", "bf16", 1),
            "BC / CRR step, fp32 >= 1.8x": rate("bc", "sb3_crr bc", "fp32") / rate("like-for-like", "sb3_crr", "fp32"),
            "BC / CRR step, bf16 >= 1.8x": rate("bc", "sb3_crr bc", "bf16") / rate("like-for-like", "sb3_crr", "bf16"),
        }
        for name, value in entries.items():
            rows.setdefault(name, []).append("not run" if math.isnan(value) else f"{value:.2f}x")
    lines += [f"| {name} | " + " | ".join(values) + " |" for name, values in rows.items()]
    return "\n".join(lines) + "\n"


@dataclasses.dataclass
class SpeedOptions:
    """
    What the benchmark times, and where it writes (the command line's flags, same names).

    :param device: ``cpu`` or ``cuda``
    :param threads: ``torch.set_num_threads`` (CPU); with more than one, time with ``clock="wall"`` (process CPU time
        adds up the threads' time, so a multi-threaded row would read slower than it runs)
    :param batch_sizes: feed-forward batches (empty: skip)
    :param recurrent_shapes: recurrent steps, ``BxL``: B windows of L steps (empty: skip)
    :param work: transitions per round: steps = max(3, work // batch)
    :param rounds: interleaved timing rounds
    :param warmup: steps per configuration before timing
    :param runs: K of the K-runs rows
    :param clock: ``cpu`` (process CPU time) or ``wall`` (wall time), on CPU
    :param compile: also time sb3_crr with ``compile_step``
    :param no_d3rlpy: skip d3rlpy (a benchmark-only dependency)
    :param out: the markdown file to write
    :param append: append this run to ``out`` instead of replacing it
    """

    device: str = "cpu"
    threads: int = 1  # the committed runs' setting; the CPU clock sums the time of all threads
    batch_sizes: list[int] = dataclasses.field(default_factory=lambda: [256, 1024])
    recurrent_shapes: list[str] = dataclasses.field(default_factory=lambda: ["128x40", "32x16"])
    work: int = 4096
    rounds: int = 5
    warmup: int = 3
    runs: list[int] = dataclasses.field(default_factory=lambda: list(RUN_COUNTS))
    clock: str = "cpu"
    compile: bool = False
    no_d3rlpy: bool = False
    out: Path = RESULTS
    append: bool = False


def parse_options(argv: Sequence[str] | None = None) -> SpeedOptions:
    """:return: the options from the command line (the defaults of :class:`SpeedOptions`)"""
    defaults = SpeedOptions()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=defaults.device, help="cpu or cuda")
    parser.add_argument("--threads", type=count_type(1), default=defaults.threads, help="torch.set_num_threads (CPU)")
    parser.add_argument(
        "--batch-sizes", type=count_type(1), nargs="*", default=defaults.batch_sizes, help="feed-forward batches (none: skip)"
    )
    parser.add_argument(
        "--recurrent-shapes",
        type=_window_shape,
        nargs="*",
        default=defaults.recurrent_shapes,
        help="recurrent steps, B windows x L steps (none: skip)",
    )
    parser.add_argument(
        "--work", type=count_type(1), default=defaults.work, help="transitions per round: steps = max(3, work // batch)"
    )
    parser.add_argument("--rounds", type=count_type(1), default=defaults.rounds)
    parser.add_argument("--warmup", type=count_type(0), default=defaults.warmup, help="steps per configuration before timing")
    parser.add_argument("--runs", type=count_type(1), nargs="+", default=defaults.runs, help="K of the K-runs rows")
    parser.add_argument("--clock", choices=["cpu", "wall"], default=defaults.clock, help="process CPU time or wall time (CPU)")
    parser.add_argument("--compile", action="store_true", help="also time sb3_crr with compile_step")
    parser.add_argument("--no-d3rlpy", action="store_true", help="skip d3rlpy (a benchmark-only dependency)")
    parser.add_argument("--out", type=Path, default=defaults.out)
    parser.add_argument("--append", action="store_true", help="append this run to --out instead of replacing it")
    options = SpeedOptions(**vars(parser.parse_args(argv)))
    if th.device(options.device).type == "cuda" and not th.cuda.is_available():
        parser.error(f"--device {options.device}: this torch build sees no CUDA device ({th.__version__})")
    return options


def _window_shape(text: str) -> str:
    """An argparse ``type``: ``BxL`` with B windows and L steps, both >= 1 (kept as the text the tables print)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(part.isdigit() and int(part) >= 1 for part in parts):
        raise argparse.ArgumentTypeError(f"expected B x L as e.g. 128x40 (windows x steps, both >= 1), got {text!r}")
    return text


def main(argv: Sequence[str] | None = None) -> None:
    options = parse_options(argv)
    device = th.device(options.device)
    th.set_num_threads(options.threads)
    if device.type == "cpu" and options.clock == "cpu" and options.threads > 1:
        raise SystemExit(
            f"--threads {options.threads} with --clock cpu: process CPU time adds up the threads' time, so the rows "
            "would read slower than they run; use --clock wall with more than one thread."
        )
    clock = time.process_time if device.type == "cpu" and options.clock == "cpu" else time.perf_counter
    dataset = make_dataset()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    d3_version = _d3rlpy_version(options)

    tables, texts = feedforward_tables(dataset, device, options, clock)
    texts += recurrent_tables(dataset, device, options, clock)

    command = " ".join(["python -m benchmarks.speed", *map(shlex.quote, sys.argv[1:] if argv is None else argv)])
    threads = f", {options.threads} torch threads" if device.type == "cpu" else ""
    clock_name = "process CPU time" if clock is time.process_time else "wall time"
    section = [
        f"## Run {datetime.date.today().isoformat()}: `{command}`",
        "",
        f"- machine: {machine()}; device {device}{threads}; 1-minute load average at start {load:.2f}",
        f"- torch {th.__version__}, d3rlpy {d3_version}, Python {platform.python_version()}; clock: {clock_name}",
        *[f"- {precision} rows not run: {reason}" for precision, reason in skipped_precisions(device).items()],
        f"- median steps/s over {options.rounds} interleaved rounds (min-max in brackets); a K-runs step is K model-steps;",
        "  `vs`: this row's model-steps/s over the named row's",
        "",
        *texts,
        *([format_targets(tables)] if tables else []),
        format_memory(memory_rows(dataset), dataset),
    ]
    write_run(options, "\n".join(section) + "\n")


def feedforward_tables(
    dataset: OfflineDataset, device: th.device, options: SpeedOptions, clock: Callable[[], float]
) -> tuple[dict[int, tuple[list[Config], dict[str, list[float]]]], list[str]]:
    """Time the feed-forward configurations at each of ``options.batch_sizes``: the rates and the tables' text."""
    tables: dict[int, tuple[list[Config], dict[str, list[float]]]] = {}
    texts = []
    for batch_size in options.batch_sizes:
        steps = max(3, options.work // batch_size)
        configs = make_configs(dataset, batch_size, device, options)
        print(f"batch {batch_size}: {len(configs)} configurations, {options.rounds} rounds of {steps} steps", flush=True)
        rates = time_configs(configs, device, steps, options.rounds, options.warmup, clock)
        tables[batch_size] = (configs, rates)
        texts.append(format_table(batch_size, steps, configs, rates))
        print(texts[-1], flush=True)
    return tables, texts


def write_run(options: SpeedOptions, text: str) -> None:
    """Write (or with ``options.append``, add) one run's section to ``options.out``."""
    print(text)
    options.out.parent.mkdir(parents=True, exist_ok=True)
    if options.append and options.out.exists():
        with options.out.open("a") as file:
            file.write("\n" + text)
    else:
        options.out.write_text(HEADER + "\n" + text)
    print(f"written to {options.out}")


def recurrent_tables(dataset: OfflineDataset, device: th.device, args: SpeedOptions, clock: Callable[[], float]) -> list[str]:
    """Time the recurrent step against the plain recurrent loop at each of ``args.recurrent_shapes`` (``BxL``)."""
    tables = []
    for shape in args.recurrent_shapes:
        batch_size, length = (int(x) for x in shape.lower().split("x"))
        steps = max(3, args.work // (batch_size * length))
        print(f"recurrent {batch_size} x {length}: {args.rounds} rounds of {steps} steps", flush=True)
        configs = [
            Config("recurrent", "sb3_crr recurrent", "fp32", sb3_crr_recurrent_runner(dataset, batch_size, length, device)),
            Config("recurrent", "plain recurrent", "fp32", plain_recurrent_runner(dataset, batch_size, length, device)),
        ]
        rates = time_configs(configs, device, steps, args.rounds, args.warmup, clock)
        rates = {config.name: rates[config.label] for config in configs}
        tables.append(format_recurrent_table(batch_size, length, steps, rates))
        print(tables[-1], flush=True)
    return tables


def format_recurrent_table(batch_size: int, length: int, steps: int, rates: dict[str, list[float]]) -> str:
    median = {name: statistics.median(values) for name, values in rates.items()}
    ours = median["sb3_crr recurrent"]
    lines = [
        f"### recurrent: {batch_size} windows of {length} steps ({steps} steps per round)",
        "",
        "| configuration | steps/s | sequences/s | transitions/s | sb3_crr / this |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, values in rates.items():
        ratio = "" if name == "sb3_crr recurrent" else f"{ours / median[name]:.2f}x"
        rate = median[name]
        lines.append(
            f"| {name} | {rate:.2f} ({min(values):.2f}-{max(values):.2f}) | {rate * batch_size:.1f} | "
            f"{rate * batch_size * length:.0f} | {ratio} |"
        )
    return "\n".join(lines) + "\n"


def _d3rlpy_version(args: SpeedOptions) -> str:
    if args.no_d3rlpy:
        return "not run"
    try:
        import d3rlpy
    except ImportError:
        print("d3rlpy is not installed (pip install d3rlpy); skipping it", file=sys.stderr)
        args.no_d3rlpy = True
        return "not installed"
    return d3rlpy.__version__


HEADER = """# CRR train-step speed

Written by `python -m benchmarks.speed` (its docstring says what each configuration does). Targets: like-for-like sb3_crr
in its best precision >= 3x d3rlpy's CRR `update` at batch 256 and 1024; the paper's networks in bf16 >= 3x our
own fp32; K = 8 runs in one process >= 2x the model-steps/s of 8 sequential runs; BC >= 1.8x CRR's step.
"""


def machine() -> str:
    if th.cuda.is_available() and th.cuda.device_count() > 0:
        gpu = f", GPU {th.cuda.get_device_name(0)}"
    else:
        gpu = ""
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        model = next(line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        model = platform.processor() or "unknown CPU"
    return f"{model}, {os.cpu_count()} logical CPUs{gpu}"


def format_memory(rows: list[tuple[str, int, float]], dataset: OfflineDataset) -> str:
    lines = [
        f"### memory ({dataset.n_transitions} transitions in {dataset.n_episodes} episodes)",
        "",
        "| buffer | bytes | bytes per transition | / SB3 |",
        "|---|---:|---:|---:|",
    ]
    sb3 = rows[-1][2]
    lines += [f"| {name} | {total} | {per:.2f} | {per / sb3:.3f}x |" for name, total, per in rows]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
