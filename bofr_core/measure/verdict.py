"""Pass/fail verdict
=================

The one rule that says whether an inspected part passes, used by the report
(``bofr_report.tables.verdict``) and by the batch summary
(``bofr_core.batch``), so that both always give the same verdict. All
lengths in mm, ``tol`` the profile tolerance range:

* a **hole** fails when it is missing on the scan or out of its position
  zone (:attr:`~bofr_core.measure.holes.HoleResult.passed`, ISO 1101);
* a **contour zone** when :attr:`~bofr_core.measure.contours.ZoneResult.passed`
  is False (some ``|dev| > tol / 2``, or the zone was not measured: an
  occlusion or exclusion cut the scan's edge along it, so it cannot be accepted);
* a **defect region** when its ``|peak deviation| > tol / 2``;
* the **surface profile** when any vertex has ``|deviation| > tol / 2``.

The part passes when no feature fails. :func:`judge` is the rule on plain
values; :func:`inspection_verdict` applies it to a
:class:`~bofr_core.measure.report.DefectReport`, :func:`result_verdict` to
a saved ``result.json`` document.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, NamedTuple, Optional, Sequence

import numpy as np

if TYPE_CHECKING:
    from .report import DefectReport


class HoleOutcome(NamedTuple):
    """What the verdict needs of one hole (deviation in mm, NaN when missing)."""

    name: str
    passed: bool
    missing: bool
    deviation: float


class ZoneOutcome(NamedTuple):
    """What the verdict needs of one contour zone (extremes in mm, NaN if unmeasured)."""

    name: str
    passed: bool
    min: float
    max: float
    status: str = "measured"  # "not measured" when an occlusion or exclusion cut the scan's edge there


@dataclass(frozen=True)
class FeatureCheck:
    """One feature class of the verdict.

    Attributes
    ----------
    kind : str
        ``"Holes"``, ``"Contour zones"``, ``"Defect regions"`` or ``"Surface profile"``.
    inspected, out_of_tolerance : int
    rule : str
        The acceptance rule in words, with the tolerance in mm.
    failures : tuple of str
        One sentence per failure, e.g. ``"H2 position 0.612 mm > 0.500"``.
    """

    kind: str
    inspected: int
    out_of_tolerance: int
    rule: str
    failures: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return self.out_of_tolerance == 0


@dataclass(frozen=True)
class PartVerdict:
    """Verdict of one inspected part.

    Attributes
    ----------
    checks : tuple of FeatureCheck
        Holes, contour zones, defect regions, surface profile (in that order).
    tolerance : float
        Profile tolerance range, mm (the zone is ``±tolerance / 2``).
    position_tolerance : float
        Hole position zone diameter, mm.
    """

    checks: tuple[FeatureCheck, ...]
    tolerance: float
    position_tolerance: float

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def word(self) -> str:
        """``"PASS"`` or ``"FAIL"``."""
        return "PASS" if self.passed else "FAIL"

    @property
    def failures(self) -> list[str]:
        """Every failure sentence, in the order of the checks."""
        return [f for c in self.checks for f in c.failures]


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def region_out_of_tolerance(peak: float, tolerance: float) -> bool:
    """A defect region fails when ``|peak| > tolerance / 2``."""
    return bool(math.isfinite(peak) and abs(peak) > 0.5 * tolerance)


def judge(holes: Sequence[HoleOutcome], zones: Sequence[ZoneOutcome], region_peaks: Sequence[float],
          surface_absmax: float, tolerance: float, position_tolerance: float) -> PartVerdict:
    """The verdict rule (module docstring) on plain values.

    Parameters
    ----------
    holes : sequence of HoleOutcome
    zones : sequence of ZoneOutcome
    region_peaks : sequence of float
        Peak signed deviation of each defect region, mm.
    surface_absmax : float
        Largest ``|deviation|`` of the surface, mm (NaN: no vertex).
    tolerance, position_tolerance : float
        Profile tolerance range and hole position zone diameter, mm.

    Returns
    -------
    PartVerdict
    """
    tol, ptol = float(tolerance), float(position_tolerance)
    half = 0.5 * tol
    hole_fails = []
    for h in holes:
        if h.missing:
            hole_fails.append(f"{h.name} missing on the scan")
        elif not h.passed:
            hole_fails.append(f"{h.name} position {_num(h.deviation):.3f} mm > {0.5 * ptol:.3f}")
    zone_fails = []
    for z in zones:
        if not z.passed:
            worst = max(abs(_num(z.min)), abs(_num(z.max)))
            if z.status == "not measured":  # not a deviation: the scan does not show this edge
                zone_fails.append(f"zone {z.name} not measured (the scan's edge is cut there: occlusion or "
                                  "exclusion)")
            elif math.isfinite(worst):
                zone_fails.append(f"zone {z.name} reaches {worst:.3f} mm > {half:.3f}")
            else:
                zone_fails.append(f"zone {z.name} has no measured point")
    n_regions = sum(region_out_of_tolerance(_num(p), tol) for p in region_peaks)
    absmax = _num(surface_absmax)
    surface_out = bool(math.isfinite(absmax) and absmax > half)
    checks = (
        FeatureCheck("Holes", len(holes), len(hole_fails),
                     f"position within Ø{ptol:.3f} mm (2|d| <= Ø); a missing hole fails", tuple(hole_fails)),
        FeatureCheck("Contour zones", len(zones), len(zone_fails), f"every edge point within ±{half:.3f} mm",
                     tuple(zone_fails)),
        FeatureCheck("Defect regions", len(region_peaks), n_regions, f"|peak deviation| <= {half:.3f} mm",
                     (f"{n_regions} defect region(s) beyond {half:.3f} mm",) if n_regions else ()),
        FeatureCheck("Surface profile", 1, int(surface_out), f"every vertex within ±{half:.3f} mm",
                     (f"surface reaches {absmax:.3f} mm > {half:.3f}",) if surface_out else ()),
    )
    return PartVerdict(checks, tol, ptol)


def inspection_verdict(defects: DefectReport, tolerance: Optional[float] = None) -> PartVerdict:
    """The verdict of a measured part (the report's).

    Parameters
    ----------
    defects : DefectReport
        What :func:`~bofr_core.measure.identify_defects` measured.
    tolerance : float, optional
        Profile tolerance range, mm; default ``defects.tolerance`` (the
        report passes the inspection's settings).
    """
    dev = np.asarray(defects.deviation, dtype=np.float64)
    return judge(
        [HoleOutcome(h.name, bool(h.passed), bool(h.missing), float(h.deviation)) for h in defects.holes],
        [ZoneOutcome(z.name, bool(z.passed), float(z.min), float(z.max), str(getattr(z, "status", "measured")))
         for z in defects.contours],
        [float(r.peak_deviation) for r in defects.regions],
        float(np.max(np.abs(dev))) if dev.size else float("nan"),
        float(defects.tolerance if tolerance is None else tolerance), float(defects.position_tolerance))


def result_verdict(d: Mapping[str, Any]) -> PartVerdict:
    """The verdict of a saved inspection, from its ``result.json`` document (the batch summary's).

    Same values as :func:`inspection_verdict` on the inspection that wrote
    it: the surface's largest ``|deviation|`` is ``max(|min|, |max|)`` of its
    statistics, the tolerance the settings'.
    """
    s = d.get("surface", {})
    tol = _num(d.get("settings", {}).get("tolerance", s.get("tolerance")))
    ptol = _num(s.get("position_tolerance", tol))
    return judge(
        [HoleOutcome(h["name"], bool(h.get("pass")), bool(h.get("missing")), _num(h.get("deviation")))
         for h in d.get("holes", [])],
        [ZoneOutcome(z["name"], bool(z.get("pass")), _num(z.get("min")), _num(z.get("max")),
                     str(z.get("status") or "measured")) for z in d.get("contours", [])],
        [_num(r.get("peak_deviation")) for r in d.get("defect_regions", [])],
        surface_absmax(s), tol, ptol)


def surface_absmax(stats: Mapping[str, Any]) -> float:
    """``max(|min|, |max|)`` of a ``result.json`` ``surface`` block, mm (NaN when unknown)."""
    return max(abs(_num(stats.get("min"))), abs(_num(stats.get("max"))))
