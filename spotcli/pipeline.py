"""The frame loop: ingest → calibrate → detect → cut → centroid → table.

Frames are processed independently: nothing is carried from one frame to the
next except explicit inputs (settings, calibration frames, the parameters a
method's ``calibrate`` hook fixed on the first frame). A frame that cannot be
processed is recorded in ``RunResult.skipped`` and the run goes on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from spotcli.flags import Flag
from spotcli.settings import Settings, check_frame

#: Fixed leading columns of the centroid CSV (method extras follow).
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


@dataclass
class RunResult:
    table: object  #: pandas DataFrame (COLUMNS + extras)
    skipped: list = field(default_factory=list)  #: spotcli.io.Skipped entries
    frames: int = 0  #: frames processed
    spots: int = 0
    failed: int = 0  #: spots with Flag.FAILED
    frame_stats: list = field(default_factory=list)  #: per-frame background/noise/threshold
    method_params: dict = field(default_factory=dict)  #: parameters actually used
    calibrated: dict = field(
        default_factory=dict
    )  #: parameters fixed by the method's calibrate hook
    calibrated_on: str | None = None  #: where they were measured
    settings: dict = field(default_factory=dict)


def frame_batches(data, bad, settings: Settings, saturation: float, window_scale: float = 1.0):
    """Detect spots in one calibrated frame and cut their batches (see
    :func:`spotcli.detect.detect_frame`)."""
    from spotcli.detect import detect_frame

    return detect_frame(data, bad, settings, saturation, window_scale)


def centroid_frame(batches, det, method: str | None, params: dict, settings: Settings) -> dict:
    """Run ``method`` on every batch of a frame; columns as arrays in detection order."""
    from spotcli.centroid import run

    n = det.n
    cols: dict[str, np.ndarray] = {
        "x": det.peak_x.astype(np.float64),
        "y": det.peak_y.astype(np.float64),
        "flux": det.flux.astype(np.float64),
        "background": np.zeros(n),
        "peak": det.peak.astype(np.float64),
        "npix": det.npix,
        "flag": det.flag.copy(),
    }
    for idx, batch in batches:
        cols["background"][idx] = batch.background
        cols["flag"][idx] = batch.flag
        if method is None:
            continue
        out = run(method, batch, **params)
        if settings.crlb:
            from spotcli.crlb import add_crlb

            out = add_crlb(batch, out)
        for k, v in out.items():
            if k not in cols:
                cols[k] = np.full(n, np.nan if v.dtype.kind == "f" else 0, dtype=v.dtype)
            cols[k][idx] = v
    if method is None:
        cols.update(
            bbox_x=det.bbox[:, 0],
            bbox_y=det.bbox[:, 1],
            bbox_w=det.bbox[:, 2],
            bbox_h=det.bbox[:, 3],
        )
    return cols


def run_centroid(
    inputs: list[str],
    method: str | None,
    params: dict | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    notify: Callable[[str], None] | None = None,
    calibration_inputs: list[str] | None = None,
    **settings,
) -> RunResult:
    """Centroid every spot of every frame of ``inputs`` with ``method``
    (``None``: detection only, x/y are the peak pixel). A method with a
    ``calibrate`` hook fills its unset parameters from the spots of
    ``calibration_inputs`` (all their frames) or else the first frame with
    spots. ``settings`` are
    :class:`Settings` fields. Raises ``spotcli.io.InputError`` for unusable
    arguments (missing paths, bad calibration frames); a bad frame or file is
    skipped and reported, never fatal.
    """
    import pandas as pd

    from spotcli import io
    from spotcli.centroid import get

    s = Settings(**settings)
    m = get(method) if method is not None else None
    params = dict(params or {})
    paths = io.expand_inputs(inputs)
    cal = io.Calibration.load(s.dark, s.flat, s.mask, hdu=s.hdu)
    total = io.count_frames(paths, s.hdu)
    result = RunResult(table=None, settings=asdict(s))
    chunks = []
    first_shape = None
    pending_calibration = m is not None and m.calibrate is not None
    if pending_calibration and calibration_inputs:
        result.calibrated = _calibrate(m, params, _collect_batches(calibration_inputs, s, cal))
        result.calibrated_on = "calibration frames " + ", ".join(calibration_inputs)
        pending_calibration = False
    done = 0
    for item in io.iter_frames(paths, hdu=s.hdu, invert=s.invert, notify=notify):
        if isinstance(item, io.Skipped):
            result.skipped.append(item)
            continue
        frame = item
        if first_shape is None:
            check_frame(s, frame.data.shape)  # sizes that cannot fit: refuse before allocating
        try:
            if first_shape is None:
                first_shape = frame.data.shape
            elif frame.data.shape != first_shape:
                raise ValueError(
                    f"frame is {_wh(frame.data.shape)} but the first frame was {_wh(first_shape)};"
                    " one run needs frames of one size"
                )
            data, bad = cal.apply(frame)
            sat = s.saturation if s.saturation is not None else frame.saturation
            bg, det, batches = frame_batches(data, bad, s, sat, m.window_scale if m else 1.0)
            if pending_calibration and det.n:
                result.calibrated = _calibrate(m, params, [b for _, b in batches])
                result.calibrated_on = f"{frame.file} frame {frame.frame_in_file} ({det.n} spots)"
                pending_calibration = False
            cols = centroid_frame(batches, det, method, params, s)
        except io.InputError:
            raise
        except ValueError as exc:
            result.skipped.append(io.Skipped(frame.file, str(exc), frame.frame_in_file))
            continue
        except Exception as exc:  # a bug or resource limit must not lose the rest of the run
            problem = f"internal error ({type(exc).__name__}: {exc})"
            result.skipped.append(io.Skipped(frame.file, problem, frame.frame_in_file))
            continue
        n = det.n
        head = {
            "frame": np.full(n, frame.index),
            "file": np.full(n, frame.file, dtype=object),
            "frame_in_file": np.full(n, frame.frame_in_file),
            "spot": np.arange(n),
            "method": np.full(n, method or "detect", dtype=object),
        }
        chunks.append(pd.DataFrame({**head, **cols}))
        result.frames += 1
        result.frame_stats.append(
            {
                "frame": frame.index,
                "file": frame.file,
                "frame_in_file": frame.frame_in_file,
                "background": bg.global_level,
                "noise": bg.global_rms,
                "threshold": det.threshold,
                "spots": n,
                **{k: v for k, v in frame.meta.items() if k in ("DATE-OBS", "EXPTIME")},
            }
        )
        done += 1
        if progress:
            progress(done, total)
    table = pd.concat(chunks, ignore_index=True) if chunks else pd.DataFrame(columns=COLUMNS)
    extras = [c for c in table.columns if c not in COLUMNS]
    result.table = table[COLUMNS + extras]
    result.spots = len(table)
    result.failed = int((table["flag"].astype(np.int64) & int(Flag.FAILED)).astype(bool).sum())
    result.method_params = {**(m.defaults() if m else {}), **params}
    return result


def _calibrate(method, params: dict, batches: list) -> dict:
    """Fill the parameters the user left unset from ``method.calibrate``; return them."""
    if not batches:
        raise ValueError(f"no spots found to calibrate method '{method.name}'")
    kwargs = {**method.defaults(), **params}
    values: dict[str, list] = {}
    fixed: dict = {}
    for batch in batches:
        for k, v in method.calibrate(batch, **kwargs).items():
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


def _collect_batches(inputs, s: Settings, cal) -> list:
    from spotcli import io

    out = []
    for item in io.iter_frames(io.expand_inputs(inputs), hdu=s.hdu, invert=s.invert):
        if isinstance(item, io.Skipped):
            raise io.InputError(item.file, item.problem)
        data, bad = cal.apply(item)
        sat = s.saturation if s.saturation is not None else item.saturation
        out += [b for _, b in frame_batches(data, bad, s, sat)[2]]
    return out


def _wh(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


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
    **settings,
) -> RunResult:
    """The whole job behind ``spotcli centroid``/``detect`` and ``spotcli.centroid()``.

    ``inputs``: paths, folders, globs or numpy arrays. ``output``: a table path
    (format from the extension or ``fmt``), ``"-"`` for stdout, or ``None`` to keep
    the table in ``RunResult.table`` (the API). Rows are streamed in input order
    as frames finish; files are replaced atomically, with a ``.meta.json``
    sidecar. ``calibration`` is a loaded S-curve calibration (adds x_corr,
    y_corr). ``tune_inputs`` are the frames for a method's tuning hook.
    Raises :class:`spotcli.errors.SpotcliError` subclasses; on an interrupt
    writes the partial file and raises :class:`spotcli.errors.Interrupted`.

    (Interface stub: the scale-out work fills in jobs/scheduler/streaming.)
    """
    result = run_centroid(
        list(inputs),
        method,
        params,
        progress=progress,
        notify=notify,
        calibration_inputs=tune_inputs,
        **settings,
    )
    if calibration is not None:
        from spotcli.calibrate import apply_calibration

        result.table = apply_calibration(result.table, calibration, force=True)
    if output is not None:
        import os

        from spotcli.io import atomic_write_csv, write_json
        from spotcli.report import sidecar

        atomic_write_csv(result.table, output)
        if output != "-":
            meta = sidecar(result, **(extra_meta or {}))
            write_json(os.path.splitext(output)[0] + ".meta.json", meta)
    return result
