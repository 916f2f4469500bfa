"""Tests of bofr_core.registration.cpd: nonrigid CPD, E-step, kernel factorisation, pycpd agreement."""
from __future__ import annotations

import math
import os
import pickle

import numpy as np
import pytest
from pycpd import DeformableRegistration

from bofr_core.registration import _cpd_estep as estep_mod
from bofr_core.registration import _cpd_kernel as kernel_mod
from bofr_core.registration import cpd as cpd_mod
from bofr_core.registration.cpd import (
    SIGMA2_FLOOR,
    KernelFactorization,
    Normalization,
    kernel_for,
    nonrigid_cpd,
)
from bofr_core.registration.cpd_registrar import CPDRegistrar
from bofr_core.errors import Cancelled, ConvergenceError, InputError, NotPreparedError
from bofr_core.mesh import Mesh
from bofr_core.progress import CancelToken, Progress


# --------------------------------------------------------------------------- fixtures
def plate(nx: int, ny: int, length: float = 300.0, width: float = 200.0) -> np.ndarray:
    """Flat grid plate in z = 0, centred at the origin, (nx*ny, 3) mm."""
    gx, gy = np.meshgrid(np.linspace(-length / 2, length / 2, nx), np.linspace(-width / 2, width / 2, ny))
    return np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]


def bent_plate(nx: int = 30, ny: int = 20, sag: float = 5.0) -> np.ndarray:
    """Grid plate 300 x 200 mm bent along x: z = sag (1 - (x/150)^2)."""
    p = plate(nx, ny)
    p[:, 2] = sag * (1.0 - (p[:, 0] / 150.0) ** 2)
    return p


