"""The background estimator's numba/histogram implementation (issue 10 speed)
against the previous numpy implementation, kept below verbatim as the oracle
(bb3d317 spotcli/detect/background.py; its two numba helpers, the row
dequantisation and the row counts, as the numpy code they replaced): level and
σ to 1e-9 relative on 16-bit, 8-bit black-0, 12-bit sub-ADU, float, masked,
NaN, saturated, constant, gradient (mesh), tiny frames; also against the
simulation's truth."""

import math

import numpy as np
import pytest

from spotcli.batch import Camera
from spotcli.detect import background as bgmod
from spotcli.detect.background import Background
from spotcli.detect.background import estimate_background as new_estimate_background
from spotcli.simulate import expose, render_frame

# ---------------------------------------------------------------- oracle (old code)
MAX_SAMPLES = 1 << 17
_Z1 = -1.0
_MIN_PIX = 16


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


def _count_rows(s, nfin, lo, hi):
    """(numba kernel of the old code, as numpy) #(s < lo) and #(s <= hi) per row."""
    below = np.array([np.searchsorted(s[i, : nfin[i]], lo[i], "left") for i in range(len(s))])
    upto = np.array([np.searchsorted(s[i, : nfin[i]], hi[i], "right") for i in range(len(s))])
    return below.astype(np.int64), upto.astype(np.int64)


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


