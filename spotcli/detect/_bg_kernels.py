"""numba kernels of the background estimator (spotcli.detect.background): the
strided subsample and the box samples gathered in one pass, the histogram of an
integer-valued sample (no sort), and the whole estimator of the module docstring
(4 clipping rounds, fallbacks, floors) run on the *runs* of a sorted sample:
distinct values ``u`` with their counts ``c`` and cumulative counts ``cum``.

A sorted sample is a sequence of runs of equal values, and everything the
estimator reads is a function of the runs: the dequantised value at sorted index
``t`` in run ``j`` is ``u[j] + q·((t - start_j + 0.5)/c[j] - 0.5)`` (the same
arithmetic as the former row-wise dequantisation), the clipping windows
``[#(s < lo), #(s <= hi))`` always begin and end on run boundaries, and the
fallback mean and variance are count-weighted sums over whole runs. So a
histogram of integer data gives the same estimate as the sort, up to float
rounding (the quantile arithmetic is the same; only the fallback sums are in a
different order).

Import through :func:`spotcli.jit.kernels` (cache set-up)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_SQRT1_2 = 0.7071067811865476
_INV_SQRT_2PI = 0.3989422804014327
_MIN_PIX = 16


@njit(cache=True)
def compact(flat, bad, has_bad):
    """Move the finite (and, with ``has_bad``, not ``bad``) values of ``flat`` to its
    front, in order; returns their number. Only counts when all of them are kept."""
    n = 0
    for i in range(flat.size):
        n += np.isfinite(flat[i]) and not (has_bad and bad[i])
    if n == flat.size:
        return n
    n = 0
    for i in range(flat.size):
        v = flat[i]
        flat[n] = v
        n += np.isfinite(v) and not (has_bad and bad[i])
    return n


@njit(cache=True)
def int_runs(vals, vmin, nbins):
    """Runs (distinct values, counts) of ``vals`` (min ``vmin``, ``nbins`` = max - min
    + 1) by a counting pass, no sort; ``ok`` False (and no runs) unless every value
    is ``vmin`` plus an integer."""
    n = vals.size
    bad = 0
    for i in range(n):  # a separate pass: vectorised
        v = vals[i]
        bad += vmin + np.int64(v - vmin) != v
    if bad:
        return np.empty(0), np.empty(0, np.int64), False
    # four interleaved histograms: repeated values do not serialise on one counter
    h = np.zeros((4, nbins), np.int32)
    h0, h1, h2, h3 = h[0], h[1], h[2], h[3]
    n4 = n - n % 4
    for i in range(0, n4, 4):
        h0[np.int64(vals[i] - vmin)] += 1
        h1[np.int64(vals[i + 1] - vmin)] += 1
        h2[np.int64(vals[i + 2] - vmin)] += 1
        h3[np.int64(vals[i + 3] - vmin)] += 1
    for i in range(n4, n):
        h0[np.int64(vals[i] - vmin)] += 1
    nu = 0
    for b in range(nbins):
        h0[b] += h1[b] + h2[b] + h3[b]
        nu += h0[b] > 0
    u = np.empty(nu, np.float64)
    c = np.empty(nu, np.int64)
    j = 0
    for b in range(nbins):
        if h0[b]:
            u[j] = vmin + b
            c[j] = h0[b]
            j += 1
    return u, c, True


@njit(cache=True)
def box_cells(sub, bad, has_bad, b, ny, nx, out):
    """background._box_cells into ``out`` (ny·nx, b²) from the strided frame ``sub``
    (and its mask): the samples of every b×b box (NaN = invalid or outside)."""
    sh, sw = sub.shape
    for j in range(ny):
        for i in range(nx):
            row = out[j * nx + i]
            c0 = i * b
            m = max(min(c0 + b, sw) - c0, 0)
            for rr in range(b):
                sr = j * b + rr
                o = rr * b
                if sr >= sh:
                    for cc in range(b):
                        row[o + cc] = np.nan
                    continue
                src = sub[sr]
                if has_bad:
                    bm = bad[sr]
                    for cc in range(m):
                        x = src[c0 + cc]
                        row[o + cc] = x if (np.isfinite(x) and not bm[c0 + cc]) else np.nan
                else:
                    for cc in range(m):
                        x = src[c0 + cc]
                        row[o + cc] = x if np.isfinite(x) else np.nan
                for cc in range(m, b):
                    row[o + cc] = np.nan
    return out


@njit(cache=True)
def median_nearest(a, size):
    """scipy.ndimage.median_filter(a, size, mode="nearest") of a finite 2-D mesh (the
    same order statistic: element (size²)//2 of the sorted window)."""
    h, w = a.shape
    out = np.empty_like(a)
    win = np.empty(size * size)
    lo = size // 2
    rank = (size * size) // 2
    for r in range(h):
        for c in range(w):
            k = 0
            for dr in range(-lo, size - lo):
                rr = min(max(r + dr, 0), h - 1)
                for dc in range(-lo, size - lo):
                    win[k] = a[rr, min(max(c + dc, 0), w - 1)]
                    k += 1
            for x in range(1, k):  # insertion sort of the small window
                v = win[x]
                y = x - 1
                while y >= 0 and win[y] > v:
                    win[y + 1] = win[y]
                    y -= 1
                win[y + 1] = v
            out[r, c] = win[rank]
    return out


@njit(cache=True)
def ndtr(z):
    """Standard normal CDF (scipy.special.ndtr's formula)."""
    x = z * _SQRT1_2
    a = abs(x)
    if a < _SQRT1_2:
        return 0.5 + 0.5 * math.erf(x)
    y = 0.5 * math.erfc(a)
    return 1.0 - y if x > 0 else y


@njit(cache=True, error_model="numpy")
def ndtri(p):
    """Inverse of :func:`ndtr` (Newton from 0: monotone convergence, the CDF being
    convex below 0 and concave above)."""
    if not p > 0.0:
        return -np.inf if p == 0.0 else np.nan
    if not p < 1.0:
        return np.inf if p == 1.0 else np.nan
    z = 0.0
    for _ in range(200):
        d = (ndtr(z) - p) / (_INV_SQRT_2PI * math.exp(-0.5 * z * z))
        z -= d
        if abs(d) <= 1e-16 * max(1.0, abs(z)):
            break
    return z


@njit(cache=True)
def _first_run(u, nu, x, strict):
    """Index of the first run whose value is >= x (``strict``) or > x (branch-free
    binary search: the clipping rounds run it for every box)."""
    if nu == 0:
        return 0
    base = 0
    n = nu
    if strict:
        while n > 1:
            half = n >> 1
            base += half * np.int64(u[base + half - 1] < x)  # no branch: cmov
            n -= half
        return base + np.int64(u[base] < x)
    while n > 1:
        half = n >> 1
        base += half * np.int64(u[base + half - 1] <= x)
        n -= half
    return base + np.int64(u[base] <= x)


@njit(cache=True)
def _count_below(u, cum, nu, x, strict):
    """Number of sample values < x (``strict``) or <= x, from the runs."""
    a = _first_run(u, nu, x, strict)
    return cum[a - 1] if a > 0 else 0


@njit(cache=True)
def _run_of(cum, nu, t):
    """Index of the run holding sorted index ``t`` (first run with cum > t; nu if none)."""
    if nu == 0:
        return 0
    base = 0
    n = nu
    while n > 1:
        half = n >> 1
        base += half * np.int64(cum[base + half - 1] <= t)  # no branch: cmov
        n -= half
    return base + np.int64(cum[base] <= t)


@njit(cache=True)
def _deq_at(u, c, cum, nu, a, t, q):
    """Dequantised sorted value at index ``t`` of run ``a``."""
    if a >= nu:
        return np.nan
    if q <= 0:
        return u[a]
    j = cum[a - 1] if a > 0 else 0
    return u[a] + q * ((t - j + 0.5) / c[a] - 0.5)


@njit(cache=True)
def _quantile(u, c, cum, nu, q, n, p, start, kmax):
    pos = p * (n - 1)
    top = max(n - 1, 0)
    if pos < 0:
        pos = 0.0
    if pos > top:
        pos = float(top)
    i0 = np.int64(math.floor(pos))
    i1 = min(i0 + 1, top)
    t = pos - i0
    t0 = min(start + i0, kmax)
    t1 = min(start + i1, kmax)
    a0 = _run_of(cum, nu, t0)
    a1 = a0 if (a0 >= nu or cum[a0] > t1) else _run_of(cum, nu, t1)
    a = _deq_at(u, c, cum, nu, a0, t0, q)
    b = _deq_at(u, c, cum, nu, a1, t1, q)
    return a * (1 - t) + b * t


@njit(cache=True)
def _window_moments(u, c, cum, nu, start, stop, centre, half, tight):
    """Count, mean and (n-1) variance of the sample values at sorted indices
    [start, stop) (whole runs), with ``tight`` only those within ``half`` of ``centre``."""
    cnt = 0
    s = 0.0
    for j in range(nu):
        j0 = cum[j] - c[j]
        if j0 < start or cum[j] > stop:
            continue
        if tight and not (abs(u[j] - centre) <= half):
            continue
        cnt += c[j]
        s += c[j] * u[j]
    mu = s / max(cnt, 1)
    v = 0.0
    for j in range(nu):
        j0 = cum[j] - c[j]
        if j0 < start or cum[j] > stop:
            continue
        if tight and not (abs(u[j] - centre) <= half):
            continue
        d = u[j] - mu
        v += c[j] * (d * d)
    return cnt, mu, v / (max(cnt, 2) - 1)


@njit(cache=True)
def _pz(z_lo, z_hi, f_lo, f_hi, n, t0, t1, t2, t3):
    """(p1, z1, p2, z2, usable) of one round: ``t0..t3`` (a row of the table) hold
    scipy's ndtr(z_lo), ndtri of it, ndtr(max(z1 + 1, z_hi)) and ndtri of that, used
    whenever the clipped fractions leave those values unchanged (unclipped data).
    Scalars, not the table: an array argument costs a reference count per call."""
    nd_lo = t0
    p1 = max(nd_lo, f_lo + 0.02)
    if p1 == nd_lo and p1 <= 0.999:
        z1 = t1
        nd2 = t2
    else:
        z1 = ndtri(min(p1, 0.999))
        nd2 = ndtr(max(z1 + 1.0, z_hi))
    p2 = min(nd2, 1.0 - f_hi - 0.02)
    usable = n >= _MIN_PIX and p2 - p1 >= 0.1
    if not usable:
        p2 = min(p1 + 0.1, 0.999)
        z2 = ndtri(p2)
    elif p2 == t2 and z1 == t1:
        z2 = t3
    else:
        z2 = ndtri(p2)
    return p1, z1, p2, z2, usable


@njit(cache=True)
def stats_runs(u, c, cum, nu, kmax, q, clip_lo, clip_hi, tab):
    """Level and σ of one sample given as runs (background.robust_stats for one row;
    ``kmax``: the row length - 1, where the former quantile index was capped).

    The counts below a value (_count_below) and the quantiles (_quantile) are
    written out here, not called: each call of a kernel with array arguments costs
    reference counting, most of the former time of a 256-sample box."""
    n_fin = cum[nu - 1] if nu > 0 else 0
    below_clip = 0
    below_sat = 0
    for side in range(2):  # _count_below(clip_lo, False), _count_below(clip_hi, True)
        x = clip_lo if side == 0 else clip_hi
        base = 0
        if nu > 0:
            m = nu
            if side == 1:
                while m > 1:
                    half = m >> 1
                    base += half * np.int64(u[base + half - 1] < x)
                    m -= half
                base += np.int64(u[base] < x)
            else:
                while m > 1:
                    half = m >> 1
                    base += half * np.int64(u[base + half - 1] <= x)
                    m -= half
                base += np.int64(u[base] <= x)
        cnt = cum[base - 1] if base > 0 else 0
        if side == 0:
            below_clip = cnt
        else:
            below_sat = cnt
    start = 0
    stop = n_fin
    level = np.nan
    sig = np.nan
    qfloor = q / math.sqrt(12.0)
    prev0 = -1
    prev1 = -1
    for it in range(4):
        if it:
            ok = np.isfinite(level) and sig > 0
            lo = level - 3 * sig if ok else -np.inf
            hi = level + 3 * sig if ok else np.inf
            for side in range(2):  # _count_below(lo, True), _count_below(hi, False)
                x = lo if side == 0 else hi
                base = 0
                if nu > 0:
                    m = nu
                    if side == 0:
                        while m > 1:
                            half = m >> 1
                            base += half * np.int64(u[base + half - 1] < x)
                            m -= half
                        base += np.int64(u[base] < x)
                    else:
                        while m > 1:
                            half = m >> 1
                            base += half * np.int64(u[base + half - 1] <= x)
                            m -= half
                        base += np.int64(u[base] <= x)
                cnt = cum[base - 1] if base > 0 else 0
                if side == 0:
                    start = cnt
                else:
                    stop = cnt
            if it >= 2 and start == prev0 and stop == prev1:
                break  # rounds >= 1 are a function of the window alone: converged
            prev0 = start
            prev1 = stop
        n = max(stop - start, 0)
        nn = max(n, 1)
        f_lo = max(below_clip - start, 0) / nn
        f_hi = max(stop - below_sat, 0) / nn
        # Round 0 reads the one-sigma interval low in the distribution ([P6.7, P30.9]
        # when unclipped), which survives sources covering up to half the sample (a
        # laser beam); later rounds, with the sources clipped, the symmetric pair.
        if it == 0:
            p1, z1, p2, z2, usable = _pz(
                -1.5, -np.inf, f_lo, f_hi, n, tab[0, 0], tab[0, 1], tab[0, 2], tab[0, 3]
            )
        else:
            p1, z1, p2, z2, usable = _pz(
                -1.0, 1.0, f_lo, f_hi, n, tab[1, 0], tab[1, 1], tab[1, 2], tab[1, 3]
            )
        sg = np.nan
        lv = np.nan
        if usable:
            q1 = 0.0
            q2 = 0.0
            for k in range(2):  # _quantile(p1), _quantile(p2)
                pos = (p1 if k == 0 else p2) * (n - 1)
                top = max(n - 1, 0)
                if pos < 0:
                    pos = 0.0
                if pos > top:
                    pos = float(top)
                i0 = np.int64(math.floor(pos))
                i1 = min(i0 + 1, top)
                t = pos - i0
                t0 = min(start + i0, kmax)
                t1 = min(start + i1, kmax)
                vals = (0.0, 0.0)
                a0 = 0
                for e in range(2):  # _run_of(t0), _run_of(t1) (the same run if it holds t1)
                    tt = t0 if e == 0 else t1
                    if e == 1 and (a0 >= nu or cum[a0] > t1):
                        a = a0
                    else:
                        a = 0
                        if nu > 0:
                            m = nu
                            while m > 1:
                                half = m >> 1
                                a += half * np.int64(cum[a + half - 1] <= tt)
                                m -= half
                            a += np.int64(cum[a] <= tt)
                    if e == 0:
                        a0 = a
                    # _deq_at: the dequantised sorted value at index tt of run a
                    if a >= nu:
                        dv = np.nan
                    elif q <= 0:
                        dv = u[a]
                    else:
                        j = cum[a - 1] if a > 0 else 0
                        dv = u[a] + q * ((tt - j + 0.5) / c[a] - 0.5)
                    vals = (dv, vals[1]) if e == 0 else (vals[0], dv)
                qv = vals[0] * (1 - t) + vals[1] * t
                if k == 0:
                    q1 = qv
                else:
                    q2 = qv
            sg = (q2 - q1) / (z2 - z1)
            lv = q1 - sg * z1
        # Fallback: clipped on both sides, or a degenerate quantile pair.
        fb = not usable or not (sg > 0)
        if fb:
            cnt, mu, var = _window_moments(u, c, cum, nu, start, stop, 0.0, 0.0, False)
            if cnt >= 2:
                lv = mu
                sg = math.hypot(math.sqrt(var), qfloor)
            else:
                lv = np.nan
                sg = np.nan
        elif q > 0 and sg < 2 * q and f_lo < 0.02 and f_hi < 0.02:
            # Sub-step noise (σ < 2q, unclipped): the bin interpolation is off by
            # ±13 % there; the clipped standard deviation of the quantised values
            # is σ² + q²/12 (Sheppard) and is used instead.
            half = max(3 * sg, 1.5 * q)
            cnt, mu, var = _window_moments(u, c, cum, nu, start, stop, lv, half, True)
            sg = math.sqrt(var)
        level, sig = lv, sg
    if q > 0 and np.isfinite(sig):
        sig = max(sig, qfloor)
    return level, sig


@njit(cache=True)
def stats_rows(s, q, clip_lo, clip_hi, tab):
    """background.robust_stats of every row of the row-sorted ``s`` (finite values
    first, NaN last)."""
    m, k = s.shape
    level = np.empty(m)
    sig = np.empty(m)
    u = np.empty(k)
    c = np.empty(k, np.int64)
    cum = np.empty(k, np.int64)
    for i in range(m):
        row = s[i]
        nu = 0
        t = 0
        while t < k and np.isfinite(row[t]):
            v = row[t]
            e = t + 1
            while e < k and row[e] == v:
                e += 1
            u[nu] = v
            c[nu] = e - t
            cum[nu] = e
            nu += 1
            t = e
        level[i], sig[i] = stats_runs(u, c, cum, nu, k - 1, q, clip_lo, clip_hi, tab)
    return level, sig


#: key of an invalid sample in the int32 box cells (sorts last)
INVALID = np.int32(2**31 - 1)


@njit(cache=True)
def box_keys(sub, step, bad, has_bad, b, ny, nx, base, out):
    """:func:`box_cells` as int32 keys ``value - base`` (INVALID for invalid or outside
    pixels), for integer data: int32 rows sort 2.5x faster than float64. The samples
    are ``sub[::step, ::step]`` (``bad[::step, ::step]``): the frame itself at step 4
    (the coarse mesh, no copy of it) or a strided copy at step 1. Returns False
    (``out`` unusable) if a valid value is not ``base`` plus an int32.

    The sample is read row by row (each frame row once, in order). The key loops are
    branch-free with int32 conversions (|d| <= lim), one per case, step 4 written
    out: vectorised on AVX2 (AVX2 has no double -> int64 conversion, and a variable
    stride or an unswitched has_bad left them scalar)."""
    h, w = sub.shape
    sh = (h + step - 1) // step
    sw = (w + step - 1) // step
    lim = 2.0**31 - 2
    for j in range(ny):
        for rr in range(b):
            sr = j * b + rr
            o = rr * b
            if sr >= sh:
                for i in range(nx):
                    row = out[j * nx + i]
                    for cc in range(b):
                        row[o + cc] = INVALID
                continue
            src = sub[sr * step]
            bm = bad[sr * step] if has_bad else bad[0]
            nonint = 0
            for i in range(nx):
                row = out[j * nx + i]
                c0 = i * b
                m = max(min(c0 + b, sw) - c0, 0)
                if has_bad:
                    for cc in range(m):
                        x = src[(c0 + cc) * step]
                        ok = np.isfinite(x) and not bm[(c0 + cc) * step]
                        d = x - base if ok else 0.0
                        kk = np.int32(d if abs(d) <= lim else 0.0)
                        nonint += ok and (abs(d) > lim or base + kk != x)
                        row[o + cc] = kk if ok else INVALID
                elif step == 4:
                    for cc in range(m):
                        x = src[(c0 + cc) * 4]
                        ok = np.isfinite(x)
                        d = x - base if ok else 0.0
                        kk = np.int32(d if abs(d) <= lim else 0.0)
                        nonint += ok and (abs(d) > lim or base + kk != x)
                        row[o + cc] = kk if ok else INVALID
                elif step == 1:
                    for cc in range(m):
                        x = src[c0 + cc]
                        ok = np.isfinite(x)
                        d = x - base if ok else 0.0
                        kk = np.int32(d if abs(d) <= lim else 0.0)
                        nonint += ok and (abs(d) > lim or base + kk != x)
                        row[o + cc] = kk if ok else INVALID
                else:
                    for cc in range(m):
                        x = src[(c0 + cc) * step]
                        ok = np.isfinite(x)
                        d = x - base if ok else 0.0
                        kk = np.int32(d if abs(d) <= lim else 0.0)
                        nonint += ok and (abs(d) > lim or base + kk != x)
                        row[o + cc] = kk if ok else INVALID
                for cc in range(m, b):
                    row[o + cc] = INVALID
            if nonint:
                return False
    return True


@njit(cache=True)
def stats_rows_keys(s, base, q, clip_lo, clip_hi, tab):
    """:func:`stats_rows` of row-sorted int32 keys (values ``base + key``, INVALID last)."""
    m, k = s.shape
    level = np.empty(m)
    sig = np.empty(m)
    u = np.empty(k)
    c = np.empty(k, np.int64)
    cum = np.empty(k, np.int64)
    for i in range(m):
        row = s[i]
        nu = 0
        t = 0
        while t < k and row[t] != INVALID:
            v = row[t]
            e = t + 1
            while e < k and row[e] == v:
                e += 1
            u[nu] = base + v
            c[nu] = e - t
            cum[nu] = e
            nu += 1
            t = e
        level[i], sig[i] = stats_runs(u, c, cum, nu, k - 1, q, clip_lo, clip_hi, tab)
    return level, sig


@njit(cache=True, error_model="numpy")
def smooth_gradient(med, sig, gmed, min_dev, fraction, max_dev):
    """background._smooth_gradient of a finite mesh: more than ``fraction`` of the
    boxes off ``gmed`` by > ``min_dev`` median box σ and none by >= ``max_dev``."""
    s = np.sort(sig.ravel())
    n = s.size
    if n == 0:
        return False
    ms = s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])
    cnt = 0
    big = 0
    dmax = -np.inf
    for i in range(n):
        d = abs(med.ravel()[i] - gmed) / ms
        if not np.isfinite(d):
            continue
        cnt += 1
        big += d > min_dev
        dmax = max(dmax, d)
    if cnt < 4:
        return False
    return big / cnt > fraction and dmax < max_dev


