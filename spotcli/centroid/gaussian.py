"""Gaussian fitting family: ``gf`` (least squares), ``mle`` (Poisson + read
noise likelihood) and ``ga`` (Gaussian analytic 3-point solution).

Model (paper 003 eq. 4, pixel-integrated by default)::

    mu[r, c] = A * Ex[c] * Ey[r] + b,   Ex[c] = ∫_{c-1/2}^{c+1/2} N(t; x0, sx) dt

``A`` is the integrated flux, ``amplitude = A / (2 pi sx sy)`` the peak height
of the Gaussian. Package pixel convention: 0-based, pixel centres on integers,
x = column, y = row; positions are returned in frame coordinates.

The fits are one numba kernel (:mod:`spotcli.centroid._lm_kernel`) that loops
over spots, each with its own Levenberg–Marquardt damping and convergence
test, analytic 6x6 normal equations and a Cholesky solve (no scipy, no Python
loop per spot). Saturated pixels (``>= batch.saturation``) are excluded from
every fit (paper 003 §2.4 (1)); the spot keeps its position and gets
``Flag.SATURATED``.

Failure rules (NaN + ``Flag.FAILED``): fewer than ``max(5, n_free)`` usable
pixels; no positive signal above the border-ring median (all-zero, negative,
NaN cutouts); the fitted centre outside the pixel-centre hull of the window
(``[0, w-1] x [0, h-1]``: a spot at or beyond the window edge); a width at
its upper bound ``sigma_max`` (default ``min(h, w)/4``: the window does not
cover ±2 sigma, i.e. it is smaller than the spot); a singular
normal matrix at the solution. Hitting ``max_iter`` keeps the position and
sets ``Flag.NOT_CONVERGED``.

Shapes (``-p shape``): ``axes`` (default, σx and σy along the pixel axes),
``round`` (one σ) and ``elliptical`` (a rotated Gaussian: the covariance
``(σx², σy², σxy)`` is fitted, so a round spot is no singular case; the pixel
integral is a ``quad`` x ``quad`` Gauss–Legendre rule inside each pixel; rows gain
``a``, ``b`` (σ along the major/minor axis), ``theta`` (deg from +x toward +y,
in (-90, 90]) and ``sigma_xy``; ``sigma_x``, ``sigma_y`` are the RMS widths along
x and y).

Joint fits of blends (issue 8): when ``batch.neighbors`` lists neighbour peaks
in the window (detection's cutouts fill it), the spot and up to
``max_group - 1`` neighbours (the nearest to the window centre; a peak within
1.5 px of the spot's own is ignored) are fitted as one model, k Gaussians with
one shared background and one shared shape, started at the neighbours' peaks
(the spot's own start is the moment start over its Voronoi cell). The row
reports the spot's parameters and ``ncomp``. Spots are grouped by k so each
kernel call has one parameter count; a joint fit that fails outright is
redone as a single fit. Interpretation: the shared PSF (one σ pair for the
group) is the model a blended pair of stars obeys and gives the neighbour's
pixels to the width estimate.

Sigma collapse (undersampled spots, paper 001 regime, sigma ≈ 0.3): a
free-width fit can drive a width to its lower bound ``sigma_min`` or make the
normal matrix singular (a spot inside one pixel carries no width or position
information once sigma → 0). Such spots
are re-fitted with both widths fixed to the batch median width of the spots
that did not collapse (at least 5 of them, else ``collapse_sigma``), and get
``Flag.SIGMA_COLLAPSE``. With ``sigma=`` given the widths are fixed for all
spots and no collapse can occur.
"""

from __future__ import annotations

import numpy as np

from spotcli.batch import Camera
from spotcli.centroid.registry import Param, register
from spotcli.errors import ParameterError
from spotcli.flags import Flag

