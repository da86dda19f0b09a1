"""Background level and noise of a frame: an estimate that does not collapse.

The estimator (one code path for the global value and for every mesh box):

1. **Quantisation.** If the finite pixel values are integer multiples of a
   step ``q`` (8/12/16-bit data, BSCALE FITS, 12-bit data in the high bits of
   16), each run of equal values in the sorted sample is spread evenly over
   its bin ``[v - q/2, v + q/2]``. This is the empirical CDF interpolated
   inside the bins, so quantiles are continuous even when the noise is below
   1 ADU, and the spread includes the ``q²/12`` quantisation variance
   (Sheppard's correction, added rather than removed: it *is* pixel noise).
2. **Clipping.** If the lowest value holds more pixels than the next one (and
   > 1 % of the sample), the distribution is taken as clipped there (black
   level 0, negative noise cut to 0); likewise the highest value (saturation,
   > 0.1 %). Quantiles are then only read above the clipped fraction.
3. **Quantile pair.** ``σ = (Q(p2) - Q(p1)) / (z2 - z1)`` and
   ``level = Q(p1) - σ·z1`` for a Gaussian, with ``z = Φ⁻¹(p)``. Unclipped:
   ``p1 = Φ(-1), p2 = Φ(1)`` (σ = (P84.13 - P15.87)/2, level = their mean;
   sources are mostly removed by step 4). Clipped below at fraction ``f``:
   ``p1 = f + 0.02``, ``z2 = max(z1 + 1, 1)`` (the un-clipped side: about
   P84.13 - P50 when half the pixels are clipped).
4. **Clipping of sources.** The first round reads the one-sigma interval low in
   the distribution (``[P6.7, P30.9]`` unclipped), which survives sources
   covering up to about half the pixels (a laser beam); three more rounds use
   the pair of step 3 with pixels outside ``level ± 3σ`` removed (sources, hot
   and dead pixels).
5. **Sub-step noise.** Unclipped quantised data with σ < 2q: the clipped
   standard deviation of the quantised values (σ² + q²/12, Sheppard), as the
   in-bin interpolation is off by up to ±13 % there.
6. **Fallbacks.** A sample that is clipped on both sides or has < 16 pixels
   gives the clipped standard deviation; σ is floored at ``q/√12`` for
   quantised data. Only a frame whose finite pixels are all equal has σ = 0
   (the caller skips it by name).

``global``: that estimate on an evenly strided subsample of at most 2¹⁷
finite, good pixels (statistical error of σ ≈ 0.4 %).

``mesh``: a local map like SExtractor/SEP: the same estimate in boxes of
``box`` px (every second pixel of boxes ≥ 32 px), boxes that fail (too few
pixels, clipped on both sides, non-positive σ) filled box by box from their
valid neighbours, a ``filter``×``filter`` median filter over the mesh, then
bicubic interpolation to full resolution; the rms map is floored at the
smallest mesh value (bicubic overshoot never makes it ≤ 0).

``auto``: the mesh when it shows a smooth gradient (more than 10 % of the boxes
off the global level by > 0.25 median box σ, none by > 10: sky gradients, vignetting of
star-tracker lenses, where the global level lost 5-11 of 37 stars that SEP and
DAOStarFinder agree on), else the global value (flat frames, and frames with an
object larger than a box, e.g. a laser beam, that a mesh would subtract). For
boxes of ≥ 64 px the choice is first made on every 4th pixel (256 samples per
box, a quarter of the cost); only a frame that passes there is checked again on
the full mesh, so the mesh is never used where the full test rejects it (a flat
frame costs the global estimate plus the coarse mesh: 4.5 instead of 15 ms per
1024² frame).

Measured (benchmarks/detection.py, 1024² frames): σ within 2 % of the truth
for 16-bit with offset, 8-bit with black level 0 (where the MAD σ was 0.4×
and sep.Background's 0.6×), 12-bit with 0.4 ADU read noise (σ² + 1/12
convention) and frames with 3 % hot/dead pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_SAMPLES = 1 << 17
_Z1 = -1.0  # Φ⁻¹(p1) of the unclipped quantile pair
_MIN_PIX = 16


@dataclass
class Background:
    level: np.ndarray | float  #: scalar (global) or (H, W) map (mesh), ADU
    rms: np.ndarray | float  #: scalar or (H, W) map, ADU
    mode: str
    global_level: float  #: scalar summary: median of the level
    global_rms: float  #: scalar summary: median of the rms
    step: float = 0.0  #: quantisation step of the data (ADU), 0 for continuous data

    def at(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Level and rms at integer pixel positions."""
        if np.ndim(self.level) == 0:
            n = np.shape(rows)
            return np.full(n, float(self.level)), np.full(n, float(self.rms))
        return self.level[rows, cols], self.rms[rows, cols]


