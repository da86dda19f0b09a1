"""Pictures of a frame with its spots (``spotcli show``).

The frame is read back from the table's ``file`` / ``frame_in_file`` columns
(:func:`spotcli.io.read_frame`) and drawn with a zscale interval and an asinh
stretch (astropy.visualization; zscale as IRAF's, Tody 1986). Axes are the
package pixel convention: 0-based, pixel centres on integers, x = column to the
right, y = row downwards (``imshow(origin="upper")``, extent ±0.5 around the
centres). Markers are coloured by flag (no flag, warnings, FAILED); spots with
``a``, ``b``, ``theta`` are drawn as their 2σ ellipse (the D4σ/2 beam radius for
iso11146), others as a circle of 2σ from ``fwhm`` or a fixed radius. An
optional grid of zoomed cutouts shows a few spots with their fitted centres.
"""

from __future__ import annotations

import os

import numpy as np

from spotcli.errors import InputError, OutputError, ParameterError
from spotcli.flags import Flag, describe

#: marker colours (colour-blind safe, visible on a grey image)
COLORS = {"ok": "#00e05a", "warning": "#ffb000", "failed": "#ff3b30"}
LABELS = {"ok": "no flag", "warning": "warning flags", "failed": "FAILED"}


def _table(results):
    import pandas as pd

    if isinstance(results, pd.DataFrame):
        return results
    from spotcli.io.tables import read_table

    return read_table(results)


def _classes(flag: np.ndarray) -> np.ndarray:
    failed = (flag & int(Flag.FAILED)) != 0
    return np.where(failed, "failed", np.where(flag != 0, "warning", "ok"))


def _shape_params(t):
    """(semi-axis a, semi-axis b, angle deg) of the drawn shape of each row."""
    n = len(t)

    def col(name):
        return t[name].to_numpy(float) if name in t.columns else np.full(n, np.nan)

    a, b, th = col("a"), col("b"), col("theta")
    r = col("fwhm") / 1.1774
    r = np.where(np.isfinite(r) & (r > 0), r, 5.0)
    ell = np.isfinite(a) & np.isfinite(b) & np.isfinite(th) & (a > 0)
    sa = np.where(ell, 2 * a, r)
    sb = np.where(ell, 2 * b, r)
    ang = np.where(ell, th, 0.0)
    return np.maximum(sa, 1.5), np.maximum(sb, 1.5), ang


def _positions(t):
    x = t["x"].to_numpy(float)
    y = t["y"].to_numpy(float)
    if "peak_x" in t.columns and "peak_y" in t.columns:
        bad = ~(np.isfinite(x) & np.isfinite(y))
        x = np.where(bad, t["peak_x"].to_numpy(float), x)
        y = np.where(bad, t["peak_y"].to_numpy(float), y)
    return x, y


def _norm(data):
    from astropy.visualization import AsinhStretch, ImageNormalize, ZScaleInterval

    finite = data[np.isfinite(data)]
    if finite.size == 0:
        return None
    lo, hi = ZScaleInterval().get_limits(finite)
    if not hi > lo:  # flat frames: min/max
        lo, hi = float(finite.min()), float(finite.max()) + 1e-9
    # zscale clips bright spots and beams; the top goes to the brightest pixel and the
    # asinh stretch (linear below ~a of the range, logarithmic above) keeps both the
    # faint spots and the structure of bright cores visible
    top = float(finite.max())
    if top > hi:
        return ImageNormalize(
            vmin=lo, vmax=top, stretch=AsinhStretch(_asinh_a((hi - lo) / (top - lo))), clip=True
        )
    return ImageNormalize(vmin=lo, vmax=hi, stretch=AsinhStretch(0.1), clip=True)


def _asinh_a(v: float, level: float = 0.3) -> float:
    """The asinh softening ``a`` that shows the zscale top ``v`` (a fraction of the full
    range) at display level ``level``: ``asinh(v/a) / asinh(1/a) = level``. The left
    side falls from 1 (a → 0) to ``v`` (a → ∞); bisection in log a."""

    def f(a):
        return np.arcsinh(v / a) / np.arcsinh(1 / a) - level

    lo, hi = 1e-6, 10.0
    if f(hi) > 0:  # v is already above the level: nearly linear
        return hi
    if f(lo) < 0:
        return lo
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    return float(np.sqrt(lo * hi))


