"""Coherent Point Drift registration
==================================

Rigid and nonrigid Coherent Point Drift (CPD, Myronenko & Song, *Point set
registration: coherent point drift*, IEEE TPAMI 32(12), 2010) in the
SCAN -> CAD direction used by BOFR-2 (paper section 2.1): the SCAN vertices
are the GMM centroids (moving set ``Y``, ``M`` points) and the CAD vertices
are the data (fixed set ``X``, ``N`` points).

Normalisation (this is what ``lam`` and ``beta`` mean)
------------------------------------------------------
Both point sets are mapped by ONE similarity ``x' = (x - c) / s`` where ``c``
is the centroid of the fixed (CAD) vertices and ``s`` the RMS distance of the
CAD vertices from ``c`` (:class:`Normalization`). ``beta`` (kernel width),
``sigma2`` and the outlier model are therefore expressed in units of the CAD's
RMS radius, and results are mapped back to millimetres. A single common scale
is used on purpose: a bent scan is smaller in projection than the flat CAD, and
normalising each set by its own scale would invent a stretch.

Nonrigid algorithm (paper Fig. 4, with a low-rank kernel)
---------------------------------------------------------
``T = Y + G W`` with the Gaussian kernel ``G_ij = exp(-|y_i - y_j|^2 / (2 beta^2))``.
Each EM iteration:

* E-step: ``P_mn = exp(-|x_n - t_m|^2/(2 sigma2)) / (sum_k exp(...) + c)`` with the
  outlier constant ``c = (2 pi sigma2)^(D/2) w/(1-w) M/N``; only ``P1 = P 1``,
  ``Pt1 = P^T 1`` and ``PX = P X`` are formed, never ``P`` itself (see
  :class:`_EStep` for the chunked / truncated evaluation).
* M-step: solve ``(G + lam sigma2 diag(P1)^-1) W = diag(P1)^-1 PX - Y`` and
  ``sigma2 = (tr(X^T d(Pt1) X) - 2 tr((PX)^T T) + tr(T^T d(P1) T)) / (Np D)``.

``G`` is replaced by a low-rank factor ``G ~= U U^T`` (``U`` is ``M x K``) from
:class:`KernelFactorization`: greedy pivoted Cholesky, stopped when the
neglected trace ``trace(G - U U^T)`` is below ``kernel_tol`` (default 1e-6) of
``trace(G) = M`` or at the rank cap (default 1000). The neglected part is
positive semi-definite, so its largest eigenvalue ``mu`` is at most that
residual trace. A neglected mode would pass the fraction
``mu / (mu + lam sigma2 / P1)`` of its data pull, so the approximation only
stays faithful while ``lam sigma2`` is large against the residual: before each
M-step the bound ``leak = trace(G - U U^T) max(P1) / (lam sigma2)`` is checked
and the factor is refined (more pivots, continuing where it stopped) when it
exceeds ``kernel_leak`` (default 1e-4). Measured on a 300-point plate after
30 iterations: leak 3e-1 (no refinement) -> 0.35 mm RMS from pycpd's exact
result, leak 1e-3 -> 0.015 mm, leak 1e-4 -> 5e-4 mm. ``CPDResult`` reports the
rank, the measured ``||G - U U^T||_F / ||G||_F`` and the largest leak.
With ``A = lam sigma2 diag(P1)^-1`` the Woodbury identity gives, without ever
dividing by ``P1``::

    D = diag(P1) / (lam sigma2),   Db = (PX - diag(P1) Y) / (lam sigma2)
    (I + U^T D U) V = U^T Db,      W = Db - D U V,      T = Y + U V

(``V = U^T W`` falls out of the same solve), i.e. ``O(M K^2)`` per iteration.

Convergence is tested, as in the authors' reference MATLAB code (cpd_GRBF.m),
on the relative change of the objective
``L = -sum_n log(sum_m exp(-|x_n - t_m|^2/(2 sigma2)) + c) + (D N / 2) log sigma2
+ (lam / 2) tr(W^T G W)`` (the negative log-likelihood up to constants plus
the regulariser), evaluated in each E-step at the current parameters:
stop when ``|L_k - L_{k-1}| / |L_k| < tol``. ``tol = 0`` runs exactly
``max_iter`` iterations. ``sigma2`` is floored at :data:`SIGMA2_FLOOR`
(normalised units; the run stops there) and non-finite values raise
:class:`~bofr_core.errors.ConvergenceError`.

Differences from pycpd 2.0.0 (``pycpd.DeformableRegistration``), which we test against
----------------------------------------------------------------------------------------
* pycpd 2.0.0 has no ``low_rank`` option (the keyword is silently swallowed by
  ``**kwargs``); it always builds the exact dense ``G`` and solves the dense
  ``M x M`` system ``(diag(P1) G + alpha sigma2 I) W = PX - diag(P1) Y`` each
  iteration -- algebraically the paper's equation multiplied by ``diag(P1)``.
* pycpd stops on the absolute change of ``sigma2`` (its objective ``q`` is never
  computed); with ``tolerance=0`` both codes run ``max_iterations``.
* pycpd does no normalisation: feed it ``Normalization.forward`` of both sets.
* pycpd replaces a zero E-step denominator by ``eps`` (matters only for ``w = 0``);
  here, when ``c`` is (numerically) zero, exponents are shifted by their
  per-point maximum instead, which is exact.
* pycpd sets ``sigma2 = tolerance / 10`` when it becomes <= 0; here it is floored
  at :data:`SIGMA2_FLOOR` and the run stops.

Speed
-----
The E-step is one ``M x N`` affinity evaluation done in tiles: the CAD points
in column chunks of about ``3 * 2**16`` entries (~1.5 MB, resident in this
machine's 2 MB L2; measured fastest against 0.5-4 MB), the scan points in row
blocks of 64, both in a compact spatial order (:func:`_compact_order`). Per
chunk, one ``m x 5 @ 5 x n`` product gives the exponents directly, then
``exp`` and one ``m x n @ n x 4`` product for ``P1`` and ``PX``. All of it is
float64: on this machine a float32 exponential was measured *slower* end to
end (the float64 -> float32 cast costs more than the exp saves) and less
accurate. Exponents are clipped at -700 before ``exp`` where a chunk can
reach that far: numpy's float64 ``exp`` is 5-12x slower in its underflow
range (measured 6 ms against 43-72 ms for 4.6M entries), and ``exp(-700)``
is zero against any denominator.

Once ``sigma`` is small the E-step is truncated: entries beyond the radius
``r = sigma sqrt(2 ln(M / (delta c)))`` are dropped, which changes any
denominator by at most a relative ``delta`` (``truncation``, default 1e-6;
for typical values ``r ~ 8 sigma``, i.e. dropped entries below ``exp(-32)``).
The dense path then computes only the tiles whose boxes are within ``r``;
when an estimate says fewer than 1 % of the ``M N`` pairs are within ``r`` a
KD-tree pair list replaces the tiles. That list is kept with a 20 % padding
of the radius and reused while no point has moved more than the padding
(a Verlet list), so the long tail of a run, where ``sigma2`` and the points
barely move, builds no trees. Never truncated when ``w = 0``.

``threads > 1`` computes the dense chunks, and the M-step's two row halves of
a wide kernel, on a thread pool; results are bit-identical to one thread
(the work split and the summation order never depend on it). The search
gives a registration the idle cores of a block that does not fill them.

BLAS runs single-threaded inside the CPD functions (``blas_threads=1``, the
previous setting is restored): the hot loop is many mid-sized memory-bound
calls, and on this shared 2-core machine multi-threaded OpenBLAS made the
E-step ~8x slower (threads spinning against other processes).

The displacement field ``v(z) = sum_k W_k G(z, y_k)`` is exposed as a
:class:`DisplacementField` evaluable at any points in mm (with the low-rank
kernel it is a Gaussian expansion over the pivot points), so a decimated
scan's registration can be carried to the full-resolution scan; at the moving
points it reproduces the registered points.

Determinism: no random sampling except a seeded row sample for the kernel
error measurement; pivots are chosen deterministically (ties to the lowest
index); tile sizes depend only on the array sizes; BLAS is single-threaded.
Same inputs -> bit-identical outputs.
"""
from __future__ import annotations

