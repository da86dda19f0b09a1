"""Sky coordinates and frame times (spotcli.sky) against an independent
gnomonic deprojection, astropy's own pixel_to_world, and astropy.time."""

import json
from pathlib import Path

import numpy as np
import pytest

from spotcli.sky import frame_time, frame_wcs, radec, wcs_summary

fits = pytest.importorskip("astropy.io.fits")
DATA = Path(__file__).resolve().parent / "data"
MAS = 1.0 / 3.6e6  # degrees


def _tan_header(ctype=("RA---TAN", "DEC--TAN"), crval=(83.8221, -5.3911), rot=20.0, extra=None):
    """A TAN WCS on the SEP test image's own header: 0.5"/px, rotated ``rot``, x flipped."""
    h = fits.getheader(DATA / "sep" / "image.fits")
    for k in ("CRPIX1", "CRPIX2", "CRVAL1", "CRVAL2", "CDELT1", "CDELT2", "CTYPE1", "CTYPE2"):
        del h[k]
    s, r = 0.5 / 3600.0, np.radians(rot)
    cd = s * np.array([[-np.cos(r), np.sin(r)], [np.sin(r), np.cos(r)]])
    h.update(
        CTYPE1=ctype[0],
        CTYPE2=ctype[1],
        CRPIX1=128.5,
        CRPIX2=130.25,
        CRVAL1=crval[0],
        CRVAL2=crval[1],
        CD1_1=cd[0, 0],
        CD1_2=cd[0, 1],
        CD2_1=cd[1, 0],
        CD2_2=cd[1, 1],
        CUNIT1="deg",
        CUNIT2="deg",
    )
    h.update(extra or {})
    return h, cd


def _gnomonic(h, cd, x, y):
    """Plain TAN deprojection (Calabretta & Greisen 2002, A&A 395, 1077, §5.1.3),
    0-based pixels -> (lon, lat) degrees in the header's own frame."""
    p = np.stack([x + 1.0 - h["CRPIX1"], y + 1.0 - h["CRPIX2"]])
    xi, eta = np.radians(cd @ p)
    a0, d0 = np.radians(h["CRVAL1"]), np.radians(h["CRVAL2"])
    rho = np.hypot(xi, eta)
    c = np.arctan(rho)
    with np.errstate(invalid="ignore", divide="ignore"):
        dec = np.arcsin(
            np.cos(c) * np.sin(d0) + np.where(rho > 0, eta * np.sin(c) / rho, 0.0) * np.cos(d0)
        )
    ra = a0 + np.arctan2(
        xi * np.sin(c), rho * np.cos(d0) * np.cos(c) - eta * np.sin(d0) * np.sin(c)
    )
    return np.degrees(ra) % 360.0, np.degrees(dec)


def _sep(a, b):
    from astropy.coordinates import SkyCoord

    return SkyCoord(a[0], a[1], unit="deg").separation(SkyCoord(b[0], b[1], unit="deg")).deg


XY = (np.array([0.0, 17.3, 128.5, 255.0, 200.25]), np.array([0.0, 240.1, 64.0, 255.0, 3.75]))


def test_icrs_tan_against_plain_gnomonic():
    h, cd = _tan_header(extra={"RADESYS": "ICRS"})
    w, warn = frame_wcs({"header": h})
    assert warn is None and w is not None
    ra, dec = radec(w, *XY)
    assert _sep((ra, dec), _gnomonic(h, cd, *XY)).max() < 0.1 * MAS
    # origin 0: the 0-based pixel CRPIX - 1 is the reference point
    r0, d0 = radec(w, np.array([127.5]), np.array([129.25]))
    assert _sep((r0, d0), ([83.8221], [-5.3911])).max() < 0.01 * MAS


def test_galactic_and_ecliptic_wcs_give_icrs():
    from astropy.coordinates import SkyCoord
    from astropy.wcs import WCS

    h, cd = _tan_header(("GLON-TAN", "GLAT-TAN"), (30.0, 1.2))
    w, warn = frame_wcs({"header": h})
    assert warn is None
    ra, dec = radec(w, *XY)
    lon, lat = _gnomonic(h, cd, *XY)
    truth = SkyCoord(lon, lat, unit="deg", frame="galactic").icrs
    assert _sep((ra, dec), (truth.ra.deg, truth.dec.deg)).max() < 0.1 * MAS
    assert np.abs(ra - lon).max() > 1.0  # really converted, not the galactic numbers
    ref = WCS(h).pixel_to_world(*XY).icrs
    assert _sep((ra, dec), (ref.ra.deg, ref.dec.deg)).max() < 0.01 * MAS
    he, _ = _tan_header(("ELON-TAN", "ELAT-TAN"), (120.0, -3.0))
    we, warn = frame_wcs({"header": he})
    assert warn is None
    ra, dec = radec(we, *XY)
    ref = WCS(he).pixel_to_world(*XY).icrs
    assert _sep((ra, dec), (ref.ra.deg, ref.dec.deg)).max() < 0.01 * MAS


