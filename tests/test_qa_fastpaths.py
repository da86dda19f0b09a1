"""QA guards for the session's fast paths (issue 10).

* ``RawHeader`` (spotcli/io/formats/fits.py) against astropy's ``Header`` on odd
  card values and header layouts; the raw FITS read against the astropy read path
  (planes, meta, sky and time columns).
* End-to-end results against the previous code (bb3d317): fingerprints of the
  numeric columns (``_fingerprint``: integers exact, floats within the few ulp by
  which machines differ) in ``data/qa_fastpaths.json``, recorded by running this
  file's helpers on bb3d317 (``python tests/test_qa_fastpaths.py --record`` with
  that tree on PYTHONPATH), for synthetic FITS frames (WCS + time, BSCALE =
  1e300) and hostile arrays (non-contiguous, big-endian, integer dtypes, a
  saturated plateau over half the frame).
"""

from __future__ import annotations

import functools
import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import spotcli
from spotcli import sky
from spotcli.io.formats import fits as ff

sys.path.insert(0, str(Path(__file__).parent))
from _fingerprint import fingerprints, mismatches  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "qa_fastpaths.json"

astropy_fits = pytest.importorskip("astropy.io.fits")


def _header(*cards):
    body = "".join(c.ljust(80)[:80] for c in ("SIMPLE  =                    T", *cards))
    return (body + " " * (-len(body) % 2880)).encode("ascii")


def _outcome(hdr, key):
    try:
        v = hdr[key]
    except Exception as exc:
        return ("error", type(exc).__name__)
    if isinstance(v, float):
        return (type(v).__name__, repr(v), bool(np.signbit(v)))
    return (type(v).__name__, repr(v))


ODD_VALUES = [
    "1.0D+03",
    "1.0d-03",
    "+5",
    "+007",
    "-0",
    "-0.0",
    "+.5",
    "5.",
    "1E5",
    "1e5",
    "1.5E+400",
    "1.5E-400",
    "9" * 40,
    "T",
    "F",
    "  T  / comment",
    "F/no space",
    "(1.0, 2.0)",
    "(1, -2)",
    "'O''Brien'",
    "''",
    "'  '",
    "'2024-01-02T03:04:05'",
    "",
    "- 5",
    "1.0 E 3",
    "5 x",
    "1_000",
    "0x10",
    "nan",
    "inf",
    "TRUE",
    "1.0D+03 / exponent D",
    "   12   /   padded   ",
    "'a/b' / slash in a string",
    ".",
    "+",
    "E5",
]


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("value", ODD_VALUES)
@pytest.mark.parametrize("right", [False, True])
def test_raw_header_value_is_astropys(value, right):
    text = value.rjust(20) if right else value
    raw = _header("KEY     = " + text, "END")
    ours = ff.RawHeader.parse(raw)
    assert ours is not None
    ref = astropy_fits.Header.fromstring(raw)
    assert _outcome(ours, "KEY") == _outcome(ref, "KEY")
    assert ("KEY" in ours) == ("KEY" in ref)


LAYOUTS = {
    "blank and commentary cards": [
        "BITPIX  =                   16",
        "",
        "COMMENT a comment",
        "HISTORY a history",
        "        blank keyword with text",
        "COMMENT = 'not a value'",
        "EXPTIME =                  2.5   ",
        "END",
    ],
    "END mid-block, cards after END": [
        "BITPIX  =                  -32",
        "NAXIS   =                    0",
        "END",
        "EXPTIME =                  9.0",
        "GARBAGE here",
    ],
    "trailing spaces everywhere": [
        "BITPIX  =   8      ",
        "BZERO   =  -128    ",
        "SATURATE= 100.     ",
        "END",
    ],
}


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("name", list(LAYOUTS))
def test_raw_header_layout_is_astropys(name):
    raw = _header(*LAYOUTS[name])
    ours = ff.RawHeader.parse(raw)
    assert ours is not None
    ref = astropy_fits.Header.fromstring(raw)
    assert ours.keys() == list(ref.keys())
    read = ("BITPIX", "NAXIS", "BZERO", "BSCALE", "BLANK", "SATURATE", "EXPTIME", "GARBAGE")
    for key in read + ("COMMENT", "HISTORY", ""):
        assert (key in ours) == (key in ref), key
    for key in read:
        assert repr(ours.get(key, "absent")) == repr(ref.get(key, "absent")), key


