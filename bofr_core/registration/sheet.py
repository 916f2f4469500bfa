"""Thin-sheet registrar
====================

A flexible registration whose regulariser is the mechanics of a thin sheet:
bending is (nearly) free, in-plane stretch is expensive. Membrane, bending,
point-to-plane surface and contour terms with robust weights, minimised by
Levenberg-Marquardt (:mod:`._sheet_model`, :mod:`._sheet_terms`). The energy,
the solver and the measurements behind each choice: docs/registration-sheet.md.

Why ~520 lines: the registrar's public face (parameters, prepare, register,
the coarse-to-fine carry) and its LM loop share one state; the model, the
terms and the rest metric are already in their own modules.
"""
from __future__ import annotations

import time
from typing import Any, Optional

import numpy as np

from ..criteria import DEFAULT_NOISE_MM
from ..errors import ConvergenceError, InputError, NotPreparedError
from ..mesh import Mesh
from ..progress import CancelToken, Progress, ProgressCallback, check, emit
from ..proximity import SurfaceQuery
from ..simplify import barycentric
from ._sheet_model import SheetModel
from ._sheet_terms import _cauchy_weight, _Data, _dot, _Fixed, _gm_weight, _State
from .base import Parameter, RegistrationOutput

__all__ = ["BOUNDARY", "REST_METRICS", "STIFFNESS", "SheetField", "SheetRegistrar"]

#: Membrane rest metrics of :class:`SheetRegistrar` (``rest_metric``).
REST_METRICS = ("scan", "auto", "normal", "cad", "smooth")

# Bounds measured on the virtual cases (docs/registration-sheet.md): below a
# few 1e3 the boundary term pulls contour zones and holes in; above 1e5 the
# membrane reshapes dents.
STIFFNESS = Parameter(
    name="stiffness",
    lower=3.0e3,
    upper=1.0e5,
    initial=1.0e4,
    log=True,
    doc="In-plane membrane stiffness relative to the surface pull, mm^2: "
    "a strain e costs as much as a distance sqrt(stiffness)*e off the CAD",
)
BOUNDARY = Parameter(
    name="boundary",
    lower=1.0e-2,
    upper=1.0e1,
    initial=1.0,
    log=True,
    doc="In-plane pull of the scan's contour and holes onto the CAD's, mm: "
    "width of the surface strip that pulls as hard as the contour",
)