_FIT_PARAMS = (
    Param("model", "integrated", "pixel model", str, ("integrated", "point")),
    Param(
        "sigma", None, "fix both widths to this value in px (default: free)", low=0, low_open=True
    ),
    Param("max_iter", 50, "LM iteration cap (Flag.NOT_CONVERGED when hit)", int, low=1),
    Param(
        "tol", 1e-6, "stop when centre and width steps are below this (px)", low=0, low_open=True
    ),
    Param(
        "sigma_min",
        0.15,
        "lower bound of the widths (px); collapse detection",
        low=0,
        low_open=True,
    ),
    Param(
        "sigma_max",
        None,
        "upper bound of the widths (px, default: min(h, w) / 4)",
        low=0,
        low_open=True,
    ),
    Param(
        "collapse_sigma",
        0.3,
        "refit width when a collapse happens and no batch median exists",
        low=0,
        low_open=True,
    ),
    Param(
        "shape",
        "axes",
        "'axes' = sigma_x, sigma_y along x/y; 'round' = one sigma; 'elliptical' = rotated"
        " (adds a, b, theta)",
        str,
        ("round", "axes", "elliptical"),
    ),
    Param("joint", True, "fit detected neighbours in the window jointly (shared background)", bool),
    Param(
        "max_group",
        4,
        "most spots in one joint fit (the spot plus max_group-1 neighbours)",
        int,
        low=1,
        high=4,
    ),
    Param(
        "quad",
        4,
        "Gauss-Legendre nodes per pixel axis of the rotated integrated model",
        int,
        low=1,
        high=16,
    ),
)


_KERNELS = None


def _kernel():
    """The kernel module, imported once (``jit.kernels`` checks the cache
    directory on the file system: ~0.3 ms, once per batch before)."""
    global _KERNELS
    if _KERNELS is None:
        from spotcli import jit

        _KERNELS = jit.kernels("spotcli.centroid._lm_kernel")
    return _KERNELS


def _kernel_outputs(m: int, width: int) -> tuple:
    """The output arrays of :func:`lm_batch` / :func:`lm_general` for ``m`` spots:
    parameters and variances (m, width), cost, iterations, status, fitted pixels."""
    i64 = np.int64
    return (
        np.empty((m, width)),
        np.empty((m, width)),
        np.empty(m),
        np.empty(m, i64),
        np.empty(m, i64),
        np.empty(m, i64),
    )


