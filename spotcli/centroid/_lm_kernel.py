"""numba kernels for the Gaussian fitting family (``gf``, ``mle``, ``fgf``).

Imported lazily by :mod:`spotcli.centroid.gaussian` and
:mod:`spotcli.centroid.fgf`; importing this module imports numba and compiles
(cached on disk with ``cache=True``) on first call.

Model (package pixel convention, pixel ``c`` covers ``[c-0.5, c+0.5]``)::

    mu[r, c] = A * Ex[c] * Ey[r] + b

with ``Ex`` the fraction of a unit 1-D Gaussian (centre ``x0``, width ``sx``)
in pixel ``c`` (``integrated``: erf differences) or its density at the pixel
centre (``point``). ``A`` is therefore the integrated flux in both models.

One call fits every spot: a loop over spots inside the kernel, each with its
own Levenberg–Marquardt damping and convergence test; the 6x6 normal equations
are accumulated analytically (Gauss–Newton / Fisher scoring) and solved by
Cholesky.
"""

from __future__ import annotations

import math

import numba
import numpy as np

SQ2 = math.sqrt(2.0)
ISQ2PI = 1.0 / math.sqrt(2.0 * math.pi)

#: kernel status codes (per spot)
OK = 0
MAXITER = 1
FAILED = 2
COLLAPSE = 3  #: a width ran into its lower bound
EDGE = 4  #: the centre ended outside the pixel-centre hull of the window
WIDE = 5  #: a width ran into its upper bound (window smaller than the spot)

LS = 0  #: least squares, unit weights
WLS = 1  #: least squares, given weights
POISSON = 2  #: Poisson likelihood (data already shifted by read noise^2)


@numba.njit(cache=True)
def _axis(n, c, s, integrated, E, dEc, dEs):
    """Fill profile ``E``, dE/dc and dE/ds for pixels 0..n-1."""
    if integrated:
        inv = 1.0 / (SQ2 * s)
        i2s2 = 0.5 / (s * s)
        k = ISQ2PI / s
        ulo = -0.5 - c
        elo = math.erf(ulo * inv)
        glo = math.exp(-ulo * ulo * i2s2)
        for i in range(n):
            uhi = i + 0.5 - c
            ehi = math.erf(uhi * inv)
            ghi = math.exp(-uhi * uhi * i2s2)
            E[i] = 0.5 * (ehi - elo)
            dEc[i] = (glo - ghi) * k
            dEs[i] = (ulo * glo - uhi * ghi) * k / s
            ulo = uhi
            elo = ehi
            glo = ghi
    else:
        i2s2 = 0.5 / (s * s)
        k = ISQ2PI / s
        for i in range(n):
            d = i - c
            g = math.exp(-d * d * i2s2) * k
            E[i] = g
            dEc[i] = g * d / (s * s)
            dEs[i] = g * (d * d / (s * s * s) - 1.0 / s)


