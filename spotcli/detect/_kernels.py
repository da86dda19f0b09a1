"""numba kernels of detection: per-label reductions over the pixel lists of the
components, and the float32 filled frame of the bad-pixel test (no full-frame
numpy temporaries; issue 10 speed).

Import through :func:`spotcli.jit.kernels` (cache set-up)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def list_bbox(rows, cols, lab, nlab):
    """bbox (x, y, w, h) per label of a pixel list (0 for absent labels)."""
    x0 = np.full(nlab, 1 << 62, np.int64)
    y0 = np.full(nlab, 1 << 62, np.int64)
    x1 = np.full(nlab, -1, np.int64)
    y1 = np.full(nlab, -1, np.int64)
    for i in range(rows.size):
        lb = lab[i]
        r, c = rows[i], cols[i]
        x0[lb] = min(x0[lb], c)
        x1[lb] = max(x1[lb], c)
        y0[lb] = min(y0[lb], r)
        y1[lb] = max(y1[lb], r)
    bbox = np.zeros((nlab, 4), np.int64)
    for lb in range(nlab):
        if x1[lb] >= 0:
            bbox[lb, 0] = x0[lb]
            bbox[lb, 1] = y0[lb]
            bbox[lb, 2] = x1[lb] - x0[lb] + 1
            bbox[lb, 3] = y1[lb] - y0[lb] + 1
    return bbox


@njit(cache=True)
def label_argmax(lab, key, nlab):
    """Index (into the list) of each label's largest ``key``, ties to the first in
    list order (= a stable argsort of -key); 0 for absent labels."""
    best = np.zeros(nlab, np.int64)
    seen = np.zeros(nlab, np.bool_)
    for i in range(lab.size):
        lb = lab[i]
        if not seen[lb]:
            seen[lb] = True
            best[lb] = i
        elif key[i] > key[best[lb]]:
            best[lb] = i
    return best


@njit(cache=True)
def fill_f32(img, lvl, bad, out):
    """``out`` (float32) = ``img`` with invalid pixels (NaN, ``bad``) set to the level."""
    h, w = img.shape
    for r in range(h):
        for c in range(w):
            v = img[r, c]
            if not np.isfinite(v) or (bad.shape[0] > 1 and bad[r, c]):
                v = lvl[r, c] if lvl.shape[0] > 1 else lvl[0, 0]
            out[r, c] = v
    return out


@njit(cache=True)
def dequantise(s, q):
    """background._dequantise: spread each run of equal values of the row-sorted ``s``
    (NaN last) evenly over its bin of width ``q`` (same arithmetic, one pass)."""
    m, k = s.shape
    out = np.empty_like(s)
    for i in range(m):
        j = 0
        while j < k:
            e = j
            while e + 1 < k and s[i, e + 1] == s[i, j]:
                e += 1
            n = e - j + 1
            for t in range(j, e + 1):
                out[i, t] = s[i, t] + q * ((t - j + 0.5) / n - 0.5)
            j = e + 1
    return out


@njit(cache=True)
def count_rows(s, nfin, lo, hi):
    """Per row of the row-sorted ``s`` (finite values first, ``nfin`` of them): the
    number of values < ``lo`` and the number <= ``hi`` (binary search)."""
    m = s.shape[0]
    below = np.empty(m, np.int64)
    upto = np.empty(m, np.int64)
    for i in range(m):
        a, b = 0, nfin[i]
        while a < b:
            mid = (a + b) // 2
            if s[i, mid] < lo[i]:
                a = mid + 1
            else:
                b = mid
        below[i] = a
        a, b = 0, nfin[i]
        while a < b:
            mid = (a + b) // 2
            if s[i, mid] <= hi[i]:
                a = mid + 1
            else:
                b = mid
        upto[i] = a
    return below, upto


@njit(cache=True)
def _nonzero_scan(words, tail, out, fill):
    """Count the set bytes of ``words`` (uint64) then ``tail``; with ``fill``
    also write their flat indices to ``out``."""
    k = 0
    for i in range(words.size):
        x = words[i]
        if x:
            for b in range(8):
                if (x >> np.uint64(8 * b)) & np.uint64(0xFF):
                    if fill:
                        out[k] = 8 * i + b
                    k += 1
    base = 8 * words.size
    for j in range(tail.size):
        if tail[j]:
            if fill:
                out[k] = base + j
            k += 1
    return k


@njit(cache=True)
def flat_nonzero(words, tail):
    """np.flatnonzero of a sparse 1-byte mask given as its uint64 ``words`` and the
    trailing bytes ``tail`` (skips empty 8-byte words): a counting pass, then a filling one."""
    out = np.empty(_nonzero_scan(words, tail, np.empty(0, np.int64), False), np.int64)
    _nonzero_scan(words, tail, out, True)
    return out


@njit(cache=True)
def smooth_subtract(img, lvl, out):
    """``out`` = 3×3 default.conv filter of ``img - lvl`` (scalar level), border
    cv2.BORDER_REFLECT, products summed in the kernel's row-major order (bitwise
    equal to cv2.filter2D on the subtracted frame, measured)."""
    h, w = img.shape
    k0, k1, k2 = 1.0 / 16.0, 2.0 / 16.0, 4.0 / 16.0
    for r in range(h):
        a = img[r - 1 if r > 0 else 0]
        b = img[r]
        d = img[r + 1 if r < h - 1 else h - 1]
        o = out[r]
        cb = 1 if w > 1 else 0  # column 0: its left neighbour is itself
        o[0] = (
            k0 * (a[0] - lvl)
            + k1 * (a[0] - lvl)
            + k0 * (a[cb] - lvl)
            + k1 * (b[0] - lvl)
            + k2 * (b[0] - lvl)
            + k1 * (b[cb] - lvl)
            + k0 * (d[0] - lvl)
            + k1 * (d[0] - lvl)
            + k0 * (d[cb] - lvl)
        )
        for c in range(1, w - 1):
            o[c] = (
                k0 * (a[c - 1] - lvl)
                + k1 * (a[c] - lvl)
                + k0 * (a[c + 1] - lvl)
                + k1 * (b[c - 1] - lvl)
                + k2 * (b[c] - lvl)
                + k1 * (b[c + 1] - lvl)
                + k0 * (d[c - 1] - lvl)
                + k1 * (d[c] - lvl)
                + k0 * (d[c + 1] - lvl)
            )
        c = w - 1
        ca = c - 1 if c > 0 else 0
        o[c] = (
            k0 * (a[ca] - lvl)
            + k1 * (a[c] - lvl)
            + k0 * (a[c] - lvl)
            + k1 * (b[ca] - lvl)
            + k2 * (b[c] - lvl)
            + k1 * (b[c] - lvl)
            + k0 * (d[ca] - lvl)
            + k1 * (d[c] - lvl)
            + k0 * (d[c] - lvl)
        )
