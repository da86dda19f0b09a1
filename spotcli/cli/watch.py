"""``spotcli watch``: one call of :func:`spotcli.watch.watch` plus a live summary."""

from __future__ import annotations

import sys
import time

import click

from spotcli.cli.options import (
    FiniteFloat,
    algorithm_option,
    detection_options,
    explicit_settings,
    output_option,
    params_option,
    quiet_option,
    settings_from,
)


class _Live:
    """A rich live panel on a terminal; one plain line per file otherwise."""

    def __init__(self, folder, output, quiet):
        self.folder, self.output, self.quiet = folder, output, quiet
        self.tty = sys.stderr.isatty() and not quiet
        self.start = time.time()
        self.last = None
        self.live = None

    def __enter__(self):
        if self.tty:
            from rich.console import Console
            from rich.live import Live

            self.live = Live(
                self._panel(None),
                console=Console(file=sys.stderr),
                refresh_per_second=4,
                transient=False,
            )
            self.live.__enter__()
        elif not self.quiet:
            click.echo(f"watching {self.folder} -> {self.output} (Ctrl-C to stop)", err=True)
        return self

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.__exit__(*exc)
        return False

    def _panel(self, res):
        from rich.table import Table

        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        up = time.time() - self.start
        t.add_row("watching", f"{self.folder}  ->  {self.output}   (Ctrl-C to stop)")
        if res is not None:
            t.add_row(
                "files",
                f"{len(res.files)}   frames {res.frames}   spots {res.spots}"
                f"   failed {res.failed}   skipped {len(res.skipped)}",
            )
            if self.last is not None:
                f = self.last
                what = (
                    f"skipped: {f.skipped}"
                    if f.skipped and not f.frames
                    else f"{f.frames} frames, {f.spots} spots, {f.seconds:.2f} s"
                    f" (latency {f.latency:.2f} s)"
                )
                t.add_row("last", f"{f.file}: {what}")
            if res.tuned:
                t.add_row("tuned", ", ".join(f"{k}={v:.4g}" for k, v in res.tuned.items()))
        t.add_row("up", f"{up:.0f} s")
        return t

    def file(self, fd, res):
        self.last = fd
        if self.live is not None:
            self.live.update(self._panel(res))
        elif not self.quiet:
            if fd.skipped and not fd.frames:
                click.echo(f"warning: skipped {fd.file}: {fd.skipped}", err=True)
            else:
                extra = f" (skipped part: {fd.skipped})" if fd.skipped else ""
                click.echo(
                    f"{fd.file}: frames {fd.first_frame}..{fd.first_frame + fd.frames - 1}, "
                    f"{fd.spots} spots{extra}",
                    err=True,
                )
        elif fd.skipped and not fd.frames:
            click.echo(f"warning: skipped {fd.file}: {fd.skipped}", err=True)

    def idle(self, res):
        if self.live is not None:
            self.live.update(self._panel(res))


@click.command("watch")
@click.argument("folder", type=click.Path(file_okay=False))
@output_option(
    "CSV table the rows are appended to (created if missing).",
    required=True,
    type=click.Path(dir_okay=False),
)
@algorithm_option()
@params_option()
@click.option(
    "--poll",
    type=FiniteFloat(0.01, 60),
    default=0.2,
    show_default=True,
    help="Seconds between folder scans.",
)
@click.option(
    "--settle",
    type=FiniteFloat(0, 600),
    default=0.5,
    show_default=True,
    help="A file is complete when unchanged for this many seconds.",
)
@click.option(
    "--existing/--new-only",
    default=True,
    show_default=True,
    help="Process the frames already in the folder first.",
)
@detection_options
@quiet_option("No live summary (skipped files are still named).")
def watch(folder, output, method, params, poll, settle, existing, quiet, **kw):
    """Centroid frames as they land in FOLDER; append each frame's rows to OUTPUT.

    Files already there come first, then each new file once its size stops
    changing. Hidden and partial names (.x, x~, *.part, *.tmp) are ignored. A
    bad file is skipped and named; the watch goes on. Ctrl-C ends it (exit 0)
    with every row kept.

    \b
    Example:
      spotcli watch /data/camera -o live.csv -m gf --threshold 8
    """
    from spotcli.centroid.registry import resolve
    from spotcli.watch import check_options
    from spotcli.watch import watch as run_watch

    check_options(output, poll, settle, folder)  # before the live summary starts
    parsed = resolve(method, params)
    settings = settings_from(kw)
    live = _Live(folder, output, quiet)
    with live:
        res = run_watch(
            folder,
            output,
            method,
            parsed,
            poll=poll,
            settle=settle,
            existing=existing,
            on_file=live.file,
            on_idle=live.idle,
            warn=lambda m: click.echo(f"warning: {m}", err=True),
            notify=None if quiet else (lambda m: click.echo(f"note: {m}", err=True)),
            explicit=explicit_settings(click.get_current_context(), settings),
            **settings,
        )
    if not quiet:
        click.echo(
            f"stopped: {len(res.files)} files, {res.frames} frames, {res.spots} spots "
            f"in {output}" + (f"; skipped {len(res.skipped)}" if res.skipped else ""),
            err=True,
        )