@numba.njit(cache=True)
def _eval(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g):
    """Cost, normal matrix ``H`` (upper triangle) and gradient ``g`` at ``p``."""
    h, w = d.shape
    A = p[0]
    b = p[5]
    _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
    _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    for i in range(6):
        g[i] = 0.0
        for j in range(6):
            H[i, j] = 0.0
    cost = 0.0
    for r in range(h):
        ey = Ey[r]
        aey = A * ey
        ady = A * dEy[r]
        ads = A * dSy[r]
        for c in range(w):
            if not m[r, c]:
                continue
            j0 = Ex[c] * ey
            mu = A * j0 + b
            j1 = aey * dEx[c]
            j2 = ady * Ex[c]
            j3 = aey * dSx[c]
            j4 = ads * Ex[c]
            z = d[r, c]
            if mode == POISSON:
                lam = mu if mu > 1e-9 else 1e-9
                if z > 0.0:
                    cost += lam - z * math.log(lam)
                else:
                    cost += lam
                q = 1.0 / lam
                res = z - lam
            else:
                q = 1.0 if mode == LS else wt[r, c]
                res = z - mu
                cost += q * res * res
            qr = q * res
            g[0] += qr * j0
            g[1] += qr * j1
            g[2] += qr * j2
            g[3] += qr * j3
            g[4] += qr * j4
            g[5] += qr
            q0 = q * j0
            q1 = q * j1
            q2 = q * j2
            q3 = q * j3
            q4 = q * j4
            H[0, 0] += q0 * j0
            H[0, 1] += q0 * j1
            H[0, 2] += q0 * j2
            H[0, 3] += q0 * j3
            H[0, 4] += q0 * j4
            H[0, 5] += q0
            H[1, 1] += q1 * j1
            H[1, 2] += q1 * j2
            H[1, 3] += q1 * j3
            H[1, 4] += q1 * j4
            H[1, 5] += q1
            H[2, 2] += q2 * j2
            H[2, 3] += q2 * j3
            H[2, 4] += q2 * j4
            H[2, 5] += q2
            H[3, 3] += q3 * j3
            H[3, 4] += q3 * j4
            H[3, 5] += q3
            H[4, 4] += q4 * j4
            H[4, 5] += q4
            H[5, 5] += q
    return cost


@numba.njit(cache=True)
def _pearson(d, m, p, integrated, Ex, dEx, dSx, Ey, dEy, dSy):
    """Pearson chi^2 ``sum (z - lam)^2 / lam`` of the Poisson fit at ``p``."""
    h, w = d.shape
    _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
    _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    s = 0.0
    for r in range(h):
        for c in range(w):
            if m[r, c]:
                lam = max(p[0] * Ex[c] * Ey[r] + p[5], 1e-9)
                s += (d[r, c] - lam) ** 2 / lam
    return s


@numba.njit(cache=True)
def _sandwich(d, m, p, integrated, act, na, H, L, Ex, dEx, dSx, Ey, dEy, dSy, out):
    """Robust (HC2) covariance diagonal ``H⁻¹ (Σ r²/(1-h) J Jᵀ) H⁻¹`` of an
    unweighted fit, ``h`` = pixel leverage.

    Valid for any per-pixel noise (Poisson, read noise, mixed), unlike
    ``s² H⁻¹`` which assumes uniform noise; the leverage term removes the
    ~20 % underestimate of plain HC0 on 7x7 cutouts (bright pixels have
    leverage up to ~0.7).
    """
    h, w = d.shape
    Hi = np.zeros((6, 6))
    col = np.zeros(6)
    e = np.zeros(6)
    for t in range(na):
        for i in range(6):
            e[i] = 0.0
        e[act[t]] = 1.0
        if not _chol_solve(H, e, act, na, L, col):
            return False
        for i in range(na):
            Hi[i, t] = col[i]
    _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
    _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    B = np.zeros((6, 6))
    J = np.zeros(6)
    Ja = np.zeros(6)
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            J[0] = Ex[c] * Ey[r]
            J[1] = p[0] * dEx[c] * Ey[r]
            J[2] = p[0] * Ex[c] * dEy[r]
            J[3] = p[0] * dSx[c] * Ey[r]
            J[4] = p[0] * Ex[c] * dSy[r]
            J[5] = 1.0
            res = d[r, c] - (p[0] * J[0] + p[5])
            for i in range(na):
                Ja[i] = J[act[i]]
            lev = 0.0
            for i in range(na):
                for j in range(na):
                    lev += Ja[i] * Hi[i, j] * Ja[j]
            r2 = res * res / max(1.0 - lev, 1e-3)
            for i in range(na):
                for j in range(na):
                    B[i, j] += r2 * Ja[i] * Ja[j]
    for i in range(na):
        s = 0.0
        for a in range(na):
            for b in range(na):
                s += Hi[i, a] * B[a, b] * Hi[b, i]
        out[act[i]] = s
    return True