import hashlib
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any, Iterator, Optional

import numpy as np
import scipy.linalg as sla
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from ..errors import ConvergenceError, InputError
from ..progress import CancelToken, Progress, ProgressCallback, check, emit

__all__ = [
    "Normalization",
    "KernelFactorization",
    "DisplacementField",
    "CPDResult",
    "nonrigid_cpd",
    "rigid_cpd",
    "kernel_for",
    "SIGMA2_FLOOR",
]

#: Smallest sigma^2 (normalised units) before the EM is stopped as collapsed.
SIGMA2_FLOOR = 1e-10
#: Default bound on the neglected kernel trace, relative to trace(G) = M.
DEFAULT_KERNEL_TOL = 1e-6
#: Default cap on the kernel rank K (per-iteration cost is O(M K^2)).
DEFAULT_MAX_RANK = 1000
#: Default E-step truncation tolerance delta (None disables truncation).
DEFAULT_TRUNCATION = 1e-6
#: Default bound on the kernel "leak" (see :func:`nonrigid_cpd`); refine above it.
DEFAULT_KERNEL_LEAK = 1e-4
_KERNEL_TOL_FLOOR = 1e-13         # residual traces below this are rounding noise

_CHUNK_ENTRIES = 3 << 16          # ~1.5 MB of float64 per E-step chunk: stays in L2 (measured fastest)
_MAX_CHUNK_BYTES = 64 << 20       # hard bound on any temporary block
_SPARSE_MAX_FRACTION = 0.01       # use the KD-tree E-step below this pair fraction
_TINY_C = 1e-30                   # below this the outlier term cannot rescue underflow
# Exponents are clipped here before exp(): exp(-700) ~ 1e-304 is zero against any
# denominator (>= c > _TINY_C, or >= 1 when shifted), while numpy's float64 exp
# leaves its SIMD path for inputs in the underflow range and gets 5-12x slower
# (measured: 4.6M entries, 6 ms for inputs in [-3, 0], 72 ms in [-3000, 0]).
_EXP_FLOOR = -700.0
_PAIR_PADDING = 1.2               # the sparse E-step keeps pairs within 1.2 r, reused while they cover r
_SPLIT_RANK = 96                  # from this kernel rank the M-step products are split in two row halves
_ROW_BLOCK = 64                   # moving points per tile row block (dense E-step truncation)
_D = 3


# ============================================================================ BLAS threads
# The CPD hot loop is many mid-sized, memory-bound BLAS calls. Multi-threaded
# OpenBLAS gains little on them, and on a shared (oversubscribed) machine its
# spinning threads made the E-step ~8x slower (measured: 285 ms vs 35 ms).
# So, like scikit-learn does with threadpoolctl around its hot loops, the CPD
# functions run BLAS single-threaded by default and restore the previous
# setting afterwards. A side benefit: results no longer depend on the BLAS
# thread count. If no OpenBLAS is found this is a no-op.
_BLAS_LOCK = threading.Lock()
_BLAS_STATE: dict[str, Any] = {"depth": 0, "limiter": None}


@contextmanager
def _chunk_pool(threads: int) -> Iterator[Optional[ThreadPoolExecutor]]:
    """A thread pool for the E-step's chunks, or None for one thread."""
    if threads <= 1:
        yield None
        return
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="cpd-estep")
    try:
        yield pool
    finally:
        pool.shutdown(wait=True)


