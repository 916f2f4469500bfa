"""Tests of bofr_core.search: black box, NOMAD DMultiMads run, Pareto front, selection."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis.extra.numpy import arrays as st_arrays
from hypothesis.strategies import integers as st_integers, just as st_just, tuples as st_tuples

from bofr_core import criteria
from bofr_core.errors import ConvergenceError, InputError
from bofr_core.mesh import Mesh
from bofr_core.progress import CancelToken, check
from bofr_core.proximity import SurfaceQuery
from bofr_core.registration.base import Parameter, RegistrationOutput
from bofr_core.registration.methods import get_method
from bofr_core.search import (
    AL7050_T7451_YIELD_MPA,
    AL7050_T7451_YOUNGS_MPA,
    Evaluation,
    SearchSettings,
    nomad_parameters,
    pareto_front,
    run_search,
    select_member,
)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


# --------------------------------------------------------------------------- a small real problem
def grid(nx: int, ny: int, size: float = 100.0) -> Mesh:
    """Triangulated square plate in the z=0 plane, shape nx*ny vertices."""
    x, y = np.meshgrid(np.linspace(0, size, nx), np.linspace(0, size, ny), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    f = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            f += [(a, b, c), (a, c, d)]
    return Mesh(v, np.array(f), "plate")


def make_problem() -> tuple[Mesh, Mesh]:
    """A sagging scan (196 vertices) with a bump defect and fixed noise, and a flat CAD."""
    scan = grid(14, 14)
    v = scan.vertices.copy()
    x, y = v[:, 0], v[:, 1]
    rng = np.random.default_rng(0)
    v[:, 2] = (-3.0 * ((x - 50) / 50) ** 2 + 0.6 * np.exp(-((x - 30) ** 2 + (y - 60) ** 2) / (2 * 8.0**2))
               + 0.02 * rng.standard_normal(len(v)))
    return Mesh(v, scan.faces, "scan"), grid(10, 10)


class PullRegistrar:
    """Cheap real registrar: pull toward the closest CAD points, then smooth.

    ``a`` sets the pull ``(1 - exp(-a))`` of the closest-point displacement;
    ``b`` smooths the displacement field by ``ITER`` Jacobi sweeps of
    ``(I + b L) d = d_pull`` (L: graph Laplacian), starting from ``initial``
    when given: large ``a`` reaches the CAD (low Hausdorff, high strain), large
    ``b`` keeps the shape (low strain, higher Hausdorff).
    """

    name = "pull"
    parameters = (
        Parameter("a", 0.01, 10.0, 1.0, True, "pull strength"),
        Parameter("b", 0.01, 100.0, 1.0, True, "smoothing"),
    )
    ITER = 6
    delay = 0.0

    def prepare(self, scan: Mesh, cad: Mesh, cad_query: SurfaceQuery) -> None:
        self.scan = scan
        self.pull = cad_query.closest(scan.vertices).points - scan.vertices
        a = scan.adjacency
        self.deg = np.asarray(a.sum(axis=1)).ravel()
        self.adj = a

    def _solve(self, params, initial, cancel):
        a, b = float(params["a"]), float(params["b"])
        rhs = (1.0 - math.exp(-a)) * self.pull
        d = rhs.copy() if initial is None else np.asarray(initial) - self.scan.vertices
        for _ in range(self.ITER):
            check(cancel)
            if self.delay:
                time.sleep(self.delay)
            d = (rhs + b * (self.adj @ d)) / (1.0 + b * self.deg)[:, None]
        return d

    def register(self, params, *, progress=None, cancel=None, initial=None):
        d = self._solve(params, initial, cancel)
        return RegistrationOutput(self.scan.vertices + d, self.ITER, True, field=None)


class ColdPull(PullRegistrar):
    """Same without warm start support (no ``initial`` keyword)."""

    def register(self, params, *, progress=None, cancel=None):
        d = self._solve(params, None, cancel)
        return RegistrationOutput(self.scan.vertices + d, self.ITER, True)


class FailingPull(PullRegistrar):
    """Raises for a > 3, returns NaN vertices for b > 10."""

    def register(self, params, *, progress=None, cancel=None, initial=None):
        if params["a"] > 3.0:
            raise ConvergenceError("diverged on purpose")
        out = super().register(params, progress=progress, cancel=cancel, initial=initial)
        if params["b"] > 10.0:
            out.vertices[:] = np.nan
        return out


class PidField:
    """A picklable displacement field that remembers which process made it."""

    def __init__(self, pid: int) -> None:
        self.pid = pid

    def __call__(self, points):
        return np.zeros_like(np.asarray(points, dtype=float))


class FieldPull(PullRegistrar):
    """Returns a picklable field (``lam=False``) or an unpicklable lambda."""

    lam = False

    def register(self, params, *, progress=None, cancel=None, initial=None):
        out = super().register(params, progress=progress, cancel=cancel, initial=initial)
        out.field = (lambda p: np.zeros_like(p)) if self.lam else PidField(os.getpid())
        return out


class ThreadsField(PidField):
    """A picklable field that remembers the ``threads`` hint its registration got."""

    def __init__(self, threads: int) -> None:
        super().__init__(os.getpid())
        self.threads = threads


class ThreadsPull(PullRegistrar):
    """Accepts the search's ``threads`` hint and keeps it in its field."""

    def register(self, params, *, progress=None, cancel=None, initial=None, threads=1):
        out = super().register(params, progress=progress, cancel=cancel, initial=initial)
        out.field = ThreadsField(threads)
        return out


