"""Moment family: centre-of-gravity estimators, vectorised over the batch.

These are the classic baselines the four seed papers compare against
(paper 000 §III, paper 001 eq. 1-2 and §II, paper 002 eq. 1, paper 003 §1).
All return frame coordinates in the package convention (0-based, pixel centres
on integers, x = column, y = row). Every method masks the pixels of other
detected spots in its cutout (``batch.others``, :func:`isolated`); the
NEIGHBOR flag stays.
"""

from __future__ import annotations

import copy
import functools

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag
from spotcli.model import pixel_variance


def isolated(batch):
    """``batch`` as the moment family sees it (issue 8 items 4-5):

    * pixels of other detected spots (``batch.others``: neighbours, deblended
      siblings) are masked, so a moment sees only its own spot (NEIGHBOR stays);
    * a masked pixel (hot/dead pixel, NaN, ``--mask``) with at least 3 valid
      edge neighbours takes their mean and counts as valid: a bad pixel in a spot
      core would otherwise pull the centroid away from it (3 % bad pixels: cg
      1.34× its clean RMS without this, within 1.2× with it). Window pixels
      outside the frame have at most one valid edge neighbour and stay masked.
    """
    others = getattr(batch, "others", None)
    has_others = others is not None and others.any()
    if not has_others and batch.mask.all():
        return batch
    b = copy.copy(batch)
    mask = batch.mask & ~others if has_others else batch.mask
    m = np.pad(mask, ((0, 0), (1, 1), (1, 1)))
    d = np.pad(np.where(mask, batch.data, 0.0), ((0, 0), (1, 1), (1, 1)))
    cnt = m[:, :-2, 1:-1].astype(np.int8) + m[:, 2:, 1:-1] + m[:, 1:-1, :-2] + m[:, 1:-1, 2:]
    tot = d[:, :-2, 1:-1] + d[:, 2:, 1:-1] + d[:, 1:-1, :-2] + d[:, 1:-1, 2:]
    fill = ~mask & (cnt >= 3)
    if has_others:
        fill &= ~others
    b.mask = mask | fill
    b.data = np.where(mask, batch.data, np.where(fill, tot / np.maximum(cnt, 1), 0.0))
    return b


def weighted_centroid(weights: np.ndarray, batch) -> dict[str, np.ndarray]:
    """First moments of ``weights`` (n, h, w) in frame coordinates.

    ``x = x0 + Σ w·c / Σ w`` (paper 001 eq. 1). A spot whose weight sum is not
    positive gets NaN and ``Flag.FAILED``.
    """
    w = np.where(batch.mask, weights, 0.0)
    s = w.sum(axis=(1, 2))
    h, wd = batch.shape
    sx = w.sum(axis=1) @ np.arange(wd, dtype=np.float64)
    sy = w.sum(axis=2) @ np.arange(h, dtype=np.float64)
    ok = s > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.where(ok, sx / s, np.nan) + batch.x0
        y = np.where(ok, sy / s, np.nan) + batch.y0
    flag = np.where(ok, 0, int(Flag.FAILED))
    return {"x": x, "y": y, "flag": flag, "flux": s}


def add_moment_errors(out: dict, dw: np.ndarray, weights: np.ndarray, batch) -> dict:
    """Add ``err_x``, ``err_y``: first-order error propagation of a weighted centroid.

    ``∂x/∂I_i = (dw_i/dI_i)·(c_i - x_c) / Σ w`` with ``dw`` = dw/dI per pixel,
    and per-pixel variance ``noise² + max(I - b, 0) / gain`` (ADU²: the
    background + read noise of detection plus the spot's own shot noise under
    ``batch.camera``). The threshold / weights are treated as fixed.
    """
    m = batch.mask
    w = np.where(m, weights, 0.0)
    s = w.sum(axis=(1, 2))
    xx, yy = batch.grid()
    with np.errstate(invalid="ignore", divide="ignore"):
        xc = (out["x"] - batch.x0)[:, None, None]
        yc = (out["y"] - batch.y0)[:, None, None]
        g = np.where(m, dw, 0.0) ** 2 * pixel_variance(batch) / (s**2)[:, None, None]
        out["err_x"] = np.sqrt((g * (xx - xc) ** 2).sum(axis=(1, 2)))
        out["err_y"] = np.sqrt((g * (yy - yc) ** 2).sum(axis=(1, 2)))
    return out


