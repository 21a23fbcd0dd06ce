"""
Checks of a dataset's fields: one function per property, each raising ``DatasetError`` that names the field, what is
wrong and the fix. Whole-array scans go by blocks of rows, so that a memory-mapped dataset is checked in bounded
memory (and its pages are handed back after the scan).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_crr.datasets.errors import DatasetError
from sb3_crr.datasets.mapped import is_mapped, release_rows

BLOCK_BYTES = 1 << 24  # 16 MiB of rows per block of a scan


def as_field(name: str, value: Any, allow_bool: bool = False) -> np.ndarray:
    """
    ``value`` as an array with one row per step, of a real numeric dtype (bool when ``allow_bool``).

    :param name: the field, named in errors
    :param value: what the file or the caller gave
    :param allow_bool: accept booleans (binary observations)
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:  # ragged nested lists
        raise DatasetError(f"{name}: not an array ({error}); pass one array with one row per step.") from error
    if array.ndim == 0:
        raise DatasetError(f"{name}: a scalar of shape (); pass an array with one row per step.")
    kind = array.dtype.kind
    if not (kind in "iuf" or (allow_bool and kind == "b")):
        raise DatasetError(
            f"{name}: dtype {array.dtype} is not a real number type; pass numbers (float32 for continuous values)."
        )
    return array


