"""Annotations model
=================

The GUI's side of the inspector's tools: the colour scale request, the
probe under the last click, the pinned callouts and the cross-sections of
the shown member. A Qt object with signals (the widgets subscribe; it never
touches a widget); every number comes from the core
(:mod:`bofr_core.measure.colour_scale`, ``.probes``, ``.sections``,
``.annotations``). The requests go into the inspection's settings when the
session is saved or exported (:meth:`AnnotationsModel.settings_entries`), so
result.json, the report and a reopened session show the same.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np
from PySide6.QtCore import QObject, Signal

from bofr_core.errors import InputError
from bofr_core.measure.annotations import requests, settings_entries
from bofr_core.measure.colour_scale import ColourScale, normalise_spec, scale_from_spec, tolerance_scale
from bofr_core.measure.probes import probe_points
from bofr_core.measure.sections import Section, SectionPlane, normalise_sections, section_name, section_profile
from bofr_core.proximity import SurfaceQuery


class AnnotationsModel(QObject):
    """Scale, probe, callouts and sections of the shown inspection member."""

    scaleChanged = Signal(object)  # ColourScale
    probeChanged = Signal(object)  # dict or None
    calloutsChanged = Signal(object)  # list of probe dicts (name editable)
    sectionsChanged = Signal(object)  # list of Section
    error = Signal(str)

    def __init__(self, parent: Optional[QObject] = None) -> None:
        super().__init__(parent)
        self.inspection: Any = None
        self.scale_spec: dict[str, Any] = normalise_spec(None)
        self.scale: ColourScale = tolerance_scale(1.0)
        self.probe: Optional[dict[str, Any]] = None
        self.callouts: list[dict[str, Any]] = []
        self.planes: list[SectionPlane] = []
        self.sections: list[Section] = []
        self._queries: dict[str, tuple[Any, SurfaceQuery]] = {}

    # ------------------------------------------------------------------ the shown member
    def set_inspection(self, insp: Any, *, load: bool = False) -> None:
        """Show ``insp``'s member: the scale, callouts and sections follow it.
        ``load``: take the requests its settings hold (a reopened session)."""
        self.inspection = insp
        if load and insp is not None:
            try:
                req = requests(insp.settings)
            except InputError as exc:
                self.error.emit(f"the session's annotations cannot be read: {exc}")
                req = None
            if req is not None and (req["probes"] or req["sections"] or getattr(insp.settings, "colour_scale", None)):
                self.scale_spec = req["colour_scale"]
                self.callouts = [{"name": p["name"], "point": p["point"]} for p in req["probes"]]
                self.planes = req["sections"]
        self.probe = None
        self._update_scale()
        self._reprobe()
        self._recut()
        self.probeChanged.emit(None)

    def clear(self) -> None:
        """No inspection shown (the requests stay for the next one)."""
        self.inspection, self.probe, self.sections = None, None, []
        self._queries.clear()
        self.probeChanged.emit(None)
        self.sectionsChanged.emit([])

    def _query(self, role: str) -> SurfaceQuery:
        """Cached point queries of the shown registered scan and of the CAD."""
        mesh = self.inspection.registered if role == "scan" else self.inspection.cad
        hit = self._queries.get(role)
        if hit is None or hit[0] is not mesh:
            hit = (mesh, SurfaceQuery(mesh))
            self._queries[role] = hit
        return hit[1]

    # ------------------------------------------------------------------ colour scale
    def set_scale_spec(self, spec: dict[str, Any]) -> None:
        """Ask for another scale (preset, range, step; applied at once)."""
        try:
            self.scale_spec = normalise_spec(spec)
        except InputError as exc:
            self.error.emit(str(exc))
            return
        self._update_scale()

    def reset_scale(self) -> None:
        """The preset's own range and bands again."""
        self.set_scale_spec({"preset": self.scale_spec.get("preset", "tolerance")})

    def _update_scale(self) -> None:
        insp = self.inspection
        tol = float(insp.settings.tolerance) if insp is not None else 1.0
        dev = insp.defects.deviation if insp is not None else np.zeros(1)
        try:
            self.scale = scale_from_spec(self.scale_spec, tolerance=tol, deviation=dev)
        except InputError as exc:
            self.error.emit(str(exc))
            return
        self.scaleChanged.emit(self.scale)

    # ------------------------------------------------------------------ probes and callouts
    def _probe(self, points: list[Any], names: list[str]) -> list[dict[str, Any]]:
        insp = self.inspection
        return probe_points(points, registered=insp.registered, cad=insp.cad, strain=insp.criteria.vertex_strain,
                            defects=insp.defects, tolerance=float(insp.settings.tolerance), names=names,
                            scan_query=self._query("scan"), cad_query=self._query("cad"))

    def probe_at(self, point: Any) -> Optional[dict[str, Any]]:
        """Probe the shown member at ``point`` (CAD frame, mm): the readout of a click."""
        if self.inspection is None:
            return None
        self.probe = self._probe([list(np.ravel(point))], [self._next_name()])[0]
        self.probeChanged.emit(self.probe)
        return self.probe

    def _next_name(self) -> str:
        used = {c["name"] for c in self.callouts}
        i = len(self.callouts) + 1
        while f"P{i}" in used:
            i += 1
        return f"P{i}"

    def add_callout(self) -> Optional[dict[str, Any]]:
        """Pin the last probe as a numbered callout."""
        if self.probe is None:
            return None
        c = dict(self.probe)
        c["name"] = c["name"] if c["name"] not in {x["name"] for x in self.callouts} else self._next_name()
        self.callouts.append(c)
        self.probe = None
        self.probeChanged.emit(None)
        self.calloutsChanged.emit(list(self.callouts))
        return c

    def rename_callout(self, i: int, name: str) -> None:
        name = str(name).strip()
        if 0 <= i < len(self.callouts) and name and name != self.callouts[i]["name"]:
            self.callouts[i] = {**self.callouts[i], "name": name}
            self.calloutsChanged.emit(list(self.callouts))

    def delete_callout(self, i: int) -> None:
        if 0 <= i < len(self.callouts):
            del self.callouts[i]
            self.calloutsChanged.emit(list(self.callouts))

    def _reprobe(self) -> None:
        """The callouts' values on the shown member (same points)."""
        if self.inspection is not None and self.callouts:
            self.callouts = self._probe([c["point"] for c in self.callouts], [c["name"] for c in self.callouts])
        self.calloutsChanged.emit(list(self.callouts))

    # ------------------------------------------------------------------ sections
    def add_section(self, spec: Any) -> Optional[Section]:
        """Add a section (``"x=240"``, a dict or two points ``{"p1", "p2"}``)."""
        try:
            plane = normalise_sections([spec])[0]
            used = {p.name for p in self.planes}
            if not plane.name or plane.name in used:
                k = len(self.planes)
                while section_name(k) in used:
                    k += 1
                plane = dataclasses.replace(plane, name=section_name(k))
            sec = self._cut(plane) if self.inspection is not None else None
        except InputError as exc:
            self.error.emit(str(exc))
            return None
        self.planes.append(plane)
        if sec is not None:
            self.sections.append(sec)
        self.sectionsChanged.emit(list(self.sections))
        return sec

    def delete_section(self, i: int) -> None:
        if 0 <= i < len(self.planes):
            del self.planes[i]
            self._recut()

    def _cut(self, plane: SectionPlane) -> Section:
        insp = self.inspection
        return section_profile(plane, registered=insp.registered, cad=insp.cad, cad_query=self._query("cad"),
                               tolerance=float(insp.settings.tolerance))

    def _recut(self) -> None:
        self.sections = [] if self.inspection is None else [self._cut(p) for p in self.planes]
        self.sectionsChanged.emit(list(self.sections))

    # ------------------------------------------------------------------ sessions
    def settings_entries(self) -> dict[str, Any]:
        """``colour_scale``, ``probes``, ``sections`` as the settings keep them."""
        return settings_entries(self.scale_spec, [{"name": c["name"], "point": c["point"]} for c in self.callouts],
                                [p.to_dict() for p in self.planes])

    def annotated(self, insp: Any) -> Any:
        """``insp`` with these requests in its settings (a new frozen Inspection)."""
        settings = dataclasses.replace(insp.settings, **self.settings_entries())
        return dataclasses.replace(insp, settings=settings)
