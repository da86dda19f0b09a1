"""numba kernels for the Gaussian fitting family (``gf``, ``mle``; ``fgf`` has
its own, :mod:`spotcli.centroid._fgf_kernel`).

Imported lazily by :mod:`spotcli.centroid.gaussian`; importing this module
imports numba and compiles (cached on disk with ``cache=True``) on first call.

Model (package pixel convention, pixel ``c`` covers ``[c-0.5, c+0.5]``)::

    mu[r, c] = A * Ex[c] * Ey[r] + b

with ``Ex`` the fraction of a unit 1-D Gaussian (centre ``x0``, width ``sx``)
in pixel ``c`` (``integrated``: erf differences) or its density at the pixel
centre (``point``). ``A`` is therefore the integrated flux in both models.

One call fits every spot: a loop over spots inside the kernel, each with its
own Levenberg–Marquardt damping and convergence test; the 6x6 normal equations
are accumulated analytically (Gauss–Newton / Fisher scoring) and solved by
Cholesky.

:func:`lm_batch` is the hand-unrolled 6-parameter kernel of the default single
axis-aligned fit (the speed-critical path). :func:`lm_general` fits the general
model of the section below: joint groups of up to ``KMAX`` spots with a shared
background and shape, and round or rotated elliptical shapes; its model and
Jacobian are filled for all pixels in one call (:func:`_gmodel`), since
per-pixel calls with array arguments cost more than the model. The profiles
are the compiled twins of :func:`spotcli.model.axis_profile` and of the rotated
density of :func:`spotcli.model.gauss_pixels` (checked against them by the
noise-free tests in ``tests/test_gaussian.py``).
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


# Helpers shared by the fast kernel and the general model below. They are left
# to LLVM's inliner (inline="never" = no numba IR inlining): IR-inlining them
# made gf 7x7 ~5 % slower (same session A/B, benchmarks/bench_fit.py case).
@numba.njit(cache=True, inline="never")
def _pixel(z, mu, mode, wt, r, c):
    """One pixel's cost term, weight ``q`` and residual: Poisson deviance
    ``λ - z ln λ`` (λ = max(μ, 1e-9), q = 1/λ), else ``q (z - μ)²`` with
    q = 1 (LS) or ``wt[r, c]`` (WLS)."""
    if mode == POISSON:
        lam = mu if mu > 1e-9 else 1e-9
        if z > 0.0:
            dc = lam - z * math.log(lam)
        else:
            dc = lam
        return dc, 1.0 / lam, z - lam
    q = 1.0 if mode == LS else wt[r, c]
    res = z - mu
    return q * res * res, q, res


@numba.njit(cache=True)
def _eval(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g):
    """Cost, normal matrix ``H`` (upper triangle) and gradient ``g`` at ``p``.

    LS/WLS: ``H = Σ q J Jᵀ``, ``g = Σ q r J`` (Gauss–Newton). POISSON: Fisher
    scoring, ``q = 1/λ``, ``r = z - λ``, cost = ``Σ λ - z ln λ``. The 27 sums
    are kept in scalars (registers), not in the arrays, inside the pixel loop.
    """
    h, w = d.shape
    A = p[0]
    b = p[5]
    _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
    _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    cost = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    h00 = h01 = h02 = h03 = h04 = h05 = 0.0
    h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = 0.0
    h33 = h34 = h35 = 0.0
    h44 = h45 = 0.0
    h55 = 0.0
    for r in range(h):
        ey = Ey[r]
        aey = A * ey
        ady = A * dEy[r]
        ads = A * dSy[r]
        for c in range(w):
            if not m[r, c]:
                continue
            ex = Ex[c]
            j0 = ex * ey
            mu = A * j0 + b
            j1 = aey * dEx[c]
            j2 = ady * ex
            j3 = aey * dSx[c]
            j4 = ads * ex
            dc, q, res = _pixel(d[r, c], mu, mode, wt, r, c)
            cost += dc
            qr = q * res
            g0 += qr * j0
            g1 += qr * j1
            g2 += qr * j2
            g3 += qr * j3
            g4 += qr * j4
            g5 += qr
            q0 = q * j0
            q1 = q * j1
            q2 = q * j2
            q3 = q * j3
            q4 = q * j4
            h00 += q0 * j0
            h01 += q0 * j1
            h02 += q0 * j2
            h03 += q0 * j3
            h04 += q0 * j4
            h05 += q0
            h11 += q1 * j1
            h12 += q1 * j2
            h13 += q1 * j3
            h14 += q1 * j4
            h15 += q1
            h22 += q2 * j2
            h23 += q2 * j3
            h24 += q2 * j4
            h25 += q2
            h33 += q3 * j3
            h34 += q3 * j4
            h35 += q3
            h44 += q4 * j4
            h45 += q4
            h55 += q
    g[0] = g0
    g[1] = g1
    g[2] = g2
    g[3] = g3
    g[4] = g4
    g[5] = g5
    H[0, 0] = h00
    H[0, 1] = h01
    H[0, 2] = h02
    H[0, 3] = h03
    H[0, 4] = h04
    H[0, 5] = h05
    H[1, 1] = h11
    H[1, 2] = h12
    H[1, 3] = h13
    H[1, 4] = h14
    H[1, 5] = h15
    H[2, 2] = h22
    H[2, 3] = h23
    H[2, 4] = h24
    H[2, 5] = h25
    H[3, 3] = h33
    H[3, 4] = h34
    H[3, 5] = h35
    H[4, 4] = h44
    H[4, 5] = h45
    H[5, 5] = h55
    return cost


@numba.njit(cache=True)
def _eval_ls(d, m, p, integrated, Ex, dEx, dSx, Ey, dEy, dSy, H, g):
    """:func:`_eval` of unweighted least squares (``q = 1``): the multiplications
    by ``q`` are left out, which changes no bit (``1.0 * x == x``)."""
    h, w = d.shape
    A = p[0]
    b = p[5]
    _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
    _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    cost = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = 0.0
    h00 = h01 = h02 = h03 = h04 = h05 = 0.0
    h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = 0.0
    h33 = h34 = h35 = 0.0
    h44 = h45 = 0.0
    h55 = 0.0
    for r in range(h):
        ey = Ey[r]
        aey = A * ey
        ady = A * dEy[r]
        ads = A * dSy[r]
        for c in range(w):
            if not m[r, c]:
                continue
            ex = Ex[c]
            j0 = ex * ey
            mu = A * j0 + b
            j1 = aey * dEx[c]
            j2 = ady * ex
            j3 = aey * dSx[c]
            j4 = ads * ex
            res = d[r, c] - mu
            cost += res * res
            g0 += res * j0
            g1 += res * j1
            g2 += res * j2
            g3 += res * j3
            g4 += res * j4
            g5 += res
            h00 += j0 * j0
            h01 += j0 * j1
            h02 += j0 * j2
            h03 += j0 * j3
            h04 += j0 * j4
            h05 += j0
            h11 += j1 * j1
            h12 += j1 * j2
            h13 += j1 * j3
            h14 += j1 * j4
            h15 += j1
            h22 += j2 * j2
            h23 += j2 * j3
            h24 += j2 * j4
            h25 += j2
            h33 += j3 * j3
            h34 += j3 * j4
            h35 += j3
            h44 += j4 * j4
            h45 += j4
            h55 += 1.0
    g[0] = g0
    g[1] = g1
    g[2] = g2
    g[3] = g3
    g[4] = g4
    g[5] = g5
    H[0, 0] = h00
    H[0, 1] = h01
    H[0, 2] = h02
    H[0, 3] = h03
    H[0, 4] = h04
    H[0, 5] = h05
    H[1, 1] = h11
    H[1, 2] = h12
    H[1, 3] = h13
    H[1, 4] = h14
    H[1, 5] = h15
    H[2, 2] = h22
    H[2, 3] = h23
    H[2, 4] = h24
    H[2, 5] = h25
    H[3, 3] = h33
    H[3, 4] = h34
    H[3, 5] = h35
    H[4, 4] = h44
    H[4, 5] = h45
    H[5, 5] = h55
    return cost


@numba.njit(cache=True)
def _eval_any(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g):
    """:func:`_eval_ls` for unweighted least squares, else :func:`_eval`."""
    if mode == LS:
        return _eval_ls(d, m, p, integrated, Ex, dEx, dSx, Ey, dEy, dSy, H, g)
    return _eval(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g)


@numba.njit(cache=True, inline="always")
def _chol_factor(M, act, na, L):
    """Cholesky factor ``L Lᵀ = M[act][:, act]`` (upper triangle of M used); False if not PD."""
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
    return True


@numba.njit(cache=True, inline="always")
def _chol_subst(L, na, x):
    """Overwrite the right-hand side ``x[:na]`` with the solution of ``L Lᵀ x = rhs``."""
    for i in range(na):
        s = x[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(na - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, na):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@numba.njit(cache=True, inline="always")
def _chol_inverse(M, act, na, L, Mi):
    """``Mi[:na, :na] = inv(M[act][:, act])``: factor once, then ``na``
    forward/back substitutions; False if not PD."""
    if not _chol_factor(M, act, na, L):
        return False
    col = np.zeros(6)
    for t in range(na):
        for i in range(na):
            col[i] = 1.0 if i == t else 0.0
        _chol_subst(L, na, col)
        for i in range(na):
            Mi[i, t] = col[i]
    return True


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


@numba.njit(cache=True, inline="never")
def _leverage(Hi, Ja, na):
    """Pixel leverage ``Jᵀ H⁻¹ J`` over the ``na`` active parameters."""
    lev = 0.0
    for i in range(na):
        t = 0.0
        for j in range(na):
            t += Hi[i, j] * Ja[j]
        lev += Ja[i] * t
    return lev


@numba.njit(cache=True, inline="never")
def _add_outer(B, Ja, na, v):
    """Lower triangle of ``B += v J Jᵀ``."""
    for i in range(na):
        vi = v * Ja[i]
        for j in range(i + 1):
            B[i, j] += vi * Ja[j]


@numba.njit(cache=True, inline="never")
def _sandwich_diag(Hi, B, act, na, out):
    """``out[act] = diag(H⁻¹ B H⁻¹)`` with ``B`` given by its lower triangle."""
    for a in range(na):
        for b in range(a):
            B[b, a] = B[a, b]
    for i in range(na):
        s = 0.0
        for a in range(na):
            for b in range(na):
                s += Hi[i, a] * B[a, b] * Hi[b, i]
        out[act[i]] = s


@numba.njit(cache=True)
def _sandwich(d, m, p, integrated, act, na, H, L, Ex, dEx, dSx, Ey, dEy, dSy, vb, ig, out):
    """Covariance diagonal ``H⁻¹ (Σ v J Jᵀ) H⁻¹`` of an unweighted fit.

    ``ig < 0``: robust HC2, ``v = r²/(1-h)`` with ``h`` the pixel leverage;
    valid for any per-pixel noise, and the leverage term removes the ~20 %
    underestimate of plain HC0 on 7x7 cutouts, but with few bright pixels
    (σ ≲ 0.7 px) it still underestimates by up to 2x.
    ``ig >= 0``: camera model, ``v = vb + max(model - b, 0)·ig`` (background
    variance plus shot noise of the fitted spot, ``ig`` = 1/gain).
    """
    h, w = d.shape
    Hi = np.zeros((6, 6))
    if not _chol_inverse(H, act, na, L, Hi):
        return False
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
            lev = _leverage(Hi, Ja, na)
            if ig >= 0.0:
                r2 = vb + max(p[0] * J[0], 0.0) * ig
            else:
                r2 = res * res / max(1.0 - lev, 1e-3)
            _add_outer(B, Ja, na, r2)
    _sandwich_diag(Hi, B, act, na, out)
    return True


@numba.njit(cache=True)
def _sandwich6(d, m, p, integrated, H, L, Ex, dEx, dSx, Ey, dEy, dSy, fresh, vb, ig, out):
    """:func:`_sandwich` for all six parameters free, unrolled into scalars:
    the same floating-point operations in the same order (bit-identical), but
    no per-pixel calls, no index indirection and the 21 sums of ``B`` in
    registers."""
    h, w = d.shape
    Hi = np.zeros((6, 6))
    act = np.arange(6)
    if not _chol_inverse(H, act, 6, L, Hi):
        return False
    if not fresh:  # the profiles in Ex ... dSy are not those of p
        _axis(w, p[1], p[3], integrated, Ex, dEx, dSx)
        _axis(h, p[2], p[4], integrated, Ey, dEy, dSy)
    A = p[0]
    b = p[5]
    for c in range(w):  # A·dEx etc. per column: the products the per-pixel J uses
        dEx[c] = A * dEx[c]
        dSx[c] = A * dSx[c]
    i00 = Hi[0, 0]
    i01 = Hi[0, 1]
    i02 = Hi[0, 2]
    i03 = Hi[0, 3]
    i04 = Hi[0, 4]
    i05 = Hi[0, 5]
    i10 = Hi[1, 0]
    i11 = Hi[1, 1]
    i12 = Hi[1, 2]
    i13 = Hi[1, 3]
    i14 = Hi[1, 4]
    i15 = Hi[1, 5]
    i20 = Hi[2, 0]
    i21 = Hi[2, 1]
    i22 = Hi[2, 2]
    i23 = Hi[2, 3]
    i24 = Hi[2, 4]
    i25 = Hi[2, 5]
    i30 = Hi[3, 0]
    i31 = Hi[3, 1]
    i32 = Hi[3, 2]
    i33 = Hi[3, 3]
    i34 = Hi[3, 4]
    i35 = Hi[3, 5]
    i40 = Hi[4, 0]
    i41 = Hi[4, 1]
    i42 = Hi[4, 2]
    i43 = Hi[4, 3]
    i44 = Hi[4, 4]
    i45 = Hi[4, 5]
    i50 = Hi[5, 0]
    i51 = Hi[5, 1]
    i52 = Hi[5, 2]
    i53 = Hi[5, 3]
    i54 = Hi[5, 4]
    i55 = Hi[5, 5]
    b00 = b10 = b11 = b20 = b21 = b22 = 0.0
    b30 = b31 = b32 = b33 = 0.0
    b40 = b41 = b42 = b43 = b44 = 0.0
    b50 = b51 = b52 = b53 = b54 = b55 = 0.0
    model = ig >= 0.0
    for r in range(h):
        ey = Ey[r]
        dy = dEy[r]
        sy = dSy[r]
        for c in range(w):
            if not m[r, c]:
                continue
            ex = Ex[c]
            j0 = ex * ey
            j1 = dEx[c] * ey
            aex = A * ex
            j2 = aex * dy
            j3 = dSx[c] * ey
            j4 = aex * sy
            if model:
                v = vb + max(A * j0, 0.0) * ig
            else:
                res = d[r, c] - (A * j0 + b)
                t0 = 0.0 + i00 * j0
                t0 += i01 * j1
                t0 += i02 * j2
                t0 += i03 * j3
                t0 += i04 * j4
                t0 += i05
                t1 = 0.0 + i10 * j0
                t1 += i11 * j1
                t1 += i12 * j2
                t1 += i13 * j3
                t1 += i14 * j4
                t1 += i15
                t2 = 0.0 + i20 * j0
                t2 += i21 * j1
                t2 += i22 * j2
                t2 += i23 * j3
                t2 += i24 * j4
                t2 += i25
                t3 = 0.0 + i30 * j0
                t3 += i31 * j1
                t3 += i32 * j2
                t3 += i33 * j3
                t3 += i34 * j4
                t3 += i35
                t4 = 0.0 + i40 * j0
                t4 += i41 * j1
                t4 += i42 * j2
                t4 += i43 * j3
                t4 += i44 * j4
                t4 += i45
                t5 = 0.0 + i50 * j0
                t5 += i51 * j1
                t5 += i52 * j2
                t5 += i53 * j3
                t5 += i54 * j4
                t5 += i55
                lev = 0.0 + j0 * t0
                lev += j1 * t1
                lev += j2 * t2
                lev += j3 * t3
                lev += j4 * t4
                lev += t5
                v = res * res / max(1.0 - lev, 1e-3)
            v0 = v * j0
            v1 = v * j1
            v2 = v * j2
            v3 = v * j3
            v4 = v * j4
            b00 += v0 * j0
            b10 += v1 * j0
            b11 += v1 * j1
            b20 += v2 * j0
            b21 += v2 * j1
            b22 += v2 * j2
            b30 += v3 * j0
            b31 += v3 * j1
            b32 += v3 * j2
            b33 += v3 * j3
            b40 += v4 * j0
            b41 += v4 * j1
            b42 += v4 * j2
            b43 += v4 * j3
            b44 += v4 * j4
            b50 += v * j0
            b51 += v * j1
            b52 += v * j2
            b53 += v * j3
            b54 += v * j4
            b55 += v
    B = np.zeros((6, 6))
    B[0, 0] = b00
    B[1, 0] = b10
    B[1, 1] = b11
    B[2, 0] = b20
    B[2, 1] = b21
    B[2, 2] = b22
    B[3, 0] = b30
    B[3, 1] = b31
    B[3, 2] = b32
    B[3, 3] = b33
    B[4, 0] = b40
    B[4, 1] = b41
    B[4, 2] = b42
    B[4, 3] = b43
    B[4, 4] = b44
    B[5, 0] = b50
    B[5, 1] = b51
    B[5, 2] = b52
    B[5, 3] = b53
    B[5, 4] = b54
    B[5, 5] = b55
    _sandwich_diag(Hi, B, act, 6, out)
    return True


@numba.njit(cache=True)
def _chol_solve(M, rhs, act, na, L, x):
    """Solve ``M[act][:, act] x = rhs[act]`` (upper triangle of M used); False if not PD."""
    if not _chol_factor(M, act, na, L):
        return False
    for i in range(na):
        x[i] = rhs[act[i]]
    _chol_subst(L, na, x)
    return True


@numba.njit(cache=True)
def _inv_diag(M, act, na, L, out):
    """Diagonal of ``inv(M[act][:, act])`` via Cholesky; False if not PD."""
    Mi = np.zeros((6, 6))
    if not _chol_inverse(M, act, na, L, Mi):
        return False
    for t in range(na):
        out[act[t]] = Mi[t, t]
    return True


@numba.njit(cache=True)
def _start(d, m, valid, sat_peak, fixed_sx, fixed_sy, lo, hi, p):
    """Moment start ``p`` = (A, x0, y0, sx, sy, b); returns False if no signal.

    ``b`` = median of the valid border ring; peak over all valid pixels (also
    saturated ones); centre = CG of ``d - t`` over fit pixels above
    ``t = b + 0.25 (peak_fit - b)`` (``peak_fit`` = brightest unsaturated
    pixel); width from ``flux = 2 pi s^2 (peak - b)``.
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
    # threshold from the brightest *fitted* pixel (saturated ones are excluded)
    fpk = -np.inf
    for r in range(h):
        for c in range(w):
            if m[r, c] and d[r, c] > fpk:
                fpk = d[r, c]
    t = b + 0.25 * min(amp, fpk - b)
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