def as_flags(name: str, value: Any, n: int) -> np.ndarray:
    """
    ``value`` as a ``(n,)`` bool array; integers or floats must hold only 0 and 1.

    :param name: the field
    :param value: its values
    :param n: the number of transitions
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:
        raise DatasetError(f"{name}: not an array ({error}); pass {n} booleans.") from error
    if array.shape != (n,):
        raise DatasetError(
            f"{name}: shape {array.shape} does not match actions' {n} transitions; it must be a 1-d array of length "
            f"{n} (one value per transition)."
        )
    if array.dtype == np.bool_:
        return array
    if array.dtype.kind not in "iuf" or not np.isin(array, (0, 1)).all():
        raise DatasetError(f"{name}: dtype {array.dtype} with values other than 0/1; it must hold booleans.")
    return array.astype(np.bool_)


def rows_where(array: np.ndarray, predicate: Callable[[np.ndarray], np.ndarray]) -> tuple[int, int]:
    """
    How many rows of ``array`` have an element where ``predicate`` holds, and the first such row (-1 if none).

    :param array: ``(n, ...)``
    :param predicate: elementwise, on a block of rows
    """
    n = len(array)
    width = int(np.prod(array.shape[1:], dtype=np.int64))
    flat = array.reshape(n, width)
    step = max(1, BLOCK_BYTES // max(1, width * array.itemsize))
    count, first = 0, -1
    mapped = is_mapped(array)
    for start in range(0, n, step):
        hits = predicate(flat[start : start + step]).any(axis=1)
        if first < 0 and hits.any():
            first = start + int(np.argmax(hits))
        count += int(hits.sum())
        if mapped:  # the block's pages go back to the page cache: the scan holds one block at a time
            release_rows(array, start, start + step)
    return count, first


def check_finite(name: str, array: np.ndarray) -> None:
    """Raise when a float ``array`` holds NaN or inf."""
    if array.dtype.kind != "f":
        return
    count, first = rows_where(array, lambda block: ~np.isfinite(block))
    if count:
        raise DatasetError(f"{name}: {count} rows hold NaN or inf (first at row {first}); remove or repair those steps.")


def space_pairs(observations: Any, actions: np.ndarray, observation_space: Any, action_space: Any, whose: str) -> list:
    """
    ``(name, array, space)`` for each observation key and for the actions; raise when the structures differ.

    :param whose: whose spaces they are, in messages ("the env's", "the dataset's declared")
    """
    for space, which in ((observation_space, "observation"), (action_space, "action")):
        if not isinstance(space, spaces.Box | spaces.Discrete | spaces.MultiBinary | spaces.Dict):
            raise DatasetError(
                f"{which}_space: {whose} {space!r} is not a Box, Discrete, MultiBinary or Dict space; pass one of those."
            )
    if isinstance(observation_space, spaces.Dict):
        if not isinstance(observations, dict) or set(observations) != set(observation_space.spaces):
            have = sorted(observations) if isinstance(observations, dict) else "an array"
            raise DatasetError(
                f"observations: {whose} space has Dict observations with keys {sorted(observation_space.spaces)}, the "
                f"dataset has {have}; load the dataset that was logged on this env."
            )
        pairs = [(f"observations[{key!r}]", value, observation_space.spaces[key]) for key, value in observations.items()]
    elif isinstance(observations, dict):
        raise DatasetError(
            f"observations: the dataset has Dict observations but {whose} observation space is {observation_space}; "
            "flatten the dataset or use the env it was logged on."
        )
    else:
        pairs = [("observations", observations, observation_space)]
    if isinstance(action_space, spaces.Dict):
        raise DatasetError(f"action_space: {whose} Dict action space is not supported; use a Box or Discrete one.")
    return [*pairs, ("actions", actions, action_space)]


def check_fit(name: str, array: np.ndarray, space: spaces.Space, whose: str, outside: str) -> bool:
    """
    Check one field against its space: shape, dtype, and the bounds (``outside``: ``"raise"``, ``"warn"`` or
    ``"return"`` (say nothing) for actions outside a Box; observations outside a Box always warn; values outside a
    Discrete always raise).

    :return: whether some values lie outside a Box's bounds (reported as asked)
    """
    if array.shape[1:] != space.shape:
        raise DatasetError(
            f"{name}: shape {array.shape[1:]} per step does not match {whose} {space} (shape {space.shape}); use the env "
            "the data was logged on, or reshape the data."
        )
    if space.dtype is not None and array.dtype != space.dtype and not np.can_cast(array.dtype, space.dtype, "same_kind"):
        raise DatasetError(f"{name}: dtype {array.dtype} cannot stand for {whose} {space.dtype}; convert the data explicitly.")
    if isinstance(space, spaces.Discrete):
        count, first = rows_where(array, lambda b: (b < space.start) | (b >= space.start + space.n))
        if count or array.dtype.kind not in "iu":
            raise DatasetError(
                f"{name}: {whose} {space} needs integers in [{space.start}, {space.start + space.n - 1}]; the data has "
                f"dtype {array.dtype} and {count} values outside (first at row {first}); use the env the data was logged on."
            )
        return False
    if not isinstance(space, spaces.Box) or not (space.bounded_below | space.bounded_above).any():
        return False
    if _dtype_within(array.dtype, space):
        return False
    count, first = rows_where(array, lambda b: (b < space.low.reshape(1, -1)) | (b > space.high.reshape(1, -1)))
    if not count:
        return False
    kind = "action" if name == "actions" else "observation"
    low, high, row = space.low.reshape(-1), space.high.reshape(-1), np.asarray(array[first]).reshape(-1)
    index = int(np.argmax((row < low) | (row > high)))  # the first element outside, of the first row outside
    element = (
        f"element {tuple(int(i) for i in np.unravel_index(index, space.shape))}"
        if len(space.shape) > 1
        else f"dimension {index}"
    )
    where = (
        f"{count} rows (first at row {first}) lie outside {whose} {kind} bounds (there: {element} is {row[index]:g}, "
        f"outside [{low[index]:g}, {high[index]:g}])"
    )
    if name == "actions" and outside == "return":
        return True
    if name == "actions" and outside == "raise":
        raise DatasetError(
            f"actions: {where}; fix the data, or rescale it first: "
            "dataset.check_spaces(env.observation_space, env.action_space, rescale_actions=True) maps the data's range "
            "linearly onto the bounds (an OfflineDataset from sb3_crr.datasets.load_dataset, then CRR(..., dataset=dataset))."
        )
    fix = (
        "check that the data was logged on this env with its preprocessing"
        if name != "actions"
        else ("training raises unless the actions are rescaled (check_spaces(..., rescale_actions=True)) or the space fixed")
    )
    # a warning: declared observation bounds are often loose promises (e.g. velocities)
    warnings.warn(f"{name}: {where}; {fix}.", stacklevel=4)
    return True


def _dtype_within(dtype: np.dtype, space: spaces.Box) -> bool:
    """Whether every value of an integer ``dtype`` lies in the Box's bounds (``uint8`` images in [0, 255]): then the
    bounds need no check, which on image data would build boolean copies of every frame."""
    if not np.issubdtype(dtype, np.integer):
        return False
    info = np.iinfo(dtype)
    return bool(np.all(space.low <= info.min) and np.all(space.high >= info.max))
