"""The io format registry: each input format in one module.

A format module owns its ``EXTENSIONS`` (what a folder scan picks up), its
``sniff(head, name)`` (magic bytes), and ``load(path, hdu) -> Opened`` (the
header-only frame count and a lazy plane reader); optionally a faster
``quick_count(path, hdu) -> int | None`` for :func:`spotcli.io.frame_counts`. To add a format, write the
module and list it in :data:`FORMATS` (sniffing order; the OpenCV image
reader is last and also the fallback for unknown names).

========  ====================================  =============================
format    extensions                            frames
========  ====================================  =============================
fits      .fits .fit .fts (.gz) .fz             2-D image or 3-D cube, --hdu
tiff      .tif .tiff                            pages / ImageJ stack
npy       .npy                                  2-D, or 3-D (frames, h, w)
video     .avi .mp4 .mkv                        frames in order, fps
opencv    .png .pgm .ppm .pnm .bmp .jpg .jpeg   one
array     (numpy array given to the library)    2-D, or 3-D (frames, h, w)
========  ====================================  =============================
"""

from __future__ import annotations

import errno
import os

from spotcli.io.formats import array, fits, npy, opencv, tiff, video
from spotcli.io.formats.array import ArraySource
from spotcli.io.formats.base import Opened, Plane, ReadError

#: Formats in sniffing order; opencv last (it is also the fallback).
FORMATS = (fits, tiff, npy, video, opencv)

#: Extensions a folder scan picks up (case-insensitive).
IMAGE_EXTENSIONS = tuple(e for f in FORMATS for e in f.EXTENSIONS)

__all__ = [
    "FORMATS",
    "IMAGE_EXTENSIONS",
    "ArraySource",
    "Opened",
    "Plane",
    "ReadError",
    "describe",
    "detect",
    "is_image_name",
    "open_source",
    "quick_count",
]


def is_image_name(name: str) -> bool:
    return os.fspath(name).lower().endswith(IMAGE_EXTENSIONS)


def describe() -> str:
    """'FITS, TIFF, ...' for messages."""
    return ", ".join(f.LABEL for f in FORMATS)


def _head(path: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except IsADirectoryError:
        raise ReadError("is a folder, not an image file") from None
    except FileNotFoundError:
        if os.path.islink(path):
            raise ReadError(
                f"dangling symlink (its target {os.readlink(path)} does not exist)"
            ) from None
        raise ReadError("no such file") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ReadError("symlink loop (too many levels of symbolic links)") from None
        raise ReadError(f"cannot open file ({exc.strerror or exc})") from None
    if not head:
        raise ReadError("empty file (0 bytes)")
    return head


def detect(path: str):
    """The format module of ``path``: by magic bytes, else by extension, else OpenCV.

    Raises :class:`ReadError` for an unreadable path, or a file whose name
    claims a format with a signature (FITS, TIFF, .npy) its content lacks.
    """
    head = _head(path)
    name = path.lower()
    for fmt in FORMATS:
        if fmt.sniff(head, name):
            return fmt
    for fmt in FORMATS:
        if name.endswith(fmt.EXTENSIONS):
            if fmt.BAD_MAGIC:
                raise ReadError(fmt.BAD_MAGIC)
            return fmt
    return opencv


def quick_count(source, hdu=None) -> int | None:
    """A format's fast header-only count (``quick_count`` in its module), or ``None``
    when it has none or cannot tell (then :func:`open_source` counts)."""
    if isinstance(source, ArraySource):
        return None
    path = os.fspath(source)
    try:
        fmt = detect(path)
    except ReadError:
        return None
    fast = getattr(fmt, "quick_count", None)
    return fast(path, hdu) if fast is not None else None


def open_source(source, hdu=None) -> Opened:
    """Open a path or :class:`ArraySource`; raises :class:`ReadError`."""
    if isinstance(source, ArraySource):
        return array.load(source, hdu)
    path = os.fspath(source)
    return detect(path).load(path, hdu)
