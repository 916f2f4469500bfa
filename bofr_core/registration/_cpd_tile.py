"""CPD E-step tiles, compiled
============================

The entries ``exp(-|x - t|^2 / (2 sigma^2))`` of a dense E-step tile and
their sums, in compiled loops (numba), and the sparse E-step's sums over its
pair list. The numpy path took seven passes over each tile (the exponents'
GEMM, two casts, a clip, a float32 ``exp``, two BLAS sums): 3.9 ns per entry
on the 2-core AMD EPYC VM; these loops take 2.2 ns
(benchmarks/cpd_estep_tiles.py), with entries accurate to 1e-11 where the
float32 ``exp`` gave 1e-7. Every sum is taken in a fixed order, so no bit
depends on the thread count or on BLAS.

The exponents come in base 2 (the caller folds ``log2(e)`` into the
coordinates, which saves a multiply per entry): ``2^y = 2^k 2^f`` with ``k``
the nearest integer (rounded by adding 1.5 * 2^52) and ``|f| <= 1/2``; ``2^f``
is the degree-9 Taylor polynomial of ``exp(f ln 2)`` in Estrin's scheme
(truncation error ``0.347^10 / 10! < 7e-12`` relative; 9e-12 measured
including rounding), and ``2^k`` is built in the exponent bits. Every
multiply-add is an explicit fused multiply-add, so the vectorised body and
its scalar remainder round alike: an entry's bits do not depend on its place
in the tile. Measurements: docs/registration-cpd.md ("Speed").
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["tile_sums", "add_columns", "pair_sums", "EXPONENT_FLOOR", "LOG2E"]

#: Natural exponents are clipped here: exp(-700) ~ 1e-304 is zero against any
#: denominator the E-step forms (>= its outlier constant c > 1e-30), and 2^k
#: stays a normal double (k >= -1010).
EXPONENT_FLOOR = -700.0
#: log2(e): natural exponents times this are the kernels' base-2 exponents.
LOG2E = 1.4426950408889634

_FLOOR2 = EXPONENT_FLOOR * LOG2E
_ROUND = 6755399441055744.0               # 1.5 * 2^52: adding it rounds to an integer held in the low bits


def _jit(**options):
    """``numba.njit(cache=True, **options)``, without the cache where numba cannot keep one.

    numba caches beside the source file or in the user's cache directory, and
    refuses (RuntimeError, at decoration) when the source file is not there,
    as in a frozen application; the kernels are then compiled in each process
    (~1.5 s) instead of failing to import.
    """
    def decorate(fn):
        try:
            return njit(cache=True, **options)(fn)
        except RuntimeError:
            return njit(cache=False, **options)(fn)
    return decorate


@intrinsic
def _fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (LLVM's ``llvm.fma``; vectorises to vfmadd)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        f64 = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f64], ir.FunctionType(f64, [f64, f64, f64]))
        return builder.call(fn, args)

    return sig, codegen


@intrinsic
def _bits(typingctx, x):
    """The bits of a float64 as an int64."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def _float(typingctx, x):
    """The float64 with the bits of an int64."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


_LN2 = 0.6931471805599453
_C = [_LN2 ** n / float(np.prod(np.arange(1, n + 1))) for n in range(10)]   # (ln 2)^n / n!
_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9 = _C


@_jit(inline="always")
def _exp2(y):   # pragma: no cover - compiled
    """2^y for float64 ``y`` in [_FLOOR2, ~0] (see the module docstring)."""
    y = _FLOOR2 if y < _FLOOR2 else y   # a NaN stays NaN (the EM driver's divergence test sees it)
    r = y + _ROUND
    f = y - (r - _ROUND)          # exact (Sterbenz): |f| <= 1/2
    f2 = f * f
    f4 = f2 * f2
    p = _fma(f4, _fma(f2, _fma(f, _C7, _C6), _fma(f, _C5, _C4)), _fma(f2, _fma(f, _C3, _C2), _fma(f, _C1, _C0)))
    return _fma(f4 * f4, _fma(f, _C9, _C8), p) * _float((_bits(r) + 1023) << 52)


_BLOCK = 512    # rows per block of the tile's sums: four rows of Z (16 KB) stay in L1


@_jit(nogil=True, boundscheck=False, error_model="numpy")
def _tile_sums(T, X, XR, c, A, Z, pt1, logd):   # pragma: no cover - compiled
    n = T.shape[1]
    w = X.shape[0]
    t0, t1, t2, t3 = T[0], T[1], T[2], T[3]
    W = np.empty((w, 4))
    for j in range(w):
        a0, a1, a2, a3 = X[j, 0], X[j, 1], X[j, 2], X[j, 3]
        row = A[j]
        for m in range(n):
            row[m] = _exp2(_fma(t0[m], a0, _fma(t1[m], a1, _fma(t2[m], a2, t3[m] + a3))))
        # se_j in eight interleaved partial sums (a fixed order that vectorises).
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
        m = 0
        while m + 8 <= n:
            s0 += row[m]
            s1 += row[m + 1]
            s2 += row[m + 2]
            s3 += row[m + 3]
            s4 += row[m + 4]
            s5 += row[m + 5]
            s6 += row[m + 6]
            s7 += row[m + 7]
            m += 8
        while m < n:
            s0 += row[m]
            m += 1
        se = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
        den = se + c
        rr = 1.0 / den
        pt1[j] = se * rr
        logd[j] = np.log(den)
        for q in range(4):
            W[j, q] = XR[j, q] * rr
    # Z[q, m] = sum_j A[j, m] W[j, q], rows in blocks so that Z's block stays in L1.
    for b0 in range(0, n, _BLOCK):
        b1 = min(n, b0 + _BLOCK)
        z0, z1, z2, z3 = Z[0, b0:b1], Z[1, b0:b1], Z[2, b0:b1], Z[3, b0:b1]
        for m in range(b1 - b0):
            z0[m] = 0.0
            z1[m] = 0.0
            z2[m] = 0.0
            z3[m] = 0.0
        for j in range(w):
            a = A[j, b0:b1]
            w0, w1, w2, w3 = W[j, 0], W[j, 1], W[j, 2], W[j, 3]
            for m in range(b1 - b0):
                v = a[m]
                z0[m] = _fma(v, w0, z0[m])
                z1[m] = _fma(v, w1, z1[m])
                z2[m] = _fma(v, w2, z2[m])
                z3[m] = _fma(v, w3, z3[m])


@_jit(nogil=True, boundscheck=False, error_model="numpy")
def _add_columns(Z4, rows, Z):   # pragma: no cover - compiled
    for q in range(Z4.shape[0]):
        zq = Z4[q]
        sq = Z[q]
        for r in range(rows.shape[0]):
            zq[rows[r]] += sq[r]


@_jit(nogil=True, boundscheck=False, error_model="numpy")
def _pair_sums(T, i, j, Xj, k, r2, c, se, P1, PX, e):   # pragma: no cover - compiled
    # Pass 1: the pairs' exponentials (zero beyond r) and se, summed in pair order.
    for q in range(i.shape[0]):
        t = T[i[q]]
        x = Xj[q]
        d0 = t[0] - x[0]
        d1 = t[1] - x[1]
        d2 = t[2] - x[2]
        dd = _fma(d0, d0, _fma(d1, d1, d2 * d2))
        v = _exp2(-0.5 * k * dd) if dd <= r2 else 0.0
        e[q] = v
        se[j[q]] += v
    rr = np.empty(se.shape[0])
    for n in range(se.shape[0]):
        rr[n] = 1.0 / (se[n] + c)
    # Pass 2: each pair's responsibility e rr_j into P1 and PX, in pair order.
    for q in range(i.shape[0]):
        p = e[q] * rr[j[q]]
        a = i[q]
        x = Xj[q]
        P1[a] += p
        PX[a, 0] += p * x[0]
        PX[a, 1] += p * x[1]
        PX[a, 2] += p * x[2]


def add_columns(Z4: np.ndarray, rows: np.ndarray, Z: np.ndarray) -> None:
    """``Z4[:, rows] += Z`` in place (``rows`` distinct; 20x numpy's fancy indexing).

    Parameters
    ----------
    Z4 : ndarray, shape (q, M), float64, C-contiguous
    rows : ndarray, shape (n,), intp, distinct
    Z : ndarray, shape (q, n), float64, C-contiguous
    """
    _add_columns(Z4, rows, Z)


def tile_sums(T: np.ndarray, X: np.ndarray, XR: np.ndarray, c: float, A: np.ndarray, Z: np.ndarray,
              pt1: np.ndarray, logd: np.ndarray) -> None:
    """One dense E-step tile: its entries, their sums over the moving points, and ``Z = A^T W``.

    ``A[j, m] = 2^(T[:3, m] . X[j, :3] + T[3, m] + X[j, 3])`` (base-2
    exponents, clipped at ``EXPONENT_FLOOR * LOG2E``), i.e.
    ``exp(-|x_j - t_m|^2 / (2 sigma2))`` for the arguments below;
    ``den_j = sum_m A[j, m] + c``; ``W[j] = XR[j] / den_j``;
    ``Z[:, m] = sum_j A[j, m] W[j]``. Every sum in a fixed order.

    Parameters
    ----------
    T : ndarray, shape (4, n), C-contiguous
        ``LOG2E [t / sigma2; -|t|^2 / (2 sigma2)]`` of the tile's moving points.
    X : ndarray, shape (w, 4), C-contiguous
        ``[x, -LOG2E |x|^2 / (2 sigma2)]`` of its fixed points.
    XR : ndarray, shape (w, 4)
        ``[1, x]`` of its fixed points.
    c : float
        The outlier constant (> 0).
    A : ndarray, shape (w, n), C-contiguous
        Scratch; receives the entries.
    Z : ndarray, shape (4, n), C-contiguous
        Receives ``[P1; PX^T]`` of the tile.
    pt1, logd : ndarray, shape (w,)
        Receive ``se_j / den_j`` and ``log(den_j)``.
    """
    _tile_sums(T, X, XR, c, A, Z, pt1, logd)


def pair_sums(T: np.ndarray, i: np.ndarray, j: np.ndarray, Xj: np.ndarray, sigma2: float, r: float, c: float,
              M: int, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sparse E-step's sums over a pair list, entries beyond ``r`` exactly zero.

    Parameters
    ----------
    T : ndarray, shape (M, 3)
        Moving points, normalised.
    i, j : ndarray, shape (p,), intp
        Moving and fixed index of each pair.
    Xj : ndarray, shape (p, 3)
        The fixed point of each pair.
    sigma2, r, c : float
        GMM variance, truncation radius, outlier constant (> 0).
    M, N : int
        Numbers of moving and fixed points.

    Returns
    -------
    se : ndarray, shape (N,)
        ``sum_m exp(-|x_n - t_m|^2 / (2 sigma2))`` over the pairs within ``r``.
    P1 : ndarray, shape (M,)
    PX : ndarray, shape (M, 3)
    e : ndarray, shape (p,)
        The pairs' exponentials.
    """
    se = np.zeros(N)
    P1 = np.zeros(M)
    PX = np.zeros((M, 3))
    e = np.empty(len(i))
    _pair_sums(np.ascontiguousarray(T, dtype=np.float64), i, j, Xj, LOG2E / sigma2, r * r, c, se, P1, PX, e)
    return se, P1, PX, e