@numba.njit(cache=True, inline="never")
def _reset(out_p, out_var, out_cost, out_iter, out_npix, k, m):
    """Spot ``k``'s outputs to NaN / 0 and its fitted-pixel count (returned)."""
    for i in range(out_p.shape[1]):
        out_p[k, i] = np.nan
        out_var[k, i] = np.nan
    out_cost[k] = np.nan
    out_iter[k] = 0
    h, w = m.shape
    npix = 0
    for r in range(h):
        for c in range(w):
            if m[r, c]:
                npix += 1
    out_npix[k] = npix
    return npix


@numba.njit(cache=True, inline="never")
def _converged(step, tol, lam, cost, cn):
    """An accepted step from ``cost`` to ``cn`` ends the fit: a tiny step under
    heavy damping is not convergence, unless the cost no longer decreases either."""
    rel = (cost - cn) / max(abs(cost), 1e-300)
    return step < tol and (lam <= 1e-2 or rel < 1e-13)


@numba.njit(cache=True, inline="never")
def _damp(H, Hd, P, lam):
    """Upper triangle of the damped normal matrix ``Hd = H + λ diag(H)``."""
    for i in range(P):
        for j in range(i, P):
            Hd[i, j] = H[i, j]
        Hd[i, i] = H[i, i] * (1.0 + lam) + 1e-30


