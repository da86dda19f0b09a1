"""What every format module shares: the plane it yields, its error, grey conversion.

A format module (``spotcli/io/formats/<name>.py``) defines ``NAME``, ``LABEL``,
``EXTENSIONS``, ``sniff(head, name) -> bool`` (magic bytes) and
``load(path, hdu) -> Opened``: the header-only frame count plus a lazy plane
reader. Colour to grey uses the ITU-R BT.601 luma weights
``Y = 0.299 R + 0.587 G + 0.114 B`` (OpenCV's ``cvtColor``, PIL's ``convert("L")``),
in float64 without rounding; an alpha channel is ignored.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from spotcli.errors import one_line

#: BT.601 luma weights for R, G, B.
GREY_WEIGHTS = (0.299, 0.587, 0.114)
COLOUR_NOTICE = "colour image converted to grey (Y = 0.299 R + 0.587 G + 0.114 B, alpha ignored)"


class ReadError(Exception):
    """One-line reason why a file (or a plane of it) cannot be read.

    ``count`` is the number of frames its header announces when the header
    could be read (the skipped file then consumes that many frame indices).
    """

    def __init__(self, problem: str, count: int | None = None):
        self.problem = one_line(problem)
        self.count = count
        super().__init__(self.problem)


@dataclass
class Plane:
    """One 2-D plane as read, before --invert."""

    index: int  #: frame_in_file
    data: np.ndarray  #: 2-D, native dtype or float64 (scaled FITS, colour converted)
    full_scale: float  #: saturation / invert full scale; inf for float data
    meta: dict = field(default_factory=dict)
    notice: str | None = None  #: one-time notice (e.g. colour converted)
    finite: bool = False  #: every value is finite by construction (see Frame.finite)
    ordinary: bool = False  #: every value an integer below 2**60 in magnitude (Frame.ordinary)


@dataclass
class Opened:
    """An opened input: its header-only frame count and a lazy plane reader.

    ``planes(start)`` yields the planes from ``frame_in_file = start`` on;
    ``close()`` releases the file.
    """

    count: int
    planes: Callable[[int], Iterator[Plane]]
    close: Callable[[], None] = lambda: None


def int_full_scale(dtype: np.dtype, bits: int | None = None) -> float:
    """Largest value of an integer dtype, or of ``bits`` bits when fewer."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return 1.0
    if dtype.kind not in "ui":
        return np.inf
    top = float(np.iinfo(dtype).max)
    if bits and bits < dtype.itemsize * 8:
        top = float(2 ** (bits - (1 if dtype.kind == "i" else 0)) - 1)
    return top


def check_dtype(dtype: np.dtype) -> None:
    if np.dtype(dtype).kind not in "uifb":
        raise ReadError(f"unsupported data type {np.dtype(dtype)}")


def to_grey(rgb: np.ndarray, order: str = "RGB") -> np.ndarray:
    """(h, w, >=3) colour (channel ``order`` 'RGB' or 'BGR', alpha ignored) -> float64 grey."""
    wr, wg, wb = GREY_WEIGHTS
    c = rgb.astype(np.float64, copy=False)
    r, g, b = (
        (c[..., 0], c[..., 1], c[..., 2]) if order == "RGB" else (c[..., 2], c[..., 1], c[..., 0])
    )
    return wr * r + wg * g + wb * b


def shape_text(shape) -> str:
    """'WxH' for 2-D, 'WxHxN...' in FITS axis order otherwise."""
    return "x".join(str(s) for s in reversed(shape))


@contextlib.contextmanager
def quiet_warnings():
    """Silence library warnings (astropy header verification, tifffile, ...)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@contextlib.contextmanager
def quiet_tifffile():
    log = logging.getLogger("tifffile")
    old = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(old)


@contextlib.contextmanager
def quiet_cv2(cv2):
    """Mute OpenCV's own WARN/ERROR logging (and FFmpeg's, through its env switch)."""
    import os

    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    old = None
    if log is not None:
        with contextlib.suppress(Exception):
            old = log.getLogLevel()
            log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        if old is not None:
            with contextlib.suppress(Exception):
                log.setLogLevel(old)


def grey_planes(data: np.ndarray, full: float, meta: dict, start: int) -> Iterator[Plane]:
    """Planes of an in-memory or memory-mapped (h, w) or (n, h, w) array (copies:
    the caller's array is never modified, and a read-only map becomes writable)."""
    if data.ndim == 2:
        if start == 0:
            yield Plane(0, np.array(data), full, dict(meta))
        return
    for i in range(start, data.shape[0]):
        yield Plane(i, np.array(data[i]), full, dict(meta))


def array_layout(shape: tuple) -> tuple:
    """``shape`` with leading singleton axes dropped; must be 2-D or 3-D."""
    sq = tuple(shape)
    while len(sq) > 2 and sq[0] == 1:
        sq = sq[1:]
    if len(sq) < 2:
        raise ReadError(f"{len(shape)}-D data (shape {tuple(shape)}), not an image")
    if len(sq) > 3:
        raise ReadError(
            f"{len(sq)}-D data (shape {tuple(shape)}) not supported: "
            "expected a 2-D image or a 3-D stack of frames"
        )
    if any(s == 0 for s in sq):
        raise ReadError(f"empty data (shape {tuple(shape)})")
    return sq
