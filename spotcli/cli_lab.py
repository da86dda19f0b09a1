"""Lab commands: ``spotcli repeatability``, ``spotcli calibrate``, ``spotcli apply``.

A thin click layer over :mod:`spotcli.calibrate`; numerics are imported inside
the commands so ``spotcli --help`` stays fast. Errors: a file that cannot be
used -> one line ``<file>: <problem>``, exit 1; a bad option -> exit 2.
"""

from __future__ import annotations

import sys

import click

from spotcli.cli import (
    POSITIVE,
    _opt,
    detection_options,
    library_errors,
    output_csv_option,
    shared_option,
)

CENTROID_COLUMNS = ("frame", "x", "y")


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _read_centroids(path: str):
    """A centroid CSV as a DataFrame; ClickException naming the file otherwise."""
    import pandas as pd

    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise click.ClickException(f"{path}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise click.ClickException(f"{path}: not a readable CSV ({_first_line(exc)})") from None
    missing = [c for c in CENTROID_COLUMNS if c not in df.columns]
    if missing:
        raise click.ClickException(
            f"{path}: not a centroid CSV (missing column {', '.join(missing)}); "
            "make one with 'spotcli centroid'"
        )
    if not df.empty and not pd.api.types.is_numeric_dtype(df["frame"]):
        raise click.ClickException(f"{path}: column 'frame' is not numeric")
    return df


def _first_line(exc) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _split_methods(value: str | None) -> list[str]:
    return [m.strip() for m in (value or "").split(",") if m.strip()]


def _check_method_names(names, param_hint):
    from spotcli.centroid.registry import methods

    known = methods()
    bad = [n for n in names if n not in known]
    if bad:
        raise click.BadParameter(
            f"unknown method '{bad[0]}'; choose from: {', '.join(sorted(known))}",
            param_hint=param_hint,
        )


def _tables_by_method(paths, method, method_list):
    """{method: (table, source)} from centroid CSVs, honouring --method/--methods."""
    wanted = [method] if method else method_list
    out: dict[str, tuple] = {}
    for path in paths:
        df = _read_centroids(path)
        if "method" not in df.columns:  # a CSV from elsewhere: name it after the file
            import os

            df = df.assign(method=os.path.splitext(os.path.basename(path))[0])
        present = [str(m) for m in df["method"].dropna().unique()]
        if not wanted and len(present) > 1:
            raise click.ClickException(
                f"{path}: contains several methods ({', '.join(sorted(present))}); pick one "
                "with --method or compare them with --methods " + ",".join(sorted(present))
            )
        for m in present:
            if wanted and m not in wanted:
                continue
            if m in out:
                raise click.ClickException(
                    f"{path}: method '{m}' is also in {out[m][1]}; give each method once"
                )
            out[m] = (df[df["method"] == m], path)
    missing = [m for m in wanted if m not in out]
    if missing:
        raise click.ClickException(f"{', '.join(paths)}: no rows of method '{missing[0]}'")
    if not out:
        raise click.ClickException(f"{', '.join(paths)}: no centroid rows")
    return out


def _is_csv(paths) -> bool:
    kinds = {p.lower().endswith(".csv") for p in paths}
    if len(kinds) > 1:
        raise click.UsageError("give either centroid CSVs or frames, not both")
    return kinds == {True}


def _centroid_frames(ctx, inputs, names, params, kwargs):
    """Run detection + centroiding (the lead's pipeline) once per method."""
    try:
        from spotcli.cli import _run
    except ImportError:  # pragma: no cover - pipeline not in this build
        raise click.UsageError(
            "frames input needs the centroid pipeline; run 'spotcli centroid' first "
            "and pass the CSV"
        ) from None
    from spotcli.centroid import get, parse_params
    from spotcli.centroid.registry import check

    out = {}
    for name in names:
        try:
            parsed = parse_params(get(name), params) if params else {}
            check(name, **parsed)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--param") from None
        result, _ = _run(ctx, inputs, name, parsed, kwargs)
        if result.skipped:
            s = result.skipped[0]
            click.echo(f"warning: {len(result.skipped)} input(s) skipped, e.g. {s}", err=True)
        out[name] = (result.table, inputs[0] if len(inputs) == 1 else "frames")
    return out


def _fmt(v, digits=4):
    try:
        if v is None or v != v:
            return "-"
    except TypeError:
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


# ----------------------------------------------------------------- repeatability


@click.command("repeatability")
@click.argument("inputs", nargs=-1, required=True)
@shared_option("method", "Method to use (picks it from a mixed CSV).")
@shared_option("methods", "Compare several methods (from the CSVs, or run each on the frames).")
@shared_option("param", "Method parameter.")
@shared_option("radius", "Link radius (px): a detection joins the nearest track within it.")
@_opt("--memory", click.IntRange(0), 1, "Frames a spot may be missing without breaking its track.")
@_opt("--min-frames", click.IntRange(2), 3, "Drop tracks seen in fewer frames.")
@_opt(
    "--drop-merged",
    is_flag=True,
    default=False,
    help="Leave out tracks that merge (default: stop with an error).",
)
@shared_option("output", "Per-track statistics CSV ('-' = stdout).")
@_opt(
    ("--compare", "compare_out"),
    help="Per-method comparison CSV (std x/y per track, one column per method).",
)
@shared_option("plot", "PNG: scatter about the track means, std vs flux.")
@_opt("--max-rows", click.IntRange(0), 25)
@shared_option("quiet", "No terminal table.")
@detection_options
@click.pass_context
@library_errors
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
    plot,
    max_rows,
    quiet,
    **kwargs,
):
    """Repeatability of a static run: link spots into tracks, per-track std,
    RMS radius (paper 001 eq. 52), peak-to-peak and Allan deviation.

    INPUTS are centroid CSVs (from 'spotcli centroid'), or frames together with
    --method/--methods to detect and centroid them first.

    \b
    Examples:
      spotcli repeatability static.csv -o tracks.csv
      spotcli repeatability run/ --methods cg,cgt,gf --compare table.csv --plot rep.png
      spotcli repeatability cg.csv gf.csv --compare table.csv
    """
    import pandas as pd

    from spotcli.calibrate.repeatability import compare_methods, method_summary, repeatability
    from spotcli.calibrate.tracks import TrackMergeError
    from spotcli.io import atomic_write_csv

    names = _split_methods(methods)
    if method and names:
        raise click.UsageError("give --method or --methods, not both")
    if names or method:
        _check_method_names(names or [method], "--methods" if names else "--method")
    if _is_csv(inputs):
        tables = _tables_by_method(list(inputs), method, names)
    else:
        kwargs["quiet"] = quiet
        tables = _centroid_frames(ctx, inputs, names or [method or "cg"], params, kwargs)
    on_merge = "drop" if drop_merged else "error"
    stats, linked = {}, {}
    for name, (table, source) in tables.items():
        try:
            linked[name], stats[name] = repeatability(table, radius, memory, min_frames, on_merge)
        except TrackMergeError as exc:
            raise click.ClickException(
                f"{source} (method {name}): {exc}, or leave them out with --drop-merged"
            ) from None
        dropped = linked[name].attrs.get("dropped", 0)
        if dropped and not quiet:
            click.echo(
                f"warning: method {name}: {dropped} detections of merging tracks left out", err=True
            )
        if stats[name].empty:
            raise click.ClickException(
                f"{source}: no track of method '{name}' has {min_frames} frames or more "
                f"(raise --radius or --memory, or lower --min-frames)"
            )
    long = pd.concat([s.assign(method=n) for n, s in stats.items()], ignore_index=True)
    long = long[["method", *[c for c in long.columns if c != "method"]]]
    wide = compare_methods(stats, radius=max(radius, 1.0)) if len(stats) > 1 else None
    if output:
        atomic_write_csv(long, output)
    if compare_out:
        atomic_write_csv(wide if wide is not None else compare_methods(stats), compare_out)
    if plot:
        from spotcli.calibrate.plot import PlotError, plot_repeatability

        try:
            plot_repeatability(linked, stats, plot)
        except PlotError as exc:
            raise click.ClickException(str(exc)) from None
    if not quiet:
        _print_repeatability(stats, wide, method_summary(stats), max_rows)


