"""Shape and photometry columns on every row: ``a, b, theta, fwhm, ellipticity,
snr, flux_err``, vectorised over a whole :class:`~spotcli.batch.SpotBatch`.

Shape is SExtractor's (Bertin & Arnouts 1996, A&AS 117, 393, §10.1; the
SExtractor manual §"Basic shape parameters" eqs. 26-31): second central moments
of the background-subtracted pixels of the spot's own footprint,

    x̄ = Σ I·x / Σ I,   σx² = Σ I·x² / Σ I − x̄²,   σxy = Σ I·x·y / Σ I − x̄·ȳ,
    a², b² = (σx² + σy²)/2 ± sqrt(((σx² − σy²)/2)² + σxy²),
    θ = ½·atan2(2·σxy, σx² − σy²),

so ``a`` and ``b`` are the RMS extents along the major and minor axes (px) and
``theta`` the major-axis angle in degrees **from +x toward +y** (x = column,
y = row, 0-based pixel centres on integers), in (−90, 90]. Like SEP/SExtractor,
a footprint with ``σx²·σy² − σxy² < 1/144`` (a near-single-pixel spot) gets
1/12 px² (one pixel's own variance) added to σx² and σy².

Interpretations:

* Pixels: ``batch.footprint & batch.mask`` (detection's own pixels of this
  spot, neighbours excluded). Without a footprint, the valid pixels more than
  :data:`FALLBACK_K` × noise above the background (and not in ``batch.others``).
  A thresholded footprint truncates the profile's wings, so ``a, b`` of a
  Gaussian spot come out below its σ (as SExtractor's A, B do): 3 % at a peak
  of ~1000 σ_noise, more for faint spots.
* ``fwhm = 2·sqrt(2 ln 2)·sqrt((a² + b²)/2)``: the FWHM of the round Gaussian
  with the same second-moment radius ⟨r²⟩ = a² + b² (the ISO 11146 effective
  beam width convention), exact for any Gaussian, round or elliptical.
* ``ellipticity = 1 − b/a`` (SExtractor's ELLIPTICITY).
* ``flux_err``: the error of a window sum of background-subtracted pixels under
  the camera model, ``sqrt(Σ_window var_i)`` with the per-pixel variance
  ``noise² + max(I − b, 0)/gain`` (ADU², :func:`pixel_variance`); background
  error is neglected. ``snr = flux / flux_err`` with the method's ``flux`` when
  it reports one (else the window sum). For fitted fluxes this window error is
  conservative: a fit weights pixels better than a flat sum.

``a``, ``b``, ``theta`` a method already returned (an elliptical Gaussian fit)
are kept, and ``fwhm``/``ellipticity`` follow them.
"""

from __future__ import annotations

import numpy as np

#: threshold (× noise above background) for the moment pixels when the batch
#: carries no detection footprint
FALLBACK_K = 3.0
#: FWHM of a Gaussian in units of σ: 2·sqrt(2·ln 2)
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))

COLUMNS = ("a", "b", "theta", "fwhm", "ellipticity", "snr", "flux_err")


def moment_pixels(batch, sub=None) -> np.ndarray:
    """(n, h, w) bool: the pixels whose second moments give ``a, b, theta``."""
    if batch.footprint is not None:
        return batch.footprint & batch.mask
    sub = batch.subtracted() if sub is None else sub
    sel = batch.mask & (sub > FALLBACK_K * batch.noise[:, None, None])
    if batch.others is not None:
        sel &= ~batch.others
    return sel


def shape_moments(batch, sub=None) -> dict[str, np.ndarray]:
    """``a, b, theta`` (px, px, deg) from the second central moments of the
    background-subtracted footprint (SExtractor's A, B, THETA; module doc).
    NaN where the footprint has no positive flux. ``sub``: ``batch.subtracted()``
    if the caller has it."""
    if sub is None and _fast(batch):
        cols, _ = _fast_columns(batch, {}, ("a", "b", "theta"))
        return cols
    sub = batch.subtracted() if sub is None else sub
    w = sub * moment_pixels(batch, sub)
    s = w.sum(axis=(1, 2))
    return _shape(
        batch,
        {
            "s": s,
            "wx": w.sum(axis=1),  # (n, w): column profile
            "wy": w.sum(axis=2),  # (n, h): row profile
            "cross": lambda dy, dx: np.einsum("nhw,nh,nw->n", w, dy, dx),
        },
    )