@njit(cache=True)
def _cubic_coeffs(box, n_src, n_dst, idx, w):
    """cv2.resize INTER_CUBIC taps along one axis for an integer factor ``box``:
    source index of the first of 4 taps (clamped at the edges, as cv2 replicates
    them) and the weights, computed in float32 as cv2 does (A = -0.75)."""
    A = np.float32(-0.75)
    one = np.float32(1.0)
    scale = 1.0 / box
    for d in range(n_dst):
        fx = np.float32((d + 0.5) * scale - 0.5)
        sx = np.int64(math.floor(fx))
        x = np.float32(fx - np.float32(sx))
        x1 = x + one
        c0 = ((A * x1 - np.float32(5.0) * A) * x1 + np.float32(8.0) * A) * x1 - np.float32(4.0) * A
        c1 = ((A + np.float32(2.0)) * x - (A + np.float32(3.0))) * x * x + one
        y = one - x
        c2 = ((A + np.float32(2.0)) * y - (A + np.float32(3.0))) * y * y + one
        c3 = one - c0 - c1 - c2
        w[d, 0], w[d, 1], w[d, 2], w[d, 3] = c0, c1, c2, c3
        for k in range(4):
            idx[d, k] = min(max(sx - 1 + k, 0), n_src - 1)


@njit(cache=True)
def upsample(mesh, box, floor, out):
    """background._upsample (bicubic, node (j, i) at the centre of box (j, i)) as
    two separable passes into ``out`` (h, w), floored at ``floor``: cv2.resize's
    float32 taps and edge replication, the same values (measured bitwise equal),
    without the full-size crop copy and the separate floor pass."""
    ny, nx = mesh.shape
    h, w = out.shape
    xi = np.empty((w, 4), np.int64)
    xw = np.empty((w, 4))
    yi = np.empty((h, 4), np.int64)
    yw = np.empty((h, 4))
    _cubic_coeffs(box, nx, w, xi, xw)
    _cubic_coeffs(box, ny, h, yi, yw)
    rows = np.empty((ny, w))
    for j in range(ny):
        m = mesh[j]
        r = rows[j]
        for x in range(w):
            r[x] = (
                m[xi[x, 0]] * xw[x, 0]
                + m[xi[x, 1]] * xw[x, 1]
                + m[xi[x, 2]] * xw[x, 2]
                + m[xi[x, 3]] * xw[x, 3]
            )
    for y in range(h):
        r0 = rows[yi[y, 0]]
        r1 = rows[yi[y, 1]]
        r2 = rows[yi[y, 2]]
        r3 = rows[yi[y, 3]]
        b0, b1, b2, b3 = yw[y, 0], yw[y, 1], yw[y, 2], yw[y, 3]
        o = out[y]
        for x in range(w):
            v = r0[x] * b0 + r1[x] * b1 + r2[x] * b2 + r3[x] * b3
            o[x] = floor if v < floor else v
    return out


