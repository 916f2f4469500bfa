"""Sheets
======

One sheet (nominal or manufactured) in its flat (u, v) domain: outline with
the contour-zone offsets, holes (shifted if manufactured), dents, and the
boundary samples the meshes are built on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .contour import normal_out, outline
from .designs import RAMP_MM, Design


@dataclass
class Boundary:
    """Boundary samples of the sheet in (u, v) with their curve parameters."""

    points: np.ndarray  # (b, 2)
    loop: np.ndarray  # (b,) 0 = outer contour, k = hole k-1
    seg: np.ndarray  # (b,) contour segment index (-1 on holes)
    s: np.ndarray  # (b,) arc length on the segment, or angle on a hole
    loops: list  # (start, count) per loop


class Sheet:
    """Contour, holes and defects of one sheet (nominal or manufactured) in (u, v)."""

    def __init__(self, design: Design, manufactured: bool) -> None:
        self.design = design
        self.manufactured = manufactured
        self.segs, self.side_seg = outline(design.corners, design.fillets, design.bulges)
        self.zones = []  # (zone spec, seg index, a, b)
        for z in design.zones:
            k = self.side_seg[z.side]
            L = self.segs[k].length
            a, b = z.f0 * L, z.f1 * L
            if a - RAMP_MM < 0 or b + RAMP_MM > L:
                raise RuntimeError(f"{design.name}: zone {z.zone} with its ramps leaves its edge (a design error)")
            self.zones.append((z, k, a, b))
        self.hole_centres = []
        for h in design.holes:
            c = np.asarray(h.centre, float)
            if manufactured:
                ang = np.deg2rad(h.angle_deg)
                c = c + 1e-3 * h.shift_um * np.array([np.cos(ang), np.sin(ang)])
            self.hole_centres.append(c)

    def offset(self, k: int, s: np.ndarray) -> np.ndarray:
        """Signed contour offset (mm) at arc length s of segment k, shape (len(s),)."""
        s = np.asarray(s, float)
        out = np.zeros(len(s))
        if not self.manufactured:
            return out
        for z, kk, a, b in self.zones:
            if kk == k:
                w = np.clip(np.minimum((s - (a - RAMP_MM)) / RAMP_MM, ((b + RAMP_MM) - s) / RAMP_MM), 0.0, 1.0)
                out += 1e-3 * z.offset_um * w
        return out

    def contour_point(self, k: int, s: np.ndarray) -> np.ndarray:
        """Contour point (defects applied if manufactured), shape (len(s), 2)."""
        seg = self.segs[k]
        return seg.point(s) + self.offset(k, s)[:, None] * normal_out(seg, s)

    def hole_point(self, j: int, ang: np.ndarray) -> np.ndarray:
        r = self.design.holes[j].radius
        return self.hole_centres[j] + r * np.c_[np.cos(ang), np.sin(ang)]

    def boundary(self, h: float) -> Boundary:
        """Sample the contour and holes with spacing about h (mm)."""
        pts, loop, seg, s, loops = [], [], [], [], []
        start = 0
        nseg = len(self.segs)
        rho = [sg.length / max(1, int(np.ceil(sg.length / sg.spacing(h) - 1e-9))) for sg in self.segs]
        for k, sg in enumerate(self.segs):
            if sg.kind == "arc":
                n = int(round(sg.length / rho[k]))
                sk = sg.length * np.arange(n) / n
            else:  # graded from finely sampled neighbouring arcs (Triangle may not split them: 'Y')
                sk = graded(sg.length, h, min(h, rho[k - 1]), min(h, rho[(k + 1) % nseg]))
            n = len(sk)
            pts.append(self.contour_point(k, sk))
            loop.append(np.zeros(n, int))
            seg.append(np.full(n, k))
            s.append(sk)
        cnt = sum(len(p) for p in pts)
        loops.append((0, cnt))
        start = cnt
        for j, hs in enumerate(self.design.holes):
            m = max(16, int(np.ceil(2 * np.pi * hs.radius / h - 1e-9)))
            ang = 2 * np.pi * np.arange(m) / m
            pts.append(self.hole_point(j, ang))
            loop.append(np.full(m, j + 1))
            seg.append(np.full(m, -1))
            s.append(ang)
            loops.append((start, m))
            start += m
        return Boundary(np.vstack(pts), np.concatenate(loop), np.concatenate(seg), np.concatenate(s), loops)

    def dent_height(self, uv: np.ndarray) -> np.ndarray:
        """Out-of-plane defect height along the sheet normal (mm), shape (n,)."""
        out = np.zeros(len(uv))
        if not self.manufactured:
            return out
        for d in self.design.dents:
            r = np.linalg.norm(uv - np.asarray(d.centre), axis=1)
            inside = r < d.radius
            out[inside] += 1e-3 * d.height_um * np.cos(0.5 * np.pi * r[inside] / d.radius) ** 2
        return out

    def area(self) -> float:
        """Exact area of the developed sheet, mm^2 (Green's theorem on a fine sampling)."""
        b = self.boundary(0.05)
        p = b.points[: b.loops[0][1]]
        a = 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
        return a - sum(np.pi * h.radius ** 2 for h in self.design.holes)


def graded(length: float, h: float, h0: float, h1: float, growth: float = 0.25) -> np.ndarray:
    """Sample positions in [0, length) whose spacing grows from h0 / h1 at the ends to h.

    The spacing function is min(h, h0 + growth * s, h1 + growth * (length - s))
    (a geometric progression of ratio ~1 + growth); positions are equally spaced
    in int ds / spacing.
    """
    x = np.linspace(0.0, length, 4001)
    sig = np.minimum(h, np.minimum(h0 + growth * x, h1 + growth * (length - x)))
    w = np.concatenate([[0.0], np.cumsum(0.5 * (1 / sig[1:] + 1 / sig[:-1]) * np.diff(x))])
    n = max(1, int(round(w[-1])))
    return np.interp(w[-1] * np.arange(n) / n, w, x)
