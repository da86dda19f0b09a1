"""spotcli.detect.badpix after the AVX2 round (band codes as float selects, one bit
per candidate byte, the eight-column pre-skip of a candidate word, prefetch): the
same mask, bit for bit, as the kernels of commit fab07aa (loaded from ``git show``)
and as the float32 reference, on frames chosen to reach the pre-skip's corners:
spot shoulders and cores with hot and dead pixels, NaN/inf/beyond-float32 values
inside a candidate word, values tied with the skip's thresholds, frame widths around
whole words, and the inputs that turn the pre-skip off (k <= 0, --mask, a noise
map). The pre-skip's logic (a subset of the old prefilter's skips) is also checked
on its own, in numpy, on random and tied 3×3 neighbourhoods."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _oracle import file_module
from hypothesis import given, settings
from hypothesis import strategies as st
from test_badpix import _inject, oracle

from spotcli.detect import badpix as bp
from spotcli.detect.background import estimate_background
from spotcli.simulate import render_frame

BEFORE = "fab07aa"  #: the kernels before the AVX2 round
ROOT = Path(__file__).resolve().parents[1]
SLACK = 1e-6  #: spotcli.detect._badpix_kernels._SLACK at BEFORE


@pytest.fixture(scope="module")
def before():
    """find_bad_pixels of commit :data:`BEFORE` (its badpix.py and kernels as
    file modules, so that numba can cache them)."""
    file_module(BEFORE, "spotcli/detect/_badpix_kernels.py", "bp_fab07aa_kernels")
    m = file_module(
        BEFORE,
        "spotcli/detect/badpix.py",
        "bp_fab07aa",
        [('"spotcli.detect._badpix_kernels"', '"bp_fab07aa_kernels"')],
    )
    yield m.find_bad_pixels
    for n in ("bp_fab07aa", "bp_fab07aa_kernels"):
        sys.modules.pop(n, None)


def _check(before, img, level, rms, bad=None, k=6.0, gain=1.0, ref=False):
    """The new mask equals fab07aa's (and the float32 reference's if ``ref``)."""
    with np.errstate(over="ignore", invalid="ignore"):
        got = bp.find_bad_pixels(img, level, rms, bad, k, gain)
        old = before(img, level, rms, bad, k, gain)
        want = oracle(img, level, rms, bad, k, gain) if ref else old
    assert got.dtype == bool and got.shape == old.shape
    diff = np.argwhere(got != old)
    assert diff.size == 0, f"{len(diff)} pixels differ, first {diff[:5].tolist()}"
    assert np.array_equal(old, want)
    assert not any(a.any() for a in bp._MARK.arrays.values())
    return int(got.sum())


def _bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from bench_pipeline import make_frames
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return make_frames(1)[0].astype(np.float64)


def test_benchmark_frame_shoulders_and_cores(before):
    """Hot pixels on the spots' shoulders, dead pixels in their cores and beside
    them, non-finite and beyond-float32 values next to spot pixels: the words the
    pre-skip judges, with and without what turns it off."""
    rng = np.random.default_rng(21)
    img = _bench()
    bg = estimate_background(img, None, "auto")
    assert _check(before, img, bg.level, bg.rms) == 0
    hot = img.copy()
    peaks = np.argwhere(img > 1200)
    sel = peaks[rng.choice(len(peaks), 400, replace=False)]
    r, c = sel[:, 0], np.clip(sel[:, 1], 1, img.shape[1] - 2)
    hot[r[:100], c[:100] + 1] = 30000.0  # a spike on a shoulder
    hot[r[100:200], c[100:200]] = 0.0  # a dead pixel in a core
    hot[r[200:250], c[200:250]] = img[r[200:250], c[200:250]] * 0.45  # just dead
    hot[r[250:300], c[250:300] - 1] = np.nan
    hot[r[300:330], c[300:330] + 1] = np.inf
    hot[r[330:350], c[330:350] - 1] = -np.inf
    hot[r[350:375], c[350:375]] = 3.5e38  # beyond float32
    hot[r[375:], c[375:] + 1] = 3.3e38
    assert _check(before, hot, bg.level, bg.rms) > 150
    assert _check(before, _inject(rng, img, 0.02), bg.level, bg.rms) > 10000
    mask = rng.random(img.shape) < 0.005
    _check(before, hot, bg.level, bg.rms, mask)
    _check(before, hot, bg.level, np.full(img.shape, bg.rms))  # noise map
    _check(before, hot, np.full(img.shape, bg.level), bg.rms)  # level map, scalar F
    for k in (-1.0, 0.0, 3.0):
        _check(before, hot, bg.level, bg.rms, k=k)


@pytest.mark.parametrize("w", [2, 3, 8, 9, 10, 15, 16, 17, 23, 24, 25, 31, 32, 33, 41])
def test_widths_around_words(before, w):
    """Candidate words at the frame's left and right edges (the scalar path) and
    the interior ones (the eight-column pre-skip)."""
    rng = np.random.default_rng(w)
    for h in (2, 3, 9):
        img = np.round(rng.normal(300, 5, (h, w)))
        img += render_frame((h, w), np.array([w / 2]), np.array([h / 2]), 0.8, 0.8, 5e3, 0)
        img.flat[rng.choice(img.size, max(1, img.size // 10), replace=False)] = rng.choice(
            [0.0, 5000.0, np.nan, 300.0], max(1, img.size // 10)
        )
        _check(before, img, 300.0, 5.0, ref=True)
        _check(before, img, 300.0, 5.0, k=-1.0, ref=True)


def test_ties_with_the_thresholds(before):
    """Neighbours at v ± F and one ulp around it, in every arrangement of the 4
    opposite pairs; big offsets where the slack is most of F."""
    rng = np.random.default_rng(8)
    nbrs = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    for base, sig in ((200.0, 11.24), (2.0**24, 0.2), (1e6, 1.0), (0.5, 1e-3)):
        F = float(np.float32(6.0 * np.sqrt(np.float32(sig) ** 2)))
        img = (
            np.round(rng.normal(base, sig, (24, 40)))
            if base > 1
            else rng.normal(base, sig, (24, 40))
        )
        for _ in range(60):
            r, c = int(rng.integers(1, 23)), int(rng.integers(9, 31))
            v = img[r, c]
            for i in rng.choice(8, int(rng.integers(3, 8)), replace=False):
                dr, dc = nbrs[i]
                d = float(rng.choice([-1.0, 1.0])) * F
                d *= float(rng.choice([1.0, 1.0 + 1e-7, 1.0 - 1e-7, 1 + 2e-6, 1 - 2e-6, 2.0]))
                x = v + d
                if rng.random() < 0.3:
                    x = np.nextafter(x, x + float(rng.choice([-1.0, 1.0])) * np.inf)
                img[r + dr, c + dc] = x
        for gain in (0.1, 1.0, 10.0):
            _check(before, img, base, sig, gain=gain)


@settings(max_examples=120, deadline=None)
@given(
    h=st.integers(2, 30),
    w=st.integers(2, 50),
    seed=st.integers(0, 2**31),
    offset=st.sampled_from([0.0, 300.0, 2.0**24, 1e9]),
    noise=st.sampled_from([0.5, 3.0, 20.0]),
    frac=st.floats(0, 0.3),
    k=st.sampled_from([-1.0, 0.0, 2.0, 6.0]),
)
def test_random(before, h, w, seed, offset, noise, frac, k):
    rng = np.random.default_rng(seed)
    img = offset + np.round(rng.normal(300, noise, (h, w)))
    for _ in range(int(rng.integers(0, 4))):
        s = float(rng.choice([0.3, 0.8, 1.5]))
        x, y = np.array([rng.uniform(0, w)]), np.array([rng.uniform(0, h)])
        img += render_frame((h, w), x, y, s, s, float(rng.choice([5e2, 5e4])), 0)
    hit = rng.random((h, w)) < frac
    img[hit] = rng.choice([0.0, offset + 5e3, np.nan, np.inf, -np.inf, 3.5e38], hit.sum())
    _check(before, img, offset + 300.0, noise, None, k, float(rng.choice([0.5, 1.0, 3.0])))


def _old_skip(x, v8, f8):
    """fab07aa's raw-value prefilter (k >= 0): True where it skips the pixel.
    ``x``: (n, 9) raw 3×3 values (x[:, 4] the centre)."""
    with np.errstate(all="ignore"):
        sx = x.sum(axis=1)
        sl = 2.0 * SLACK * (np.abs(v8) + f8) + 1e-38
        lo8, hi8, hv = v8 - f8 + sl, v8 + f8 - sl, v8 + sl
        nlo = (x <= lo8[:, None]).sum(axis=1)
        nhi = (x >= hi8[:, None]).sum(axis=1)
        mx = np.delete(x, 4, axis=1).max(axis=1)
        fin = np.isfinite(sx) & np.isfinite(v8)
        return fin & ((nlo < 5) | (mx > hv)) & (nhi < 5)


def _new_skip(x, v8, f8):
    """The eight-column pre-skip of the new kernels, per pixel."""
    with np.errstate(all="ignore"):
        sx = x.sum(axis=1)
        sl = 2.0 * SLACK * (np.abs(v8) + f8) + 1e-38
        hi8, hv = v8 + f8 - sl, v8 + sl
        mx = np.delete(x, 4, axis=1).max(axis=1)
        pairs = np.minimum(x[:, [0, 1, 2, 3]], x[:, [8, 7, 6, 5]])
        q = pairs.max(axis=1)
        fin = np.isfinite(sx) & np.isfinite(v8)
        return fin & (mx > hv) & (q < hi8) & (x[:, 4] < hi8)


@pytest.mark.parametrize("seed", range(4))
def test_preskip_is_a_subset_of_the_old_skip(seed):
    """Every pixel the pre-skip drops, fab07aa's prefilter dropped too (so neither
    judges it), on random neighbourhoods with ties at v ± F, at the slack and at
    one ulp, and with non-finite values; and the pre-skip drops most shoulders."""
    rng = np.random.default_rng(seed)
    n = 200_000
    f8 = float(rng.choice([1.0, 67.4, 1e-3]))
    v = rng.choice([200.0, 2.0**24, 1e6, 3.3e38, 0.0], n)
    step = f8 * rng.choice([0.0, 0.5, 1.0, 1.0 - 2e-6, 1.0 + 2e-6, 1.0 - 4e-6, 2.0, 5.0], (n, 9))
    with np.errstate(all="ignore"):
        x = v[:, None] + rng.choice([-1.0, 1.0], (n, 9)) * step
        ulp = rng.random((n, 9)) < 0.2
        x[ulp] = np.nextafter(x[ulp], np.where(rng.random(ulp.sum()) < 0.5, -np.inf, np.inf))
    odd = rng.random((n, 9)) < 0.01
    x[odd] = rng.choice([np.nan, np.inf, -np.inf, 3.5e38], odd.sum())
    x[:, 4] = np.where(rng.random(n) < 0.9, v, x[:, 4])
    with np.errstate(over="ignore", invalid="ignore"):
        v8 = x[:, 4].astype(np.float32).astype(np.float64)
    new, old = _new_skip(x, v8, f8), _old_skip(x, v8, f8)
    assert not (new & ~old).any()
    assert new.sum() > 0.1 * n
