"""gf, mle, ga against truth, scipy/photutils oracles and the CRLB."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import run
from spotcli.crlb import crlb_xy
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch, spot_fraction


def rms_ratio(err, crlb):
    """RMS error / RMS CRLB over x and y pooled, and the 1-sigma statistical
    uncertainty of that ratio (relative std of an RMS of m samples ≈ 1/sqrt(2m))."""
    e = np.concatenate(err)
    c = np.concatenate(crlb)
    ratio = np.sqrt(np.nanmean(e**2)) / np.sqrt(np.nanmean(c**2))
    return ratio, ratio / np.sqrt(2 * np.isfinite(e).sum())


def noise_free(n=20, shape=(9, 9), sigma=1.2, sampling="integrated", seed=0, bg=5.0):
    rng = np.random.default_rng(seed)
    h, w = shape
    x = (w - 1) / 2 + rng.uniform(-1, 1, n)
    y = (h - 1) / 2 + rng.uniform(-1, 1, n)
    s = rng.uniform(0.8, 1.2, n) * sigma
    f = rng.uniform(500, 5000, n)
    data = f[:, None, None] * spot_fraction(x, y, s, s * 1.1, shape, sampling) + bg
    return from_cutouts(data, background=bg), x, y, s, s * 1.1, f


@pytest.mark.parametrize("model", ["integrated", "point"])
@pytest.mark.parametrize("method", ["gf", "mle"])
def test_noise_free_exact(method, model):
    b, x, y, sx, sy, f = noise_free(sampling=model)
    o = run(method, b, model=model)
    assert np.all(o["flag"] & Flag.FAILED == 0)
    np.testing.assert_allclose(o["x"], x, atol=1e-6)
    np.testing.assert_allclose(o["y"], y, atol=1e-6)
    np.testing.assert_allclose(o["sigma_x"], sx, rtol=1e-5)
    np.testing.assert_allclose(o["sigma_y"], sy, rtol=1e-5)
    np.testing.assert_allclose(o["flux"], f, rtol=1e-5)
    np.testing.assert_allclose(o["background"], 5.0, atol=1e-4)
    np.testing.assert_allclose(o["amplitude"], f / (2 * np.pi * sx * sy), rtol=1e-5)
    assert np.all(o["iterations"] < 30)


def test_ga_noise_free_point_exact():
    b, x, y, sx, sy, f = noise_free(sampling="point")
    o = run("ga", b)
    np.testing.assert_allclose(o["x"], x, atol=1e-9)
    np.testing.assert_allclose(o["y"], y, atol=1e-9)
    np.testing.assert_allclose(o["sigma_x"], sx, rtol=1e-9)


def _lsq_reference(cut, model, start):
    from scipy.optimize import least_squares

    h, w = cut.shape

    def resid(p):
        A, x0, y0, sx, sy, b = p
        return (A * spot_fraction(x0, y0, sx, sy, (h, w), model)[0] + b - cut).ravel()

    return least_squares(resid, start, method="lm", xtol=1e-12, ftol=1e-12).x


@pytest.mark.parametrize("model", ["integrated", "point"])
def test_gf_matches_scipy_least_squares(model):
    """Same model, same data: our batched LM and scipy's MINPACK LM agree."""
    b, t = simulate_batch(25, (7, 7), sigma=1.0, flux=3000, background=20, seed=3, sampling=model)
    o = run("gf", b, model=model)
    for k in range(b.n):
        start = [t.flux[k], t.x[k] - b.x0[k], t.y[k] - b.y0[k], 1.0, 1.0, 20.0]
        p = _lsq_reference(b.data[k], model, start)
        assert abs(o["x"][k] - b.x0[k] - p[1]) < 1e-5
        assert abs(o["y"][k] - b.y0[k] - p[2]) < 1e-5
        assert abs(o["sigma_x"][k] - p[3]) < 1e-5