@contextmanager
def _blas_threads(n: Optional[int]) -> Iterator[None]:
    """Limit BLAS to ``n`` threads inside the block (None: leave as is).

    The E-step and M-step products are small; with several processes on two
    cores, multi-threaded BLAS was measured 8x slower than one thread.
    threadpoolctl's limit is process-wide, so it is taken under a lock and
    nested blocks keep the outermost limit.
    """
    if n is None:
        yield
        return
    with _BLAS_LOCK:
        if _BLAS_STATE["depth"] == 0:
            _BLAS_STATE["limiter"] = threadpool_limits(limits=int(n), user_api="blas")
        _BLAS_STATE["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["depth"] -= 1
            if _BLAS_STATE["depth"] == 0 and _BLAS_STATE.get("limiter") is not None:
                _BLAS_STATE["limiter"].restore_original_limits()
                _BLAS_STATE["limiter"] = None


# ============================================================================ helpers
def _as_points(name: str, a: Any) -> np.ndarray:
    """Validate a point set (array or Mesh) and return a float64 (n, 3) copy."""
    if hasattr(a, "vertices"):
        a = a.vertices
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot be read as an (n, 3) array of coordinates ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name}: expected an (n, 3) array of points in mm, got shape {arr.shape}")
    if arr.shape[0] < 1:
        raise InputError(f"{name}: the point set is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(arr), axis=1)))
        raise InputError(f"{name}: {bad} point(s) have NaN or infinite coordinates; clean the mesh first")
    return np.ascontiguousarray(arr)


def _check_real(name: str, v: Any, lo: float, hi: float = math.inf, lo_open: bool = True,
                hi_open: bool = True) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {v!r}") from None
    ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)
    if not ok:
        lo_s = "(" if lo_open else "["
        hi_s = ")" if hi_open else "]"
        raise InputError(f"{name} must be in {lo_s}{lo:g}, {hi:g}{hi_s}, got {v!r}")
    return x


def _check_int(name: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
        raise InputError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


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


def _common_inputs(moving: Any, fixed: Any, w: Any, max_iter: Any, tol: Any, truncation: Any):
    """Checked settings and normalised points shared by rigid and nonrigid CPD.

    Returns ``(w, max_iter, tol, truncation, norm, Y (M, 3), X (N, 3))``.
    """
    w = _check_real("w (outlier weight)", w, 0.0, 1.0, lo_open=False, hi_open=True)
    max_iter = _check_int("max_iter", max_iter, 0)
    tol = _check_real("tol", tol, 0.0, lo_open=False)
    if truncation is not None:
        truncation = _check_real("truncation", truncation, 0.0, 1.0)
    Ym = _as_points("moving", moving)
    Xm = _as_points("fixed", fixed)
    norm = Normalization.from_fixed(Xm)
    return w, max_iter, tol, truncation, norm, norm.forward(Ym), norm.forward(Xm)


def _sigma2_init(X: np.ndarray, Y: np.ndarray) -> float:
    """(M tr(X^T X) + N tr(Y^T Y) - 2 sum(X)^T sum(Y)) / (D M N) = mean |x - y|^2 / D."""
    N, M = len(X), len(Y)
    num = M * float((X * X).sum()) + N * float((Y * Y).sum()) - 2.0 * float(X.sum(0) @ Y.sum(0))
    return num / (_D * M * N)


def _outlier_c(sigma2: float, w: float, M: int, N: int) -> float:
    return (2.0 * math.pi * sigma2) ** (_D / 2.0) * w / (1.0 - w) * M / N


# ============================================================================ normalisation
@dataclass(frozen=True, eq=False)
class Normalization:
    """The single similarity ``x' = (x - c) / s`` applied to both point sets.

    Attributes
    ----------
    c : ndarray, shape (3,)
        Centroid of the fixed (CAD) vertices, mm.
    s : float
        RMS distance of the fixed vertices from ``c``, mm.
    """

    c: np.ndarray
    s: float

    @classmethod
    def from_fixed(cls, fixed: Any) -> "Normalization":
        """The normalisation defined by the fixed (CAD) point set, shape (N, 3) mm."""
        X = _as_points("fixed", fixed)
        c = X.mean(axis=0)
        s = float(np.sqrt(((X - c) ** 2).sum(axis=1).mean()))
        if not s > 0.0:
            raise InputError("fixed: all points coincide; the CAD point set has no extent")
        return cls(c=c, s=s)

    def forward(self, points: np.ndarray) -> np.ndarray:
        """mm -> normalised: ``(points - c) / s``, shape (n, 3)."""
        return (np.asarray(points, dtype=np.float64) - self.c) / self.s

    def inverse(self, points: np.ndarray) -> np.ndarray:
        """normalised -> mm: ``points * s + c``, shape (n, 3)."""
        return np.asarray(points, dtype=np.float64) * self.s + self.c

    def forward_vectors(self, v: np.ndarray) -> np.ndarray:
        """Displacement vectors mm -> normalised (scale only), shape (n, 3)."""
        return np.asarray(v, dtype=np.float64) / self.s

    def inverse_vectors(self, v: np.ndarray) -> np.ndarray:
        """Displacement vectors normalised -> mm (scale only), shape (n, 3)."""
        return np.asarray(v, dtype=np.float64) * self.s


# ============================================================================ kernel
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
    stopped); :func:`nonrigid_cpd` does so when ``lam sigma2`` becomes small
    enough for the neglected part of ``G`` to matter (see ``kernel_leak``).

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


def kernel_for(moving: Any, fixed: Any, beta: float, *, tol: float = DEFAULT_KERNEL_TOL,
               max_rank: Optional[int] = None, cancel: Optional[CancelToken] = None) -> KernelFactorization:
    """The :class:`KernelFactorization` that ``nonrigid_cpd(moving, fixed, beta=beta)`` would compute.

    Compute it once per beta and pass it as ``kernel=`` to evaluate many lambda values.
    """
    norm = Normalization.from_fixed(fixed)
    return KernelFactorization.compute(norm.forward(_as_points("moving", moving)), beta, tol=tol,
                                       max_rank=max_rank, cancel=cancel)


# ============================================================================ displacement field
class DisplacementField:
    """Displacement of the registration, evaluable at any points in mm.

    Nonrigid: ``v(z) = s * sum_p coef_p exp(-|z' - centers_p|^2 / (2 beta^2))`` with
    ``z' = (z - c) / s``: a Gaussian expansion over the kernel's pivot points,
    equal to ``sum_k W_k G(z, y_k)`` with the low-rank kernel's extension. Rigid/affine:
    ``v(z) = A z + b - z``. Evaluated at the moving points it reproduces the
    registered points (``moving + field(moving) == result.vertices``).
    """

    def __init__(self, norm: Normalization, *, beta: Optional[float] = None,
                 centers: Optional[np.ndarray] = None, coef: Optional[np.ndarray] = None,
                 matrix: Optional[np.ndarray] = None) -> None:
        self.norm = norm
        self.beta = beta
        self.centers = centers
        self.coef = coef
        self.matrix = None if matrix is None else np.asarray(matrix, dtype=np.float64)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Displacement in mm at ``points`` (K, 3) mm; returns (K, 3) mm."""
        z = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.matrix is not None:
            A = self.matrix
            return z @ A[:3, :3].T + A[:3, 3] - z
        out = np.zeros_like(z)
        if self.coef is None or self.centers is None or len(self.centers) == 0:
            return out
        zn = self.norm.forward(z)
        step = _row_chunk(len(self.centers))
        for i0 in range(0, len(zn), step):
            out[i0:i0 + step] = _gauss(zn[i0:i0 + step], self.centers, self.beta) @ self.coef
        return self.norm.inverse_vectors(out)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Displaced points ``points + self(points)``, (K, 3) mm."""
        z = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return z + self(z)


