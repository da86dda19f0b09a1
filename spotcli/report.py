"""Terminal output (rich, on stderr), the run's sidecar JSON, the methods listing."""

from __future__ import annotations

import contextlib
import sys
import time


class Reporter:
    """Progress bar, one-time notices and the closing summary, all on stderr.

    The progress bar is shown only when stderr is a terminal and not ``quiet``.
    """

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self._seen: set[str] = set()
        self.t0 = time.perf_counter()

    def _console(self):
        from rich.console import Console

        return Console(file=self.stream, highlight=False, soft_wrap=True)

    def notice(self, msg: str) -> None:
        if msg not in self._seen and not self.quiet:
            self._seen.add(msg)
            print(f"note: {msg}", file=self.stream)

    @contextlib.contextmanager
    def progress(self):
        show = not self.quiet and getattr(self.stream, "isatty", lambda: False)()
        if not show:
            yield None
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        cols = [
            TextColumn("frames"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]:.1f} frames/s"),
            TimeRemainingColumn(),
        ]
        with Progress(*cols, console=self._console(), transient=True) as bar:
            task = bar.add_task("frames", total=None, rate=0.0)

            def tick(done, total):
                rate = done / max(time.perf_counter() - self.t0, 1e-9)
                bar.update(task, completed=done, total=total, rate=rate)

            yield tick

    def summary(self, result, output: str) -> None:
        for s in result.skipped:
            where = f" (frame {s.frame_in_file})" if s.frame_in_file is not None else ""
            print(f"skipped {s.file}{where}: {s.problem}", file=self.stream)
        if self.quiet:
            return
        from rich.table import Table

        dt = time.perf_counter() - self.t0
        t = Table(title="spotcli run", show_header=False, box=None)
        t.add_row("frames", f"{result.frames}  ({result.frames / max(dt, 1e-9):.1f} frames/s)")
        t.add_row("spots", str(result.spots))
        t.add_row("failed spots", str(result.failed))
        t.add_row("skipped", f"{len(result.skipped)}")
        if result.calibrated:
            vals = ", ".join(f"{k} = {v:.4g}" for k, v in result.calibrated.items())
            t.add_row("calibrated", f"{vals} (from {result.calibrated_on})")
        if result.frame_stats:
            import numpy as np

            bg = np.median([f["background"] for f in result.frame_stats])
            rms = np.median([f["noise"] for f in result.frame_stats])
            t.add_row("background / noise", f"{bg:.6g} / {rms:.4g} ADU (median over frames)")
        t.add_row("output", "stdout" if output == "-" else output)
        self._console().print(t)


def sidecar(result, **extra) -> dict:
    """Everything needed to reproduce a run: version, settings, method
    parameters (including values fixed by calibration), skipped inputs,
    per-frame background and noise."""
    from spotcli import __version__
    from spotcli.io import to_jsonable

    return to_jsonable(
        {
            "spotcli": __version__,
            "command": sys.argv,
            "method": str(result.table["method"].iloc[0]) if len(result.table) else None,
            "method_params": result.method_params,
            "calibrated": {"params": result.calibrated, "on": result.calibrated_on},
            "settings": result.settings,
            "frames": result.frames,
            "spots": result.spots,
            "failed": result.failed,
            "skipped": [
                {"file": s.file, "frame_in_file": s.frame_in_file, "problem": s.problem}
                for s in result.skipped
            ],
            "frame_stats": result.frame_stats,
            **extra,
        }
    )


def methods_listing(fmt: str = "table") -> str:
    """The registry as a rich table or a markdown table."""
    from spotcli.centroid.registry import methods

    rows = []
    for m in methods().values():
        params = ", ".join(f"{p.name}={p.default}" for p in m.params) or "-"
        rows.append((m.name, m.family, params, m.summary, m.paper, m.equation))
    head = ("method", "family", "parameters", "description", "paper", "equation")
    if fmt == "markdown":
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    import io

    from rich.console import Console
    from rich.table import Table

    t = Table(*head, title="spotcli methods")
    for r in rows:
        t.add_row(*r)
    buf = io.StringIO()
    Console(file=buf, width=160).print(t)
    return buf.getvalue()