def test_gf_matches_photutils_centroid_2dg():
    """photutils fits a point-sampled Gaussian2D (theta free, no constant) to the
    background-subtracted data. Noise-free with zero background the models
    coincide: agreement to 1e-5 px. With noise they differ by the extra theta
    parameter and the missing constant: agreement well inside the RMS error."""
    from photutils.centroids import centroid_2dg

    b, x, y, *_ = noise_free(n=10, shape=(9, 9), sampling="point", bg=0.0)
    o = run("gf", b, model="point")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = np.array([centroid_2dg(c) for c in b.data])
    np.testing.assert_allclose(o["x"], ref[:, 0], atol=1e-5)
    np.testing.assert_allclose(o["y"], ref[:, 1], atol=1e-5)

    cam = Camera(read_noise=5.0)
    b, t = simulate_batch(
        40, (9, 9), sigma=1.0, flux=3000, camera=cam, shot_noise=False, sampling="point", seed=4
    )
    o = run("gf", b, model="point")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = np.array([centroid_2dg(c) for c in b.data])
    rms = np.sqrt(np.mean((o["x"] - t.x) ** 2))
    assert np.sqrt(np.mean((o["x"] - ref[:, 0]) ** 2)) < 0.3 * rms


def test_mle_on_crlb_poisson_ci():
    """mle ≤ 1.05x CRLB (σ=1, Poisson + read noise), 500 spots; the bound adds
    3 statistical sigmas of the RMS estimate."""
    cam = Camera(gain=2.0, read_noise=3.0, offset=100.0)
    b, t = simulate_batch(500, (9, 9), sigma=1.0, flux=3000, background=20, camera=cam, seed=5)
    o = run("mle", b)
    cx, cy = crlb_xy(b, t.x, t.y, 1.0, 1.0, t.flux / cam.gain, 20 / cam.gain + cam.offset)
    r, s = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.05 + 3 * s
    assert r > 0.9
    # the reported uncertainty is the Fisher-information one
    np.testing.assert_allclose(
        np.sqrt(np.mean(o["err_x"] ** 2)), np.sqrt(np.mean(cx**2)), rtol=0.05
    )
    np.testing.assert_allclose(np.median(o["background"]), 20 / cam.gain + cam.offset, atol=0.5)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_mle_on_crlb_full(sigma):
    cam = Camera(gain=1.0, read_noise=2.0)
    b, t = simulate_batch(2000, (11, 11), sigma=sigma, flux=2000, background=10, camera=cam, seed=6)
    o = run("mle", b)
    cx, cy = crlb_xy(b, t.x, t.y, sigma, sigma, t.flux, 10)
    r, s = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.05 + 2 * s


def test_gf_gaussian_noise_on_crlb_ci():
    cam = Camera(read_noise=8.0)
    b, t = simulate_batch(400, (9, 9), sigma=1.0, flux=3000, camera=cam, shot_noise=False, seed=7)
    o = run("gf", b, err="robust")  # no shot noise: the camera model would not describe the data
    cx, cy = crlb_xy(b, t.x, t.y, 1.0, 1.0, t.flux, 0.0, shot_noise=False)
    r, s = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.10 + 3 * s
    # robust (HC2) uncertainty is calibrated within 10 %
    np.testing.assert_allclose(
        np.sqrt(np.mean(o["err_x"] ** 2)), np.sqrt(np.mean((o["x"] - t.x) ** 2)), rtol=0.12
    )


def test_photon_regime_ls_loses_4_3():
    """Bright spot, no background, pure shot noise: unweighted LS has ≈ 4/3 the
    RMS of the MLE (Mortensen 2010, 16/9 in variance); mle removes it."""
    b, t = simulate_batch(600, (11, 11), sigma=1.0, flux=2e4, background=0.0, seed=8)
    g = run("gf", b)
    m = run("mle", b)
    eg = np.sqrt(np.mean(np.r_[g["x"] - t.x, g["y"] - t.y] ** 2))
    em = np.sqrt(np.mean(np.r_[m["x"] - t.x, m["y"] - t.y] ** 2))
    assert 1.15 < eg / em < 1.55
    cx, cy = crlb_xy(b, t.x, t.y, 1.0, 1.0, t.flux, 0.0)
    r, s = rms_ratio([m["x"] - t.x, m["y"] - t.y], [cx, cy])
    assert r < 1.05 + 3 * s


