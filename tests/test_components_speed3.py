"""spotcli.detect after issue 10's fifth round (AVX2): the fused filter pass screens
vertical pair sums (or, at the edges and for large magnitudes, the raw values)
before the bound and the exact filter, the no-filter pass lists
flagged 8-pixel words without a branch per pixel. Both kernels' lists (indices,
values, raw values, count, largest magnitude) and every Detection field equal those
of commit fab07aa (components and its kernels loaded from git) on the benchmark
frames at many thresholds, list overflow, tiny and odd shapes, NaN, ±inf, huge,
denormal and negative values, tied values, non-finite or extreme levels and
thresholds, and thresholds one ulp around the listed values."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _oracle import file_module

from spotcli.batch import Camera
from spotcli.detect import components
from spotcli.detect.background import estimate_background
from spotcli.simulate import expose, place_spots, render_frame

OLD = "fab07aa"
KERNELS = ("smooth_threshold", "subtract_threshold")
FIELDS = ("labels", "label", "peak_x", "peak_y", "peak", "npix", "bbox", "flux", "flag")
FIELDS += ("threshold", "parent", "warning")


@pytest.fixture(scope="module")
def old():
    """components and _kernels of commit fab07aa (as file modules, so numba's cache of
    the kernels is reused)."""
    name = f"components_oracle_kernels_{OLD}"
    k = file_module(OLD, "spotcli/detect/_kernels.py", name)
    m = file_module(OLD, "spotcli/detect/components.py", f"components_oracle_{OLD}")
    m._KERNELS = k
    yield m
    for n in (m.__name__, name):
        sys.modules.pop(n, None)


def _lists(k, name, img, lvl, t, cap):
    bufs = [np.empty(cap, np.int64), np.empty(cap), np.empty(cap)]
    n, mx = getattr(k, name)(np.ascontiguousarray(img), float(lvl), float(t), *bufs)
    return n, int(mx), [b[: min(n, cap)].copy() for b in bufs]


def same_lists(old, name, img, lvl, t, cap=None):
    cap = img.size + 8 if cap is None else cap
    a = _lists(components.kernels(), name, img, lvl, t, cap)
    b = _lists(old._KERNELS, name, img, lvl, t, cap)
    assert a[:2] == b[:2], (name, lvl, t, cap)
    for x, y in zip(a[2], b[2], strict=True):
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8)), (name, lvl, t, cap)
    return a[0]


def spots(rng, shape=(256, 256), n=60, sigma=1.2, flux=2e4, min_sep=12, margin=10):
    x, y = place_spots(n, shape, min_sep, margin, rng)
    cam = Camera(1.0, 5.0, 100.0)
    return expose(render_frame(shape, x, y, sigma, sigma, flux, 100.0), cam, rng, bit_depth=16)


@pytest.fixture(scope="module")
def bench_frames():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from bench_pipeline import make_frames
    finally:
        sys.path.pop(0)
    return [f.astype(np.float64) for f in make_frames(2)]


@pytest.mark.parametrize("name", KERNELS)
def test_benchmark_frames_many_thresholds_and_overflow(old, bench_frames, name):
    for img in bench_frames:
        bg = estimate_background(img, None, "auto")
        for k in (0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 100.0):
            n = same_lists(old, name, img, bg.level, k * bg.rms)
            assert n > 0 or k > 10
        n = same_lists(old, name, img, bg.level, 3 * bg.rms)
        for cap in (1, 7, 8, 9, 100, n - 1, n, n + 7):
            same_lists(old, name, img, bg.level, 3 * bg.rms, cap)


@pytest.mark.parametrize("name", KERNELS)
@pytest.mark.parametrize(
    "shape",
    [(1, 1), (1, 2), (2, 1), (1, 9), (9, 1), (2, 2), (3, 7), (3, 8), (3, 9), (5, 15)]
    + [(4, 16), (7, 17), (17, 23), (8, 64), (33, 65), (64, 1), (1, 100), (9, 1025)],
)
def test_tiny_and_odd_shapes(old, name, shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(3):
        img = rng.normal(100, 10, shape)
        for t in (-50.0, 0.0, 5.0, 10.0, 20.0, 30.0):
            same_lists(old, name, img, 100.0, t)


@pytest.mark.parametrize("name", KERNELS)
@pytest.mark.parametrize("kind", range(12))
def test_hostile_values_levels_and_thresholds(old, name, kind):
    rng = np.random.default_rng(kind)
    img = rng.normal(100, 10, (67, 83))
    some = rng.random(img.shape)
    if kind == 0:
        img[some < 0.01] = np.nan
    elif kind == 1:
        img[some < 0.01] = np.inf
    elif kind == 2:
        img[some < 0.01] = -np.inf
    elif kind == 3:
        img = img * 1e300
    elif kind == 4:
        img = img * 1e-310
    elif kind == 5:
        img[some < 0.05] = 1.7e308
    elif kind == 6:
        img[some < 0.05] = -1.7e308
    elif kind == 7:
        img = -img
    elif kind == 8:
        img = np.round(img)  # ties at the threshold
    elif kind == 9:
        img[some < 0.3] = 5e299
    elif kind == 10:  # magnitudes about the pair screen's bound 2^20 (|lvl| + |t|)
        img = rng.normal(0, 1, img.shape) * 2.0**20 * 120
    else:  # pair sums that cancel: +-1e8 checkerboard rows plus noise
        sign = np.where((np.arange(img.shape[0]) % 2)[:, None] == 0, 1.0, -1.0)
        img = sign * 1.2e8 + rng.normal(0, 30, img.shape)
    fin = img[np.isfinite(img)]
    sc = float(np.abs(fin).max()) if fin.size else 1.0
    cases = [(100.0, 20.0), (100.0, 0.0), (0.0, 0.0), (sc, 0.1 * sc), (0.5 * sc, 1e-3 * sc)]
    cases += [(-1e308, 1e308), (1e308, 1e308), (1e308, -1e308), (-1e308, -1e308)]
    cases += [(np.inf, 1.0), (-np.inf, 1.0), (np.nan, 1.0), (100.0, np.inf)]
    cases += [(100.0, -np.inf), (100.0, np.nan), (1e-310, 1e-310), (0.0, -1e-320)]
    cases += [(float(v), float(u)) for v, u in rng.normal([100, 10], [20, 20], (10, 2))]
    cases += [(0.0, 1.0), (0.0, 40.0), (1e8, 100.0), (-1e8, 50.0), (100.0, 1e6)]
    with np.errstate(over="ignore", invalid="ignore"):
        for lvl, t in cases:
            same_lists(old, name, img, lvl, t)


@pytest.mark.parametrize("name", KERNELS)
def test_thresholds_one_ulp_around_listed_values(old, name):
    rng = np.random.default_rng(5)
    img = spots(rng, (40, 41), n=4, min_sep=8, margin=5).astype(np.float64)
    cap = img.size + 8
    bufs = [np.empty(cap, np.int64), np.empty(cap), np.empty(cap)]
    n, _ = getattr(old._KERNELS, name)(img, 100.0, -np.inf, *bufs)
    for v in rng.choice(bufs[1][:n], 30):
        for t in (v, np.nextafter(v, -np.inf), np.nextafter(v, np.inf)):
            same_lists(old, name, img, 100.0, t)


def test_detect_every_variant_equals_the_old_code(old, bench_frames):
    rng = np.random.default_rng(3)
    frames = [bench_frames[0], spots(rng).astype(np.float64), spots(rng, (130, 257))]
    variants = [{}, {"deblend": False}, {"smooth": False}, {"smooth": False, "deblend": False}]
    variants += [{"threshold": 1.5}, {"threshold": 8.0, "smooth": False}]
    for img in frames:
        for mode in ("global", "auto"):
            bg = estimate_background(np.asarray(img, np.float64), None, mode)
            for kw in variants:
                new = components.detect(img, bg, None, **kw)
                ref = old.detect(img, bg, None, **kw)
                for f in FIELDS:
                    a, b = getattr(new, f), getattr(ref, f)
                    if isinstance(b, np.ndarray):
                        assert a.dtype == b.dtype and a.shape == b.shape, f
                        np.testing.assert_array_equal(a, b, err_msg=f)
                    else:
                        assert a == b or (a != a and b != b), f


def _same_stats(old, *args):
    a = components.kernels().object_stats(*args)
    b = old._KERNELS.object_stats(*args)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8))


def test_object_stats_ties_only_where_a_label_has_them(old, bench_frames):
    """The tie passes (brightest pixel of a plateau) skip labels with one pixel at
    their maximum: same areas, boxes, brightest pixels and fluxes as fab07aa."""
    rng = np.random.default_rng(7)
    none = (np.empty(0, np.int64), np.empty(0, np.int32))
    img = bench_frames[0]
    bg = estimate_background(img, None, "auto")
    k = components.kernels()
    for smooth in (True, False):
        flat, dv, iv = (a.copy() for a in components._fast_list(img, bg.level, 3 * bg.rms, smooth))
        prow, pcol, plab, nlab, _, _ = k.label_list(flat, dv, *img.shape, np.inf)
        lab = plab.astype(np.int32)
        for raw in (iv, np.round(iv / 50) * 50, np.minimum(iv, 1000.0)):  # plateaus
            for lv in (np.full(1, bg.level), bg.level + rng.normal(0, 1, flat.size)):
                for ok in (np.empty(0, bool), rng.random(flat.size) < 0.9):
                    _same_stats(old, prow, pcol, lab, raw, lv, ok, nlab, *none)
    for trial in range(200):
        n, nlab = int(rng.integers(0, 300)), int(rng.integers(1, 20))
        lab = rng.integers(0, nlab, n).astype(np.int32)
        if trial % 2:
            lab.sort()
        raw = np.round(rng.normal(0, 2, n))
        if trial % 3 == 0:
            raw[rng.random(n) < 0.1] = np.nan
        if trial % 5 == 0:
            raw[rng.random(n) < 0.1] = np.inf
        ok = rng.random(n) < 0.8 if trial % 4 == 0 else np.empty(0, bool)
        lv = np.zeros(1) if trial % 2 else rng.normal(0, 1, n)
        rows, cols = rng.integers(0, 50, n), rng.integers(0, 50, n)
        _same_stats(old, rows, cols, lab, raw, lv, ok, nlab, *none)
