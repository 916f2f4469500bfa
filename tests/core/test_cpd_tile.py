"""The compiled E-step tiles (bofr_core.registration._cpd_tile) against numpy references."""
from __future__ import annotations

import numpy as np
import pytest

from bofr_core.registration._cpd_tile import EXPONENT_FLOOR, LOG2E, add_columns, pair_sums, tile_sums


def _tile(n: int, w: int, sigma2: float, seed: int = 0):
    """A tile's arguments (base-2 exponents) and its squared distances (w, n)."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-1.7, 1.7, size=(n, 3))
    x = rng.uniform(-1.7, 1.7, size=(w, 3))
    k2 = LOG2E / sigma2
    T = np.ascontiguousarray(np.r_[(t * k2).T, [-0.5 * k2 * (t * t).sum(axis=1)]])
    X = np.ascontiguousarray(np.c_[x, -0.5 * k2 * (x * x).sum(axis=1)])
    d2 = ((x[:, None, :] - t[None, :, :]) ** 2).sum(axis=2)
    return t, x, T, X, d2


def _entries(natural: np.ndarray) -> np.ndarray:
    """The kernel's entries for the given natural exponents (one row of a tile)."""
    T = np.zeros((4, len(natural)))
    T[3] = natural * LOG2E
    A = np.empty((1, len(natural)))
    tile_sums(T, np.zeros((1, 4)), np.zeros((1, 4)), 1.0, A, np.empty((4, len(natural))), np.empty(1), np.empty(1))
    return A[0]


def test_exp_is_accurate_over_the_whole_range():
    d = np.linspace(EXPONENT_FLOOR, 0.0, 200_001)
    got = _entries(d)
    # 1e-11: the polynomial's 7e-12 and the rounding of d * log2(e) (|d| up to 700).
    assert np.max(np.abs(got / np.exp(d) - 1.0)) < 1e-11
    assert got[-1] == 1.0


def test_exponents_below_the_floor_are_clipped():
    got = _entries(np.array([-5000.0, EXPONENT_FLOOR - 1e-6, -1.0]))
    floor = np.exp(EXPONENT_FLOOR)
    assert got[0] == pytest.approx(floor, rel=1e-11) and got[1] == got[0]
    assert got[2] == pytest.approx(np.exp(-1.0), rel=1e-13)


def test_a_nan_exponent_gives_a_nan_entry_not_the_floor():
    got = _entries(np.array([np.nan, -1.0]))
    assert np.isnan(got[0]) and got[1] == pytest.approx(np.exp(-1.0), rel=1e-13)


def test_an_entry_does_not_depend_on_its_place_in_the_tile():
    # The vectorised body and the scalar remainder must round alike.
    v = np.random.default_rng(3).uniform(-60.0, 0.0, 37)
    outs = [_entries(np.r_[np.zeros(offset), v])[offset:] for offset in range(9)]
    assert all(np.array_equal(outs[0], o) for o in outs[1:])


@pytest.mark.parametrize("sigma2", [3.0, 0.3, 0.02])
def test_tile_sums_match_numpy(sigma2):
    n, w, c = 613, 17, 1e-3
    t, x, T, X, d2 = _tile(n, w, sigma2)
    XR = np.ascontiguousarray(np.c_[np.ones(w), x])
    A = np.empty((w, n))
    Z = np.empty((4, n))
    pt1 = np.empty(w)
    logd = np.empty(w)
    tile_sums(T, X, XR, c, A, Z, pt1, logd)
    E = np.exp(np.maximum(-0.5 * d2 / sigma2, EXPONENT_FLOOR))
    den = E.sum(axis=1) + c
    assert np.allclose(A, E, rtol=2e-11, atol=0)
    assert np.allclose(pt1, E.sum(axis=1) / den, rtol=2e-11, atol=0)
    assert np.allclose(logd, np.log(den), rtol=1e-11, atol=1e-13)
    Zref = (E / den[:, None]).T @ XR
    assert np.allclose(Z.T, Zref, rtol=1e-10, atol=1e-10 * np.abs(Zref).max())   # PX sums cancel


def test_pair_sums_match_bincount_and_drop_pairs_beyond_r():
    rng = np.random.default_rng(5)
    M, N, p = 50, 40, 900
    T = rng.uniform(-1, 1, size=(M, 3))
    X = rng.uniform(-1, 1, size=(N, 3))
    i = rng.integers(0, M, p).astype(np.intp)
    j = rng.integers(0, N, p).astype(np.intp)
    Xj = np.ascontiguousarray(X[j])
    sigma2, r, c = 0.05, 0.8, 1e-4
    se, P1, PX, e = pair_sums(T, i, j, Xj, sigma2, r, c, M, N)
    d2 = ((T[i] - Xj) ** 2).sum(axis=1)
    eref = np.where(d2 <= r * r, np.exp(-0.5 * d2 / sigma2), 0.0)
    assert np.array_equal(e == 0.0, d2 > r * r)
    assert np.allclose(e, eref, rtol=2e-11, atol=0)
    seref = np.bincount(j, weights=eref, minlength=N)
    assert np.allclose(se, seref, rtol=2e-11, atol=0)
    pref = eref / (seref[j] + c)
    assert np.allclose(P1, np.bincount(i, weights=pref, minlength=M), rtol=1e-11, atol=0)
    for dim in range(3):
        ref = np.bincount(i, weights=pref * Xj[:, dim], minlength=M)
        assert np.allclose(PX[:, dim], ref, rtol=1e-10, atol=1e-15)


def test_add_columns_adds_into_the_given_columns_only():
    Z4 = np.arange(40.0).reshape(4, 10)
    before = Z4.copy()
    rows = np.array([7, 2, 5], dtype=np.intp)
    Z = np.ones((4, 3)) * np.arange(1, 4)
    add_columns(Z4, rows, Z)
    expect = before.copy()
    expect[:, rows] += Z
    assert np.array_equal(Z4, expect)


def test_kernels_compile_without_a_cache_where_numba_has_none():
    """A frozen application has no source files, where numba refuses to cache: compile anyway."""
    from bofr_core.registration._cpd_tile import _jit

    ns: dict = {}
    exec(compile("def add_one(x):\n    return x + 1.0\n", "/nonexistent/frozen.py", "exec"), ns)
    assert _jit(nogil=True)(ns["add_one"])(1.0) == 2.0