def test_undersampled_known_sigma_mle_on_crlb():
    """σ = 0.3 (paper 001 regime) with σ known: mle sits on the known-σ CRLB."""
    b, t = simulate_batch(500, (7, 7), sigma=0.3, flux=3000, background=5, seed=9)
    o = run("mle", b, sigma=0.3)
    assert np.all(np.isfinite(o["x"]))
    cx, cy = crlb_xy(b, t.x, t.y, 0.3, 0.3, t.flux, 5.0, fit_sigma=False)
    r, s = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.05 + 3 * s


def test_undersampled_free_sigma_no_collapse_blowup():
    """Free-σ fits at σ = 0.3: collapsed fits are detected, flagged and re-fitted
    with the batch median width; no spot is lost and the error stays bounded."""
    b, t = simulate_batch(
        400, (7, 7), sigma=0.3, flux=3000, background=5, seed=10, offset_range=0.5
    )
    for method in ("gf", "mle"):
        o = run(method, b)
        assert np.all(np.isfinite(o["x"])), method
        coll = (o["flag"] & Flag.SIGMA_COLLAPSE) > 0
        assert np.all(o["sigma_x"][coll] > 0.2)
        err = np.hypot(o["x"] - t.x, o["y"] - t.y)
        assert np.max(err) < 0.25, method
        cx, cy = crlb_xy(b, t.x, t.y, 0.3, 0.3, t.flux, 5.0)
        r, _ = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
        assert r < 1.5, (method, r)


def test_fixed_sigma_and_weights():
    cam = Camera(gain=1.0, read_noise=2.0)
    b, t = simulate_batch(200, (7, 7), sigma=1.0, flux=3000, background=10, camera=cam, seed=11)
    o = run("gf", b, sigma=1.0)
    assert np.all(o["sigma_x"] == 1.0) and np.all(o["sigma_y"] == 1.0)
    w = run("gf", b, weights="camera")
    m = run("mle", b)
    ew = np.sqrt(np.mean((w["x"] - t.x) ** 2))
    em = np.sqrt(np.mean((m["x"] - t.x) ** 2))
    assert ew < 1.1 * em


def test_iteration_cap_flags_not_converged():
    b, t = simulate_batch(20, (7, 7), sigma=1.0, flux=3000, background=10, seed=12)
    o = run("gf", b, max_iter=1)
    assert np.all(o["flag"] & Flag.NOT_CONVERGED)
    assert np.all(np.isfinite(o["x"]))
    assert np.all(o["iterations"] == 1)


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"model": "gauss"}, "model"),
        ({"sigma": -1.0}, "sigma"),
        ({"max_iter": 0}, "max_iter"),
        ({"weights": "x"}, "weights"),
    ],
)
def test_bad_parameters_raise_naming_parameter(kw, name):
    b, _ = simulate_batch(2, (7, 7), seed=0)
    with pytest.raises(ValueError, match=name):
        run("gf", b, **kw)


def _bad_cutouts():
    h = w = 7
    yy, xx = np.mgrid[0:h, 0:w]
    spot = 1000 * np.exp(-((xx - 3.2) ** 2 + (yy - 2.9) ** 2) / 2.0) + 10
    cases = {}
    cases["zero"] = (np.zeros((h, w)), True)
    cases["negative"] = (-5 - np.abs(spot - 10), True)
    nan = np.full((h, w), np.nan)
    cases["nan"] = (nan, True)
    edge = 1000 * np.exp(-((xx - 6.6) ** 2 + (yy - 3.0) ** 2) / 2.0) + 10
    cases["edge"] = (edge, True)
    wide = 1000 * np.exp(-((xx - 3.0) ** 2 + (yy - 3.0) ** 2) / (2 * 8.0**2)) + 10
    cases["wider_than_window"] = (wide, True)
    few = spot.copy()
    few[:, :] = np.nan
    few[2:4, 2:4] = spot[2:4, 2:4]
    cases["four_valid"] = (few, True)
    return cases