def old_robust_stats(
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
    s = np.asarray(cells, dtype=np.float64)
    if not presorted:
        s = np.sort(s, axis=1)  # NaN last
    m, k = s.shape
    sd = _dequantise(s, float(q)) if q > 0 else s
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
            start, stop = _count_rows(s, n_fin, lo, hi)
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


def old_clipped_stats(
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
    level, sig = old_robust_stats(v[None, :], q, lo, hi)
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


def old_estimate_background(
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
    glev, gsig = old_robust_stats(svals[None, :], q, lo, hi, presorted=True)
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
        med, sig = old_robust_stats(cells, q, lo, hi)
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


# ---------------------------------------------------------------- frames
def _spots(shape, n, rng, flux=2e4, sigma=1.2):
    h, w = shape
    x = rng.uniform(8, w - 8, n)
    y = rng.uniform(8, h - 8, n)
    return render_frame(shape, x, y, sigma, sigma, flux, 0.0)


def _frames():
    """(name, image, bad mask or None) of every kind of frame the estimator meets."""
    rng = np.random.default_rng(2024)
    sh = (384, 320)
    yy, xx = np.mgrid[0 : sh[0], 0 : sh[1]]
    out = []
    sky = 100.0 + _spots(sh, 60, rng)
    out.append(
        ("16bit_offset_spots", expose(sky, Camera(1.0, 5.0, 100.0), rng, bit_depth=16), None)
    )
    out.append(
        ("8bit_black0", expose(np.zeros(sh), Camera(1.0, 2.5, 0.0), rng, False, bit_depth=8), None)
    )
    out.append(
        (
            "12bit_subadu",
            expose(np.zeros(sh), Camera(1.0, 0.7, 100.0), rng, False, bit_depth=12),
            None,
        )
    )
    hi12 = expose(np.full(sh, 30.0), Camera(1.0, 3.0, 100.0), rng, bit_depth=12) * 16.0
    out.append(("12bit_in_16", hi12, None))
    out.append(("float", 50.0 + rng.normal(0, 3.0, sh) + _spots(sh, 40, rng, 3e3), None))
    bscale = np.round(rng.normal(200.0, 4.0, sh)) * 0.1
    out.append(("bscale_0.1", bscale, None))
    img = expose(sky, Camera(1.0, 5.0, 100.0), rng, bit_depth=16)
    img[rng.random(sh) < 0.05] = np.nan
    out.append(("nan_pixels", img, None))
    img = expose(sky, Camera(1.0, 5.0, 100.0), rng, bit_depth=16)
    out.append(("masked", img, rng.random(sh) < 0.1))
    sat = expose(20.0 + _spots(sh, 80, rng, 5e4), Camera(1.0, 2.0, 10.0), rng, bit_depth=8)
    out.append(("saturated_8bit", sat, None))
    hot = expose(np.full(sh, 100.0), Camera(1.0, 5.0, 500.0), rng, bit_depth=16)
    u = rng.random(sh)
    hot[u < 0.002] = rng.uniform(600.0, 65535.0, int((u < 0.002).sum())).round()
    hot[(u >= 0.002) & (u < 0.004)] = 0.0
    out.append(("hot_dead", hot, None))
    half = expose(np.zeros(sh), Camera(1.0, 1.0, 0.0), rng, False, bit_depth=8)
    out.append(("half_clipped", half, None))
    out.append(("constant", np.full(sh, 7.0), None))
    out.append(("two_values", np.where(rng.random(sh) < 0.5, 3.0, 4.0), None))
    vig = 20.0 + 6.0 * np.exp(-((xx - 160) ** 2 + (yy - 192) ** 2) / (2 * 150.0**2))
    out.append(("vignetting_8bit", expose(vig, Camera(1, 2.0, 0), rng, bit_depth=8), None))
    grad = 100.0 + 40.0 * (xx / sh[1]) ** 2 + _spots(sh, 30, rng)
    out.append(("gradient_16bit", expose(grad, Camera(1.0, 3.0, 100.0), rng, bit_depth=16), None))
    out.append(("gradient_float", grad + rng.normal(0, 2.0, sh), None))
    gm = expose(grad, Camera(1.0, 3.0, 100.0), rng, bit_depth=16)
    gm[rng.random(sh) < 0.03] = np.nan
    gm[:100, :90] = np.nan  # whole boxes invalid: filled from their neighbours
    out.append(("gradient_masked", gm, rng.random(sh) < 0.05))
    beam = render_frame(sh, [160.0], [190.0], 50.0, 50.0, 3e7, 2.0)
    out.append(("laser_beam", expose(beam, Camera(1, 1.0, 0), rng, bit_depth=8), None))
    wide = np.round(rng.normal(0, 3.0, sh)) + 1000.0
    wide[rng.random(sh) < 0.01] = 3.0e6  # integer data spanning > 2**18 values
    out.append(("wide_int_range", wide, None))
    out.append(
        (
            "float32",
            expose(sky, Camera(1.0, 5.0, 100.0), rng, bit_depth=16).astype(np.float32),
            None,
        )
    )
    out.append(
        ("uint16", expose(sky, Camera(1.0, 5.0, 100.0), rng, bit_depth=16).astype(np.uint16), None)
    )
    strided = expose(np.full((384, 640), 80.0), Camera(1.0, 4.0, 100.0), rng, bit_depth=16)[:, ::2]
    out.append(("non_contiguous", strided, None))
    big = expose(np.full((512, 512), 60.0), Camera(1.0, 3.0, 100.0), rng, bit_depth=16)
    big[1::2, 1::2][rng.random((256, 256)) < 0.01] += 0.5  # off the sample's grid (step 2)
    out.append(("int_sample_fraction_elsewhere", big, None))
    out.append(("tiny_3x3", np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 10]]), None))
    out.append(("tiny_5x7", np.round(rng.normal(10, 2, (5, 7))), None))
    out.append(("tiny_20x24_float", rng.normal(10, 2, (20, 24)), None))
    few = np.full((40, 40), np.nan)
    few[rng.random((40, 40)) < 0.006] = 5.0 + rng.integers(0, 3, 1)[0]
    few[0, 0], few[1, 1] = 9.0, 2.0
    out.append(("few_finite", few, None))
    return out


FRAMES = _frames()
CASES = [
    (name, mode, box, filt)
    for name, _, _ in FRAMES
    for mode, box, filt in (
        ("global", 64, 3),
        ("auto", 64, 3),
        ("mesh", 64, 3),
        ("mesh", 32, 3),
        ("auto", 30, 1),
        ("mesh", 4, 3),
    )
]


def _close(a, b, rtol=1e-9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b))
    scale = np.nanmax(np.abs(b)) if np.isfinite(b).any() else 1.0
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(scale, 1e-300))


