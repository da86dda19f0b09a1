"""Terminal output on stderr, the run's sidecar JSON, the methods listing.

Tables are drawn by rich when the stream is a terminal, and printed as plain
full text otherwise (a log file or a pipe never sees ``not calib…``).
Warnings are one line starting ``warning:``, notices ``note:``, diagnostics
(``-v``) ``debug:``.
"""

from __future__ import annotations

import contextlib
import sys
import time


def _isatty(stream) -> bool:
    return bool(getattr(stream, "isatty", lambda: False)())


def fmt(v, digits: int = 4) -> str:
    """A table cell: ``-`` for None/NaN, floats with ``digits`` decimals."""
    try:
        if v is None or v != v:
            return "-"
    except (TypeError, ValueError):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def print_table(
    stream, title: str | None, head: list[str] | None, rows: list[list[str]], box: bool = True
) -> None:
    """Rows of strings as a rich table on a terminal, else as plain aligned
    text with nothing truncated. ``head=None``: key/value rows, no header."""
    if _isatty(stream):
        from rich.console import Console
        from rich.table import Table

        kw = {} if box else {"box": None}
        t = Table(title=title, show_header=head is not None, **kw)
        ncol = len(head) if head is not None else max((len(r) for r in rows), default=0)
        for i in range(ncol):
            t.add_column(head[i] if head else "", justify="right" if head else "left")
        for r in rows:
            t.add_row(*r)
        Console(file=stream, highlight=False, soft_wrap=True).print(t)
        return
    lines = [] if title is None else [title]
    table = ([head] if head else []) + [list(r) for r in rows]
    if table:
        ncol = max(len(r) for r in table)
        table = [r + [""] * (ncol - len(r)) for r in table]
        widths = [max(len(r[i]) for r in table) for i in range(ncol)]
        for r in table:
            if head is None:  # key/value: keys left-aligned
                cells = [r[0].ljust(widths[0]), *r[1:]]
            else:
                cells = [c.rjust(w) for c, w in zip(r, widths, strict=True)]
            lines.append("  ".join(cells).rstrip())
    print("\n".join(lines), file=stream)


class Reporter:
    """Progress bar, one-time notices and warnings, the closing summary, all on stderr.

    The progress bar is shown only when stderr is a terminal and not ``quiet``.
    Warnings are printed even when ``quiet``; ``verbose`` adds ``debug:`` lines.
    """

    def __init__(self, quiet: bool = False, stream=None, verbose: bool = False):
        self.quiet = quiet
        self.verbose = verbose
        self.stream = stream or sys.stderr
        self._seen: set[str] = set()
        self.t0 = time.perf_counter()

    def _console(self):
        from rich.console import Console

        return Console(file=self.stream, highlight=False, soft_wrap=True)

    def notice(self, msg: str) -> None:
        """``note: msg`` once per message (not when quiet)."""
        if msg not in self._seen and (not self.quiet or self.verbose):
            self._seen.add(msg)
            print(f"note: {msg}", file=self.stream)

    def warn(self, msg: str) -> None:
        """``warning: msg`` once per message (also when quiet)."""
        if msg not in self._seen:
            self._seen.add(msg)
            print(f"warning: {msg}", file=self.stream)

    def debug(self, msg: str) -> None:
        """``debug: msg`` with ``-v``."""
        if self.verbose:
            print(f"debug: {msg}", file=self.stream)

    @contextlib.contextmanager
    def progress(self):
        if self.quiet or not _isatty(self.stream):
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

    def skipped(self, result) -> None:
        """One ``skipped FILE: problem`` line per skipped input (always printed)."""
        for s in result.skipped:
            where = f" (frame {s.frame_in_file})" if s.frame_in_file is not None else ""
            print(f"skipped {s.file}{where}: {s.problem}", file=self.stream)

    def summary(self, result, output: str | None) -> None:
        """Skipped inputs, the no-spot warning, then (unless quiet) the summary table."""
        self.skipped(result)
        if result.frames and not result.spots:
            self.warn(no_spots_warning(result.frames, result.settings))
        for f in result.frame_stats if self.verbose else ():
            self.debug(
                f"frame {f['frame']} ({f['file']}[{f['frame_in_file']}]): background "
                f"{f['background']:.6g}, noise {f['noise']:.4g}, threshold "
                f"{f['threshold']:.6g} ADU, {f['spots']} spots"
            )
        if self.quiet:
            return
        dt = time.perf_counter() - self.t0
        rows = [
            ["frames", f"{result.frames}  ({result.frames / max(dt, 1e-9):.1f} frames/s)"],
            ["spots", str(result.spots)],
            ["failed spots", str(result.failed)],
            ["skipped inputs", f"{len(result.skipped)}"],
        ]
        if result.settings:
            rows.append(["camera", camera_line(result.settings)])
        if result.calibrated:
            vals = ", ".join(f"{k} = {v:.4g}" for k, v in result.calibrated.items())
            rows.append(["tuned", f"{vals} (from {result.calibrated_on})"])
        if result.frame_stats:
            import numpy as np

            bg = np.median([f["background"] for f in result.frame_stats])
            rms = np.median([f["noise"] for f in result.frame_stats])
            rows.append(["background / noise", f"{bg:.6g} / {rms:.4g} ADU (median over frames)"])
        if output is not None:
            rows.append(["output", "stdout" if output == "-" else str(output)])
        print_table(self.stream, "spotcli run", None, rows, box=False)


