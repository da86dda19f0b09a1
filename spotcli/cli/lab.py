"""Lab commands: ``spotcli repeatability``, ``spotcli calibrate``, ``spotcli apply``.

A thin click layer over :mod:`spotcli.calibrate` (numerics), :mod:`spotcli.calibrate.inputs`
(tables, method selection, calibration files) and :mod:`spotcli.report` (printing).
"""

from __future__ import annotations

import os

import click

from spotcli.cli.options import (
    FiniteFloat,
    detection_options,
    explicit_settings,
    force_option,
    format_option,
    method_option,
    methods_option,
    model_option,
    output_option,
    params_option,
    plot_option,
    quiet_option,
    radius_option,
    setting_option,
    settings_from,
    verbose_option,
)
from spotcli.errors import (
    EXIT_OK,
    EXIT_SKIPPED,
    CalibrationError,
    InputError,
    OutputError,
    ParameterError,
)
from spotcli.settings import BY_NAME


def _are_tables(paths) -> bool:
    from spotcli.calibrate.inputs import is_table

    kinds = {is_table(p) for p in paths}
    if len(kinds) > 1:
        raise ParameterError("inputs", "give either centroid tables or frames, not both")
    return kinds == {True}


def _write(df, path, fmt) -> None:
    from spotcli.io.tables import write_table

    write_table(df, path, fmt)


def _check_outputs(*paths) -> None:
    """Every output path can become a file (its folder exists, it is no folder),
    checked before a command computes or writes anything (the same lines as
    :mod:`spotcli.io.tables` gives when the write fails)."""
    for p in paths:
        if not p or p == "-":
            continue
        if os.path.isdir(p):
            raise OutputError(p, "cannot write: it is a directory (give a file name)")
        folder = os.path.dirname(os.path.abspath(p))
        if not os.path.isdir(folder):
            raise OutputError(p, f"cannot write: folder {folder} does not exist")


def _plot(fn, *args) -> None:
    from spotcli.calibrate.plot import PlotError

    try:
        fn(*args)
    except PlotError as exc:
        raise ParameterError("plot", str(exc).removeprefix("--plot ")) from None


def _centroid_frames(ctx, inputs, names, params, kwargs, reporter) -> tuple[dict, bool]:
    """Detect and centroid the frames once per method; ``({method: (table, source)}, skipped)``."""
    from spotcli import pipeline
    from spotcli.centroid.registry import resolve

    settings = settings_from(kwargs)
    out, skipped = {}, False
    for name in names:
        parsed = resolve(name, params) if params else {}
        result = pipeline.execute(
            list(inputs),
            name,
            parsed,
            notify=reporter.notice,
            warn=reporter.warn,
            explicit=explicit_settings(ctx, settings),
            **settings,
        )
        reporter.skipped(result)
        if result.frames and not result.spots:
            from spotcli.report import no_spots_warning

            reporter.warn(no_spots_warning(result.frames, result.settings))
        skipped |= bool(result.skipped)
        out[name] = (result.table, inputs[0] if len(inputs) == 1 else "frames")
    return out, skipped


# ----------------------------------------------------------------- repeatability