class SheetRegistrar:
    """Thin-sheet flexible registrar: bending free, in-plane stretch expensive.

    Implements :class:`bofr_core.registration.Registrar`. The energy and the
    solver: docs/registration-sheet.md. ``register`` depends only on its
    arguments and what :meth:`prepare` computed: nothing of one registration
    is kept for the next.

    Parameters
    ----------
    name : str
        Registrar name used in result files.
    noise : float
        Scanner noise at 95 %, mm (default 0.025, the paper's MetraScan). Sets
        the floors of the robust scales.
    surface_floor : float or None
        Smallest scale of the surface term's robust weights, mm, on the
        ring-averaged residuals (default ``0.6 * noise``: 1.5 times the 95 %
        level of the noise averaged over a ring of ~7 vertices); averaged
        residuals well above it (dents) are down-weighted.
    boundary_floor : float or None
        Smallest scale of the boundary term's robust weights, mm (default
        ``4 * noise``).
    max_iterations : int
        Gauss-Newton iterations at most.
    step_tol : float
        Converged when the RMS vertex move of an iteration is below this, mm,
        (or the energy decreased by less than ``energy_tol``, relative) and
        the robust scales have settled.
    energy_tol : float
        Relative energy decrease under which an iteration counts as converged.
    damping : float
        Smallest Levenberg-Marquardt damping (adapted by a trust-region rule;
        see :meth:`SheetModel.factor <._sheet_model.SheetModel.factor>` for its shape).
    initial_damping : float
        Damping of the first step of a warm start (a cold start, whose first
        steps are large, starts 30 times higher). 0.1 (1.0 until issue 11: a
        cold start took 2-4 more iterations for the same answer, within 6 um).
    isotropic_damping : float
        Weight of the plain (per unit area) part of the damping relative to its
        mesh-scale bending part.
    bending_length : float or None
        Bending stiffness as a length ``L_b``, mm: the bending energy is
        ``L_b^4`` times the discrete-shell curvature-change energy (see
        docs/registration-sheet.md). Default ``bending_spacings`` times the scan's
        median edge length.
    bending_spacings : float
        Default bending length in scan edge lengths.
    smooth_radius : float or None
        Radius of the local quadratic regression whose deformations the
        bending leaves free, mm (see docs/registration-sheet.md). Default
        ``smooth_spacings`` times the scan's median edge length.
    smooth_spacings : float
        Default smooth radius in scan edge lengths (at least 3).
    surface_factor : float
        The surface scale is this times the 90th percentile of the
        ring-averaged residuals (floored by ``surface_floor``).
    robust : str
        Weight function of the surface term: ``"cauchy"`` (default) or the
        redescending ``"geman-mcclure"``. The boundary term is always Cauchy.
    rest_metric : str
        Membrane rest metric (issue 10 item 4; docs/registration-sheet.md,
        "Elastic free states"). ``"auto"`` (default): the weight
        :func:`._sheet_rest.curved_weight` of the nominal's double curvature
        (or ``rest_weight``) blends ``"scan"`` (developable nominal: the free
        state is an isometric bending, bit for bit) and ``"normal"`` (doubly
        curved). ``"scan"``: the scan's own metric. ``"normal"``: the free
        state is the nominal moved along its normals with its outer contour in
        place; the rest strain is a smooth, robust fit of the scan moved back
        by its smooth sag, so dents keep the scan's metric (:mod:`._sheet_rest`).
        Measured and not used: ``"cad"`` (projection on the closest CAD
        triangles' planes), ``"smooth"`` (polynomial strain fields of
        ``strain_degree`` cost ``1 - strain_release`` of their energy).
    strain_degree : int
        Degree of the released strain fields (``rest_metric="smooth"``).
    strain_release : float
        Fraction in (0, 1] of the released fields' membrane cost taken off.
    rest_degree : int
        Degree of the robust polynomial fit of the rest strain (``"auto"``, ``"normal"``).
    rest_weight : float or None
        Weight in [0, 1] of the nominal metric (``"auto"``, ``"normal"``);
        None: from the nominal's double curvature (``"auto"``), 1 (``"normal"``).
    """

    parameters: tuple[Parameter, ...] = (STIFFNESS, BOUNDARY)

    def __init__(
        self,
        name: str = "sheet",
        *,
        noise: float = DEFAULT_NOISE_MM,
        surface_floor: Optional[float] = None,
        boundary_floor: Optional[float] = None,
        max_iterations: int = 40,
        step_tol: float = 1e-3,
        energy_tol: float = 1e-5,
        damping: float = 1e-2,
        initial_damping: float = 0.1,
        isotropic_damping: float = 1e-2,
        bending_length: Optional[float] = None,
        bending_spacings: float = 1.0,
        smooth_radius: Optional[float] = None,
        smooth_spacings: float = 8.0,
        surface_factor: float = 2.0,
        robust: str = "cauchy",
        rest_metric: str = "auto",
        strain_degree: int = 2,
        strain_release: float = 1.0,
        rest_degree: int = 4,
        rest_weight: Optional[float] = None,
    ) -> None:
        if not (np.isfinite(noise) and noise > 0):
            raise InputError(f"sheet registrar: noise must be a positive number of mm, got {noise!r}")
        self.name = name
        self.noise = float(noise)
        self.surface_floor = float(0.6 * noise if surface_floor is None else surface_floor)
        self.boundary_floor = float(4.0 * noise if boundary_floor is None else boundary_floor)
        self.max_iterations = int(max_iterations)
        self.step_tol = float(step_tol)
        self.energy_tol = float(energy_tol)
        self.damping = float(damping)
        self.initial_damping = float(initial_damping)
        self._iso_damping = float(isotropic_damping)
        self.bending_length = bending_length
        self.bending_spacings = float(bending_spacings)
        self.smooth_radius = smooth_radius
        self.smooth_spacings = float(smooth_spacings)
        self.surface_factor = float(surface_factor)
        if robust not in ("cauchy", "geman-mcclure"):
            raise InputError(f"sheet registrar: robust must be 'cauchy' or 'geman-mcclure', got {robust!r}")
        self.robust = robust
        if rest_metric not in REST_METRICS:
            raise InputError(f"sheet registrar: rest_metric must be one of {', '.join(map(repr, REST_METRICS))}, "
                             f"got {rest_metric!r}")
        self.rest_metric = rest_metric
        self.rest_degree = int(rest_degree)
        if rest_weight is not None and not (isinstance(rest_weight, (int, float)) and 0.0 <= rest_weight <= 1.0):
            raise InputError(f"sheet registrar: rest_weight must be in [0, 1] or None, got {rest_weight!r}")
        self.rest_weight = None if rest_weight is None else float(rest_weight)
        self.strain_degree = int(strain_degree)
        if not (0.0 < strain_release <= 1.0):
            raise InputError(f"sheet registrar: strain_release must be in (0, 1], got {strain_release!r}")
        self.strain_release = float(strain_release)
        self._w = _cauchy_weight if robust == "cauchy" else _gm_weight
        self._model: Optional[SheetModel] = None
        self._rest_query: Optional[_RestQuery] = None

    # ------------------------------------------------------------------ prepare
    def prepare(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery) -> None:
        """Cache everything that does not depend on the parameters (a :class:`SheetModel`).

        Parameters
        ----------
        scan : Mesh
            The rigidly pre-aligned free-state scan: the rest shape.
        cad : Mesh
            The nominal CAD mesh.
        cad_query : SurfaceQuery
            Exact closest-point queries on ``cad``.

        Raises
        ------
        InputError
            Empty or non-finite meshes, or a CAD without a boundary.
        """
        self._model = None
        model = SheetModel(scan, cad, cad_query, bending_length=self.bending_length,
                           bending_spacings=self.bending_spacings, smooth_radius=self.smooth_radius,
                           smooth_spacings=self.smooth_spacings, isotropic_damping=self._iso_damping)
        if self.rest_metric in ("auto", "normal"):
            model.normal_rest(self.rest_degree, self._rest_weight())  # once here, not in every worker
        self.scan, self.cad, self.cad_query = scan, cad, cad_query
        self._rest_query = _RestQuery(scan.vertices, scan.faces)
        self._model = model

    def _rest_weight(self) -> Optional[float]:
        """Weight of the nominal metric: None (from the nominal's double curvature) for ``"auto"``."""
        return 1.0 if self.rest_metric == "normal" and self.rest_weight is None else self.rest_weight

    @property
    def strain_reference(self) -> Optional[np.ndarray]:
        """The rest shape (n, 3) the membrane assumes (strain is measured against it), None: the scan itself."""
        on = self.rest_metric in ("auto", "normal")
        return self._prepared_model().normal_rest(self.rest_degree, self._rest_weight()).vertices if on else None

    @property
    def bending_length_mm(self) -> float:
        """The bending length ``L_b`` in use, mm (after :meth:`prepare`)."""
        return self._prepared_model().bending_length_mm

    @property
    def smooth_radius_mm(self) -> float:
        """The smooth radius of the bending target in use, mm (after :meth:`prepare`)."""
        return self._prepared_model().smooth_radius_mm

    def _prepared_model(self) -> SheetModel:
        if self._model is None:
            raise NotPreparedError("sheet registrar: call prepare(scan, cad, cad_query) first (before register())")
        return self._model

    # ------------------------------------------------------------------ register
    def _check_params(self, params: dict[str, float]) -> tuple[float, float]:
        vals = []
        for p in self.parameters:
            if p.name not in params:
                expected = [q.name for q in self.parameters]
                raise InputError(f"sheet registrar: missing parameter {p.name!r} (expected {expected})")
            try:
                v = float(params[p.name])
            except (TypeError, ValueError):
                raise InputError(
                    f"sheet registrar: parameter {p.name!r} must be a number, got {params[p.name]!r}"
                ) from None
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"sheet registrar: parameter {p.name!r} must be a positive finite number, got {v!r}")
            vals.append(v)
        return vals[0], vals[1]

    def _start(self, initial: Optional[np.ndarray]) -> np.ndarray:
        """The starting vertices (n, 3): a checked copy of ``initial``, or of the scan."""
        n = self.scan.n_vertices
        if initial is None:
            return self.scan.vertices.copy()
        x = np.array(initial, dtype=np.float64)
        if x.shape != (n, 3):
            raise InputError(f"sheet registrar: initial vertices have shape {x.shape}, expected {(n, 3)}")
        if not np.all(np.isfinite(x)):
            raise InputError("sheet registrar: initial vertices are not all finite")
        return x

    def _fixed(self, st: _State, mu: float, beta: float, prev: Optional[_Fixed] = None) -> _Fixed:
        """What the steps from ``st`` keep fixed: the smooth bending target, the robust scales and weights.

        Scales follow the residuals (``surface_factor`` x the 90th percentile
        of the ring-averaged surface residuals, 2 x the median boundary
        residual), floored, and never above ``prev``'s (they do not increase
        within one registration).
        """
        model = self._model
        rbar = model.ring_mean @ st.data.d
        s = max(self.surface_factor * float(np.percentile(np.abs(rbar), 90)), self.surface_floor)
        db = st.data.db
        sb = max(2.0 * float(np.median(np.abs(db))), self.boundary_floor) if db.size else self.boundary_floor
        if prev is not None:
            s, sb = min(s, prev.s), min(sb, prev.sb)
        deg = self.strain_degree if self.rest_metric == "smooth" else None
        e0 = model.cad_strain() if self.rest_metric == "cad" else None
        if self.rest_metric in ("auto", "normal"):
            e0 = model.normal_rest(self.rest_degree, self._rest_weight()).strain  # None on a developable nominal
        return _Fixed(mu, beta, model.smooth_target(st.x), self._w(rbar, s), s, sb, deg, e0, self.strain_release)

    def register(self, params: dict[str, float], *, progress: Optional[ProgressCallback] = None,
                 cancel: Optional[CancelToken] = None, initial: Optional[np.ndarray] = None) -> RegistrationOutput:
        """Deform the prepared scan onto the CAD.

        The result depends only on the arguments and on :meth:`prepare`'s
        inputs, not on earlier registrations.

        Parameters
        ----------
        params : dict
            ``{"stiffness": mu (mm^2), "boundary": beta (mm)}``, both > 0.
        progress : callable, optional
            Receives :class:`~bofr_core.progress.Progress` events, stage ``"sheet"``.
        cancel : CancelToken, optional
            Checked at every iteration.
        initial : ndarray, shape (n, 3), optional
            Starting vertex positions (warm start, e.g. the registration of the
            nearest parameters already evaluated); default the scan itself.

        Returns
        -------
        RegistrationOutput
            ``vertices`` (n, 3), ``iterations``, ``converged``, ``field`` (a
            picklable :class:`SheetField`) and ``info`` (energy terms, residual
            statistics in mm, robust scales, strain, timings).

        Raises
        ------
        InputError
            Bad parameters or ``initial``.
        NotPreparedError
            :meth:`prepare` not called.
        Cancelled
            When ``cancel`` is set.
        ConvergenceError
            Non-finite values (should not happen).
        """
        model = self._prepared_model()
        mu, beta = self._check_params(params)
        x = self._start(initial)
        t_start = time.perf_counter()
        check(cancel)
        st = model.state(x, None, None)
        fx = self._fixed(st, mu, beta)
        st.terms = model.terms(st, fx)
        # A cold start takes large steps along which the linear model of a stiff sheet is
        # poor: start well damped. A warm start is near its answer.
        damping = max(self.initial_damping if initial is not None else 30.0 * self.initial_damping, self.damping)
        converged = False
        it = 0
        n_factor = 0
        last_move = rms_move = float("inf")
        rejected = 0
        work = np.empty(len(model.pat_inv))  # the Gauss-Newton assembly's values, reused by every factor()
        while it < self.max_iterations:
            check(cancel)
            g = model.gradient(st, fx)
            lu = model.factor(st, fx, damping, work)
            n_factor += 1
            dx = model.step(lu, g)
            # Predicted decrease of the Gauss-Newton model: -2 g.dx - dx.H.dx with (H + D) dx = -g.
            pred = -_dot(g.ravel(), dx.ravel()) + damping * model.damping_norm(st, dx)
            trial = model.state(st.x + dx, st, fx)
            gain = st.terms.total - trial.terms.total
            ratio = gain / pred if pred > 0 else -1.0
            if not (gain > 0 and np.isfinite(trial.terms.total)):
                rejected += 1
                damping *= 4.0
                if damping > 1e8 or rejected > 12:
                    converged = True  # no descent even with strong damping: a (numerical) minimum
                    break
                continue
            rejected = 0
            if ratio > 0.75:
                damping = max(damping / 3.0, self.damping)
            elif ratio < 0.25:
                damping *= 2.0
            it += 1
            moves = np.einsum("ij,ij->i", dx, dx)
            last_move = float(np.sqrt(np.max(moves)))
            rms_move = float(np.sqrt(np.mean(moves)))
            rel = gain / max(st.terms.total, 1e-300)
            st = trial
            # Re-linearise what the step keeps fixed: the smooth bending target and the weights.
            new = self._fixed(st, mu, beta, fx)
            settled = new.s > 0.98 * fx.s and new.sb > 0.98 * fx.sb
            fx = new
            st.terms = model.terms(st, fx)
            emit(progress, Progress(
                "sheet", it, self.max_iterations,
                f"iteration {it}: move {1e3 * last_move:.2f} um, p95 distance "
                f"{1e3 * float(np.percentile(np.abs(st.data.d), 95)):.1f} um",
                dict(iteration=it, energy=st.terms.total, move_mm=last_move, rms_move_mm=rms_move,
                     scale_mm=fx.s, boundary_scale_mm=fx.sb, relative_decrease=rel, damping=damping, ratio=ratio),
            ))
            if settled and (rms_move < self.step_tol or rel < self.energy_tol):
                converged = True
                break
        x = st.x
        if not np.all(np.isfinite(x)):
            raise ConvergenceError("sheet registrar: the registration produced non-finite vertices")
        info = self._info(st, fx, it, n_factor, last_move, time.perf_counter() - t_start)
        return RegistrationOutput(vertices=x.copy(), iterations=it, converged=converged,
                                  field=self._make_field(x, st.R), info=info)

    # ------------------------------------------------------------------ output
    def _info(self, st: _State, fx: _Fixed, it: int, n_factor: int, last_move: float,
              seconds: float) -> dict[str, Any]:
        model = self._model
        data: _Data = st.data
        S = st.S
        terms = st.terms
        ad = np.abs(data.d)
        adb = np.abs(data.db)
        # Principal membrane strains of every triangle (eigenvalues of S - I).
        tr = S[:, 0, 0] + S[:, 1, 1]
        disc = np.sqrt(0.25 * (S[:, 0, 0] - S[:, 1, 1]) ** 2 + S[:, 0, 1] ** 2)
        emax = np.maximum(np.abs(0.5 * tr + disc - 1.0), np.abs(0.5 * tr - disc - 1.0))[model.tri_ok]

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else 0.0

        return dict(
            stiffness=fx.mu, boundary=fx.beta,
            energy=dict(total=terms.total, membrane=terms.membrane, bending=terms.bending, surface=terms.surface,
                        boundary=terms.boundary),
            bending_length_mm=model.bending_length_mm, smooth_radius_mm=model.smooth_radius_mm,
            surface_scale_mm=fx.s, boundary_scale_mm=fx.sb,
            surface_distance_mm=dict(median=q(ad, 50), p95=q(ad, 95), max=float(ad.max()),
                                     rms=float(np.sqrt(np.mean(ad**2)))),
            boundary_distance_mm=dict(median=q(adb, 50), p95=q(adb, 95), max=float(adb.max()) if adb.size else 0.0),
            membrane_strain=dict(median=q(emax, 50), p95=q(emax, 95), max=float(emax.max()) if emax.size else 0.0),
            downweighted_surface_fraction=float(np.mean(fx.w < 0.2)),
            downweighted_boundary_fraction=float(np.mean(adb > 2.0 * fx.sb)) if adb.size else 0.0,
            iterations=it, factorisations=n_factor, linear_solves=n_factor, last_move_mm=last_move, seconds=seconds,
            rest_metric=self._rest_info(),
        )

    def _rest_info(self) -> dict[str, Any]:
        """Which membrane rest metric was used (and for ``"auto"``/``"normal"`` how it was obtained)."""
        out: dict[str, Any] = dict(kind=self.rest_metric)
        if self.rest_metric in ("auto", "normal"):
            out.update(self._model.normal_rest(self.rest_degree, self._rest_weight()).summary())
        return out

    def _make_field(self, x: np.ndarray, R: np.ndarray) -> "SheetField":
        """Displacement field of the registration ``x`` (n, 3) with triangle rotations ``R`` (m, 3, 2)."""
        # Rest-to-registered rotation of each triangle: (R e1, R e2, R e1 x R e2) (E1, E2, N)^T.
        Dm = np.empty((len(R), 3, 3))
        Dm[:, :, :2] = R
        Dm[:, :, 2] = np.cross(R[:, :, 0], R[:, :, 1])
        Q = np.einsum("mij,mkj->mik", Dm, self._model.rest_frame)
        return SheetField(self._rest_query, x.copy(), Q)