@pytest.mark.parametrize(
    "card",
    [
        "CONTINUE  'more'",
        "HIERARCH ESO DET DIT = 1.5",
        "exptime =                  1.0",
        "NOVALUE   text without value indicator",
        "BITPIX  =                   16",  # duplicate
        "END     trailing garbage",
    ],
)
def test_raw_header_hands_odd_cards_to_astropy(card):
    assert ff.RawHeader.parse(_header("BITPIX  =                   16", card, "END")) is None


# ------------------------------------------------------------- fast read vs astropy


def _raw_fits(path, data, cards):
    body = "".join(c.ljust(80)[:80] for c in (*cards, "END"))
    body += " " * (-len(body) % 2880)
    pix = data.astype(data.dtype.newbyteorder(">")).tobytes()
    path.write_bytes(body.encode("ascii") + pix + b"\0" * (-len(pix) % 2880))


_STD = [
    "SIMPLE  =                    T",
    "BITPIX  =                   16",
    "NAXIS   =                    2",
    "NAXIS1  =                   12",
    "NAXIS2  =                    9",
]

RAW_FILES = {
    "D exponents and + signs": [
        "BZERO   =              3.2768D+04",
        "BSCALE  =                   +1",
        "EXPTIME =               1.0D+00 / exposure",
        "",
        "MJD-OBS =       +6.03115D+04",
        "SATURATE=  6.0E4   ",
    ],
    "date and time-obs": [
        "BZERO   =                32768",
        "DATE-OBS= '2024-01-02'",
        "TIME-OBS= '03:04:05'",
    ],
    "integer BLANK": ["BZERO   =                32768", "BLANK   =                -32768"],
    "float BLANK ignored": ["BLANK   =                  1.5"],
    "fractional scale": ["BZERO   =                  100", "BSCALE  =                 0.25"],
    "overflowing scale": ["BZERO   =                32768", "BSCALE  =               1.0E300"],
    "string scale values": ["BZERO   = '32768'", "EXPTIME = '4.0'", "SATURATE= '5000'"],
    "record-valued card": ["BZERO   =                32768", "DP1     = 'AXIS.1: 1'"],
    "duplicate keyword": ["EXPTIME =                  1.0", "EXPTIME =                  3.0"],
    "quoted name, logical, complex": [
        "OBSERVER= 'O''Brien'",
        "FLAG    = T",
        "CPLX    = (1.0, 2.0)",
    ],
    "celestial WCS and TAI time": [
        "CTYPE1  = 'RA---TAN'",
        "CTYPE2  = 'DEC--TAN'",
        "CRPIX1  =                  6.0",
        "CRPIX2  =                  5.0",
        "CRVAL1  =                 10.0",
        "CRVAL2  =                 20.0",
        "CD1_1   =              -1.0E-4",
        "CD2_2   =               1.0E-4",
        "DATE-OBS= '2020-05-06T07:08:09'",
        "EXPTIME =                 10.0",
        "TIMESYS = 'TAI'",
    ],
}


def _astropy_load(path):
    saved = ff._fast_load
    ff._fast_load = lambda p, h: None
    try:
        return ff.load(str(path))
    finally:
        ff._fast_load = saved


def _planes(opened):
    try:
        return list(opened.planes(0))
    finally:
        opened.close()


def _same_frames(path):
    fast, ref = ff._fast_load(str(path), None), _astropy_load(path)
    assert fast is not None and fast.count == ref.count
    xs, ys = np.array([0.0, 5.5, 11.0]), np.array([0.0, 4.0, 8.0])
    for p, q in zip(_planes(fast), _planes(ref), strict=True):
        assert p.data.dtype == q.data.dtype
        np.testing.assert_array_equal(p.data, q.data)
        assert p.full_scale == q.full_scale and p.finite == q.finite
        rest = {k: v for k, v in p.meta.items() if k != "header"}
        assert repr(rest) == repr({k: v for k, v in q.meta.items() if k != "header"})
        hp, hq = p.meta["header"], q.meta["header"]
        for key in hq:
            if key not in ("", "COMMENT", "HISTORY"):
                assert _outcome(hp, key) == _outcome(hq, key), key
        (wp, warn_p), (wq, warn_q) = sky.frame_wcs(p.meta), sky.frame_wcs(q.meta)
        assert warn_p == warn_q and (wp is None) == (wq is None)
        if wp is not None:
            for a, b in zip(sky.radec(wp, xs, ys), sky.radec(wq, xs, ys), strict=True):
                np.testing.assert_array_equal(a, b)
        assert repr(sky.frame_time(p.meta)) == repr(sky.frame_time(q.meta))


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("name", list(RAW_FILES))
def test_raw_fits_read_is_astropys(tmp_path, name):
    data = (np.arange(108, dtype=np.int16) * 97 - 5000).reshape(9, 12)
    path = tmp_path / "f.fits"
    _raw_fits(path, data, _STD + RAW_FILES[name])
    _same_frames(path)


