"""Draw the BOFR Inspect icon set
===============================

Writes ``app/icons/``: the scalable icon ``bofr-inspect.svg``, PNGs of
16..256 px rendered from it with Qt's SVG renderer, and a multi-size
``bofr-inspect.ico`` for a Windows build. The picture: an orange sagging
free-state scan, white arrows that take it back, and the white flat nominal
below, on a dark blue tile. The 16 and 24 px sizes are drawn from a bolder
variant without arrows (thin strokes turn to grey noise at that size).

The output is committed; run again only to change the design (the PNGs are
byte-stable for a given Qt version)::

    .venv/bin/python packaging/make_icons.py
"""
from __future__ import annotations

import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "app" / "icons"
NAME = "bofr-inspect"
SIZES = (16, 24, 32, 48, 64, 128, 256)
SMALL = 24  # sizes up to this one use the simplified drawing

BLUE, ORANGE, WHITE, ARROW = "#1f4e79", "#f39c12", "#ffffff", "#9fd3ff"


def svg(small: bool = False) -> str:
    """The icon as SVG text, on a 256 x 256 canvas."""
    w = 30 if small else 18  # stroke width of the scan and the nominal
    parts = [
        '<svg xmlns="http://www.w3.org/2000/svg" width="256" height="256" viewBox="0 0 256 256">',
        '  <title>BOFR Inspect</title>',
        f'  <rect x="8" y="8" width="240" height="240" rx="44" ry="44" fill="{BLUE}"/>',
        # free-state scan: a sheet sagging under gravity (quadratic, deepest in the middle)
        f'  <path d="M 44 64 Q 128 176 212 64" fill="none" stroke="{ORANGE}" stroke-width="{w}" '
        'stroke-linecap="round"/>',
        # nominal CAD: the flat part
        f'  <line x1="44" y1="196" x2="212" y2="196" stroke="{WHITE}" stroke-width="{w}" stroke-linecap="round"/>',
    ]
    if not small:
        # the registration takes the scan back onto the nominal
        for x, y0 in ((84, 110), (128, 134), (172, 110)):
            y1 = 170
            parts.append(f'  <line x1="{x}" y1="{y0}" x2="{x}" y2="{y1 - 12}" stroke="{ARROW}" stroke-width="8" '
                         'stroke-linecap="round"/>')
            parts.append(f'  <path d="M {x - 12} {y1 - 16} L {x} {y1} L {x + 12} {y1 - 16} Z" fill="{ARROW}" '
                         f'stroke="{ARROW}" stroke-width="4" stroke-linejoin="round"/>')
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def render(svg_text: str, size: int, path: Path) -> None:
    """Rasterise ``svg_text`` to a ``size`` x ``size`` PNG with antialiasing."""
    from PySide6.QtCore import QByteArray, QRectF, Qt
    from PySide6.QtGui import QImage, QPainter
    from PySide6.QtSvg import QSvgRenderer

    img = QImage(size, size, QImage.Format.Format_ARGB32)
    img.fill(Qt.GlobalColor.transparent)
    painter = QPainter(img)
    painter.setRenderHint(QPainter.RenderHint.Antialiasing)
    QSvgRenderer(QByteArray(svg_text.encode())).render(painter, QRectF(0, 0, size, size))
    painter.end()
    if not img.save(str(path), "PNG"):
        raise OSError(f"could not write {path}")


def main() -> int:
    from PySide6.QtGui import QGuiApplication

    app = QGuiApplication.instance() or QGuiApplication(["make_icons", "-platform", "offscreen"])  # noqa: F841
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{NAME}.svg").write_text(svg())
    pngs = []
    for s in SIZES:
        p = OUT / f"{NAME}-{s}.png"
        render(svg(small=s <= SMALL), s, p)
        pngs.append(p)
    try:  # Windows icon; Pillow comes with matplotlib
        from PIL import Image

        big = Image.open(OUT / f"{NAME}-256.png")
        big.save(OUT / f"{NAME}.ico", sizes=[(s, s) for s in SIZES if s <= 256],
                 append_images=[Image.open(p) for p in pngs[:-1]])
    except ImportError:
        print("Pillow is missing: no .ico written", file=sys.stderr)
    print(f"wrote {OUT}: {NAME}.svg, {len(pngs)} PNGs ({', '.join(map(str, SIZES))} px), {NAME}.ico")
    return 0


if __name__ == "__main__":
    sys.exit(main())