# ============================================================================ result
@dataclass
class CPDResult:
    """Outcome of a CPD run.

    Attributes
    ----------
    vertices : ndarray, shape (M, 3)
        Registered moving points, mm.
    iterations : int
        EM iterations performed.
    converged : bool
        True if the relative objective change fell below ``tol`` (or sigma2 hit the floor).
    sigma2 : float
        Final GMM variance, normalised units.
    objective : list of float
        Objective ``L`` evaluated in each iteration's E-step (before its M-step).
    seconds : float
        Wall time, including the kernel factorisation.
    kernel_rank : int
        Rank K of the kernel approximation (0 for rigid).
    kernel_rel_error : float (property)
        Measured ``||G - U U^T||_F / ||G||_F`` (0 for rigid); computed on first
        access (it costs ~60 ms for 4,000 points, a tenth of a typical run).
    field : DisplacementField
        Callable ``points (K,3) mm -> displacement (K,3) mm``.
    stop_reason : str
        ``"tol"``, ``"max_iter"`` or ``"sigma2_floor"``.
    normalization : Normalization
        The similarity used.
    kernel : KernelFactorization or None
        The kernel used (reuse it for other lambdas with the same beta).
    sparse_iterations : int
        Number of E-steps evaluated with KD-tree truncation.
    kernel_leak : float
        Largest ``trace(G - U U^T) max(P1) / (lam sigma2)`` met in the M-steps:
        a bound on the fraction of its data pull that any neglected kernel mode
        could have passed (0 for rigid).
    """

    vertices: np.ndarray
    iterations: int
    converged: bool
    sigma2: float
    objective: list[float]
    seconds: float
    kernel_rank: int
    field: DisplacementField
    stop_reason: str = ""
    normalization: Optional[Normalization] = None
    kernel: Optional[KernelFactorization] = None
    sparse_iterations: int = 0
    kernel_leak: float = 0.0

    @property
    def kernel_rel_error(self) -> float:
        return 0.0 if self.kernel is None else self.kernel.rel_error


