"""Alignment result
================

:class:`AlignmentResult`: the rigid transform that brings the scan onto the
CAD, how it was chosen (best fit or datums) and how well it fits.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from ..files import jsonable
from ._transforms import apply_transform


@dataclass
class AlignmentResult:
    """Outcome of :func:`align_rigid` (best fit) or :func:`align_datums`.

    Attributes
    ----------
    transform : ndarray, shape (4, 4)
        Homogeneous rigid transform in mm mapping scan vertices onto the CAD:
        ``x_cad = R @ x + t``.
    score : float
        Two-way robust score of the best-fit pose, mm (docs/align.md). For a
        datum alignment: that of the best fit which found the datums on the
        scan.
    runner_up_score : float or None
        Score of the best hypothesis at a *different* pose (refined like the
        winner when it is close); None when every hypothesis converged to the
        chosen pose.
    ambiguous : bool
        True when ``runner_up_score <= score * (1 + ambiguity_margin)``: the
        part is (nearly) symmetric and the choice is not trustworthy.
    runner_up_angle_deg : float or None
        Rotation angle between the chosen and the runner-up pose, degrees.
    hypotheses : list of dict
        Every hypothesis tried, in the order tried: ``index``; ``permutation``
        and ``signs`` (scan principal axis ``i`` -> ``signs[i]`` times CAD axis
        ``permutation[i]``); ``initial_scan_to_cad`` (one-way score term at
        the coarse pose) and ``final_scan_to_cad``; ``final_score`` (two-way,
        after ICP on the sample); ``tangential_mm`` and ``normal_median_mm``
        (the score's in-surface and normal parts); ``iterations``;
        ``transform`` (nested lists); ``chosen``; and for the refined ones
        ``refined_score`` and ``refine_iterations``.
    rms_mm, median_mm : float
        Area-weighted RMS and median distance of all aligned scan vertices to
        the CAD surface, mm (includes the free-state sag).
    method : str
        ``"best-fit"``, ``"none"`` (skipped), ``"holes"``, ``"3-2-1"`` or ``"rps"``.
    spec : str
        The alignment as the user gave it (``"holes:H1,H2"``, ``"rps:FILE.json"`` ...).
    datums : list of dict
        Datum alignments: one entry per datum feature (``name``, ``kind``,
        ``level``, ``cad_point`` and the aligned ``scan_point``, mm, CAD frame;
        ``directions``), see :func:`align_datums`.
    residuals : dict
        Datum alignments: what the datums leave unmatched (``max_mm``,
        ``rms_mm`` and per-datum figures), mm.
    best_fit_transform : ndarray, shape (4, 4), or None
        Datum alignments: the best fit that found the datums on the scan.
    """

    transform: np.ndarray
    score: float
    runner_up_score: Optional[float]
    ambiguous: bool
    runner_up_angle_deg: Optional[float]
    hypotheses: list[dict] = field(default_factory=list)
    rms_mm: float = float("nan")
    median_mm: float = float("nan")
    method: str = "best-fit"
    spec: str = "best-fit"
    datums: list[dict] = field(default_factory=list)
    residuals: dict[str, Any] = field(default_factory=dict)
    best_fit_transform: Optional[np.ndarray] = None

    @classmethod
    def identity(cls) -> "AlignmentResult":
        """The result of skipping the pre-alignment (``--no-align``): the identity."""
        return cls(np.eye(4), float("nan"), None, False, None, [{"skipped": True}], method="none", spec="none")

    @property
    def rotation(self) -> np.ndarray:
        """Rotation part ``R``, shape (3, 3)."""
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """Translation part ``t``, shape (3,), mm."""
        return self.transform[:3, 3]

    @property
    def score_ratio(self) -> Optional[float]:
        """``runner_up_score / score`` (>= 1 by construction up to rounding), or None."""
        if self.runner_up_score is None:
            return None
        return float(self.runner_up_score / self.score) if self.score > 0 else float("inf")

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map scan-frame points onto the CAD.

        Parameters
        ----------
        points : ndarray, shape (k, 3)

        Returns
        -------
        ndarray, shape (k, 3)
        """
        return apply_transform(self.transform, points)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (plain Python types, transform as nested lists)."""
        return {
            "method": self.method,
            "spec": self.spec,
            "transform": self.transform.tolist(),
            "score": float(self.score),
            "runner_up_score": None if self.runner_up_score is None else float(self.runner_up_score),
            "score_ratio": self.score_ratio,
            "ambiguous": bool(self.ambiguous),
            "runner_up_angle_deg": None if self.runner_up_angle_deg is None else float(self.runner_up_angle_deg),
            "rms_mm": float(self.rms_mm),
            "median_mm": float(self.median_mm),
            "hypotheses": [jsonable(h) for h in self.hypotheses],
            "datums": [jsonable(d) for d in self.datums],
            "residuals": jsonable(self.residuals),
            "best_fit_transform": None if self.best_fit_transform is None else self.best_fit_transform.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AlignmentResult":
        """Inverse of :meth:`to_dict` (also reads result files written before datum alignment)."""

        def f(v: Any) -> float:
            return float("nan") if v is None else float(v)

        hyps = list(d.get("hypotheses", []))
        method = d.get("method") or ("none" if hyps == [{"skipped": True}] else "best-fit")
        bft = d.get("best_fit_transform")
        return cls(
            transform=np.asarray(d["transform"], dtype=np.float64), score=f(d.get("score")),
            runner_up_score=d.get("runner_up_score"), ambiguous=bool(d.get("ambiguous", False)),
            runner_up_angle_deg=d.get("runner_up_angle_deg"), hypotheses=hyps,
            rms_mm=f(d.get("rms_mm")), median_mm=f(d.get("median_mm")),
            method=method, spec=d.get("spec") or method, datums=list(d.get("datums", [])),
            residuals=dict(d.get("residuals", {})),
            best_fit_transform=None if bft is None else np.asarray(bft, dtype=np.float64),
        )