@numba.njit(cache=True, inline="never")
def _free(p, g, lo, hi, act, na, act2):
    """Projected LM: ``act2[:nb]`` = the active parameters not on a bound whose
    gradient points outward (clamping them would spoil the step); returns nb."""
    nb = 0
    for i in range(na):
        j = act[i]
        if (p[j] <= lo[j] and g[j] < 0.0) or (p[j] >= hi[j] and g[j] > 0.0):
            continue
        act2[nb] = j
        nb += 1
    return nb


@numba.njit(cache=True, inline="never")
def _trial(p, dp, lo, hi, act2, nb, P, pn):
    """``pn = p`` plus the step ``dp`` on the free parameters, clamped to the bounds."""
    for i in range(P):
        pn[i] = p[i]
    for i in range(nb):
        pn[act2[i]] = min(max(p[act2[i]] + dp[i], lo[act2[i]]), hi[act2[i]])


@numba.njit(cache=True, inline="never")
def _accept(p, g, H, pn, gn, Hn, P):
    """Take the trial point: ``p, g, H = pn, gn, Hn`` (upper triangle of H)."""
    for i in range(P):
        p[i] = pn[i]
        g[i] = gn[i]
        for j in range(i, P):
            H[i, j] = Hn[i, j]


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
    noise_model,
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
    solution (scaled by the caller); ``noise_model[k] = (vb, 1/gain)`` selects
    the camera-model covariance of unweighted fits (``1/gain < 0``: HC2). Bounds: ``A > 0``, centre in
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
    act2 = np.zeros(6, dtype=np.int64)
    var = np.zeros(6)
    lo = np.empty(6)
    hi = np.empty(6)
    for k in range(n):
        d = data[k]
        m = mask[k]
        wt = wts[k] if mode == WLS else wts[0]
        npix = _reset(out_p, out_var, out_cost, out_iter, out_npix, k, m)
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
        cost = _eval_any(d, m, wt, p, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, H, g)
        fresh = True  # Ex ... dSy hold the profiles of p
        lam = 1e-3
        status = MAXITER
        it = 0
        while it < max_iter:
            it += 1
            _damp(H, Hd, 6, lam)
            nb = _free(p, g, lo, hi, act, na, act2)
            if nb == 0:
                status = OK
                break
            if not _chol_solve(Hd, g, act2, nb, L, dp):
                lam *= 10.0
                if lam > 1e12:
                    status = FAILED
                    break
                continue
            _trial(p, dp, lo, hi, act2, nb, 6, pn)
            cn = _eval_any(d, m, wt, pn, integrated, mode, Ex, dEx, dSx, Ey, dEy, dSy, Hn, gn)
            fresh = cn <= cost
            if fresh:
                step = max(
                    max(abs(pn[1] - p[1]), abs(pn[2] - p[2])),
                    max(abs(pn[3] - p[3]), abs(pn[4] - p[4])),
                )
                _accept(p, g, H, pn, gn, Hn, 6)
                done = _converged(step, tol, lam, cost, cn)
                cost = cn
                if done:
                    status = OK
                    break
                lam = max(lam * 0.1, 1e-9)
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
        # LS: the sandwich below inverts the same H by the same Cholesky (it fails
        # exactly when this would) and overwrites out_var, so this is skipped
        if mode != LS or na != 6:
            if not _inv_diag(H, act, na, L, var):
                out_status[k] = FAILED
                continue
            for i in range(na):
                out_var[k, act[i]] = var[act[i]]
        if mode == POISSON:
            out_cost[k] = _pearson(d, m, p, integrated, Ex, dEx, dSx, Ey, dEy, dSy)
        elif mode == LS:
            vb, ig = noise_model[k, 0], noise_model[k, 1]
            if na == 6:
                ok = _sandwich6(
                    d, m, p, integrated, H, L, Ex, dEx, dSx, Ey, dEy, dSy, fresh, vb, ig, var
                )
            else:
                ok = _sandwich(
                    d, m, p, integrated, act, na, H, L, Ex, dEx, dSx, Ey, dEy, dSy, vb, ig, var
                )
            if not ok:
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