@pytest.mark.filterwarnings("ignore")
def test_raw_fits_cube_and_degenerate_axis(tmp_path):
    cube = (np.arange(3 * 9 * 12, dtype=np.int16) * 7).reshape(3, 9, 12)
    std3 = [
        *_STD[:2],
        "NAXIS   =                    3",
        *_STD[3:],
        "NAXIS3  =                    3",
    ]
    _raw_fits(tmp_path / "c.fits", cube, std3)
    _same_frames(tmp_path / "c.fits")
    std4 = [*std3[:-1], "NAXIS   =                    4", "NAXIS3  =                    1"]
    std4[2] = "NAXIS   =                    4"
    std4 = [*std4[:-2], "NAXIS3  =                    1", "NAXIS4  =                    3"]
    _raw_fits(tmp_path / "d.fits", cube, std4)
    _same_frames(tmp_path / "d.fits")


# ------------------------------------------------------------- end to end vs bb3d317


def _spots(h, w, n, seed, amp=800.0, sig=1.3):
    r = np.random.default_rng(seed)
    img = 100.0 + r.normal(0, 5, (h, w))
    for _ in range(n):
        x0, y0 = r.uniform(0, w), r.uniform(0, h)
        i0, i1 = max(int(y0) - 5, 0), min(int(y0) + 6, h)
        j0, j1 = max(int(x0) - 5, 0), min(int(x0) + 6, w)
        yy, xx = np.mgrid[i0:i1, j0:j1]
        img[i0:i1, j0:j1] += amp * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sig**2))
    return img


def _numbers(df) -> dict:
    out = {"columns": ",".join(df.columns), "rows": len(df)}
    out.update({c: df[c].to_numpy() for c in df.select_dtypes("number").columns})
    return out


def _run(source, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return spotcli.centroid(source, **kw)


_WCS_CARDS = [
    ("CTYPE1", "RA---TAN"),
    ("CTYPE2", "DEC--TAN"),
    ("CRPIX1", 48.0),
    ("CRPIX2", 40.0),
    ("CRVAL1", 10.0),
    ("CRVAL2", 20.0),
    ("CD1_1", -1e-4),
    ("CD2_2", 1e-4),
    ("DATE-OBS", "2020-05-06T07:08:09"),
    ("EXPTIME", 10.0),
]


def _wcs_fits(path, data, extra=()):
    hdr = astropy_fits.Header()
    for k, v in [*_WCS_CARDS, *extra]:
        hdr[k] = v
    astropy_fits.PrimaryHDU(data, header=hdr).writeto(path)


def _cases(tmp_path):
    big = _spots(128, 128, 30, seed=11)
    u16 = np.clip(_spots(80, 96, 12, seed=12), 0, 65535).astype(np.uint16)
    _wcs_fits(tmp_path / "wcs.fits", u16)
    i16 = (u16.astype(np.int32) - 32768).astype(np.int16)
    _wcs_fits(tmp_path / "huge.fits", i16, [("BZERO", 32768), ("BSCALE", 1e300)])
    plateau = np.random.default_rng(4).normal(100, 5, (128, 128))
    plateau = np.where(np.arange(128)[None, :] < 64, 65535, plateau).astype(np.uint16)
    return {
        "wcs_fits_cg": (str(tmp_path / "wcs.fits"), {}),
        "wcs_fits_gf_crlb": (str(tmp_path / "wcs.fits"), {"method": "gf", "crlb": True}),
        "wcs_fits_mesh": (str(tmp_path / "wcs.fits"), {"background": "mesh", "back_size": 16}),
        "huge_scale_fits": (str(tmp_path / "huge.fits"), {}),
        "noncontig": (big[::2, ::2], {}),
        "negstride_wcg": (big[::-1, ::-1], {"method": "wcg"}),
        "bigendian_i4_nc": (big.astype(">i4")[::2, 1::2], {}),
        "uint32_iwcog": (big.astype(np.uint32), {"method": "iwcog"}),
        "plateau_half": (plateau, {}),
        "nan_and_inf": (
            np.where(np.eye(128, dtype=bool), np.nan, np.where(big > 700, np.inf, big)),
            {},
        ),
    }


NAMES = [
    "bigendian_i4_nc",
    "huge_scale_fits",
    "nan_and_inf",
    "negstride_wcg",
    "noncontig",
    "plateau_half",
    "uint32_iwcog",
    "wcs_fits_cg",
    "wcs_fits_gf_crlb",
    "wcs_fits_mesh",
]


@functools.cache
def _reference() -> dict:
    return json.loads(REFERENCE.read_text())


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("name", NAMES)
def test_results_equal_bb3d317(tmp_path, name):
    source, kw = _cases(tmp_path)[name]
    assert mismatches(fingerprints(_numbers(_run(source, **kw))), _reference()[name]) == []


def _tiny_frame():
    """A 5x5 frame (the 12th draw of this generator) on which the background differs."""
    r = np.random.default_rng(2)
    for _ in range(12):
        h, w = r.integers(5, 12, 2)
        img = 100 + r.normal(0, 5, (h, w))
        yy, xx = np.mgrid[:h, :w]
        x0, y0 = r.uniform(0, w), r.uniform(0, h)
        img += 800 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / 3.4)
    return img


