"""The Python API: ``spotcli.centroid``, ``spotcli.detect``, ``spotcli.methods``.

In the style of ``sep.extract`` and ``trackpy.locate``: one call from an image
(or a whole sequence) to a :class:`pandas.DataFrame` with one row per spot.
The rows are the CLI's rows for the same input (both run
:func:`spotcli.pipeline.execute`); keywords are named as the CLI options
(``--read-noise`` → ``read_noise``). Pixel convention: 0-based, pixel centres
on integers, ``x`` = column, ``y`` = row.

Errors are :mod:`spotcli.errors` classes (``ParameterError`` naming the
keyword, ``InputError`` naming the file, ``CalibrationError``); inputs that are
skipped (an unreadable file, a frame of another size) and run warnings are
issued as :class:`SpotcliWarning` and listed in ``df.attrs["skipped"]`` /
``df.attrs["warnings"]``. A spot that fails is a row with NaN ``x, y`` and the
``FAILED`` flag, as in the CLI.
"""

from __future__ import annotations

import os
import warnings

from spotcli.errors import CalibrationError, ParameterError

#: keyword → ``execute`` argument for the run options (the rest are settings)
_RUN_OPTIONS = {
    "jobs": "jobs",
    "scheduler": "scheduler",
    "frame_rate": "frame_rate",
    "wcs": "wcs",
    "regions": "regions",
    "tune_frames": "tune_inputs",
    "calibration_frames": "tune_inputs",  # the CLI's hidden old spelling
}


class SpotcliWarning(UserWarning):
    """A skipped input or a run warning (the CLI prints these as ``warning:`` lines)."""


def centroid(source, method: str = "cg", params=None, **settings):
    """Detect and centroid every spot of ``source``; one row per spot.

    ``source``: a 2-D array (one frame), a 3-D array (frames along axis 0), a
    path, a folder, a glob pattern, or a list of them. ``method``: a name from
    :func:`methods` (``"cg"``, ``"gf"``, ``"mle"``, ...). ``params``: the method
    parameters, a dict (``{"k": 4}``) or ``["k=4"]`` strings as ``-p``.
    ``settings``: the CLI options as keywords: detection and camera settings
    (``threshold``, ``window``, ``gain``, ``read_noise``, ``background``, ...,
    see :mod:`spotcli.settings`), ``crlb=True``, and the run options ``jobs``
    (default 1: this process; ``"auto"``: one worker per core; same rows),
    ``scheduler``, ``frame_rate`` (Hz; adds ``time_s``), ``wcs`` (``False``:
    no ``ra, dec``), ``regions`` (a ds9 file to write), ``tune_frames``,
    ``calibration`` (an S-curve calibration JSON path or a loaded dict; adds
    ``x_corr, y_corr``) with ``force``.

    Returns a :class:`pandas.DataFrame` with the CLI's columns; ``df.attrs``
    holds the run record (``frames``, ``skipped``, ``warnings``,
    ``method_params``, ``tuning``, ``wcs`` (the WCS used), ``settings``).
    """
    from spotcli.centroid.registry import resolve

    if not isinstance(method, str):
        raise ParameterError("method", f"expects a method name, got {type(method).__name__}")
    if params is None:
        params = {}
    elif isinstance(params, str):
        params = [params]
    elif not isinstance(params, dict):
        params = list(params)
        for item in params:
            if not isinstance(item, str):
                raise ParameterError("params", f"expects KEY=VALUE strings or a dict, got {item!r}")
    try:
        parsed = resolve(method, params)  # the CLI's own check of -p
    except ParameterError:
        raise
    except ValueError as exc:
        raise ParameterError("params", str(exc)) from None
    return _run(source, method, parsed, settings)


def detect(source, **settings):
    """Detect spots without sub-pixel refinement (``x, y`` = peak pixel), as
    ``spotcli detect``; same ``source`` and keywords as :func:`centroid`
    (without ``method``/``params``). Adds ``bbox_x, bbox_y, bbox_w, bbox_h``."""
    for key in ("method", "params", "calibration", "force", "crlb"):
        if key in settings:
            raise ParameterError(key, "is not an option of detect (use spotcli.centroid)")
    return _run(source, None, {}, settings)


