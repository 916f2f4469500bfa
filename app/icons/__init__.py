"""Application icon
================

The BOFR Inspect icon set (``bofr-inspect.svg`` and PNGs of 16..256 px, drawn
by ``packaging/make_icons.py``) ships inside the package and is found with
:mod:`importlib.resources`, as in a wheel or a frozen bundle.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["ICON_NAME", "ICON_SIZES", "icon_files", "app_icon"]

ICON_NAME = "bofr-inspect"
#: Pixel sizes of the bundled PNGs.
ICON_SIZES = (16, 24, 32, 48, 64, 128, 256)


def icon_files() -> dict[int, Path]:
    """The bundled PNGs by pixel size.

    Raises
    ------
    FileNotFoundError
        If the installation lacks one of them (a broken install).
    """
    root = files(__name__)
    out = {}
    for s in ICON_SIZES:
        t = root / f"{ICON_NAME}-{s}.png"
        if not t.is_file():
            raise FileNotFoundError(f"the icon {t.name} is missing from the installed package app.icons ({root}): "
                                    "reinstall BOFR Inspect")
        out[s] = Path(str(t))  # installed and frozen packages live on the file system
    return out


def app_icon():
    """A :class:`PySide6.QtGui.QIcon` holding every bundled size (needs a QGuiApplication)."""
    from PySide6.QtGui import QIcon

    icon = QIcon()
    for path in icon_files().values():
        icon.addFile(str(path))
    return icon
