"""
``python -m sb3_crr train | evaluate | collect | datasets info``.

A user's mistake (a missing file, a dataset that does not fit, an unknown env, a bad option) ends the command with
one line on stderr and exit status 2; ``--debug`` anywhere on the command line shows the traceback instead.
A run that diverges ends with one line and status 1.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import numpy as np
import torch as th

from sb3_crr.acting import ACTING_MODES
from sb3_crr.precision import PRECISIONS
from sb3_crr.presets import MAIN_EVAL_EPISODES, MAIN_STEPS, preset

CARTPOLE = "dm_control/cartpole-swingup-v0"

# The flags' defaults: the main command's recipe, the preset "main" of ``sb3_crr.presets``, and its budget.
_MAIN = preset("main")
TRAIN_DEFAULTS = dict(
    steps=MAIN_STEPS,
    batch_size=_MAIN["batch_size"],
    learning_rate=_MAIN["learning_rate"],
    filter=_MAIN["filter"],
    advantage=_MAIN["advantage"],
    eval_episodes=MAIN_EVAL_EPISODES,
)


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (and exit status 2), pointing at ``--help``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _build_model(args: argparse.Namespace) -> Any:
    """A new CRR from the options, or the checkpoint of ``--resume`` with its dataset."""
    from sb3_crr import CRR
    from sb3_crr.datasets import load_dataset

    if args.resume:
        model = CRR.load(args.resume, device=args.device)
        saved = {flag: setting(model) for flag, setting in _SAVED_SETTINGS.items()}
        given = [flag for flag, default in args.model_options.items() if getattr(args, _dest(flag)) != default]
        changed = [flag for flag in given if getattr(args, _dest(flag)) != saved[flag]]  # the same value: harmless
        if changed:
            settings = ", ".join(f"{flag} {saved[flag]}" for flag in changed)
            raise ValueError(
                f"--resume {args.resume} goes on with the checkpoint's own settings ({settings}), and "
                f"{', '.join(changed)} would change them: drop {'it' if len(changed) == 1 else 'them'}, or train a new "
                "model without --resume."
            )
        source = args.dataset or model.dataset_source or model.env_id
        if source is None:
            raise ValueError(f"--resume {args.resume}: the checkpoint does not name its dataset; pass --dataset PATH.")
        model.set_dataset(load_dataset(source, mmap=args.mmap))
        model.dataset_source = source
        return model
    from gymnasium import spaces

    env = args.env if args.env is not None or args.dataset is not None else CARTPOLE
    dataset = load_dataset(args.dataset, mmap=args.mmap) if args.dataset is not None else None
    dict_obs = dataset is not None and isinstance(dataset.observation_space, spaces.Dict)
    model = CRR(
        args.policy or ("MultiInputPolicy" if dict_obs else "MlpPolicy"),
        env,  # None: the env the dataset names
        dataset=dataset,
        filter=args.filter,
        advantage=args.advantage,
        batch_size=args.batch_size,
        learning_rate=args.learning_rate,
        on_nonfinite=args.on_nonfinite,
        normalize_observations=False if args.raw_observations else None,  # None: CRR's default
        n_step=args.n_step,  # None: CRR's default
        **({} if args.acting_mode is None else dict(acting_mode=args.acting_mode)),
        seed=args.seed,
        device=args.device,
        precision=args.precision,
        verbose=1,
        policy_kwargs=dict(
            _MAIN["policy_kwargs"],
            v_min=args.v_min,
            v_max=args.v_max,
            **(dict(critic_layer_norm=False) if args.plain_critic else {}),  # absent: CRR's default
        ),
    )
    model.dataset_source = args.dataset  # so that `train --resume` finds it again
    return model


def _policy_alias(model: Any) -> str | None:
    """:return: the ``--policy`` name of a model's policy (a Discrete model's policy is the alias's Discrete twin)"""
    from sb3_crr.crr import _DISCRETE_POLICIES

    for alias, policy in type(model).policy_aliases.items():
        if model.policy_class in (policy, _DISCRETE_POLICIES.get(policy)):
            return alias
    return None