def _fast(batch) -> bool:
    """Whether the numba pass (:func:`_fast_columns`) takes ``batch``."""
    from spotcli.centroid.moments import fast_batch

    return fast_batch(batch)


#: the order in which :func:`spot_columns` returns its columns
_ORDER = ("a", "b", "theta", "fwhm", "ellipticity", "flux_err", "snr")


def _vec(v, n: int) -> np.ndarray:
    """A method's column as a C-contiguous float64 (n,) array (same values)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (n,) or not v.flags.c_contiguous:
        v = np.ascontiguousarray(np.broadcast_to(v, (n,)))
    return v


def _fast_columns(batch, out: dict, want) -> tuple[dict, np.ndarray]:
    """The columns of :func:`spot_columns` named in ``want`` (in ``_ORDER``) and the
    window sum, in two numba calls (``_cut_kernels.shape_sums`` and ``shape_finish``,
    bit for bit the numpy expressions) around numpy's dot products and ``arctan2``."""
    from spotcli.detect.cutouts import kernels

    n, h, wd = batch.data.shape
    sums = _empty_sums(n, h, wd)
    kernels().shape_sums(*_pixels(batch), *sums)
    return _finish(batch, out, want, sums), sums[3]


def _pixels(batch) -> tuple:
    """The batch arguments of ``_cut_kernels.shape_sums`` (before its outputs)."""
    fp, oth, mask = batch.footprint, batch.others, batch.mask
    return (
        batch.data, mask, batch.background, batch.noise, float(batch.camera.gain),
        mask if fp is None else fp, fp is not None, mask if oth is None else oth,
        oth is not None, FALLBACK_K * batch.noise,
    )  # fmt: skip


def _empty_sums(n: int, h: int, wd: int) -> tuple:
    """The output arrays of ``_cut_kernels.shape_sums``: Σw, wx, wy, flux, var, weights."""
    return (
        np.empty(n),
        np.empty((n, wd)),
        np.empty((n, h)),
        np.empty(n),
        np.empty(n),
        np.empty((n, h, wd)),
    )


def _finish(batch, out: dict, want, sums: tuple) -> dict:
    """:func:`spot_columns` from the sums of ``_cut_kernels.shape_sums`` (``_empty_sums``)."""
    from spotcli.detect.cutouts import kernels

    s, wx, wy, flux, var, wts = sums
    n, h, wd = wts.shape
    qx = wx @ np.arange(wd, dtype=np.float64)
    qy = wy @ np.arange(h, dtype=np.float64)
    a, b, p, q, err = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    fwhm, ell, snr, nok = np.empty(n), np.empty(n), np.empty(n), np.empty(n, np.bool_)
    fa = _vec(out["a"], n) if "a" in out else a
    fb = _vec(out["b"], n) if "b" in out else b
    fl = _vec(out["flux"], n) if "flux" in out else flux
    fe = _vec(out["flux_err"], n) if "flux_err" in out else err
    kernels().shape_finish(
        s, wx, wy, qx, qy, wts, var, fa, fb, fl, fe, FWHM_PER_SIGMA,
        a, b, p, q, nok, err, fwhm, ell, snr,
    )  # fmt: skip
    cols = {"a": a, "b": b, "theta": None, "fwhm": fwhm, "ellipticity": ell}
    cols.update(flux_err=err, snr=snr)
    if "theta" in want:
        theta = np.arctan2(p, q)
        np.multiply(theta, 0.5, out=theta)
        np.degrees(theta, out=theta)
        np.add(theta, 180.0, out=theta, where=theta <= -90.0)
        np.copyto(theta, np.nan, where=nok)
        cols["theta"] = theta
    return {c: cols[c] for c in _ORDER if c in want}


