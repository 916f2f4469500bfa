"""CPD E-step
==========

``P1``, ``Pt1``, ``PX`` and the log-likelihood term of a CPD E-step without
forming ``P``: dense tiles in a compact spatial order (compiled,
:mod:`._cpd_tile`), truncated to the tiles within a radius once ``sigma`` is
small, or a KD-tree pair list kept as a Verlet list. What the runs on one
scan and CAD share (the CAD side, the row order, the first E-step) lives in
an :class:`EStepCache`. Measurements behind every constant:
docs/registration-cpd.md ("Speed").
"""
from __future__ import annotations

import hashlib
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import partial
from typing import Callable, Iterator, NamedTuple, Optional

import numpy as np
from scipy.spatial import cKDTree

from ._cpd_common import _D
from ._cpd_tile import EXPONENT_FLOOR, LOG2E, add_columns, pair_sums, tile_sums

_CHUNK_ENTRIES = 3 << 16          # ~1.5 MB of float64 per E-step chunk (2^16 .. 3 x 2^17: within 2 %)
_MAX_CHUNK_BYTES = 64 << 20       # hard bound on any temporary block
_SPARSE_MAX_FRACTION = 0.01       # use the KD-tree E-step below this pair fraction
_TINY_C = 1e-30                   # below this the outlier term cannot rescue underflow
# The shifted (w ~ 0) path's exponents are clipped here before numpy's exp():
# exp(-700) ~ 1e-304 is zero against its denominators (>= 1), while numpy's
# float64 exp leaves its SIMD path in the underflow range and gets 5-12x slower.
# Every other E-step runs compiled tiles (._cpd_tile), which clip at the same value.
_EXP_FLOOR = EXPONENT_FLOOR
_PAIR_PADDING = 1.2               # the sparse E-step keeps pairs within 1.2 r, reused while they cover r
_ROW_BLOCK = 64                   # moving points per tile row block (dense E-step truncation)
# The dense E-step's chunks run as this many fixed groups (the thread pool's
# tasks): each accumulates its own [P1, PX], so the sums are parallel too, and
# 8 tasks balance two threads when truncation leaves the chunks unequal.
_CHUNK_GROUPS = 8


class EStepResult(NamedTuple):
    """What an E-step returns (probreg's ``EstepResult``)."""

    P1: np.ndarray      # (M,) P 1: total responsibility of each moving point
    Pt1: np.ndarray     # (N,) P^T 1: share of each fixed point explained by the moving points
    PX: np.ndarray      # (M, 3) P X
    logden: float       # sum_n log(den_n), the likelihood term of the objective


def _outlier_c(sigma2: float, w: float, M: int, N: int) -> float:
    """The E-step's outlier constant ``c = (2 pi sigma2)^(D/2) w/(1-w) M/N``."""
    return (2.0 * math.pi * sigma2) ** (_D / 2.0) * w / (1.0 - w) * M / N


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