@numba.njit(cache=True)
def _chol_solve(M, rhs, act, na, L, x):
    """Solve ``M[act][:, act] x = rhs[act]`` (upper triangle of M used); False if not PD."""
    for i in range(na):
        for j in range(i + 1):
            ii = act[i]
            jj = act[j]
            s = M[jj, ii] if jj <= ii else M[ii, jj]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for i in range(na):
        s = rhs[act[i]]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(na - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, na):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True


@numba.njit(cache=True)
def _inv_diag(M, act, na, L, out):
    """Diagonal of ``inv(M[act][:, act])`` via Cholesky; False if not PD."""
    e = np.zeros(6)
    x = np.zeros(6)
    for i in range(na):
        for j in range(i + 1):
            ii = act[i]
            jj = act[j]
            s = M[jj, ii] if jj <= ii else M[ii, jj]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for t in range(na):
        for i in range(na):
            e[i] = 1.0 if i == t else 0.0
        for i in range(na):
            s = e[i]
            for k in range(i):
                s -= L[i, k] * x[k]
            x[i] = s / L[i, i]
        for i in range(na - 1, -1, -1):
            s = x[i]
            for k in range(i + 1, na):
                s -= L[k, i] * x[k]
            x[i] = s / L[i, i]
        out[act[t]] = x[t]
    return True


@numba.njit(cache=True)
def _start(d, m, valid, sat_peak, fixed_sx, fixed_sy, lo, hi, p):
    """Moment start ``p`` = (A, x0, y0, sx, sy, b); returns False if no signal.

    ``b`` = median of the valid border ring; peak over all valid pixels (also
    saturated ones); centre = CG of ``d - t`` over fit pixels above
    ``t = b + 0.25 (peak - b)``; width from ``flux = 2 pi s^2 (peak - b)``.
    """
    h, w = d.shape
    ring = np.empty(2 * (h + w))
    nr = 0
    npk = -np.inf
    nv = 0
    for r in range(h):
        for c in range(w):
            if not valid[r, c]:
                continue
            nv += 1
            v = d[r, c]
            if v > npk:
                npk = v
            if r == 0 or c == 0 or r == h - 1 or c == w - 1:
                ring[nr] = v
                nr += 1
    if nv == 0:
        return False
    if sat_peak > npk:
        npk = sat_peak
    if nr >= 3:
        b = np.median(ring[:nr])
    else:
        b = np.inf
        for r in range(h):
            for c in range(w):
                if valid[r, c] and d[r, c] < b:
                    b = d[r, c]
    amp = npk - b
    if not (amp > 0.0) or not (npk > 0.0):
        return False
    t = b + 0.25 * amp
    t10 = b + 0.1 * amp
    s0 = 0.0
    sx = 0.0
    sy = 0.0
    f10 = 0.0
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            v = d[r, c]
            if v > t:
                s0 += v - t
                sx += (v - t) * c
                sy += (v - t) * r
            if v > t10:
                f10 += v - b
    if not (s0 > 0.0):
        return False
    p[1] = sx / s0
    p[2] = sy / s0
    sig = math.sqrt(f10 / (2.0 * math.pi * amp)) if f10 > 0 else 1.0
    slo = max(1.5 * lo, 0.3)
    shi = 0.5 * hi
    sig = min(max(sig, slo), max(shi, slo))
    p[3] = fixed_sx if fixed_sx > 0 else sig
    p[4] = fixed_sy if fixed_sy > 0 else sig
    p[0] = 2.0 * math.pi * p[3] * p[4] * amp
    p[5] = b
    return True


