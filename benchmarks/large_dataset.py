"""
A dataset larger than the memory one wants to spend on it: 10M synthetic transitions written as an uncompressed
``.npz`` in the episode layout (streamed to disk, never whole in memory), then trained on with CRR.

Memory, each mode in a fresh process (so that its peak resident memory is its own), after loading, after building
the model and after ``--steps`` gradient steps:

- ``mapped, cold``: ``load_dataset(path, mmap=True)`` with the file evicted from the page cache first
  (``posix_fadvise(DONTNEED)``, this file only), so that the checks and the minibatches read the disk;
- ``mapped, warm``: the same with the file in the page cache;
- ``in memory``: ``load_dataset(path)``, the whole dataset read into the process (the buffer as before).

Speed: one process holds both models (in memory, mapped) and times them in interleaved rounds, the order rotating,
so that load from other processes hits both alike (median steps/s and the ratio of medians).
The file is deleted at the end unless ``--keep``.

    python -m benchmarks.large_dataset                      # 10M transitions, writes results/large_dataset.md
    python -m benchmarks.large_dataset --transitions 200000 --steps 50 --rounds 3 --out /tmp/small.md   # quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "large_dataset.md"
OBS_DIM, ACTION_DIM, EPISODE_LENGTH = 60, 8, 1000
MODES = ("mapped, cold", "mapped, warm", "in memory")


# ---------------------------------------------------------------------------------------------------- the file
def write_synthetic(path: Path, n_transitions: int, seed: int = 0, block: int = 1_000_000) -> None:
    """
    Stream a random dataset in ``OfflineDataset``'s episode layout into an uncompressed ``.npz``, ``block`` rows at a
    time: episodes of ``EPISODE_LENGTH`` steps, every other one terminal, the others truncated.
    """
    from sb3_crr.datasets import OfflineDataset

    n_episodes = -(-n_transitions // EPISODE_LENGTH)
    rng = np.random.default_rng(seed)
    ends = np.minimum(np.arange(1, n_episodes + 1) * EPISODE_LENGTH, n_transitions)
    terminal = np.zeros(n_transitions, bool)
    terminal[ends[1::2] - 1] = True
    truncated = np.zeros(n_transitions, bool)
    truncated[ends[0::2] - 1] = True
    # the header of our format, from a one-step dataset of the same spaces
    card = OfflineDataset(
        np.zeros((2, OBS_DIM), np.float32), np.zeros((1, ACTION_DIM), np.float32), np.zeros(1, np.float32), [True], [False]
    ).header()
    card["metadata"] = {"source": "benchmarks/large_dataset.py", "seed": seed}
    header = np.frombuffer(json.dumps(card).encode(), dtype=np.uint8)
    fields = {
        "observations": ((n_transitions + n_episodes, OBS_DIM), lambda n: rng.standard_normal((n, OBS_DIM), np.float32)),
        "actions": ((n_transitions, ACTION_DIM), lambda n: rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32)),
        "rewards": ((n_transitions,), lambda n: rng.uniform(0, 1, n).astype(np.float32)),
    }
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, (shape, make) in fields.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array_header_2_0(member, {"descr": "<f4", "fortran_order": False, "shape": shape})
                for start in range(0, shape[0], block):
                    member.write(make(min(block, shape[0] - start)).tobytes())
        for name, array in (("terminations", terminal), ("truncations", truncated), ("__sb3_crr__", header)):
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, array)


def evict(path: Path) -> None:
    """Drop the file's pages from the page cache (this file only; nothing else on the machine is affected)."""
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(descriptor, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(descriptor)


# ---------------------------------------------------------------------------------------------------- one run
def build(path: Path, mmap: bool, batch_size: int) -> object:
    from stable_baselines3.common.logger import configure

    from sb3_crr import CRR
    from sb3_crr.datasets import load_dataset

    policy_kwargs = dict(net_arch=[256, 256], n_atoms=1, n_components=1, critic_layer_norm=False)
    dataset = load_dataset(path, mmap=mmap)
    model = CRR(
        "MlpPolicy", None, dataset=dataset, batch_size=batch_size, seed=0, device="cpu", n_step=1, policy_kwargs=policy_kwargs
    )  # n_step=1, no LayerNorm torso: as the committed results were made
    model.set_logger(configure(None, []))
    return model


def high_water() -> dict[str, int]:
    """The process's peak and current resident memory, and the current anonymous and file-backed parts (bytes)."""
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return {key: int(status[key].split()[0]) * 1024 for key in ("VmHWM", "VmRSS", "RssAnon", "RssFile")}


def memory_child(path: Path, mode: str, steps: int, batch_size: int) -> dict:
    """Load, build, train ``steps`` steps; the resident memory after each stage. Runs in its own process."""
    import torch as th

    th.set_num_threads(1)
    if mode == "mapped, cold":
        evict(path)
    stages, start = {"imports": high_water()}, time.perf_counter()
    model = build(path, mmap=mode != "in memory", batch_size=batch_size)
    load_seconds = time.perf_counter() - start
    stages["loaded and built"] = high_water()
    start = time.perf_counter()
    model.learn(steps, log_interval=None)
    rate = steps / (time.perf_counter() - start)
    stages[f"{steps} steps"] = high_water()
    return {"mode": mode, "transitions": model.replay_buffer.n_transitions, "load_s": load_seconds, "steps_per_s": rate,
            "stages": stages}  # fmt: skip


def speed_child(path: Path, steps: int, rounds: int, batch_size: int) -> dict[str, list[float]]:
    """Steps/s of the in-memory and the mapped model, interleaved rounds. Runs in its own process."""
    import torch as th

    th.set_num_threads(1)
    models = {"in memory": build(path, False, batch_size), "mapped": build(path, True, batch_size)}
    rates: dict[str, list[float]] = {name: [] for name in models}
    for model in models.values():
        model.learn(20, log_interval=None)  # warm-up
    for round_ in range(rounds):
        order = list(models)[round_ % 2 :] + list(models)[: round_ % 2]
        for name in order:
            start = time.perf_counter()
            models[name].learn(steps, log_interval=None, reset_num_timesteps=False)
            rates[name].append(steps / (time.perf_counter() - start))
    return rates


# ---------------------------------------------------------------------------------------------------- the report
def run_child(args: argparse.Namespace, *extra: str) -> dict:
    command = [sys.executable, __file__, "--path", str(args.path), "--steps", str(args.steps), "--rounds", str(args.rounds)]
    command += ["--batch-size", str(args.batch_size), *extra]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=10_000_000)
    parser.add_argument("--steps", type=int, default=200, help="gradient steps per timed round and per memory run")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the speed comparison")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--path", type=Path, default=Path("/tmp/sb3_crr_large_dataset.npz"))
    parser.add_argument("--keep", action="store_true", help="keep the dataset file")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "speed":
        print(json.dumps(speed_child(args.path, args.steps, args.rounds, args.batch_size)))
        return
    if args.child is not None:
        print(json.dumps(memory_child(args.path, args.child, args.steps, args.batch_size)))
        return
    free = shutil.disk_usage(args.path.parent).free
    need = args.transitions * (4 * (OBS_DIM + ACTION_DIM + 1) + 2)
    if not args.path.exists():
        if free < 2 * need:
            raise SystemExit(f"{args.path.parent}: {free / 2**30:.1f} GiB free, the file needs {need / 2**30:.1f} GiB")
        start = time.perf_counter()
        write_synthetic(args.path, args.transitions)
        print(f"wrote {args.path} ({args.path.stat().st_size / 2**30:.2f} GiB) in {time.perf_counter() - start:.0f} s")
    try:
        memory = []
        for mode in MODES:
            memory.append(run_child(args, "--child", mode))
            print(memory[-1], flush=True)
        speed = run_child(args, "--child", "speed")
        print(speed, flush=True)
    finally:
        size = args.path.stat().st_size
        if not args.keep:
            args.path.unlink()
    write_report(args, memory, speed, size)


