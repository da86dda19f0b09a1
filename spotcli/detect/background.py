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
frame costs the global estimate plus the coarse mesh, a quarter of the full mesh).

Implementation (issue 10 speed; :mod:`spotcli.detect._bg_kernels`): every step
above reads the sorted sample only through its *runs* of equal values (value,
count), so the estimate is one numba pass over the runs. Integer-valued samples
(camera frames) get their runs from a histogram, with no sort; integer box
samples are sorted as int32 keys; continuous ones through one np.sort. Same
results as the former numpy code up to float rounding (tests/test_background_speed.py
keeps it as the oracle). 1024² uint16 frames with 400 spots, CPU time of one
core, A/B in one process: global 1.36 -> 0.26 ms, auto (flat) 2.7 -> 0.8 ms,
mesh 8.1 -> 2.7 ms. Round 4: an integer frame's global estimate (and the coarse
mesh's int32 keys) is one kernel call (``sample_runs``), the coarse mesh's stats,
median filter and decision another (``mesh_stats``), bit-identical to 22b7d57:
auto 0.57 -> 0.42 ms standalone, 0.96 -> 0.69 ms (median) inside process_frame.
Round 5 (AVX2 machine, bit-identical to fab07aa, tests/test_background_speed2.py):
the validation loops of ``sample_runs`` and ``box_keys`` vectorised (written out per
mask case, int32 conversions: AVX2 converts doubles to int32 only), the coarse keys
read from the frame itself, and ``mesh_stats`` counting each box's runs in a
histogram window above the box minimum instead of sorting the rows: 4 rotating
benchmark frames, A/B in one process, auto 1.17 -> 0.84 ms, global 0.54 -> 0.32 ms.

Measured (benchmarks/detection.py, 1024² frames): σ within 2 % of the truth
for 16-bit with offset, 8-bit with black level 0 (where the MAD σ was 0.4×
and sep.Background's 0.6×), 12-bit with 0.4 ADU read noise (σ² + 1/12
convention) and frames with 3 % hot/dead pixels.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

MAX_SAMPLES = 1 << 17
_Z1 = -1.0  # Φ⁻¹(p1) of the unclipped quantile pair
_MIN_PIX = 16
_SPAN = 1 << 17  #: _bg_kernels.SPAN (values the one-call histogram counts)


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


def quant_step(values: np.ndarray, u: np.ndarray | None = None) -> float:
    """Quantisation step of a sample: the smallest gap between distinct values if
    every gap is an integer multiple of it, else 0 (continuous data). ``u``: the
    sample's distinct values, if known."""
    u = np.unique(values) if u is None else u
    if u.dtype == np.float64 and u.ndim == 1 and u.flags.c_contiguous:
        return float(_kernels().quant_step(u))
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


_KERNELS = None


def _kernels():
    """spotcli.detect._bg_kernels, imported once through spotcli.jit (numba cache set-up)."""
    global _KERNELS
    if _KERNELS is None:
        from spotcli import jit

        k = jit.kernels("spotcli.detect._bg_kernels")
        names = ("compact", "int_runs", "box_cells", "median_nearest", "smooth_gradient")
        names += ("box_keys", "stats_runs", "stats_rows", "stats_rows_keys", "upsample")
        names += ("quant_step", "sorted_runs", "sample_runs", "mesh_stats")
        jit.announce("background", *(getattr(k, n) for n in names))
        _KERNELS = k
    return _KERNELS


#: scipy's ndtr/ndtri at the unclipped quantile pairs of round 0 and of the later
#: rounds: (ndtr(z_lo), z1 = ndtri of it, ndtr(max(z1 + 1, z_hi)), ndtri of that),
#: written out (:func:`quantile_table` computes them; importing scipy.special for
#: eight numbers cost a third of a plain run's start-up)
_TAB = np.array(
    [
        [float.fromhex(v) for v in row]
        for row in (
            ("0x1.11a46d89647efp-4", "-0x1.8000000000002p+0", "0x1.3bf143b9aa70fp-2",
             "-0x1.0000000000005p-1"),
            ("0x1.44ed0bb7cb20cp-3", "-0x1.0000000000000p+0", "0x1.aec4bd120d37dp-1",
             "0x1.0000000000000p+0"),
        )
    ]
)  # fmt: skip


def _tab() -> np.ndarray:
    """The quantile table the clipping rounds use (:data:`_TAB`)."""
    return _TAB


