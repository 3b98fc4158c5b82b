"""The tracer behind the filters' linear algebra: straight-line code equal to the loops."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from robotd import filters
from robotd.unroll import unrolled


def _spd(rng: np.random.Generator, k: int, runs: int | None = None) -> np.ndarray:
    shape = (k, k) if runs is None else (runs, k, k)
    A = rng.normal(size=shape)
    return A @ A.swapaxes(-1, -2) + 0.1 * np.eye(k)


def _same(a: Any, b: Any) -> None:
    """Nested lists/tuples of floats or arrays, equal bit for bit."""
    if isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b)
        for u, v in zip(a, b, strict=True):
            _same(u, v)
    else:
        np.testing.assert_array_equal(a, b)


def test_unrolled_routines_return_the_loops_floats_bit_for_bit() -> None:
    """On floats (one run) and on arrays (a stack): the traced code does the loops'
    operations in their order, so every output is identical, not merely close."""
    rng = np.random.default_rng(3)
    for runs in (None, 17):
        P = _spd(rng, 3, runs)
        Hm = rng.normal(size=(4, 3))
        R = _spd(rng, 4)
        x = rng.normal(size=(3,) if runs is None else (runs, 3))
        z = rng.normal(size=(4,) if runs is None else (runs, 4))
        sqrt = math.sqrt if runs is None else np.sqrt
        cores = (1, 2, 2, 2, 1)
        ents = [filters._entries(a, c) for a, c in zip((x, P, Hm, R, z), cores, strict=True)]
        loops = filters._linear_update(*ents, sqrt)
        traced = unrolled(filters._linear_update, ((3,), (3, 3), (4, 3), (4, 4), (4,)))(*ents, sqrt)
        _same(traced, loops)
        chol = unrolled(filters._chol, ((4, 4),))
        _same(chol(filters._entries(R, 2), math.sqrt), filters._chol(R.tolist(), math.sqrt))


def test_one_run_on_floats_equals_the_same_run_in_a_stack() -> None:
    """The online path (floats) and the batch path (arrays) are one routine: a run done
    alone and inside a stack of runs gives the same floats."""
    rng = np.random.default_rng(4)
    P, R, Hm = _spd(rng, 3), _spd(rng, 4), rng.normal(size=(4, 3))
    x, z = rng.normal(size=3), rng.normal(size=4)
    f = unrolled(filters._linear_update, ((3,), (3, 3), (4, 3), (4, 4), (4,)))
    alone = f(x.tolist(), P.tolist(), Hm.tolist(), R.tolist(), z.tolist(), math.sqrt)
    xs = np.stack([x, x + 1.0, x - 2.0])
    Ps = np.stack([P, 2.0 * P, P])
    zs = np.stack([z, z, -z])
    cores = (1, 2, 2, 2, 1)
    ents = [filters._entries(a, c) for a, c in zip((xs, Ps, Hm, R, zs), cores, strict=True)]
    stacked = f(*ents, np.sqrt)
    flat = filters._array(stacked[0], (len(stacked[0]),), (3,))
    np.testing.assert_array_equal(flat[0], np.array(alone[0]))
    np.testing.assert_array_equal(stacked[4][0], alone[4])


def test_only_what_the_outputs_need_is_computed_and_repeats_are_shared() -> None:
    """A value no output uses leaves no statement; the same operation on the same
    operands is done once (a pivot's reciprocal serves every division by it)."""

    def routine(a: list[Any], b: list[Any], sqrt: Any) -> Any:
        unused = a[0] * b[0] * 12345.0
        del unused
        r = 1.0 / a[1]
        return [b[0] * (1.0 / a[1]), b[1] * r, sqrt(a[0] + b[0]) + sqrt(a[0] + b[0])]

    f = unrolled(routine, ((2,), (2,)))
    assert "12345" not in f.__source__
    assert f.__source__.count("/") == 1 and f.__source__.count("sqrt(") == 1
    got = f([4.0, 2.0], [5.0, 6.0], math.sqrt)
    assert got == [2.5, 3.0, 6.0]


def test_a_routine_that_branches_on_a_value_is_refused() -> None:
    def branching(a: list[Any], sqrt: Any) -> Any:
        return [a[0] if a[0] else a[1]]

    with pytest.raises(TypeError, match="must not branch on values"):
        unrolled(branching, ((2,),))


def test_inputs_of_another_shape_are_a_value_error() -> None:
    f = unrolled(filters._chol, ((3, 3),))
    with pytest.raises(ValueError):
        f([[1.0, 0.0], [0.0, 1.0]], math.sqrt)


def test_a_matrix_that_is_not_positive_definite_is_caught_on_floats_and_arrays() -> None:
    """On floats the square root of a negative pivot raises; on arrays it is NaN, which
    the pivot check refuses for that run only."""
    chol = unrolled(filters._chol, ((2, 2),))
    with pytest.raises(ValueError):
        chol([[1.0, 2.0], [2.0, 1.0]], math.sqrt)
    stack = np.stack([np.eye(2), np.array([[1.0, 2.0], [2.0, 1.0]])])
    with np.errstate(invalid="ignore"):
        rows = chol(filters._entries(stack, 2), np.sqrt)
    np.testing.assert_array_equal(filters._pivots_ok(rows), [True, False])


def test_signed_zero_and_infinite_constants_and_comparisons() -> None:
    """-0.0 is not merged with 0.0, an infinite constant compiles, and comparing a
    symbolic entry (as in ``if d == 0``) is refused like a truth test."""

    def signed(a: list[Any], sqrt: Any) -> Any:
        return [a[0] * 0.0, a[0] * -0.0, a[0] + math.inf]

    got = unrolled(signed, ((1,),))([1.0], math.sqrt)
    assert got[0] == 0.0 and math.copysign(1.0, got[1]) == -1.0 and got[2] == math.inf

    def comparing(a: list[Any], sqrt: Any) -> Any:
        return [a[0] * 2.0 if a[0] == 0 else a[0]]

    with pytest.raises(TypeError, match="must not compare values"):
        unrolled(comparing, ((1,),))


def test_a_long_chain_of_single_use_values_still_compiles() -> None:
    """300 chained operations, each value used once: written inline they would nest past
    the parser's limit of about 200 parentheses, so deep ones are assigned instead."""

    def chain(a: list[Any], sqrt: Any) -> Any:
        s = a[0]
        for _ in range(300):
            s = s * 1.5 - a[1]
        return [s]

    f = unrolled(chain, ((2,),))
    assert f([1.0, 0.25], math.sqrt) == chain([1.0, 0.25], math.sqrt)
