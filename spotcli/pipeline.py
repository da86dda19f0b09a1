"""The frame loop: ingest → calibrate → detect → cut → centroid → table.

Frames are processed independently by :func:`process_frame` (a frame in, its
rows as columns plus its statistics or the reason it was skipped out). Nothing
is carried from one frame to the next except what :func:`execute` fixes before
the loop: the settings, the calibration frames, the parameters a method's
tuning hook measured, the size of the first frame and the output columns. That
is what lets the same frames run serially, on a process pool (``jobs``) or on
a Dask cluster (``scheduler``) with byte-identical output.

Work is cut into units of up to :data:`UNIT_FRAMES` frames (a frame range of
one file, or a few one-frame files) that do not depend on the number of jobs;
workers read their frames themselves. Units come back in input order and their
rows are streamed to the output (:func:`spotcli.io.tables.open_table`).

A frame that cannot be processed is recorded in ``RunResult.skipped`` and the
run goes on.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from spotcli.flags import Flag
from spotcli.settings import Settings, check_frame

#: Fixed leading columns of the centroid table (method extras follow).
COLUMNS = [
    "frame",
    "file",
    "frame_in_file",
    "spot",
    "x",
    "y",
    "flux",
    "background",
    "peak",
    "npix",
    "flag",
    "method",
]

#: Frames per unit of work for 1 Mpx frames (the same whatever the number of jobs).
UNIT_FRAMES = 4
#: Pixels per unit of work: smaller frames go in larger units (256x256: 16 frames, the
#: most), so opening a file and shipping a result stay small against the work while the
#: rows in flight stay bounded.
UNIT_PIXELS = 4 * 1024 * 1024
UNIT_MAX = 16


def unit_frames(shape) -> int:
    """Frames per unit for frames of ``shape`` (depends on the inputs only)."""
    if shape is None:
        return UNIT_FRAMES
    return int(np.clip(UNIT_PIXELS // max(int(shape[0]) * int(shape[1]), 1), 1, UNIT_MAX))


@dataclass(frozen=True)
class Col:
    """A declared output column: numpy dtype, unit (FITS TUNIT / ECSV) and meaning."""

    dtype: str
    unit: str
    description: str


#: Every column spotcli can write, declared once (like skimage's COL_DTYPES):
#: the writer, the FITS/ECSV units, the reader's dtype restoration, the docs and
#: the tests read this table. Method-specific extras not listed keep the dtype
#: the method returns and have no unit. Pixel convention: 0-based, pixel i covers
#: [i - 0.5, i + 0.5], x = column, y = row.
SCHEMA: dict[str, Col] = {
    "frame": Col("int64", "", "frame index in the whole input sequence (0-based)"),
    "file": Col("object", "", "source file"),
    "frame_in_file": Col("int64", "", "frame index within the file (0-based)"),
    "spot": Col("int64", "", "spot index within the frame, in detection order"),
    "x": Col("float64", "pix", "column of the spot centre (0-based)"),
    "y": Col("float64", "pix", "row of the spot centre (0-based)"),
    "flux": Col("float64", "adu", "background-subtracted flux"),
    "background": Col("float64", "adu", "local background level"),
    "peak": Col("float64", "adu", "peak pixel value (background included)"),
    "npix": Col("int64", "pix", "pixels in the detected component"),
    "flag": Col("int64", "", "bit flags (spotcli.flags.Flag)"),
    "method": Col("object", "", "centroid method ('detect': detection only)"),
    "parent": Col("int64", "", "detected component the spot was deblended from"),
    "err_x": Col("float64", "pix", "1-sigma uncertainty of x"),
    "err_y": Col("float64", "pix", "1-sigma uncertainty of y"),
    "crlb_x": Col("float64", "pix", "Cramer-Rao bound of x under the camera model"),
    "crlb_y": Col("float64", "pix", "Cramer-Rao bound of y under the camera model"),
    "bbox_x": Col("int64", "pix", "bounding box: first column"),
    "bbox_y": Col("int64", "pix", "bounding box: first row"),
    "bbox_w": Col("int64", "pix", "bounding box: width"),
    "bbox_h": Col("int64", "pix", "bounding box: height"),
    "a": Col("float64", "pix", "RMS extent along the major axis"),
    "b": Col("float64", "pix", "RMS extent along the minor axis"),
    "theta": Col("float64", "deg", "major-axis angle from +x toward +y"),
    "fwhm": Col("float64", "pix", "full width at half maximum"),
    "ellipticity": Col("float64", "", "1 - b/a"),
    "snr": Col("float64", "", "signal-to-noise ratio of the flux"),
    "flux_err": Col("float64", "adu", "1-sigma uncertainty of flux"),
    "sigma": Col("float64", "pix", "fitted Gaussian sigma"),
    "sigma_x": Col("float64", "pix", "fitted Gaussian sigma along x"),
    "sigma_y": Col("float64", "pix", "fitted Gaussian sigma along y"),
    "sigma_xy": Col("float64", "pix2", "fitted xy covariance (elliptical Gaussian)"),
    "amplitude": Col("float64", "adu", "fitted peak amplitude above the background"),
    "chi2": Col("float64", "", "fit chi-square"),
    "iterations": Col("int64", "", "solver iterations"),
    "ncomp": Col("int64", "", "spots in the joint fit"),
    "npix_fit": Col("int64", "pix", "pixels used by the fit"),
    "sigma_fixed": Col("bool", "", "the fit's sigma was held fixed"),
    "pcc": Col("float64", "", "template correlation coefficient (tc)"),
    "r": Col("float64", "pix", "window radius (wlc)"),
    "half": Col("int64", "pix", "window half-size (wlc)"),
    "x1": Col("float64", "pix", "first-pass x (wlc)"),
    "y1": Col("float64", "pix", "first-pass y (wlc)"),
    "d_major": Col("float64", "pix", "ISO 11146 D4sigma diameter along the major axis"),
    "d_minor": Col("float64", "pix", "ISO 11146 D4sigma diameter along the minor axis"),
    "phi": Col("float64", "deg", "ISO 11146 azimuth of the major axis"),
    "background_iso": Col("float64", "adu", "ISO 11146 background level"),
    "ra": Col("float64", "deg", "right ascension (ICRS) from the frame's WCS"),
    "dec": Col("float64", "deg", "declination (ICRS) from the frame's WCS"),
    "date_obs": Col("object", "", "DATE-OBS as in the header"),
    "mjd": Col("float64", "d", "MJD (UTC) at mid-exposure"),
    "time_s": Col("float64", "s", "frame index / frame rate"),
    "x_corr": Col("float64", "pix", "x with the S-curve correction"),
    "y_corr": Col("float64", "pix", "y with the S-curve correction"),
}


@dataclass
class RunResult:
    table: object  #: pandas DataFrame (COLUMNS + extras); None when rows went to a file
    skipped: list = field(default_factory=list)  #: spotcli.io.Skipped entries
    frames: int = 0  #: frames processed
    spots: int = 0
    failed: int = 0  #: spots with Flag.FAILED
    frame_stats: list = field(default_factory=list)  #: per-frame background/noise/threshold
    method_params: dict = field(default_factory=dict)  #: parameters actually used
    calibrated: dict = field(
        default_factory=dict
    )  #: parameters fixed by the method's calibrate / tuning hook
    calibrated_on: str | None = None  #: where they were measured
    settings: dict = field(default_factory=dict)
    method: str | None = None  #: method name ("detect" for detection only)
    tuning: dict = field(default_factory=dict)  #: {param: {"value", "count", "scatter"}}
    columns: list = field(default_factory=list)  #: output column names, in order
    output: str | None = None  #: where the rows went
    interrupted: bool = False
    last_frame: dict | None = None  #: the last finished frame (file, frame_in_file, frame)
    broken_pipe: bool = False  #: stdout's reader went away (the run stopped early, quietly)
    warnings: list = field(default_factory=list)  #: the one-line warnings issued
    wcs: dict = field(default_factory=dict)  #: the WCS used (spotcli.sky.wcs_summary)
    jobs: int = 1
    scheduler: str | None = None


@dataclass
class Job:
    """Everything a worker needs to process frames (picklable, sent once)."""

    settings: Settings
    method: str | None
    params: dict
    cal: object  #: spotcli.io.Calibration
    shape: tuple | None = None  #: the first frame's shape; others must match
    schema: dict = field(default_factory=dict)  #: column -> numpy dtype str, in order
    wcs: bool = True
    frame_rate: float | None = None
    window_scale: float = 1.0
    #: format the rows as CSV where they are computed (:func:`run_unit`), so the main
    #: process only writes bytes (set by :func:`execute` for a plain CSV output)
    csv: bool = False


@dataclass
class FrameOut:
    """One frame's result: rows as columns, statistics, or why it was skipped."""

    index: int
    file: str
    frame_in_file: int
    n: int = 0
    cols: dict | None = None
    stats: dict | None = None
    skip: str | None = None
    warning: str | None = None
    wcs_warning: str | None = None  #: "<file>: unusable celestial WCS ..."
    wcs: dict | None = None
    failed: int = 0  #: rows flagged FAILED
    span: tuple | None = None  #: (start, stop) of its rows in ``UnitOut.csv`` (cols dropped)