def fit_batch(
    batch,
    *,
    mode: str = "ls",
    model: str = "integrated",
    sigma=None,
    weights: str = "none",
    max_iter: int = 50,
    tol: float = 1e-6,
    sigma_min: float = 0.15,
    sigma_max=None,
    collapse_sigma: float = 0.3,
    start=None,
    err: str = "robust",
    shape: str = "axes",
    joint: bool = True,
    max_group: int = 4,
    quad: int = 4,
) -> dict[str, np.ndarray]:
    """Batched Gaussian fit shared by ``gf`` and ``mle``.

    ``mode="ls"``: least squares in ADU, unit weights (``weights="none"``) or
    ``1/var`` from the camera model evaluated on the data (``"camera"``,
    variance floored at one electron).
    ``mode="poisson"``: maximum likelihood in electrons under the shifted
    Poisson approximation of Poisson + Gaussian read noise (Huang et al.
    2013): ``z = (adu - offset)·gain + rn² ~ Poisson(mu_e + rn²)``, ``z``
    clipped at 0. Fisher scoring makes the LM normal matrix the Fisher
    information, so ``err_x`` is the CRLB-type covariance at the solution.
    ``start`` (n, 6) optional start (A, x0, y0, sx, sy, b) in local px / data units.

    ``err_x``/``err_y``: unweighted LS → robust HC2 sandwich covariance (valid
    for any per-pixel noise; plain ``s² (JᵀJ)⁻¹`` is ~20 % low for Poisson
    noise on 7x7); ``weights="camera"`` → ``(JᵀWJ)⁻¹``; Poisson → inverse
    Fisher information. ``chi2``: LS → ``Σ r² / noise²`` (``batch.noise``),
    weighted → ``Σ w r²``, Poisson → Pearson ``Σ (z-λ)²/λ``.
    """
    from spotcli import jit

    k = _kernel()
    method_name = "mle" if mode == "poisson" else "gf"
    if model not in ("integrated", "point"):
        raise ValueError(f"parameter 'model' must be 'integrated' or 'point', got '{model}'")
    if weights not in ("none", "camera"):
        raise ValueError(f"parameter 'weights' must be 'none' or 'camera', got '{weights}'")
    if sigma is not None and not (float(sigma) > 0):
        raise ValueError(f"parameter 'sigma' must be > 0, got {sigma}")
    if int(max_iter) < 1:
        raise ValueError(f"parameter 'max_iter' must be >= 1, got {max_iter}")
    if shape not in ("round", "axes", "elliptical"):
        raise ParameterError("shape", f"must be round, axes or elliptical, got '{shape}'")
    if sigma is not None and shape == "elliptical":
        raise ParameterError(
            "sigma", "fixes a round width; it cannot be combined with shape=elliptical"
        )
    if not 1 <= int(max_group) <= 4:
        raise ParameterError("max_group", f"must be 1-4, got {max_group}")
    if not 1 <= int(quad) <= 16:
        raise ParameterError("quad", f"must be 1-16, got {quad}")
    if start is not None and shape != "axes":
        raise ParameterError("start", "is only supported for axis-aligned fits")
    n = batch.n
    h, w = batch.shape
    cam = batch.camera
    sat = batch.saturated()
    any_sat = sat.reshape(n, -1).any(axis=1)
    valid = np.ascontiguousarray(batch.mask)
    fitmask = np.ascontiguousarray(valid & ~sat)
    sat_peak = np.where(any_sat, float(min(batch.saturation, 1e300)), -np.inf)
    s_hi = float(sigma_max) if sigma_max is not None else 0.25 * min(h, w)
    s_lo = float(sigma_min)
    if not 0 < s_lo < s_hi:
        raise ValueError(f"need 0 < sigma_min < sigma_max, got {s_lo}, {s_hi}")

    if mode == "ls":
        data = batch.data
        kmode = k.WLS if weights == "camera" else k.LS
        if weights == "camera":
            var = np.maximum(cam.variance_adu(data), 1.0 / cam.gain**2)
            wts = np.ascontiguousarray(1.0 / var)
        else:
            wts = np.ones((1, h, w))
        b_lo = -np.inf
        to_e = 1.0
    elif mode == "poisson":
        rn2 = cam.read_noise**2
        data = np.maximum((batch.data - cam.offset) * cam.gain + rn2, 0.0)
        sat_peak = np.where(any_sat, (sat_peak - cam.offset) * cam.gain + rn2, -np.inf)
        kmode = k.POISSON
        wts = np.ones((1, h, w))
        # λ = model + rn² >= b_lo: 0.01 e⁻ keeps the 1/λ Fisher weights of
        # empty pixels finite when there is neither sky nor read noise
        b_lo = 0.01
        to_e = cam.gain
    else:
        raise ValueError(f"mode must be 'ls' or 'poisson', got '{mode}'")
    data = np.ascontiguousarray(data, dtype=np.float64)
    integ = model == "integrated"
    # err of unweighted LS: camera-model sandwich, or robust HC2 (see _sandwich)
    if err not in ("auto", "model", "robust"):
        raise ValueError(f"parameter 'err' must be auto, model or robust, got '{err}'")
    use_model = err == "model" or (err == "auto" and cam != Camera())
    nm = np.empty((n, 2))
    nm[:, 0] = batch.noise**2
    nm[:, 1] = 1.0 / cam.gain if use_model else -1.0

    fsx = np.full(n, float(sigma) if sigma is not None else -1.0)
    use_start = start is not None
    st = np.ascontiguousarray(start, dtype=np.float64) if use_start else np.zeros((1, 6))

    loop = (kmode, int(max_iter), float(tol), s_lo, s_hi, b_lo)  # both kernels' LM settings

    def run(sel, fsx_sel):
        def pick(a):
            return a if sel is None else a[sel]

        out = _kernel_outputs(n if sel is None else len(sel), 6)
        jit.announce(method_name, k.lm_batch)
        k.lm_batch(
            pick(data),
            pick(fitmask),
            pick(valid),
            pick(wts) if kmode == k.WLS else wts,
            pick(sat_peak),
            pick(st) if use_start else st,
            use_start,
            fsx_sel,
            fsx_sel,
            integ,
            *loop,
            pick(nm),
            *out,
        )
        return out

    kshape = {"round": k.ROUND, "axes": k.AXES, "elliptical": k.ELLIPTICAL}[shape]
    nbr, ncomp = _groups(batch, joint, max_group, k.KMAX)
    if integ and kshape == k.ELLIPTICAL:
        u, wq = np.polynomial.legendre.leggauss(int(quad))
        gu, gw = 0.5 * u, 0.5 * wq
    else:
        gu, gw = np.zeros(1), np.ones(1)

    def run_general(sel, fs_sel, nc_sel, shp):
        m = len(sel)
        out = _kernel_outputs(m, k.PMAX)
        PP, VV, C, it, stt, npx = out
        jit.announce(method_name, k.lm_general)
        k.lm_general(
            data[sel],
            fitmask[sel],
            valid[sel],
            wts[sel] if kmode == k.WLS else wts,
            sat_peak[sel],
            nbr[sel],
            nc_sel,
            shp,
            fs_sel,
            integ,
            gu,
            gw,
            *loop,
            nm[sel],
            *out,
        )
        ns = 0 if (m and fs_sel[0] > 0) else {k.ROUND: 1, k.AXES: 2, k.ELLIPTICAL: 3}[shp]
        b0 = 1 + ns
        P = np.stack([PP[:, b0], PP[:, b0 + 1], PP[:, b0 + 2], PP[:, 1], PP[:, 1], PP[:, 0]], 1)
        V = np.stack([VV[:, b0], VV[:, b0 + 1], VV[:, b0 + 2], VV[:, 1], VV[:, 1], VV[:, 0]], 1)
        if ns == 0:
            P[:, 3] = P[:, 4] = fs_sel
        elif ns >= 2:
            P[:, 4], V[:, 4] = PP[:, 2], VV[:, 2]
        cov = np.stack([P[:, 3] ** 2, P[:, 4] ** 2, np.zeros(m)], 1)
        if ns == 3:
            cov = PP[:, 1:4].copy()
            P[:, 3], P[:, 4] = (
                np.sqrt(np.clip(cov[:, 0], 0, None)),
                np.sqrt(np.clip(cov[:, 1], 0, None)),
            )
        return P, V, C, it, stt, npx, cov

    def fit(sel, fs_sel, nc_sel, shp):
        """Route each spot: the 6-parameter kernel for single axis-aligned fits
        (the fast path), the general kernel for groups and other shapes."""
        m = len(sel)
        fast = (nc_sel == 1) & ((shp == k.AXES) | (fs_sel > 0))
        if m == n and fast.all() and (sel is allidx or np.array_equal(sel, allidx)):
            # every spot on the fast kernel: its outputs are the result (no copies)
            P, V, C, it, stt, npx = run(None, fs_sel)
            return P, V, C, it, stt, npx, _axes_cov(P)
        P, V = np.empty((m, 6)), np.empty((m, 6))
        C, cov = np.empty(m), np.empty((m, 3))
        it, stt, npx = (np.empty(m, dtype=np.int64) for _ in range(3))
        if fast.any():
            f = np.flatnonzero(fast)
            everyone = len(f) == n and np.array_equal(sel, np.arange(n))
            r = run(None if everyone else sel[f], fs_sel[f])  # no copies on the common path
            P[f], V[f], C[f], it[f], stt[f], npx[f] = r
            cov[f] = _axes_cov(r[0])
        for nc_v in np.unique(nc_sel[~fast]):  # one kernel call per group size keeps P fixed
            f = np.flatnonzero(~fast & (nc_sel == nc_v))
            r = run_general(sel[f], fs_sel[f], nc_sel[f], shp)
            P[f], V[f], C[f], it[f], stt[f], npx[f], cov[f] = r
        return P, V, C, it, stt, npx, cov

    allidx = np.arange(n)
    P, V, C, it, stt, npx, cov = fit(allidx, fsx, ncomp, kshape)
    flag = np.zeros(n, dtype=np.int64)
    # a joint fit that failed outright falls back to the single-spot fit
    redo = np.flatnonzero((ncomp > 1) & (stt == k.FAILED))
    if redo.size:
        r = fit(redo, fsx[redo], np.ones(len(redo), dtype=np.int64), kshape)
        P[redo], V[redo], C[redo], stt[redo], npx[redo], cov[redo] = (
            r[0],
            r[1],
            r[2],
            r[4],
            r[5],
            r[6],
        )
        it[redo] += r[3]
        ncomp = ncomp.copy()
        ncomp[redo] = 1
    coll = (stt == k.COLLAPSE) | ((stt == k.FAILED) & (fsx <= 0))
    if coll.any():
        healthy = (stt == k.OK) | (stt == k.MAXITER)
        sg = np.sqrt(P[healthy, 3] * P[healthy, 4])
        s_fix = float(np.median(sg)) if sg.size >= 5 else float(collapse_sigma)
        s_fix = max(s_fix, 1.5 * s_lo)
        sel = np.flatnonzero(coll)
        shp2 = k.AXES if kshape == k.ELLIPTICAL else kshape
        r = fit(sel, np.full(len(sel), s_fix), ncomp[sel], shp2)
        P2, V2, C2, it2, stt2, npx2, cov2 = r
        P[sel], V[sel], C[sel], stt[sel], npx[sel], cov[sel] = P2, V2, C2, stt2, npx2, cov2
        it[sel] += it2
        flag[sel] |= np.where(stt2 == k.FAILED, 0, int(Flag.SIGMA_COLLAPSE))
    failed = (stt == k.FAILED) | (stt == k.EDGE) | (stt == k.WIDE)
    flag |= np.where(failed, int(Flag.FAILED), 0)
    flag |= np.where(stt == k.MAXITER, int(Flag.NOT_CONVERGED), 0)
    flag |= np.where(any_sat, int(Flag.SATURATED), 0)

    if kmode == k.LS:
        noise2 = batch.noise**2
        chi2 = np.where(noise2 > 0, C / np.where(noise2 > 0, noise2, 1.0), np.nan)
    else:
        chi2 = C
    if mode == "poisson":
        flux = P[:, 0] / to_e
        bg = (P[:, 5] - cam.read_noise**2) / cam.gain + cam.offset
    else:
        flux = P[:, 0]
        bg = P[:, 5]
    sx, sy = P[:, 3], P[:, 4]
    nan = np.where(failed, np.nan, 1.0)
    out = {
        "x": (P[:, 1] + batch.x0) * nan,
        "y": (P[:, 2] + batch.y0) * nan,
        "flag": flag,
        "sigma_x": sx * nan,
        "sigma_y": sy * nan,
        "amplitude": flux / (2 * np.pi * sx * sy) * nan,
        "flux": flux * nan,
        "background": bg * nan,
        "chi2": chi2 * nan,
        "iterations": it,
        "err_x": np.sqrt(V[:, 1]) * nan,
        "err_y": np.sqrt(V[:, 2]) * nan,
        "ncomp": ncomp,
    }
    if kshape == k.ELLIPTICAL:
        from spotcli.model import axes

        a, b, th = axes(cov[:, 0], cov[:, 1], cov[:, 2])
        out["a"], out["b"], out["theta"] = a * nan, b * nan, th * nan
        out["sigma_xy"] = cov[:, 2] * nan
        out["amplitude"] = flux / (2 * np.pi * a * b) * nan
    return out


