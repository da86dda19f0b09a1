"""Cramér–Rao lower bound of a spot's position under the camera model.

Numeric Fisher information of the pixel-integrated Gaussian model
``mu = F·Ex·Ey + b`` (the same model as ``gf``/``mle``, from
:mod:`spotcli.model`) with per-pixel noise variance from the camera::

    var_i [e⁻²] = mu_i [e⁻] (shot noise, if ``shot_noise``) + read_noise²
    I(θ)       = Σ_i ∂mu_i/∂θ ∂mu_i/∂θᵀ / var_i

This is the Fisher information of the Gaussian approximation of the
Poisson ⊗ read-noise likelihood without the variance-derivative term, which
equals the information of the shifted-Poisson model used by ``mle`` (Huang
et al. 2013) and differs from the exact one by a few % only at very low
counts. ``crlb = sqrt(diag(I⁻¹))`` for θ = (F, x, y, sx, sy, b) (widths
free) or (F, x, y, b) (``fit_sigma=False``: widths known, the σ = 0.3 case),
(F, x, y, σ, b) for round fits, and (F, x, y, cxx, cyy, cxy, b) for the rotated
elliptical model (:func:`fisher_rotated`). :func:`crlb_options` maps a fit's
parameters to the matching options.

:func:`mortensen_var` gives the Mortensen et al. 2010 closed form as an
independent check. Package pixel convention: 0-based, pixel centres on
integers, x = column, y = row; ``x``, ``y`` are frame coordinates.
"""

from __future__ import annotations

import numpy as np

from spotcli.model import axis_profile, variance_e


