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
def _filter_px(a, b, d, lvl, cl, c, cr):
    """One pixel of the 3×3 default.conv filter of rows ``a``, ``b``, ``d`` minus
    ``lvl`` (columns ``cl``, ``c``, ``cr``), products summed in the kernel's
    row-major order."""
    k0, k1, k2 = 1.0 / 16.0, 2.0 / 16.0, 4.0 / 16.0
    return (
        k0 * (a[cl] - lvl)
        + k1 * (a[c] - lvl)
        + k0 * (a[cr] - lvl)
        + k1 * (b[cl] - lvl)
        + k2 * (b[c] - lvl)
        + k1 * (b[cr] - lvl)
        + k0 * (d[cl] - lvl)
        + k1 * (d[c] - lvl)
        + k0 * (d[cr] - lvl)
    )


@njit(cache=True)
def _smooth_row(a, b, d, lvl, o):
    """``o`` = row ``b`` of the 3×3 default.conv filter of the frame minus ``lvl``,
    ``a``/``d`` the rows above and below (already reflected at the frame's edge),
    border cv2.BORDER_REFLECT, products summed in the kernel's row-major order."""
    w = b.size
    k0, k1, k2 = 1.0 / 16.0, 2.0 / 16.0, 4.0 / 16.0
    o[0] = _filter_px(a, b, d, lvl, 0, 0, 1 if w > 1 else 0)  # left neighbour: itself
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
    o[c] = _filter_px(a, b, d, lvl, c - 1 if c > 0 else 0, c, c)  # right neighbour: itself


@njit(cache=True)
def smooth_subtract(img, lvl, out):
    """``out`` = 3×3 default.conv filter of ``img - lvl`` (scalar level), border
    cv2.BORDER_REFLECT, products summed in the kernel's row-major order (bitwise
    equal to cv2.filter2D on the subtracted frame, measured)."""
    h = img.shape[0]
    for r in range(h):
        _smooth_row(
            img[r - 1 if r > 0 else 0], img[r], img[r + 1 if r < h - 1 else h - 1], lvl, out[r]
        )


_IABS = np.int64(0x7FFFFFFFFFFFFFFF)


@njit(cache=True)
def _screen_row(x, y, ts, s, hs, pair):
    """The screen of one row: ``s[c + 1] = v[c] > ts`` with ``v = y + x`` (``pair``
    1) or ``x`` (0) (``s``: w + 2 bytes, the ends stay 0) and ``hs[c] = s[c] |
    s[c + 1] | s[c + 2]`` (a column or a horizontal neighbour passes); ``pair`` 2:
    no screen. Returns the largest ``|x|`` bit pattern."""
    xi = x.view(np.int64)  # signed: |x| bits are < 2^63 (AVX2 has no unsigned max)
    w = x.size
    m = np.int64(0)
    if pair == 2:
        for c in range(w):
            m = max(m, xi[c] & _IABS)
        return np.uint64(m)
    if pair == 1:
        for c in range(w):
            m = max(m, xi[c] & _IABS)
            s[c + 1] = (y[c] + x[c]) > ts
    else:
        for c in range(w):
            m = max(m, xi[c] & _IABS)
            s[c + 1] = x[c] > ts
    for c in range(w):
        hs[c] = (s[c] | s[c + 1]) | s[c + 2]
    return np.uint64(m)


