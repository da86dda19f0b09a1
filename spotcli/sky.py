"""Sky coordinates and timestamps of a frame, from its FITS header.

* :func:`frame_wcs` / :func:`radec`: the celestial WCS of a header (any
  celestial frame: equatorial ICRS/FK5/FK4, galactic, ecliptic; SIP and other
  distortions that astropy.wcs understands) and ``ra, dec`` in **ICRS degrees**
  of pixel positions in the package convention (0-based, pixel centres on
  integers, x = column, y = row; astropy's ``origin=0``, FITS CRPIX is 1-based).
* :func:`frame_time`: ``date_obs``, ``mjd`` (UTC, mid-exposure) and ``time_s``.

Time keywords (FITS Standard 4.0 §9.2-9.4, Rots et al. 2015, A&A 574, A36),
in this order of preference for the mid-exposure time:

1. ``DATE-AVG`` (defined as the mean time of the observation);
2. ``DATE-OBS``, else ``DATE-BEG``, plus half the exposure: ``EXPTIME`` (or
   ``EXPOSURE``), else ``TELAPSE``, else half the span to ``DATE-END``;
3. ``MJD-AVG``; else ``MJD-OBS``/``MJD-BEG`` plus the same half exposure.

Interpretations: a date string without a time of day (``'2020-01-02'``, or
the pre-2000 form ``'DD/MM/YY'`` = 19YY) is combined with ``TIME-OBS`` when
present, otherwise it is not a timestamp and the MJD keywords are used instead;
without any exposure keyword the start time is used (an instantaneous frame);
``DATE_OBS``/``MJD_OBS`` (Spitzer's spelling) stand in for a missing
``DATE-OBS``/``MJD-OBS``. An image in a FITS extension takes the time keywords it lacks
from the primary header (``meta["primary_header"]``), as multi-extension
cameras write them there (the INHERIT convention, applied to time keywords
whatever INHERIT says); the WCS is only ever the image HDU's own.
``TIMESYS`` (default ``UTC``, as the standard says) is honoured through
astropy.time: ``TAI, TT`` (``TDT, ET``), ``TDB, TCG, TCB, UT1``, ``GPS``
(TAI − 19 s); ``UT`` and ``IAT`` are read as UTC and TAI. An unknown TIMESYS
gives no ``mjd``.
"""

from __future__ import annotations

import functools
import re

import numpy as np

#: WCS keyword stems that define a celestial transform (for the cache key)
_WCS_KEY = re.compile(
    r"^(WCSAXES|CTYPE|CRPIX|CRVAL|CDELT|CUNIT|CD\d|PC\d|PV\d|PS\d|CROTA|LONPOLE|LATPOLE|"
    r"RADESYS|RADECSYS|EQUINOX|EPOCH|MJD-OBS|DATE-OBS|A_|B_|AP_|BP_|NAXIS)"
)


def _header(meta):
    return (meta or {}).get("header")


def frame_wcs(meta: dict):
    """``(wcs, warning)`` for a frame's ``meta``: the celestial
    ``astropy.wcs.WCS`` of ``meta["header"]`` or ``None``; ``warning`` is one
    line when the header declares a celestial WCS that cannot be used (then
    ``wcs`` is ``None`` and the run goes on without ``ra, dec``). A header with
    no celestial axes (or no header) gives ``(None, None)``.

    A header whose only WCS-related keywords are NAXISn, DATE-OBS and MJD-OBS has no
    WCS at all: ``(None, None)`` without importing astropy. For spotcli's raw FITS
    header (:class:`spotcli.io.formats.fits.RawHeader`) the cards' images are the
    cache key, so a run of frames with one WCS builds it once."""
    hdr = _header(meta)
    if hdr is None:
        return None, None
    images = getattr(hdr, "images", None)
    if images is not None:
        cards = images(_WCS_KEY)
        if all(_NO_WCS.match(c) for c in cards):
            return None, None
        got = _RAW_CACHE.get(cards)
        if got is None:
            got = _wcs_of(hdr.astropy())
            if len(_RAW_CACHE) >= 16:
                _RAW_CACHE.pop(next(iter(_RAW_CACHE)))
            _RAW_CACHE[cards] = got
        return got
    return _wcs_of(hdr)