@numba.njit(cache=True)
def lm_batch(
    data,
    mask,
    valid,
    wts,
    sat_peak,
    start,
    use_start,
    fixed_sx,
    fixed_sy,
    integrated,
    mode,
    max_iter,
    tol,
    sig_lo,
    sig_hi,
    b_lo,
    out_p,
    out_var,
    out_cost,
    out_iter,
    out_status,
    out_npix,
):
    """Fit every spot of ``data`` (n, h, w) with its own LM iteration.

    ``mask`` = pixels used in the fit, ``valid`` = pixels used for the start
    (mask plus saturated pixels). ``fixed_sx/sy[k] > 0`` fixes the widths of
    spot ``k``. ``out_var`` is the diagonal of the inverse normal matrix at the
    solution (scaled by the caller). Bounds: ``A > 0``, centre in
    ``[-0.5, w-0.5]``, widths in ``[sig_lo, sig_hi]``, ``b >= b_lo``.
    """
    n, h, w = data.shape
    Ex = np.empty(w)
    dEx = np.empty(w)
    dSx = np.empty(w)
    Ey = np.empty(h)
    dEy = np.empty(h)
    dSy = np.empty(h)
    H = np.zeros((6, 6))
    g = np.zeros(6)
    Hn = np.zeros((6, 6))
    gn = np.zeros(6)
    Hd = np.zeros((6, 6))
    L = np.zeros((6, 6))
    dp = np.zeros(6)
    p = np.zeros(6)
    pn = np.zeros(6)
    act = np.zeros(6, dtype=np.int64)
    var = np.zeros(6)
    lo = np.empty(6)
    hi = np.empty(6)
    for k in range(n):
        d = data[k]
        m = mask[k]
        wt = wts[k] if mode == WLS else wts[0]
        for i in range(6):
            out_p[k, i] = np.nan
            out_var[k, i] = np.nan
        out_cost[k] = np.nan
        out_iter[k] = 0
        npix = 0
        for r in range(h):
            for c in range(w):
                if m[r, c]:
                    npix += 1
        out_npix[k] = npix
        fixed = fixed_sx[k] > 0
        na = 0
        for i in range(6):
            if fixed and (i == 3 or i == 4):
                continue
            act[na] = i
            na += 1
        if npix < max(5, na):
            out_status[k] = FAILED
            continue
        if use_start:
            for i in range(6):
                p[i] = start[k, i]
            if fixed:
                p[3] = fixed_sx[k]
                p[4] = fixed_sy[k]
            ok = np.isfinite(p[0]) and np.isfinite(p[1]) and np.isfinite(p[2])
        else:
            ok = _start(d, m, valid[k], sat_peak[k], fixed_sx[k], fixed_sy[k], sig_lo, sig_hi, p)
        if not ok:
            out_status[k] = FAILED
            continue
        lo[0] = 1e-12
        hi[0] = np.inf
        lo[1] = -0.5
        hi[1] = w - 0.5
        lo[2] = -0.5
        hi[2] = h - 0.5
        lo[3] = sig_lo
        hi[3] = sig_hi
        lo[4] = sig_lo
        hi[4] = sig_hi
        lo[5] = b_lo
        hi[5] = np.inf
        for i in range(6):
            p[i] = min(max(p[i], lo[i]), hi[i])
        cost = _eval(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g)
        lam = 1e-3
        status = MAXITER
        it = 0
        while it < max_iter:
            it += 1
            for i in range(6):
                for j in range(i, 6):
                    Hd[i, j] = H[i, j]
                Hd[i, i] = H[i, i] * (1.0 + lam) + 1e-30
            if not _chol_solve(Hd, g, act, na, L, dp):
                lam *= 10.0
                if lam > 1e12:
                    status = FAILED
                    break
                continue
            for i in range(6):
                pn[i] = p[i]
            for i in range(na):
                pn[act[i]] = min(max(p[act[i]] + dp[i], lo[act[i]]), hi[act[i]])
            cn = _eval(d, m, wt, pn, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, Hn, gn)
            if cn <= cost:
                step = max(
                    max(abs(pn[1] - p[1]), abs(pn[2] - p[2])),
                    max(abs(pn[3] - p[3]), abs(pn[4] - p[4])),
                )
                for i in range(6):
                    p[i] = pn[i]
                    g[i] = gn[i]
                    for j in range(i, 6):
                        H[i, j] = Hn[i, j]
                cost = cn
                lam = max(lam * 0.1, 1e-9)
                if step < tol:
                    status = OK
                    break
            else:
                lam *= 10.0
                if lam > 1e10:
                    # no downhill step even with tiny steps: at a minimum
                    status = OK
                    break
        out_iter[k] = it
        for i in range(6):
            out_p[k, i] = p[i]
        out_cost[k] = cost
        if not _inv_diag(H, act, na, L, var):
            out_status[k] = FAILED
            continue
        for i in range(na):
            out_var[k, act[i]] = var[act[i]]
        if mode == POISSON:
            out_cost[k] = _pearson(d, m, p, integrated, Ex, dEx, dSx, Ey, dEy, dSy)
        elif mode == LS:
            if not _sandwich(d, m, p, integrated, act, na, H, L, Ex, dEx, dSx, Ey, dEy, dSy, var):
                out_status[k] = FAILED
                continue
            for i in range(na):
                out_var[k, act[i]] = var[act[i]]
        if status == FAILED:
            out_status[k] = FAILED
        elif not (p[0] > 1e-9):
            out_status[k] = FAILED
        elif p[1] < 0.0 or p[1] > w - 1.0 or p[2] < 0.0 or p[2] > h - 1.0:
            out_status[k] = EDGE
        elif not fixed and (p[3] >= 0.98 * sig_hi or p[4] >= 0.98 * sig_hi):
            out_status[k] = WIDE
        elif not fixed and (p[3] <= 1.02 * sig_lo or p[4] <= 1.02 * sig_lo):
            out_status[k] = COLLAPSE
        else:
            out_status[k] = status


