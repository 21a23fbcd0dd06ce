"""Exact resume: learn(a) → save → load → learn(b) is one learn(a + b), bit for bit; saves are atomic."""

import os

import pytest
import torch as th
from conftest import TINY, make_dataset
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.utils import LinearSchedule

from sb3_crr import CRR, load_model
from sb3_crr.offline import check_model_file

# Every moving part: targets updated mid-run, an exp filter, an ensemble, clipping, K-step returns.
KWARGS = dict(batch_size=16, seed=3, filter="exp", target_update_interval=7, max_grad_norm=1.0, k_step=3)


@pytest.fixture(scope="module")
def data():
    return make_dataset(n_episodes=3, length=40)


def build(data, **kwargs):
    policy_kwargs = dict(TINY, n_atoms=11, n_critics=2, v_min=0.0, v_max=100.0)
    return CRR("MlpPolicy", None, dataset=data, policy_kwargs=policy_kwargs, **{**KWARGS, **kwargs})


def assert_same_training_state(a: CRR, b: CRR) -> None:
    """Parameters, targets, optimiser states, counters, learning rate and the random streams all equal."""
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert th.equal(x, y), f"policy tensor {name} differs"
    for owner in ("actor", "critic"):
        sa, sb = getattr(a, owner).optimizer.state_dict(), getattr(b, owner).optimizer.state_dict()
        assert sa["param_groups"] == sb["param_groups"], f"{owner} optimiser hyperparameters (learning rate) differ"
        for key in sa["state"]:
            for field, value in sa["state"][key].items():
                assert th.equal(value, sb["state"][key][field]), f"{owner} optimiser {field} differs"
    assert (a.num_timesteps, a._n_updates) == (b.num_timesteps, b._n_updates)
    assert a._current_progress_remaining == b._current_progress_remaining
    assert th.equal(a._generator.get_state(), b._generator.get_state()), "the models' random streams differ"
    assert th.equal(a.replay_buffer.sample_indices(64), b.replay_buffer.sample_indices(64)), "minibatch streams differ"


def test_learn_save_load_learn_equals_one_uninterrupted_learn_bit_for_bit(data, tmp_path):
    whole = build(data).learn(60)
    whole_rng = th.get_rng_state()
    first = build(data).learn(30)
    first.save(tmp_path / "half")
    del first
    th.manual_seed(12345)  # whatever happened in between, the saved states are what counts
    resumed = CRR.load(tmp_path / "half", dataset=data)
    resumed.learn(30, reset_num_timesteps=False)
    assert th.equal(th.get_rng_state(), whole_rng), "torch's global stream was not restored"
    assert_same_training_state(whole, resumed)


def test_without_the_saved_random_states_the_resumed_run_differs(data, tmp_path):
    # the negative control: the comparison above can fail
    whole = build(data).learn(60)
    build(data).learn(30).save(tmp_path / "half")
    resumed = CRR.load(tmp_path / "half", dataset=data)
    resumed.replay_buffer.generator.manual_seed(0)
    resumed.learn(30, reset_num_timesteps=False)
    assert not th.equal(whole.policy.actor.means.weight, resumed.policy.actor.means.weight)


def test_a_checkpoint_resumes_the_learning_rate_schedule_and_the_run_exactly(data, tmp_path):
    schedule = LinearSchedule(1e-3, 1e-5, 1.0)
    whole = build(data, learning_rate=schedule).learn(50)
    killed = build(data, learning_rate=schedule)
    checkpoints = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="crr")
    killed.learn(50, callback=checkpoints)
    resumed = CRR.load(tmp_path / "crr_40_steps.zip", dataset=data)
    assert resumed.num_timesteps == 40 and resumed._total_timesteps == 50
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.actor.optimizer.param_groups[0]["lr"] == whole.actor.optimizer.param_groups[0]["lr"] < 1e-3
    assert_same_training_state(whole, resumed)


def test_a_model_loaded_without_data_resumes_exactly_once_given_its_dataset(data, tmp_path):
    whole = build(data).learn(40)
    build(data).learn(20).save(tmp_path / "half.zip")
    loaded = CRR.load(tmp_path / "half.zip")
    assert loaded.replay_buffer is None
    loaded.save(tmp_path / "again.zip")  # saving before a dataset is set keeps the saved sampling state
    resumed = CRR.load(tmp_path / "again.zip")
    resumed.set_dataset(data)
    resumed.learn(20, reset_num_timesteps=False)
    assert_same_training_state(whole, resumed)


def test_an_interrupted_save_leaves_the_previous_file_intact(data, tmp_path, monkeypatch):
    model = build(data).learn(5)
    model.save(tmp_path / "model.zip")
    before = (tmp_path / "model.zip").read_bytes()
    import stable_baselines3.common.save_util as save_util

    original = save_util.th.save

    def dies_half_way(obj, file, *args, **kwargs):
        file.write(b"partial bytes")
        raise KeyboardInterrupt  # the process is stopped mid-write

    monkeypatch.setattr(save_util.th, "save", dies_half_way)
    model.learn(5, reset_num_timesteps=False)
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path / "model.zip")
    monkeypatch.setattr(save_util.th, "save", original)
    assert (tmp_path / "model.zip").read_bytes() == before
    assert os.listdir(tmp_path) == ["model.zip"], "a temporary file was left behind"


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_a_truncated_model_file_is_a_clear_error(data, tmp_path, fraction):
    build(data).save(tmp_path / "model.zip")
    content = (tmp_path / "model.zip").read_bytes()
    (tmp_path / "cut.zip").write_bytes(content[: int(len(content) * fraction)])
    for load in (CRR.load, load_model):
        with pytest.raises(ValueError, match="truncated or corrupt"):
            load(tmp_path / "cut.zip")


def test_a_corrupt_member_is_found_by_its_checksum(data, tmp_path):
    build(data).save(tmp_path / "model.zip")
    content = bytearray((tmp_path / "model.zip").read_bytes())
    middle = len(content) // 2
    content[middle : middle + 16] = bytes(16)
    (tmp_path / "bad.zip").write_bytes(bytes(content))
    with pytest.raises(ValueError, match="damaged|truncated or corrupt"):
        check_model_file(tmp_path / "bad.zip")
    for load in (CRR.load, load_model):
        with pytest.raises(FileNotFoundError, match="no such model file"):
            load(tmp_path / "missing.zip")
        with pytest.raises(ValueError, match="damaged|truncated or corrupt"):
            load(tmp_path / "bad.zip")


def test_minibatches_and_policy_samples_come_from_one_stream_that_goes_on_across_datasets(data):
    model = build(data)
    assert model.replay_buffer.generator is model._generator, "the buffer draws from the model's stream"
    before = model._generator.get_state()
    model.learn(1)
    drawn = th.Generator().set_state(before)
    th.randint(data.n_transitions, (KWARGS["batch_size"],), generator=drawn)  # the minibatch alone
    assert not th.equal(model._generator.get_state(), drawn.get_state()), "the policy samples drew from it too"
    state = model._generator.get_state()
    model.set_dataset(data)
    assert model.replay_buffer.generator is model._generator and th.equal(model._generator.get_state(), state)
