"""Cases and defects
=================

:class:`Case` (CAD, free-state scan, the manufactured truth and what a
perfect inspection must find) and :class:`Defect` (one known defect), in mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..mesh import Mesh


@dataclass
class Defect:
    """One known defect of a synthetic manufactured part.

    Attributes
    ----------
    id : str
        Unique id within the case, e.g. ``"hole-A"``, ``"contour-B"``, ``"dent-1"``.
    kind : str
        ``"hole"`` (centre localisation), ``"contour"`` (contour profile offset)
        or ``"dent"`` (out-of-plane bump / pit).
    zone : str
        Zone name (``"A"``, ``"B"`` ...), as in the paper's tables.
    amplitude_mm : float
        Known amplitude, mm (hole shift, contour offset, |dent height|), >= 0.
    params : dict
        Geometry in the CAD frame (mm); numpy arrays in memory, lists in
        truth.json. Hole: ``centre`` (3,), ``centre_uv`` (2,), ``radius``,
        ``normal`` (3,), ``direction`` (3,) and ``direction_uv`` (2,) of the
        shift, ``manufactured_centre`` (3,), ``cad_vertex_ids``. Contour:
        ``edge`` (index of the contour edge), ``edge_kind``, ``s_start``,
        ``s_end``, ``ramp_mm``, ``polyline`` (k, 3) nominal contour points of
        the full-offset stretch (<= 1 mm apart) on the CAD surface,
        ``polyline_uv`` (k, 2), ``offset_directions`` (k, 3) outward in-plane
        normals, ``direction`` (3,) their mean, ``axis`` (``"x"``, ``"y"`` or
        ``"n"`` for oblique/curved), ``cad_vertex_ids``. Dent: ``centre`` (3,),
        ``centre_uv`` (2,), ``normal`` (3,), ``radius``, ``height_mm``
        (signed, along the normal), ``profile`` = ``"cos2"``.
    """

    id: str
    kind: str
    zone: str
    amplitude_mm: float
    params: dict


@dataclass(eq=False)
class Case:
    """A synthetic case study with its ground truth (all in mm).

    Attributes
    ----------
    name : str
        Case name (``"A1"`` ... ``"D"``; ``"<name>-sub"`` for an over-sampled scan).
    cad : Mesh
        Nominal CAD mesh.
    scan : Mesh
        Free-state SCAN: the manufactured part bent, noisy, optionally posed.
    manufactured : Mesh
        True positions of the scan vertices in the CAD frame (same faces as
        ``scan``; includes the same normal noise).
    defects : list of Defect
    kda : ndarray, shape (n_scan,)
        Known defect amplitude per scan vertex, mm.
    defect_vertex_ids : dict of str to ndarray
        Defect id -> scan vertex indices of that defect.
    pose : ndarray, shape (4, 4)
        Scanner pose applied after bending (identity by default).
    noise_sigma_mm : float
        Standard deviation of the normal noise, mm.
    info : dict
        Sag (``sag_mm``, max deflection of the noise-free part), sizes, areas,
        densities, seed, bend parameters, paper targets, strain check.
    noise : ndarray, shape (n_scan,)
        The signed normal noise added to each vertex, mm.
    manufactured_normals : ndarray, shape (n_scan, 3)
        Exact sheet normals at the manufactured vertices (CAD frame).
    scan_normals : ndarray, shape (n_scan, 3)
        Exact sheet normals at the scan vertices (scan frame, pose applied);
        for an elastic free state (doubly curved cases) the direction the
        offsets and the noise were applied along (the nominal normal, carried).
    clutter_vertex_ids : dict of str to ndarray
        Scan vertices that are not the part, per kind (``"bars"``, ``"table"``,
        ``"touching"``); empty for a clean scan. Their ``manufactured``
        positions are where they were in the free-state set-up (CAD frame),
        their ``kda`` 0; they belong to no defect.
    """

    name: str
    cad: Mesh
    scan: Mesh
    manufactured: Mesh
    defects: list
    kda: np.ndarray
    defect_vertex_ids: dict
    pose: np.ndarray
    noise_sigma_mm: float
    info: dict
    noise: np.ndarray = field(default_factory=lambda: np.zeros(0))
    manufactured_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    scan_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    _state: Any = field(default=None, repr=False)
    clutter_vertex_ids: dict = field(default_factory=dict)

    def clutter_mask(self) -> np.ndarray:
        """True for the scan vertices that are not the part, shape (n_scan,)."""
        mask = np.zeros(self.scan.n_vertices, bool)
        for ids in self.clutter_vertex_ids.values():
            mask[np.asarray(ids, np.int64)] = True
        return mask

    def noise_free(self) -> tuple[Mesh, Mesh]:
        """The manufactured and scan meshes with the normal noise removed.

        Returns
        -------
        manufactured, scan : Mesh
            Same faces; vertices (n, 3) minus ``noise * normals``.
        """
        m = self.manufactured.copy(self.manufactured.vertices - self.noise[:, None] * self.manufactured_normals)
        s = self.scan.copy(self.scan.vertices - self.noise[:, None] * self.scan_normals)
        return m, s

    def defect(self, defect_id: str) -> Defect:
        """The defect with the given id (KeyError if absent)."""
        for d in self.defects:
            if d.id == defect_id:
                return d
        raise KeyError(defect_id)