def test_fk5_is_converted_to_icrs():
    h, cd = _tan_header(extra={"RADESYS": "FK5", "EQUINOX": 2000.0})
    w, _ = frame_wcs({"header": h})
    ra, dec = radec(w, *XY)
    fk5 = _gnomonic(h, cd, *XY)
    d = _sep((ra, dec), fk5)
    assert (d > 5 * MAS).all() and (d < 40 * MAS).all()  # the FK5 -> ICRS frame bias (~20 mas)


def test_no_or_broken_wcs():
    h = fits.getheader(DATA / "sep" / "image.fits")  # a linear pixel WCS, not celestial
    assert frame_wcs({"header": h}) == (None, None)
    assert frame_wcs({}) == (None, None)
    singular, _ = _tan_header()
    for k in ("CD1_1", "CD1_2", "CD2_1", "CD2_2"):
        singular[k] = 1e-4  # rank 1
    w, warn = frame_wcs({"header": singular})
    assert w is None and warn.startswith("unusable celestial WCS") and "\n" not in warn
    bad, _ = _tan_header(("RA---QQQ", "DEC--QQQ"))
    w, warn = frame_wcs({"header": bad})
    assert w is None and "no ra, dec" in warn


def test_nan_positions_and_summary():
    h, _ = _tan_header(extra={"RADESYS": "ICRS"})
    w, _ = frame_wcs({"header": h})
    ra, dec = radec(w, np.array([np.nan, 3.0]), np.array([1.0, 4.0]))
    assert np.isnan(ra[0]) and np.isnan(dec[0]) and np.isfinite(ra[1])
    assert radec(w, np.empty(0), np.empty(0))[0].shape == (0,)
    s = wcs_summary(w)
    json.dumps(s)
    assert s["ctype"] == ["RA---TAN", "DEC--TAN"]
    assert s["pixel_scale_arcsec"] == pytest.approx([0.5, 0.5])
    assert s["crpix"] == [128.5, 130.25]


# ---------------------------------------------------------------------- time


def _mjd(text, scale="utc", plus_s=0.0):
    from astropy.time import Time, TimeDelta

    return (Time(text, scale=scale) + TimeDelta(plus_s, format="sec")).utc.mjd


@pytest.mark.parametrize(
    "cards, expected",
    [
        (
            {"DATE-OBS": "2021-03-04T05:06:07.25", "EXPTIME": 30.0},
            _mjd("2021-03-04T05:06:07.25", plus_s=15),
        ),
        (  # DATE-AVG wins over DATE-OBS + EXPTIME
            {"DATE-AVG": "2021-03-04T05:10:00", "DATE-OBS": "2021-03-04T05:06:07", "EXPTIME": 30.0},
            _mjd("2021-03-04T05:10:00"),
        ),
        (
            {"DATE-BEG": "2021-03-04T05:06:07", "TELAPSE": 8.0},
            _mjd("2021-03-04T05:06:07", plus_s=4),
        ),
        (
            {"DATE-OBS": "2021-03-04T05:06:07", "EXPTIME": 10.0, "TIMESYS": "TT"},
            _mjd("2021-03-04T05:06:07", "tt", 5),
        ),
        (
            {"DATE-OBS": "2021-03-04T05:06:07", "EXPTIME": 10.0, "TIMESYS": "TAI"},
            _mjd("2021-03-04T05:06:07", "tai", 5),
        ),
        (  # GPS = TAI - 19 s
            {"DATE-OBS": "2021-03-04T05:06:07", "TIMESYS": "GPS"},
            _mjd("2021-03-04T05:06:07", "tai", 19),
        ),
        (
            {"DATE-OBS": "2021-03-04", "TIME-OBS": "05:06:07", "EXPTIME": 2.0},
            _mjd("2021-03-04T05:06:07", plus_s=1),
        ),
        ({"MJD-OBS": 59277.25, "EXPTIME": 86.4}, 59277.25 + 0.0005),
        ({"MJD-AVG": 59277.5, "MJD-OBS": 59277.25}, 59277.5),
        (
            {"DATE-OBS": "2021-03-04T05:06:07", "DATE-END": "2021-03-04T05:06:17"},
            _mjd("2021-03-04T05:06:12"),
        ),
    ],
)
def test_mjd_matches_astropy_time(cards, expected):
    t = frame_time({"header": fits.Header(cards)}, None, 0)
    assert t["mjd"] == pytest.approx(expected, abs=1e-9 / 86400 * 1e3)  # 1 µs
    if "DATE-OBS" in cards:
        assert t["date_obs"] == cards["DATE-OBS"]