def _run(fn, img, bad, mode, box, filt):
    try:
        return fn(img, bad, mode, box, filt)
    except ValueError as e:
        return str(e)


@pytest.mark.parametrize("name,mode,box,filt", CASES)
def test_equals_previous_implementation(name, mode, box, filt):
    img, bad = next((i, b) for n, i, b in FRAMES if n == name)
    new = _run(new_estimate_background, img, bad, mode, box, filt)
    old = _run(old_estimate_background, img, bad, mode, box, filt)
    if isinstance(old, str):
        assert new == old
        return
    assert new.mode == old.mode
    assert new.step == old.step
    _close(new.global_level, old.global_level)
    _close(new.global_rms, old.global_rms)
    _close(new.level, old.level)
    _close(new.rms, old.rms)


def test_frames_cover_the_paths():
    """The frame set reaches the mesh, the sort path, the histogram path and the fallbacks."""
    modes = {n: new_estimate_background(i, b, "auto").mode for n, i, b in FRAMES if i.size > 100}
    assert modes["gradient_16bit"] == "mesh" and modes["gradient_masked"] == "mesh"
    vig = next(i for n, i, b in FRAMES if n == "vignetting_8bit")
    assert new_estimate_background(vig, None, "auto", 30, 1).mode == "mesh"
    assert modes["16bit_offset_spots"] == "global" and modes["laser_beam"] == "global"
    assert new_estimate_background(FRAMES[1][1]).step == 1.0
    assert next(new_estimate_background(i).step for n, i, b in FRAMES if n == "bscale_0.1") > 0.09
    assert next(new_estimate_background(i).step for n, i, b in FRAMES if n == "12bit_in_16") == 16.0


@pytest.mark.parametrize(
    "name", ["16bit_offset_spots", "8bit_black0", "12bit_subadu", "hot_dead", "saturated_8bit"]
)
def test_histogram_equals_sort(monkeypatch, name):
    """The integer histogram and the sort give the same estimate on the same sample."""
    img, bad = next((i, b) for n, i, b in FRAMES if n == name)
    a = new_estimate_background(img, bad, "global")
    monkeypatch.setattr(bgmod, "_MAX_BINS", 0)  # every sample through np.sort
    b = new_estimate_background(img, bad, "global")
    _close(a.global_level, b.global_level, 1e-12)
    _close(a.global_rms, b.global_rms, 1e-12)


def _cells(rng):
    """Rows of every awkward kind: quantised, clipped below/above, sub-step, few
    pixels, two values, NaN-padded, continuous."""
    k = 300
    rows = []
    for _ in range(40):
        sig = rng.choice([0.3, 0.8, 2.0, 6.0])
        r = np.round(rng.normal(rng.uniform(-3, 20), sig, k))
        kind = rng.integers(0, 6)
        if kind == 1:
            r = np.maximum(r, 0.0)
        elif kind == 2:
            r = np.minimum(r, np.quantile(r, rng.uniform(0.6, 0.99)).round())
        elif kind == 3:
            r[rng.random(k) < rng.uniform(0.5, 0.99)] = np.nan
        elif kind == 4:
            r[rng.random(k) < 0.1] += rng.uniform(50, 500)
        elif kind == 5:
            r[rng.integers(10, k) :] = np.nan
        rows.append(r)
    rows.append(np.where(np.arange(k) < 150, 1.0, 2.0))
    rows.append(np.full(k, np.nan))
    rows.append(np.r_[np.full(k - 5, np.nan), np.arange(5.0)])
    rows.append(np.full(k, 3.0))
    return np.array(rows)


@pytest.mark.parametrize("q", [0.0, 1.0, 0.5])
def test_robust_stats_rows_equal_previous(q):
    rng = np.random.default_rng(int(q * 10) + 3)
    cells = _cells(rng)
    if q == 0.0:
        cells = cells + rng.normal(0, 0.01, cells.shape)
    for lo, hi in ((-np.inf, np.inf), (0.0, np.inf), (-np.inf, 12.0), (0.0, 12.0)):
        lv, sg = bgmod.robust_stats(cells, q, lo, hi)
        olv, osg = old_robust_stats(cells, q, lo, hi)
        _close(lv, olv)
        _close(sg, osg)


