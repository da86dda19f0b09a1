"""numba kernels of the raw FITS reader: big-endian stored integers (read as bytes
into a native unsigned view) to physical float64 in one pass, byte swap, BLANK ->
NaN and ``BZERO + BSCALE * stored`` in the order of ``fits._physical``:
``float64(stored) + BZERO`` for ``BSCALE = 1`` without BLANK, else
``float64(stored) * BSCALE + BZERO`` (BLANK pixels NaN). ``mode``: 0 unscaled,
1 ``+ bzero`` only, 2 ``* bscale + bzero``.

The 8-, 16- and 32-bit stored values are returned as int32 (they fit exactly): AVX2
converts int32 to float64 in vector registers (``vcvtdq2pd``) but int64 only with
AVX-512DQ, so an int64 value made the loop convert one pixel at a time (16-bit
frame, 1 Mpx: 0.34-0.43 -> 0.28-0.29 ms on Zen 3). ``float64`` of an int32 and of
the same int64 are the same number, and ``v == blank`` compares as int64."""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.extending import overload

_M8 = np.uint64(0xFF)
_S8 = np.uint64(8)
_S16 = np.uint64(16)
_S24 = np.uint64(24)
_S40 = np.uint64(40)
_S48 = np.uint64(48)
_S56 = np.uint64(56)


@njit(cache=True)
def _v8(u):
    return np.int32(u)


@njit(cache=True)
def _v16(u):
    x = np.int64(u)
    s = (x >> 8) | ((x & 0xFF) << 8)
    return np.int32(s - ((s & 0x8000) << 1))


@njit(cache=True)
def _v32(u):
    x = np.int64(u)
    s = (x >> 24) | ((x >> 8) & 0xFF00) | ((x & 0xFF00) << 8) | ((x & 0xFF) << 24)
    return np.int32(s - ((s & 0x80000000) << 1))


@njit(cache=True)
def _v64(u):
    s = (
        (u >> _S56)
        | ((u >> _S40) & (_M8 << _S8))
        | ((u >> _S24) & (_M8 << _S16))
        | ((u >> _S8) & (_M8 << _S24))
        | ((u & (_M8 << _S24)) << _S8)
        | ((u & (_M8 << _S16)) << _S24)
        | ((u & (_M8 << _S8)) << _S40)
        | (u << _S56)
    )
    return np.int64(s)


def _value(u):  # pragma: no cover - typed by the overload below
    raise NotImplementedError


@overload(_value, jit_options={"cache": True})
def _value_width(u):
    """The stored integer of a native unsigned view's element, by its width."""
    f = {8: _v8, 16: _v16, 32: _v32, 64: _v64}[u.bitwidth]
    return lambda u: f(u)


@njit(cache=True)
def physical(u, mode, has_blank, blank, bscale, bzero, out):
    """``out[:] = physical value of the big-endian stored u[:]`` (one compiled
    specialisation per stored width; a module-level function so that numba's
    cache finds it again: a closure made per width missed the cache on every
    run and was compiled anew, ~0.45 s of each run's start-up)."""
    n = u.size
    if has_blank:
        for i in range(n):
            v = _value(u[i])
            if v == blank:
                out[i] = np.nan
            elif mode == 2:
                out[i] = np.float64(v) * bscale + bzero
            elif mode == 1:
                out[i] = np.float64(v) * 1.0 + bzero
            else:
                out[i] = np.float64(v)
    elif mode == 2:
        for i in range(n):
            out[i] = np.float64(_value(u[i])) * bscale + bzero
    elif mode == 1:
        for i in range(n):
            out[i] = np.float64(_value(u[i])) + bzero
    else:
        for i in range(n):
            out[i] = np.float64(_value(u[i]))
