"""
The paper's tables on our data: a grid of presets × tasks × seeds, each run trained offline with CRR (or a d3rlpy
baseline) and evaluated with the protocol of appendix A.2, one CSV row per (preset, task, seed, snapshot); then the
markdown table, the plots and the aggregate statistics drawn from the CSV (``benchmarks/report.py``).

Run the grid (local Ray with 2 CPUs; ``--address auto`` joins a running cluster; ``--backend local`` is sequential)::

    python -m benchmarks.paper_tables run --tasks cartpole-swingup walker-walk cheetah-run \\
        --presets bc crr_exp crr_exp_nocwp crr_binary crr_binary_nocwp crr_binary_max crr_binary_max_nocwp \\
        crr_binary_max_kstep5 d3rlpy_crr d3rlpy_bc --seeds 0 1 2 --steps 3000 --snapshot-interval 1000 --n-episodes 5

    python -m benchmarks.paper_tables report --out benchmarks/results/paper_tables

A preset and its ``_nocwp`` twin differ only in how the policy acts, so they are trained once and the same model is
evaluated in both acting modes at every snapshot (CWP for the preset, the noise-free mixture for ``_nocwp``).
Rerunning skips the runs already in the CSV; a run that crashes is reported with its error and the others go on.

Faults: every snapshot of a CRR run is checkpointed (the model with its random states, and the rows so far) under
``<out>/checkpoints/``; a run whose worker dies is retried by Ray (``--retries``) and resumes from its last snapshot,
exactly (each snapshot's evaluation is seeded by its step, so the rows are those of an uninterrupted run). A run's
rows reach the CSV at once, through an atomic rewrite that replaces any rows of the same run: the CSV never holds a
half-written or a duplicated row.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import json
import os
import pathlib
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from stable_baselines3.common.logger import KVWriter

from benchmarks import d3rlpy_baselines
from benchmarks.rows import SnapshotRow, append_rows, done_runs
from sb3_crr.encoders import PixelEncoder

HERE = pathlib.Path(__file__).resolve().parent


REPO = HERE.parent
DEFAULT_OUT = HERE / "results" / "paper_tables"

# name -> (env id, dataset source: a path, a Minari id, or an env id with a dataset embedded in sb3_crr)
TASKS: dict[str, tuple[str, str]] = {
    "cartpole-swingup": ("dm_control/cartpole-swingup-v0", "dm_control/cartpole-swingup-v0"),
    "walker-walk": ("dm_control/walker-walk-v0", str(HERE / "data" / "walker_walk.npz")),
    "cheetah-run": ("dm_control/cheetah-run-v0", str(HERE / "data" / "cheetah_run.npz")),
    "finger-turn_hard": ("dm_control/finger-turn_hard-v0", str(HERE / "data" / "finger_turn_hard.npz")),
    "fish-swim": ("dm_control/fish-swim-v0", str(HERE / "data" / "fish_swim.npz")),
    "walker-stand": ("dm_control/walker-stand-v0", str(HERE / "data" / "walker_stand.npz")),
    # table 7 from pixels; the dataset is rebuilt by the command in benchmarks/results/locomotion/README.md
    "rodent-run-gaps": ("dm_control/RodentRunGaps-v0", str(HERE / "data" / "rodent_run_gaps.npz")),
    # the same data for recurrent agents (the batch size counts sequences there)
    "rodent-run-gaps-lstm": ("dm_control/RodentRunGaps-v0", str(HERE / "data" / "rodent_run_gaps.npz")),
}
# CRR keywords a task needs besides the preset's: the policy and its pixel encoder on camera observations.
TASK_RECIPES: dict[str, dict[str, Any]] = {
    "rodent-run-gaps": dict(
        policy="MultiInputPolicy",
        learning_rate=3e-4,
        policy_kwargs=dict(net_arch=[256, 256], features_extractor_class=PixelEncoder),
    ),
    # the paper's table-7 agents are recurrent (A.4.2); windows of 8 steps and a 128-unit LSTM at a CPU's scale
    "rodent-run-gaps-lstm": dict(
        policy="MultiInputLstmPolicy",
        learning_rate=3e-4,
        sequence_length=8,
        policy_kwargs=dict(net_arch=[256, 256], features_extractor_class=PixelEncoder, lstm_hidden_size=128),
    ),
}
# Our baselines (sb3_crr's D4PG, ABM, BCQ): each algorithm's own defaults (the paper's and authors' settings) but
# for the grid's batch size and its 256x256 networks (every network of the algorithm).
BASELINE_PRESETS = ("d4pg", "abm", "bcq")
# d3rlpy's CRR column is configured like this preset of ours (filter and advantage); it acts by its own `predict`.
D3RLPY_CRR_LIKE = "crr_binary_max"


@dataclasses.dataclass(frozen=True)
class Protocol:
    """
    Budgets of one grid: gradient steps per run, snapshot interval, episodes per snapshot, batch size, envs per
    evaluation, (optionally) the only snapshot steps that are evaluated and a folder for the final models.
    """

    total_steps: int
    snapshot_interval: int
    n_episodes: int
    batch_size: int = 256
    n_eval_envs: int = 5
    snapshot_steps: tuple[int, ...] = ()  # evaluate only at these steps (all snapshots when empty)
    save_dir: str = ""  # save each sb3_crr run's final model here (to act it in other ways later), when given

    def __post_init__(self) -> None:
        """One line naming the flag for a budget that would train without scoring anything (or crash later)."""
        for flag, value in (("--steps", self.total_steps), ("--snapshot-interval", self.snapshot_interval)):
            if value < 1:
                raise SystemExit(f"{flag} {value}: must be >= 1")
        if self.n_episodes < 1 or self.n_eval_envs < 1 or self.batch_size < 1:
            raise SystemExit("--n-episodes, --n-eval-envs and the batch size must be >= 1")
        if self.total_steps % self.snapshot_interval:
            raise SystemExit(
                f"--steps {self.total_steps} must be a multiple of the snapshot interval {self.snapshot_interval}"
            )
        off = [step for step in self.snapshot_steps if step < 1 or step % self.snapshot_interval]
        if off:
            raise SystemExit(f"--scored-at {off}: each must be a snapshot, a multiple of {self.snapshot_interval}")
        if self.snapshot_steps and min(self.snapshot_steps) > self.total_steps:
            raise SystemExit(
                f"--scored-at {list(self.snapshot_steps)}: none is reached in --steps {self.total_steps}; this run "
                "would score nothing (pass --scored-at within --steps, or more --steps)"
            )
        beyond = [step for step in self.snapshot_steps if step > self.total_steps]
        if beyond:
            print(f"--scored-at {beyond}: beyond --steps {self.total_steps}, not scored in this run", file=sys.stderr)


def protocol_from_args(args: argparse.Namespace) -> Protocol:
    """
    The paper's protocol (``--protocol paper``: 50,000-step snapshots, 300 episodes, 1024 batch, 1M steps) or the
    explicit smaller budgets given on the command line.

    :param args: the parsed command line
    """
    if args.protocol == "paper":
        from sb3_crr.evaluation import PROTOCOLS

        paper = PROTOCOLS["paper"]
        return Protocol(
            total_steps=args.steps or 1_000_000,
            snapshot_interval=paper.snapshot_interval,
            n_episodes=paper.n_episodes,
            batch_size=1024,
            n_eval_envs=args.n_eval_envs,
        )
    return Protocol(args.steps or 3000, args.snapshot_interval, args.n_episodes, args.batch_size, args.n_eval_envs)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """
    One training run: ``outputs`` are the (preset, acting mode) columns evaluated from its one model.

    :param run: the run's name (the preset without ``_nocwp``, or the d3rlpy baseline)
    :param task: the task's name
    :param env_id: gymnasium id of the evaluation env
    :param dataset: the dataset source
    :param seed: the seed
    :param outputs: ``(preset, mode)`` pairs
    :param kwargs: CRR keywords (without ``acting_mode``), or ``d3rlpy_baselines.make_algo``'s for d3rlpy
    :param protocol: budgets
    """

    run: str
    task: str
    env_id: str
    dataset: str
    seed: int
    outputs: tuple[tuple[str, str], ...]
    kwargs: tuple[tuple[str, Any], ...]
    protocol: Protocol

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.run, self.task, self.seed)

    @property
    def label(self) -> str:
        return f"{self.run}/{self.task}/seed{self.seed}"


def group_presets(presets: Sequence[str]) -> list[tuple[str, tuple[tuple[str, str], ...], dict[str, Any]]]:
    """
    Group presets that differ only by CWP into one run each.

    :param presets: preset names (``sb3_crr.presets.PRESETS`` and ``d3rlpy_baselines.D3RLPY_ALGOS``)
    :return: ``(run name, ((preset, mode), ...), CRR keywords without acting_mode)`` per run, in the order first seen
    """
    from sb3_crr.presets import preset as get_preset

    groups: dict[Any, tuple[str, list[tuple[str, str]], dict[str, Any]]] = {}
    for name in presets:
        if name in d3rlpy_baselines.D3RLPY_ALGOS:
            groups[("d3rlpy", name)] = (name, [(name, d3rlpy_baselines.PREDICT)], {})
            continue
        if name in BASELINE_PRESETS:
            groups[("baseline", name)] = (name, [(name, "deterministic")], {})
            continue
        # the paper's raw observations, one-step TD and plain MLP critics, as the committed tables were made (CRR's
        # defaults now standardise them, take 2-step TD targets and put a LayerNorm torso on an MLP critic)
        kwargs = {"normalize_observations": False, "n_step": 1, **get_preset(name)}
        kwargs["policy_kwargs"] = {"critic_layer_norm": False, **kwargs.get("policy_kwargs", {})}
        mode = kwargs.pop("acting_mode", "deterministic")
        key = repr(sorted(kwargs.items()))  # a preset may hold policy_kwargs (a dict: not hashable)
        run_name = name.removesuffix("_nocwp")
        entry = groups.setdefault(key, (run_name, [], kwargs))
        entry[1].append((name, mode))
    return [(run, tuple(outputs), kwargs) for run, outputs, kwargs in groups.values()]


def parse_task(spec: str) -> tuple[str, str, str]:
    """
    ``NAME`` (one of ``TASKS``) or ``NAME=ENV_ID:DATASET``.

    :param spec: the task argument
    :return: ``(name, env id, dataset source)``
    """
    if "=" in spec:
        name, rest = spec.split("=", 1)
        env_id, _, dataset = rest.partition(":")
        return name, env_id, dataset or env_id
    if spec not in TASKS:
        raise KeyError(f"unknown task {spec!r}; known: {sorted(TASKS)} (or give NAME=ENV_ID:DATASET)")
    return (spec, *TASKS[spec])


def named_grid(build: Callable[[], Any]) -> Any:
    """
    :param build: makes the grid (or its tasks) from names on the command line
    :return: what ``build`` makes; an unknown task, preset, factor or agent is one line (SystemExit)
    """
    try:
        return build()
    except KeyError as error:
        message = error.args[0] if error.args else None
        if isinstance(message, str) and message.startswith("unknown "):  # a name lookup's, naming the known ones
            raise SystemExit(message) from None
        raise  # any other KeyError is a bug: its traceback is kept


def make_grid(
    presets: Sequence[str], tasks: Sequence[tuple[str, str, str]], seeds: Sequence[int], protocol: Protocol
) -> list[RunSpec]:
    """
    Every (run, task, seed) of the grid, tasks first so that the first task's table fills in first.

    :param presets: preset names
    :param tasks: ``(name, env id, dataset)`` triples
    :param seeds: seeds
    :param protocol: budgets
    """
    runs = []
    for task, env_id, dataset in tasks:
        for seed in seeds:
            for run, outputs, kwargs in group_presets(presets):
                runs.append(RunSpec(run, task, env_id, dataset, seed, outputs, tuple(sorted(kwargs.items())), protocol))
    return runs


def task_recipe(task: str) -> dict[str, Any]:
    """:return: a copy of the task's extra CRR keywords (``TASK_RECIPES``; none for most tasks)"""
    return {key: dict(value) if isinstance(value, dict) else value for key, value in TASK_RECIPES.get(task, {}).items()}


