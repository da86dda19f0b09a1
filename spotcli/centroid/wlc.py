"""Two-pass windowed centroid for weak light ``wlc`` (paper 002, Gao et al. 2020, §2).

A full-frame CG under a dark level ``μ`` is pulled towards the frame centre by
``Δ = nμ/(nμ + N_s)·Δx0`` (eq. 6) and fluctuates ``∝ n`` (eq. 19); a small window
around the spot cures both. The paper's three steps:

1. Peak pixel ``(x1, y1)`` of value ``m``; the pixel whose value is nearest
   ``m/2`` is ``(x2, y2)``; ``r`` is their distance. The window is the square of
   side ``4r`` centred on the peak.
2. CG in that window → ``(x_measure, y_measure)``.
3. Re-centre the window on the nearest integer pixel of that CG and compute the
   CG again (``passes=3`` repeats step 3 once more; the paper says it adds little).

:func:`wlc_frame` runs this on a whole frame (no connected-component cutout);
the registered ``wlc`` method runs it inside each cutout of a batch.

Interpretations of the paper (also in docs/seeds.md):

* Side ``4r`` → half-width ``h = round(2r)`` pixels, window ``(2h+1)²`` (a spot with
  ``r ≈ 3.6`` px gives the paper's ``n ≈ 15 × 15``); at least 3 × 3.
* ``halfmax="background"`` (default) takes "nearest m/2" as half of the peak
  *above the background/dark level* ``b``: target ``b + (m - b)/2``;
  ``halfmax="raw"`` is the literal ``m/2``. In the paper's regime (peak ≫ dark
  level) both pick the same pixel; with a dark level above half the peak the
  literal reading picks a random background pixel.
* The CG weights are the raw pixel values, dark level included, as in eq. 1-6.
  ``subtract=True`` (beyond the paper) subtracts ``b`` first, which removes the
  residual fixed offset of eq. 6 inside the window.
* A window that leaves the frame/cutout or contains masked pixels is a failure
  ("window off the frame"): NaN + FAILED. So is a frame/cutout with no valid
  pixel or a non-positive window sum.

Extras: ``r``, ``half`` (window half-width), ``x1``/``y1`` (first-pass CG), ``flux``.
"""

from __future__ import annotations

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag


