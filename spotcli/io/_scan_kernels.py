"""numba kernel for one pass over a calibrated frame: whether every pixel is
finite and its largest magnitude (what ``DarkFlat.apply``'s finiteness test and
``detect_frame``'s ``magnitude_scale`` each used to learn in a full pass)."""

from __future__ import annotations

import numpy as np
from numba import njit

#: the sign bit cleared: ``bits & ABS`` is the bit pattern of ``|value|``
ABS = np.int64(0x7FFFFFFFFFFFFFFF)


@njit(cache=True, nogil=True)
def max_abs_bits(bits):
    """Largest ``bits[i] & ABS`` of the int64 view of a 1-d float64 array: the bit
    pattern of its largest ``|value|``, since for non-negative doubles the integer
    order of the patterns is their numeric order, with inf above every finite value
    and NaN above inf. An integer max reduction: vectorised, no float semantics."""
    m = np.int64(0)
    for i in range(bits.size):
        m = max(m, bits[i] & ABS)
    return m
