"""numba kernel for one pass over a calibrated frame: whether every pixel is
finite and its sum of squares (what ``DarkFlat.apply``'s finiteness test and
``detect_frame``'s ``magnitude_scale`` each used to learn in a full pass)."""

from __future__ import annotations

from numba import njit


# reassoc only (the sums may be vectorised in any order): NaN/inf semantics kept
@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz"})
def finite_sumsq(flat):
    """(sum of ``v * 0.0``, sum of ``v * v``) of a 1-d float64 array: the first is
    0.0 exactly when every value is finite (NaN otherwise, in any order)."""
    z = 0.0
    ss = 0.0
    for i in range(flat.size):
        v = flat[i]
        z += v * 0.0
        ss += v * v
    return z, ss
