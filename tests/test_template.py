"""tc (paper 000): PCC against a brute-force reference, grid exactness, calibration,
failure flags, and a small reproduction of Table I (full one marked slow)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import run
from spotcli.centroid.template import calibrate, fit_gaussian, pcc, shift_grid
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def point_spot(shape, x, y, sigma, amp=255.0, bg=0.0):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    return amp * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)) + bg


def test_pcc_matches_bruteforce_corrcoef():
    b, _ = simulate_batch(
        6, (7, 7), sigma=1.2, flux=3000, background=20, seed=3, camera=Camera(read_noise=2.0)
    )
    mask = np.ones((6, 7, 7), bool)
    mask[3:, 0, 0] = False  # three spots take the masked path
    mask[5, 6, :] = False
    b = from_cutouts(np.where(mask, b.data, np.nan), background=20.0, noise=2.0)
    sigma, N = 1.3, 4
    rho, dx, dy, _ = pcc(b, sigma, N=N, search=1.0)
    for s in range(b.n):
        m = b.mask[s]
        for iy in range(dy.size):
            for ix in range(dx.size):
                t = point_spot((7, 7), 3 + dx[ix], 3 + dy[iy], sigma)
                ref = np.corrcoef(b.data[s][m], t[m])[0, 1]  # eq. 10
                assert rho[s, iy, ix] == pytest.approx(ref, abs=1e-12)


def test_shift_grid_full_range_is_eq11():
    g = shift_grid(5, 8, 0.0)  # paper's FPGA: 5 × 5 spot, 40 positions per axis
    assert g.size == 40
    assert g[0] == -2.5 and g[-1] == pytest.approx(2.5 - 1 / 8)


@pytest.mark.parametrize("N", [5, 20])
def test_spot_on_grid_is_found_exactly(N):
    rng = np.random.default_rng(1)
    k = rng.integers(-N, N + 1, size=(20, 2))
    data = np.stack([point_spot((9, 9), 4 + a / N, 4 + c / N, 1.4) for a, c in k])
    b = from_cutouts(data, background=0.0, noise=0.0)
    o = run("tc", b, sigma=1.4, N=N, search=1.5)
    np.testing.assert_allclose(o["x"], 4 + k[:, 0] / N, atol=1e-12)
    np.testing.assert_allclose(o["y"], 4 + k[:, 1] / N, atol=1e-12)


def test_noise_free_error_is_grid_limited_and_refine_removes_it():
    """No noise, integrated spots, point template of the calibrated sigma: the error
    per axis is at most half a grid step (1/2N) plus the model mismatch; the
    parabola removes the grid error."""
    b, t = simulate_batch(300, (7, 7), sigma=1.25, flux=2500, shot_noise=False, seed=2)
    N = 20
    sig = calibrate(b)["sigma"]
    o = run("tc", b, sigma=sig, N=N)
    assert np.max(np.abs(o["x"] - t.x)) <= 0.5 / N + 1e-3
    assert np.max(np.abs(o["y"] - t.y)) <= 0.5 / N + 1e-3
    # uniform error over a square cell of side 1/N: mean radial error 0.3826/N
    err = np.hypot(o["x"] - t.x, o["y"] - t.y)
    assert np.mean(err) == pytest.approx(0.3826 / N, rel=0.1)
    r = run("tc", b, sigma=sig, N=N, refine=True)
    assert np.max(np.hypot(r["x"] - t.x, r["y"] - t.y)) < 1e-3


def test_calibrate_matches_model_sigma():
    """Point-sampled fit of integrated spots → sqrt(σ² + 1/12) (pixel box variance);
    integrated fit → σ."""
    b, _ = simulate_batch(64, (9, 9), sigma=1.25, flux=5e4, shot_noise=False, seed=4)
    assert calibrate(b)["sigma"] == pytest.approx(np.sqrt(1.25**2 + 1 / 12), rel=0.01)
    assert calibrate(b, sampling="integrated")["sigma"] == pytest.approx(1.25, rel=1e-4)
    f = fit_gaussian(b.data, b.mask, sampling="integrated")
    assert f["ok"].all()


def test_refined_tc_agrees_with_least_squares_oracle():
    """Max PCC = least squares with free amplitude and offset (fixed sigma), so the
    refined tc must agree with scipy's fit of the same model far below the noise."""
    from scipy.optimize import least_squares

    b, t = simulate_batch(
        20,
        (7, 7),
        sigma=1.3,
        flux=4000,
        background=50,
        seed=5,
        camera=Camera(read_noise=3.0),
        sampling="point",
    )
    sig = 1.3
    o = run("tc", b, sigma=sig, N=40, refine=True)
    yy, xx = np.mgrid[0:7, 0:7]
    diffs = []
    for s in range(b.n):

        def res(p, s=s):
            return (
                p[2] * np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * sig**2))
                + p[3]
                - b.data[s]
            ).ravel()

        p = least_squares(res, [3, 3, 200, 50]).x
        diffs.append(np.hypot(o["x"][s] - p[0], o["y"][s] - p[1]))
    noise = np.nanstd(o["x"] - t.x)
    assert np.max(diffs) < 0.1 * noise