@click.command("repeatability")
@click.argument("inputs", nargs=-1, required=True)
@method_option(help="Method to use (picks it from a mixed table).")
@methods_option("Compare several methods (from the tables, or run each on the frames).")
@params_option("Method parameter KEY=VALUE (frames input).")
@radius_option("Link radius (px): a detection joins the nearest track within it.")
@click.option(
    "--memory",
    type=click.IntRange(0),
    default=1,
    show_default=True,
    help="Frames a spot may be missing without breaking its track.",
)
@click.option(
    "--min-frames",
    type=click.IntRange(2),
    default=3,
    show_default=True,
    help="Drop tracks seen in fewer frames.",
)
@click.option(
    "--drop-merged",
    is_flag=True,
    default=False,
    help="Leave out tracks that merge (default: stop with an error).",
)
@output_option("Per-track statistics table ('-' = stdout).", default=None)
@click.option(
    "--compare",
    "compare_out",
    help="Per-method comparison table (std x/y per track, one column per method).",
)
@format_option
@plot_option("PNG: scatter about the track means, std vs flux.")
@click.option(
    "--max-rows", type=click.IntRange(0), default=25, show_default=True, help="Rows printed."
)
@quiet_option("No terminal table.")
@verbose_option
@detection_options
@click.pass_context
def repeatability(
    ctx,
    inputs,
    method,
    methods,
    params,
    radius,
    memory,
    min_frames,
    drop_merged,
    output,
    compare_out,
    fmt,
    plot,
    max_rows,
    quiet,
    verbose,
    **kwargs,
):
    """Repeatability of a static run: link spots into tracks, per-track std,
    RMS radius (paper 001 eq. 52), peak-to-peak and Allan deviation.

    INPUTS are centroid tables (from 'spotcli centroid'; CSV, Parquet, ECSV), or
    frames together with --method/--methods to detect and centroid them first.

    \b
    Examples:
      spotcli repeatability static.csv -o tracks.csv
      spotcli repeatability run/ --methods cg,cgt,gf --compare table.csv --plot rep.png
      spotcli repeatability cg.csv gf.csv --compare table.csv
    """
    import pandas as pd

    from spotcli.calibrate.inputs import check_methods, split_methods, tables_by_method
    from spotcli.calibrate.repeatability import compare_methods, method_summary
    from spotcli.calibrate.repeatability import repeatability as rep
    from spotcli.calibrate.tracks import TrackMergeError
    from spotcli.report import Reporter, print_repeatability

    reporter = Reporter(quiet=quiet, verbose=verbose)
    names = split_methods(methods)
    if method and names:
        raise ParameterError("methods", "give --method or --methods, not both")
    if names or method:
        check_methods(names or [method], "methods" if names else "method")
    _check_outputs(output, compare_out)
    if plot:  # before anything is computed or written
        from spotcli.calibrate.plot import check_path

        _plot(check_path, plot)
    skipped = False
    if _are_tables(inputs):
        tables = tables_by_method(list(inputs), method, names)
    else:
        tables, skipped = _centroid_frames(
            ctx, inputs, names or [method or "cg"], params, kwargs, reporter
        )
    on_merge = "drop" if drop_merged else "error"
    stats, linked = {}, {}
    for name, (table, source) in tables.items():
        try:
            linked[name], stats[name] = rep(table, radius, memory, min_frames, on_merge)
        except TrackMergeError as exc:
            raise InputError(
                f"{source} (method {name})", f"{exc}, or leave them out with --drop-merged"
            ) from None
        dropped = linked[name].attrs.get("dropped", 0)
        if dropped:
            reporter.warn(f"method {name}: {dropped} detections of merging tracks left out")
        if stats[name].empty:
            raise InputError(
                source,
                f"no track of method '{name}' has {min_frames} frames or more "
                "(raise --radius or --memory, or lower --min-frames)",
            )
    long = pd.concat([s.assign(method=n) for n, s in stats.items()], ignore_index=True)
    long = long[["method", *[c for c in long.columns if c != "method"]]]
    wide = compare_methods(stats, radius=max(radius, 1.0)) if len(stats) > 1 else None
    if output:
        _write(long, output, fmt)
    if compare_out:
        _write(wide if wide is not None else compare_methods(stats), compare_out, fmt)
    if plot:
        from spotcli.calibrate.plot import plot_repeatability

        _plot(plot_repeatability, linked, stats, plot)
    if not quiet:
        print_repeatability(stats, wide, method_summary(stats), max_rows)
    ctx.exit(EXIT_SKIPPED if skipped else EXIT_OK)


# ----------------------------------------------------------------- calibrate