@pytest.mark.parametrize("case", list(_bad_cutouts()))
@pytest.mark.parametrize("method", ["gf", "mle", "ga", "fgf"])
def test_bad_input_nan_and_flag(method, case):
    data, _ = _bad_cutouts()[case]
    b = from_cutouts(np.stack([data, data]), background=10.0)
    o = run(method, b)
    assert np.all(np.isnan(o["x"])) and np.all(np.isnan(o["y"]))
    assert np.all(o["flag"] & Flag.FAILED)


@pytest.mark.parametrize("method", ["gf", "mle", "fgf"])
def test_saturated_core_excluded(method):
    """Saturated pixels are excluded (paper 003 §2.4): the position stays accurate
    and the spot is flagged SATURATED."""
    b, t = simulate_batch(
        100,
        (9, 9),
        sigma=1.0,
        flux=6e4,
        background=10,
        seed=13,
        sampling="point" if method == "fgf" else "integrated",
    )
    sat = 0.5 * b.data.max(axis=(1, 2)).min()
    b2 = from_cutouts(
        np.minimum(b.data, sat), background=b.background, noise=b.noise, saturation=sat
    )
    kw = {} if method == "fgf" else {}
    o = run(method, b2, **kw)
    assert np.all(o["flag"] & Flag.SATURATED)
    assert np.all(np.isfinite(o["x"]))
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 0.05


@pytest.mark.parametrize("method", ["cg", "cgt", "wcg"])
def test_moment_err_propagation_calibrated(method):
    """err_x of the moment family (first-order propagation) matches the scatter."""
    cam = Camera(gain=1.0, read_noise=2.0)
    b, t = simulate_batch(1000, (9, 9), sigma=1.0, flux=5000, background=10, camera=cam, seed=14)
    o = run(method, b)
    e = o["x"] - t.x
    np.testing.assert_allclose(np.sqrt(np.mean(o["err_x"] ** 2)), np.std(e), rtol=0.1)


@pytest.mark.parametrize("method", ["gf", "mle"])
def test_heavily_saturated_paper_case(method, paper003_batch):
    """Paper 003 Fig. 7 end point: σ = 0.7, peak 2x saturation, 12-bit. The core
    is excluded and the fit starts from the brightest unsaturated pixels."""
    b, t = paper003_batch(200, 2.0, seed=15, gain=1e5)
    o = run(method, b, model="point")
    assert np.all(np.isfinite(o["x"]))
    assert np.all(o["flag"] & Flag.SATURATED)
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_gf_gaussian_noise_on_crlb_full(sigma):
    cam = Camera(read_noise=8.0)
    b, t = simulate_batch(
        2000, (15, 15), sigma=sigma, flux=5000, camera=cam, shot_noise=False, seed=16
    )
    o = run("gf", b)
    cx, cy = crlb_xy(b, t.x, t.y, sigma, sigma, t.flux, 0.0, shot_noise=False)
    r, s = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.10 + 2 * s


# ----------------------------------------------------------------------------- rotated elliptical fits
ELL_CAM = Camera(1.0, 3.0, 100.0)


def rotated_batch(n, flux, seed, shape=(15, 15), theta=30.0):
    return simulate_batch(
        n,
        shape,
        sigma=2.0,
        sigma_y=1.2,
        theta=theta,
        flux=flux,
        background=20.0,
        camera=ELL_CAM,
        seed=seed,
    )