# ----------------------------------------------------------------------------- general model
# Joint fits of blended groups (k components, one shared background and one
# shared PSF shape) and rotated elliptical Gaussians. Parameter layout:
#   p[0] = b, p[1 : 1 + ns] = shape, then (A_j, x_j, y_j) at 1 + ns + 3 j,
# component 0 the primary spot. Shapes: ROUND (ns = 1: σ), AXES (ns = 2: σx, σy),
# ELLIPTICAL (ns = 3: covariance cxx, cyy, cxy in px²); ns = 0: widths fixed.

ROUND = 0
AXES = 1
ELLIPTICAL = 2
#: most components in one joint fit
KMAX = 4
PMAX = 1 + 3 + 3 * KMAX


@numba.njit(cache=True)
def _gprep(p, nc, ns, shape, fsig, integrated, h, w, EX, DX, SX, EY, DY, SY, PR):
    """Per-component 1-D profiles (separable shapes) or the precision matrix
    (elliptical); False if the covariance is not positive definite."""
    if shape == ELLIPTICAL:
        cxx = p[1]
        cyy = p[2]
        cxy = p[3]
        det = cxx * cyy - cxy * cxy
        if not (det > 1e-12 * cxx * cyy) or not (cxx > 0.0):
            return False
        PR[0] = cyy / det
        PR[1] = cxx / det
        PR[2] = -cxy / det
        PR[3] = 1.0 / (2.0 * math.pi * math.sqrt(det))
        return True
    if ns == 0:
        sx = fsig
        sy = fsig
    elif ns == 1:
        sx = p[1]
        sy = p[1]
    else:
        sx = p[1]
        sy = p[2]
    for j in range(nc):
        base = 1 + ns + 3 * j
        _axis(w, p[base + 1], sx, integrated, EX[j], DX[j], SX[j])
        _axis(h, p[base + 2], sy, integrated, EY[j], DY[j], SY[j])
    return True