def test_sep_image_time_old_date_format():
    # DATE-OBS='26/10/92' has no time of day: MJD-OBS (+ EXPTIME/2) is the timestamp
    h = fits.getheader(DATA / "sep" / "image.fits")
    t = frame_time({"header": h}, None, 0)
    assert t["date_obs"] == "26/10/92"
    assert t["mjd"] == pytest.approx(48921.62787 + 600 / 86400, abs=1e-9)
    # with a TIME-OBS the old date form is a timestamp (19YY)
    h["TIME-OBS"] = "03:04:08"
    assert frame_time({"header": h}, None, 0)["mjd"] == pytest.approx(
        _mjd("1992-10-26T03:04:08", plus_s=600)
    )


def test_time_s_and_missing_times():
    assert frame_time({}, 25.0, 10) == {"time_s": 0.4}
    assert frame_time({"fps": 50.0}, None, 5) == {"time_s": 0.1}
    assert frame_time({"fps": 50.0}, 10.0, 5) == {"time_s": 0.5}  # --frame-rate wins
    assert frame_time({}, None, 3) == {}
    unknown = fits.Header({"DATE-OBS": "2021-03-04T05:06:07", "TIMESYS": "LOCAL"})
    assert frame_time({"header": unknown}, None, 0) == {"date_obs": "2021-03-04T05:06:07"}
    garbage = fits.Header({"DATE-OBS": "yesterday", "MJD-OBS": 59000.0})
    assert frame_time({"header": garbage}, None, 0)["mjd"] == 59000.0
    flat = {"DATE-OBS": "2021-03-04T05:06:07", "EXPTIME": 4.0}  # io's plain meta keys
    assert frame_time(flat, None, 0)["mjd"] == pytest.approx(_mjd("2021-03-04T05:06:07", plus_s=2))


# ------------------------------------------------ real time in repeatability


def _plain_adev(series, m):
    """Overlapping Allan deviation by loops over a time grid with NaN gaps."""
    blocks = [np.mean(series[i : i + m]) for i in range(len(series) - m + 1)]
    d = [blocks[i + m] - blocks[i] for i in range(len(blocks) - m)]
    d = [v for v in d if np.isfinite(v)]
    return np.sqrt(0.5 * np.mean(np.square(d)))


@pytest.mark.parametrize("col, scale", [("time_s", 1.0), ("mjd", 1 / 86400.0)])
def test_repeatability_uses_real_time(col, scale):
    pd = pytest.importorskip("pandas")
    from spotcli.calibrate.repeatability import repeatability

    rng = np.random.default_rng(5)
    n = 64
    frames = np.arange(n)
    slots = frames + (frames >= 32)  # the camera dropped one frame after frame 31
    t = 0.1 * slots
    x = 10 + 0.05 * rng.standard_normal(n)
    y = 20 + 0.05 * rng.standard_normal(n)
    table = pd.DataFrame(
        {"frame": frames, "x": x, "y": y, "flag": 0, col: 59000.0 * (col == "mjd") + t * scale}
    )
    _, stats = repeatability(table)
    assert stats.attrs["frame_interval_s"] == pytest.approx(0.1, abs=1e-5)  # mjd: ~1 µs
    assert stats.attrs["tau_s"][4] == pytest.approx(0.4, abs=1e-4)
    assert stats["duration_s"][0] == pytest.approx(6.4, abs=1e-6)
    grid = np.full(n + 1, np.nan)
    grid[slots] = x
    for m in (1, 2, 4, 8):
        assert stats[f"adev_x_{m}"][0] == pytest.approx(_plain_adev(grid, m), rel=1e-9)
    # without times: the frame index is the grid (the gap is invisible)
    _, plain = repeatability(table.drop(columns=[col]))
    assert "tau_s" not in plain.attrs and "duration_s" not in plain
    assert plain["adev_x_1"][0] == pytest.approx(_plain_adev(x, 1), rel=1e-9)


