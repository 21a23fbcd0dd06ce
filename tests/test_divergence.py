"""The divergence guard: non-finite losses, gradients and parameters stop training loudly, or are skipped and counted."""

import math

import pytest
import torch as th
from conftest import TINY, BoxEnv, make_dataset
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_crr import CRR
from sb3_crr.divergence import DivergenceError, NonFiniteGuard


@pytest.fixture(scope="module")
def data():
    return make_dataset(n_episodes=3, length=40)


def build(data, **kwargs):
    return CRR("MlpPolicy", None, dataset=data, batch_size=16, seed=0, policy_kwargs=dict(TINY, n_atoms=1), **kwargs)


class PoisonRewards(BaseCallback):
    """After gradient step ``step``, a NaN reward at ``index`` (all of them when None) reaches the buffer."""

    def __init__(self, step: int, index: int | None = None) -> None:
        super().__init__()
        self.step, self.index = step, index

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            rewards = self.model.replay_buffer.rewards
            rewards[slice(None) if self.index is None else self.index] = math.nan
        return True


class Records(KVWriter):
    def __init__(self) -> None:
        self.rows: list[dict] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.rows.append(dict(key_values))

    def close(self) -> None:
        pass


def snapshot(model):
    state = {f"policy.{k}": v.clone() for k, v in model.policy.state_dict().items()}
    for owner in ("actor", "critic"):
        for key, fields in getattr(model, owner).optimizer.state_dict()["state"].items():
            state.update({f"{owner}.{key}.{f}": v.clone() for f, v in fields.items()})
    return state


def test_a_nan_loss_stops_learn_naming_the_step_the_loss_the_last_statistics_and_checkpoint(data, tmp_path):
    model = build(data)
    checkpoints = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="crr")
    with pytest.raises(DivergenceError) as error:
        model.learn(100, callback=[PoisonRewards(step=25), checkpoints], log_interval=10)
    message = str(error.value)
    assert "gradient step 26" in message and "critic_loss=nan" in message
    assert "Last finite statistics (logged means up to step 20): critic_loss=" in message
    assert f"Last good checkpoint: {tmp_path / 'crr_20_steps.zip'}" in message
    assert model.num_timesteps == 30  # stopped at the first check after the bad step
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crr_20_steps.zip"]


def test_a_diverged_model_is_never_saved(data, tmp_path):
    model = build(data)
    with pytest.raises(DivergenceError):
        model.learn(30, callback=PoisonRewards(step=5), log_interval=None)  # checked at the end of learn
    with pytest.raises(DivergenceError, match="gradient step 6"):
        model.save(tmp_path / "model.zip")
    with pytest.raises(DivergenceError, match="non-finite parameters"):
        fresh = build(data)
        with th.no_grad():
            fresh.policy.actor.means.weight[0, 0] = math.inf
        fresh.save(tmp_path / "model.zip")
    assert not any(tmp_path.iterdir())


def test_a_non_finite_gradient_with_a_finite_loss_is_caught(data):
    model = build(data)
    losses = model._losses

    def finite_loss_infinite_gradient(batch, q_estimate=None, noise=None):
        critic_loss, actor_loss, stats = losses(batch, q_estimate, noise)
        zero = next(model.policy.critic.parameters()).sum() * 0.0  # value 0, gradient 0 * d sqrt(0) = nan
        return critic_loss + 0.0 * th.sqrt(zero), actor_loss, stats

    model._losses = finite_loss_infinite_gradient
    with pytest.raises(DivergenceError) as error:
        model.learn(5, log_interval=5)
    assert "gradient step 1" in str(error.value) and "critic_grad_norm=nan" in str(error.value)
    assert "critic_loss=" not in str(error.value).split("Last")[0], "the loss was finite: only the gradient is named"


def test_skip_leaves_parameters_and_optimiser_states_untouched_on_a_bad_minibatch(data):
    model = build(data, on_nonfinite="skip")
    model.learn(3)
    model.replay_buffer.rewards[7] = math.nan
    before = snapshot(model)
    model._train_on(th.tensor([7, 8, 9]))
    after = snapshot(model)
    assert before.keys() == after.keys() and all(th.equal(before[k], after[k]) for k in before)
    model._train_on(th.tensor([8, 9]))  # a good minibatch does change them
    assert not th.equal(before["policy.actor.means.weight"], model.policy.actor.means.weight)


