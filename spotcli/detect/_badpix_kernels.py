"""numba kernels of the hot/dead pixel test (spotcli.detect.badpix): the 3×3 median
test on the few pixels that can fail it, in the float32 arithmetic of the
OpenCV/numpy implementation it replaces (bit-identical mask; issue 10 speed).

Which pixels can fail: a pixel is a candidate when ``|v - m| > F`` (``m`` its 3×3
median, centre included, reflect-101 border; ``F = k·σ``, a float32; the float32
rounding of ``v - m`` is monotone, so it exceeds ``F`` only if the exact
difference does). With the band ``|value - b| <= F/2`` around the level ``b``:

* scalar level and noise: if ``v`` is in the band and at most 4 of the 9 values
  (reflected repeats counted) are above it and at most 4 below, ``m`` is in the
  band too and ``|v - m| <= F``. Each row gets a byte code per pixel (1 above,
  16 below), straight from the float64 frame: a value in ``[lo, hi]`` (the band
  narrowed by a slack > the float32 rounding of the value and of ``value - b``)
  is in the float32 band, so the codes can only over-report (NaN, inf, --mask:
  whatever they get, their filled value is the level). The codes are summed over
  the 3×3 eight columns at a time (SWAR); only the pixels with a code or a count
  >= 5 are judged (one bit per candidate byte, found by ``tzcnt``). A degenerate
  band (tiny ``F`` beside the level) judges all.
* level or noise maps: a pixel is judged when any of its 9 values leaves its own
  band (3×3 max/min).

A judged pixel is first tested on its raw (float64) values: with none of its 9
NaN/inf (and no --mask), ``F > 0``, ``k >= 0``: an outlier is hot, so the 3×3 maximum
(``v >= nbmax``) with ``v - m > F``: 5 values ``a <= v - F``; or dead, so
``m - v > F``: 5 values ``a >= v + F`` (``k·σ >= 0`` forces the sign of
``v - m``). The counts use the float32 slack of the median test, doubled to cover
the float32 rounding of the raw values. With ``k >= 0`` (a scalar ``F``, no
--mask) the 8 columns of a candidate word are first tested at once (vectorised):
a pixel with a neighbour above ``v`` (+ slack) is not hot, and one whose value and
4 opposite-neighbour pairs (a pair's minimum) stay below ``v + F`` (- slack) has
at most 4 of the 9 values there, so is not dead: the pixels this skips are a
subset of those the counts skip (spot shoulders: 88 % of the candidates of the
benchmark frame). Only the pixels passing (spot peaks, spikes) have their filled
3×3, median network and hot/dead tests computed. The frame's row two ahead is
prefetched while a row's candidates are judged (the band codes then read it
from cache instead of waiting on memory).
The second pass judges only the 3×3 of the first pass's outliers: elsewhere the
neighbourhood and the value are the first pass's, and so is the outcome (not an
outlier); a row with few marks reads them from the frame, a row with many from
3-row rings of filled and cleaned rows. No full-frame temporaries.

Import through :func:`spotcli.jit.kernels` (cache set-up)."""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.cpython.unsafe.numbers import trailing_zeros

from spotcli.detect._prefetch import prefetch

#: relative slack of the band half-width (float32 rounding of values and level)
_SLACK = 1e-6
#: de Bruijn multiplier and table: index of the lowest set bit of a uint64 (second pass)
_DB = 0x022FDD63CC95386D
_DBT = np.zeros(64, np.int64)
for _i in range(64):
    _DBT[(((1 << _i) * _DB) & (2**64 - 1)) >> 58] = _i
assert sorted(_DBT) == list(range(64))


#: bits of the (H, W) uint8 mark array (all zero between calls)
OUTLIER = 1  #: a first-pass outlier: the second pass sees its median (refv)
LISTED2 = 2  #: in the second pass's candidate list


