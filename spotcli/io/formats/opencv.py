"""Single images OpenCV decodes: PNG, PGM/PPM/PNM, BMP, JPEG (and the fallback).

One frame per file, counted without decoding. A PNM's ``maxval`` sets the full
scale and bit depth (a 12-bit PGM saturates at 4095). Colour -> grey (BT.601),
a grey+alpha image keeps its grey channel. Files of unknown type whose content
no other format claims are tried here too, as before.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator

import numpy as np

from spotcli.io.formats.base import (
    COLOUR_NOTICE,
    Opened,
    Plane,
    ReadError,
    check_dtype,
    int_full_scale,
    quiet_cv2,
    to_grey,
)

NAME = "opencv"
LABEL = "PNG/PGM/PPM/PNM/BMP/JPEG"
EXTENSIONS = (".png", ".pgm", ".ppm", ".pnm", ".bmp", ".jpg", ".jpeg")
BAD_MAGIC = None  # decode by content whatever the name

_PNM_HEADER = re.compile(
    rb"^P([1-6])\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s+"
    rb"(?:#[^\n]*\n\s*)*(\d+)"
)


def sniff(head: bytes, name: str) -> bool:
    return (
        head.startswith(b"\x89PNG\r\n\x1a\n")
        or head[:3] == b"\xff\xd8\xff"
        or (head[:2] == b"BM" and len(head) >= 26)
        or re.match(rb"P[1-6]\s", head[:3]) is not None
    )


def _maxval(path: str) -> int | None:
    try:
        with open(path, "rb") as fh:
            m = _PNM_HEADER.match(fh.read(512))
    except OSError:
        return None
    return int(m.group(4)) if m and m.group(1) in (b"2", b"3", b"5", b"6") else None


def _png_problem(data: bytes) -> str | None:
    """Walk the PNG chunks (PNG spec sec. 5.3: length, type, data, CRC) to IEND.

    Only a file that starts like a PNG (an IHDR chunk) and whose valid chunks run
    past its end is called truncated; other garbage is left to the decoder."""
    pos, n = 8, len(data)
    if data[12:16] != b"IHDR":
        return None
    while pos + 8 <= n:
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        if not kind.isalpha() or length > 2**31 - 1:
            return f"corrupt PNG file (invalid chunk at byte {pos} of {n})"
        pos += 12 + length
        if pos > n:
            break
        if kind == b"IEND":
            return None
    return f"truncated PNG file (no IEND chunk in its {n} bytes)"


def _jpeg_problem(data: bytes) -> str | None:
    """Walk the JPEG markers (ITU-T T.81 annex B) to the end-of-image marker.

    Segments with a length field are skipped by it (so an EXIF thumbnail's EOI
    does not count); after a start-of-scan the entropy-coded data runs to the
    next marker that is not a stuffed ``FF00``, a restart ``FFD0..D7`` or fill.
    Running out of data is a truncated file (unless the file still ends with an
    EOI: then its structure is broken); a reserved marker code (``FF02..FFBF``,
    which no encoder writes) is corrupt data.
    """
    n = len(data)
    buf = np.frombuffer(data, np.uint8)
    pos = 2

    def broken(at: int) -> str:
        if data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
            return f"corrupt JPEG file (marker structure broken at byte {at} of {n})"
        return f"truncated JPEG file (no end-of-image marker in its {n} bytes)"

    while True:
        while pos + 1 < n and data[pos] == 0xFF and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos + 2 > n or data[pos] != 0xFF:
            return broken(pos)
        marker = data[pos + 1]
        if marker == 0xD9:
            return None
        if 0x02 <= marker <= 0xBF or marker == 0x00:
            return f"corrupt JPEG data (invalid marker 0xFF{marker:02X} at byte {pos} of {n})"
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if pos + 4 > n:
            return broken(pos)
        start, pos = pos, pos + 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
        if pos > n:
            return broken(start)
        if marker == 0xDA:  # scan data: find the next real marker
            ff = np.flatnonzero(buf[pos:-1] == 0xFF) + pos
            nxt = buf[ff + 1]
            real = ff[(nxt != 0x00) & ((nxt < 0xD0) | (nxt > 0xD7)) & (nxt != 0xFF)]
            if real.size == 0:
                return broken(n)
            pos = int(real[0])


def _structure_problem(path: str) -> str | None:
    """A truncated or corrupt PNG or JPEG, found before decoding: libpng/libjpeg
    would print to the C stderr and (JPEG) hand back a half-grey frame."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError:
        return None  # imread reports it
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return _png_problem(data)
    if data[:3] == b"\xff\xd8\xff":
        return _jpeg_problem(data)
    return None


def _decode(path: str) -> Plane:
    import cv2

    problem = _structure_problem(path)
    if problem:
        raise ReadError(problem)
    with quiet_cv2(cv2):
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    ext = os.path.splitext(path)[1].lower() or "(no extension)"
    if img is None:
        raise ReadError(f"cannot decode {ext} image (unsupported format or corrupt file)")
    check_dtype(img.dtype)
    dtype = img.dtype
    notice = None
    if img.ndim == 3 and img.shape[2] in (1, 2):
        img = img[..., 0]  # grey (+ alpha)
    elif img.ndim == 3:
        img = to_grey(img, "BGR")
        notice = COLOUR_NOTICE
    if img.ndim != 2:
        raise ReadError(f"unsupported image shape {img.shape}")
    bits = dtype.itemsize * 8
    full = int_full_scale(dtype) if dtype.kind in "ui" else np.inf
    if ext in (".pgm", ".ppm", ".pnm"):
        maxval = _maxval(path)
        if maxval:
            full, bits = float(maxval), int(maxval).bit_length()
    return Plane(0, img, full, {"dtype": str(dtype), "bit_depth": bits}, notice)


def load(path: str, hdu=None) -> Opened:
    def planes(start: int = 0) -> Iterator[Plane]:
        if start == 0:
            yield _decode(path)

    return Opened(1, planes)