def test_clipped_stats_equals_previous():
    rng = np.random.default_rng(5)
    for v in (
        np.round(rng.normal(10, 1.5, 5000)),
        rng.normal(0, 1, 3000),
        np.r_[np.zeros(800), np.arange(1.0, 20)],
    ):
        _close(bgmod.clipped_stats(v), old_clipped_stats(v))


def test_ndtr_ndtri_kernels_match_scipy():
    from scipy.special import ndtr, ndtri

    k = bgmod._kernels()
    p = np.r_[np.linspace(1e-4, 0.9999, 997), 0.0668, 0.1587, 0.999, 0.02, 0.5]
    z = np.array([k.ndtri(x) for x in p])
    np.testing.assert_allclose(z, ndtri(p), rtol=1e-13, atol=1e-15)
    zz = np.linspace(-6, 6, 1001)
    np.testing.assert_allclose([k.ndtr(x) for x in zz], ndtr(zz), rtol=1e-14, atol=1e-300)
    assert k.ndtri(0.0) == -np.inf and k.ndtri(1.0) == np.inf and math.isnan(k.ndtri(-0.1))


def test_benchmark_frame_against_truth():
    """1024² frame of the speed benchmark (16-bit, offset 100, read noise 5, sky 100
    e⁻, 400 spots): level and σ within their statistical error of the truth."""
    rng = np.random.default_rng(0)
    sh = (1024, 1024)
    img = expose(100.0 + _spots(sh, 400, rng), Camera(1.0, 5.0, 100.0), rng, bit_depth=16)
    truth_sig = math.sqrt(100.0 + 25.0 + 1 / 12)
    for mode in ("global", "auto"):
        b = new_estimate_background(img.astype(np.float64), None, mode, 64, 3)
        assert b.mode == "global"
        assert abs(b.global_rms / truth_sig - 1) < 0.02
        assert abs(b.global_level - 200.0) < 0.1


@pytest.mark.parametrize(
    "ny,nx,box,h,w",
    [(16, 16, 64, 1024, 1024), (6, 5, 64, 384, 320), (13, 11, 30, 384, 320), (3, 3, 7, 20, 19)]
    + [(1, 1, 64, 40, 50), (2, 1, 64, 100, 40), (96, 80, 4, 384, 320)],
)
def test_upsample_equals_cv2(ny, nx, box, h, w):
    """The numba bicubic upsampling gives cv2.resize's values (the previous code)."""
    mesh = 200 + np.random.default_rng(ny * nx).normal(0, 5, (ny, nx))
    ref = _upsample(mesh, (h, w), box)
    _close(bgmod._upsample(mesh, (h, w), box), ref, 1e-13)
    floor = float(np.median(ref))
    _close(bgmod._upsample(mesh, (h, w), box, floor), np.maximum(ref, floor), 1e-13)


# ------------------------------------------- bit identity with the round-4 start
#: the commit whose background code the one-call fast paths (sample_runs,
#: mesh_stats) must reproduce bit for bit
ROUND4 = "22b7d57"


@pytest.fixture(scope="module")
def round4():
    """estimate_background of commit ROUND4, running that commit's kernel module
    (written to a fixed temporary directory, rewritten only when it differs, so
    numba's on-disk cache of it is reused by later runs)."""
    import sys

    from _oracle import file_module

    file_module(ROUND4, "spotcli/detect/_bg_kernels.py", "bg_oracle_kernels")
    g = file_module(
        ROUND4,
        "spotcli/detect/background.py",
        "bg_oracle_background",
        [('jit.kernels("spotcli.detect._bg_kernels")', 'jit.kernels("bg_oracle_kernels")')],
    )
    yield g
    sys.modules.pop("bg_oracle_kernels", None)
    sys.modules.pop(g.__name__, None)


