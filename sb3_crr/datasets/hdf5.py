"""D4RL-style HDF5 files (``observations, actions, rewards, terminals, timeouts[, next_observations]``) through h5py."""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np

from sb3_crr.datasets.dataset import DatasetError, OfflineDataset, _space_from_json, _space_to_json
from sb3_crr.datasets.flat import from_flat_arrays, to_flat_arrays

HEADER_ATTR = "sb3_crr"


def _h5py() -> Any:
    try:
        import h5py
    except ImportError as error:
        raise ImportError("HDF5 datasets need h5py: `pip install h5py`.") from error
    return h5py


def read_hdf5(path: str | os.PathLike) -> OfflineDataset:
    """
    Read a D4RL-style HDF5 file. Dict observations are groups ``observations/<key>`` (and ``next_observations/<key>``).
    Other datasets and groups in the file (``infos/...``, ``metadata/...``) are ignored.

    :param path: the ``.hdf5`` / ``.h5`` file
    :return: the dataset
    """
    h5py = _h5py()
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset file.")
    try:
        with h5py.File(path, "r") as file:
            arrays: dict[str, Any] = {}
            for name in ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts"):
                if name not in file:
                    continue
                node = file[name]
                if isinstance(node, h5py.Group):
                    arrays[name] = {key: node[key][()] for key in sorted(node)}
                else:
                    arrays[name] = node[()]
            header = json.loads(file.attrs[HEADER_ATTR]) if HEADER_ATTR in file.attrs else {}
            present = sorted(file)
    except OSError as error:
        raise DatasetError(
            f"{path}: not a readable HDF5 file ({error}); the file is truncated, corrupt or of another format. "
            "Re-create or re-download it."
        ) from error
    if "observations" not in arrays:
        raise DatasetError(
            f"{path}: observations: no such field (fields present: {present}); a D4RL-style HDF5 file needs "
            "observations, actions, rewards, terminals, timeouts."
        )
    metadata = header.get("metadata", {})
    metadata.setdefault("source", str(path))
    return from_flat_arrays(
        arrays,
        str(path),
        observation_space=_space_from_json(header.get("observation_space")),
        action_space=_space_from_json(header.get("action_space")),
        metadata=metadata,
    )


def write_hdf5(dataset: OfflineDataset, path: str | os.PathLike, compression: str | None = None) -> None:
    """
    Write the dataset as a D4RL-style HDF5 file with ``next_observations`` (so that reading it back loses nothing);
    the spaces and the metadata go to the file's ``sb3_crr`` attribute as JSON.

    :param dataset: the dataset
    :param path: the output file
    :param compression: h5py compression of each dataset (``"gzip"``, ``"lzf"`` or ``None``)
    """
    h5py = _h5py()
    header = {
        "format": "sb3_crr.OfflineDataset/d4rl",
        "version": 1,
        "metadata": dataset.metadata,
        "observation_space": _space_to_json(dataset.observation_space),
        "action_space": _space_to_json(dataset.action_space),
    }
    with h5py.File(path, "w") as file:
        for name, value in to_flat_arrays(dataset).items():
            if isinstance(value, dict):
                group = file.create_group(name)
                for key, array in value.items():
                    group.create_dataset(key, data=array, compression=compression)
            else:
                file.create_dataset(name, data=np.asarray(value), compression=compression)
        file.attrs[HEADER_ATTR] = json.dumps(header)