@numba.njit(cache=True)
def _gmodel(m, p, nc, ns, shape, fsig, integrated, W, MU, JJ):
    """Model ``MU[r, c]`` and Jacobian ``JJ[r * w + c, :P]`` of every masked pixel;
    False if the shape is invalid (one call per evaluation: per-pixel calls
    cost more than the model itself).

    Elliptical: ``Σ_nodes w f(node)`` over a Gauss–Legendre grid inside the
    pixel (one node at the centre for point sampling) with
    ``∂ln f/∂x0 = (C⁻¹d)_x``, ``∂ln f/∂cxx = ½((C⁻¹d)_x² - C⁻¹_xx)``,
    ``∂ln f/∂cxy = (C⁻¹d)_x (C⁻¹d)_y - C⁻¹_xy``. The node exponentials are
    factored about the pixel centre, ``q(X + u) = q(X) + 2 uᵀC⁻¹X + q(u)``,
    so a pixel costs 1 + 2·nodes exponentials instead of nodes².
    """
    EX, DX, SX, EY, DY, SY, PR, gu, gw, J, WQ, FU, FV = W
    h, w = m.shape
    if not _gprep(p, nc, ns, shape, fsig, integrated, h, w, EX, DX, SX, EY, DY, SY, PR):
        return False
    P = 1 + ns + 3 * nc
    nq = gu.shape[0]
    pxx = PR[0]
    pyy = PR[1]
    pxy = PR[2]
    if shape == ELLIPTICAL:
        nrm = PR[3]
        for a in range(nq):
            for b in range(nq):
                ua = gu[a]
                ub = gu[b]
                WQ[a, b] = (
                    gw[a]
                    * gw[b]
                    * nrm
                    * math.exp(-0.5 * (pxx * ub * ub + 2.0 * pxy * ub * ua + pyy * ua * ua))
                )
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            row = r * w + c
            for i in range(P):
                JJ[row, i] = 0.0
            JJ[row, 0] = 1.0
            mu = p[0]
            if shape != ELLIPTICAL:
                for j in range(nc):
                    base = 1 + ns + 3 * j
                    A = p[base]
                    ex = EX[j, c]
                    ey = EY[j, r]
                    e = ex * ey
                    mu += A * e
                    JJ[row, base] = e
                    JJ[row, base + 1] = A * DX[j, c] * ey
                    JJ[row, base + 2] = A * ex * DY[j, r]
                    if ns == 2:
                        JJ[row, 1] += A * SX[j, c] * ey
                        JJ[row, 2] += A * ex * SY[j, r]
                    elif ns == 1:
                        JJ[row, 1] += A * (SX[j, c] * ey + ex * SY[j, r])
                MU[r, c] = mu
                continue
            for j in range(nc):
                base = 1 + ns + 3 * j
                A = p[base]
                X = c - p[base + 1]
                Y = r - p[base + 2]
                Ux = pxx * X + pxy * Y
                Uy = pxy * X + pyy * Y
                e0 = math.exp(-0.5 * (X * Ux + Y * Uy))
                if e0 == 0.0:
                    continue
                for b in range(nq):
                    FU[b] = math.exp(-gu[b] * Ux)
                    FV[b] = math.exp(-gu[b] * Uy)
                f = 0.0
                fx = 0.0
                fy = 0.0
                fa = 0.0
                fb = 0.0
                fc = 0.0
                for a in range(nq):
                    ua = gu[a]
                    for b in range(nq):
                        ub = gu[b]
                        v = e0 * FU[b] * FV[a] * WQ[a, b]
                        ux = Ux + pxx * ub + pxy * ua
                        uy = Uy + pxy * ub + pyy * ua
                        f += v
                        fx += v * ux
                        fy += v * uy
                        fa += v * ux * ux
                        fb += v * uy * uy
                        fc += v * ux * uy
                mu += A * f
                JJ[row, base] = f
                JJ[row, base + 1] = A * fx
                JJ[row, base + 2] = A * fy
                JJ[row, 1] += A * 0.5 * (fa - pxx * f)
                JJ[row, 2] += A * 0.5 * (fb - pyy * f)
                JJ[row, 3] += A * (fc - pxy * f)
            MU[r, c] = mu
    return True


@numba.njit(cache=True)
def _geval(d, m, wt, p, nc, ns, shape, fsig, integrated, mode, W, MU, JJ, H, g):
    """Cost, normal matrix ``H`` (upper triangle) and gradient of the general
    model, as :func:`_eval`; ``inf`` if the shape is invalid."""
    h, w = d.shape
    P = 1 + ns + 3 * nc
    for i in range(P):
        g[i] = 0.0
        for j in range(i, P):
            H[i, j] = 0.0
    if not _gmodel(m, p, nc, ns, shape, fsig, integrated, W, MU, JJ):
        return np.inf
    cost = 0.0
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            mu = MU[r, c]
            row = r * w + c
            dc, q, res = _pixel(d[r, c], mu, mode, wt, r, c)
            cost += dc
            qr = q * res
            for i in range(P):
                ji = JJ[row, i]
                g[i] += qr * ji
                qj = q * ji
                for k in range(i, P):
                    H[i, k] += qj * JJ[row, k]
    return cost


@numba.njit(cache=True)
def _ginverse(M, act, na, L, Mi):
    """``Mi[:na, :na] = inv(M[act][:, act])`` (any size); False if not PD."""
    if not _chol_factor(M, act, na, L):
        return False
    col = np.zeros(na)
    for t in range(na):
        for i in range(na):
            col[i] = 1.0 if i == t else 0.0
        _chol_subst(L, na, col)
        for i in range(na):
            Mi[i, t] = col[i]
    return True


