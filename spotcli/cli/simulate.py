"""``spotcli simulate``: frames of Gaussian spots with their truth."""

from __future__ import annotations

import click

from spotcli.cli.options import FiniteFloat as Finite
from spotcli.cli.options import size_type

POSITIVE = Finite(0, min_open=True)
NONNEG = Finite(0)
FLOAT = Finite()


def frame_size(ctx, param, value):
    """``WIDTHxHEIGHT`` → ``(height, width)``, refused when too large to render."""
    from spotcli.errors import ParameterError
    from spotcli.simulate import check_shape

    shape = size_type(ctx, param, value)
    try:
        check_shape(shape)
    except ParameterError as exc:
        raise click.BadParameter(exc.problem) from None
    return shape


def _opt(decls, type_=None, default=None, help=None, **kw):
    decls = (decls,) if isinstance(decls, str) else decls
    kw.setdefault("show_default", default is not None and not kw.get("is_flag"))
    return click.option(*decls, type=type_, default=default, help=help, **kw)


@click.command()
@click.argument("outdir", type=click.Path(file_okay=False))
@_opt("--frames", click.IntRange(1), 10, "Frames to write.")
@_opt("--size", None, "256x256", "WIDTHxHEIGHT.", callback=frame_size)
@_opt("--spots", click.IntRange(1), 10, "Spots per frame.")
@_opt("--min-sep", NONNEG, 15.0, "Minimum spot separation (px).")
@_opt("--sigma", POSITIVE, 1.2, "Gaussian sigma (px).")
@_opt("--sigma-x", POSITIVE, None, "Sigma along x (overrides --sigma).")
@_opt("--sigma-y", POSITIVE, None, "Sigma along y (default: sigma x).")
@_opt("--theta", FLOAT, 0.0, "Rotation of the sigma-x axis (deg, from +x toward +y).")
@_opt("--flux", NONNEG, 2e4, "Total signal per spot (e-).")
@_opt("--peak", NONNEG, None, "Peak amplitude (e-); overrides --flux.")
@_opt(("--sky", "background"), NONNEG, 100.0, "Background (e-/px).")
@_opt("--gain", POSITIVE, 1.0, "e-/ADU.")
@_opt("--read-noise", NONNEG, 5.0, "e- RMS.")
@_opt("--offset", FLOAT, 100.0, "Bias (ADU).")
@_opt("--no-shot-noise", is_flag=True, default=False, help="Disable Poisson noise.")
@_opt("--bit-depth", click.IntRange(0, 32), 16, "ADC bits (0 = float output, no clipping).")
@_opt("--salt-pepper", Finite(0, 1), 0.0, "Salt-and-pepper pixel density.")
@_opt("--sampling", click.Choice(["integrated", "point"]), "integrated", "Pixel model.")
@_opt(("--format", "fmt"), click.Choice(["fits", "tiff"]), "fits", "Image format.")
@_opt(
    "--cube",
    is_flag=True,
    default=False,
    help="One multi-frame file instead of one file per frame.",
)
@_opt("--seed", int, 0, "Random seed (same seed, same frames).")
@_opt("--step-x", FLOAT, 0.0, "Sweep: px moved along x per position.", show_default=False)
@_opt("--step-y", FLOAT, 0.0, "Sweep: px moved along y per position.", show_default=False)
@_opt("--frames-per-position", click.IntRange(1), 1, "Sweep: frames at each position.")
@_opt("--start", FLOAT, None, "Sweep start X Y of a single spot.", nargs=2)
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
    from spotcli.errors import ParameterError
    from spotcli.simulate import simulate_sequence

    library_flag = {"shape": "size", "sigma_x": "sigma_x" if sigma_x else "sigma"}
    try:
        info = simulate_sequence(
            outdir,
            shape=size,
            sigma_x=sigma_x or sigma,
            sigma_y=sigma_y,
            background=background,
            camera=Camera(gain, read_noise, offset),
            shot_noise=not no_shot_noise,
            bit_depth=bit_depth or None,
            **kw,
        )
    except ParameterError as exc:  # library keywords the flags spell differently
        if exc.where in library_flag:
            raise ParameterError(library_flag[exc.where], exc.problem) from None
        raise
    click.echo(
        f"wrote {info['frames']} frames with {info['spots']} spots each to {outdir}", err=True
    )