@click.command("calibrate")
@click.argument("centroids", type=click.Path(dir_okay=False))
@click.option(
    "--positions",
    type=click.Path(dir_okay=False),
    help="Table: frame (or file) -> commanded x_cmd, y_cmd in px (e.g. positions.csv of "
    "'spotcli simulate').",
)
@click.option(
    "--angles",
    type=click.Path(dir_okay=False),
    help="Table: frame (or file) -> turntable angle_x, angle_y; needs --focal-length-mm, "
    "--pixel-size.",
)
@click.option("--focal-length-mm", type=FiniteFloat(0, min_open=True), help="Focal length (mm).")
@setting_option(BY_NAME["pixel_size"])
@click.option(
    "--angle-unit",
    type=click.Choice(["deg", "arcsec", "rad"]),
    default="deg",
    show_default=True,
    help="Unit of --angles.",
)
@click.option("--step", type=FiniteFloat(), help="Even sweep: commanded step (px).")
@click.option("--frames-per-position", type=click.IntRange(1), help="Even sweep: K.")
@method_option(help="Method to calibrate (from a mixed table).")
@methods_option("Calibrate several methods; -o must contain {method}.")
@click.option(
    "--order",
    type=click.IntRange(1, 20),
    default=3,
    show_default=True,
    help="Harmonics: sin(2πkφ), k=1..order (eq. 28-29 are k=1,2).",
)
@click.option("--cos", is_flag=True, default=False, help="Also fit cos(2πkφ) terms.")
@click.option(
    "--lut-bins", type=click.IntRange(2, 1000), default=16, show_default=True, help="Table nodes."
)
@model_option("Model 'apply' uses by default (both are stored).", default="harmonic")
@click.option(
    "--axes",
    type=click.Choice(["auto", "x", "y", "xy"]),
    default="auto",
    show_default=True,
    help="Axes to calibrate (auto: those that move at least 0.5 px).",
)
@click.option(
    "--settle",
    type=click.IntRange(0),
    default=0,
    show_default=True,
    help="Drop the first N frames at every position.",
)
@radius_option("Link radius (px) when frames hold several spots.")
@click.option(
    "--null-p",
    type=FiniteFloat(0, 1),
    default=1e-3,
    show_default=True,
    help="Zero the harmonic model when its terms are not significant at this p-value (0: never).",
)
@output_option("Calibration JSON to write.", default=None, required=True)
@click.option("--points", help="Table of the S-curve points (per position).")
@format_option
@plot_option("PNG: S-curve points, model, residual after.")
@quiet_option("No terminal table.")
def calibrate(
    centroids,
    positions,
    angles,
    focal_length_mm,
    pixel_size,
    angle_unit,
    step,
    frames_per_position,
    method,
    methods,
    order,
    cos,
    lut_bins,
    model,
    axes,
    settle,
    radius,
    null_p,
    output,
    points,
    fmt,
    plot,
    quiet,
    **aliases,
):
    """Calibrate the S-curve (systematic error vs pixel phase) from a sweep.

    CENTROIDS is the centroid table of the sweep. Give the commanded positions as
    --positions FILE, --angles FILE (with --focal-length-mm and --pixel-size), or
    --step PX --frames-per-position K.

    \b
    Examples:
      spotcli calibrate sweep.csv --positions positions.csv -o cal.json --plot s.png
      spotcli calibrate sweep.csv --step 0.0667 --frames-per-position 20 -o cal.json
      spotcli calibrate sweep.csv --angles tt.csv --focal-length-mm 25 --pixel-size 5.3 -o cal.json
    """
    from spotcli.calibrate import scurve as S
    from spotcli.calibrate.inputs import read_centroids, split_methods
    from spotcli.io.tables import read_table
    from spotcli.report import print_calibration

    pixel_size = settings_from({"pixel_size": pixel_size, **aliases})["pixel_size"]
    forms = [f for f, v in (("--positions", positions), ("--angles", angles)) if v]
    if step is not None or frames_per_position is not None:
        forms.append("--step")
    if len(forms) != 1:
        raise ParameterError(
            "positions",
            "give the commanded positions once: --positions FILE, --angles FILE, or "
            "--step PX --frames-per-position K" + (f" (got {', '.join(forms)})" if forms else ""),
        )
    if forms == ["--step"] and (step is None or frames_per_position is None):
        raise ParameterError("step", "needs --frames-per-position (and vice versa)")
    if angles and not (focal_length_mm and pixel_size):
        raise ParameterError("angles", "needs --focal-length-mm and --pixel-size")
    names = split_methods(methods)
    if method and names:
        raise ParameterError("methods", "give --method or --methods, not both")
    if len(names) > 1 and "{method}" not in output:
        raise ParameterError(
            "output", "with several --methods the output name must contain {method}"
        )
    first = (names or [method or "cg"])[0]
    _check_outputs(*(p.replace("{method}", first) for p in (output, points) if p))
    if plot:  # before anything is computed or written
        from spotcli.calibrate.plot import check_path

        _plot(check_path, plot.replace("{method}", first))
    table = read_centroids(centroids)
    cmd_src = centroids if forms == ["--step"] else (positions or angles)
    try:
        if forms == ["--step"]:
            cmd = S.commanded_from_step(table["frame"], step, frames_per_position, settle)
        else:
            cmd = S.commanded_from_table(
                read_table(cmd_src),
                "positions" if positions else "angles",
                focal_length_mm,
                pixel_size,
                angle_unit,
            )
    except S.CalibrationError as exc:
        raise CalibrationError(cmd_src, str(exc)) from None
    conditions = {"source": os.path.abspath(centroids), "commanded": forms[0]}
    if step is not None:
        conditions["step"] = step
    for name in names or [method]:
        try:
            calib, pts = S.calibrate_sweep(
                table,
                cmd,
                method=name,
                order=order,
                cos=cos,
                lut_bins=lut_bins,
                model=model,
                axes="auto" if axes == "auto" else tuple(axes),
                radius=radius,
                settle=settle if forms != ["--step"] else 0,
                null_p=null_p,
                conditions=conditions,
            )
        except S.CalibrationError as exc:
            where = cmd_src if "commanded position" in str(exc) else centroids
            raise CalibrationError(where, str(exc)) from None
        except ParameterError:
            raise
        except ValueError as exc:  # track merges and other data problems
            raise InputError(centroids, str(exc)) from None
        out = output.replace("{method}", str(calib["method"]))
        S.save_calibration(out, calib)
        if points:
            _write(pts, points.replace("{method}", str(calib["method"])), fmt)
        if plot:
            from spotcli.calibrate.plot import plot_scurve

            _plot(plot_scurve, pts, calib, plot.replace("{method}", str(calib["method"])))
        if not quiet:
            print_calibration(calib, out)


