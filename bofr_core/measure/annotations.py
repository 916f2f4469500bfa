"""Annotations
===========

What the inspector asked to look at, beside the measurement itself: the
colour scale, the probes (callouts) and the cross-sections. They are
requests stored with the settings (``colour_scale``, ``probes``,
``sections``: plain JSON, so a saved session keeps them) and resolved on the
shown member when a result or a report is written; changing them never
re-runs the search.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from ..proximity import SurfaceQuery
from .colour_scale import ColourScale, normalise_spec, scale_from_spec
from .probes import normalise_probes, probe_inspection
from .sections import Section, normalise_sections, sections_of

KEYS = ("colour_scale", "probes", "sections")
"""Settings attributes holding the requests (and ``result.json`` keys of the results)."""


@dataclass(frozen=True)
class Annotations:
    """The requests of an inspection resolved on its shown member.

    Attributes
    ----------
    scale : ColourScale
    probes : list of dict
        :func:`~bofr_core.measure.probes.probe_points` records.
    sections : list of Section
    """

    scale: ColourScale
    probes: list[dict[str, Any]]
    sections: list[Section]

    def to_dict(self) -> dict[str, Any]:
        """``{"colour_scale", "probes", "sections"}`` for ``result.json``."""
        return {"colour_scale": self.scale.to_dict(), "probes": list(self.probes),
                "sections": [s.to_dict() for s in self.sections]}


def requests(settings: Any) -> dict[str, Any]:
    """The checked requests of ``settings`` (missing attributes: none asked):
    ``{"colour_scale": spec, "probes": [...], "sections": [SectionPlane...]}``.

    Raises InputError naming the bad request.
    """
    return {
        "colour_scale": normalise_spec(getattr(settings, "colour_scale", None) or None),
        "probes": normalise_probes(getattr(settings, "probes", None) or []),
        "sections": normalise_sections(getattr(settings, "sections", None) or []),
    }


def settings_entries(scale: Optional[dict[str, Any]] = None, probes: Optional[list[Any]] = None,
                     sections: Optional[list[Any]] = None) -> dict[str, Any]:
    """The JSON form the settings keep (checked): for ``dataclasses.replace(settings, **...)``."""
    return {
        "colour_scale": {k: v for k, v in normalise_spec(scale).items() if v is not None} if scale else {},
        "probes": normalise_probes(probes),
        "sections": [p.to_dict() for p in normalise_sections(sections)],
    }


def cli_requests(scale: Optional[str], scale_range: Optional[list[float]], scale_step: Optional[float],
                 probes: Optional[list[str]], sections: Optional[list[str]]) -> dict[str, Any]:
    """The settings entries of ``--scale``, ``--scale-range LOW HIGH``,
    ``--scale-step STEP``, ``--probe X,Y,Z`` and ``--section x=240`` (checked)."""
    spec = {k: v for k, v in (("preset", scale), ("step", scale_step)) if v is not None}
    if scale_range:
        spec["low"], spec["high"] = scale_range
    return settings_entries(spec or None, list(probes or []), list(sections or []))


def resolve(inspection: Any, *, cad_query: Optional[SurfaceQuery] = None) -> Annotations:
    """Resolve an inspection's requests on its shown member (deterministic)."""
    req = requests(inspection.settings)
    scale = scale_from_spec(req["colour_scale"], tolerance=float(inspection.settings.tolerance),
                            deviation=inspection.defects.deviation)
    cq = cad_query if cad_query is not None or not (req["probes"] or req["sections"]) else SurfaceQuery(inspection.cad)
    return Annotations(scale=scale, probes=probe_inspection(inspection, req["probes"], cad_query=cq),
                       sections=sections_of(inspection, req["sections"], cad_query=cq))


def annotations_dict(inspection: Any) -> dict[str, Any]:
    """``result.json``'s ``colour_scale``, ``probes`` and ``sections``."""
    return resolve(inspection).to_dict()


__all__ = ["Annotations", "KEYS", "requests", "settings_entries", "cli_requests", "resolve", "annotations_dict"]