@numba.njit(cache=True)
def _gsandwich(d, m, p, nc, ns, shape, fsig, integrated, W, MU, JJ, act, na, H, L, vb, ig, out):
    """Diagonal of ``H⁻¹ (Σ v J Jᵀ) H⁻¹`` of an unweighted general fit (see :func:`_sandwich`)."""
    h, w = d.shape
    Hi = np.zeros((na, na))
    if not _ginverse(H, act, na, L, Hi):
        return False
    _gmodel(m, p, nc, ns, shape, fsig, integrated, W, MU, JJ)
    B = np.zeros((na, na))
    Ja = np.zeros(na)
    for r in range(h):
        for c in range(w):
            if not m[r, c]:
                continue
            mu = MU[r, c]
            for i in range(na):
                Ja[i] = JJ[r * w + c, act[i]]
            if ig >= 0.0:
                v = vb + max(mu - p[0], 0.0) * ig
            else:
                res = d[r, c] - mu
                v = res * res / max(1.0 - _leverage(Hi, Ja, na), 1e-3)
            _add_outer(B, Ja, na, v)
    _sandwich_diag(Hi, B, act, na, out)
    return True


@numba.njit(cache=True)
def _gstart(d, m, valid, sat_peak, nbr, nc, ns, shape, fsig, lo_s, hi_s, region, p6, p):
    """Start of the general fit: the moment start of :func:`_start` over the
    pixels nearer to the primary than to any neighbour (its Voronoi cell), the
    neighbours at their peaks with the primary's width, flux from their peak
    pixel. The primary's reference is the brightest valid pixel nearer the
    window centre than to any neighbour peak."""
    h, w = d.shape
    xc = 0.5 * (w - 1)
    yc = 0.5 * (h - 1)
    best = -np.inf
    rx = xc
    ry = yc
    for r in range(h):
        for c in range(w):
            if not valid[r, c]:
                continue
            d0 = (c - xc) ** 2 + (r - yc) ** 2
            mine = True
            for j in range(1, nc):
                if (c - nbr[j - 1, 0]) ** 2 + (r - nbr[j - 1, 1]) ** 2 < d0:
                    mine = False
                    break
            if mine and d[r, c] > best:
                best = d[r, c]
                rx = c
                ry = r
    for r in range(h):
        for c in range(w):
            d0 = (c - rx) ** 2 + (r - ry) ** 2
            mine = True
            for j in range(1, nc):
                if (c - nbr[j - 1, 0]) ** 2 + (r - nbr[j - 1, 1]) ** 2 < d0:
                    mine = False
                    break
            region[r, c] = mine
    mv = m & region
    vv = valid & region
    if not _start(d, mv, vv, sat_peak, fsig, fsig, lo_s, hi_s, p6):
        return False
    b = p6[5]
    s = math.sqrt(p6[3] * p6[4])
    p[0] = b
    if shape == ELLIPTICAL:
        p[1] = p6[3] * p6[3]
        p[2] = p6[4] * p6[4]
        p[3] = 0.0
        sx = p6[3]
        sy = p6[4]
    elif ns == 2:
        p[1] = p6[3]
        p[2] = p6[4]
        sx = p6[3]
        sy = p6[4]
    elif ns == 1:
        p[1] = s
        sx = s
        sy = s
    else:
        sx = fsig
        sy = fsig
    base = 1 + ns
    p[base] = p6[0]
    p[base + 1] = p6[1]
    p[base + 2] = p6[2]
    for j in range(1, nc):
        base = 1 + ns + 3 * j
        x = nbr[j - 1, 0]
        y = nbr[j - 1, 1]
        c = min(max(int(round(x)), 0), w - 1)
        r = min(max(int(round(y)), 0), h - 1)
        amp = d[r, c] - b if valid[r, c] else p6[0] / (2.0 * math.pi * sx * sy)
        p[base] = max(2.0 * math.pi * sx * sy * amp, 0.05 * p6[0])
        p[base + 1] = x
        p[base + 2] = y
    return True


