"""Shape and photometry columns (spotcli.columns) against SEP, the truth of
simulated rotated spots, and their own Monte Carlo scatter."""

from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera, SpotBatch
from spotcli.columns import FWHM_PER_SIGMA, spot_columns
from spotcli.model import spot_fraction

DATA = Path(__file__).resolve().parent / "data"


def _batch(img, footprint=None, background=0.0, noise=1.0, camera=None):
    img = np.asarray(img, dtype=float)
    if img.ndim == 2:
        img = img[None]
    return SpotBatch(
        img, 0, 0, True, background, noise, 0, 0, 0, camera=camera or Camera(), footprint=footprint
    )


def _rotated(sa, sb, theta, n=41, x=20.2, y=19.7, flux=1e6, sampling="integrated"):
    return flux * spot_fraction(x, y, sa, sb, (n, n), sampling=sampling, theta=theta)[0]


@pytest.mark.parametrize("theta", [-60.0, -10.0, 0.0, 30.0, 45.0, 89.0])
def test_shape_truth_rotated_point_sampled(theta):
    # point-sampled Gaussian over a wide window: the moments are sigma exactly
    img = _rotated(2.0, 1.2, theta, sampling="point")
    c = spot_columns(_batch(img, footprint=np.ones_like(img, bool)), {})
    assert c["a"][0] == pytest.approx(2.0, rel=2e-4)
    assert c["b"][0] == pytest.approx(1.2, rel=2e-4)
    assert ((c["theta"][0] - theta + 90) % 180 - 90) == pytest.approx(0.0, abs=0.01)
    assert c["fwhm"][0] == pytest.approx(FWHM_PER_SIGMA * np.sqrt((4 + 1.44) / 2), rel=2e-4)
    assert c["ellipticity"][0] == pytest.approx(1 - 1.2 / 2.0, abs=2e-4)


def test_shape_truth_pixel_integrated():
    # a pixel-integrated spot has the pixel's own variance 1/12 px² added on each axis
    img = _rotated(2.0, 1.2, 30.0)
    c = spot_columns(_batch(img, footprint=np.ones_like(img, bool)), {})
    assert c["a"][0] == pytest.approx(np.sqrt(4 + 1 / 12), rel=1e-3)
    assert c["b"][0] == pytest.approx(np.sqrt(1.44 + 1 / 12), rel=1e-3)
    assert c["theta"][0] == pytest.approx(30.0, abs=0.05)


def test_theta_convention_from_x_toward_y():
    # elongated along the array diagonal row = col: +x toward +y is +45 deg
    yy, xx = np.mgrid[0:31, 0:31]
    u, v = (xx - 15 + yy - 15) / np.sqrt(2), (xx - 15 - (yy - 15)) / np.sqrt(2)
    img = np.exp(-0.5 * (u**2 / 9 + v**2 / 1))
    c = spot_columns(_batch(img, np.ones_like(img, bool)), {})
    assert c["theta"][0] == pytest.approx(45.0, abs=1e-6)
    c = spot_columns(_batch(img.T[::-1], np.ones_like(img, bool)), {})  # mirrored: -45
    assert c["theta"][0] == pytest.approx(-45.0, abs=1e-6)
    tall = np.exp(-0.5 * ((xx - 15) ** 2 + (yy - 15) ** 2 / 9))
    c = spot_columns(_batch(tall, np.ones_like(img, bool)), {})
    assert c["theta"][0] == pytest.approx(90.0, abs=1e-6)  # major along y; range (-90, 90]


def test_noisy_rotated_spots_with_threshold_footprint():
    rng = np.random.default_rng(3)
    n, truth = 200, (np.sqrt(4 + 1 / 12), np.sqrt(1.44 + 1 / 12), 30.0)
    img = _rotated(2.0, 1.2, 30.0, flux=2e5) + rng.normal(0, 1.0, (n, 41, 41))
    c = spot_columns(_batch(img, None, noise=1.0), {})  # fallback footprint: > 3 noise
    # a bright spot (peak ~ 1.3e4 noise): the isophote truncates little
    assert np.median(c["a"]) == pytest.approx(truth[0], rel=0.02)
    assert np.median(c["b"]) == pytest.approx(truth[1], rel=0.02)
    assert np.median(c["theta"]) == pytest.approx(truth[2], abs=0.3)


