"""Reported position uncertainties ``err_x``/``err_y`` against Monte Carlo scatter.

Each method's median ``err`` must match the RMS scatter of ``x - truth`` about its
mean at one fixed sub-pixel position (``offset_range=0``, so a biased S-curve
estimator is compared with its per-position scatter, not its bias).

Tolerance: ``model + 4/sqrt(2n)``. ``4/sqrt(2n)`` is 4 standard errors of a
sample standard deviation of n Gaussian values; ``model`` is the first-order
propagation's own accuracy, 15 % for all methods except ``eiwa`` (20 %: its window
is held fixed, and pixels crossing the un-subtracted threshold add scatter the
linear formula misses, measured ratio ≈ 0.87-0.90).
"""

from __future__ import annotations

import numpy as np
import pytest

from spotcli.batch import Camera
from spotcli.centroid import methods, run
from spotcli.centroid.registry import methods_with_errors
from spotcli.simulate import simulate_batch

MODEL_TOL = {"eiwa": 0.20}
#: every method that reports err_x/err_y, from the registry (a method gaining them is checked)
ERR_METHODS = methods_with_errors()
#: tc at a fixed position: its 1/N grid rounding is there mostly a bias, so the
#: noise part is checked with the parabola refinement (no grid term in err);
#: the default (grid term included) is checked over random positions below.
PARAMS = {"tc": {"refine": True}, "fgf": {"err": True}}
CASES = {"sigma1.2": 1.2, "sigma0.5": 0.5}


def _run(name, batch, **kw):
    spec = methods()[name]
    p = spec.tune(batch, **spec.defaults()) if spec.tune else {}
    return run(name, batch, **{**p, **kw})


def _check(name, sigma, n):
    batch, truth = simulate_batch(
        n,
        (11, 11),
        sigma=sigma,
        flux=1e4,
        background=10,
        camera=Camera(gain=2.0, read_noise=5.0),
        offset_range=0.0,
        x=np.full(n, 5.23),
        y=np.full(n, 4.87),
        seed=7,
    )
    out = _run(name, batch, **PARAMS.get(name, {}))
    tol = MODEL_TOL.get(name, 0.15) + 4.0 / np.sqrt(2 * n)
    for ax in "xy":
        d = out[ax] - getattr(truth, ax)
        good = np.isfinite(d)
        assert good.mean() > 0.95, f"{name}: too many failures"
        assert np.array_equal(np.isfinite(out["err_" + ax]), good)
        ratio = np.median(out["err_" + ax][good]) / np.std(d[good])
        assert abs(ratio - 1.0) < tol, f"{name} {ax} sigma={sigma}: err/scatter = {ratio:.3f}"


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("name", ERR_METHODS)
def test_err_matches_scatter(name, case):
    _check(name, CASES[case], 400)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("name", ERR_METHODS)
def test_err_matches_scatter_slow(name, case):
    _check(name, CASES[case], 2000)


@pytest.mark.parametrize("name", ERR_METHODS)
def test_err_nan_where_failed(name):
    batch, _ = simulate_batch(20, (11, 11), sigma=1.2, flux=1e4, background=10, seed=3)
    batch.data[:5] = batch.background[:5, None, None]  # flat cutouts: no spot
    batch.mask[5:8, 5, 5] = False  # a masked peak pixel fails some methods
    out = _run(name, batch, **PARAMS.get(name, {}))
    for ax in "xy":
        assert np.array_equal(np.isnan(out["err_" + ax]), np.isnan(out[ax]))
        assert np.all(out["err_" + ax][np.isfinite(out[ax])] > 0)


@pytest.mark.parametrize("sigma", [1.2, 0.5])
def test_tc_err_with_grid_rounding(sigma):
    """Default tc (answer on the 1/20 px grid): err includes the grid's
    ``1/(N sqrt 12)``, right on average over sub-pixel positions, so it is
    compared with the RMS about truth over random positions (tc's S-curve is
    small: the measured RMS equals the scatter within 2 %)."""
    n = 800
    batch, truth = simulate_batch(
        n, (11, 11), sigma=sigma, flux=1e4, background=10,
        camera=Camera(gain=2.0, read_noise=5.0), seed=11,
    )  # fmt: skip
    out = _run("tc", batch)
    for ax in "xy":
        d = out[ax] - getattr(truth, ax)
        good = np.isfinite(d)
        ratio = np.median(out["err_" + ax][good]) / np.sqrt(np.mean(d[good] ** 2))
        assert abs(ratio - 1.0) < 0.15 + 4.0 / np.sqrt(2 * n), f"tc {ax}: {ratio:.3f}"


def test_gf_robust_err_is_what_the_camera_model_replaces():
    """Without a camera model gf falls back to the HC2 residual sandwich, which is known to
    understate undersampled spots (~0.55x at sigma 0.5); with the camera model it is calibrated."""
    n = 400
    batch, truth = simulate_batch(
        n,
        (11, 11),
        sigma=0.5,
        flux=1e4,
        background=10,
        camera=Camera(gain=2.0, read_noise=5.0),
        offset_range=0.0,
        x=np.full(n, 5.23),
        y=np.full(n, 4.87),
        seed=4,
    )
    scatter = np.std(run("gf", batch)["x"] - truth.x)
    model = np.median(run("gf", batch, err="model")["err_x"])
    robust = np.median(run("gf", batch, err="robust")["err_x"])
    assert model == pytest.approx(scatter, rel=0.15 + 4 / np.sqrt(2 * n))
    assert robust < 0.8 * scatter


def test_fgf_err_is_opt_in():
    batch, _ = simulate_batch(20, (9, 9), sigma=1.0, flux=1e4, background=10, seed=2)
    plain, with_err = _run("fgf", batch), _run("fgf", batch, err=True)
    assert "err_x" not in plain and np.array_equal(plain["x"], with_err["x"])
