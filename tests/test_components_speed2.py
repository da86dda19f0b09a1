"""spotcli.detect.components after issue 10's fourth round (the filter pass tests a
cheap bound before the exact 3x3 filter; glue without np.unique): every Detection
field, and the fused pass's list, equal those of commit 22b7d57 (components and
its kernels loaded from git), on the benchmark frames and hostile inputs: bad
masks and NaN (the general path), mesh maps, blends, saturation, huge, denormal
and negative values, values at the threshold, tiny and odd-shaped frames, float32,
non-contiguous and 8-bit input, list overflow."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _oracle import file_module

from spotcli.batch import Camera
from spotcli.detect import components
from spotcli.detect.background import Background, estimate_background
from spotcli.simulate import expose, place_spots, render_frame

OLD = "22b7d57"
FIELDS = ("labels", "label", "peak_x", "peak_y", "peak", "npix", "bbox", "flux", "flag")
FIELDS += ("threshold", "parent", "warning")
VARIANTS = [{}, {"deblend": False}, {"smooth": False}, {"smooth": False, "deblend": False}]


@pytest.fixture(scope="module")
def old():
    """components and _kernels of commit 22b7d57 (as file modules, so numba's cache of
    the kernels is reused)."""
    k = file_module(OLD, "spotcli/detect/_kernels.py", "components_oracle_kernels")
    m = file_module(OLD, "spotcli/detect/components.py", "components_oracle")
    m._KERNELS = k
    yield m
    for n in ("components_oracle", "components_oracle_kernels"):
        sys.modules.pop(n, None)


def assert_same(new, ref):
    for f in FIELDS:
        a, b = getattr(new, f), getattr(ref, f)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f
            np.testing.assert_array_equal(a, b, err_msg=f)
        else:
            assert a == b or (a != a and b != b), f


def both(old, img, bg, bad=None, **kw):
    new = components.detect(img, bg, bad, **kw)
    ref = old.detect(img, bg, bad, **kw)
    assert_same(new, ref)
    return new


def check_all(old, img, bad=None, modes=("global", "auto", "mesh"), **kw):
    out = None
    for mode in modes:
        bg = estimate_background(np.asarray(img, np.float64), bad, mode)
        for v in VARIANTS:
            d = both(old, img, bg, bad, **{**kw, **v})
            out = d if out is None else out
    return out


def spots(rng, shape=(256, 256), n=60, sigma=1.2, flux=2e4, min_sep=12, margin=10):
    x, y = place_spots(n, shape, min_sep, margin, rng)
    cam = Camera(1.0, 5.0, 100.0)
    return expose(render_frame(shape, x, y, sigma, sigma, flux, 100.0), cam, rng, bit_depth=16)


# --- the fused filter + threshold pass ------------------------------------------------


def _lists(k, img, lvl, t, cap=None):
    cap = img.size + 8 if cap is None else cap
    bufs = [np.empty(cap, np.int64), np.empty(cap), np.empty(cap)]
    n, mx = k.smooth_threshold(img, float(lvl), float(t), *bufs)
    return n, int(mx), [b[: min(n, cap)].copy() for b in bufs]


def assert_same_lists(old, img, lvl, t, cap=None):
    a = _lists(components.kernels(), img, lvl, t, cap)
    b = _lists(old._KERNELS, img, lvl, t, cap)
    assert a[:2] == b[:2]
    for x, y in zip(a[2], b[2], strict=True):
        assert np.array_equal(x.view(np.uint8), y.view(np.uint8))
    return a[0]


def test_fused_pass_lists_equal_the_old_kernel(old):
    rng = np.random.default_rng(0)
    img = spots(rng, (300, 301)).astype(np.float64)
    for t in (3 * 3.1, 0.0, -5.0, 100.0, 1e4, np.inf, -np.inf, np.nan):
        assert_same_lists(old, img, 100.0, t)
    assert assert_same_lists(old, img, 100.0, 9.0) > 100
    # list overflow: the count goes on, the lists keep the first cap pixels
    for cap in (1, 7, 8, 9, 100):
        assert_same_lists(old, img, 100.0, 9.0, cap)


@pytest.mark.parametrize(
    "shape",
    [(1, 1), (1, 2), (2, 1), (1, 9), (9, 1), (2, 2), (3, 7), (3, 8), (3, 9), (5, 15), (4, 16)]
    + [(7, 17), (17, 23), (8, 64), (33, 65), (64, 1), (1, 100)],
)
def test_fused_pass_tiny_and_odd_shapes(old, shape):
    rng = np.random.default_rng(sum(shape))
    for scale in (1.0, 10.0, 1000.0):
        img = rng.normal(100.0, scale, shape)
        for t in (0.0, scale, 2.5 * scale, -scale):
            assert_same_lists(old, img, 100.0, t)
    img = np.zeros(shape)
    for t in (0.0, -1e-300, -1.0, 1.0):
        assert_same_lists(old, img, 0.0, t)


def test_fused_pass_values_at_the_threshold(old):
    """Integer frames whose filtered values hit the threshold exactly (x/16 grid)."""
    rng = np.random.default_rng(1)
    img = rng.integers(0, 40, (120, 97)).astype(np.float64)
    for t in np.arange(0.0, 40.0, 1.0 / 16.0)[::7]:
        assert_same_lists(old, img, 0.0, t)
        assert_same_lists(old, img, 3.0, t - 3.0)
    big = img * 2.0**40 + 2.0**52  # large offsets: rounding in every sum
    for t in (2.0**52 + 2.0**44, 2.0**52 + 2.0**45, 2.0**52 + 2.0**40 * 20):
        assert_same_lists(old, big, 0.0, t)
        assert_same_lists(old, big, 2.0**52, t - 2.0**52)


def test_fused_pass_thresholds_one_ulp_below_filtered_values(old):
    """Thresholds at and one ulp below filtered values of float frames: the cheap
    bound's rounding differs from the filter's, so a bound without its margin fails
    here (checked: 273 of 8000 cases)."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        img = rng.normal(100, 3, (20, 24)) * rng.choice([1.0, 1e5, 1e-3])
        lvl = float(rng.choice([0.0, 100.0, float(img.mean())]))
        filt = np.empty_like(img)
        old._KERNELS.smooth_subtract(img, lvl, filt)
        for i in rng.integers(0, filt.size, 10):
            for t in (np.nextafter(filt.flat[i], -np.inf), filt.flat[i]):
                assert_same_lists(old, img, lvl, t)