def _print_repeatability(stats, wide, summary, max_rows):
    from rich.table import Table

    con = _console()
    if wide is None:
        ((name, s),) = stats.items()
        adev = [c for c in s.columns if c.startswith("adev_x_")]
        tau = adev[-1].rsplit("_", 1)[1] if adev else None
        t = Table(title=f"repeatability, method {name} ({len(s)} tracks; px)")
        cols = ["track", "n", "x", "y", "std x", "std y", "rms r"]
        if tau:
            cols += [f"adev x τ={tau}", f"adev y τ={tau}"]
        for c in cols:
            t.add_column(c, justify="right")
        for _, r in s.head(max_rows).iterrows():
            cells = [
                str(int(r["track"])),
                str(int(r["frames"])),
                _fmt(r["x_mean"], 2),
                _fmt(r["y_mean"], 2),
                _fmt(r["std_x"]),
                _fmt(r["std_y"]),
                _fmt(r["rms_radius"]),
            ]
            if tau:
                cells += [_fmt(r[f"adev_x_{tau}"]), _fmt(r[f"adev_y_{tau}"])]
            t.add_row(*cells)
        con.print(t)
        if len(s) > max_rows:
            con.print(f"... {len(s) - max_rows} more tracks (write them with -o)")
        return
    t = Table(title="std per track and method (px)")
    for c in ("x", "y", "frames"):
        t.add_column(c, justify="right")
    for name in stats:
        t.add_column(f"{name} x", justify="right")
        t.add_column(f"{name} y", justify="right")
    for _, r in wide.head(max_rows).iterrows():
        cells = [_fmt(r["x"], 1), _fmt(r["y"], 1), str(int(r["frames"]))]
        for name in stats:
            cells += [_fmt(r[f"{name}_std_x"]), _fmt(r[f"{name}_std_y"])]
        t.add_row(*cells)
    con.print(t)
    if len(wide) > max_rows:
        con.print(f"... {len(wide) - max_rows} more tracks (write them with --compare)")
    t = Table(title="summary (medians over tracks, px)")
    for c in ("method", "tracks", "std x", "std y", "rms radius"):
        t.add_column(c, justify="right")
    for _, r in summary.iterrows():
        t.add_row(
            r["method"],
            str(int(r["tracks"])),
            _fmt(r["std_x_median"]),
            _fmt(r["std_y_median"]),
            _fmt(r["rms_radius_median"]),
        )
    con.print(t)