# ---------------------------------------------------------------------------------------------------- one run
def _dataset_available(source: str) -> bool:
    looks_like_file = source.endswith((".npz", ".hdf5", ".h5", ".pkl", ".pickle")) or os.sep in source.lstrip("./")
    if source.startswith("dm_control/"):
        from sb3_crr.datasets import embedded_dataset_path

        return embedded_dataset_path(source) is not None
    return pathlib.Path(source).exists() if looks_like_file else True


class _WeightFraction(KVWriter):
    """An SB3 ``KVWriter`` that keeps ``train/weight_nonzero`` (the binary filter's kept fraction) per dump step."""

    def __init__(self, values: dict[int, float] | None = None) -> None:
        self.values: dict[int, float] = dict(values or {})

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        if "train/weight_nonzero" in key_values:
            self.values[int(step)] = float(key_values["train/weight_nonzero"])

    def close(self) -> None:
        pass


def checkpoint_dir(root: pathlib.Path, spec: RunSpec) -> pathlib.Path:
    """Where a run keeps its last snapshot (model and rows) until its rows are in the CSV."""
    return root / f"{spec.run}__{spec.task}__seed{spec.seed}"


def run_one(
    spec: RunSpec, checkpoints: pathlib.Path | None = None, on_snapshot: Callable[[int], None] | None = None
) -> dict[str, Any]:
    """
    Train one run and evaluate its snapshots; never raises (a dying process is another matter: see ``run_grid``).

    :param spec: the run
    :param checkpoints: the folder of the runs' last snapshots: a run found there resumes from its snapshot
    :param on_snapshot: called with the step after each snapshot is checkpointed (progress, tests)
    :return: ``{"key", "label", "rows", "error", "seconds"}``; ``rows`` is empty and ``error`` set when it crashed
    """
    start = time.perf_counter()
    try:
        rows = _run(spec, None if checkpoints is None else checkpoint_dir(checkpoints, spec), on_snapshot)
        return {"key": spec.key, "label": spec.label, "rows": rows, "error": None, "seconds": time.perf_counter() - start}
    except Exception as error:  # noqa: BLE001 - a crashing run is reported, the grid goes on
        message = f"{type(error).__name__}: {error}\n{traceback.format_exc()}"
        return {"key": spec.key, "label": spec.label, "rows": [], "error": message, "seconds": time.perf_counter() - start}


