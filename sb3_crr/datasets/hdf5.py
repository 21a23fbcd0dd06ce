"""HDF5 files through h5py, in any layout of ``sb3_crr.datasets.layouts`` (D4RL's files among them)."""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np

from sb3_crr.datasets.dataset import DatasetError, OfflineDataset, _space_from_json
from sb3_crr.datasets.flat import to_flat_arrays
from sb3_crr.datasets.layouts import D4RL_FLAGS, EPISODES, GYMNASIUM_FLAGS, detect_layout, from_arrays
from sb3_crr.datasets.mapped import map_array

HEADER_ATTR = "sb3_crr"
FIELDS = ("observations", "next_observations", "actions", "rewards", *GYMNASIUM_FLAGS, *D4RL_FLAGS)
LAYOUTS = ("d4rl", "episodes")
CHUNK_BYTES = 1 << 20  # rows per chunk are chosen to fill about 1 MiB: h5py's advice is 10 KiB to 1 MiB


def _h5py() -> Any:
    try:
        import h5py
    except ImportError as error:
        raise ImportError("HDF5 datasets need h5py: `pip install h5py`.") from error
    return h5py


def read_hdf5(path: str | os.PathLike, mmap: bool = False) -> OfflineDataset:
    """
    Read an HDF5 file: D4RL's layout (``observations, actions, rewards, terminals, timeouts[, next_observations]``),
    the flat one with gymnasium's names, or the episode layout (``write_hdf5(..., layout="episodes")``). Dict
    observations are groups ``observations/<key>`` (and ``next_observations/<key>``). Other datasets and groups
    in the file (``metadata/...``; D4RL's ``infos/...``) are ignored, except the per-transition ``infos/<key>`` of a
    file ``write_hdf5`` wrote. Arrays keep their own dtype (images stay ``uint8``).

    :param path: the ``.hdf5`` / ``.h5`` file
    :param mmap: memory-map the arrays instead of reading them (the episode layout, datasets stored contiguous and
        uncompressed: ``write_hdf5(..., layout="episodes", compression=None)``)
    :return: the dataset
    """
    h5py = _h5py()
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such dataset file.")
    try:
        with h5py.File(path, "r") as file:
            arrays = {name: _read(file[name], path, mmap, h5py) for name in FIELDS if name in file}
            header = json.loads(file.attrs[HEADER_ATTR]) if HEADER_ATTR in file.attrs else {}
            ours = isinstance(header, dict) and str(header.get("format", "")).startswith("sb3_crr.OfflineDataset/")
            # our own files' infos are one row per transition in the dataset's order (D4RL's are not read)
            infos = {key: file["infos"][key][()] for key in sorted(file["infos"])} if ours and "infos" in file else {}
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as error:  # h5py's errors of a damaged file
        raise DatasetError(
            f"{path}: not a readable HDF5 file ({type(error).__name__}: {error}); the file is truncated, corrupt or of "
            "another format. Re-create or re-download it."
        ) from error
    if mmap and detect_layout(arrays, str(path)) != EPISODES:
        raise DatasetError(
            f"{path}: mmap: the file has a flat layout, which is converted (copied) into episodes on reading, so it "
            "cannot be memory-mapped; write it once in the episode layout (write_hdf5(load_dataset(path), new_path, "
            'layout="episodes")).'
        )
    metadata = header.get("metadata", {}) if isinstance(header, dict) else {}
    metadata.setdefault("source", str(path))
    dataset = from_arrays(
        arrays,
        str(path),
        observation_space=_space_from_json(header.get("observation_space")) if isinstance(header, dict) else None,
        action_space=_space_from_json(header.get("action_space")) if isinstance(header, dict) else None,
        metadata=metadata,
    )
    if infos:  # checked against the transitions (a rebuild through replace would check the observations again)
        dataset.infos = {key: np.asarray(value) for key, value in infos.items()}
        dataset._check_consistency()
    return dataset


def _read(node: Any, path: pathlib.Path, mmap: bool, h5py: Any) -> Any:
    """A dataset's array (mapped when asked), or a group's arrays by key."""
    if isinstance(node, h5py.Group):
        return {key: _read(node[key], path, mmap, h5py) for key in sorted(node)}
    if not mmap:
        return node[()]
    offset = node.id.get_offset()
    if offset is None or node.chunks is not None or node.compression is not None or node.dtype.hasobject:
        raise DatasetError(
            f"{path}: {node.name.lstrip('/')}: stored chunked or compressed, so it cannot be memory-mapped; write the "
            'file with write_hdf5(dataset, path, layout="episodes", compression=None), or read it without mmap.'
        )
    return map_array(path, offset, node.dtype, node.shape, node.name.lstrip("/"))


def write_hdf5(dataset: OfflineDataset, path: str | os.PathLike, compression: str | None = None, layout: str = "d4rl") -> None:
    """
    Write the dataset as an HDF5 file, atomically (a temporary file renamed when complete); the spaces and the
    metadata go to the file's ``sb3_crr`` attribute as JSON.

    :param dataset: the dataset
    :param path: the output file
    :param compression: h5py compression of each dataset (``"gzip"``, ``"lzf"`` or ``None``)
    :param layout: ``"d4rl"``: D4RL's flat layout with ``next_observations`` (reading it back loses nothing);
        ``"episodes"``: the episode layout, which ``read_hdf5(path, mmap=True)`` maps when uncompressed
    """
    from sb3_crr.atomic import atomic_path

    h5py = _h5py()
    if layout not in LAYOUTS:
        raise ValueError(f"layout: {layout!r} is not one of {LAYOUTS}.")
    if layout == "d4rl":
        fields = to_flat_arrays(dataset)
    else:
        fields = dict(observations=dataset.observations, actions=dataset.actions, rewards=dataset.rewards)
        fields.update(terminations=dataset.terminations, truncations=dataset.truncations)
    header = {**dataset.header(), "format": f"sb3_crr.OfflineDataset/{layout}"}
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as file:
        for name, value in fields.items():
            if isinstance(value, dict):
                group = file.create_group(name)
                for key, array in value.items():
                    _write_array(group, key, np.asarray(array), compression)
            else:
                _write_array(file, name, np.asarray(value), compression)
        if dataset.infos:
            group = file.create_group("infos")
            for key, array in dataset.infos.items():
                _write_array(group, key, np.asarray(array), compression)
        file.attrs[HEADER_ATTR] = json.dumps(header)


def _write_array(parent: Any, name: str, array: np.ndarray, compression: str | None) -> None:
    chunks = None
    if compression is not None and array.size > 0:
        row_bytes = max(array[:1].nbytes, 1)
        chunks = (int(np.clip(CHUNK_BYTES // row_bytes, 1, len(array))), *array.shape[1:])
    parent.create_dataset(name, data=array, compression=compression, chunks=chunks)