# ----------------------------------------------------------------- calibrate


@click.command("calibrate")
@click.argument("centroids", type=click.Path(dir_okay=False))
@_opt(
    "--positions",
    click.Path(dir_okay=False),
    help="CSV: frame (or file) -> commanded x_cmd, y_cmd in px (e.g. positions.csv of "
    "'spotcli simulate').",
)
@_opt(
    "--angles",
    click.Path(dir_okay=False),
    help="CSV: frame (or file) -> turntable angle_x, angle_y; needs --focal-length-mm, --pixel-um.",
)
@_opt("--focal-length-mm", POSITIVE)
@_opt("--pixel-um", POSITIVE)
@_opt("--angle-unit", click.Choice(["deg", "arcsec", "rad"]), "deg")
@_opt("--step", float, help="Even sweep: commanded step (px).")
@_opt("--frames-per-position", click.IntRange(1), help="Even sweep: K.")
@shared_option("method", "Method to calibrate (from a mixed CSV).")
@shared_option("methods", "Calibrate several methods; -o must contain {method}.")
@_opt(
    "--order",
    click.IntRange(1, 20),
    3,
    "Harmonics: sin(2πkφ), k=1..order (eq. 28-29 are k=1,2).",
)
@_opt("--cos", is_flag=True, default=False, help="Also fit cos(2πkφ) terms (asymmetric PSFs).")
@_opt("--lut-bins", click.IntRange(2, 1000), 16, "Table nodes.")
@shared_option("model", "Model 'apply' uses by default (both are stored).", default="harmonic")
@_opt(
    "--axes",
    click.Choice(["auto", "x", "y", "xy"]),
    "auto",
    "Axes to calibrate (auto: those that move at least 0.5 px).",
)
@_opt("--settle", click.IntRange(0), 0, "Drop the first N frames at every position.")
@shared_option("radius", "Link radius (px) when frames hold several spots.")
@_opt(
    "--null-p",
    click.FloatRange(0, 1),
    1e-3,
    "Zero the harmonic model when its terms are not significant at this p-value (0: never).",
)
@shared_option("output", "Calibration JSON to write.", required=True)
@_opt("--points", help="CSV of the S-curve points (per position).")
@shared_option("plot", "PNG: S-curve points, model, residual after.")
@shared_option("quiet")
@library_errors
def calibrate(
    centroids,
    positions,
    angles,
    focal_length_mm,
    pixel_um,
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
    plot,
    quiet,
):
    """Calibrate the S-curve (systematic error vs pixel phase) from a sweep.

    CENTROIDS is the centroid CSV of the sweep. Give the commanded positions as
    --positions FILE, --angles FILE (with --focal-length-mm and --pixel-um), or
    --step PX --frames-per-position K.

    \b
    Examples:
      spotcli calibrate sweep.csv --positions positions.csv -o cal.json --plot s.png
      spotcli calibrate sweep.csv --step 0.0667 --frames-per-position 20 -o cal.json
      spotcli calibrate sweep.csv --angles tt.csv --focal-length-mm 25 --pixel-um 5.3 -o cal.json
    """
    import os

    import pandas as pd

    from spotcli.calibrate import scurve as S

    forms = [f for f, v in (("--positions", positions), ("--angles", angles)) if v]
    if step is not None or frames_per_position is not None:
        forms.append("--step")
    if len(forms) != 1:
        raise click.UsageError(
            "give the commanded positions once: --positions FILE, --angles FILE, or "
            "--step PX --frames-per-position K" + (f" (got {', '.join(forms)})" if forms else "")
        )
    if forms == ["--step"] and (step is None or frames_per_position is None):
        raise click.UsageError("--step needs --frames-per-position (and vice versa)")
    if angles and not (focal_length_mm and pixel_um):
        raise click.UsageError("--angles needs --focal-length-mm and --pixel-um")
    names = _split_methods(methods)
    if method and names:
        raise click.UsageError("give --method or --methods, not both")
    if len(names) > 1 and "{method}" not in output:
        raise click.BadParameter(
            "with several --methods the output name must contain {method}", param_hint="-o"
        )
    table = _read_centroids(centroids)
    try:
        if forms == ["--step"]:
            cmd_src = centroids
            cmd = S.commanded_from_step(table["frame"], step, frames_per_position, settle)
        else:
            cmd_src = positions or angles
            try:
                sweep = pd.read_csv(cmd_src)
            except FileNotFoundError:
                raise click.ClickException(f"{cmd_src}: no such file") from None
            except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
                raise click.ClickException(
                    f"{cmd_src}: not a readable CSV ({_first_line(exc)})"
                ) from None
            cmd = S.commanded_from_table(
                sweep,
                "positions" if positions else "angles",
                focal_length_mm,
                pixel_um,
                angle_unit,
            )
    except S.CalibrationError as exc:
        raise click.ClickException(f"{cmd_src}: {exc}") from None
    todo = names or [method]
    conditions = {"source": os.path.abspath(centroids), "commanded": forms[0]}
    if step is not None:
        conditions["step"] = step
    for name in todo:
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
            raise click.ClickException(f"{where}: {exc}") from None
        except ValueError as exc:  # track merges and other data problems
            raise click.ClickException(f"{centroids}: {exc}") from None
        out = output.replace("{method}", str(calib["method"]))
        S.save_calibration(out, calib)
        if points:
            from spotcli.io import atomic_write_csv

            atomic_write_csv(pts, points.replace("{method}", str(calib["method"])))
        if plot:
            from spotcli.calibrate.plot import PlotError, plot_scurve

            try:
                plot_scurve(pts, calib, plot.replace("{method}", str(calib["method"])))
            except PlotError as exc:
                raise click.ClickException(str(exc)) from None
        if not quiet:
            _print_calibration(calib, out)


