"""Plots for the lab commands (matplotlib, the optional ``plot`` extra).

matplotlib is imported inside the functions with the non-interactive Agg
backend; without it a :class:`PlotError` says how to install it.
"""

from __future__ import annotations

import numpy as np


class PlotError(RuntimeError):
    """Plotting is unavailable or failed (one-line message)."""


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlotError(
            "--plot needs matplotlib: pip install 'spotcli[plot]' (or pip install matplotlib)"
        ) from None
    return plt


def check_path(path) -> None:
    """Refuse a plot path that cannot be written, before a command computes or
    writes anything: matplotlib missing, a missing or read-only folder, a folder
    in its place, or an extension matplotlib cannot save (:class:`PlotError`
    naming ``path``)."""
    import os

    plt = _plt()
    path = os.fspath(path)
    d = os.path.dirname(path) or "."
    if not os.path.isdir(d):
        raise PlotError(f"{path}: folder {d} does not exist")
    if os.path.isdir(path):
        raise PlotError(f"{path}: is a folder, give a file name such as {path}/plot.png")
    if not os.access(d, os.W_OK | os.X_OK):
        raise PlotError(f"{path}: folder {d} is not writable")
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    kinds = plt.figure().canvas.get_supported_filetypes()
    plt.close("all")
    if ext and ext not in kinds:
        raise PlotError(
            f"{path}: cannot save .{ext} plots (use one of: {', '.join(sorted(kinds))})"
        )


def _save(fig, path) -> None:
    import os
    import tempfile

    plt = _plt()
    d = os.path.dirname(os.path.abspath(path))
    ext = os.path.splitext(path)[1] or ".png"
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=d)
        os.close(fd)
        fig.savefig(tmp, dpi=120)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600
        os.replace(tmp, path)
    except (OSError, ValueError) as exc:
        why = exc.strerror.lower() if isinstance(exc, OSError) and exc.strerror else exc
        raise PlotError(f"{path}: cannot write the plot ({why})") from None
    finally:
        plt.close(fig)
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def _log_ticks(axis, lo: float, hi: float) -> None:
    """Readable labels on a log axis: 1-2-5 ticks with plain numbers when the data span
    at most 2.5 decades, else decades as powers of ten; minor ticks never labelled
    (matplotlib's default labels minor ticks of a short log axis, and they overlap)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    if not (np.isfinite(lo) and np.isfinite(hi) and hi > 0):
        return
    lo = max(lo, hi * 1e-12)
    span = np.log10(hi / lo)
    if span < 0.7:  # within a decade: evenly spaced plain numbers
        from matplotlib.ticker import FixedLocator, MaxNLocator

        ticks = [v for v in MaxNLocator(4).tick_values(lo, hi) if v > 0]
        axis.set_major_locator(FixedLocator(ticks))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    elif span <= 2.5:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    else:
        axis.set_major_locator(LogLocator(base=10))
        axis.set_major_formatter(
            FuncFormatter(lambda v, _: f"$10^{{{int(round(np.log10(v)))}}}$" if v > 0 else "")
        )
    axis.set_minor_locator(LogLocator(base=10, subs=np.arange(2, 10) * 1.0))
    axis.set_minor_formatter(NullFormatter())


def pooled_adev(stats, axis: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(m, adev, err)``: the Allan deviation pooled over tracks (the quadrature mean
    of the tracks' ADEV at each ``τ = m``) and its 1σ error.

    Error: ``adev / √(2 K)`` with ``K = Σ_tracks (span / m − 1)``, the number of
    non-overlapping differences (a χ² with K degrees of freedom; the overlapping
    estimator is somewhat better, so the bar is conservative). Interpretation:
    pooling assumes the tracks share one noise level per τ; with tracks of very
    different brightness it is dominated by the faintest.
    """
    cols = [c for c in stats.columns if c.startswith(f"adev_{axis}_")]
    ms = np.array(sorted(int(c.rsplit("_", 1)[1]) for c in cols), dtype=float)
    span = (stats["last_frame"] - stats["first_frame"] + 1).to_numpy(float)
    ad, er = [], []
    for m in ms:
        v = stats[f"adev_{axis}_{int(m)}"].to_numpy(float)
        ok = np.isfinite(v)
        k = np.clip(np.floor(span[ok] / m) - 1, 0, None).sum()
        a = np.sqrt(np.mean(v[ok] ** 2)) if ok.any() else np.nan
        ad.append(a)
        er.append(a / np.sqrt(2 * k) if k > 0 else np.nan)
    return ms, np.array(ad), np.array(er)


