"""ISO 11146 beam centre and D4σ diameters (second moments), vectorised over the batch.

ISO 11146-1:2021 §3 (eq. 1-5: first and second moments; eq. 14-20: beam
widths along the principal axes, azimuth φ, ellipticity) with the integration
procedure of ISO 11146-2 §7.2 / ISO/TR 11146-3 §3.4: the moments are computed
over a rectangle aligned with the principal axes and 3 beam widths on a side,
centred on the centroid; centroid, widths and rectangle are iterated until they
no longer change. The background is the mean of the un-illuminated pixels
(ISO/TR 11146-3 §3.4.2, eq. 59: pixels below ``mean + nT·std`` of the corner
regions), or the corners' mean, or detection's estimate.

Coordinates are frame coordinates in the package convention (0-based, pixel
centres on integers, x = column, y = row); ``phi`` is the azimuth of the major
axis in degrees from +x toward +y, in (-90, 90].

Interpretations (not fixed by the standard):

* The "image" of the standard is the spot's cutout. ``--window auto`` cuts
  the detected bounding box × 6 + margin (``window_scale = 6``, clipped by the
  frame): the integration area is 3 diameters and the background needs pixels
  beyond it. With × 3 the cutout's corners sit in the wings of real beams and
  the D4σ came out up to 35 % above laserbeamsize on the whole frame (t-348mm);
  with × 6 the single-beam frames of ../shared/data/real/laserbeamsize agree to
  < 0.05 px and < 0.3 %. The corners are those of the cutout's valid region,
  each ``corner_fraction`` of the side but at least 3 px.
* Pixels of other detections in the window (``others=auto``, default): another
  detection whose flux in the window exceeds 10 % of the spot's own footprint
  flux is a separate spot (a Shack-Hartmann neighbour, a star) and is left out;
  fainter ones are kept, as the standard integrates everything in the area. On
  the nine laserbeamsize frames the other detections are fringes, streak
  pieces and hot-pixel clusters of < 1.1 % of the beam's flux, so ``auto``
  equals ``include`` there (measured); ``include`` keeps all (the standard
  verbatim), ``exclude`` drops all. Pixels outside the frame stay out of every
  sum; masked pixels inside it (``--mask``, hot pixels) are interpolated from
  their neighbours.
* The first estimate uses the background-subtracted image with pixels below
  ``nT·σ`` set to 0 (as laserbeamsize does); the iterations keep negative
  values (ISO 11146-3: the noise must average out).
* Converged when centre and both diameters change by less than ``tol × d_major``
  (0.3 %: about laserbeamsize's 1 px on a 350 px beam, and scale-free for small
  spots); after ``max_iter`` rounds, or a round whose moments are invalid
  (negative weights won), the last valid values are kept and ``NOT_CONVERGED`` set.
  Measured: on t-hene (a nearly round beam whose 3-diameter area is taller than
  the frame) the iteration never settles but cycles with period 4 through
  azimuths 12°, 80°, −22°, −80° (D4σ 306-373 px); laserbeamsize's published
  368.7 / 346.5 px is its 24th round (its ``max_iter = 25``), hence the same
  default cap here, and the row is flagged ``NOT_CONVERGED``.
* ``CLIPPED`` is also set when the integration area reaches past the cutout's
  valid pixels (the frame edge, or a window too small for 3 diameters).
* ISO's ellipticity is ``d_minor / d_major`` (1 = round). The table's
  ``ellipticity`` column keeps its one meaning for every method, SExtractor's
  ``1 − b/a`` (:mod:`spotcli.columns`), computed here from ``a``, ``b`` = d/4
  (the principal-axis σ): ISO's value is ``1 − ellipticity``. ``theta`` = ``phi``.
"""

from __future__ import annotations

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag


