# -*- mode: python ; coding: utf-8 -*-
"""PyInstaller spec of the BOFR Inspect desktop bundle
===================================================

One self-contained folder, ``dist/bofr-inspect/``, with two executables that
share one Python runtime and one set of libraries: ``bofr-gui`` (the desktop
application) and ``bofr`` (the command line). Build it in an environment
where BOFR Inspect is *installed* (``pip install "bofr_inspect-*.whl[all]"
pyinstaller``), not from the source tree, so that the bundle holds exactly
what the wheel ships::

    pyinstaller --noconfirm --distpath dist --workpath build/pyinstaller packaging/bofr-inspect.spec

What goes in, beyond what PyInstaller's import analysis finds:

* every module of ``bofr_core``, ``bofr_report`` and ``app`` (some are
  imported lazily, by name);
* their package data: the demo case (``bofr_core/data/demo``) and the icons
  (``app/icons``), found at run time with ``importlib.resources``;
* Qt's platform plugins (xcb on Linux), VTK, NOMAD (``PyNomad``),
  fast-simplification's and gmsh's native libraries: collected by the hooks of PyInstaller and
  pyinstaller-hooks-contrib, which know each platform's layout.

The spec is written for Linux, Windows and macOS alike: the icon format, the
console flag and the macOS ``.app`` wrapper follow ``sys.platform``. On Linux
the folder also gets ``share/applications/bofr-inspect.desktop``,
``share/icons/hicolor/*/apps/bofr-inspect.{png,svg}`` and ``install.sh``.
"""
import shutil
import sys
from pathlib import Path

from PyInstaller.utils.hooks import collect_data_files, collect_submodules

NAME = "bofr-inspect"
HERE = Path(SPECPATH)  # noqa: F821 - defined by PyInstaller
WIN, MAC = sys.platform.startswith("win"), sys.platform == "darwin"

import app.icons  # noqa: E402 - the installed package: the icons the bundle will carry

ICONS = Path(app.icons.__file__).parent
ICON = str(ICONS / ("bofr-inspect.ico" if WIN else "bofr-inspect-256.png"))  # macOS: converted to .icns (Pillow)

ENTRIES = {"bofr-gui": HERE / "entry_gui.py", "bofr": HERE / "entry_cli.py"}

hiddenimports = collect_submodules("bofr_core") + collect_submodules("bofr_report") + collect_submodules("app")
datas = collect_data_files("bofr_core") + collect_data_files("app")

a = Analysis(  # noqa: F821
    [str(p) for p in ENTRIES.values()],
    pathex=[],
    binaries=[],
    datas=datas,
    hiddenimports=hiddenimports,
    hookspath=[],
    runtime_hooks=[],
    # Never used by the application; some are pulled in by optional imports of its dependencies.
    # numba's TBB and OpenMP threading layers (for parallel=True, which the CPD tiles do not use:
    # they release the GIL and run in the E-step's own threads); tbbpool links libtbb, which no
    # wheel provides.
    excludes=["tkinter", "_tkinter", "IPython", "jupyter", "notebook", "pytest", "hypothesis", "trame",
              "PyQt5", "PyQt6", "PySide2", "numba.np.ufunc.tbbpool", "numba.np.ufunc.omppool"],
    noarchive=False,
)
pyz = PYZ(a.pure)  # noqa: F821

# One analysis serves both programs (half the build time): a.scripts holds the
# bootstrap and runtime-hook scripts, then our two entry scripts by their stem;
# each executable gets the shared part and its own entry script.
stems = {p.stem: name for name, p in ENTRIES.items()}
shared = [s for s in a.scripts if s[0] not in stems]
exes = []
for stem, name in stems.items():
    exes.append(EXE(  # noqa: F821
        pyz,
        shared + [s for s in a.scripts if s[0] == stem],
        [],
        exclude_binaries=True,
        name=name,
        debug=False,
        strip=False,
        upx=False,  # UPX breaks Qt and VTK libraries
        console=(name == "bofr"),  # Windows: no console window for the GUI
        icon=ICON,
        argv_emulation=False,
    ))

coll = COLLECT(*exes, a.binaries, a.datas, strip=False, upx=False, name=NAME)  # noqa: F821

if MAC:
    BUNDLE(coll, name="BOFR Inspect.app", icon=ICON, bundle_identifier="org.bofr.inspect",  # noqa: F821
           info_plist={"NSHighResolutionCapable": True})
elif not WIN:
    # Desktop integration next to the executables (see install.sh).
    out = Path(DISTPATH) / NAME  # noqa: F821
    (out / "share" / "applications").mkdir(parents=True, exist_ok=True)
    shutil.copy2(HERE / "bofr-inspect.desktop", out / "share" / "applications")
    for png in ICONS.glob("bofr-inspect-*.png"):
        size = png.stem.rsplit("-", 1)[1]
        dest = out / "share" / "icons" / "hicolor" / f"{size}x{size}" / "apps"
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copy2(png, dest / "bofr-inspect.png")
    (out / "share" / "icons" / "hicolor" / "scalable" / "apps").mkdir(parents=True, exist_ok=True)
    shutil.copy2(ICONS / "bofr-inspect.svg", out / "share" / "icons" / "hicolor" / "scalable" / "apps")
    shutil.copy2(HERE / "install-desktop.sh", out / "install.sh")
    (out / "install.sh").chmod(0o755)
