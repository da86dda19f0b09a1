"""``spotcli centroid`` and ``spotcli detect``: one call of :func:`spotcli.pipeline.execute`."""

from __future__ import annotations

import click

from spotcli.cli.options import (
    algorithm_option,
    detection_options,
    explicit_settings,
    force_option,
    output_options,
    params_option,
    run_options,
    setting_option,
    settings_from,
    tune_option,
)
from spotcli.errors import EXIT_OK, EXIT_SKIPPED
from spotcli.settings import BY_NAME


def _run(ctx, inputs, method, parsed, kwargs, **extra):
    """Validate the settings, run :func:`spotcli.pipeline.execute`, print the summary."""
    from spotcli import pipeline
    from spotcli.report import Reporter
    from spotcli.validate import Bounds, coerce

    run = {k: kwargs.pop(k) for k in ("jobs", "scheduler", "regions", "frame_rate", "wcs")}
    if run["jobs"] != "auto":
        run["jobs"] = coerce("jobs", run["jobs"], int, Bounds(low=1))
    run["frame_rate"] = coerce(
        "frame_rate", run["frame_rate"], float, Bounds(low=0, low_open=True, nullable=True)
    )
    output, fmt = kwargs.pop("output"), kwargs.pop("fmt")
    reporter = Reporter(quiet=kwargs.pop("quiet"), verbose=kwargs.pop("verbose"))
    settings = settings_from(kwargs)
    explicit = explicit_settings(ctx, settings)
    config = ctx.find_root().meta.get("config")
    if config:
        reporter.debug(f"config {config}")
    reporter.debug("settings " + ", ".join(f"{k}={v}" for k, v in settings.items()))
    with reporter.progress() as tick:
        result = pipeline.execute(
            list(inputs),
            method,
            parsed,
            output=output,
            fmt=fmt,
            progress=tick,
            notify=reporter.notice,
            warn=reporter.warn,
            extra_meta={"config": config, **extra.pop("meta", {})},
            explicit=explicit,
            **run,
            **extra,
            **settings,
        )
    reporter.summary(result, output)
    ctx.exit(EXIT_SKIPPED if result.skipped else EXIT_OK)


@click.command()
@click.argument("inputs", nargs=-1, required=True)
@algorithm_option()
@params_option()
@setting_option(BY_NAME["crlb"])
@click.option(
    "--calibration",
    type=click.Path(dir_okay=False),
    default=None,
    help="S-curve calibration JSON from 'spotcli calibrate'; adds x_corr, y_corr.",
)
@force_option
@tune_option
@setting_option(BY_NAME["tune_min_spots"])
@detection_options
@run_options
@output_options
@click.pass_context
def centroid(ctx, inputs, method, params, calibration, force, tune_frames, tune_frames_old, **kw):
    """Detect and centroid every spot; one table row per spot.

    INPUTS are files, folders and glob patterns (FITS, TIFF, PNG, PGM, BMP, JPEG, ...).

    \b
    Examples:
      spotcli centroid frames/ -m gf -o results.csv
      spotcli centroid 'run1/*.fits' -m cgt -p k=4 --window 9 -o -
      spotcli centroid frames/ -m tc --tune-frames collimator/ -o tc.parquet
    """
    from spotcli.centroid.registry import resolve

    parsed = resolve(method, params)
    calib = None
    if calibration:
        from spotcli.calibrate.inputs import load_calibration_for

        calib = load_calibration_for(calibration, method, force)
    tune = list(tune_frames) or list(tune_frames_old) or None
    _run(
        ctx,
        inputs,
        method,
        parsed,
        kw,
        calibration=calib,
        tune_inputs=tune,
        meta={"calibration": calibration},
    )


@click.command("detect")
@click.argument("inputs", nargs=-1, required=True)
@detection_options
@run_options
@output_options
@click.pass_context
def detect(ctx, inputs, **kw):
    """Detect spots without sub-pixel refinement (x, y = peak pixel).

    \b
    Example:
      spotcli detect frames/ --threshold 4 -o spots.csv
    """
    _run(ctx, inputs, None, {}, kw)