def quantile_table() -> np.ndarray:
    """:data:`_TAB` computed with scipy (what the literal was written from)."""
    tab = np.empty((2, 4))
    for r, (z_lo, z_hi) in enumerate(((-1.5, -np.inf), (_Z1, 1.0))):
        p1 = float(_ndtr(z_lo))
        z1 = float(_ndtri(min(p1, 0.999)))
        p2 = float(_ndtr(max(z1 + 1.0, z_hi)))
        tab[r] = p1, z1, p2, float(_ndtri(p2))
    return tab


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
    index window into the sorted row (one numba pass per row over its runs of
    equal values, :mod:`spotcli.detect._bg_kernels`)."""
    s = np.asarray(cells, dtype=np.float64)
    s = np.ascontiguousarray(s) if presorted else np.sort(s, axis=1)  # NaN last
    return _kernels().stats_rows(s, float(q), float(clip_lo), float(clip_hi), _tab())


def _runs_stats(u, c, q, lo, hi) -> tuple[float, float]:
    """robust_stats of one sample given as its distinct values and their counts."""
    cum = np.cumsum(c)
    return _kernels().stats_runs(u, c, cum, u.size, int(cum[-1]) - 1, float(q), lo, hi, _tab())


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


#: integer-valued samples spanning at most this many values are histogrammed, not sorted
_MAX_BINS = 1 << 18


def _strided(img: np.ndarray, bad: np.ndarray | None, step: int, key: str):
    """``img[::step, ::step]`` as float64 in a reusable work array, and the mask's
    strided copy (bool) or None."""
    from spotcli.detect.components import scratch

    sub = img[::step, ::step]
    buf = scratch(key, sub.shape, np.float64)
    np.copyto(buf, sub, casting="unsafe")
    sb = None if bad is None else np.ascontiguousarray(bad[::step, ::step], dtype=bool)
    return buf, sb


_NO_MASK = np.zeros((1, 1), bool)


def _subsample(img: np.ndarray, bad: np.ndarray | None):
    """The finite, good pixels of an evenly strided subsample of at most about
    MAX_SAMPLES (row-major) and their min and max. The values live in a reusable
    work array: use them before the next call."""
    step = max(1, int(np.ceil(np.sqrt(img.size / MAX_SAMPLES))))
    buf, sb = _strided(img, bad, step, "bg_sample")
    flat = buf.reshape(-1)
    n = _kernels().compact(flat, _NO_MASK[0] if sb is None else sb.reshape(-1), sb is not None)
    vals = flat[:n]
    if n == 0:
        return vals, np.inf, -np.inf
    return vals, float(vals.min()), float(vals.max())


def _box_cells(
    img: np.ndarray, bad: np.ndarray | None, box: int, step: int | None = None
) -> tuple[np.ndarray, int, int]:
    """(ny·nx, b²) samples of every box (NaN = invalid or outside the frame), every
    ``step``-th pixel (default 2 for even boxes >= 32 px, else 1). The array is a
    reusable work array (sort it in place, use it before the next call)."""
    from spotcli.detect.components import scratch

    sub, sb, b, ny, nx = _box_grid(img, bad, box, step)
    out = scratch("bg_cells", (ny * nx, b * b), np.float64)
    has = sb is not None
    _kernels().box_cells(sub, sb if has else _NO_MASK, has, b, ny, nx, out)
    return out, ny, nx


def _box_grid(img, bad, box: int, step: int | None):
    """The strided sample of :func:`_box_cells` (and its mask, or None), the box
    side in samples and the mesh size ``ny, nx``."""
    h, w = img.shape
    ny, nx = -(-h // box), -(-w // box)
    if step is None:
        step = 2 if box >= 32 and box % 2 == 0 else 1
    sub, sb = _strided(img, bad, step, "bg_cells_sub")
    return sub, sb, box // step, ny, nx


def _box_keys(img, bad, box, step, base):
    """:func:`_box_cells` as int32 keys ``value - base`` in a reusable work array
    (``_bg_kernels.INVALID`` for invalid pixels), or None if a valid value is not
    ``base`` plus an int32 (then the float cells are used)."""
    from spotcli.detect.components import scratch

    sub, sb, b, ny, nx = _box_grid(img, bad, box, step)
    out = scratch("bg_keys", (ny * nx, b * b), np.int32)
    has = sb is not None
    k = _kernels()
    if not k.box_keys(sub, 1, sb if has else _NO_MASK, has, b, ny, nx, float(base), out):
        return None
    return out, ny, nx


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
    coarse = mode == "auto" and 64 <= box <= max(img.shape) and box % 4 == 0
    fast = _frame_runs(img, bad, box if coarse else 0)
    vals = None
    if fast is not None:  # integer float64 frame: one kernel pass (same runs)
        vmin, q, lo, hi, gmed, grms, keys4 = fast
        int_grid = True
    else:
        keys4 = None
        vals, vmin, vmax = _subsample(img, bad)
        if vals.size == 0:
            raise ValueError("frame has no finite pixels")
        if vmin == vmax:
            v = float(vals[0])
            return Background(v, 0.0, mode, v, 0.0)
        ok = int_grid = False
        if vmax - vmin < _MAX_BINS and max(-vmin, vmax) < 2.0**52:
            # integer data (camera frames): the runs of the sorted sample from a histogram
            u, c, ok = _kernels().int_runs(vals, vmin, int(vmax - vmin) + 1)
            int_grid = ok
        if not ok:  # one sort for the step, the clip points and the quantiles
            u, c = _kernels().sorted_runs(np.sort(vals))
        q = quant_step(vals, u)
        lo, hi = clip_points(vals, (u, c))
        gmed, grms = _runs_stats(u, c, q, lo, hi)
    if not np.isfinite(grms) or grms <= 0:
        if vals is None:
            vals = _subsample(img, bad)[0]
        grms = float(np.hypot(np.std(vals), q / np.sqrt(12.0)))
        gmed = float(np.mean(vals)) if not np.isfinite(gmed) else gmed
    if mode == "global":
        return Background(gmed, grms, "global", gmed, grms, q)
    if mode == "auto" and box > max(img.shape):
        return Background(gmed, grms, "global", gmed, grms, q)
    if box < 4:
        raise ValueError(f"background box size must be at least 4 px, got {box}")

    def mesh(step=None, keys=None):
        """(filtered level mesh, filtered σ mesh, gradient decision or None)."""
        if keys is None and int_grid:
            keys = _box_keys(img, bad, box, step, vmin)
        if keys is not None:  # integer data: int32 keys sort faster than float64
            keys, ny, nx = keys
            if filter_size <= 7:
                # the boxes' runs counted in a window of ~12 σ above each box minimum
                # (no sort), unless σ is so wide that sorting is cheaper
                width = _hist_width(grms)
                if not width:
                    keys.sort(axis=1)  # invalid last
                dev = np.array([AUTO_MIN_DEV, AUTO_FRACTION, AUTO_MAX_DEV])
                med, sig, fmed, fsig, good, grad = _kernels().mesh_stats(
                    keys, width, vmin, q, lo, hi, _tab(), ny, nx, int(filter_size), gmed, dev
                )
                if good:  # every box valid: nothing to fill, filtered in the kernel
                    return fmed, fsig, bool(grad)
            else:
                keys.sort(axis=1)  # invalid last
                med, sig = _kernels().stats_rows_keys(keys, vmin, q, lo, hi, _tab())
        else:
            cells, ny, nx = _box_cells(img, bad, box, step)
            cells.sort(axis=1)  # NaN last
            med, sig = robust_stats(cells, q, lo, hi, presorted=True)
        med, sig = med.reshape(ny, nx), sig.reshape(ny, nx)
        ok = np.isfinite(med) & np.isfinite(sig) & (sig > 0)
        med = _fill(med, ok, gmed)
        sig = _fill(sig, ok, grms)
        if filter_size > 1:
            med, sig = _median(med, filter_size), _median(sig, filter_size)
        return med, sig, None

    def gradient(med, sig, grad):
        return _smooth_gradient(med, sig, gmed) if grad is None else grad

    if mode == "auto" and box >= 64 and box % 4 == 0:
        # The choice first on every 4th pixel (256 samples per 64-px box, a quarter
        # of the cost): a flat frame stays global at once; a gradient is confirmed on
        # the full mesh below (so a mesh is only used where it always was).
        if not gradient(*mesh(4, keys4)):
            return Background(gmed, grms, "global", gmed, grms, q)
    med, sig, grad = mesh()
    if mode == "auto" and not gradient(med, sig, grad):
        return Background(gmed, grms, "global", gmed, grms, q)
    h, w = img.shape
    level = _upsample(med, (h, w), box)
    floor = max(float(sig.min()), q / np.sqrt(12.0))
    rms = _upsample(sig, (h, w), box, floor)
    return Background(level, rms, "mesh", float(np.median(med)), float(np.median(sig)), q)


#: :func:`_hist_width`'s window (ADU) in box σ and its largest value
_HIST_SIGMAS = 12.0
_HIST_MAX = 4096


def _hist_width(sigma: float) -> int:
    """Histogram window (keys) of :func:`_bg_kernels.mesh_stats` for boxes of noise
    ``sigma``: ``_HIST_SIGMAS`` σ, at least 64; 0 (sort the boxes) when that exceeds
    ``_HIST_MAX`` or σ is not finite. Any width gives the same results."""
    wd = _HIST_SIGMAS * sigma
    if not wd <= _HIST_MAX:
        return 0
    return max(64, int(math.ceil(wd)))


_LOCAL = threading.local()
_NO_KEYS = np.zeros((1, 1), np.int32)
_NO_SUB = np.zeros((1, 1))


def _frame_runs(img, bad, box: int):
    """The global estimate's inputs from one :func:`_bg_kernels.sample_runs` call:
    (sample minimum, q, clip_lo, clip_hi, level, σ, the coarse mesh's int32 keys
    (keys, ny, nx) of ``box``-px boxes on every 4th pixel for ``box`` > 0, or None),
    or None when the kernel does not apply (not integer data spanning < SPAN
    values, fewer than 2 distinct values): then the former passes run."""
    if _MAX_BINS < _SPAN or img.ndim != 2 or (bad is not None and bad.shape != img.shape):
        return None
    hist = getattr(_LOCAL, "hist", None)
    if hist is None:  # zero between calls: the kernel clears the bins it used
        hist = _LOCAL.hist = np.zeros(4 * _SPAN, np.int32)
    step = max(1, int(np.ceil(np.sqrt(img.size / MAX_SAMPLES))))
    buf, sb = _strided(img, bad, step, "bg_sample")
    has = sb is not None
    sub, cstep, csb, b, ny, nx = _NO_SUB, 1, None, 0, 0, 0
    keys = _NO_KEYS
    if box:
        from spotcli.detect.components import scratch

        if bad is None and img.dtype == np.float64 and img.flags.c_contiguous:
            # the kernel reads every 4th pixel of the frame itself (no strided copy)
            sub, cstep, csb, b = img, 4, None, box // 4
            ny, nx = -(-img.shape[0] // box), -(-img.shape[1] // box)
        else:
            sub, csb, b, ny, nx = _box_grid(img, bad, box, 4)
        keys = scratch("bg_keys", (ny * nx, b * b), np.int32)
    hasc = csb is not None
    st, n, vmin, q, lo, hi, level, sig, kok = _kernels().sample_runs(
        buf.reshape(-1),
        sb.reshape(-1) if has else _NO_MASK[0],
        has,
        hist,
        _tab(),
        sub,
        cstep,
        csb if hasc else _NO_MASK,
        hasc,
        b,
        ny,
        nx,
        keys,
    )
    if not st:
        return None
    return vmin, q, lo, hi, level, sig, ((keys, ny, nx) if kok else None)


#: ``auto``: the mesh is used when more than ``AUTO_FRACTION`` of the boxes deviate
#: from the global level by > ``AUTO_MIN_DEV`` typical (median) box σ (5× the
#: statistical error of a 64-px box level) ...
AUTO_FRACTION = 0.1
AUTO_MIN_DEV = 0.25
#: ... and none by more than this many (larger: an object bigger than a box, e.g.
#: a laser beam, which a mesh would subtract)
AUTO_MAX_DEV = 10.0


def _median(mesh: np.ndarray, size: int) -> np.ndarray:
    """scipy.ndimage.median_filter(mesh, size, mode="nearest") (numba for small
    windows of a finite mesh, the same order statistic)."""
    if size <= 7 and np.isfinite(mesh).all():
        return _kernels().median_nearest(np.ascontiguousarray(mesh, dtype=np.float64), int(size))
    from scipy.ndimage import median_filter

    return median_filter(mesh, size=size, mode="nearest")


def _smooth_gradient(med: np.ndarray, sig: np.ndarray, gmed: float) -> bool:
    """``auto`` mode's choice: a smooth sky gradient / vignetting (mesh) rather than
    a flat background (global) or objects larger than a box (global)."""
    if np.isfinite(sig).all():
        return bool(
            _kernels().smooth_gradient(
                np.ascontiguousarray(med, dtype=np.float64),
                np.ascontiguousarray(sig, dtype=np.float64),
                float(gmed),
                AUTO_MIN_DEV,
                AUTO_FRACTION,
                AUTO_MAX_DEV,
            )
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        dev = np.abs(med - gmed) / np.nanmedian(sig)
    dev = dev[np.isfinite(dev)]
    if dev.size < 4:
        return False
    return bool(np.mean(dev > AUTO_MIN_DEV) > AUTO_FRACTION and dev.max() < AUTO_MAX_DEV)


def _upsample(mesh: np.ndarray, shape, box: int, floor: float = -np.inf) -> np.ndarray:
    """Bicubic interpolation of a mesh whose node (j, i) sits at the centre of
    box (j, i), i.e. pixel ((j + 0.5)·box - 0.5, (i + 0.5)·box - 0.5), floored at
    ``floor``.

    ``cv2.resize`` by an integer factor maps destination pixel d to source
    coordinate (d + 0.5)/box - 0.5, which is exactly that alignment; edges
    replicate the outermost nodes. :func:`_bg_kernels.upsample` computes the same
    (cv2's float32 taps, bitwise equal) directly at the frame's size."""
    h, w = shape
    m = np.ascontiguousarray(mesh, dtype=np.float64)
    # a numpy array: numpy asks for huge pages (4 page faults for 8 MB, not 2048)
    out = np.empty((int(h), int(w)))
    return _kernels().upsample(m, int(box), float(floor), out)
