"""numba kernel of ``fgf`` (paper 003 §2.3-2.4) and its fixed-sigma fallback.

Imported lazily by :mod:`spotcli.centroid.fgf`; importing this module imports
numba and compiles (cached on disk with ``cache=True``) on first call.

The eq. 15 log-linear WLS with rows ``I·[X², Y², X, Y, 1]`` and target
``-I ln I``, coordinates relative to the brightest pixel. Reduced systems
(the fallback, beyond the paper) keep the same rows and weights and move a
fixed width term to the target side:

======  =======================  ==================================
mode    unknowns                 fixed
======  =======================  ==================================
FREE    m, n, p, q, k            -- (paper)
XFIX    n, p, q, k               m (σ_x)
YFIX    m, p, q, k               n (σ_y)
BOTH    p, q, k                  m = n (σ_x = σ_y)
======  =======================  ==================================

The fixed width is the one whose reduced fit best explains *all* valid pixels
of the window in linear units (least squares ``Σ (I - Ŝ)²``, a profile over a
geometric grid of widths refined by a parabola in ln σ): the pixels the log
cannot take (noise level, ``I <= 0``) are what tells a narrow spot from a
wide one.
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: kernel status codes (per spot)
OK = 0
FAILED = 2

#: system of eq. 15 solved for the final position
FREE = 0
XFIX = 1
YFIX = 2
BOTH = 3

#: pixels of the reduced fits must exceed FB_K x noise (3 sigma exceedances of
#: pure noise are common in a window, and one such pixel ruins a log fit)
FB_K = 5.0
#: free widths differing by more than this factor are checked for overshoot
WIDTH_RATIO = 1.5
#: width grid of the profile: NG widths from SIG_LO px to min(h, w)/4, geometric
NG = 16
SIG_LO = 0.2

#: _fgf_solve return codes
SOLVED = 0
SINGULAR = 1
NO_MAX_X = 2  #: m <= 0
NO_MAX_Y = 3  #: n <= 0
NO_MAX_XY = 4


@numba.njit(cache=True, inline="always")
def _solve_n(M, v, L, x, N):
    """Solve the symmetric ``N x N`` system (lower triangle of ``M``) by
    Cholesky; False if not numerically positive definite."""
    for i in range(N):
        for j in range(i + 1):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 1e-10 * M[i, i]:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    _subst_n(L, v, x, N)
    return True


@numba.njit(cache=True, inline="always")
def _subst_n(L, v, x, N):
    """``x = (L Lᵀ)⁻¹ v`` for a Cholesky factor ``L`` from :func:`_solve_n`."""
    for i in range(N):
        s = v[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(N - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, N):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@numba.njit(cache=True)
def _fgf_solve(I, LI, R, C, pix, npx, rc, cc, M, v, L, th, res):
    """Eq. 15-17 over the pixels ``pix[:npx]`` (indices into the usable list).

    Rows ``I·[X², Y², X, Y, 1]``, target ``-I ln I``, coordinates relative to
    ``(rc, cc)`` for conditioning. ``res`` = (x_c, y_c, m, n, ln A) in window
    coordinates. Returns SOLVED, SINGULAR or NO_MAX_X/Y/XY (m or n <= 0);
    after SOLVED, ``L`` holds the Cholesky factor of the normal matrix.
    """
    for u in range(5):
        v[u] = 0.0
        for q in range(5):
            M[u, q] = 0.0
    for j in range(npx):
        t = pix[j]
        i = I[t]
        X = C[t] - cc
        Y = R[t] - rc
        a0 = i * X * X
        a1 = i * Y * Y
        a2 = i * X
        a3 = i * Y
        a4 = i
        li = LI[t]
        if li != li:
            li = math.log(i)
            LI[t] = li
        tt = -i * li
        v[0] += a0 * tt
        v[1] += a1 * tt
        v[2] += a2 * tt
        v[3] += a3 * tt
        v[4] += a4 * tt
        M[0, 0] += a0 * a0
        M[1, 0] += a1 * a0
        M[1, 1] += a1 * a1
        M[2, 0] += a2 * a0
        M[2, 1] += a2 * a1
        M[2, 2] += a2 * a2
        M[3, 0] += a3 * a0
        M[3, 1] += a3 * a1
        M[3, 2] += a3 * a2
        M[3, 3] += a3 * a3
        M[4, 0] += a4 * a0
        M[4, 1] += a4 * a1
        M[4, 2] += a4 * a2
        M[4, 3] += a4 * a3
        M[4, 4] += a4 * a4
    if not _solve_n(M, v, L, th, 5):
        return SINGULAR
    m_ = th[0]
    n_ = th[1]
    if not (m_ > 0.0 and n_ > 0.0):
        if m_ > 0.0:
            return NO_MAX_Y
        return NO_MAX_X if n_ > 0.0 else NO_MAX_XY
    res[0] = -th[2] / (2.0 * m_) + cc
    res[1] = -th[3] / (2.0 * n_) + rc
    res[2] = m_
    res[3] = n_
    res[4] = th[2] * th[2] / (4.0 * m_) + th[3] * th[3] / (4.0 * n_) - th[4]
    return SOLVED


@numba.njit(cache=True)
def _fgf_reduced(I, LI, R, C, pix, npx, rc, cc, mode, mf, nf, M, v, L, th, a, res):
    """Eq. 15 with the widths constrained by ``mode`` (see module docstring):
    same rows and weights, fixed terms ``I·m X²``/``I·n Y²`` moved to the target.
    ``mf``/``nf`` = fixed m/n. True if solved with a maximum (m, n > 0)."""
    na = 3 if mode == BOTH else 4
    for u in range(na):
        v[u] = 0.0
        for q in range(na):
            M[u, q] = 0.0
    for j in range(npx):
        t = pix[j]
        i = I[t]
        X = C[t] - cc
        Y = R[t] - rc
        li = LI[t]
        if li != li:
            li = math.log(i)
            LI[t] = li
        tt = -i * li
        if mode == BOTH:
            a[0] = i * X
            a[1] = i * Y
            a[2] = i
            tt -= i * (mf * X * X + nf * Y * Y)
        else:
            if mode == XFIX:
                a[0] = i * Y * Y
                tt -= i * mf * X * X
            else:  # YFIX
                a[0] = i * X * X
                tt -= i * nf * Y * Y
            a[1] = i * X
            a[2] = i * Y
            a[3] = i
        for u in range(na):
            v[u] += a[u] * tt
            for q in range(u + 1):
                M[u, q] += a[u] * a[q]
    if not _solve_n(M, v, L, th, na):
        return False
    if mode == BOTH:
        m_, n_, p_, q_, k_ = mf, nf, th[0], th[1], th[2]
    elif mode == XFIX:
        m_, n_, p_, q_, k_ = mf, th[0], th[1], th[2], th[3]
    else:
        m_, n_, p_, q_, k_ = th[0], nf, th[1], th[2], th[3]
    if not (m_ > 0.0 and n_ > 0.0):
        return False
    res[0] = -p_ / (2.0 * m_) + cc
    res[1] = -q_ / (2.0 * n_) + rc
    res[2] = m_
    res[3] = n_
    res[4] = p_ * p_ / (4.0 * m_) + q_ * q_ / (4.0 * n_) - k_
    return True


@numba.njit(cache=True, inline="always")
def _solve_mode(I, LI, R, C, pix, npx, rc, cc, mode, mf, nf, M, v, L, th, a, res):
    """True if the ``mode`` system over ``pix[:npx]`` has a solution with a maximum."""
    if mode == FREE:
        return _fgf_solve(I, LI, R, C, pix, npx, rc, cc, M, v, L, th, res) == SOLVED
    return _fgf_reduced(I, LI, R, C, pix, npx, rc, cc, mode, mf, nf, M, v, L, th, a, res)


@numba.njit(cache=True, inline="always")
def _spans(R, C, pix, npx, rows, cols):
    """(distinct rows, distinct columns) of the pixels ``pix[:npx]``."""
    rows[:] = False
    cols[:] = False
    nr = 0
    nc = 0
    for j in range(npx):
        t = pix[j]
        if not rows[R[t]]:
            rows[R[t]] = True
            nr += 1
        if not cols[C[t]]:
            cols[C[t]] = True
            nc += 1
    return nr, nc


@numba.njit(cache=True)
def _adjacent(R, C, pix, npx, j):
    """True if usable pixel ``j`` touches (8-neighbourhood) one of ``pix[:npx]``."""
    for q in range(npx):
        if abs(R[j] - R[pix[q]]) <= 1 and abs(C[j] - C[pix[q]]) <= 1:
            return True
    return False


@numba.njit(cache=True, inline="always")
def _best(score, I, lo, used, nu, adjacent, R, C, pix, npx):
    """The unused usable pixel with the highest ``score`` among those with
    ``I > lo`` (and, if ``adjacent``, touching ``pix[:npx]``); -1 if none."""
    best = -1
    bv = -np.inf
    for j in range(nu):
        if not used[j] and score[j] > bv and I[j] > lo:
            if adjacent and not _adjacent(R, C, pix, npx, j):
                continue
            bv = score[j]
            best = j
    return best


@numba.njit(cache=True)
def _fb_set(I, R, C, pix, pix1, npx1, nu, used, rows, cols, mode, thr):
    """Pixels of a reduced fit: those of ``pix1[:npx1]`` above ``thr`` (and the
    brightest, ``pix1[0]``), then, while too few rows/columns for ``mode``, the
    brightest usable pixel adjacent to the set. Returns the count in ``pix``."""
    for j in range(nu):
        used[j] = False
    npx = 0
    for j in range(npx1):
        if j == 0 or I[pix1[j]] > thr:
            pix[npx] = pix1[j]
            used[pix1[j]] = True
            npx += 1
    while not _spans_ok(R, C, pix, npx, rows, cols, mode):
        best = _best(I, I, -np.inf, used, nu, True, R, C, pix, npx)
        if best < 0:
            break
        used[best] = True
        pix[npx] = best
        npx += 1
    return npx


@numba.njit(cache=True, inline="always")
def _spans_ok(R, C, pix, npx, rows, cols, mode):
    """Enough distinct rows/columns for the ``mode`` system: 3 on a free axis
    (x² = x on two columns), 2 on a fixed-width axis."""
    nr, nc = _spans(R, C, pix, npx, rows, cols)
    if mode == FREE:
        return nr >= 3 and nc >= 3
    if mode == XFIX:
        return nr >= 3 and nc >= 2
    if mode == YFIX:
        return nr >= 2 and nc >= 3
    return nr >= 2 and nc >= 2


@numba.njit(cache=True, inline="always")
def _rse(L, N, e, noise, val, z):
    """Relative standard error ``SE(θ_e)/θ_e`` of unknown ``e`` of a solved
    ``N x N`` system (``val`` = its value): ``cov = noise² M⁻¹`` (the eq. 15
    rows ``I a`` have residual noise ≈ noise per pixel), ``[M⁻¹]_ee =
    |L⁻¹ u_e|²`` from the Cholesky factor ``L``."""
    z[e] = 1.0 / L[e, e]
    s2 = z[e] * z[e]
    for i in range(e + 1, N):
        s = 0.0
        for k in range(e, i):
            s -= L[i, k] * z[k]
        z[i] = s / L[i, i]
        s2 += z[i] * z[i]
    return noise * math.sqrt(s2) / val


@numba.njit(cache=True, inline="always")
def _profiles(res, h, w, ex, ey):
    """Separable point model ``Ŝ[r, c] = ey[r]·ex[c]`` of the log-parameters ``res``."""
    A = math.exp(min(res[4], 700.0))
    for c in range(w):
        X = c - res[0]
        ex[c] = math.exp(-res[2] * X * X)
    for r in range(h):
        Y = r - res[1]
        ey[r] = A * math.exp(-res[3] * Y * Y)


@numba.njit(cache=True)
def _sse(d, mk, b, sat, res, ex, ey):
    """``Σ (I - Ŝ)²`` over the valid unsaturated pixels of the window (point model)."""
    h, w = d.shape
    _profiles(res, h, w, ex, ey)
    s = 0.0
    for r in range(h):
        for c in range(w):
            if mk[r, c] and d[r, c] < sat:
                e = d[r, c] - b - ey[r] * ex[c]
                s += e * e
    return s


@numba.njit(cache=True)
def _profile(I, LI, R, C, pix, npx, rc, cc, mode, M, v, L, th, a, res, d, mk, b, sat, ex, ey, g):
    """Fixed width of a reduced ``mode`` fit that minimises ``_sse``: geometric
    grid, then a parabola in ln σ through the best grid point and its
    neighbours. ``res`` = the best fit; returns its fixed m/n value (0 = none,
    or the best is the widest width, ``min(h, w)/4``: same rule as ``gf``).
    ``g`` (NG + 1,) scratch."""
    h, w = d.shape
    lo = math.log(SIG_LO)
    step = (math.log(0.25 * min(h, w)) - lo) / (NG - 1)
    best = -1
    bs = np.inf
    for j in range(NG):
        s = math.exp(lo + j * step)
        f = 0.5 / (s * s)
        g[j] = np.inf
        if _fgf_reduced(I, LI, R, C, pix, npx, rc, cc, mode, f, f, M, v, L, th, a, res):
            g[j] = _sse(d, mk, b, sat, res, ex, ey)
            if g[j] < bs:
                bs = g[j]
                best = j
    if best < 0 or best == NG - 1:
        return 0.0  # none, or the widest: the window is smaller than the "spot" (flat)
    u = 0.0
    if 0 < best < NG - 1 and g[best - 1] < np.inf and g[best + 1] < np.inf:
        den = g[best - 1] - 2.0 * g[best] + g[best + 1]
        if den > 0.0:
            u = 0.5 * (g[best - 1] - g[best + 1]) / den
    s = math.exp(lo + (best + u) * step)
    f = 0.5 / (s * s)
    if u != 0.0 and _fgf_reduced(I, LI, R, C, pix, npx, rc, cc, mode, f, f, M, v, L, th, a, res):
        if _sse(d, mk, b, sat, res, ex, ey) <= bs:
            return f
    s = math.exp(lo + best * step)
    f = 0.5 / (s * s)
    _fgf_reduced(I, LI, R, C, pix, npx, rc, cc, mode, f, f, M, v, L, th, a, res)
    return f


@numba.njit(cache=True)
def _refit(
    badx, bady, I, LI, R, C, pix, pix1, npx, nu, used, rows, cols, rc, cc,
    M, v, L, th, a, z, res, res1, d, mk, b, sat, ex, ey, g, sn, rse_max,
):  # fmt: skip
    """The fallback for a fit over ``pix[:npx]`` with bad axes ``badx``/``bady``:
    fix their width (``_profile`` over ``_fb_set`` pixels); with one bad axis
    the other stays free if then well determined, else both are fixed.
    Returns (mode, fixed m/n, pixel count); FREE = no reduced fit, ``res`` and
    ``pix`` restored."""
    for j in range(5):
        res1[j] = res[j]
    npx1 = npx
    for j in range(npx1):
        pix1[j] = pix[j]
    mode = BOTH if (badx and bady) else (XFIX if badx else YFIX)
    while True:
        f = 0.0
        npx = _fb_set(I, R, C, pix, pix1, npx1, nu, used, rows, cols, mode, FB_K * sn)
        if _spans_ok(R, C, pix, npx, rows, cols, mode):
            f = _profile(
                I, LI, R, C, pix, npx, rc, cc, mode, M, v, L, th, a, res, d, mk, b, sat, ex, ey, g
            )
        if mode == BOTH or sn <= 0.0:
            break
        # the axis left free must itself be well determined (else fix both)
        if f > 0.0 and _rse(L, 4, 0, sn, res[3] if mode == XFIX else res[2], z) <= rse_max:
            break
        mode = BOTH
    if f > 0.0:
        return mode, f, npx
    for j in range(npx1):
        pix[j] = pix1[j]
    for j in range(5):
        res[j] = res1[j]
    return FREE, 0.0, npx1


@numba.njit(cache=True)
def _overshoot(d, mk, b, sat, res, ex, ey, thr):
    """True if the model exceeds a valid unsaturated pixel by more than ``thr``."""
    h, w = d.shape
    _profiles(res, h, w, ex, ey)
    for r in range(h):
        for c in range(w):
            if mk[r, c] and d[r, c] < sat and ey[r] * ex[c] - (d[r, c] - b) > thr:
                return True
    return False


@numba.njit(cache=True)
def _fgf_err(I, R, C, pix, npx, rc, cc, mode, res, noise2, gain, M, B, L, u, gr, bb):
    """1-sigma ``(err_x, err_y)`` of the final ``mode`` fit over ``pix[:npx]``.

    Delta method: the eq. 15 LS is ``min Σ I²(bᵀθ + ln I)²`` with ``b`` the
    unweighted rows, so ``dθ = -M⁻¹ Σ I b dI`` (the weights' own change
    multiplies a zero residual: second order), ``M = Σ I² b bᵀ`` and
    ``cov θ = M⁻¹ (Σ I² var b bᵀ) M⁻¹``, ``var = noise² + I/gain``
    (``var(ln I) = var / I²``); then ``x_c = -p/2m`` by its gradient. Fixed
    widths of the fallback are held fixed."""
    na = 5 if mode == FREE else (3 if mode == BOTH else 4)
    for i in range(na):
        for j in range(na):
            M[i, j] = 0.0
            B[i, j] = 0.0
    for j in range(npx):
        t = pix[j]
        i = I[t]
        X = C[t] - cc
        Y = R[t] - rc
        if mode == FREE:
            bb[0], bb[1], bb[2], bb[3], bb[4] = X * X, Y * Y, X, Y, 1.0
        elif mode == XFIX:
            bb[0], bb[1], bb[2], bb[3] = Y * Y, X, Y, 1.0
        elif mode == YFIX:
            bb[0], bb[1], bb[2], bb[3] = X * X, X, Y, 1.0
        else:
            bb[0], bb[1], bb[2] = X, Y, 1.0
        w2 = i * i
        wv = w2 * (noise2 + i / gain)
        for a_ in range(na):
            for q in range(a_ + 1):
                M[a_, q] += w2 * bb[a_] * bb[q]
                B[a_, q] += wv * bb[a_] * bb[q]
    for a_ in range(na):
        for q in range(a_ + 1, na):
            B[a_, q] = B[q, a_]
    m_ = res[2]
    n_ = res[3]
    X0 = res[0] - cc
    Y0 = res[1] - rc
    ex_ = np.nan
    ey_ = np.nan
    for ax in range(2):
        for j in range(na):
            gr[j] = 0.0
        if ax == 0:
            if mode == FREE:
                gr[0], gr[2] = -X0 / m_, -0.5 / m_
            elif mode == XFIX:
                gr[1] = -0.5 / m_
            elif mode == YFIX:
                gr[0], gr[1] = -X0 / m_, -0.5 / m_
            else:
                gr[0] = -0.5 / m_
        else:
            if mode == FREE:
                gr[1], gr[3] = -Y0 / n_, -0.5 / n_
            elif mode == XFIX:
                gr[0], gr[2] = -Y0 / n_, -0.5 / n_
            elif mode == YFIX:
                gr[2] = -0.5 / n_
            else:
                gr[1] = -0.5 / n_
        if ax == 0:
            if not _solve_n(M, gr, L, u, na):  # factor M once, reuse it for y
                return np.nan, np.nan
        else:
            _subst_n(L, gr, u, na)
        s = 0.0
        for a_ in range(na):
            for q in range(na):
                s += u[a_] * B[a_, q] * u[q]
        if ax == 0:
            ex_ = math.sqrt(max(s, 0.0))
        else:
            ey_ = math.sqrt(max(s, 0.0))
    return ex_, ey_


@numba.njit(cache=True)
def fgf_batch(
    data, mask, bg, sat, T, min_pix, noise, floor, fallback, rse_max, sig_noise, gain, out
):
    """Paper 003 §2.4 two-pass fast Gaussian fit for every spot.

    ``data`` (n, h, w) ADU, ``mask`` valid pixels, ``bg`` (n,) background,
    ``sat`` saturation level. Usable pixels: valid, ``< sat``, ``I = data - bg
    > 0``. ``noise[k] > 0`` replaces the eq. 19 residual ``|I - S|`` by that
    noise level in the SNR. ``out[k]`` = (x, y, sx, sy, A, n_pixels_pass2,
    status, any_saturated, mode, SE(m)/m, SE(n)/n, err_x, err_y); ``gain``
    (e⁻/ADU) for the shot noise of the errors (:func:`_fgf_err`), ``<= 0`` to
    skip them.

    Pass 1 uses the 5 brightest pixels; while they span fewer than 3 rows or
    columns, or the fit has no maximum, the next brightest pixel is added.
    Pass 2 uses U = {SNR > T}; while it has fewer than ``min_pix`` pixels,
    spans fewer than 3 rows/columns or has no maximum, the pixel of next
    highest SNR is added. Added pixels must have ``I > floor[k]``; when none
    is left the spot fails (a log fit through pure-noise pixels is garbage).

    ``fallback`` (beyond the paper, see :mod:`spotcli.centroid.fgf`): an axis
    is *bad* when the pass-1 system cannot be solved on it (fewer than 3
    distinct coordinates, singular, no maximum) or its width is ill-determined
    (``SE(m)/m > rse_max``, SE from ``sig_noise[k]``); ``_refit`` fixes its
    width for pass 1 and pass 2 (pass 2 first tries the free system again).
    Growth beyond the 5 brightest pixels then takes adjacent pixels only, a
    free pass 2 with an ill-determined width is replaced by pass 1, and a
    final free fit with unequal widths that overshoots the data is refitted.
    """
    n, h, w = data.shape
    npx_max = h * w
    I = np.empty(npx_max)
    LI = np.empty(npx_max)
    R = np.empty(npx_max, dtype=np.int64)
    C = np.empty(npx_max, dtype=np.int64)
    snr = np.empty(npx_max)
    pix = np.empty(npx_max, dtype=np.int64)
    pix1 = np.empty(npx_max, dtype=np.int64)
    used = np.zeros(npx_max, dtype=np.bool_)
    rows = np.zeros(h, dtype=np.bool_)
    cols = np.zeros(w, dtype=np.bool_)
    ex = np.empty(w)
    ey = np.empty(h)
    g = np.empty(NG + 1)
    M = np.zeros((5, 5))
    L = np.zeros((5, 5))
    v = np.zeros(5)
    th = np.zeros(5)
    a = np.zeros(5)
    z = np.zeros(5)
    res = np.zeros(5)
    res1 = np.zeros(5)
    res2 = np.zeros(5)
    pixp1 = np.empty(npx_max, dtype=np.int64)
    MB = np.zeros((5, 5))
    ue = np.zeros(5)
    gre = np.zeros(5)
    bbe = np.zeros(5)
    for k in range(n):
        for i in range(out.shape[1]):
            out[k, i] = np.nan
        out[k, 6] = FAILED
        out[k, 7] = 0.0
        out[k, 8] = FREE
        d = data[k]
        mk = mask[k]
        b = bg[k]
        sn = sig_noise[k]
        nu = 0
        anysat = False
        for r in range(h):
            for c in range(w):
                if not mk[r, c]:
                    continue
                val = d[r, c]
                if val >= sat:
                    anysat = True
                    continue
                val -= b
                if val > 0.0:
                    I[nu] = val
                    LI[nu] = np.nan  # log computed lazily (only selected pixels)
                    R[nu] = r
                    C[nu] = c
                    nu += 1
        out[k, 7] = 1.0 if anysat else 0.0
        if nu < min_pix:
            continue
        # (2)(i): the brightest pixels, selected one by one (partial selection)
        for j in range(nu):
            used[j] = False
        npx = 0
        good = False
        rc = 0
        cc = 0
        while npx < nu:
            # hot loop (partial selection of the brightest pixels), kept inline
            best = -1
            bv = -1.0
            for j in range(nu):
                if not used[j] and I[j] > bv:
                    if fallback and npx >= 5 and not _adjacent(R, C, pix, npx, j):
                        continue  # the fallback needs no isolated noise pixel
                    bv = I[j]
                    best = j
            if best < 0:
                break
            if npx >= 5 and not bv > floor[k]:
                break  # only noise left to add: give up rather than fit noise
            used[best] = True
            pix[npx] = best
            npx += 1
            if npx == 1:
                rc = R[best]
                cc = C[best]
            if npx < 5:
                continue
            nr, nc = _spans(R, C, pix, npx, rows, cols)
            if nr < 3 or nc < 3:
                continue
            # (2)(ii): first FGF, eq. 15-17
            if _fgf_solve(I, LI, R, C, pix, npx, rc, cc, M, v, L, th, res) == SOLVED:
                good = True
                break
        mode = FREE
        mf = 0.0
        nf = 0.0
        if fallback:
            badx = False
            bady = False
            if good:
                if sn > 0.0:
                    badx = _rse(L, 5, 0, sn, res[2], z) > rse_max
                    bady = _rse(L, 5, 1, sn, res[3], z) > rse_max
            elif npx >= 5:
                nr, nc = _spans(R, C, pix, npx, rows, cols)
                badx = nc < 3
                bady = nr < 3
                if not (badx or bady):
                    code = _fgf_solve(I, LI, R, C, pix, npx, rc, cc, M, v, L, th, res)
                    badx = code == SINGULAR or code == NO_MAX_X or code == NO_MAX_XY
                    bady = code == SINGULAR or code == NO_MAX_Y or code == NO_MAX_XY
            if badx or bady:
                mode, f, npx = _refit(
                    badx, bady, I, LI, R, C, pix, pix1, npx, nu, used, rows, cols, rc, cc,
                    M, v, L, th, a, z, res, res1, d, mk, b, sat, ex, ey, g, sn, rse_max,
                )  # fmt: skip
                if mode != FREE:
                    good = True
                    mf = f if mode != YFIX else 0.0
                    nf = f if mode != XFIX else 0.0
        if not good:
            continue
        for j in range(5):
            res1[j] = res[j]
        n1 = npx
        for j in range(n1):
            pixp1[j] = pix[j]
        p1fit = False
        # (2)(iii): eq. 18-20, SNR_i = S_i / |N_i| with N_i = I_i - S_i
        for c in range(w):
            X = c - res[0]
            ex[c] = math.exp(-res[2] * X * X)
        A1 = math.exp(min(res[4], 700.0))
        for r in range(h):
            Y = r - res[1]
            ey[r] = A1 * math.exp(-res[3] * Y * Y)
        npx = 0
        for j in range(nu):
            S = ey[R[j]] * ex[C[j]]
            N = abs(I[j] - S) if noise[k] <= 0 else noise[k]
            snr[j] = S / N if N > 0 else np.inf
            used[j] = snr[j] > T
            if used[j]:
                pix[npx] = j
                npx += 1
        # (3): U = {SNR > T} (eq. 21), completed by decreasing SNR if needed
        good = False
        if mode != FREE and npx >= min_pix and _spans_ok(R, C, pix, npx, rows, cols, FREE):
            # fixed widths in pass 1: pass 2 frees them again if U determines them
            if _fgf_solve(I, LI, R, C, pix, npx, rc, cc, M, v, L, th, res) == SOLVED:
                if (
                    _rse(L, 5, 0, sn, res[2], z) <= rse_max
                    and _rse(L, 5, 1, sn, res[3], z) <= rse_max
                ):
                    mode = FREE
                    good = True
        while not good:
            if npx >= min_pix and _spans_ok(R, C, pix, npx, rows, cols, mode):
                # (3)(ii): second FGF (the pass-1 system: free or with fixed widths)
                if _solve_mode(I, LI, R, C, pix, npx, rc, cc, mode, mf, nf, M, v, L, th, a, res):
                    good = True
                    break
            if npx >= nu:
                break
            # never grow by an isolated noise pixel (fallback)
            best = _best(snr, I, floor[k], used, nu, fallback, R, C, pix, npx)
            if best < 0:
                break
            used[best] = True
            pix[npx] = best
            npx += 1
        if good and (mode == XFIX or mode == YFIX) and sn > 0.0:
            good = _rse(L, 4, 0, sn, res[3] if mode == XFIX else res[2], z) <= rse_max
        if good and mode == FREE and fallback and sn > 0.0:
            out[k, 9] = _rse(L, 5, 0, sn, res[2], z)
            out[k, 10] = _rse(L, 5, 1, sn, res[3], z)
            good = out[k, 9] <= rse_max and out[k, 10] <= rse_max
        if not good:
            # pass 2 not solvable without noise pixels (or ill-determined): keep pass 1
            for j in range(5):
                res[j] = res1[j]
            npx = n1
            p1fit = True  # the final fit is pass 1's, over pixp1[:n1] (pix is not restored)
        if mode == FREE and fallback and sn > 0.0:
            # a wide free width on one axis only (a noise pixel made its third
            # column) predicts wings the data do not have: refit it fixed
            q = res[2] / res[3]
            if (q < 1.0 / WIDTH_RATIO**2 or q > WIDTH_RATIO**2) and _overshoot(
                d, mk, b, sat, res, ex, ey, FB_K * sn
            ):
                mode, f, npx = _refit(
                    q < 1.0, q > 1.0, I, LI, R, C, pix, pix1, npx, nu, used, rows, cols, rc, cc,
                    M, v, L, th, a, z, res, res2, d, mk, b, sat, ex, ey, g, sn, rse_max,
                )  # fmt: skip
                if mode != FREE:
                    p1fit = False  # the refit's own pixels, now in pix[:npx]
        out[k, 0] = res[0]
        out[k, 1] = res[1]
        out[k, 2] = 1.0 / math.sqrt(2.0 * res[2])
        out[k, 3] = 1.0 / math.sqrt(2.0 * res[3])
        out[k, 4] = math.exp(res[4]) if res[4] < 700 else np.inf
        out[k, 5] = npx
        out[k, 6] = OK
        out[k, 8] = mode
        if gain > 0.0:  # gain <= 0: errors not requested
            out[k, 11], out[k, 12] = _fgf_err(
                I, R, C, pixp1 if p1fit else pix, npx, rc, cc, mode, res, sn * sn, gain,
                M, MB, L, ue, gre, bbe,
            )  # fmt: skip