#: The flags that build a new model, each with the value that gives a saved model's own setting: ``--resume`` takes
#: a flag only where it equals the checkpoint's (anything else would be lost).
_SAVED_SETTINGS: dict[str, Callable[[Any], Any]] = {
    "--policy": _policy_alias,
    "--filter": lambda model: model.filter,
    "--advantage": lambda model: model.advantage,
    "--batch-size": lambda model: model.batch_size,
    "--learning-rate": lambda model: model.learning_rate,
    "--v-min": lambda model: model.policy_kwargs.get("v_min"),
    "--v-max": lambda model: model.policy_kwargs.get("v_max"),
    "--acting-mode": lambda model: model.acting_mode,
    "--on-nonfinite": lambda model: model.on_nonfinite,
    "--raw-observations": lambda model: not model.normalize_observations,
    "--n-step": lambda model: model.n_step,
    "--plain-critic": lambda model: model.policy_kwargs.get("critic_layer_norm") is False,
    "--seed": lambda model: model.seed,
    "--precision": lambda model: model.precision,
}


def _train(args: argparse.Namespace) -> int:
    from gymnasium import spaces
    from stable_baselines3.common.callbacks import CheckpointCallback

    from sb3_crr.envs import env_for_dataset
    from sb3_crr.evaluation import evaluate
    from sb3_crr.offline import model_file_name

    if args.threads:
        th.set_num_threads(args.threads)
    start = time.time()
    model = _build_model(args)
    remaining = args.steps - model.num_timesteps
    if remaining <= 0:
        raise ValueError(f"--steps {args.steps}: the checkpoint is already at step {model.num_timesteps}; pass more --steps.")
    dataset = model.dataset
    print(f"dataset: {dataset}" + (f" (resuming at step {model.num_timesteps})" if args.resume else ""))
    callback = None
    if args.checkpoint_every:
        callback = CheckpointCallback(args.checkpoint_every, args.checkpoint_dir, name_prefix="crr", verbose=1)
    model.learn(
        remaining,
        callback=callback,
        log_interval=max(args.steps // 5, 1),
        reset_num_timesteps=not args.resume,
        progress_bar=args.progress_bar,
    )
    trained = time.time() - start
    if args.save:
        model.save(args.save)
        print(f"saved to {model_file_name(args.save)}")
    returns = dataset.episode_returns
    print(f"\nCRR ({model.filter}, {model.advantage}) after {model.num_timesteps} gradient steps ({trained:.0f} s):")
    env_id = args.env or (None if args.dataset else model.env_id)  # None: the dataset's own evaluation env
    dict_obs = isinstance(model.observation_space, spaces.Dict)
    result = None
    if args.eval_episodes > 0 and (env_id is not None or env_for_dataset(dataset, eval_env=True) is not None):
        eval_env = _eval_env(env_id, dataset, args.seed + 1000, flatten=not dict_obs)
        result = evaluate(model, eval_env, n_episodes=args.eval_episodes, seed=args.seed + 1000)
        print(f"  evaluation return  {result.mean:8.1f} ± {result.std:.1f}  over {args.eval_episodes} episodes")
    elif args.eval_episodes > 0:
        print("  evaluation         skipped: the dataset names no env; pass --env ID to evaluate")
    print(
        f"  dataset return     {returns.mean():8.1f}  (mean of {len(returns)} episodes; min {returns.min():.1f}, "
        f"max {returns.max():.1f})"
    )
    successes = dataset.episode_successes
    if result is not None and result.success_rate is not None:
        behaviour = f"  (dataset: {successes.mean():.2f})" if successes is not None else ""
        print(f"  success rate       {result.success_rate:8.2f}{behaviour}")
    if result is not None and result.normalized_score is not None:
        print(f"  normalised score   {result.normalized_score:8.1f}  (D4RL: 0 random, 100 expert)")
    return 0


def _eval_env(env_id: str | None, dataset: Any, seed: int, flatten: bool, n_envs: int = 1, subprocess: bool = False) -> Any:
    """The evaluation VecEnv: ``env_id``'s, else the env the dataset names for evaluation (Minari's eval env spec)."""
    from sb3_crr.envs import env_for_dataset
    from sb3_crr.evaluation import make_eval_env

    make: Any = env_id
    if env_id is None:
        if dataset is None or env_for_dataset(dataset, eval_env=True) is None:
            raise ValueError("--env: the dataset names no env to evaluate in; pass --env ID.")
        make = functools.partial(env_for_dataset, dataset, eval_env=True)
    return make_eval_env(make, n_envs=n_envs, subprocess=subprocess, seed=seed, flatten=flatten)


def _evaluate(args: argparse.Namespace) -> int:
    from gymnasium import spaces

    from sb3_crr.datasets import load_dataset
    from sb3_crr.evaluation import evaluate, reference_scores
    from sb3_crr.offline import load_model

    if args.threads:
        th.set_num_threads(args.threads)
    model = load_model(args.model, device=args.device)  # CRR, or the baseline the file names
    if args.ope is not None:
        _judge_on_dataset(model, args)
        if args.env is None and args.dataset is None:
            return 0  # judged from the dataset alone: no env needed
    dataset = load_dataset(args.dataset) if args.dataset is not None else None
    env_id = args.env if args.env is not None or dataset is not None else (getattr(model, "env_id", None) or CARTPOLE)
    flatten = not isinstance(model.observation_space, spaces.Dict)
    env = _eval_env(env_id, dataset, args.seed, flatten, n_envs=args.n_envs, subprocess=args.subprocess)
    result = evaluate(
        model, env, n_episodes=args.episodes, mode=args.mode, ref_scores=reference_scores(dataset), seed=args.seed
    )
    print(f"{env_id or args.dataset}: {result.summary()} ({type(model).__name__}, {args.mode or model.policy.acting_mode})")
    print(f"episode returns: {np.round(result.returns, 1).tolist()}")
    if result.successes is not None:
        print(f"episode successes: {result.successes.astype(int).tolist()}")
    return 0


def _judge_on_dataset(model: Any, args: argparse.Namespace) -> None:
    """Print the dataset metrics and the FQE estimate of ``model`` on the dataset ``args.ope``."""
    from gymnasium import spaces

    from sb3_crr.datasets import load_dataset
    from sb3_crr.ope import FQE, dataset_metrics

    dataset = load_dataset(args.ope)
    gamma = model.gamma
    print(f"dataset: {dataset}")
    mode = args.mode or model.policy.acting_mode
    if not getattr(model, "critic_is_trained", True):  # a BC model that trained without its critic
        print("dataset metrics    skipped: they read the critic, which this BC model's last gradient steps skipped")
    else:
        print(f"dataset metrics (the model's critic, acting {mode!r}; gamma={gamma}, the dataset's reward units):")
        for name, value in dataset_metrics(model, dataset, mode=args.mode).items():
            print(f"  {name:<20} {value:.4g}")
    if not isinstance(dataset.action_space, spaces.Box):
        print(f"FQE                skipped: it fits a critic of Box actions, the dataset has {dataset.action_space}")
        return
    start = time.time()
    fqe = FQE(model, dataset, seed=args.seed, device=args.device, mode=args.mode).fit(args.fqe_steps)
    values = fqe.initial_state_values()
    print(
        f"FQE ({args.fqe_steps} gradient steps, {time.time() - start:.0f} s): initial-state value {values.mean():.2f} "
        f"± {values.std() / np.sqrt(len(values)):.2f} (standard error over {len(values)} episodes' first observations; "
        f"discounted with gamma={gamma}, not an undiscounted return). {fqe.n_iterations} FQE iterations hold the "
        f"rewards of about {fqe.n_iterations} steps ahead (1 / (1 - gamma) = {1 / (1 - gamma):.0f}); raise --fqe-steps "
        "until the estimate stops changing."
    )


def _export(args: argparse.Namespace) -> int:
    import pathlib

    from sb3_crr.export import describe_inputs, export_policy
    from sb3_crr.offline import load_model

    model = load_model(args.model, device="cpu")  # CRR, or the baseline the file names
    out = args.out or pathlib.Path(args.model).with_suffix("")
    path = export_policy(model, out, format=args.format, mode=args.mode)
    print(
        f"wrote {path} ({args.format}, {type(model).__name__}, acting mode {args.mode or model.policy.acting_mode}; inputs: "
        f"{describe_inputs(model.observation_space)})"
    )
    return 0


def count_type(least: int) -> Callable[[str], int]:
    """
    :param least: the smallest value the option takes
    :return: an argparse ``type``: a whole number of at least ``least`` (a usage error names the option's minimum)
    """

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < least:
            raise argparse.ArgumentTypeError(f"must be >= {least}, got {value}")
        return value

    return parse


def _add_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads",
        type=count_type(0),
        default=1,
        help="torch threads (0: torch's default). One is as fast as two for these small networks and does not "
        "collapse when other processes share the cores",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m sb3_crr",
        description="Critic Regularized Regression for SB3 (add --debug anywhere for tracebacks)",
    )
    commands = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    _add_train(commands)
    _add_evaluate(commands)
    _add_export(commands)
    commands.add_parser("collect", help="make a dataset like RL Unplugged (see `collect --help`)", add_help=False)
    commands.add_parser("datasets", help="dataset tools: `datasets info PATH` (see `datasets --help`)", add_help=False)
    return parser