def _run(
    spec: RunSpec, folder: pathlib.Path | None = None, on_snapshot: Callable[[int], None] | None = None
) -> list[dict[str, Any]]:
    import numpy as np
    import torch as th

    from sb3_crr.datasets import load_dataset
    from sb3_crr.evaluation import evaluate, make_eval_env

    th.set_num_threads(1)
    protocol = spec.protocol
    dataset = load_dataset(spec.dataset)
    returns = dataset.episode_returns
    env_kwargs = dataset.metadata.get("env_kwargs") or {}  # the env the data were logged on (image size, time limit)
    eval_env = make_eval_env(spec.env_id, n_envs=protocol.n_eval_envs, seed=10_000 + spec.seed, env_kwargs=env_kwargs)
    d3rlpy = spec.run in d3rlpy_baselines.D3RLPY_ALGOS
    state = _Progress.resume(folder) if folder is not None and not d3rlpy else _Progress()
    weights = _WeightFraction(state.weights)

    def snapshot(step: int, model: Any) -> None:
        if protocol.snapshot_steps and step not in protocol.snapshot_steps:
            return
        t0 = time.perf_counter()
        # each snapshot's episodes, and our CRR's draws while acting, follow from its step: resumable, and a mode's
        # returns do not depend on the modes scored before it. d3rlpy's draws stay on torch's stream as it stands:
        # its training draws from that stream too, and its committed runs were scored that way
        snapshot_seed = 10_000 + spec.seed + step
        draws = None if d3rlpy else snapshot_seed
        for preset, mode in spec.outputs:
            eval_env.seed(snapshot_seed)
            acting = None if mode == d3rlpy_baselines.PREDICT else mode
            result = evaluate(model, eval_env, protocol.n_episodes, acting, seed=draws)
            state.snapshots.append([step, preset, mode, result.mean, result.std, len(result.returns)])
        state.eval_seconds += time.perf_counter() - t0
        wall = state.elapsed()
        for row in state.snapshots[-len(spec.outputs) :]:
            row += [round(wall, 2), round(wall - state.eval_seconds, 2)]

    if d3rlpy:
        _train_d3rlpy(spec, dataset, snapshot)
    else:
        _train_crr(spec, dataset, snapshot, state, weights, folder, on_snapshot)
    eval_env.close()
    extra = {
        "dataset_mean_return": float(np.mean(returns)),
        "dataset_max_return": float(np.max(returns)),
        "dataset_transitions": dataset.n_transitions,
    }
    return [_row(spec, snapshot_row, weights, extra) for snapshot_row in state.snapshots]