def _print_calibration(calib, path):
    from rich.table import Table

    con = _console()
    model = calib["model"]
    c = calib["conditions"]
    t = Table(
        title=f"S-curve calibration, method {calib['method']}, model {model} "
        f"(order {calib['order']}{', cos' if calib['cos'] else ''}; "
        f"{c['positions']} positions x {c['frames_per_position']:g} frames; px)"
    )
    for col in ("axis", "amp", "±", "rms raw", "ptp raw", "rms corr", "ptp corr", "floor", "sig."):
        t.add_column(col, justify="right")
    warnings = []
    for a in ("x", "y"):
        ax = calib["axes"].get(a)
        if ax is None:
            t.add_row(a, "not calibrated", *["-"] * 7)
            continue
        after = ax["after"].get(model, {})
        t.add_row(
            a,
            _fmt(ax["amplitude"][model]),
            _fmt(ax["amplitude_err"]),
            _fmt(ax["before"]["rms"]),
            _fmt(ax["before"]["ptp"]),
            _fmt(after.get("rms")),
            _fmt(after.get("ptp")),
            _fmt(ax["noise_floor"]),
            "yes" if ax["harmonic"]["significant"] else "no: identity",
        )
        warnings += ax.get("warnings", [])
    con.print(t)
    for w in warnings:
        con.print(f"warning: {w}")
    con.print(f"wrote {path}")