def _add_train(commands: Any) -> None:
    """The ``train`` command: its flags' defaults are the preset ``main`` and its budget."""
    from sb3_crr.crr import CRR

    train = commands.add_parser("train", help="train CRR offline on a dataset and evaluate it")
    train.add_argument(
        "--env", default=None, help=f"env id for evaluation (default: the dataset's own env; {CARTPOLE} without --dataset)"
    )
    train.add_argument("--dataset", default=None, help="dataset path or Minari id (default: the embedded dataset)")
    train.add_argument("--mmap", action="store_true", help="memory-map the dataset file (larger than memory)")
    train.add_argument(
        "--steps", type=count_type(1), default=TRAIN_DEFAULTS["steps"], help="gradient steps in all (resumed ones too)"
    )
    train.add_argument("--resume", default=None, metavar="CHECKPOINT", help="go on from a saved model or checkpoint")
    train.add_argument(
        "--checkpoint-every", type=count_type(0), default=0, metavar="N", help="save a checkpoint every N steps"
    )
    train.add_argument("--checkpoint-dir", default="checkpoints", help="where --checkpoint-every writes")
    train.add_argument(
        "--policy",
        default=None,
        choices=sorted(CRR.policy_aliases),
        help="the policy (default: MultiInputPolicy for Dict observations, else MlpPolicy; *LstmPolicy: recurrent)",
    )
    train.add_argument("--filter", default=TRAIN_DEFAULTS["filter"], choices=["exp", "binary", "bc"])
    train.add_argument("--advantage", default=TRAIN_DEFAULTS["advantage"], choices=["mean", "max"])
    train.add_argument("--batch-size", type=count_type(1), default=TRAIN_DEFAULTS["batch_size"])
    train.add_argument("--learning-rate", type=float, default=TRAIN_DEFAULTS["learning_rate"])
    unset = (
        "default: the paper's [0, 100], or where it cannot hold them the values the rewards imply, "
        "[min(0, r_min), max(0, r_max)] / (1 - gamma)"
    )
    train.add_argument("--v-min", type=float, default=None, help=f"lowest atom of the critic's support ({unset})")
    train.add_argument("--v-max", type=float, default=None, help=f"highest atom of the critic's support ({unset})")
    train.add_argument(
        "--acting-mode", default=None, choices=list(ACTING_MODES), help="how the trained policy acts (default: CRR's)"
    )
    train.add_argument("--on-nonfinite", default="raise", choices=["raise", "skip"], help="a non-finite minibatch")
    train.add_argument(
        "--raw-observations",
        action="store_true",
        help="train on raw observations, as the paper (default: vector observations standardised by the dataset's statistics)",
    )
    train.add_argument(
        "--n-step",
        type=int,
        default=None,
        metavar="N",
        help="steps of the critic's TD target (default: CRR's; 1: one-step TD, as the paper)",
    )
    train.add_argument(
        "--plain-critic",
        action="store_true",
        help="a plain MLP critic, without LayerNorm and tanh after its first layer (default for Box actions: with "
        "them; Discrete actions' critic has no such option)",
    )
    train.add_argument("--eval-episodes", type=count_type(0), default=TRAIN_DEFAULTS["eval_episodes"])
    train.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the model (its minibatches and draws); the evaluation after training uses SEED + 1000",
    )
    train.add_argument("--save", default=None, help="save the model to this path")
    train.add_argument("--device", default="auto")
    train.add_argument(
        "--precision", default="fp32", choices=list(PRECISIONS), help="the networks' precision in the train step"
    )
    _add_threads(train)
    train.add_argument("--progress-bar", action="store_true")
    # the flags that build a new model: --resume refuses them where they would change the checkpoint's settings
    train.set_defaults(run=_train, model_options={flag: train.get_default(_dest(flag)) for flag in _SAVED_SETTINGS})