@numba.njit(cache=True)
def _solve5(M, v, x):
    """Solve a symmetric 5x5 system by Cholesky; False if not (numerically) PD."""
    L = np.zeros((5, 5))
    for i in range(5):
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
    for i in range(5):
        s = v[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(4, -1, -1):
        s = x[i]
        for k in range(i + 1, 5):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True


@numba.njit(cache=True)
def _fgf_lsq(I, sel, rc, cc, x):
    """Eq. 15-16 normal equations over the pixels ``sel``; False if singular.

    Rows ``I·[X², Y², X, Y, 1]``, target ``-I ln I`` with coordinates
    relative to ``(rc, cc)`` for conditioning.
    """
    h, w = I.shape
    M = np.zeros((5, 5))
    v = np.zeros(5)
    a = np.empty(5)
    for r in range(h):
        for c in range(w):
            if not sel[r, c]:
                continue
            i = I[r, c]
            X = c - cc
            Y = r - rc
            a[0] = i * X * X
            a[1] = i * Y * Y
            a[2] = i * X
            a[3] = i * Y
            a[4] = i
            t = -i * math.log(i)
            for u in range(5):
                v[u] += a[u] * t
                for q in range(u + 1):
                    M[u, q] += a[u] * a[q]
    for u in range(5):
        for q in range(u + 1, 5):
            M[u, q] = M[q, u]
    return _solve5(M, v, x)


@numba.njit(cache=True)
def _fgf_params(th, rc, cc, res):
    """Eq. 17: (m, n, p, q, k) -> (x_c, y_c, m, n, ln A) in res; False if no maximum."""
    m_ = th[0]
    n_ = th[1]
    if not (m_ > 0.0 and n_ > 0.0):
        return False
    res[0] = -th[2] / (2.0 * m_) + cc
    res[1] = -th[3] / (2.0 * n_) + rc
    res[2] = m_
    res[3] = n_
    res[4] = th[2] * th[2] / (4.0 * m_) + th[3] * th[3] / (4.0 * n_) - th[4]
    return True


@numba.njit(cache=True)
def _select(order, idx, count, nu, w, min_pix, sel, rows, cols):
    """Mark ``order[:count]`` in ``sel``, then keep adding pixels along ``order``
    until there are >= min_pix pixels on >= 3 distinct rows and columns (the
    eq. 15 system is singular otherwise). Returns the number selected."""
    sel[:, :] = False
    rows[:] = False
    cols[:] = False
    nr = 0
    nc = 0
    j = 0
    while j < nu:
        if j >= count and j >= min_pix and nr >= 3 and nc >= 3:
            break
        q = idx[order[j]]
        r = q // w
        c = q % w
        sel[r, c] = True
        if not rows[r]:
            rows[r] = True
            nr += 1
        if not cols[c]:
            cols[c] = True
            nc += 1
        j += 1
    if nr < 3 or nc < 3:
        return -1
    return j


@numba.njit(cache=True)
def fgf_batch(I, use, T, min_pix, noise, out):
    """Paper 003 §2.4 two-pass fast Gaussian fit for every spot.

    ``I`` (n, h, w) background-subtracted intensity, ``use`` (n, h, w) usable
    pixels (valid, unsaturated, ``I > 0``). ``noise[k] > 0`` replaces the
    eq. 19 residual ``|I - S|`` by that noise level in the SNR. ``out[k]`` =
    (x, y, sx, sy, A, n_pixels_pass2, status).
    """
    n, h, w = I.shape
    sel = np.zeros((h, w), dtype=np.bool_)
    rows = np.zeros(h, dtype=np.bool_)
    cols = np.zeros(w, dtype=np.bool_)
    th = np.zeros(6)
    res = np.zeros(5)
    vals = np.empty(h * w)
    idx = np.empty(h * w, dtype=np.int64)
    snr = np.empty(h * w)
    for k in range(n):
        for i in range(7):
            out[k, i] = np.nan
        out[k, 6] = FAILED
        Ik = I[k]
        uk = use[k]
        nu = 0
        for r in range(h):
            for c in range(w):
                if uk[r, c]:
                    vals[nu] = Ik[r, c]
                    idx[nu] = r * w + c
                    nu += 1
        if nu < min_pix:
            continue
        # (2)(i): the five brightest pixels (more if they span < 3 rows/columns)
        order = np.argsort(-vals[:nu])
        q0 = idx[order[0]]
        rc = q0 // w
        cc = q0 % w
        # (2)(ii): first FGF, eq. 15-17; if the fit has no maximum (m or n <= 0,
        # e.g. the brightest pixels ring a saturated core), grow U by the next
        # brightest pixel and refit
        count = 5
        good = False
        while count <= nu:
            got = _select(order, idx, count, nu, w, 5, sel, rows, cols)
            if got < 0:
                break
            if _fgf_lsq(Ik, sel, rc, cc, th) and _fgf_params(th, rc, cc, res):
                good = True
                break
            count = got + 1
        if not good:
            continue
        # (2)(iii): eq. 18-20, SNR_i = |S_i / N_i| with N_i = I_i - S_i
        ns = 0
        for j in range(nu):
            q = idx[j]
            X = q % w - res[0]
            Y = q // w - res[1]
            S = math.exp(res[4] - res[2] * X * X - res[3] * Y * Y)
            N = abs(Ik[q // w, q % w] - S) if noise[k] <= 0 else noise[k]
            snr[j] = S / N if N > 0 else np.inf
            if snr[j] > T:
                ns += 1
        # (3)(i): U = {SNR > T}; at least min_pix pixels on >= 3 rows/columns,
        # completed in decreasing SNR order
        o2 = np.argsort(-snr[:nu])
        # (3)(ii): second FGF (same growth rule as pass 1 if it has no maximum)
        good = False
        while ns <= nu:
            got = _select(o2, idx, ns, nu, w, min_pix, sel, rows, cols)
            if got < 0:
                break
            if _fgf_lsq(Ik, sel, rc, cc, th) and _fgf_params(th, rc, cc, res):
                good = True
                ns = got
                break
            ns = got + 1
        if not good:
            continue
        out[k, 0] = res[0]
        out[k, 1] = res[1]
        out[k, 2] = 1.0 / math.sqrt(2.0 * res[2])
        out[k, 3] = 1.0 / math.sqrt(2.0 * res[3])
        out[k, 4] = math.exp(res[4]) if res[4] < 700 else np.inf
        out[k, 5] = ns
        out[k, 6] = OK
