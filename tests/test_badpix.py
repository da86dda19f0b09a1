"""spotcli.detect.badpix: the sparse numba test gives the same mask, bit for bit, as
the OpenCV/numpy implementation it replaced (kept here as the oracle) on clean,
hostile and tiny frames, scalar and map background, with and without a bad mask."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spotcli.batch import Camera
from spotcli.detect import badpix as bp
from spotcli.detect.background import estimate_background
from spotcli.simulate import expose, place_spots, render_frame


def oracle(
    img: np.ndarray,
    level,
    rms,
    bad: np.ndarray | None = None,
    k: float = 6.0,
    gain: float = 1.0,
) -> np.ndarray:
    """find_bad_pixels as of bb3d317 (OpenCV median, numpy float32 arithmetic), with
    plain numpy for its work arrays and its numba fill."""
    img = np.asarray(img, dtype=np.float64)
    h, w = img.shape
    lvl = np.asarray(level, dtype=np.float32)
    lvl2 = lvl.astype(np.float64) if lvl.ndim == 2 else np.full((1, 1), float(lvl))
    bad2 = bad if bad is not None else np.zeros((1, 1), bool)
    f4 = np.float32
    valid = np.isfinite(img) & ~(bad2 if bad2.shape[0] > 1 else np.zeros((h, w), bool))
    filled = np.where(valid, img, lvl2).astype(f4)  # = _kernels.fill_f32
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
        med = cv2.medianBlur(ref, 3)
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
        diff = cv2.absdiff(filled, med)
        r, c = np.divmod(np.flatnonzero(np.greater(diff, floor)), w)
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
        hot = (v - m > k * sig_v) & (mean2 < bp.RHO_MIN * ex_v - 0.5 * np.sqrt(s2))
        hot &= v >= nbmax  # a spike is the maximum of its 3×3 (not a spot's shoulder)
        # a dead pixel keeps less than DEAD_RATIO of its neighbours' signal: speckle and
        # fringes in a beam (10-15 % dips, far more than shot noise with gain 1) stay
        dead = (m - v > k * sig_m) & (v - lv < bp.DEAD_RATIO * (m - lv))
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


def _same(img, level, rms, bad=None, k=6.0, gain=1.0):
    want = oracle(img, level, rms, bad, k, gain)
    got = bp.find_bad_pixels(img, level, rms, bad, k, gain)
    assert got.dtype == bool and got.shape == want.shape
    diff = np.argwhere(got != want)
    assert diff.size == 0, f"{len(diff)} pixels differ, first {diff[:5].tolist()}"
    assert not any(a.any() for a in bp._MARK.arrays.values())  # left clean
    return want


def _frame(rng, shape=(160, 200), n=40, sigma=1.2, flux=2e4, sky=100.0):
    x, y = place_spots(n, shape, 8, 5, rng)
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    img = expose(render_frame(shape, x, y, sigma, sigma, flux, sky), cam, rng, bit_depth=16)
    return np.asarray(img, np.float64)


def _inject(rng, img, frac=0.03):
    img = img.copy()
    n = int(frac * img.size)
    idx = rng.choice(img.size, n, replace=False)
    img.flat[idx[: n // 2]] = rng.uniform(2000, 65535, n // 2)
    img.flat[idx[n // 2 :]] = rng.uniform(0, 50, n - n // 2)
    return img


def _both(img, bad=None, k=6.0, gain=1.0):
    """Scalar (auto) and map (mesh) background, as detection passes them."""
    found = 0
    for mode in ("auto", "mesh"):
        bg = estimate_background(img, bad, mode, 32, 3)
        found += _same(img, bg.level, bg.rms, bad, k, gain).sum()
    return found


@pytest.mark.parametrize("seed", range(6))
def test_clean_and_bad_pixels(seed):
    rng = np.random.default_rng(seed)
    img = _frame(rng)
    _both(img)
    assert _both(_inject(rng, img)) > 100  # the oracle finds them: the test can fail


@pytest.mark.parametrize("seed", range(3))
def test_nan_and_mask(seed):
    rng = np.random.default_rng(10 + seed)
    img = _inject(rng, _frame(rng))
    img[rng.integers(0, img.shape[0], 300), rng.integers(0, img.shape[1], 300)] = np.nan
    img[:, :2] = np.inf
    bad = rng.random(img.shape) < 0.02
    bad[40:60, 50:90] = True
    bg = estimate_background(img, bad | ~np.isfinite(img), "auto")
    assert _same(img, bg.level, bg.rms, bad).sum() > 50
    assert _same(img, bg.level, bg.rms, None).sum() > 50
    lv = np.full(img.shape, bg.level) + np.linspace(-5, 5, img.shape[1])
    _same(img, lv, np.full(img.shape, bg.rms), bad)
    _same(img, bg.level, np.full(img.shape, bg.rms), bad)  # scalar level, rms map
    _same(img, lv, bg.rms, None)  # level map, scalar rms


def test_cosmics_saturation_undersampled():
    rng = np.random.default_rng(3)
    img = _frame(rng, n=30, sigma=0.3, flux=3e4)
    img += render_frame(img.shape, np.array([60.3]), np.array([70.7]), 2.0, 2.0, 5e7, 0)
    img = np.minimum(img, 65535.0)  # a saturated star: a flat top
    for _ in range(15):  # cosmic-ray tracks and single hits
        r, c = rng.integers(5, img.shape[0] - 5), rng.integers(5, img.shape[1] - 5)
        img[r, c : c + rng.integers(1, 6)] += rng.uniform(500, 20000)
    img[0, :] += 3000.0  # a metadata row
    img[-1, -1] = 60000.0  # corners
    img[0, 0] = 0.0
    assert _both(img) > 10
    assert _both(img, k=3.0, gain=4.0) > 10


def test_laser_beam_speckle():
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:128, :150]
    beam = 20000 * np.exp(-((xx - 70) ** 2 / (2 * 25**2) + (yy - 60) ** 2 / (2 * 12**2)))
    speckle = rng.gamma(30, 1 / 30, beam.shape)
    img = rng.poisson(beam * speckle + 200).astype(np.float64)
    img.flat[rng.choice(img.size, 200, replace=False)] = 0.0
    assert _both(img) > 50


@pytest.mark.parametrize("shape", [(2, 2), (2, 5), (3, 3), (4, 7), (7, 4), (3, 16), (17, 9)])
def test_tiny_frames(shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(30):
        img = rng.normal(100, 5, shape)
        img.flat[rng.integers(0, img.size, 2)] = rng.choice([0.0, 1000.0, np.nan], 2)
        _same(img, 100.0, 5.0)
        _same(img, np.full(shape, 100.0), np.full(shape, 5.0))
        _same(img, 100.0, 5.0, rng.random(shape) < 0.2)


def test_fallbacks():
    rng = np.random.default_rng(8)
    img = _inject(rng, _frame(rng, (40, 50), n=5))
    _same(img, np.nan, 5.0)
    _same(img, 200.0, np.inf)
    lv = np.full(img.shape, 200.0)
    lv[3, 4] = np.nan
    _same(img, lv, 5.0)
    big = img.copy()
    big[5, 5] = 1e300  # beyond float32
    with np.errstate(over="ignore"):
        _same(big, 200.0, 11.0)
    _same(img, 200.0, 11.0, k=np.float64(6.0))  # float64 arithmetic


def test_benchmark_frame():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_pipeline import make_frames

    img = make_frames(1)[0].astype(np.float64)
    bg = estimate_background(img, None, "auto")
    _same(img, bg.level, bg.rms)
    rng = np.random.default_rng(1)
    assert _same(_inject(rng, img), bg.level, bg.rms).sum() > 20000
    few = img.copy()  # a few hot pixels, some beside spot cores: a short second pass
    few.flat[rng.choice(img.size, 100, replace=False)] = 65535.0
    peaks = np.argwhere(img > 1500)[::7]
    few[peaks[:, 0], np.minimum(peaks[:, 1] + 1, img.shape[1] - 1)] = 30000.0
    assert _same(few, bg.level, bg.rms).sum() > 100


@settings(max_examples=80, deadline=None)
@given(
    h=st.integers(2, 24),
    w=st.integers(2, 24),
    seed=st.integers(0, 2**31),
    noise=st.sampled_from([0.5, 3.0, 20.0]),
    frac=st.floats(0, 0.3),
    use_map=st.booleans(),
    use_bad=st.booleans(),
    k=st.sampled_from([2.0, 4.5, 6.0]),
)
def test_random_frames(h, w, seed, noise, frac, use_map, use_bad, k):
    rng = np.random.default_rng(seed)
    img = np.round(rng.normal(300, noise, (h, w)))
    hit = rng.random((h, w)) < frac
    img[hit] = rng.choice([0.0, 5000.0, np.nan, 301.0], hit.sum())
    if rng.random() < 0.5:  # a spot
        img += render_frame((h, w), np.array([w / 2]), np.array([h / 2]), 0.8, 0.8, 5e3, 0)
    level = rng.normal(300, 2, (h, w)) if use_map else 300.0
    rms = np.abs(rng.normal(noise, 0.1, (h, w))) + 0.1 if use_map else noise
    bad = rng.random((h, w)) < 0.1 if use_bad else None
    _same(img, level, rms, bad, k, float(rng.choice([0.5, 1.0, 3.0])))
