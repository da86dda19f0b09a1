"""spotcli.detect.badpix after the per-frame speed work of issue 10 (band codes from
the float64 frame, raw-value prefilter, second pass from the frame around sparse
marks): the same mask, bit for bit, as the float32 reference of tests/test_badpix.py
and as the sparse kernels of commit 22b7d57 (loaded from ``git show``), on frame
types chosen to hit the prefilter's corners: float32 rounding ties of big values,
a level far above the noise, tiny and zero noise, negative/zero ``k``, values near
the float32 limit, NaN/inf next to spot cores, masks, maps, 8-bit data, float32 and
non-contiguous input, odd shapes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _oracle import file_module
from hypothesis import given, settings
from hypothesis import strategies as st
from test_badpix import _frame, _inject, oracle

from spotcli.batch import Camera
from spotcli.detect import badpix as bp
from spotcli.detect.background import estimate_background
from spotcli.simulate import expose, place_spots, render_frame

BEFORE = "22b7d57"  #: the sparse kernels before this round's speed work
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def before():
    """find_bad_pixels of commit :data:`BEFORE` (its badpix.py and kernels as
    file modules, so that numba can cache them)."""
    file_module(BEFORE, "spotcli/detect/_badpix_kernels.py", "bp_before_kernels")
    m = file_module(
        BEFORE,
        "spotcli/detect/badpix.py",
        "bp_before",
        [('"spotcli.detect._badpix_kernels"', '"bp_before_kernels"')],
    )
    yield m.find_bad_pixels
    for n in ("bp_before", "bp_before_kernels"):
        sys.modules.pop(n, None)


def _check(before, img, level, rms, bad=None, k=6.0, gain=1.0):
    """The new mask equals the reference's and the 22b7d57 kernels'; marks left clean."""
    with np.errstate(over="ignore", invalid="ignore"):  # the fallback's casts
        got = bp.find_bad_pixels(img, level, rms, bad, k, gain)
        want = oracle(img, level, rms, bad, k, gain)
        old = before(img, level, rms, bad, k, gain)
    assert got.dtype == bool and got.shape == want.shape
    diff = np.argwhere(got != want)
    assert diff.size == 0, f"{len(diff)} pixels differ, first {diff[:5].tolist()}"
    assert np.array_equal(got, old)
    assert not any(a.any() for a in bp._MARK.arrays.values())
    return int(got.sum())


def _bench(n=1):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from bench_pipeline import make_frames
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return [f.astype(np.float64) for f in make_frames(n)]


def test_benchmark_frames(before):
    rng = np.random.default_rng(2)
    img = _bench()[0]
    bg = estimate_background(img, None, "auto")
    mesh = estimate_background(img, None, "mesh", 32, 3)
    assert _check(before, img, bg.level, bg.rms) == 0
    _check(before, img, mesh.level, mesh.rms)
    for frac in (0.001, 0.01, 0.03):
        bad_img = _inject(rng, img, frac)
        assert _check(before, bad_img, bg.level, bg.rms) > 0.5 * frac * img.size
    hot = img.copy()  # hot pixels on spot cores' shoulders and dead pixels in cores
    peaks = np.argwhere(img > 1500)[::5]
    hot[peaks[:, 0], np.minimum(peaks[:, 1] + 1, img.shape[1] - 1)] = 40000.0
    hot[peaks[::2, 0], peaks[::2, 1]] = 0.0
    hot[rng.integers(0, 1024, 50), rng.integers(0, 1024, 50)] = np.nan
    assert _check(before, hot, bg.level, bg.rms) > 50
    mask = rng.random(img.shape) < 0.01
    _check(before, hot, bg.level, bg.rms, mask)
    _check(before, hot, mesh.level, mesh.rms, mask)


def test_input_types(before):
    """float32, uint16-valued, 8-bit, non-contiguous and odd-shaped frames."""
    rng = np.random.default_rng(4)
    img = _inject(rng, _frame(rng, (97, 131), n=20), 0.02)
    bg = estimate_background(img, None, "auto")
    _check(before, img.astype(np.float32), bg.level, bg.rms)
    _check(before, img[::2, ::3], bg.level, bg.rms)
    _check(before, np.asfortranarray(img), bg.level, bg.rms)
    _check(before, img.T, bg.level, bg.rms)
    x, y = place_spots(15, (64, 80), 6, 4, rng)
    cam = Camera(gain=1.0, read_noise=1.0, offset=10.0)
    img8 = expose(render_frame((64, 80), x, y, 1.0, 1.0, 800, 5.0), cam, rng, bit_depth=8)
    img8 = np.asarray(img8, np.float64)
    img8.flat[rng.choice(img8.size, 40, replace=False)] = 255.0
    bg8 = estimate_background(img8, None, "auto")
    assert _check(before, img8, bg8.level, bg8.rms) > 10
    for shape in ((2, 300), (300, 2), (5, 17), (17, 5), (9, 9), (33, 65)):
        im = _inject(
            rng, _frame(rng, shape, n=2) if min(shape) >= 33 else rng.normal(100, 5, shape)
        )
        _check(before, im, 100.0, 5.0)
        _check(before, im, np.full(shape, 100.0), np.full(shape, 5.0))


def test_rounding_corners(before):
    """Values whose float32 roundings tie or overflow, a level far above the noise,
    tiny and zero noise, k <= 0: the derivations' slacks and the degenerate band."""
    rng = np.random.default_rng(6)
    base = np.round(rng.normal(0, 3, (40, 48)))
    for off in (2.0**24, 2.0**25 + 1, 1e9, -(2.0**24)):
        img = base + off  # neighbours that differ by 1 round to the same float32
        img[10, 10] += 200.0
        img[20, 20:23] = off + 64.0  # a plateau
        img[30, 30] = off - 200.0
        _check(before, img, off, 3.0)
        _check(before, img, float(off + 1), 0.2)  # |level| / tau huge
    img = base + 100.0
    img[5, 5] = 3.0e38  # near the float32 limit (finite)
    img[6, 6] = 3.5e38  # beyond it
    _check(before, img, 100.0, 3.0)
    img[6, 6] = -1e39
    _check(before, img, 100.0, 3.0)
    img = base + 100.0
    img[7, 7] = np.inf
    img[8, 8] = -np.inf
    img[9, 9:12] = np.nan
    img[12, 12] = 5000.0
    for rms in (3.0, 1e-3, 1e-30, 1e-40, 0.0):
        _check(before, img, 100.0, rms)
    for k in (0.0, -1.0, 0.5, 30.0):
        _check(before, img, 100.0, 3.0, k=k)
    tiny = (base + 100.0) * 1e-20  # values near the float32 normal range
    tiny[3, 3] *= 50
    _check(before, tiny, 1e-18, 3e-20)
    _check(before, tiny * 1e-18, 1e-36, 3e-38)