def _axes_cov(P):
    """(m, 3) covariance (σx², σy², 0) of axis-aligned parameters ``P`` (m, 6)."""
    cov = np.zeros((len(P), 3))
    cov[:, 0] = P[:, 3] ** 2
    cov[:, 1] = P[:, 4] ** 2
    return cov


def _groups(batch, joint: bool, max_group: int, kmax: int):
    """Neighbours to fit jointly: ``(nbr (n, kmax-1, 2), ncomp (n,))``.

    The ``max_group - 1`` neighbours of ``batch.neighbors`` nearest the window
    centre (the spot's peak pixel: detection centres the cutout on it), finite
    ones only. A neighbour peak within 1.5 px of it is ignored: two components
    on one peak are degenerate (they split one spot into two offset halves),
    and no deblender separates peaks that close.
    """
    n = batch.n
    h, w = batch.shape
    nbr = np.full((n, kmax - 1, 2), np.nan)
    ncomp = np.ones(n, dtype=np.int64)
    nb = batch.neighbors
    if not joint or nb is None or nb.shape[1] == 0 or max_group < 2:
        return nbr, ncomp
    ok = np.all(np.isfinite(nb), axis=2)
    if not ok.any():  # no neighbour in any window (the common case)
        return nbr, ncomp
    with np.errstate(invalid="ignore"):
        d2 = (nb[..., 0] - 0.5 * (w - 1)) ** 2 + (nb[..., 1] - 0.5 * (h - 1)) ** 2
    ok &= d2 >= 1.5**2
    d2 = np.where(ok, d2, np.inf)
    order = np.argsort(d2, axis=1, kind="stable")[:, : min(max_group, kmax) - 1]
    take = np.take_along_axis(nb, order[:, :, None], axis=1)
    good = np.take_along_axis(ok, order, axis=1)
    nbr[:, : take.shape[1]] = np.where(good[:, :, None], take, np.nan)
    # the kernel reads neighbours 0..ncomp-2: sorting put the finite ones first
    ncomp += good.sum(axis=1)
    return nbr, ncomp


