"""Moment family against a plain per-spot reference, photutils and analytic noise."""

import numpy as np
import pytest

from spotcli.batch import from_cutouts
from spotcli.centroid import run
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch, spot_fraction


def _ref_cg(img, bg):
    s = img - bg
    yy, xx = np.indices(img.shape)
    return (s * xx).sum() / s.sum(), (s * yy).sum() / s.sum()


def _ref_cgt(img, t):
    s = np.where(img > t, img - t, 0.0)
    yy, xx = np.indices(img.shape)
    return (s * xx).sum() / s.sum(), (s * yy).sum() / s.sum()


def _ref_wcg(img, bg):
    s = np.clip(img - bg, 0, None) ** 2
    yy, xx = np.indices(img.shape)
    return (s * xx).sum() / s.sum(), (s * yy).sum() / s.sum()


def _ref_iwcog(img, bg, sigma, tol=1e-10, max_iter=500):
    s = np.clip(img - bg, 0, None)
    yy, xx = np.indices(img.shape)
    cx, cy = (s * xx).sum() / s.sum(), (s * yy).sum() / s.sum()
    for _ in range(max_iter):
        w = s * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2))
        nx, ny = (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()
        done = np.hypot(nx - cx, ny - cy) < tol
        cx, cy = nx, ny
        if done:
            break
    return cx, cy


@pytest.fixture(scope="module")
def noisy():
    return simulate_batch(200, (11, 11), sigma=1.3, flux=5e3, background=20, seed=3)


def test_moments_match_plain_reference(noisy):
    batch, _ = noisy
    batch.x0[:] = np.arange(batch.n) * 3  # non-trivial origins
    batch.y0[:] = 7
    out = {m: run(m, batch) for m in ("cg", "wcg")}
    t_out = run("cgt", batch, threshold=30.0)
    iw = run("iwcog", batch, sigma=1.3, tol=1e-10, max_iter=500)
    for k in range(batch.n):
        img, bg = batch.data[k], batch.background[k]
        for name, ref in (("cg", _ref_cg(img, bg)), ("wcg", _ref_wcg(img, bg))):
            assert out[name]["x"][k] == pytest.approx(ref[0] + batch.x0[k], abs=1e-10)
            assert out[name]["y"][k] == pytest.approx(ref[1] + batch.y0[k], abs=1e-10)
        rx, ry = _ref_cgt(img, 30.0)
        assert t_out["x"][k] == pytest.approx(rx + batch.x0[k], abs=1e-10)
        rx, ry = _ref_iwcog(img, bg, 1.3)
        assert iw["x"][k] == pytest.approx(rx + batch.x0[k], abs=1e-8)
        assert iw["y"][k] == pytest.approx(ry + batch.y0[k], abs=1e-8)


def test_fcg_matches_scipy_median_then_cgt(noisy):
    from scipy.ndimage import median_filter

    batch, _ = noisy
    out = run("fcg", batch, threshold=30.0)
    for k in range(0, batch.n, 17):
        filt = median_filter(batch.data[k], size=3, mode="nearest")
        rx, ry = _ref_cgt(filt, 30.0)
        assert out["x"][k] == pytest.approx(rx + batch.x0[k], abs=1e-10)
        assert out["y"][k] == pytest.approx(ry + batch.y0[k], abs=1e-10)


def test_cg_agrees_with_photutils_centroid_com(noisy):
    from photutils.centroids import centroid_com

    batch, _ = noisy
    out = run("cg", batch)
    sub = batch.subtracted()
    for k in range(batch.n):
        px, py = centroid_com(sub[k])
        assert abs(out["x"][k] - (px + batch.x0[k])) < 1e-9
        assert abs(out["y"][k] - (py + batch.y0[k])) < 1e-9


def test_cg_scatter_matches_analytic_noise_propagation():
    """Linearised CG variance: var(x) = Σ (x_i - x)² var(I_i) / F² (Poisson + read noise)."""
    n, shape, sigma, flux, bg = 3000, (9, 9), 1.2, 2e4, 30.0
    batch, truth = simulate_batch(
        n, shape, sigma=sigma, flux=flux, background=bg, offset_range=0.0, seed=11
    )
    out = run("cg", batch)
    err = out["x"] - truth.x
    frac = spot_fraction(truth.x[:1], truth.y[:1], sigma, sigma, shape)[0]
    var_pix = flux * frac + bg
    xx = np.arange(shape[1])[None, :] - truth.x[0]
    f_in = flux * frac.sum()
    predicted = np.sqrt((xx**2 * var_pix).sum()) / f_in
    measured = np.sqrt(np.mean((err - err.mean()) ** 2))
    # Relative standard error of an RMS from n samples is 1/sqrt(2n); allow 4 of them.
    assert measured == pytest.approx(predicted, rel=4 / np.sqrt(2 * n))


@pytest.mark.parametrize("method", ["cg", "cgt", "wcg", "fcg", "iwcog"])
def test_noise_free_centred_spot_is_exact(method):
    """A symmetric spot centred on a pixel or a pixel corner: every moment is exact by symmetry."""
    for c, n in ((5.0, 11), (5.5, 12)):
        frac = spot_fraction([c], [c], 1.1, 1.1, (n, n))[0] * 1e4 + 10
        b = from_cutouts(frac, background=10.0, noise=1.0)
        out = run(method, b)
        assert out["x"][0] == pytest.approx(c, abs=1e-9)
        assert out["y"][0] == pytest.approx(c, abs=1e-9)


def test_iwcog_is_unbiased_for_gaussian_spots():
    """With the weight sigma equal to the PSF sigma the IWCoG fixed point is the true centre
    (point-sampled model, large window); the integrated model adds < 1e-3 px at sigma 1.2."""
    batch, truth = simulate_batch(50, (15, 15), sigma=1.2, flux=1e4, shot_noise=False, seed=2)
    out = run("iwcog", batch, sigma=1.2, tol=1e-12, max_iter=1000)
    assert np.max(np.abs(out["x"] - truth.x)) < 1e-3
    cg = run("cg", batch)
    assert np.max(np.abs(cg["x"] - truth.x)) < 1e-3


@pytest.mark.parametrize("method", ["cg", "cgt", "wcg", "fcg", "iwcog"])
def test_failures_are_nan_and_flagged(method):
    data = np.zeros((3, 7, 7))
    data[1] = np.nan
    data[2, 3, 3] = 100.0
    mask = np.ones((3, 7, 7), bool)
    b = from_cutouts(data, mask=mask, background=0.0, noise=1.0)
    out = run(method, b)
    assert np.isnan(out["x"][:2]).all() and np.isnan(out["y"][:2]).all()
    assert (out["flag"][:2] & Flag.FAILED).all()
    if method != "fcg":  # a lone hot pixel is what the median filter removes
        assert out["x"][2] == pytest.approx(3.0) and not out["flag"][2] & Flag.FAILED


def test_iwcog_default_weight_does_not_pixel_lock_undersampled_spots():
    """With a weight as narrow as a sigma-0.4 spot the iteration locks to the pixel centre
    (errors up to 0.27 px); the default 1 px floor keeps the noise-free error below 0.1 px."""
    batch, truth = simulate_batch(
        500, (9, 9), sigma=0.4, flux=2e4, background=10, shot_noise=False, seed=1
    )
    out = run("iwcog", batch)
    assert np.max(np.abs(out["x"] - truth.x)) < 0.1


def test_moments_mask_other_spots_and_fill_isolated_bad_pixels():
    """issue 8: ``batch.others`` pixels are excluded (same as masking them by hand), and a
    masked pixel with >= 3 valid edge neighbours takes their mean (a plain reference)."""
    from spotcli.batch import SpotBatch
    from spotcli.centroid.moments import isolated

    rng = np.random.default_rng(0)
    data = rng.normal(100.0, 3.0, (2, 11, 11))
    yy, xx = np.mgrid[0:11, 0:11]
    data += 500 * np.exp(-((xx - 5.2) ** 2 + (yy - 4.9) ** 2) / 2.88)
    data[:, 1:4, 8:11] += 300.0  # a neighbour in the corner
    others = np.zeros((2, 11, 11), bool)
    others[:, 1:4, 8:11] = True

    def batch(mask, oth=None):
        return SpotBatch(data, 0, 0, mask, 100.0, 3.0, data.max(), 10, 0, others=oth)

    full = np.ones((2, 11, 11), bool)
    by_hand = run("cg", batch(full & ~others))
    via_others = run("cg", batch(full, others))
    np.testing.assert_allclose(via_others["x"], by_hand["x"])
    np.testing.assert_allclose(via_others["y"], by_hand["y"])
    assert not np.allclose(run("cg", batch(full))["x"], by_hand["x"])
    # one bad pixel in the core: filled from its four neighbours
    hole = full.copy()
    hole[:, 5, 5] = False
    filled = data.copy()
    filled[:, 5, 5] = (data[:, 4, 5] + data[:, 6, 5] + data[:, 5, 4] + data[:, 5, 6]) / 4
    b = isolated(batch(hole))
    np.testing.assert_allclose(b.data[:, 5, 5], filled[:, 5, 5])
    assert b.mask.all()
    ref = SpotBatch(filled, 0, 0, True, 100.0, 3.0, data.max(), 10, 0)
    np.testing.assert_allclose(run("cg", batch(hole))["x"], run("cg", ref)["x"])
    # a clipped window edge (at most one valid edge neighbour) stays masked
    edge = full.copy()
    edge[:, :, :2] = False
    assert not isolated(batch(edge)).mask[:, :, :2].any()
