"""Colour scale
============

The one deviation colour scale that the GUI and the report both draw with
(no Qt, no plotting: numpy only). A :class:`ColourScale` maps signed
deviations (mm) to RGB: ``n_bands`` equal bands over ``[low, high]`` (or a
continuous ramp of :data:`CONTINUOUS_LEVELS` levels), special colours below
and above the range and for excluded (NaN) vertices. Presets:
:func:`tolerance_scale` (eight bands over +-tolerance, green inside the
+-tolerance/2 zone: the report's scale) and :func:`surface_scale` (range from
the measured deviations, so the surface's shape can be seen).

Renderers build their lookup table from :meth:`ColourScale.table`; value ->
index follows VTK's ``vtkLookupTable`` arithmetic, so :meth:`colours` is the
colour a VTK actor shows for a value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from ..errors import InputError

RGB = tuple[int, int, int]

PRESETS = ("tolerance", "surface")
"""Preset names (``"custom"`` is a scale whose range or step the user set)."""

CONTINUOUS_LEVELS = 256
"""Colour levels of a continuous scale (as a VTK lookup table)."""

MAX_BANDS = 64
"""Most bands a banded scale may have (a legend stays readable)."""


def hex_to_rgb(h: str) -> RGB:
    """``"#1f4fd1"`` -> ``(31, 79, 209)``."""
    s = h.lstrip("#")
    if len(s) != 6:
        raise InputError(f"colour {h!r}: write it as #rrggbb")
    return int(s[0:2], 16), int(s[2:4], 16), int(s[4:6], 16)


def rgb_to_hex(c: Sequence[int]) -> str:
    """``(31, 79, 209)`` -> ``"#1f4fd1"``."""
    return "#" + "".join(f"{int(x):02x}" for x in c)


def _palette(*hexes: str) -> tuple[RGB, ...]:
    return tuple(hex_to_rgb(h) for h in hexes)


#: Band colours of the tolerance preset, -tol to +tol in tol/4 steps: blues
#: below, greens inside the zone +-tol/2, yellow and orange above.
TOLERANCE_PALETTE = _palette("#1f4fd1", "#45b4ef", "#52c28c", "#2b9e3e", "#2b9e3e", "#9acd32", "#ffd21f",
                             "#ff8c1a")
#: Band colours of the surface preset's ten bands (a spectrum, the two
#: greens either side of zero).
SURFACE_PALETTE = _palette("#1f4fd1", "#3a86e8", "#45b4ef", "#6fd3c2", "#2b9e3e", "#7cc242", "#ffe135",
                           "#ffb21f", "#ff7a1a", "#e8481c")
TOLERANCE_BELOW, TOLERANCE_ABOVE = hex_to_rgb("#141f6e"), hex_to_rgb("#d62728")
SURFACE_BELOW, SURFACE_ABOVE = hex_to_rgb("#3f007d"), hex_to_rgb("#c51b7d")
EXCLUDED = hex_to_rgb("#9e9e9e")

#: Steps of a "nice" band width, times a power of ten.
_NICE = (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)


def nice_step(x: float) -> float:
    """The smallest 'nice' number (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k) >= ``x`` > 0."""
    if not (math.isfinite(x) and x > 0):
        raise InputError(f"a colour scale step must be a positive number of mm, got {x}")
    e = math.floor(math.log10(x))
    for m in _NICE:
        s = m * 10.0**e
        if s >= x * (1 - 1e-12):
            return float(f"{s:.12g}")  # 0.006, not 0.006000000000000001
    return 10.0 ** (e + 1)


@dataclass(frozen=True)
class ColourScale:
    """A deviation colour scale (mm -> RGB).

    Attributes
    ----------
    low, high : float
        The range, mm (``low < high``; need not be symmetric).
    n_bands : int
        Equal bands over the range; 0 is a continuous scale.
    palette : tuple of RGB
        Ramp anchors, evenly placed over the range (anchor ``j`` of ``K`` at
        the fraction ``(j + 0.5) / K``, linear in between, flat past the
        ends): with ``n_bands == K`` band ``j`` has colour ``palette[j]``.
    below, above : RGB
        Colours of values below ``low`` / above ``high``.
    excluded : RGB
        Colour of excluded vertices (NaN deviation).
    preset : str
        ``"tolerance"``, ``"surface"`` or ``"custom"``.
    """

    low: float
    high: float
    n_bands: int = 8
    palette: tuple[RGB, ...] = TOLERANCE_PALETTE
    below: RGB = TOLERANCE_BELOW
    above: RGB = TOLERANCE_ABOVE
    excluded: RGB = EXCLUDED
    preset: str = "custom"
    _table: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lo, hi, n = float(self.low), float(self.high), int(self.n_bands)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"colour scale range [{self.low}, {self.high}] mm: give two finite numbers, LOW < HIGH")
        if not (0 <= n <= MAX_BANDS):
            raise InputError(f"colour scale: {n} bands; use 1 to {MAX_BANDS} bands (or a continuous scale)")
        if len(self.palette) < 1:
            raise InputError("colour scale: the palette needs at least one colour")
        object.__setattr__(self, "low", lo)
        object.__setattr__(self, "high", hi)
        object.__setattr__(self, "n_bands", n)
        for name in ("below", "above", "excluded"):
            object.__setattr__(self, name, _rgb(getattr(self, name)))
        object.__setattr__(self, "palette", tuple(_rgb(c) for c in self.palette))
        k = self.n_levels
        t = (np.arange(k) + 0.5) / k
        object.__setattr__(self, "_table", ramp(self.palette, t))

    # ------------------------------------------------------------------ shape
    @property
    def banded(self) -> bool:
        """Bands (True) or a continuous ramp (False)."""
        return self.n_bands > 0

    @property
    def n_levels(self) -> int:
        """Entries of the colour table: the bands, or :data:`CONTINUOUS_LEVELS`."""
        return self.n_bands if self.banded else CONTINUOUS_LEVELS

    @property
    def step(self) -> Optional[float]:
        """Band width, mm (None when continuous)."""
        return (self.high - self.low) / self.n_bands if self.banded else None

    def edges(self) -> np.ndarray:
        """Band edges, shape (n_bands + 1,), mm (for a continuous scale: 11 ticks)."""
        n = self.n_bands if self.banded else 10
        return self.low + (self.high - self.low) * np.arange(n + 1) / n

    def table(self) -> np.ndarray:
        """The colour table, shape (n_levels, 3) uint8, lowest first."""
        return self._table.copy()

    # ------------------------------------------------------------------ mapping
    def index(self, values: Any) -> np.ndarray:
        """Table index per value: -1 below the range, ``n_levels`` above, -2 NaN.

        As ``vtkLookupTable``: ``floor((v - low) * n / (high - low))``, the
        top value ``high`` in the last level.
        """
        v = np.asarray(values, dtype=np.float64)
        n = self.n_levels
        with np.errstate(invalid="ignore"):
            f = (v - self.low) * (n / (self.high - self.low))
            idx = np.clip(np.floor(np.nan_to_num(f, nan=0.0, posinf=n, neginf=-1)), -1, n - 1).astype(np.int64)
            idx = np.where(v < self.low, -1, np.where(v > self.high, n, idx))
        return np.where(np.isnan(v), -2, idx)

    def colours(self, values: Any) -> np.ndarray:
        """RGB of each value, shape (..., 3) uint8 (``values`` mm, any shape)."""
        idx = self.index(values)
        lut = np.vstack([self._table, np.array([self.above, self.excluded, self.below], dtype=np.uint8)])
        # -1 -> below (last row), -2 -> excluded, n -> above
        n = self.n_levels
        pos = np.where(idx == -1, n + 2, np.where(idx == -2, n + 1, idx))
        return lut[pos]

    def hex_colours(self, values: Any) -> list[str]:
        """``#rrggbb`` of each value (a 1-D sequence)."""
        return [rgb_to_hex(c) for c in self.colours(np.ravel(values))]

    def bands(self) -> list[dict[str, Any]]:
        """The legend, lowest first: ``{"low", "high", "colour"}`` per band
        (continuous: per tick interval, coloured at its middle), then the
        ``below`` and ``above`` entries (``low``/``high`` None outside)."""
        e = self.edges()
        mids = 0.5 * (e[:-1] + e[1:])
        out = [{"low": float(a), "high": float(b), "colour": tuple(int(x) for x in c)}
               for a, b, c in zip(e[:-1], e[1:], self.colours(mids))]
        return ([{"low": None, "high": self.low, "colour": self.below}] + out
                + [{"low": self.high, "high": None, "colour": self.above}])

    def label_count(self, most: int = 13) -> int:
        """Labels of a scalar bar that fall on band edges (at most ``most``)."""
        n = self.n_bands if self.banded else 10
        for d in range(min(n, most - 1), 0, -1):
            if n % d == 0:
                return d + 1
        return 2

    def label_format(self) -> str:
        """printf format of legend labels: signed, enough decimals for the band width (3 to 6)."""
        step = self.step or (self.high - self.low) / 10.0
        return f"%+.{min(max(3, 1 - math.floor(math.log10(step))), 6)}f"

    # ------------------------------------------------------------------ changes and JSON
    def with_range(self, low: float, high: float) -> "ColourScale":
        """The same scale over another range (a custom scale)."""
        return replace(self, low=low, high=high, preset="custom")

    def with_bands(self, n_bands: int) -> "ColourScale":
        """The same range in ``n_bands`` bands (0: continuous)."""
        return replace(self, n_bands=n_bands, preset="custom")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (mm; colours as [r, g, b] 0-255)."""
        return {
            "units": "mm", "preset": self.preset, "low": self.low, "high": self.high,
            "banded": self.banded, "n_bands": self.n_bands, "step": self.step,
            "palette": [list(c) for c in self.palette], "below": list(self.below), "above": list(self.above),
            "excluded": list(self.excluded),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ColourScale":
        """Inverse of :meth:`to_dict` (colours may also be ``#rrggbb``).

        Raises InputError naming what is missing or wrong.
        """
        try:
            lo, hi = float(d["low"]), float(d["high"])
            if "n_bands" in d:
                n = int(d["n_bands"])
            else:
                n = bands_for_step(lo, hi, d.get("step"))
            kw: dict[str, Any] = {}
            for k in ("below", "above", "excluded"):
                if d.get(k) is not None:
                    kw[k] = _rgb(d[k])
            if d.get("palette"):
                kw["palette"] = tuple(_rgb(c) for c in d["palette"])
            return cls(lo, hi, n, preset=str(d.get("preset", "custom")), **kw)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"colour scale {dict(d)!r}: cannot be read ({exc}); it needs low, high and "
                             "n_bands or step, mm") from None


def fill_lookup_table(lut: Any, scale: ColourScale) -> Any:
    """Make a ``vtkLookupTable`` (or ``pyvista.LookupTable``) draw ``scale``:
    its table, range, below/above and NaN colours (returned, for chaining).

    The one recipe both renderers use, so that an actor's colour of a value
    is :meth:`ColourScale.colours` of it (no VTK import here: ``lut`` is the
    caller's).
    """
    t = scale.table()
    lut.SetNumberOfTableValues(len(t))
    for i, c in enumerate(t.tolist()):
        lut.SetTableValue(i, c[0] / 255.0, c[1] / 255.0, c[2] / 255.0, 1.0)
    lut.SetTableRange(scale.low, scale.high)
    lut.SetBelowRangeColor(*(x / 255.0 for x in scale.below), 1.0)
    lut.SetAboveRangeColor(*(x / 255.0 for x in scale.above), 1.0)
    lut.SetNanColor(*(x / 255.0 for x in scale.excluded), 1.0)
    lut.SetUseBelowRangeColor(True)
    lut.SetUseAboveRangeColor(True)
    lut.BuildSpecialColors()  # the below/above/NaN entries live past the table's end
    return lut


def _rgb(c: Any) -> RGB:
    if isinstance(c, str):
        return hex_to_rgb(c)
    t = tuple(int(x) for x in c)
    if len(t) != 3 or not all(0 <= x <= 255 for x in t):
        raise InputError(f"colour {c!r}: give [r, g, b] with 0-255 values or #rrggbb")
    return t  # type: ignore[return-value]


def ramp(palette: Sequence[RGB], t: Any) -> np.ndarray:
    """Colours of the palette ramp at fractions ``t`` in [0, 1], shape (..., 3) uint8.

    Anchor ``j`` of ``K`` sits at ``(j + 0.5) / K``; linear in between, flat
    past the first and last anchors.
    """
    p = np.asarray(palette, dtype=np.float64).reshape(-1, 3)
    k = len(p)
    x = np.clip(np.asarray(t, dtype=np.float64) * k - 0.5, 0.0, k - 1.0)
    j = np.minimum(np.floor(x).astype(np.int64), max(k - 2, 0))
    w = (x - j)[..., None] if k > 1 else np.zeros(x.shape + (1,))
    c = p[j] * (1.0 - w) + p[np.minimum(j + 1, k - 1)] * w
    return np.rint(c).astype(np.uint8)


def bands_for_step(low: float, high: float, step: Optional[float]) -> int:
    """Number of bands of width about ``step`` over ``[low, high]``: the
    nearest whole number (so the bands fill the range exactly); 0 (continuous)
    when ``step`` is None or 0.

    Raises InputError for a negative step or more than :data:`MAX_BANDS` bands.
    """
    if step is None or float(step) == 0.0:
        return 0
    s = float(step)
    if not (math.isfinite(s) and s > 0):
        raise InputError(f"--scale-step {step}: give a positive band width in mm (0 for a continuous scale)")
    n = max(1, int(round((float(high) - float(low)) / s)))
    if n > MAX_BANDS:
        raise InputError(f"--scale-step {s:g} mm makes {n} bands over [{low:g}, {high:g}] mm: "
                         f"use a step of at least {(float(high) - float(low)) / MAX_BANDS:.3g} mm")
    return n


# =========================================================================== presets
def tolerance_scale(tolerance: float) -> ColourScale:
    """The report's scale: eight bands of ``tolerance / 4`` over
    ``[-tolerance, +tolerance]`` (``tolerance`` the profile tolerance range,
    mm, so the four green bands are the zone ``+-tolerance / 2``)."""
    t = float(tolerance)
    if not (math.isfinite(t) and t > 0):
        raise InputError(f"tolerance {tolerance}: a colour scale needs a positive tolerance in mm")
    return ColourScale(-t, t, len(TOLERANCE_PALETTE), preset="tolerance")


def surface_scale(deviation: Any, *, percentile: float = 98.0, half_bands: int = 5) -> ColourScale:
    """A scale that shows the surface's shape: symmetric about zero, ``2 *
    half_bands`` bands of a nice width covering the ``percentile`` of
    ``|deviation|`` (robust to the few vertices of real defects, which take
    the below/above colours).

    Parameters
    ----------
    deviation : ndarray, shape (n,)
        Signed deviations, mm (NaN ignored).
    percentile : float
        Of ``|deviation|``, in (0, 100].
    half_bands : int
        Bands on each side of zero.
    """
    d = np.abs(np.asarray(deviation, dtype=np.float64))
    d = d[np.isfinite(d)]
    reach = float(np.percentile(d, percentile)) if d.size else 0.0
    step = nice_step(max(reach, 1e-4) / half_bands)
    r = step * half_bands
    return ColourScale(-r, r, 2 * half_bands, palette=SURFACE_PALETTE, below=SURFACE_BELOW, above=SURFACE_ABOVE,
                       preset="surface")


SPEC_KEYS = ("preset", "low", "high", "step")


def normalise_spec(spec: Optional[Mapping[str, Any]]) -> dict[str, Any]:
    """A checked scale request ``{"preset", "low", "high", "step"}`` (what the
    CLI's ``--scale``, ``--scale-range``, ``--scale-step`` and the GUI's editor
    set; None values mean "from the preset"; step 0 is continuous).

    Raises InputError naming the bad entry.
    """
    s = dict(spec or {})
    unknown = set(s) - set(SPEC_KEYS)
    if unknown:
        raise InputError(f"colour scale settings {sorted(unknown)} are not known: use {', '.join(SPEC_KEYS)}")
    preset = s.get("preset") or "tolerance"
    if preset not in PRESETS:
        raise InputError(f"--scale {preset!r}: choose one of {', '.join(PRESETS)}")
    out: dict[str, Any] = {"preset": preset, "low": None, "high": None, "step": None}
    lo, hi = s.get("low"), s.get("high")
    if (lo is None) != (hi is None):
        raise InputError("--scale-range: give both LOW and HIGH (mm)")
    if lo is not None:
        lo, hi = float(lo), float(hi)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError(f"--scale-range {lo:g} {hi:g}: give LOW < HIGH, in mm")
        out["low"], out["high"] = lo, hi
    if s.get("step") is not None:
        st = float(s["step"])
        if not (math.isfinite(st) and st >= 0):
            raise InputError(f"--scale-step {s['step']}: give a band width >= 0 mm (0: continuous)")
        out["step"] = st
    return out


def scale_from_spec(spec: Optional[Mapping[str, Any]], *, tolerance: float,
                    deviation: Optional[np.ndarray] = None) -> ColourScale:
    """The scale a request asks for (see :func:`normalise_spec`).

    The preset gives the range and bands (``surface`` needs ``deviation``);
    ``low``/``high`` replace the range, keeping the preset's band width where
    it fills the new range with whole bands (else 10 bands); ``step`` sets
    the band width (the nearest whole number of bands; 0 is continuous).
    """
    s = normalise_spec(spec)
    if s["preset"] == "surface":
        if deviation is None:
            raise InputError("the surface colour scale needs the measured deviations")
        base = surface_scale(np.asarray(deviation, dtype=np.float64))
    else:
        base = tolerance_scale(tolerance)
    if s["low"] is None and s["step"] is None:
        return base
    lo = base.low if s["low"] is None else s["low"]
    hi = base.high if s["high"] is None else s["high"]
    if s["step"] is not None:
        n = bands_for_step(lo, hi, s["step"])
    else:
        k = (hi - lo) / base.step
        n = int(round(k)) if abs(k - round(k)) < 1e-6 and 1 <= round(k) <= MAX_BANDS else 10
    return replace(base, low=lo, high=hi, n_bands=n, preset="custom")


__all__ = [
    "ColourScale", "PRESETS", "CONTINUOUS_LEVELS", "MAX_BANDS", "TOLERANCE_PALETTE", "SURFACE_PALETTE",
    "tolerance_scale", "surface_scale", "scale_from_spec", "normalise_spec", "bands_for_step", "nice_step",
    "ramp", "hex_to_rgb", "rgb_to_hex", "fill_lookup_table",
]