def _information(J: list, var: np.ndarray, mask) -> np.ndarray:
    """``Σ_pixels J Jᵀ / var`` (k, p, p) from the per-parameter derivatives ``J``
    (each (k, h, w)) over the ``mask`` pixels; zero-variance pixels carry none.
    ``var`` broadcasts to (k, h, w) (read noise only: (k, 1, 1))."""
    k, h, w = J[0].shape
    var = np.broadcast_to(var, (k, h, w))
    J = np.stack(J, axis=-1).reshape(k, h * w, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(var > 0, 1.0 / var, 0.0).reshape(k, h * w)
    if mask is not None:
        q = q * np.broadcast_to(mask, (k, h, w)).reshape(k, h * w)
    return np.einsum("kn,kni,knj->kij", q, J, J)


def fisher(
    shape,
    x,
    y,
    sigma_x,
    sigma_y,
    flux_e,
    background_e,
    read_noise_e=0.0,
    *,
    mask=None,
    shot_noise: bool = True,
    fit_sigma: bool | str = True,
    sampling: str = "integrated",
) -> np.ndarray:
    """Fisher matrices (k, p, p) in electrons; ``x``, ``y`` local pixel coordinates.

    ``mask`` (k, h, w) selects the pixels that carry information (valid and
    unsaturated); ``read_noise_e`` may be an array (k,) for per-spot noise.
    ``fit_sigma``: True = both widths free, ``"round"`` = one free width
    (``shape=round`` fits), False = widths known.
    """
    h, w = shape
    arr = [np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (x, y, sigma_x, sigma_y)]
    k = max(len(a) for a in arr + [np.atleast_1d(flux_e), np.atleast_1d(background_e)])
    x, y, sx, sy = (np.broadcast_to(a, (k,)) for a in arr)
    F = np.broadcast_to(np.asarray(flux_e, dtype=np.float64), (k,))[:, None, None]
    b = np.broadcast_to(np.asarray(background_e, dtype=np.float64), (k,))[:, None, None]
    rn2 = np.broadcast_to(np.asarray(read_noise_e, dtype=np.float64) ** 2, (k,))[:, None, None]
    Ex, dEx, dSx = axis_profile(x, sx, w, sampling, deriv=True)
    Ey, dEy, dSy = axis_profile(y, sy, h, sampling, deriv=True)
    if k >= _KERNEL_MIN and (mask is None or np.asarray(mask).dtype == np.bool_):
        return _fisher_kernel(
            (Ex, dEx, dSx, Ey, dEy, dSy), F, b, rn2, mask, shot_noise, fit_sigma, (h, w)
        )
    E = Ey[:, :, None] * Ex[:, None, :]
    mu = F * E + b
    var = variance_e(mu, np.sqrt(rn2), shot_noise) * np.ones_like(mu)
    J = [E, F * Ey[:, :, None] * dEx[:, None, :], F * dEy[:, :, None] * Ex[:, None, :]]
    if fit_sigma == "round":
        J.append(F * (Ey[:, :, None] * dSx[:, None, :] + dSy[:, :, None] * Ex[:, None, :]))
    elif fit_sigma:
        J += [F * Ey[:, :, None] * dSx[:, None, :], F * dSy[:, :, None] * Ex[:, None, :]]
    J.append(np.ones_like(E))
    return _information(J, var, mask)


#: spots from which :func:`fisher` runs the numba kernel (fewer: numpy, no compile)
_KERNEL_MIN = 8


def _fisher_kernel(prof, F, b, rn2, mask, shot_noise, fit_sigma, shape) -> np.ndarray:
    """:func:`fisher` by :func:`spotcli.centroid._lm_kernel.fisher_axes`: the
    same numbers (bit-identical) without the (k, h·w, p) temporaries (~12 ms
    per 400 spots of 13x13 in numpy, ~1 ms here)."""
    from spotcli import jit
    from spotcli.centroid.gaussian import _kernel

    kern = _kernel()
    k = prof[0].shape[0]
    nsig = 1 if fit_sigma == "round" else (2 if fit_sigma else 0)
    # the numpy version's variance uses sqrt(rn²)², which need not be rn² to the bit
    rv = np.ascontiguousarray(np.broadcast_to(np.sqrt(rn2) ** 2, (k, 1, 1)).reshape(k))
    use_mask = mask is not None
    m = (
        np.ascontiguousarray(np.broadcast_to(mask, (k, *shape)), dtype=np.bool_)
        if use_mask
        else np.zeros((1, 1, 1), dtype=np.bool_)
    )
    out = np.empty((k, 4 + nsig, 4 + nsig))
    jit.announce("crlb", kern.fisher_axes)
    kern.fisher_axes(
        *(np.ascontiguousarray(a, dtype=np.float64) for a in prof),
        np.ascontiguousarray(F.reshape(k)),
        np.ascontiguousarray(b.reshape(k)),
        rv,
        m,
        use_mask,
        bool(shot_noise),
        nsig,
        out,
    )
    return out


def fisher_rotated(
    shape,
    x,
    y,
    cxx,
    cyy,
    cxy,
    flux_e,
    background_e,
    read_noise_e=0.0,
    *,
    mask=None,
    shot_noise: bool = True,
    sampling: str = "integrated",
) -> np.ndarray:
    """Fisher matrices (k, 7, 7) of the rotated elliptical model, θ = (F, x, y,
    cxx, cyy, cxy, b) with the covariance (px²) as shape parameters (regular
    also for round spots, where an angle would not be). The model is
    :func:`spotcli.model.gauss_pixels`; its derivatives are central differences
    (steps 1e-4 px and 1e-4 × the mean variance: relative error ~1e-8).
    """
    from spotcli.model import gauss_pixels

    h, w = shape
    vals = np.broadcast_arrays(
        *(
            np.atleast_1d(np.asarray(v, dtype=np.float64))
            for v in (x, y, cxx, cyy, cxy, flux_e, background_e)
        )
    )
    x, y, cxx, cyy, cxy, F, b = vals
    k = x.shape[0]
    rn = np.broadcast_to(np.asarray(read_noise_e, dtype=np.float64), (k,))

    def model(dx=0.0, dy=0.0, da=0.0, db=0.0, dc=0.0):
        return gauss_pixels(x + dx, y + dy, cxx + da, cyy + db, cxy + dc, shape, sampling)

    E = model()
    hs = 1e-4
    hc = 1e-4 * 0.5 * (cxx + cyy)
    J = [E]
    for kw, st in (("dx", hs), ("dy", hs), ("da", hc), ("db", hc), ("dc", hc)):
        stb = np.broadcast_to(st, (k,))
        plus = model(**{kw: stb})
        minus = model(**{kw: -stb})
        J.append(F[:, None, None] * (plus - minus) / (2 * stb[:, None, None]))
    J.append(np.ones_like(E))
    mu = F[:, None, None] * E + b[:, None, None]
    var = variance_e(mu, rn[:, None, None], shot_noise)
    return _information(J, var, mask)


def crlb_xy(
    batch,
    x,
    y,
    sigma_x,
    sigma_y,
    flux,
    background,
    *,
    fit_sigma: bool = True,
    shot_noise: bool = True,
    read_noise=None,
    sampling: str = "integrated",
    sigma_xy=None,
    shape: str = "axes",
) -> tuple[np.ndarray, np.ndarray]:
    """CRLB (px) of ``x`` and ``y`` for each spot of ``batch``.

    ``x``, ``y`` frame coordinates; ``flux`` integrated signal and
    ``background`` level per pixel in ADU as the fits report them
    (``background`` includes the camera offset). Units are converted with
    ``batch.camera`` (gain e⁻/ADU, read noise e⁻, offset ADU). Only valid,
    unsaturated pixels contribute. ``read_noise`` (e⁻, scalar or (n,))
    overrides the camera's, e.g. ``batch.noise * gain`` with
    ``shot_noise=False`` for purely Gaussian noise. Spots with non-finite
    inputs get NaN. The model follows the fit's ``shape``: ``axes`` (σx, σy
    free), ``round`` (one σ), or rotated elliptical when ``sigma_xy`` (the
    covariance term, px², as ``gf``/``mle`` with ``shape=elliptical`` report
    it) is given; ``sigma_x``, ``sigma_y`` are then the RMS widths along x, y.
    """
    cam = batch.camera
    n = batch.n
    vals = [np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)) for v in (x, y)]
    lx = vals[0] - batch.x0
    ly = vals[1] - batch.y0
    sx = np.broadcast_to(np.asarray(sigma_x, dtype=np.float64), (n,))
    sy = np.broadcast_to(np.asarray(sigma_y, dtype=np.float64), (n,))
    F = np.broadcast_to(np.asarray(flux, dtype=np.float64), (n,)) * cam.gain
    b = (np.broadcast_to(np.asarray(background, dtype=np.float64), (n,)) - cam.offset) * cam.gain
    rn = cam.read_noise if read_noise is None else read_noise
    ok = np.isfinite(lx) & np.isfinite(ly) & (sx > 0) & (sy > 0) & (F > 0) & np.isfinite(b)
    cx = np.full(n, np.nan)
    cy = np.full(n, np.nan)
    if not ok.any():
        return cx, cy
    idx = np.flatnonzero(ok)
    rn_a = np.broadcast_to(np.asarray(rn, dtype=np.float64), (n,))[idx]
    mask = (batch.mask & ~batch.saturated())[idx]
    if sigma_xy is not None:
        cxy = np.broadcast_to(np.asarray(sigma_xy, dtype=np.float64), (n,))
        good = np.isfinite(cxy[idx])
        idx, rn_a, mask = idx[good], rn_a[good], mask[good]
    kw = dict(mask=mask, shot_noise=shot_noise, sampling=sampling)
    bg = np.clip(b[idx], 0.0, None)
    if sigma_xy is not None:
        fi = fisher_rotated(
            batch.shape,
            lx[idx],
            ly[idx],
            sx[idx] ** 2,
            sy[idx] ** 2,
            cxy[idx],
            F[idx],
            bg,
            rn_a,
            **kw,
        )
    else:
        if shape == "round" and fit_sigma:
            fit_sigma = "round"
        fi = fisher(
            batch.shape,
            lx[idx],
            ly[idx],
            sx[idx],
            sy[idx],
            F[idx],
            bg,
            rn_a,
            fit_sigma=fit_sigma,
            **kw,
        )
    inv = _inverse(fi)
    cx[idx] = np.sqrt(inv[:, 1, 1])
    cy[idx] = np.sqrt(inv[:, 2, 2])
    return cx, cy


