"""The spot model and the camera noise model, in one place.

Everything that renders, fits or bounds a Gaussian spot uses these functions
(``simulate``, ``crlb``, ``template``, the moment family's ``err_x``), so the
simulator, the fits and the Cramér–Rao bound agree on one model.

Pixel convention: 0-based, pixel ``c`` covers ``[c - 0.5, c + 0.5]``, x =
column, y = row. Rotated spots: ``theta`` (degrees) is the angle of the
``sigma_x`` principal axis from +x toward +y (with y pointing down the rows).

* :func:`axis_profile`: the 1-D pixel-integrated (erf differences) or
  point-sampled unit Gaussian, with its derivatives.
* :func:`gauss_pixels`: the 2-D fraction of a unit Gaussian with covariance
  ``(cxx, cyy, cxy)`` in each pixel. Axis-aligned spots are the separable erf
  product (exact). Rotated spots are integrated exactly along x given y (the
  conditional of a 2-D Gaussian is a 1-D Gaussian: an erf difference) and by
  Gauss–Legendre quadrature in y over each pixel row, ``order`` nodes (8:
  error < 1e-9 of the flux for widths >= 0.5 px).
* :func:`pixel_variance`: per-pixel variance of a cutout in ADU², detection's
  background noise plus the spot's shot noise under ``batch.camera``.
* :func:`variance_e`: the camera model's variance of an expected signal in e⁻
  (shot noise + read noise²), used by the CRLB.

The numba fit kernels (:mod:`spotcli.centroid._lm_kernel`) carry compiled
twins of :func:`axis_profile` and of the rotated density; ``tests/test_gaussian.py``
checks them against this module.
"""

from __future__ import annotations

import numpy as np

_SQ2 = np.sqrt(2.0)
_ISQ2PI = 1.0 / np.sqrt(2.0 * np.pi)


def _erf(x):
    from scipy.special import erf

    return erf(x)


def axis_profile(centre, sigma, n: int, sampling: str = "integrated", deriv: bool = False):
    """Fraction of a unit 1-D Gaussian in pixels ``0..n-1``, shape (k, n).

    ``integrated``: ``E_c = Φ((c + ½ - x0)/σ) - Φ((c - ½ - x0)/σ)``;
    ``point``: the density at the pixel centre. With ``deriv=True`` returns
    ``(E, dE/dx0, dE/dσ)``.
    """
    c = np.atleast_1d(np.asarray(centre, dtype=np.float64))[:, None]
    s = np.atleast_1d(np.asarray(sigma, dtype=np.float64))[:, None]
    if sampling == "integrated":
        e = np.arange(n + 1, dtype=np.float64)[None, :] - 0.5 - c
        er = _erf(e / (_SQ2 * s))
        E = 0.5 * (er[:, 1:] - er[:, :-1])
        if not deriv:
            return E
        g = np.exp(-0.5 * (e / s) ** 2) * _ISQ2PI / s
        dc = g[:, :-1] - g[:, 1:]
        ds = (e[:, :-1] * g[:, :-1] - e[:, 1:] * g[:, 1:]) / s
        return E, dc, ds
    if sampling == "point":
        d = np.arange(n, dtype=np.float64)[None, :] - c
        g = np.exp(-0.5 * (d / s) ** 2) * _ISQ2PI / s
        if not deriv:
            return g
        return g, g * d / s**2, g * (d**2 / s**3 - 1.0 / s)
    raise ValueError(f"sampling must be 'integrated' or 'point', got '{sampling}'")


def covariance(sigma_x, sigma_y, theta_deg=0.0):
    """``(cxx, cyy, cxy)`` of a Gaussian with principal widths ``sigma_x``,
    ``sigma_y`` and the ``sigma_x`` axis at ``theta_deg`` from +x toward +y."""
    sx2 = np.asarray(sigma_x, dtype=np.float64) ** 2
    sy2 = np.asarray(sigma_y, dtype=np.float64) ** 2
    t = np.deg2rad(np.asarray(theta_deg, dtype=np.float64))
    c, s = np.cos(t), np.sin(t)
    return sx2 * c * c + sy2 * s * s, sx2 * s * s + sy2 * c * c, (sx2 - sy2) * s * c


def axes(cxx, cyy, cxy):
    """``(a, b, theta)`` from a covariance: RMS widths along the major and minor
    axes and the major axis angle in degrees from +x toward +y, in (-90, 90]."""
    cxx, cyy, cxy = (np.asarray(v, dtype=np.float64) for v in (cxx, cyy, cxy))
    m = 0.5 * (cxx + cyy)
    d = np.sqrt((0.5 * (cxx - cyy)) ** 2 + cxy**2)
    a = np.sqrt(np.clip(m + d, 0.0, None))
    b = np.sqrt(np.clip(m - d, 0.0, None))
    th = np.rad2deg(0.5 * np.arctan2(2.0 * cxy, cxx - cyy))
    th = np.where(th <= -90.0, th + 180.0, th)
    return a, b, th


