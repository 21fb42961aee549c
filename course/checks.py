"""Argument checks shared by the library's modules.

Each check either returns the argument in the form the library computes with, or raises a
``ValueError`` whose message names the argument and the problem (never a silent wrong number).
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["as_generator", "positive_int", "constant_in_time"]


def as_generator(rng) -> np.random.Generator:
    """The random generator to draw from: ``rng`` itself, or one seeded by it.

    Parameters
    ----------
    rng : numpy.random.Generator, int or numpy.random.SeedSequence
        Randomness is always explicit: ``None`` is refused rather than seeded from the clock.

    Raises
    ------
    ValueError
        For ``None``, a bool or anything else that is not a generator or a seed.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (numbers.Integral, np.random.SeedSequence)) and not isinstance(rng, bool):
        return np.random.default_rng(rng)
    hint = " (an explicit rng is needed)" if rng is None else ""
    raise ValueError(f"rng must be a numpy.random.Generator or an integer seed{hint}, got {rng!r}")


def positive_int(value, what: str) -> int:
    """``value`` as an int >= 1 (a Python or numpy integer, not a bool nor a float).

    Raises
    ------
    ValueError
        For a bool, a float (even ``2.0``: a count is an integer), a non-number or a value
        below 1, naming ``what``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


def constant_in_time(arr: np.ndarray) -> bool:
    """Whether every ``arr[t]`` of an (H, ...) array equals ``arr[0]``.

    A stationary array of :class:`~course.mdp.FiniteMDP` is a broadcast view (stride 0 in
    time), constant by construction, which is answered without reading it.
    """
    arr = np.asarray(arr)
    if arr.shape[0] <= 1 or arr.strides[0] == 0:
        return True
    return bool(np.array_equal(arr, np.broadcast_to(arr[0], arr.shape)))
