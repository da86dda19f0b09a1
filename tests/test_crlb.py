"""CRLB module against closed forms (Mortensen 2010, Gaussian-noise limit)."""

from __future__ import annotations

import numpy as np

from spotcli.batch import Camera
from spotcli.centroid import run
from spotcli.crlb import add_crlb, crlb_xy, fisher, mortensen_var
from spotcli.simulate import simulate_batch


def test_gaussian_noise_point_sampled_closed_form():
    """Uniform Gaussian noise σn, point sampling, large window, centred spot:
    var(x) = 8π σ⁴ σn² / F² (x decouples from F, σ, b by symmetry)."""
    F, s, sn = 5000.0, 1.5, 3.0
    fi = fisher((31, 31), 15.0, 15.0, s, s, F, 0.0, sn, shot_noise=False, sampling="point")
    var = np.linalg.inv(fi[0])[1, 1]
    np.testing.assert_allclose(var, 8 * np.pi * s**4 * sn**2 / F**2, rtol=1e-6)


def test_poisson_no_background_matches_mortensen():
    """No background, pure shot noise, well sampled: σa²/N (Mortensen 2010)."""
    for s in (1.0, 2.0):
        fi = fisher((41, 41), 20.3, 20.1, s, s, 1e4, 0.0, 0.0)
        var = np.linalg.inv(fi[0])[1, 1]
        np.testing.assert_allclose(var, mortensen_var(1e4, s, 0.0), rtol=0.02)


def test_with_background_close_to_mortensen():
    fi = fisher((41, 41), 20.0, 20.0, 1.5, 1.5, 3000.0, 20.0, 0.0)
    var = np.linalg.inv(fi[0])[1, 1]
    np.testing.assert_allclose(var, mortensen_var(3000.0, 1.5, 20.0), rtol=0.06)


def test_crlb_xy_units_and_batch():
    cam = Camera(gain=2.0, read_noise=3.0, offset=100.0)
    b, t = simulate_batch(5, (9, 9), sigma=1.0, flux=4000, background=10, camera=cam, seed=0)
    cx, cy = crlb_xy(b, t.x, t.y, 1.0, 1.0, t.flux / cam.gain, 10 / cam.gain + cam.offset)
    fi = fisher((9, 9), t.x - b.x0, t.y - b.y0, 1.0, 1.0, t.flux, 10.0, 3.0)
    ref = np.sqrt(np.linalg.inv(fi)[:, 1, 1])
    np.testing.assert_allclose(cx, ref, rtol=1e-9)
    assert np.all(cy > 0)
    # known width gives a smaller bound
    kx, _ = crlb_xy(
        b, t.x, t.y, 1.0, 1.0, t.flux / cam.gain, 10 / cam.gain + cam.offset, fit_sigma=False
    )
    assert np.all(kx <= cx + 1e-15)
    bad, _ = crlb_xy(b, np.nan, t.y, 1.0, 1.0, 1.0, 0.0)
    assert np.all(np.isnan(bad))


def test_add_crlb_any_method():
    b, t = simulate_batch(20, (9, 9), sigma=1.0, flux=4000, background=10, seed=1)
    for name in ("cg", "gf"):
        out = add_crlb(b, run(name, b))
        assert out["crlb_x"].shape == (20,)
        assert np.all(np.isfinite(out["crlb_x"])) and np.all(out["crlb_x"] > 0)
    g = add_crlb(b, run("gf", b))
    c = add_crlb(b, run("cg", b))
    np.testing.assert_allclose(c["crlb_x"], g["crlb_x"], rtol=0.05)


def test_crlb_follows_the_fit_model_options():
    """crlb_options maps gf/mle parameters to the bound's model; one free width
    (round) bounds x no worse than two (axes), known widths no worse than one."""
    from spotcli.crlb import add_crlb, crlb_options
    from spotcli.simulate import simulate_batch

    assert crlb_options("gf", {"model": "point", "shape": "round"}) == {
        "sampling": "point",
        "shape": "round",
    }
    assert crlb_options("mle", {"sigma": 1.0}) == {"fit_sigma": False}
    assert crlb_options("cg", {"model": "point"}) == {}
    b, t = simulate_batch(5, (9, 9), sigma=1.2, flux=5000, background=10.0, seed=1)
    base = {"x": t.x, "y": t.y, "sigma_x": t.sigma_x, "sigma_y": t.sigma_y, "flux": t.flux}
    base["background"] = np.full(5, 10.0)
    axes = add_crlb(b, dict(base))["crlb_x"]
    rnd = add_crlb(b, dict(base), shape="round")["crlb_x"]
    known = add_crlb(b, dict(base), fit_sigma=False)["crlb_x"]
    assert np.all(known <= rnd * (1 + 1e-12)) and np.all(rnd <= axes * (1 + 1e-12))
    assert np.all(rnd < axes)