def frame_batches(
    data, bad, settings: Settings, saturation: float, window_scale: float = 1.0, scale=None
):
    """Detect spots in one calibrated frame and cut their batches (see
    :func:`spotcli.detect.detect_frame`)."""
    from spotcli.detect import detect_frame

    if scale is None:  # keep the call detect_frame's tests patch
        return detect_frame(data, bad, settings, saturation, window_scale)
    return detect_frame(data, bad, settings, saturation, window_scale, scale=scale)


def centroid_frame(batches, det, method: str | None, params: dict, settings: Settings) -> dict:
    """Run ``method`` on every batch of a frame; columns as arrays in detection order.

    Adds ``parent`` (the deblending parent, when detection gives it) and the
    shape/photometry columns of :func:`spotcli.columns.spot_columns`."""
    from spotcli.centroid import run

    try:
        from spotcli.columns import spot_columns
    except ImportError:  # pragma: no cover - before the columns module
        spot_columns = None
    n = det.n
    cols: dict[str, np.ndarray] = {
        "x": det.peak_x.astype(np.float64),
        "y": det.peak_y.astype(np.float64),
        "flux": det.flux.astype(np.float64),
        "background": np.zeros(n),
        "peak": det.peak.astype(np.float64),
        "npix": np.asarray(det.npix, dtype=np.int64),
        "flag": det.flag.astype(np.int64),
    }
    parent = getattr(det, "parent", None)
    if parent is not None:
        cols["parent"] = np.asarray(parent, dtype=np.int64)

    def put(k, v, idx):
        col = cols.get(k)
        if col is None:
            v = np.asarray(v)
            col = cols[k] = _blank(n, v.dtype)
        col[idx] = v

    for idx, batch in batches:
        cols["background"][idx] = batch.background
        cols["flag"][idx] = batch.flag
        fused = None
        if method == "cg" and not params and not settings.crlb and spot_columns is not None:
            from spotcli.centroid.moments import cg_columns

            fused = cg_columns(batch)  # run + spot_columns in one pass (the same arrays)
        if fused is not None:
            for part in fused:
                for k, v in part.items():
                    put(k, v, idx)
            continue
        if method is None:
            out = {}
        else:
            out = run(method, batch, **params)
            if settings.crlb:  # the bound of the fitted model (point / round / fixed sigma)
                from spotcli.crlb import add_crlb, crlb_options

                out = add_crlb(batch, out, **crlb_options(method, params))
            for k, v in out.items():
                put(k, v, idx)
        if spot_columns is not None and batch.n:
            ref = dict(out) if out else {"flux": cols["flux"][idx]}
            for k, v in spot_columns(batch, ref).items():
                put(k, v, idx)
    if method is None:
        cols.update(
            bbox_x=det.bbox[:, 0].astype(np.int64),
            bbox_y=det.bbox[:, 1].astype(np.int64),
            bbox_w=det.bbox[:, 2].astype(np.int64),
            bbox_h=det.bbox[:, 3].astype(np.int64),
        )
    return cols


