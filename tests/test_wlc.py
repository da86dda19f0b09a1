"""wlc (paper 002): window geometry, eq. 6 of the full-frame CG, exact noise-free
window expectation, background option, failures, and a small §3 reproduction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import run
from spotcli.centroid.wlc import wlc_frame
from spotcli.flags import Flag
from spotcli.simulate import render_frame, simulate_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

SHAPE = (128, 160)


def frame(x0, y0, ns=1e6, mu=0.0, sigma=3.0, shape=SHAPE):
    return render_frame(shape, [x0], [y0], [sigma], [sigma], [ns]) + mu


def window_cg(img, cx, cy, half):
    sub = img[cy - half : cy + half + 1, cx - half : cx + half + 1]
    xs = np.arange(cx - half, cx + half + 1)
    ys = np.arange(cy - half, cy + half + 1)
    return (sub.sum(0) @ xs) / sub.sum(), (sub.sum(1) @ ys) / sub.sum()


def test_full_frame_cg_offset_is_eq6():
    """E(x) = x0 - nμ/(nμ+N_s)·(x0 - x'0), x'0 the frame centre (eq. 5-6), exact for a
    noise-free frame (the spot lies well inside it)."""
    h, w = SHAPE
    mu, ns, x0 = 50.0, 1e6, 40.3
    img = frame(x0, 70.0, ns, mu)
    x = (img.sum(0) @ np.arange(w)) / img.sum()
    n = h * w
    assert x0 - x == pytest.approx(n * mu / (n * mu + ns) * (x0 - (w - 1) / 2), rel=1e-9)


def test_window_geometry_and_two_passes_exact():
    """σ = 3 px: the pixel nearest half maximum lies near the HWHM 1.18σ = 3.5 px from
    the peak → half-width round(2r) ≈ 7 → the paper's 15 × 15 window; both passes
    are exact window CGs."""
    mu = 1000.0
    img = frame(60.8, 50.3, 1e7, mu)
    x, y, info = wlc_frame(img, background=mu)
    hw = info["half"]
    assert 2.8 < info["r"] < 4.2 and hw == round(2 * info["r"])
    px, py = np.unravel_index(np.argmax(img), img.shape)[::-1]
    x1, y1 = window_cg(img, px, py, hw)
    assert info["x1"] == pytest.approx(x1, abs=1e-9) and info["y1"] == pytest.approx(y1, abs=1e-9)
    x2, y2 = window_cg(img, int(np.rint(x1)), int(np.rint(y1)), hw)
    assert x == pytest.approx(x2, abs=1e-9) and y == pytest.approx(y2, abs=1e-9)


def test_subtract_removes_dark_offset_exactly():
    img0 = frame(60.8, 50.3, 1e7, 0.0)
    img = img0 + 5e4
    xa, ya, _ = wlc_frame(img0, background=0.0)
    xb, yb, _ = wlc_frame(img, background=5e4, subtract=True)
    assert xb == pytest.approx(xa, abs=1e-9) and yb == pytest.approx(ya, abs=1e-9)
    xc, _, info = wlc_frame(img, background=5e4)  # dark kept: eq. 6 inside the window
    hw = info["half"]
    cx, cy = int(np.rint(info["x1"])), int(np.rint(info["y1"]))
    nw = (2 * hw + 1) ** 2
    ns = img0[cy - hw : cy + hw + 1, cx - hw : cx + hw + 1].sum()
    pred = xa - nw * 5e4 / (nw * 5e4 + ns) * (xa - cx)  # xa: dark-free CG, same window
    assert xc == pytest.approx(pred, abs=1e-9)


def test_halfmax_raw_differs_only_when_dark_level_is_high():
    img = frame(60.8, 50.3, 1e7, 100.0)  # peak ≈ 1.8e5 ≫ dark: same window ± 1 px
    (xr, _, ir), (xb, _, ib) = wlc_frame(img, halfmax="raw"), wlc_frame(img)
    assert abs(ir["half"] - ib["half"]) <= 1 and abs(xr - xb) < 0.05
    dark = frame(60.8, 50.3, 1e4, 1e4)  # peak 180 on a dark level of 1e4
    x, _, info = wlc_frame(dark, halfmax="raw")
    assert np.isnan(x) or info["half"] > 10  # literal m/2 picks a far background pixel
    x, _, info = wlc_frame(dark, background=1e4)
    assert info["half"] in (6, 7, 8) and np.isfinite(x)


def test_failures():
    x, y, info = wlc_frame(frame(3.0, 50.0, 1e7))  # window off the frame
    assert np.isnan(x) and np.isnan(y) and not info["ok"]
    x, _, info = wlc_frame(np.full(SHAPE, np.nan))
    assert np.isnan(x) and not info["ok"]
    b = from_cutouts(np.zeros((2, 9, 9)), background=0.0, noise=1.0)
    o = run("wlc", b)
    assert (o["flag"] & Flag.FAILED).all() and np.isnan(o["x"]).all()
    with pytest.raises(ValueError, match="'passes'"):
        wlc_frame(frame(60, 50), passes=5)


def test_batch_method_on_cutouts():
    """Bright spots in 21×21 cutouts: the window spans ±2.35σ, so the CG is biased
    towards the window centre by the truncated tails (≤ 0.05 px for a sub-pixel
    offset); the background option takes the dark offset away."""
    b, t = simulate_batch(
        500, (21, 21), sigma=1.5, flux=2e5, background=200, seed=21, camera=Camera(read_noise=3.0)
    )
    o = run("wlc", b, subtract=True)
    assert not (o["flag"] & Flag.FAILED).any()
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 0.05
    raw = run("wlc", b)
    assert np.sqrt(np.mean((raw["x"] - t.x) ** 2)) > np.sqrt(np.mean((o["x"] - t.x) ** 2))
    p3 = run("wlc", b, subtract=True, passes=3)
    assert np.sqrt(np.mean((p3["x"] - t.x) ** 2)) < 0.05


def _p002(frames):
    import seeds

    rng = np.random.default_rng(2)
    h, w = seeds.P2_SHAPE
    n = h * w
    full, win = [], []
    for _ in range(frames):
        img = seeds.p2_frame(seeds.P2_NS_100PW, rng)
        full.append(seeds.full_cg(img)[0])
        win.append(wlc_frame(img, halfmax="raw")[0])
    frac = n * seeds.P2_MU / (n * seeds.P2_MU + seeds.P2_NS_100PW)
    pred = seeds.P2_X0 - frac * (seeds.P2_X0 - (w - 1) / 2)
    return np.array(full), np.array(win), pred, seeds


def _check_p002(full, win, pred, seeds):
    n = full.size
    # eq. 6: the full-frame mean sits at the predicted offset within 5 standard errors
    assert abs(full.mean() - pred) < 5 * full.std() / np.sqrt(n) + 1e-3
    # wlc removes most of the offset (paper's bound 0.055 px for a 15 × 15 window) and
    # the fluctuation (white-noise prediction ~0.0007 px, paper measured 0.0032 px)
    assert abs(win.mean() - seeds.P2_X0) < 0.055
    assert win.std() < 0.5 * full.std()


def test_paper002_small():
    _check_p002(*_p002(15))


@pytest.mark.slow
def test_paper002_full():
    _check_p002(*_p002(500))