@njit(cache=True)
def quant_step(u):
    """background.quant_step of the sorted distinct values ``u``: the smallest gap if
    every gap is within 1e-3 of an integer multiple of it, else 0 (stops at the
    first gap that is not: continuous data costs one pass, not four temporaries)."""
    if u.size < 2:
        return 0.0
    q = np.inf
    for i in range(1, u.size):
        q = min(q, u[i] - u[i - 1])
    if not q > 0:
        return 0.0
    for i in range(1, u.size):
        r = (u[i] - u[i - 1]) / q
        if not abs(r - np.rint(r)) < 1e-3:
            return 0.0
    return q


@njit(cache=True)
def sorted_runs(s):
    """Runs (distinct values, counts) of the sorted finite ``s`` (np.unique's values
    and counts, one pass)."""
    n = s.size
    nu = 0
    for i in range(n):
        nu += i == 0 or s[i] != s[i - 1]
    u = np.empty(nu)
    c = np.empty(nu, np.int64)
    j = -1
    for i in range(n):
        if i == 0 or s[i] != s[i - 1]:
            j += 1
            u[j] = s[i]
            c[j] = 0
        c[j] += 1
    return u, c


#: integer samples spanning fewer values than this are counted by :func:`sample_runs`
SPAN = 1 << 17


