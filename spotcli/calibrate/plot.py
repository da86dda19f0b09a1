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


def _save(fig, path) -> None:
    import os
    import tempfile

    plt = _plt()
    d = os.path.dirname(os.path.abspath(path))
    ext = os.path.splitext(path)[1] or ".png"
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=d)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, path)
    except (OSError, ValueError) as exc:
        raise PlotError(f"{path}: cannot write the plot ({exc})") from None
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)


def plot_repeatability(linked: dict, stats: dict, path) -> None:
    """Left: every track's scatter about its mean (all methods overlaid);
    right: std against mean flux per method (log-log)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.5))
    for i, (name, t) in enumerate(linked.items()):
        s = stats[name]
        col = f"C{i % 10}"
        t = t[t["track"].isin(s["track"])]
        dx = t["x"] - t.groupby("track")["x"].transform("mean")
        dy = t["y"] - t.groupby("track")["y"].transform("mean")
        a1.plot(dx, dy, ".", ms=2, alpha=0.5, color=col, label=name)
        flux = s["flux_mean"].to_numpy(float)
        if np.isfinite(flux).any():
            a2.loglog(flux, s["std_x"], "o", ms=4, color=col, label=f"{name} x")
            a2.loglog(flux, s["std_y"], "^", ms=4, mfc="none", color=col, label=f"{name} y")
    a1.set_xlabel("x - mean (px)")
    a1.set_ylabel("y - mean (px)")
    a1.set_aspect("equal", adjustable="datalim")
    a1.axhline(0, color="0.7", lw=0.5)
    a1.axvline(0, color="0.7", lw=0.5)
    a1.set_title("scatter about each track mean")
    a1.legend(fontsize=8, markerscale=4)
    a2.set_xlabel("mean flux (ADU)")
    a2.set_ylabel("std (px)")
    a2.set_title("repeatability vs brightness")
    if a2.has_data():
        a2.legend(fontsize=8)
    fig.tight_layout()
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
