"""Scan conditions
===============

How a virtual part is scanned, beyond the clean single sheet of the paper's
cases: clutter (support bars, a table, a piece touching the part), occluded
patches, uneven density and point-cloud output (:class:`ScanConditions`),
and the named real-scan cases built from them (:data:`REAL_CASES`). What each
condition imitates: docs/synthetic.md, "Scans as real parts are scanned".
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional, Sequence

from ..errors import InputError
from .designs import CASES

CLUTTER_KINDS: tuple[str, ...] = ("bars", "table", "touching")
"""``bars``: two support bars under the part, separate pieces 10 mm below it (about 9 % of the vertices);
``table``: the table plane around the part; ``touching``: a tab joined to the part's outer edge."""

POINT_OUTPUTS: tuple[str, ...] = ("ply", "xyz")
"""Point-cloud outputs: a PLY with vertices and no faces, or ``x y z`` text lines."""


@dataclass(frozen=True)
class ScanConditions:
    """How the part is scanned (all off: the paper's clean scan).

    Attributes
    ----------
    clutter : tuple of str
        Pieces that are not the part, from :data:`CLUTTER_KINDS`.
    occlusions : int
        Patches missing from the scan; the first ``occlusions // 2`` cut the
        outer edge. They keep clear of holes, dents and contour zones.
    uneven : bool
        Half of the part (the low-``u`` half of the sheet) at twice the density.
    points : str or None
        Write the scan as a point cloud (:data:`POINT_OUTPUTS`) instead of a mesh.
    """

    clutter: tuple[str, ...] = ()
    occlusions: int = 0
    uneven: bool = False
    points: Optional[str] = None

    def __post_init__(self) -> None:
        bad = [c for c in self.clutter if c not in CLUTTER_KINDS]
        if bad:
            raise InputError(f"--clutter {','.join(bad)}: unknown clutter; choose from {', '.join(CLUTTER_KINDS)}")
        if len(set(self.clutter)) != len(self.clutter):
            raise InputError(f"--clutter {','.join(self.clutter)}: each kind at most once")
        if not (0 <= int(self.occlusions) <= 12):
            raise InputError(f"--occlusions must be between 0 and 12, got {self.occlusions}")
        if self.points is not None and self.points not in POINT_OUTPUTS:
            raise InputError(f"--points {self.points}: choose {' or '.join(POINT_OUTPUTS)}")

    @property
    def active(self) -> bool:
        """Whether any condition is on (a case without any is built exactly as before)."""
        return bool(self.clutter or self.occlusions or self.uneven or self.points)

    def to_dict(self) -> dict:
        """JSON-ready copy."""
        d = asdict(self)
        d["clutter"] = list(self.clutter)
        return d


REAL_CASES: dict[str, tuple[str, ScanConditions]] = {
    # flat panel, 18 mm sag, 4 occluded patches (two cut the outer edge), half at twice the density
    "R1": ("R", ScanConditions(occlusions=4, uneven=True)),
    # the same scan with the two support bars captured as separate pieces
    "R2": ("R", ScanConditions(clutter=("bars",), occlusions=4, uneven=True)),
    # the same scan with the table plane and a tab touching the outer edge
    "R3": ("R", ScanConditions(clutter=("table", "touching"), occlusions=4, uneven=True)),
    # R1 as a point cloud (PLY with vertices and no faces)
    "R4": ("R", ScanConditions(occlusions=4, uneven=True, points="ply")),
    # R2 (with the bars) as x y z text
    "R5": ("R", ScanConditions(clutter=("bars",), occlusions=4, uneven=True, points="xyz")),
    # doubly curved skins (R 2500 mm), free state an elastic deformation: sphere, saddle
    "S1": ("S1", ScanConditions()),
    "S2": ("S2", ScanConditions()),
}
"""Named real-scan cases: name -> (design, conditions). All R cases share one part (same mesh and noise)."""

ALL_CASES: tuple[str, ...] = CASES + tuple(REAL_CASES)
"""Every case name :func:`~.assembly.make_case` builds."""


def resolve_case(name: str) -> tuple[str, ScanConditions]:
    """The design and default conditions of case ``name`` (InputError for an unknown name)."""
    if name in CASES:
        return name, ScanConditions()
    if name in REAL_CASES:
        return REAL_CASES[name]
    raise InputError(f"unknown case {name!r}; choose one of {', '.join(ALL_CASES)}")


def conditions_from_options(base: ScanConditions, clutter: Optional[str] = None, occlusions: Optional[int] = None,
                            uneven: Optional[bool] = None, points: Optional[str] = None) -> ScanConditions:
    """``base`` with the options given (None keeps the base's); ``clutter`` is comma-separated or ``none``."""
    kinds: Sequence[str] = base.clutter
    if clutter is not None:
        kinds = () if clutter.strip().lower() in ("", "none") else tuple(k.strip() for k in clutter.split(","))
    return ScanConditions(
        clutter=tuple(kinds),
        occlusions=base.occlusions if occlusions is None else int(occlusions),
        uneven=base.uneven if uneven is None else bool(uneven),
        points=base.points if points is None else (None if points == "none" else points),
    )