def _bits(x):
    a = np.asarray(x, dtype=np.float64)
    return a.shape, a.tobytes()


def _identical(a, b):
    if isinstance(b, str):
        assert a == b
        return
    assert (a.mode, _bits(a.step)) == (b.mode, _bits(b.step))
    for f in ("global_level", "global_rms", "level", "rms"):
        assert _bits(getattr(a, f)) == _bits(getattr(b, f)), f
        assert np.ndim(getattr(a, f)) == np.ndim(getattr(b, f)), f


def _extra_frames():
    """Frames beyond FRAMES for the bit-identity test: the benchmark's kind at full
    size, -0.0 pixels, values near the one-call histogram's limits (span 2**17,
    magnitude 2**31), integer data with a bool mask given as uint8, huge and
    denormal magnitudes, a frame with one non-integer pixel off the sample grid."""
    rng = np.random.default_rng(77)
    out = []
    sh = (1024, 1024)
    img = expose(100.0 + _spots(sh, 400, rng), Camera(1.0, 5.0, 100.0), rng, bit_depth=16)
    out.append(("bench_1024", img.astype(np.float64), None))
    out.append(("bench_1024_uint16", img.astype(np.uint16), None))
    m = rng.random(sh) < 0.02
    out.append(("bench_1024_mask", img.astype(np.float64), m))
    nanimg = img.astype(np.float64)
    nanimg[rng.random(sh) < 0.01] = np.nan
    nanimg[5, 7] = np.inf
    out.append(("bench_1024_nan", nanimg, None))
    sh = (256, 300)
    z = np.round(rng.normal(0.0, 2.0, sh))
    z[z == 0] = -0.0
    out.append(("negative_zero", z, None))
    span = np.round(rng.normal(500.0, 4.0, sh))
    span[0, 0] = 500.0 + 2**17 - 1  # span just below / at the histogram's limit
    out.append(("span_below", span.copy(), None))
    span[0, 0] = 500.0 + 2**17
    out.append(("span_at", span.copy(), None))
    big = np.round(rng.normal(2.0**31 - 100, 3.0, sh))
    out.append(("near_2_31", big, None))
    over = big.copy()
    over[0, 0] = 2.0**31
    out.append(("at_2_31", over, None))
    neg = -np.round(rng.normal(2.0**31 - 100, 3.0, sh))
    out.append(("near_minus_2_31", neg, None))
    out.append(("huge", np.round(rng.normal(100, 5, sh)) * 1e300, None))
    out.append(("denormal", np.round(rng.normal(100, 5, sh)) * 1e-310, None))
    frac = np.round(rng.normal(100, 5, sh))
    frac[1, 1] += 0.5  # off the 2-strided sample grid: the mesh falls back to float cells
    out.append(("one_fraction", frac, None))
    frac2 = np.round(rng.normal(100, 5, sh))
    frac2[0, 0] += 0.5  # in the sample: the former path throughout
    out.append(("fraction_in_sample", frac2, None))
    out.append(
        ("mask_uint8", np.round(rng.normal(100, 5, sh)), (rng.random(sh) < 0.1).astype(np.uint8))
    )
    out.append(("f_contig_int", np.asfortranarray(np.round(rng.normal(50, 3, sh))), None))
    allbad = np.round(rng.normal(100, 5, sh))
    out.append(("all_masked", allbad, np.ones(sh, bool)))
    out.append(("all_nan", np.full(sh, np.nan), None))
    out.append(("two_values_int", np.where(rng.random(sh) < 0.3, 10.0, 11.0), None))
    yy, xx = np.mgrid[0 : sh[0], 0 : sh[1]]
    g = expose(300.0 + 80.0 * xx / sh[1], Camera(1.0, 3.0, 100.0), rng, bit_depth=16)
    out.append(("gradient_int_auto", g, None))
    gb = g.copy()
    gb[:70, :70] = np.nan  # whole coarse boxes invalid: the fill path after mesh_stats
    out.append(("gradient_boxes_invalid", gb, None))
    return out