def _moments(w, xs, ys):
    """Σw, centroid and central second moments of weights ``w`` (n, h, w).

    ``xs`` (w,), ``ys`` (h,) are the pixel-centre coordinates (ISO 11146-1 eq. 1-5).
    """
    p = w.sum(axis=(1, 2))
    wx = w.sum(axis=1)  # (n, w)
    wy = w.sum(axis=2)  # (n, h)
    with np.errstate(invalid="ignore", divide="ignore"):
        xc = wx @ xs / p
        yc = wy @ ys / p
        dx = xs[None, :] - xc[:, None]
        dy = ys[None, :] - yc[:, None]
        sxx = (wx * dx * dx).sum(axis=1) / p
        syy = (wy * dy * dy).sum(axis=1) / p
        sxy = np.einsum("nr,nrc,nc->n", dy, w, dx) / p
    return p, xc, yc, sxx, syy, sxy


def _widths(sxx, syy, sxy):
    """D4σ diameters along the principal axes and the azimuth (ISO 11146-1 eq. 15-20).

    ``d = 2√2 (σx² + σy² ± √((σx² − σy²)² + 4σxy²))^½``, ``φ = ½ atan2(2σxy, σx² − σy²)``
    (the major axis; radians from +x toward +y). NaN where a variance is not positive.
    """
    with np.errstate(invalid="ignore"):
        disc = np.sqrt((sxx - syy) ** 2 + 4.0 * sxy**2)
        s = sxx + syy
        dmaj = 2.0 * np.sqrt(2.0) * np.sqrt(np.where(s + disc > 0, s + disc, np.nan))
        dmin = 2.0 * np.sqrt(2.0) * np.sqrt(np.where(s - disc > 0, s - disc, np.nan))
    phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return dmaj, dmin, phi


def _area(xs, ys, xc, yc, dmaj, dmin, phi, k, shape):
    """(n, h, w) bool: pixel centres inside the integration area of ``k`` diameters
    (a rectangle along the principal axes, ISO 11146-2 §7.2, or an ellipse)."""
    c = np.cos(phi)[:, None, None]
    s = np.sin(phi)[:, None, None]
    dx = xs[None, None, :] - xc[:, None, None]
    dy = ys[None, :, None] - yc[:, None, None]
    u = dx * c + dy * s  # along the major axis
    v = -dx * s + dy * c  # along the minor axis
    hu = (0.5 * k * dmaj)[:, None, None]
    hv = (0.5 * k * dmin)[:, None, None]
    if shape == "ellipse":
        return (u / hu) ** 2 + (v / hv) ** 2 <= 1.0
    return (np.abs(u) <= hu) & (np.abs(v) <= hv)


def _corners(valid, fraction):
    """(n, h, w) bool: the four corner rectangles of each cutout's valid bounding box,
    ``fraction`` of each side (at least 3 px), valid pixels only."""
    n, h, w = valid.shape
    rows = valid.any(axis=2)
    cols = valid.any(axis=1)
    r = np.arange(h)
    c = np.arange(w)
    r0 = np.where(rows.any(axis=1), rows.argmax(axis=1), 0)
    r1 = np.where(rows.any(axis=1), h - rows[:, ::-1].argmax(axis=1), 0)
    c0 = np.where(cols.any(axis=1), cols.argmax(axis=1), 0)
    c1 = np.where(cols.any(axis=1), w - cols[:, ::-1].argmax(axis=1), 0)
    nr = np.maximum((fraction * (r1 - r0)).astype(np.int64), 3)[:, None]
    nc = np.maximum((fraction * (c1 - c0)).astype(np.int64), 3)[:, None]
    in_r = ((r >= r0[:, None]) & (r < r0[:, None] + nr)) | (
        (r >= r1[:, None] - nr) & (r < r1[:, None])
    )
    in_c = ((c >= c0[:, None]) & (c < c0[:, None] + nc)) | (
        (c >= c1[:, None] - nc) & (c < c1[:, None])
    )
    return in_r[:, :, None] & in_c[:, None, :] & valid


