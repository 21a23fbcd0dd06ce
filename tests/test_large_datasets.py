"""Datasets larger than memory: memory-mapped files sample exactly like in-memory ones, with bounded resident memory."""

import pathlib
import sys

import h5py
import numpy as np
import pytest
import torch as th
from conftest import TINY, make_dataset

from sb3_crr import CRR, OfflineReplayBuffer
from sb3_crr.datasets import DatasetError, checks, load_dataset, write_hdf5
from sb3_crr.datasets.flat import to_flat_arrays
from sb3_crr.datasets.mapped import is_mapped


@pytest.fixture(scope="module")
def data():
    return make_dataset(n_episodes=6, length=50, obs_dim=5, action_dim=2)


@pytest.fixture(scope="module")
def npz(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("mapped") / "data.npz"
    data.save(path, compress=False)
    return path


def resident_bytes_of(path: pathlib.Path) -> int:
    """The resident bytes of this process's mappings of ``path`` (Linux ``/proc/self/smaps``)."""
    total, inside = 0, False
    for line in pathlib.Path("/proc/self/smaps").read_text().splitlines():
        if line[:1].isalnum() and "-" in line.split()[0]:
            inside = line.endswith(str(path))
        elif inside and line.startswith("Rss:"):
            total += int(line.split()[1]) * 1024
    return total


def test_a_mapped_npz_gives_the_same_minibatches_as_in_memory(data, npz):
    mapped = load_dataset(npz, mmap=True)
    assert is_mapped(mapped.observations) and is_mapped(mapped.actions)
    in_memory, on_disk = OfflineReplayBuffer(data, seed=1), OfflineReplayBuffer(mapped, seed=1)
    assert on_disk.mapped and not in_memory.mapped
    for n_step in (1, 3):
        indices = in_memory.sample_indices(64)
        assert th.equal(indices, on_disk.sample_indices(64))
        for a, b in zip(in_memory.get(indices, n_step), on_disk.get(indices, n_step)):
            assert th.equal(a, b)
    for a, b in zip(in_memory.sample_sequences(8, 4), on_disk.sample_sequences(8, 4)):
        assert th.equal(a, b)


def test_training_on_a_mapped_dataset_is_training_in_memory_bit_for_bit(data, npz):
    kwargs = dict(batch_size=16, seed=0, policy_kwargs=TINY, normalize_observations=True)
    in_memory = CRR("MlpPolicy", None, dataset=data, **kwargs).learn(30)
    on_disk = CRR("MlpPolicy", None, dataset=load_dataset(npz, mmap=True), **kwargs).learn(30)
    assert on_disk.replay_buffer.mapped
    for a, b in zip(in_memory.policy.state_dict().values(), on_disk.policy.state_dict().values()):
        assert th.equal(a, b)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps")
def test_sampling_a_mapped_dataset_leaves_none_of_its_file_resident(tmp_path):
    big = make_dataset(n_episodes=40, length=1000, obs_dim=64, action_dim=4)  # 10 MB of observations
    path = tmp_path / "big.npz"
    big.save(path, compress=False)
    mapped = load_dataset(path, mmap=True)
    buffer = OfflineReplayBuffer(mapped, seed=0)
    after_load = resident_bytes_of(path)
    for _ in range(200):
        buffer.sample(64)
    assert after_load < 2**20 and resident_bytes_of(path) == after_load, "sampling left file pages resident"
    rows = np.random.default_rng(0).integers(0, len(mapped.observations), 64 * 200)
    _ = mapped.observations[rows]  # the negative control: the same gather through the mapping keeps its pages
    assert resident_bytes_of(path) > 4 * 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps")
def test_checking_a_mapped_file_holds_one_block_of_it_at_a_time(tmp_path, monkeypatch):
    big = make_dataset(n_episodes=40, length=1000, obs_dim=64, action_dim=4)  # 10 MB of observations
    path = tmp_path / "big.npz"
    big.save(path, compress=False)
    observations = load_dataset(path, mmap=True).observations
    monkeypatch.setattr(checks, "BLOCK_BYTES", 2**20)
    resident = []

    def finite_and_measured(block):
        nonfinite = ~np.isfinite(block)  # the block has been read through the mapping
        resident.append(resident_bytes_of(path))
        return nonfinite

    assert checks.rows_where(observations, finite_and_measured) == (0, -1)
    assert len(resident) > 8 and max(resident) <= 2**20 + 4 * 2**20  # a block, and the large folios at its edges


def test_a_contiguous_hdf5_in_the_episode_layout_is_mapped(data, tmp_path):
    write_hdf5(data, tmp_path / "d.hdf5", layout="episodes")
    mapped = load_dataset(tmp_path / "d.hdf5", mmap=True)
    assert is_mapped(mapped.observations) and mapped.source_layout == "episodes"
    np.testing.assert_array_equal(mapped.observations, data.observations)
    np.testing.assert_array_equal(mapped.terminations, data.terminations)


def test_what_cannot_be_mapped_says_how_to_write_what_can(data, tmp_path):
    data.save(tmp_path / "compressed.npz")
    with pytest.raises(DatasetError, match=r"compressed.*compress=False"):
        load_dataset(tmp_path / "compressed.npz", mmap=True)
    np.savez(tmp_path / "flat.npz", **to_flat_arrays(data))
    with pytest.raises(DatasetError, match=r"flat layout.*cannot be memory-mapped.*save\(new_path, compress=False\)"):
        load_dataset(tmp_path / "flat.npz", mmap=True)
    write_hdf5(data, tmp_path / "chunked.hdf5", layout="episodes", compression="gzip")
    with pytest.raises(DatasetError, match=r"observations: stored chunked or compressed.*compression=None"):
        load_dataset(tmp_path / "chunked.hdf5", mmap=True)
    write_hdf5(data, tmp_path / "d4rl.hdf5")
    with pytest.raises(DatasetError, match="flat layout"):
        load_dataset(tmp_path / "d4rl.hdf5", mmap=True)
    with pytest.raises(DatasetError, match="mmap: only .npz and .hdf5"):
        load_dataset(str(tmp_path / "x.pkl"), mmap=True)


def test_a_mapped_file_is_checked_in_full(data, tmp_path):
    observations = data.observations.copy()
    observations[123, 1] = np.nan
    path = tmp_path / "bad.npz"
    np.savez(path, observations=observations, actions=data.actions, rewards=data.rewards,
             terminations=data.terminations, truncations=data.truncations)  # fmt: skip
    with pytest.raises(DatasetError, match=r"bad.npz: observations: 1 rows hold NaN or inf \(first at row 123\)"):
        load_dataset(path, mmap=True)


@pytest.mark.parametrize("cut", [0.3, 0.7, 0.99])
def test_a_truncated_file_is_a_clear_error_mapped_or_not(npz, tmp_path, cut):
    content = npz.read_bytes()
    (tmp_path / "cut.npz").write_bytes(content[: int(len(content) * cut)])
    for mmap in (False, True):
        with pytest.raises(DatasetError, match="cut.npz.*truncated"):
            load_dataset(tmp_path / "cut.npz", mmap=mmap)


def test_the_hdf5_reader_also_reads_an_h5py_file_it_did_not_write(data, tmp_path):
    with h5py.File(tmp_path / "plain.h5", "w") as file:
        for name in ("observations", "actions", "rewards", "terminations", "truncations"):
            file.create_dataset(name, data=getattr(data, name))
    loaded = load_dataset(tmp_path / "plain.h5", mmap=True)
    assert loaded.source_layout == "episodes" and loaded.n_transitions == data.n_transitions


def test_splitting_a_mapped_dataset_warns_that_the_sides_are_in_memory(data, npz):
    from sb3_crr.ope import split_dataset

    with pytest.warns(UserWarning, match="memory-mapped, and its two sides are copies in memory"):
        train, validation = split_dataset(load_dataset(npz, mmap=True), 0.25)
    assert train.n_transitions + validation.n_transitions == data.n_transitions