def _inverse(fi: np.ndarray) -> np.ndarray:
    """Inverse of each Fisher matrix after diagonal scaling (the parameters
    differ by many orders of magnitude); NaN where not positive definite."""
    d = np.sqrt(np.clip(np.einsum("kii->ki", fi), 0.0, None))
    ok = np.all(d > 0, axis=1) & np.all(np.isfinite(fi), axis=(1, 2))
    ds = np.where(d > 0, d, 1.0)
    sc = fi / (ds[:, :, None] * ds[:, None, :])
    inv = np.full_like(fi, np.nan)
    for_inv = sc[ok]
    if for_inv.size:
        eig = np.linalg.eigvalsh(for_inv)
        pd = eig[:, 0] > 1e-12 * eig[:, -1]
        idx = np.flatnonzero(ok)[pd]
        inv[idx] = np.linalg.inv(for_inv[pd]) / (ds[idx][:, :, None] * ds[idx][:, None, :])
    return inv


def add_crlb(batch, out: dict, **kwargs) -> dict:
    """Fill ``out["crlb_x"]``, ``out["crlb_y"]`` for any method's output.

    Uses the output's ``x``, ``y`` and, when present, ``sigma_x``, ``sigma_y``,
    ``sigma_xy`` (rotated model), ``flux``, ``background`` (ADU); missing ones come from a ``gf`` fit of the
    same batch (fixed-position information is not needed: the CRLB depends
    only weakly on the exact centre). Returns ``out`` (modified in place).
    """
    if "sigma_xy" in out and "sigma_xy" not in kwargs:  # an elliptical gf/mle fit
        kwargs["sigma_xy"] = out["sigma_xy"]
    need = [k for k in ("sigma_x", "sigma_y", "flux", "background") if k not in out]
    if need:
        from spotcli.centroid.registry import run

        ref = run("gf", batch)
        src = {k: out.get(k, ref[k]) for k in ("sigma_x", "sigma_y", "flux", "background")}
        if "background" not in out:
            src["background"] = ref["background"]
    else:
        src = out
    cx, cy = crlb_xy(
        batch,
        out["x"],
        out["y"],
        src["sigma_x"],
        src["sigma_y"],
        src["flux"],
        src["background"],
        **kwargs,
    )
    out["crlb_x"] = cx
    out["crlb_y"] = cy
    return out


