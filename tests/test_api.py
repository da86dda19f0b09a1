"""The Python API (spotcli.centroid / detect / methods): the CLI's rows on real
frames, sky coordinates against astropy, times against astropy.time, shape and
SNR against simulated truth, errors, and a cheap ``import spotcli``."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import spotcli
from spotcli.errors import CalibrationError, InputError, ParameterError

pd = pytest.importorskip("pandas")
fits = pytest.importorskip("astropy.io.fits")
DATA = Path(__file__).resolve().parent / "data"
SEP = DATA / "sep" / "image.fits"
MAS = 1.0 / 3.6e6


def _cli(args, tmp_path, name="out.csv"):
    from click.testing import CliRunner

    from spotcli.cli import cli
    from spotcli.io.tables import read_table

    out = tmp_path / name
    res = CliRunner().invoke(cli, [*map(str, args), "-q", "-o", str(out)], catch_exceptions=False)
    assert res.exit_code in (0, 1), res.output
    return read_table(out), out


def _same_rows(api, cli):
    assert list(api.columns) == list(cli.columns)
    assert len(api) == len(cli) > 0
    for c in api.columns:
        a, b = api[c].to_numpy(), cli[c].to_numpy()
        if a.dtype.kind == "f" or b.dtype.kind == "f":
            np.testing.assert_array_equal(a.astype(float), b.astype(float), err_msg=c)
        else:
            assert [str(v) for v in a] == [str(v) for v in b], c


@pytest.mark.parametrize(
    "path, method, args",
    [
        (SEP, "gf", {}),
        (SEP, "cgt", {"params": {"k": 4}, "threshold": 8, "gain": 2.0, "read_noise": 4.0}),
        (DATA / "trackpy" / "T76S3F00001.png", "cg", {"invert": True, "window": 9}),
        (DATA / "trackpy" / "stuck_crop.tif", "mle", {"crlb": True, "frame_rate": 20.0}),
        (
            DATA / "laserbeamsize" / "TEM00_140mm_crop.pgm",
            "iwcog",
            {"margin": 4},
        ),
    ],
)
def test_api_rows_equal_cli_rows(tmp_path, path, method, args):
    flags = []
    for k, v in args.items():
        if k == "params":
            flags += [a for kv in v.items() for a in ("-p", f"{kv[0]}={kv[1]}")]
        elif v is True:
            flags.append("--" + k.replace("_", "-"))
        else:
            flags += ["--" + k.replace("_", "-"), v]
    cli, _ = _cli(["centroid", path, "-m", method, *flags], tmp_path)
    api = spotcli.centroid(str(path), method, **args)
    _same_rows(api, cli)


def test_detect_equals_cli_and_arrays_equal_files(tmp_path):
    from click.testing import CliRunner

    from spotcli.cli import cli as group
    from spotcli.io.tables import read_table

    out = tmp_path / "det.csv"
    res = CliRunner().invoke(group, ["detect", str(SEP), "-q", "-o", str(out)])
    assert res.exit_code == 0, res.output
    det = spotcli.detect(str(SEP))
    _same_rows(det, read_table(out))
    assert {"bbox_x", "bbox_w"} <= set(det.columns)
    # the same pixels as an array give the same positions and shapes
    with fits.open(SEP, do_not_scale_image_data=True) as hdul:  # scaled in float64, as io does
        h = hdul[0].header
        img = hdul[0].data.astype(np.float64) * h["BSCALE"] + h["BZERO"]
    arr = spotcli.centroid(img, "cg")
    ref = spotcli.centroid(str(SEP), "cg")
    for c in ("x", "y", "flux", "a", "b", "theta", "snr"):
        np.testing.assert_allclose(arr[c], ref[c], rtol=1e-12, err_msg=c)


def _tan(h, galactic=False):
    h = h.copy()
    for k in ("CRPIX1", "CRPIX2", "CRVAL1", "CRVAL2", "CDELT1", "CDELT2", "CTYPE1", "CTYPE2"):
        h.remove(k, ignore_missing=True)
    s, r = 0.4 / 3600, np.radians(-35.0)
    h.update(
        CTYPE1="GLON-TAN" if galactic else "RA---TAN",
        CTYPE2="GLAT-TAN" if galactic else "DEC--TAN",
        CRPIX1=100.5,
        CRPIX2=140.0,
        CRVAL1=30.0 if galactic else 210.8,
        CRVAL2=-0.5 if galactic else 54.3,
        CD1_1=-s * np.cos(r),
        CD1_2=s * np.sin(r),
        CD2_1=s * np.sin(r),
        CD2_2=s * np.cos(r),
    )
    if not galactic:
        h["RADESYS"] = "ICRS"
    return h


@pytest.mark.parametrize("galactic", [False, True])
def test_radec_equals_astropy_pixel_to_world_on_the_sep_image(tmp_path, galactic):
    from astropy.coordinates import SkyCoord
    from astropy.wcs import WCS

    with fits.open(SEP) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
        path = tmp_path / "sky.fits"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.writeto(path, data, _tan(hdr, galactic))
            wcs = WCS(_tan(hdr, galactic))
    df = spotcli.centroid(str(path), "gf")
    ok = np.isfinite(df["x"]).to_numpy()
    assert ok.sum() > 20
    assert (np.isfinite(df["ra"]) == ok).all()  # a failed spot has no sky position either
    ref = wcs.pixel_to_world(df["x"][ok].to_numpy(), df["y"][ok].to_numpy()).icrs
    sep = SkyCoord(df["ra"][ok], df["dec"][ok], unit="deg").separation(ref).deg
    assert sep.max() < 1 * MAS
    # the CLI writes the same numbers and records the WCS in the sidecar
    cli, out = _cli(["centroid", path, "-m", "gf"], tmp_path)
    np.testing.assert_array_equal(cli["ra"], df["ra"])
    meta = json.loads(out.with_suffix(".meta.json").read_text())
    assert meta["wcs"]["ctype"][0] == ("GLON-TAN" if galactic else "RA---TAN")
    # --no-wcs / wcs=False: no columns
    assert "ra" not in spotcli.centroid(str(path), "cg", wcs=False).columns


def test_broken_wcs_warns_once_and_keeps_rows(tmp_path):
    with fits.open(SEP) as hdul:
        h = _tan(hdul[0].header)
        for k in ("CD1_1", "CD1_2", "CD2_1", "CD2_2"):
            h[k] = 1e-4  # singular
        path = tmp_path / "broken.fits"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.writeto(path, hdul[0].data, h)
    with pytest.warns(spotcli.SpotcliWarning, match="WCS") as rec:
        df = spotcli.centroid([str(path), str(path)], "cg")
    assert len([w for w in rec if "WCS" in str(w.message)]) == 1
    assert "ra" not in df.columns and len(df) > 20


def test_mjd_and_time_columns(tmp_path):
    from astropy.time import Time, TimeDelta

    sep = spotcli.centroid(str(SEP), "cg")
    # DATE-OBS='26/10/92' carries no time of day: MJD-OBS + EXPTIME/2
    assert (sep["date_obs"] == "26/10/92").all()
    assert sep["mjd"].iloc[0] == pytest.approx(48921.62787 + 600 / 86400, abs=1e-9)
    with fits.open(SEP) as hdul:
        h = hdul[0].header.copy()
        h["DATE-OBS"] = "2023-07-08T21:13:14.125"
        h["TIMESYS"] = "TAI"
        h["EXPTIME"] = 30.0
        path = tmp_path / "timed.fits"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.writeto(path, hdul[0].data, h)
    df = spotcli.centroid(str(path), "cg")
    truth = (Time("2023-07-08T21:13:14.125", scale="tai") + TimeDelta(15.0, format="sec")).utc.mjd
    assert np.abs(df["mjd"] - truth).max() * 86400 < 1e-6  # below a microsecond
    tif = spotcli.centroid(str(DATA / "trackpy" / "stuck_crop.tif"), "cg", frame_rate=4.0)
    np.testing.assert_allclose(tif["time_s"], tif["frame"] / 4.0)
    assert "time_s" not in spotcli.centroid(str(DATA / "trackpy" / "stuck_crop.tif"), "cg")


def _rotated_cube(flux, frames, rng, theta=30.0):
    from spotcli.batch import Camera
    from spotcli.simulate import expose, place_spots, render_frame

    cam = Camera(2.0, 5.0, 100.0)
    x, y = place_spots(12, (128, 128), 25, 12, rng)
    exp = render_frame((128, 128), x, y, 2.0, 1.2, flux, 50.0, "integrated", theta)
    cube = np.stack([expose(exp, cam, rng, True, 16) for _ in range(frames)]).astype(float)
    return cube, x, y


def test_shape_columns_against_truth_on_rotated_spots():
    cube, x, y = _rotated_cube(2e5, 3, np.random.default_rng(4))
    df = spotcli.centroid(cube, "cg", gain=2.0, read_noise=5.0, offset=100.0)
    assert len(df) == 36
    a0, b0 = np.sqrt(4 + 1 / 12), np.sqrt(1.44 + 1 / 12)  # pixel-integrated: + 1/12 px²
    # bright spots: the detection footprint truncates the wings by < 1 %
    assert df["a"].median() == pytest.approx(a0, rel=0.015)
    assert df["b"].median() == pytest.approx(b0, rel=0.015)
    assert df["theta"].median() == pytest.approx(30.0, abs=0.3)
    assert df["ellipticity"].median() == pytest.approx(1 - b0 / a0, abs=0.02)


def test_snr_against_monte_carlo_scatter():
    cube, x, y = _rotated_cube(2e4, 40, np.random.default_rng(9))
    df = spotcli.centroid(cube, "cg", gain=2.0, read_noise=5.0, offset=100.0)
    near = ((df["x"].to_numpy()[:, None] - x) ** 2 + (df["y"].to_numpy()[:, None] - y) ** 2).argmin(
        1
    )
    g = df.assign(truth=near).groupby("truth")
    assert (g.size() == 40).all()
    ratio_err = (g["flux_err"].median() / g["flux"].std()).median()
    ratio_snr = (g["snr"].median() / (g["flux"].mean() / g["flux"].std())).median()
    # 40 frames: the scatter's own error is ~11 % per spot, ~3 % over 12 spots
    assert ratio_err == pytest.approx(1.0, abs=0.1)
    assert ratio_snr == pytest.approx(1.0, abs=0.1)


def test_methods_table():
    from spotcli.centroid.registry import methods

    m = spotcli.methods()
    assert sorted(m["name"]) == sorted(methods())
    assert {"name", "summary", "paper", "params"} <= set(m.columns)
    cgt = m.set_index("name").loc["cgt", "params"]
    assert {p["name"] for p in cgt} == {p.name for p in methods()["cgt"].params}


@pytest.mark.parametrize(
    "kwargs, exc, where",
    [
        ({"threshold": -1}, ParameterError, "threshold"),
        ({"treshold": 3}, ParameterError, "treshold"),
        ({"method": "nope"}, ParameterError, "method"),
        ({"method": "cgt", "params": {"k": "x"}}, ParameterError, "param:k"),
        ({"params": {"zz": 1}}, ParameterError, "param:zz"),
        ({"window": 4}, ParameterError, "window"),
        ({"frame_rate": -2}, ParameterError, "frame_rate"),
        ({"jobs": 0}, ParameterError, "jobs"),
        ({"calibration": "no/such.json"}, CalibrationError, "no/such.json"),
    ],
)
def test_errors_are_spotcli_errors(kwargs, exc, where):
    with pytest.raises(exc) as info:
        spotcli.centroid(str(SEP), **kwargs)
    assert info.value.where == where
    assert "\n" not in str(info.value)


def test_source_errors():
    with pytest.raises(InputError):
        spotcli.centroid("no/such/file.fits")
    with pytest.raises(ParameterError, match="source"):
        spotcli.centroid(3.0)
    with pytest.raises(ParameterError, match="source"):
        spotcli.centroid([])
    with pytest.raises(ParameterError, match="crlb"):
        spotcli.detect(str(SEP), crlb=True)


def test_skipped_input_is_a_warning_and_listed():
    img = np.asarray(fits.getdata(SEP), dtype=float)
    with pytest.warns(spotcli.SpotcliWarning, match="skipped"):
        df = spotcli.centroid([img, img[:100, :100]], "cg")
    assert len(df.attrs["skipped"]) == 1 and df.attrs["frames"] == 1


def test_import_is_cheap_and_names_are_lazy():
    code = (
        "import sys, spotcli; heavy = [m for m in ('pandas', 'astropy', 'cv2', 'numba', 'scipy')"
        " if m in sys.modules]; print(heavy, sorted(dir(spotcli)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("[] ")
    assert "'centroid'" in out.stdout and "'methods'" in out.stdout
    # the subpackages stay importable and callable
    import spotcli.centroid.moments  # noqa: F401
    import spotcli.detect.frame  # noqa: F401

    assert callable(spotcli.centroid) and callable(spotcli.detect)
    from spotcli import centroid

    assert centroid is spotcli.centroid


def test_every_method_row_has_the_shape_and_photometry_columns():
    yy, xx = np.mgrid[0:64, 0:64]
    img = 100.0 + sum(
        4000.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.4**2))
        for x, y in [(18.3, 20.6), (44.2, 41.9)]
    )
    img = img + np.random.default_rng(2).normal(0.0, 2.0, img.shape)
    cols = ("a", "b", "theta", "fwhm", "ellipticity", "flux_err", "snr")
    for name in spotcli.methods()["name"]:
        if name == "tc":  # tc tunes its sigma on these 2 spots: the low-count warning is right
            with pytest.warns(spotcli.SpotcliWarning, match="tuned sigma of method 'tc'"):
                df = spotcli.centroid(img, name, gain=1.0, read_noise=2.0)
        else:
            df = spotcli.centroid(img, name, gain=1.0, read_noise=2.0)
        assert len(df) == 2, name
        assert np.isfinite(df[list(cols)].to_numpy(float)).all(), name
        assert ((df["snr"] > 100) & (df["a"] > 1.0) & (df["a"] < 2.0)).all(), name


def test_multi_extension_fits_time_from_primary_wcs_from_extension(tmp_path):
    from astropy.wcs import WCS

    with fits.open(SEP) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
        sci = _tan(hdr)
        for k in ("DATE-OBS", "MJD-OBS", "EXPTIME"):
            sci.remove(k, ignore_missing=True)
        primary = fits.PrimaryHDU(
            header=fits.Header({"DATE-OBS": "2020-06-01T00:00:00", "EXPTIME": 20.0})
        )
        path = tmp_path / "mef.fits"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.HDUList([primary, fits.ImageHDU(data, sci, name="SCI")]).writeto(path)
            wcs = WCS(sci)
    df = spotcli.centroid(str(path), "cg")
    assert (df["date_obs"] == "2020-06-01T00:00:00").all()
    assert df["mjd"].iloc[0] == pytest.approx(
        59001.0 + 10 / 86400, abs=1e-10
    )  # 2020-06-01 = MJD 59001
    ref = wcs.pixel_to_world(df["x"].to_numpy(), df["y"].to_numpy()).icrs
    np.testing.assert_allclose(df["ra"], ref.ra.deg, rtol=0, atol=1e-10)