@njit(cache=True)
def sample_runs(flat, bad, has_bad, hist, tab, sub, cstep, sbad, has_sbad, b, ny, nx, keys):
    """background's global estimate of an integer-valued sample in one call: the
    finite (and, with ``has_bad``, not ``bad``) values of ``flat`` counted into
    ``hist`` (SPAN·4 int32, zero on entry and on return; four interleaved counters
    per value), their runs (those of the former compact + int_runs), quant_step,
    clip_points and stats_runs. With ``ny`` > 0 also :func:`box_keys` of ``sub`` at
    ``cstep`` (base: the sample minimum) into ``keys``.

    Returns (status, n, vmin, q, lo, hi, level, sigma, keys_ok); status 1 for that
    result, 0 when a valid value is not an integer of magnitude < 2**31, the values
    span >= SPAN or there are < 2 distinct values (then the former path runs)."""
    m = flat.size
    cnt = 0
    fail = 0
    # Branch-free, and vectorised only when written out for each case of has_bad
    # (in this function LLVM did not unswitch it: a scalar loop with branches, 4x the
    # time on AVX2) and with int32 conversions (AVX2 has none from double to int64);
    # |x| < 2**31 truncates into int32, the values are those of an int64.
    kmin32 = np.int32(2**31 - 1)
    kmax32 = np.int32(-(2**31))
    if has_bad:
        for i in range(m):
            x = flat[i]
            valid = np.isfinite(x) and not bad[i]
            small = abs(x) < 2.0**31
            k = np.int32(x if small else 0.0)
            fail |= valid and (not small or k != x)
            kmin32 = min(kmin32, k if valid else np.int32(2**31 - 1))
            kmax32 = max(kmax32, k if valid else np.int32(-(2**31)))
            cnt += valid
    else:
        for i in range(m):
            x = flat[i]
            valid = np.isfinite(x)
            small = abs(x) < 2.0**31
            k = np.int32(x if small else 0.0)
            fail |= valid and (not small or k != x)
            kmin32 = min(kmin32, k if valid else np.int32(2**31 - 1))
            kmax32 = max(kmax32, k if valid else np.int32(-(2**31)))
            cnt += valid
    kmin = np.int64(kmin32)
    kmax = np.int64(kmax32)
    nan = np.nan
    if fail or cnt == 0 or kmax - kmin >= SPAN:
        return 0, cnt, nan, nan, nan, nan, nan, nan, False
    ku = np.uint64(kmin)
    four = np.uint64(4)
    if cnt == m:
        m4 = m - m % 4
        for i in range(0, m4, 4):
            hist[(np.uint64(np.int64(flat[i])) - ku) * four] += 1
            hist[(np.uint64(np.int64(flat[i + 1])) - ku) * four + np.uint64(1)] += 1
            hist[(np.uint64(np.int64(flat[i + 2])) - ku) * four + np.uint64(2)] += 1
            hist[(np.uint64(np.int64(flat[i + 3])) - ku) * four + np.uint64(3)] += 1
        for i in range(m4, m):
            hist[(np.uint64(np.int64(flat[i])) - ku) * four] += 1
    else:
        j = 0
        for i in range(m):
            x = flat[i]
            if np.isfinite(x) and not (has_bad and bad[i]):
                hist[(np.uint64(np.int64(x)) - ku) * four + np.uint64(j & 3)] += 1
                j += 1
    nb = kmax - kmin + 1
    u = np.empty(nb)
    c = np.empty(nb, np.int64)
    nu = 0
    for bb in range(nb):
        o = 4 * bb
        s = hist[o] + hist[o + 1] + hist[o + 2] + hist[o + 3]
        hist[o] = 0
        hist[o + 1] = 0
        hist[o + 2] = 0
        hist[o + 3] = 0
        u[nu] = float(kmin + bb)
        c[nu] = s
        nu += s > 0
    if nu < 2:
        return 0, cnt, nan, nan, nan, nan, nan, nan, False
    u = u[:nu]
    c = c[:nu]
    q = quant_step(u)
    lo, hi = -np.inf, np.inf
    if c[0] > c[1] and c[0] > 0.01 * cnt:
        lo = u[0]
    if c[nu - 1] > c[nu - 2] and c[nu - 1] > 0.001 * cnt:
        hi = u[nu - 1]
    cum = np.cumsum(c)
    level, sig = stats_runs(u, c, cum, nu, cnt - 1, q, lo, hi, tab)
    ok = False
    if ny > 0:
        ok = box_keys(sub, cstep, sbad, has_sbad, b, ny, nx, u[0], keys)
    return 1, cnt, u[0], q, lo, hi, level, sig, ok


