"""
Policy export: a file that maps observations to actions, to run where SB3 is not (ONNX, TorchScript, torch.export).

The exported network holds everything ``predict`` does between the observation and the action: the observation
normaliser, image scaling, the actor (and for CWP the critic), the acting mode and the clipping to the action bounds.
An exported policy has no randomness: the ``"cwp"`` mode becomes its greedy limit, the ``"cwp_greedy"`` mode (see
``sb3_crr.acting.choose_actions`` with ``greedy=True``; ``predict(obs, mode="cwp_greedy")`` acts as the file does),
and the modes that sample (``"stochastic"``, ``"cwp_stochastic"``, ``"cwp_components"``) cannot be exported, nor can
a recurrent policy (it acts with a state).

The file takes the observations as the model's ``observation_space`` holds them: images channel-first (C, H, W),
as SB3 gives them to its policies (``VecTransposeImage``), so an env's channel-last frames are transposed before
the call, e.g. ``np.moveaxis(frames, -1, 1)`` for a batch. ``describe_inputs`` names each input's shape and dtype.
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
import zipfile
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_crr.acting import check_acting_mode, needs_critic
from sb3_crr.policies.recurrent import RecurrentCRRPolicy

FORMATS = ("onnx", "torchscript", "torch.export")
SUFFIXES = {"onnx": ".onnx", "torchscript": ".pt", "torch.export": ".pt2"}
EXPORTABLE_MODES = ("deterministic", "densest", "cwp", "cwp_greedy")
#: the TorchScript and torch.export files' record of their inputs: [[name, shape without the batch, dtype], ...]
INPUTS_FILE = "sb3_crr_inputs.json"


class ExportablePolicy(nn.Module):
    """
    The policy as a plain ``nn.Module``: ``forward(*observations) -> actions``.

    :param policy: a CRR policy (it is copied to the CPU in evaluation mode; the model is left as it is)
    :param mode: the acting mode, one of ``EXPORTABLE_MODES``
    """

    def __init__(self, policy: Any, mode: str) -> None:
        super().__init__()
        check_acting_mode(mode)
        if isinstance(policy, RecurrentCRRPolicy):
            raise ValueError(
                "a recurrent policy cannot be exported: it acts with a state (its LSTM's) carried from step to step; "
                "export a feed-forward policy, or act with predict(obs, state, episode_start)."
            )
        if mode not in EXPORTABLE_MODES:
            raise ValueError(
                f"acting mode {mode!r} samples the policy at random and cannot be exported; export one of "
                f'{list(EXPORTABLE_MODES)} ("cwp" is exported as its greedy limit, "cwp_greedy").'
            )
        policy.check_mode(mode)  # a mode of this policy's (a baseline's policy has fewer than CRR's)
        self.policy = copy.deepcopy(policy).cpu()
        for layer in self.policy.modules():  # in-place ReLUs save training memory; a traced graph run with autograd
            if isinstance(layer, nn.ReLU):  # on (TorchScript's interpreter) can refuse them: export the plain form
                layer.inplace = False
        self.mode = mode
        self.eval()  # the copy's networks and the wrapper: tracers and exporters warn about a module left training
        space = policy.observation_space
        self.keys = list(space.spaces) if isinstance(space, spaces.Dict) else None

    def forward(self, *observations: th.Tensor) -> th.Tensor:
        obs: Any = dict(zip(self.keys, observations)) if self.keys is not None else observations[0]
        return self.policy.act(obs, self.mode, greedy=True)


def example_observation(observation_space: spaces.Space, batch: int = 1) -> tuple[th.Tensor, ...]:
    """:return: one tensor per observation input (one per key of a Dict space), a batch of samples of the space."""
    subspaces = list(observation_space.spaces.values()) if isinstance(observation_space, spaces.Dict) else [observation_space]
    tensors = []
    for space in subspaces:
        sample = np.stack([space.sample() for _ in range(batch)])
        if np.issubdtype(sample.dtype, np.floating):
            sample = np.nan_to_num(sample.astype(np.float32), posinf=1.0, neginf=-1.0)
        tensors.append(th.as_tensor(sample))
    return tuple(tensors)


def input_names(observation_space: spaces.Space) -> list[str]:
    """The exported inputs' names: ``observation``, or the Dict space's keys."""
    if isinstance(observation_space, spaces.Dict):
        return list(observation_space.spaces)
    return ["observation"]


def input_specs(observation_space: spaces.Space) -> list[tuple[str, tuple[int, ...], str]]:
    """:return: each exported input's name, shape of one observation (without the batch) and dtype name"""
    subspaces = list(observation_space.spaces.values()) if isinstance(observation_space, spaces.Dict) else [observation_space]
    specs = []
    for name, space in zip(input_names(observation_space), subspaces):
        dtype = np.float32 if np.issubdtype(space.dtype, np.floating) else space.dtype
        specs.append((name, tuple(space.shape or ()), np.dtype(dtype).name))
    return specs