@register(
    "gf",
    summary="2-D Gaussian least-squares fit (batched Levenberg–Marquardt)",
    paper="paper 003 eq. 4-5 (GF); Cpufit-style batched LM",
    equation="min Σ w·(I - A·Ex·Ey - b)²",
    params=(
        *_FIT_PARAMS,
        Param(
            "weights",
            "none",
            "'none' = unweighted, 'camera' = 1/variance from the camera model",
            str,
            ("none", "camera"),
        ),
        Param(
            "err",
            "auto",
            "err_x/y of the unweighted fit: 'model' (camera model: --gain, --read-noise), "
            "'robust' (HC2 residuals; up to 2x low for sigma < 0.7), 'auto' = model when a camera is given",
            str,
            ("auto", "model", "robust"),
        ),
    ),
)
def gf(
    batch,
    model="integrated",
    sigma=None,
    max_iter=50,
    tol=1e-6,
    sigma_min=0.15,
    sigma_max=None,
    collapse_sigma=0.3,
    shape="axes",
    joint=True,
    max_group=4,
    quad=4,
    weights="none",
    err="auto",
):
    """Least-squares Gaussian fit, paper 003 eq. 5 with the eq. 4 model plus a
    background term; pixel-integrated unless ``model=point`` (paper 003 uses
    point sampling, eq. 22). ML when the noise is Gaussian and uniform."""
    return fit_batch(
        batch,
        mode="ls",
        model=model,
        sigma=sigma,
        weights=weights,
        max_iter=max_iter,
        tol=tol,
        sigma_min=sigma_min,
        sigma_max=sigma_max,
        collapse_sigma=collapse_sigma,
        err=err,
        shape=shape,
        joint=joint,
        max_group=max_group,
        quad=quad,
    )


