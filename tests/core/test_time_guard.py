"""The time guard: per-evaluation and whole-search limits, timeouts recorded as failures, convergence said plainly."""
from __future__ import annotations

import time

import numpy as np
import pytest

from bofr_core.errors import Cancelled, InputError
from bofr_core.progress import CancelToken, check
from bofr_core.proximity import SurfaceQuery
from bofr_core.registration.base import Parameter, RegistrationOutput
from bofr_core.scan_part import convergence_warnings
from bofr_core.search import SearchSettings, run_search
from bofr_core.search._guard import DeadlineToken, EvaluationTimeout, TimeGuard
from meshes import grid


class SlowRegistrar:
    """Shifts the scan halfway to the CAD in ``ITER`` steps, each ``slow`` s long away from the start point
    (``fast`` s at it); ``converged`` as set."""

    name = "slow"
    parameters = (Parameter("a", 0.1, 10.0, 1.0, True, "a"), Parameter("b", 0.1, 10.0, 1.0, True, "b"))
    ITER = 10
    fast, slow, converged = 0.002, 0.002, True

    def prepare(self, scan, cad, cad_query):
        self.scan = scan

    def register(self, params, *, progress=None, cancel=None):
        at_start = params["a"] == 1.0 and params["b"] == 1.0
        for _ in range(self.ITER):
            check(cancel)
            time.sleep(self.fast if at_start else self.slow)
        v = self.scan.vertices + [0.0, 0.0, -0.5 * params["a"] / (1.0 + params["b"])]
        return RegistrationOutput(v, self.ITER, self.converged)


def search(reg, **kw):
    scan = grid(8, 8, 100.0, 100.0, z=lambda x, y: 1.0 + 0.001 * x)
    cad = grid(6, 6, 100.0, 100.0)
    reg.prepare(scan, cad, None)
    workers = kw.pop("workers", 1)
    s = SearchSettings(method="sheet", budget=kw.pop("budget", 6), workers=workers, block_size=workers, **kw)
    return run_search(reg, scan, cad, s, cad_query=SurfaceQuery(cad))


def test_deadline_token_stops_with_a_timeout_not_a_cancellation():
    inner = CancelToken()
    tok = DeadlineToken(inner, 0.05, None)
    tok.raise_if_cancelled()
    time.sleep(0.08)
    assert not tok.cancelled  # a deadline is not a cancellation ...
    with pytest.raises(EvaluationTimeout, match="per-evaluation limit"):
        tok.raise_if_cancelled()
    inner.cancel()
    assert tok.cancelled
    with pytest.raises(Cancelled):  # ... but the user's cancellation still is
        tok.raise_if_cancelled()
    with pytest.raises(EvaluationTimeout, match="search's time limit"):
        DeadlineToken(None, None, time.time() - 1.0).raise_if_cancelled()


def test_first_evaluation_sets_the_limit():
    g = TimeGuard(None, factor=10.0, floor_s=10.0)
    assert g.limits() == (None, None)
    g.record(0, 0.5, None)
    assert g.evaluation_limit_s == 10.0  # the floor
    g2 = TimeGuard(60.0, factor=10.0, floor_s=1.0)
    g2.record(0, 0.5, None)
    g2.record(1, 5.0, "time limit: stopped after 5.0 s")
    assert g2.evaluation_limit_s == 5.0 and g2.timed_out == [1] and g2.limits()[1] == pytest.approx(g2.started + 60)


@pytest.mark.parametrize("workers", [1, 2])  # in this process, and in the forked pool
def test_slow_evaluations_are_stopped_and_recorded_as_failed_and_the_search_goes_on(workers):
    reg = SlowRegistrar()
    reg.slow = 0.2  # 2 s away from the start point, against a limit of max(2 x ~0.03 s, 0.25 s)
    t0 = time.perf_counter()
    res = search(reg, budget=4, eval_time_factor=2.0, eval_time_floor=0.25, workers=workers)
    assert time.perf_counter() - t0 < 4.0
    ev = res.evaluations
    assert ev[0].ok and ev[0].converged is True
    timed = [e for e in ev if not e.ok]
    assert timed and all(e.error.startswith("time limit: stopped after") for e in timed)
    assert res.time_guard["timed_out"] == [e.index for e in timed] and not res.cancelled
    assert res.selected == 0
    assert any("stopped by the time guard" in w for w in convergence_warnings(res))


def test_the_search_stops_at_its_time_limit():
    reg = SlowRegistrar()
    reg.fast = reg.slow = 0.03  # 0.3 s an evaluation
    res = search(reg, budget=30, time_limit=1.0)
    assert 1 <= len(res.evaluations) < 10
    assert res.time_guard["search_time_up"] and "time limit" in res.selection_reason
    assert any("stopped at its time limit of 1 s" in w for w in convergence_warnings(res))


def test_registrations_that_did_not_converge_are_said_plainly():
    reg = SlowRegistrar()
    reg.converged = False
    res = search(reg, budget=3)
    assert all(e.converged is False for e in res.evaluations)
    words = convergence_warnings(res)
    assert any("did NOT converge" in w for w in words) and any("3 of 3" in w for w in words)
    assert res.evaluations[0].to_dict()["converged"] is False


def test_bad_time_limits_are_input_errors():
    from bofr_core.pipeline import InspectionSettings

    with pytest.raises(InputError, match="--time-limit"):
        InspectionSettings(time_limit=-1.0).validate()
    with pytest.raises(InputError, match="--time-limit"):
        search(SlowRegistrar(), time_limit=0.0)
    assert np.isfinite(SearchSettings().eval_time_factor)
