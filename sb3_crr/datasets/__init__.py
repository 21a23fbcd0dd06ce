"""Datasets: the one in-memory form (``OfflineDataset``) and the readers and writers around it."""

from sb3_crr.datasets.card import dataset_card
from sb3_crr.datasets.dataset import DatasetError, OfflineDataset
from sb3_crr.datasets.embedded import embedded_dataset_path, load_embedded
from sb3_crr.datasets.hdf5 import read_hdf5, write_hdf5
from sb3_crr.datasets.load import load_dataset
from sb3_crr.datasets.minari_format import read_minari, write_minari
from sb3_crr.datasets.npz import read_npz, write_npz
from sb3_crr.datasets.sb3_buffer import from_replay_buffer, load_replay_buffer_file
from sb3_crr.datasets.statistics import observation_statistics, scale_rewards
from sb3_crr.datasets.validation import check_reward_support, implied_support, support_holds

__all__ = [
    "DatasetError",
    "OfflineDataset",
    "check_reward_support",
    "dataset_card",
    "embedded_dataset_path",
    "from_replay_buffer",
    "implied_support",
    "load_dataset",
    "load_embedded",
    "load_replay_buffer_file",
    "observation_statistics",
    "read_hdf5",
    "read_minari",
    "read_npz",
    "scale_rewards",
    "support_holds",
    "write_hdf5",
    "write_minari",
    "write_npz",
]
