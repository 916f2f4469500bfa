"""Coherent Point Drift registration
==================================

Nonrigid Coherent Point Drift (Myronenko & Song, IEEE TPAMI 2010) in the
SCAN -> CAD direction of BOFR-2: the scan vertices are the GMM centroids,
the CAD vertices the data, both in the CAD's normalisation. One EM driver over
an E-step (:mod:`._cpd_estep`) and a low-rank kernel M-step
(:mod:`._cpd_kernel`). The model, the solver and the measurements behind each
choice: docs/registration-cpd.md.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from ..errors import ConvergenceError, InputError
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ._cpd_common import _D, _as_points, _blas_threads, _check_int, _check_real
from ._cpd_estep import EStepCache, EStepResult, _chunk_pool, _EStep, _outlier_c
from ._cpd_kernel import (
    DEFAULT_KERNEL_LEAK,
    DEFAULT_KERNEL_TOL,
    DEFAULT_MAX_RANK,
    KernelFactorization,
    _gauss,
    _row_chunk,
    refine_for_leak,
    woodbury_solve,
)

__all__ = [
    "Normalization",
    "KernelFactorization",
    "DisplacementField",
    "CPDResult",
    "nonrigid_cpd",
    "kernel_for",
    "EStepCache",
    "estep_cache_for",
    "SIGMA2_FLOOR",
    "DEFAULT_KERNEL_TOL",
    "DEFAULT_MAX_RANK",
    "DEFAULT_KERNEL_LEAK",
    "DEFAULT_TRUNCATION",
]

#: Smallest sigma^2 (normalised units) before the EM is stopped as collapsed.
SIGMA2_FLOOR = 1e-10
#: Default E-step truncation tolerance delta (None disables truncation).
DEFAULT_TRUNCATION = 1e-6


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

    def inverse_vectors(self, v: np.ndarray) -> np.ndarray:
        """Displacement vectors normalised -> mm (scale only), shape (n, 3)."""
        return np.asarray(v, dtype=np.float64) * self.s


class DisplacementField:
    """Displacement of a nonrigid CPD registration, evaluable at any points in mm.

    ``v(z) = s * sum_p coef_p exp(-|z' - centers_p|^2 / (2 beta^2))`` with
    ``z' = (z - c) / s``: a Gaussian expansion over the kernel's pivot points,
    equal to ``sum_k W_k G(z, y_k)`` with the low-rank kernel's extension.
    Evaluated at the moving points it reproduces the registered points
    (``moving + field(moving) == result.vertices``). Small and picklable.

    Parameters
    ----------
    norm : Normalization
    beta : float
        Kernel width, normalised units.
    centers : ndarray, shape (K, 3)
        Pivot points, normalised units.
    coef : ndarray, shape (K, 3)
        Expansion coefficients, normalised units.
    """

    def __init__(self, norm: Normalization, *, beta: float, centers: np.ndarray, coef: np.ndarray) -> None:
        self.norm = norm
        self.beta = beta
        self.centers = centers
        self.coef = coef

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Displacement in mm at ``points`` (K, 3) mm; returns (K, 3) mm."""
        z = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros_like(z)
        if len(self.centers) == 0:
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
        Rank K of the kernel approximation.
    kernel_rel_error : float (property)
        Measured ``||G - U U^T||_F / ||G||_F``; computed on first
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
        could have passed.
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
        """Measured ``||G - U U^T||_F / ||G||_F`` of the kernel used (0 without one)."""
        return 0.0 if self.kernel is None else self.kernel.rel_error


class MStepResult(NamedTuple):
    """What an M-step returns (probreg's ``MstepResult``)."""

    V: np.ndarray       # (K, 3) kernel-space coefficients, T = Y + U V
    T: np.ndarray       # (M, 3) registered moving points, normalised
    sigma2: float       # updated GMM variance, normalised units


def _sigma2_init(X: np.ndarray, Y: np.ndarray) -> float:
    """(M tr(X^T X) + N tr(Y^T Y) - 2 sum(X)^T sum(Y)) / (D M N) = mean |x - y|^2 / D."""
    N, M = len(X), len(Y)
    num = M * float((X * X).sum()) + N * float((Y * Y).sum()) - 2.0 * float(X.sum(0) @ Y.sum(0))
    return num / (_D * M * N)


def _sigma2_update(xx: np.ndarray, T: np.ndarray, P1: np.ndarray, Pt1: np.ndarray, PX: np.ndarray,
                   Np: float) -> float:
    """The M-step's sigma^2 from the E-step sums at the new points ``T`` (M, 3); ``xx`` (N,) is ``|x_n|^2``."""
    xPx = float(Pt1 @ xx)
    yPy = float(P1 @ (T * T).sum(axis=1))
    trPXT = float(np.einsum("ij,ij->", PX, T))
    return (xPx - 2.0 * trPXT + yPy) / (Np * _D)


def _m_step(xx: np.ndarray, Y: np.ndarray, U: np.ndarray, eye: np.ndarray, e: EStepResult, Np: float,
            lam: float, sigma2: float, pool: Any) -> MStepResult:
    """Solve for ``W`` (low rank, Woodbury) and update sigma^2."""
    V = woodbury_solve(U, eye, e.P1, e.PX, Y, lam * sigma2, pool)
    T = Y + U @ V
    return MStepResult(V, T, _sigma2_update(xx, T, e.P1, e.Pt1, e.PX, Np))


def _end_of_iteration(progress: Optional[ProgressCallback], it: int, max_iter: int, sigma2: float,
                      objective: float, rel_change: float, tol: float) -> tuple[float, Optional[str]]:
    """Report one EM iteration and test the stopping rules.

    Returns ``(sigma2, reason)``: sigma2 floored at :data:`SIGMA2_FLOOR`, and
    ``"sigma2_floor"``, ``"tol"`` or None (go on).
    """
    emit(progress, Progress(stage="cpd", done=it, total=max_iter,
                            message=f"CPD iteration {it}/{max_iter}: sigma2={sigma2:.3g}",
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
                 blas_threads: Optional[int] = 1, threads: int = 1,
                 estep_cache: Optional[EStepCache] = None,
                 thread_budget: Optional[Callable[[], int]] = None) -> CPDResult:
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
        E-step truncation tolerance delta (docs/registration-cpd.md, "Speed"); None = always dense.
    blas_threads : int or None
        OpenBLAS threads during the run (restored afterwards); None leaves BLAS alone.
    threads : int
        Python threads sharing the dense E-step's column chunks (numpy releases
        the GIL in them). The chunks and the order they are summed in do not
        depend on it, so any value gives bit-identical results.
    estep_cache : EStepCache, optional
        What the runs on these points share (see :func:`estep_cache_for`):
        the fixed side of the E-step, its row order and the memoised first
        E-step. Must match the points (else InputError); changes no bit.
    thread_budget : callable, optional
        Called before every iteration: how many threads the run may use now
        (e.g. more once the search's other workers went idle). The pool of
        ``threads`` is used in that iteration only when it returns more than
        1; results do not depend on it.

    Returns
    -------
    CPDResult
    """
    if blas_threads is not None:
        blas_threads = _check_int("blas_threads", blas_threads, 1)
    threads = _check_int("threads", threads, 1)
    with _blas_threads(blas_threads), _chunk_pool(threads) as pool:
        return _nonrigid_cpd(moving, fixed, lam, beta, w, max_iter, tol, kernel, rank, progress, cancel,
                             kernel_tol, kernel_leak, truncation, pool, estep_cache, thread_budget)


def _checked_inputs(lam: Any, beta: Any, moving: Any, fixed: Any, w: Any, max_iter: Any, tol: Any,
                    truncation: Any):
    """Checked settings and normalised points.

    Returns ``(lam, beta, w, max_iter, tol, truncation, norm, Y (M, 3), X (N, 3))``.
    """
    lam = _check_real("lambda", lam, 0.0)
    beta = _check_real("beta", beta, 0.0)
    w = _check_real("w (outlier weight)", w, 0.0, 1.0, lo_open=False, hi_open=True)
    max_iter = _check_int("max_iter", max_iter, 0)
    tol = _check_real("tol", tol, 0.0, lo_open=False)
    if truncation is not None:
        truncation = _check_real("truncation", truncation, 0.0, 1.0)
    Ym = _as_points("moving", moving)
    Xm = _as_points("fixed", fixed)
    norm = Normalization.from_fixed(Xm)
    return lam, beta, w, max_iter, tol, truncation, norm, norm.forward(Ym), norm.forward(Xm)


def _nonrigid_cpd(moving, fixed, lam, beta, w, max_iter, tol, kernel, rank, progress, cancel, kernel_tol,
                  kernel_leak, truncation, pool=None, estep_cache=None, thread_budget=None) -> CPDResult:
    """The EM driver of :func:`nonrigid_cpd` (BLAS limit and thread pool already set up)."""
    t0 = time.perf_counter()
    lam, beta, w, max_iter, tol, truncation, norm, Y, X = _checked_inputs(lam, beta, moving, fixed, w, max_iter,
                                                                          tol, truncation)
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
    if estep_cache is not None and not (isinstance(estep_cache, EStepCache) and estep_cache.matches(X, Y)):
        raise InputError("estep_cache: the given EStepCache was built for other points; "
                         "build it with estep_cache_for(moving, fixed)")

    sigma2 = _sigma2_init(X, Y)
    estep = _EStep(X, M, truncation, pool, cache=estep_cache)
    T = Y.copy()
    V = np.zeros((U.shape[1], 3))
    objective: list[float] = []
    L_old = math.nan
    converged = False
    stop = "max_iter"
    it = 0
    eye = np.eye(U.shape[1])
    xx = (X * X).sum(axis=1)   # |x_n|^2 of the fixed points, for every sigma^2 update
    max_leak = 0.0
    for it in range(1, max_iter + 1):
        check(cancel)
        # The pool only where the budget allows (another worker idle): no bit depends on it.
        pool_now = pool if thread_budget is None or pool is None or thread_budget() > 1 else None
        estep.use_pool(pool_now)
        c = _outlier_c(sigma2, w, M, N)
        e = estep.first(T, sigma2, c) if it == 1 else estep(T, sigma2, c)
        L = -e.logden + 0.5 * _D * N * math.log(sigma2) + 0.5 * lam * float(np.einsum("ij,ij->", V, V))
        ntol = abs((L - L_old) / L) if math.isfinite(L_old) and L != 0 else math.inf
        objective.append(L)
        Np = float(e.P1.sum())
        if not (Np > 0.0 and math.isfinite(Np)):
            raise ConvergenceError("CPD: no scan point corresponds to any CAD point (all outliers); "
                                   "check the initial alignment or lower w")
        # Refine the kernel when its neglected modes could start to matter.
        kernel, leak = refine_for_leak(kernel, e.P1, lam, sigma2, kernel_leak, cancel)
        if kernel.U is not U:
            U = kernel.U
            eye = np.eye(U.shape[1])
        max_leak = max(max_leak, leak)
        V, T, sigma2 = _m_step(xx, Y, U, eye, e, Np, lam, sigma2, pool_now)
        if not (math.isfinite(sigma2) and np.all(np.isfinite(V))):
            raise ConvergenceError(f"CPD diverged at iteration {it}: sigma2={sigma2!r}")
        sigma2, reason = _end_of_iteration(progress, it, max_iter, sigma2, L, ntol, tol)
        if reason:
            converged, stop = True, reason
            break
        L_old = L

    fld = DisplacementField(norm, beta=beta, centers=kernel.centers, coef=kernel.E @ V)
    return CPDResult(vertices=norm.inverse(T), iterations=it if max_iter > 0 else 0, converged=converged,
                     sigma2=float(sigma2), objective=objective, seconds=time.perf_counter() - t0,
                     kernel_rank=kernel.rank, field=fld,
                     stop_reason=stop if max_iter > 0 else "max_iter", normalization=norm, kernel=kernel,
                     sparse_iterations=estep.sparse_used, kernel_leak=max_leak)


def kernel_for(moving: Any, fixed: Any, beta: float, *, tol: float = DEFAULT_KERNEL_TOL,
               max_rank: Optional[int] = None, cancel: Optional[CancelToken] = None) -> KernelFactorization:
    """The :class:`KernelFactorization` that ``nonrigid_cpd(moving, fixed, beta=beta)`` would compute.

    Compute it once per beta and pass it as ``kernel=`` to evaluate many lambda values.
    """
    norm = Normalization.from_fixed(fixed)
    return KernelFactorization.compute(norm.forward(_as_points("moving", moving)), beta, tol=tol,
                                       max_rank=max_rank, cancel=cancel)


def estep_cache_for(moving: Any, fixed: Any, *, w: Optional[float] = 0.1,
                    truncation: Optional[float] = DEFAULT_TRUNCATION) -> EStepCache:
    """The :class:`EStepCache` that ``nonrigid_cpd(moving, fixed, estep_cache=...)`` runs share.

    Build it once for a scan and a CAD and pass it to every run: they then
    skip sorting the points into tiles, building the KD-tree and, for the
    outlier weight ``w`` and ``truncation`` given here (None: do not
    precompute), the first E-step, which is the same for every ``lam`` and
    ``beta`` (it is computed here, so that forked workers inherit it).
    """
    norm = Normalization.from_fixed(fixed)
    Y = norm.forward(_as_points("moving", moving))
    X = norm.forward(_as_points("fixed", fixed))
    cache = EStepCache(X, Y)
    _ = cache.tree  # built now: forked workers inherit it
    if w is not None:
        w = _check_real("w (outlier weight)", w, 0.0, 1.0, lo_open=False, hi_open=True)
        if truncation is not None:
            truncation = _check_real("truncation", truncation, 0.0, 1.0)
        sigma2 = _sigma2_init(X, Y)
        # BLAS as in the runs, so the memoised result is bit for bit theirs; the
        # chunks on two threads (no bit depends on it): nothing else runs yet.
        with _blas_threads(1), _chunk_pool(2) as pool:
            _EStep(X, len(Y), truncation, pool, cache=cache).first(Y.copy(), sigma2,
                                                                     _outlier_c(sigma2, w, len(Y), len(X)))
    return cache
