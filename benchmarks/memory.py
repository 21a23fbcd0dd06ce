"""
A memory task with a known answer, where only a recurrent policy can do well: RCRR against feed-forward CRR and BC,
and RABM against feed-forward ABM.

``CueThenAct``: the first observation shows a cue c = ±1, the next ``delay`` observations do not, and the last
step (flagged by the observation) pays 1 − |a − c|, then the episode ends. A policy that remembers the cue earns 1;
without memory every action earns 0 in expectation (E_c[1 − |a − c|] = 0 for |a| <= 1). The dataset mixes good and
bad behaviour at the last step (half the episodes act near c, half uniformly at random), so behaviour cloning, even
with memory, averages them (about 0.5 for a Gaussian policy), while CRR's filter keeps the good ones.

The benchmark trains, for each delay and seed, with equal budgets (gradient steps, and transitions per step: the
feed-forward agents' batch holds as many transitions as the recurrent agents' windows):

- ``rcrr``: ``MlpLstmPolicy``, CRR binary max, windows of whole episodes (``sequence_length = delay + 1``);
- ``crr``: ``MlpPolicy``, CRR binary max;
- ``rbc`` and ``bc``: the same two networks with the constant filter (behaviour cloning);
- ``rabm`` and ``abm`` (``--agents rabm abm``): ABM (its defaults: 20 action samples, the KL bounds of Siegel et al.)
  with the same two networks, windows and budgets;
- the window ablation (``--agents rcrr_half rcrr_half_burn_in``): RCRR on windows of half an episode, drawn at any
  step, twice as many per step, without and with a burn-in prefix of ``delay`` steps;

and evaluates each for ``--episodes`` episodes with the noise off (``deterministic``; with one Gaussian, CWP with the
noise off chooses among identical candidates, so it is the same mode).
Rows go to ``results/memory.csv`` as they finish (a rerun skips the rows already there); the table to
``results/memory.md``: mean ± standard error over the seeds.

    python -m benchmarks.memory                       # delays 1 4 16, seeds 0 1 2, 2000 steps
    python -m benchmarks.memory --delays 4 --seeds 0 --steps 500 --out /tmp/memory   # a quick look
    python -m benchmarks.memory --delays 1 4 --agents rabm abm                       # RABM against ABM
"""

from __future__ import annotations

import argparse
import csv
import functools
import pathlib
import sys
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.report import write_generated
from benchmarks.stats import format_mean_se
from sb3_crr import ABM, CRR, OfflineDataset
from sb3_crr.evaluation import evaluate

RESULTS = pathlib.Path(__file__).parent / "results"
COLUMNS = ("delay", "agent", "mode", "seed", "return", "train_seconds", "steps")
#: agent -> (algorithm, policy, its keywords, window): "episode" windows hold whole episodes (delay + 1 steps, one
#: per episode); "half" windows hold half of one, start at any step and, with "+burn_in", follow a burn-in prefix of
#: ``delay`` steps (so that the cue is in the prefix or the window)
AGENTS: dict[str, tuple[type[CRR] | type[ABM], str, dict[str, str], str]] = {
    "rcrr": (CRR, "MlpLstmPolicy", dict(filter="binary", advantage="max"), "episode"),
    "crr": (CRR, "MlpPolicy", dict(filter="binary", advantage="max"), ""),
    "rbc": (CRR, "MlpLstmPolicy", dict(filter="bc", advantage="mean"), "episode"),
    "bc": (CRR, "MlpPolicy", dict(filter="bc", advantage="mean"), ""),
    "rcrr_half": (CRR, "MlpLstmPolicy", dict(filter="binary", advantage="max"), "half"),
    "rcrr_half_burn_in": (CRR, "MlpLstmPolicy", dict(filter="binary", advantage="max"), "half+burn_in"),
    "rabm": (ABM, "MlpLstmPolicy", {}, "episode"),
    "abm": (ABM, "MlpPolicy", {}, ""),
}
#: the agents of the main table (the others are the window ablation: ``--agents rcrr_half rcrr_half_burn_in``)
MAIN_AGENTS = ["rcrr", "crr", "rbc", "bc"]


