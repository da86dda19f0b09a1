"""The simulator against analytic facts: it is the source of truth for everything else."""

import subprocess
import sys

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
        assert open(f, "rb").read() == open(other, "rb").read()


def test_minimum_separation(tmp_path):
    simulate_sequence(tmp_path, frames=1, shape=(128, 128), spots=20, min_sep=12, seed=2)
    t = pd.read_csv(tmp_path / "truth.csv")
    d = np.hypot(
        t.x_true.values[:, None] - t.x_true.values, t.y_true.values[:, None] - t.y_true.values
    )
    assert d[np.triu_indices(len(t), 1)].min() >= 12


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
