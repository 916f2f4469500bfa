"""Assembly
========

:func:`make_case`: the design meshed as CAD and as manufactured part, bent
into its free state, noise and an optional scanner pose added, and the truth
(defects, per-vertex amplitudes) derived from the sheet tags.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..mesh import Mesh
from .bending import Bender, Embedding
from .case import Case, Defect
from .clutter import add_clutter
from .contour import normal_out
from .conditions import ScanConditions, resolve_case
from .designs import NOISE_95_MM, NOISE_SIGMA_MM, PAPER_TABLE1, RAMP_MM, Design, get_design
from .meshing import cad_mesh, mesh_sheet
from .scanning import mesh_sheet_uneven, occlude, place_occlusions
from .sheet import Boundary, Sheet
from .surfaces import SurfaceBender, cad_mesh_doubly, exact_curved_truth


@dataclass
class State:
    """What a case needs to be regenerated or over-sampled (kept on the Case)."""

    design: Design
    nominal_sheet: Sheet
    man_sheet: Sheet
    bender: Bender
    free: Embedding
    uv: np.ndarray  # (n, 2) manufactured sheet coordinates of the scan vertices
    faces: np.ndarray
    loop: np.ndarray  # (n,) -1 interior, 0 contour, k hole k-1
    seg: np.ndarray
    s: np.ndarray
    cad_boundary: Boundary
    scale: float
    occluded: bool = False


def seeded_rng(seed: int, name: str, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), stream]))


def _random_pose(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre + rng.uniform(-200.0, 200.0, 3)
    return T


def _defects(st: State) -> list[Defect]:
    """Defect list with the evaluation metadata (CAD frame)."""
    d, nom, emb = st.design, st.nominal_sheet, st.bender.nominal
    out: list[Defect] = []
    cb = st.cad_boundary
    for j, hs in enumerate(d.holes):
        c_uv = np.asarray(hs.centre, float)
        ang = np.deg2rad(hs.angle_deg)
        w = np.array([np.cos(ang), np.sin(ang)])
        c3, n3 = emb.map(c_uv[None])
        mc3, _ = emb.map(st.man_sheet.hole_centres[j][None])
        start, cnt = cb.loops[j + 1]
        out.append(Defect(f"hole-{hs.zone}", "hole", hs.zone, 1e-3 * hs.shift_um, dict(
            centre=c3[0], centre_uv=c_uv, radius=hs.radius, normal=n3[0], direction=emb.push(c_uv, w)[0],
            direction_uv=w, shift_mm=1e-3 * hs.shift_um, manufactured_centre=mc3[0],
            cad_vertex_ids=np.arange(start, start + cnt))))
    for z, k, a, b in nom.zones:
        seg = nom.segs[k]
        m = max(2, int(np.ceil((b - a) / 1.0)) + 1)
        sk = np.linspace(a, b, m)
        puv = seg.point(sk)
        p3, _ = emb.map(puv)
        dirs = emb.push(puv, normal_out(seg, sk))
        mean = dirs.mean(axis=0)
        mean /= np.linalg.norm(mean)
        axis = "n"
        if seg.kind == "line" and d.radius is None:
            axis = "x" if abs(mean[0]) > 1 - 1e-9 else ("y" if abs(mean[1]) > 1 - 1e-9 else "n")
        sel = np.flatnonzero((cb.seg == k) & (cb.s >= a - 1e-9) & (cb.s <= b + 1e-9))
        out.append(Defect(f"contour-{z.zone}", "contour", z.zone, 1e-3 * abs(z.offset_um), dict(
            edge=k, edge_kind=seg.kind, side=z.side, s_start=a, s_end=b, ramp_mm=RAMP_MM,
            offset_mm=1e-3 * z.offset_um, polyline=p3, polyline_uv=puv, offset_directions=dirs,
            direction=mean, axis=axis, cad_vertex_ids=sel)))
    for i, dn in enumerate(d.dents):
        c_uv = np.asarray(dn.centre, float)
        c3, n3 = emb.map(c_uv[None])
        out.append(Defect(f"dent-{i + 1}", "dent", f"dent-{i + 1}", 1e-3 * abs(dn.height_um), dict(
            centre=c3[0], centre_uv=c_uv, normal=n3[0], radius=dn.radius, height_mm=1e-3 * dn.height_um,
            profile="cos2")))
    return out


def _truth_arrays(st: State, defects: list[Defect]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Per-vertex KDA and defect vertex ids from the sheet tags."""
    n = len(st.uv)
    kda = np.zeros(n)
    ids: dict[str, np.ndarray] = {}
    d = st.design
    on_contour = st.loop == 0
    for k in np.unique(st.seg[on_contour]):
        sel = np.flatnonzero(on_contour & (st.seg == k))
        kda[sel] = np.maximum(kda[sel], np.abs(st.man_sheet.offset(int(k), st.s[sel])))
    hdent = np.abs(st.man_sheet.dent_height(st.uv))
    kda = np.maximum(kda, hdent)
    for df in defects:
        if df.kind == "hole":
            j = [h.zone for h in d.holes].index(df.zone)
            sel = np.flatnonzero(st.loop == j + 1)
            kda[sel] = np.maximum(kda[sel], df.amplitude_mm)
        elif df.kind == "contour":
            p = df.params
            sel = np.flatnonzero(on_contour & (st.seg == p["edge"]) & (st.s >= p["s_start"] - 1e-9)
                                 & (st.s <= p["s_end"] + 1e-9))
        else:
            sel = np.flatnonzero(np.linalg.norm(st.uv - df.params["centre_uv"], axis=1) < df.params["radius"])
        ids[df.id] = sel.astype(np.int64)
    seen = np.concatenate(list(ids.values()))
    if len(seen) != len(np.unique(seen)):
        raise RuntimeError(f"{d.name}: defect regions overlap (a design error)")
    return kda, ids


