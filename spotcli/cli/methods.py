"""``spotcli methods``: the registry as a table."""

from __future__ import annotations

import click


@click.command("methods")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["table", "markdown"]),
    default="table",
    show_default=True,
    help="A table (plain text when stdout is not a terminal) or markdown.",
)
def methods_cmd(fmt):
    """List the centroid methods, their parameters and papers.

    \b
    Example:
      spotcli methods --format markdown
    """
    from spotcli.report import methods_listing

    click.echo(methods_listing(fmt))