def _fill_bad(data, mask, rounds: int = 8):
    """Masked pixels inside the frame replaced by the mean of their valid 3×3
    neighbours, grown inwards for holes. Interpretation: defective pixels are
    interpolated, not dropped, since a dropped pixel inside the beam biases the
    moments (dropping the 307 pixels detection masks in the astigmatic beam's core
    moved D4σ by +1.9 / +3.5 %; filled, the result is within 0.3 % of laserbeamsize).

    A masked pixel is "inside the frame" when its row and its column both hold
    valid pixels (pixels beyond the frame edge fill whole rows or columns of the
    cutout); those stay masked. Returns ``(data, valid)`` copies.
    """
    from scipy.ndimage import uniform_filter

    valid = mask.copy()
    hole = ~mask & mask.any(axis=2, keepdims=True) & mask.any(axis=1, keepdims=True)
    if not hole.any():
        return data, valid
    d = np.where(mask, data, 0.0)
    for _ in range(rounds):
        s = uniform_filter(d, size=(1, 3, 3), mode="constant")
        c = uniform_filter(valid.astype(np.float64), size=(1, 3, 3), mode="constant")
        fill = hole & ~valid & (c > 1e-9)
        if not fill.any():
            break
        d = np.where(fill, s / np.where(c > 1e-9, c, 1.0), d)
        valid = valid | fill
    return d, valid


def _crop(batch):
    """The batch cut to the bounding box of its valid pixels (a beam's 6×bbox window
    reaches far outside the frame: t-hene's is 3449² px for a 1280×960 frame)."""
    from dataclasses import replace

    rows = batch.mask.any(axis=(0, 2))
    cols = batch.mask.any(axis=(0, 1))
    if not rows.any():
        return batch
    r0, r1 = rows.argmax(), len(rows) - rows[::-1].argmax()
    c0, c1 = cols.argmax(), len(cols) - cols[::-1].argmax()
    h, w = batch.shape
    if (r1 - r0) * (c1 - c0) > 0.75 * h * w:
        return batch

    def cut(a):
        return None if a is None else a[:, r0:r1, c0:c1]

    return replace(
        batch,
        data=cut(batch.data),
        mask=cut(batch.mask),
        x0=batch.x0 + c0,
        y0=batch.y0 + r0,
        footprint=cut(batch.footprint),
        others=cut(batch.others),
        neighbors=None if batch.neighbors is None else batch.neighbors - [c0, r0],
    )


#: ``others=auto``: another detection is a separate spot (dropped) when its flux in
#: the window exceeds this fraction of the spot's own footprint flux
OTHERS_FRACTION = 0.1


def _bright_others(batch, data, fraction):
    """(n, h, w) bool: pixels of the other detections in each window whose flux
    (background-subtracted, positive part) exceeds ``fraction`` of the spot's own
    footprint flux. Each other detection is a connected group of ``batch.others``
    pixels (8-connected within a window, never across windows)."""
    from scipy import ndimage

    oth = batch.others & batch.mask
    if fraction <= 0 or not oth.any():
        return oth
    st = np.zeros((3, 3, 3), dtype=bool)
    st[1] = True
    lab, n = ndimage.label(oth, structure=st)
    if n == 0:
        return oth
    pos = np.clip(data - batch.background[:, None, None], 0.0, None)
    if batch.footprint is not None:
        own = np.where(batch.footprint & batch.mask, pos, 0.0).sum(axis=(1, 2))
    else:
        own = np.where(batch.mask & ~oth, pos, 0.0).sum(axis=(1, 2))
    ids = np.arange(1, n + 1)
    flux = ndimage.sum(pos, lab, ids)
    spot = np.broadcast_to(np.arange(batch.n)[:, None, None], lab.shape)
    which = ndimage.minimum(spot, lab, ids).astype(np.int64)
    drop = np.concatenate([[False], flux > fraction * own[which]])
    return drop[lab]


