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
* **dead** if ``m - v > k·σ_m`` *and* ``v - b < ρ_d·(m - b)`` with ``ρ_d = 0.5``
  (a pixel far below its neighbours, on a spot core or on the background, that
  keeps less than half of their signal). The ratio test keeps real structure on
  bright beams: speckle and fringes 10-15 % below their neighbours at 20000 ADU
  (``laserbeamsize``'s astigmatic beam: 379 such "dead" pixels in its core with
  σ alone, since gain 1 puts the shot noise at 0.7 %).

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

import threading

import numpy as np

#: neighbour/centre ratio of a pixel-integrated Gaussian, σ = 0.25 px, centred
RHO_MIN = 0.024
#: a dead pixel's signal above the background is below this fraction of its 3×3 median's
DEAD_RATIO = 0.5


_MARK = threading.local()


def _kernels():
    """spotcli.detect._badpix_kernels, imported once through spotcli.jit."""
    global _K
    if _K is None:
        from spotcli import jit

        kk = jit.kernels("spotcli.detect._badpix_kernels")
        jit.announce("hot-pixel detection", kk.run)
        _K = kk
    return _K


_K = None


def _mark(shape) -> np.ndarray:
    """A per-thread (H, W) uint8 array that is all zero between calls (the kernels
    clear what they set before they return)."""
    cache = getattr(_MARK, "arrays", None)
    if cache is None:
        cache = _MARK.arrays = {}
    a = cache.get(shape)
    if a is None:
        if len(cache) > 4:
            cache.clear()
        a = cache[shape] = np.zeros(shape, np.uint8)
    return a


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
    (``--mask``, NaN), which are neither tested nor used as neighbours.

    Only a pixel whose 3×3 leaves the band ``level ± k·σ/2`` can fail the median
    test (spotcli.detect._badpix_kernels): those ~2 % of the frame are judged, in
    the float32 arithmetic of :func:`reference_bad_pixels` (the same mask, bit for
    bit), which still handles the inputs the kernels leave out."""
    from spotcli.detect.components import scratch

    img = np.asarray(img, dtype=np.float64)
    h, w = img.shape
    lvl = np.asarray(level, dtype=np.float32)
    rms2 = np.asarray(rms, dtype=np.float32) ** 2
    floor = k * np.sqrt(rms2)
    g = max(float(gain), 1e-12)

    def usable(a):
        return a.ndim == 0 or a.shape == (h, w)

    if (
        h < 2
        or w < 2
        or h * w >= 1 << 30  # flat indices (×2) in int32
        or not (usable(lvl) and usable(rms2))
        or floor.dtype != np.float32
        or (bad is not None and (bad.dtype != np.bool_ or bad.shape != (h, w)))
        or (lvl.ndim == 0 and not np.isfinite(lvl))
        or (floor.ndim == 0 and not np.isfinite(floor))
    ):
        return reference_bad_pixels(img, level, rms, bad, k, gain)
    K = _kernels()
    img = np.ascontiguousarray(img)
    lvl2 = np.ascontiguousarray(lvl.reshape(1, 1) if lvl.ndim == 0 else lvl)
    rms22 = np.ascontiguousarray(rms2.reshape(1, 1) if rms2.ndim == 0 else rms2)
    floor2 = np.ascontiguousarray(floor.reshape(1, 1) if floor.ndim == 0 else floor)
    bad2 = np.ascontiguousarray(bad) if bad is not None else np.zeros((1, 1), bool)
    mark = _mark((h, 8 * ((w + 7) // 8)))  # rows of whole uint64 words
    f4 = np.float32
    out = np.zeros((h, w), bool)
    nf = K.run(
        img, lvl2, rms22, floor2, bad2, f4(k), f4(g), f4(RHO_MIN), f4(DEAD_RATIO), mark,
        scratch("bp_refv", (h, w), f4), scratch("bp_l1", (h * w,), np.int32), out,
    )  # fmt: skip
    if nf < 0:
        return reference_bad_pixels(img, level, rms, bad, k, gain)
    return out


def reference_bad_pixels(
    img: np.ndarray,
    level,
    rms,
    bad: np.ndarray | None = None,
    k: float = 6.0,
    gain: float = 1.0,
) -> np.ndarray:
    """:func:`find_bad_pixels` with OpenCV and numpy on the whole frame (the
    implementation before issue 10's speed work; the same mask). Used for the inputs
    the sparse kernels leave out: a non-finite level or noise, values beyond float32,
    frames narrower than 2 pixels, a non-float32 ``k``."""
    import cv2

    from spotcli.detect.components import flat_nonzero, kernels, scratch

    K = kernels()
    img = np.asarray(img, dtype=np.float64)
    h, w = img.shape
    lvl = np.asarray(level, dtype=np.float32)
    lvl2 = lvl.astype(np.float64) if lvl.ndim == 2 else np.full((1, 1), float(lvl))
    bad2 = bad if bad is not None else np.zeros((1, 1), bool)
    f4 = np.float32
    filled = K.fill_f32(img, lvl2, bad2, scratch("bp_filled", (h, w), f4))
    g = max(float(gain), 1e-12)
    rms2 = np.asarray(rms, dtype=np.float32) ** 2
    floor = k * np.sqrt(rms2)  # k·σ of the background: a lower bound of both tests

    def at(a, r, c):
        return a[r, c] if np.ndim(a) else np.full(r.shape, float(a), np.float32)

    def nb(ref, r, c, dr, dc):
        # numpy 'reflect' = OpenCV BORDER_REFLECT_101 (an edge pixel is not its own neighbour)
        rr, cc = r + dr, c + dc
        rr = np.where(rr < 0, 1, np.where(rr >= h, h - 2, rr))
        cc = np.where(cc < 0, 1, np.where(cc >= w, w - 2, cc))
        return ref[rr, cc]

    def median3(ref):
        # 3×3 median with numpy's 'reflect' border (OpenCV BORDER_REFLECT_101: an edge
        # pixel is not its own neighbour). medianBlur replicates the border, which only
        # differs on the outermost rows/columns: those are redone from 3-px strips.
        med = cv2.medianBlur(ref, 3, dst=scratch("bp_med", (h, w), f4))
        b101 = cv2.BORDER_REFLECT_101
        med[0] = cv2.medianBlur(cv2.copyMakeBorder(ref[:3], 1, 1, 1, 1, b101), 3)[1, 1:-1]
        med[-1] = cv2.medianBlur(cv2.copyMakeBorder(ref[-3:], 1, 1, 1, 1, b101), 3)[-2, 1:-1]
        col = np.ascontiguousarray(ref[:, :3])
        med[:, 0] = cv2.medianBlur(cv2.copyMakeBorder(col, 1, 1, 1, 1, b101), 3)[1:-1, 1]
        col = np.ascontiguousarray(ref[:, -3:])
        med[:, -1] = cv2.medianBlur(cv2.copyMakeBorder(col, 1, 1, 1, 1, b101), 3)[1:-1, -2]
        return med

    def test(ref):
        # candidates: |value - 3×3 median of ref| > k·σ (OpenCV, float32, no numpy temporaries)
        med = median3(ref)
        diff = cv2.absdiff(filled, med, dst=scratch("bp_diff", (h, w), f4))
        r, c = np.divmod(
            flat_nonzero(np.greater(diff, floor, out=scratch("bp_cand", (h, w), bool))), w
        )
        m = med[r, c]
        if r.size == 0:
            return r, c, np.zeros(0, bool), m
        v = filled[r, c]
        lv, s2 = at(lvl, r, c), at(rms2, r, c)
        ex_v = v - lv
        sig_v = np.sqrt(s2 + np.maximum(ex_v, 0) / g)
        sig_m = np.sqrt(s2 + np.maximum(m - lv, 0) / g)
        mean_h = 0.5 * (nb(ref, r, c, 0, -1) + nb(ref, r, c, 0, 1))
        mean_v = 0.5 * (nb(ref, r, c, -1, 0) + nb(ref, r, c, 1, 0))
        mean2 = np.minimum(mean_h, mean_v) - lv
        nbmax = np.max(
            [nb(ref, r, c, dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc], axis=0
        )
        hot = (v - m > k * sig_v) & (mean2 < RHO_MIN * ex_v - 0.5 * np.sqrt(s2))
        hot &= v >= nbmax  # a spike is the maximum of its 3×3 (not a spot's shoulder)
        # a dead pixel keeps less than DEAD_RATIO of its neighbours' signal: speckle and
        # fringes in a beam (10-15 % dips, far more than shot noise with gain 1) stay
        dead = (m - v > k * sig_m) & (v - lv < DEAD_RATIO * (m - lv))
        return r, c, hot | dead, m

    def as_mask(r, c, flag):
        r, c = r[flag], c[flag]
        ok = np.isfinite(img[r, c].astype(np.float32))  # NaN/--mask pixels are not tested
        if bad is not None:
            ok &= ~bad[r, c]
        out = np.zeros((h, w), bool)
        out[r[ok], c[ok]] = True
        return out

    # Two passes: the second judges every pixel against neighbours cleaned of the
    # first pass's outliers, so a hot pixel next to a spot's core does not make the
    # core's pixels look like outliers (3 % bad pixels: 2x fewer spot pixels lost).
    r1, c1, f1, m1 = test(filled)
    if not f1.any():
        return as_mask(r1, c1, f1)
    ref = filled.copy()
    ref[r1[f1], c1[f1]] = m1[f1]
    r2, c2, f2, _ = test(ref)
    return as_mask(r2, c2, f2)
