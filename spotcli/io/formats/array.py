"""In-memory numpy arrays as inputs (``spotcli.api`` / ``io.expand_inputs``).

A 2-D array is one frame; a 3-D array is ``(frames, rows, columns)`` (leading
singleton axes dropped). The source is an :class:`ArraySource`: a ``str``
subclass named ``<array K>`` (K = its position among the array inputs) that
carries the array, so tables, messages and ``Skipped`` name it like a file.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from spotcli.io.formats.base import (
    Opened,
    Plane,
    array_layout,
    check_dtype,
    grey_planes,
    int_full_scale,
)

NAME = "array"
LABEL = "numpy array (library)"
EXTENSIONS = ()


class ArraySource(str):
    """A source name like ``<array 0>`` holding the array in ``.array``."""

    array: np.ndarray

    def __new__(cls, name: str, array: np.ndarray):
        self = super().__new__(cls, name)
        self.array = array
        return self

    def __reduce__(self):
        return (ArraySource, (str(self), self.array))


def load(source: ArraySource, hdu=None) -> Opened:
    arr = np.asarray(source.array)
    check_dtype(arr.dtype)
    arr = arr.reshape(array_layout(arr.shape))
    count = 1 if arr.ndim == 2 else arr.shape[0]
    meta = {"dtype": str(arr.dtype), "bit_depth": arr.dtype.itemsize * 8}
    full = int_full_scale(arr.dtype)

    def planes(start: int = 0) -> Iterator[Plane]:
        yield from grey_planes(arr, full, meta, start)

    return Opened(count, planes)