def test_fused_pass_huge_tiny_and_non_finite_values(old):
    rng = np.random.default_rng(2)
    base = rng.normal(0.0, 1.0, (40, 50))
    cases = []
    for v in (1e300, 1e301, 1e305, 1.7e307, 1e308, -1e308, np.finfo(float).max):
        a = base.copy()
        a[17, 23] = v
        a[3, 0] = -v
        cases.append(a)
    cases.append(base * 1e-310)  # denormal
    cases.append(base * 5e-324)
    cases.append(base * 1e299)
    cases.append(base * 1e300)
    for v in (np.inf, -np.inf, np.nan):
        a = base.copy()
        a[20, 49] = v
        cases.append(a)
    a = np.full((30, 33), -1e308)  # row sums overflow to -inf, the filter does not
    a[10:13, 5:9] = 1e308
    cases.append(a)
    for a in cases:
        for lvl, t in ((0.0, 0.5), (0.0, -1e300), (1e300, 1.0), (0.0, 1e-320), (0.0, 0.0)):
            assert_same_lists(old, a, lvl, t)


# --- detect ------------------------------------------------------------------------


def test_benchmark_frames(old):
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from bench_pipeline import make_frames

    for f in make_frames(2):
        img = f.astype(np.float64)
        bg = estimate_background(img, None, "auto")
        for v in VARIANTS:
            assert both(old, img, bg, **v).n == 400
        both(old, f, bg)  # uint16 in


@pytest.mark.parametrize("seed", range(3))
def test_spot_frames_every_mode_and_variant(old, seed):
    rng = np.random.default_rng(seed)
    shape = [(256, 256), (200, 301), (97, 513)][seed]
    img = spots(rng, shape).astype(np.float64)
    assert check_all(old, img).n >= 30
    check_all(old, img.astype(np.float32), modes=("global",))
    big = np.zeros((shape[0], 2 * shape[1]))
    big[:, ::2] = img
    check_all(old, big[:, ::2], modes=("global",))  # non-contiguous


def test_bad_masks_nan_hot_pixels_and_saturation(old):
    rng = np.random.default_rng(5)
    img = spots(rng, (200, 240), flux=2e5).astype(np.float64)
    img = np.minimum(img, 4000.0)  # saturated plateaus
    bad = rng.random(img.shape) < 0.01
    check_all(old, img, bad)
    nan = img.copy()
    nan[rng.random(img.shape) < 0.005] = np.nan
    check_all(old, nan)
    hot = img.copy()
    hot[rng.integers(0, 200, 30), rng.integers(0, 240, 30)] = 6e4
    check_all(old, hot)


