"""CPD kernel
==========

The low-rank Gaussian kernel of nonrigid CPD: :class:`KernelFactorization`
(greedy pivoted Cholesky, refinable), its measured error, the leak control
and the Woodbury solve of the M-step. See docs/registration-cpd.md.
"""
from __future__ import annotations

import hashlib
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from typing import Optional

import numpy as np
import scipy.linalg as sla

from ..errors import ConvergenceError
from ..progress import CancelToken, check
from ._cpd_common import _as_points, _blas_threads, _check_int, _check_real

#: Default bound on the neglected kernel trace, relative to trace(G) = M.
DEFAULT_KERNEL_TOL = 1e-6
#: Default cap on the kernel rank K (per-iteration cost is O(M K^2)).
DEFAULT_MAX_RANK = 1000
#: Default bound on the kernel "leak" (see :func:`refine_for_leak`); refine above it.
DEFAULT_KERNEL_LEAK = 1e-4
_KERNEL_TOL_FLOOR = 1e-13         # residual traces below this are rounding noise
_SPLIT_RANK = 96                  # from this kernel rank the M-step products are split in two row halves


def _sqdist(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Squared distances (len(A), len(B)), clipped at 0 (expansion rounding)."""
    d2 = (A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * (A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    return d2


def _gauss(A: np.ndarray, B: np.ndarray, beta: float) -> np.ndarray:
    """Gaussian kernel block exp(-|a - b|^2 / (2 beta^2)), shape (len(A), len(B))."""
    d2 = _sqdist(A, B)
    d2 *= -0.5 / (beta * beta)
    return np.exp(d2, out=d2)


def _row_chunk(n_cols: int, budget_bytes: int = 4 << 20) -> int:
    return max(1, int(budget_bytes // (8 * max(1, n_cols))))


def _fingerprint(points: np.ndarray, beta: float) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(points, dtype=np.float64).tobytes())
    h.update(np.float64(beta).tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class KernelFactorization:
    """Low-rank factor of the CPD Gaussian kernel of one (normalised) point set.

    ``G ~= U U^T`` with ``G_ij = exp(-|y_i - y_j|^2 / (2 beta^2))``, computed by
    greedy pivoted (partial) Cholesky: each step adds the point whose residual
    diagonal ``(G - U U^T)_ii`` is largest, until the residual trace
    ``trace(G - U U^T)`` is at most ``tol * trace(G)`` (``trace(G) = M``) or the
    rank cap is reached. Cost ``O(M K^2)``, no ``M x M`` matrix is formed, and
    it is deterministic (ties go to the lowest index). Because ``G - U U^T`` is
    positive semi-definite, its largest eigenvalue is at most the residual trace,
    which is tracked exactly (:attr:`residual_trace`).

    Partial Cholesky is a Nystroem approximation on the pivots ``p``:
    ``G ~= G(:, p) G(p, p)^-1 G(p, :)``, so the kernel extends to any ``z`` as
    ``G(z, Y) ~= G(z, centers) E U^T`` with ``centers = Y[p]``, ``E = U[p]^-T``,
    exactly reproducing ``U`` at the points themselves.

    A factorisation can be :meth:`refine`-d (more pivots, continuing where it
    stopped); the EM driver does so (:func:`refine_for_leak`) when
    ``lam sigma2`` becomes small enough for the neglected part of ``G`` to matter.

    Attributes
    ----------
    beta : float
        Kernel width, normalised units.
    U : ndarray, shape (M, K)
        The factor, ``G ~= U U^T``.
    pivots : ndarray, shape (K,)
        Indices of the pivot points.
    residual : ndarray, shape (M,)
        Residual diagonal ``diag(G - U U^T)``.
    points : ndarray, shape (M, 3)
        The (normalised) points it was computed for.
    max_rank : int
        Rank cap used.
    fingerprint : str
        Hash of the points and beta.
    seconds : float
        Wall time spent computing it (including refinements).
    """

    beta: float
    U: np.ndarray
    pivots: np.ndarray
    residual: np.ndarray
    points: np.ndarray
    max_rank: int
    fingerprint: str
    seconds: float = 0.0

    # ------------------------------------------------------------ properties
    @property
    def rank(self) -> int:
        """The rank K of the factorisation."""
        return int(self.U.shape[1])

    @property
    def n_points(self) -> int:
        """Number of points M it was computed for."""
        return int(self.U.shape[0])

    @property
    def residual_trace(self) -> float:
        """``trace(G - U U^T)`` (>= its largest eigenvalue)."""
        return float(self.residual.sum())

    @property
    def trace_rel_error(self) -> float:
        """``trace(G - U U^T) / trace(G)``."""
        return self.residual_trace / self.n_points

    @property
    def saturated(self) -> bool:
        """True if no refinement is possible (rank cap reached or residual zero)."""
        return self.rank >= min(self.max_rank, self.n_points) or not self.residual_trace > 0.0

    @cached_property
    def centers(self) -> np.ndarray:
        """Pivot points (normalised), shape (K, 3): the centres of the extension."""
        return np.ascontiguousarray(self.points[self.pivots])

    @cached_property
    def E(self) -> np.ndarray:
        """Extension coefficients ``U[pivots]^-T``, shape (K, K)."""
        Lp = self.U[self.pivots]            # lower triangular by construction
        inv = sla.solve_triangular(Lp, np.eye(self.rank), lower=True)
        return np.ascontiguousarray(inv.T)

    @cached_property
    def rel_error(self) -> float:
        """Measured ``||G - U U^T||_F / ||G||_F`` (exact for M <= 3000, else on 1000 seeded rows)."""
        return _kernel_rel_error(self.points, self.U, self.beta)

    def matches(self, points: np.ndarray, beta: float) -> bool:
        """True if this factorisation was computed for ``points`` (normalised) and ``beta``."""
        return (len(points) == self.n_points and float(beta) == self.beta
                and _fingerprint(points, beta) == self.fingerprint)

    # ------------------------------------------------------------ construction
    @classmethod
    def compute(cls, points: np.ndarray, beta: float, *, tol: float = DEFAULT_KERNEL_TOL,
                max_rank: Optional[int] = None, cancel: Optional[CancelToken] = None) -> "KernelFactorization":
        """Factorise the Gaussian kernel of ``points``.

        Parameters
        ----------
        points : ndarray, shape (M, 3)
            Moving points in *normalised* units (``Normalization.forward(scan)``).
        beta : float
            Kernel width in normalised units, > 0.
        tol : float
            Stop when ``trace(G - U U^T) <= tol * M``.
        max_rank : int, optional
            Cap on the rank K (default :data:`DEFAULT_MAX_RANK`); when it is hit
            the achieved error is what the attributes report.
        cancel : CancelToken, optional
            Checked every 64 pivots.
        """
        Y = _as_points("points", points)
        beta = _check_real("beta", beta, 0.0)
        max_rank = DEFAULT_MAX_RANK if max_rank is None else _check_int("rank", max_rank, 1)
        M = len(Y)
        empty = cls(beta=beta, U=np.zeros((M, 0)), pivots=np.zeros(0, dtype=np.int64),
                    residual=np.ones(M), points=Y, max_rank=max_rank,
                    fingerprint=_fingerprint(Y, beta), seconds=0.0)
        return empty.refine(tol, cancel=cancel)

    def refine(self, tol: float, *, cancel: Optional[CancelToken] = None) -> "KernelFactorization":
        """Continue the pivoted Cholesky until ``trace(G - U U^T) <= tol * M`` (or the cap).

        Returns a new factorisation (``self`` if nothing needed to be done).
        """
        tol = _check_real("kernel tol", tol, 0.0, lo_open=False)
        t0 = time.perf_counter()
        Y, M, beta = self.points, self.n_points, self.beta
        kmax = min(self.max_rank, M)
        k = self.rank
        d = self.residual.copy()
        target = tol * M
        if k >= kmax or d.sum() <= target:
            return self
        piv = list(self.pivots.tolist())
        with _blas_threads(1):  # one small gemv per pivot: threads only add overhead
            L, k = self._pivot(self.U, d, piv, kmax, target, -0.5 / (beta * beta), cancel)
        return KernelFactorization(beta=beta, U=np.ascontiguousarray(L[:, :k]),
                                   pivots=np.asarray(piv, dtype=np.int64), residual=d, points=Y,
                                   max_rank=self.max_rank, fingerprint=self.fingerprint,
                                   seconds=self.seconds + time.perf_counter() - t0)

    def _pivot(self, U: np.ndarray, d: np.ndarray, piv: list, kmax: int, target: float,
               inv2b2: float, cancel: Optional[CancelToken]) -> tuple[np.ndarray, int]:
        """Pivoted Cholesky steps on ``d`` (modified in place) and ``piv`` (appended)."""
        Y = self.points
        M, k = U.shape
        L = np.zeros((M, min(kmax, max(2 * k, k + 64))))
        L[:, :k] = U
        while k < kmax and d.sum() > target:
            if k == L.shape[1]:  # grow the column capacity geometrically
                L2 = np.zeros((M, min(kmax, 2 * k)))
                L2[:, :k] = L
                L = L2
            if k % 64 == 0:
                check(cancel)
            p = int(np.argmax(d))
            dp = d[p]
            if not dp > 0.0:
                break
            g = ((Y - Y[p]) ** 2).sum(axis=1)
            g *= inv2b2
            np.exp(g, out=g)
            if k:
                g -= L[:, :k] @ L[p, :k]
            g /= math.sqrt(dp)
            if piv:
                g[piv] = 0.0    # exact in exact arithmetic: keeps U[pivots] triangular
            L[:, k] = g
            d -= g * g
            np.maximum(d, 0.0, out=d)   # rounding can make the residual diagonal slightly negative
            d[p] = 0.0
            piv.append(p)
            k += 1
        return L, k


def _kernel_rel_error(Y: np.ndarray, U: np.ndarray, beta: float) -> float:
    """||G - U U^T||_F / ||G||_F, exact for M <= 3000 else on 1000 seeded rows."""
    M = len(Y)
    rows = np.arange(M) if M <= 3000 else np.sort(np.random.default_rng(0).choice(M, 1000, replace=False))
    err2 = 0.0
    ref2 = 0.0
    step = _row_chunk(M)
    for i0 in range(0, len(rows), step):
        r = rows[i0:i0 + step]
        g = _gauss(Y[r], Y, beta)
        ref2 += float(np.einsum("ij,ij->", g, g))
        g -= U[r] @ U.T
        err2 += float(np.einsum("ij,ij->", g, g))
    return math.sqrt(err2 / ref2) if ref2 > 0 else 0.0



def _normal_equations(U: np.ndarray, Dd: np.ndarray, Db: np.ndarray,
                      pool: Optional[ThreadPoolExecutor]) -> tuple[np.ndarray, np.ndarray]:
    """``U^T diag(Dd) U`` (K, K) and ``U^T Db`` (K, 3) of the M-step.

    Wide kernels (K >= _SPLIT_RANK) are summed over two fixed row halves, which
    the pool (if any) computes at the same time: multi-threaded BLAS would be
    faster still but is not bit-reproducible across thread counts (measured).
    """
    def part(rows: slice) -> tuple[np.ndarray, np.ndarray]:
        Ur = U[rows]
        W = Ur * np.sqrt(Dd[rows])[:, None]
        return W.T @ W, Ur.T @ Db[rows]     # numpy runs A.T @ A as one symmetric rank-k update

    if U.shape[1] < _SPLIT_RANK:
        return part(slice(None))
    h = len(U) // 2
    halves = (slice(0, h), slice(h, None))
    (S0, r0), (S1, r1) = map(part, halves) if pool is None else pool.map(part, halves)
    return S0 + S1, r0 + r1



def woodbury_solve(U: np.ndarray, eye: np.ndarray, P1: np.ndarray, PX: np.ndarray, Y: np.ndarray,
                   a: float, pool: Optional[ThreadPoolExecutor]) -> np.ndarray:
    """The M-step's ``V = U^T W`` by the Woodbury identity, without dividing by ``P1``.

    Solves ``(I + U^T D U) V = U^T Db`` with ``D = diag(P1) / a`` and
    ``Db = (PX - diag(P1) Y) / a``, ``a = lam sigma2``.

    Parameters
    ----------
    U : ndarray, shape (M, K)
        Kernel factor, ``G ~= U U^T``.
    eye : ndarray, shape (K, K)
        The identity (kept by the caller across iterations of one rank).
    P1 : ndarray, shape (M,)
    PX : ndarray, shape (M, 3)
    Y : ndarray, shape (M, 3)
        Moving points (normalised).
    a : float
        ``lam * sigma2``.
    pool : ThreadPoolExecutor or None
        Computes the two row halves of a wide kernel at the same time.

    Returns
    -------
    V : ndarray, shape (K, 3)
        The registered points are ``Y + U V``.
    """
    Dd = P1 / a
    Db = (PX - P1[:, None] * Y) / a
    S, rhs = _normal_equations(U, Dd, Db, pool)
    S += eye
    try:
        return sla.cho_solve(sla.cho_factor(S, lower=True, check_finite=True), rhs)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConvergenceError(f"CPD: the M-step system became singular or non-finite ({exc})") from None


def refine_for_leak(kernel: KernelFactorization, P1: np.ndarray, lam: float, sigma2: float,
                    kernel_leak: Optional[float],
                    cancel: Optional[CancelToken] = None) -> tuple[KernelFactorization, float]:
    """The kernel, refined if its neglected modes could start to matter, and its leak.

    ``leak = trace(G - U U^T) max(P1) / (lam sigma2)`` bounds the
    fraction of its data pull any neglected mode passes in the M-step; above
    ``kernel_leak`` the factor is refined to a tenth of it (up to the rank
    cap). ``kernel_leak=None`` never refines.

    Returns
    -------
    kernel : KernelFactorization
        ``kernel`` itself or its refinement.
    leak : float
        The leak of the returned kernel.
    """
    pmax = float(P1.max())
    leak = kernel.residual_trace * pmax / (lam * sigma2)
    if kernel_leak is not None and leak > kernel_leak and not kernel.saturated:
        new_tol = max(_KERNEL_TOL_FLOOR, 0.1 * kernel_leak * lam * sigma2 / (pmax * kernel.n_points))
        kernel = kernel.refine(new_tol, cancel=cancel)
        leak = kernel.residual_trace * pmax / (lam * sigma2)
    return kernel, leak