@register(
    "mle",
    summary="Maximum-likelihood Gaussian fit, Poisson + read noise (camera model)",
    paper="Smith et al. 2010 / Mortensen et al. 2010; Huang et al. 2013 (shifted Poisson)",
    equation="min Σ λ - z ln λ, z = (I-offset)·g + rn², λ = A·Ex·Ey + b + rn²",
    params=_FIT_PARAMS,
)
def mle(
    batch,
    model="integrated",
    sigma=None,
    max_iter=50,
    tol=1e-6,
    sigma_min=0.15,
    sigma_max=None,
    collapse_sigma=0.3,
    shape="axes",
    joint=True,
    max_group=4,
    quad=4,
):
    """Poisson + Gaussian read-noise MLE using the camera model
    (``batch.camera``: gain e⁻/ADU, read noise e⁻, offset ADU).

    Interpretation: the exact Poisson ⊗ Gaussian likelihood is replaced by the
    standard shifted-Poisson approximation ``z = e + rn² ~ Poisson(λ + rn²)``
    (exact mean and variance), solved by Fisher scoring inside LM.
    """
    return fit_batch(
        batch,
        mode="poisson",
        model=model,
        sigma=sigma,
        max_iter=max_iter,
        tol=tol,
        sigma_min=sigma_min,
        sigma_max=sigma_max,
        collapse_sigma=collapse_sigma,
        shape=shape,
        joint=joint,
        max_group=max_group,
        quad=quad,
    )