class _Progress:
    """A run's snapshots so far, with the time they took; saved beside the model at every snapshot."""

    def __init__(
        self, snapshots: list | None = None, eval_seconds: float = 0.0, seconds: float = 0.0, weights=None, model="model.zip"
    ):
        self.snapshots: list[list[Any]] = snapshots or []
        self.eval_seconds, self.seconds_before, self.weights = eval_seconds, seconds, dict(weights or {})
        self.model = model  # the file of the model these snapshots end with
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return self.seconds_before + time.perf_counter() - self.start

    @classmethod
    def resume(cls, folder: pathlib.Path) -> _Progress:
        if not (folder / "progress.json").exists():
            return cls()
        saved = json.loads((folder / "progress.json").read_text())
        model = saved.get("model", "model.zip")
        if not (folder / model).exists():
            return cls()
        weights = {int(step): value for step, value in saved["weights"].items()}
        return cls(saved["snapshots"], saved["eval_seconds"], saved["seconds"], weights, model)

    def save(self, folder: pathlib.Path, model: Any, weights: dict[int, float]) -> None:
        """
        The model under its step's name, then the progress naming it, then the older model goes: a run killed at any
        point resumes from a model and the snapshots it ends with (a kill between the two writes leaves the old pair).
        """
        from sb3_crr.atomic import atomic_path

        name = f"model_{model.num_timesteps}.zip"
        model.save(folder / name)  # atomic, with the random states of an exact resume
        progress = dict(
            snapshots=self.snapshots, eval_seconds=self.eval_seconds, seconds=self.elapsed(), weights=weights, model=name
        )
        with atomic_path(folder / "progress.json") as temporary:
            temporary.write_text(json.dumps(progress))
        for older in folder.glob("model*.zip"):
            if older.name != name:
                older.unlink()
        self.model = name


