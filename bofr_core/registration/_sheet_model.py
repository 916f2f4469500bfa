"""Thin-sheet model
================

:class:`SheetModel`: what :meth:`SheetRegistrar.prepare
<bofr_core.registration.sheet.SheetRegistrar.prepare>` computes once per
scan/CAD pair (rest frames, boundary weights, the CAD contour and its arcs, bending flaps,
the smoother, the fixed sparse pattern of the Gauss-Newton matrix), and the
energy, gradient and damped Gauss-Newton matrix on it. Everything that
changes during a registration is passed in (:class:`._sheet_terms._State`,
:class:`._sheet_terms._Fixed`). See docs/registration-sheet.md.
"""
from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from ..errors import ConvergenceError, InputError
from ..mesh import Mesh
from ..proximity import SurfaceQuery
from ._sheet_contour import SheetContour
from ._sheet_rest import NormalRest, normal_rest, strain_rows
from ._sheet_terms import (
    _cauchy_energy,
    _cauchy_weight,
    _Data,
    _dihedral,
    _dot,
    _FaceTracker,
    _Fixed,
    _local_quadratic_smoother,
    _polar_2,
    _State,
    _Terms,
)

_SQRT2 = math.sqrt(2.0)


def _check_meshes(scan: Mesh, cad: Mesh) -> None:
    """InputError unless both meshes have triangles and finite vertices."""
    for m, role in ((scan, "scan"), (cad, "CAD")):
        if m.n_vertices < 3 or m.n_faces < 1:
            raise InputError(f"sheet registrar: the {role} mesh has no triangles")
        if not np.all(np.isfinite(m.vertices)):
            raise InputError(f"sheet registrar: the {role} mesh has non-finite vertex coordinates")


def _vertex_order(mesh: Mesh, flaps: np.ndarray) -> np.ndarray:
    """Fill-reducing vertex order (minimum degree on the vertex graph, flap diagonals included)."""
    n = mesh.n_vertices
    k, l_ = flaps[:, 2], flaps[:, 3]
    kl = sp.coo_matrix((np.ones(2 * len(flaps)), (np.r_[k, l_], np.r_[l_, k])), shape=(n, n))
    A = (mesh.adjacency + kl + sp.identity(n, format="csr")).tocsc()
    A.data[:] = 1.0
    A = A + sp.identity(n, format="csc") * 8.0  # diagonally dominant: no pivoting needed
    # Only the (post-ordered) column order is wanted: SuperLU computes it before and independently of
    # the numeric factorisation, so an incomplete one that drops every off-diagonal entry returns the
    # same order as the complete one, 2-3 times faster (tests/core/test_sheet.py checks they agree).
    lu = sla.spilu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, drop_tol=1e300, fill_factor=1.0,
                   options=dict(SymmetricMode=True))
    return np.asarray(lu.perm_c, dtype=np.int64).argsort()


class _LowRankDown:
    """Solves with ``H - U U^T / mu`` from the factors of ``H`` (Woodbury; permuted dof order)."""

    def __init__(self, lu: Any, U: np.ndarray, mu: float) -> None:
        self.lu = lu
        self.U = U
        self.HU = lu.solve(U) if U.shape[1] else U
        cap = mu * np.eye(U.shape[1]) - U.T @ self.HU
        self.cap = np.linalg.inv(0.5 * (cap + cap.T)) if U.shape[1] else cap

    def solve(self, b: np.ndarray) -> np.ndarray:
        y = self.lu.solve(b)
        return y + self.HU @ (self.cap @ (self.U.T @ y))


