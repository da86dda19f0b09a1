"""numba kernels of the cutouts and of the moment sums over a batch (issue 10 speed):
one pass over the windows instead of numpy fancy indexing with many (n, h, w)
temporaries.

The sums reproduce numpy's summation order exactly, so that the results are bit
for bit those of the numpy expressions they replace:

* ``a.sum(axis=(1, 2))`` / ``a.sum(axis=2)`` of a C-contiguous (n, h, w) float64
  array: ``0.0 +`` numpy's pairwise sum of the ``h·w`` (``w``) contiguous values
  (:func:`pairwise`, numpy's ``pairwise_sum``: 8 accumulators up to 128 values,
  halves beyond);
* ``a.sum(axis=1)`` (w >= 2): rows added in order to a zero start;
* ``np.einsum("nhw,nh,nw->n", a, dy, dx)`` (h >= 3): one accumulator over the
  rows and columns in order, of ``a·dy·dx`` left to right.

``tests/test_cut_speed.py`` checks each against numpy on random arrays. Callers use
these kernels only for C-contiguous arrays (frames, and (n, h, w) cutouts with
``h, w >= 3``) and keep the numpy expressions otherwise.

Style: the arrays are indexed flat with ``_u(i)`` (an unsigned index: numba then
emits no negative-index wraparound, which kept LLVM from vectorising the loops) and
no views are taken inside loops (each costs a reference-count update).

Every kernel uses ``error_model="numpy"``: a division by 0 gives inf / NaN as in
numpy, not ZeroDivisionError.

Import through :func:`spotcli.jit.kernels` (cache set-up).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import uint64 as _u

from spotcli.detect._prefetch import prefetch

# spotcli.flags.Flag bits (plain ints for numba)
_SATURATED = 2
_CLIPPED = 4
_NEIGHBOR = 8
_FAILED = 16
_MASKED = 64
_BAD_PIXEL = 512


@njit(cache=True, inline="always", error_model="numpy")
def _pw0(a, lo, n):
    """numpy's pairwise sum of ``a[lo:lo + n]`` for ``n <= 128``: 8 accumulators."""
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += a[_u(i)]
        return res
    r0 = a[_u(lo)]
    r1 = a[_u(lo + 1)]
    r2 = a[_u(lo + 2)]
    r3 = a[_u(lo + 3)]
    r4 = a[_u(lo + 4)]
    r5 = a[_u(lo + 5)]
    r6 = a[_u(lo + 6)]
    r7 = a[_u(lo + 7)]
    for j in range(1, n // 8):
        i = lo + 8 * j
        r0 += a[_u(i)]
        r1 += a[_u(i + 1)]
        r2 += a[_u(i + 2)]
        r3 += a[_u(i + 3)]
        r4 += a[_u(i + 4)]
        r5 += a[_u(i + 5)]
        r6 += a[_u(i + 6)]
        r7 += a[_u(i + 7)]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(lo + n - n % 8, lo + n):
        res += a[_u(i)]
    return res


@njit(cache=True, error_model="numpy")
def _pw1(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw0(a, lo, n2) + _pw0(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw2(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw1(a, lo, n2) + _pw1(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw3(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw2(a, lo, n2) + _pw2(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw4(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw3(a, lo, n2) + _pw3(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw5(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw4(a, lo, n2) + _pw4(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw6(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw5(a, lo, n2) + _pw5(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw7(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw6(a, lo, n2) + _pw6(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw8(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw7(a, lo, n2) + _pw7(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw9(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw8(a, lo, n2) + _pw8(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def _pw10(a, lo, n):
    if n <= 128:
        return _pw0(a, lo, n)
    n2 = n // 2
    n2 -= n2 % 8
    return _pw9(a, lo, n2) + _pw9(a, lo + n2, n - n2)


#: largest ``n`` :func:`pairwise` takes (numpy's halving reaches <= 128 in 10 steps)
PAIRWISE_MAX = 122888


@njit(cache=True, inline="always", error_model="numpy")
def pairwise(a, lo, n):
    """numpy's pairwise sum of ``a[lo:lo + n]`` (1-D float64), same order: 8
    accumulators up to 128 values, else the halves (at multiples of 8) added. A fixed
    chain of functions instead of recursion (numba's on-disk cache mishandles
    recursive functions), entered at the depth ``n`` needs; ``n <= PAIRWISE_MAX``."""
    if n <= 128:
        return _pw0(a, lo, n)
    return _pw_deep(a, lo, n)


@njit(cache=True, error_model="numpy")
def _pw_deep(a, lo, n):
    if n <= 248:
        return _pw1(a, lo, n)
    if n <= 488:
        return _pw2(a, lo, n)
    if n <= 968:
        return _pw3(a, lo, n)
    if n <= 1928:
        return _pw4(a, lo, n)
    if n <= 3848:
        return _pw5(a, lo, n)
    if n <= 7688:
        return _pw6(a, lo, n)
    if n <= 15368:
        return _pw7(a, lo, n)
    if n <= 30728:
        return _pw8(a, lo, n)
    if n <= 61448:
        return _pw9(a, lo, n)
    return _pw10(a, lo, n)


@njit(cache=True, inline="always", error_model="numpy")
def _sums(buf, lo, h, w, colp, cl, rowp, rl):
    """numpy's ``.sum(axis=(1, 2))`` (returned), ``.sum(axis=1)`` (into
    ``colp[cl:cl + w]``) and ``.sum(axis=2)`` (into ``rowp[rl:rl + h]``) of one (h, w)
    cutout held flat in ``buf[lo:lo + h·w]``. Three functions that LLVM keeps apart:
    with the pairwise sums inlined into one loop body the same sums took 2.2x as long."""
    _colsum(buf, lo, h, w, colp, cl)
    _rowsum(buf, lo, h, w, rowp, rl)
    return _total(buf, lo, h * w)


@njit(cache=True, error_model="numpy")
def _colsum(buf, lo, h, w, colp, cl):
    """``colp[cl:cl + w]`` = the column sums (rows added in order to 0)."""
    for c in range(cl, cl + w):
        colp[_u(c)] = 0.0
    for r in range(h):
        q = lo + r * w
        for c in range(w):
            colp[_u(cl + c)] += buf[_u(q + c)]


@njit(cache=True, error_model="numpy")
def _rowsum(buf, lo, h, w, rowp, rl):
    """``rowp[rl:rl + h]`` = ``0.0 +`` the pairwise row sums."""
    for r in range(h):
        rowp[_u(rl + r)] = 0.0 + pairwise(buf, lo + r * w, w)


@njit(cache=True, error_model="numpy")
def _total(buf, lo, n):
    """``0.0 +`` the pairwise sum of ``buf[lo:lo + n]`` (a function of its own: see
    :func:`_sums`)."""
    return 0.0 + pairwise(buf, lo, n)


# ------------------------------------------------------------------ cutouts


@njit(cache=True, inline="always", error_model="numpy")
def _prefetch_rows(a, lo, n, rows, stride):
    """Prefetch ``rows`` rows of ``n`` elements of the flat array ``a``, the first at
    ``lo``, ``stride`` elements apart: every 64-byte line they touch."""
    step = max(64 // a.itemsize, 1)
    for r in range(rows):
        src = lo + r * stride
        for c in range(0, n, step):
            prefetch(a, _u(src + c))
        prefetch(a, _u(src + n - 1))


#: windows ahead of the one being cut whose frame rows :func:`cut_windows` prefetches
#: (the frame and label rows of a window are 13+ scattered lines each; without the
#: prefetch each window waited for its own cache misses: 383 13x13 windows right after
#: detection 395 -> 277 us)
PREFETCH_AHEAD = 6


@njit(cache=True, inline="always", error_model="numpy")
def _prefetch_window(im, lb_, bd, has_bad, ht, has_hot, lvf, has_level, ys, xs, n, hh, ww):
    """Prefetch the frame rows window ``(ys, xs)`` (side ``n``) will read, if it lies
    inside the frame (:func:`cut_windows`'s fast path)."""
    if ys < 0 or xs < 0 or ys + n > hh or xs + n > ww:
        return
    lo = ys * ww + xs
    _prefetch_rows(im, lo, n, n, ww)
    _prefetch_rows(lb_, lo, n, n, ww)
    if has_bad:
        _prefetch_rows(bd, lo, n, n, ww)
    if has_hot:
        _prefetch_rows(ht, lo, n, n, ww)
    if has_level:
        _prefetch_rows(lvf, lo, n, n, ww)


@njit(cache=True, error_model="numpy")
def cut_windows(
    img,
    bad,
    has_bad,
    hot,
    has_hot,
    labels,
    level,
    has_level,
    lvl_peak,
    y0,
    x0,
    own,
    saturation,
    data,
    mask,
    foot,
    oth,
    flags,
):
    """Fill the (m, n, n) windows with origins ``(y0, x0)``: ``data`` (0 off the
    mask; a mesh level flattened as ``(raw - level) + lvl_peak``), ``mask`` (in the
    frame, finite, not ``bad``, finite after the flattening), ``foot`` (label
    ``own``), ``oth`` (another label) and the flag bits of the window OR-ed into
    ``flags`` (as ``cutouts.cut_batches`` defines them). C-contiguous frames.

    Windows inside the frame: the rows are gathered first, then one loop over the
    window's pixels; the rows of the window :data:`PREFETCH_AHEAD` further on are
    prefetched meanwhile. Clipped windows: :func:`_cut_clipped`, pixel by pixel."""
    hh, ww = img.shape
    m, n, _ = data.shape
    npx = n * n
    im = img.reshape(-1)
    lb_ = labels.reshape(-1)
    bd = bad.reshape(-1)
    ht = hot.reshape(-1)
    lvf = level.reshape(-1)
    dfl = data.reshape(-1)
    mfl = mask.reshape(-1)
    ffl = foot.reshape(-1)
    ofl = oth.reshape(-1)
    lab = np.empty(npx, labels.dtype)
    bb = np.zeros(npx, np.bool_)
    hb = np.zeros(npx, np.bool_)
    lv = np.empty(npx)
    ahead = PREFETCH_AHEAD
    for k in range(min(ahead, m)):
        _prefetch_window(im, lb_, bd, has_bad, ht, has_hot, lvf, has_level, y0[k], x0[k], n, hh, ww)
    for k in range(m):
        ys = y0[k]
        xs = x0[k]
        if k + ahead < m:
            ya, xa = y0[k + ahead], x0[k + ahead]
            _prefetch_window(im, lb_, bd, has_bad, ht, has_hot, lvf, has_level, ya, xa, n, hh, ww)
        if ys < 0 or xs < 0 or ys + n > hh or xs + n > ww:
            _cut_clipped(
                img, bad, has_bad, hot, has_hot, labels, level, has_level, lvl_peak[k],
                ys, xs, own[k], saturation, data[k], mask[k], foot[k], oth[k], flags, k,
            )  # fmt: skip
            continue
        lo = k * npx
        for r in range(n):
            src = (ys + r) * ww + xs
            q = r * n
            for c in range(n):
                dfl[_u(lo + q + c)] = im[_u(src + c)]
            for c in range(n):
                lab[_u(q + c)] = lb_[_u(src + c)]
            if has_bad:
                for c in range(n):
                    bb[_u(q + c)] = bd[_u(src + c)]
            if has_hot:
                for c in range(n):
                    hb[_u(q + c)] = ht[_u(src + c)]
            if has_level:
                for c in range(n):
                    lv[_u(q + c)] = lvf[_u(src + c)]
        ok = own[k]
        lp = lvl_peak[k]
        any_b = False
        any_h = False
        any_o = False
        any_s = False
        for i in range(npx):
            iu = _u(i)
            ju = _u(lo + i)
            raw = dfl[ju]
            g = ((raw - raw) == 0.0) & (not bb[iu])  # finite, not bad
            h = hb[iu]
            any_h |= h
            any_b |= (not g) & (not h)
            lb = lab[iu]
            fp = lb == ok
            o = (lb != 0) & (not fp)
            ffl[ju] = fp
            ofl[ju] = o
            any_o |= o
            any_s |= g & (raw >= saturation)
            if has_level:
                v = (raw - lv[iu]) + lp
                g = g & ((v - v) == 0.0)
                dfl[ju] = v if g else 0.0
            else:
                dfl[ju] = raw if g else 0.0
            mfl[ju] = g
        flags[k] |= (
            (_MASKED if any_b else 0)
            | (_BAD_PIXEL if any_h else 0)
            | (_NEIGHBOR if any_o else 0)
            | (_SATURATED if any_s else 0)
        )


@njit(cache=True, error_model="numpy")
def _cut_clipped(
    img, bad, has_bad, hot, has_hot, labels, level, has_level, lp,
    ys, xs, ok, saturation, data, mask, foot, oth, flags, k,
):  # fmt: skip
    """:func:`cut_windows` for one window that the frame border clips."""
    hh, ww = img.shape
    n = data.shape[0]
    bits = _CLIPPED
    for r in range(n):
        y = ys + r
        for c in range(n):
            x = xs + c
            if y < 0 or y >= hh or x < 0 or x >= ww:
                data[r, c] = 0.0
                mask[r, c] = False
                foot[r, c] = False
                oth[r, c] = False
                continue
            raw = img[y, x]
            good = math.isfinite(raw)
            if has_bad and bad[y, x]:
                good = False
            if has_hot and hot[y, x]:
                bits |= _BAD_PIXEL
            elif not good:
                bits |= _MASKED
            lab = labels[y, x]
            fp = lab == ok
            o = lab != 0 and not fp
            foot[r, c] = fp
            oth[r, c] = o
            if o:
                bits |= _NEIGHBOR
            if good and raw >= saturation:
                bits |= _SATURATED
            v = raw
            if has_level:
                v = (raw - level[y, x]) + lp
                good = good and math.isfinite(v)
            data[r, c] = v if good else 0.0
            mask[r, c] = good
    flags[k] |= bits


@njit(cache=True, error_model="numpy")
def nearest_chebyshev(px, py):
    """Chebyshev (max-norm) distance of each point to its nearest other point
    (integer coordinates, n >= 2); 0 for a duplicate."""
    order = np.argsort(px)
    return _nearest(order, px[order], py[order])


@njit(cache=True, error_model="numpy")
def _nearest(order, xs, ys):
    """:func:`nearest_chebyshev` of the points sorted by x (``order``)."""
    n = xs.size
    out = np.empty(n, np.int64)
    for a in range(n):
        best = np.int64(1) << 62
        b = a + 1
        while b < n and xs[b] - xs[a] < best:
            d = max(xs[b] - xs[a], abs(ys[b] - ys[a]))
            if d < best:
                best = d
            b += 1
        b = a - 1
        while b >= 0 and xs[a] - xs[b] < best:
            d = max(xs[a] - xs[b], abs(ys[b] - ys[a]))
            if d < best:
                best = d
            b -= 1
        out[order[a]] = best
    return out


@njit(cache=True, error_model="numpy")
def _scan_pairs(px, py, half, order, xs, ii, jj, fill):
    cnt = 0
    n = px.size
    for a in range(n):
        i = order[a]
        hf = half[i]
        for step in (1, -1):
            b = a + step
            while b >= 0 and b < n and abs(xs[b] - xs[a]) <= hf:
                j = order[b]
                if abs(py[j] - py[i]) <= hf:
                    if fill:
                        ii[cnt] = i
                        jj[cnt] = j
                    cnt += 1
                b += step
    return cnt


@njit(cache=True, error_model="numpy")
def window_pairs(px, py, half):
    """All ``(i, j)``, ``j != i``, with ``|px[j] - px[i]| <= half[i]`` and
    ``|py[j] - py[i]| <= half[i]`` (integer coordinates), in no particular order."""
    order = np.argsort(px)
    xs = px[order]
    none = np.empty(0, np.int64)
    cnt = _scan_pairs(px, py, half, order, xs, none, none, False)
    ii = np.empty(cnt, np.int64)
    jj = np.empty(cnt, np.int64)
    _scan_pairs(px, py, half, order, xs, ii, jj, True)
    return ii, jj


@njit(cache=True, error_model="numpy")
def window_plan(bw, bh, px, py, auto, fixed, scale, margin):
    """``cutouts.window_sizes`` and ``cutouts.neighbor_peaks`` in one call (integer
    peaks and boxes): the window sides (``auto``: box × ``scale`` + 2·``margin``, odd,
    >= 5, grown to a neighbour peak <= 3 px beyond; else ``fixed``), the (n, K, 2)
    neighbour table and whether two neighbours of one spot are equally far (then the
    caller takes the k-d tree's order). Neighbours are ordered by squared distance:
    for integer offsets the same order as ``hypot``, whose values differ exactly when
    the squares do."""
    n = px.size
    side = np.empty(n, np.int64)
    for i in range(n):
        if auto:
            v = np.int64(math.ceil(max(bw[i], bh[i]) * scale)) + 2 * margin
            v = max(v, 5)
            side[i] = v + 1 if v % 2 == 0 else v
        else:
            side[i] = fixed
    order = np.argsort(px)
    xs = px[order]
    if auto and n > 1:
        dn = _nearest(order, xs, py[order])
        for i in range(n):
            half = side[i] // 2
            if dn[i] > half and dn[i] <= half + 3:
                half = min(dn[i] + 1, 2 * half)
            side[i] = 2 * half + 1
    if n < 2:
        return side, np.full((n, 1, 2), np.nan), False
    cnt = np.zeros(n, np.int64)
    for a in range(n):
        i = order[a]
        hf = side[i] // 2
        for step in (1, -1):
            b = a + step
            while b >= 0 and b < n and abs(xs[b] - xs[a]) <= hf:
                if abs(py[order[b]] - py[i]) <= hf:
                    cnt[i] += 1
                b += step
    kmax = max(cnt.max(), 1)
    out = np.full((n, kmax, 2), np.nan)
    jb = np.empty(kmax, np.int64)
    db = np.empty(kmax, np.int64)
    for a in range(n):
        i = order[a]
        if cnt[i] == 0:
            continue
        hf = side[i] // 2
        m = 0
        for step in (1, -1):
            b = a + step
            while b >= 0 and b < n and abs(xs[b] - xs[a]) <= hf:
                j = order[b]
                dy = py[j] - py[i]
                if abs(dy) <= hf:
                    dx = px[j] - px[i]
                    d2 = dx * dx + dy * dy
                    q = m  # insertion by squared distance
                    while q > 0 and db[q - 1] > d2:
                        db[q] = db[q - 1]
                        jb[q] = jb[q - 1]
                        q -= 1
                    if q > 0 and db[q - 1] == d2:
                        return side, out, True
                    db[q] = d2
                    jb[q] = j
                    m += 1
                b += step
        ox = float(px[i] - hf)
        oy = float(py[i] - hf)
        for r in range(m):
            out[i, r, 0] = float(px[jb[r]]) - ox
            out[i, r, 1] = float(py[jb[r]]) - oy
    return side, out, False


# ------------------------------------------------------------------ moment sums


@njit(cache=True, error_model="numpy")
def cg_sums(data, mask, others, has_others, bg, s_out, m_out, full, tot, colp, rowp):
    """The centre of gravity's pass over a batch: ``moments.isolated`` (pixels of
    other spots masked; a masked pixel with >= 3 valid edge neighbours takes their
    mean) and the background-subtracted pixels ``s`` (0 off ``m``, the isolated
    mask), with their sums (:func:`_sums`). ``full[k]``: every pixel of window ``k``
    valid and its own (``s = data - bg``, ``m`` True); ``s_out``, ``m_out`` are
    written only for the other windows (less memory traffic)."""
    n, h, w = data.shape
    npx = h * w
    dfl = data.reshape(-1)
    mfl = mask.reshape(-1)
    ofl = others.reshape(-1)
    sfl = s_out.reshape(-1)
    vfl = m_out.reshape(-1)
    cfl = colp.reshape(-1)
    rfl = rowp.reshape(-1)
    sb = np.empty(npx)
    for k in range(n):
        lo = k * npx
        b = bg[k]
        f = _full(mfl, ofl, has_others, lo, npx)
        full[k] = f
        if f:
            for i in range(npx):
                sb[_u(i)] = dfl[_u(lo + i)] - b
            tot[k] = _sums(sb, 0, h, w, cfl, k * w, rfl, k * h)
        else:
            tot[k] = _cg_partial(dfl, mfl, ofl, has_others, b, k, h, w, sfl, vfl, cfl, rfl)


@njit(cache=True, error_model="numpy")
def _full(mfl, ofl, has_others, lo, npx):
    """Whether every pixel of the window at ``lo`` is valid and not another spot's."""
    f = True
    for i in range(lo, lo + npx):
        iu = _u(i)
        v = mfl[iu]
        if has_others:
            v = v & (not ofl[iu])
        f &= v
    return f


@njit(cache=True, error_model="numpy")
def _cg_partial(dfl, mfl, ofl, has_others, b, k, h, w, sfl, vfl, cfl, rfl):
    """:func:`cg_sums` of a window that is not full: ``s``, ``m`` stored, then
    ``moments.isolated``'s fill; returns the total."""
    npx = h * w
    lo = k * npx
    for i in range(lo, lo + npx):
        iu = _u(i)
        v = mfl[iu]
        if has_others:
            v = v & (not ofl[iu])
        vfl[iu] = v
        sfl[iu] = dfl[iu] - b if v else 0.0
    _fill(dfl, vfl, ofl, has_others, b, lo, h, w, sfl)
    return _sums(sfl, lo, h, w, cfl, k * w, rfl, k * h)


@njit(cache=True, error_model="numpy")
def _fill(d, v, o, has_others, b, lo, h, w, s):
    """``moments.isolated``'s fill of the cutout at ``lo`` (flat arrays): an invalid
    pixel (not another spot's) with >= 3 valid edge neighbours becomes valid, ``s``
    their mean minus ``b``; ``v`` (the valid pixels before the fill) is updated in
    place."""
    fill = np.zeros(h * w, np.bool_)
    for r in range(h):
        for c in range(w):
            i = lo + r * w + c
            if v[i] or (has_others and o[i]):
                continue
            cnt = 0
            du = 0.0
            dd = 0.0
            dl = 0.0
            dr = 0.0
            if r > 0 and v[i - w]:
                du = d[i - w]
                cnt += 1
            if r < h - 1 and v[i + w]:
                dd = d[i + w]
                cnt += 1
            if c > 0 and v[i - 1]:
                dl = d[i - 1]
                cnt += 1
            if c < w - 1 and v[i + 1]:
                dr = d[i + 1]
                cnt += 1
            if cnt >= 3:
                fill[r * w + c] = True
                s[i] = (((du + dd) + dl) + dr) / cnt - b
    for i in range(h * w):
        if fill[i]:
            v[lo + i] = True


@njit(cache=True, error_model="numpy")
def cg_finish(
    tot, qx, qy, x0, y0, data, bg, full, s, m, noise, gain, bflag, contract, x, y, ex, ey, flag,
    shape, stot, wx, wy, sqx, sqy, wts, var, fk, a, b, p, q, nok, err, fwhm, ell, snr,
):  # fmt: skip
    """The rest of ``moments.cg`` after :func:`cg_sums` and the profiles' dot products
    ``qx = colp @ c``, ``qy = rowp @ r`` (numpy's BLAS, kept in numpy): ``x, y`` (frame
    coordinates, NaN and ``FAILED`` where ``tot <= 0``) and ``err_x, err_y`` =
    ``sqrt(Σ g·dx²)``, ``sqrt(Σ g·dy²)`` (numpy's pairwise order) with
    ``g = (m · (noise² + max(s, 0) / gain)) / tot²`` (``s``, ``m`` of :func:`cg_sums`,
    recomputed as ``data - bg``, True where ``full``). ``contract``: ``x, y, flag`` as
    ``registry.contract`` makes them (``bflag``: the batch's flags).

    ``shape``: then also :func:`shape_finish` after :func:`cg_shape_sums` (``stot``,
    ``wx``, ``wy``, ``wts``, ``var``; ``sqx``, ``sqy`` the dot products of ``wx``, ``wy``)
    with cg's flux ``tot`` and the shape's own ``a``, ``b``, ``err`` (``columns._finish``
    for cg's output), in the same call. Else the arrays after ``shape`` are not read."""
    _cg_fin(tot, qx, qy, x0, y0, data, bg, full, s, m, noise, gain, bflag, contract, x, y, ex, ey,
            flag)  # fmt: skip
    if shape:
        shape_finish(
            stot, wx, wy, sqx, sqy, wts, var, a, b, tot, err, fk, a, b, p, q, nok, err, fwhm,
            ell, snr,
        )  # fmt: skip


@njit(cache=True, error_model="numpy")
def _cg_fin(
    tot, qx, qy, x0, y0, data, bg, full, s, m, noise, gain, bflag, contract, x, y, ex, ey, flag
):
    """:func:`cg_finish`'s own part."""
    n, h, w = s.shape
    npx = h * w
    unit = gain == 1.0  # x / 1.0 == x exactly: no division
    dfl = data.reshape(-1)
    sfl = s.reshape(-1)
    mfl = m.reshape(-1)
    gx = np.empty(npx)
    gy = np.empty(npx)
    gb = np.empty(npx)
    dxx = np.empty(w)
    dyy = np.empty(h)
    for k in range(n):
        t = tot[k]
        ok = t > 0.0
        fx = float(x0[k])
        fy = float(y0[k])
        xv = (qx[k] / t if ok else np.nan) + fx
        yv = (qy[k] / t if ok else np.nan) + fy
        f = 0 if ok else _FAILED
        xl = xv - fx
        yl = yv - fy
        if contract:  # registry.contract: detection flags in, NaN x, y where FAILED
            f |= bflag[k]
            if (xv - xv) != 0.0 or (yv - yv) != 0.0 or (f & _FAILED) != 0:
                xv = np.nan
                yv = np.nan
                f |= _FAILED
        x[k] = xv
        y[k] = yv
        flag[k] = f
        for c in range(w):
            d = c - xl
            dxx[_u(c)] = d * d
        for r in range(h):
            d = r - yl
            dyy[_u(r)] = d * d
        lo = k * npx
        nz2 = noise[k] * noise[k]
        tk = t * t
        if full[k]:  # g in one flat loop first (the divisions vectorise: 82 -> 67 us, 383 spots)
            b = bg[k]
            if unit:
                for i in range(npx):
                    v = dfl[_u(lo + i)] - b
                    cl = v if (v > 0.0 or v != v) else 0.0
                    gb[_u(i)] = (1.0 * (nz2 + cl)) / tk
            else:
                for i in range(npx):
                    v = dfl[_u(lo + i)] - b
                    cl = v if (v > 0.0 or v != v) else 0.0
                    gb[_u(i)] = (1.0 * (nz2 + cl / gain)) / tk
            for r in range(h):
                yr = dyy[_u(r)]
                for c in range(w):
                    i = r * w + c
                    g = gb[_u(i)]
                    gx[_u(i)] = g * dxx[_u(c)]
                    gy[_u(i)] = g * yr
        else:
            for r in range(h):
                yr = dyy[_u(r)]
                for c in range(w):
                    i = r * w + c
                    v = sfl[_u(lo + i)]
                    cl = v if (v > 0.0 or v != v) else 0.0
                    mf = 1.0 if mfl[_u(lo + i)] else 0.0
                    g = (mf * (nz2 + (cl if unit else cl / gain))) / tk
                    gx[_u(i)] = g * dxx[_u(c)]
                    gy[_u(i)] = g * yr
        ex[k] = math.sqrt(_total(gx, 0, npx))
        ey[k] = math.sqrt(_total(gy, 0, npx))


@njit(cache=True, error_model="numpy")
def shape_sums(
    data, mask, bg, noise, gain, sel, has_sel, others, has_others, kn, tot, colp, rowp, flux, var,
    wts,
):  # fmt: skip
    """The pass of ``columns.shape_moments`` and ``columns.window_flux`` over a batch:
    ``sub = mask ? data - bg : 0``; the moment weights ``wts = sub · pix`` with ``pix`` =
    ``sel & mask`` (the footprint) or, without one, ``mask & sub > kn & ~others``; their
    sums (:func:`_sums`); ``flux = Σ sub``, ``var = Σ mask · (noise² + max(sub, 0)/gain)``."""
    n, h, w = data.shape
    npx = h * w
    unit = gain == 1.0  # x / 1.0 == x exactly: no division
    dfl = data.reshape(-1)
    mfl = mask.reshape(-1)
    pfl = sel.reshape(-1)
    ofl = others.reshape(-1)
    cfl = colp.reshape(-1)
    rfl = rowp.reshape(-1)
    wfl = wts.reshape(-1)
    sb = np.empty(npx)
    vb = np.empty(npx)
    for k in range(n):
        tot[k], flux[k], var[k] = _shape_spot(
            dfl, mfl, pfl, has_sel, ofl, has_others, k, h, w, bg[k], kn[k], noise[k],
            unit, gain, wfl, cfl, rfl, sb, vb,
        )  # fmt: skip


@njit(cache=True, error_model="numpy")
def _shape_spot(
    dfl, mfl, pfl, has_sel, ofl, has_others, k, h, w, b, t, noise, unit, gain, wfl, cfl, rfl,
    sb, vb,
):  # fmt: skip
    """:func:`shape_sums` of spot ``k``: returns ``(Σ w, flux, var)``; ``sb`` holds its
    ``sub`` after the call."""
    npx = h * w
    lo = k * npx
    nz2 = noise * noise
    for i in range(npx):
        iu = _u(lo + i)
        m = mfl[iu]
        v = dfl[iu] - b if m else 0.0
        if has_sel:
            p = pfl[iu] & m
        else:
            p = m & (v > t)
            if has_others:
                p = p & (not ofl[iu])
        sb[_u(i)] = v
        wfl[iu] = v * (1.0 if p else 0.0)
        cl = v if (v > 0.0 or v != v) else 0.0
        vb[_u(i)] = (nz2 + (cl if unit else cl / gain)) * (1.0 if m else 0.0)
    tot = _sums(wfl, lo, h, w, cfl, k * w, rfl, k * h)
    return tot, _total(sb, 0, npx), _total(vb, 0, npx)


@njit(cache=True, error_model="numpy")
def _shape_spot_full(dfl, pfl, k, h, w, b, noise, unit, gain, wfl, cfl, rfl, sb, vb):
    """:func:`_shape_spot` of a window whose mask is all True, with a footprint
    (``has_sel``): the same values (``m`` True: ``v = data - b``, ``p`` = the footprint),
    without the mask's loads and selects, and without the division when ``gain`` is 1."""
    npx = h * w
    lo = k * npx
    nz2 = noise * noise
    if unit:
        for i in range(npx):
            iu = _u(lo + i)
            v = dfl[iu] - b
            sb[_u(i)] = v
            wfl[iu] = v * (1.0 if pfl[iu] else 0.0)
            cl = v if (v > 0.0 or v != v) else 0.0
            vb[_u(i)] = (nz2 + cl) * 1.0
    else:
        for i in range(npx):
            iu = _u(lo + i)
            v = dfl[iu] - b
            sb[_u(i)] = v
            wfl[iu] = v * (1.0 if pfl[iu] else 0.0)
            cl = v if (v > 0.0 or v != v) else 0.0
            vb[_u(i)] = (nz2 + cl / gain) * 1.0
    tot = _sums(wfl, lo, h, w, cfl, k * w, rfl, k * h)
    return tot, _total(sb, 0, npx), _total(vb, 0, npx)


@njit(cache=True, error_model="numpy")
def cg_shape_sums(
    data, mask, others, has_others, bg, s_out, m_out, full, tot, colp, rowp,
    noise, gain, sel, has_sel, kn, stot, wx, wy, flux, var, wts,
):  # fmt: skip
    """:func:`cg_sums` and :func:`shape_sums` of one batch in one pass (the same
    outputs; ``sel``/``has_sel`` as in shape_sums, ``others`` shared): a full window's
    ``s`` is shape's ``sub``, and its total is shape's ``flux`` (the same sum of the
    same values, taken once)."""
    n, h, w = data.shape
    npx = h * w
    unit = gain == 1.0
    dfl = data.reshape(-1)
    mfl = mask.reshape(-1)
    ofl = others.reshape(-1)
    pfl = sel.reshape(-1)
    wfl = wts.reshape(-1)
    xfl = wx.reshape(-1)
    yfl = wy.reshape(-1)
    sfl = s_out.reshape(-1)
    vfl = m_out.reshape(-1)
    cfl = colp.reshape(-1)
    rfl = rowp.reshape(-1)
    sb = np.empty(npx)
    vb = np.empty(npx)
    for k in range(n):
        b = bg[k]
        f = _full(mfl, ofl, has_others, k * npx, npx)
        full[k] = f
        if f and has_sel:  # mask all True: the footprint's weights without the mask
            stot[k], flux[k], var[k] = _shape_spot_full(
                dfl, pfl, k, h, w, b, noise[k], unit, gain, wfl, xfl, yfl, sb, vb
            )
        else:
            stot[k], flux[k], var[k] = _shape_spot(
                dfl, mfl, pfl, has_sel, ofl, has_others, k, h, w, b, kn[k], noise[k],
                unit, gain, wfl, xfl, yfl, sb, vb,
            )  # fmt: skip
        if f:  # mask all True: sub = data - bg = s
            _colsum(sb, 0, h, w, cfl, k * w)
            _rowsum(sb, 0, h, w, rfl, k * h)
            tot[k] = flux[k]
        else:
            tot[k] = _cg_partial(dfl, mfl, ofl, has_others, b, k, h, w, sfl, vfl, cfl, rfl)


@njit(cache=True, error_model="numpy")
def shape_finish(
    s, wx, wy, qx, qy, wts, var, fa, fb, fl, fe, fk, a, b, p, q, nok, err, fwhm, ell, snr
):
    """``columns._shape`` and ``columns.spot_columns`` after :func:`shape_sums` and the
    profiles' dot products ``qx = wx @ c``, ``qy = wy @ r`` (numpy's BLAS): the second
    moments about the barycentre (``(wx·dx·dx).sum(1)`` pairwise,
    ``einsum("nhw,nh,nw->n")`` in order), ``a``, ``b`` (NaN where ``nok``),
    ``p = 2·σxy`` and ``q = σx² − σy²`` for theta's ``arctan2``, ``err = sqrt(var)``;
    ``fwhm = fk·sqrt((fa² + fb²)/2)``, ``ell = 1 − fb/fa``, ``snr = fl/fe`` (NaN where
    ``fe <= 0``), each read after spot ``k``'s own values are written (``fa`` may be
    ``a``, ``fe`` may be ``err``; ``p`` is not an input)."""
    n, h, w = wts.shape
    npx = h * w
    wfl = wts.reshape(-1)
    xfl = wx.reshape(-1)
    yfl = wy.reshape(-1)
    dx = np.empty(w)
    dy = np.empty(h)
    tmp = np.empty(max(h, w))
    dx4 = np.empty((4, w))
    n4 = n - n % 4
    for k in range(0, n4, 4):  # four spots' cross sums side by side, each in its own order
        for j in range(4):  # (four independent chains: 58 -> 44 us on 383 13x13 windows)
            xm = qx[k + j] / s[k + j]
            for c in range(w):
                dx4[j, c] = c - xm
        y0 = qy[k] / s[k]
        y1 = qy[k + 1] / s[k + 1]
        y2 = qy[k + 2] / s[k + 2]
        y3 = qy[k + 3] / s[k + 3]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        a3 = 0.0
        for r in range(h):
            r0 = r - y0
            r1 = r - y1
            r2 = r - y2
            r3 = r - y3
            o = k * npx + r * w
            for c in range(w):
                i = o + c
                a0 += wfl[_u(i)] * r0 * dx4[0, c]
                a1 += wfl[_u(i + npx)] * r1 * dx4[1, c]
                a2 += wfl[_u(i + 2 * npx)] * r2 * dx4[2, c]
                a3 += wfl[_u(i + 3 * npx)] * r3 * dx4[3, c]
        p[k] = a0  # the cross sums until p's own values
        p[k + 1] = a1
        p[k + 2] = a2
        p[k + 3] = a3
    for k in range(n):
        sk = s[k]
        xm = qx[k] / sk
        ym = qy[k] / sk
        for c in range(w):
            d = c - xm
            dx[_u(c)] = d
            tmp[_u(c)] = (xfl[_u(k * w + c)] * d) * d
        x2 = _total(tmp, 0, w) / sk
        for r in range(h):
            d = r - ym
            dy[_u(r)] = d
            tmp[_u(r)] = (yfl[_u(k * h + r)] * d) * d
        y2 = _total(tmp, 0, h) / sk
        if k < n4:
            acc = p[k]
        else:
            lo = k * npx
            acc = 0.0
            for r in range(h):
                yr = dy[_u(r)]
                for c in range(w):
                    acc += wfl[_u(lo + r * w + c)] * yr * dx[_u(c)]
        xy = acc / sk
        if (x2 * y2 - xy * xy) < 1.0 / 144.0:
            x2 = x2 + 1.0 / 12.0
            y2 = y2 + 1.0 / 12.0
        half = 0.5 * (x2 + y2)
        hd = 0.5 * (x2 - y2)
        root = math.sqrt(hd * hd + xy * xy)
        ok = (sk > 0.0) & ((half - half) == 0.0)
        va = half + root
        vb = half - root
        a[k] = math.sqrt(va if (va >= 0.0 or va != va) else 0.0) if ok else np.nan
        b[k] = math.sqrt(vb if (vb >= 0.0 or vb != vb) else 0.0) if ok else np.nan
        p[k] = 2.0 * xy
        q[k] = x2 - y2
        nok[k] = not ok
        err[k] = math.sqrt(var[k])
        ak = fa[k]
        bk = fb[k]
        fwhm[k] = fk * math.sqrt(0.5 * (ak * ak + bk * bk))
        ell[k] = 1.0 - bk / ak
        ek = fe[k]
        snr[k] = fl[k] / ek if ek > 0.0 else np.nan