@pytest.mark.xfail(
    strict=True,
    reason="background: the global level of small frames differs from bb3d317 in the last bits "
    "(1 ulp here; up to 7e-14 ADU on 3..40 px frames, mesh/auto maps too), so cg x differs",
)
def test_tiny_frame_background_equals_bb3d317():
    from spotcli.detect.background import estimate_background

    img = _tiny_frame()
    assert img.shape == (5, 5)
    assert repr(estimate_background(img).global_level) == "109.70674555335584"
    assert repr(float(_run(img)["x"].iloc[0])) == "0.9180845416417807"


def _big_spot():
    """One elliptical spot of sigma 15 x 12 px (7107-pixel footprint) on a 240^2 frame."""
    r = np.random.default_rng(3)
    yy, xx = np.mgrid[:240, :240]
    g = np.exp(-((xx - 120.3) ** 2 / (2 * 15.0**2) + (yy - 110.7) ** 2 / (2 * 12.0**2)))
    return np.round(100 + r.normal(0, 3, (240, 240)) + 5000 * g).astype(np.uint16)


@pytest.mark.xfail(
    strict=True,
    reason="columns: theta of a large spot (window ~100+ px) differs from bb3d317 in the last "
    "bits (-0.002312955304798823 vs ...566; a, b, x equal): the cross-moment kernel does not "
    "add in einsum's order for large windows",
)
def test_large_spot_theta_equals_bb3d317():
    df = _run(_big_spot(), background="global")
    assert len(df) == 1 and int(df["npix"].iloc[0]) == 7107
    assert repr(float(df["x"].iloc[0])) == "120.29545450160853"  # equal today
    assert repr(float(df["a"].iloc[0])) == "14.907549503183919"  # equal today
    assert repr(float(df["theta"].iloc[0])) == "-0.002312955304798566"


def test_denormal_frame_is_detected_like_its_scaled_copy():
    """magnitude_scale's 2**k overflowed for |value| < ~1e-302 (the frame was skipped
    as 'internal error (OverflowError)'); the scale is capped at 2**1023 now."""
    img = _spots(64, 64, 8, seed=0)
    ref = _run(img)
    df = _run(img * 1e-310)
    assert not df.attrs.get("skipped"), df.attrs.get("skipped")
    assert len(df) == len(ref)


def test_constant_frame_message_gives_the_frames_own_value():
    """A constant frame detected in the scaled space names its real value, not the
    rescaled one (it said 'all pixels 782878' for a frame of 1e300)."""
    from spotcli.detect import detect_frame
    from spotcli.settings import Settings

    for value in (1e300, 1e-300, 5.0):
        with pytest.raises(ValueError, match=re.escape(f"all pixels {value:g})")):
            detect_frame(np.full((16, 16), value), None, Settings(), None)


if __name__ == "__main__" and "--record" in sys.argv:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cases = _cases(Path(tmp))
        ref = {n: fingerprints(_numbers(_run(*cases[n][:1], **cases[n][1]))) for n in NAMES}
    body = ",\n".join(
        f"{json.dumps(k)}: {json.dumps(v, sort_keys=True, separators=(',', ':'))}"
        for k, v in ref.items()
    )
    REFERENCE.write_text("{\n" + body + "\n}\n")
    print(f"wrote {REFERENCE}")