def test_against_sep_on_the_sep_image():
    sep = pytest.importorskip("sep")
    from astropy.io import fits

    d = fits.getdata(DATA / "sep" / "image.fits").astype(np.float64)
    bkg = sep.Background(d)
    ds = d - bkg.back()
    # no filter: SEP's moments then use the unfiltered pixel values, as ours do
    obj, seg = sep.extract(ds, 1.5, err=bkg.globalrms, segmentation_map=True, filter_kernel=None)
    keep = obj["flag"] == 0  # merged (deblended) objects use SEP's "robust" barycentre
    obj = obj[keep]
    ids = np.flatnonzero(keep) + 1
    r = 20
    pad = np.pad(ds, r)
    pseg = np.pad(seg, r)
    xc = np.round(obj["x"]).astype(int)
    yc = np.round(obj["y"]).astype(int)
    rows = yc[:, None, None] + np.arange(2 * r + 1)[None, :, None]
    cols = xc[:, None, None] + np.arange(2 * r + 1)[None, None, :]
    cut = pad[rows, cols]
    fp = pseg[rows, cols] == ids[:, None, None]
    assert (fp.sum(axis=(1, 2)) == obj["npix"]).all()  # whole footprints inside the cutouts
    c = spot_columns(_batch(cut, footprint=fp), {})
    assert len(obj) > 80
    np.testing.assert_allclose(c["a"], obj["a"], rtol=1e-5)
    np.testing.assert_allclose(c["b"], obj["b"], rtol=1e-5)
    round_ = (obj["a"] - obj["b"]) < 0.02 * obj["a"]
    dth = (c["theta"] - np.degrees(obj["theta"]) + 90) % 180 - 90
    assert np.abs(dth[~round_]).max() < 0.01


def test_snr_and_flux_err_against_monte_carlo():
    rng = np.random.default_rng(7)
    n, h, gain, rn, bg = 3000, 21, 2.0, 5.0, 100.0
    for flux in (2000.0, 2e4):
        mu = flux * spot_fraction(10.3, 9.8, 2.0, 1.2, (h, h), theta=30.0)[0] + bg
        e = rng.poisson(np.broadcast_to(mu, (n, h, h))) + rng.normal(0, rn, (n, h, h))
        b = _batch(e / gain, None, bg / gain, np.sqrt(bg + rn**2) / gain, Camera(gain, rn, 0.0))
        c = spot_columns(b, {})
        wsum = b.subtracted().sum(axis=(1, 2))
        # the scatter of the window sum is what flux_err predicts (std of std ~1.3 %)
        assert np.median(c["flux_err"]) == pytest.approx(wsum.std(), rel=0.05)
        assert np.median(c["snr"]) == pytest.approx(wsum.mean() / wsum.std(), rel=0.05)


def test_existing_keys_win_and_feed_fwhm():
    img = _rotated(2.0, 1.2, 30.0)
    b = _batch(img, np.ones_like(img, bool))
    out = {
        "a": np.array([3.0]),
        "b": np.array([1.5]),
        "flux_err": np.array([10.0]),
        "flux": np.array([100.0]),
    }
    c = spot_columns(b, out)
    assert "a" not in c and "b" not in c and "flux_err" not in c
    assert c["theta"][0] == pytest.approx(30.0, abs=0.05)
    assert c["ellipticity"][0] == pytest.approx(0.5)
    assert c["fwhm"][0] == pytest.approx(FWHM_PER_SIGMA * np.sqrt((9 + 2.25) / 2))
    assert c["snr"][0] == pytest.approx(10.0)
    full = {k: np.zeros(1) for k in ("a", "b", "theta", "fwhm", "ellipticity", "snr", "flux_err")}
    assert spot_columns(b, full) == {}


def test_empty_and_failed_spots():
    b = _batch(np.zeros((2, 9, 9)), np.zeros((2, 9, 9), bool))
    c = spot_columns(b, {})
    assert all(v.shape == (2,) for v in c.values())
    assert np.isnan(c["a"]).all() and np.isnan(c["theta"]).all()
    empty = spot_columns(_batch(np.zeros((0, 9, 9))), {})
    assert all(v.shape == (0,) for v in empty.values())
    # a single bright pixel: SExtractor's 1/12 px² singularity floor
    one = np.zeros((9, 9))
    one[4, 4] = 100.0
    c = spot_columns(_batch(one, one > 0), {})
    assert c["a"][0] == pytest.approx(np.sqrt(1 / 12)) and c["b"][0] == pytest.approx(
        np.sqrt(1 / 12)
    )