def _dest(flag: str) -> str:
    """:return: the attribute argparse stores ``flag`` under (``--n-step``: ``n_step``)"""
    return flag.lstrip("-").replace("-", "_")


def _add_evaluate(commands: Any) -> None:
    """The ``evaluate`` command: in an env, or on a dataset without one (``--ope``)."""
    evaluate = commands.add_parser(
        "evaluate", help="evaluate a saved model (CRR, D4PG, BCQ or ABM) in its env, or on a dataset (--ope)"
    )
    evaluate.add_argument("model", help="path of a saved model (.zip)")
    evaluate.add_argument(
        "--env",
        default=None,
        help=f"env id to evaluate in (default: the --dataset's evaluation env, else the env id saved in the model, else "
        f"{CARTPOLE}); with --ope and neither --env nor --dataset, no env is used",
    )
    evaluate.add_argument(
        "--dataset", default=None, help="the model's dataset: its evaluation env and D4RL reference scores (normalised score)"
    )
    evaluate.add_argument(
        "--ope",
        default=None,
        metavar="DATASET",
        help="judge the model on this dataset (a path or id that load_dataset reads) without an env: the dataset "
        "metrics and Fitted Q Evaluation",
    )
    evaluate.add_argument("--fqe-steps", type=count_type(1), default=10_000, help="gradient steps of FQE (with --ope)")
    evaluate.add_argument("--episodes", type=count_type(1), default=10)
    evaluate.add_argument("--mode", default=None, choices=list(ACTING_MODES), help="acting mode (default: the model's own)")
    evaluate.add_argument("--n-envs", type=count_type(1), default=1)
    evaluate.add_argument("--subprocess", action="store_true", help="one process per env")
    evaluate.add_argument(
        "--seed", type=int, default=0, help="seed of the evaluation envs and of the policy's random draws while acting"
    )
    evaluate.add_argument("--device", default="auto")
    _add_threads(evaluate)
    evaluate.set_defaults(run=_evaluate)