def threshold_level(batch, threshold: float | None, k: float) -> np.ndarray:
    """Per-spot threshold in ADU: ``threshold`` if given, else background + k·noise."""
    if threshold is not None:
        return np.full(batch.n, float(threshold))
    return batch.background + k * batch.noise


@register(
    "cg",
    summary="Centre of gravity of background-subtracted pixels",
    paper="baseline; paper 001 eq. 1, paper 003 eq. 1",
    equation="x = Σ I·x / Σ I",
)
def cg(batch):
    """Plain centre of gravity on background-subtracted pixels (paper 001 eq. 1).

    Negative pixels are kept, as in ``photutils.centroids.centroid_com``.
    """
    if not fast_batch(batch):
        return _cg_numpy(batch)
    from spotcli.detect.cutouts import kernels

    n, h, wd = batch.data.shape
    sums = _cg_empty(n, h, wd)
    oth = batch.others if batch.others is not None else batch.mask
    args = (batch.data, batch.mask, oth, batch.others is not None, batch.background)
    kernels().cg_sums(*args, *sums)
    return _cg_finish(batch, sums)


def _cg_empty(n: int, h: int, wd: int) -> tuple:
    """The outputs of ``_cut_kernels.cg_sums``: s, m, full, tot, colp, rowp."""
    s, m = np.empty((n, h, wd)), np.empty((n, h, wd), np.bool_)
    return s, m, np.empty(n, np.bool_), np.empty(n), np.empty((n, wd)), np.empty((n, h))


def _cg_finish(batch, sums: tuple, contract: bool = False) -> dict:
    """:func:`cg` from the sums of ``_cut_kernels.cg_sums`` (``_cg_empty``); ``contract``:
    with ``registry.contract`` applied (the kernel does it)."""
    from spotcli.detect.cutouts import kernels

    s, m, full, tot, colp, rowp = sums
    n, h, wd = s.shape
    qx = colp @ np.arange(wd, dtype=np.float64)  # numpy's BLAS order, as _cg_numpy
    qy = rowp @ np.arange(h, dtype=np.float64)
    x, y, err_x, err_y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    flag = np.empty(n, np.int64)
    args = (tot, qx, qy, batch.x0, batch.y0, batch.data, batch.background, full, s, m)
    gain = float(batch.camera.gain)
    args += (batch.noise, gain, batch.flag if contract else flag, contract)
    kernels().cg_finish(*args, x, y, err_x, err_y, flag, False, *_NO_SHAPE)
    return {"x": x, "y": y, "flag": flag, "flux": tot, "err_x": err_x, "err_y": err_y}


def _no_shape() -> tuple:
    """``cg_finish``'s shape arguments when it does not read them: arrays of the fused
    call's types (writeable, or numba would compile another variant)."""
    f1, f2, f3 = np.zeros(1), np.zeros((1, 1)), np.zeros((1, 1, 1))
    return (f1, f2, f2, f1, f1, f3, f1, 0.0, f1, f1, f1, f1, np.zeros(1, np.bool_), f1, f1, f1, f1)


_NO_SHAPE = _no_shape()


