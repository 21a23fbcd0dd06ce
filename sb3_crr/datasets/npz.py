"""``.npz`` files: our own format (``OfflineDataset.save``) and the D4RL flat layout saved with ``np.savez``."""

from __future__ import annotations

import os
import pathlib

import numpy as np

from sb3_crr.datasets.dataset import DatasetError, OfflineDataset
from sb3_crr.datasets.flat import from_flat_arrays


def read_npz(path: str | os.PathLike) -> OfflineDataset:
    """
    Read a ``.npz`` file in the episode layout of ``OfflineDataset`` (``observations`` with one final row per episode,
    ``terminations``, ``truncations``) or in the D4RL flat layout (``terminals``, ``timeouts``, optional
    ``next_observations``).

    :param path: the ``.npz`` file
    :return: the dataset
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset file.")
    try:
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            if "terminals" in names and "terminations" not in names:
                flat = {name: data[name] for name in names}
            else:
                flat = None
    except Exception as error:  # zipfile.BadZipFile, EOFError, ValueError, OSError: all mean "not a readable npz"
        raise DatasetError(
            f"{path}: not a readable .npz file ({type(error).__name__}: {error}); the file is truncated, corrupt "
            "or of another format. Re-create or re-download it."
        ) from error
    if flat is not None:
        return from_flat_arrays(flat, str(path), metadata={"source": str(path)})
    return OfflineDataset.load(path)


def write_npz(dataset: OfflineDataset, path: str | os.PathLike, compress: bool = True) -> None:
    """
    Write the dataset as one ``.npz`` (our own format, with spaces and metadata).

    :param dataset: the dataset
    :param path: the output file
    :param compress: zip-deflate the arrays
    """
    dataset.save(path, compress=compress)