def test_integer_shift_moves_estimate_by_one_pixel():
    base = point_spot((11, 11), 5.23, 4.91, 1.3, bg=10)
    moved = point_spot((11, 11), 6.23, 4.91, 1.3, bg=10)
    b = from_cutouts(np.stack([base, moved]), background=10.0, noise=0.0)
    o = run("tc", b, sigma=1.3, N=10, search=2.0, refine=True)
    # not exact: the finite cutout truncates the two spots differently (~1e-6)
    assert o["x"][1] - o["x"][0] == pytest.approx(1.0, abs=1e-5)


def test_masked_pixel_far_from_spot_changes_little():
    b, t = simulate_batch(
        50, (9, 9), sigma=1.2, flux=5000, background=10, seed=6, camera=Camera(read_noise=2.0)
    )
    d = b.data.copy()
    d[:, 0, 0] = np.nan
    bm = from_cutouts(d, background=10.0, noise=b.noise)
    o1 = run("tc", b, sigma=1.25, refine=True)
    o2 = run("tc", bm, sigma=1.25, refine=True)
    assert np.nanmax(np.abs(o1["x"] - o2["x"])) < 0.02


def test_failures_are_nan_and_flagged():
    rng = np.random.default_rng(7)
    noise = rng.normal(100, 3, (20, 7, 7))
    off = np.stack([point_spot((7, 7), -1.2, 3.0, 1.2, amp=2000, bg=100) for _ in range(3)])
    corner = np.stack([point_spot((7, 7), 0.3, 0.2, 1.2, bg=100) for _ in range(3)])
    good, _ = simulate_batch(
        20, (7, 7), sigma=1.2, flux=5000, background=100, seed=8, camera=Camera(read_noise=3.0)
    )
    b = from_cutouts(np.concatenate([noise, off, corner, good.data]), background=100.0, noise=3.0)
    o = run("tc", b, sigma=1.2, sampling="point", refine=True)
    assert (o["flag"][:20] & Flag.FAILED).all(), "no spot"
    assert (o["flag"][20:23] & Flag.FAILED).all(), "spot centre off the cutout"
    # spot near the corner: its window reaches off the cutout → CLIPPED, masked PCC
    assert (o["flag"][23:26] == Flag.CLIPPED).all()
    np.testing.assert_allclose(o["x"][23:26], 0.3, atol=1e-3)
    assert not (o["flag"][26:] & Flag.FAILED).any()
    assert np.isnan(o["x"][:23]).all() and np.isfinite(o["x"][23:]).all()
    wrong = run("tc", good, sigma=2.5)  # template twice as wide as the spot
    assert (wrong["flag"] & Flag.FAILED).all() and np.isnan(wrong["x"]).all()
    const = from_cutouts(np.full((2, 7, 7), 5.0), background=5.0, noise=0.0)
    assert (run("tc", const, sigma=1.2)["flag"] & Flag.FAILED).all()


def test_search_follows_the_peak_pixel_in_a_large_cutout():
    """The spot images are centred on each spot's peak pixel, so a spot 4 px off the
    centre of a 21 × 21 cutout is found as well as a central one."""
    data = np.stack(
        [point_spot((21, 21), 10.3, 9.8, 1.3, bg=5), point_spot((21, 21), 14.3, 5.8, 1.3, bg=5)]
    )
    o = run("tc", from_cutouts(data, background=5.0, noise=0.0), sigma=1.3, refine=True)
    np.testing.assert_allclose(o["x"], [10.3, 14.3], atol=1e-3)
    np.testing.assert_allclose(o["y"], [9.8, 5.8], atol=1e-3)
    assert (o["flag"] == 0).all()