class _RestQuery:
    """Exact closest points on the rest scan, built on first use, never pickled (rebuilt instead)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices = vertices
        self.faces = faces
        self._query: Optional[SurfaceQuery] = None

    @property
    def query(self) -> SurfaceQuery:
        if self._query is None:
            self._query = SurfaceQuery(Mesh(self.vertices, self.faces))
        return self._query

    def __getstate__(self) -> dict[str, Any]:
        return {"vertices": self.vertices, "faces": self.faces, "_query": None}


class SheetField:
    """Displacement field of a thin-sheet registration, evaluable near the rest scan; picklable.

    Carries the registration to arbitrary points near the scan (e.g. the
    full-resolution scan when the search ran on a simplified one): each point
    ``q`` is projected on the rest scan (exact closest point ``c`` in triangle
    ``t``, barycentric ``lambda``) and moved with that triangle:
    ``q -> sum(lambda_k x_k) + Q_t (q - c)``, ``Q_t`` the triangle's
    rest-to-registered rotation. Points on the scan get exactly the
    barycentric interpolation of the vertex displacements; points slightly off
    it (noise) keep their offset along the rotated normal.

    Parameters
    ----------
    rest : _RestQuery
        The rest scan (vertices (n, 3), faces (m, 3)) and its closest-point query.
    registered : ndarray, shape (n, 3)
        Registered vertices, mm.
    rotations : ndarray, shape (m, 3, 3)
        Rest-to-registered rotation of every triangle.
    """

    def __init__(self, rest: _RestQuery, registered: np.ndarray, rotations: np.ndarray) -> None:
        self.rest = rest
        self.registered = registered
        self.rotations = rotations

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Displacement (k, 3) mm of points (k, 3) mm near the rest scan."""
        p, f, xr, Q = self.rest.vertices, self.rest.faces, self.registered, self.rotations
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cq = self.rest.query.closest(q)
        tri = f[cq.faces]
        a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
        lu, lv, lw = barycentric(cq.points, a, b, c).T
        y = lu[:, None] * xr[tri[:, 0]] + lv[:, None] * xr[tri[:, 1]] + lw[:, None] * xr[tri[:, 2]]
        off = np.einsum("kij,kj->ki", Q[cq.faces], q - cq.points)
        return y + off - q