IDENTITY_FRAMES = FRAMES + _extra_frames()
IDENTITY_CASES = [
    (name, mode, box, filt)
    for name, _, _ in IDENTITY_FRAMES
    for mode, box, filt in (
        ("global", 64, 3),
        ("auto", 64, 3),
        ("auto", 128, 5),
        ("auto", 64, 1),
        ("auto", 64, 9),
        ("mesh", 64, 3),
        ("auto", 30, 1),
    )
]


@pytest.mark.parametrize("name,mode,box,filt", IDENTITY_CASES)
def test_bit_identical_to_round4(round4, name, mode, box, filt):
    """Every Background field bit for bit as commit ROUND4 computed it."""
    img, bad = next((i, b) for n, i, b in IDENTITY_FRAMES if n == name)
    if img.size > 300_000 and (mode, box, filt) not in (("global", 64, 3), ("auto", 64, 3)):
        pytest.skip("large frame: the default settings only")
    new = _run(new_estimate_background, img, bad, mode, box, filt)
    old = _run(round4.estimate_background, img, bad, mode, box, filt)
    _identical(new, old)


def test_fast_paths_taken():
    """The identity test reaches the one-call paths: sample_runs for integer frames
    (with and without the coarse keys), mesh_stats for the coarse mesh."""
    k = bgmod._kernels()
    calls = []
    real = bgmod._KERNELS

    class Spy:
        def __getattr__(self, name):
            f = getattr(k, name)
            if callable(f) and name in ("sample_runs", "mesh_stats", "int_runs"):

                def w(*a):
                    r = f(*a)
                    calls.append((name, r[{"sample_runs": 0, "mesh_stats": 4}.get(name, 2)]))
                    return r

                return w
            return f

    bgmod._KERNELS = Spy()
    try:
        img = next(i for n, i, b in IDENTITY_FRAMES if n == "bench_1024")
        assert new_estimate_background(img, None, "auto").mode == "global"
        assert calls == [("sample_runs", 1), ("mesh_stats", True)]
        calls.clear()
        g = next(i for n, i, b in IDENTITY_FRAMES if n == "gradient_int_auto")
        assert new_estimate_background(g, None, "auto").mode == "mesh"
        assert [c[0] for c in calls] == ["sample_runs", "mesh_stats", "mesh_stats"]
        calls.clear()
        f = next(i for n, i, b in IDENTITY_FRAMES if n == "fraction_in_sample")
        new_estimate_background(f, None, "global")
        assert calls[0] == ("sample_runs", 0)
    finally:
        bgmod._KERNELS = real


def test_median3_equals_median_nearest():
    """mesh_stats' rank-based 3x3 median picks the element the insertion sort of
    median_nearest picks (bit for bit: equal values, signed zeros, edges)."""
    k = bgmod._kernels()
    rng = np.random.default_rng(9)
    for sh in [(1, 1), (1, 5), (2, 2), (3, 7), (16, 16), (5, 1), (13, 11)]:
        for kind in range(4):
            if kind == 0:
                a = rng.normal(size=sh)
            elif kind == 1:
                a = rng.integers(0, 3, sh).astype(float)
            elif kind == 2:
                a = np.where(rng.random(sh) < 0.5, 0.0, -0.0)
            else:
                a = np.round(rng.normal(size=sh), 1)
            assert k._median3(a).tobytes() == k.median_nearest(a, 3).tobytes(), (sh, kind)


def test_quantile_table_literal_equals_scipy():
    """The clipping rounds' quantile table is written out (no scipy.special import
    on a plain run); it must be scipy's values bit for bit, and a plain run must not
    import scipy.special for it."""
    import subprocess
    import sys

    from spotcli.detect import background as bgm

    assert bgm._TAB.tobytes() == bgm.quantile_table().tobytes()
    probe = (
        "import sys, numpy as np\n"
        "from spotcli.detect.background import estimate_background\n"
        "img = np.random.default_rng(0).poisson(100.0, (64, 64)).astype(float)\n"
        "estimate_background(img, None, 'auto', 64, 3)\n"
        "print('scipy.special' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False"]
