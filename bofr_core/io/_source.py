"""Reading a file's bytes safely, and telling formats apart
========================================================

:func:`_read_bytes` refuses anything but a regular file *before* opening it
(a FIFO would block forever, ``/dev/zero`` never ends), and re-checks the
opened descriptor, so that swapping the file in between changes nothing.
:func:`_sniff` names the format the content is, whatever the extension says.
"""
from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Optional

from ..errors import InputError
from ._common import MAX_FILE_BYTES
from ._stl import _is_binary_stl

#: Human names of the formats, as used in messages.
FORMAT_NAMES = {"stl": "STL", "ply": "PLY", "off": "OFF", "obj": "OBJ", "vtk": "legacy VTK",
                "vtp": "VTK XML PolyData"}
EXTENSIONS = {"stl": ".stl", "ply": ".ply", "off": ".off", "obj": ".obj", "vtk": ".vtk", "vtp": ".vtp"}

#: Files that are not meshes at all: (magic at the start, what it is, what to do).
_NOT_MESHES = ((b"ISO-10303-21", "a STEP CAD file", "export the surface as STL or PLY from the CAD program"),
               (b"\x1f\x8b", "a gzip-compressed file", "decompress it first"),
               (b"PK\x03\x04", "a zip archive (or a 3MF/office file)", "extract or export the mesh first"),
               (b"glTF", "a binary glTF file", "convert it to PLY or STL first"),
               (b"%PDF", "a PDF document", "choose the mesh file itself"),
               (b"\x89PNG", "a PNG image", "choose the mesh file itself"),
               (b"<!DOCTYPE html", "a web page (a failed download?)", "download the mesh again"),
               (b"<html", "a web page (a failed download?)", "download the mesh again"))
_OBJ_KEYS = {b"v", b"vn", b"vt", b"vp", b"f", b"o", b"g", b"s", b"l", b"p", b"mtllib", b"usemtl"}


def _describe(mode: int) -> str:
    for test, what in ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def _stat(p: Path) -> os.stat_result:
    """``os.stat`` (following links) with every failure an InputError."""
    try:
        return os.stat(p)
    except FileNotFoundError:
        raise InputError(f"{p}: file not found; check the path and the file name") from None
    except NotADirectoryError:
        raise InputError(f"{p}: file not found (a part of the path is a file, not a folder); "
                         "check the path") from None
    except OSError as e:  # permissions on a parent folder, link loops, names too long
        raise InputError(f"{p}: cannot read the file ({e.strerror}); check the path and its permissions") from None


def _check_regular(p: Path, st: os.stat_result) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{p}: is a folder, not a mesh file; choose a file inside it")
    if not stat.S_ISREG(st.st_mode):
        link = f" (a link to {os.path.realpath(p)})" if os.path.islink(p) else ""
        raise InputError(f"{p}: is {_describe(st.st_mode)}{link}, not a regular file; BOFR reads mesh "
                         "files only: save the data to a file first")
    if st.st_size > MAX_FILE_BYTES:
        raise InputError(f"{p}: the file is {st.st_size / 2 ** 30:.1f} GiB, more than BOFR reads "
                         f"({MAX_FILE_BYTES / 2 ** 30:.0f} GiB); decimate the mesh first "
                         "(e.g. MeshLab's Quadric Edge Collapse)")


def _read_bytes(p: Path, st: os.stat_result) -> bytes:
    """The whole content of a regular file (``st`` from :func:`_stat`, already checked)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(p, flags)
    except OSError as e:
        raise InputError(f"{p}: cannot read the file ({e.strerror}); check its permissions") from e
    try:
        st = os.fstat(fd)  # what was opened, if the path changed since it was checked
        _check_regular(p, st)
        chunks, left = [], st.st_size
        while left > 0:
            b = os.read(fd, min(left, 1 << 24))
            if not b:
                break
            chunks.append(b)
            left -= len(b)
        return b"".join(chunks)
    except OSError as e:
        raise InputError(f"{p}: cannot read the file ({e.strerror}); check the disk and copy it again") from e
    finally:
        os.close(fd)


def _sniff(data: bytes) -> Optional[str]:
    """The mesh format the content is (``"ply"``, ``"stl"`` ...), ``"!<i>"`` for the i-th
    known non-mesh format, ``"vtkxml:<type>"`` for other VTK XML files, or None if unsure."""
    head = data[:4096]
    if re.match(rb"ply\r?\n", head):
        return "ply"
    if head.startswith(b"# vtk DataFile"):
        return "vtk"
    m = re.search(rb'<VTKFile\b[^>]*\btype\s*=\s*"(\w+)"', head)
    if m:
        return "vtp" if m.group(1) == b"PolyData" else "vtkxml:" + m.group(1).decode()
    for i, (magic, _, _) in enumerate(_NOT_MESHES):
        if head.lstrip()[:len(magic)] == magic:
            return f"!{i}"
    if _is_binary_stl(data):
        return "stl"
    words = _first_words(head)
    if words and re.fullmatch(rb"[A-Z]*OFF", words[0]):
        return "off"
    if words and words[0].lower() == b"solid" and re.search(rb"\bfacet\b|\bendsolid\b", head):
        return "stl"
    if words and words[0] in _OBJ_KEYS:
        return "obj"
    return None


def _first_words(head: bytes) -> list[bytes]:
    """The words of the first line that is not blank or a '#' comment."""
    for line in head.split(b"\n"):
        words = line.split(b"#", 1)[0].split()
        if words:
            return words
    return []


def _not_a_mesh(p: Path, found: str) -> InputError:
    """The refusal for content that is known not to be a mesh BOFR reads."""
    if found.startswith("vtkxml:"):
        kind = found.split(":", 1)[1]
        return InputError(f"{p}: this is a VTK XML {kind} file, not PolyData; BOFR reads surfaces: extract "
                          "the surface (e.g. ParaView 'Extract Surface') and save it as .vtp")
    _, what, fix = _NOT_MESHES[int(found[1:])]
    return InputError(f"{p}: this is {what}, not a mesh file; {fix}")