def cg_columns(batch):
    """``registry.run("cg", batch)`` and ``columns.spot_columns(batch, <that>)`` as
    ``(out, columns)``, the same arrays from two numba calls (``_cut_kernels.cg_shape_sums``,
    one pass over the pixels, and ``cg_finish`` with ``shape_finish`` in it) around numpy's
    dot products and ``arctan2`` as ``_cg_finish`` and ``columns._finish`` have them; None
    for a batch the kernels do not take (then run + spot_columns give the same)."""
    from spotcli.centroid.registry import CHUNK

    if not fast_batch(batch) or batch.n > CHUNK:  # run() cuts larger batches in chunks
        return None
    n, h, wd = batch.data.shape
    bf = batch.flag
    if not (isinstance(bf, np.ndarray) and bf.dtype == np.int64 and bf.shape == (n,)):
        return None  # the contract's own flag handling (not detection's batches)
    from spotcli import columns
    from spotcli.detect.cutouts import kernels

    k = kernels()
    cgs = s, m, full, tot, colp, rowp = _cg_empty(n, h, wd)
    e = np.empty
    stot, wx, wy, flux, var, wts = e(n), e((n, wd)), e((n, h)), e(n), e(n), e((n, h, wd))
    data, mask, bg, noise, gain, sel, has_sel, oth, has_o, kn = columns._pixels(batch)
    args = (data, mask, oth, has_o, bg, *cgs, noise, gain, sel, has_sel, kn)
    k.cg_shape_sums(*args, stot, wx, wy, flux, var, wts)
    c, r = np.arange(wd, dtype=np.float64), np.arange(h, dtype=np.float64)
    qx, qy = colp @ c, rowp @ r  # numpy's BLAS order, as _cg_finish and columns._finish
    sqx, sqy = wx @ c, wy @ r
    x, y, err_x, err_y, flag = e(n), e(n), e(n), e(n), e(n, np.int64)
    a, b, p, q, err, fwhm, ell, snr, nok = (
        e(n),
        e(n),
        e(n),
        e(n),
        e(n),
        e(n),
        e(n),
        e(n),
        e(n, bool),
    )
    k.cg_finish(
        tot, qx, qy, batch.x0, batch.y0, data, bg, full, s, m, noise, gain, bf, True,
        x, y, err_x, err_y, flag, True, stot, wx, wy, sqx, sqy, wts, var,
        columns.FWHM_PER_SIGMA, a, b, p, q, nok, err, fwhm, ell, snr,
    )  # fmt: skip
    out = {"x": x, "y": y, "flag": flag, "flux": tot, "err_x": err_x, "err_y": err_y}
    theta = np.arctan2(p, q)  # as columns._finish
    np.multiply(theta, 0.5, out=theta)
    np.degrees(theta, out=theta)
    np.add(theta, 180.0, out=theta, where=theta <= -90.0)
    np.copyto(theta, np.nan, where=nok)
    cols = {"a": a, "b": b, "theta": theta, "fwhm": fwhm, "ellipticity": ell}
    cols.update(flux_err=err, snr=snr)
    return out, {c: cols[c] for c in columns._ORDER if c in columns.COLUMNS}


def fast_batch(batch) -> bool:
    """Whether the numba moment sums (``spotcli.detect._cut_kernels``) take ``batch``:
    C-contiguous float64 / bool (n, h, w) arrays with h, w >= 3 (there they add in
    numpy's order; other layouts keep the numpy expressions)."""
    d = batch.data
    if not (
        isinstance(d, np.ndarray)
        and d.dtype == np.float64
        and d.ndim == 3
        and d.shape[0] > 0
        and d.shape[1] >= 3
        and d.shape[2] >= 3
        and d.shape[1] * d.shape[2] <= 122888  # _cut_kernels.PAIRWISE_MAX
        and d.flags.c_contiguous
    ):
        return False
    for a in (batch.mask, batch.others, batch.footprint):
        if a is None and a is not batch.mask:
            continue  # others / footprint absent
        if not (
            isinstance(a, np.ndarray)
            and a.dtype == np.bool_
            and a.shape == d.shape
            and a.flags.c_contiguous
        ):
            return False
    for a in (batch.background, batch.noise):
        if not (isinstance(a, np.ndarray) and a.shape == d.shape[:1] and a.dtype == np.float64):
            return False
    return isinstance(batch.camera.gain, (int, float, np.floating, np.integer))


def _cg_numpy(batch):
    """:func:`cg` in numpy (any batch layout; the reference of the numba path)."""
    batch = isolated(batch)
    s = batch.subtracted()  # already 0 off the mask: the weights as they are
    tot = s.sum(axis=(1, 2))
    h, wd = batch.shape
    c, r = np.arange(wd, dtype=np.float64), np.arange(h, dtype=np.float64)
    ok = tot > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        x = np.where(ok, s.sum(axis=1) @ c / tot, np.nan) + batch.x0
        y = np.where(ok, s.sum(axis=2) @ r / tot, np.nan) + batch.y0
        # add_moment_errors with dw = 1 on the mask (same arithmetic, fewer temporaries)
        g = batch.mask * pixel_variance(batch, np.clip(s, 0.0, None))
        g /= (tot**2)[:, None, None]
        dx = c - (x - batch.x0)[:, None]
        dy = r - (y - batch.y0)[:, None]
        err_x = np.sqrt((g * (dx * dx)[:, None, :]).sum(axis=(1, 2)))
        err_y = np.sqrt((g * (dy * dy)[:, :, None]).sum(axis=(1, 2)))
    flag = np.where(ok, 0, int(Flag.FAILED))
    return {"x": x, "y": y, "flag": flag, "flux": tot, "err_x": err_x, "err_y": err_y}