#: card images of the keywords _WCS_KEY matches that define no WCS by themselves
_NO_WCS = re.compile(r"(NAXIS\d*|DATE-OBS|MJD-OBS) *= ")
_NO_WCS_KEY = re.compile(r"NAXIS\d*|DATE-OBS|MJD-OBS")
_RAW_CACHE: dict = {}


def _wcs_of(hdr):
    try:
        cards = tuple(
            (k, str(hdr[k])) for k in hdr.keys() if _WCS_KEY.match(k) and k not in ("", "COMMENT")
        )
    except Exception:  # an unreadable card: let astropy say what is wrong below
        cards = None
    if cards is not None:
        if all(_NO_WCS_KEY.fullmatch(k) for k, _ in cards):
            return None, None
        return _wcs_from_cards(cards)
    return _build_wcs(hdr)


@functools.lru_cache(maxsize=16)
def _wcs_from_cards(cards: tuple):
    from astropy.io import fits

    hdr = fits.Header()
    for k, v in cards:
        try:
            hdr[k] = _typed(v)
        except Exception:
            pass
    return _build_wcs(hdr)


def _typed(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text in ("True", "False"):
        return text == "True"
    return text


def _declares_celestial(hdr) -> bool:
    ctypes = [str(hdr.get(f"CTYPE{i}", "")).upper() for i in range(1, 10)]
    return any(
        c[:4] in ("RA--", "DEC-", "GLON", "GLAT", "ELON", "ELAT", "HLON", "HLAT", "SLON", "SLAT")
        or c[1:4] in ("LON", "LAT")
        for c in ctypes
        if c
    )


def _build_wcs(hdr):
    import warnings

    from astropy.wcs import WCS, FITSFixedWarning

    declared = _declares_celestial(hdr)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FITSFixedWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            w = WCS(hdr, relax=True)
            if not w.has_celestial:
                if declared:
                    return (
                        None,
                        "header CTYPEs name a celestial frame astropy cannot use; no ra, dec",
                    )
                return None, None
            cel = w.celestial
            m = cel.pixel_scale_matrix
            if not np.isfinite(m).all() or abs(np.linalg.det(m)) <= 1e-12 * np.abs(m).max() ** 2:
                raise ValueError("singular CD/PC matrix")
            # probe transforms at and next to the reference pixel: an unknown frame or
            # projection fails here, once, not on every row
            px = cel.wcs.crpix[0] - 1.0 + np.array([0.0, 1.0])
            py = cel.wcs.crpix[1] - 1.0 + np.array([0.0, 1.0])
            ra, dec = radec(cel, px, py)
            if not (np.isfinite(ra).all() and np.isfinite(dec).all()):
                raise ValueError("the reference pixel does not map to the sky")
    except Exception as exc:
        problem = " ".join(str(exc).split()) or type(exc).__name__
        return None, f"unusable celestial WCS in the header ({problem[:160]}); no ra, dec"
    return cel, None


def radec(wcs, x, y) -> tuple[np.ndarray, np.ndarray]:
    """``(ra, dec)`` in ICRS degrees of 0-based pixel positions ``x`` (column)
    and ``y`` (row); NaN in, NaN out. Uses ``wcs.pixel_to_world`` (full
    distortion chain) and astropy.coordinates for the frame change."""
    import warnings

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.size == 0:
        return np.empty(0), np.empty(0)
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore")
        sky = wcs.pixel_to_world(x, y)
        icrs = sky.icrs
        ra = np.asarray(icrs.ra.deg, dtype=np.float64)
        dec = np.asarray(icrs.dec.deg, dtype=np.float64)
    bad = ~(np.isfinite(x) & np.isfinite(y))
    ra = np.where(bad, np.nan, ra)
    dec = np.where(bad, np.nan, dec)
    return ra.reshape(x.shape), dec.reshape(x.shape)


def wcs_summary(wcs) -> dict:
    """A JSON-ready record of the celestial WCS used (for the sidecar)."""
    if wcs is None:
        return {}
    from astropy.wcs.utils import proj_plane_pixel_scales

    w = wcs.wcs
    scales = proj_plane_pixel_scales(wcs) * 3600.0  # deg -> arcsec along each axis
    out = {
        "ctype": [str(c) for c in w.ctype],
        "crpix": [float(v) for v in w.crpix],  # 1-based, as in FITS
        "crval": [float(v) for v in w.crval],
        "cd": wcs.pixel_scale_matrix.tolist(),
        "cunit": [str(u) for u in w.cunit],
        "radesys": str(w.radesys) or None,
        "equinox": None if not np.isfinite(w.equinox) else float(w.equinox),
        "pixel_scale_arcsec": [float(s) for s in scales],
        "distortion": bool(wcs.sip is not None or wcs.has_distortion),
        "output_frame": "ICRS",
        "pixel_origin": 0,
    }
    return out


# ------------------------------------------------------------------------- time

_OLD_DATE = re.compile(r"^\s*(\d{2})/(\d{2})/(\d{2})\s*$")  # DD/MM/YY, pre-2000 FITS
_DATE_ONLY = re.compile(r"^\s*\d{4}-\d{2}-\d{2}\s*$")
_SCALES = {
    "UTC": "utc",
    "UT": "utc",
    "GMT": "utc",
    "Z": "utc",
    "TAI": "tai",
    "IAT": "tai",
    "TT": "tt",
    "TDT": "tt",
    "ET": "tt",
    "TDB": "tdb",
    "TCG": "tcg",
    "TCB": "tcb",
    "UT1": "ut1",
    "GPS": "gps",
}
_TIME_KEYS = (
    "DATE-AVG",
    "DATE-OBS",
    "DATE-BEG",
    "DATE-END",
    "TIME-OBS",
    "EXPTIME",
    "EXPOSURE",
    "TELAPSE",
    "MJD-AVG",
    "MJD-OBS",
    "MJD-BEG",
    "TIMESYS",
)


#: non-standard spellings read when the standard keyword is absent (Spitzer writes
#: DATE_OBS / MJD_OBS)
_ALIASES = {"DATE-OBS": "DATE_OBS", "MJD-OBS": "MJD_OBS"}


def _lookup(meta: dict, key: str):
    v = _lookup1(meta, key)
    if v is None and key in _ALIASES:
        v = _lookup1(meta, _ALIASES[key])
    return v


def _lookup1(meta: dict, key: str):
    meta = meta or {}
    for hdr in (meta.get("header"), meta.get("primary_header")):
        if hdr is not None:
            try:
                if key in hdr:
                    return hdr[key]
            except Exception:
                pass
    return meta.get(key)


def _isot(date, time_obs) -> str | None:
    """An ISO ``YYYY-MM-DDThh:mm:ss`` string, or None if ``date`` is not a timestamp."""
    if not isinstance(date, str) or not date.strip():
        return None
    d = date.strip()
    m = _OLD_DATE.match(d)
    if m:
        d = f"19{m.group(3)}-{m.group(2)}-{m.group(1)}"
    if _DATE_ONLY.match(d) or m:
        if isinstance(time_obs, str) and time_obs.strip():
            return f"{d}T{time_obs.strip()}"
        return None
    return d


def frame_time(meta: dict, frame_rate: float | None = None, index: int = 0) -> dict:
    """Time columns of one frame: ``date_obs`` (DATE-OBS as in the header),
    ``mjd`` (UTC, mid-exposure; module doc for the keyword order) and
    ``time_s = index / frame_rate`` (``frame_rate`` or else a video's
    ``meta["fps"]``). Only the keys that can be computed are returned."""
    values = tuple(_plain(_lookup(meta, k)) for k in _TIME_KEYS)
    out = dict(_header_time(values))
    rate = frame_rate
    if rate is None:
        rate = (meta or {}).get("fps")
    try:
        rate = float(rate) if rate is not None else None
    except (TypeError, ValueError):
        rate = None
    if rate is not None and rate > 0 and np.isfinite(rate):
        out["time_s"] = float(index) / rate
    return out


def _plain(v):
    return v if isinstance(v, str | int | float) and not isinstance(v, bool) else None


@functools.lru_cache(maxsize=256)
def _header_time(values: tuple) -> tuple:
    k = dict(zip(_TIME_KEYS, values, strict=True))
    out: dict = {}
    if isinstance(k["DATE-OBS"], str) and k["DATE-OBS"].strip():
        out["date_obs"] = k["DATE-OBS"].strip()
    mjd = _mid_mjd(k)
    if mjd is not None and np.isfinite(mjd):
        out["mjd"] = float(mjd)
    return tuple(out.items())


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if np.isfinite(f) else None


def _mid_mjd(k: dict) -> float | None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ERFA "dubious year" for dates past the leap-second table
        return _mid_mjd_quiet(k)


def _mid_mjd_quiet(k: dict) -> float | None:
    if not any(
        isinstance(k[d], str) and k[d].strip() for d in ("DATE-AVG", "DATE-OBS", "DATE-BEG")
    ):
        if all(_num(k[m]) is None for m in ("MJD-AVG", "MJD-OBS", "MJD-BEG")):
            return None  # no time keyword (astropy.time is not imported for nothing)
    from astropy.time import Time, TimeDelta

    sys_ = str(k["TIMESYS"] or "UTC").strip().upper()
    scale = _SCALES.get(sys_)
    if scale is None:
        return None
    half = _num(k["EXPTIME"])
    if half is None:
        half = _num(k["EXPOSURE"])
    if half is None:
        half = _num(k["TELAPSE"])
    half = None if half is None else 0.5 * half

    def to_utc(t) -> float:
        if scale == "gps":  # GPS = TAI - 19 s: read as TAI numbers, then shift
            t = t + TimeDelta(19.0, format="sec")
        return float(t.utc.mjd)

    try:
        avg = _isot(k["DATE-AVG"], None)
        if avg:
            return to_utc(_parse(avg, scale))
        start = _isot(k["DATE-OBS"], k["TIME-OBS"]) or _isot(k["DATE-BEG"], k["TIME-OBS"])
        if start:
            t0 = _parse(start, scale)
            if half is None:
                end = _isot(k["DATE-END"], None)
                if end:
                    return to_utc(t0 + 0.5 * (_parse(end, scale) - t0))
                return to_utc(t0)
            return to_utc(t0 + TimeDelta(half, format="sec"))
    except Exception:
        pass  # an unparsable date (or a scale astropy cannot convert): try the MJD keywords
    mavg = _num(k["MJD-AVG"])
    if mavg is not None:
        try:
            return to_utc(Time(mavg, format="mjd", scale=_astropy_scale(scale)))
        except Exception:
            return None
    m0 = _num(k["MJD-OBS"])
    if m0 is None:
        m0 = _num(k["MJD-BEG"])
    if m0 is None:
        return None
    try:
        t0 = Time(m0, format="mjd", scale=_astropy_scale(scale))
        return to_utc(t0 + TimeDelta(half or 0.0, format="sec"))
    except Exception:  # e.g. UT1 outside the bundled IERS tables
        return None


def _astropy_scale(scale: str) -> str:
    return "tai" if scale == "gps" else scale


def _parse(text: str, scale: str):
    from astropy.time import Time

    return Time(text.replace(" ", "T", 1) if "T" not in text else text, scale=_astropy_scale(scale))
