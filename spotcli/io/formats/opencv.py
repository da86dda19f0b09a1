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


def _decode(path: str) -> Plane:
    import cv2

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