@pytest.mark.parametrize("method", ["gf", "mle"])
@pytest.mark.parametrize("theta", [30.0, -75.0, 90.0])
def test_elliptical_noise_free_exact(method, theta):
    """The kernel's 2-D Gauss–Legendre pixel integral (4x4 nodes) against the
    simulator's erf x Gauss–Legendre(8) one (spotcli.model): one model."""
    b, t = simulate_batch(
        6, (15, 15), sigma=2.0, sigma_y=1.2, theta=theta, flux=2e4, background=20.0,
        camera=Camera(1.0, 0.0, 100.0), shot_noise=False, seed=1,
    )  # fmt: skip
    o = run(method, b, shape="elliptical")
    assert np.abs(o["x"] - t.x).max() < 1e-5 and np.abs(o["y"] - t.y).max() < 1e-5
    assert np.abs(o["a"] - 2.0).max() < 1e-5 and np.abs(o["b"] - 1.2).max() < 1e-5
    dth = (o["theta"] - theta + 90.0) % 180.0 - 90.0
    assert np.abs(dth).max() < 1e-4
    assert -90.0 < o["theta"].min() and o["theta"].max() <= 90.0
    assert np.all(o["flag"] == 0) and np.all(o["ncomp"] == 1)
    assert o["flux"] == pytest.approx(np.full(6, 2e4), rel=1e-5)


@pytest.mark.parametrize("flux", [2e4, 1e3])
def test_elliptical_shape_and_position_on_crlb_ci(flux):
    """Goal (issue 11): σ 2.0/1.2, θ 30°, bright and faint: a, b within 2 %,
    θ within 1°, position RMS ≤ 1.1x the CRLB of the same (rotated) model for
    the likelihood fits (mle, gf with camera weights). Unweighted gf loses the
    known LS factor under shot noise (≈1.19x bright, as for round spots)."""
    from spotcli.crlb import add_crlb

    b, t = rotated_batch(300, flux, seed=int(flux))
    for method, kw, bound in (
        ("mle", {}, 1.1),
        ("gf", {"weights": "camera"}, 1.1),
        ("gf", {}, 1.3),
    ):
        o = add_crlb(b, run(method, b, shape="elliptical", **kw))
        assert np.isfinite(o["x"]).all()
        assert np.mean(o["a"]) == pytest.approx(2.0, rel=0.02)
        assert np.mean(o["b"]) == pytest.approx(1.2, rel=0.02)
        assert abs(np.mean(o["theta"]) - 30.0) < 1.0
        r, u = rms_ratio([o["x"] - t.x, o["y"] - t.y], [o["crlb_x"], o["crlb_y"]])
        assert r < bound + 2 * u, (method, kw, r)


def test_round_shape_recovers_one_sigma_and_rotated_crlb_reduces_to_axes():
    b, t = simulate_batch(
        8, (11, 11), sigma=1.3, flux=1e4, background=10.0, shot_noise=False, seed=2
    )
    o = run("gf", b, shape="round")
    assert np.abs(o["sigma_x"] - 1.3).max() < 1e-6 and np.all(o["sigma_x"] == o["sigma_y"])
    assert np.abs(o["x"] - t.x).max() < 1e-6
    # the rotated Fisher at theta = 0, restricted to (F, x, y, cxx, cyy, b) and
    # mapped to (sx, sy) by dc/ds = 2s, is the analytic axis-aligned Fisher
    from spotcli.crlb import fisher, fisher_rotated

    fa = fisher((11, 11), 5.2, 4.7, 1.3, 1.1, 1e4, 10.0, 3.0)[0]
    fr = fisher_rotated((11, 11), 5.2, 4.7, 1.3**2, 1.1**2, 0.0, 1e4, 10.0, 3.0)[0]
    keep = [0, 1, 2, 3, 4, 6]
    T = np.diag([1.0, 1.0, 1.0, 2 * 1.3, 2 * 1.1, 1.0])
    assert T @ fr[np.ix_(keep, keep)] @ T == pytest.approx(fa, rel=1e-6)


def test_elliptical_needs_free_widths():
    b, _ = rotated_batch(2, 1e4, seed=0)
    with pytest.raises(ValueError, match="sigma"):
        run("gf", b, shape="elliptical", sigma=1.0)


# ----------------------------------------------------------------------------- joint fits of blends
PAIR_CAM = Camera(1.0, 3.0, 100.0)