@pytest.mark.parametrize("sep_px", [2.0, 3.0, 4.5])
def test_blends(old, sep_px):
    rng = np.random.default_rng(int(sep_px * 10))
    shape = (128, 128)
    x = np.array([40.0, 40.0 + sep_px, 90.0, 90.0 + sep_px * 0.7])
    y = np.array([40.0, 41.0, 90.0, 90.0 + sep_px * 0.7])
    cam = Camera(1.0, 5.0, 100.0)
    img = expose(render_frame(shape, x, y, 1.3, 1.3, [3e4, 2e4, 5e4, 5e4], 100.0), cam, rng)
    img = img.astype(np.float64)
    for kw in ({}, {"deblend_nthresh": 8}, {"deblend_cont": 0.1}, {"gain": 4.0}):
        check_all(old, img, **kw)


def test_mesh_maps_threshold_adu_and_area_cuts(old):
    rng = np.random.default_rng(7)
    img = spots(rng, (256, 200)).astype(np.float64)
    img += np.linspace(0, 50, img.shape[1])[None, :]  # a gradient: the mesh path
    check_all(old, img, modes=("mesh",))
    bg = estimate_background(img, None, "global")
    for kw in ({"threshold_adu": 20.0}, {"min_area": 1}, {"max_area": 12}, {"threshold": 1.5}):
        both(old, img, bg, **kw)
    lvl = np.full(img.shape, 100.0)
    both(old, img, Background(lvl, np.full(img.shape, 5.0), "mesh", 100.0, 5.0))
    both(old, img, Background(100.0, np.full(img.shape, 5.0), "mesh", 100.0, 5.0))


def test_tiny_odd_and_8bit_frames(old):
    rng = np.random.default_rng(8)
    for shape in [(1, 1), (1, 5), (5, 1), (2, 2), (3, 17), (9, 9), (16, 7), (48, 48)]:
        img = rng.normal(100, 5, shape)
        img[shape[0] // 2, shape[1] // 2] += 200
        for mode in ("global",):
            bg = estimate_background(img, None, mode)
            for v in VARIANTS:
                both(old, img, bg, min_area=1, **v)
    img8 = np.clip(spots(rng, (120, 130), n=30) / 20, 0, 255).astype(np.uint8)
    check_all(old, img8, modes=("global", "auto"))
    flat = np.full((40, 40), 7.0)
    both(old, flat, estimate_background(flat, None, "global"))
    noise = rng.normal(0, 1, (300, 300))  # a noise flood (the warning)
    both(old, noise, Background(0.0, 0.3, "global", 0.0, 0.3))


def test_siblings_equal_np_unique():
    rng = np.random.default_rng(9)
    cases = [np.empty(0, np.int64), np.array([3]), np.array([1, 1, 2, 5, 5, 5, 9])]
    cases += [np.sort(rng.integers(0, 30, 50)), rng.integers(0, 30, 50)]  # unsorted too
    for r in cases:
        _, first_idx, inv = np.unique(r, return_index=True, return_inverse=True)
        parent, deblended = components._siblings(r)
        assert parent.dtype == np.int64 and deblended.dtype == bool
        np.testing.assert_array_equal(parent, first_idx[inv])
        np.testing.assert_array_equal(deblended, np.bincount(inv)[inv] > 1)


@pytest.mark.parametrize("drop", [(), (1,), (3, 7), "all"])
def test_plain_renumbering_equals_the_lookup_table(drop):
    """_deblend_lists without candidates: the identity shortcut (every component
    kept) and the lookup table give the same labels and roots."""
    rng = np.random.default_rng(5)
    nlab = 12
    plab = np.sort(rng.integers(1, nlab, 300))
    plab[:5] = np.arange(1, 6)
    plab = np.sort(np.r_[plab, np.arange(1, nlab)])
    ids = np.arange(1, nlab) if drop != "all" else np.empty(0, np.int64)
    ids = np.setdiff1d(ids, np.array(drop if drop != "all" else (), np.int64))
    rows, cols = np.divmod(np.arange(plab.size), 50)
    dv = rng.normal(10, 1, plab.size)
    lm = np.zeros(plab.size, bool)
    newl, root = components._deblend_lists(
        (20, 50), (rows, cols, plab), nlab, dv, lm, ids, 1.0, 1.0, 32, 0.005, 1.0, True
    )
    keep = np.zeros(nlab, bool)
    keep[ids] = True
    plain = np.flatnonzero(keep)
    lut = np.zeros(nlab, np.int32)
    lut[plain] = np.arange(1, plain.size + 1, dtype=np.int32)
    assert newl.dtype == np.int32
    np.testing.assert_array_equal(newl, lut[plab])
    np.testing.assert_array_equal(root, np.concatenate([[0], plain]))