def crlb_options(method: str, params: dict | None) -> dict:
    """Keyword arguments of :func:`add_crlb` that make the bound follow a fit's
    own model: ``sampling`` from ``-p model=point`` and ``shape`` from
    ``-p shape=round`` of ``gf``/``mle`` (the rotated model follows
    ``sigma_xy`` in the output by itself). Other methods: the default model."""
    params = params or {}
    if method not in ("gf", "mle"):
        return {}
    opts = {}
    if params.get("model") == "point":
        opts["sampling"] = "point"
    if params.get("shape") == "round":
        opts["shape"] = "round"
    if params.get("sigma") is not None:
        opts["fit_sigma"] = False
    return opts


def mortensen_var(photons, sigma, background=0.0, pixel=1.0, em: bool = False) -> np.ndarray:
    """Mortensen et al. 2010 (Nat. Methods 7, 377) position variance per axis.

    ``σa² = σ² + a²/12``, ``τ = 2π σa² b / (N a²)``. MLE without EM gain (their
    eq. 5's CCD case) ``var = σa²/N · (1 + 4τ + sqrt(2τ / (1 + 4τ)))``, EM gain
    doubles it. (The LS formula is ``σa²/N (16/9 + 8τ)`` per unit excess noise.)
    """
    N = np.asarray(photons, dtype=np.float64)
    s2 = np.asarray(sigma, dtype=np.float64) ** 2 + pixel**2 / 12.0
    tau = 2 * np.pi * s2 * np.asarray(background, dtype=np.float64) / (N * pixel**2)
    v = s2 / N * (1 + 4 * tau + np.sqrt(2 * tau / (1 + 4 * tau)))
    return 2 * v if em else v
