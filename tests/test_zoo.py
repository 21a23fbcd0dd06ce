"""rl-zoo integration: ``python -m sb3_crr.zoo train | enjoy`` and ``--optimize`` on tiny budgets."""

from __future__ import annotations

import os
import pathlib
import pickle
import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces

pytest.importorskip("rl_zoo3")

from sb3_crr import CRR, OfflineDataset, RecurrentCRRPolicy  # noqa: E402
from sb3_crr.zoo import DatasetNotFoundError, main  # noqa: E402
from sb3_crr.zoo import hyperparams as zoo_hyperparams  # noqa: E402

th.set_num_threads(1)

ENV_ID = "CRRZooPoint-v0"
EPISODE = 20
TINY_POLICY = "dict(net_arch=[16], n_components=2, n_atoms=21, v_min=0.0, v_max=20.0)"
ROOT = pathlib.Path(__file__).resolve().parents[1]


class PointEnv(gym.Env):
    """Move a point on a line towards 0: reward ``1 - |x|`` in [0, 1], 20-step episodes (truncated)."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x, self._t = 0.0, 0

    def _obs(self) -> np.ndarray:
        return np.array([self._x, self._t / EPISODE], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x, self._t = float(self.np_random.uniform(-1, 1)), 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._x = float(np.clip(self._x + 0.2 * float(np.clip(action[0], -1, 1)), -1, 1))
        self._t += 1
        return self._obs(), 1.0 - abs(self._x), False, self._t >= EPISODE, {}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=PointEnv)


def rollout_dataset(env: gym.Env, n_episodes: int, seed: int = 0) -> OfflineDataset:
    """Random-action episodes in the layout of ``OfflineDataset`` (``T + 1`` observations per episode)."""
    env.action_space.seed(seed)
    observations, actions, rewards, terminations, truncations = [], [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations.append(obs)
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            done = terminated or truncated
    return OfflineDataset(
        np.array(observations, np.float32),
        np.array(actions, np.float32),
        np.array(rewards, np.float32),
        np.array(terminations),
        np.array(truncations),
    )


def write_yaml(path: pathlib.Path, entries: dict[str, dict[str, Any]]) -> str:
    path.write_text(yaml.safe_dump(entries))
    return str(path)


def entry(dataset: str, **overrides: Any) -> dict[str, Any]:
    return {
        "policy": "MlpPolicy",
        "n_timesteps": 60,
        "batch_size": 32,
        "learning_rate": 3e-4,
        "filter": "binary",
        "advantage": "max",
        "n_action_samples": 2,
        "target_update_interval": 10,
        "dataset": dataset,
        "policy_kwargs": TINY_POLICY,
        **overrides,
    }


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("zoo")
    rollout_dataset(PointEnv(), n_episodes=10).save(path / "point.npz")
    return path


def run(*argv: str) -> None:
    main([*argv, "--num-threads", "1"] if argv[0] == "train" else list(argv))


def run_dir(logs: pathlib.Path, algo: str = "crr", env_id: str = ENV_ID, run_id: int = 1) -> pathlib.Path:
    return logs / algo / f"{env_id.replace('/', '-')}_{run_id}"


def test_train_writes_rl_zoo_log_folder_and_enjoy_loads_without_buffer(
    workdir: pathlib.Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    conf = write_yaml(workdir / "crr_train.yml", {ENV_ID: entry(str(workdir / "point.npz"))})
    logs = workdir / "logs_train"
    run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", str(logs), "--eval-freq", "30",
        "--eval-episodes", "2", "--seed", "0")  # fmt: skip
    folder = run_dir(logs)
    for name in ("best_model.zip", f"{ENV_ID}.zip", "evaluations.npz", "0.monitor.csv"):
        assert (folder / name).is_file(), name
    config = yaml.load((folder / ENV_ID / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(config)["dataset"] == str(workdir / "point.npz") and dict(config)["filter"] == "binary"
    assert (folder / ENV_ID / "args.yml").is_file()
    evaluations = np.load(folder / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [30, 60])  # counted in gradient steps
    assert evaluations["results"].shape == (2, 2)
    assert CRR.load(folder / f"{ENV_ID}.zip").num_timesteps == 60

    # enjoy: loading the model must not build a replay buffer (it would need the dataset)
    def no_buffer(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("enjoy built a replay buffer")

    monkeypatch.setattr("sb3_crr.offline.OfflineReplayBuffer", no_buffer)
    capsys.readouterr()
    run("enjoy", "--algo", "crr", "--env", ENV_ID, "-f", str(logs), "--no-render", "-n", str(3 * EPISODE))
    out = capsys.readouterr().out
    assert "3 Episodes" in out and "Mean reward:" in out


def test_dm_control_cli_with_dataset_override(workdir: pathlib.Path) -> None:
    """The real command line on a shimmy id: flattened float32 observations, ``--dataset`` over the YAML."""
    env_id = "dm_control/cartpole-swingup-v0"
    from sb3_crr import make_env

    rollout_dataset(make_env(env_id), n_episodes=1).save(workdir / "cartpole.npz")
    conf = write_yaml(workdir / "crr_dm.yml", {env_id: entry("missing.npz", n_timesteps=20)})
    logs = workdir / "logs_dm"
    command = [sys.executable, "-m", "sb3_crr.zoo", "train", "--algo", "crr", "--env", env_id, "-conf", conf,
               "-f", str(logs), "--dataset", str(workdir / "cartpole.npz"), "--eval-freq", "20",
               "--eval-episodes", "1", "--num-threads", "1", "--seed", "0"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env, cwd=workdir)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Dataset (--dataset)" in result.stdout
    folder = run_dir(logs, env_id=env_id)
    config = dict(yaml.load((folder / "dm_control-cartpole-swingup-v0" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["dataset"] == str(workdir / "cartpole.npz")
    assert config["env_wrapper"] == "sb3_crr.envs.Float32FlatObservation"
    assert np.load(folder / "evaluations.npz")["ep_lengths"].tolist() == [[1000]]


def test_bc_runs_through_the_same_commands(workdir: pathlib.Path) -> None:
    conf = write_yaml(workdir / "bc.yml", {"default": entry(str(workdir / "point.npz"), n_timesteps=20, filter="bc")})
    logs = workdir / "logs_bc"
    run("train", "--algo", "bc", "--env", ENV_ID, "-conf", conf, "-f", str(logs), "--eval-freq", "-1", "--seed", "0")
    model = CRR.load(run_dir(logs, "bc") / f"{ENV_ID}.zip")
    assert model.filter == "bc" and model.replay_buffer is None
    conf = write_yaml(workdir / "bc_bad.yml", {"default": entry(str(workdir / "point.npz"), filter="exp")})
    with pytest.raises(ValueError, match="filter: bc"):
        run("train", "--algo", "bc", "--env", ENV_ID, "-conf", conf, "-f", str(logs))


def test_optimize_runs_two_trials_with_pruning_reports(workdir: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(zoo_hyperparams, "NET_ARCHS", {"tiny": [16], "small": [32, 32]})  # keep trials fast
    conf = write_yaml(workdir / "crr_opt.yml", {ENV_ID: entry(str(workdir / "point.npz"), n_timesteps=40)})
    logs = workdir / "logs_opt"
    run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", str(logs), "-optimize", "--n-trials", "2",
        "--n-evaluations", "2", "--eval-episodes", "1", "--sampler", "random", "--pruner", "median",
        "--no-optim-plots", "--seed", "0")  # fmt: skip
    (report,) = (logs / "crr").glob("report_*.pkl")
    with open(report, "rb") as file:
        study = pickle.load(file)
    assert len(study.trials) == 2
    sampled = {"learning_rate", "batch_size_pow", "beta", "filter", "advantage", "n_action_samples", "n_atoms", "v_max"}
    for trial in study.trials:
        assert sampled | {"net_arch"} <= set(trial.params)
        assert len(trial.intermediate_values) == 2  # the evaluation return reported to the pruner


def test_sampler_gives_crr_keywords() -> None:
    import optuna

    params = dict(learning_rate=1e-4, batch_size_pow=10, net_arch="paper", beta=1.0, filter="exp", advantage="mean",
                  n_action_samples=4, n_atoms=1, v_max=100.0)  # fmt: skip
    hyperparams = zoo_hyperparams.sample_crr_params(optuna.trial.FixedTrial(params))
    assert set(hyperparams) <= zoo_hyperparams.crr_keywords()
    assert hyperparams["batch_size"] == 1024
    assert hyperparams["policy_kwargs"] == dict(net_arch="paper", n_atoms=1, v_max=100.0)


def test_unknown_key_and_missing_dataset_give_clear_errors(workdir: pathlib.Path) -> None:
    logs = str(workdir / "logs_err")
    conf = write_yaml(workdir / "typo.yml", {ENV_ID: entry(str(workdir / "point.npz"), bta=1.0, learning_starts=100)})
    with pytest.raises(ValueError, match=r"unknown key `bta` \(did you mean `beta`\?\).*`learning_starts` is for online"):
        run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", logs)
    conf = write_yaml(workdir / "missing.yml", {ENV_ID: entry(str(workdir / "nowhere.npz"))})
    with pytest.raises(DatasetNotFoundError, match=r"nowhere\.npz.*not found.*--dataset"):
        run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", logs)
    conf = write_yaml(workdir / "none.yml", {ENV_ID: {k: v for k, v in entry("").items() if k != "dataset"}})
    with pytest.raises(DatasetNotFoundError, match="none was given"):
        run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", logs)


def test_shipped_yaml_entries_are_valid() -> None:
    """Every entry of zoo_hyperparams/{crr,bc}.yml uses keys rl-zoo or CRR understands, with the tables' winners."""
    suite = "dm_control/"  # table 5: the control suite (lower-case domains; table 7's locomotion ids are CamelCase)
    for algo in ("crr", "bc"):
        entries = yaml.safe_load((ROOT / "zoo_hyperparams" / f"{algo}.yml").read_text())
        table5 = [e for e in entries if e == "default" or e.startswith(suite) and e[len(suite)].islower()]
        assert "default" in table5 and len(table5) == 10
        for env_id, hyperparams in entries.items():
            zoo_hyperparams.check_keys(hyperparams, algo, env_id, f"{algo}.yml")
            policy_kwargs = eval(hyperparams["policy_kwargs"])
            if env_id in table5:
                assert (policy_kwargs["n_atoms"], policy_kwargs["v_min"], policy_kwargs["v_max"]) == (21, 0.0, 100.0)
            if algo == "crr":  # the paper's one-step TD, not CRR's 2-step default
                assert hyperparams["n_step"] == 1, env_id
            assert (hyperparams["filter"] == "bc") == (algo == "bc")
    crr = yaml.safe_load((ROOT / "zoo_hyperparams" / "crr.yml").read_text())
    robotics = {env_id: entry for env_id, entry in crr.items() if env_id != "default" and "/" not in env_id}
    assert set(robotics) == {"FetchPush-v4", "AdroitHandDoor-v1", "PointMaze_UMazeDense-v3", "FrankaKitchen-v1"}
    for hyperparams in robotics.values():  # Dict observations are kept exactly for MultiInputPolicy
        dicts = hyperparams["policy"] == "MultiInputPolicy"
        assert hyperparams["env_wrapper"] == f"sb3_crr.envs.{'Float32Observation' if dicts else 'Float32FlatObservation'}"
    for task in ("cheetah-run", "manipulator-insert_peg", "humanoid-run"):
        assert crr[f"dm_control/{task}-v0"]["filter"] == "exp"
    for task in ("finger-turn_hard", "walker-stand", "walker-walk", "fish-swim"):
        assert (crr[f"dm_control/{task}-v0"]["filter"], crr[f"dm_control/{task}-v0"]["advantage"]) == ("binary", "max")
    # table 7: recurrent agents on sequences, Dict observations kept; exp wins the humanoid tasks and rodent gaps
    locomotion = {env_id: entry for env_id, entry in crr.items() if entry["policy"].endswith("LstmPolicy")}
    assert len(locomotion) == 6
    for env_id, hyperparams in locomotion.items():
        assert hyperparams["policy"] == "MultiInputLstmPolicy" and hyperparams["env_wrapper"] is None, env_id
        assert (hyperparams["batch_size"], hyperparams["sequence_length"]) == (128, 40), env_id
    for task in ("CmuHumanoidRunGaps", "CmuHumanoidRunWalls", "RodentRunGaps"):
        assert crr[f"dm_control/{task}-v0"]["filter"] == "exp"