def plot_repeatability(linked: dict, stats: dict, path) -> None:
    """Top: every track's scatter about its mean (all methods overlaid); std
    against mean flux per method (log-log); the Allan deviation against τ
    (log-log, pooled over tracks, 1σ bars, the white-noise τ^-1/2 line through
    τ = 1). Bottom: x(t) and y(t) of the brightest track of each method, about
    its mean (time in s when the table has per-frame times, else frames)."""
    plt = _plt()
    fig = plt.figure(figsize=(14, 8.6), layout="constrained")
    gs = fig.add_gridspec(3, 3, height_ratios=[1.35, 0.6, 0.6])
    a1, a2, a3 = (fig.add_subplot(gs[0, i]) for i in range(3))
    ax_t = fig.add_subplot(gs[1, :])
    ay_t = fig.add_subplot(gs[2, :], sharex=ax_t)
    flux_all, std_all, ad_all = [], [], []
    for i, (name, t) in enumerate(linked.items()):
        s = stats[name]
        col = f"C{i % 10}"
        t = t[t["track"].isin(s["track"])]
        mx = t.groupby("track")["x"].transform("mean")
        my = t.groupby("track")["y"].transform("mean")
        a1.plot(
            t["x"] - mx, t["y"] - my, ".", ms=2, alpha=0.4, color=col, label=name, rasterized=True
        )
        flux = s["flux_mean"].to_numpy(float)
        if np.isfinite(flux).any():
            a2.loglog(flux, s["std_x"], "o", ms=4, color=col, label=f"{name} x")
            a2.loglog(flux, s["std_y"], "^", ms=4, mfc="none", color=col, label=f"{name} y")
            flux_all += list(flux[np.isfinite(flux)])
            std_all += list(s["std_x"].dropna()) + list(s["std_y"].dropna())
        tau_s = s.attrs.get("tau_s")
        unit = "s" if tau_s else "frames"
        for axis, mk, fill, dx in (("x", "o", col, 0.97), ("y", "^", "none", 1.03)):
            ms, ad, er = pooled_adev(s, axis)
            if not np.isfinite(ad).any():
                continue
            tau = np.array([tau_s.get(int(m), np.nan) for m in ms]) if tau_s else ms
            a3.errorbar(
                tau * dx,
                ad,
                yerr=er,
                fmt=mk,
                ms=4,
                mfc=fill,
                color=col,
                capsize=2,
                lw=0.8,
                label=f"{name} {axis}",
            )
            ad_all += list(ad[np.isfinite(ad)])
            if axis == "x":
                line = ad[0] * np.sqrt(ms[0] / ms)
                a3.plot(
                    tau,
                    line,
                    "--",
                    color=col,
                    lw=0.8,
                    alpha=0.7,
                    label=f"{name} white noise $\\propto\\tau^{{-1/2}}$",
                )
        # x(t), y(t) of the brightest track
        if len(s):
            key = s["flux_mean"] if np.isfinite(flux).any() else s["frames"]
            best = s.loc[key.fillna(-np.inf).idxmax(), "track"]
            tr = t[t["track"] == best].sort_values("frame")
            times = None
            if tau_s:
                from spotcli.calibrate.repeatability import frame_seconds

                ft = frame_seconds(linked[name])
                times = None if ft is None else ft.reindex(tr["frame"]).to_numpy()
            tt = tr["frame"].to_numpy(float) if times is None else times
            xm, ym = tr["x"].mean(), tr["y"].mean()
            lab = f"{name} track {best} ({xm:.1f}, {ym:.1f})"
            ax_t.plot(tt, tr["x"] - xm, "-", lw=0.7, color=col, label=lab)
            ay_t.plot(tt, tr["y"] - ym, "-", lw=0.7, color=col, label=lab)
    a1.set_xlabel("x − mean (px)")
    a1.set_ylabel("y − mean (px)")
    a1.set_aspect("equal", adjustable="datalim")
    a1.axhline(0, color="0.7", lw=0.5)
    a1.axvline(0, color="0.7", lw=0.5)
    a1.set_title("scatter about each track mean", fontsize=10)
    a1.legend(fontsize=8, markerscale=4)
    a2.set_xlabel("mean flux (ADU)")
    a2.set_ylabel("std (px)")
    a2.set_title("repeatability vs brightness", fontsize=10)
    if a2.has_data():
        a2.legend(fontsize=8)
        _log_ticks(a2.xaxis, min(flux_all), max(flux_all))
        _log_ticks(a2.yaxis, min(std_all), max(std_all))
    a3.set_xscale("log")
    a3.set_yscale("log")
    a3.set_xlabel(f"averaging time τ ({unit if linked else 'frames'})")
    a3.set_ylabel("Allan deviation (px)")
    a3.set_title("Allan deviation (pooled over tracks, 1σ)", fontsize=10)
    if a3.has_data():
        a3.legend(fontsize=7, ncol=1)
        xs = [x for line in a3.get_lines() for x in np.asarray(line.get_xdata(), float)]
        xs = [x for x in xs if np.isfinite(x) and x > 0]
        if xs:
            _log_ticks(a3.xaxis, min(xs), max(xs))
        _log_ticks(a3.yaxis, min(ad_all), max(ad_all))
    ax_t.set_ylabel("x − mean (px)")
    ay_t.set_ylabel("y − mean (px)")
    ay_t.set_xlabel("time (s)" if any(stats[n].attrs.get("tau_s") for n in stats) else "frame")
    ax_t.set_title("brightest track of each method", fontsize=10)
    ax_t.tick_params(labelbottom=False)
    for a in (ax_t, ay_t):
        a.axhline(0, color="0.7", lw=0.5)
    if ax_t.has_data():
        ax_t.legend(fontsize=7, loc="upper right", ncol=min(len(linked), 4))
    _save(fig, path)