def _window_cg(v, valid, cx, cy, half, xx, yy):
    """CG of ``v`` in the square ``|x - cx| <= half, |y - cy| <= half`` (integer centres)."""
    n, h, w = v.shape
    inside = (cx - half >= 0) & (cx + half <= w - 1) & (cy - half >= 0) & (cy + half <= h - 1)
    win = (np.abs(xx[None] - cx[:, None, None]) <= half[:, None, None]) & (
        np.abs(yy[None] - cy[:, None, None]) <= half[:, None, None]
    )
    clean = inside & ~(win & ~valid).any(axis=(1, 2))
    wv = np.where(win & valid, v, 0.0)
    s = wv.sum(axis=(1, 2))
    ok = clean & (s > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = (wv.sum(axis=1) @ np.arange(w, dtype=np.float64)) / s
        y = (wv.sum(axis=2) @ np.arange(h, dtype=np.float64)) / s
    return np.where(ok, x, np.nan), np.where(ok, y, np.nan), s, ok


def _window_err(var, valid, cx, cy, half, x, y, s, xx, yy):
    """Linear-propagation 1-sigma error of :func:`_window_cg` (window held fixed)."""
    win = (np.abs(xx[None] - cx[:, None, None]) <= half[:, None, None]) & (
        np.abs(yy[None] - cy[:, None, None]) <= half[:, None, None]
    )
    g = np.where(win & valid, var, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ex = np.sqrt((g * (xx[None] - x[:, None, None]) ** 2).sum(axis=(1, 2))) / s
        ey = np.sqrt((g * (yy[None] - y[:, None, None]) ** 2).sum(axis=(1, 2))) / s
    return ex, ey


def wlc_core(data, mask, background, passes=2, halfmax="background", subtract=False, var=None):
    """Vectorised paper-002 steps on (n, h, w) arrays; coordinates local to each array.

    Returns a dict of (n,) arrays: ``x, y, ok, r, half, x1, y1, flux``; with a
    per-pixel variance ``var`` (n, h, w) also ``err_x, err_y`` (last pass).
    """
    if passes not in (2, 3):
        raise ValueError(f"parameter 'passes' must be 2 or 3, got {passes}")
    if halfmax not in ("background", "raw"):
        raise ValueError(f"parameter 'halfmax' must be 'background' or 'raw', got '{halfmax}'")
    d = np.asarray(data, dtype=np.float64)
    valid = np.broadcast_to(np.asarray(mask, dtype=bool), d.shape) & np.isfinite(d)
    n, h, w = d.shape
    b = np.broadcast_to(np.asarray(background, dtype=np.float64), (n,))
    v = np.where(valid, d - b[:, None, None] if subtract else d, 0.0)
    flat = np.where(valid, d, -np.inf).reshape(n, -1)
    kp = flat.argmax(axis=1)
    m = flat[np.arange(n), kp]
    any_valid = valid.reshape(n, -1).any(axis=1)
    target = m / 2.0 if halfmax == "raw" else b + (m - b) / 2.0
    dist = np.abs(np.where(valid, d, np.inf).reshape(n, -1) - target[:, None])
    dist[np.arange(n), kp] = np.inf  # the half-level pixel is another pixel than the peak
    k2 = dist.argmin(axis=1)
    py, px = np.divmod(kp, w)
    qy, qx = np.divmod(k2, w)
    r = np.hypot(px - qx, py - qy).astype(np.float64)
    half = np.maximum(np.rint(2.0 * r), 1).astype(np.int64)
    yy, xx = np.mgrid[0:h, 0:w]
    x1, y1, _, ok1 = _window_cg(v, valid, px, py, half, xx, yy)
    ok = any_valid & ok1 & np.isfinite(m)
    x, y = x1, y1
    s = np.zeros(n)
    cx = cy = np.zeros(n, np.int64)
    for _ in range(passes - 1):
        cx = np.where(ok, np.rint(np.nan_to_num(x)), 0).astype(np.int64)
        cy = np.where(ok, np.rint(np.nan_to_num(y)), 0).astype(np.int64)
        x, y, s, okp = _window_cg(v, valid, cx, cy, half, xx, yy)
        ok &= okp
    extra = {}
    if var is not None:
        ex, ey = _window_err(var, valid, cx, cy, half, x, y, s, xx, yy)
        extra = {"err_x": np.where(ok, ex, np.nan), "err_y": np.where(ok, ey, np.nan)}
    return {
        "x": np.where(ok, x, np.nan),
        "y": np.where(ok, y, np.nan),
        "ok": ok,
        "r": r,
        "half": half,
        "x1": x1,
        "y1": y1,
        "flux": s,
        **extra,
    }


def wlc_frame(image, background=None, mask=None, passes=2, halfmax="background", subtract=False):
    """Paper 002 on a whole frame: ``(x, y, info)`` in frame pixels (NaN on failure).

    ``background`` is the dark level ``b`` for ``halfmax="background"`` and
    ``subtract=True``; default: the frame median. ``info`` holds ``r``, ``half``,
    the first-pass centroid ``x1, y1``, ``flux``, ``ok`` and ``background``.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D, got shape {img.shape}")
    m = np.isfinite(img) if mask is None else (np.asarray(mask, dtype=bool) & np.isfinite(img))
    if background is None:
        background = float(np.median(img[m])) if m.any() else 0.0
    out = wlc_core(img[None], m[None], background, passes, halfmax, subtract)
    info = {k: (v[0].item() if np.ndim(v) else v) for k, v in out.items() if k not in ("x", "y")}
    info["background"] = float(background)
    return float(out["x"][0]), float(out["y"][0]), info


@register(
    "wlc",
    summary="Weak-light two-pass windowed CG: 4r window on the peak, re-centred",
    paper="paper 002 (Gao et al. 2020) §2",
    equation="side 4r (r: peak to nearest-m/2 pixel); CG eq. 1 twice",
    params=(
        Param("passes", 2, "CG passes (2 = the paper's steps 2-3; 3 repeats step 3)", int, (2, 3)),
        Param(
            "halfmax",
            "background",
            "half level: above background, or literal m/2",
            str,
            ("background", "raw"),
        ),
        Param("subtract", False, "subtract the background before the CG (beyond the paper)", bool),
    ),
)
def wlc(batch, passes=2, halfmax="background", subtract=False):
    """Paper-002 windowed centroid inside each cutout; see the module docstring.

    ``err_x``/``err_y``: linear propagation of the last-pass CG (raw or subtracted
    weights, window held fixed), per-pixel variance from ``pixel_variance``.
    Matches the scatter at >= 3e3 e⁻; at 1e3 e⁻ (σ 1.2 px) window-size jumps give
    outliers it does not describe (err/std 0.39, err/robust-sd 0.89).
    """
    from spotcli.model import pixel_variance

    out = wlc_core(
        batch.data, batch.mask, batch.background, passes, halfmax, subtract, pixel_variance(batch)
    )
    ok = out["ok"]
    return {
        "x": out["x"] + batch.x0,
        "y": out["y"] + batch.y0,
        "flag": np.where(ok, 0, int(Flag.FAILED)),
        "r": out["r"],
        "half": out["half"],
        "x1": out["x1"] + batch.x0,
        "y1": out["y1"] + batch.y0,
        "flux": out["flux"],
        "err_x": out["err_x"],
        "err_y": out["err_y"],
    }