def camera_line(settings: dict) -> str:
    """``gain 1 e-/ADU, read noise 0 e-, offset 0 ADU (default ...)``: the camera
    model that mle, --crlb, snr and err depend on, and whether it was given."""
    from spotcli.settings import BY_NAME, CAMERA

    g, r, o = (settings.get(k, BY_NAME[k].default) for k in CAMERA)
    text = f"gain {g:g} e-/ADU, read noise {r:g} e-, offset {o:g} ADU"
    if all(settings.get(k, BY_NAME[k].default) == BY_NAME[k].default for k in CAMERA):
        text += " (default; give --gain/--read-noise/--offset: mle, --crlb, snr, err use it)"
    return text


def no_spots_warning(frames: int, settings: dict) -> str:
    """The one line for a run that found no spot at all."""
    if settings.get("threshold_adu") is not None:
        why = f"--threshold-adu {settings['threshold_adu']:g}"
    else:
        why = f"--threshold {settings.get('threshold', 5.0):g} sigma"
    return (
        f"no spots found in {frames} frame{'s' if frames != 1 else ''} ({why}; "
        f"lower it, check --min-area {settings.get('min_area', 5)}, or --invert for dark spots)"
    )


def sidecar(result, **extra) -> dict:
    """Everything needed to reproduce a run: version, settings, method
    parameters (including values fixed by tuning), skipped inputs,
    per-frame background and noise."""
    from spotcli import __version__
    from spotcli.io import to_jsonable

    return to_jsonable(
        {
            "spotcli": __version__,
            "command": sys.argv,
            "method": getattr(result, "method", None)
            or (str(result.table["method"].iloc[0]) if len(result.table) else None),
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


def methods_listing(fmt: str = "table", stream=None) -> str:
    """The registry as a table (rich on a terminal, else plain) or markdown."""
    from spotcli.centroid.registry import methods

    rows = []
    for m in methods().values():
        params = ", ".join(f"{p.name}={p.default}" for p in m.params) or "-"
        rows.append([m.name, m.family, params, m.summary, m.paper, m.equation])
    head = ["method", "family", "parameters", "description", "paper", "equation"]
    if fmt == "markdown":
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    import io

    if not _isatty(stream or sys.stdout):
        return "\n".join("\t".join(r) for r in [head, *rows])
    from rich.console import Console
    from rich.table import Table

    t = Table(*head, title="spotcli methods")
    for r in rows:
        t.add_row(*r)
    buf = io.StringIO()
    Console(file=buf, width=160).print(t)
    return buf.getvalue()


# ------------------------------------------------------------------ lab tables


def print_repeatability(stats: dict, wide, summary, max_rows: int, stream=None) -> None:
    """Per-track table of one method, or the per-method comparison and summary."""
    stream = stream or sys.stderr
    if wide is None:
        ((name, s),) = stats.items()
        adev = [c for c in s.columns if c.startswith("adev_x_")]
        tau = adev[-1].rsplit("_", 1)[1] if adev else None
        head = ["track", "n", "x", "y", "std x", "std y", "rms r"]
        if tau:
            secs = s.attrs.get("tau_s", {}).get(int(tau))  # real time (mjd / time_s columns)
            lab = f"{secs:.3g}s" if secs is not None else tau
            head += [f"adev x tau={lab}", f"adev y tau={lab}"]
        rows = []
        for _, r in s.head(max_rows).iterrows():
            cells = [
                str(int(r["track"])),
                str(int(r["frames"])),
                fmt(r["x_mean"], 2),
                fmt(r["y_mean"], 2),
                fmt(r["std_x"]),
                fmt(r["std_y"]),
                fmt(r["rms_radius"]),
            ]
            if tau:
                cells += [fmt(r[f"adev_x_{tau}"]), fmt(r[f"adev_y_{tau}"])]
            rows.append(cells)
        print_table(stream, f"repeatability, method {name} ({len(s)} tracks; px)", head, rows)
        if len(s) > max_rows:
            print(f"... {len(s) - max_rows} more tracks (write them with -o)", file=stream)
        return
    head = ["x", "y", "frames"]
    for name in stats:
        head += [f"{name} x", f"{name} y"]
    rows = []
    for _, r in wide.head(max_rows).iterrows():
        cells = [fmt(r["x"], 1), fmt(r["y"], 1), str(int(r["frames"]))]
        for name in stats:
            cells += [fmt(r[f"{name}_std_x"]), fmt(r[f"{name}_std_y"])]
        rows.append(cells)
    print_table(stream, "std per track and method (px)", head, rows)
    if len(wide) > max_rows:
        print(f"... {len(wide) - max_rows} more tracks (write them with --compare)", file=stream)
    rows = [
        [
            r["method"],
            str(int(r["tracks"])),
            fmt(r["std_x_median"]),
            fmt(r["std_y_median"]),
            fmt(r["rms_radius_median"]),
        ]
        for _, r in summary.iterrows()
    ]
    head = ["method", "tracks", "std x", "std y", "rms radius"]
    print_table(stream, "summary (medians over tracks, px)", head, rows)


def print_calibration(calib: dict, path: str, stream=None) -> None:
    """The S-curve calibration of one method: amplitude, before/after, significance."""
    stream = stream or sys.stderr
    model = calib["model"]
    c = calib["conditions"]
    title = (
        f"S-curve calibration, method {calib['method']}, model {model} "
        f"(order {calib['order']}{', cos' if calib['cos'] else ''}; "
        f"{c['positions']} positions x {c['frames_per_position']:g} frames; px)"
    )
    head = ["axis", "amp", "±", "rms raw", "ptp raw", "rms corr", "ptp corr", "floor", "sig."]
    rows, warnings = [], []
    for a in ("x", "y"):
        ax = calib["axes"].get(a)
        if ax is None:
            rows.append([a, "not calibrated", *["-"] * 7])
            continue
        after = ax["after"].get(model, {})
        rows.append(
            [
                a,
                fmt(ax["amplitude"][model]),
                fmt(ax["amplitude_err"]),
                fmt(ax["before"]["rms"]),
                fmt(ax["before"]["ptp"]),
                fmt(after.get("rms")),
                fmt(after.get("ptp")),
                fmt(ax["noise_floor"]),
                "yes" if ax["harmonic"]["significant"] else "no: identity",
            ]
        )
        warnings += ax.get("warnings", [])
    print_table(stream, title, head, rows)
    for w in warnings:
        print(f"warning: {w}", file=stream)
    print(f"wrote {path}", file=stream)