@register(
    "ga",
    summary="Gaussian analytic 3-point log-intensity solution per axis",
    paper="paper 003 ref. [14] (Wang et al. 2015, GA)",
    equation="x = xp + (ln I₋ - ln I₊) / (2 (ln I₋ - 2 ln I₀ + ln I₊))",
)
def ga(batch):
    """Closed-form Gaussian centre from the peak pixel and its two neighbours
    on each axis (background-subtracted with ``batch.background``).

    Interpretation: paper 003 only cites GA; we use the classic 3-point
    log-parabola (exact for a noise-free point-sampled Gaussian). Fails (NaN)
    when the peak is on the window border, any of the 5 stencil pixels is
    invalid or not positive, or the curvature width exceeds ``min(h, w)/4``
    (window smaller than the spot). Saturated stencil pixels are *used* (as in paper
    003 Fig. 7, where GA degrades under saturation) and flagged ``SATURATED``.
    ``sigma_x``/``sigma_y`` come from the log curvature. ``err_x``/``err_y``: delta
    method on the 3-point formula with ``var(ln I_k) = var_k / I_k²`` (``pixel_variance``);
    first order in ``1/SNR``: err/scatter 0.95 at 1e4 e⁻, 0.89 at 3e3, 0.78 at 1e3 (σ 1.2).
    """
    from spotcli.model import pixel_variance

    n = batch.n
    h, w = batch.shape
    s = batch.subtracted()
    m = batch.mask
    flat = np.where(m, s, -np.inf).reshape(n, -1)
    q = np.argmax(flat, axis=1)
    pr, pc = np.divmod(q, w)
    inner = (pr > 0) & (pr < h - 1) & (pc > 0) & (pc < w - 1)
    r0 = np.clip(pr, 1, h - 2)
    c0 = np.clip(pc, 1, w - 2)
    i = np.arange(n)

    var = pixel_variance(batch)

    def px(dr, dc):
        return s[i, r0 + dr, c0 + dc], m[i, r0 + dr, c0 + dc]

    def lvar(dr, dc, v):  # var(ln I) at a stencil pixel
        return var[i, r0 + dr, c0 + dc] / np.where(ok, v, 1.0) ** 2

    (v0, m0), (vl, ml), (vr, mr), (vu, mu_), (vd, md) = (
        px(0, 0),
        px(0, -1),
        px(0, 1),
        px(-1, 0),
        px(1, 0),
    )
    ok = inner & m0 & ml & mr & mu_ & md & (v0 > 0) & (vl > 0) & (vr > 0) & (vu > 0) & (vd > 0)
    with np.errstate(all="ignore"):
        l0, ll, lr, lu, ld = (np.log(np.where(ok, v, 1.0)) for v in (v0, vl, vr, vu, vd))
        cx = ll - 2 * l0 + lr
        cy = lu - 2 * l0 + ld
        ok &= (cx < 0) & (cy < 0)
        # window smaller than the spot (same rule as gf: sigma > min(h, w)/4)
        ok &= (cx < -16.0 / min(h, w) ** 2) & (cy < -16.0 / min(h, w) ** 2)
        dx = np.where(ok, (ll - lr) / (2 * np.where(ok, cx, -1.0)), np.nan)
        dy = np.where(ok, (lu - ld) / (2 * np.where(ok, cy, -1.0)), np.nan)
        sx = np.sqrt(-1.0 / np.where(ok, cx, -1.0))
        sy = np.sqrt(-1.0 / np.where(ok, cy, -1.0))
        q0 = lvar(0, 0, v0)
        ex = _ga_err(ll - lr, cx, lvar(0, -1, vl), q0, lvar(0, 1, vr))
        ey = _ga_err(lu - ld, cy, lvar(-1, 0, vu), q0, lvar(1, 0, vd))
    sat = batch.saturated().reshape(n, -1).any(axis=1)
    flag = np.where(ok, 0, int(Flag.FAILED)) | np.where(sat, int(Flag.SATURATED), 0)
    nan = np.where(ok, 1.0, np.nan)
    return {
        "x": c0 + dx + batch.x0,
        "y": r0 + dy + batch.y0,
        "flag": flag,
        "sigma_x": sx * nan,
        "sigma_y": sy * nan,
        "err_x": ex * nan,
        "err_y": ey * nan,
    }


def _ga_err(dl, c, ql, q0, qr):
    """1-sigma error of ``D / (2C)``, ``D = l₋ - l₊``, ``C = l₋ - 2l₀ + l₊``, by the delta method."""
    c2 = 2.0 * c * c
    return np.sqrt(((c - dl) / c2) ** 2 * ql + ((c + dl) / c2) ** 2 * qr + (dl / (c * c)) ** 2 * q0)