def _shape(batch, sums: dict) -> dict[str, np.ndarray]:
    """:func:`shape_moments` from the weight sums ``s`` (n,), ``wx`` (n, w), ``wy``
    (n, h) and ``cross(dy, dx)`` = ``Σ w·dy·dx`` per spot."""
    s, wx, wy = sums["s"], sums["wx"], sums["wy"]
    n = batch.n
    h, wd = batch.shape
    c = np.arange(wd, dtype=np.float64)
    r = np.arange(h, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        xm = wx @ c / s
        ym = wy @ r / s
        # central moments about the footprint's own barycentre (shifted origin
        # keeps the subtraction well conditioned)
        dx = c[None, :] - xm[:, None]
        dy = r[None, :] - ym[:, None]
        x2 = (wx * dx * dx).sum(axis=1) / s
        y2 = (wy * dy * dy).sum(axis=1) / s
        xy = sums["cross"](dy, dx) / s
    small = (x2 * y2 - xy * xy) < 1.0 / 144.0
    x2 = np.where(small, x2 + 1.0 / 12.0, x2)
    y2 = np.where(small, y2 + 1.0 / 12.0, y2)
    half = 0.5 * (x2 + y2)
    root = np.sqrt((0.5 * (x2 - y2)) ** 2 + xy * xy)
    ok = (s > 0) & np.isfinite(half)
    a = np.where(ok, np.sqrt(np.maximum(half + root, 0.0)), np.nan)
    b = np.where(ok, np.sqrt(np.maximum(half - root, 0.0)), np.nan)
    theta = np.degrees(0.5 * np.arctan2(2.0 * xy, x2 - y2))
    theta = np.where(theta <= -90.0, theta + 180.0, theta)
    theta = np.where(ok, theta, np.nan)
    if n == 0:
        a = b = theta = np.empty(0)
    return {"a": a, "b": b, "theta": theta}


def window_flux(batch, sub=None) -> tuple[np.ndarray, np.ndarray]:
    """``(flux, flux_err)`` of the background-subtracted window sum (ADU) under
    the camera model (module doc; :func:`spotcli.model.pixel_variance`)."""
    from spotcli.model import pixel_variance

    if sub is None and _fast(batch):
        cols, flux = _fast_columns(batch, {}, ("flux_err",))
        return flux, cols["flux_err"]
    sub = batch.subtracted() if sub is None else sub
    flux = sub.sum(axis=(1, 2))
    var = pixel_variance(batch, np.clip(sub, 0.0, None))
    var *= batch.mask
    return flux, np.sqrt(var.sum(axis=(1, 2)))


def spot_columns(batch, out: dict) -> dict[str, np.ndarray]:
    """The shape and photometry columns of a batch, each ``(n,)``.

    ``out`` is the method's output for this batch; keys already in it are not
    returned (a fit's own ``a, b, theta`` or ``flux_err`` win), but ``fwhm``,
    ``ellipticity`` and ``snr`` use them. See the module doc for definitions.
    """
    n = batch.n
    want = [k for k in COLUMNS if k not in out]
    if not want:
        return {}
    if _fast(batch):  # two numba passes (else the numpy expressions below)
        return _fast_columns(batch, out, want)[0]
    cols: dict[str, np.ndarray] = {}
    sub = batch.subtracted()
    if any(k in want for k in ("a", "b", "theta", "fwhm", "ellipticity")):
        shape = shape_moments(batch, sub)
        for k in ("a", "b", "theta"):
            if k in want:
                cols[k] = shape[k]
        a = np.asarray(out["a"], dtype=np.float64) if "a" in out else shape["a"]
        b = np.asarray(out["b"], dtype=np.float64) if "b" in out else shape["b"]
        with np.errstate(invalid="ignore", divide="ignore"):
            if "fwhm" in want:
                cols["fwhm"] = FWHM_PER_SIGMA * np.sqrt(0.5 * (a * a + b * b))
            if "ellipticity" in want:
                cols["ellipticity"] = 1.0 - b / a
    if "snr" in want or "flux_err" in want:
        wsum, werr = window_flux(batch, sub)
        err = np.asarray(out["flux_err"], dtype=np.float64) if "flux_err" in out else werr
        flux = np.asarray(out["flux"], dtype=np.float64) if "flux" in out else wsum
        if "flux_err" in want:
            cols["flux_err"] = err
        if "snr" in want:
            with np.errstate(invalid="ignore", divide="ignore"):
                cols["snr"] = np.where(err > 0, flux / err, np.nan)
    # each value is a new array of this call: float64 (n,) ones need no copy
    return {
        k: v
        if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (n,)
        else np.broadcast_to(v, (n,)).astype(np.float64)
        for k, v in cols.items()
    }
