"""The ``spotcli`` command line: parse options, call the library, print.

No numerics live here. Exit codes: 0 success; 2 usage error (bad option,
unknown method, bad ``--param``, missing input); 1 the run finished but
skipped inputs or produced failed spots, or a file could not be used.
"""

from __future__ import annotations

import functools
import os
import sys

import click

from spotcli import __version__

EXIT_OK, EXIT_PARTIAL, EXIT_USAGE = 0, 1, 2


def _method_names() -> list[str]:
    from spotcli.centroid.registry import methods

    return sorted(methods())


class WindowType(click.ParamType):
    name = "N|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, int) or str(value).lower() == "auto":
            return value if isinstance(value, int) else "auto"
        try:
            n = int(value)
        except ValueError:
            self.fail(f"expected an odd integer or 'auto', got '{value}'", param, ctx)
        if n < 3 or n % 2 == 0:
            self.fail(f"expected an odd integer >= 3 or 'auto', got {n}", param, ctx)
        return n


def _opt(name, type_=None, default=None, help=None, **kw):
    """``click.option`` with ``show_default`` whenever there is a default.

    ``name`` is one declaration or a tuple of them (``("-o", "--output")``).
    """
    decls = (name,) if isinstance(name, str) else name
    kw.setdefault("show_default", default is not None and not kw.get("is_flag"))
    return click.option(*decls, type=type_, default=default, help=help, **kw)


POSITIVE = click.FloatRange(0, min_open=True)

#: Options several commands share (here and in :mod:`spotcli.cli_lab`): the
#: declarations, type and default once; each command gives its own help.
SHARED_OPTIONS = {
    "method": (("-m", "--method"), {}),
    "methods": ("--methods", {"metavar": "M1,M2,..."}),
    "param": (("-p", "--param", "params"), {"multiple": True, "metavar": "KEY=VALUE"}),
    "radius": ("--radius", {"type_": POSITIVE, "default": 1.0}),
    "plot": ("--plot", {}),
    "model": ("--model", {"type_": click.Choice(["harmonic", "lut"])}),
    "force": (
        "--force",
        {"is_flag": True, "default": False, "help": "Apply a calibration made for another method."},
    ),
    "quiet": (("--quiet", "-q"), {"is_flag": True, "default": False}),
    "output": (("-o", "--output"), {}),
}


def shared_option(key, help=None, **kw):
    """The :data:`SHARED_OPTIONS` entry ``key`` as a ``click.option`` (``kw`` overrides)."""
    name, attrs = SHARED_OPTIONS[key]
    attrs = {**attrs, **kw}
    if help is not None:
        attrs["help"] = help
    return _opt(name, **attrs)


#: Options shared by every command that reads frames (detection and camera model).
DETECTION_OPTIONS = [
    _opt("--hdu", str, None, "FITS HDU (index or name); default: first image HDU."),
    _opt("--invert", is_flag=True, help="Dark spots on a bright background."),
    _opt("--dark", click.Path(dir_okay=False), None, "Dark frame, subtracted."),
    _opt("--flat", click.Path(dir_okay=False), None, "Flat field, divided (normalised to mean 1)."),
    _opt("--mask", click.Path(dir_okay=False), None, "Bad-pixel mask: non-zero = bad."),
    _opt(
        "--background",
        click.Choice(["global", "mesh"]),
        "global",
        "Global clipped median, or a local mesh map like SExtractor.",
    ),
    _opt("--back-size", click.IntRange(4), 64, "Mesh box size (px)."),
    _opt("--back-filter", click.IntRange(1), 3, "Median filter over the mesh (boxes)."),
    _opt("--threshold", POSITIVE, 5.0, "Detection threshold in sigma above background."),
    _opt(
        "--threshold-adu",
        float,
        None,
        "Absolute threshold in ADU above background (overrides --threshold).",
    ),
    _opt("--smooth", is_flag=True, help="Smooth with SExtractor's 3x3 kernel before thresholding."),
    _opt("--min-area", click.IntRange(1), 5, "Minimum component area (px)."),
    _opt("--max-area", click.IntRange(1), None, "Maximum component area (px)."),
    _opt(
        "--saturation",
        float,
        None,
        "Saturation level (ADU); default: SATURATE header or dtype maximum.",
    ),
    _opt(
        "--window",
        WindowType(),
        "auto",
        "Cutout side N (odd), centred on the peak, or 'auto' (bounding box + margin).",
    ),
    _opt(
        "--margin", click.IntRange(0), 2, "Margin (px) around the bounding box for --window auto."
    ),
    _opt("--gain", POSITIVE, 1.0, "Camera gain (e-/ADU)."),
    _opt("--read-noise", click.FloatRange(0), 0.0, "Read noise (e- RMS)."),
    _opt("--offset", float, 0.0, "Bias offset (ADU)."),
    _opt("--pixel-size", float, None, "Pixel size (um), recorded with the results."),
]


