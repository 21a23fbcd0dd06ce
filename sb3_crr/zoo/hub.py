"""
``python -m sb3_crr.zoo push_to_hub | load_from_hub``: rl-zoo's Hugging Face hub commands for the zoo's offline
algorithms (``--algo crr | bc | d4pg | abm | bcq``), with a model card that names the env and the dataset the model
learnt from (its card: source, size, returns).

``push_to_hub`` follows rl-zoo's: the same flags (but video: record one with ``record_video``) and the same repo
folder (``{algo}-{env}.zip`` and its unzipped copy, ``config.yml``, ``args.yml``, ``env_kwargs.yml``,
``train_eval_metrics.zip``, ``README.md``), plus ``dataset_card.json`` and ``results.json``. ``--no-upload``
writes that folder under ``--local-repo-path`` and stops before the network. ``load_from_hub`` is rl-zoo's own,
run with the offline algorithms registered.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import runpy
import shutil
import sys
import zipfile
from collections.abc import Sequence
from copy import deepcopy
from pprint import pformat
from typing import Any

import torch as th
import yaml
from huggingface_hub.repocard import metadata_eval_result, metadata_save
from huggingface_sb3 import EnvironmentName, ModelName, ModelRepoId
from rl_zoo3.utils import create_test_env, get_model_path, get_saved_hyperparams

from sb3_crr.acting import ACTING_MODES
from sb3_crr.evaluation import evaluate
from sb3_crr.offline import OfflineAlgorithm
from sb3_crr.zoo.experiment import OFFLINE_ALGOS
from sb3_crr.zoo.hyperparams import ALGORITHMS
from sb3_crr.zoo.registration import register

# how a model card names each algorithm of --algo
ALGORITHM_NAMES = {"crr": "CRR", "bc": "BC (CRR with the constant filter)", "d4pg": "D4PG", "abm": "ABM", "bcq": "BCQ"}
CITATION = "Critic Regularized Regression (Wang, Novikov, Żołna et al., NeurIPS 2020, arXiv 2006.15134)"


def build_push_parser() -> argparse.ArgumentParser:
    """rl-zoo's ``push_to_hub`` flags for the offline algorithms (no video), and ``--no-upload``, ``--local-repo-path``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_crr.zoo push_to_hub", description=__doc__.strip().split("\n\n")[0])
    parser.add_argument("--env", help="environment ID", type=EnvironmentName, required=True)
    parser.add_argument("-f", "--folder", help="log folder", type=str, required=True)
    parser.add_argument("--algo", help="offline algorithm", type=str, required=True, choices=list(OFFLINE_ALGOS))
    parser.add_argument("--exp-id", help="experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    parser.add_argument("--load-best", action="store_true", help="push best_model.zip instead of the last model")
    parser.add_argument("--load-checkpoint", type=int, help="push the checkpoint of this many gradient steps")
    parser.add_argument("--load-last-checkpoint", action="store_true", help="push the last checkpoint")
    parser.add_argument("-orga", "--organization", help="Hugging Face hub organization", type=str, required=True)
    parser.add_argument("-name", "--repo-name", help="hub repository name, by default '{algo}-{env}'", type=str)
    parser.add_argument("-m", "--commit-message", help="commit message", default="Initial commit", type=str)
    parser.add_argument("--n-eval-episodes", help="episodes of the evaluation in the env (0: none)", default=10, type=int)
    parser.add_argument("--mode", help="acting mode of the evaluation (default: the model's own)", choices=list(ACTING_MODES))
    parser.add_argument("--seed", help="seed of the evaluation env", type=int, default=0)
    parser.add_argument("--device", help="PyTorch device (cpu, cuda, auto)", default="auto", type=str)
    parser.add_argument("--num-threads", help="PyTorch threads (-1: torch's default)", default=-1, type=int)
    parser.add_argument("--local-repo-path", help="where the repo folder is written", default="hub", type=str)
    parser.add_argument("--no-upload", action="store_true", help="write the repo folder only; never contact the hub")
    return parser


def push_main(argv: Sequence[str] | None = None) -> pathlib.Path:
    """
    Write a trained offline model's hub repo folder (and upload it unless ``--no-upload``).

    :param argv: the flags of :func:`build_push_parser` (default: ``sys.argv[1:]``)
    :return: the repo folder
    """
    register()
    args = build_push_parser().parse_args(argv)
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    env_name: EnvironmentName = args.env
    _, model_path, log_path = get_model_path(
        args.exp_id, args.folder, args.algo, env_name, args.load_best, args.load_checkpoint, args.load_last_checkpoint
    )
    hyperparams, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs = _saved_env_kwargs(pathlib.Path(log_path) / env_name / "args.yml")
    model = ALGORITHMS[args.algo].load(model_path, device=args.device)
    if model.env_id is not None and model.env_id != env_name.gym_id:
        raise ValueError(f"--env: the model was trained on {model.env_id!r}, not {env_name.gym_id!r}; push it under its env.")
    results = _evaluate(args, model, stats_path, hyperparams, env_kwargs) if args.n_eval_episodes > 0 else None
    model_name = ModelName(args.algo, env_name)
    repo_id = ModelRepoId(args.organization, args.repo_name or model_name)
    folder = pathlib.Path(args.local_repo_path) / repo_id.split("/")[1]
    api = None if args.no_upload else _start_repo(repo_id, folder)
    write_repo_folder(folder, model, model_name, pathlib.Path(log_path), env_name, env_kwargs, results)
    readme = model_card(args.algo, env_name.gym_id, args.organization, model, hyperparams, results)
    (folder / "README.md").write_text(readme, encoding="utf-8")
    metadata_save(folder / "README.md", card_metadata(args.algo, env_name.gym_id, results))
    if api is None:
        print(f"Wrote the repo folder {folder} (not uploaded: --no-upload)")
        return folder
    api.upload_folder(repo_id=repo_id, folder_path=folder, commit_message=args.commit_message)
    print(f"Pushed {folder} to https://huggingface.co/{repo_id}")
    return folder


def _evaluate(
    args: argparse.Namespace,
    model: OfflineAlgorithm,
    stats_path: str | None,
    hyperparams: dict[str, Any],
    env_kwargs: dict[str, Any],
) -> dict[str, Any]:
    """Evaluate in the env made as rl-zoo's ``enjoy`` makes it (the run's wrappers); :return: ``results.json``."""
    env_id = args.env.gym_id
    eval_env = create_test_env(
        env_id, n_envs=1, stats_path=stats_path, seed=args.seed, log_dir=None, should_render=False,
        hyperparams=deepcopy(hyperparams), env_kwargs=env_kwargs,
    )  # fmt: skip
    mode: str = args.mode or model.policy.acting_mode  # type: ignore[assignment]
    result = evaluate(model, eval_env, n_episodes=args.n_eval_episodes, mode=mode)
    eval_env.close()
    return {"env_id": env_id, "mean_reward": result.mean, "std_reward": result.std,
            "n_eval_episodes": args.n_eval_episodes, "mode": mode, "seed": args.seed}  # fmt: skip


def _start_repo(repo_id: str, folder: pathlib.Path) -> Any:
    """Create the hub repo (or reuse it) and download what it holds into ``folder``, as rl-zoo does."""
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(repo_id=repo_id, private=False, exist_ok=True)
    api.snapshot_download(repo_id=repo_id, local_dir=folder)
    return api


def _saved_env_kwargs(args_path: pathlib.Path) -> dict[str, Any]:
    if not args_path.is_file():
        return {}
    saved = yaml.load(args_path.read_text(), Loader=yaml.UnsafeLoader)
    return dict(saved.get("env_kwargs") or {})


def write_repo_folder(
    folder: pathlib.Path,
    model: OfflineAlgorithm,
    model_name: str,
    log_path: pathlib.Path,
    env_name: str,
    env_kwargs: dict[str, Any],
    results: dict[str, Any] | None,
) -> None:
    """
    Write the files of the hub repo, rl-zoo's layout, into ``folder``: the model zip (which records the env id and
    the dataset card) and its unzipped copy, the run's ``config.yml`` and ``args.yml``, ``env_kwargs.yml``, the
    training metrics, ``dataset_card.json`` and ``results.json`` (when evaluated; else an older one is removed).

    :param folder: the repo folder (created)
    :param model: the model
    :param model_name: ``{algo}-{env}`` (the zip is ``{model_name}.zip``)
    :param log_path: the run's log folder (``logs/{algo}/{env}_{id}``)
    :param env_name: the env name of the log folder
    :param env_kwargs: the env's keyword arguments
    :param results: the evaluation (``mean_reward``, ``std_reward``, ...), or None
    """
    folder.mkdir(parents=True, exist_ok=True)
    model.save(folder / f"{model_name}.zip")
    with zipfile.ZipFile(folder / f"{model_name}.zip") as archive:
        archive.extractall(folder / model_name)
    for name in ("config.yml", "args.yml"):
        shutil.copy(log_path / env_name / name, folder / name)
    (folder / "env_kwargs.yml").write_text(yaml.dump(env_kwargs))
    with zipfile.ZipFile(folder / "train_eval_metrics.zip", "w") as archive:
        if (log_path / "evaluations.npz").is_file():
            archive.write(log_path / "evaluations.npz", arcname="evaluations.npz")
        for monitor_file in glob.glob(str(log_path / "*.csv")):
            archive.write(monitor_file, arcname=os.path.basename(monitor_file))
    (folder / "dataset_card.json").write_text(json.dumps(model.dataset_card, indent=2))
    if results is not None:
        (folder / "results.json").write_text(json.dumps(results, indent=2))
    else:  # an earlier push's evaluation (or the hub's copy of it) would describe another model
        (folder / "results.json").unlink(missing_ok=True)


def card_metadata(algo: str, env_id: str, results: dict[str, Any] | None) -> dict[str, Any]:
    """:return: the README's metadata: tags, and the evaluation result when there is one (the hub's model index)."""
    metadata: dict[str, Any] = {
        "library_name": "stable-baselines3",
        "tags": [env_id, "offline-reinforcement-learning", "deep-reinforcement-learning", "reinforcement-learning",
                 "stable-baselines3", "sb3-crr"],
    }  # fmt: skip
    if results is not None:
        metadata.update(
            metadata_eval_result(
                model_pretty_name=algo.upper(),
                task_pretty_name="reinforcement-learning",
                task_id="reinforcement-learning",
                metrics_pretty_name="mean_reward",
                metrics_id="mean_reward",
                metrics_value=f"{results['mean_reward']:.2f} +/- {results['std_reward']:.2f}",
                dataset_pretty_name=env_id,
                dataset_id=env_id,
            )
        )
    return metadata


def _dataset_section(card: dict[str, Any] | None) -> str:
    if card is None:
        return "The model does not record its dataset (saved before sb3-crr recorded dataset cards).\n"
    returns = card["episode_returns"]
    summary = (
        f"- **source**: `{card.get('source')}`\n"
        f"- **size**: {card['n_transitions']} transitions in {card['n_episodes']} episodes\n"
        f"- **episode returns** (undiscounted): min {returns['min']:.2f}, mean {returns['mean']:.2f}, "
        f"max {returns['max']:.2f} (std {returns['std']:.2f})\n\n"
    )
    if not card.get("metadata"):
        return summary + "The dataset carries no description of how it was made (its `metadata` is empty).\n"
    description = json.dumps(card["metadata"], indent=2, default=str)
    return summary + f"How it was made, as its card says (`dataset_card.json`):\n```json\n{description}\n```\n"


def model_card(
    algo: str,
    env_id: str,
    organization: str,
    model: OfflineAlgorithm,
    hyperparams: dict[str, Any],
    results: dict[str, Any] | None,
) -> str:
    """
    The README of the hub repo: what was trained, on which dataset (source, size, returns) and for which env, how
    it scored, and the commands that download, run, evaluate and retrain it.

    :param algo: ``"crr"``, ``"bc"`` or another offline algorithm of the zoo (``"d4pg"``, ``"abm"``, ``"bcq"``)
    :param env_id: the env id
    :param organization: the hub organisation (for the download command)
    :param model: the model (its ``dataset_card`` and ``num_timesteps``)
    :param hyperparams: the run's hyperparameters
    :param results: the evaluation in the env, or None
    """
    name = ALGORITHM_NAMES.get(algo, algo.upper())
    if results is None:
        evaluation = "Not evaluated in the env when it was pushed.\n"
    else:
        evaluation = (
            f"Mean return {results['mean_reward']:.2f} ± {results['std_reward']:.2f} (std) over "
            f"{results['n_eval_episodes']} episodes, acting mode `{results['mode']}`, seed {results['seed']}.\n"
        )
    source = (model.dataset_card or {}).get("source") or "DATASET"
    return f"""
# **{name}** agent for **{env_id}**, trained offline

A model of {CITATION} trained with sb3-crr, its implementation for
[Stable-Baselines3](https://github.com/DLR-RM/stable-baselines3) and the
[RL Zoo](https://github.com/DLR-RM/rl-baselines3-zoo): {model.num_timesteps} gradient steps on a fixed dataset;
the env **{env_id}** was never stepped while learning, only to evaluate.

## Dataset
{_dataset_section(model.dataset_card)}
## Evaluation in {env_id}
{evaluation}
## Usage
```bash
pip install -e ".[zoo]"  # in a checkout of sb3-crr
python -m sb3_crr.zoo load_from_hub --algo {algo} --env {env_id} -orga {organization} -f logs/
python -m sb3_crr.zoo enjoy --algo {algo} --env {env_id} -f logs/
# judged from a dataset alone (Fitted Q Evaluation and the dataset metrics), without the env:
python -m sb3_crr evaluate logs/{algo}/{EnvironmentName(env_id)}_1/{EnvironmentName(env_id)}.zip --ope {source}
```

## Training
```bash
python -m sb3_crr.zoo train --algo {algo} --env {env_id} --dataset {source} -f logs/
python -m sb3_crr.zoo push_to_hub --algo {algo} --env {env_id} -f logs/ -orga {organization}
```

## Hyperparameters
```python
{pformat(hyperparams)}
```
"""


def load_main(argv: Sequence[str] | None = None) -> None:
    """
    rl-zoo's ``load_from_hub`` with the offline algorithms registered: download ``{orga}/{algo}-{env}`` into the zoo's
    log folder.

    :param argv: rl-zoo's ``load_from_hub`` flags (default: ``sys.argv[1:]``)
    """
    register()
    saved = sys.argv
    sys.argv = ["sb3_crr.zoo load_from_hub", *(sys.argv[1:] if argv is None else argv)]
    try:
        runpy.run_module("rl_zoo3.load_from_hub", run_name="__main__", alter_sys=True)
    finally:
        sys.argv = saved