class SheetModel:
    """The parameter-independent part of a thin-sheet registration.

    Built by named steps, in this order: :meth:`_membrane_frames`,
    :meth:`_vertex_areas`, :meth:`_scan_boundary`, :meth:`_cad_contour`,
    :meth:`_bending_flaps`, :meth:`_smoothing`, :meth:`_gauss_newton_pattern`.
    Read-only afterwards.

    Parameters
    ----------
    scan, cad, cad_query : Mesh, Mesh, SurfaceQuery
        The rest shape, the CAD and its exact closest-point queries (see
        :meth:`SheetRegistrar.prepare <bofr_core.registration.sheet.SheetRegistrar.prepare>`).
    bending_length, smooth_radius : float or None
        mm; None: ``bending_spacings`` / ``smooth_spacings`` (at least 3)
        times the scan's median edge length.
    isotropic_damping : float
        Weight of the per-area part of the damping (see :meth:`factor`).

    Raises
    ------
    InputError
        Empty or non-finite meshes, or a CAD without a boundary.
    """

    def __init__(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery, *, bending_length: Optional[float],
                 bending_spacings: float, smooth_radius: Optional[float], smooth_spacings: float,
                 isotropic_damping: float) -> None:
        _check_meshes(scan, cad)
        self.scan = scan
        self.cad = cad
        self.cad_query = cad_query
        self.cad_normals = cad.face_normals()
        self.iso_damping = float(isotropic_damping)
        area2 = self._membrane_frames()
        self._vertex_areas()
        self._scan_boundary()
        self._cad_contour()
        self._bending_flaps(area2, bending_length, bending_spacings)
        self._smoothing(smooth_radius, smooth_spacings)
        self._gauss_newton_pattern()
        self.tracker = _FaceTracker(cad, cad_query, self.cad_normals)

    # ------------------------------------------------------------------ build steps
    def _membrane_frames(self) -> np.ndarray:
        """Rest frame of every scan triangle and its hat-function gradients; returns twice the areas (m,)."""
        p, f = self.scan.vertices, self.scan.faces
        e1 = p[f[:, 1]] - p[f[:, 0]]
        e2 = p[f[:, 2]] - p[f[:, 0]]
        nrm = np.cross(e1, e2)
        area2 = np.linalg.norm(nrm, axis=1)
        l1 = np.linalg.norm(e1, axis=1)
        ok = (area2 > 1e-12 * np.maximum(l1, 1e-300) ** 2) & (l1 > 0)
        safe_l1 = np.where(ok, l1, 1.0)
        safe_a2 = np.where(ok, area2, 1.0)
        E1 = e1 / safe_l1[:, None]
        N = nrm / safe_a2[:, None]
        E2 = np.cross(N, E1)
        # Rest edge matrix in the 2-D frame: columns (|e1|, 0) and (e2.E1, e2.E2).
        a11, a21 = l1, np.zeros_like(l1)
        a12 = np.einsum("ij,ij->i", e2, E1)
        a22 = np.einsum("ij,ij->i", e2, E2)
        det = np.where(ok, a11 * a22 - a12 * a21, 1.0)
        inv = np.empty((len(f), 2, 2))
        inv[:, 0, 0] = a22 / det
        inv[:, 0, 1] = -a12 / det
        inv[:, 1, 0] = -a21 / det
        inv[:, 1, 1] = a11 / det
        D = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
        G = np.einsum("ak,mkj->maj", D, inv)  # (m, 3 corners, 2): F = sum_a x_a G_a^T
        G[~ok] = 0.0
        self.G = G
        self.tri_area = np.where(ok, 0.5 * area2, 0.0)
        self.rest_frame = np.stack([E1, E2, N], axis=2)  # (m, 3, 3) columns E1, E2, N
        self.rest_frame[~ok] = np.eye(3)
        self.tri_ok = ok
        return area2

    def _vertex_areas(self) -> None:
        """Rest area of every scan vertex (the weight of its surface residual)."""
        self.vertex_area = self.scan.vertex_areas()
        if not np.all(self.vertex_area > 0):
            # Unreferenced vertices: give them the mean area so they still follow the data.
            va = self.vertex_area
            va[va <= 0] = float(np.mean(va[va > 0])) if np.any(va > 0) else 1.0

    def _scan_boundary(self) -> None:
        """Boundary vertices of the scan (contour and holes) with each one's share of its length."""
        p = self.scan.vertices
        be = self.scan.boundary_edges
        self.bnd = np.unique(be.ravel()) if len(be) else np.zeros(0, dtype=np.int64)
        blen = np.linalg.norm(p[be[:, 1]] - p[be[:, 0]], axis=1) if len(be) else np.zeros(0)
        lw = np.zeros(self.scan.n_vertices)
        if len(be):
            np.add.at(lw, be[:, 0], 0.5 * blen)
            np.add.at(lw, be[:, 1], 0.5 * blen)
        self.bnd_len = lw[self.bnd]

    def _cad_contour(self) -> None:
        """CAD boundary edges with the arc each is a chord of (:class:`._sheet_contour.SheetContour`)."""
        seg, seg_face, _ = self.cad.boundary_half_edges
        if self.bnd.size and not len(seg):
            raise InputError("sheet registrar: the CAD mesh has no boundary (contour) to register the scan's onto")
        self.contour = SheetContour.of(self.cad.vertices, self.cad_normals, seg, seg_face) if len(seg) else None

    def _bending_flaps(self, area2: np.ndarray, bending_length: Optional[float], bending_spacings: float) -> None:
        """Every interior edge's flap and discrete-shell weight; the bending stiffness ``L_b^4``."""
        p, f = self.scan.vertices, self.scan.faces
        fhe = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        fopp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
        fface = np.tile(np.arange(len(f)), 3)
        fkey = np.sort(fhe, axis=1)
        order_e = np.lexsort((fkey[:, 1], fkey[:, 0]))
        sk = fkey[order_e]
        same = np.all(sk[1:] == sk[:-1], axis=1)
        # Exactly two half-edges on the edge (manifold interior edge).
        first = np.where(same & np.r_[True, ~same[:-1]] & np.r_[~same[1:], True])[0]
        ha, hb = order_e[first], order_e[first + 1]
        self.flaps = np.stack([fhe[ha, 0], fhe[ha, 1], fopp[ha], fopp[hb]], axis=1).astype(np.int64)
        tri_area = 0.5 * area2
        el = np.linalg.norm(p[self.flaps[:, 1]] - p[self.flaps[:, 0]], axis=1)
        aa = tri_area[fface[ha]] + tri_area[fface[hb]]
        self.flap_w = np.where(aa > 0, 3.0 * el * el / np.maximum(aa, 1e-300), 0.0)
        self.flap_dof = (3 * self.flaps[:, :, None] + np.arange(3)).reshape(-1, 12)
        self.spacing = float(np.median(self.scan.edge_lengths()))
        self.bending_length_mm = (bending_spacings * self.spacing if bending_length is None
                                  else float(bending_length))
        self.kb = self.bending_length_mm ** 4

    def _smoothing(self, smooth_radius: Optional[float], smooth_spacings: float) -> None:
        """The smoother of the bending target and the ring means of the residuals (robust weights)."""
        scan, n = self.scan, self.scan.n_vertices
        self.smooth_radius_mm = (max(smooth_spacings, 3.0) * self.spacing if smooth_radius is None
                                 else float(smooth_radius))
        self.smoother = _local_quadratic_smoother(scan.vertices, scan.vertex_normals(), self.smooth_radius_mm)
        ring = (scan.adjacency + sp.identity(n, format="csr")).tocsr() @ sp.diags(self.vertex_area)
        self.ring_mean = (sp.diags(1.0 / np.asarray(ring.sum(axis=1)).ravel()) @ ring).tocsr()

    def _gauss_newton_pattern(self) -> None:
        """Sparse pattern of the Gauss-Newton matrix (fixed), in a fill-reducing dof order.

        The matrix is made of 3x3 vertex blocks: the vertex pairs of every
        triangle, every vertex and every bending flap. Its CSR arrays (rows
        and, within a row, columns ascending in the new order) and the slot
        of every contribution of :meth:`factor` (``pat_inv``) are laid out
        block-wise, which only needs the vertex pairs sorted.
        """
        f, n = self.scan.faces, self.scan.n_vertices
        self.tri_dof = (3 * f[:, :, None] + np.arange(3)).reshape(-1, 9)  # (m, 9)
        order = _vertex_order(self.scan, self.flaps)  # new position -> old vertex
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
        # Vertex pairs of the contributions, in factor()'s order: triangles (m, 3, 3), vertices, flaps (e, 4, 4).
        groups = [pos[f], pos[np.arange(n)][:, None], pos[self.flaps]]
        keys = np.concatenate([(g[:, :, None] * n + g[:, None, :]).ravel() for g in groups])
        # np.unique(keys, return_inverse=True), the block of every contribution, from one (SIMD) argsort.
        srt = np.argsort(keys)
        sk = keys[srt]
        new_key = np.r_[True, sk[1:] != sk[:-1]]
        ukeys = sk[new_key]
        blk = np.empty(len(keys), dtype=np.int64)
        blk[srt] = np.cumsum(new_key) - 1
        del keys, srt, sk, new_key
        brow, bcol = ukeys // n, ukeys % n
        bptr = np.searchsorted(brow, np.arange(n + 1))
        deg = np.diff(bptr)
        # dof row 3p+a holds, for each block (p, q) of block row p, the columns 3q, 3q+1, 3q+2.
        start = 9 * bptr[:-1, None] + 3 * deg[:, None] * np.arange(3)  # (n, 3) first slot of each dof row
        self.pat_indptr = np.r_[start.ravel(), 9 * bptr[-1]].astype(np.int32)
        within = np.arange(len(ukeys)) - bptr[brow]  # rank of each block in its block row
        self.pat_indices = np.empty(9 * len(ukeys), dtype=np.int32)
        for x in range(3):
            for y in range(3):
                self.pat_indices[start[brow, x] + 3 * within + y] = 3 * bcol + y
        # Slot of contribution (r, c) of an element's (3k x 3k) block: block b of its vertex pair
        # (r // 3, c // 3), then row coordinate x = r % 3 and column coordinate y = c % 3, i.e.
        # first[b] + stride[b] x + y; built block-wise in place (the flaps' 144 slots each are most
        # of the memory: no full-size temporaries).
        first = 9 * bptr[brow] + 3 * within
        stride = 3 * deg[brow]
        xy = np.arange(3)
        self.pat_inv = np.empty(sum(9 * g.size * g.shape[1] for g in groups), dtype=np.int64)
        o = ob = 0
        for g in groups:
            k = g.shape[1]
            b = blk[ob:ob + g.size * k].reshape(len(g), k, 1, k, 1)
            ob += g.size * k
            out = self.pat_inv[o:o + 9 * g.size * k].reshape(len(g), k, 3, k, 3)
            o += 9 * g.size * k
            out[...] = first[b]
            out += stride[b] * xy[:, None, None]
            out += xy
        self.dof_pos = (3 * pos[:, None] + np.arange(3)).ravel()  # old dof -> new dof
        self.nd = 3 * n

    # ------------------------------------------------------------------ energy
    def state(self, x: np.ndarray, prev: Optional[_State], fx: Optional[_Fixed]) -> _State:
        """Membrane and data residuals at ``x`` (n, 3), and the energy terms if ``fx`` is given.

        ``prev`` (the previous configuration, or None) gives each vertex's
        likely closest CAD triangle (see :class:`_FaceTracker`); None queries
        every vertex exactly.
        """
        f = self.scan.faces
        F = np.einsum("maj,mak->mjk", x[f], self.G)  # (m, 3, 2)
        R, S = _polar_2(F)
        e11 = S[:, 0, 0] - 1.0
        e22 = S[:, 1, 1] - 1.0
        e12 = S[:, 0, 1]
        en = self.tri_area * (e11 * e11 + e22 * e22 + 2.0 * e12 * e12)
        theta, dtheta = _dihedral(x, self.flaps)
        cp, face = self.tracker.closest(x, None if prev is None else prev.data.face)
        nrm = self.cad_normals[face]
        d = np.einsum("ij,ij->i", x - cp, nrm)
        if self.bnd.size and self.contour is not None:
            db, m, bp = self.contour.distance(x[self.bnd])
        else:
            bp = np.zeros((0, 3))
            m = np.zeros((0, 3))
            db = np.zeros(0)
        st = _State(x, R, S, en, theta, dtheta, _Data(d, nrm, cp, face, db, m, bp), None)
        if fx is not None:
            st.terms = self.terms(st, fx)
        return st

    def _membrane_energy(self, st: _State, fx: _Fixed) -> float:
        """Membrane energy / mu: ``sum_t A_t ||S_t - I - E0_t||^2`` less the released part (``fx``'s rest metric)."""
        if fx.strain_degree is None and fx.strain0 is None:
            return float(st.en.sum())
        if fx.strain_degree is None:
            r = self._strain_values(st.S, fx)
            return _dot(self.tri_area, np.einsum("mr,mr->m", r, r))
        # ||r||^2 - g ||P r||^2 (g = strain_release): gradient B^T A (r - g P r), Gauss-Newton
        # matrix H - g U U^T / mu (see factor).
        r = self._strain_values(st.S, None)
        if fx.strain0 is not None:
            r = r - fx.strain0
        psi = self.strain_space(fx.strain_degree)
        c = np.einsum("m,mrq,mr->q", self.tri_area, psi, r)
        return _dot(self.tri_area, np.einsum("mr,mr->m", r, r)) - fx.strain_release * _dot(c, c)

    def terms(self, st: _State, fx: _Fixed) -> _Terms:
        """The energy terms at ``st`` with the target, weights and scales of ``fx``."""
        data = st.data
        dth = st.theta - fx.theta_target
        aw = self.vertex_area * fx.w
        return _Terms(
            membrane=float(fx.mu * self._membrane_energy(st, fx)),
            bending=float(self.kb * _dot(self.flap_w, dth * dth)),
            surface=_dot(aw, data.d * data.d),
            boundary=(float(fx.beta * _dot(self.bnd_len, _cauchy_energy(data.db, fx.sb)))
                      if data.db.size else 0.0),
        )

    def smooth_target(self, x: np.ndarray) -> np.ndarray:
        """Bending target (e,): the rest dihedrals carried by the smooth part of the displacement ``x - rest``."""
        rest = self.scan.vertices
        theta, _ = _dihedral(rest + self.smoother @ (x - rest), self.flaps)
        return theta

    def _strain_values(self, S: np.ndarray, fx: Optional[_Fixed]) -> np.ndarray:
        """Membrane residuals ``(e11, e22, sqrt2 e12)`` (m, 3) of stretches ``S`` (m, 2, 2).

        With ``fx.strain_degree`` set, the part a polynomial strain field
        explains (its area-weighted least-squares fit) is removed: that field
        is free (variable projection, see :meth:`strain_space`).
        """
        r = np.stack([S[:, 0, 0] - 1.0, S[:, 1, 1] - 1.0, _SQRT2 * S[:, 0, 1]], axis=1)
        if fx is not None and fx.strain0 is not None:
            r = r - fx.strain0
        if fx is not None and fx.strain_degree is not None:
            psi = self.strain_space(fx.strain_degree)
            c = np.einsum("m,mrq,mr->q", self.tri_area, psi, r)
            r = r - fx.strain_release * np.einsum("mrq,q->mr", psi, c)
        return r

    def cad_strain(self) -> np.ndarray:
        """Strain rows (m, 3) of the rest scan's triangles measured on the planes of their closest CAD triangles.

        The nominal metric under the hypothesis that the free state is the
        nominal moved along its normals (an elastic sag): zero membrane
        strain then means the CAD's lengths (``rest_metric="cad"``,
        experimental, docs/registration-sheet.md). Cached on first use
        (deterministic, so the model stays read-only in effect).
        """
        if "_cad_strain" not in self.__dict__:
            # Onto the plane of the closest CAD triangle, not the clamped closest point: beyond the
            # CAD's outline or over a hole (contour and hole defects) the surface is continued.
            p = self.scan.vertices
            q = self.cad_query.closest(p)
            nrm = self.cad_normals[q.faces]
            cp = p - np.einsum("ij,ij->i", p - q.points, nrm)[:, None] * nrm
            self._cad_strain = strain_rows(self.G, self.scan.faces, cp, self.tri_ok)
        return self._cad_strain

    def normal_rest(self, degree: int, weight: Optional[float] = None) -> NormalRest:
        """The rest strain of an elastic free state (:func:`._sheet_rest.normal_rest`), cached per arguments."""
        cache = self.__dict__.setdefault("_normal_rest", {})
        key = (int(degree), None if weight is None else float(weight))
        if key not in cache:
            cache[key] = normal_rest(self, key[0], key[1])
        return cache[key]

    def strain_space(self, degree: int) -> np.ndarray:
        """Polynomial membrane strain fields (m, 3, q), orthonormal for ``sum_t A_t <., .>``.

        Every symmetric 3-D tensor field whose six components are polynomials
        of total degree <= ``degree`` in the rest scan's two principal
        coordinates, taken to each triangle's rest frame (``E^T T E``, as the
        residual rows ``(e11, e22, sqrt2 e12)``). Such a field is what an
        elastic free state carries relative to the nominal (a smooth strain);
        a hole pulled in or a dent reshaped is mostly not one (but see
        docs/registration-sheet.md: released fully, such fields let the
        contour term fit part of the contour defects). Cached per degree.
        """
        cache = self.__dict__.setdefault("_strain_spaces", {})
        if degree in cache:
            return cache[degree]
        p = self.scan.vertices
        c = p[self.scan.faces].mean(axis=1)
        w = self.tri_area
        mean = np.einsum("m,mj->j", w, c) / w.sum()
        _, _, vt = np.linalg.svd((c - mean) * np.sqrt(w)[:, None], full_matrices=False)
        uv = (c - mean) @ vt[:2].T
        uv /= max(float(np.sqrt(np.einsum("m,mj->", w, uv * uv) / w.sum())), 1e-300)
        phi = np.stack([uv[:, 0] ** i * uv[:, 1] ** j for i in range(degree + 1) for j in range(degree + 1 - i)], 1)
        sym = np.zeros((6, 3, 3))
        for k, (a, b) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            sym[k, a, b] = sym[k, b, a] = 1.0
        Et = self.rest_frame[:, :, :2]
        e = np.einsum("mia,kij,mjb->mkab", Et, sym, Et)  # (m, 6, 2, 2)
        rows = np.stack([e[..., 0, 0], e[..., 1, 1], _SQRT2 * e[..., 0, 1]], axis=2)  # (m, 6, 3)
        psi = np.einsum("mp,mkr->mrpk", phi, rows).reshape(len(w), 3, -1)
        psi[~self.tri_ok] = 0.0
        _, sv, vt = np.linalg.svd((np.sqrt(w)[:, None, None] * psi).reshape(-1, psi.shape[2]), full_matrices=False)
        keep = sv > 1e-8 * sv[0]
        cache[degree] = (psi.reshape(-1, psi.shape[2]) @ (vt[keep].T / sv[keep])).reshape(len(w), 3, -1)
        return cache[degree]

    def _strain_rows(self, st: _State, fx: Optional[_Fixed] = None) -> tuple[np.ndarray, np.ndarray]:
        """Linearised membrane strain rows ``(e11, e22, sqrt2 e12)`` (m, 3, 9) and their values (m, 3)."""
        G = self.G
        r1 = st.R[:, :, 0]
        r2 = st.R[:, :, 1]
        B = np.empty((len(G), 3, 3, 3))
        B[:, 0] = G[:, :, 0, None] * r1[:, None, :]
        B[:, 1] = G[:, :, 1, None] * r2[:, None, :]
        B[:, 2] = (G[:, :, 1, None] * r1[:, None, :] + G[:, :, 0, None] * r2[:, None, :]) / _SQRT2
        return B.reshape(-1, 3, 9), self._strain_values(st.S, fx)

    def _boundary_weights(self, data: _Data, fx: _Fixed) -> np.ndarray:
        """IRLS weights (nb,) of the boundary term: ``beta l_i w(db_i)``."""
        return fx.beta * self.bnd_len * _cauchy_weight(data.db, fx.sb)

    def gradient(self, st: _State, fx: _Fixed) -> np.ndarray:
        """Half the energy gradient, shape (n, 3) (the Gauss-Newton right-hand side)."""
        n = self.scan.n_vertices
        B, r0 = self._strain_rows(st, fx)
        gt = np.einsum("m,mri,mr->mi", fx.mu * self.tri_area, B, r0)
        gb = (self.kb * self.flap_w * (st.theta - fx.theta_target))[:, None] * st.dtheta
        grad = (np.bincount(self.tri_dof.ravel(), gt.ravel(), 3 * n)
                + np.bincount(self.flap_dof.ravel(), gb.ravel(), 3 * n)).reshape(n, 3)
        data = st.data
        ws = self.vertex_area * fx.w
        grad += (ws * data.d)[:, None] * data.normal
        if data.db.size:
            grad[self.bnd] += (self._boundary_weights(data, fx) * data.db)[:, None] * data.m
        return grad

    def factor(self, st: _State, fx: _Fixed, damping: float, work: Optional[np.ndarray] = None) -> Any:
        """Factorise the damped Gauss-Newton matrix at ``st`` (permuted dof order).

        The damping is ``damping * (eps M + l^4 K_h)``: ``M`` the vertex areas,
        ``K_h`` the Gauss-Newton matrix of the unit bending energy and ``l`` the
        scan's edge length. It damps mesh-scale out-of-plane wiggles of the
        step (a flat sheet's linear model thinks they are free; the true
        membrane energy grows with their fourth power), barely touches the
        smooth, large-scale bending that undoes the sag (its cost falls with
        the fourth power of the wavelength) and, being rotation invariant,
        leaves rigid motions and in-plane sliding free.

        ``work``, a float64 array of ``len(pat_inv)`` entries, receives the
        contributions (triangles, vertices, flaps, in that order) if given:
        a registration passes one array to all its calls. A fresh 10-50 MB
        array per call is mapped and page-faulted anew by malloc once the
        preparation's own temporaries are small (9 of 64 ms a call on the
        search mesh of issue 11's flat panel).
        """
        B, _ = self._strain_rows(st)
        m, n, e = len(B), self.scan.n_vertices, len(self.flaps)
        vals = np.empty(len(self.pat_inv)) if work is None else work
        # In place, as np.concatenate of the three blocks would lay them out (the same values).
        np.einsum("m,mri,mrj->mij", fx.mu * self.tri_area, B, B, out=vals[:81 * m].reshape(m, 9, 9))
        data = st.data
        # Surface: w a (n n^T) per vertex; boundary: beta w l (m m^T).
        ws = self.vertex_area * fx.w
        blocks = vals[81 * m:81 * m + 9 * n].reshape(n, 3, 3)
        np.einsum("ij,ik->ijk", data.normal, data.normal, out=blocks)
        blocks *= ws[:, None, None]
        if data.db.size:
            wb = self._boundary_weights(data, fx)
            blocks[self.bnd] += wb[:, None, None] * np.einsum("ij,ik->ijk", data.m, data.m)
        blocks += (damping * self.iso_damping * self.vertex_area)[:, None, None] * np.eye(3)
        # Bending, plus the mesh-scale part of the damping (same shape, see the docstring).
        np.einsum("e,ei,ej->eij", (self.kb + damping * self.spacing ** 4) * self.flap_w, st.dtheta, st.dtheta,
                  out=vals[81 * m + 9 * n:].reshape(e, 12, 12))
        data_arr = np.bincount(self.pat_inv, vals, len(self.pat_indices))
        # The pattern is symmetric, so the CSR arrays read as CSC describe the same matrix.
        H = sp.csc_matrix((data_arr, self.pat_indices, self.pat_indptr), shape=(self.nd, self.nd))
        lu = sla.splu(H, permc_spec="NATURAL", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        if fx.strain_degree is None:
            return lu
        # The released strain field: the membrane block is B^T A (I - g P) B, P the A-orthogonal projection
        # on the fields psi, i.e. H - g U U^T / mu with U = mu B^T A psi (low rank: Woodbury on H's factors).
        psi = self.strain_space(fx.strain_degree)
        Ut = np.einsum("m,mri,mrq->miq", fx.mu * self.tri_area, B, psi)
        U = np.zeros((self.nd, psi.shape[2]))
        np.add.at(U, self.dof_pos[self.tri_dof.ravel()], Ut.reshape(-1, psi.shape[2]))
        return _LowRankDown(lu, U, fx.mu / fx.strain_release)

    def damping_norm(self, st: _State, dx: np.ndarray) -> float:
        """``dx^T (eps M + l^4 K_h) dx`` (see :meth:`factor`)."""
        dth = np.einsum("ei,ei->e", st.dtheta, dx[self.flaps].reshape(-1, 12))
        return float(self.iso_damping * _dot(self.vertex_area, np.einsum("ij,ij->i", dx, dx))
                     + self.spacing ** 4 * _dot(self.flap_w, dth * dth))

    def step(self, lu: Any, grad: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step (n, 3) of the factorised matrix ``lu`` for the half gradient ``grad``."""
        rhs = np.empty(self.nd)
        rhs[self.dof_pos] = -grad.ravel()
        sol = lu.solve(rhs)
        if not np.all(np.isfinite(sol)):
            raise ConvergenceError("sheet registrar: the linear solve produced non-finite values")
        return sol[self.dof_pos].reshape(-1, 3)