class CueThenAct(gym.Env):
    """
    Remember a cue for ``delay`` steps, then act on it.

    Observation ``[cue, go]``: ``cue`` is c = ±1 at the first step and 0 after; ``go`` is 1 at the last step.
    Reward 1 − |a − c| at the last step (terminal), 0 before.

    :param delay: steps between the cue and the last step
    """

    def __init__(self, delay: int = 3) -> None:
        self.delay = delay
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._cue, self._t = 1.0, 0

    def _obs(self) -> np.ndarray:
        return np.array([self._cue if self._t == 0 else 0.0, float(self._t == self.delay)], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._cue, self._t = float(self.np_random.choice([-1.0, 1.0])), 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        last = self._t == self.delay
        reward = 1.0 - abs(float(np.clip(action[0], -1.0, 1.0)) - self._cue) if last else 0.0
        self._t += 1
        return self._obs(), reward, last, False, {}


def cue_dataset(n_episodes: int, delay: int = 3, good_fraction: float = 0.5, seed: int = 0) -> OfflineDataset:
    """
    Episodes of :class:`CueThenAct`: random actions before the last step; at it, near the cue (N(c, 0.1)) in a
    ``good_fraction`` of the episodes and uniform in [-1, 1] in the others.
    """
    rng = np.random.default_rng(seed)
    length = delay + 1
    cues = rng.choice([-1.0, 1.0], n_episodes)
    observations = np.zeros((n_episodes, length + 1, 2), np.float32)
    observations[:, 0, 0] = cues
    observations[:, delay, 1] = 1.0
    actions = rng.uniform(-1.0, 1.0, (n_episodes, length, 1))
    good = rng.random(n_episodes) < good_fraction
    actions[good, delay, 0] = np.clip(cues[good] + rng.normal(0.0, 0.1, good.sum()), -1.0, 1.0)
    rewards = np.zeros((n_episodes, length))
    rewards[:, delay] = 1.0 - np.abs(actions[:, delay, 0] - cues)
    terminations = np.zeros((n_episodes, length), bool)
    terminations[:, delay] = True
    env = CueThenAct(delay)
    return OfflineDataset(
        observations.reshape(-1, 2),
        actions.reshape(-1, 1).astype(np.float32),
        rewards.reshape(-1).astype(np.float32),
        terminations.reshape(-1),
        np.zeros(n_episodes * length, bool),
        observation_space=env.observation_space,
        action_space=env.action_space,
        metadata={"env": "CueThenAct", "delay": delay, "good_fraction": good_fraction, "seed": seed},
    )


def make_agent(agent: str, delay: int, dataset: OfflineDataset, args: argparse.Namespace, seed: int) -> CRR | ABM:
    """One agent of :data:`AGENTS` for ``delay``, with as many transitions per step as ``args.batch`` episodes."""
    algorithm, policy, keywords, window = AGENTS[agent]
    episode = delay + 1
    policy_kwargs: dict[str, Any] = dict(n_components=1, n_atoms=21, v_min=-1.0, v_max=1.0)
    kwargs: dict[str, Any] = dict(keywords)
    if algorithm is CRR:
        kwargs.update(n_step=1)  # one-step TD, as memory.csv was made (the feed-forward agents' default is 2 now)
        policy_kwargs.update(critic_layer_norm=False)  # a plain MLP critic, likewise
    if window == "episode":
        kwargs.update(batch_size=args.batch, sequence_length=episode, sequence_period=episode)
    elif window:
        half = max(1, episode // 2)
        burn_in = delay if window.endswith("burn_in") else 0
        kwargs.update(batch_size=args.batch * episode // half, sequence_length=half, burn_in=burn_in)
    else:
        kwargs.update(batch_size=args.batch * episode)
    if window:
        policy_kwargs.update(net_arch=[args.hidden], lstm_hidden_size=args.hidden)
    else:
        policy_kwargs.update(net_arch=[args.hidden, args.hidden])
    return algorithm(
        policy,
        CueThenAct(delay),
        dataset=dataset,
        learning_rate=args.learning_rate,
        target_update_interval=10,
        seed=seed,
        policy_kwargs=policy_kwargs,
        normalize_observations=False,  # every agent alike, as memory.csv was made (before CRR standardised by default)
        **kwargs,
    )


def done_rows(path: pathlib.Path, steps: int) -> set[tuple[str, str, str]]:
    """:return: the (delay, agent, seed) of the runs in the CSV trained for ``steps`` gradient steps"""
    if not path.exists():
        return set()
    with path.open() as file:
        return {(row["delay"], row["agent"], row["seed"]) for row in csv.DictReader(file) if int(row["steps"]) == steps}


def train_and_evaluate(agent: str, delay: int, seed: int, dataset: OfflineDataset, args: argparse.Namespace) -> list[dict]:
    """:return: the CSV rows of one run: its return in each acting mode."""
    start = time.time()
    with warnings.catch_warnings():  # one reward per episode: its values lie in [-1, 1], the support
        warnings.filterwarnings("ignore", "rewards.*outside the critic's support")
        model = make_agent(agent, delay, dataset, args, seed).learn(args.steps)
    seconds = time.time() - start
    rows = []
    for mode in ["deterministic"]:  # CWP with one Gaussian and the noise off (A.7) is this mode: one candidate
        env = make_vec_env(functools.partial(CueThenAct, delay), n_envs=8, seed=seed + 1000)
        score = evaluate(model, env, n_episodes=args.episodes, mode=mode).mean
        print(f"delay {delay:3d} seed {seed} {agent:5s} {mode:13s} return {score:6.3f} ({seconds:.0f} s)", flush=True)
        rows.append(dict(zip(COLUMNS, (delay, agent, mode, seed, f"{score:.4f}", f"{seconds:.1f}", args.steps))))
    return rows


def run_grid(args: argparse.Namespace) -> None:
    """Train and evaluate every (delay, seed, agent) not yet in the CSV, appending its rows as it finishes."""
    path = args.out / "memory.csv"
    done = done_rows(path, args.steps)  # a run of another budget is not this grid's
    new_file = not path.exists()
    args.out.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as file:
        writer = csv.DictWriter(file, COLUMNS)
        if new_file:
            writer.writeheader()
        for delay in args.delays:
            for seed in args.seeds:
                dataset = cue_dataset(args.episodes_in_dataset, delay, seed=seed)
                for agent in args.agents:
                    if (str(delay), agent, str(seed)) not in done:
                        writer.writerows(train_and_evaluate(agent, delay, seed, dataset, args))
                        file.flush()


def write_table(args: argparse.Namespace) -> str:
    """``memory.md`` from the CSV: per delay, each agent's mean ± standard error over seeds, and paired differences."""
    with (args.out / "memory.csv").open() as file:
        rows = [row for row in csv.DictReader(file) if int(row["steps"]) == args.steps]  # the budget the header names
    scores: dict[tuple[int, str], dict[int, float]] = {}
    for row in rows:
        scores.setdefault((int(row["delay"]), row["agent"]), {})[int(row["seed"])] = float(row["return"])
    delays = sorted({delay for delay, _ in scores})
    agents = [agent for agent in AGENTS if any((delay, agent) in scores for delay in delays)]
    pairs = [("rcrr", "crr"), ("rcrr", "rbc"), ("rbc", "bc"), ("rcrr_half_burn_in", "rcrr_half"), ("rcrr", "rcrr_half")]
    pairs += [("rabm", "abm"), ("rcrr", "rabm")]
    pairs = [(a, b) for a, b in pairs if a in agents and b in agents]
    lines = [
        "# Memory: recurrent CRR against feed-forward CRR and BC (and RABM against ABM) on the cue-then-act task",
        "",
        "Commands: `python -m benchmarks.memory --threads 1` (the main grid: delays 1, 4, 16, seeds 0-2) and "
        "`python -m benchmarks.memory --delays 4 --agents rcrr_half rcrr_half_burn_in` (the window ablation) and "
        "`python -m benchmarks.memory --delays 1 4 --agents rabm abm` (RABM against ABM); each "
        "run appends its rows to `memory.csv`, skips those already there, and rewrites this table from all of them "
        "(see the script's docstring for the task and the agents).",
        "",
        f"Budget per run: {args.steps} gradient steps of {args.batch} windows of delay + 1 steps (recurrent) or "
        f"{args.batch} x (delay + 1) transitions (feed-forward); learning rate {args.learning_rate}; LSTM "
        f"{args.hidden} + [{args.hidden}] or MLP [{args.hidden}, {args.hidden}]; a Gaussian policy; 21 atoms on "
        f"[-1, 1]. Dataset: {args.episodes_in_dataset} episodes per seed, half acting near the cue at the last step, "
        f"half uniformly. Evaluation: {args.episodes} episodes per run, noise off. Return: 1 remembers the cue "
        "perfectly; 0 is what any policy without memory gets in expectation.",
        "",
        "Mean ± standard error over seeds; per-seed returns in `memory.csv`. Paired differences: the mean over seeds "
        "of the per-seed difference ± its standard error.",
        "",
        "| delay | seeds | behaviour data | " + " | ".join(agents) + " | " + " | ".join(f"{a} − {b}" for a, b in pairs) + " |",
        "|---:|---:|---:|" + "---:|" * (len(agents) + len(pairs)),
    ]
    for delay in delays:
        seeds = sorted(set().union(*(scores.get((delay, agent), {}) for agent in agents)))
        behaviour = np.mean([cue_dataset(args.episodes_in_dataset, delay, seed=s).rewards.sum() for s in seeds])
        cells = [format_mean_se(scores[(delay, a)].values(), digits=3) if (delay, a) in scores else "" for a in agents]
        for first, second in pairs:
            both = [s for s in seeds if s in scores.get((delay, first), {}) and s in scores.get((delay, second), {})]
            differences = [scores[(delay, first)][s] - scores[(delay, second)][s] for s in both]
            cells.append(format_mean_se(differences, digits=3) if differences else "")
        lines.append(f"| {delay} | {len(seeds)} | {behaviour / args.episodes_in_dataset:.3f} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    write_generated(args.out / "memory.md", text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--delays", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--agents", nargs="+", default=MAIN_AGENTS, choices=list(AGENTS))
    parser.add_argument("--steps", type=int, default=2000, help="gradient steps per run")
    parser.add_argument("--batch", type=int, default=32, help="windows per step (feed-forward: x (delay + 1) transitions)")
    parser.add_argument("--hidden", type=int, default=64, help="LSTM and layer width")
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--episodes-in-dataset", type=int, default=400)
    parser.add_argument("--episodes", type=int, default=200, help="evaluation episodes per run")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path, default=RESULTS)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    run_grid(args)
    print(write_table(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