def _describe(specs: list[tuple[str, tuple[int, ...], str]]) -> str:
    return ", ".join(f"{name} ({', '.join(['B', *(str(size) for size in shape)])}) {dtype}" for name, shape, dtype in specs)


def describe_inputs(observation_space: spaces.Space) -> str:
    """:return: each exported input's name, shape (``B``: the batch) and dtype, e.g. ``observation (B, 3, 64, 64) uint8``"""
    return _describe(input_specs(observation_space))


def export_policy(model: Any, path: str | os.PathLike, format: str = "onnx", mode: str | None = None) -> pathlib.Path:
    """
    Write ``model``'s policy to ``path`` in ``format``; the batch dimension stays dynamic.

    :param model: a trained CRR (or its policy)
    :param path: output file (the format's suffix is added when it has none)
    :param format: one of ``FORMATS``
    :param mode: acting mode (default: the model's own ``acting_mode``)
    :return: the path written
    """
    if format not in FORMATS:
        raise ValueError(f"format must be one of {list(FORMATS)}, got {format!r}")
    policy = getattr(model, "policy", model)
    mode = mode or policy.acting_mode
    if needs_critic(mode) and hasattr(model, "check_critic_trained"):  # a BC model whose critic never trained
        model.check_critic_trained(f"acting mode {mode!r} ranks actions with the critic")
    module = ExportablePolicy(policy, mode)
    path = pathlib.Path(path)
    if not path.suffix:
        path = path.with_suffix(SUFFIXES[format])
    path.parent.mkdir(parents=True, exist_ok=True)
    example = example_observation(policy.observation_space, batch=2)
    inputs = {INPUTS_FILE: json.dumps(input_specs(policy.observation_space))}  # ONNX files declare their inputs' shapes
    with th.no_grad():
        module(*example)  # once eagerly: a policy that cannot act without randomness (BCQ) says so, unwrapped by a tracer
        if format == "torchscript":
            th.jit.save(th.jit.trace(module, example), str(path), _extra_files=inputs)
        elif format == "torch.export":
            th.export.save(_torch_export(module, example), str(path), extra_files=inputs)
        else:
            _onnx_export(module, example, policy.observation_space, path)
    return path


def _torch_export(module: ExportablePolicy, example: tuple[th.Tensor, ...]) -> Any:
    batch = th.export.Dim("batch", min=1)
    return th.export.export(
        module, example, dynamic_shapes=(tuple({0: batch} for _ in example),)
    )  # one entry: the *observations tuple


def _onnx_export(module: ExportablePolicy, example: tuple[th.Tensor, ...], space: spaces.Space, path: pathlib.Path) -> None:
    try:
        import onnx  # noqa: F401  (torch.onnx needs it)
    except ImportError as error:
        raise ImportError("ONNX export needs the onnx package: pip install 'sb3-crr[export]'") from error
    names = input_names(space)
    th.onnx.export(
        module,
        example,
        str(path),
        input_names=names,
        output_names=["action"],
        dynamic_shapes=(tuple({0: "batch"} for _ in example),),
        dynamo=True,
        optimize=True,
        external_data=False,  # one self-contained file (torch would write the weights beside it, in a .data file)
        verbose=False,
    )


# onnxruntime's names of input types, and the NumPy dtypes that feed them
_ONNX_DTYPES = {
    "tensor(float)": np.float32,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
    "tensor(int64)": np.int64,
}


