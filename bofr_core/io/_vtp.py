"""VTK XML PolyData (VTP) reader
=============================

Parsed here rather than by VTK, whose XML reader aborts the whole process on
a header declaring 2**31 points or cells. The XML part goes through Python's
expat (entity expansion is bounded); every array is decoded (ASCII, inline
base64 or appended raw/base64 data; no compression, zlib, LZMA or LZ4 blocks)
and its size checked against what its header and the piece's counts declare
before it is used: a count never makes us allocate more than the file holds
(after decompression, bounded by the block sizes the file declares).
"""
from __future__ import annotations

import base64
import binascii
import bisect
import lzma
import re
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError
from ._common import EXPORT_AGAIN, _Raw, _show
from ._vtk import _strips

_DTYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
           "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8"}
_COMPRESSORS = ("vtkZLibDataCompressor", "vtkLZMADataCompressor", "vtkLZ4DataCompressor")
_CELLS = ("Verts", "Lines", "Strips", "Polys")


class _File:
    """What every array of the file needs to be decoded: byte order, header type, compressor, appended data."""

    def __init__(self, p: Path, root: ET.Element, appended: Optional[bytes], encoding: str) -> None:
        self.p, self.appended, self.encoding, self._text = p, appended, encoding, None
        self._spans: list[tuple[int, int]] = []  # appended data used so far, (start, end)
        bo = {"LittleEndian": "<", "BigEndian": ">"}.get(root.get("byte_order", "LittleEndian"))
        header = {"UInt32": "u4", "UInt64": "u8"}.get(root.get("header_type", "UInt32"))
        self.compressor = root.get("compressor", "") or None
        if bo is None or header is None or self.compressor not in (None, *_COMPRESSORS):
            raise InputError(f"{p}: unsupported VTKFile byte_order, header_type or compressor "
                             f"('{_show(root.get('byte_order', ''))}', '{_show(root.get('header_type', ''))}', "
                             f"'{_show(self.compressor or '')}'); save it again with ParaView's defaults")
        self.bo, self.header = bo, np.dtype(bo + header)

    def fail(self, name: str, what: str) -> InputError:
        where = name if name == "Piece" else f"DataArray '{_show(name)}'"
        return InputError(f"{self.p}: {where}: {what}; {EXPORT_AGAIN}")

    def array(self, da: ET.Element, why: str, count: Optional[int] = None,
              counts: tuple[int, ...] = ()) -> Optional[np.ndarray]:
        """The flat values of a DataArray; None for types BOFR does not use (String, Bit).

        ``count``: the number of values it must hold (or one of ``counts``),
        checked against the sizes its header declares before decompressing;
        ``why``: where that number comes from (e.g. ``"NumberOfPoints=12"``).
        """
        name, vtype = da.get("Name", ""), da.get("type", "")
        if vtype in ("String", "Bit"):
            return None
        if vtype not in _DTYPES:
            raise self.fail(name, f"unsupported type '{_show(vtype)}'")
        dt = np.dtype(self.bo + _DTYPES[vtype])
        allowed = counts or (() if count is None else (count,))
        fmt = da.get("format", "ascii")
        if fmt == "ascii":
            toks = (da.text or "").split()
            if allowed and len(toks) not in allowed:
                raise self.fail(name, f"{len(toks)} values where {why} needs {allowed[0]}")
            try:
                a = np.array(toks, dtype=np.float64 if dt.kind == "f" else np.int64)
            except (ValueError, OverflowError):
                raise self.fail(name, "values that are not numbers") from None
            with np.errstate(over="ignore"):  # beyond float32: inf, refused later as such
                return a.astype(dt.newbyteorder("="))
        if fmt == "binary":
            raw = self._binary(name, _Reader(self, name, _b64_text(da.text), True), dt, allowed, why)
        elif fmt == "appended":
            if self.appended is None:
                raise self.fail(name, "format 'appended' but the file has no AppendedData section")
            off = _int_attr(self, da, "offset", name)
            if off > len(self.appended):
                raise self.fail(name, f"offset {off} beyond the {len(self.appended)} bytes of appended data")
            encoded = self.encoding == "base64"
            if encoded and self._text is None:  # the base64 characters, once for all arrays
                self._text = _b64_text(self.appended)
            src = memoryview(self._text if encoded else self.appended)[off:]
            take = _Reader(self, name, src, encoded)
            raw = self._binary(name, take, dt, allowed, why)
            self._claim(name, off, off + take.end)
        else:
            raise self.fail(name, f"unsupported format '{_show(fmt)}'")
        if len(raw) % dt.itemsize or (allowed and len(raw) // dt.itemsize not in allowed):
            raise self.fail(name, f"{len(raw)} bytes of data where {why} needs "
                                  f"{allowed[0] if allowed else '?'} values of {dt.itemsize} bytes")
        return np.frombuffer(raw, dt)

    def _claim(self, name: str, start: int, end: int) -> None:
        """Refuse appended data shared by two arrays: a few bytes decoded again and again
        (many arrays at one offset) would cost time and memory without bound."""
        i = bisect.bisect(self._spans, (start, end))
        if (i and self._spans[i - 1][1] > start) or (i < len(self._spans) and self._spans[i][0] < end):
            raise self.fail(name, f"appended data at offset {start} overlapping another array's")
        self._spans.insert(i, (start, end))

    def _binary(self, name: str, take: "_Reader", dt: np.dtype, allowed: tuple, why: str) -> bytes:
        """Header and data of one binary array (base64 text or raw bytes)."""
        hs, encoded = self.header.itemsize, take.encoded
        if self.compressor is None:
            nbytes = int(np.frombuffer(take.peek(hs), self.header, 1)[0])
            self._check_size(name, nbytes, dt, allowed, why)
            if encoded and not take.separate(hs):  # header and data in one base64 stream
                return take.peek(hs + nbytes)[hs:]
            take.skip(hs)
            return take.peek(nbytes)
        # Compressed: [blocks, block size, last block size, compressed sizes...], then the blocks.
        nb = int(np.frombuffer(take.peek(hs), self.header, 1)[0])
        if (3 + nb) * hs > take.available():
            raise self.fail(name, f"a header of {nb} compressed blocks, more than the file holds")
        head = np.frombuffer(take.peek((3 + nb) * hs), self.header).astype(np.int64)
        take.skip((3 + nb) * hs)
        bs, last, sizes = int(head[1]), int(head[2]), head[3:]
        usizes = [bs] * nb
        if nb and last:
            usizes[-1] = last
        self._check_size(name, sum(usizes), dt, allowed, why)
        if np.any(sizes < 0) or int(sizes.sum()) > take.available():
            raise self.fail(name, "compressed block sizes larger than the file")
        blocks, out, at = take.peek(int(sizes.sum())), [], 0
        for size, usize in zip(sizes.tolist(), usizes):
            out.append(self._uncompress(name, blocks[at:at + size], usize))
            at += size
        return b"".join(out)

    def _check_size(self, name: str, nbytes: int, dt: np.dtype, allowed: tuple, why: str) -> None:
        if nbytes < 0 or nbytes % dt.itemsize or (allowed and nbytes // dt.itemsize not in allowed):
            need = f"the {allowed[0]} values ({allowed[0] * dt.itemsize} bytes) {why} needs" if allowed else "its type"
            raise self.fail(name, f"its data header announces {nbytes} bytes, not {need} "
                                  "(a corrupt count or a corrupt data header)")

    def _uncompress(self, name: str, block: bytes, usize: int) -> bytes:
        """One block, never producing more than its declared ``usize`` bytes."""
        try:
            if self.compressor == "vtkZLibDataCompressor":
                d = zlib.decompressobj()
                out = d.decompress(block, usize)
            elif self.compressor == "vtkLZMADataCompressor":
                out = lzma.LZMADecompressor().decompress(block, usize)
            elif usize > 256 * len(block) + 64:  # beyond LZ4's largest ratio: corrupt sizes
                out = b""
            else:
                out = _lz4(block, usize)
        except (zlib.error, lzma.LZMAError, ValueError, EOFError):
            out = b""
        if len(out) != usize:
            raise self.fail(name, f"a compressed block that does not expand to its {usize} bytes")
        return out


class _Reader:
    """One array's binary data from a position on: raw bytes, or base64 text decoded as needed."""

    def __init__(self, f: _File, name: str, src, encoded: bool) -> None:
        self.f, self.name, self.src, self.encoded, self.at = f, name, src, encoded, 0
        self.end = 0  # how far the data read so far reach

    def _width(self, n: int) -> int:
        """Bytes or base64 characters that ``n`` bytes take."""
        return -(-n // 3) * 4 if self.encoded else n

    def available(self) -> int:
        left = len(self.src) - self.at
        return left * 3 // 4 if self.encoded else left

    def peek(self, n: int) -> bytes:
        """The next ``n`` bytes (decoded from one base64 stream if encoded), not consumed."""
        w = self._width(n)
        if self.at + w > len(self.src):
            raise self.f.fail(self.name, f"needs {n} bytes of data, beyond the end of the file")
        chunk = self.src[self.at:self.at + w]
        self.end = max(self.end, self.at + w)
        return _b64(self.f, self.name, chunk)[:n] if self.encoded else bytes(chunk)

    def skip(self, n: int) -> None:
        """Move past ``n`` bytes (a base64 stream of their own if encoded)."""
        self.at += self._width(n)

    def separate(self, n: int) -> bool:
        """True if the first ``n`` bytes were encoded as a base64 stream of their own (padded)."""
        w = self._width(n)
        return n % 3 != 0 and self.src[self.at + w - 1:self.at + w] == b"="


def _b64_text(text) -> bytes:
    """Base64 characters only (whitespace and the closing tag's text dropped)."""
    if text is None:
        return b""
    raw = text.encode("latin-1") if isinstance(text, str) else bytes(text)
    m = re.match(rb"[\sA-Za-z0-9+/=]*", raw)
    return re.sub(rb"\s+", b"", m.group())


def _b64(f: _File, name: str, chars: bytes) -> bytes:
    try:
        return base64.b64decode(chars, validate=True)
    except (binascii.Error, ValueError):
        raise f.fail(name, "invalid base64 data") from None


def _lz4(block: bytes, usize: int) -> bytes:
    """An LZ4 block through VTK's own (bounds-checked) decompressor."""
    from vtkmodules.vtkCommonCore import vtkLogger
    from vtkmodules.vtkIOCore import vtkLZ4DataCompressor

    dst = np.zeros(usize, np.uint8)
    verbosity = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    try:
        n = vtkLZ4DataCompressor().Uncompress(block, len(block), dst, usize) if block else 0
    finally:
        vtkLogger.SetStderrVerbosity(verbosity)
    return dst[:n].tobytes()


def _int_attr(f: _File, el: ET.Element, key: str, name: str, default: Optional[int] = None) -> int:
    s = el.get(key)
    if s is None and default is not None:
        return default
    try:
        v = int((s or "").strip())
    except ValueError:
        raise f.fail(name, f"{key}='{_show(s or '')}' is not a whole number") from None
    if v < 0:
        raise f.fail(name, f"{key}={v} is negative")
    return v


def _split(p: Path, data: bytes) -> tuple[ET.Element, Optional[bytes], str]:
    """The XML tree (without the appended data), the appended bytes after '_' and their encoding."""
    i = data.find(b"<AppendedData")
    appended, encoding, xml = None, "raw", data
    if i >= 0:
        j = data.find(b">", i)
        u = data.find(b"_", j)
        if j < 0 or u < 0:
            raise InputError(f"{p}: the AppendedData section has no '_' data marker; {EXPORT_AGAIN}")
        m = re.search(rb'encoding\s*=\s*"(\w+)"', data[i:j])
        encoding = m.group(1).decode() if m else "raw"
        if encoding not in ("raw", "base64"):
            raise InputError(f"{p}: unsupported AppendedData encoding '{_show(encoding)}'; {EXPORT_AGAIN}")
        appended, xml = data[u + 1:], data[:i] + b"</VTKFile>"
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as e:
        raise InputError(f"{p}: not a readable VTK XML file ({_show(str(e), 80)}); {EXPORT_AGAIN}") from None
    except RecursionError:  # pathological nesting
        raise InputError(f"{p}: XML nested too deeply to be a VTK file; {EXPORT_AGAIN}") from None
    if root.tag != "VTKFile":
        raise InputError(f"{p}: not a VTK XML file (the root element is '{_show(root.tag)}'); re-export it")
    kind = root.get("type", "")
    if kind != "PolyData":
        raise InputError(f"{p}: this is a VTK XML {_show(kind) or '(untyped)'} file, not PolyData; BOFR reads "
                         "surfaces: extract the surface (e.g. ParaView 'Extract Surface') and save it as .vtp")
    return root, appended, encoding


def _cells(f: _File, piece: ET.Element, key: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(counts, flat) of a piece's Verts/Lines/Strips/Polys, offsets checked against connectivity."""
    sec = piece.find(key)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if n == 0:
        return empty
    arrays = {} if sec is None else {da.get("Name"): da for da in sec.findall("DataArray")}
    if "offsets" not in arrays or "connectivity" not in arrays:
        raise InputError(f"{f.p}: the piece declares {n} {key} but has no offsets/connectivity arrays; "
                         f"{EXPORT_AGAIN}")
    off = f.array(arrays["offsets"], f"NumberOf{key}={n}", counts=(n, n + 1))
    if off is None or off.dtype.kind not in "iu":
        raise f.fail("offsets", "cell offsets must be integers")
    off = off.astype(np.int64)
    if len(off) == n:  # the usual form: the end of each cell
        off = np.r_[0, off]
    if off[0] != 0 or np.any(off[1:] < off[:-1]):  # compared, not subtracted: no overflow
        raise f.fail("offsets", f"{key} offsets that do not increase from 0")
    conn = f.array(arrays["connectivity"], f"the last {key} offset ({off[-1]})", count=int(off[-1]))
    if conn is None or conn.dtype.kind not in "iu":
        raise f.fail("connectivity", "cell connectivity must be integers")
    return np.diff(off), conn.astype(np.int64)


def _read_vtp(p: Path, data: bytes) -> _Raw:
    root, appended, encoding = _split(p, data)
    f = _File(p, root, appended, encoding)
    pd = root.find("PolyData")
    pieces = [] if pd is None else pd.findall("Piece")
    verts, polys, strips, data_arrays, ignored, base = [], [], [], [], 0, 0
    for piece in pieces:
        n = _int_attr(f, piece, "NumberOfPoints", "Piece", 0)
        pts_el = piece.find("Points/DataArray")
        if n and pts_el is None:
            raise InputError(f"{p}: a piece declares {n} points but has no Points array; {EXPORT_AGAIN}")
        if pts_el is not None and _int_attr(f, pts_el, "NumberOfComponents", "Points", 1) != 3:
            raise f.fail(pts_el.get("Name", "Points"), "points must have 3 components")
        pts = np.zeros(0) if n == 0 else f.array(pts_el, f"NumberOfPoints={n}", count=3 * n)
        if pts is None:
            raise f.fail("Points", "point coordinates must be numbers")
        verts.append(pts.astype(np.float64).reshape(-1, 3))
        counts = {key: _int_attr(f, piece, f"NumberOf{key}", "Piece", 0) for key in _CELLS}
        for key in _CELLS:
            c, flat = _cells(f, piece, key, counts[key])
            if key == "Polys":
                polys.append((c, flat + base))
            elif key == "Strips":
                strips.append((c, flat + base))
            else:
                ignored += len(c)
        data_arrays.append(_point_arrays(f, piece, n))
        base += n
    v = np.vstack(verts) if verts else np.zeros((0, 3))
    counts = np.concatenate([c for c, _ in polys]) if polys else np.zeros(0, np.int64)
    flat = np.concatenate([x for _, x in polys]) if polys else np.zeros(0, np.int64)
    sc, sf = _strips(np.concatenate([c for c, _ in strips]) if strips else np.zeros(0, np.int64),
                     np.concatenate([x for _, x in strips]) if strips else np.zeros(0, np.int64))
    # A point array of a multi-piece file is kept only if every piece has it.
    names = [k for k in data_arrays[0] if all(k in d for d in data_arrays)] if data_arrays else []
    point_data = {k: np.concatenate([d[k] for d in data_arrays]) for k in names}
    return _Raw("vtp", v, np.r_[counts, sc], np.r_[flat, sf], point_data, ignored)


def _point_arrays(f: _File, piece: ET.Element, n: int) -> dict:
    """Named numeric point arrays with 1 or 3 components, as float64 of shape (n,) or (n, 3)."""
    out = {}
    sec = piece.find("PointData")
    for da in [] if sec is None else sec.findall("DataArray"):
        name = da.get("Name", "")
        ncomp = _int_attr(f, da, "NumberOfComponents", name, 1)
        if not name or ncomp not in (1, 3):
            continue
        a = f.array(da, f"NumberOfPoints={n} x {ncomp} components", count=n * ncomp)
        if a is not None:
            out[name] = a.astype(np.float64).reshape((n,) if ncomp == 1 else (n, 3))
    return out