def pair_batch(n, sep, seed, size=11, sigma=1.2, flux=5000.0, bg=10.0):
    """Cutouts centred on spot 1 with an equal spot 2 ``sep`` px away in a random
    direction; ``neighbors`` = spot 2's peak pixel, as detection reports it."""
    rng = np.random.default_rng(seed)
    c = (size - 1) / 2
    x1, y1 = c + rng.uniform(-0.5, 0.5, n), c + rng.uniform(-0.5, 0.5, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    x2, y2 = x1 + sep * np.cos(ang), y1 + sep * np.sin(ang)
    f = spot_fraction(np.r_[x1, x2], np.r_[y1, y2], sigma, sigma, (size, size))
    from spotcli.simulate import expose

    adu = expose(flux * (f[:n] + f[n:]) + bg, PAIR_CAM, rng)
    b = from_cutouts(adu, background=bg + 100.0, noise=np.sqrt(bg + 9.0), camera=PAIR_CAM)
    b.neighbors = np.stack([np.round(x2), np.round(y2)], axis=1)[:, None, :]
    iso = from_cutouts(flux * f[:n] + bg, background=bg + 100.0, noise=1.0, camera=PAIR_CAM)
    cx, cy = crlb_xy(iso, x1, y1, sigma, sigma, flux, bg + 100.0)
    return b, x1, y1, x2, y2, cx, cy


def test_joint_gf_equals_a_scipy_joint_least_squares_oracle():
    """The batched joint fit against scipy.optimize.least_squares on the same
    model (two pixel-integrated Gaussians, shared σx, σy and background), started
    at the truth: the same minimum on every spot."""
    from scipy.optimize import least_squares

    b, x1, y1, x2, y2, _, _ = pair_batch(25, 4.0, seed=11)
    o = run("gf", b)
    assert np.all(o["ncomp"] == 2)
    h, w = b.shape
    for i in range(b.n):

        def res(p, d=b.data[i]):
            A1, xa, ya, A2, xb, yb, sx, sy, bb = p
            f = spot_fraction([xa, xb], [ya, yb], [sx, sx], [sy, sy], (h, w))
            return (A1 * f[0] + A2 * f[1] + bb - d).ravel()

        p0 = [5000, x1[i], y1[i], 5000, x2[i], y2[i], 1.2, 1.2, 110.0]
        r = least_squares(res, p0, method="lm", xtol=1e-12, ftol=1e-12)
        assert (o["x"][i], o["y"][i]) == pytest.approx((r.x[1], r.x[2]), abs=2e-5)
        assert o["sigma_x"][i] == pytest.approx(r.x[6], abs=1e-4)


@pytest.mark.parametrize("sep", [4.0, 5.0])
def test_pair_on_isolated_crlb_ci(sep):
    """Goal (issue 8): a pair 4-5 px apart (σ 1.2, 5000 e⁻) at ≤ 1.3x the
    isolated-spot CRLB. Measured (n = 1000): mle 1.16 / 1.05, gf 1.33 / 1.23
    (the oracle's own figures; unweighted LS loses ~1.17x on isolated spots),
    gf weights=camera 1.17 / 1.06. The single fit is ~70x off."""
    b, x1, y1, _, _, cx, cy = pair_batch(300, sep, seed=int(sep))
    for method, kw, bound in (
        ("mle", {}, 1.3),
        ("gf", {"weights": "camera"}, 1.3),
        ("gf", {}, 1.4),
    ):
        o = run(method, b, **kw)
        r, u = rms_ratio([o["x"] - x1, o["y"] - y1], [cx, cy])
        assert r < bound + 2 * u, (method, kw, r)
    single = run("gf", b, joint=False)
    assert np.sqrt(np.nanmean((single["x"] - x1) ** 2)) > 5 * np.sqrt(np.mean(cx**2))


def test_joint_fit_needs_neighbours_and_falls_back():
    b, x1, y1, *_ = pair_batch(20, 5.0, seed=3)
    nb = b.neighbors.copy()
    nb[:10] = np.nan  # no neighbour known: today's single fit
    b.neighbors = nb
    o = run("mle", b)
    assert np.all(o["ncomp"][:10] == 1) and np.all(o["ncomp"][10:] == 2)
    ref = run("mle", b.take(np.arange(10)), joint=False)
    assert np.array_equal(o["x"][:10], ref["x"], equal_nan=True)


@pytest.mark.parametrize("method", ["gf", "mle"])
def test_bad_pixels_masked_stay_on_the_corrected_crlb(method):
    """3 % hot/dead pixels, masked: within 1.25x the CRLB with the same mask
    (issue 8 item 5). Measured (n = 2000): gf 1.19, mle 1.00 (clean: 1.19, 1.00)."""
    cam = Camera(1.0, 3.0, 100.0)
    b, t = simulate_batch(400, (9, 9), sigma=1.2, flux=5000, background=10.0, camera=cam, seed=3)
    rng = np.random.default_rng(5)
    bad = rng.random(b.data.shape) < 0.03
    b.data = np.where(bad, np.where(rng.random(bad.shape) < 0.5, 0.0, 65535.0), b.data)
    b.mask = b.mask & ~bad
    o = run(method, b)
    cx, cy = crlb_xy(b, t.x, t.y, 1.2, 1.2, 5000.0, 110.0)
    r, u = rms_ratio([o["x"] - t.x, o["y"] - t.y], [cx, cy])
    assert r < 1.25 + 2 * u


@pytest.mark.parametrize("method", ["gf", "mle"])
def test_joint_fit_hostile_neighbours_never_crash(method):
    """Neighbours on the spot itself, outside the window, more than max_group,
    on a masked pixel, or on empty/NaN cutouts: NaN + FAILED or a fit, no crash."""
    b, t = simulate_batch(8, (9, 9), sigma=1.2, flux=5000, background=10.0, camera=PAIR_CAM, seed=4)
    nb = np.full((8, 6, 2), np.nan)
    nb[0, 0] = (t.x[0], t.y[0])  # duplicate of the spot
    nb[1, :2] = [(-3.0, 4.0), (12.0, 4.0)]  # outside the window
    nb[2] = np.stack([np.arange(6) % 9, np.arange(6)[::-1] % 9], 1)  # more than max_group
    nb[3, 0] = (0.0, 0.0)
    b.mask[3, 0, 0] = False  # on a masked pixel
    b.data[4] = 0.0
    nb[4, 0] = (2.0, 2.0)  # empty cutout
    b.mask[5] = False
    nb[5, 0] = (2.0, 2.0)  # nothing valid
    b.neighbors = nb
    o = run(method, b, shape="elliptical")
    assert o["x"].shape == (8,) and np.all(o["ncomp"] <= 4)
    bad = ~np.isfinite(o["x"])
    assert np.all(o["flag"][bad] & Flag.FAILED)
    assert bad[4] and bad[5]
    assert o["ncomp"][0] == 1  # a neighbour on the spot's own peak is ignored
    good = ~bad
    good[2] = False  # six spurious neighbours around the spot: only "no crash"
    assert np.all(np.abs(o["x"][good] - t.x[good]) < 0.1)


def test_err_of_joint_and_elliptical_fits_matches_their_scatter():
    """err_x/err_y of the general kernel (camera-model sandwich for gf, inverse
    Fisher for mle) against the Monte Carlo scatter. Measured (n = 2000):
    0.97-1.04 for pairs at 4-5 px, 1.00-1.03 for rotated spots."""
    b, x1, y1, *_ = pair_batch(500, 4.0, seed=9)
    r, t = rotated_batch(500, 2e4, seed=5)
    for method in ("gf", "mle"):
        o = run(method, b)
        for e, d in ((o["err_x"], o["x"] - x1), (o["err_y"], o["y"] - y1)):
            assert np.median(e) / np.std(d) == pytest.approx(1.0, abs=0.15)
        o = run(method, r, shape="elliptical")
        for e, d in ((o["err_x"], o["x"] - t.x), (o["err_y"], o["y"] - t.y)):
            assert np.median(e) / np.std(d) == pytest.approx(1.0, abs=0.15)
