"""Machine-independent fingerprints of result arrays, for the recorded QA guards.

A float result's last bits depend on the machine: numpy picks its SIMD kernels
(exp, log, arctan2, ...) by CPU, OpenBLAS its matrix kernels. So a recorded guard
cannot hash float bytes. Instead a float array is fingerprinted by where it is not
finite (hashed) and by four exactly rounded sums of its finite values (``math.fsum``):
``Σv``, ``Σ|v|`` and two weighted sums that see the order of the values. Two
arrays match if the sums agree within ``RTOL * Σ|v|``: a change of one value by
more than about ``RTOL * n * mean|v|`` fails (for 400 positions near 100 px,
4e-7 px), a few ulp of difference between machines passes. Integer, boolean and
object arrays, strings and ``None`` must be equal exactly.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

#: tolerance of the sums, relative to Σ|v| of the recorded array
RTOL = 1e-11


def _md5(b: bytes) -> str:
    return hashlib.md5(b).hexdigest()[:16]


def fingerprint(v):
    """A JSON-able fingerprint of an array, a scalar, a string or None."""
    if v is None or isinstance(v, str | bool | np.bool_):
        return {"value": v if not isinstance(v, np.bool_) else bool(v)}
    if isinstance(v, int | np.integer):
        return {"value": int(v)}
    a = np.asarray(v)
    head = {"dtype": a.dtype.str, "shape": list(a.shape)}
    if a.dtype == object:
        return {**head, "md5": _md5(repr(a.tolist()).encode())}
    if a.dtype.kind != "f":
        return {**head, "md5": _md5(np.ascontiguousarray(a).tobytes())}
    f = np.ascontiguousarray(a, dtype=np.float64).ravel()
    code = np.where(np.isnan(f), 1, np.where(f == np.inf, 2, np.where(f == -np.inf, 3, 0)))
    fin = f[code == 0]
    i = np.arange(f.size, dtype=np.float64)[code == 0]
    w1 = (i + 1.0) / max(f.size, 1)
    w2 = np.mod(i * 0.6180339887498949, 1.0) - 0.5
    sums = [math.fsum(fin), math.fsum(np.abs(fin)), math.fsum(fin * w1), math.fsum(fin * w2)]
    return {**head, "nonfinite": _md5(code.astype(np.uint8).tobytes()), "sums": sums}


def fingerprints(arrays: dict) -> dict:
    return {k: fingerprint(v) for k, v in arrays.items()}


def mismatches(got: dict, ref: dict, rtol: float = RTOL) -> list[str]:
    """Names whose fingerprints differ (and why); [] when they all match."""
    out = [f"{k}: missing" for k in ref if k not in got]
    out += [f"{k}: not recorded" for k in got if k not in ref]
    for k in ref:
        if k not in got:
            continue
        g, r = got[k], ref[k]
        if "sums" not in r or "sums" not in g:
            if g != r:
                out.append(f"{k}: {g} != {r}")
            continue
        if (g["dtype"], g["shape"], g["nonfinite"]) != (r["dtype"], r["shape"], r["nonfinite"]):
            out.append(f"{k}: dtype, shape or non-finite pattern differ")
            continue
        tol = rtol * r["sums"][1]
        bad = [j for j in range(4) if not abs(g["sums"][j] - r["sums"][j]) <= tol]
        if bad:
            out.append(f"{k}: sums {[g['sums'][j] for j in bad]} != {[r['sums'][j] for j in bad]}")
    return out
