"""report.html: parses, is self-contained, every embedded image decodes."""
from __future__ import annotations

import base64
import io
import json
from html.parser import HTMLParser

import pytest


class _Collector(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.imgs: list[dict] = []
        self.refs: list[str] = []
        self.tables: list[str] = []
        self.text: list[str] = []
        self.errors: list[str] = []

    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        if tag == "table":
            self.tables.append(a.get("id", ""))
        for k in ("src", "href"):
            if k in a:
                self.refs.append(a[k])
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unbalanced </{tag}> (open: {self.stack[-3:]})")
            return
        self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


@pytest.fixture(scope="module")
def page(report_case):
    html = report_case.paths["report_html"].read_text(encoding="utf-8")
    c = _Collector()
    c.feed(html)
    c.close()
    return html, c


def test_parses_balanced(page):
    html, c = page
    assert html.startswith("<!DOCTYPE html>")
    assert not c.errors
    assert not c.stack


def test_self_contained(page):
    html, c = page
    assert "<link" not in html and "<script" not in html and "@import" not in html
    assert all(r.startswith("data:image/png;base64,") or r.startswith("#") for r in c.refs), c.refs
    assert "<style>" in html


def test_every_image_decodes(page):
    _, c = page
    assert len(c.imgs) == 6
    for a in c.imgs:
        assert a.get("alt")
        raw = base64.b64decode(a["src"].split(",", 1)[1], validate=True)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        PIL = pytest.importorskip("PIL.Image")
        im = PIL.open(io.BytesIO(raw))
        im.load()  # full decode, not just the header
        assert im.size[0] >= 300 and im.size[1] >= 200


def test_content_matches_the_result(page, report_case):
    from bofr_report.tables import verdict

    _, c = page
    text = " ".join(c.text)
    doc = json.loads(report_case.paths["result"].read_text())
    v = verdict(report_case.insp)
    assert v.word in text and v.sentence in text
    assert {"table-summary", "table-holes", "table-contours", "table-regions", "table-registration",
            "table-inputs"} <= set(c.tables)
    for h in doc["holes"]:
        assert h["name"] in text and ", ".join(f"{x:.3f}" for x in h["nominal_center"]) in text
    for info in doc["inputs"].values():
        assert info["sha256"] in text
    assert "Test Operator" in text and "Demo skin A1" in text
    assert "mm" in text