def test_spitzer_style_underscore_keywords():
    h = fits.Header({"DATE_OBS": "2004-03-10T11:55:44.478", "EXPTIME": 10.4, "MJD_OBS": 53074.497})
    t = frame_time({"header": h}, None, 0)
    assert t["date_obs"] == "2004-03-10T11:55:44.478"
    assert t["mjd"] == pytest.approx(_mjd("2004-03-10T11:55:44.478", plus_s=5.2), abs=1e-11)
    assert frame_time({"header": fits.Header({"MJD_OBS": 53074.5})}, None, 0) == {"mjd": 53074.5}


def test_extension_takes_time_keywords_from_the_primary_header():
    primary = fits.Header({"DATE-OBS": "2022-02-02T02:02:02", "EXPTIME": 4.0, "TIMESYS": "UTC"})
    ext = fits.Header({"EXTNAME": "SCI"})
    t = frame_time({"header": ext, "primary_header": primary}, None, 0)
    assert t["date_obs"] == "2022-02-02T02:02:02"
    assert t["mjd"] == pytest.approx(_mjd("2022-02-02T02:02:02", plus_s=2), abs=1e-11)
    ext["EXPTIME"] = 10.0  # the extension's own keyword wins
    assert frame_time({"header": ext, "primary_header": primary}, None, 0)["mjd"] == pytest.approx(
        _mjd("2022-02-02T02:02:02", plus_s=5), abs=1e-11
    )


# ------------------------------------------------- spotcli's raw FITS header (RawHeader)


def _plain_tan():
    """``_tan_header``'s WCS on a plain header (no non-standard cards)."""
    h, cd = _tan_header()
    keep = ("NAXIS", "CTYPE", "CRPIX", "CRVAL", "CD", "CUNIT")
    return fits.Header([c for c in h.cards if c.keyword.startswith(keep)]), cd


def _raw(h):
    """``h`` as the fast FITS reader's RawHeader (the same cards)."""
    from spotcli.io.formats.fits import RawHeader

    raw = fits.Header(h).tostring().encode("ascii")
    out = RawHeader.parse(raw)
    assert out is not None
    return out


def test_raw_header_wcs_equals_astropy_header():
    h, _ = _plain_tan()
    raw = _raw(h)
    w, warn = frame_wcs({"header": raw})
    ref, ref_warn = frame_wcs({"header": h})
    assert warn is None and ref_warn is None
    x = np.array([0.0, 100.5, 255.0])
    y = np.array([3.0, 77.25, np.nan])
    np.testing.assert_array_equal(np.array(radec(w, x, y)), np.array(radec(ref, x, y)))
    assert wcs_summary(w) == wcs_summary(ref)
    assert frame_wcs({"header": raw})[0] is w  # cached on the cards
    singular, _ = _plain_tan()
    for k in ("CD1_1", "CD1_2", "CD2_1", "CD2_2"):
        singular[k] = 1e-4
    assert frame_wcs({"header": _raw(singular)}) == frame_wcs({"header": singular})


@pytest.mark.parametrize(
    "cards",
    [
        {},
        {"NAXIS3": 5},
        {"DATE-OBS": "2020-01-01T00:00:00"},
        {"DATE-OBS": "garbage", "MJD-OBS": 60000.5},
        {"DATE-OBS": "2020-13-45T99:99:99", "MJD-OBS": -1e30},
        {"DATE-OBS": ""},
    ],
)
def test_no_wcs_keywords_no_wcs(cards):
    # what the short cut answers without astropy is what astropy.wcs says
    from spotcli.sky import _build_wcs

    h = fits.Header({"NAXIS": 2, "NAXIS1": 10, "NAXIS2": 12})
    h.update(cards)
    if "NAXIS3" in cards:
        h["NAXIS"] = 3
    assert _build_wcs(h) == (None, None)
    assert frame_wcs({"header": h}) == (None, None)
    assert frame_wcs({"header": _raw(h)}) == (None, None)


def test_raw_header_times_equal_astropy_header():
    h = fits.Header({"NAXIS": 0})
    h.update({"DATE-OBS": "2021-03-04T05:06:07.25", "EXPTIME": 30.0, "TIMESYS": "TT"})
    assert frame_time({"header": _raw(h)}, 2.0, 3) == frame_time({"header": h}, 2.0, 3)
    assert frame_time({"header": _raw(fits.Header({"NAXIS": 0}))}, None, 0) == {}