def small_case(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """~300-point noisy bent scan and ~200-point flat CAD on another grid."""
    rng = np.random.default_rng(seed)
    Y = plate(20, 15)
    Y[:, 2] = 5.0 * np.sin(np.pi * (Y[:, 0] + 150.0) / 300.0) + rng.normal(0.0, 0.2, len(Y))
    X = plate(17, 12)
    return Y, X


# --------------------------------------------------------------------------- behaviour
def test_flattens_bent_plate() -> None:
    sag = 5.0
    Y = bent_plate(30, 20, sag)
    X = plate(31, 21)  # a different sampling: no exact point correspondences
    assert np.abs(Y[:, 2]).max() == pytest.approx(sag, rel=0.01)
    res = nonrigid_cpd(Y, X)
    assert res.converged and res.stop_reason == "tol"
    # The sag is undone: max |z| well below 10 % of it (measured ~0.04 mm).
    assert np.abs(res.vertices[:, 2]).max() < 0.05 * sag
    # ... without collapsing or stretching the plate in its plane.
    assert np.allclose(res.vertices[:, :2].min(axis=0), [-150.0, -100.0], atol=2.0)
    assert np.allclose(res.vertices[:, :2].max(axis=0), [150.0, 100.0], atol=2.0)


def test_matches_pycpd_exact() -> None:
    """Same normalised inputs, lam = alpha, beta, w, 30 iterations, tol = 0."""
    Y, X = small_case()
    norm = Normalization.from_fixed(X)
    Xn, Yn = norm.forward(X), norm.forward(Y)
    for w in (0.1, 0.0):
        reg = DeformableRegistration(X=Xn, Y=Yn, alpha=2.0, beta=2.0, w=w, max_iterations=30, tolerance=0.0,
                                     sigma2=None)
        TY, _ = reg.register()
        assert reg.iteration == 30
        res = nonrigid_cpd(Y, X, lam=2.0, beta=2.0, w=w, max_iter=30, tol=0.0)
        assert res.iterations == 30
        ours = norm.forward(res.vertices)
        rms = math.sqrt(((ours - TY) ** 2).sum(axis=1).mean())
        moved = math.sqrt(((TY - Yn) ** 2).sum(axis=1).mean())
        assert moved > 0.02                      # the reference really deformed the scan
        assert rms < 1e-4, f"w={w}: RMS {rms:.2e} (normalised) from pycpd"   # measured ~5e-6
        assert res.sigma2 == pytest.approx(reg.sigma2, rel=1e-3)


def test_deterministic_bit_identical() -> None:
    Y, X = small_case()
    a = nonrigid_cpd(Y, X, max_iter=40, tol=0.0)
    b = nonrigid_cpd(Y, X, max_iter=40, tol=0.0)
    assert np.array_equal(a.vertices, b.vertices)
    assert a.objective == b.objective and a.sigma2 == b.sigma2
    z = plate(7, 5)
    assert np.array_equal(a.field(z), b.field(z))


def test_cancel_within_one_iteration() -> None:
    Y, X = small_case()
    token = CancelToken()
    calls: list[int] = []

    def cb(ev: Progress) -> None:
        calls.append(int(ev.done))
        if ev.done == 3:
            token.cancel()

    with pytest.raises(Cancelled):
        nonrigid_cpd(Y, X, max_iter=50, tol=0.0, progress=cb, cancel=token)
    assert calls[:3] == [1, 2, 3]
    assert len(calls) - 3 <= 1        # at most one more callback after cancelling


def test_progress_events() -> None:
    Y, X = small_case()
    events: list[Progress] = []
    res = nonrigid_cpd(Y, X, max_iter=7, tol=0.0, progress=events.append)
    assert [e.done for e in events] == list(range(1, 8))
    assert all(e.stage == "cpd" and e.total == 7 for e in events)
    assert [e.data["objective"] for e in events] == res.objective
    assert events[-1].data["sigma2"] == res.sigma2
    assert all(e.data["sigma2"] > 0 for e in events)


def test_tol_zero_runs_exactly_max_iter_and_tol_stops_early() -> None:
    Y, X = small_case()
    res = nonrigid_cpd(Y, X, max_iter=25, tol=0.0)
    assert res.iterations == 25 and len(res.objective) == 25
    assert not res.converged and res.stop_reason == "max_iter"
    early = nonrigid_cpd(Y, X, max_iter=500, tol=1e-4)
    assert early.converged and early.stop_reason == "tol" and early.iterations < 500
    L = early.objective
    assert abs(L[-1] - L[-2]) / abs(L[-1]) < 1e-4
    assert all(abs(L[i] - L[i - 1]) / abs(L[i]) >= 1e-4 for i in range(1, len(L) - 1))
    # the objective (NLL + regulariser) decreases under EM
    assert all(b <= a + 1e-9 * abs(a) for a, b in zip(L[1:], L[2:]))
    zero = nonrigid_cpd(Y, X, max_iter=0)
    assert zero.iterations == 0 and np.allclose(zero.vertices, Y, rtol=0, atol=1e-12)


def test_field_reproduces_vertices_and_carries_to_full_resolution() -> None:
    sag = 5.0
    full = bent_plate(59, 39, sag)
    ij = np.arange(full.shape[0]).reshape(39, 59)[::2, ::2].ravel()   # decimated scan: 30 x 20
    dec = full[ij]
    X = plate(31, 21)
    res = nonrigid_cpd(dec, X)
    # at the moving points the field reproduces the registered points
    assert np.abs(res.field.apply(dec) - res.vertices).max() < 1e-8
    assert np.abs(dec + res.field(dec) - res.vertices).max() < 1e-8
    # carried to the full-resolution scan it flattens it too
    moved = res.field.apply(full)
    assert np.abs(moved[:, 2]).max() < 0.05 * sag
    # and the registration of the full scan's decimated vertices is consistent
    assert np.abs(moved[ij] - res.vertices).max() < 1e-8
    # the field crosses process boundaries (the search pickles it back from its workers)
    again = pickle.loads(pickle.dumps(res.field))
    assert np.array_equal(again(full), res.field(full))


def test_sigma2_floor_stops() -> None:
    B = plate(12, 9)
    B[:, 2] = 0.01 * B[:, 0] ** 2 / 150.0
    res = nonrigid_cpd(B, B, w=0.0, max_iter=500)
    assert res.stop_reason == "sigma2_floor" and res.sigma2 == SIGMA2_FLOOR and res.iterations < 500
    assert np.abs(res.vertices - B).max() < 1e-3


def test_bad_settings_raise_input_error() -> None:
    Y, X = small_case()
    cases = [
        (dict(w=1.0), "w"), (dict(w=-0.1), "w"), (dict(w=float("nan")), "w"),
        (dict(lam=0.0), "lambda"), (dict(lam=-1.0), "lambda"), (dict(lam=float("inf")), "lambda"),
        (dict(beta=0.0), "beta"), (dict(beta=-2.0), "beta"),
        (dict(max_iter=-1), "max_iter"), (dict(max_iter=2.5), "max_iter"), (dict(tol=-1e-3), "tol"),
        (dict(rank=0), "rank"),
    ]
    for kw, word in cases:
        with pytest.raises(InputError, match=word):
            nonrigid_cpd(Y, X, **kw)
    bad = Y.copy()
    bad[5, 1] = np.nan
    with pytest.raises(InputError, match="moving.*NaN"):
        nonrigid_cpd(bad, X)
    with pytest.raises(InputError, match="fixed.*NaN"):
        nonrigid_cpd(Y, np.where(np.arange(len(X))[:, None] == 2, np.inf, X))
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        nonrigid_cpd(Y[:, :2], X)
    with pytest.raises(InputError, match="coincide"):
        nonrigid_cpd(Y, np.ones((10, 3)))


def test_accepts_meshes() -> None:
    Y, X = small_case()
    a = nonrigid_cpd(Y, X, max_iter=5, tol=0.0)
    b = nonrigid_cpd(Mesh(Y, np.zeros((0, 3))), Mesh(X, np.zeros((0, 3))), max_iter=5, tol=0.0)
    assert np.array_equal(a.vertices, b.vertices)


# --------------------------------------------------------------------------- kernel
def test_kernel_factorization_accuracy() -> None:
    Y, X = small_case()
    Yn = Normalization.from_fixed(X).forward(Y)
    beta = 0.5
    G = np.exp(-((Yn[:, None, :] - Yn[None, :, :]) ** 2).sum(-1) / (2 * beta ** 2))
    for tol in (1e-3, 1e-6, 1e-10):
        k = KernelFactorization.compute(Yn, beta, tol=tol)
        R = G - k.U @ k.U.T
        assert np.trace(R) / len(Yn) == pytest.approx(k.trace_rel_error, rel=1e-6, abs=1e-14)
        assert k.trace_rel_error <= tol
        assert np.linalg.eigvalsh(R).min() > -1e-10          # PSD residual ...
        assert np.linalg.eigvalsh(R).max() <= k.residual_trace + 1e-12   # ... bounded by its trace
        assert k.rel_error == pytest.approx(np.linalg.norm(R) / np.linalg.norm(G), rel=1e-6, abs=1e-14)
        # the extension reproduces U at the points
        ext = np.exp(-((Yn[:, None, :] - k.centers[None]) ** 2).sum(-1) / (2 * beta ** 2)) @ k.E
        assert np.abs(ext - k.U).max() < 1e-8
    coarse = KernelFactorization.compute(Yn, beta, tol=1e-3)
    fine = coarse.refine(1e-10)
    direct = KernelFactorization.compute(Yn, beta, tol=1e-10)
    assert fine.rank > coarse.rank and np.array_equal(fine.pivots, direct.pivots)
    assert np.allclose(fine.U, direct.U, atol=1e-12)
    capped = KernelFactorization.compute(Yn, beta, tol=0.0, max_rank=7)
    assert capped.rank == 7 and capped.saturated and capped.trace_rel_error > 1e-6


def test_kernel_reuse_and_mismatch() -> None:
    Y, X = small_case()
    k = kernel_for(Y, X, 2.0)
    a = nonrigid_cpd(Y, X, beta=2.0, max_iter=20, tol=0.0)
    b = nonrigid_cpd(Y, X, beta=2.0, max_iter=20, tol=0.0, kernel=k)
    assert np.array_equal(a.vertices, b.vertices)
    # the (possibly refined) kernel of a run can be reused for another lambda
    c = nonrigid_cpd(Y, X, lam=5.0, beta=2.0, max_iter=20, tol=0.0, kernel=b.kernel)
    assert c.kernel.rank >= b.kernel.rank
    with pytest.raises(InputError, match="kernel"):
        nonrigid_cpd(Y, X, beta=1.0, kernel=k)
    with pytest.raises(InputError, match="kernel"):
        nonrigid_cpd(Y + 1.0, X, beta=2.0, kernel=k)


def test_kernel_leak_control() -> None:
    """Without refinement the truncated kernel drifts from exact CPD; with it, it does not."""
    Y, X = small_case()
    norm = Normalization.from_fixed(X)
    reg = DeformableRegistration(X=norm.forward(X), Y=norm.forward(Y), alpha=2.0, beta=2.0, w=0.1,
                                 max_iterations=30, tolerance=0.0)
    TY, _ = reg.register()
    ref = norm.inverse(TY)
    loose = nonrigid_cpd(Y, X, max_iter=30, tol=0.0, kernel_leak=None)
    tight = nonrigid_cpd(Y, X, max_iter=30, tol=0.0)
    err_loose = np.abs(loose.vertices - ref).max()
    err_tight = np.abs(tight.vertices - ref).max()
    assert loose.kernel_leak > 1e-2 and tight.kernel_leak <= 1e-4
    assert tight.kernel_rank > loose.kernel_rank
    assert err_tight < 0.01 * err_loose and err_tight < 0.01   # mm


def test_truncated_estep_matches_dense() -> None:
    Y, X = small_case()
    sparse = nonrigid_cpd(Y, X, max_iter=100, tol=0.0)
    dense = nonrigid_cpd(Y, X, max_iter=100, tol=0.0, truncation=None)
    assert sparse.sparse_iterations > 20 and dense.sparse_iterations == 0
    assert np.abs(sparse.vertices - dense.vertices).max() < 1e-4    # mm
    assert sparse.sigma2 == pytest.approx(dense.sigma2, rel=1e-6)


def _estep_reference(T: np.ndarray, X: np.ndarray, sigma2: float, c: float):
    """P1, Pt1, PX, sum log den straight from the definition (log-sum-exp, no clipping)."""
    from scipy.special import logsumexp

    E = -((T[:, None, :] - X[None, :, :]) ** 2).sum(axis=2) / (2.0 * sigma2)     # (M, N)
    logden = logsumexp(np.vstack([E, np.full((1, len(X)), math.log(c))]), axis=0)
    P = np.exp(E - logden)
    return P.sum(axis=1), P.sum(axis=0), P @ X, float(logden.sum())


@pytest.mark.parametrize("sigma2", [1.0, 0.05, 1e-3, 1e-5])
def test_estep_chunks_threads_truncation_and_underflow(monkeypatch: pytest.MonkeyPatch, sigma2: float) -> None:
    """Small chunks (many compact ones), 1 or 2 threads, truncated or not, down to
    sigma2 where most exponents fall below exp()'s underflow range; the compiled
    tiles (each entry to ~1e-11, every sum in float64)."""
    monkeypatch.setattr(estep_mod, "_CHUNK_ENTRIES", 300 * 24)   # 24 columns per chunk
    monkeypatch.setattr(estep_mod, "_ROW_BLOCK", 16)             # 19 row blocks
    Y, X = small_case()
    norm = Normalization.from_fixed(X)
    T, Xn = norm.forward(Y), norm.forward(X)
    c = estep_mod._outlier_c(sigma2, 0.1, len(T), len(Xn))
    ref = _estep_reference(T, Xn, sigma2, c)
    results = []
    for truncation in (None, 1e-6):
        for threads in (1, 2):
            with estep_mod._chunk_pool(threads) as pool:
                es = estep_mod._EStep(Xn, len(T), truncation, pool)
                assert es.nb == 24 and len(es.starts) == 9
                r = es._radius(sigma2, c)
                Tp = es._sorted_rows(T)
                out = es._dense(Tp, sigma2, c, es._tiles(Tp, r, 1.0 / sigma2))
            results.append(out)
            rel = 1e-6 if truncation is not None else 1e-10
            for got, want in zip(out[:3], ref[:3]):
                np.testing.assert_allclose(got, want, rtol=rel, atol=rel * np.abs(want).max())
            assert out[3] == pytest.approx(ref[3], rel=1e-10)
        if truncation is not None and sigma2 <= 1e-3:
            assert es.dense_fraction[-1] < 0.5      # far chunks were skipped
    # the thread count never changes a bit
    for a, b in ((results[0], results[1]), (results[2], results[3])):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_sparse_pair_list_is_reused_only_while_it_covers_every_pair() -> None:
    Y, X = small_case()
    norm = Normalization.from_fixed(X)
    T, Xn = norm.forward(Y), norm.forward(X)
    sigma2 = 2e-3
    c = estep_mod._outlier_c(sigma2, 0.1, len(T), len(Xn))
    es = estep_mod._EStep(Xn, len(T), 1e-6)
    r = es._radius(sigma2, c)
    es._sparse(T, sigma2, c, r)
    kept = es._pairs
    assert 5 * len(T) < len(kept[2]) < 0.5 * len(T) * len(Xn)    # a real neighbourhood, not all pairs
    pad = (estep_mod._PAIR_PADDING - 1.0) * r
    rng = np.random.default_rng(5)
    for step, reused in ((0.3 * pad, True), (1.5 * pad, False)):
        T2 = T + step * rng.choice([-1.0, 1.0], size=T.shape) / math.sqrt(3.0)   # every point moves `step`
        got = es._sparse(T2, sigma2, c, r)
        assert (es._pairs is kept) == reused
        want = estep_mod._EStep(Xn, len(T), 1e-6)._sparse(T2, sigma2, c, r)       # a fresh list
        ref = _estep_reference(T2, Xn, sigma2, c)
        for g, w_, e in zip(got[:3], want[:3], ref[:3]):
            np.testing.assert_allclose(g, w_, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(g, e, rtol=1e-6, atol=1e-6 * np.abs(e).max())
        kept = es._pairs


def test_compact_order_is_a_permutation_of_compact_runs() -> None:
    rng = np.random.default_rng(3)
    X = plate(40, 30)[rng.permutation(1200)]
    order = estep_mod._compact_order(X, 50)
    assert np.array_equal(np.sort(order), np.arange(len(X)))

    def mean_box_area(P: np.ndarray) -> float:
        ext = [np.ptp(P[j:j + 50], axis=0) for j in range(0, len(P), 50)]
        return float(np.mean([e[0] * e[1] for e in ext]))

    # 24 runs of 50 tile the 300 x 200 plate: each about 1/24 of it
    assert mean_box_area(X[order]) < 2.0 * 300 * 200 / 24 < 0.2 * mean_box_area(X)
    assert np.array_equal(order, estep_mod._compact_order(X, 50))


def test_threads_give_bit_identical_registrations(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(estep_mod, "_CHUNK_ENTRIES", 300 * 24)
    monkeypatch.setattr(estep_mod, "_ROW_BLOCK", 16)
    Y, X = small_case()
    one = nonrigid_cpd(Y, X, max_iter=60, tol=0.0, threads=1)
    two = nonrigid_cpd(Y, X, max_iter=60, tol=0.0, threads=2)
    assert one.sparse_iterations > 0                      # both E-step paths were used
    assert np.array_equal(one.vertices, two.vertices) and one.objective == two.objective
    # a narrow kernel: rank past the M-step's split into two row halves
    one = nonrigid_cpd(Y, X, beta=0.3, max_iter=30, tol=0.0, threads=1)
    two = nonrigid_cpd(Y, X, beta=0.3, max_iter=30, tol=0.0, threads=2)
    assert one.kernel_rank >= kernel_mod._SPLIT_RANK
    assert np.array_equal(one.vertices, two.vertices) and one.objective == two.objective
    with pytest.raises(InputError, match="threads"):
        nonrigid_cpd(Y, X, threads=0)


def test_w_zero_and_tiny_w_with_far_point_match_pycpd() -> None:
    """w = 0 / w = 1e-40 (outlier constant ~0: the underflow-safe shifted E-step) with a far CAD point."""
    Y, X = small_case()
    Xf = np.vstack([X, [[0.0, 0.0, 400.0]]])
    norm = Normalization.from_fixed(Xf)
    for w in (0.0, 1e-40):
        res = nonrigid_cpd(Y, Xf, w=w, max_iter=30, tol=0.0)
        assert np.all(np.isfinite(res.vertices)) and all(math.isfinite(v) for v in res.objective)
        reg = DeformableRegistration(X=norm.forward(Xf), Y=norm.forward(Y), alpha=2.0, beta=2.0, w=w,
                                     max_iterations=30, tolerance=0.0)
        TY, _ = reg.register()
        assert np.abs(norm.forward(res.vertices) - TY).max() < 1e-4
    # with w = 0 the far point must be explained and drags the scan up; with a tiny w it is an outlier
    assert np.abs(nonrigid_cpd(Y, Xf, w=0.0, max_iter=30, tol=0.0).vertices[:, 2]).max() > 5.0
    assert np.abs(nonrigid_cpd(Y, Xf, w=1e-40, max_iter=30, tol=0.0).vertices[:, 2]).max() < 1.0


def test_nonfinite_update_raises_convergence_error(monkeypatch: pytest.MonkeyPatch) -> None:
    Y, X = small_case()
    monkeypatch.setattr(cpd_mod, "_sigma2_update", lambda *a, **k: float("nan"))
    with pytest.raises(ConvergenceError):
        nonrigid_cpd(Y, X, max_iter=5)


def test_normalization() -> None:
    Y, X = small_case()
    n = Normalization.from_fixed(X)
    Xn = n.forward(X)
    assert np.allclose(Xn.mean(axis=0), 0.0, atol=1e-12)
    assert math.sqrt((Xn ** 2).sum(axis=1).mean()) == pytest.approx(1.0)
    assert np.allclose(n.inverse(n.forward(Y)), Y, atol=1e-12)
    res = nonrigid_cpd(Y, X, max_iter=3, tol=0.0)
    assert res.normalization is not None and np.array_equal(res.normalization.c, n.c)


def test_registrar_not_prepared_raises() -> None:
    reg = CPDRegistrar()
    with pytest.raises(NotPreparedError, match="prepare"):
        reg.register({"lam": 2.0, "beta": 2.0})
    with pytest.raises(RuntimeError):      # NotPreparedError is also a RuntimeError
        reg.kernel(2.0)


def test_estep_cache_shares_the_first_estep_and_changes_no_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs sharing an EStepCache (CAD side, row order, memoised first E-step) give the bits
    of runs without it, for any thread count and any thread budget."""
    monkeypatch.setattr(estep_mod, "_CHUNK_ENTRIES", 300 * 24)   # many chunks: the thread pool really splits
    monkeypatch.setattr(estep_mod, "_ROW_BLOCK", 16)
    Y, X = small_case()
    cache = cpd_mod.estep_cache_for(Y, X, w=0.1)
    assert len(cache._first) == 1                                # primed: the first E-step of w = 0.1
    (e0, _frac), = cache._first.values()
    assert not e0.P1.flags.writeable                             # shared by every run: read-only
    calls = []

    def budget() -> int:                                         # alternates 1 and 2 threads
        calls.append(1)
        return 1 + len(calls) % 2

    for lam, beta in ((2.0, 2.0), (50.0, 0.3)):
        plain = nonrigid_cpd(Y, X, lam=lam, beta=beta, max_iter=50, tol=0.0)
        for threads, tb in ((1, None), (2, None), (2, budget)):
            got = nonrigid_cpd(Y, X, lam=lam, beta=beta, max_iter=50, tol=0.0, estep_cache=cache,
                               threads=threads, thread_budget=tb)
            assert np.array_equal(got.vertices, plain.vertices)
            assert got.objective == plain.objective and got.sigma2 == plain.sigma2
            assert got.sparse_iterations == plain.sparse_iterations > 0
    assert len(calls) == 2 * 50                                  # asked before every iteration
    assert len(cache._first) == 1                                # every run hit the memo
    # another w misses the memo, computes its own first E-step and remembers it
    a = nonrigid_cpd(Y, X, w=0.2, max_iter=20, tol=0.0, estep_cache=cache)
    b = nonrigid_cpd(Y, X, w=0.2, max_iter=20, tol=0.0)
    assert np.array_equal(a.vertices, b.vertices) and len(cache._first) == 2
    # the memoised first E-step is the E-step itself
    norm = Normalization.from_fixed(X)
    T, Xn = norm.forward(Y), norm.forward(X)
    s2 = cpd_mod._sigma2_init(Xn, T)
    c0 = estep_mod._outlier_c(s2, 0.1, len(T), len(Xn))
    fresh = estep_mod._EStep(Xn, len(T), cpd_mod.DEFAULT_TRUNCATION)(T, s2, c0)
    assert all(np.array_equal(x, y) for x, y in zip(fresh[:3], e0[:3])) and fresh[3] == e0[3]
    with pytest.raises(InputError, match="estep_cache"):
        nonrigid_cpd(Y + 1.0, X, max_iter=2, estep_cache=cache)
    with pytest.raises(InputError, match="estep_cache"):
        nonrigid_cpd(Y, X, max_iter=2, estep_cache="not a cache")


def test_registrar_shares_its_estep_cache_and_budget_changes_nothing() -> None:
    Y, X = small_case()
    scan, cad = Mesh(Y, np.zeros((0, 3), dtype=np.int64)), Mesh(X, np.zeros((0, 3), dtype=np.int64))
    reg = CPDRegistrar()
    reg.prepare(scan, cad, None)
    assert reg._estep_cache is not None and len(reg._estep_cache._first) == 1
    plain = nonrigid_cpd(Y, X, lam=3.0, beta=1.0)
    for kw in ({}, {"threads": 2}, {"threads": 2, "thread_budget": lambda: 2}):
        out = reg.register({"lam": 3.0, "beta": 1.0}, **kw)
        assert np.array_equal(out.vertices, plain.vertices) and out.iterations == plain.iterations


def _plate_mesh(nx: int, ny: int, sag: float = 0.0) -> Mesh:
    """Triangulated 300 x 200 mm plate (bent along x by ``sag``)."""
    v = bent_plate(nx, ny, sag) if sag else plate(nx, ny)
    k = np.arange(nx * ny).reshape(ny, nx)[:-1, :-1].ravel()
    f = np.r_[np.c_[k, k + 1, k + nx + 1], np.c_[k, k + nx + 1, k + nx]]
    return Mesh(v, f)


class _BudgetField:
    """A picklable field that keeps the thread budget a registration saw at its end."""

    def __init__(self, threads: int, budget: int) -> None:
        self.threads, self.budget = threads, budget
        self.pid = os.getpid()

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return np.zeros_like(points)


class _BudgetCPD(CPDRegistrar):
    def register(self, params, *, progress=None, cancel=None, threads=1, thread_budget=None):
        out = super().register(params, progress=progress, cancel=cancel, threads=threads,
                               thread_budget=thread_budget)
        out.field = _BudgetField(threads, 0 if thread_budget is None else thread_budget())
        return out


def test_search_gives_a_straggler_the_idle_cores_and_the_same_results() -> None:
    """In the search, a CPD job gets every worker's threads with a budget that rises to all
    of them once it runs alone; one worker or two, the evaluations are identical."""
    from bofr_core.proximity import SurfaceQuery
    from bofr_core.search import SearchSettings, run_search
    from bofr_core.search._pool import _IdleCores
    import multiprocessing

    pending = multiprocessing.get_context("fork").Value("i", 4)
    budget = _IdleCores(pending, 2)
    assert budget() == 1
    pending.value = 2
    assert budget() == 1
    pending.value = 1
    assert budget() == 2
    scan, cad = _plate_mesh(16, 11, sag=4.0), _plate_mesh(12, 9)
    cq = SurfaceQuery(cad)
    runs = []
    for workers in (1, 2):
        reg = _BudgetCPD(max_iter=40)
        reg.prepare(scan, cad, cq)
        runs.append(run_search(reg, scan, cad, SearchSettings(method="bofr2", budget=9, workers=workers,
                                                              block_size=4, model_search=False), cad_query=cq))
    one, two = runs
    assert [e.params for e in one.evaluations] == [e.params for e in two.evaluations]
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(one.evaluations, two.evaluations))
    assert {e.field.budget for e in one.evaluations} == {0}            # one process: no budget
    assert {e.field.threads for e in two.evaluations} == {2}           # the pool is always there ...
    assert {e.field.budget for e in two.evaluations} == {1, 2}         # ... and used only when alone
    # A process per job of a block (block_size 4), the threads counted by cores (2).
    assert len({e.field.pid for e in two.evaluations}) >= 3