@register(
    "cgt",
    summary="Thresholded centre of gravity, threshold subtracted",
    paper="baseline; paper 000 eq. 2, paper 001 eq. 2",
    equation="x = Σ (I-T)·x / Σ (I-T) over I > T",
    params=(
        Param("threshold", None, "absolute threshold T in ADU (default: background + k·noise)"),
        Param("k", 3.0, "threshold in units of the background noise when T is not given", low=0),
    ),
)
def cgt(batch, threshold=None, k=3.0):
    """CG of ``I - T`` over pixels with ``I > T``; T is subtracted (paper 001 eq. 2)."""
    batch = isolated(batch)
    t = threshold_level(batch, threshold, k)[:, None, None]
    w = np.clip(batch.data - t, 0.0, None)
    return add_moment_errors(weighted_centroid(w, batch), (w > 0).astype(float), w, batch)


@register(
    "wcg",
    summary="Squared-gray weighted centre of gravity",
    paper="baseline; paper 003 §1 (SWCG)",
    equation="x = Σ I²·x / Σ I²",
)
def wcg(batch):
    """Square-weighted CG: weights are the squared background-subtracted values,
    negatives clipped to 0 first (paper 003 §1)."""
    batch = isolated(batch)
    s = np.clip(batch.subtracted(), 0.0, None)
    out = weighted_centroid(s * s, batch)
    out["flux"] = s.sum(axis=(1, 2))
    return add_moment_errors(out, 2.0 * s, s * s, batch)


@register(
    "fcg",
    summary="Median-filtered (3x3) centre of gravity above a threshold",
    paper="baseline; paper 000 §III (filtered CG)",
    equation="x = CG(median3x3(I) - T)",
    params=(
        Param("size", 3, "median filter size (odd)", int, low=1, high=31, odd=True),
        Param("k", 3.0, "threshold in units of the background noise", low=0),
        Param("threshold", None, "absolute threshold T in ADU (default: background + k·noise)"),
    ),
)
def fcg(batch, size=3, k=3.0, threshold=None):
    """Median-filter each cutout, then thresholded CG (paper 000 §III's filtered CG).

    The median filter is applied per cutout (no mixing across spots); masked
    pixels are filled with the background before filtering. ``err_x``/``err_y``:
    linear propagation through the median's local derivative (each output pixel
    is one input pixel, :func:`_fcg_errors`); valid at high S/N, it overstates
    the error ~25 % at 1e3 e⁻ (σ 1.2 px), where the median's pixel order is noise.
    """
    batch = isolated(batch)
    from scipy.ndimage import median_filter

    if size < 1 or size % 2 == 0:
        raise ValueError(f"parameter 'size' must be a positive odd integer, got {size}")
    filled = np.where(batch.mask, batch.data, batch.background[:, None, None])
    filt = median_filter(filled, size=(1, size, size), mode="nearest")
    t = threshold_level(batch, threshold, k)[:, None, None]
    w = np.clip(filt - t, 0.0, None)
    out = weighted_centroid(w, batch)
    return _fcg_errors(out, batch, filled, filt, w, size)