@pytest.mark.parametrize("optimizer_kwargs", [{}, dict(foreach=True)], ids=["fused (on the device)", "foreach (host check)"])
def test_skip_counts_exactly_the_minibatches_that_held_a_nan(data, optimizer_kwargs):
    model = CRR(
        "MlpPolicy",
        None,
        dataset=data,
        batch_size=16,
        seed=0,
        on_nonfinite="skip",
        n_step=1,  # one-step TD: the minibatches that hold the NaN are those that drew transition 11
        policy_kwargs=dict(TINY, n_atoms=1, optimizer_kwargs=optimizer_kwargs),
    )
    model.replay_buffer.rewards[11] = math.nan
    drawn, sample_indices = [], model.replay_buffer.sample_indices
    model.replay_buffer.sample_indices = lambda batch_size: drawn.append(sample_indices(batch_size)) or drawn[-1]
    records = Records()
    model.set_logger(Logger(folder=None, output_formats=[records]))
    model.learn(100, log_interval=50)
    expected = sum(bool((indices == 11).any()) for indices in drawn)
    assert len(drawn) == 100
    assert 0 < expected < 100
    assert model.skipped_minibatches == expected
    assert records.rows[-1]["train/skipped_minibatches"] == expected
    assert all(math.isfinite(row["train/critic_loss"]) for row in records.rows), "skipped steps leaked into the logs"
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


def test_skip_without_bad_minibatches_is_raise_bit_for_bit(data):
    raised, skipped = build(data).learn(40), build(data, on_nonfinite="skip").learn(40)
    for a, b in zip(raised.policy.state_dict().values(), skipped.policy.state_dict().values()):
        assert th.equal(a, b)


def test_skip_still_raises_when_every_minibatch_is_bad(data):
    model = build(data, on_nonfinite="skip")
    with pytest.raises(DivergenceError, match="all 10 minibatches since the last check were skipped"):
        model.learn(100, callback=PoisonRewards(step=10), log_interval=10)


def test_the_option_is_checked():
    with pytest.raises(ValueError, match="on_nonfinite"):
        build(make_dataset(), on_nonfinite="ignore")


def with_cpu_scaler(model, init_scale=1024.0):
    """The fp16 path's gradient scaler on the CPU (fp16 autocast itself is for CUDA: the scaling logic is the same)."""
    model._grad_scaler = th.amp.GradScaler("cpu", init_scale=init_scale)
    return model


def test_skip_with_the_gradient_scaler_leaves_parameters_and_optimiser_states_untouched_on_a_bad_minibatch(data):
    model = with_cpu_scaler(build(data, on_nonfinite="skip"))
    model.learn(3)
    model.replay_buffer.rewards[7] = math.nan
    before = snapshot(model)
    model._train_on(th.tensor([7, 8, 9]))
    assert all(th.equal(before[k], v) for k, v in snapshot(model).items())
    assert not bool(model._step_finite)
    model._train_on(th.tensor([8, 9]))
    assert not th.equal(before["policy.actor.means.weight"], model.policy.actor.means.weight)


def test_an_overflow_of_the_scaled_gradients_is_the_scalers_to_skip_not_a_divergence(data):
    model = with_cpu_scaler(build(data), init_scale=1e38)  # the scaled loss's gradients overflow to inf
    model.learn(10, log_interval=5)  # no DivergenceError: each overflow halves the scale
    assert model._grad_scaler.get_scale() < 1e38
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


@pytest.mark.parametrize("algorithm", ["D4PG", "ABM", "BCQ"])
def test_the_baselines_take_the_guards_option(algorithm):
    import sb3_crr

    model = getattr(sb3_crr, algorithm)("MlpPolicy", BoxEnv(), dataset=make_dataset(), on_nonfinite="skip", policy_kwargs=TINY)
    assert model.on_nonfinite == "skip"
    with pytest.raises(ValueError, match="on_nonfinite"):
        getattr(sb3_crr, algorithm)("MlpPolicy", BoxEnv(), dataset=make_dataset(), on_nonfinite="ignore")


def test_the_guard_finds_the_first_bad_step_across_its_blocks_of_kept_steps():
    """The guard keeps steps and searches them a block at a time: the first bad step and skipped count stay exact."""
    guard = NonFiniteGuard(("loss", "norm"), th.device("cpu"), block=8)
    guard.reset(base_step=100)
    for step in range(30):
        values = th.tensor([float(step), math.nan if step in (11, 19) else 1.0])
        guard.record(values, skipped=th.tensor(step in (5, 11)))  # step 11 was skipped: no divergence
    assert guard.count == 30 and int(guard.skipped) == 2
    step, values = guard.first_nonfinite()
    assert step == 100 + 19 + 1 and values["loss"] == 19.0 and math.isnan(values["norm"])
    guard.reset(base_step=130)
    guard.record(th.tensor([1.0, 1.0]))
    assert guard.first_nonfinite() is None and int(guard.skipped) == 0