def _train_crr(spec: RunSpec, dataset: Any, snapshot: Callable, state: _Progress, weights: _WeightFraction,
               folder: pathlib.Path | None, on_snapshot: Callable[[int], None] | None) -> None:  # fmt: skip
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    import sb3_crr
    from sb3_crr import make_env

    protocol = spec.protocol
    algorithm, kwargs = sb3_crr.CRR, dict(spec.kwargs)
    if spec.run in BASELINE_PRESETS:  # our baselines, with the networks of the CRR columns
        algorithm, kwargs = getattr(sb3_crr, spec.run.upper()), dict(policy_kwargs=dict(net_arch=[256, 256]))
    if state.snapshots and folder is not None:  # a retried run: on from its last snapshot
        model = algorithm.load(folder / state.model, dataset=dataset, device="cpu")
    else:
        recipe = task_recipe(spec.task)  # the task's policy and encoder (camera observations), under the preset's keywords
        policy_kwargs = {**recipe.get("policy_kwargs", {}), **kwargs.get("policy_kwargs", {})}  # the encoder stays
        kwargs = {**recipe, **kwargs, "batch_size": protocol.batch_size, "seed": spec.seed, "device": "cpu"}
        if policy_kwargs:
            kwargs["policy_kwargs"] = policy_kwargs
        env_kwargs = dataset.metadata.get("env_kwargs") or {}
        env = make_env(spec.env_id, **env_kwargs) if env_kwargs else spec.env_id
        model = algorithm(kwargs.pop("policy", "MlpPolicy"), env, dataset=dataset, **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[weights]))  # type: ignore[list-item]

    class Snapshots(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % protocol.snapshot_interval == 0:
                snapshot(self.num_timesteps, self.model)
                if folder is not None:
                    self.model._dump_logs()  # the weight fraction of this interval, before it is saved
                    state.save(folder, self.model, weights.values)
                if on_snapshot is not None:
                    on_snapshot(self.num_timesteps)
            return True

    # The logger dumps (so the weight fraction is recorded) at every snapshot, after the snapshot's evaluation.
    log_interval = None if folder is not None else protocol.snapshot_interval
    model.learn(protocol.total_steps - model.num_timesteps, callback=Snapshots(), log_interval=log_interval,
                reset_num_timesteps=not state.snapshots)  # fmt: skip
    if protocol.save_dir:
        model.save(pathlib.Path(protocol.save_dir) / f"{spec.run}-{spec.task}-seed{spec.seed}")


def _train_d3rlpy(spec: RunSpec, dataset: Any, snapshot: Callable) -> None:
    algo_kwargs = dict(spec.kwargs)  # make_algo's keywords (learning_rate, net_arch, crr_kwargs)
    if spec.run in d3rlpy_baselines.D3RLPY_CRRS and "crr_kwargs" not in algo_kwargs:
        from sb3_crr.presets import preset as get_preset

        like = get_preset(D3RLPY_CRR_LIKE)
        algo_kwargs["crr_kwargs"] = dict(weight_type=like["filter"], advantage_type=like["advantage"])
    protocol = spec.protocol
    d3rlpy_baselines.train_d3rlpy(
        spec.run, dataset, protocol.total_steps, protocol.snapshot_interval, snapshot, seed=spec.seed,
        batch_size=protocol.batch_size, **algo_kwargs,
    )  # fmt: skip


def _row(spec: RunSpec, snapshot: list[Any], weights: _WeightFraction, extra: dict[str, Any]) -> dict[str, Any]:
    """The CSV row of one snapshot, through the schema (a missing or unknown column fails here, not in the CSV)."""
    step, preset, mode, mean, std, n_episodes, wall, train = snapshot
    protocol = spec.protocol
    return SnapshotRow(
        preset=preset,
        task=spec.task,
        seed=spec.seed,
        step=step,
        mean_return=mean,
        std_return=std,
        n_episodes=n_episodes,
        weight_nonzero=weights.values.get(step, float("nan")),
        mode=mode,
        run=spec.run,
        env_id=spec.env_id,
        dataset=spec.dataset,
        **extra,
        total_steps=protocol.total_steps,
        snapshot_interval=protocol.snapshot_interval,
        batch_size=protocol.batch_size,
        wall_time_s=wall,
        train_time_s=train,
    ).as_dict()


# ---------------------------------------------------------------------------------------------------- backends
def run_grid(
    runs: Sequence[RunSpec],
    csv_path: pathlib.Path,
    backend: str = "ray",
    address: str | None = None,
    num_cpus: int = 2,
    log: Any = print,
    retries: int = 2,
    runner: Callable[..., dict[str, Any]] = run_one,
) -> list[dict[str, Any]]:
    """
    Run the runs not yet in the CSV, appending each one's rows as it completes. Each run checkpoints its snapshots
    in ``<csv folder>/checkpoints/``; a run whose process dies is retried (Ray) or resumed by the next call (local)
    from its last snapshot; its checkpoint is removed once its rows are in the CSV.

    :param runs: the grid
    :param csv_path: the results CSV
    :param backend: ``"ray"`` (one Ray task per run, 1 CPU each) or ``"local"`` (sequential, in this process)
    :param address: Ray cluster address (``"auto"`` for a running one); None starts a local Ray with ``num_cpus``
    :param num_cpus: CPUs of the local Ray
    :param log: where progress lines go
    :param retries: how many times Ray starts a run again whose worker died
    :param runner: what runs one run: ``run_one(spec, checkpoints)`` (another function in tests)
    :return: the outcome of every run executed now (see ``run_one``)
    """
    checkpoints = csv_path.parent / "checkpoints"
    todo = _pending(runs, csv_path, log)
    record = _Recorder(todo, csv_path, checkpoints, log)
    if not todo:
        return record.outcomes
    if backend == "local":
        for spec in todo:
            record(runner(spec, checkpoints))
    elif backend == "ray":
        _run_on_ray(todo, checkpoints, record, runner, address, num_cpus, retries)
    else:
        raise ValueError(f"backend must be 'ray' or 'local', got {backend!r}")
    return record.outcomes


def _pending(runs: Sequence[RunSpec], csv_path: pathlib.Path, log: Any) -> list[RunSpec]:
    """The runs not in the CSV yet whose datasets are there (the others are logged as skipped)."""
    done = done_runs(csv_path)
    todo = [spec for spec in runs if spec.key not in done]
    for spec in runs:  # in the CSV already: not run again (its rows would be replaced), but say what it lacks
        if spec.key in done:
            outputs, steps = done[spec.key]
            missing = sorted(set(spec.outputs) - outputs)
            if missing or spec.protocol.total_steps not in steps:
                log(
                    f"warning: {spec.label} is in {csv_path} with {sorted(steps)} steps and {len(outputs)} columns, not "
                    f"run again although this grid asks for {spec.protocol.total_steps} steps"
                    + (f" and {missing}" if missing else "")
                    + "; run it into another --out (its rows here would be replaced) and join the CSVs."
                )
    skipped = [spec for spec in todo if not _dataset_available(spec.dataset)]
    for spec in skipped:
        ours = pathlib.Path(spec.dataset).parent == HERE / "data"  # a benchmark dataset (not a task given by hand)
        hint = " (benchmarks/data/README.md gives the command that makes it)" if ours else ""
        log(f"skip {spec.label}: dataset {spec.dataset} is not there yet{hint}")
    if importlib.util.find_spec("d3rlpy") is None:
        without = [spec for spec in todo if spec.run in d3rlpy_baselines.D3RLPY_ALGOS and spec not in skipped]
        if without:
            log(
                f"skip {len(without)} d3rlpy runs ({', '.join(sorted({spec.run for spec in without}))}): d3rlpy is not "
                "installed (pip install -e '.[benchmark]', in an environment of its own: it pins an older gymnasium)"
            )
        skipped += without
    todo = [spec for spec in todo if spec not in skipped]
    log(f"{len(runs)} runs in the grid, {len(runs) - len(todo) - len(skipped)} already in {csv_path}, {len(todo)} to run")
    return todo


class _Recorder:
    """Takes each run's outcome as it completes: its rows into the CSV (then its checkpoint goes), a progress line."""

    def __init__(self, todo: list[RunSpec], csv_path: pathlib.Path, checkpoints: pathlib.Path, log: Any) -> None:
        self.todo, self.csv_path, self.checkpoints, self.log = todo, csv_path, checkpoints, log
        self.outcomes: list[dict[str, Any]] = []
        self.start = time.perf_counter()

    def __call__(self, outcome: dict[str, Any]) -> None:
        self.outcomes.append(outcome)
        elapsed = time.perf_counter() - self.start
        status = "done"
        if outcome["error"] is not None:
            status = "FAILED"
            self.log(f"run {outcome['label']} failed:\n{outcome['error']}")
        else:
            append_rows(self.csv_path, outcome["rows"])
            spec = next(spec for spec in self.todo if spec.key == outcome["key"])
            shutil.rmtree(checkpoint_dir(self.checkpoints, spec), ignore_errors=True)  # its rows are safe in the CSV
            last = [row for row in outcome["rows"] if row["step"] == max(r["step"] for r in outcome["rows"])]
            status += " " + ", ".join(f"{row['preset']}={row['mean_return']:.1f}" for row in last)
        remaining = len(self.todo) - len(self.outcomes)
        eta = elapsed / len(self.outcomes) * remaining
        self.log(
            f"[{len(self.outcomes)}/{len(self.todo)}] {outcome['label']} {status} in {outcome['seconds']:.0f} s "
            f"(elapsed {elapsed / 60:.1f} min, ETA {eta / 60:.1f} min)"
        )


def _at_priority(runner: Callable[..., dict[str, Any]], priority: int, *args: Any) -> dict[str, Any]:
    """A Ray task: ``runner(*args)`` at the driver's scheduling priority (Ray starts its workers at nice 15)."""
    if os.getpriority(os.PRIO_PROCESS, 0) != priority:
        with contextlib.suppress(OSError):  # raising a priority needs the privilege to
            os.setpriority(os.PRIO_PROCESS, 0, priority)
    return runner(*args)


def _run_on_ray(
    todo: list[RunSpec],
    checkpoints: pathlib.Path,
    record: _Recorder,
    runner: Callable[..., dict[str, Any]],
    address: str | None,
    num_cpus: int,
    retries: int,
) -> None:
    """One Ray task per run (1 CPU each), each outcome recorded as it arrives."""
    import ray
    import ray.cloudpickle

    for name in ("benchmarks.d3rlpy_baselines", "benchmarks.rows", __name__):
        if name in sys.modules and name != "__main__":
            ray.cloudpickle.register_pickle_by_value(sys.modules[name])  # workers need no copy of benchmarks/
    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            root = str(HERE.parent)  # workers import the benchmarks package from the repository root
            env_vars = {"PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
            ray.init(num_cpus=num_cpus, include_dashboard=False, runtime_env={"env_vars": env_vars}, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    # run_one never raises, so Ray's retries are for what only a dying worker causes: a kill, an OOM, a lost node
    remote = ray.remote(num_cpus=1, max_retries=retries)(_at_priority)
    priority = os.getpriority(os.PRIO_PROCESS, 0)
    pending = {remote.remote(runner, priority, spec, checkpoints): spec for spec in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - the worker died more than `retries` times: report, go on
                    outcome = {"key": spec.key, "label": spec.label, "rows": [], "error": repr(error), "seconds": float("nan")}
                record(outcome)
    finally:
        if started_here:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------------- CLI
DEFAULT_PRESETS = [
    "bc",
    "crr_exp",
    "crr_exp_nocwp",
    "crr_binary",
    "crr_binary_nocwp",
    "crr_binary_max",
    "crr_binary_max_nocwp",
    "crr_binary_max_kstep5",
    "d3rlpy_crr",
    "d3rlpy_bc",
    "d3rlpy_bcq",
]


def add_grid_options(run: argparse.ArgumentParser, steps: int, out: pathlib.Path) -> None:
    """
    The options every grid script's ``run`` shares (``ablations``, ``learning_curves``): seeds, budgets, evaluation,
    backend, output folder and the final models' folder.

    :param run: the ``run`` sub-parser
    :param steps: the default gradient steps per run
    :param out: the default output folder
    """
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument("--steps", type=int, default=steps)
    run.add_argument("--snapshot-interval", type=int, default=5_000)
    run.add_argument("--n-episodes", type=int, default=10)
    run.add_argument("--n-eval-envs", type=int, default=5)
    run.add_argument("--backend", choices=["ray", "local"], default="ray")
    run.add_argument("--num-cpus", type=int, default=2)
    run.add_argument("--out", type=pathlib.Path, default=out)
    run.add_argument("--save-models", default="", help="folder for each run's final model (not saved when empty)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the grid (skipping runs already in the CSV), then write the report")
    run.add_argument("--tasks", nargs="+", default=list(TASKS), help=f"names in {sorted(TASKS)} or NAME=ENV_ID:DATASET")
    run.add_argument("--presets", nargs="+", default=DEFAULT_PRESETS)
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    run.add_argument(
        "--protocol",
        choices=["paper", "custom"],
        default="custom",
        help="paper: A.2's values (a snapshot every 50,000 steps, 300 episodes each) and batch 1024; custom: the options",
    )
    run.add_argument("--steps", type=int, default=None, help="gradient steps per run (default 3000; paper: 1M)")
    run.add_argument("--snapshot-interval", type=int, default=1000, help="gradient steps between snapshots")
    run.add_argument("--n-episodes", type=int, default=5, help="episodes per snapshot")
    run.add_argument("--batch-size", type=int, default=256)
    run.add_argument("--n-eval-envs", type=int, default=5, help="envs stepped together in an evaluation")
    run.add_argument("--backend", choices=["ray", "local"], default="ray")
    run.add_argument("--address", default=None, help="Ray cluster address ('auto': the running cluster)")
    run.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray started when no --address")
    run.add_argument("--retries", type=int, default=2, help="restarts of a run whose worker died (from its snapshot)")
    run.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    run.add_argument("--no-report", action="store_true")
    report = sub.add_parser("report", help="write table.md, the plots and the aggregate statistics from results.csv")
    report.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from benchmarks import report

    args = build_parser().parse_args(argv)
    failed: list[str] = []
    if args.command == "run":
        protocol = protocol_from_args(args)
        grid = named_grid(lambda: make_grid(args.presets, [parse_task(task) for task in args.tasks], args.seeds, protocol))
        outcomes = run_grid(grid, args.out / "results.csv", args.backend, args.address, args.num_cpus, retries=args.retries)
        failed = [outcome["label"] for outcome in outcomes if outcome["error"] is not None]
        if failed:
            print(f"{len(failed)} runs failed: {failed}")
        if args.no_report:
            return int(bool(failed))
    return max(report_rows(args.out, lambda: report.write_report(args.out)), int(bool(failed)))


def report_rows(out: pathlib.Path, write: Callable[[], Any]) -> int:
    """
    Write the report of the rows in ``out`` (``write``), or say that there are none yet.

    :param out: the grid's folder
    :param write: writes the report of ``out/results.csv``
    :return: the exit status: 0, or 1 when ``out`` holds no ``results.csv``
    """
    if not (out / "results.csv").is_file():
        print(f"{out}: no results.csv yet (no run finished, or every run was skipped): nothing to report")
        return 1
    write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