def write_report(args: argparse.Namespace, memory: list[dict], speed: dict[str, list[float]], size: int) -> None:
    import torch as th

    gib = 2**30
    command = " ".join(["python", "-m", "benchmarks.large_dataset", *map(shlex.quote, sys.argv[1:])])
    median = {name: statistics.median(values) for name, values in speed.items()}
    lines = [
        "# Training on a dataset larger than the memory it is given",
        "",
        f"Written by `{command}`.",
        "",
        f"- {memory[0]['transitions']:,} transitions (obs dim {OBS_DIM}, action dim {ACTION_DIM}, float32, episodes "
        f"of {EPISODE_LENGTH}), one uncompressed .npz of {size / gib:.2f} GiB",
        f"- CRR, 256x256 networks, Gaussian policy, scalar critic, batch {args.batch_size}, 1 torch thread, CPU",
        f"- machine: {platform.machine()}, {os.cpu_count()} logical CPUs shared with other jobs (load average "
        f"{os.getloadavg()[0]:.1f} at the end); torch {th.__version__}",
        "- peak RSS: the process's `VmHWM`, which counts the mapped file pages it touched besides its own memory (not "
        "`ru_maxrss`: after fork and exec it keeps the parent's peak)",
        "",
        f"## Memory (each mode in a fresh process; load = read, check and build the model; then {args.steps} steps)",
        "",
        "| mode | load (s) | steps/s | peak RSS after load (GiB) | peak RSS at the end (GiB) | peak RSS / file |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for run in memory:
        stages = list(run["stages"].values())
        lines.append(
            f"| {run['mode']} | {run['load_s']:.1f} | {run['steps_per_s']:.1f} | {stages[1]['VmHWM'] / gib:.2f} | "
            f"{stages[-1]['VmHWM'] / gib:.2f} | {stages[-1]['VmHWM'] / size:.2f} |"
        )
    lines += [
        "",
        "Resident memory at the end (anonymous + file-backed): "
        + "; ".join(
            f"{run['mode']}: {list(run['stages'].values())[-1]['RssAnon'] / 2**20:.0f} + "
            f"{list(run['stages'].values())[-1]['RssFile'] / 2**20:.0f} MiB"
            for run in memory
        )
        + ".",  # fmt: skip
        f"After the imports alone: {memory[0]['stages']['imports']['VmRSS'] / 2**20:.0f} MiB.",
        "",
    ]
    lines += [
        f"## Speed (one process, both models, {args.rounds} interleaved rounds of {args.steps} steps, the file in the "
        "page cache)",
        "",
        "| buffer | steps/s, median (min-max) | / in memory |",
        "|---|---:|---:|",
    ]
    for name, values in speed.items():
        lines.append(f"| {name} | {median[name]:.1f} ({min(values):.1f}-{max(values):.1f}) | "
                     f"{median[name] / median['in memory']:.2f}x |")  # fmt: skip
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