def plot_scurve(points, calib: dict, path) -> None:
    """Per calibrated axis: S-curve points with error bars, the fitted harmonic
    model and table, and the residual after correction."""
    from spotcli.calibrate.scurve import delta_axis

    plt = _plt()
    axes = [a for a in ("x", "y") if calib["axes"].get(a)]
    fig, grid = plt.subplots(2, len(axes), figsize=(5.5 * len(axes), 6.5), squeeze=False)
    phi = np.linspace(-0.5, 0.5, 401)
    model = calib["model"]
    for j, a in enumerate(axes):
        ac = calib["axes"][a]
        p = points[f"phase_{a}"].to_numpy(float)
        r = points[f"scurve_{a}"].to_numpy(float)
        e = points[f"sem_{a}"].to_numpy(float)
        e = np.where(np.isfinite(e), e, 0.0)
        top, bot = grid[0, j], grid[1, j]
        top.errorbar(p, r, yerr=e, fmt=".", ms=4, capsize=2, color="k", label="positions")
        top.plot(phi, delta_axis(ac, phi, "harmonic"), "C0-", label="harmonic")
        if ac.get("lut"):
            top.plot(phi, delta_axis(ac, phi, "lut"), "C1--", label="table (eq. 50)")
        top.set_title(
            f"{a}: S-curve, method {calib['method']} (amplitude {ac['amplitude'][model]:.4f} px)",
            fontsize=9,
        )
        top.set_xlabel("measured pixel phase φ")
        top.set_ylabel(f"{a} residual (px)")
        top.legend(fontsize=8)
        # the y range follows the measured points and the harmonic model, so that a
        # table with empty bins (a short sweep) cannot squash the data into a line
        vals = np.concatenate([r - e, r + e, delta_axis(ac, phi, "harmonic")])
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = vals.min(), vals.max()
            pad = 0.15 * (hi - lo) if hi > lo else 1e-3
            top.set_ylim(lo - pad, hi + pad)
        corr = r - delta_axis(ac, p, model)
        bot.errorbar(p, corr - np.mean(corr), yerr=e, fmt=".", ms=4, capsize=2, color="C2")
        bot.axhline(0, color="0.6", lw=0.8)
        after = ac["after"].get(model, {})
        bot.set_title(
            f"{a}: after correction ({model}): rms {after.get('rms', np.nan):.4f} px, "
            f"floor {ac['noise_floor'] or 0:.4f}",
            fontsize=9,
        )
        bot.set_xlabel("measured pixel phase φ")
        bot.set_ylabel(f"{a} residual (px)")
    fig.tight_layout()
    _save(fig, path)
