"""``spotcli show``: one call of :func:`spotcli.display.show`."""

from __future__ import annotations

import click

from spotcli.cli.options import FiniteFloat, output_option, quiet_option, setting_option
from spotcli.settings import BY_NAME


@click.command("show")
@click.argument("results", type=click.Path(dir_okay=False))
@click.option(
    "--frame",
    "-f",
    type=int,
    default=None,
    help="Global frame index (the table's 'frame' column) to draw; default: the first.",
)
@output_option("Picture (png, pdf, svg).", default="show.png")
@click.option(
    "--cutouts",
    "-n",
    type=click.IntRange(0, 24),
    default=6,
    show_default=True,
    help="Zoomed cutouts of the brightest spots next to the frame (0: none).",
)
@click.option(
    "--width",
    type=FiniteFloat(2, 40),
    default=8.0,
    show_default=True,
    help="Figure width in inches.",
)
@click.option(
    "--dpi",
    type=click.IntRange(30, 600),
    default=150,
    show_default=True,
    help="Resolution (the PNG is width × dpi pixels wide).",
)
@setting_option(BY_NAME["hdu"], help="FITS HDU of the frames (as given to centroid).")
@quiet_option("Print nothing.")
def show(results, frame, output, cutouts, width, dpi, hdu, quiet):
    """Draw a frame of a results table with its spots (zscale + asinh stretch,
    markers coloured by flag, zoomed cutouts with the fitted centres).

    The frame is read from the table's file / frame_in_file columns.

    \b
    Examples:
      spotcli centroid frames/ -m gf -o gf.csv
      spotcli show gf.csv --frame 3 -o frame3.png
    """
    from spotcli.display import show as draw

    info = draw(results, frame=frame, output=output, cutouts=cutouts, width=width, dpi=dpi, hdu=hdu)
    if not quiet:
        w, h = info["size"]
        click.echo(
            f"{output}: frame {info['frame']} ({info['file']}"
            + (f"[{info['frame_in_file']}]" if info["frame_in_file"] else "")
            + f"), {info['spots']} spots, {w}x{h} px",
            err=True,
        )