def show(
    results,
    frame: int | None = None,
    output="show.png",
    cutouts: int = 0,
    *,
    width: float = 8.0,
    dpi: int = 150,
    title: str | None = None,
    hdu=None,
) -> dict:
    """Draw frame ``frame`` (the table's global ``frame`` index; default the first)
    with its spots into ``output`` (PNG, PDF or SVG by extension).

    ``results``: a table path (any format :func:`spotcli.io.tables.read_table`
    reads) or a DataFrame. ``cutouts``: the number of zoomed spots (the
    brightest) shown next to the frame. The figure is ``width`` inches wide at
    ``dpi`` (PNG size ``width·dpi`` px wide; the height follows the frame's
    aspect). Returns ``{"frame", "file", "frame_in_file", "spots", "size"}``.
    """
    from spotcli import io
    from spotcli.calibrate.plot import _plt

    t = _table(results)
    where = None if hasattr(results, "columns") else os.fspath(results)
    for c in ("x", "y", "file", "frame_in_file"):
        if c not in t.columns:
            raise InputError(
                where, f"the table has no '{c}' column (need a spotcli centroid/detect table)"
            )
    if len(t) == 0:
        raise InputError(where, "the table has no rows: nothing to show")
    if cutouts < 0:
        raise ParameterError("cutouts", f"must be >= 0, got {cutouts}")
    frames = t["frame"].to_numpy() if "frame" in t.columns else np.zeros(len(t), dtype=int)
    if frame is None:
        frame = int(frames.min())
    sel = t[frames == frame]
    if len(sel) == 0:
        have = np.unique(frames)
        span = f"{have.min()}..{have.max()}" if len(have) > 1 else f"{have[0]}"
        raise ParameterError("frame", f"frame {frame} is not in the table (frames {span})")
    file = str(sel["file"].iloc[0])
    k = int(sel["frame_in_file"].iloc[0])
    img = io.read_frame(file, k, hdu=hdu).data.astype(np.float64)
    h, w = img.shape

    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Ellipse
    from matplotlib.ticker import MaxNLocator

    # cutouts: the brightest drawable spots whose zoom is a real zoom (< 1/4 of the
    # frame: a beam filling the frame is not repeated next to it)
    x, y = _positions(sel)
    sa, sb, ang = _shape_params(sel)
    drawn = np.isfinite(x) & np.isfinite(y)
    half_all = np.maximum(4.0, 3.0 * np.maximum(sa, sb))
    zoomable = drawn & (half_all < 0.25 * min(h, w))
    flux = sel["flux"].to_numpy(float) if "flux" in sel.columns else np.ones(len(sel))
    key = np.where(zoomable & np.isfinite(flux), flux, -np.inf)
    order = np.argsort(-key, kind="stable")[: min(int(cutouts), int(zoomable.sum()))]
    ncut = len(order)
    ccols = 2 if ncut > 3 else 1
    crows = int(np.ceil(ncut / ccols)) if ncut else 0
    frac = 0.64 if ncut else 0.9  # share of the width for the frame
    fig_h = float(np.clip(width * frac * h / w + 1.0, 3.0, 3.0 * width))
    fig = plt.figure(figsize=(width, fig_h), dpi=dpi, layout="constrained")
    if ncut:
        outer = fig.add_gridspec(1, 2, width_ratios=[frac, 1 - frac])
        ax = fig.add_subplot(outer[0, 0])
        gs = outer[0, 1].subgridspec(max(crows, 3 if ccols == 1 else 2), ccols)
    else:
        ax = fig.add_subplot(1, 1, 1)
    norm = _norm(img)
    ax.imshow(
        img,
        cmap="gray",
        norm=norm,
        origin="upper",
        interpolation="nearest",
        extent=(-0.5, w - 0.5, h - 0.5, -0.5),
    )
    flags = (
        sel["flag"].to_numpy(np.int64) if "flag" in sel.columns else np.zeros(len(sel), np.int64)
    )
    cls = _classes(flags)
    lw = 0.9 if len(sel) < 300 else 0.5

    def ring(i, lw):
        """Spot ``i``'s marker ellipse (semi-axes sa, sb at ang), coloured by its flag class."""
        return Ellipse(
            (x[i], y[i]), 2 * sa[i], 2 * sb[i], angle=ang[i], fill=False, ec=COLORS[cls[i]], lw=lw
        )

    for i in np.flatnonzero(drawn):
        ax.add_patch(ring(i, lw))
    if drawn.sum() <= 2000:
        ax.plot(x[drawn], y[drawn], "+", ms=4, mew=0.6, color="#00bfff", alpha=0.9)
    big = drawn & (sa > 0.02 * max(h, w))  # beams: draw the principal axes too
    for i in np.flatnonzero(big)[:50]:
        t = np.radians(ang[i])
        for r, tt in ((sa[i], t), (sb[i], t + np.pi / 2)):
            dx, dy = r * np.cos(tt), r * np.sin(tt)
            ax.plot(
                [x[i] - dx, x[i] + dx],
                [y[i] - dy, y[i] + dy],
                "-",
                lw=0.6,
                color=COLORS[cls[i]],
                alpha=0.8,
            )
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xlabel("x (column, px)")
    ax.set_ylabel("y (row, px)")
    handles = []
    for c in ("ok", "warning", "failed"):
        m = cls == c
        if m.any():
            label = f"{LABELS[c]}: {int(m.sum())}"
            if c == "warning":
                bits = int(np.bitwise_or.reduce(flags[m])) & ~int(Flag.FAILED)
                names = describe(bits).lower().split("|")
                if 0 < len(names) <= 3:
                    label = f"{LABELS[c]} ({', '.join(names)}): {int(m.sum())}"
            if c == "failed" and (m & ~drawn).any():
                label += f" ({int((m & ~drawn).sum())} not drawn)"
            handles.append(
                Line2D([], [], ls="none", marker="o", mfc="none", mec=COLORS[c], label=label)
            )
    handles.append(Line2D([], [], ls="none", marker="+", color="#00bfff", label="centre"))
    ax.legend(
        handles=handles,
        loc="lower left",
        bbox_to_anchor=(0.0, 1.0),
        ncol=len(handles),
        fontsize=7,
        frameon=False,
        borderaxespad=0.2,
        handletextpad=0.3,
        columnspacing=1.0,
    )
    method = str(sel["method"].iloc[0]) if "method" in sel.columns else ""
    name = os.path.basename(file) + (f"[{k}]" if k else "")
    fig.suptitle(
        title or f"{name}  ·  frame {frame}  ·  {len(sel)} spots  ·  method {method}", fontsize=9
    )

    if ncut:
        for j, i in enumerate(order):
            cax = fig.add_subplot(gs[j // ccols, j % ccols])
            half = half_all[i]
            x0, x1 = int(np.floor(x[i] - half)), int(np.ceil(x[i] + half))
            y0, y1 = int(np.floor(y[i] - half)), int(np.ceil(y[i] + half))
            cx0, cy0 = max(x0, 0), max(y0, 0)
            cut = img[cy0 : min(y1, h - 1) + 1, cx0 : min(x1, w - 1) + 1]
            if cut.size == 0:
                cax.axis("off")
                continue
            cax.imshow(
                cut,
                cmap="gray",
                norm=_norm(cut),
                origin="upper",
                interpolation="nearest",
                extent=(cx0 - 0.5, cx0 + cut.shape[1] - 0.5, cy0 + cut.shape[0] - 0.5, cy0 - 0.5),
            )
            cax.add_patch(ring(i, 0.9))
            cax.plot([x[i]], [y[i]], "+", ms=9, mew=1.2, color="#00bfff")
            cax.set_xlim(x0 - 0.5, x1 + 0.5)
            cax.set_ylim(y1 + 0.5, y0 - 0.5)
            cax.tick_params(labelsize=6, length=2, pad=1)
            for axis in (cax.xaxis, cax.yaxis):
                axis.set_major_locator(MaxNLocator(4, integer=True))
            spot = int(sel["spot"].iloc[i]) if "spot" in sel.columns else int(i)
            fl = int(sel["flag"].iloc[i]) if "flag" in sel.columns else 0
            label = f"spot {spot}  ({x[i]:.2f}, {y[i]:.2f})"
            if fl:
                label += "\n" + describe(fl).replace("|", " ").lower()
            cax.set_title(label, fontsize=6, pad=2)
    _save_fixed(fig, output, dpi)
    return {
        "frame": int(frame),
        "file": file,
        "frame_in_file": k,
        "spots": int(len(sel)),
        "size": (int(round(width * dpi)), int(round(fig_h * dpi))),
    }


def _cut_norm(cut):
    """A cutout: asinh from the median (background) to the peak, so the core is not clipped."""
    from astropy.visualization import AsinhStretch, ImageNormalize

    lo, hi = float(np.nanmedian(cut)), float(np.nanmax(cut))
    return ImageNormalize(
        vmin=lo, vmax=hi if hi > lo else lo + 1.0, stretch=AsinhStretch(0.2), clip=True
    )


def _save_fixed(fig, path, dpi) -> None:
    """Save atomically at the figure's own size (no tight bbox: the size is predictable)."""
    import tempfile

    import matplotlib.pyplot as plt

    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    ext = os.path.splitext(path)[1].lower() or ".png"
    if ext not in (".png", ".pdf", ".svg", ".jpg", ".jpeg"):
        plt.close(fig)
        raise ParameterError(
            "output", f"{path}: unsupported picture format '{ext}' (png, pdf, svg, jpg)"
        )
    if not os.path.isdir(d):
        plt.close(fig)
        raise OutputError(path, f"cannot write: folder {d} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=d)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600
        os.replace(tmp, path)
    except (OSError, ValueError) as exc:
        raise OutputError(path, f"cannot write the picture ({exc})") from None
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
