"""The argument checks shared by the library (course.checks)."""

import numpy as np
import pytest

from course.checks import as_generator, constant_in_time, positive_int


def test_as_generator_keeps_a_generator_and_seeds_from_an_int():
    gen = np.random.default_rng(3)
    assert as_generator(gen) is gen
    assert np.array_equal(as_generator(7).random(5), np.random.default_rng(7).random(5))
    assert np.array_equal(as_generator(np.int64(7)).random(5), np.random.default_rng(7).random(5))
    sequence = np.random.SeedSequence(11)
    assert np.array_equal(as_generator(sequence).random(3),
                          np.random.default_rng(np.random.SeedSequence(11)).random(3))


@pytest.mark.parametrize("bad", [None, True, "seed", 1.5, [1, 2]])
def test_as_generator_refuses_what_is_not_a_seed(bad):
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator or an integer seed"):
        as_generator(bad)
    if bad is None:
        with pytest.raises(ValueError, match="explicit rng"):
            as_generator(bad)


def test_positive_int():
    assert positive_int(3, "n") == 3 and type(positive_int(np.int64(3), "n")) is int
    for bad in (0, -2, 2.0, 2.5, True, np.bool_(True), "3", None):
        with pytest.raises(ValueError, match=r"n \(the count\) must be a positive integer"):
            positive_int(bad, "n (the count)")


def test_constant_in_time():
    base = np.arange(6.0).reshape(2, 3)
    assert constant_in_time(np.broadcast_to(base, (4, 2, 3)))
    assert constant_in_time(np.stack([base] * 4))               # equal slices, stored apart
    assert constant_in_time(base[None])                          # H = 1
    changed = np.stack([base] * 4)
    changed[2, 1, 0] += 1e-12
    assert not constant_in_time(changed)