_GL_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _gauss_legendre(order: int):
    if order not in _GL_CACHE:
        u, wt = np.polynomial.legendre.leggauss(order)
        _GL_CACHE[order] = (0.5 * u, 0.5 * wt)  # nodes and weights on [-1/2, 1/2]
    return _GL_CACHE[order]


def gauss_pixels(x, y, cxx, cyy, cxy, shape, sampling: str = "integrated", order: int = 8):
    """(k, h, w) fraction of each unit Gaussian per pixel of an ``(h, w)`` grid.

    ``x``, ``y`` local pixel coordinates of the centres, ``(cxx, cyy, cxy)``
    the covariance (px²). See the module docstring for the integration.
    """
    h, w = shape
    x, y, cxx, cyy, cxy = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (x, y, cxx, cyy, cxy))
    )
    k = x.shape[0]
    out = np.empty((k, h, w))
    sep = cxy == 0.0
    if sep.any():
        i = np.flatnonzero(sep)
        ex = axis_profile(x[i], np.sqrt(cxx[i]), w, sampling)
        ey = axis_profile(y[i], np.sqrt(cyy[i]), h, sampling)
        out[i] = ey[:, :, None] * ex[:, None, :]
    if (~sep).any():
        i = np.flatnonzero(~sep)
        x0, y0 = x[i, None, None], y[i, None, None]
        a, b, c = cxx[i, None, None], cyy[i, None, None], cxy[i, None, None]
        det = a * b - c * c
        cols = np.arange(w, dtype=np.float64)[None, None, :]
        rows = np.arange(h, dtype=np.float64)[None, :, None]
        if sampling == "point":
            dx, dy = cols - x0, rows - y0
            q = (b * dx * dx - 2.0 * c * dx * dy + a * dy * dy) / det
            out[i] = np.exp(-0.5 * q) / (2.0 * np.pi * np.sqrt(det))
        elif sampling == "integrated":
            u, wt = _gauss_legendre(order)
            sc = np.sqrt(det / b)  # conditional sd of x given y
            acc = np.zeros((len(i), h, w))
            for uj, wj in zip(u, wt, strict=True):
                yy = rows + uj - y0  # (k, h, 1)
                dens = np.exp(-0.5 * yy * yy / b) * _ISQ2PI / np.sqrt(b)
                mx = x0 + (c / b) * yy
                e = _erf((cols + 0.5 - mx) / (_SQ2 * sc)) - _erf((cols - 0.5 - mx) / (_SQ2 * sc))
                acc += wj * dens * 0.5 * e
            out[i] = acc
        else:
            raise ValueError(f"sampling must be 'integrated' or 'point', got '{sampling}'")
    return out


def spot_fraction(x, y, sigma_x, sigma_y, shape, sampling="integrated", theta=0.0) -> np.ndarray:
    """(k, h, w) fraction of each spot's flux per pixel of an ``(h, w)`` grid;
    ``theta`` (deg) rotates the ``sigma_x`` axis from +x toward +y."""
    cxx, cyy, cxy = covariance(sigma_x, sigma_y, theta)
    return gauss_pixels(x, y, cxx, cyy, cxy, shape, sampling)


def pixel_variance(batch, clipped=None) -> np.ndarray:
    """Per-pixel variance (n, h, w) in ADU²: ``noise² + max(I - b, 0) / gain``.

    The background + read noise of detection plus the spot's own shot noise
    under ``batch.camera``; shared by every method's ``err_x``/``err_y``.
    ``clipped``: ``max(I - b, 0)`` if the caller already has it.
    """
    if clipped is None:
        clipped = np.clip(batch.subtracted(), 0.0, None)
    with np.errstate(over="ignore"):  # noise beyond ~1e154 ADU: inf variance, NaN errors
        return batch.noise[:, None, None] ** 2 + clipped / batch.camera.gain


def variance_e(mu_e, read_noise_e, shot_noise: bool = True) -> np.ndarray:
    """Camera-model variance (e⁻²) of pixels with expected signal ``mu_e`` (e⁻):
    Poisson shot noise ``max(mu, 0)`` (if ``shot_noise``) plus read noise²."""
    rn2 = np.asarray(read_noise_e, dtype=np.float64) ** 2
    mu = np.asarray(mu_e, dtype=np.float64)
    return rn2 + (np.clip(mu, 0.0, None) if shot_noise else 0.0)