def _ndtr(z):
    from scipy.special import ndtr

    return ndtr(z)


def _ndtri(p):
    from scipy.special import ndtri

    return ndtri(p)


def _unique(values: np.ndarray, counts: bool = False, presorted: bool = False):
    """np.unique of a 1-D float sample through one sort (values and counts)."""
    s = values if presorted else np.sort(values)
    if s.size == 0:
        return (s, np.zeros(0, np.int64)) if counts else s
    new = np.empty(s.size, bool)
    new[0] = True
    np.not_equal(s[1:], s[:-1], out=new[1:])
    u = s[new]
    if not counts:
        return u
    idx = np.flatnonzero(new)
    return u, np.diff(np.append(idx, s.size))


def quant_step(values: np.ndarray, u: np.ndarray | None = None) -> float:
    """Quantisation step of a sample: the smallest gap between distinct values if
    every gap is an integer multiple of it, else 0 (continuous data). ``u``: the
    sample's distinct values, if known."""
    u = np.unique(values) if u is None else u
    if u.size < 2:
        return 0.0
    d = np.diff(u)
    q = float(d.min())
    r = d / q
    if q > 0 and np.all(np.abs(r - np.round(r)) < 1e-3):
        return q
    return 0.0


def clip_points(values: np.ndarray, uc=None) -> tuple[float, float]:
    """Values at which the sample is clipped (``-inf``/``inf`` if not): the lowest
    value if it holds more pixels than the next and > 1 % of the sample; the
    highest likewise (> 0.1 %). ``uc``: (distinct values, counts), if known."""
    u, c = np.unique(values, return_counts=True) if uc is None else uc
    lo, hi = -np.inf, np.inf
    if u.size >= 2:
        n = values.size
        if c[0] > c[1] and c[0] > 0.01 * n:
            lo = float(u[0])
        if c[-1] > c[-2] and c[-1] > 0.001 * n:
            hi = float(u[-1])
    return lo, hi


def _dequantise(s: np.ndarray, q: float) -> np.ndarray:
    """Spread each run of equal values of the row-sorted ``s`` (NaN last) evenly
    over its bin of width ``q``."""
    if q <= 0:
        return s
    m, k = s.shape
    idx = np.broadcast_to(np.arange(k), (m, k))
    new = np.ones((m, k), bool)
    new[:, 1:] = s[:, 1:] != s[:, :-1]
    start = np.maximum.accumulate(np.where(new, idx, 0), axis=1)
    last = np.ones((m, k), bool)
    last[:, :-1] = new[:, 1:]
    end = np.minimum.accumulate(np.where(last, idx, k - 1)[:, ::-1], axis=1)[:, ::-1]
    frac = (idx - start + 0.5) / (end - start + 1) - 0.5
    return s + q * frac


def _quantiles(s: np.ndarray, n: np.ndarray, p: np.ndarray, start=0) -> np.ndarray:
    """Linear-interpolated quantile ``p`` (m,) of the ``n`` values of each sorted row
    that begin at index ``start``."""
    pos = np.clip(p * (n - 1), 0, np.maximum(n - 1, 0))
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, np.maximum(n - 1, 0))
    t = pos - i0
    r = np.arange(s.shape[0])
    k = s.shape[1] - 1
    return s[r, np.minimum(start + i0, k)] * (1 - t) + s[r, np.minimum(start + i1, k)] * t