def detection_options(f):
    """Decorate a command with :data:`DETECTION_OPTIONS`."""
    for opt in reversed(DETECTION_OPTIONS):
        f = opt(f)
    return f


def output_csv_option():
    """``-o/--output``: a CSV, ``-`` (the default) = stdout."""
    return shared_option("output", "Output CSV ('-' = stdout).", default="-")


def output_options(f):
    f = shared_option("quiet", "No progress bar or summary.")(f)
    return output_csv_option()(f)


DETECTION_KEYS = (
    "hdu invert dark flat mask background back_size back_filter threshold threshold_adu smooth "
    "min_area max_area saturation window margin gain read_noise offset pixel_size"
).split()


def library_errors(f):
    """Turn library errors into one readable line and an exit code."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        from spotcli.config import ConfigError

        try:
            return f(*args, **kwargs)
        except (click.ClickException, click.exceptions.Exit, click.Abort):
            raise
        except ConfigError as exc:
            raise click.UsageError(str(exc)) from None
        except Exception as exc:
            if os.environ.get("SPOTCLI_DEBUG"):
                raise
            from spotcli.io import InputError

            if isinstance(exc, InputError):
                raise click.UsageError(str(exc)) from None
            if isinstance(exc, ValueError):
                raise click.UsageError(str(exc)) from None
            raise click.ClickException(f"internal error: {type(exc).__name__}: {exc}") from None

    return wrapper


class SpotGroup(click.Group):
    """A click group whose errors are one line: ``Error: <file or option>: <problem>``."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.ClickException as exc:
            click.echo(f"Error: {exc.format_message()}", err=True)
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("Aborted!", err=True)
            sys.exit(EXIT_PARTIAL)
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)


@click.group(
    cls=SpotGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
)
@click.version_option(__version__, prog_name="spotcli")
@click.option(
    "--config",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML config file (default: ./spotcli.toml if present).",
)
@click.pass_context
def cli(ctx, config):
    """Sub-pixel centroids of point-like spots in FITS, TIFF and camera frames.

    Pixel convention: 0-based, pixel i covers [i-0.5, i+0.5] (centres on
    integers); x is the column, y the row.
    """
    from spotcli.config import ConfigError, default_map, find_config, load_config

    path = find_config(config)
    if path:
        try:
            params = {name: {p.name for p in cmd.params} for name, cmd in cli.commands.items()}
            ctx.default_map = default_map(load_config(path), params, path)
        except ConfigError as exc:
            raise click.UsageError(str(exc)) from None
        ctx.meta["config"] = path


def _settings(kwargs: dict) -> dict:
    s = {k: kwargs[k] for k in DETECTION_KEYS}
    if s["hdu"] is not None and str(s["hdu"]).isdigit():
        s["hdu"] = int(s["hdu"])
    return s


def _run(ctx, inputs, method, params, kwargs, crlb=False, calibration_inputs=None):
    from spotcli import pipeline
    from spotcli.report import Reporter

    reporter = Reporter(quiet=kwargs["quiet"])
    settings = _settings(kwargs)
    settings["crlb"] = crlb
    with reporter.progress() as tick:
        result = pipeline.run_centroid(
            list(inputs),
            method,
            params,
            progress=tick,
            notify=reporter.notice,
            calibration_inputs=calibration_inputs,
            **settings,
        )
    return result, reporter


