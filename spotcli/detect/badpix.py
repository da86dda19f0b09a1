"""Hot pixels, dead pixels and cosmic-ray hits: single-pixel outliers against
their 3×3 neighbourhood.

A pixel ``v`` with 3×3 median ``m`` (centre included), local background ``b``
and background noise ``σ`` is

* **hot** if it is the maximum of its 3×3, ``v - m > k·σ_v`` *and* along the row or the column its two
  neighbours are too faint for an optical spot: ``mean2 - b < ρ·(v - b) - σ/2``,
  where ``ρ = 0.024`` is the neighbour-to-centre ratio of a pixel-integrated
  Gaussian of σ = 0.25 px centred on the pixel (a σ = 0.3 px spot gives 0.053,
  σ = 0.5 px 0.23), so an undersampled spot whose light is mostly in one pixel
  keeps its pixel, while a row of hot pixels (camera metadata in row 0) or a
  one-pixel-wide cosmic-ray track is still caught;
* **dead** if ``m - v > k·σ_m`` (a pixel far below its neighbours; on a spot
  core or on the background).

``σ_v² = σ² + max(v - b, 0)/gain`` and ``σ_m² = σ² + max(m - b, 0)/gain``
include the shot noise of the camera model (gain = e⁻/ADU, default 1: an
over-estimate for ADU ≫ e⁻, i.e. conservative). Measured (64 spots centred
on pixels, 1500-30000 e⁻): no σ = 0.3-0.5 px spot loses its core pixel (3 of 64
at 500 e⁻, σ 0.3); at σ = 0.25 px, the design limit, about half do (the spots
are still detected from their neighbours; use ``--no-hot-pixels`` for such
data). Two passes: the second
judges every pixel against neighbours cleaned of the first pass's outliers (a
hot pixel beside a spot core made core pixels look dead: with 3 % bad pixels
iwcog lost 2.3× its clean accuracy, 1.09× after). ``k`` is ``--hot-sigma``
(default 6). Interpretation of issue 8 item 5: the 3×3 median test with an
explicit "is it sharper than any optical spot" guard; astroscrappy's
L.A.Cosmic is not a dependency (it also targets multi-pixel cosmic-ray tracks,
which the median test leaves to detection's area and shape cuts).
"""

from __future__ import annotations

import numpy as np

#: neighbour/centre ratio of a pixel-integrated Gaussian, σ = 0.25 px, centred
RHO_MIN = 0.024


def find_bad_pixels(
    img: np.ndarray,
    level,
    rms,
    bad: np.ndarray | None = None,
    k: float = 6.0,
    gain: float = 1.0,
) -> np.ndarray:
    """(H, W) bool: hot/dead single-pixel outliers (see module docstring).
    ``level``/``rms``: background scalar or map; ``bad``: pixels already known bad
    (``--mask``, NaN), which are neither tested nor used as neighbours."""
    import cv2

    a = np.asarray(img, dtype=np.float32)
    valid = np.isfinite(a) if bad is None else np.isfinite(a) & ~bad
    lvl = np.asarray(level, dtype=np.float32)
    filled = np.where(valid, a, lvl).astype(np.float32)
    g = max(float(gain), 1e-12)
    rms2 = np.asarray(rms, dtype=np.float32) ** 2
    ex_v = filled - lvl
    sig_v = np.sqrt(rms2 + np.maximum(ex_v, 0) / g)
    kh = np.array([[0.5, 0.0, 0.5]], np.float32)
    ring = np.ones((3, 3), np.uint8)
    ring[1, 1] = 0

    def test(ref):
        # numpy 'reflect' = OpenCV BORDER_REFLECT_101 (an edge pixel is not its own neighbour)
        med = cv2.medianBlur(np.pad(ref, 1, mode="reflect"), 3)[1:-1, 1:-1]
        sig_m = np.sqrt(rms2 + np.maximum(med - lvl, 0) / g)
        mean_h = cv2.filter2D(ref, cv2.CV_32F, kh, borderType=cv2.BORDER_REFLECT_101)
        mean_v = cv2.filter2D(ref, cv2.CV_32F, kh.T, borderType=cv2.BORDER_REFLECT_101)
        mean2 = np.minimum(mean_h, mean_v) - lvl
        nbmax = cv2.dilate(ref, ring, borderType=cv2.BORDER_REFLECT_101)
        hot = (filled - med > k * sig_v) & (mean2 < RHO_MIN * ex_v - 0.5 * np.sqrt(rms2))
        hot &= filled >= nbmax  # a spike is the maximum of its 3×3 (not a spot's shoulder)
        dead = med - filled > k * sig_m
        return hot | dead, med

    # Two passes: the second judges every pixel against neighbours cleaned of the
    # first pass's outliers, so a hot pixel next to a spot's core does not make the
    # core's pixels look like outliers (3 % bad pixels: 2x fewer spot pixels lost).
    bad1, med1 = test(filled)
    if not bad1.any():
        return bad1 & valid
    bad2, _ = test(np.where(bad1, med1, filled).astype(np.float32))
    return bad2 & valid
