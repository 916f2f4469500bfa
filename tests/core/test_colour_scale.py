"""The one deviation colour scale (bofr_core.measure.colour_scale): presets,
value -> RGB as a VTK lookup table maps it, requests, JSON."""
import json

import numpy as np
import pytest
from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkLookupTable

from bofr_core.errors import InputError
from bofr_core.files import to_json
from bofr_core.measure.colour_scale import (
    CONTINUOUS_LEVELS, ColourScale, fill_lookup_table, hex_to_rgb, nice_step, rgb_to_hex, scale_from_spec,
    surface_scale, tolerance_scale,
)

#: The report's bands before the scale moved to the core (render.BAND_COLORS and its extremes).
REPORT_BANDS = ("#1f4fd1", "#45b4ef", "#52c28c", "#2b9e3e", "#2b9e3e", "#9acd32", "#ffd21f", "#ff8c1a")


def test_tolerance_preset_is_the_former_report_scale():
    s = tolerance_scale(0.8)
    assert s.preset == "tolerance" and s.banded and s.n_bands == 8
    assert np.allclose(s.edges(), np.arange(-4, 5) * 0.2)
    assert [rgb_to_hex(c) for c in s.table()] == list(REPORT_BANDS)
    assert rgb_to_hex(s.below) == "#141f6e" and rgb_to_hex(s.above) == "#d62728"
    # the zone +-tol/2 is green, in-zone values far from its edges too
    assert s.hex_colours([-0.39, -0.1, 0.0, 0.1, 0.39]) == ["#52c28c", "#2b9e3e", "#2b9e3e", "#2b9e3e", "#9acd32"]


def test_colours_below_above_excluded_and_edges():
    s = ColourScale(-0.1, 0.3, 4)
    c = s.colours([-0.2, -0.1, 0.0, 0.1999, 0.3, 0.31, np.nan])
    t = s.table()
    assert np.array_equal(c, np.array([s.below, t[0], t[1], t[2], t[3], s.above, s.excluded], dtype=np.uint8))
    assert s.colours(np.zeros((2, 3))).shape == (2, 3, 3)


@pytest.mark.parametrize("scale", [tolerance_scale(1.0), ColourScale(-0.013, 0.029, 7), ColourScale(-1, 2, 0),
                                   surface_scale(np.random.default_rng(1).normal(0, 0.01, 500))])
def test_colours_are_what_a_vtk_lookup_table_draws(scale):
    """fill_lookup_table is what both renderers use: an actor's colour of a
    value is ColourScale.colours of it, at band edges and one ulp off them too."""
    e = scale.edges()
    v = np.r_[np.random.default_rng(0).uniform(scale.low - 1, scale.high + 1, 5000), e, np.nextafter(e, 9),
              np.nextafter(e, -9), np.nan]
    lut = fill_lookup_table(vtkLookupTable(), scale)
    drawn = vtk_to_numpy(lut.MapScalars(numpy_to_vtk(v, deep=True), 0, -1))[:, :3]
    assert np.array_equal(drawn, scale.colours(v))


def test_surface_preset_follows_the_measured_deviations():
    rng = np.random.default_rng(0)
    dev = np.r_[rng.normal(0.0, 0.012, 4000), np.full(40, 0.4)]  # 1 % of the vertices in a 0.4 mm dent
    s = surface_scale(dev)
    assert s.preset == "surface" and s.n_bands == 10 and s.low == -s.high
    p98 = np.percentile(np.abs(dev), 98)
    assert p98 <= s.high < 1.5 * p98  # the noise fills the scale ...
    assert s.step == nice_step(s.step)
    assert (s.colours(np.full(1, 0.4)) == s.above).all()  # ... and the dent takes the above colour
    # the same deviations on the tolerance scale: one green colour
    t = tolerance_scale(1.0)
    assert len({tuple(c) for c in t.colours(dev[:4000])}) <= 2


def test_nice_steps():
    assert [nice_step(x) for x in (0.006, 0.0061, 0.011, 0.9, 7e-5)] == [0.006, 0.008, 0.012, 1.0, 8e-5]


def test_requests_from_the_cli_and_the_gui():
    dev = np.random.default_rng(0).normal(0, 0.01, 1000)
    assert scale_from_spec(None, tolerance=1.0) == tolerance_scale(1.0)
    r = scale_from_spec({"low": -0.5, "high": 0.25}, tolerance=1.0)  # keeps the tol/4 step: 3 bands
    assert (r.low, r.high, r.n_bands, r.preset) == (-0.5, 0.25, 3, "custom")
    assert scale_from_spec({"low": -0.1, "high": 0.13}, tolerance=1.0).n_bands == 10
    s = scale_from_spec({"preset": "surface", "step": 0.004}, tolerance=1.0, deviation=dev)
    base = surface_scale(dev)
    assert (s.low, s.high) == (base.low, base.high) and s.step == pytest.approx((s.high - s.low) / s.n_bands)
    assert abs(s.step - 0.004) <= 0.5 * s.step
    c = scale_from_spec({"step": 0}, tolerance=1.0)
    assert not c.banded and c.n_levels == CONTINUOUS_LEVELS and len(c.table()) == CONTINUOUS_LEVELS
    for bad, word in (({"preset": "rainbow"}, "--scale"), ({"low": 1, "high": 0}, "--scale-range"),
                      ({"low": 1}, "--scale-range"), ({"step": -1}, "--scale-step"),
                      ({"step": 1e-4}, "--scale-step"), ({"colour": 1}, "not known")):
        with pytest.raises(InputError, match=word):
            scale_from_spec(bad, tolerance=1.0, deviation=dev)
    with pytest.raises(InputError, match="deviations"):
        scale_from_spec({"preset": "surface"}, tolerance=1.0)


def test_json_round_trip_and_legend():
    s = surface_scale(np.linspace(-0.02, 0.02, 100))
    d = json.loads(to_json(s.to_dict()))
    assert d["units"] == "mm" and d["n_bands"] == 10 and d["step"] == pytest.approx(s.step)
    assert ColourScale.from_dict(d) == s
    d["below"] = "#000000"
    del d["n_bands"]
    back = ColourScale.from_dict(d)
    assert back.below == (0, 0, 0) and back.n_bands == 10
    with pytest.raises(InputError, match="low"):
        ColourScale.from_dict({"high": 1})
    legend = s.bands()
    assert len(legend) == s.n_bands + 2
    assert legend[0]["low"] is None and legend[0]["colour"] == s.below and legend[-1]["colour"] == s.above
    assert [b["colour"] for b in legend[1:-1]] == [tuple(c) for c in s.table()]
    assert hex_to_rgb(rgb_to_hex((1, 2, 255))) == (1, 2, 255)
    with pytest.raises(InputError):
        ColourScale(0.0, 0.0)