def _finish(ctx, result, reporter, output, extra_meta=None):
    from spotcli.io import atomic_write_csv, write_json
    from spotcli.report import sidecar

    atomic_write_csv(result.table, output)
    if output != "-":
        meta = sidecar(result, config=ctx.find_root().meta.get("config"), **(extra_meta or {}))
        write_json(os.path.splitext(output)[0] + ".meta.json", meta)
    reporter.summary(result, output)
    if result.skipped or result.failed:
        ctx.exit(EXIT_PARTIAL)


@cli.command()
@click.argument("inputs", nargs=-1, required=True)
@click.option(
    "-m",
    "--method",
    type=click.Choice(_method_names()),
    default="cg",
    show_default=True,
    help="Centroid algorithm (see 'spotcli methods').",
)
@shared_option("param", "Method parameter, repeatable.")
@click.option(
    "--crlb",
    is_flag=True,
    help="Add crlb_x, crlb_y: the Cramer-Rao bound of each spot under the camera model.",
)
@click.option(
    "--calibration",
    type=click.Path(dir_okay=False),
    default=None,
    help="S-curve calibration JSON from 'spotcli calibrate'; adds x_corr, y_corr.",
)
@shared_option("force")
@click.option(
    "--calibration-frames",
    multiple=True,
    help="Frames used to calibrate method parameters (e.g. the tc template sigma).",
)
@detection_options
@output_options
@click.pass_context
@library_errors
def centroid(ctx, inputs, method, params, crlb, calibration, force, calibration_frames, **kwargs):
    """Detect and centroid every spot; one CSV row per spot.

    INPUTS are files, folders and glob patterns (FITS, TIFF, PNG, PGM, BMP, JPEG).

    \b
    Examples:
      spotcli centroid frames/ -m gf -o results.csv
      spotcli centroid 'run1/*.fits' -m cgt -p k=4 --window 9 -o -
    """
    from spotcli.centroid import get, parse_params
    from spotcli.centroid.registry import check

    try:
        parsed = parse_params(get(method), params)
        check(method, **parsed)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--param") from None
    calib = None
    if calibration:
        from spotcli.calibrate import load_calibration

        try:
            calib = load_calibration(calibration)
        except OSError as exc:
            raise click.UsageError(f"{calibration}: {exc.strerror.lower()}") from None
        except ValueError as exc:
            raise click.UsageError(f"{calibration}: {exc}") from None
        made_for = calib.get("method")
        if made_for not in (None, method) and not force:
            raise click.UsageError(
                f"{calibration}: calibration was made for method '{made_for}', not '{method}';"
                " recalibrate, or use --force to apply anyway"
            )
    result, reporter = _run(
        ctx, inputs, method, parsed, kwargs, crlb, list(calibration_frames) or None
    )
    if calib is not None:
        from spotcli.calibrate import apply_calibration

        result.table = apply_calibration(result.table, calib, force=True)
    _finish(ctx, result, reporter, kwargs["output"], {"calibration": calibration})


@cli.command("detect")
@click.argument("inputs", nargs=-1, required=True)
@detection_options
@output_options
@click.pass_context
@library_errors
def detect_cmd(ctx, inputs, **kwargs):
    """Detect spots without sub-pixel refinement (x, y = peak pixel)."""
    result, reporter = _run(ctx, inputs, None, {}, kwargs)
    _finish(ctx, result, reporter, kwargs["output"])


@cli.command("methods")
@click.option(
    "--format", "fmt", type=click.Choice(["table", "markdown"]), default="table", show_default=True
)
def methods_cmd(fmt):
    """List the centroid methods, their parameters and papers."""
    from spotcli.report import methods_listing

    click.echo(methods_listing(fmt))


def _size(ctx, param, value):
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT, got '{value}'") from None
    if w < 1 or h < 1:
        raise click.BadParameter(f"size must be positive, got '{value}'")
    return h, w