def _fcg_errors(out, batch, filled, filt, w, size):
    """``err_x``/``err_y`` of fcg by the exact local derivative of the median.

    The median filter is piecewise linear: output pixel ``i`` *is* one input
    pixel ``k(i)`` (the window's median), so ``∂x/∂I_k = Σ_{i: k(i)=k, w_i>0}
    (c_i - x_c) / Σ w`` and ``var x = Σ_k var_k (Σ_{i→k} (c_i - x_c))² / (Σ w)²``.
    The threshold set and the median's choice of ``k(i)`` are held fixed;
    ``var_k`` from :func:`pixel_variance`, 0 on masked pixels.
    """
    with np.errstate(invalid="ignore"):
        xc = np.nan_to_num(out["x"] - batch.x0)
        yc = np.nan_to_num(out["y"] - batch.y0)
    from spotcli import jit

    jit.announce("fcg", _fcg_kernel())
    vx, vy = _fcg_kernel()(
        np.ascontiguousarray(filled, dtype=np.float64),
        np.ascontiguousarray(filt, dtype=np.float64),
        np.ascontiguousarray(w, dtype=np.float64),
        np.ascontiguousarray(batch.mask),
        np.ascontiguousarray(pixel_variance(batch), dtype=np.float64),
        xc,
        yc,
        int(size) // 2,
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        sw = np.where(np.isfinite(out["x"]), w.sum(axis=(1, 2)), np.nan)
        out["err_x"] = np.sqrt(vx) / sw
        out["err_y"] = np.sqrt(vy) / sw
    return out


@functools.cache
def _fcg_kernel():
    """numba kernel of :func:`_fcg_errors` (compiled lazily, cached on disk)."""
    from spotcli import jit

    jit.configure()
    from numba import njit

    @njit(cache=True, nogil=True)
    def fcg_err(filled, filt, w, mask, pvar, xc, yc, a):
        n, h, wd = filled.shape
        vx = np.zeros(n)
        vy = np.zeros(n)
        gx = np.zeros((h, wd))
        gy = np.zeros((h, wd))
        for s in range(n):
            gx[:, :] = 0.0
            gy[:, :] = 0.0
            for r in range(h):
                for c in range(wd):
                    if not (mask[s, r, c] and w[s, r, c] > 0.0):
                        continue
                    f = filt[s, r, c]
                    found = False
                    for dr in range(-a, a + 1):  # the input pixel equal to the median
                        rr = min(max(r + dr, 0), h - 1)
                        for dc in range(-a, a + 1):
                            cc = min(max(c + dc, 0), wd - 1)
                            if filled[s, rr, cc] == f:
                                gx[rr, cc] += c - xc[s]
                                gy[rr, cc] += r - yc[s]
                                found = True
                                break
                        if found:
                            break
            for r in range(h):
                for c in range(wd):
                    if mask[s, r, c] and (gx[r, c] != 0.0 or gy[r, c] != 0.0):
                        var = pvar[s, r, c]
                        vx[s] += gx[r, c] ** 2 * var
                        vy[s] += gy[r, c] ** 2 * var
        return vx, vy

    return fcg_err


@register(
    "iwcog",
    summary="Iteratively weighted CoG with a re-centred Gaussian weight",
    paper="Baker & Moallem 2007 (cited in papers 001, 002)",
    equation="x_{k+1} = Σ I·W_k·x / Σ I·W_k, W_k = exp(-r_k²/2s²)",
    params=(
        Param(
            "sigma",
            None,
            "weight sigma in px (default: RMS width from second moments, >= 1 px)",
            low=0,
            low_open=True,
        ),
        Param("tol", 1e-4, "stop when the shift is below this (px)", low=0, low_open=True),
        Param("max_iter", 50, "iteration cap", int, low=1),
    ),
)
def iwcog(batch, sigma=None, tol=1e-4, max_iter=50):
    """Iteratively weighted centre of gravity (Baker & Moallem 2007).

    The weight is a Gaussian of width ``sigma`` (default: the spot's RMS width
    from clipped second moments, at least 1 px) re-centred on the current
    estimate each iteration, starting from the CG. All spots iterate together;
    each stops when its shift falls below ``tol``. ``err_x``/``err_y``: linear
    propagation through the fixed point incl. the weight re-centring Jacobian
    (:func:`_iwcog_errors`).
    """
    batch = isolated(batch)
    s = np.clip(batch.subtracted(), 0.0, None)
    start = weighted_centroid(s, batch)
    xx, yy = batch.grid()
    cx = start["x"] - batch.x0
    cy = start["y"] - batch.y0
    ok = np.isfinite(cx)
    cx = np.where(ok, cx, 0.0)
    cy = np.where(ok, cy, 0.0)
    if sigma is None:
        tot = np.maximum(s.sum(axis=(1, 2)), 1e-300)
        r2 = (xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2
        # The 1 px floor avoids pixel locking: with a weight as narrow as an
        # undersampled spot (sigma 0.3-0.4 px) the iteration is drawn to the
        # brightest pixel's centre by up to 0.29 px; with 1 px it stays < 0.1 px.
        sig = np.sqrt(np.maximum((s * r2).sum(axis=(1, 2)) / tot / 2.0, 1.0))
    else:
        sig = np.full(batch.n, float(sigma))
    inv2s2 = 1.0 / (2.0 * sig**2)
    active = ok.copy()
    iters = np.zeros(batch.n, dtype=np.int64)
    wg = None
    for _ in range(max_iter):
        if not active.any():
            break
        wg = np.exp(
            -((xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2) * inv2s2[:, None, None]
        )
        wgt = s * wg
        sw = wgt.sum(axis=(1, 2))
        good = sw > 0
        nx = np.where(good, (wgt * xx).sum(axis=(1, 2)) / np.where(good, sw, 1), cx)
        ny = np.where(good, (wgt * yy).sum(axis=(1, 2)) / np.where(good, sw, 1), cy)
        shift = np.hypot(nx - cx, ny - cy)
        cx = np.where(active, nx, cx)
        cy = np.where(active, ny, cy)
        iters += active
        active &= shift >= tol
    flag = np.where(ok, 0, int(Flag.FAILED)) | np.where(active, int(Flag.NOT_CONVERGED), 0)
    ex, ey = _iwcog_errors(batch, s, cx, cy, inv2s2, wg)
    return {
        "x": np.where(ok, cx + batch.x0, np.nan),
        "y": np.where(ok, cy + batch.y0, np.nan),
        "flag": flag,
        "flux": start["flux"],
        "iterations": iters,
        "err_x": np.where(ok, ex, np.nan),
        "err_y": np.where(ok, ey, np.nan),
    }


def _iwcog_errors(batch, s, cx, cy, inv2s2, wg=None):
    """1-sigma errors of the iwcog fixed point ``c = F(c, I)``, ``F = Σ sW·x / Σ sW``.

    Implicit differentiation: ``dc = (1 - J)⁻¹ ∂F/∂I dI`` with the re-centring
    Jacobian ``J = ∂F/∂c = V / s_w²`` (``V``: the ``sW``-weighted covariance of the
    pixel coordinates about ``c``; ≈ 1/2 for a weight as wide as the spot, so
    holding ``W`` fixed would understate the error ~2×). ``∂F/∂I_i`` uses
    ``W_i (x_i - c) / Σ sW`` on pixels with ``s_i > 0``; the weight width is held
    fixed (its effect on ``c`` is second order for a symmetric spot). ``wg``: the
    last iteration's Gaussian weight (its centre moved by < ``tol`` since).
    """
    h, w = batch.shape
    dx = np.arange(w, dtype=np.float64) - cx[:, None]  # (n, w)
    dy = np.arange(h, dtype=np.float64) - cy[:, None]  # (n, h)
    if wg is None:
        wg = np.exp(-(dy[:, :, None] ** 2 + dx[:, None, :] ** 2) * inv2s2[:, None, None])
    sw = np.where(batch.mask, s * wg, 0.0)
    g = np.where(batch.mask & (s > 0), wg, 0.0) ** 2 * pixel_variance(batch, s)

    def moments(a):  # Σ a, Σ a·dx², Σ a·dx·dy, Σ a·dy² per spot
        ax, ay = a.sum(axis=1), a.sum(axis=2)
        mxy = np.einsum("nr,nrc,nc->n", dy, a, dx)
        return ax.sum(axis=1), (ax * dx * dx).sum(axis=1), mxy, (ay * dy * dy).sum(axis=1)

    tot, jxx, jxy, jyy = moments(sw)
    _, cxx, cxy, cyy = moments(g)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = 2.0 * inv2s2 / tot  # 1 / (s_w² Σ sW)
        jxx, jxy, jyy = jxx * k, jxy * k, jyy * k
        t2 = tot**2
        cxx, cxy, cyy = cxx / t2, cxy / t2, cyy / t2
        # A = (1 - J)⁻¹ for the symmetric 2x2 J; Cov = A C Aᵀ
        a, b, d = 1.0 - jxx, -jxy, 1.0 - jyy
        det = a * d - b * b
        axx, axy, ayy = d / det, -b / det, a / det
        vx = axx**2 * cxx + 2 * axx * axy * cxy + axy**2 * cyy
        vy = axy**2 * cxx + 2 * axy * ayy * cxy + ayy**2 * cyy
    return np.sqrt(vx), np.sqrt(vy)
