"""
Checks of an algorithm's settings: each refuses a value out of its range with a ``ValueError`` naming the setting, the
value and the range it takes. The algorithms run theirs when built, when loaded (``load``'s keywords set attributes)
and when ``learn`` starts (an attribute may have been set since).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any


def _whole(value: Any) -> bool:
    """:return: whether ``value`` is a whole number: an integer, or a real number without a fraction (``1e5``, as
    SB3's ``learn(1e5)`` takes it), not a bool"""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return False
    return isinstance(value, numbers.Integral) or float(value).is_integer()


def is_count(value: Any) -> bool:
    """:return: whether ``value`` is a whole number >= 1 (see :func:`check_count`)"""
    return _whole(value) and int(value) >= 1


def check_count(name: str, value: Any, minimum: int = 1, hint: str = "") -> int:
    """
    :param name: the setting
    :param value: its value
    :param minimum: the smallest value it takes
    :param hint: appended to the message (what else it takes, e.g. ``" (or None for the default)"``)
    :return: ``value`` as an int, if it is a whole number >= ``minimum`` (an integer, or a real number without a
        fraction such as ``1e5``; not a bool); raises ``ValueError`` otherwise
    """
    if not _whole(value) or int(value) < minimum:
        raise ValueError(f"{name} must be a whole number >= {minimum}{hint}, got {value!r}")
    return int(value)


def check_real(
    name: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
    hint: str = "",
) -> float:
    """
    :param name: the setting
    :param value: its value
    :param low: the lower end of the range it takes
    :param high: the upper end
    :param low_open: whether ``low`` itself is refused
    :param high_open: whether ``high`` itself is refused
    :param hint: appended to the message
    :return: ``value`` as a float, if it is a real number (not a bool, not NaN) in the range; raises ``ValueError``
        otherwise
    """
    number = float(value) if isinstance(value, numbers.Real) and not isinstance(value, bool) else math.nan
    above = number > low if low_open else number >= low
    below = number < high if high_open else number <= high
    if not (above and below):  # NaN fails both
        raise ValueError(f"{name} must be {_describe(low, high, low_open, high_open)}{hint}, got {value!r}")
    return number


def check_positive(name: str, value: Any, finite: bool = True, hint: str = "") -> float:
    """:return: ``value`` as a float if it is > 0 (and finite, with ``finite``); raises ``ValueError`` otherwise"""
    return check_real(name, value, 0.0, math.inf, low_open=True, high_open=finite, hint=hint)


def check_choice(name: str, value: Any, choices: Sequence[Any]) -> Any:
    """:return: ``value`` if it is one of ``choices``; raises ``ValueError`` naming them otherwise"""
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def policy_setting(name: str, doc: str, check: Callable[[Any], Any]) -> property:
    """
    A setting of an algorithm that its policy keeps (in ``policy_kwargs``, which the model saves, and on the built
    policy, which acts by it): setting it on a model, or as a keyword of ``load``, checks the value and changes the
    policy at once.

    :param name: the setting, the same on the algorithm, in ``policy_kwargs`` and on the policy
    :param doc: what it is
    :param check: returns the value checked (or raises ``ValueError``)
    """

    def get(algorithm: Any) -> Any:
        return algorithm.policy_kwargs[name]

    def set_(algorithm: Any, value: Any) -> None:
        value = check(value)
        algorithm.policy_kwargs[name] = value
        if getattr(algorithm, "policy", None) is not None:
            setattr(algorithm.policy, name, value)

    return property(get, set_, doc=f"{doc} (kept by the policy, which is saved with the model)")


def _describe(low: float, high: float, low_open: bool, high_open: bool) -> str:
    if high == math.inf:
        return f"a {'finite ' if high_open else ''}number {'>' if low_open else '>='} {low:g}"
    return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