@njit(cache=True)
def _med9(p0, p1, p2, p3, p4, p5, p6, p7, p8):
    """Median of 9 values (no NaN): the 19-exchange network of Paeth/Devillard."""
    p1, p2 = min(p1, p2), max(p1, p2)
    p4, p5 = min(p4, p5), max(p4, p5)
    p7, p8 = min(p7, p8), max(p7, p8)
    p0, p1 = min(p0, p1), max(p0, p1)
    p3, p4 = min(p3, p4), max(p3, p4)
    p6, p7 = min(p6, p7), max(p6, p7)
    p1, p2 = min(p1, p2), max(p1, p2)
    p4, p5 = min(p4, p5), max(p4, p5)
    p7, p8 = min(p7, p8), max(p7, p8)
    p3 = max(p0, p3)
    p5 = min(p5, p8)
    p4, p7 = min(p4, p7), max(p4, p7)
    p6 = max(p3, p6)
    p4 = max(p1, p4)
    p2 = min(p2, p5)
    p4 = min(p4, p7)
    p4, p2 = min(p4, p2), max(p4, p2)
    p4 = max(p6, p4)
    return min(p4, p2)


@njit(cache=True, inline="always")
def _test(v, a0, a1, a2, a3, a4, a5, a6, a7, a8, fl, lv, s2, k, g, rho, dr):
    """(state, median) of one pixel: state 0 when ``|v - m| <= floor``, 1 a
    candidate that passes, 2 hot or dead (float32, as numpy/OpenCV computed it)."""
    zero = np.float32(0.0)
    half = np.float32(0.5)
    if fl > 0:
        # |v - m| > floor needs (float32 rounding is monotone) m < v - floor, i.e. at
        # least 5 of the 9 values below v - floor, or 5 above v + floor: a cheap
        # count first (with a slack that only lets more pixels through). The centre
        # value a4 counts: in the second pass it is the cleaned value, not v.
        v8 = np.float64(v)
        f8 = np.float64(fl)
        sl = _SLACK * (abs(v8) + f8)
        lo = v8 - f8 + sl
        hi = v8 + f8 - sl
        nlo = (a0 <= lo) + (a1 <= lo) + (a2 <= lo) + (a3 <= lo) + (a4 <= lo)
        nlo += (a5 <= lo) + (a6 <= lo) + (a7 <= lo) + (a8 <= lo)
        nhi = (a0 >= hi) + (a1 >= hi) + (a2 >= hi) + (a3 >= hi) + (a4 >= hi)
        nhi += (a5 >= hi) + (a6 >= hi) + (a7 >= hi) + (a8 >= hi)
        if nlo < 5 and nhi < 5:
            return 0, v
    m = _med9(a0, a1, a2, a3, a4, a5, a6, a7, a8)
    if not abs(v - m) > fl:
        return 0, m
    # the reference's conjunctions, cheapest term first (same booleans)
    nbmax = max(max(max(a0, a1), max(a2, a3)), max(max(a5, a6), max(a7, a8)))
    if v >= nbmax:
        ex_v = v - lv
        mean2 = min(half * (a3 + a5), half * (a1 + a7)) - lv
        if mean2 < rho * ex_v - half * np.sqrt(s2):
            if v - m > k * np.sqrt(s2 + max(ex_v, zero) / g):
                return 2, m
    if v - lv < dr * (m - lv):
        if m - v > k * np.sqrt(s2 + max(m - lv, zero) / g):
            return 2, m
    return 1, m


@njit(cache=True, inline="always")
def _fv(img, bad, hasbad, lvl, lmap, lv0, j, c):
    """The filled float32 value of pixel (j, c): the level where NaN/inf/--mask."""
    x = img[j, c]
    ok = x - x == 0.0
    if hasbad:
        ok = ok and not bad[j, c]
    if ok:
        return np.float32(x)
    return lvl[j, c] if lmap else lv0