def _background(batch, valid, method, fraction, nt, d):
    """Per-spot background level and noise σ (ISO/TR 11146-3 §3.4.2)."""
    if method == "detect":
        return batch.background.copy(), batch.noise.copy()
    cm = _corners(valid, fraction)
    cnt = cm.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cm, d, 0.0).sum(axis=(1, 2)) / cnt
        var = np.where(cm, (d - mean[:, None, None]) ** 2, 0.0).sum(axis=(1, 2)) / cnt
        std = np.sqrt(var)
        if method == "iso":
            # eq. 59: the un-illuminated pixels are those below mean + nT·std of the corners
            dark = valid & (d <= (mean + nt * std)[:, None, None])
            cd = dark.sum(axis=(1, 2))
            m2 = np.where(dark, d, 0.0).sum(axis=(1, 2)) / cd
            v2 = np.where(dark, (d - m2[:, None, None]) ** 2, 0.0).sum(axis=(1, 2)) / cd
            mean, std = np.where(cd > 0, m2, mean), np.where(cd > 0, np.sqrt(v2), std)
    # too few corner pixels (tiny or mostly masked cutouts): detection's estimate
    few = cnt < 4
    return np.where(few, batch.background, mean), np.where(few, batch.noise, std)


@register(
    "iso11146",
    summary="ISO 11146 beam centre and D4σ diameters (iterated 3-diameter area)",
    paper="ISO 11146-1:2021 eq. 1-20, ISO 11146-2 §7.2, ISO/TR 11146-3 §3.4",
    equation="x = Σ E·x / Σ E over a rectangle of 3 d_σ; d_σ = 2√2 (σx²+σy² ± √((σx²−σy²)²+4σxy²))^½",
    params=(
        Param(
            "background",
            "iso",
            "background: iso (un-illuminated pixels), corners, detect",
            str,
            ("iso", "corners", "detect"),
        ),
        Param(
            "area",
            "rect",
            "integration area: rect (ISO 11146-2) or ellipse",
            str,
            ("rect", "ellipse"),
        ),
        Param("k", 3.0, "integration area size in beam diameters (ISO: 3)", low=0, low_open=True),
        Param(
            "others",
            "auto",
            "pixels of other detections in the window: auto (drop those with > 10 % of the"
            " spot's flux), include (ISO: everything), exclude (all)",
            str,
            ("auto", "include", "exclude"),
        ),
        Param("nT", 3.0, "un-illuminated threshold in corner noise σ (ISO/TR 11146-3: 2-4)", low=0),
        Param(
            "corner_fraction",
            0.035,
            "corner size as a fraction of the cutout side (2-5 %)",
            low=0,
            high=0.25,
            low_open=True,
        ),
        Param(
            "tol",
            0.003,
            "convergence: centre and diameters change by < tol × d_major",
            low=0,
            low_open=True,
        ),
        Param(
            "max_iter", 24, "rounds cap (laserbeamsize: 24 after its first estimate)", int, low=1
        ),
    ),
    window_scale=6.0,
    # ISO 11146 subtracts its own background and uses every pixel (as laserbeamsize,
    # the reference): no mesh background, no hot-pixel masking unless asked for
    settings={"background": "global", "hot_pixels": False},
)
def iso11146(
    batch,
    background="iso",
    area="rect",
    k=3.0,
    others="auto",
    nT=3.0,
    corner_fraction=0.035,
    tol=0.003,
    max_iter=24,
):
    """ISO 11146 second-moment centre, D4σ diameters, azimuth and ellipticity.

    All spots iterate together (one masked array operation per round over the
    batch); each stops when its centre and diameters change by less than ``tol``.
    """
    if not k > 0:
        raise ValueError(f"parameter 'k' must be > 0, got {k}")
    if not 0 < corner_fraction <= 0.25:
        raise ValueError(f"parameter 'corner_fraction' must be in (0, 0.25], got {corner_fraction}")
    if not nT >= 0:
        raise ValueError(f"parameter 'nT' must be >= 0, got {nT}")
    if max_iter < 1:
        raise ValueError(f"parameter 'max_iter' must be >= 1, got {max_iter}")
    batch = _crop(batch)
    n = batch.n
    h, w = batch.shape
    xs = np.arange(w, dtype=np.float64)
    ys = np.arange(h, dtype=np.float64)
    data, valid = _fill_bad(batch.data, batch.mask)
    if batch.others is not None and others != "include":
        valid &= ~_bright_others(batch, data, 0.0 if others == "exclude" else OTHERS_FRACTION)
    bg, sig = _background(batch, valid, background, corner_fraction, nT, data)
    e = np.where(valid, data - bg[:, None, None], 0.0)
    # first estimate: pixels within nT·σ of the background set to 0
    e0 = np.where(e >= (nT * sig)[:, None, None], e, 0.0)
    p, xc, yc, sxx, syy, sxy = _moments(e0, xs, ys)
    dmaj, dmin, phi = _widths(sxx, syy, sxy)
    ok = (p > 0) & np.isfinite(dmaj) & np.isfinite(dmin)
    active = ok.copy()
    iters = np.zeros(n, dtype=np.int64)
    stuck = np.zeros(n, dtype=bool)
    inside = np.ones((n, h, w), dtype=bool)
    for _ in range(max_iter):
        if not active.any():
            break
        a = np.flatnonzero(active)
        ins = _area(xs, ys, xc[a], yc[a], dmaj[a], dmin[a], phi[a], k, area)
        inside[a] = ins
        p_a, xc_a, yc_a, sxx_a, syy_a, sxy_a = _moments(np.where(ins, e[a], 0.0), xs, ys)
        dmaj_a, dmin_a, phi_a = _widths(sxx_a, syy_a, sxy_a)
        good = (p_a > 0) & np.isfinite(dmaj_a) & np.isfinite(dmin_a)
        change = np.fmax.reduce(
            [
                np.abs(xc_a - xc[a]),
                np.abs(yc_a - yc[a]),
                np.abs(dmaj_a - dmaj[a]),
                np.abs(dmin_a - dmin[a]),
            ]
        )
        iters[a] += good
        # a round whose moments are not valid (negative weights won): keep the last
        # estimate, stop this spot, flag NOT_CONVERGED
        stuck[a[~good]] = True
        g = a[good]
        p[g], xc[g], yc[g] = p_a[good], xc_a[good], yc_a[good]
        dmaj[g], dmin[g], phi[g] = dmaj_a[good], dmin_a[good], phi_a[good]
        active[a] = good & ~(change < tol * dmaj_a)
    flag = np.where(ok, 0, int(Flag.FAILED)) | np.where(
        (active | stuck) & ok, int(Flag.NOT_CONVERGED), 0
    )
    # the integration area reaches past the valid pixels of the cutout
    full = _area(
        xs,
        ys,
        np.nan_to_num(xc),
        np.nan_to_num(yc),
        np.nan_to_num(dmaj),
        np.nan_to_num(dmin),
        phi,
        k,
        area,
    )
    beyond = _area_beyond(xc, yc, dmaj, dmin, phi, k, area, h, w) | (full & ~batch.mask).any(
        axis=(1, 2)
    )
    flag |= np.where(ok & beyond, int(Flag.CLIPPED), 0)
    phi_deg = np.degrees(phi)
    phi_deg = np.where(phi_deg <= -90.0, phi_deg + 180.0, phi_deg)
    nan = np.where(ok, 1.0, np.nan)
    return {
        "x": (xc + batch.x0) * nan,
        "y": (yc + batch.y0) * nan,
        "flag": flag,
        "flux": p * nan,
        "d_major": dmaj * nan,
        "d_minor": dmin * nan,
        "phi": phi_deg * nan,
        "a": dmaj / 4.0 * nan,
        "b": dmin / 4.0 * nan,
        "theta": phi_deg * nan,
        "background_iso": bg,
        "iterations": iters,
    }


def _area_beyond(xc, yc, dmaj, dmin, phi, k, area, h, w):
    """(n,) bool: the integration area's bounding box leaves the cutout."""
    c, s = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    hu, hv = 0.5 * k * dmaj, 0.5 * k * dmin
    if area == "ellipse":
        ex = np.sqrt((hu * c) ** 2 + (hv * s) ** 2)
        ey = np.sqrt((hu * s) ** 2 + (hv * c) ** 2)
    else:
        ex, ey = hu * c + hv * s, hu * s + hv * c
    with np.errstate(invalid="ignore"):
        return (xc - ex < -0.5) | (xc + ex > w - 0.5) | (yc - ey < -0.5) | (yc + ey > h - 0.5)