def test_sigma_none_calibrates_on_the_batch():
    b, t = simulate_batch(
        30, (7, 7), sigma=1.2, flux=5000, background=10, seed=9, camera=Camera(read_noise=2.0)
    )
    o = run("tc", b, refine=True)
    assert o["sigma"][0] == pytest.approx(np.sqrt(1.2**2 + 1 / 12), rel=0.05)
    assert np.nanmean(np.hypot(o["x"] - t.x, o["y"] - t.y)) < 0.05


def test_bad_arguments_raise():
    b, _ = simulate_batch(2, (7, 7), seed=1)
    with pytest.raises(ValueError, match="'N'"):
        run("tc", b, sigma=1.0, N=0)
    with pytest.raises(ValueError, match="'sigma'"):
        run("tc", b, sigma=-1.0)
    with pytest.raises(ValueError, match="'sampling'"):
        run("tc", b, sigma=1.0, sampling="bogus")


def _table1(trials, seed=0):
    import seeds

    rng = np.random.default_rng(seed)
    img, _, _ = seeds.p0_images(32, 0.0, 0.0, rng)
    cut, _, _ = seeds.p0_cutouts(img)
    sig = calibrate(from_cutouts(cut, background=0.0, noise=0.0))["sigma"]
    return seeds.p0_run(trials, 0.0, 0.0, sig, rng), seeds.p0_run(trials, 3.0, 0.01, sig, rng)


def _check_table1(e, bad):
    # ideal spot: gray-level rounding is the only error; refined tc reaches the
    # paper's GF/tc level (0.0016/0.0017) and grid-limited tc is at 0.38/N
    assert np.mean(e["tc_refine"]) < 0.003
    assert np.mean(e["tc"]) == pytest.approx(0.3826 / 20, rel=0.15)
    assert np.mean(e["cgt"]) < 0.006 and np.mean(e["fcg"]) < 0.01
    # bad pixels (Fig. 8): tc stays at the GF level, cgt on the whole frame breaks
    assert np.nanmean(bad["tc_refine"]) < 2 * np.nanmean(bad["gf"])
    assert np.nanmean(bad["cgt"]) > 10 * np.nanmean(bad["tc_refine"])


def test_paper000_table1_small():
    _check_table1(*_table1(150))


@pytest.mark.slow
def test_paper000_table1_full():
    _check_table1(*_table1(2000))


def test_pipeline_calibrates_sigma_on_the_first_frame(tmp_path):
    """End to end: ``run_centroid(..., "tc")`` without sigma fills it from the first
    frame's spots through the registered ``calibrate`` hook and records it."""
    import pandas as pd

    from spotcli.pipeline import run_centroid
    from spotcli.simulate import simulate_sequence

    simulate_sequence(
        tmp_path,
        frames=2,
        shape=(96, 96),
        spots=6,
        min_sep=16,
        sigma_x=1.25,
        flux=3e4,
        background=50.0,
        seed=3,
    )
    res = run_centroid([str(tmp_path)], "tc", {"refine": True})
    assert res.method_params["sigma"] == pytest.approx(np.sqrt(1.25**2 + 1 / 12), rel=0.03)
    truth = pd.read_csv(tmp_path / "truth.csv")
    t = res.table
    ok = (t.flag.astype(int) & int(Flag.FAILED)) == 0
    assert ok.mean() > 0.9
    d = np.hypot(
        t.x.values[ok, None] - truth.x_true.values[None],
        t.y.values[ok, None] - truth.y_true.values[None],
    ).min(axis=1)
    assert np.median(d) < 0.05


def test_calibrate_on_junk_returns_nan_and_tc_fails_cleanly():
    junk = from_cutouts(np.zeros((3, 7, 7)), background=0.0, noise=1.0)
    assert np.isnan(calibrate(junk)["sigma"])
    o = run("tc", junk)
    assert (o["flag"] & Flag.FAILED).all() and np.isnan(o["x"]).all()