def robust_stats(
    cells: np.ndarray,
    q: float = 0.0,
    clip_lo: float = -np.inf,
    clip_hi: float = np.inf,
    presorted: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Level and σ of each row of ``cells`` (m, k) (NaN = not a sample); see the
    module docstring. Rows that cannot be estimated get NaN. Each row is sorted
    once (``presorted``: already sorted, NaN last); the clipping rounds narrow an
    index window into the sorted row."""
    from spotcli.detect.components import kernels

    K = kernels()
    s = np.asarray(cells, dtype=np.float64)
    if not presorted:
        s = np.sort(s, axis=1)  # NaN last
    m, k = s.shape
    sd = K.dequantise(s, float(q)) if q > 0 else s
    idx = np.arange(k)
    n_fin = np.isfinite(s).sum(axis=1)
    below_clip = (s <= clip_lo).sum(axis=1)
    below_sat = (s < clip_hi).sum(axis=1)
    start = np.zeros(m, np.int64)
    stop = n_fin.copy()
    level = np.full(m, np.nan)
    sig = np.full(m, np.nan)
    for it in range(4):
        if it:
            ok = np.isfinite(level) & (sig > 0)
            lo = np.where(ok, level - 3 * sig, -np.inf)
            hi = np.where(ok, level + 3 * sig, np.inf)
            start, stop = K.count_rows(s, n_fin, lo, hi)
        n = np.maximum(stop - start, 0)
        nn = np.maximum(n, 1)
        f_lo = np.clip(below_clip - start, 0, None) / nn
        f_hi = np.clip(stop - below_sat, 0, None) / nn
        # Round 0 reads the one-sigma interval low in the distribution ([P6.7, P30.9]
        # when unclipped), which survives sources covering up to half the sample (a
        # laser beam); later rounds, with the sources clipped, the symmetric pair.
        z_lo, z_hi = (-1.5, -np.inf) if it == 0 else (_Z1, 1.0)
        p1 = np.maximum(_ndtr(z_lo), f_lo + 0.02)
        z1 = _ndtri(np.minimum(p1, 0.999))
        p2 = np.minimum(_ndtr(np.maximum(z1 + 1.0, z_hi)), 1.0 - f_hi - 0.02)
        usable = (n >= _MIN_PIX) & (p2 - p1 >= 0.1)
        p2 = np.where(usable, p2, np.minimum(p1 + 0.1, 0.999))
        z2 = _ndtri(p2)
        q1 = _quantiles(sd, n, p1, start)
        q2 = _quantiles(sd, n, p2, start)
        with np.errstate(invalid="ignore", divide="ignore"):
            sg = (q2 - q1) / (z2 - z1)
            lv = q1 - sg * z1
            # Fallback: clipped on both sides, or a degenerate quantile pair.
            fb = ~usable | (usable & ~(sg > 0))
            # Sub-step noise (σ < 2q, unclipped): the bin interpolation is off by
            # ±13 % there; the clipped standard deviation of the quantised values
            # is σ² + q²/12 (Sheppard) and is used instead.
            small = ~fb & (q > 0) & (sg < 2 * q) & (f_lo < 0.02) & (f_hi < 0.02)
            for rows, tight in ((fb, False), (small, True)):
                if not rows.any():
                    continue
                c = s[rows]
                win = (idx >= start[rows, None]) & (idx < stop[rows, None])
                if tight:
                    half = np.maximum(3 * sg[rows], 1.5 * q)[:, None]
                    win &= np.abs(c - lv[rows][:, None]) <= half
                cnt = win.sum(axis=1)
                kk = np.maximum(cnt, 2)
                mu = np.where(win, c, 0.0).sum(axis=1) / np.maximum(cnt, 1)
                var = np.where(win, (c - mu[:, None]) ** 2, 0.0).sum(axis=1) / (kk - 1)
                if tight:
                    sg[rows] = np.sqrt(var)
                else:
                    lv[rows] = np.where(cnt >= 2, mu, np.nan)
                    sg[rows] = np.where(cnt >= 2, np.hypot(np.sqrt(var), q / np.sqrt(12.0)), np.nan)
        level, sig = lv, sg
    if q > 0:
        sig = np.where(np.isfinite(sig), np.maximum(sig, q / np.sqrt(12.0)), sig)
    return level, sig


def clipped_stats(
    values: np.ndarray, nsigma: float = 3.0, max_iter: int = 5
) -> tuple[float, float]:
    """Level and σ of a 1-D array of finite values with the module's estimator
    (``nsigma``/``max_iter`` are kept for callers of the former clipped-MAD version)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return np.nan, np.nan
    if v.min() == v.max():
        return float(v[0]), 0.0
    q = quant_step(v)
    lo, hi = clip_points(v)
    level, sig = robust_stats(v[None, :], q, lo, hi)
    return float(level[0]), float(sig[0])


def _subsample(img: np.ndarray, bad: np.ndarray | None) -> np.ndarray:
    step = max(1, int(np.ceil(np.sqrt(img.size / MAX_SAMPLES))))
    sub = img[::step, ::step]
    ok = np.isfinite(sub)
    if bad is not None:
        ok &= ~bad[::step, ::step]
    return sub[ok].astype(np.float64)


def _box_cells(
    img: np.ndarray, bad: np.ndarray | None, box: int, step: int | None = None
) -> tuple[np.ndarray, int, int]:
    """(ny·nx, b²) samples of every box (NaN = invalid or outside the frame), every
    ``step``-th pixel (default 2 for even boxes >= 32 px, else 1)."""
    h, w = img.shape
    ny, nx = -(-h // box), -(-w // box)
    if step is None:
        step = 2 if box >= 32 and box % 2 == 0 else 1
    b = box // step
    sub = img[::step, ::step]
    valid = np.isfinite(sub) if bad is None else np.isfinite(sub) & ~bad[::step, ::step]
    pad = np.full((ny * b, nx * b), np.nan)
    sh, sw = sub.shape
    pad[:sh, :sw] = np.where(valid, sub, np.nan)
    cells = pad.reshape(ny, b, nx, b).transpose(0, 2, 1, 3).reshape(ny * nx, b * b)
    return cells, ny, nx


def _fill(mesh: np.ndarray, ok: np.ndarray, fallback: float) -> np.ndarray:
    """Replace invalid mesh nodes by the mean of their valid 8-neighbours, growing
    inward until every node is filled (``fallback`` if none is valid)."""
    mesh = np.where(ok, mesh, np.nan)
    if ok.all():
        return mesh
    if not ok.any():
        return np.full(mesh.shape, fallback)
    for _ in range(sum(mesh.shape)):
        todo = ~np.isfinite(mesh)
        if not todo.any():
            break
        p = np.pad(mesh, 1, constant_values=np.nan)
        h, w = mesh.shape
        nb = np.stack(
            [p[r : r + h, c : c + w] for r in range(3) for c in range(3) if (r, c) != (1, 1)]
        )
        with np.errstate(invalid="ignore"):
            cnt = np.isfinite(nb).sum(axis=0)
            mean = np.where(cnt > 0, np.nansum(nb, axis=0) / np.maximum(cnt, 1), np.nan)
        mesh = np.where(todo, mean, mesh)
    return np.where(np.isfinite(mesh), mesh, fallback)


def estimate_background(
    img: np.ndarray,
    bad: np.ndarray | None = None,
    mode: str = "global",
    box: int = 64,
    filter_size: int = 3,
) -> Background:
    """Background level and noise (see module docstring). Raises ValueError on
    a frame with no usable pixels. ``global_rms == 0`` only for a constant frame."""
    if mode not in ("global", "mesh", "auto"):
        raise ValueError(f"background mode must be 'global', 'mesh' or 'auto', got '{mode}'")
    vals = _subsample(img, bad)
    if vals.size == 0:
        raise ValueError("frame has no finite pixels")
    if vals.min() == vals.max():
        v = float(vals[0])
        return Background(v, 0.0, mode, v, 0.0)
    svals = np.sort(vals)  # one sort for the step, the clip points and the quantiles
    uc = _unique(svals, counts=True, presorted=True)
    q = quant_step(vals, uc[0])
    lo, hi = clip_points(vals, uc)
    glev, gsig = robust_stats(svals[None, :], q, lo, hi, presorted=True)
    gmed, grms = float(glev[0]), float(gsig[0])
    if not np.isfinite(grms) or grms <= 0:
        grms = float(np.hypot(np.std(vals), q / np.sqrt(12.0)))
        gmed = float(np.mean(vals)) if not np.isfinite(gmed) else gmed
    if mode == "global":
        return Background(gmed, grms, "global", gmed, grms, q)
    if mode == "auto" and box > max(img.shape):
        return Background(gmed, grms, "global", gmed, grms, q)
    from scipy.ndimage import median_filter

    if box < 4:
        raise ValueError(f"background box size must be at least 4 px, got {box}")

    def mesh(step=None):
        cells, ny, nx = _box_cells(img, bad, box, step)
        med, sig = robust_stats(cells, q, lo, hi)
        med, sig = med.reshape(ny, nx), sig.reshape(ny, nx)
        ok = np.isfinite(med) & np.isfinite(sig) & (sig > 0)
        med = _fill(med, ok, gmed)
        sig = _fill(sig, ok, grms)
        if filter_size > 1:
            med = median_filter(med, size=filter_size, mode="nearest")
            sig = median_filter(sig, size=filter_size, mode="nearest")
        return med, sig

    if mode == "auto" and box >= 64 and box % 4 == 0:
        # The choice first on every 4th pixel (256 samples per 64-px box, a quarter
        # of the cost): a flat frame stays global at once; a gradient is confirmed on
        # the full mesh below (so a mesh is only used where it always was).
        if not _smooth_gradient(*mesh(4), gmed):
            return Background(gmed, grms, "global", gmed, grms, q)
    med, sig = mesh()
    if mode == "auto" and not _smooth_gradient(med, sig, gmed):
        return Background(gmed, grms, "global", gmed, grms, q)
    h, w = img.shape
    level = _upsample(med, (h, w), box)
    floor = max(float(sig.min()), q / np.sqrt(12.0))
    rms = np.maximum(_upsample(sig, (h, w), box), floor)
    return Background(level, rms, "mesh", float(np.median(med)), float(np.median(sig)), q)


#: ``auto``: the mesh is used when more than ``AUTO_FRACTION`` of the boxes deviate
#: from the global level by > ``AUTO_MIN_DEV`` typical (median) box σ (5× the
#: statistical error of a 64-px box level) ...
AUTO_FRACTION = 0.1
AUTO_MIN_DEV = 0.25
#: ... and none by more than this many (larger: an object bigger than a box, e.g.
#: a laser beam, which a mesh would subtract)
AUTO_MAX_DEV = 10.0


def _smooth_gradient(med: np.ndarray, sig: np.ndarray, gmed: float) -> bool:
    """``auto`` mode's choice: a smooth sky gradient / vignetting (mesh) rather than
    a flat background (global) or objects larger than a box (global)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        dev = np.abs(med - gmed) / np.nanmedian(sig)
    dev = dev[np.isfinite(dev)]
    if dev.size < 4:
        return False
    return bool(np.mean(dev > AUTO_MIN_DEV) > AUTO_FRACTION and dev.max() < AUTO_MAX_DEV)


def _upsample(mesh: np.ndarray, shape, box: int) -> np.ndarray:
    """Bicubic interpolation of a mesh whose node (j, i) sits at the centre of
    box (j, i), i.e. pixel ((j + 0.5)·box - 0.5, (i + 0.5)·box - 0.5).

    ``cv2.resize`` by an integer factor maps destination pixel d to source
    coordinate (d + 0.5)/box - 0.5, which is exactly that alignment; edges
    replicate the outermost nodes."""
    import cv2

    h, w = shape
    ny, nx = mesh.shape
    full = cv2.resize(mesh.astype(np.float64), (nx * box, ny * box), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(full[:h, :w])
