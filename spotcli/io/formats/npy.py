"""NumPy ``.npy`` arrays: 2-D is one frame, 3-D is ``(frames, rows, columns)``.

The file is memory-mapped (``np.load(mmap_mode="r")``), so counting reads the
header only and each frame is copied out on its own. Interpretation: a 3-D
array is always a stack of frames, never ``(rows, columns, colour)``; leading
singleton axes are dropped. Integer data saturates at its dtype's maximum.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from spotcli.errors import one_line
from spotcli.io.formats.base import (
    Opened,
    Plane,
    ReadError,
    array_layout,
    check_dtype,
    grey_planes,
    int_full_scale,
)

NAME = "npy"
LABEL = "NumPy .npy"
EXTENSIONS = (".npy",)
BAD_MAGIC = "not a valid .npy file (it does not start with \\x93NUMPY)"


def sniff(head: bytes, name: str) -> bool:
    return head.startswith(b"\x93NUMPY")


def load(path: str, hdu=None) -> Opened:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as exc:  # object arrays, bad header, short file
        if "greater than file size" in str(exc):
            raise ReadError("truncated .npy file (shorter than its header says)") from None
        raise ReadError(f"not a usable .npy file ({one_line(exc, 200)})") from None
    except Exception as exc:
        raise ReadError(
            f"not a valid .npy file ({type(exc).__name__}: {one_line(exc, 200)})"
        ) from None
    if arr.dtype.names is not None:
        raise ReadError(f"structured data type {arr.dtype} is not an image")
    check_dtype(arr.dtype)
    sq = array_layout(arr.shape)
    mapped = arr
    arr = arr.reshape(sq)
    count = 1 if arr.ndim == 2 else arr.shape[0]
    meta = {"dtype": str(arr.dtype), "bit_depth": arr.dtype.itemsize * 8}
    full = int_full_scale(arr.dtype)

    def planes(start: int = 0) -> Iterator[Plane]:
        yield from grey_planes(arr, full, meta, start)

    def close() -> None:
        mm = getattr(mapped, "_mmap", None)
        if mm is not None:
            mm.close()

    return Opened(count, planes, close)