# ----------------------------------------------------------------- apply


@click.command("apply")
@click.argument("centroids", type=click.Path(dir_okay=False))
@_opt(
    ("-c", "--calibration"),
    click.Path(dir_okay=False),
    required=True,
    help="Calibration JSON from 'spotcli calibrate'.",
)
@shared_option("force")
@shared_option("model", "Override the calibration's model.")
@output_csv_option()
@library_errors
def apply_cmd(centroids, calibration, force, model, output):
    """Correct x/y with an S-curve calibration (paper 001 eq. 51); adds x_corr, y_corr.

    \b
    Examples:
      spotcli apply run.csv -c cal.json -o run_corr.csv
      spotcli apply run_gf.csv -c cal_cg.json --force -o -
    """
    from spotcli.calibrate.scurve import apply_calibration, load_calibration
    from spotcli.io import atomic_write_csv

    table = _read_centroids(centroids)
    try:
        calib = load_calibration(calibration)
    except FileNotFoundError:
        raise click.ClickException(f"{calibration}: no such file") from None
    except ValueError as exc:
        raise click.ClickException(f"{calibration}: {exc}") from None
    try:
        out = apply_calibration(table, calib, force=force, model=model)
    except ValueError as exc:
        raise click.ClickException(f"{centroids}: {exc}") from None
    if force and "method" in table.columns:
        other = sorted({str(m) for m in table["method"].dropna()} - {calib.get("method")})
        if other:
            click.echo(
                f"warning: applied a calibration for '{calib.get('method')}' to method "
                f"{', '.join(other)} (--force)",
                err=True,
            )
    if output == "-":
        out.to_csv(sys.stdout, index=False)
    else:
        atomic_write_csv(out, output)


def _attach() -> None:
    """If ``spotcli.cli`` was imported first and skipped us (circular import), attach now."""
    cli_mod = sys.modules.get("spotcli.cli")
    group = getattr(cli_mod, "cli", None) if cli_mod else None
    if group is None:
        return
    for cmd in (repeatability, calibrate, apply_cmd):
        if cmd.name not in group.commands:
            group.add_command(cmd)


_attach()