def load_exported(path: str | os.PathLike) -> Any:
    """
    Load an exported policy as a callable ``f(*observations: np.ndarray) -> np.ndarray`` (onnxruntime for ONNX).

    The callable takes one array per input (see :func:`describe_inputs`), either a batch ``(B, *shape)`` and returns
    ``(B, *action_shape)``, or a single observation ``shape`` and returns one action, as ``predict`` does. An array of
    any other shape, or the wrong number of arrays, is refused with the shapes the file takes.

    :param path: a file written by :func:`export_policy`
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such exported policy; pass a file written by export_policy (or the export command)"
        )
    file_format = exported_format(path)
    if file_format == "onnx":
        import onnxruntime

        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        nodes = session.get_inputs()
        dtypes = [_ONNX_DTYPES.get(node.type) for node in nodes]
        declared = [
            (node.name, tuple(node.shape[1:]), np.dtype(dtype).name if dtype else node.type)
            for node, dtype in zip(nodes, dtypes)
        ]

        def run_batch(obs: list[np.ndarray]) -> np.ndarray:
            # each input in the dtype the graph declares (float64 observations as float32), as the TorchScript path does
            feed = {node.name: np.asarray(o, dtype=dtype) if dtype else o for node, dtype, o in zip(nodes, dtypes, obs)}
            return session.run(None, feed)[0]

        return _checked(run_batch, declared, path)
    extra: dict[str, Any] = {INPUTS_FILE: ""}
    if file_format == "torch.export":
        module = th.export.load(str(path), extra_files=extra).module()
    else:
        module = th.jit.load(str(path), _extra_files=extra)
    recorded = extra[INPUTS_FILE]  # empty in a file written before the inputs were recorded: no check then
    specs = [(name, tuple(shape), dtype) for name, shape, dtype in json.loads(recorded)] if recorded else None

    def as_input(obs: np.ndarray) -> th.Tensor:  # float observations as float32, what the policy computes in
        return th.as_tensor(obs, dtype=th.float32 if np.issubdtype(obs.dtype, np.floating) else None)

    def run_module(obs: list[np.ndarray]) -> np.ndarray:
        return module(*(as_input(o) for o in obs)).detach().numpy()

    return _checked(run_module, specs, path)


def exported_format(path: str | os.PathLike) -> str:
    """
    :return: the format of an exported policy, read from the file, whatever its name: ``"onnx"`` (a protobuf, not a
        zip), ``"torchscript"`` (a zip with TorchScript's ``constants.pkl`` and ``code/``) or ``"torch.export"``
        (another zip: the PT2 archive, whose layout changed across torch releases)
    """
    if not zipfile.is_zipfile(path):
        return "onnx"
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    torchscript = any(name.endswith("/constants.pkl") for name in names) and any("/code/" in name for name in names)
    return "torchscript" if torchscript else "torch.export"


def _checked(run_batch: Any, specs: list[tuple[str, tuple[int, ...], str]] | None, path: pathlib.Path) -> Any:
    """``run_batch`` behind the checks of the inputs' count and shapes, taking a single observation as a batch of one."""

    def run(*observations: Any) -> np.ndarray:
        obs = [np.asarray(o) for o in observations]
        if specs is None:
            return run_batch(obs)
        takes = f"{path.name} takes {_describe(specs)} (B: the batch; one observation without it)"
        if len(obs) != len(specs):
            raise ValueError(f"got {len(obs)} observation arrays; {takes}, one array per input in that order")
        single = [o.shape == shape for o, (_, shape, _) in zip(obs, specs)]
        batched = [o.shape[1:] == shape and o.ndim == len(shape) + 1 for o, (_, shape, _) in zip(obs, specs)]
        for o, (name, shape, _), one, many in zip(obs, specs, single, batched):
            if not (one or many):
                hint = " (images channel-first: np.moveaxis(frames, -1, 1) for a batch)" if len(shape) == 3 else ""
                raise ValueError(f"{name} has shape {o.shape}; {takes}{hint}")
        if all(single):
            return run_batch([o[None] for o in obs])[0]
        if not all(batched):
            raise ValueError(f"the inputs mix single observations and batches ({[o.shape for o in obs]}); {takes}")
        if len({o.shape[0] for o in obs}) > 1:
            raise ValueError(f"the inputs' batches differ in size ({[len(o) for o in obs]}); {takes}")
        return run_batch(obs)

    return run