@cli.command()
@click.argument("outdir", type=click.Path(file_okay=False))
@_opt("--frames", click.IntRange(1), 10)
@_opt("--size", None, "256x256", "WIDTHxHEIGHT.", callback=_size)
@_opt("--spots", click.IntRange(1), 10, "Spots per frame.")
@_opt("--min-sep", click.FloatRange(0), 15.0, "Minimum spot separation (px).")
@_opt("--sigma", POSITIVE, 1.2, "Gaussian sigma (px).")
@_opt("--sigma-x", POSITIVE, None, "Sigma along x (overrides --sigma).")
@_opt("--sigma-y", POSITIVE, None, "Sigma along y (default: sigma x).")
@_opt("--theta", float, 0.0, "Rotation of the sigma-x axis (deg, from +x toward +y).")
@_opt("--flux", click.FloatRange(0), 2e4, "Total signal per spot (e-).")
@_opt("--peak", click.FloatRange(0), None, "Peak amplitude (e-); overrides --flux.")
@_opt(("--sky", "background"), click.FloatRange(0), 100.0, "Background (e-/px).")
@_opt("--gain", POSITIVE, 1.0, "e-/ADU.")
@_opt("--read-noise", click.FloatRange(0), 5.0, "e- RMS.")
@_opt("--offset", float, 100.0, "Bias (ADU).")
@_opt("--no-shot-noise", is_flag=True, default=False, help="Disable Poisson noise.")
@_opt("--bit-depth", click.IntRange(0, 32), 16, "ADC bits (0 = float output, no clipping).")
@_opt("--salt-pepper", click.FloatRange(0, 1), 0.0, "Salt-and-pepper pixel density.")
@_opt("--sampling", click.Choice(["integrated", "point"]), "integrated")
@_opt(("--format", "fmt"), click.Choice(["fits", "tiff"]), "fits")
@_opt(
    "--cube",
    is_flag=True,
    default=False,
    help="One multi-frame file instead of one file per frame.",
)
@_opt("--seed", int, 0)
@_opt("--step-x", float, 0.0, "Sweep: px moved along x per position.", show_default=False)
@_opt("--step-y", float, 0.0, "Sweep: px moved along y per position.", show_default=False)
@_opt("--frames-per-position", click.IntRange(1), 1)
@_opt("--start", float, None, "Sweep start X Y of a single spot.", nargs=2)
@library_errors
def simulate(
    outdir,
    size,
    sigma,
    sigma_x,
    sigma_y,
    background,
    gain,
    read_noise,
    offset,
    no_shot_noise,
    bit_depth,
    **kw,
):
    """Write simulated frames of Gaussian spots plus truth.csv (and positions.csv for a sweep).

    \b
    Examples:
      spotcli simulate sim/ --frames 20 --spots 30 --sigma 1.0 --seed 1
      spotcli simulate sweep/ --spots 1 --sigma 0.4 --step-x 0.0667 --frames 300 --frames-per-position 20
    """
    from spotcli.batch import Camera
    from spotcli.simulate import simulate_sequence

    sx = sigma_x or sigma
    info = simulate_sequence(
        outdir,
        shape=size,
        sigma_x=sx,
        sigma_y=sigma_y,
        background=background,
        camera=Camera(gain, read_noise, offset),
        shot_noise=not no_shot_noise,
        bit_depth=bit_depth or None,
        **kw,
    )
    click.echo(
        f"wrote {info['frames']} frames with {info['spots']} spots each to {outdir}", err=True
    )


def _attach_lab_commands() -> None:
    try:
        from spotcli import cli_lab
    except ImportError:  # pragma: no cover - module not yet present
        return
    for name in ("repeatability", "calibrate", "apply_cmd"):
        cmd = getattr(cli_lab, name, None)
        if cmd is not None:
            cli.add_command(cmd)


_attach_lab_commands()


def main() -> None:
    cli.main(prog_name="spotcli")


if __name__ == "__main__":  # pragma: no cover
    main()
