"""The simulator against analytic facts: it is the source of truth for everything else."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm

from spotcli.batch import Camera
from spotcli.simulate import (
    axis_profile,
    expose,
    render_frame,
    salt_and_pepper,
    simulate_batch,
    simulate_sequence,
    spot_fraction,
)


def test_integrated_profile_is_the_erf_difference_and_sums_to_one():
    p = axis_profile([10.3], [1.7], 21)[0]
    edges = np.arange(22) - 0.5
    assert np.allclose(p, np.diff(norm.cdf(edges, 10.3, 1.7)), atol=1e-15)
    assert p.sum() == pytest.approx(1.0, abs=1e-8)


def test_point_sampling_is_the_density_at_pixel_centres():
    p = axis_profile([4.0], [0.8], 9, "point")[0]
    assert np.allclose(p, norm.pdf(np.arange(9), 4.0, 0.8))


def test_total_counts_and_centroid_of_the_noise_free_model():
    img = render_frame((64, 80), [30.25, 60.7], [20.4, 40.1], [1.1, 2.0], [1.3, 0.9], [1e4, 3e4])
    assert img.sum() == pytest.approx(4e4, rel=1e-9)
    yy, xx = np.indices(img.shape)
    left = img[:, :40]
    assert (left * xx[:, :40]).sum() / left.sum() == pytest.approx(30.25, abs=1e-9)
    assert (left * yy[:, :40]).sum() / left.sum() == pytest.approx(20.4, abs=1e-9)


def test_noise_statistics_of_the_camera_model():
    rng = np.random.default_rng(0)
    cam = Camera(gain=2.0, read_noise=4.0, offset=100.0)
    adu = expose(np.full(200_000, 400.0), cam, rng)
    assert adu.mean() == pytest.approx(400 / 2 + 100, abs=0.05)
    assert adu.var() == pytest.approx((400 + 16) / 4, rel=0.01)
    q = expose(np.full(1000, 1e9), cam, rng, bit_depth=12)
    assert q.max() == 4095 and np.all(q == np.round(q))  # clipped, integer ADU
    nonoise = expose(np.full(10, 123.0), Camera(), rng, shot_noise=False)
    assert np.all(nonoise == 123.0)


def test_salt_and_pepper_density():
    rng = np.random.default_rng(1)
    out = salt_and_pepper(np.full(100_000, 50.0), 0.03, 255.0, rng)
    hit = out != 50.0
    assert hit.mean() == pytest.approx(0.03, abs=0.003)
    assert set(np.unique(out[hit])) == {0.0, 255.0}


def test_simulate_batch_truth_and_background():
    b, t = simulate_batch(
        1000, (9, 9), sigma=1.0, flux=5e3, background=50.0, camera=Camera(1.0, 3.0, 10.0), seed=3
    )
    assert np.all(np.abs(t.x - 4) <= 0.5) and np.all(np.abs(t.y - 4) <= 0.5)
    assert b.background[0] == 60.0 and b.noise[0] == pytest.approx(np.sqrt(50 + 9))
    total = (b.data - 60.0).sum(axis=(1, 2))
    assert total.mean() == pytest.approx(
        5e3 * 0.9999, rel=0.01
    )  # 9x9 holds all but 1e-4 of the flux


def test_sequence_is_deterministic_and_static(tmp_path):
    a = simulate_sequence(tmp_path / "a", frames=3, shape=(64, 64), spots=4, seed=9)
    simulate_sequence(tmp_path / "b", frames=3, shape=(64, 64), spots=4, seed=9)
    ta, tb = pd.read_csv(tmp_path / "a" / "truth.csv"), pd.read_csv(tmp_path / "b" / "truth.csv")
    assert ta.equals(tb) and a["spots"] == 4
    assert ta.groupby("spot").x_true.nunique().eq(1).all()  # a static scene
    for f in a["files"]:
        other = f.replace("/a/", "/b/")
        assert Path(f).read_bytes() == Path(other).read_bytes()


def test_minimum_separation(tmp_path):
    simulate_sequence(tmp_path, frames=1, shape=(128, 128), spots=20, min_sep=12, seed=2)
    t = pd.read_csv(tmp_path / "truth.csv")
    d = np.hypot(
        t.x_true.values[:, None] - t.x_true.values, t.y_true.values[:, None] - t.y_true.values
    )
    assert d[np.triu_indices(len(t), 1)].min() >= 12


@pytest.mark.parametrize(
    "sx, sy, theta, sampling",
    [(2.0, 1.2, 30.0, "integrated"), (1.6, 1.1, -60.0, "integrated"), (1.7, 1.1, 75.0, "point")],
)
def test_rotated_spot_has_the_analytic_moments(sx, sy, theta, sampling):
    """Second moments of a rotated Gaussian: R diag(sx², sy²) Rᵀ, plus 1/12 px²
    per axis for pixel integration (Sheppard's correction; the variance of a
    uniform pixel). Point sampling of a band-limited-enough Gaussian has the
    exact moments (Poisson summation: aliasing terms ~ exp(-2π²σ²))."""
    img = render_frame((80, 90), [40.3], [38.7], [sx], [sy], [1.0], sampling=sampling, theta=theta)
    yy, xx = np.indices(img.shape)
    m = img.sum()
    assert m == pytest.approx(1.0, abs=1e-9)
    cx, cy = (img * xx).sum() / m, (img * yy).sum() / m
    assert (cx, cy) == pytest.approx((40.3, 38.7), abs=1e-9)
    t = np.deg2rad(theta)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    C = R @ np.diag([sx**2, sy**2]) @ R.T
    if sampling == "integrated":
        C = C + np.eye(2) / 12.0
    dx, dy = xx - cx, yy - cy
    got = np.array([[(img * dx * dx).sum(), (img * dx * dy).sum()], [0, (img * dy * dy).sum()]])
    got[1, 0] = got[0, 1]
    assert got == pytest.approx(C, abs=2e-6)


def test_rotated_pixels_equal_a_brute_force_integral_and_theta_zero_is_separable():
    """Each pixel of the quadrature model against a 2-D integral by scipy dblquad."""
    from scipy import integrate
    from scipy.stats import multivariate_normal

    from spotcli.model import covariance, gauss_pixels

    c = covariance(2.0, 1.2, 30.0)
    f = gauss_pixels([3.3], [2.8], *c, (6, 7))[0]
    pdf = multivariate_normal([3.3, 2.8], [[c[0], c[2]], [c[2], c[1]]]).pdf
    for r, col in [(2, 3), (0, 6), (4, 1), (5, 5)]:
        ref, _ = integrate.dblquad(
            lambda yv, xv: pdf([xv, yv]), col - 0.5, col + 0.5, r - 0.5, r + 0.5, epsabs=1e-13
        )
        assert f[r, col] == pytest.approx(ref, rel=1e-8, abs=1e-14)
    a = spot_fraction([3.3], [2.8], 1.5, 1.0, (6, 7))
    b = spot_fraction([3.3], [2.8], 1.5, 1.0, (6, 7), theta=1e-6)
    assert np.abs(a - b).max() < 1e-9
    b2 = spot_fraction([3.3], [2.8], 1.0, 1.5, (6, 7), theta=90.0)
    assert np.abs(a - b2).max() < 1e-9


def test_simulate_batch_and_sequence_carry_theta(tmp_path):
    b, t = simulate_batch(4, (15, 15), sigma=2.0, sigma_y=1.2, theta=30.0, shot_noise=False, seed=1)
    ref = spot_fraction(t.x, t.y, 2.0, 1.2, (15, 15), theta=30.0) * 1e4
    assert np.allclose(b.data, ref) and np.all(t.theta == 30.0)
    simulate_sequence(
        tmp_path, frames=1, shape=(64, 64), spots=3, sigma_x=2.0, sigma_y=1.2, theta=30.0
    )
    assert pd.read_csv(tmp_path / "truth.csv").theta.eq(30.0).all()


def test_import_and_help_are_lazy():
    """`spotcli --help` must not import astropy, OpenCV, numba, pandas or scipy."""
    code = (
        "import sys; from click.testing import CliRunner; from spotcli.cli import cli;"
        "r = CliRunner().invoke(cli, ['--help']); assert r.exit_code == 0;"
        "print(sorted(m for m in ('astropy', 'cv2', 'numba', 'pandas', 'scipy', 'tifffile') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    r = subprocess.run(
        [sys.executable, "-m", "spotcli", "--version"], capture_output=True, text=True
    )
    assert r.returncode == 0 and "spotcli" in r.stdout
