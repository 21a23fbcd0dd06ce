"""
Many runs in one process: K independent models trained side by side, their parameters stacked along a leading
model axis and the train step mapped over that axis (``torch.func.vmap``).

Each model keeps what makes it an independent run: its own random stream (minibatches and policy draws), its own
dataset buffer, target networks and optimiser state. What is shared is the arithmetic: one batched matrix product
per layer serves all K models, so small networks pay the per-operation overhead once instead of K times.

``train_many(models, n)`` leaves each model as ``model.learn(n)`` would have (to float tolerance: batched and
single matrix products round differently): the result is K ordinary models that save, load and act alone.

Each linear layer of the K models is one ``baddbmm`` (``sb3_crr.batched_linear``: vmap's own mapping of a linear
layer makes three passes over its output, and drops autocast's bfloat16 output).

Where it pays: a step bound by per-operation costs (small networks and batches; GPUs, where a small step is bound by
kernel launches). On one CPU core a step is bound by its work per row, which stacking does not reduce, and K models'
activations leave the caches: measured below the model-steps/s of sequential runs (benchmarks/results/speed.md).

An algorithm takes part by splitting its step in two (as ``CRR`` does): ``_step_inputs(indices)`` draws everything
random in a step, and ``_step_losses(*inputs)`` is a deterministic function of those inputs that returns the loss
to minimise and the step's statistics.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, TypeVar

import torch as th
from stable_baselines3.common.utils import polyak_update
from torch import nn
from torch.func import functional_call, stack_module_state, vmap
from torch.utils._pytree import tree_map

from sb3_crr.batched_linear import batched_linears
from sb3_crr.offline import CHECK_INTERVAL, OfflineAlgorithm, check_log_interval
from sb3_crr.precision import autocast, fp32_matmul_math, full_precision
from sb3_crr.settings import check_count

Model = TypeVar("Model", bound=OfflineAlgorithm)

# What every offline algorithm's step depends on; an algorithm adds its own in ``step_attributes``.
_BASE_STEP_ATTRIBUTES = (
    "batch_size",
    "gamma",
    "target_update_interval",
    "tau",
    "max_grad_norm",
    "reward_scale",
    "normalize_observations",
    "precision",
    "learning_rate",
)


def train_many(
    models: Sequence[Model],
    total_timesteps: int,
    log_interval: int | None = 1000,
    tb_log_name: str | None = None,
    reset_num_timesteps: bool = True,
) -> list[Model]:
    """
    Train ``models`` for ``total_timesteps`` gradient steps each, side by side in this process.

    Models whose steps compute the same thing (same class, network shapes and step hyperparameters; seeds and
    datasets may differ) are trained as one stack; a list that mixes configurations is split into such groups,
    trained one after the other. Callbacks are not supported (use ``learn`` for them); each model's logger gets its
    ``train/*`` statistics every ``log_interval`` steps, as with ``learn``. Each model's divergence guard sees its
    own losses, statistics and gradient norms, and is checked at every log interval (every 1000 steps without one)
    and at the end, as in ``learn``: a model that diverged raises its ``DivergenceError``.

    :param models: models built with their datasets (``CRR(..., dataset=..., seed=...)``)
    :param total_timesteps: gradient steps per model
    :param log_interval: steps between two dumps of each model's logger (None: never)
    :param tb_log_name: TensorBoard run name (default: the class name)
    :param reset_num_timesteps: start each model's count from 0 (else continue)
    :return: the models, trained (the same objects)
    """
    total_timesteps = check_count("total_timesteps", total_timesteps, minimum=0, hint=" (the gradient steps each model runs)")
    log_interval = check_log_interval(log_interval)
    for model in models:
        _check_trainable(model)
    for group in _groups(models):
        stack = _Stack(group)
        for model in group:
            model._setup_learn(
                total_timesteps, None, reset_num_timesteps, tb_log_name or type(model).__name__, progress_bar=False
            )
        stack.load_optimizer_state()
        target = group[0]._total_timesteps
        check_interval = log_interval or CHECK_INTERVAL
        try:
            while group[0].num_timesteps < target:
                stack.step()
                if group[0].num_timesteps % check_interval == 0:
                    stack.check_finite()
                if log_interval is not None and group[0].num_timesteps % log_interval == 0:
                    for model in group:
                        model._dump_logs()
            stack.check_finite()
        finally:  # what was trained, diverged or not, is each model's (a diverged one then refuses to save)
            stack.write_back()
    return list(models)


def _check_trainable(model: OfflineAlgorithm) -> None:
    name = type(model).__name__
    model._check_settings()
    if not (hasattr(model, "_step_inputs") and hasattr(model, "_step_losses")):
        raise TypeError(f"train_many: {name} does not split its step into _step_inputs and _step_losses; use learn().")
    if model.replay_buffer is None:
        raise ValueError(f"train_many: a {name} has no dataset to learn from; pass dataset=... when building it.")
    if getattr(model, "recurrent", False):
        raise ValueError(f"train_many: a recurrent {name} trains on windows of episodes, which are not stacked; use learn().")
    if model.precision == "fp16":
        raise ValueError("train_many: fp16's gradient scaler would skip a step for all models at once; use bf16 or learn().")
    if model.on_nonfinite == "skip":
        raise ValueError(
            "train_many: on_nonfinite='skip' skips a minibatch per model, which one stacked step cannot; use "
            "on_nonfinite='raise' or learn()."
        )
    if getattr(model, "compile_step", False):
        warnings.warn("train_many does not compile the step; compile_step is not used here.", stacklevel=3)


def _signature(model: OfflineAlgorithm) -> tuple:
    """What the step computes, apart from the parameters, random streams and data: models with equal ones stack."""
    attributes = (*_BASE_STEP_ATTRIBUTES, *getattr(model, "step_attributes", ()))
    policy_parameters = model.policy._get_constructor_parameters()
    for acting_only in ("lr_schedule", "acting_mode", "cwp_beta"):  # acting does not change the step (BC: trains_critic)
        policy_parameters.pop(acting_only, None)
    shapes = tuple((name, tuple(p.shape)) for name, p in model.policy.state_dict().items())
    return (
        type(model),
        str(model.device),
        repr([getattr(model, name) for name in attributes]),
        repr(sorted(policy_parameters.items())),
        shapes,
        bool(model.policy.observation_statistics_set()) if model.normalize_observations else False,  # type: ignore[operator]
    )


def _groups(models: Sequence[Model]) -> list[list[Model]]:
    groups: dict[tuple, list[Model]] = {}
    for model in models:
        groups.setdefault(_signature(model), []).append(model)
    return list(groups.values())


class _Step(nn.Module):
    """The lead model's step as a module over its policy, so that ``functional_call`` can swap in each model's tensors."""

    def __init__(self, model: OfflineAlgorithm) -> None:
        super().__init__()
        self.policy = model.policy
        self._step_losses = model._step_losses  # type: ignore[attr-defined]

    def forward(self, inputs: tuple) -> tuple[th.Tensor, th.Tensor]:
        return self._step_losses(*inputs)


class _Stack:
    """K models of one configuration: their policies stacked, one optimiser per optimiser owner over the stacks."""

    def __init__(self, models: list[Any]) -> None:
        self.models = models
        lead = models[0]
        self.lead = lead
        self.step_module = _Step(lead)
        params, buffers = stack_module_state([model.policy for model in models])
        self.params = {f"policy.{name}": value for name, value in params.items()}
        self.buffers = {f"policy.{name}": value for name, value in buffers.items()}
        module_names = {id(module): name for name, module in lead.policy.named_modules()}
        # per optimiser owner: the names of its parameters in the policy, in the order of its optimiser
        self.owner_names = [
            [f"policy.{module_names[id(getattr(lead, owner))]}.{name}" for name, _ in getattr(lead, owner).named_parameters()]
            for owner in lead.optimizer_owners
        ]
        model_optimizers = [getattr(lead, owner).optimizer for owner in lead.optimizer_owners]
        self.optimizers = [
            type(model_optimizer)([self.params[name] for name in names], **model_optimizer.defaults)
            for model_optimizer, names in zip(model_optimizers, self.owner_names)
        ]
        # the optimisers whose learning rate follows the models' schedule (OfflineAlgorithm.unscheduled_owners)
        self.scheduled = [
            optimizer
            for optimizer, owner in zip(self.optimizers, lead.optimizer_owners)
            if owner not in lead.unscheduled_owners
        ]
        self.target_pairs = [
            (
                [self.params[f"policy.{online}.{name}"] for name, _ in getattr(lead.policy, online).named_parameters()],
                [self.params[f"policy.{target}.{name}"] for name, _ in getattr(lead.policy, target).named_parameters()],
            )
            for online, target in lead.target_pairs
        ]

    def _one(self, params: dict[str, th.Tensor], buffers: dict[str, th.Tensor], inputs: tuple) -> Any:
        return functional_call(self.step_module, {**params, **buffers}, (inputs,))

    # ------------------------------------------------------------------ one step of every model
    def step(self) -> None:
        lead, models = self.lead, self.models
        if not lead.policy.training:  # the lead's modules run every model's step
            lead.policy.set_training_mode(True)
        for model in models:
            model._update_learning_rate(self.scheduled)  # the same schedule: sets the stacks' rate, logs it per model
        # each model's minibatch and policy draws from its own stream (the buffer draws from the model's generator)
        per_model = [model._step_inputs(model.replay_buffer.sample_indices(lead.batch_size)) for model in models]
        inputs = tree_map(lambda *values: None if values[0] is None else th.stack(values), *per_model)
        in_dims = (0, 0, tree_map(lambda value: None if value is None else 0, inputs))  # None: an input not used
        with fp32_matmul_math(lead._matmul_math):
            with autocast(lead.device, lead._amp_dtype), batched_linears(lead.policy):
                loss, stats = vmap(self._one, in_dims=in_dims, randomness="error")(self.params, self.buffers, inputs)
            norms = self._optimize(loss)
        for model, model_stats, model_norms in zip(models, stats, norms):
            model._step_norms, model._step_finite = model_norms, None
            model._record_step(model_stats)  # the model's logger statistics and divergence guard
            model._n_updates += 1
            model.num_timesteps += 1
            model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
        if lead._n_updates % lead.target_update_interval == 0:
            with th.no_grad():
                for online, target in self.target_pairs:
                    polyak_update(online, target, lead.tau)

    def _optimize(self, loss: th.Tensor) -> th.Tensor:
        """
        ``OfflineAlgorithm._optimize`` for K models at once: each model's gradient norm clipped on its own.

        :param loss: ``(K,)`` each model's loss
        :return: ``(K, n_owners + 1)`` each model's gradient norms (before clipping) and loss, for its guard
        """
        for optimizer in self.optimizers:
            optimizer.zero_grad(set_to_none=True)
        with full_precision(self.lead.device):
            loss.sum().backward()  # the models' losses are independent: each stack slice gets its model's gradient
            norms = []
            for optimizer in self.optimizers:
                stacked = optimizer.param_groups[0]["params"]
                norms.append(_norm_per_model(stacked, len(self.models), loss))
                if self.lead.max_grad_norm is not None:
                    _clip_per_model(stacked, norms[-1], self.lead.max_grad_norm)
                optimizer.step()
        return th.stack([*norms, loss.detach().float()], dim=1)

    def check_finite(self) -> None:
        """Each model's divergence check (``OfflineAlgorithm._check_finite``) on its slice of the stacks."""
        if not any(model._guard.count for model in self.models):
            return
        self.write_back()  # each model checks its own parameters
        for model in self.models:
            model._check_finite()

    # ------------------------------------------------------------------ between the stacks and the models
    def load_optimizer_state(self) -> None:
        """Stack the models' optimiser states (empty for fresh models) into the stacks' optimisers."""
        for optimizer, names, owner in zip(self.optimizers, self.owner_names, self.lead.optimizer_owners):
            model_optimizers = [getattr(model, owner).optimizer for model in self.models]
            parameters = [list(getattr(model, owner).parameters()) for model in self.models]
            for index, name in enumerate(names):
                states = [opt.state.get(params[index]) for opt, params in zip(model_optimizers, parameters)]
                if all(state is None or not state for state in states):
                    continue
                if any(not state for state in states):
                    raise ValueError("train_many: some models have optimiser state and some have none; train them alike.")
                optimizer.state[self.params[name]] = _stack_state(states, self.params[name])

    def write_back(self) -> None:
        """Each model's slice of the stacks into its own policy and optimisers: K ordinary models again."""
        stacks = {**self.buffers, **self.params}
        with th.no_grad():
            for index, model in enumerate(self.models):
                for name, tensor in model.policy.state_dict(keep_vars=True).items():
                    tensor.copy_(stacks[f"policy.{name}"][index])
                for optimizer, names, owner in zip(self.optimizers, self.owner_names, self.lead.optimizer_owners):
                    model_optimizer = getattr(model, owner).optimizer
                    for group in model_optimizer.param_groups:
                        group["lr"] = optimizer.param_groups[0]["lr"]
                    for name, parameter in zip(names, getattr(model, owner).parameters()):
                        state = optimizer.state.get(self.params[name])
                        if state:
                            model_optimizer.state[parameter] = _slice_state(state, self.params[name], index)


def _norm_per_model(stacked: list[th.Tensor], n_models: int, like: th.Tensor) -> th.Tensor:
    """:return: ``(K,)`` the total gradient norm of each model's slice of ``stacked`` (0 without gradients)."""
    grads = [p.grad for p in stacked if p.grad is not None]
    if not grads:
        return like.new_zeros(n_models, dtype=th.float32)
    return th.stack([grad.flatten(1).norm(dim=1) for grad in grads]).norm(dim=0)


def _clip_per_model(stacked: list[th.Tensor], norms: th.Tensor, max_norm: float) -> None:
    """``clip_grad_norm_`` of each model's slice by its ``(K,)`` gradient norm ``norms``: one scale per model."""
    grads = [p.grad for p in stacked if p.grad is not None]
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for grad in grads:
        grad.mul_(scale.view(-1, *([1] * (grad.ndim - 1))))


def _stack_state(states: list[dict[str, Any]], stacked: th.Tensor) -> dict[str, Any]:
    """Per-parameter optimiser states of K models as one state of the stacked parameter (scalars must agree)."""
    result = {}
    for key, value in states[0].items():
        if isinstance(value, th.Tensor) and tuple(value.shape) == tuple(stacked.shape[1:]) and value.ndim > 0:
            result[key] = th.stack([state[key] for state in states])
        else:
            if any(not th.equal(th.as_tensor(state[key]), th.as_tensor(value)) for state in states):
                raise ValueError(f"train_many: the models' optimiser state {key!r} differs (e.g. their step counts).")
            result[key] = value.clone() if isinstance(value, th.Tensor) else value
    return result


def _slice_state(state: dict[str, Any], stacked: th.Tensor, index: int) -> dict[str, Any]:
    """Model ``index``'s part of a stacked parameter's optimiser state."""

    def part(value: Any) -> Any:
        if not isinstance(value, th.Tensor):
            return value
        return value[index].clone() if value.shape == stacked.shape else value.clone()

    return {key: part(value) for key, value in state.items()}
