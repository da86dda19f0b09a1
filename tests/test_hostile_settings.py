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


# --- 6: every size-like setting given explicitly is checked against the frame ---


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (
            ["--back-size", "16", "--back-filter", "100000"],
            "--back-filter: 100000 boxes is wider than the 3x3 background mesh"
            " of the 48x48 frame (boxes of 16 px)",
        ),
        (
            ["--background", "mesh", "--back-size", "16", "--back-filter", "5"],
            "--back-filter: 5 boxes is wider than the 3x3 background mesh"
            " of the 48x48 frame (boxes of 16 px)",
        ),
        (
            ["--background", "mesh", "--back-size", "100000"],
            "--back-size: mesh box 100000 px is larger than the 48x48 frame"
            " (use a smaller box or --background global)",
        ),
        (["--window", "49"], "--window: cutout side 49 does not fit the 48x48 frame"),
        (["--margin", "24"], "--margin: 24 px on each side does not fit the 48x48 frame"),
        (["--min-area", "2305"], "--min-area: 2305 px is more than the 48x48 frame holds"),
    ],
)
def test_size_setting_checked_before_the_run(frame, tmp_path, args, line):
    out = tmp_path / "o.csv"
    code, err = run(["centroid", "-q", "--jobs", "1", frame, *args, "-o", out])
    assert (code, err) == (2, f"Error: {line}")
    assert not out.exists()


def test_size_settings_that_fit_run(frame, tmp_path):
    """The largest values that fit run: the two spots found at their truth."""
    import pandas as pd

    out = tmp_path / "o.csv"
    args = ["--background", "mesh", "--back-size", "16", "--back-filter", "3", "--margin", "3"]
    code, err = run(["centroid", "-q", "--jobs", "1", frame, *args, "-o", out])
    assert (code, err) == (0, "")
    df = pd.read_csv(out).sort_values("x")
    np.testing.assert_allclose(df[["x", "y"]].to_numpy(), [[14.3, 17.7], [33.6, 30.2]], atol=0.1)


# --- 7: a default never makes a usage error; only values the user gave ---


def test_small_frame_with_defaults_is_read(tmp_path):
    """A 4x4 frame is smaller than the default margin's 5 px but is read: its spot found."""
    from astropy.io import fits

    yy, xx = np.mgrid[:4, :4]
    img = 100.0 + 2000.0 * np.exp(-((xx - 1.6) ** 2 + (yy - 1.8) ** 2) / (2 * 0.7**2))
    p = tmp_path / "p4.fits"
    fits.writeto(p, img.astype(np.int16))
    out = tmp_path / "o.csv"
    code, err = run(["centroid", "-q", "--jobs", "1", p, "--min-area", "1", "-o", out])
    assert (code, err) == (0, "")
    import pandas as pd

    df = pd.read_csv(out)
    assert len(df) == 1
    np.testing.assert_allclose(df[["x", "y"]].to_numpy()[0], [1.6, 1.8], atol=0.1)
    code, err = run(["centroid", "-q", "--jobs", "1", p, "--margin", "2", "-o", out])
    assert code in (0, 1) and "Error" not in err  # the default, typed: not a usage error
    code, err = run(["centroid", "-q", "--jobs", "1", p, "--margin", "3", "-o", out])
    assert (code, err) == (2, "Error: --margin: 3 px on each side does not fit the 4x4 frame")


def test_too_small_frame_skipped(tmp_path):
    from astropy.io import fits

    p = tmp_path / "p2.fits"
    fits.writeto(p, np.full((2, 2), 7, np.int16))
    code, err = run(["centroid", "-q", "--jobs", "1", p, "-o", tmp_path / "o.csv"])
    assert (code, err) == (
        1,
        f"skipped {p}: image is 2x2 pixels: too small for spot detection (needs at least 3x3)",
    )


def test_check_frame_default_values_never_refused():
    from spotcli.settings import Settings, check_frame

    check_frame(Settings(), (4, 4))  # margin 2 (5 px) > 4: a default, not refused
    check_frame(Settings(margin=3), (4, 4), explicit=())  # method/default, not given
    with pytest.raises(Exception, match="margin"):
        check_frame(Settings(margin=2), (4, 4), explicit=("margin",))


# --- 4: a frame of huge (or tiny) magnitude is detected in a scaled space ---


@pytest.mark.filterwarnings("ignore:overflow encountered in square:RuntimeWarning")  # model.py
@pytest.mark.parametrize("bscale", [1e300, 1e-300, 1e20])
def test_huge_bscale_frame_found_like_the_raw_frame(tmp_path, bscale):
    """int16 BSCALE=1e300 (read in float64, values ~1e303): the same spots at the
    same positions as the unscaled frame, fluxes scaled by BSCALE (was an
    OverflowError in float32 detection, exit 1)."""
    import pandas as pd
    from astropy.io import fits

    raw = spots().astype(np.int16)
    fits.writeto(tmp_path / "raw.fits", raw)
    h = fits.PrimaryHDU(raw)
    h.header["BSCALE"], h.header["BZERO"] = bscale, 0.0
    h.writeto(tmp_path / "big.fits", output_verify="ignore")
    got = {}
    for name in ("raw", "big"):
        out = tmp_path / f"{name}.csv"
        code, err = run(["centroid", "-q", "--jobs", "1", tmp_path / f"{name}.fits", "-o", out])
        assert (code, err) == (0, "")
        got[name] = pd.read_csv(out).sort_values("x").reset_index(drop=True)
    a, b = got["raw"], got["big"]
    assert len(a) == len(b) == 2
    np.testing.assert_allclose(b[["x", "y"]], a[["x", "y"]], atol=1e-9)
    np.testing.assert_allclose(
        b[["flux", "background", "peak"]] / bscale, a[["flux", "background", "peak"]], rtol=1e-9
    )


def test_scaled_detection_is_the_raw_detection():
    """detect_frame on a frame x 2**-1000: background, detection and batches are
    the raw frame's, x 2**-1000 (exact powers of two)."""
    from spotcli.detect import detect_frame
    from spotcli.detect.frame import magnitude_scale
    from spotcli.settings import Settings

    img = spots()
    assert magnitude_scale(img) == 1.0
    s = 2.0**-1000
    assert magnitude_scale(img * s) != 1.0
    bg0, det0, b0 = detect_frame(img, None, Settings(), 60000.0)
    bg1, det1, b1 = detect_frame(img * s, None, Settings(), 60000.0 * s)
    assert bg1.global_rms / s == pytest.approx(bg0.global_rms, rel=1e-12)
    np.testing.assert_array_equal(det1.labels, det0.labels)
    np.testing.assert_allclose(det1.flux / s, det0.flux, rtol=1e-12)
    for (i0, x0), (i1, x1) in zip(b0, b1, strict=True):
        np.testing.assert_array_equal(i0, i1)
        np.testing.assert_allclose(x1.data / s, x0.data, rtol=1e-12)
        np.testing.assert_array_equal(x1.flag, x0.flag)
        assert x1.saturation / s == pytest.approx(x0.saturation)