def test_maps_and_masks(before):
    rng = np.random.default_rng(7)
    img = _inject(rng, _frame(rng, (120, 140), n=30), 0.01)
    img[rng.integers(0, 120, 40), rng.integers(0, 140, 40)] = np.nan
    lv = 100.0 + np.linspace(-30, 30, 140)[None, :] + np.zeros((120, 1))
    rms = np.full(img.shape, 11.0)
    rms[50:60, 50:60] = 0.0  # zero noise in a patch
    bad = rng.random(img.shape) < 0.05
    for b in (None, bad, np.zeros(img.shape, bool), np.ones(img.shape, bool)):
        _check(before, img, lv, rms, b)
        _check(before, img, 100.0, rms, b)
        _check(before, img, lv, 11.0, b)
        _check(before, img, 100.0, 11.0, b)


@settings(max_examples=150, deadline=None)
@given(
    h=st.integers(2, 40),
    w=st.integers(2, 40),
    seed=st.integers(0, 2**31),
    scale=st.sampled_from([1e-6, 1.0, 1e3, 1e7]),
    offset=st.sampled_from([0.0, 300.0, -50.0, 2.0**24]),
    noise=st.sampled_from([0.0, 0.5, 3.0, 20.0]),
    frac=st.floats(0, 0.4),
    use_map=st.booleans(),
    use_bad=st.booleans(),
    f32=st.booleans(),
    k=st.sampled_from([-1.0, 0.0, 2.0, 4.5, 6.0]),
)
def test_random(before, h, w, seed, scale, offset, noise, frac, use_map, use_bad, f32, k):
    rng = np.random.default_rng(seed)
    img = offset + scale * np.round(rng.normal(300, noise, (h, w)))
    hit = rng.random((h, w)) < frac
    img[hit] = rng.choice(
        [0.0, offset + scale * 5000.0, np.nan, np.inf, offset + scale * 301.0], hit.sum()
    )
    if rng.random() < 0.5:  # a spot, maybe undersampled
        s = float(rng.choice([0.3, 0.8, 1.5]))
        img += scale * render_frame((h, w), np.array([w / 2]), np.array([h / 2]), s, s, 5e3, 0)
    if f32:
        img = img.astype(np.float32)
    lvl = offset + scale * 300.0
    level = lvl + scale * rng.normal(0, 2, (h, w)) if use_map else lvl
    rms = scale * (np.abs(rng.normal(noise, 0.1, (h, w))) + 0.1) if use_map else scale * noise
    bad = rng.random((h, w)) < 0.1 if use_bad else None
    _check(before, img, level, rms, bad, k, float(rng.choice([0.5, 1.0, 3.0])))