def methods():
    """The centroid methods as a DataFrame: ``name, family, summary, paper,
    equation, params`` (a list of ``{"name", "default", "type", "help"}``) and
    ``window_scale``, sorted by family as ``spotcli methods`` lists them."""
    import pandas as pd

    from spotcli.centroid.registry import methods as registry

    rows = []
    for m in registry().values():
        rows.append(
            {
                "name": m.name,
                "family": m.family,
                "summary": m.summary,
                "paper": m.paper,
                "equation": m.equation,
                "params": [
                    {
                        "name": p.name,
                        "default": p.default,
                        "type": getattr(p.type, "__name__", str(p.type)),
                        "help": p.help,
                    }
                    for p in m.params
                ],
                "window_scale": m.window_scale,
            }
        )
    return pd.DataFrame(rows, columns=list(rows[0]) if rows else None)


# --------------------------------------------------------------------- helpers


def _warn(text: str) -> None:
    """Issue a :class:`SpotcliWarning` attributed to the caller's line (the
    first frame outside the spotcli package)."""
    import sys

    level, f = 2, sys._getframe(1)
    while f is not None and f.f_globals.get("__name__", "").split(".")[0] == "spotcli":
        level += 1
        f = f.f_back
    warnings.warn(text, SpotcliWarning, stacklevel=level)


def _sources(source) -> list:
    import numpy as np

    if isinstance(source, str | os.PathLike | np.ndarray):
        return [source]
    if isinstance(source, list | tuple):
        if not source:
            raise ParameterError("source", "is empty: give an array, a path, a folder or a glob")
        return list(source)
    raise ParameterError(
        "source",
        f"expects an array, a path, a folder, a glob or a list of them, got {type(source).__name__}",
    )


def _calibration(calib, method: str | None, force: bool):
    """A calibration path loaded as the CLI loads ``--calibration``; a dict as given."""
    if calib is None:
        return None
    if isinstance(calib, dict):
        made_for = calib.get("method")
        if method is not None and made_for not in (None, method) and not force:
            raise CalibrationError(
                "calibration",
                f"calibration was made for method '{made_for}', not '{method}';"
                " recalibrate, or pass force=True to apply anyway",
            )
        return calib
    from spotcli.calibrate.inputs import load_calibration_for

    return load_calibration_for(calib, method, force)


def _run(source, method, params: dict, settings: dict):
    from spotcli import pipeline
    from spotcli.settings import BY_NAME, validate

    settings = dict(settings)
    known = [*BY_NAME, *_RUN_OPTIONS, "calibration", "force"]
    for key in settings:
        if key not in known:
            import difflib

            near = difflib.get_close_matches(key, known, n=3)
            hint = f"did you mean {', '.join(near)}?" if near else "see spotcli.settings.SETTINGS"
            raise ParameterError(key, f"unknown keyword ({hint})")
    run = {}
    for key, arg in _RUN_OPTIONS.items():
        if key in settings:
            value = settings.pop(key)
            if arg == "tune_inputs" and value is not None:
                value = _sources(value)
            run[arg] = value
    calib = _calibration(settings.pop("calibration", None), method, settings.pop("force", False))
    from spotcli.validate import Bounds, coerce

    if run.get("jobs", "auto") != "auto":
        run["jobs"] = coerce("jobs", run["jobs"], int, Bounds(low=1))
    if run.get("frame_rate") is not None:
        run["frame_rate"] = coerce(
            "frame_rate", run["frame_rate"], float, Bounds(low=0, low_open=True)
        )
    settings = validate(settings)  # ParameterError naming an unknown or bad setting
    inputs = _sources(source)
    messages: list[str] = []

    def warn(text: str) -> None:
        messages.append(text)
        _warn(text)

    result = pipeline.execute(
        inputs,
        method,
        params,
        output=None,
        calibration=calib,
        warn=warn,
        **run,
        **settings,
    )
    skipped = []
    for s in result.skipped:
        where = s.file if s.frame_in_file is None else f"{s.file} frame {s.frame_in_file}"
        text = f"{where}: {s.problem}"
        skipped.append(text)
        _warn(f"skipped {text}")
    table = result.table
    table.attrs.update(
        frames=result.frames,
        spots=result.spots,
        failed=result.failed,
        skipped=skipped,
        warnings=messages,
        method=method or "detect",
        method_params=dict(result.method_params),
        calibrated=dict(result.calibrated),
        tuning=dict(getattr(result, "tuning", {}) or {}),
        wcs=dict(getattr(result, "wcs", {}) or {}),
        settings=dict(result.settings),
    )
    return table
