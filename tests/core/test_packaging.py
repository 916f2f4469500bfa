"""Packaging: the wheel and the sdist carry the demo case and the icons, one version everywhere.

Builds the sdist, then the wheel from the unpacked sdist (what ``python -m
build`` does), with the setuptools of this environment and no network, on a
copy of the sources (a few seconds). The whole check (fresh venv, PyInstaller
bundle, GUI under Xvfb) is ``bash packaging/check.sh``.
"""
from __future__ import annotations

import configparser
import email
import shutil
import struct
import subprocess
import sys
import os
import tarfile
import zipfile
from pathlib import Path

import pytest

import bofr_core
from bofr_core.data import DEMO_FILES, demo_case

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("bofr_core", "bofr_report", "app")
ICON_SIZES = (16, 24, 32, 48, 64, 128, 256)  # as app.icons.ICON_SIZES (app is not imported in tests/core)
ICONS = ROOT / "app" / "icons"
NEEDED = ([f"bofr_core/data/demo/{n}" for n in DEMO_FILES]
          + [f"app/icons/bofr-inspect-{s}.png" for s in ICON_SIZES] + ["app/icons/bofr-inspect.svg"])

BUILD = """
import sys
from setuptools import build_meta
print(getattr(build_meta, sys.argv[1])(sys.argv[2]))
"""


def _hook(name: str, src: Path, out: Path) -> Path:
    res = subprocess.run([sys.executable, "-c", BUILD, name, str(out)], cwd=src, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, f"{name} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return out / res.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, Path]:
    """(sdist, wheel) of a copy of the package sources; the wheel is built from the sdist."""
    import setuptools

    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.fail(f"setuptools {setuptools.__version__} cannot build this pyproject.toml (licence expression): "
                    "setuptools>=77 is in the test extra, run scripts/setup.sh")
    tmp = tmp_path_factory.mktemp("pkg")
    src, out = tmp / "src", tmp / "dist"
    out.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in PACKAGES:
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    sdist = _hook("build_sdist", src, out)
    with tarfile.open(sdist) as tf:
        tf.extractall(tmp / "unpacked", filter="data")
    (unpacked,) = (tmp / "unpacked").iterdir()
    wheel = _hook("build_wheel", unpacked, out)
    return sdist, wheel


def test_wheel_holds_demo_and_icons(built):
    _, wheel = built
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        missing = [n for n in NEEDED if n not in names]
        assert not missing, f"the wheel lacks {missing}"
        for n in NEEDED:  # the very bytes of the source tree
            assert zf.read(n) == (ROOT / n).read_bytes(), n
        assert not [n for n in names if n.startswith(("tests/", "resources/", "benchmarks/")) or "__pycache__" in n]
        dist_info = next(n.split("/")[0] for n in names if n.endswith(".dist-info/METADATA"))
        meta = email.message_from_bytes(zf.read(f"{dist_info}/METADATA"))
        entry_points = zf.read(f"{dist_info}/entry_points.txt").decode()
    assert meta["Version"] == bofr_core.__version__
    assert meta["Requires-Python"] and meta["License-Expression"]
    assert meta["Description-Content-Type"] == "text/markdown" and "BOFR Inspect" in meta.get_payload()
    assert meta.get_all("Classifier") and "gui" in meta.get_all("Provides-Extra")
    assert "bofr = bofr_core.cli:main" in entry_points and "bofr-gui = app.main:main" in entry_points


def test_sdist_holds_demo_and_icons(built):
    sdist, _ = built
    with tarfile.open(sdist) as tf:
        names = {n.split("/", 1)[1] for n in tf.getnames() if "/" in n}
    assert not [n for n in NEEDED if n not in names]


def test_demo_case_is_package_data():
    d = demo_case()
    assert d.is_dir() and d.parent == Path(bofr_core.__file__).parent / "data"
    assert sorted(p.name for p in d.iterdir()) == sorted(DEMO_FILES)
    # no module looks for files above its package (the old resources/ next to the source tree)
    for name in PACKAGES:
        for py in (ROOT / name).rglob("*.py"):
            bad = [ln for ln in py.read_text().splitlines()
                   if "__file__" in ln and ("parents[" in ln or "resources" in ln)]
            assert not bad, f"{py}: {bad}"


def test_icon_pngs_have_their_sizes():
    for s in ICON_SIZES:
        head = (ICONS / f"bofr-inspect-{s}.png").read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        assert struct.unpack(">II", head[16:24]) == (s, s)
    assert (ICONS / "bofr-inspect.svg").read_text().lstrip().startswith("<svg")


def test_one_version_source(capsys):
    from bofr_core.cli import main

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in meta["project"] and "version" in meta["project"]["dynamic"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "bofr_core.__version__"}
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"bofr {bofr_core.__version__}"
    gui = subprocess.run([sys.executable, "-m", "app", "--version"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    assert gui.returncode == 0 and gui.stdout.strip() == f"bofr-gui {bofr_core.__version__}", gui.stderr


def test_desktop_entry_and_spec():
    entry = configparser.ConfigParser(interpolation=None)
    entry.optionxform = str
    entry.read(ROOT / "packaging" / "bofr-inspect.desktop")
    d = entry["Desktop Entry"]
    assert d["Type"] == "Application" and d["Exec"].split()[0] == "bofr-gui" and d["Icon"] == "bofr-inspect"
    spec = (ROOT / "packaging" / "bofr-inspect.spec").read_text()
    for name in ("entry_gui.py", "entry_cli.py", "bofr-inspect.desktop", "install-desktop.sh"):
        assert name in spec and (ROOT / "packaging" / name).is_file(), name
