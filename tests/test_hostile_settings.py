"""Hostile settings from the QA corpus: refused with one exact line and exit 2
before the run, or the frame skipped with one line and exit 1 (errors.py)."""

import numpy as np
import pytest
from click.testing import CliRunner

from spotcli.cli import cli


def run(args, cwd=None):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.stderr.strip()


def spots(n=48, sky=100.0, amp=2000.0, sigma=1.5, seed=0):
    """A frame with two Gaussian spots (at x=14.3, y=17.7 and x=33.6, y=30.2) on noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:n, :n]
    img = sky + rng.normal(0, 3.0, (n, n))
    for x0, y0 in ((14.3, 17.7), (33.6, 30.2)):
        img += amp * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sigma**2))
    return img


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    from astropy.io import fits

    p = tmp_path_factory.mktemp("f") / "frame.fits"
    fits.writeto(p, spots().astype(np.int16))
    return p


# --- 5: --saturation must be > 0 ---


@pytest.mark.parametrize("value", ["-1", "0"])
def test_saturation_not_positive(frame, tmp_path, value):
    out = tmp_path / "o.csv"
    code, err = run(["centroid", "-q", "--jobs", "1", frame, "--saturation", value, "-o", out])
    assert (code, err) == (2, f"Error: --saturation: must be > 0, got {value}")
    assert not out.exists()


# --- 17: a config value of the wrong type is a ConfigError naming file, section, key ---


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("[centroid]\nthreshold = [1, 2]\n", "[centroid] threshold: must be a number, got a list"),
        ("[centroid]\nthreshold = true\n", "[centroid] threshold: must be a number, got a boolean"),
        (
            "[centroid]\nmin_area = 2.5\n",
            "[centroid] min_area: must be an integer, got a number (2.5)",
        ),
        (
            "[centroid]\nwindow = [9]\n",
            "[centroid] window: must be an integer or 'auto', got a list",
        ),
        ("[camera]\ngain = {a = 1}\n", "[camera] gain: must be a number, got a table"),
        (
            "[centroid]\nsmooth = 1\n",
            "[centroid] smooth: must be true or false, got an integer (1)",
        ),
        ('[centroid]\nmethod = ["gf"]\n', "[centroid] method: must be a single value, got a list"),
        (
            "[centroid]\nback_size = 1979-05-27\n",
            "[centroid] back_size: must be an integer, got a date/time",
        ),
    ],
)
def test_config_type_mismatch(frame, tmp_path, text, line):
    cfg = tmp_path / "list.toml"
    cfg.write_text(text)
    out = tmp_path / "o.csv"
    code, err = run(["centroid", "-q", "--jobs", "1", frame, "--config", cfg, "-o", out])
    assert (code, err) == (2, f"Error: {cfg}: {line}")
    assert not out.exists()