class EStepCache:
    """What every E-step of the runs on one fixed set and one initial moving set shares.

    The fixed (CAD) side of the tiles -- compact column order, sorted
    coordinates, chunk boxes, the KD-tree -- and the compact row order of the
    initial moving points depend only on the two point sets, and the first
    E-step of every run (at the initial moving points and ``sigma2_init``)
    only on them and the outlier constant ``c``: the search's evaluations
    share all of it, so it is built once (before the worker processes fork)
    and the first E-step is memoised. A memoised result is the very one the
    E-step computed (read-only arrays), so sharing changes no bit.

    Parameters
    ----------
    X : ndarray, shape (N, 3)
        Fixed points, normalised.
    Y : ndarray, shape (M, 3), or int
        Initial moving points, normalised; or only their number M (a run's
        own, unshared geometry: the row order is then taken from the first
        moving points the E-step sees).
    """

    def __init__(self, X: np.ndarray, Y: "np.ndarray | int") -> None:
        M, N = (Y, len(X)) if isinstance(Y, (int, np.integer)) else (len(Y), len(X))
        self.X = X
        self.N, self.M = N, M
        self.fingerprint = "" if isinstance(Y, (int, np.integer)) else _fingerprint(X, Y)
        # Columns per chunk: ~_CHUNK_ENTRIES entries (L2 resident), at least 16,
        # never more than _MAX_CHUNK_BYTES of float64.
        nb = max(16, _CHUNK_ENTRIES // max(M, 1))
        nb = min(nb, max(1, _MAX_CHUNK_BYTES // (8 * max(M, 1))), max(N, 1))
        self.nb = int(nb)
        self.col_order = _compact_order(X, self.nb)
        self.Xs = np.ascontiguousarray(X[self.col_order])
        self.xxs = (self.Xs * self.Xs).sum(axis=1)
        self.XR = np.c_[np.ones(N), self.Xs]          # [1, x] per sorted fixed point, (N, 4)
        self.starts = list(range(0, N, self.nb))
        self.col_lo = np.array([self.Xs[j:j + self.nb].min(axis=0) for j in self.starts]).reshape(-1, 3)
        self.col_hi = np.array([self.Xs[j:j + self.nb].max(axis=0) for j in self.starts]).reshape(-1, 3)
        self.rb = _ROW_BLOCK
        # The moving points deform smoothly, so an order that is compact for
        # the initial ones stays compact for the run.
        self.row_order = None if isinstance(Y, (int, np.integer)) else _compact_order(Y, self.rb)
        self._tree: Optional[cKDTree] = None
        self._first: dict[tuple, tuple[EStepResult, float]] = {}

    @property
    def tree(self) -> cKDTree:
        """KD-tree of the fixed points (built on first use)."""
        if self._tree is None:
            self._tree = cKDTree(self.X)
        return self._tree

    def matches(self, X: np.ndarray, Y: np.ndarray) -> bool:
        """True if built for these normalised fixed and initial moving points."""
        return (bool(self.fingerprint) and len(X) == self.N and len(Y) == self.M
                and _fingerprint(X, Y) == self.fingerprint)

    def first(self, key: tuple) -> Optional[tuple[EStepResult, float]]:
        """The memoised first E-step ``(result, dense fraction)`` for ``key``, or None."""
        return self._first.get(key)

    def remember(self, key: tuple, e: EStepResult, fraction: float) -> None:
        """Memoise a first E-step (its arrays are made read-only: runs share them)."""
        for a in e[:3]:
            a.flags.writeable = False
        self._first.setdefault(key, (e, fraction))


def _fingerprint(X: np.ndarray, Y: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in (X, Y):
        h.update(np.int64(len(a)).tobytes())
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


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
    ``cache`` (an :class:`EStepCache` of the same points) supplies the fixed
    side, the row order and the memoised first E-step instead of building them.
    """

    def __init__(self, X: np.ndarray, M: int, truncation: Optional[float],
                 pool: Optional[ThreadPoolExecutor] = None, cache: Optional[EStepCache] = None) -> None:
        self.X = X
        self._pool = pool
        self._local = threading.local()
        self.N = len(X)
        self.M = M
        self.truncation = truncation
        self.cache = cache if cache is not None else EStepCache(X, M)   # a run's own: nothing shared
        for name in ("nb", "col_order", "Xs", "xxs", "XR", "starts", "col_lo", "col_hi", "rb", "row_order"):
            setattr(self, name, getattr(self.cache, name))
        self.row_starts = np.arange(0, M, self.rb)
        self._row_block = np.arange(M) // self.rb      # each row's block
        self._ones = np.ones(M)
        self._block_sizes = np.diff(np.r_[self.row_starts, M]).astype(float)
        self._chunk_sizes = np.diff(np.r_[self.starts, self.N]).astype(float)
        self.sparse_used = 0
        self._pairs: Optional[tuple] = None   # (T0, r_list, i, j, X[j]): the kept pair list
        self.dense_fraction: list[float] = []   # share of the M x N entries each dense E-step computed

    def use_pool(self, pool: Optional[ThreadPoolExecutor]) -> None:
        """The thread pool (or None) for the next E-steps; it changes no bit of the result."""
        self._pool = pool

    def first(self, T: np.ndarray, sigma2: float, c: float) -> EStepResult:
        """The run's first E-step, at the cache's initial moving points ``T``: memoised in the cache."""
        key = (float(sigma2), float(c), self.truncation)
        hit = self.cache.first(key)
        if hit is not None:
            self.dense_fraction.append(hit[1])
            return hit[0]
        n_sparse = self.sparse_used
        e = self(T, sigma2, c)
        if self.cache.fingerprint and self.sparse_used == n_sparse:   # shared, dense path: no state to share
            self.cache.remember(key, e, self.dense_fraction[-1])
        return e

    @property
    def tree(self) -> cKDTree:
        return self.cache.tree

    def __call__(self, T: np.ndarray, sigma2: float, c: float) -> EStepResult:
        """The E-step at moving points ``T`` (M, 3): P1 (M,), Pt1 (N,), PX (M, 3), sum_n log(den_n)."""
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
        return np.take(T, self.row_order, axis=0)   # np.take: the same rows, 2-3x faster than T[order]

    def _dense(self, Tp: np.ndarray, sigma2: float, c: float, tiles: tuple) -> EStepResult:
        """The dense path on row-sorted points ``Tp`` with :meth:`_tiles`' ``tiles``."""
        M, N = self.M, self.N
        k = 1.0 / sigma2
        if c <= _TINY_C:
            # w ~ 0: the exponents are shifted per fixed point (GEMM path, numpy exp).
            Ta = np.empty((M, 5))
            Ta[:, :3] = Tp * k
            Ta[:, 3] = (Tp * Tp).sum(axis=1) * (-0.5 * k)
            Ta[:, 4] = 1.0
            Xa = np.empty((N, 5))
            Xa[:, :3] = self.Xs
            Xa[:, 3] = 1.0
            Xa[:, 4] = self.xxs * (-0.5 * k)
            chunk = partial(self._shifted_chunk, Ta, Xa, c)
        else:
            # The compiled tiles (._cpd_tile), base-2 exponents: [t k2, -|t|^2 k2/2] . [x, 1] - |x|^2 k2/2.
            k2 = k * LOG2E
            Tt = np.empty((4, M))
            np.multiply(Tp.T, k2, out=Tt[:3])
            Tt[3] = (Tp * Tp).sum(axis=1) * (-0.5 * k2)
            Xt = np.empty((N, 4))
            Xt[:, :3] = self.Xs
            Xt[:, 3] = self.xxs * (-0.5 * k2)
            chunk = partial(self._tile_chunk, Tt, Xt, c)
        Pt1s = np.empty(N)
        logd = np.empty(N)
        task = partial(self._dense_group, chunk, tiles, Pt1s, logd)
        groups = self._chunk_groups()
        parts = [task(g) for g in groups] if self._pool is None else list(self._pool.map(task, groups))
        # Each group sums its chunks in chunk order and the groups are added in
        # group order, whatever ran them: any thread count gives the same bits.
        Z4, entries = parts[0]
        for Zg, n in parts[1:]:
            Z4 += Zg
            entries += n
        P1 = np.empty(M)
        PX = np.empty((M, 3))
        P1[self.row_order] = Z4[0]
        PX[self.row_order] = Z4[1:].T
        Pt1 = np.empty(N)
        Pt1[self.col_order] = Pt1s
        self.dense_fraction.append(entries / max(1, M * N))
        return EStepResult(P1, Pt1, PX, float(logd.sum()))

    def _tiles(self, Tp: np.ndarray, r: Optional[float], k: float):
        """Per column chunk its rows (None: all) and a lower bound of its exponents,
        and the fraction of the M x N pairs surely within ``r`` (1 when r is None).

        Row-block boxes against chunk boxes: a block takes part if its box is
        within ``r`` of the chunk's; the bound is the exponent of the farthest
        pair the chunk's boxes allow (the clips are needed only below a floor).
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
        if near is None:
            return [None] * n_chunks, -0.5 * k * far2.max(axis=0, initial=0.0), sure
        lowest = -0.5 * k * np.where(near, far2, 0.0).max(axis=0, initial=0.0)
        every = near.all(axis=0)
        near_rows = near.T[:, self._row_block] if not every.all() else None   # (C, M): row m near chunk i
        # A chunk's rows: those of its near blocks, ascending (the blocks are runs of rows).
        rows: list[Optional[np.ndarray]] = [None if every[i] else np.flatnonzero(near_rows[i])
                                            for i in range(n_chunks)]
        return rows, lowest, sure

    def _chunk_groups(self) -> list[range]:
        """The column chunks in :data:`_CHUNK_GROUPS` fixed runs: the E-step's parallel tasks.

        Fixed by the chunk count alone (never by the thread count), so the
        summation order, and every bit, is the same for any number of threads.
        """
        n = len(self.starts)
        g = max(1, min(_CHUNK_GROUPS, n))
        cuts = [n * k // g for k in range(g + 1)]
        return [range(a, b) for a, b in zip(cuts[:-1], cuts[1:])]

    def _dense_group(self, chunk: Callable[..., np.ndarray], tiles: tuple, Pt1s: np.ndarray, logd: np.ndarray,
                     group: range) -> tuple[np.ndarray, int]:
        """Chunks ``group``: their ``[P1; PX^T]`` sum in row order (4, M) and entry count;
        their columns of ``Pt1s`` and ``logd`` (sorted order) are written in place."""
        rows, lowest, _ = tiles
        Z4 = np.zeros((4, self.M))
        entries = 0
        for i in group:
            j0 = self.starts[i]
            j1 = min(self.N, j0 + self.nb)
            Z = chunk(rows[i], lowest[i], i, Pt1s[j0:j1], logd[j0:j1])
            if rows[i] is None:
                Z4 += Z
            else:
                add_columns(Z4, rows[i], Z)
            entries += Z.shape[1] * (j1 - j0)
        return Z4, entries

    def _buffer(self, size: int, name: str = "A") -> np.ndarray:
        # One scratch block per thread and name: reused, so no page faults per chunk.
        key = "buf_" + name
        buf = getattr(self._local, key, None)
        if buf is None or buf.size < size:
            buf = np.empty(max(size, self.M * (self.nb if name == "A" else 4)))
            setattr(self._local, key, buf)
        return buf[:size]

    def _tile_chunk(self, Tt: np.ndarray, Xt: np.ndarray, c: float, sel: Optional[np.ndarray], lowest: float,
                    i: int, pt1: np.ndarray, logd: np.ndarray) -> np.ndarray:
        """Column chunk ``i`` over rows ``sel`` (None: all), compiled (:func:`._cpd_tile.tile_sums`):
        returns ``Z = [P1; PX^T]`` of its rows (4, n); writes its ``pt1`` and ``logd`` (w,)."""
        j0 = self.starts[i]
        j1 = min(self.N, j0 + self.nb)
        w = j1 - j0
        T = Tt if sel is None else np.take(Tt, sel, axis=1)
        n = T.shape[1]
        A = self._buffer(n * w).reshape(w, n)
        Z = self._buffer(4 * n, "Z").reshape(4, n)
        tile_sums(T, Xt[j0:j1], self.XR[j0:j1], c, A, Z, pt1, logd)
        return Z

    def _shifted_chunk(self, Ta: np.ndarray, Xa: np.ndarray, c: float, sel: Optional[np.ndarray], lowest: float,
                       i: int, pt1: np.ndarray, logd: np.ndarray) -> np.ndarray:
        """Column chunk ``i`` for ``c <= _TINY_C`` (w ~ 0): nothing may underflow, so the
        exponents are shifted by each fixed point's maximum ``cm``; ``se >= 1`` and
        ``log(den) = logaddexp(log(se) + cm, log c)``."""
        j0 = self.starts[i]
        j1 = min(self.N, j0 + self.nb)
        w = j1 - j0
        Tr = Ta if sel is None else np.take(Ta, sel, axis=0)
        A = self._buffer(len(Tr) * w).reshape(len(Tr), w)   # (rows, columns) here
        np.dot(Tr, Xa[j0:j1].T, out=A)              # exponents -|x - t|^2/(2 sigma2)
        cm = A.max(axis=0) if len(Tr) else np.zeros(w)
        A -= cm
        if lowest < _EXP_FLOOR:
            np.maximum(A, _EXP_FLOOR, out=A)
        np.exp(A, out=A)
        se = self._ones[:len(Tr)] @ A
        ld = np.log(se) + cm
        if c > 0.0:
            ld = np.logaddexp(ld, math.log(c))
        rr = np.exp(cm - ld)         # 1 / (se + c exp(-cm)), for the shifted exponentials
        pt1[:] = se * rr
        logd[:] = ld
        return np.ascontiguousarray((A @ (self.XR[j0:j1] * rr[:, None])).T)

    # ---------------------------------------------------------------- sparse
    def _sparse(self, T: np.ndarray, sigma2: float, c: float, r: float) -> EStepResult:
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
        se, P1, PX, _ = pair_sums(T, i, j, Xj, sigma2, r, c, M, N)   # compiled (._cpd_tile)
        den = se + c
        Pt1 = se * (1.0 / den)
        return EStepResult(P1, Pt1, PX, float(np.log(den).sum()))

