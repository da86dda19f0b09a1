"""eiwa (paper 001): numba kernel against a plain-Python reference of eq. 41/47-49,
physics of the thresholded window CG (eq. 9), flags, and a small §III-C run."""

from __future__ import annotations

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import run
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch, spot_fraction


def reference(img, T, K, alpha0=0.0, beta=0.0005, eps=0.005, max_iter=50, skip=False):
    """Obvious per-pixel implementation of the paper's loop (background-subtracted img)."""
    h, w = img.shape
    W = {(r, c) for r in range(h) for c in range(w) if img[r, c] > T}
    if not W:
        return np.nan, np.nan, 0

    def cg(W):
        s = sum(img[p] for p in W)
        return sum(img[p] * p[1] for p in W) / s, sum(img[p] * p[0] for p in W) / s

    cx, cy = cg(W)
    alpha, k = alpha0, 0
    while k < max_iter:
        k += 1
        alpha += beta
        Is = sum(img[p] for p in W)
        infl = {
            p: np.hypot(p[1] - cx, p[0] - cy) * (img[p] + np.sqrt(max(img[p], 0) / K)) / Is
            for p in W
        }
        Wn = {p for p in W if infl[p] > alpha}
        if not Wn or sum(img[p] for p in Wn) <= 0:
            break
        nx, ny = cg(Wn)
        shift = np.hypot(nx - cx, ny - cy)
        changed = Wn != W
        W, cx, cy = Wn, nx, ny
        if skip and not changed:
            continue
        if shift <= eps:
            break
    return cx, cy, k


@pytest.mark.parametrize(
    "gain,alpha0,skip",
    [(1.0, 0.0, False), (4.0, 0.01, False), (0.5, 0.003, False), (1.0, 0.0, True)],
)
def test_kernel_matches_reference(gain, alpha0, skip):
    cam = Camera(gain=gain, read_noise=gain)
    b, _ = simulate_batch(40, (7, 7), sigma=0.6, flux=2000 * gain, camera=cam, seed=11)
    o = run("eiwa", b, threshold=3.0, alpha0=alpha0, skip=skip, max_iter=30)
    sub = b.subtracted()
    for s in range(b.n):
        x, y, k = reference(sub[s], 3.0, gain, alpha0=alpha0, skip=skip, max_iter=30)
        assert o["x"][s] == pytest.approx(x, abs=1e-12)
        assert o["y"][s] == pytest.approx(y, abs=1e-12)
        assert o["iterations"][s] == k


def test_zero_iterations_is_window_cg_without_threshold_subtraction():
    b, _ = simulate_batch(
        30, (9, 9), sigma=0.8, flux=3000, background=5, seed=12, camera=Camera(read_noise=1.0)
    )
    o = run("eiwa", b, threshold=6.0, max_iter=0)
    sub = b.subtracted()
    w = np.where(sub > 6.0, sub, 0.0)
    xx = np.arange(9)
    np.testing.assert_allclose(o["x"], (w.sum(1) @ xx) / w.sum((1, 2)), atol=1e-12)
    np.testing.assert_allclose(o["y"], (w.sum(2) @ xx) / w.sum((1, 2)), atol=1e-12)


def test_threshold_cg_fluctuation_matches_eq9():
    """Random part of the window CG, eq. 9: var(x) = Σ (x_k - x_c)² σ_k² / I²,
    σ_k² = g_k/K + σ_s² over the window, for a fixed well-above-threshold window."""
    x0, y0, n = 4.0, 4.0, 4000  # window = the 3×3 core, all pixels far from T
    cam = Camera(gain=1.0, read_noise=1.0)
    b, _ = simulate_batch(n, (9, 9), sigma=0.6, flux=2000, camera=cam, x=x0, y=y0, seed=13)
    T = 30.0
    o = run("eiwa", b, threshold=T, max_iter=0)
    g = 2000 * spot_fraction([x0], [y0], [0.6], [0.6], (9, 9))[0]
    win = g > T
    sd = np.sqrt(g + 1.0)
    # the window must be fixed: every pixel at least 5 sigma away from the threshold
    assert (np.abs(g - T) > 5 * sd).all()
    xx = np.arange(9)[None, :]
    xc = (g * win * xx).sum() / (g * win).sum()
    pred = np.sqrt((((xx - xc) ** 2) * (g + 1.0) * win).sum()) / (g * win).sum()
    # RMS of an RMS from n samples: relative standard error 1/sqrt(2n) ≈ 1.1 %
    assert np.std(o["x"]) == pytest.approx(pred, rel=5 / np.sqrt(2 * n))


def test_accuracy_well_sampled_spots():
    """σ = 1.2 px, 2e4 e⁻: the CG shot-noise limit is σ/sqrt(F) ≈ 0.008 px per axis;
    with read noise and truncation below 3σ_noise the error stays within 3× that."""
    b, t = simulate_batch(
        2000, (11, 11), sigma=1.2, flux=2e4, background=10, seed=14, camera=Camera(read_noise=2.0)
    )
    o = run("eiwa", b)
    limit = 1.2 / np.sqrt(2e4)
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 3 * limit
    assert abs(np.mean(o["x"] - t.x)) < 5 * limit / np.sqrt(b.n) + 2e-3


def test_flags():
    empty = from_cutouts(np.zeros((3, 7, 7)), background=0.0, noise=1.0)
    o = run("eiwa", empty)
    assert (o["flag"] & Flag.FAILED).all() and np.isnan(o["x"]).all()
    b, _ = simulate_batch(20, (7, 7), sigma=0.8, flux=2000, seed=15, camera=Camera(read_noise=1))
    o = run("eiwa", b, threshold=0.5, alpha0=0.02, eps=0.0, max_iter=1)
    assert (o["flag"] & Flag.NOT_CONVERGED).any()
    assert np.isfinite(o["x"]).all()
    # spot on the cutout edge: window touches it → CLIPPED (position kept)
    img = 2000 * spot_fraction([0.2], [3.0], [0.8], [0.8], (7, 7))
    o = run("eiwa", from_cutouts(img, background=0.0, noise=1.0))
    assert o["flag"][0] & Flag.CLIPPED and np.isfinite(o["x"][0])
    with pytest.raises(ValueError, match="'beta'"):
        run("eiwa", b, beta=-1.0)


def _p001(trials, positions):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import seeds

    data = seeds.p1_batches(trials, positions, np.random.default_rng(1))
    truth = [t for _, t in data]
    res = {}
    for key, name, kw in (
        ("thr", "eiwa", {"threshold": 6.0, "max_iter": 0}),
        ("eiwa", "eiwa", {}),
        ("cg", "cg", {}),
    ):
        est = [(o["x"], o["y"]) for o in (run(name, b, **kw) for b, _ in data)]
        res[key] = seeds.p1_metrics(est, truth)["rms_x"]
    return res


def _check_p001(r):
    # shot-noise limit of the 3×3 core of a σ = 0.3 spot with 2000 e⁻ is ≈ 0.009 px;
    # the paper's EIWA figure is 0.0094 px. Our threshold CG is already there, so EIWA
    # may not improve on it by more than the statistical error; it must not be worse.
    assert 0.007 < r["thr"] < 0.012
    assert r["eiwa"] < 1.1 * r["thr"]
    assert r["cg"] > r["thr"]  # all 81 pixels: read noise far from the spot adds up


def test_paper001_small():
    _check_p001(_p001(150, 6))


@pytest.mark.slow
def test_paper001_full():
    _check_p001(_p001(1000, 20))