def unique_edges(faces: np.ndarray, n: int) -> np.ndarray:
    """Unique sorted edges, shape (e, 2), same order as :attr:`Mesh.edges` (integer keys: fast)."""
    he = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.unique(np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1]))
    return np.c_[key // n, key % n]


def assemble(st: State, cad: Mesh, name: str, seed: int, pose: Optional[np.ndarray],
             info: dict, rng_key: Optional[str] = None) -> Case:
    """Positions, noise, pose and truth for the sheet points of st (noise seeded by ``rng_key``, default name)."""
    n = len(st.uv)
    noise = seeded_rng(seed, rng_key or name, 0).normal(0.0, NOISE_SIGMA_MM, n)
    hn = st.man_sheet.dent_height(st.uv)
    man, man_n = st.bender.nominal.map(st.uv, hn + noise)
    scan, scan_n = st.free.map(st.uv, hn + noise)
    T = np.eye(4) if pose is None else pose
    scan = scan @ T[:3, :3].T + T[:3, 3]
    scan_n = scan_n @ T[:3, :3].T
    defects = _defects(st)
    kda, ids = _truth_arrays(st, defects)
    if st.design.surface is not None:
        exact_curved_truth(st, defects, kda)
    manufactured = Mesh(man, st.faces, f"{name}_manufactured")
    case = Case(name, cad, Mesh(scan, st.faces.copy(), f"{name}_scan"), manufactured, defects, kda, ids, T,
                NOISE_SIGMA_MM, info, noise, man_n, scan_n, st)
    # measured from the final arrays: what the tests and reports rely on
    m0, s0 = case.noise_free()
    s0v = (s0.vertices - T[:3, 3]) @ T[:3, :3]
    info["sag_mm"] = float(np.linalg.norm(s0v - m0.vertices, axis=1).max())
    e = unique_edges(st.faces, n)
    l0 = np.linalg.norm(m0.vertices[e[:, 1]] - m0.vertices[e[:, 0]], axis=1)
    l1 = np.linalg.norm(s0.vertices[e[:, 1]] - s0.vertices[e[:, 0]], axis=1)
    strain = np.abs(l1 / l0 - 1.0)
    dent_v = np.zeros(n, bool)
    for df in defects:
        if df.kind == "dent":
            dent_v[ids[df.id]] = True
    in_dent = dent_v[e[:, 0]] | dent_v[e[:, 1]]
    info["max_edge_strain"] = float(strain.max())
    info["max_edge_strain_outside_dents"] = float(strain[~in_dent].max())
    info["n_scan"] = n
    info["n_cad"] = cad.n_vertices
    info["scan_area_mm2"] = manufactured.area
    info["cad_area_mm2"] = cad.area
    info["scan_density_per_cm2"] = n / (manufactured.area / 100.0)
    info["cad_density_per_cm2"] = cad.n_vertices / (cad.area / 100.0)
    return case


def make_case(name: str, seed: int = 0, pose: bool = False, conditions: Optional[ScanConditions] = None) -> Case:
    """Build one synthetic case study.

    Parameters
    ----------
    name : str
        One of :data:`CASES`: ``"A1"``, ``"A2"``, ``"A3"`` (same flat rounded
        480 x 350 mm panel, different defects and sag), ``"B"`` (outline with
        convex and concave arcs), ``"C"`` (cylindrical skin, R = 1500 mm,
        995 x 712 mm developed; curvature-aware CAD, denser than Table 1's,
        see docs/synthetic.md), ``"D"`` (large flat panel, 1265 x ~800 mm);
        or one of the real-scan cases of :data:`~.conditions.REAL_CASES`
        (``"R1"`` ... ``"R5"``: one flat panel with 18 mm of sag scanned with
        occlusions, uneven density, clutter or as a point cloud; ``"S1"``,
        ``"S2"``: doubly curved skins with an elastic free state).
    seed : int
        Seed of the measurement noise (and of the pose). Same seed, same
        bit-identical case.
    pose : bool
        Apply a random rigid scanner pose (rotation + up to 200 mm translation
        per axis) to the scan; recorded in ``case.pose``.
    conditions : ScanConditions, optional
        How the part is scanned; default: the case's own (none for A1 ... D,
        whose cases are then built exactly as before these options existed).

    Returns
    -------
    Case
        Meshes in mm; see :class:`Case` for the truth fields.
    """
    t0 = time.perf_counter()
    design_name, default_conditions = resolve_case(name)
    cond = default_conditions if conditions is None else conditions
    design = get_design(design_name)
    nominal = Sheet(design, manufactured=False)
    man = Sheet(design, manufactured=True)
    ext = nominal.boundary(1.0).points
    curved2 = design.surface is not None
    bender = SurfaceBender(design, ext) if curved2 else Bender(design, ext)
    cad, cad_b, cad_how = cad_mesh_doubly(design, nominal, bender) if curved2 else cad_mesh(design, nominal, bender)
    if cond.uneven:
        uv, tri, b, h_scan = mesh_sheet_uneven(man, design.n_scan)
    else:
        uv, tri, b, h_scan = mesh_sheet(man, design.n_scan)
    nb = len(b.points)
    loop = np.full(len(uv), -1)
    loop[:nb] = b.loop
    segi = np.full(len(uv), -1)
    segi[:nb] = b.seg
    s = np.zeros(len(uv))
    s[:nb] = b.s
    patches: list[dict] = []
    if cond.occlusions:
        patches = place_occlusions(design, man, cond.occlusions, seeded_rng(seed, design_name, 2))
        partial = State(design, nominal, man, bender, None, uv, tri, loop, segi, s, cad_b, 0.0)
        partial, patches = occlude(partial, patches)
        uv, tri, loop, segi, s = partial.uv, partial.faces, partial.loop, partial.seg, partial.s
    target = design.elastic_sag_mm if curved2 else design.bend.sag_mm
    free, scale, _ = bender.solve(uv, man.dent_height(uv), target)
    st = State(design, nominal, man, bender, free, uv, tri, loop, segi, s, cad_b, scale, occluded=bool(patches))
    T = None
    if pose:
        T = _random_pose(seeded_rng(seed, design_name, 1), free.map(uv)[0].mean(axis=0))
    bb = ext.max(0) - ext.min(0)
    if curved2:
        shape = dict(flat=False, cylinder_radius_mm=None, surface=design.surface[0],
                     surface_radius_mm=design.surface[1], size_uv_mm=[float(bb[0]), float(bb[1])],
                     sheet_area_mm2=nominal.area(), target_sag_mm=target,
                     free_state=dict(kind="elastic normal sag", profile="-scale sin(pi u') sin(pi v')",
                                     scale_mm=scale))
    else:
        shape = dict(
            flat=design.radius is None, cylinder_radius_mm=design.radius, size_uv_mm=[float(bb[0]), float(bb[1])],
            sheet_area_mm2=nominal.area(), target_sag_mm=design.bend.sag_mm,
            bend=dict(direction_deg=bender.phi, profile=design.bend.profile,
                      supports=list(design.bend.supports), curvature_scale=scale,
                      max_delta_curvature_per_mm=float(np.abs(scale * bender.m).max())))
    paper = PAPER_TABLE1.get(name)
    info: dict = dict(name=name, seed=int(seed), units="mm", **shape, scan_spacing_mm=h_scan, **cad_how,
                      noise_95_mm=NOISE_95_MM)
    if paper is not None:
        info["paper"] = dict(zip(("n_scan", "n_cad", "scan_density_per_cm2", "cad_density_per_cm2"), paper))
    info["pose_applied"] = bool(pose)
    if cond.active:
        info["design"] = design_name
        info["scan_conditions"] = cond.to_dict()
    if patches:
        info["occlusions"] = patches
    case = assemble(st, cad, name, seed, T, info, rng_key=design_name)
    if curved2:  # the membrane strain the elastic free state carries (outside the dents too)
        m0, s0 = case.noise_free()
        e = unique_edges(st.faces, len(uv))
        strain = np.linalg.norm(np.diff(s0.vertices[e], axis=1)[:, 0], axis=1) / np.linalg.norm(
            np.diff(m0.vertices[e], axis=1)[:, 0], axis=1) - 1.0
        info["free_state"].update(membrane_strain_rms=float(np.sqrt(np.mean(strain ** 2))),
                                  membrane_strain_max=float(np.abs(strain).max()))
    if cond.clutter:
        case = add_clutter(case, cond.clutter, seed, design_name)
    info["build_seconds"] = time.perf_counter() - t0
    return case