def test_train_and_enjoy_a_recurrent_policy_with_its_state(workdir: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """rl-zoo's train and enjoy with MlpLstmPolicy: sequences from the YAML, and enjoy carries the LSTM state."""
    recurrent = "dict(net_arch=[16], lstm_hidden_size=8, n_components=2, n_atoms=21, v_min=0.0, v_max=20.0)"
    overrides = dict(policy="MlpLstmPolicy", n_timesteps=20, batch_size=8, sequence_length=5, burn_in=2)
    conf = write_yaml(
        workdir / "crr_lstm.yml", {ENV_ID: entry(str(workdir / "point.npz"), policy_kwargs=recurrent, **overrides)}
    )
    logs = workdir / "logs_lstm"
    run("train", "--algo", "crr", "--env", ENV_ID, "-conf", conf, "-f", str(logs), "--eval-freq", "10",
        "--eval-episodes", "2", "--seed", "0")  # fmt: skip
    model = CRR.load(run_dir(logs) / f"{ENV_ID}.zip")
    assert isinstance(model.policy, RecurrentCRRPolicy) and (model.sequence_length, model.burn_in) == (5, 2)
    calls = []
    predict = RecurrentCRRPolicy.predict

    def recording(self, observation, state=None, episode_start=None, deterministic=False, mode=None):  # type: ignore[no-untyped-def]
        calls.append((state is None, bool(np.all(episode_start))))
        return predict(self, observation, state, episode_start, deterministic, mode)

    monkeypatch.setattr(RecurrentCRRPolicy, "predict", recording)
    run("enjoy", "--algo", "crr", "--env", ENV_ID, "-f", str(logs), "--no-render", "-n", str(2 * EPISODE))
    assert calls[0] == (True, True) and not any(none for none, _ in calls[1:])  # the state is passed back every step
    assert [step for step, (_, start) in enumerate(calls) if start][:2] == [0, EPISODE]  # and reset at episode starts


RABM = dict(n_action_samples=4, policy="MlpLstmPolicy", sequence_length=4, burn_in=1)


@pytest.mark.parametrize(
    "algo, keywords",
    [("d4pg", dict(n_step=2)), ("abm", dict(n_action_samples=4)), ("abm", RABM), ("bcq", dict(n_action_samples=2))],
)
def test_the_baselines_train_through_the_zoo(workdir: pathlib.Path, algo: str, keywords: dict[str, Any]) -> None:
    entry = {
        "policy": "MlpPolicy",
        "n_timesteps": 20,
        "batch_size": 16,
        "dataset": str(workdir / "point.npz"),
        "policy_kwargs": "dict(net_arch=[16])",
        **keywords,
    }
    name = f"{algo}_{entry['policy']}"  # a run folder of its own per parametrisation
    conf = write_yaml(workdir / f"{name}.yml", {ENV_ID: entry})
    logs = workdir / f"logs_{name}"
    where = ["--env", ENV_ID, "-f", str(logs)]
    run("train", "--algo", algo, "-conf", conf, *where, "--eval-freq", "10", "--eval-episodes", "1", "--seed", "0")
    model = zoo_hyperparams.ALGORITHMS[algo].load(run_dir(logs, algo) / f"{ENV_ID}.zip")
    assert type(model).__name__ == algo.upper() and model.num_timesteps == 20 and model.replay_buffer is None
    assert getattr(model, "sequence_length", None) == keywords.get("sequence_length")  # RABM: windows from the YAML
    np.testing.assert_array_equal(np.load(run_dir(logs, algo) / "evaluations.npz")["timesteps"], [10, 20])
    with pytest.raises(ValueError, match=r"unknown key `filter`.*BCQ's keywords" if algo == "bcq" else "unknown key"):
        bad = write_yaml(workdir / f"{algo}_bad.yml", {ENV_ID: {**entry, "filter": "binary"}})
        run("train", "--algo", algo, "-conf", bad, *where)


def test_the_baselines_shipped_yaml_entries_are_valid() -> None:
    """zoo_hyperparams/{d4pg,abm,bcq}.yml: crr.yml's table-5 tasks (table 7's too for RABM), keys their algorithms know."""
    crr = yaml.safe_load((ROOT / "zoo_hyperparams" / "crr.yml").read_text())
    suite = "dm_control/"  # table 5: the control suite (lower-case domains; the locomotion ids are CamelCase)
    table_5 = {env_id for env_id in crr if env_id == "default" or env_id.startswith(suite) and env_id[len(suite)].islower()}
    for algo in ("d4pg", "abm", "bcq"):
        entries = yaml.safe_load((ROOT / "zoo_hyperparams" / f"{algo}.yml").read_text())
        assert table_5 <= entries.keys() <= crr.keys()
        for env_id, hyperparams in entries.items():
            zoo_hyperparams.check_keys(hyperparams, algo, env_id, f"{algo}.yml")
            assert hyperparams.get("dataset") == crr[env_id].get("dataset")
    # table 7: RABM on crr.yml's recurrent tasks, with the same windows and Dict observations
    abm = yaml.safe_load((ROOT / "zoo_hyperparams" / "abm.yml").read_text())
    recurrent = {env_id for env_id, entry in crr.items() if entry["policy"].endswith("LstmPolicy")}
    assert {env_id for env_id, entry in abm.items() if entry["policy"].endswith("LstmPolicy")} == recurrent
    for env_id in recurrent:
        same = ("policy", "batch_size", "sequence_length", "env_wrapper")
        assert {key: abm[env_id][key] for key in same} == {key: crr[env_id][key] for key in same}, env_id
    d4pg = yaml.safe_load((ROOT / "zoo_hyperparams" / "d4pg.yml").read_text())
    assert eval(d4pg["default"]["policy_kwargs"]) == dict(n_atoms=51, v_min=-150.0, v_max=150.0)
    assert d4pg["dm_control/manipulator-insert_ball-v0"]["batch_size"] == 1024 and d4pg["default"]["batch_size"] == 256