class CrashPull(PullRegistrar):
    """Kills its (worker) process for a > 3, as a segfaulting native solver would."""

    def prepare(self, scan, cad, cad_query):
        super().prepare(scan, cad, cad_query)
        self.parent = os.getpid()

    def register(self, params, *, progress=None, cancel=None, initial=None):
        if params["a"] > 3.0 and os.getpid() != self.parent:
            os._exit(3)
        return super().register(params, progress=progress, cancel=cancel, initial=initial)


@pytest.fixture(scope="module")
def problem():
    scan, cad = make_problem()
    cq = SurfaceQuery(cad)
    return scan, cad, cq


def prepared(cls, problem):
    scan, cad, cq = problem
    r = cls()
    r.prepare(scan, cad, cq)
    return r


def records(res):
    """Comparable view of a result (wall times dropped)."""
    ev = [{k: v for k, v in e.to_dict().items() if not k.endswith("seconds")} for e in res.evaluations]
    verts = [None if e.vertices is None else e.vertices.tobytes() for e in res.evaluations]
    return ev, verts, res.pareto, res.selected, res.selection_reason, res.nomad_pareto


# --------------------------------------------------------------------------- black box & NOMAD
def test_black_box_records_everything(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    events = []
    res = run_search(reg, scan, cad, SearchSettings(budget=12, workers=1), cad_query=cq, progress=events.append)
    evs = res.evaluations
    assert 1 < len(evs) <= 12
    assert [e.index for e in evs] == list(range(len(evs)))
    # NOMAD starts at Parameter.initial; everything is inside the bounds
    assert evs[0].params == {"a": 1.0, "b": 1.0}
    for e in evs:
        assert e.ok and e.feasible and e.error is None
        assert 0.01 <= e.params["a"] <= 10 and 0.01 <= e.params["b"] <= 100
        assert e.vertices.shape == scan.vertices.shape
        c = criteria.evaluate(scan, e.vertices, cad, noise=0.025, cad_query=cq)
        assert (e.hausdorff, e.strain, e.stretch, e.qos) == (c.hausdorff, c.strain, c.stretch, c.qos)
        assert e.max_vertex_strain == float(c.vertex_strain.max())
        assert e.iterations == PullRegistrar.ITER
        d = e.to_dict()
        for k in ("a", "b", "hausdorff", "strain", "stretch", "qos", "iterations", "seconds",
                  "ok", "error", "feasible", "max_vertex_strain"):
            assert k in d
        assert d["a"] == e.params["a"]
    # warm start: every evaluation after the first block starts from an earlier one
    assert evs[0].warm_start_from is None
    assert all(e.warm_start_from is not None and e.warm_start_from < e.index for e in evs[1:])
    # one progress event per evaluation, in order, with the live front
    assert [ev.done for ev in events] == list(range(1, len(evs) + 1))
    assert all(ev.stage == "search" and ev.total == 12 for ev in events)
    assert [ev.data["evaluation"] for ev in events] == [e.to_dict() for e in evs]
    assert events[-1].data["pareto"] == res.pareto
    assert events[-1].data["best"] == res.selected
    vals = np.array([[e.hausdorff, e.strain] for e in evs])
    assert res.pareto == pareto_front(vals, np.ones(len(evs), bool))
    json.dumps(res.to_dict())  # JSON-ready
    assert res.objectives == ("hausdorff", "strain")
    assert res.parameters[0]["name"] == "a" and res.parameters[1]["name"] == "b"


def test_nomad_run_gives_a_front_and_matches_nomads_own(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    res = run_search(reg, scan, cad, SearchSettings(budget=20, workers=1), cad_query=cq)
    assert len(res.evaluations) == 20  # the budget, exactly
    assert len(res.pareto) >= 2
    assert res.nomad_pareto == res.pareto
    assert res.selected in res.pareto
    assert res.selection_reason.startswith("nearest the origin of the normalised (Hausdorff, strain, QoS) space")
    # a genuine trade-off: along the front Hausdorff falls as strain rises
    f = sorted(res.pareto, key=lambda i: res.evaluations[i].hausdorff)
    s = [res.evaluations[i].strain for i in f]
    assert s == sorted(s, reverse=True) and s[0] > s[-1]
    # and the selection is the heuristic applied to the records
    assert select_member(res.evaluations, res.pareto, "bofr2")[0] == res.selected
    assert "DMULTIMADS_OPTIMIZATION yes" in res.nomad_parameters


def test_bofr1_uses_stretch_and_smallest_stretch(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    res = run_search(reg, scan, cad, SearchSettings(method="bofr1", budget=14, workers=1), cad_query=cq)
    assert res.objectives == ("hausdorff", "stretch")
    vals = np.array([[e.hausdorff, e.stretch] for e in res.evaluations])
    assert res.pareto == pareto_front(vals, np.ones(len(vals), bool))
    st = [res.evaluations[i].stretch for i in res.pareto]
    assert res.evaluations[res.selected].stretch == min(st)
    assert "smallest stretch" in res.selection_reason


# --------------------------------------------------------------------------- front & selection by hand
def test_pareto_front_by_hand():
    v = np.array([[1, 5], [2, 3], [3, 3], [4, 1], [2, 3], [0.5, 9], [5, 5]], float)
    ok = np.ones(7, bool)
    # (3,3) dominated by (2,3); (5,5) dominated; duplicates (2,3) both kept
    assert pareto_front(v, ok) == [0, 1, 3, 4, 5]
    ok[1] = False
    assert pareto_front(v, ok) == [0, 3, 4, 5]
    v2 = v.copy()
    v2[5, 0] = np.nan  # non-finite rows never on the front
    assert pareto_front(v2, np.ones(7, bool)) == [0, 1, 3, 4]
    assert pareto_front(np.zeros((0, 2)), np.zeros(0, bool)) == []
    assert pareto_front(np.array([[1.0, 1.0]]), np.array([True])) == [0]
    assert pareto_front(np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([True, True])) == [0, 1]
    assert pareto_front(np.array([[1.0, 1.0], [1.0, 2.0]]), np.array([True, True])) == [0]


@settings(max_examples=60, deadline=None)
@given(st_arrays(np.float64, st_tuples(st_integers(0, 12), st_just(2)), elements=st_integers(0, 4).map(float)),
       st_integers(0, 2**12 - 1))
def test_pareto_front_matches_the_definition(values, mask):
    ok = np.array([(mask >> i) & 1 == 1 for i in range(len(values))], bool)
    brute = [i for i in range(len(values)) if ok[i] and not any(
        ok[j] and np.all(values[j] <= values[i]) and np.any(values[j] < values[i]) for j in range(len(values)))]
    assert pareto_front(values, ok) == brute


def ev(i, h, s, q, st=None, ok=True, feasible=True, fit=None):
    return Evaluation(i, {"a": 1.0, "b": 2.0}, h, s, st if st is not None else s, q, s, 1, 0.0, ok,
                      None if ok else "boom", feasible and ok, fit=h if fit is None else fit)


def test_select_member_qos_rule():
    evs = [ev(0, 0.1, 0.9, 50), ev(1, 0.5, 0.5, 10), ev(2, 0.9, 0.1, 40), ev(3, 9, 9, 99)]
    i, why = select_member(evs, [0, 1, 2], "bofr2")
    # normalised: 0 -> (0, 1, 1), 1 -> (.5, .5, 0), 2 -> (1, 0, .75)
    assert i == 1
    assert why == ("nearest the origin of the normalised (Hausdorff, strain, QoS) space among "
                   f"3 front members: distance {math.sqrt(0.5):.3g}")
    assert select_member(evs, [0, 1, 2], "sheet")[0] == 1
    # QoS matters: without the QoS advantage member 1 would tie with 0 and 2
    evs[1] = ev(1, 0.5, 0.5, 50)
    evs[0] = ev(0, 0.1, 0.9, 10)
    assert select_member(evs, [0, 1, 2], "bofr2")[0] == 0


def test_sheet_objectives_and_resolved_selection():
    assert get_method("sheet").objectives == ("fit", "strain")
    assert get_method("bofr2").objectives == ("hausdorff", "strain")  # the paper's stay
    # A front whose fits differ by nanometres (the thin sheet's): the fit axis is floored at 1 um,
    # so strain and QoS choose; Eq. 7 as the paper writes it (bofr2) stretches the nanometres to [0, 1].
    evs = [ev(0, 1.5, 4e-5, 6.0, fit=0.011550), ev(1, 1.5, 2e-6, 6.0, fit=0.011562), ev(2, 1.5, 1e-5, 6.0,
                                                                                     fit=0.011556)]
    i, why = select_member(evs, [0, 1, 2], "sheet")
    assert i == 1 and "robust fit, strain, QoS" in why
    assert select_member(evs, [0, 1, 2], "bofr2", objectives=("fit", "strain"))[0] == 2
    # A real fit trade-off (tens of um) is still traded against strain.
    evs = [ev(0, 1.5, 4e-5, 6.0, fit=0.010), ev(1, 1.5, 2e-6, 6.0, fit=0.060), ev(2, 1.5, 1e-5, 6.0, fit=0.020)]
    assert select_member(evs, [0, 1, 2], "sheet")[0] == 2
    d = ev(0, 1.5, 4e-5, 6.0, fit=0.0115).to_dict()
    assert d["fit"] == 0.0115 and Evaluation.from_dict(d, ["a", "b"]).fit == 0.0115
    assert math.isnan(Evaluation.from_dict({k: v for k, v in d.items() if k != "fit"}, ["a", "b"]).fit)


def test_select_member_ties_zero_range_single():
    # exact tie in distance -> lowest index
    evs = [ev(0, 0.0, 1.0, 5), ev(1, 1.0, 0.0, 5)]
    assert select_member(evs, [1, 0], "bofr2")[0] == 0
    # zero range on every axis: all normalise to 0, lowest index
    evs = [ev(0, 1, 1, 3), ev(1, 1, 1, 3), ev(2, 1, 1, 3)]
    i, why = select_member(evs, [2, 1], "bofr2")
    assert i == 1 and "distance 0" in why
    # single member
    i, why = select_member([ev(0, 2, 2, 2), ev(1, 1, 1, 1)], [1], "bofr2")
    assert i == 1 and "only" in why


def _flat_front(rng, n=12):
    """A thin sheet's flat front: fits within 0.04 um, strains within 0.4 microstrain, QoS within
    0.1 % (case R1's, 20 evaluations: 0.04 um, 0.7 microstrain, 0.1 %); index 0 the start point."""
    fit = 0.016958 + 4e-5 * rng.random(n)
    strain = 1.913e-5 + 4e-7 * rng.random(n)
    qos = 20.70 + 0.1 * rng.random(n)
    return [ev(i, 23.31, strain[i], qos[i], fit=fit[i]) for i in range(n)]


def _front_of(evs):
    return pareto_front(np.array([[e.fit, e.strain] for e in evs]), np.array([e.feasible for e in evs]))


def _perturbed(evs, rng, fit_mm=2e-5, strain=2e-7, qos=0.05):
    """The same members with the objectives moved by noise (another tessellation of the CAD or scan)."""
    return [ev(e.index, e.hausdorff, e.strain + strain * rng.standard_normal(), e.qos + qos * rng.standard_normal(),
               fit=e.fit + fit_mm * rng.standard_normal()) for e in evs]


def test_sheet_near_ties_select_the_same_member_under_a_tiny_perturbation():
    assert get_method("sheet").selection == "earliest-tied"
    assert get_method("bofr2").selection == "nearest-origin" and get_method("bofr1").selection == "smallest-second"
    rng = np.random.default_rng(1)
    base = _flat_front(rng)
    i0, why = select_member(base, _front_of(base), "sheet")
    assert i0 == 0 and "evaluation 0 (the start point)" in why and "tied with the best" in why
    new, old = set(), set()
    for _ in range(40):
        evs = _perturbed(base, rng)
        front = _front_of(evs)
        new.add(select_member(evs, front, "sheet")[0])
        old.add(select_member(evs, front, "bofr2", objectives=("fit", "strain"))[0])
    assert new == {0}
    assert len(old) > 3  # Eq. 7 on the same fronts: the noise chooses
    # The start point dominated by less than the resolutions (off the front) is still a tie, and chosen.
    evs = [ev(0, 23.31, 1.95e-5, 20.8, fit=0.0169576), ev(1, 23.31, 1.94e-5, 20.8, fit=0.0169570),
           ev(2, 23.31, 1.92e-5, 20.7, fit=0.0169600)]
    assert _front_of(evs) == [1, 2]
    i, why = select_member(evs, [1, 2], "sheet")
    assert i == 0 and "dominated" not in why and "start point" in why


def test_sheet_clear_winner_is_still_chosen():
    rng = np.random.default_rng(2)
    base = _flat_front(rng)
    # A member with 5 microstrain less at the same fit: resolved, so it wins wherever it is ...
    base[7] = ev(7, 23.31, 1.4e-5, 20.75, fit=0.016970)
    assert select_member(base, _front_of(base), "sheet")[0] == 7
    # ... and keeps winning under the same noise.
    assert {select_member(e, _front_of(e), "sheet")[0] for e in (_perturbed(base, rng) for _ in range(20))} == {7}
    # 3 um better fit at the same strain wins too.
    base[7] = ev(7, 23.31, 1.92e-5, 20.75, fit=0.013970)
    i, why = select_member(base, _front_of(base), "sheet")
    assert i == 7 and "evaluation 7 (a front member)" in why
    # Failed and infeasible evaluations are never chosen, however early.
    evs = [ev(0, 1, 1e-5, 5.0, fit=0.01, ok=False), ev(1, 1, 1e-5, 5.0, fit=0.01, feasible=False),
           ev(2, 1, 1e-5, 5.0, fit=0.01), ev(3, 1, 1e-5, 5.0, fit=0.01)]
    assert select_member(evs, [2, 3], "sheet")[0] == 2
    # A real trade-off (no evaluation tied on every axis): Eq. 7 with resolved ranges chooses.
    evs = [ev(0, 1, 4e-5, 6.0, fit=0.010), ev(1, 1, 2e-6, 6.0, fit=0.060), ev(2, 1, 1e-5, 6.0, fit=0.020)]
    i, why = select_member(evs, [0, 1, 2], "sheet")
    assert i == 2 and why.startswith("nearest the origin")


def test_sheet_rule_deterministic_and_serial_equals_parallel(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    r1 = run_search(reg, scan, cad, SearchSettings(method="sheet", budget=10, workers=1), cad_query=cq)
    r1b = run_search(reg, scan, cad, SearchSettings(method="sheet", budget=10, workers=1), cad_query=cq)
    r2 = run_search(reg, scan, cad, SearchSettings(method="sheet", budget=10, workers=2), cad_query=cq)
    assert records(r1) == records(r1b) == records(r2)
    assert r1.objectives == ("fit", "strain") and r1.selected == r1.recommended is not None
    # the search's choice is the rule's on its own evaluations (a reopened session recomputes it)
    assert select_member(r1.evaluations, r1.pareto, "sheet")[0] == r1.selected


def test_select_member_bofr1_and_by_index():
    evs = [ev(0, 0.1, 0.9, 50, st=3.0), ev(1, 0.5, 0.5, 10, st=1.0), ev(2, 0.9, 0.1, 40, st=1.0),
           ev(3, 9, 9, 99, st=9.0), ev(4, 1, 1, 1, ok=False)]
    i, why = select_member(evs, [0, 1, 2], "bofr1")
    assert i == 1 and "smallest stretch among 3 front members" in why  # tie 1/2 -> lowest index
    i, why = select_member(evs, [0, 1, 2], "bofr2", index=3)
    assert i == 3 and "chosen by the user" in why and "not on the Pareto front" in why
    with pytest.raises(InputError, match=r"valid indices: 0-3"):
        select_member(evs, [0, 1, 2], "bofr2", index=4)  # failed evaluation
    with pytest.raises(InputError, match=r"valid indices: 0-3"):
        select_member(evs, [0, 1, 2], "bofr2", index=17)
    with pytest.raises(InputError):
        select_member(evs, [], "bofr2")
    with pytest.raises(InputError, match="unknown"):
        select_member(evs, [0], "bofr3")


# --------------------------------------------------------------------------- robustness
def test_failing_evaluations_are_recorded(problem):
    scan, cad, cq = problem
    reg = prepared(FailingPull, problem)
    res = run_search(reg, scan, cad, SearchSettings(budget=30, workers=1, bounds={"a": (0.1, 10.0)}),
                     cad_query=cq)
    assert len(res.evaluations) == 30  # the run went on to the end of the budget
    failed = [e for e in res.evaluations if not e.ok]
    raised = [e for e in failed if "diverged on purpose" in (e.error or "")]
    nan = [e for e in failed if "non-finite" in (e.error or "")]
    assert raised and nan and len(raised) + len(nan) == len(failed)
    assert all(e.params["a"] > 3 for e in raised) and all(e.params["b"] > 10 for e in nan)
    for e in failed:
        assert not e.feasible and e.vertices is None and math.isnan(e.hausdorff)
        d = e.to_dict()
        assert d["hausdorff"] is None and d["ok"] is False
        json.dumps(d)
    assert all(res.evaluations[i].ok for i in res.pareto) and res.pareto
    assert res.nomad_pareto == res.pareto
    assert res.parameters[0]["lower"] == 0.1


def test_failing_evaluations_parallel_same(problem):
    scan, cad, cq = problem
    reg = prepared(FailingPull, problem)
    s1 = SearchSettings(budget=16, workers=1, block_size=2)
    s2 = SearchSettings(budget=16, workers=2, block_size=2)
    assert records(run_search(reg, scan, cad, s1, cad_query=cq)) == records(run_search(reg, scan, cad, s2, cad_query=cq))


@pytest.mark.parametrize("workers", [1, 2])
def test_cancel_mid_run_returns_partial(problem, workers):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    token = CancelToken()
    seen = []

    def progress(p):
        seen.append(p.done)
        if p.done == 5:
            token.cancel()

    res = run_search(reg, scan, cad, SearchSettings(budget=40, workers=workers), cad_query=cq,
                     progress=progress, cancel=token)
    assert res.cancelled
    assert 5 <= len(res.evaluations) <= 6  # at most the rest of the block in flight
    assert seen == list(range(1, len(res.evaluations) + 1))
    vals = np.array([[e.hausdorff, e.strain] for e in res.evaluations])
    assert res.pareto == pareto_front(vals, np.ones(len(vals), bool))
    assert res.selected in res.pareto
    assert "cancelled" in res.selection_reason


@pytest.mark.parametrize("workers", [1, 2])
def test_cancel_stops_within_an_iteration(problem, workers):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    reg.delay = 0.05  # 6 iterations: 0.3 s per registration
    token = CancelToken()
    timer = threading.Timer(0.5, token.cancel)
    timer.start()
    t0 = time.perf_counter()
    res = run_search(reg, scan, cad, SearchSettings(budget=50, workers=workers), cad_query=cq, cancel=token)
    stop = time.perf_counter() - t0
    timer.join()
    assert res.cancelled
    assert 1 <= len(res.evaluations) < 50
    # the cancel came at 0.5 s: the search returns within about one iteration (0.05 s) plus polling
    assert stop < 0.5 + 0.4, stop


def test_deterministic_and_serial_equals_parallel(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    s1 = SearchSettings(budget=16, workers=1, block_size=4)
    s2 = SearchSettings(budget=16, workers=2, block_size=4)
    r1 = run_search(reg, scan, cad, s1, cad_query=cq)
    r1b = run_search(reg, scan, cad, s1, cad_query=cq)
    r2 = run_search(reg, scan, cad, s2, cad_query=cq)
    assert records(r1) == records(r1b)
    assert records(r1) == records(r2)
    assert any(e.warm_start_from is not None for e in r2.evaluations)
    assert len(r1.pareto) >= 2


def test_threads_hint_fills_idle_cores(problem):
    """Jobs past a block's last full round of workers get every worker's threads."""
    from bofr_core.search._pool import _threads_per_job

    assert _threads_per_job(1, 2) == [2]
    assert _threads_per_job(2, 2) == [1, 1]
    assert _threads_per_job(3, 2) == [1, 1, 2]
    assert _threads_per_job(4, 2) == [1, 1, 1, 1]
    assert _threads_per_job(3, 1) == [1, 1, 1]
    scan, cad, cq = problem
    reg = prepared(ThreadsPull, problem)
    r2 = run_search(reg, scan, cad, SearchSettings(budget=16, workers=2, block_size=4), cad_query=cq)
    hints = {e.field.threads for e in r2.evaluations}
    assert hints == {1, 2}
    r1 = run_search(reg, scan, cad, SearchSettings(budget=16, workers=1, block_size=4), cad_query=cq)
    assert {e.field.threads for e in r1.evaluations} == {1}
    assert records(r1) == records(r2)
    # a registrar without the keyword never receives it (PullRegistrar would raise TypeError)
    plain = run_search(prepared(PullRegistrar, problem), scan, cad, SearchSettings(budget=8, workers=2),
                       cad_query=cq)
    assert all(e.ok for e in plain.evaluations)


def test_without_warm_start(problem):
    scan, cad, cq = problem
    cold = prepared(ColdPull, problem)
    r = run_search(cold, scan, cad, SearchSettings(budget=10, workers=1), cad_query=cq)
    assert all(e.warm_start_from is None for e in r.evaluations)
    warm = prepared(PullRegistrar, problem)
    r_off = run_search(warm, scan, cad, SearchSettings(budget=10, workers=1, warm_start=False), cad_query=cq)
    assert all(e.warm_start_from is None for e in r_off.evaluations)
    # a warm-start-capable registrar with warm start off equals the cold one
    assert records(r) == records(r_off)


def test_elastic_limit_makes_high_strain_infeasible(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    free = run_search(reg, scan, cad, SearchSettings(budget=16, workers=1), cad_query=cq)
    mvs = np.array([e.max_vertex_strain for e in free.evaluations])
    limit = float(np.median(mvs))
    e_mod = 70_000.0
    s = SearchSettings(budget=16, workers=1, elastic_limit=True, yield_strength_mpa=limit * e_mod,
                       youngs_modulus_mpa=e_mod)
    res = run_search(reg, scan, cad, s, cad_query=cq)
    assert "BB_OUTPUT_TYPE OBJ OBJ PB" in res.nomad_parameters
    lim = s.strain_limit
    assert any(not e.feasible for e in res.evaluations) and any(e.feasible for e in res.evaluations)
    for e in res.evaluations:
        assert e.ok
        assert e.feasible == (e.max_vertex_strain <= lim)
    assert res.pareto and all(res.evaluations[i].feasible for i in res.pareto)
    vals = np.array([[e.hausdorff, e.strain] for e in res.evaluations])
    assert res.pareto == pareto_front(vals, np.array([e.feasible for e in res.evaluations]))
    assert res.nomad_pareto == res.pareto
    assert res.evaluations[res.selected].feasible
    # a limit nothing satisfies: nothing selected, and the reason says why
    s0 = SearchSettings(budget=4, workers=1, elastic_limit=True, yield_strength_mpa=1e-9)
    r0 = run_search(reg, scan, cad, s0, cad_query=cq)
    assert r0.pareto == [] and r0.selected is None and "elastic strain limit" in r0.selection_reason


def test_elastic_limit_defaults():
    s = SearchSettings()
    assert (s.yield_strength_mpa, s.youngs_modulus_mpa) == (AL7050_T7451_YIELD_MPA, AL7050_T7451_YOUNGS_MPA)
    assert s.strain_limit == pytest.approx(469.0 / 71_700.0)


def test_select_setting(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    r = run_search(reg, scan, cad, SearchSettings(budget=8, workers=1, select=3), cad_query=cq)
    assert r.selected == 3 and "chosen by the user" in r.selection_reason
    # an index whose evaluation failed: the heuristic is used and the reason says so
    bad = prepared(FailingPull, problem)
    s = SearchSettings(budget=30, workers=1, bounds={"a": (0.1, 10.0)})
    failed = next(e.index for e in run_search(bad, scan, cad, s, cad_query=cq).evaluations if not e.ok)
    s.select = failed
    r = run_search(bad, scan, cad, s, cad_query=cq)
    assert r.selected == r.recommended is not None and r.selected != failed
    assert "is not a successful evaluation" in r.selection_reason and "fell back" in r.selection_reason
    with pytest.raises(InputError):
        run_search(reg, scan, cad, SearchSettings(budget=8, select=8), cad_query=cq)


@pytest.mark.parametrize(
    "bad",
    [
        dict(method="bofr3"), dict(budget=0), dict(budget=2.5), dict(budget=True), dict(seed=-1),
        dict(seed=2**32), dict(noise=0.0), dict(noise=float("nan")), dict(workers=0), dict(block_size=0),
        dict(block_size=1000), dict(elastic_limit="yes"), dict(yield_strength_mpa=-1.0),
        dict(youngs_modulus_mpa=0.0), dict(select=-1), dict(objectives=("hausdorff", "hausdorff")),
        dict(objectives=("hausdorff", "volume")), dict(bounds={"zz": (1.0, 2.0)}),
        dict(bounds={"a": (1.0, 0.5)}), dict(bounds={"a": (0.0, 1.0)}), dict(bounds={"a": 3}),
    ],
)
def test_invalid_settings_raise_input_error(problem, bad):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    with pytest.raises(InputError):
        run_search(reg, scan, cad, SearchSettings(**bad), cad_query=cq)


def test_nomad_parameter_list():
    lines = nomad_parameters(SearchSettings(), 2)
    assert lines == [
        "DIMENSION 2", "BB_OUTPUT_TYPE OBJ OBJ", "DMULTIMADS_OPTIMIZATION yes", "DIRECTION_TYPE ORTHO 2N",
        "MAX_BB_EVAL 50", "BB_MAX_BLOCK_SIZE 2", "SEED 0", "DISPLAY_DEGREE 0",
    ]
    lines = nomad_parameters(SearchSettings(elastic_limit=True, model_search=False, budget=7, seed=3,
                                            block_size=4), 2)
    assert "BB_OUTPUT_TYPE OBJ OBJ PB" in lines and "QUAD_MODEL_SEARCH no" in lines and "NM_SEARCH no" in lines
    assert "MAX_BB_EVAL 7" in lines and "SEED 3" in lines and "BB_MAX_BLOCK_SIZE 4" in lines
    with pytest.raises(InputError):
        nomad_parameters(SearchSettings(), 0)


# Every exposed option, run for real in a child interpreter: a NOMAD segfault on
# a bad parameter would kill pytest itself.
OPTIONS = [
    dict(),
    dict(method="bofr1"),
    dict(method="sheet"),
    dict(block_size=1),
    dict(block_size=4, workers=2),
    dict(block_size=3, workers=4),
    dict(elastic_limit=True),
    dict(elastic_limit=True, block_size=1),
    dict(model_search=False, block_size=4),
    dict(seed=12345),
    dict(budget=1),
    dict(objectives=("hausdorff", "qos")),
    dict(bounds={"a": (0.5, 2.0), "b": (1.0, 10.0)}),
    dict(warm_start=False),
    dict(noise=0.1),
    dict(select=2),
]

CHILD = r"""
import sys, json, importlib.util
sys.path.insert(0, {root!r})
spec = importlib.util.spec_from_file_location("tsearch", {path!r})
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
from bofr_core.search import run_search, SearchSettings
from bofr_core.proximity import SurfaceQuery
scan, cad = m.make_problem(); cq = SurfaceQuery(cad)
reg = m.PullRegistrar(); reg.prepare(scan, cad, cq)
for opts in json.loads(sys.argv[1]):
    if "objectives" in opts: opts["objectives"] = tuple(opts["objectives"])
    if "bounds" in opts: opts["bounds"] = {{k: tuple(v) for k, v in opts["bounds"].items()}}
    opts.setdefault("budget", 6)
    r = run_search(reg, scan, cad, SearchSettings(**opts), cad_query=cq)
    assert 1 <= len(r.evaluations) <= opts["budget"], opts
    assert r.selected is not None, opts
    print("OK", json.dumps(opts, sort_keys=True), len(r.evaluations), r.pareto, flush=True)
"""


def test_every_nomad_option_runs_in_a_subprocess():
    code = CHILD.format(root=ROOT, path=os.path.abspath(__file__))
    p = run_child(code, json.dumps(OPTIONS))
    ok_lines = [ln for ln in p.stdout.splitlines() if ln.startswith("OK ")]
    assert p.returncode == 0, (p.returncode, p.stdout[-3000:], p.stderr[-3000:])
    assert len(ok_lines) == len(OPTIONS), p.stdout
    assert p.stdout.strip().count("\n") + 1 == len(OPTIONS), "NOMAD printed something: " + p.stdout
    assert "NOMAD" not in p.stderr


def run_child(code: str, arg: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """Run ``python -c code arg`` in its own session; kill the whole group on timeout."""
    proc = subprocess.Popen([sys.executable, "-c", code, arg], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        out, err = proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_subprocess_guard_sees_a_nomad_crash_and_leaves_no_workers():
    """The guard above works: a parameter NOMAD rejects kills the child (with its
    pool workers, which die with their parent), not pytest."""
    code = CHILD.format(root=ROOT, path=os.path.abspath(__file__)).replace(
        "from bofr_core.search import run_search, SearchSettings",
        "import bofr_core.search.run as S\n_o = S.nomad_parameters\n"  # the name run_search calls
        "S.nomad_parameters = lambda *a: _o(*a) + ['MEGA_SEARCH_POLL yes']\n"
        "from bofr_core.search import run_search, SearchSettings")
    t0 = time.perf_counter()
    p = run_child(code, json.dumps([dict(workers=2, block_size=2)]), timeout=60)
    assert p.returncode != 0 and "OK" not in p.stdout
    assert time.perf_counter() - t0 < 30  # no orphan worker kept the pipes open


# --------------------------------------------------------------------------- process pool details
def test_fields_and_worker_processes(problem):
    scan, cad, cq = problem
    reg = prepared(FieldPull, problem)
    par = run_search(reg, scan, cad, SearchSettings(budget=8, workers=2), cad_query=cq)
    assert all(isinstance(e.field, PidField) for e in par.evaluations)
    assert all(e.field.pid != os.getpid() for e in par.evaluations)  # evaluated in the workers
    ser = run_search(reg, scan, cad, SearchSettings(budget=8, workers=1), cad_query=cq)
    assert all(e.field.pid == os.getpid() for e in ser.evaluations)
    reg.lam = True  # an unpicklable field survives in-process only
    ser = run_search(reg, scan, cad, SearchSettings(budget=4, workers=1), cad_query=cq)
    assert all(callable(e.field) for e in ser.evaluations)
    par = run_search(reg, scan, cad, SearchSettings(budget=4, workers=2), cad_query=cq)
    assert all(e.ok and e.field is None and e.vertices is not None for e in par.evaluations)


def test_worker_crash_is_a_failed_evaluation(problem):
    scan, cad, cq = problem
    reg = prepared(CrashPull, problem)
    res = run_search(reg, scan, cad, SearchSettings(budget=20, workers=2), cad_query=cq)
    assert len(res.evaluations) == 20
    dead = [e for e in res.evaluations if not e.ok]
    assert dead and all("worker process died" in e.error and e.params["a"] > 3 for e in dead)
    assert all(e.ok for e in res.evaluations if e.params["a"] <= 3)
    assert res.selected is not None


def test_progress_callback_errors(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    token = CancelToken()

    def cancels(p):
        if p.done == 3:
            token.cancel()
            token.raise_if_cancelled()  # Cancelled from the callback is a cancellation

    res = run_search(reg, scan, cad, SearchSettings(budget=20, workers=1), cad_query=cq, progress=cancels)
    assert res.cancelled and len(res.evaluations) == 3

    def buggy(p):
        if p.done == 2:
            raise ZeroDivisionError("bug in the GUI")

    with pytest.raises(ZeroDivisionError):  # not swallowed by NOMAD's noexcept callback
        run_search(reg, scan, cad, SearchSettings(budget=20, workers=2), cad_query=cq, progress=buggy)
    # and NOMAD is usable again afterwards
    assert len(run_search(reg, scan, cad, SearchSettings(budget=5, workers=1), cad_query=cq).evaluations) == 5


def test_recommended_vs_selected(problem):
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    auto = run_search(reg, scan, cad, SearchSettings(budget=10, workers=1), cad_query=cq)
    pick = next(i for i in range(10) if i != auto.selected)
    chosen = run_search(reg, scan, cad, SearchSettings(budget=10, workers=1, select=pick), cad_query=cq)
    assert chosen.selected == pick and chosen.recommended == auto.selected == auto.recommended
    assert chosen.to_dict()["recommended"] == auto.selected


def test_runs_from_a_worker_thread(problem):
    """The GUI runs the search in a worker thread: NOMAD and the pool must work there."""
    scan, cad, cq = problem
    reg = prepared(PullRegistrar, problem)
    out = {}

    def job():
        out["r"] = run_search(reg, scan, cad, SearchSettings(budget=8, workers=2), cad_query=cq)

    t = threading.Thread(target=job)
    t.start()
    t.join(60)
    assert not t.is_alive()
    ref = run_search(reg, scan, cad, SearchSettings(budget=8, workers=1), cad_query=cq)
    assert records(out["r"]) == records(ref)