def _blank(n: int, dtype: np.dtype) -> np.ndarray:
    """``np.full(n, nan or 0, dtype)`` (NaN for floats), without ``full``'s casts."""
    if dtype.kind not in "fiub":
        return np.full(n, 0, dtype=dtype)
    a = np.empty(n, dtype)
    a.fill(np.nan if dtype.kind == "f" else 0)
    return a


def _const(n: int, v, dtype) -> np.ndarray:
    """``np.full(n, v, dtype)``; an object array holds ``v`` itself in every row
    (``full`` casts a str through a unicode array: a new str a row, ~10x slower)."""
    a = np.empty(n, dtype)
    a.fill(v)
    return a


# ------------------------------------------------------------------ one frame


def process_frame(frame, job: Job) -> FrameOut:
    """Detect and centroid one :class:`spotcli.io.Frame` under ``job``.

    Never raises for a bad frame: the reason goes into ``FrameOut.skip``.
    The columns follow ``job.schema`` (missing ones NaN / 0 / "")."""
    from spotcli import io

    s = job.settings
    out = FrameOut(frame.index, frame.file, frame.frame_in_file)
    try:
        if job.shape is not None and frame.data.shape != tuple(job.shape):
            raise ValueError(
                f"frame is {_wh(frame.data.shape)} but the first frame was {_wh(job.shape)};"
                " one run needs frames of one size"
            )
        scan = getattr(job.cal, "apply_scan", None)
        if scan is not None:  # one pass: finite pixels and magnitude_scale
            data, bad, scale = scan(frame)
        else:
            (data, bad), scale = job.cal.apply(frame), None
        sat = s.saturation if s.saturation is not None else frame.saturation
        bg, det, batches = frame_batches(data, bad, s, sat, job.window_scale, scale)
        cols = centroid_frame(batches, det, job.method, job.params, s)
        n = det.n
        out.warning = getattr(det, "warning", None)
        extra = _sky_time(frame, job, cols, n, out)
    except io.InputError:
        raise
    except ValueError as exc:
        out.skip = str(exc)
        return out
    except Exception as exc:  # a bug or resource limit must not lose the rest of the run
        if _interrupted(exc):
            raise KeyboardInterrupt from None
        out.skip = f"internal error ({type(exc).__name__}: {exc})"
        return out
    head = {
        "frame": _const(n, frame.index, np.int64),
        "file": _const(n, frame.file, object),
        "frame_in_file": _const(n, frame.frame_in_file, np.int64),
        "spot": np.arange(n, dtype=np.int64),
        "method": _const(n, job.method or "detect", object),
    }
    allcols = {**head, **cols, **extra}
    out.n = n
    out.cols = conform(allcols, job.schema, n) if job.schema else allcols
    if n:
        out.failed = int(np.count_nonzero(out.cols["flag"] & int(Flag.FAILED)))
    out.stats = {
        "frame": frame.index,
        "file": frame.file,
        "frame_in_file": frame.frame_in_file,
        "background": bg.global_level,
        "noise": bg.global_rms,
        "threshold": det.threshold,
        "spots": n,
        **{k: v for k, v in frame.meta.items() if k in ("DATE-OBS", "EXPTIME")},
    }
    return out


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` stands for a Ctrl-C: numba returns a KeyboardInterrupt that
    lands while a kernel hands back its arrays as a SystemError caused by it."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def _sky_time(frame, job: Job, cols: dict, n: int, out: FrameOut) -> dict:
    """ra, dec from the frame's WCS; date_obs, mjd, time_s from its time keywords."""
    extra: dict = {}
    try:
        from spotcli import sky
    except ImportError:  # pragma: no cover - before the sky module
        return extra
    meta = frame.meta or {}
    if job.wcs and meta.get("header") is not None:
        w, warning = sky.frame_wcs(meta)
        if warning:
            out.wcs_warning = f"{frame.file}: {warning}"
        if w is not None:
            extra["ra"], extra["dec"] = sky.radec(w, cols["x"], cols["y"])
            out.wcs = sky.wcs_summary(w)
    t = sky.frame_time(meta, job.frame_rate, frame.index)
    for k, v in t.items():
        if v is None:
            continue
        extra[k] = np.full(n, v, dtype=object if isinstance(v, str) else np.float64)
    return extra


def _fill(dtype: np.dtype, n: int):
    if dtype.kind == "f":
        return np.full(n, np.nan, dtype=dtype)
    if dtype.kind == "O":
        return _const(n, "", object)
    return np.zeros(n, dtype=dtype)


def conform(cols: dict, schema: dict, n: int) -> dict:
    """``cols`` in the order and dtypes of ``schema``; missing columns filled
    (NaN, 0, ""), columns not in the schema dropped."""
    out = {}
    for k, dt in schema.items():
        dt = np.dtype(dt)
        v = cols.get(k)
        if v is None:
            out[k] = _fill(dt, n)
        else:
            if type(v) is not np.ndarray:
                v = np.asarray(v)
            out[k] = v if v.dtype == dt else v.astype(dt)
    return out


# ------------------------------------------------------------------ the probe


def _probe_schema(job: Job, first) -> dict:
    """The run's columns (name -> dtype) before any row is written: the full
    pipeline on a small synthetic frame with one bright spot (so a method's
    extras are known even if the first real frames have no spots), plus the
    sky/time columns the first real frame's header gives."""
    from spotcli import io
    from spotcli.io import Frame

    yy, xx = np.mgrid[0:48, 0:48]
    rng = np.random.default_rng(0)
    img = 100.0 + rng.normal(0, 3.0, (48, 48))
    img += 3e3 * np.exp(-((xx - 23.7) ** 2 + (yy - 24.2) ** 2) / (2 * 1.6**2))
    probe = Job(
        job.settings,
        job.method,
        job.params,
        io.Calibration.load(),
        None,
        {},
        False,
        None,
        job.window_scale,
    )
    s = job.settings
    if isinstance(s.window, int) and s.window > 40 or s.margin > 20:
        img = np.pad(img, 64, constant_values=100.0) + rng.normal(0, 3.0, (176, 176))
    fr = Frame(img, "probe", 0, 0, {}, np.inf)
    got = process_frame(fr, probe)
    cols = dict(got.cols or {})
    n = got.n
    if not n:  # settings under which the synthetic spot is not detected: the method alone
        cols = _probe_method(job)
        n = len(cols["x"])
    if first is not None:
        extra = _sky_time(first, job, {"x": np.zeros(1), "y": np.zeros(1)}, 1, FrameOut(0, "", 0))
        cols.update(extra)
    for k, v in list(cols.items()):
        if k in SCHEMA and SCHEMA[k].dtype != str(np.asarray(v).dtype):
            cols[k] = np.asarray(v).astype(SCHEMA[k].dtype) if n else np.empty(0, SCHEMA[k].dtype)
    names = COLUMNS + [k for k in cols if k not in COLUMNS]
    return {k: str(np.asarray(cols[k]).dtype) if k in cols else SCHEMA[k].dtype for k in names}


def _probe_method(job: Job) -> dict:
    """The columns of one synthetic cutout through the method (as ``registry.check``
    builds it), for when the synthetic frame yields no detection."""
    from spotcli.batch import from_cutouts

    yy, xx = np.mgrid[0:9, 0:9]
    spot = 10.0 + 1e3 * np.exp(-((xx - 4.2) ** 2 + (yy - 3.9) ** 2) / 2.0)
    batch = from_cutouts(spot, background=10.0, noise=1.0)
    cols = {k: np.zeros(1, dtype=SCHEMA[k].dtype) for k in COLUMNS if SCHEMA[k].dtype != "object"}
    cols["parent"] = np.zeros(1, dtype=np.int64)
    out: dict = {}
    try:
        if job.method is not None:
            from spotcli.centroid import run

            out = run(job.method, batch, **job.params)
            if job.settings.crlb:
                from spotcli.crlb import add_crlb, crlb_options

                out = add_crlb(batch, out, **crlb_options(job.method, job.params))
        from spotcli.columns import spot_columns

        out = {**out, **spot_columns(batch, out or {"flux": np.zeros(1)})}
    except Exception:  # the probe must never stop a run; the rows then carry what is known
        pass
    cols.update({k: np.asarray(v)[:1] for k, v in out.items()})
    if job.method is None:
        cols.update(
            {k: np.zeros(1, dtype=np.int64) for k in ("bbox_x", "bbox_y", "bbox_w", "bbox_h")}
        )
    return cols


# ------------------------------------------------------------------ sources and units


def _sources(inputs) -> tuple[list, list[str]]:
    """Sources (paths and :class:`spotcli.io.ArraySource`) in input order, and
    their names for the ``file`` column."""
    from spotcli import io

    sources = io.expand_inputs(inputs)
    return sources, [str(x) if isinstance(x, io.ArraySource) else os.fspath(x) for x in sources]


def frame_counts(sources: list, hdu) -> list[int]:
    """Frames in each source from headers only (:func:`spotcli.io.frame_counts`:
    FITS NAXIS3, TIFF page count, video frame count; no frame is decoded). The
    frame indices follow these counts, so a skipped file leaves a gap."""
    from spotcli import io

    return [max(int(c), 1) for c in io.frame_counts(sources, hdu)]


def make_units(counts: list[int], size: int = UNIT_FRAMES) -> list[list[tuple]]:
    """Units of work: lists of ``(source, start, stop)`` segments holding up to
    ``size`` frames; the last segment of a file is open-ended (``stop=None``)
    so a file with more frames than its header said is still read in full."""
    units: list[list[tuple]] = []
    cur: list[tuple] = []
    held = 0
    for k, c in enumerate(counts):
        if c <= 1:
            cur.append((k, 0, None))
            held += 1
            if held >= size:
                units.append(cur)
                cur, held = [], 0
            continue
        if cur:
            units.append(cur)
            cur, held = [], 0
        for start in range(0, c, size):
            stop = start + size if start + size < c else None
            units.append([(k, start, stop)])
    if cur:
        units.append(cur)
    return units


def read_segment(source, name: str, start: int, stop, offset: int, s: Settings, notices: list):
    """Frames ``start:stop`` of one source, read by the worker itself (Frame, or
    one Skipped for the rest of an unreadable source).

    ``frame.index = offset + frame_in_file`` (offset = frames of the sources
    before, from their header counts)."""
    from spotcli import io
    from spotcli.io.formats import ReadError, open_source
    from spotcli.io.frames import _frame, _unexpected

    told: set[str] = set()

    def tell(msg):
        if msg and msg not in told:
            told.add(msg)
            notices.append(msg)

    done = start
    try:
        opened = open_source(source, s.hdu)
        try:
            for plane in opened.planes(start):
                if stop is not None and plane.index >= stop:
                    return
                frame = _frame(plane, name, offset + plane.index, s.invert, tell)
                done = plane.index + 1
                yield frame
        finally:
            opened.close()
    except (KeyboardInterrupt, GeneratorExit):
        raise
    except Exception as exc:  # one bad file never stops the run
        problem = exc.problem if isinstance(exc, ReadError) else _unexpected(exc)
        yield io.Skipped(name, problem, done if done else None)


@dataclass
class UnitOut:
    frames: list  #: FrameOut and spotcli.io.Skipped, in order
    notices: list
    #: with ``job.csv``: the CSV rows of its frames, each frame's ``span`` in it
    csv: bytes | None = None


def run_unit(job: Job, unit: list, sources: list, names: list, offsets: list) -> UnitOut:
    """Process one unit of work (in the calling process or a worker)."""
    from spotcli import io

    notices: list = []
    got: list = []
    for k, start, stop in unit:
        for item in read_segment(
            sources[k], names[k], start, stop, offsets[k], job.settings, notices
        ):
            if isinstance(item, io.Skipped):
                got.append(item)
            else:
                got.append(process_frame(item, job))
    out = UnitOut(got, notices)
    if job.csv:
        _format_rows(out, job.schema)
    return out


def _format_rows(out: UnitOut, schema: dict) -> None:
    """The unit's rows as CSV text (``out.csv``; each frame's ``span``, its ``cols``
    dropped), unless a string needs quotes: then the columns stay (the writer decides
    quoting per chunk, and the main process may drop the frames of a failed file)."""
    from spotcli.io.tables import csv_rows

    rows = [fo for fo in out.frames if isinstance(fo, FrameOut) and fo.n and fo.cols]
    if not rows:
        return
    first = rows[0].cols
    cols = {k: np.concatenate([r.cols[k] for r in rows]) for k in schema if k in first}
    for r in rows:  # (memory: one copy of the rows at a time)
        r.cols = None
    bounds = np.concatenate([[0], np.cumsum([r.n for r in rows])])
    text = csv_rows(cols)
    ends = None
    if text is not None:
        ends = np.flatnonzero(np.frombuffer(text, dtype=np.uint8) == 10) + 1  # a line a row
    if ends is None or len(ends) != bounds[-1]:  # quoting needed: the columns go back
        for r, a, b in zip(rows, bounds[:-1], bounds[1:], strict=True):
            r.cols = {k: v[a:b] for k, v in cols.items()}
        return
    start = 0
    for fo, b in zip(rows, bounds[1:], strict=True):
        stop = int(ends[b - 1])
        fo.span, start = (start, stop), stop
    out.csv = text


# ------------------------------------------------------------------ tuning


def _tune(m, params: dict, s: Settings, frames, warn, result: RunResult) -> None:
    """Fix a method's unset parameters before the (parallel) loop.

    With :mod:`spotcli.centroid.tuning`: the eligible spots (high SNR,
    isolated, unflagged) of frames in order until ``tune_min_spots``, then
    ``tuning.tune``; a warning when fewer were found. Without it: the
    method's ``calibrate`` hook on the first frame with spots."""
    try:
        from spotcli.centroid import tuning
    except ImportError:
        tuning = None
    need = int(getattr(s, "tune_min_spots", 32) or 1)
    batches, count, where = [], 0, []
    for frame, data, bad in frames:
        sat = s.saturation if s.saturation is not None else frame.saturation
        try:
            _, det, bl = frame_batches(data, bad, s, sat, m.window_scale)
        except ValueError:
            continue
        if not det.n:
            continue
        if tuning is None:
            batches = [b for _, b in bl]
            result.calibrated = _calibrate(m, params, batches)
            result.calibrated_on = f"{frame.file} frame {frame.frame_in_file} ({det.n} spots)"
            return
        for _, b in bl:
            ok = int(np.count_nonzero(tuning.eligible(b)))
            if ok:
                batches.append(b)  # tune() selects the eligible spots itself
                count += ok
        where.append(frame)
        if count >= need:
            break
    if tuning is None:
        raise ValueError(f"no spots found to calibrate method '{m.name}'")
    if not count:
        raise ValueError(f"no isolated high-SNR spots found to tune method '{m.name}'")
    res = tuning.tune(m, params, batches)
    if not res:  # nothing was left to tune
        return
    result.tuning = res
    for k, v in res.items():
        if params.get(k) is None and np.isfinite(v["value"]):
            params[k] = result.calibrated[k] = float(v["value"])
    count = max(int(v["count"]) for v in res.values())
    first, last = where[0], where[-1]
    span = f"{first.file} frame {first.frame_in_file}"
    if last is not first:
        span += f" to {last.file} frame {last.frame_in_file}"
    result.calibrated_on = f"{span} ({count} spots)"
    if count < need:
        warn(
            f"tuned {', '.join(res)} of method '{m.name}' on only {count} isolated spots "
            f"(tune_min_spots = {need}); give more frames with --tune-frames"
        )


def _tunable_params(m) -> list[str]:
    """The parameters a method's hook fixes: ``m.tuned`` if the method says, else
    those without a default (``tc``'s ``sigma``); all of them when every one has a
    default (the hook may then fill any). Tuning is skipped when all are given."""
    names = getattr(m, "tuned", None)
    if names:
        return list(names)
    return [p.name for p in m.params if p.default is None] or [p.name for p in m.params] or ["_"]


def _calibrate(method, params: dict, batches: list) -> dict:
    """Fill the parameters the user left unset from ``method.tune``; return them."""
    if not batches:
        raise ValueError(f"no spots found to calibrate method '{method.name}'")
    kwargs = {**method.defaults(), **params}
    values: dict[str, list] = {}
    fixed: dict = {}
    for batch in batches:
        for k, v in method.tune(batch, **kwargs).items():
            values.setdefault(k, []).append((v, batch.n))
    for k, pairs in values.items():
        if params.get(k) is None:
            v = np.array([p[0] for p in pairs], dtype=float)
            w = np.array([p[1] for p in pairs], dtype=float)
            ok = np.isfinite(v)
            if not ok.any():
                raise ValueError(f"could not calibrate parameter '{k}' of method '{method.name}'")
            params[k] = fixed[k] = float(np.sum(v[ok] * w[ok]) / np.sum(w[ok]))
    return fixed


def _calibrated_frames(sources, names, counts, s: Settings, cal, limit: int = 10_000):
    """(frame, data, bad) of the run's frames in order, read lazily (for tuning)."""
    from spotcli import io

    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
    seen = 0
    for k, src in enumerate(sources):
        for item in read_segment(src, names[k], 0, None, offsets[k], s, []):
            if isinstance(item, io.Skipped):
                break
            data, bad = cal.apply(item)
            yield item, data, bad
            seen += 1
            if seen >= limit:
                return


def _first_frame(sources, names, counts, s: Settings):
    """The first readable frame of the run (its size is the run's size)."""
    from spotcli import io

    for k, src in enumerate(sources):
        for item in read_segment(src, names[k], 0, 1, 0, s, []):
            if not isinstance(item, io.Skipped):
                return item
            break
    return None


# ------------------------------------------------------------------ the run


def run_centroid(
    inputs: list,
    method: str | None,
    params: dict | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    notify: Callable[[str], None] | None = None,
    calibration_inputs: list[str] | None = None,
    **settings,
) -> RunResult:
    """Centroid every spot of every frame of ``inputs`` with ``method``
    (``None``: detection only, x/y are the peak pixel), serially, and keep the
    whole table in ``RunResult.table``. The collect-everything form of
    :func:`execute` for old callers."""
    jobs = settings.pop("jobs", 1)
    return execute(
        inputs,
        method,
        params,
        output=None,
        jobs=jobs,
        progress=progress,
        notify=notify,
        tune_inputs=calibration_inputs,
        **settings,
    )


def _wh(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


class _Stop(KeyboardInterrupt):
    """SIGTERM (or SIGINT) turned into an exception in the main thread."""


class _Critical:
    """While ``on``, SIGINT/SIGTERM are held and raised when it ends, so a unit's rows
    and its counts in the sidecar are written together (never half a CSV line)."""

    def __init__(self):
        self.on = False
        self.defer_all = False  # set by the pool / cluster driver, which polls ``pending``
        self.pending = None

    def __enter__(self):
        self.on = True

    def __exit__(self, *exc):
        self.on = False
        if self.pending is not None and exc[0] is None:
            signum, self.pending = self.pending, None
            raise _Stop(signum)


def _install_signals(critical: _Critical):
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, _frame):
        if critical.on or critical.defer_all:
            critical.pending = signum
            return
        raise _Stop(signum)

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except (ValueError, OSError):
            pass
    return old


def _restore_signals(old) -> None:
    import signal

    for sig, h in (old or {}).items():
        try:
            signal.signal(sig, h)
        except (ValueError, OSError, TypeError):
            pass


def execute(
    inputs: list,
    method: str | None = None,
    params: dict | None = None,
    *,
    output: str | None = None,
    fmt: str | None = None,
    jobs: int | str = 1,
    scheduler: str | None = None,
    regions: str | None = None,
    calibration: dict | None = None,
    tune_inputs: list | None = None,
    frame_rate: float | None = None,
    wcs: bool = True,
    progress: Callable[[int, int | None], None] | None = None,
    notify: Callable[[str], None] | None = None,
    warn: Callable[[str], None] | None = None,
    extra_meta: dict | None = None,
    explicit=None,
    **settings,
) -> RunResult:
    """The whole job behind ``spotcli centroid``/``detect`` and ``spotcli.centroid()``.

    ``inputs``: paths, folders, globs or numpy arrays. ``output``: a table path
    (format from the extension or ``fmt``), ``"-"`` for stdout, or ``None`` to keep
    the table in ``RunResult.table`` (the API). Rows are streamed in input order
    as frames finish; files are replaced atomically, with a ``.meta.json``
    sidecar. ``jobs``: worker processes (``"auto"`` = usable cores, 1 = in this
    process); ``scheduler``: ``"local"`` (a Dask LocalCluster of ``jobs``
    workers) or ``"tcp://host:port"`` (an existing dask.distributed cluster;
    workers read the frames themselves, so the inputs must be on a shared file
    system). Output bytes are the same whatever ``jobs`` and ``scheduler``.
    ``calibration`` is a loaded S-curve calibration (adds x_corr, y_corr).
    ``tune_inputs`` are the frames for a method's tuning hook (default: the
    run's first frames). ``warn(msg)`` gets one-line warnings (without the
    ``warning:`` prefix); default: stderr.

    ``explicit``: the names of the settings the user gave (the CLI: options not
    left at their default, config-file values included); default: the keywords
    in ``settings``. A setting not given takes the method's preference
    (:attr:`spotcli.centroid.registry.Method.settings`, e.g. iso11146: global
    background, no hot-pixel masking), else its global default
    (:func:`resolve_settings`). The effective settings go into the sidecar.

    Raises :class:`spotcli.errors.SpotcliError` subclasses; on SIGINT/SIGTERM
    stops the workers, writes the finished frames' rows to ``run.partial.csv``
    and ``run.partial.meta.json`` (``"interrupted": true``), leaves ``output``
    untouched and raises :class:`spotcli.errors.Interrupted`.
    """
    from spotcli import io, parallel
    from spotcli.centroid import get
    from spotcli.errors import Interrupted, ParameterError

    warned: set[str] = set()
    result = RunResult(table=None)

    def say(msg: str) -> None:
        if msg in warned:
            return
        warned.add(msg)
        result.warnings.append(msg)
        if warn is not None:
            warn(msg)
        else:
            print(f"warning: {msg}", file=sys.stderr)

    m = get(method) if method is not None else None
    s = resolve_settings(m, settings, explicit)
    params = dict(params or {})
    sources, names = _sources(inputs)
    cal = io.Calibration.load(s.dark, s.flat, s.mask, hdu=s.hdu)
    counts = frame_counts(sources, s.hdu)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
    total = int(sum(counts)) or None
    result.settings = asdict(s)
    result.method = method or "detect"
    njobs = parallel.resolve_jobs(jobs)
    result.jobs, result.scheduler = njobs, scheduler

    first = _first_frame(sources, names, counts, s)
    if first is not None:
        check_frame(s, first.data.shape)
    tunable = m is not None and m.tune is not None
    if tunable and any(params.get(k) is None for k in _tunable_params(m)):
        if tune_inputs:
            tsrc, tnames = _sources(tune_inputs)
            tcounts = frame_counts(tsrc, s.hdu)
            frames = _calibrated_frames(tsrc, tnames, tcounts, s, cal)
            label = "tuning frames " + ", ".join(map(str, tnames))
        else:
            frames = _calibrated_frames(sources, names, counts, s, cal)
            label = None
        try:
            _tune(m, params, s, frames, say, result)
        except io.InputError:
            raise
        except ValueError as exc:
            if tune_inputs:  # frames the user named for it: an error
                raise ParameterError("tune_inputs", str(exc)) from None
            # the run's own frames hold no spot to tune on: the method runs untuned
            say(f"{exc}; its parameters stay unset (give frames with --tune-frames)")
        if label:
            result.calibrated_on = f"{label}: {result.calibrated_on}"
    result.method_params = {**(m.defaults() if m else {}), **params}
    job = Job(
        s,
        method,
        params,
        cal,
        None if first is None else tuple(first.data.shape),
        {},
        wcs,
        frame_rate,
        m.window_scale if m else 1.0,
    )
    job.schema = _probe_schema(job, first)
    if calibration is not None:
        job.schema.update(x_corr="float64", y_corr="float64")
    result.columns = list(job.schema)

    from spotcli import __version__

    meta = {
        "spotcli": __version__,
        "method": result.method,
        "method_params": result.method_params,
        "settings": result.settings,
        **({"tuning": result.tuning} if result.tuning else {}),
        **{k: v for k, v in result.settings.items() if v is not None},  # FITS keywords
    }
    writer = None
    if output is not None:
        from spotcli.io.tables import open_table

        writer = open_table(output, fmt, meta=meta)
        result.output = output
    regw = None
    if regions is not None:
        try:
            from spotcli.io.regions import RegionWriter
        except ImportError:
            raise ParameterError("regions", "region files need spotcli.io.regions") from None
        regw = RegionWriter(regions)

    # a plain CSV table: the rows are formatted where they are computed (workers)
    job.csv = bool(
        writer is not None
        and writer.fmt == "csv"
        and not writer.append
        and calibration is None
        and regw is None
    )
    units = make_units(counts, unit_frames(job.shape))
    chunks: list = []  # kept only when output is None (the API)
    dead: set[str] = set()
    det_warned = wcs_warned = False
    done = 0
    count_of = dict(zip(names, counts, strict=True))
    critical = _Critical()
    old = _install_signals(critical)
    stack = contextlib.ExitStack()
    try:
        it = parallel.ordered_map(
            job, units, sources, names, offsets, njobs, scheduler, signals=critical
        )
        stack.enter_context(contextlib.closing(it))  # stops the workers however the loop ends
        for unit_out in it:
            with critical:  # a signal now waits until this unit is written
                for msg in unit_out.notices:
                    if notify is not None:
                        notify(msg)
                rows = []
                spans = []
                for fo in unit_out.frames:
                    if isinstance(fo, io.Skipped):
                        if fo.file not in dead:
                            dead.add(fo.file)
                            result.skipped.append(fo)
                            # the progress bar still reaches its total
                            done += max(count_of.get(fo.file, 1) - (fo.frame_in_file or 0), 0)
                        continue
                    if fo.file in dead:
                        continue
                    if fo.skip is not None:
                        result.skipped.append(io.Skipped(fo.file, fo.skip, fo.frame_in_file))
                        done += 1
                        continue
                    if fo.warning and not det_warned:
                        det_warned = True  # one detection warning per run
                        say(fo.warning)
                    if fo.wcs_warning and not wcs_warned:
                        wcs_warned = True  # one WCS warning per run, naming the first file
                        say(fo.wcs_warning)
                    if fo.wcs and not result.wcs:
                        result.wcs = fo.wcs
                    result.frames += 1
                    result.spots += fo.n
                    if fo.n:
                        result.failed += fo.failed
                        if fo.span is not None:
                            spans.append((fo.span, fo.n))
                        else:
                            rows.append(fo.cols)
                    result.frame_stats.append(fo.stats)
                    result.last_frame = {
                        "frame": fo.index,
                        "file": fo.file,
                        "frame_in_file": fo.frame_in_file,
                    }
                    done += 1
                if spans:
                    writer.write_rows(
                        _kept(unit_out.csv, spans), sum(n for _, n in spans), job.schema
                    )
                    if writer.broken_pipe:
                        result.broken_pipe = True
                        break
                if rows:
                    chunk = {
                        k: np.concatenate([r[k] for r in rows]) for k in job.schema if k in rows[0]
                    }
                    if calibration is not None:
                        chunk = _apply_calibration(chunk, calibration)
                    if writer is not None:
                        writer.write(chunk)
                        if writer.broken_pipe:
                            result.broken_pipe = True
                            break
                    else:
                        chunks.append(chunk)
                    if regw is not None:
                        regw.add(_frame_df(chunk))
                if progress:
                    progress(done, total)
                # (memory: the unit's rows are not held while the next one is computed)
                unit_out = rows = spans = chunk = None
    except KeyboardInterrupt:
        result.interrupted = True
        stack.close()
        _drop(regw)
        _restore_signals(old)
        old = None
        where = _finish_partial(writer, output, result, extra_meta, job.schema)
        last = result.last_frame
        after = (
            f"after frame {last['frame']} ({last['file']} frame {last['frame_in_file']})"
            if last
            else "before any frame finished"
        )
        kept = f"; the rows of {result.frames} finished frames are in {where}" if where else ""
        exc = Interrupted(None if output == "-" else output, f"interrupted {after}{kept}")
        exc.result = result
        raise exc from None
    except BaseException:
        if writer is not None:
            writer.abort()
        _drop(regw)
        raise
    finally:
        stack.close()
        _restore_signals(old)
    if regw is not None:
        regw.close()
    if result.broken_pipe:
        writer.close()
        raise BrokenPipeError(32, "stdout closed by the reader")  # the CLI ends quietly, exit 0
    if writer is not None:
        _header_only(writer, job.schema)
        writer.close()
        if output != "-" and not writer.special:  # no sidecar beside /dev/null or a FIFO
            from spotcli.io import write_json

            write_json(_sidecar_path(output), _sidecar(result, extra_meta))
    else:
        result.table = _table(chunks, job.schema, calibration is not None)
    return result


def _kept(text: bytes, spans: list):
    """The rows of the frames kept (``spans``: ((start, stop), n)) out of a unit's CSV."""
    if all(spans[i][0][1] == spans[i + 1][0][0] for i in range(len(spans) - 1)):
        start, stop = spans[0][0][0], spans[-1][0][1]
        return text if start == 0 and stop == len(text) else memoryview(text)[start:stop]
    view = memoryview(text)
    return b"".join(view[a:b] for (a, b), _ in spans)


def resolve_settings(m, settings: dict, explicit=None) -> Settings:
    """The run's :class:`Settings`: ``settings``, except that those not in
    ``explicit`` (default: the keys of ``settings``) take the method ``m``'s
    preferred value (``Method.settings``) when it has one."""
    values = dict(settings)
    given = set(values) if explicit is None else set(explicit)
    for k, v in (getattr(m, "settings", None) or {}).items():
        if k not in given:
            values[k] = v
    return Settings(**values)


def _drop(regw) -> None:
    """An unfinished region file is dropped (the previous one stays)."""
    if regw is not None:
        with contextlib.suppress(Exception):
            (getattr(regw, "abort", None) or regw.close)()


def _apply_calibration(chunk: dict, calibration: dict) -> dict:
    from spotcli.calibrate import apply_calibration

    df = apply_calibration(_frame_df(chunk), calibration, force=True)
    return {k: df[k].to_numpy() for k in df.columns}


def _frame_df(chunk: dict):
    import pandas as pd

    return pd.DataFrame(chunk, copy=False)


def _table(chunks: list, schema: dict, calibrated: bool):
    import pandas as pd

    if not chunks:
        return pd.DataFrame({k: np.empty(0, dtype=dt) for k, dt in schema.items()})
    cols = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    return pd.DataFrame(cols, copy=False)


def _sidecar_path(output: str) -> str:
    return os.path.splitext(os.fspath(output))[0] + ".meta.json"


def _sidecar(result: RunResult, extra_meta: dict | None) -> dict:
    from spotcli.report import sidecar

    extra = dict(extra_meta or {})
    extra.setdefault("columns", result.columns)
    extra.setdefault("jobs", result.jobs)
    if result.scheduler:
        extra.setdefault("scheduler", result.scheduler)
    if result.tuning:
        extra.setdefault("tuning", result.tuning)
    if result.wcs:
        extra.setdefault("wcs", result.wcs)
    if result.warnings:
        extra.setdefault("warnings", result.warnings)
    if result.interrupted:
        extra["interrupted"] = True
        extra["last_frame"] = result.last_frame
    return sidecar(result, **extra)


def _header_only(writer, schema: dict) -> None:
    """No row written yet: write the header (CSV) / schema (Parquet, FITS, ECSV), so a
    run without rows never leaves a 0-byte or column-less table."""
    if writer.rows == 0 and getattr(writer, "_names", None) is None:
        writer.write({k: np.empty(0, dtype=dt) for k, dt in schema.items()})


def _finish_partial(writer, output, result: RunResult, extra_meta, schema: dict) -> str | None:
    """On an interrupt: the rows so far to ``run.partial.<ext>`` (+ sidecar); the
    header / schema alone when no frame had finished."""
    if writer is None or output == "-":
        return None
    with contextlib.suppress(Exception):
        _header_only(writer, schema)
    if getattr(writer, "special", False):  # a device / FIFO: the finished rows go into it
        try:
            writer.close()
        except Exception:
            writer.abort()
            return None
        return os.fspath(output)
    from spotcli.io import write_json
    from spotcli.io.tables import partial_path

    part = partial_path(output)
    try:
        writer.close(to=part)
        write_json(_sidecar_path(part), _sidecar(result, extra_meta))
    except Exception:
        writer.abort()
        return None
    return part