@numba.njit(cache=True)
def lm_general(
    data,
    mask,
    valid,
    wts,
    sat_peak,
    nbr,
    ncomp,
    shape,
    fixed_s,
    integrated,
    gu,
    gw,
    mode,
    max_iter,
    tol,
    sig_lo,
    sig_hi,
    b_lo,
    noise_model,
    out_p,
    out_var,
    out_cost,
    out_iter,
    out_status,
    out_npix,
):
    """Fit every spot with the general model (see the section comment).

    ``nbr`` (n, KMAX-1, 2) cutout (x, y) of the neighbours, ``ncomp[k]`` the
    components of spot ``k`` (1 = no neighbour); ``fixed_s[k] > 0`` fixes the
    (round) width. Outputs as :func:`lm_batch` in the layout above, status of
    the primary; the LM loop (projected bounds, damping, convergence test) is
    the one of :func:`lm_batch`.
    """
    n, h, w = data.shape
    EX = np.zeros((KMAX, w))
    DX = np.zeros((KMAX, w))
    SX = np.zeros((KMAX, w))
    EY = np.zeros((KMAX, h))
    DY = np.zeros((KMAX, h))
    SY = np.zeros((KMAX, h))
    PR = np.zeros(4)
    J = np.zeros(PMAX)
    nq = gu.shape[0]
    W = (EX, DX, SX, EY, DY, SY, PR, gu, gw, J, np.zeros((nq, nq)), np.zeros(nq), np.zeros(nq))
    MU = np.zeros((h, w))
    JJ = np.zeros((h * w, PMAX))
    H = np.zeros((PMAX, PMAX))
    g = np.zeros(PMAX)
    Hn = np.zeros((PMAX, PMAX))
    gn = np.zeros(PMAX)
    Hd = np.zeros((PMAX, PMAX))
    L = np.zeros((PMAX, PMAX))
    dp = np.zeros(PMAX)
    p = np.zeros(PMAX)
    pn = np.zeros(PMAX)
    p6 = np.zeros(6)
    act = np.zeros(PMAX, dtype=np.int64)
    act2 = np.zeros(PMAX, dtype=np.int64)
    var = np.zeros(PMAX)
    lo = np.empty(PMAX)
    hi = np.empty(PMAX)
    region = np.zeros((h, w), dtype=np.bool_)
    for k in range(n):
        d = data[k]
        m = mask[k]
        wt = wts[k] if mode == WLS else wts[0]
        npix = _reset(out_p, out_var, out_cost, out_iter, out_npix, k, m)
        nc = ncomp[k]
        fs = fixed_s[k]
        if fs > 0:
            ns = 0
        elif shape == ELLIPTICAL:
            ns = 3
        elif shape == AXES:
            ns = 2
        else:
            ns = 1
        P = 1 + ns + 3 * nc
        if npix < max(5, P):
            out_status[k] = FAILED
            continue
        if not _gstart(
            d, m, valid[k], sat_peak[k], nbr[k], nc, ns, shape, fs, sig_lo, sig_hi, region, p6, p
        ):
            out_status[k] = FAILED
            continue
        lo[0] = b_lo
        hi[0] = np.inf
        for i in range(1, 1 + ns):
            if shape == ELLIPTICAL:
                lo[i] = sig_lo * sig_lo if i < 3 else -np.inf
                hi[i] = sig_hi * sig_hi if i < 3 else np.inf
            else:
                lo[i] = sig_lo
                hi[i] = sig_hi
        for j in range(nc):
            base = 1 + ns + 3 * j
            lo[base] = 1e-12
            hi[base] = np.inf
            e = 0.5 if j == 0 else 2.0
            lo[base + 1] = -e
            hi[base + 1] = w - 1.0 + e
            lo[base + 2] = -e
            hi[base + 2] = h - 1.0 + e
        for i in range(P):
            p[i] = min(max(p[i], lo[i]), hi[i])
            act[i] = i
        cost = _geval(d, m, wt, p, nc, ns, shape, fs, integrated, mode, W, MU, JJ, H, g)
        if not np.isfinite(cost):
            out_status[k] = FAILED
            continue
        lam = 1e-3
        status = MAXITER
        it = 0
        while it < max_iter:
            it += 1
            _damp(H, Hd, P, lam)
            nb = _free(p, g, lo, hi, act, P, act2)
            if nb == 0:
                status = OK
                break
            if not _chol_solve(Hd, g, act2, nb, L, dp):
                lam *= 10.0
                if lam > 1e12:
                    status = FAILED
                    break
                continue
            _trial(p, dp, lo, hi, act2, nb, P, pn)
            cn = _geval(d, m, wt, pn, nc, ns, shape, fs, integrated, mode, W, MU, JJ, Hn, gn)
            if cn <= cost:
                step = 0.0
                for j in range(nc):
                    base = 1 + ns + 3 * j
                    step = max(step, abs(pn[base + 1] - p[base + 1]))
                    step = max(step, abs(pn[base + 2] - p[base + 2]))
                for i in range(1, 1 + ns):
                    ds = abs(pn[i] - p[i])
                    if shape == ELLIPTICAL:  # dσ ≈ dC / 2σ
                        ds = ds / (2.0 * math.sqrt(max(p[1], p[2])))
                    step = max(step, ds)
                _accept(p, g, H, pn, gn, Hn, P)
                done = _converged(step, tol, lam, cost, cn)
                cost = cn
                if done:
                    status = OK
                    break
                lam = max(lam * 0.1, 1e-9)
            else:
                lam *= 10.0
                if lam > 1e10:
                    status = OK
                    break
        out_iter[k] = it
        for i in range(P):
            out_p[k, i] = p[i]
        out_cost[k] = cost
        Mi = np.zeros((P, P))
        if not _ginverse(H, act, P, L, Mi):
            out_status[k] = FAILED
            continue
        for i in range(P):
            out_var[k, i] = Mi[i, i]
        if mode == POISSON:
            _gmodel(m, p, nc, ns, shape, fs, integrated, W, MU, JJ)
            s = 0.0
            for r in range(h):
                for c in range(w):
                    if m[r, c]:
                        lam_ = max(MU[r, c], 1e-9)
                        s += (d[r, c] - lam_) ** 2 / lam_
            out_cost[k] = s
        elif mode == LS:
            vb, ig = noise_model[k, 0], noise_model[k, 1]
            if not _gsandwich(
                d, m, p, nc, ns, shape, fs, integrated, W, MU, JJ, act, P, H, L, vb, ig, var
            ):
                out_status[k] = FAILED
                continue
            for i in range(P):
                out_var[k, i] = var[i]
        # widths of the primary for the bound tests
        if ns == 0:
            wa = fs
            wb = fs
        elif shape == ELLIPTICAL:
            mm = 0.5 * (p[1] + p[2])
            dd = math.sqrt((0.5 * (p[1] - p[2])) ** 2 + p[3] * p[3])
            wa = math.sqrt(mm + dd)
            wb = math.sqrt(max(mm - dd, 0.0))
        elif ns == 2:
            wa = max(p[1], p[2])
            wb = min(p[1], p[2])
        else:
            wa = p[1]
            wb = p[1]
        base = 1 + ns
        if status == FAILED:
            out_status[k] = FAILED
        elif not (p[base] > 1e-9):
            out_status[k] = FAILED
        elif (
            p[base + 1] < 0.0 or p[base + 1] > w - 1.0 or p[base + 2] < 0.0 or p[base + 2] > h - 1.0
        ):
            out_status[k] = EDGE
        elif ns > 0 and wa >= 0.98 * sig_hi:
            out_status[k] = WIDE
        elif ns > 0 and wb <= 1.02 * sig_lo:
            out_status[k] = COLLAPSE
        else:
            out_status[k] = status