def _add_export(commands: Any) -> None:
    """The ``export`` command."""
    export = commands.add_parser(
        "export", help="export a saved policy (CRR, D4PG or ABM) to ONNX / TorchScript / torch.export"
    )
    export.add_argument("model", help="path of a saved model (.zip)")
    export.add_argument("--format", default="onnx", choices=["onnx", "torchscript", "torch.export"])
    export.add_argument("--out", default=None, help="output file (default: the model's path with the format's suffix)")
    export.add_argument(
        "--mode",
        default=None,
        help="acting mode: deterministic, densest, cwp (exported as its greedy limit, cwp_greedy) or cwp_greedy "
        "(default: the model's)",
    )
    export.set_defaults(run=_export)


def _datasets(argv: list[str]) -> int:
    from sb3_crr.datasets.info import main as info_main

    parser = OneLineParser(prog="python -m sb3_crr datasets", description="Dataset tools.")
    tools = parser.add_subparsers(dest="tool", required=True, metavar="TOOL", parser_class=OneLineParser)
    tools.add_parser("info", add_help=False, help="size, episodes, returns, layout, action ranges, critic support")
    parser.parse_args(argv[:1])  # the tool's name (its options are its own parser's)
    return info_main(argv[1:])


def _dispatch(argv: list[str]) -> int:
    # collect and datasets have their own parsers, in sb3_crr.datasets
    if argv[:1] == ["collect"]:
        from sb3_crr.datasets.collect import main as collect_main

        collect_main(argv[1:])
        return 0
    if argv[:1] == ["datasets"]:
        return _datasets(argv[1:])
    args = build_parser().parse_args(argv)
    return args.run(args)


def main(argv: Sequence[str] | None = None) -> int:
    """
    Run one command.

    :param argv: the arguments (default: the command line)
    :return: the exit status: 0, 1 when training diverged, 2 for a user's mistake
    """
    import gymnasium as gym

    from sb3_crr.divergence import DivergenceError
    from sb3_crr.headless import choose_headless_gl

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [arg for arg in argv if arg != "--debug"]
    choose_headless_gl()
    command = f"python -m sb3_crr {argv[0]}" if argv and not argv[0].startswith("-") else "python -m sb3_crr"
    try:
        return _dispatch(argv)
    except SystemExit as stop:  # argparse's --help and usage errors (already printed, in one line)
        return stop.code if isinstance(stop.code, int) else 2
    except (DivergenceError, ValueError, OSError, KeyError, ImportError, gym.error.Error) as error:
        if debug:
            raise
        # DatasetError is a ValueError; KeyError quotes its message; every one fits on one line
        message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
        print(f"{command}: error: {' '.join(str(message).split())} (--debug shows the traceback)", file=sys.stderr)
        return 1 if isinstance(error, DivergenceError) else 2