@njit(cache=True)
def run(img, lvl, rms2, floor, bad, k, g, rho, dr, mark, refv, l1, out):
    """Both passes of the reference test; sets ``out``. The first pass streams the
    rows: band codes of the scalar case straight from the float64 values (3-row
    ring), 3×3 counts eight columns at a time; the map case's filled rows and their
    3×3 max/min in 3-row rings. Only the pixels that can fail are judged, their 3×3
    read from ``img`` (see the module docstring). ``mark``: (H, W) uint8, all zero,
    left so, rows padded to whole words; ``refv``: (H, W) float32, ``l1``: (H·W,)
    int32 work space (the first pass's outliers). Returns -1 for the inputs left to
    the reference code, else the number of first-pass outliers."""
    h, w = img.shape
    lmap = lvl.shape[0] > 1
    fmap = floor.shape[0] > 1
    smap = rms2.shape[0] > 1
    scal = not lmap and not fmap
    hasbad = bad.shape[0] > 1
    lv0 = lvl[0, 0]
    # scalar case: the float32 band |fv - lv| < tau (tau <= floor/2, float32) holds
    # for every float64 value in [lo, hi] (slack > the float32 rounding of fv and of
    # fv - lv); codes 1 above hi, 16 below lo. A degenerate band judges every pixel.
    big = 0.5 * np.float64(floor[0, 0])
    tau = np.float32(big)
    if np.float64(tau) > big:
        tau = np.nextafter(tau, np.float32(-np.inf))
    t8 = np.float64(tau)
    l8 = np.float64(lv0)
    sl = _SLACK * (abs(l8) + t8) + 1e-30
    hi = l8 + t8 - sl
    lo = l8 - t8 + sl
    allc = not (t8 > 1e-30 and lo < hi and abs(l8) + t8 < 1e38)
    wp = ((w + 7) // 8) * 8
    F = np.empty((3, w), np.float32)
    # E: 1 above the band, 16 below, per byte; column w mirrors w - 2 (reflect-101)
    nw = wp // 8 + 1
    E = np.zeros((3, 8 * nw), np.uint8)
    EW = E.view(np.uint64)
    MX = np.empty((3, w), np.float32)
    MN = np.empty((3, w), np.float32)
    cand = np.zeros(8 * nw, np.uint8)
    V = np.zeros(8 * nw + 16, np.uint8)  # one zero word either side
    VW = V.view(np.uint64)
    cw = cand.view(np.uint64)
    b1 = np.uint64(0x0101010101010101)
    n03 = b1 * np.uint64(3)
    n0f = b1 * np.uint64(15)
    u8 = np.uint64(8)
    u4 = np.uint64(4)
    u3 = np.uint64(3)
    u56 = np.uint64(56)
    u58 = np.uint64(58)
    z64 = np.uint64(0)
    one = np.uint64(1)
    udb = np.uint64(_DB)
    kpos = k >= 0
    f8v = np.float64(floor[0, 0])
    vec = kpos and not hasbad and not fmap and f8v > 0
    nf = 0
    for r in range(h):
        for j in range(0 if r == 0 else r + 1, min(r + 2, h)):
            s = j % 3
            if scal:
                for c in range(w):  # branch-free: vectorises
                    # codes as float selects: one float-to-int conversion per 4
                    # values instead of packing two compare masks (AVX2)
                    x = img[j, c]
                    a = 1.0 if x > hi else 0.0
                    b = 16.0 if x < lo else 0.0
                    E[s, c] = np.uint8(np.int32(a + b))
                E[s, w] = E[s, w - 2]
                continue
            nbadv = 0
            for c in range(w):
                x = img[j, c]
                lq = lvl[j, c] if lmap else lv0
                fq = floor[j, c] if fmap else floor[0, 0]
                okx = x - x == 0.0
                if hasbad:
                    okx = okx and not bad[j, c]
                fv = np.float32(x) if okx else lq
                nbadv += not (fv - fv == 0.0 and lq - lq == 0.0 and fq - fq == 0.0)
                F[s, c] = fv
            for c in range(w):
                a = F[s, c - 1 if c > 0 else 1]
                b = F[s, c]
                d = F[s, c + 1 if c < w - 1 else w - 2]
                MX[s, c] = max(max(a, b), d)
                MN[s, c] = min(min(a, b), d)
            if nbadv:
                for i in range(nf):  # leave mark all zero
                    q = l1[i]
                    mark[q // w, q % w] = 0
                return -1
        sm = (r - 1 if r > 0 else 1) % 3
        s0 = r % 3
        sp = (r + 1 if r < h - 1 else h - 2) % 3
        if scal:
            # SWAR over 8 columns: vertical then horizontal sums of the codes (a
            # nibble each: <= 9), candidates where a nibble reaches 5 or E != 0
            for jw in range(nw):  # vertical sums, bytewise (<= 48): vectorises
                VW[jw + 1] = EW[sm, jw] + EW[s0, jw] + EW[sp, jw]
            V[7] = V[9]  # column -1 is column 1 (column w mirrors w - 2 in E)
            e0 = EW[s0]
            for jw in range(nw):  # no carried state: vectorises
                va = VW[jw]
                vb = VW[jw + 1]
                vc = VW[jw + 2]
                nn = vb + ((vb << u8) | (va >> u56)) + ((vb >> u8) | (vc << u56))
                lo4 = nn & n0f
                hi4 = (nn >> u4) & n0f
                e = e0[jw]  # bit 0 of each byte: a code (1 or 16) or a count >= 5
                cw[jw] = (e | (e >> u4) | ((lo4 + n03) >> u3) | ((hi4 + n03) >> u3)) & b1
            if allc:
                for jw in range(nw):
                    cw[jw] = b1
        else:
            for c in range(w):
                hq = np.float64(max(max(MX[sm, c], MX[s0, c]), MX[sp, c]))
                lw = np.float64(min(min(MN[sm, c], MN[s0, c]), MN[sp, c]))
                lq = np.float64(lvl[r, c] if lmap else lv0)
                bq = 0.5 * np.float64(floor[r, c] if fmap else floor[0, 0])
                tq = bq - _SLACK * (abs(lq) + bq)
                cand[c] = (hq - lq > tq) | (lq - lw > tq)
        rm = r - 1 if r > 0 else 1
        rp = r + 1 if r < h - 1 else h - 2
        Im, I0, Ip = img[rm], img[r], img[rp]
        jpf = min(r + 2, h - 1)  # the band codes' row after next: one line per word
        for jw in range(nw):
            if jw < nw - 1:
                prefetch(img, (jpf, 8 * jw))
            x = cw[jw]
            if x == z64:
                continue
            c0 = 8 * jw
            if vec and c0 > 0 and c0 + 8 < w:
                # the prefilter below, its hot and dead parts in cheaper forms, for
                # the eight columns at once (vectorises): a pixel with a brighter
                # neighbour is not hot; one with fewer than 5 values >= hi8 is not
                # dead: 5 of the 8 neighbours in 4 opposite pairs put a pair >= hi8
                sk = z64
                for b in range(8):
                    c = c0 + b
                    x0, x1, x2 = Im[c - 1], Im[c], Im[c + 1]
                    x3, x4, x5 = I0[c - 1], I0[c], I0[c + 1]
                    x6, x7, x8 = Ip[c - 1], Ip[c], Ip[c + 1]
                    sx = ((x0 + x1) + (x2 + x3)) + ((x4 + x5) + (x6 + x7)) + x8
                    v8 = np.float64(np.float32(x4))
                    sl = 2.0 * _SLACK * (abs(v8) + f8v) + 1e-38
                    hi8 = v8 + f8v - sl
                    hv = v8 + sl
                    mx = max(max(max(x0, x1), max(x2, x3)), max(max(x5, x6), max(x7, x8)))
                    q = max(max(min(x0, x8), min(x1, x7)), max(min(x2, x6), min(x3, x5)))
                    ok = (sx - sx == 0.0) & (v8 - v8 == 0.0) & (mx > hv) & (q < hi8) & (x4 < hi8)
                    sk |= np.uint64(ok) << np.uint64(8 * b)
                x &= ~sk
            while x:
                # one bit per candidate byte: lowest set bit -> its column
                c = 8 * jw + np.int64(trailing_zeros(x) >> u3)
                x &= x - one
                if c >= w:
                    break
                cm = c - 1 if c > 0 else 1
                cp = c + 1 if c < w - 1 else w - 2
                fl = floor[r, c] if fmap else floor[0, 0]
                if not hasbad and fl > 0:
                    # _test's count on the raw values, its slack doubled (> the
                    # float32 rounding of the 9 values): no NaN/inf among them, so
                    # the filled values are their float32 roundings
                    x0, x1, x2 = Im[cm], Im[c], Im[cp]
                    x3, x4, x5 = I0[cm], I0[c], I0[cp]
                    x6, x7, x8 = Ip[cm], Ip[c], Ip[cp]
                    sx = ((x0 + x1) + (x2 + x3)) + ((x4 + x5) + (x6 + x7)) + x8
                    v8 = np.float64(np.float32(x4))
                    if sx - sx == 0.0 and v8 - v8 == 0.0:
                        f8 = np.float64(fl)
                        sl = 2.0 * _SLACK * (abs(v8) + f8) + 1e-38
                        lo8 = v8 - f8 + sl
                        hi8 = v8 + f8 - sl
                        if kpos:  # the cheaper skip of the eight-column test
                            hv = v8 + sl
                            mx = max(max(max(x0, x1), max(x2, x3)), max(max(x5, x6), max(x7, x8)))
                            if mx > hv:  # not the 3×3 maximum: not hot
                                q = max(
                                    max(min(x0, x8), min(x1, x7)), max(min(x2, x6), min(x3, x5))
                                )
                                if q < hi8 and x4 < hi8:  # nhi < 5: not dead
                                    continue
                        nlo = (x0 <= lo8) + (x1 <= lo8) + (x2 <= lo8) + (x3 <= lo8) + (x4 <= lo8)
                        nlo += (x5 <= lo8) + (x6 <= lo8) + (x7 <= lo8) + (x8 <= lo8)
                        nhi = (x0 >= hi8) + (x1 >= hi8) + (x2 >= hi8) + (x3 >= hi8) + (x4 >= hi8)
                        nhi += (x5 >= hi8) + (x6 >= hi8) + (x7 >= hi8) + (x8 >= hi8)
                        if kpos:
                            # an outlier is hot (the 3×3 maximum, nlo >= 5) or dead
                            # (m > v + floor: nhi >= 5), see the module docstring
                            hv = v8 + sl
                            mx = max(max(max(x0, x1), max(x2, x3)), max(max(x5, x6), max(x7, x8)))
                            if (nlo < 5 or mx > hv) and nhi < 5:
                                continue
                        elif nlo < 5 and nhi < 5:
                            continue
                v = _fv(img, bad, hasbad, lvl, lmap, lv0, r, c)
                if not v - v == 0.0:  # beyond float32
                    for i in range(nf):  # leave mark all zero
                        q = l1[i]
                        mark[q // w, q % w] = 0
                    return -1
                lq = lvl[r, c] if lmap else lv0
                s2 = rms2[r, c] if smap else rms2[0, 0]
                st, m = _test(
                    v,
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rm, cm),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rm, c),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rm, cp),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, r, cm),
                    v,
                    _fv(img, bad, hasbad, lvl, lmap, lv0, r, cp),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rp, cm),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rp, c),
                    _fv(img, bad, hasbad, lvl, lmap, lv0, rp, cp),
                    fl, lq, s2, k, g, rho, dr,
                )  # fmt: skip
                if st == 2:
                    l1[nf] = r * w + c
                    nf += 1
                    mark[r, c] = OUTLIER
                    refv[r, c] = m
    if nf == 0:
        return 0
    # second pass: a pixel without a first-pass outlier in its 3×3 sees the same
    # neighbourhood and value as in the first, so it is an outlier again only if it
    # was one, and then an outlier is in its 3×3 (itself): only the outliers' 3×3
    # need judging (marked LISTED2; rows with marks in ``act``), against the
    # cleaned values (outliers replaced by their first-pass medians)
    act = np.zeros(h, np.bool_)
    for i in range(nf):
        q = l1[i]
        r = q // w
        c = q - r * w
        for rr in range(max(r - 1, 0), min(r + 2, h)):
            act[rr] = True
            for cc in range(max(c - 1, 0), min(c + 2, w)):
                mark[rr, cc] |= LISTED2
    # judged against the cleaned values (outliers replaced by their first-pass
    # medians): a row with many marks from whole filled rows F and cleaned rows R
    # in 3-row rings (built once per row), the others read from the frame, mark
    # and refv around each marked pixel
    R = MX  # the map path's row maxima are not needed any more
    l2 = b1 * np.uint64(LISTED2)
    T9 = np.empty(9, np.float32)
    have = np.full(3, -1, np.int64)
    for r in range(h):
        if not act[r]:
            continue
        rm = r - 1 if r > 0 else 1
        rp = r + 1 if r < h - 1 else h - 2
        mw = mark[r].view(np.uint64)
        nmw = 0
        for jw in range(mw.size):
            nmw += mw[jw] != z64
        dense = 8 * nmw > mw.size
        if dense:
            for j in (rm, r, rp):
                s = j % 3
                if have[s] == j:
                    continue
                have[s] = j
                for c in range(w):
                    x = img[j, c]
                    okx = x - x == 0.0
                    if hasbad:
                        okx = okx and not bad[j, c]
                    fv = np.float32(x) if okx else (lvl[j, c] if lmap else lv0)
                    F[s, c] = fv
                    R[s, c] = refv[j, c] if mark[j, c] & OUTLIER else fv
        for jw in range(mw.size):
            x = mw[jw] & l2
            while x:
                b = _DBT[((x & (~x + one)) * udb) >> u58] >> 3
                x &= ~(np.uint64(255) << np.uint64(8 * b))
                c = 8 * jw + b
                cm = c - 1 if c > 0 else 1
                cp = c + 1 if c < w - 1 else w - 2
                xx = img[r, c]
                okc = xx - xx == 0.0 and not (hasbad and bad[r, c])
                lq = lvl[r, c] if lmap else lv0
                fl = floor[r, c] if fmap else floor[0, 0]
                s2 = rms2[r, c] if smap else rms2[0, 0]
                if dense:
                    sm, s0, sp = rm % 3, r % 3, rp % 3
                    st, _ = _test(
                        F[s0, c], R[sm, cm], R[sm, c], R[sm, cp], R[s0, cm], R[s0, c],
                        R[s0, cp], R[sp, cm], R[sp, c], R[sp, cp], fl, lq, s2, k, g, rho, dr,
                    )  # fmt: skip
                else:
                    i = 0
                    for jj in (rm, r, rp):
                        for cc in (cm, c, cp):
                            xj = img[jj, cc]
                            if mark[jj, cc] & OUTLIER:
                                a = refv[jj, cc]
                            elif xj - xj == 0.0 and not (hasbad and bad[jj, cc]):
                                a = np.float32(xj)
                            else:
                                a = lvl[jj, cc] if lmap else lv0
                            T9[i] = a
                            i += 1
                    st, _ = _test(
                        np.float32(xx) if okc else lq, T9[0], T9[1], T9[2], T9[3], T9[4],
                        T9[5], T9[6], T9[7], T9[8], fl, lq, s2, k, g, rho, dr,
                    )  # fmt: skip
                # NaN/--mask pixels are not tested (nor values beyond float32)
                if st == 2 and okc and np.isfinite(np.float32(xx)):
                    out[r, c] = True
    for i in range(nf):  # every mark is in an outlier's 3×3: leave mark all zero
        q = l1[i]
        r = q // w
        c = q - r * w
        for rr in range(max(r - 1, 0), min(r + 2, h)):
            for cc in range(max(c - 1, 0), min(c + 2, w)):
                mark[rr, cc] = 0
    return nf