@njit(cache=True)
def _median3(a):
    """:func:`median_nearest` for size 3: the window element a stable sort puts at
    index 4, found by its rank (values below it, plus equal ones before it in the
    window) instead of an insertion sort: the same element, without branches."""
    h, w = a.shape
    out = np.empty_like(a)
    win = np.empty(9)
    for r in range(h):
        r0 = max(r - 1, 0)
        r2 = min(r + 1, h - 1)
        for c in range(w):
            c0 = max(c - 1, 0)
            c2 = min(c + 1, w - 1)
            k = 0
            for rr in (r0, r, r2):
                for cc in (c0, c, c2):
                    win[k] = a[rr, cc]
                    k += 1
            pick = win[0]
            for i in range(9):
                v = win[i]
                rank = 0
                for j in range(9):
                    x = win[j]
                    rank += (x < v) or (j < i and x == v)
                pick = v if rank == 4 else pick
            out[r, c] = pick
    return out


#: keys above mesh_stats' histogram window sorted by insertion up to this many, else
#: by a radix sort
_FEW = 16


@njit(cache=True)
def mesh_stats(s, width, base, q, clip_lo, clip_hi, tab, ny, nx, size, gmed, dev):
    """:func:`stats_rows_keys` of the keys ``s`` as an (ny, nx) mesh and, when every
    box is valid (finite, σ > 0), the ``size``×``size`` median-filtered mesh (size <= 1:
    unfiltered) and :func:`smooth_gradient` of it (``dev``: min_dev, fraction,
    max_dev). Returns (level, σ, filtered level, filtered σ, all valid, gradient); the
    last three are only meaningful when all boxes are valid.

    ``width`` 0: the rows of ``s`` are sorted (INVALID last). ``width`` > 0: unsorted
    rows, whose runs are counted instead of sorted (the values within ``width`` of
    the row minimum in a histogram, the few above it sorted); the runs, and so every
    result, are the same."""
    m, k = s.shape
    level = np.empty((ny, nx))
    sig = np.empty((ny, nx))
    lf = level.reshape(-1)
    sf = sig.reshape(-1)
    u = np.empty(k + 1)
    c = np.empty(k + 1, np.int64)
    cum = np.empty(k + 1, np.int64)
    good = True
    w = np.int64(max(width, 0))
    hist = np.zeros(w + 1, np.int32)
    bufs = np.empty((2, k), np.int32)
    digits = np.empty(256, np.int64)
    for i in range(m):
        row = s[i]
        if width > 0:
            # Runs of the unsorted row, the same as from the sorted row below, without
            # the sort: the keys in [min, min + width) counted into hist (the last bin
            # for the others; zero again after each row) and read in order up to the
            # last of them; the keys above (spots in the box) sorted by insertion when
            # few, else by an LSD radix sort (8-bit digits of key - their minimum).
            kmin = INVALID
            nv = 0
            for t in range(k):  # vectorised
                v = row[t]
                kmin = min(kmin, v)
                nv += v != INVALID
            nu = 0
            run = 0
            if nv > 0:
                o = bufs[0]
                km = np.int64(kmin)
                no = 0
                for t in range(k):  # branch-free
                    v = row[t]
                    d = np.int64(v) - km
                    valid = v != INVALID
                    inw = (d < w) & valid
                    hist[d if inw else w] += 1
                    o[no] = v
                    no += (~inw) & valid
                hist[w] = 0
                target = nv - no
                bb = 0
                while run < target:  # the window's runs in order, bins cleared
                    x = hist[bb]
                    hist[bb] = 0
                    u[nu] = base + np.float64(km + bb)
                    run += x
                    cum[nu] = run
                    c[nu] = x
                    nu += x > 0
                    bb += 1
                if no > _FEW:
                    omin = np.int64(o[0])
                    omax = omin
                    for t in range(no):
                        omin = min(omin, np.int64(o[t]))
                        omax = max(omax, np.int64(o[t]))
                    span = omax - omin
                    a = o
                    b2 = bufs[1]
                    shift = 0
                    while True:  # stable passes, lowest digit first
                        digits[:] = 0
                        for t in range(no):
                            digits[((np.int64(a[t]) - omin) >> shift) & 255] += 1
                        p0 = 0
                        for dd in range(256):
                            x = digits[dd]
                            digits[dd] = p0
                            p0 += x
                        for t in range(no):
                            dd = ((np.int64(a[t]) - omin) >> shift) & 255
                            b2[digits[dd]] = a[t]
                            digits[dd] += 1
                        a, b2 = b2, a
                        shift += 8
                        if (span >> shift) == 0:
                            break
                    o = a
                else:
                    for x in range(1, no):  # insertion sort
                        vv = o[x]
                        y = x - 1
                        while y >= 0 and o[y] > vv:
                            o[y + 1] = o[y]
                            y -= 1
                        o[y + 1] = vv
                for t in range(no):
                    vv = o[t]
                    if t == 0 or vv != o[t - 1]:
                        u[nu] = base + np.float64(vv)
                        c[nu] = 0
                        nu += 1
                    c[nu - 1] += 1
                    run += 1
                    cum[nu - 1] = run
            a, g = stats_runs(u, c, cum, nu, k - 1, q, clip_lo, clip_hi, tab)
            lf[i] = a
            sf[i] = g
            good = good and np.isfinite(a) and np.isfinite(g) and g > 0
            continue
        # valid keys: those before the first INVALID (sorted last)
        lo = 0
        nn = k
        while nn > 1:
            half = nn >> 1
            lo = lo + half if row[lo + half - 1] != INVALID else lo
            nn -= half
        nv = lo + (1 if (k > 0 and row[lo] != INVALID) else 0)
        # runs without a branch per sample: slot nu holds the current run's end
        nu = 0
        prev = row[0] if nv > 0 else 0
        for t in range(nv):
            v = row[t]
            nu += v != prev
            u[nu] = v
            cum[nu] = t + 1
            prev = v
        nu += nv > 0
        p = 0
        for j in range(nu):
            u[j] = base + u[j]
            c[j] = cum[j] - p
            p = cum[j]
        a, g = stats_runs(u, c, cum, nu, k - 1, q, clip_lo, clip_hi, tab)
        lf[i] = a
        sf[i] = g
        good = good and np.isfinite(a) and np.isfinite(g) and g > 0
    grad = False
    if not good:
        return level, sig, level, sig, False, False
    if size == 3:
        fl = _median3(level)
        fs = _median3(sig)
    elif size > 1:
        fl = median_nearest(level, size)
        fs = median_nearest(sig, size)
    else:
        fl = level.copy()
        fs = sig.copy()
    grad = smooth_gradient(fl, fs, gmed, dev[0], dev[1], dev[2])
    return level, sig, fl, fs, True, grad