# ============================================================================ E-step
def _compact_order(X: np.ndarray, size: int) -> np.ndarray:
    """A permutation of ``X`` (N, 3) whose consecutive runs of ``size`` points are compact.

    Balanced recursive bisection along the widest axis, split at a multiple of
    ``size``, so every run of ``size`` is one cell (a box tree's leaf).
    Deterministic (stable sorts).
    """
    order = np.arange(len(X))
    stack = [(0, len(X))]
    while stack:
        a, b = stack.pop()
        n = b - a
        if n <= size:
            continue
        idx = order[a:b]
        P = X[idx]
        axis = int(np.argmax(P.max(axis=0) - P.min(axis=0)))
        idx = idx[np.argsort(P[:, axis], kind="stable")]
        order[a:b] = idx
        cells = -(-n // size)
        mid = a + size * ((cells + 1) // 2)
        stack.append((a, mid))
        stack.append((mid, b))
    return order


class _EStep:
    """P1, Pt1, PX and the log-likelihood term without forming P.

    Dense path: tiles of ``rb`` moving x ``nb`` fixed points (both sets in a
    compact order, :func:`_compact_order`, so every tile's points are close
    together); the exponent block ``-|x - t|^2 / (2 sigma2)`` of a column chunk
    is a single GEMM of augmented coordinates
    ``[t/sigma2, -|t|^2/(2 sigma2), 1] @ [x, 1, -|x|^2/(2 sigma2)]^T``. With a
    truncation radius ``r``, a chunk only takes the row blocks whose bounding
    box is within ``r`` of its own (a superset of the pairs within ``r``).
    Sparse path: KD-tree pairs within the truncation radius, sums by bincount.
    """

    def __init__(self, X: np.ndarray, M: int, truncation: Optional[float],
                 pool: Optional[ThreadPoolExecutor] = None) -> None:
        self.X = X
        self._pool = pool
        self._local = threading.local()
        self.N = len(X)
        self.M = M
        self.truncation = truncation
        self._tree: Optional[cKDTree] = None
        # Columns per chunk: ~_CHUNK_ENTRIES entries (L2 resident), at least 16,
        # never more than _MAX_CHUNK_BYTES of float64.
        nb = max(16, _CHUNK_ENTRIES // max(M, 1))
        nb = min(nb, max(1, _MAX_CHUNK_BYTES // (8 * max(M, 1))), max(self.N, 1))
        self.nb = int(nb)
        self.col_order = _compact_order(X, self.nb)
        self.Xs = np.ascontiguousarray(X[self.col_order])
        self.xxs = (self.Xs * self.Xs).sum(axis=1)
        self.XR = np.c_[np.ones(self.N), self.Xs]          # [1, x] per sorted fixed point, (N, 4)
        self.starts = list(range(0, self.N, self.nb))
        self.col_lo = np.array([self.Xs[j:j + self.nb].min(axis=0) for j in self.starts]).reshape(-1, 3)
        self.col_hi = np.array([self.Xs[j:j + self.nb].max(axis=0) for j in self.starts]).reshape(-1, 3)
        self.rb = _ROW_BLOCK
        self.row_order: Optional[np.ndarray] = None        # set from the first moving points seen
        self.row_starts = np.arange(0, M, self.rb)
        self._row_ranges = [np.arange(i, min(M, i + self.rb)) for i in self.row_starts]
        self._ones = np.ones(M)
        self._block_sizes = np.diff(np.r_[self.row_starts, M]).astype(float)
        self._chunk_sizes = np.diff(np.r_[self.starts, self.N]).astype(float)
        self.sparse_used = 0
        self._pairs: Optional[tuple] = None   # (T0, r_list, i, j, X[j]): the kept pair list
        self.dense_fraction: list[float] = []   # share of the M x N entries each dense E-step computed

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.X)
        return self._tree

    def __call__(self, T: np.ndarray, sigma2: float, c: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Returns P1 (M,), Pt1 (N,), PX (M, 3) and sum_n log(den_n)."""
        r = self._radius(sigma2, c)
        if r is not None and self._pairs_cover(T, r):
            self.sparse_used += 1
            return self._sparse(T, sigma2, c, r)
        Tp = self._sorted_rows(T)
        tiles = self._tiles(Tp, r, 1.0 / sigma2)
        # Tiles entirely within r are pairs for sure: past the threshold the
        # (costlier) pair-count estimate cannot choose the sparse path.
        if r is not None and tiles[2] < _SPARSE_MAX_FRACTION and self._sparse_pays(T, r):
            self.sparse_used += 1
            return self._sparse(T, sigma2, c, r)
        return self._dense(Tp, sigma2, c, tiles)

    # ---------------------------------------------------------------- decisions
    def _radius(self, sigma2: float, c: float) -> Optional[float]:
        if self.truncation is None or c <= _TINY_C:
            return None
        q = math.log(self.M / (self.truncation * c))
        return math.sqrt(2.0 * sigma2 * max(q, 4.5))  # never below 3 sigma

    def _pairs_cover(self, T: np.ndarray, r: float) -> bool:
        """Whether the kept pair list holds every pair now within ``r``.

        It holds all pairs within ``r_list`` of the points ``T0`` it was built
        for; a pair now within ``r`` was within ``r + max |T - T0|`` then.
        """
        if self._pairs is None:
            return False
        T0, r_list = self._pairs[0], self._pairs[1]
        if r * _PAIR_PADDING**2 < r_list:   # r has shrunk: a fresh, shorter list is cheaper
            return False
        moved = math.sqrt(float(np.max(np.einsum("ij,ij->i", T - T0, T - T0)))) if len(T) else 0.0
        return r + moved <= r_list

    def _sparse_pays(self, T: np.ndarray, r: float) -> bool:
        # Cheap deterministic estimate of the pair count from ~256 moving points.
        step = max(1, len(T) // 256)
        sub = T[::step]
        counts = self.tree.query_ball_point(sub, r, return_length=True)
        est = float(np.mean(counts)) * len(T)
        return est < _SPARSE_MAX_FRACTION * len(T) * self.N

    # ---------------------------------------------------------------- dense
    def _sorted_rows(self, T: np.ndarray) -> np.ndarray:
        """The moving points in the E-step's compact row order."""
        if self.row_order is None:
            # The moving points deform smoothly, so an order that is compact for
            # the first ones stays compact for the run.
            self.row_order = _compact_order(T, self.rb)
        return T[self.row_order]

    def _dense(self, Tp: np.ndarray, sigma2: float, c: float, tiles: tuple):
        """The dense path on row-sorted points ``Tp`` with :meth:`_tiles`' ``tiles``."""
        M, N = self.M, self.N
        k = 1.0 / sigma2
        Ta = np.empty((M, 5))
        Ta[:, :3] = Tp * k
        Ta[:, 3] = (Tp * Tp).sum(axis=1) * (-0.5 * k)
        Ta[:, 4] = 1.0
        Xa = np.empty((N, 5))
        Xa[:, :3] = self.Xs
        Xa[:, 3] = 1.0
        Xa[:, 4] = self.xxs * (-0.5 * k)
        rows, clip, _ = tiles
        task = partial(self._dense_chunk, Ta, Xa, c, rows, clip)
        chunks = range(len(self.starts))
        parts = [task(i) for i in chunks] if self._pool is None else list(self._pool.map(task, chunks))
        # Accumulated in chunk order whatever ran them, so any thread count gives
        # bit-identical sums.
        Z4 = np.zeros((M, 4))                  # [P1, PX] in row order
        Pt1s = np.empty(N)
        logd = np.empty(N)
        entries = 0
        for i, (Z, pt1, ld) in zip(chunks, parts):
            j0 = self.starts[i]
            if rows[i] is None:
                Z4 += Z
            else:
                Z4[rows[i]] += Z
            entries += len(Z) * len(pt1)
            Pt1s[j0:j0 + len(pt1)] = pt1
            logd[j0:j0 + len(ld)] = ld
        P1 = np.empty(M)
        PX = np.empty((M, 3))
        P1[self.row_order] = Z4[:, 0]
        PX[self.row_order] = Z4[:, 1:]
        Pt1 = np.empty(N)
        Pt1[self.col_order] = Pt1s
        self.dense_fraction.append(entries / max(1, M * N))
        return P1, Pt1, PX, float(logd.sum())

    def _tiles(self, Tp: np.ndarray, r: Optional[float], k: float):
        """Per column chunk its rows (None: all) and whether exp() needs the clip,
        and the fraction of the M x N pairs surely within ``r`` (1 when r is None).

        Row-block boxes against chunk boxes: a block takes part if its box is
        within ``r`` of the chunk's; the clip is needed if the farthest pair of
        the chunk's rows can have an exponent below the floor.
        """
        lo = np.minimum.reduceat(Tp, self.row_starts, axis=0) if self.M else np.zeros((0, 3))
        hi = np.maximum.reduceat(Tp, self.row_starts, axis=0) if self.M else np.zeros((0, 3))
        clo, chi = self.col_lo[None], self.col_hi[None]            # (1, C, 3)
        blo, bhi = lo[:, None], hi[:, None]                        # (B, 1, 3)
        far2 = (np.maximum(np.abs(bhi - clo), np.abs(chi - blo)) ** 2).sum(axis=2)    # (B, C)
        n_chunks = len(self.starts)
        if r is None:
            near = None
            sure = 1.0
        else:
            gap = np.maximum(np.maximum(clo - bhi, blo - chi), 0.0)
            near = (gap * gap).sum(axis=2) <= r * r                # (B, C)
            inside = far2 <= r * r                                 # every pair of the tile is within r
            sure = float(self._block_sizes @ inside @ self._chunk_sizes) / max(1, self.M * self.N)
        rows: list[Optional[np.ndarray]] = []
        clip = np.empty(n_chunks, dtype=bool)
        for i in range(n_chunks):
            if near is None or near[:, i].all():
                rows.append(None)
                clip[i] = 0.5 * k * float(far2[:, i].max(initial=0.0)) > -_EXP_FLOOR
                continue
            blocks = np.flatnonzero(near[:, i])
            rows.append(np.concatenate([self._row_ranges[b] for b in blocks]) if len(blocks)
                        else np.zeros(0, dtype=np.intp))
            clip[i] = 0.5 * k * float(far2[blocks, i].max(initial=0.0)) > -_EXP_FLOOR
        return rows, clip, sure

    def _buffer(self, size: int) -> np.ndarray:
        # One scratch block per thread: reused, so no page faults per chunk.
        buf = getattr(self._local, "buf", None)
        if buf is None or buf.size < size:
            buf = self._local.buf = np.empty(max(size, self.M * self.nb))
        return buf[:size]

    def _dense_chunk(self, Ta: np.ndarray, Xa: np.ndarray, c: float, rows: list, clip: np.ndarray, i: int):
        """Column chunk ``i``: ``(Z = A @ [rr, X rr] over its rows (n, 4), Pt1 part, log den part)``."""
        j0 = self.starts[i]
        j1 = min(self.N, j0 + self.nb)
        w = j1 - j0
        sel = rows[i]
        Tr = Ta if sel is None else Ta[sel]
        A = self._buffer(len(Tr) * w).reshape(len(Tr), w)
        np.dot(Tr, Xa[j0:j1].T, out=A)              # exponents -|x - t|^2/(2 sigma2)
        if c <= _TINY_C:
            # w ~ 0 (c ~ 0): nothing may underflow, so shift by the per-point
            # maximum exponent cm; se >= 1, and log(den) = logaddexp(log(se) + cm, log c).
            cm = A.max(axis=0) if len(Tr) else np.zeros(w)
            A -= cm
            if clip[i]:
                np.maximum(A, _EXP_FLOOR, out=A)
            np.exp(A, out=A)
            se = self._ones[:len(Tr)] @ A
            logd = np.log(se) + cm
            if c > 0.0:
                logd = np.logaddexp(logd, math.log(c))
            rr = np.exp(cm - logd)       # 1 / (se + c exp(-cm)), for the shifted exponentials
        else:
            if clip[i]:
                np.maximum(A, _EXP_FLOOR, out=A)   # exp() leaves its fast path below ~-708
            np.exp(A, out=A)
            se = self._ones[:len(Tr)] @ A
            den = se + c                 # >= c > 0
            rr = 1.0 / den
            logd = np.log(den)
        return A @ (self.XR[j0:j1] * rr[:, None]), se * rr, logd

    # ---------------------------------------------------------------- sparse
    def _sparse(self, T: np.ndarray, sigma2: float, c: float, r: float):
        M, N = self.M, self.N
        if not self._pairs_cover(T, r):
            # A Verlet list: pairs within a padded radius, kept while the points
            # move less than the padding, so the tail of the run (sigma2 and T
            # nearly still) needs no new KD-tree. Pairs beyond r are masked out
            # below, so the list changes nothing but the cost.
            r_list = _PAIR_PADDING * r
            pairs = cKDTree(T).sparse_distance_matrix(self.tree, r_list, output_type="ndarray")
            i = pairs["i"].astype(np.intp)
            j = pairs["j"].astype(np.intp)
            self._pairs = (T.copy(), r_list, i, j, np.ascontiguousarray(self.X[j]))
        _, _, i, j, Xj = self._pairs
        d = T[i] - Xj
        d2 = np.einsum("ij,ij->i", d, d)
        e = np.exp(d2 * (-0.5 / sigma2))
        e[d2 > r * r] = 0.0     # exact zeros: the sums equal those over the pairs within r
        se = np.bincount(j, weights=e, minlength=N)
        den = se + c
        rr = 1.0 / den
        p = e * rr[j]
        P1 = np.bincount(i, weights=p, minlength=M)
        PX = np.empty((M, 3))
        for dim in range(3):
            PX[:, dim] = np.bincount(i, weights=p * Xj[:, dim], minlength=M)
        Pt1 = se * rr
        return P1, Pt1, PX, float(np.log(den).sum())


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


def _sigma2_update(X: np.ndarray, T: np.ndarray, P1: np.ndarray, Pt1: np.ndarray, PX: np.ndarray,
                   Np: float) -> float:
    xPx = float(Pt1 @ (X * X).sum(axis=1))
    yPy = float(P1 @ (T * T).sum(axis=1))
    trPXT = float(np.einsum("ij,ij->", PX, T))
    return (xPx - 2.0 * trPXT + yPy) / (Np * _D)


# ============================================================================ nonrigid
def _end_of_iteration(progress: Optional[ProgressCallback], stage: str, it: int, max_iter: int, sigma2: float,
                      objective: float, rel_change: float, tol: float) -> tuple[float, Optional[str]]:
    """Report one EM iteration and test the stopping rules (shared by rigid and nonrigid CPD).

    Returns ``(sigma2, reason)``: sigma2 floored at :data:`SIGMA2_FLOOR`, and
    ``"sigma2_floor"``, ``"tol"`` or None (go on).
    """
    name = "CPD" if stage == "cpd" else "rigid CPD"
    emit(progress, Progress(stage=stage, done=it, total=max_iter,
                            message=f"{name} iteration {it}/{max_iter}: sigma2={sigma2:.3g}",
                            data={"sigma2": sigma2, "objective": objective, "rel_change": rel_change}))
    if sigma2 <= SIGMA2_FLOOR:
        return SIGMA2_FLOOR, "sigma2_floor"
    if rel_change < tol:
        return sigma2, "tol"
    return sigma2, None


def nonrigid_cpd(moving: Any, fixed: Any, lam: float = 2.0, beta: float = 2.0, w: float = 0.1,
                 max_iter: int = 150, tol: float = 1e-5, *, kernel: Optional[KernelFactorization] = None,
                 rank: Optional[int] = None, progress: Optional[ProgressCallback] = None,
                 cancel: Optional[CancelToken] = None, kernel_tol: float = DEFAULT_KERNEL_TOL,
                 kernel_leak: Optional[float] = DEFAULT_KERNEL_LEAK,
                 truncation: Optional[float] = DEFAULT_TRUNCATION,
                 blas_threads: Optional[int] = 1, threads: int = 1) -> CPDResult:
    """Nonrigid CPD of ``moving`` (SCAN, GMM centroids) onto ``fixed`` (CAD, data).

    Parameters
    ----------
    moving : ndarray (M, 3) or Mesh
        Moving points (scan vertices), mm.
    fixed : ndarray (N, 3) or Mesh
        Fixed points (CAD vertices), mm; they define the :class:`Normalization`.
    lam : float
        Regularisation weight lambda > 0 (pycpd's ``alpha``).
    beta : float
        Kernel width > 0, in units of the CAD's RMS radius ``s``.
    w : float
        Outlier weight in [0, 1).
    max_iter : int
        Maximum EM iterations (>= 0).
    tol : float
        Stop when ``|L_k - L_{k-1}| / |L_k| < tol``; 0 runs exactly ``max_iter``.
    kernel : KernelFactorization, optional
        Precomputed kernel for these normalised moving points and ``beta``
        (see :func:`kernel_for`); must match, else InputError.
    rank : int, optional
        Cap on the kernel rank (default :data:`DEFAULT_MAX_RANK`); the rank is the
        smallest meeting ``kernel_tol`` (and the leak bound) below the cap.
        Ignored when ``kernel`` is given (its own cap applies).
    progress : callable, optional
        Receives ``Progress(stage="cpd", done=iteration, total=max_iter,
        data={"sigma2", "objective", "rel_change"})`` after every iteration.
    cancel : CancelToken, optional
        Checked before every iteration; raises Cancelled.
    kernel_tol : float
        Initial bound on the neglected kernel trace relative to ``trace(G) = M``.
    kernel_leak : float or None
        A mode of ``G`` with eigenvalue ``mu`` passes the fraction
        ``mu / (mu + lam sigma2 / P1)`` of its data pull in the M-step, so the
        neglected part matters once ``lam sigma2`` is small. Before each M-step
        ``leak = trace(G - U U^T) max(P1) / (lam sigma2)`` (a bound on that fraction)
        is computed and, if above ``kernel_leak``, the kernel is refined (more
        pivots) to a tenth of it, up to the rank cap. None never refines.
    truncation : float or None
        E-step truncation tolerance delta (see module docstring); None = always dense.
    blas_threads : int or None
        OpenBLAS threads during the run (restored afterwards); None leaves BLAS alone.
    threads : int
        Python threads sharing the dense E-step's column chunks (numpy releases
        the GIL in them). The chunks and the order they are summed in do not
        depend on it, so any value gives bit-identical results.

    Returns
    -------
    CPDResult
    """
    if blas_threads is not None:
        blas_threads = _check_int("blas_threads", blas_threads, 1)
    threads = _check_int("threads", threads, 1)
    with _blas_threads(blas_threads), _chunk_pool(threads) as pool:
        return _nonrigid_cpd(moving, fixed, lam, beta, w, max_iter, tol, kernel, rank, progress, cancel,
                             kernel_tol, kernel_leak, truncation, pool)


def _nonrigid_cpd(moving, fixed, lam, beta, w, max_iter, tol, kernel, rank, progress, cancel, kernel_tol,
                  kernel_leak, truncation, pool=None) -> CPDResult:
    t0 = time.perf_counter()
    lam = _check_real("lambda", lam, 0.0)
    beta = _check_real("beta", beta, 0.0)
    w, max_iter, tol, truncation, norm, Y, X = _common_inputs(moving, fixed, w, max_iter, tol, truncation)
    M, N = len(Y), len(X)

    check(cancel)
    kernel_tol = _check_real("kernel_tol", kernel_tol, 0.0, lo_open=False)
    if kernel_leak is not None:
        kernel_leak = _check_real("kernel_leak", kernel_leak, 0.0)
    if rank is not None:
        rank = _check_int("rank", rank, 1)
    if kernel is None:
        kernel = KernelFactorization.compute(Y, beta, tol=kernel_tol, max_rank=rank, cancel=cancel)
    elif not isinstance(kernel, KernelFactorization) or not kernel.matches(Y, beta):
        raise InputError("kernel: the given KernelFactorization was computed for other moving points "
                         "or another beta; compute it with kernel_for(moving, fixed, beta)")
    U = kernel.U

    sigma2 = _sigma2_init(X, Y)
    estep = _EStep(X, M, truncation, pool)
    T = Y.copy()
    V = np.zeros((U.shape[1], 3))
    objective: list[float] = []
    L_old = math.nan
    converged = False
    stop = "max_iter"
    it = 0
    eye = np.eye(U.shape[1])
    max_leak = 0.0
    for it in range(1, max_iter + 1):
        check(cancel)
        c = _outlier_c(sigma2, w, M, N)
        P1, Pt1, PX, logden = estep(T, sigma2, c)
        L = -logden + 0.5 * _D * N * math.log(sigma2) + 0.5 * lam * float(np.einsum("ij,ij->", V, V))
        ntol = abs((L - L_old) / L) if math.isfinite(L_old) and L != 0 else math.inf
        objective.append(L)
        Np = float(P1.sum())
        if not (Np > 0.0 and math.isfinite(Np)):
            raise ConvergenceError("CPD: no scan point corresponds to any CAD point (all outliers); "
                                   "check the initial alignment or lower w")
        # ---- kernel refinement when the neglected modes could start to matter
        pmax = float(P1.max())
        leak = kernel.residual_trace * pmax / (lam * sigma2)
        if kernel_leak is not None and leak > kernel_leak and not kernel.saturated:
            new_tol = max(_KERNEL_TOL_FLOOR, 0.1 * kernel_leak * lam * sigma2 / (pmax * M))
            kernel = kernel.refine(new_tol, cancel=cancel)
            U = kernel.U
            eye = np.eye(U.shape[1])
            leak = kernel.residual_trace * pmax / (lam * sigma2)
        max_leak = max(max_leak, leak)
        # ---- M-step (Woodbury, no division by P1)
        a = lam * sigma2
        Dd = P1 / a
        Db = (PX - P1[:, None] * Y) / a
        S, rhs = _normal_equations(U, Dd, Db, pool)
        S += eye
        try:
            V = sla.cho_solve(sla.cho_factor(S, lower=True, check_finite=True), rhs)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConvergenceError(f"CPD: the M-step system became singular or non-finite ({exc})") from None
        T = Y + U @ V
        sigma2 = _sigma2_update(X, T, P1, Pt1, PX, Np)
        if not (math.isfinite(sigma2) and np.all(np.isfinite(V))):
            raise ConvergenceError(f"CPD diverged at iteration {it}: sigma2={sigma2!r}")
        sigma2, reason = _end_of_iteration(progress, "cpd", it, max_iter, sigma2, L, ntol, tol)
        if reason:
            converged, stop = True, reason
            break
        L_old = L

    coef = kernel.E @ V
    fld = DisplacementField(norm, beta=beta, centers=kernel.centers, coef=coef)
    vertices = norm.inverse(T)
    return CPDResult(vertices=vertices, iterations=it if max_iter > 0 else 0, converged=converged,
                     sigma2=float(sigma2), objective=objective, seconds=time.perf_counter() - t0,
                     kernel_rank=kernel.rank, field=fld,
                     stop_reason=stop if max_iter > 0 else "max_iter", normalization=norm, kernel=kernel,
                     sparse_iterations=estep.sparse_used, kernel_leak=max_leak)


# ============================================================================ rigid
def rigid_cpd(moving: Any, fixed: Any, w: float = 0.1, max_iter: int = 100, tol: float = 1e-6, *,
              scale: bool = False, progress: Optional[ProgressCallback] = None,
              cancel: Optional[CancelToken] = None,
              truncation: Optional[float] = DEFAULT_TRUNCATION,
              blas_threads: Optional[int] = 1) -> tuple[np.ndarray, CPDResult]:
    """Rigid CPD (paper Fig. 2) of ``moving`` onto ``fixed``.

    Rotation by SVD of ``A = X^T P^T Y`` (centred) with the determinant
    correction (no reflections); uniform scale only if ``scale=True`` (parts are
    measured in mm, so it is off by default). Same normalisation, E-step,
    convergence test (on the negative log-likelihood) and guards as
    :func:`nonrigid_cpd`; progress stage ``"rigid_cpd"``.

    Parameters
    ----------
    moving : ndarray (M, 3) or Mesh
        Moving points, mm.
    fixed : ndarray (N, 3) or Mesh
        Fixed points, mm.
    w : float
        Outlier weight in [0, 1).
    max_iter : int
        Maximum iterations.
    tol : float
        Relative objective change to stop at.
    scale : bool
        Also estimate a uniform scale.

    Returns
    -------
    matrix : ndarray, shape (4, 4)
        Homogeneous transform in mm mapping moving onto fixed.
    result : CPDResult
        ``vertices`` are the transformed moving points; ``field`` the rigid displacement.
    """
    if blas_threads is not None:
        blas_threads = _check_int("blas_threads", blas_threads, 1)
    with _blas_threads(blas_threads):
        return _rigid_cpd(moving, fixed, w, max_iter, tol, scale, progress, cancel, truncation)


def _rigid_cpd(moving, fixed, w, max_iter, tol, scale, progress, cancel,
               truncation) -> tuple[np.ndarray, CPDResult]:
    t0 = time.perf_counter()
    w, max_iter, tol, truncation, norm, Y, X = _common_inputs(moving, fixed, w, max_iter, tol, truncation)
    M, N = len(Y), len(X)
    sigma2 = _sigma2_init(X, Y)
    estep = _EStep(X, M, truncation)
    R = np.eye(3)
    sc = 1.0
    t = np.zeros(3)
    T = Y.copy()
    objective: list[float] = []
    L_old = math.nan
    converged = False
    stop = "max_iter"
    it = 0
    for it in range(1, max_iter + 1):
        check(cancel)
        c = _outlier_c(sigma2, w, M, N)
        P1, Pt1, PX, logden = estep(T, sigma2, c)
        L = -logden + 0.5 * _D * N * math.log(sigma2)
        ntol = abs((L - L_old) / L) if math.isfinite(L_old) and L != 0 else math.inf
        objective.append(L)
        Np = float(P1.sum())
        if not (Np > 0.0 and math.isfinite(Np)):
            raise ConvergenceError("rigid CPD: no moving point corresponds to any fixed point (all outliers)")
        mux = (Pt1 @ X) / Np
        muy = (P1 @ Y) / Np
        Yh = Y - muy
        A = (PX - P1[:, None] * mux).T @ Yh
        Us, _, Vt = np.linalg.svd(A)
        C = np.eye(3)
        C[2, 2] = np.sign(np.linalg.det(Us @ Vt)) or 1.0
        R = Us @ C @ Vt
        trAR = float(np.sum(A * R))
        yPy = float(P1 @ (Yh * Yh).sum(axis=1))
        xPx = float(Pt1 @ ((X - mux) ** 2).sum(axis=1))
        sc = trAR / yPy if scale else 1.0
        t = mux - sc * (R @ muy)
        sigma2 = (xPx - 2.0 * sc * trAR + sc * sc * yPy) / (Np * _D)
        T = sc * (Y @ R.T) + t
        if not (math.isfinite(sigma2) and np.all(np.isfinite(R)) and math.isfinite(sc)):
            raise ConvergenceError(f"rigid CPD diverged at iteration {it}: sigma2={sigma2!r}")
        sigma2, reason = _end_of_iteration(progress, "rigid_cpd", it, max_iter, sigma2, L, ntol, tol)
        if reason:
            converged, stop = True, reason
            break
        L_old = L

    # Back to mm: x = s x' + c, y' = (y - c)/s  =>  x = sc R y + (c - sc R c + s t).
    mat = np.eye(4)
    mat[:3, :3] = sc * R
    mat[:3, 3] = norm.c - sc * (R @ norm.c) + norm.s * t
    fld = DisplacementField(norm, matrix=mat)
    res = CPDResult(vertices=norm.inverse(T), iterations=it if max_iter > 0 else 0, converged=converged,
                    sigma2=float(sigma2), objective=objective, seconds=time.perf_counter() - t0,
                    kernel_rank=0, field=fld, stop_reason=stop, normalization=norm,
                    kernel=None, sparse_iterations=estep.sparse_used)
    return mat, res