# ----------------------------------------------------------------- apply


@click.command("apply")
@click.argument("centroids", type=click.Path(dir_okay=False))
@click.option(
    "-c",
    "--calibration",
    type=click.Path(dir_okay=False),
    required=True,
    help="Calibration JSON from 'spotcli calibrate'.",
)
@force_option
@model_option("Override the calibration's model.")
@output_option("Output table ('-' = stdout, CSV).")
@format_option
def apply_cmd(centroids, calibration, force, model, output, fmt):
    """Correct x/y with an S-curve calibration (paper 001 eq. 51); adds x_corr, y_corr.

    \b
    Examples:
      spotcli apply run.csv -c cal.json -o run_corr.csv
      spotcli apply run_gf.csv -c cal_cg.json --force -o -
    """
    from spotcli.calibrate.inputs import load_calibration_for, read_centroids
    from spotcli.calibrate.scurve import apply_calibration

    table = read_centroids(centroids)
    calib = load_calibration_for(calibration, None)
    try:
        out = apply_calibration(table, calib, force=force, model=model)
    except ValueError as exc:
        raise InputError(centroids, str(exc)) from None
    if force and "method" in table.columns:
        other = sorted({str(m) for m in table["method"].dropna()} - {calib.get("method")})
        if other:
            click.echo(
                f"warning: applied a calibration for '{calib.get('method')}' to method "
                f"{', '.join(other)} (--force)",
                err=True,
            )
    _write(out, output, fmt)
