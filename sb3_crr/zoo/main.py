"""The entry point: rl-zoo's scripts, run after :func:`register` with rl-zoo's flags (and ``--dataset`` for train)."""

from __future__ import annotations

import argparse
import importlib
import pathlib
import runpy
import sys
from collections.abc import Callable, Sequence

from sb3_crr.zoo.experiment import OFFLINE_ALGOS, OfflineExperimentManager
from sb3_crr.zoo.registration import register

USAGE = """usage: python -m sb3_crr.zoo COMMAND [rl-zoo flags]
COMMAND: train, enjoy, record_video, plot_train, plot_from_file, all_plots, push_to_hub, load_from_hub

rl-zoo's scripts with --algo crr, bc, d4pg, abm and bcq registered and dm_control/... ids available. train also takes
--dataset PATH (overrides the YAML's dataset: key); -conf defaults to zoo_hyperparams/<algo>.yml (the working
directory's, else this checkout's). push_to_hub writes a model card that names the dataset and the env (--no-upload:
the repo folder only).
  python -m sb3_crr.zoo train --algo crr --env dm_control/cartpole-swingup-v0 -conf zoo_hyperparams/crr.yml
  python -m sb3_crr.zoo enjoy --algo crr --env dm_control/cartpole-swingup-v0 -f logs --no-render
  python -m sb3_crr.zoo record_video --algo crr --env dm_control/cartpole-swingup-v0 -f logs -n 1000
  python -m sb3_crr.zoo push_to_hub --algo crr --env dm_control/cartpole-swingup-v0 -f logs -orga ORG
  python -m sb3_crr.zoo load_from_hub --algo crr --env dm_control/cartpole-swingup-v0 -f logs -orga ORG
"""


def _default_config(algo: str) -> pathlib.Path | None:
    """:return: ``zoo_hyperparams/<algo>.yml`` in the working directory or in this checkout, if there is one."""
    for root in (pathlib.Path.cwd(), pathlib.Path(__file__).resolve().parents[2]):
        path = root / "zoo_hyperparams" / f"{algo}.yml"
        if path.is_file():
            return path
    return None


def _train_argv(argv: list[str]) -> tuple[list[str], str | None]:
    """Take ``--dataset`` out of the train flags, and add ``-conf`` for an offline algorithm when it is not given."""
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--dataset", type=str, default=None)
    pre.add_argument("--algo", type=str, default="ppo")
    pre.add_argument("-conf", "--conf-file", type=str, default=None)
    known, _ = pre.parse_known_args(argv)
    rest = list(argv)
    if known.dataset is not None:
        index = next(i for i, arg in enumerate(rest) if arg == "--dataset" or arg.startswith("--dataset="))
        del rest[index : index + (1 if "=" in rest[index] else 2)]
    if known.algo in OFFLINE_ALGOS and known.conf_file is None:
        config = _default_config(known.algo)
        if config is not None:
            rest += ["-conf", str(config)]
    return rest, known.dataset


def _script(module: str, name: str) -> Callable[[], None]:
    """:return: rl-zoo's script ``module.name``, imported when it runs (the plotting modules are heavy)."""

    def run() -> None:
        getattr(importlib.import_module(module), name)()

    return run


def _record_video() -> None:
    runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run one of rl-zoo's scripts with the offline algorithms registered.

    :param argv: the command line without the program name, e.g. ``["train", "--algo", "crr", ...]``
        (default: ``sys.argv[1:]``)
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return
    command, rest = args[0], args[1:]
    register()
    scripts: dict[str, Callable[[], None]] = {
        "train": _script("rl_zoo3.train", "train"),
        "enjoy": _script("rl_zoo3.enjoy", "enjoy"),
        "record_video": _record_video,
        "plot_train": _script("rl_zoo3.plots", "plot_train"),
        "plot_from_file": _script("rl_zoo3.plots", "plot_from_file"),
        "all_plots": _script("rl_zoo3.plots", "all_plots"),
        "push_to_hub": _script("sb3_crr.zoo.hub", "push_main"),
        "load_from_hub": _script("sb3_crr.zoo.hub", "load_main"),
    }
    if command not in scripts:
        raise SystemExit(f"unknown command {command!r}; use one of {sorted(scripts)}\n\n{USAGE}")
    dataset = None
    if command == "train":
        rest, dataset = _train_argv(rest)
    saved_argv, saved_override = sys.argv, OfflineExperimentManager.dataset_override
    sys.argv = [f"sb3_crr.zoo {command}", *rest]  # rl-zoo's scripts parse sys.argv
    OfflineExperimentManager.dataset_override = dataset
    try:
        scripts[command]()
    finally:
        sys.argv, OfflineExperimentManager.dataset_override = saved_argv, saved_override