@njit(cache=True)
def smooth_threshold(img, lvl, t, idx, val, raw):
    """:func:`smooth_subtract` and ``> t`` in one pass, without the filtered frame:
    the flat indices (raster order), filtered values and raw values of the pixels
    above ``t`` go to ``idx``, ``val``, ``raw`` (as many as fit). Returns their
    number (all of them, also those that did not fit) and the largest ``|value|``
    bit pattern of ``img`` (>= 0x7FF0... when a pixel is not finite).

    Two cheap tests before the exact filter, per 8-pixel word of a row:

    * a screen, one vectorised pass per row that also takes the row's largest
      ``|value|``; only the words with a screened pixel in columns -1..8 go on.
      Inner rows whose three rows have magnitudes <= ``l0 = 2^20 (|lvl| + |t|)``
      screen vertical pair sums: 16× the filter's weighted sum is the sum of the
      6 pair sums of rows (r-1, r) and (r, r+1), columns c-1..c+1, with weights
      1, 2, 1 (8 in all), so a pixel's filter can exceed ``t`` only if one of them
      exceeds
      ``2(lvl + t)`` minus 2^-37 of ``l0 + |lvl| + |t|`` and 1e-300 (the filter's
      and the pair sums' rounding are a few ulp of the magnitudes). Other rows
      (edges, larger or non-finite magnitudes) screen the raw values: a raw value
      in the 3×3 must exceed ``ts = lvl + t`` minus 2^-40 of ``|lvl| + |t|`` and
      1e-300 (the filter is a weighted mean with rounding errors of a few ulp of
      the terms; NaN and -inf never give a value above ``t``; a non-finite ``ts``
      passes everything);
    * on those (inner words, rows with magnitudes <= 1e300): 16× the filter of
      the raw values as separable sums (rows a + d + 2·b, then columns), against
      ``16(t + lvl)`` minus an error margin (2^-40 of the magnitudes, far above
      both sums' rounding) (docs/detection.md, Speed); word by word, or for the
      whole row at once when more than 2/3 of its words passed the screen. When
      48 of the first 64 rows were such rows (low thresholds), the rest of the
      frame skips the screen and takes the whole-row bound on every row.

    The words left get the exact filter, with :func:`smooth_subtract`'s arithmetic."""
    h, w = img.shape
    cap = idx.size
    nw = (w + 7) // 8
    s = np.zeros(w + 2, np.uint8)
    hs = np.zeros((3, 8 * nw), np.uint8)  # pair (or raw) screens, ring
    hq = np.zeros((3, 8 * nw), np.uint8)  # raw screens of rows r-1, r, r+1 on demand
    rm = np.zeros(3, np.uint64)
    bits = np.empty(1, np.uint64)
    fbits = bits.view(np.float64)
    wl = np.empty(nw, np.int64)
    ex = np.empty(8)
    vs = np.empty(10)
    vr = np.empty(w)  # a + d + 2b of a dense row
    fb = np.ones(8 * nw, np.uint8)  # its bound flags (the edge columns stay 1)
    fbu = fb.view(np.uint64)
    k0, k1, k2 = 1.0 / 16.0, 2.0 / 16.0, 4.0 / 16.0
    ts = (lvl + t) - ((abs(lvl) + abs(t)) * 2.0**-40 + 1e-300)
    if not (ts > -np.inf and ts < np.inf):
        ts = -np.inf
    # pair screen: rows with |x| <= l0
    l0 = 2.0**20 * (abs(lvl) + abs(t))
    tp = 2.0 * (lvl + t) - ((l0 + abs(lvl) + abs(t)) * 2.0**-37 + 1e-300)
    pair = h >= 3 and l0 <= 1e300 and tp > -np.inf and tp < np.inf
    n = 0
    skip = False
    ndense = 0
    if pair:
        rm[0] = _screen_row(img[0], img[0], ts, s, hq[0], 2)  # magnitudes only
    else:
        rm[0] = _screen_row(img[0], img[0], ts, s, hs[0], 0)
    mx = rm[0]
    for r in range(h):
        rn = r + 1 if r < h - 1 else h - 1
        ra = r - 1 if r > 0 else 0
        a = img[ra]
        b = img[r]
        d = img[rn]
        if r < h - 1:
            if skip:  # dense frame: no screen
                rm[rn % 3] = _screen_row(d, d, ts, s, hs[rn % 3], 2)
            elif pair:  # pair r: rows r, r + 1
                rm[rn % 3] = _screen_row(d, b, tp, s, hs[r % 3], 1)
            else:
                rm[rn % 3] = _screen_row(d, d, ts, s, hs[rn % 3], 0)
            mx = max(mx, rm[rn % 3])
        bits[0] = max(max(rm[ra % 3], rm[r % 3]), rm[rn % 3])
        lim = fbits[0] + abs(lvl) + abs(t)
        bnd = lim <= 1e300
        t16 = 16.0 * (t + lvl) - 16.0 * (lim * 2.0**-40 + 1e-300)
        nf = 0
        if skip:
            for j in range(nw):
                wl[j] = j
            nf = nw
        elif pair and 1 <= r < h - 1 and fbits[0] <= l0:
            ha = hs[(r - 1) % 3].view(np.uint64)
            hb = hs[r % 3].view(np.uint64)
            for j in range(nw):
                wl[nf] = j
                nf += (ha[j] | hb[j]) != 0
        else:
            if pair:
                _screen_row(a, a, ts, s, hq[0], 0)
                _screen_row(b, b, ts, s, hq[1], 0)
                _screen_row(d, d, ts, s, hq[2], 0)
                ha = hq[0].view(np.uint64)
                hb = hq[1].view(np.uint64)
                hd = hq[2].view(np.uint64)
            else:
                ha = hs[ra % 3].view(np.uint64)
                hb = hs[r % 3].view(np.uint64)
                hd = hs[rn % 3].view(np.uint64)
            for j in range(nw):
                wl[nf] = j
                nf += ((ha[j] | hb[j]) | hd[j]) != 0
        # a row with most words screened (low thresholds): the bound for the whole
        # row in two vectorised loops instead of word by word
        dense = bnd and 3 * nf > 2 * nw and w > 2
        ndense += dense
        if r == 63 and ndense >= 48:  # most rows so far: no screen from here on
            skip = True
        if dense:
            for c in range(w):
                vr[c] = (a[c] + d[c]) + (b[c] + b[c])
            for c in range(1, w - 1):
                fb[c] = ((vr[c - 1] + vr[c + 1]) + (vr[c] + vr[c])) > t16
        for q in range(nf):
            c0 = 8 * wl[q]
            if c0 >= 1 and c0 + 9 <= w and n + 8 <= cap:
                if dense:
                    if fbu[wl[q]] == 0:
                        continue
                elif bnd:
                    for i in range(10):
                        cc = c0 - 1 + i
                        vs[i] = (a[cc] + d[cc]) + (b[cc] + b[cc])
                    hit = False
                    for i in range(8):
                        hit |= ((vs[i] + vs[i + 2]) + (vs[i + 1] + vs[i + 1])) > t16
                    if not hit:
                        continue
                for i in range(8):
                    c = c0 + i
                    ex[i] = (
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
                base = r * w + c0
                for i in range(8):  # written always, kept if above
                    f = ex[i]
                    idx[n] = base + i
                    val[n] = f
                    raw[n] = b[c0 + i]
                    n += f > t
            else:
                for c in range(c0, min(c0 + 8, w)):
                    cl = c - 1 if c > 0 else 0
                    cr = c + 1 if c < w - 1 else w - 1
                    f = _filter_px(a, b, d, lvl, cl, c, cr)
                    if f > t:
                        if n < cap:
                            idx[n] = r * w + c
                            val[n] = f
                            raw[n] = b[c]
                        n += 1
    return n, mx


@njit(cache=True)
def subtract_threshold(img, lvl, t, idx, val, raw):
    """:func:`smooth_threshold` without the filter: the pixels with ``img - lvl > t``
    (flat indices, ``img - lvl``, ``img``); returns their number and the largest
    ``|img - lvl|`` bit pattern (>= 0x7FF0... when one is not finite). One
    vectorised pass per row (values, magnitudes, a flag byte per pixel), then the
    8-pixel words with a flag set are listed without a branch per pixel."""
    h, w = img.shape
    cap = idx.size
    n = 0
    mx = np.int64(0)
    nw = (w + 7) // 8
    row = np.empty(w, np.float64)
    ri = row.view(np.int64)
    flg = np.zeros(8 * nw, np.uint8)
    fu = flg.view(np.uint64)
    wl = np.empty(nw, np.int64)
    for r in range(h):
        b = img[r]
        m = np.int64(0)
        for c in range(w):
            row[c] = b[c] - lvl
            m = max(m, ri[c] & _IABS)
            flg[c] = row[c] > t
        mx = max(mx, m)
        nf = 0
        for j in range(nw):  # the flagged words, without a branch per word
            wl[nf] = j
            nf += fu[j] != 0
        base = r * w
        for q in range(nf):
            c0 = 8 * wl[q]
            c1 = min(c0 + 8, w)
            if n + 8 <= cap:
                for c in range(c0, c1):  # written always, kept if above
                    idx[n] = base + c
                    val[n] = row[c]
                    raw[n] = b[c]
                    n += flg[c]
            else:
                for c in range(c0, c1):
                    if flg[c]:
                        if n < cap:
                            idx[n] = base + c
                            val[n] = row[c]
                            raw[n] = b[c]
                        n += 1
    return n, np.uint64(mx)


@njit(cache=True)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def _cmp_row(val, vi, rstart, rrow, rc0, rc1, k, row, c):
    """``vi`` >= the float32 values of the pixels in columns c-1..c+1 of row ``row``,
    scanning its runs from ``k`` (no earlier run of that row reaches column c - 1)?"""
    n = rrow.size
    while k < n and rrow[k] == row and rc0[k] <= c + 1:
        if rc1[k] >= c - 1:
            for cc in range(max(c - 1, rc0[k]), min(c + 1, rc1[k]) + 1):
                if not vi >= np.float32(val[rstart[k] + cc - rc0[k]]):
                    return False
        k += 1
    return True


@njit(cache=True)
def label_list(idx, val, h, w, tlm):
    """8-connected components of the pixels ``idx`` (flat indices, raster order, of
    an (h, w) frame): runs of consecutive pixels, union-find over the runs. Labels
    1..nlab-1 are numbered as cv2.connectedComponents numbers them (by each
    component's first 2×2 block in raster order of the blocks). Returns
    ``(rows, cols, lab, nlab, lm, area)`` (``area``: pixels per label, label 0's
    is 0, as np.bincount(lab, minlength=nlab)): ``lm`` tells the pixels with ``val >= tlm``
    whose float32 value is >= every 8-neighbour's in the list (a pixel not in the
    list is below the threshold, hence below every listed one); no pixel with
    ``tlm`` = +inf."""
    n = idx.size
    rows = np.empty(n, np.int64)
    cols = np.empty(n, np.int64)
    rrow = np.empty(n + 1, np.int64)  # per run: row, first and last column, first pixel
    rc0 = np.empty(n, np.int64)
    rc1 = np.empty(n, np.int64)
    rstart = np.empty(n + 1, np.int64)
    rowbase = 0
    nextrow = 0
    cur_r = 0
    nrun = 0
    last = -2
    for i in range(n):
        f = idx[i]
        newrow = f >= nextrow
        if newrow:
            cur_r = f // w
            rowbase = cur_r * w
            nextrow = rowbase + w
        c = f - rowbase
        rows[i] = cur_r
        cols[i] = c
        if f != last + 1 or newrow:  # a new run
            rrow[nrun] = cur_r
            rc0[nrun] = c
            rstart[nrun] = i
            nrun += 1
        rc1[nrun - 1] = c
        last = f
    rstart[nrun] = n
    rend = rstart[1 : nrun + 1]
    rrow, rc0, rc1, rstart = rrow[:nrun], rc0[:nrun], rc1[:nrun], rstart[:nrun]
    # union-find over the runs: a run touches the runs of the row above that overlap
    # it widened by one column (8-connectivity); parents point to smaller run ids
    parent = np.arange(nrun)
    up0 = np.empty(nrun, np.int64)  # per run: the first run above that may touch it
    q = 0
    for k in range(nrun):
        r = rrow[k]
        while q < k and (rrow[q] < r - 1 or (rrow[q] == r - 1 and rc1[q] < rc0[k] - 1)):
            q += 1
        up0[k] = q
        j = q
        while j < k and rrow[j] == r - 1 and rc0[j] <= rc1[k] + 1:
            a = _find(parent, j)
            b = _find(parent, k)
            if a < b:
                parent[b] = a
            elif b < a:
                parent[a] = b
            j += 1
    nroot = 0
    for k in range(nrun):  # parent[k] < k for every non-root: one pass flattens
        if parent[k] == k:
            nroot += 1
        else:
            parent[k] = parent[parent[k]]
    big = np.int64(1) << 62
    key = np.full(nrun, big, np.int64)
    w2 = (w + 1) // 2
    for k in range(nrun):  # a run's first block is its first pixel's
        kk = (rrow[k] // 2) * w2 + rc0[k] // 2
        p = parent[k]
        if kk < key[p]:
            key[p] = kk
    roots = np.empty(nroot, np.int64)
    rk = np.empty(nroot, np.int64)
    m = 0
    for k in range(nrun):
        if parent[k] == k:
            roots[m] = k
            rk[m] = key[k]
            m += 1
    order = np.argsort(rk)
    newid = np.zeros(nrun, np.int64)
    for t in range(nroot):
        newid[roots[order[t]]] = t + 1
    lab = np.empty(n, np.int64)
    area = np.zeros(nroot + 1, np.int64)
    for k in range(nrun):
        lk = newid[parent[k]]
        area[lk] += rend[k] - rstart[k]
        for i in range(rstart[k], rend[k]):
            lab[i] = lk
    # local maxima: left/right in the run, then the runs of the rows above and below
    lm = np.zeros(n, np.bool_)
    if tlm == np.inf:
        return rows, cols, lab, nroot + 1, lm, area
    q = 0
    for k in range(nrun):
        r = rrow[k]
        while q < nrun and (rrow[q] <= r or (rrow[q] == r + 1 and rc1[q] < rc0[k] - 1)):
            q += 1
        dn = q  # the first run below that may touch run k
        i0, i1 = rstart[k], rend[k]
        for i in range(i0, i1):
            if not val[i] >= tlm:
                continue
            vi = np.float32(val[i])
            if i > i0 and not vi >= np.float32(val[i - 1]):
                continue
            if i < i1 - 1 and not vi >= np.float32(val[i + 1]):
                continue
            c = cols[i]
            if not _cmp_row(val, vi, rstart, rrow, rc0, rc1, up0[k], r - 1, c):
                continue
            if not _cmp_row(val, vi, rstart, rrow, rc0, rc1, dn, r + 1, c):
                continue
            lm[i] = True
    return rows, cols, lab, nroot + 1, lm, area


@njit(cache=True)
def local_max_image(det, rows, cols):
    """Per listed pixel: its float32 detection value is >= each 8-neighbour's
    (coordinates clipped to the frame, as cv2.dilate's replicated border)."""
    h, w = det.shape
    n = rows.size
    lm = np.ones(n, np.bool_)
    for i in range(n):
        r, c = rows[i], cols[i]
        v = np.float32(det[r, c])
        for dr in range(-1, 2):
            rr = min(max(r + dr, 0), h - 1)
            for dc in range(-1, 2):
                if dr == 0 and dc == 0:
                    continue
                cc = min(max(c + dc, 0), w - 1)
                if not v >= np.float32(det[rr, cc]):
                    lm[i] = False
    return lm


@njit(cache=True)
def clean_moments(rows, cols, lab, v, nlab, sel):
    """_clean's per-label weighted centre and second moments (weights max(v, 0)),
    summed in list order as np.bincount does, for the labels with ``sel`` (0 for the
    others); and each label's brightest pixel (:func:`label_argmax`). Sums run in
    registers along each run of equal labels (the same additions in the same order)."""
    m0 = np.zeros(nlab)
    sx = np.zeros(nlab)
    sy = np.zeros(nlab)
    best = np.zeros(nlab, np.int64)
    seen = np.zeros(nlab, np.bool_)
    n = lab.size
    i = 0
    while i < n:
        lb = lab[i]
        if not seen[lb]:
            seen[lb] = True
            best[lb] = i
        be = best[lb]
        bv = v[be]
        if sel[lb]:
            a0, a1, a2 = m0[lb], sx[lb], sy[lb]
            while i < n and lab[i] == lb:
                wv = max(v[i], 0.0)
                a0 += wv
                a1 += wv * cols[i]
                a2 += wv * rows[i]
                if v[i] > bv:
                    be = i
                    bv = v[i]
                i += 1
            m0[lb], sx[lb], sy[lb] = a0, a1, a2
        else:
            while i < n and lab[i] == lb:
                if v[i] > bv:
                    be = i
                    bv = v[i]
                i += 1
        best[lb] = be
    mx = np.empty(nlab)
    my = np.empty(nlab)
    for lb in range(nlab):
        den = max(m0[lb], 1e-300)
        mx[lb] = sx[lb] / den
        my[lb] = sy[lb] / den
    sxx = np.zeros(nlab)
    syy = np.zeros(nlab)
    sxy = np.zeros(nlab)
    i = 0
    while i < n:
        lb = lab[i]
        if not sel[lb]:
            while i < n and lab[i] == lb:
                i += 1
            continue
        a0, a1, a2 = sxx[lb], syy[lb], sxy[lb]
        cx, cy = mx[lb], my[lb]
        while i < n and lab[i] == lb:
            wv = max(v[i], 0.0)
            dx = cols[i] - cx
            dy = rows[i] - cy
            a0 += wv * dx * dx
            a1 += wv * dy * dy
            a2 += wv * dx * dy
            i += 1
        sxx[lb], syy[lb], sxy[lb] = a0, a1, a2
    for lb in range(nlab):
        den = max(m0[lb], 1e-300)
        sxx[lb] /= den
        syy[lb] /= den
        sxy[lb] /= den
    return mx, my, sxx, syy, sxy, best


@njit(cache=True)
def ball_pairs(cx, cy, reach, px, py):
    """(i, j) pairs with point j (px, py) within ``reach[i]`` of centre i."""
    nb, ns = cx.size, px.size
    cnt = 0
    for i in range(nb):
        r2 = reach[i] * reach[i]
        for j in range(ns):
            dx = px[j] - cx[i]
            dy = py[j] - cy[i]
            if dx * dx + dy * dy <= r2:
                cnt += 1
    bi = np.empty(cnt, np.int64)
    sj = np.empty(cnt, np.int64)
    k = 0
    for i in range(nb):
        r2 = reach[i] * reach[i]
        for j in range(ns):
            dx = px[j] - cx[i]
            dy = py[j] - cy[i]
            if dx * dx + dy * dy <= r2:
                bi[k] = i
                sj[k] = j
                k += 1
    return bi, sj


@njit(cache=True)
def object_stats(rows, cols, lab, raw, lv, ok, nlab, flat, out):
    """components._objects in one kernel: per label area, bbox (as
    :func:`list_bbox`), brightest valid pixel (index into the list) and flux (valid
    pixels, list order) of the values ``raw - lv`` (``lv``: one level, or one per
    pixel); ``ok``: the valid pixels, or empty when all are. The brightest pixel: the first in list order, or where
    several tie (a saturated plateau) the tied pixel nearest their mean position
    (ties again: the first), as the numpy code before (bincount means, a stable
    argsort of the squared distances). Sums run in registers along each run of
    equal labels (same additions, same order). With a non-empty ``out`` (the flat
    label image) also ``out[flat] = lab``."""
    if out.size:
        for i in range(lab.size):
            out[flat[i]] = lab[i]
    one = lv.size == 1
    allok = ok.size == 0
    area = np.zeros(nlab, np.int64)
    flux = np.zeros(nlab)
    best = np.zeros(nlab, np.int64)
    bkey = np.full(nlab, -np.inf)
    cnt = np.zeros(nlab, np.int64)  # pixels equal to the (finite) running maximum
    seen = np.zeros(nlab, np.bool_)
    big = np.int64(1) << 62
    x0 = np.full(nlab, big, np.int64)
    y0 = np.full(nlab, big, np.int64)
    x1 = np.full(nlab, -1, np.int64)
    y1 = np.full(nlab, -1, np.int64)
    n = lab.size
    i = 0
    while i < n:
        lb = lab[i]
        ar, fl, nt = area[lb], flux[lb], cnt[lb]
        if not seen[lb]:
            seen[lb] = True
            best[lb] = i
            bkey[lb] = raw[i] - lv[0 if one else i] if allok or ok[i] else -np.inf
        be, bk = best[lb], bkey[lb]
        a0, b0, a1, b1 = x0[lb], y0[lb], x1[lb], y1[lb]
        while i < n and lab[i] == lb:
            ar += 1
            if allok or ok[i]:
                key = raw[i] - lv[0 if one else i]
                fl += key
            else:
                key = -np.inf
                fl += 0.0
            if key > bk:
                be = i
                bk = key
                nt = 1 if np.isfinite(key) else 0
            elif key == bk and np.isfinite(key):
                nt += 1
            c, r = cols[i], rows[i]
            a0 = min(a0, c)
            a1 = max(a1, c)
            b0 = min(b0, r)
            b1 = max(b1, r)
            i += 1
        area[lb], flux[lb], best[lb], bkey[lb], cnt[lb] = ar, fl, be, bk, nt
        x0[lb], y0[lb], x1[lb], y1[lb] = a0, b0, a1, b1
    bbox = np.zeros((nlab, 4), np.int64)
    tie = False
    for lb in range(nlab):
        if x1[lb] >= 0:
            bbox[lb, 0] = x0[lb]
            bbox[lb, 1] = y0[lb]
            bbox[lb, 2] = x1[lb] - x0[lb] + 1
            bbox[lb, 3] = y1[lb] - y0[lb] + 1
        if cnt[lb] > 1:
            tie = True
    if tie:
        sr = np.zeros(nlab)
        sc = np.zeros(nlab)
        for i in range(n):  # only labels with a tie (one pixel at the max: no change)
            lb = lab[i]
            if cnt[lb] <= 1:
                continue
            key = raw[i] - lv[0 if one else i] if allok or ok[i] else -np.inf
            if key == bkey[lb] and np.isfinite(key):
                sr[lb] += rows[i]
                sc[lb] += cols[i]
        for lb in range(nlab):
            m = max(cnt[lb], 1)
            sr[lb] = sr[lb] / m
            sc[lb] = sc[lb] / m
        d2best = np.full(nlab, np.inf)
        for i in range(n):
            lb = lab[i]
            if cnt[lb] <= 1:
                continue
            key = raw[i] - lv[0 if one else i] if allok or ok[i] else -np.inf
            if key == bkey[lb] and np.isfinite(key):
                dr = rows[i] - sr[lb]
                dc = cols[i] - sc[lb]
                d2 = dr * dr + dc * dc
                if d2 < d2best[lb]:
                    d2best[lb] = d2
                    best[lb] = i
    return area, bbox, best, flux


@njit(cache=True)
def grow_leaves(rows, cols, leaf, comp, root_of, hh, ww, maxit):
    """Deblending's last step: grow the leaves over the unassigned pixels (leaf 0)
    of their own component, one 3×3 dilation per round (all pixels of a round see
    the previous round's leaves), at most ``maxit`` rounds; as the cv2.dilate loop
    before (the largest leaf id in the clipped 3×3, taken where its component is
    the pixel's). ``rows``, ``cols``: the pixels inside an (hh, ww) region,
    ``comp``: their component ids, ``root_of``: component of each leaf id."""
    n = rows.size
    img = np.zeros((hh, ww), np.int64)
    for i in range(n):
        img[rows[i], cols[i]] = leaf[i]
    todo = np.empty(n, np.int64)
    nt = 0
    for i in range(n):
        if leaf[i] == 0:
            todo[nt] = i
            nt += 1
    new = np.empty(n, np.int64)
    for _ in range(maxit):
        if nt == 0:
            break
        hit = False
        for k in range(nt):
            i = todo[k]
            r, c = rows[i], cols[i]
            g = 0
            for rr in range(max(r - 1, 0), min(r + 2, hh)):
                for cc in range(max(c - 1, 0), min(c + 2, ww)):
                    g = max(g, img[rr, cc])
            if g > 0 and root_of[g] == comp[i]:
                new[k] = g
                hit = True
            else:
                new[k] = 0
        if not hit:
            break
        m = 0
        for k in range(nt):
            i = todo[k]
            if new[k] > 0:
                leaf[i] = new[k]
                img[rows[i], cols[i]] = new[k]
            else:
                todo[m] = i
                m += 1
        nt = m
    return leaf