# ----------------------------------------------------------------------------- CRLB
@numba.njit(cache=True)
def _fisher6(Ex, dEx, dSx, Ey, dEy, dSy, F, b, rn2, mask, use_mask, shot, out):
    """:func:`fisher_axes` for both widths free, the 36 sums in scalars (the same
    operations in the same order)."""
    k, w = Ex.shape
    h = Ey.shape[1]
    for a in range(k):
        s00 = s01 = s02 = s03 = s04 = s05 = 0.0
        s10 = s11 = s12 = s13 = s14 = s15 = 0.0
        s20 = s21 = s22 = s23 = s24 = s25 = 0.0
        s30 = s31 = s32 = s33 = s34 = s35 = 0.0
        s40 = s41 = s42 = s43 = s44 = s45 = 0.0
        s50 = s51 = s52 = s53 = s54 = s55 = 0.0
        Fa = F[a]
        ba = b[a]
        ra = rn2[a]
        for r in range(h):
            ey = Ey[a, r]
            fe = Fa * ey
            fd = Fa * dEy[a, r]
            fs = Fa * dSy[a, r]
            for c in range(w):
                ex = Ex[a, c]
                j0 = ey * ex
                mu = Fa * j0 + ba
                if shot:
                    var = ra + (0.0 if mu < 0.0 else mu)
                else:
                    var = ra + 0.0
                q = 1.0 / var if var > 0.0 else 0.0
                if use_mask:
                    q = q * (1.0 if mask[a, r, c] else 0.0)
                j1 = fe * dEx[a, c]
                j2 = fd * ex
                j3 = fe * dSx[a, c]
                j4 = fs * ex
                j5 = 1.0
                q0 = q * j0
                s00 += q0 * j0
                s01 += q0 * j1
                s02 += q0 * j2
                s03 += q0 * j3
                s04 += q0 * j4
                s05 += q0 * j5
                q1 = q * j1
                s10 += q1 * j0
                s11 += q1 * j1
                s12 += q1 * j2
                s13 += q1 * j3
                s14 += q1 * j4
                s15 += q1 * j5
                q2 = q * j2
                s20 += q2 * j0
                s21 += q2 * j1
                s22 += q2 * j2
                s23 += q2 * j3
                s24 += q2 * j4
                s25 += q2 * j5
                q3 = q * j3
                s30 += q3 * j0
                s31 += q3 * j1
                s32 += q3 * j2
                s33 += q3 * j3
                s34 += q3 * j4
                s35 += q3 * j5
                q4 = q * j4
                s40 += q4 * j0
                s41 += q4 * j1
                s42 += q4 * j2
                s43 += q4 * j3
                s44 += q4 * j4
                s45 += q4 * j5
                q5 = q * j5
                s50 += q5 * j0
                s51 += q5 * j1
                s52 += q5 * j2
                s53 += q5 * j3
                s54 += q5 * j4
                s55 += q5 * j5
        out[a, 0, 0] = 0.0 + s00
        out[a, 0, 1] = 0.0 + s01
        out[a, 0, 2] = 0.0 + s02
        out[a, 0, 3] = 0.0 + s03
        out[a, 0, 4] = 0.0 + s04
        out[a, 0, 5] = 0.0 + s05
        out[a, 1, 0] = 0.0 + s10
        out[a, 1, 1] = 0.0 + s11
        out[a, 1, 2] = 0.0 + s12
        out[a, 1, 3] = 0.0 + s13
        out[a, 1, 4] = 0.0 + s14
        out[a, 1, 5] = 0.0 + s15
        out[a, 2, 0] = 0.0 + s20
        out[a, 2, 1] = 0.0 + s21
        out[a, 2, 2] = 0.0 + s22
        out[a, 2, 3] = 0.0 + s23
        out[a, 2, 4] = 0.0 + s24
        out[a, 2, 5] = 0.0 + s25
        out[a, 3, 0] = 0.0 + s30
        out[a, 3, 1] = 0.0 + s31
        out[a, 3, 2] = 0.0 + s32
        out[a, 3, 3] = 0.0 + s33
        out[a, 3, 4] = 0.0 + s34
        out[a, 3, 5] = 0.0 + s35
        out[a, 4, 0] = 0.0 + s40
        out[a, 4, 1] = 0.0 + s41
        out[a, 4, 2] = 0.0 + s42
        out[a, 4, 3] = 0.0 + s43
        out[a, 4, 4] = 0.0 + s44
        out[a, 4, 5] = 0.0 + s45
        out[a, 5, 0] = 0.0 + s50
        out[a, 5, 1] = 0.0 + s51
        out[a, 5, 2] = 0.0 + s52
        out[a, 5, 3] = 0.0 + s53
        out[a, 5, 4] = 0.0 + s54
        out[a, 5, 5] = 0.0 + s55


@numba.njit(cache=True)
def fisher_axes(Ex, dEx, dSx, Ey, dEy, dSy, F, b, rn2, mask, use_mask, shot, nsig, out):
    """Fisher matrices ``out`` (k, P, P) of the separable model for
    :func:`spotcli.crlb.fisher`, θ = (F, x, y, [σ | σx, σy], b), ``nsig`` = 0,
    1 (round) or 2 free widths, from the 1-D profiles (k, w) / (k, h) of
    :func:`spotcli.model.axis_profile`.

    The numpy version's arithmetic, operation for operation (bit-identical):
    ``var = rn2 + max(mu, 0)`` (NaN kept), ``q = 1/var`` (0 where ``var <= 0``)
    times the mask, and the ``einsum("kn,kni,knj->kij", q, J, J)`` sums
    ``Σ (q J_i) J_j`` over the pixels in row-major order, every (i, j) on its own.
    """
    if nsig == 2:
        _fisher6(Ex, dEx, dSx, Ey, dEy, dSy, F, b, rn2, mask, use_mask, shot, out)
        return
    k, w = Ex.shape
    h = Ey.shape[1]
    P = 4 + nsig
    J = np.zeros(6)
    acc = np.zeros((6, 6))
    for a in range(k):
        for i in range(P):
            for j in range(P):
                acc[i, j] = 0.0
        Fa = F[a]
        ba = b[a]
        ra = rn2[a]
        for r in range(h):
            ey = Ey[a, r]
            fe = Fa * ey
            fd = Fa * dEy[a, r]
            fs = Fa * dSy[a, r]
            for c in range(w):
                ex = Ex[a, c]
                e = ey * ex
                mu = Fa * e + ba
                if shot:
                    var = ra + (0.0 if mu < 0.0 else mu)
                else:
                    var = ra + 0.0
                q = 1.0 / var if var > 0.0 else 0.0
                if use_mask:
                    q = q * (1.0 if mask[a, r, c] else 0.0)
                J[0] = e
                J[1] = fe * dEx[a, c]
                J[2] = fd * ex
                if nsig == 1:
                    J[3] = Fa * (ey * dSx[a, c] + dSy[a, r] * ex)
                elif nsig == 2:
                    J[3] = fe * dSx[a, c]
                    J[4] = fs * ex
                J[P - 1] = 1.0
                for i in range(P):
                    qi = q * J[i]
                    for j in range(P):
                        acc[i, j] += qi * J[j]
        for i in range(P):
            for j in range(P):
                out[a, i, j] = 0.0 + acc[i, j]
