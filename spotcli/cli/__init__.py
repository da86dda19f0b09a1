"""The ``spotcli`` command line: parse options, call the library, print.

No numerics live here, and no table reading or method selection: each command
is a thin layer over :mod:`spotcli.pipeline`, :mod:`spotcli.calibrate` and
:mod:`spotcli.report`. Every error is one line ``Error: <file or flag>:
<problem>`` with the exit code of :func:`spotcli.errors.exit_code`:

====  ==========================================================================
0     every input was processed (FAILED spots are data, flagged and counted)
1     finished, but inputs were skipped (each named)
2     usage error, nothing written (option, parameter, config, missing file, ...)
3     internal error (a bug; ``SPOTCLI_DEBUG=1`` shows the traceback)
130   interrupted (Ctrl-C)
====  ==========================================================================
"""

from __future__ import annotations

import os
import sys

import click

from spotcli import __version__
from spotcli.cli.centroid import centroid, detect
from spotcli.cli.errors import PipeClosed, describe
from spotcli.cli.lab import apply_cmd, calibrate, repeatability
from spotcli.cli.methods import methods_cmd
from spotcli.cli.show import show
from spotcli.cli.simulate import simulate
from spotcli.cli.watch import watch
from spotcli.errors import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, Interrupted, SpotcliError


def _hoist_config(args: list[str]) -> list[str]:
    """Move ``--config FILE`` (or ``--config=FILE``) to the front so that it is
    accepted after the subcommand too (``spotcli centroid x --config c.toml``)."""
    out, front, i = [], [], 0
    while i < len(args):
        a = args[i]
        if a == "--":
            out += args[i:]
            break
        if a == "--config" and i + 1 < len(args):
            front = [a, args[i + 1]]
            i += 2
            continue
        if a.startswith("--config="):
            front = [a]
        else:
            out.append(a)
        i += 1
    return front + out


#: commands whose start-up ends where their frame loop starts
#: (:func:`spotcli.parallel.ordered_map` releases the garbage collector there)
_FRAME_LOOPS = ("centroid", "detect")


class SpotGroup(click.Group):
    """The group: commands are added explicitly; errors are one line."""

    def parse_args(self, ctx, args):
        return super().parse_args(ctx, _hoist_config(list(args)))

    def invoke(self, ctx):
        """Run the command; library errors remember the command's options (so a
        parameter name becomes its flag), Ctrl-C and a closed pipe bypass click's
        own handling (a blank line + 'Aborted!', exit 1)."""
        try:
            return super().invoke(ctx)
        except SpotcliError as exc:
            cmd = self.commands.get(ctx.invoked_subcommand or "")
            exc.cli_options = {p.name: p for p in cmd.params} if cmd else {}
            raise
        except KeyboardInterrupt:
            raise Interrupted(None, "interrupted") from None
        except BrokenPipeError:
            raise PipeClosed() from None

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except (BrokenPipeError, PipeClosed):  # stdout closed early (| head): end quietly
            _silence_stdout()
            sys.exit(EXIT_OK)
        except (Exception, KeyboardInterrupt) as exc:
            if os.environ.get("SPOTCLI_DEBUG") and not isinstance(exc, click.ClickException):
                raise
            if isinstance(exc, click.exceptions.Abort):
                exc = KeyboardInterrupt()
            message, code = describe(exc)
            click.echo(f"Error: {message}", err=True)
            sys.exit(code)
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)


def _silence_stdout() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


@click.group(
    cls=SpotGroup,
    context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
    epilog="Exit codes: 0 every input processed (failed spots are data), 1 inputs skipped, "
    "2 usage error (nothing written), 3 internal error, 130 interrupted.",
)
@click.version_option(__version__, prog_name="spotcli")
@click.option(
    "--config",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML config file (default: ./spotcli.toml if present); accepted after the command too.",
)
@click.pass_context
def cli(ctx, config):
    """Sub-pixel centroids of point-like spots in FITS, TIFF and camera frames.

    Pixel convention: 0-based, pixel i covers [i-0.5, i+0.5] (centres on
    integers); x is the column, y the row.
    """
    from spotcli.config import apply_config

    if ctx.invoked_subcommand not in _FRAME_LOOPS:
        from spotcli import runtime

        runtime.release_gc()  # no frame loop to wait for (see spotcli.runtime)
    path = apply_config(ctx, config, cli.commands)
    if path:
        ctx.meta["config"] = path


# The commands, added explicitly (no import fallbacks: a missing module is an error).
for _cmd in (
    centroid,
    detect,
    methods_cmd,
    simulate,
    repeatability,
    calibrate,
    apply_cmd,
    show,
    watch,
):
    cli.add_command(_cmd)


def main() -> None:
    """Entry point of the ``spotcli`` script and ``python -m spotcli``."""
    try:
        cli.main(prog_name="spotcli")
    except SystemExit as exc:
        if exc.code == EXIT_INTERRUPTED:
            # Everything is written and closed (partial file, sidecar): leave at once
            # rather than wait in interpreter shutdown for a killed pool's threads.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(EXIT_INTERRUPTED)
        raise


__all__ = ["EXIT_USAGE", "cli", "main"]
