"""Repeatability of a static run: per-track statistics and Allan deviation.

Paper 003 §3.5 judges methods by the standard deviation of the centroids of
each star over 100 frames at a fixed turntable position (Table 2, one column
per method); paper 001 §IV-A does the same ("static stability", Table III)
and reports the RMS error of eq. 52.

Interpretations (noted here, as the papers leave them open):

* eq. 52, ``σ_RMS = sqrt(Σ δ_c²(k) / N)``: in a static run the true position
  is unknown, so ``δ_c(k)`` is the 2-D deviation of frame ``k`` from the
  track mean, ``δ² = (x - x̄)² + (y - ȳ)²``, divided by ``N`` (not ``N - 1``)
  as written. ``std_x``/``std_y`` use ``ddof = 1``.
* Allan deviation: the per-frame positions are treated as the sampled quantity
  (like fractional frequency samples), overlapping estimator,
  ``σ²(m) = ½ ⟨(ȳ_{i+m} - ȳ_i)²⟩`` over block means of ``m`` consecutive
  frames. White noise gives ``σ(m) = σ/√m``; drift makes it rise with ``m``.
  A block containing a missed frame is left out.
* Real time: when the table has per-frame times (``mjd``, else ``time_s``),
  the samples sit on the time grid (slot = round((t − t_first) / Δt), Δt the
  median frame interval) instead of the frame index, so frames dropped by the
  camera are gaps, not neighbours; ``stats.attrs["frame_interval_s"]`` is Δt,
  ``stats.attrs["tau_s"]`` maps each ``m`` of the ``adev_*_<m>`` columns to
  ``τ = m·Δt`` seconds, and ``duration_s`` is each track's time span.

Pixel convention: 0-based, pixel centres on integers, x = column, y = row.
"""

from __future__ import annotations

import numpy as np

from spotcli.flags import Flag


def usable(table):
    """Rows with a position: drop ``Flag.FAILED`` and NaN x/y."""
    flag = table["flag"].fillna(0).astype(np.int64).to_numpy() if "flag" in table else 0
    ok = np.isfinite(table["x"].to_numpy(float)) & np.isfinite(table["y"].to_numpy(float))
    ok &= (np.asarray(flag) & int(Flag.FAILED)) == 0
    return table[ok]


def frame_seconds(table):
    """Per-frame time in seconds from the first frame (a Series indexed by
    ``frame``), from ``mjd`` (×86400) or else ``time_s``; ``None`` when the
    table has no usable times (missing, NaN, or not increasing with frame)."""
    for col, scale in (("mjd", 86400.0), ("time_s", 1.0)):
        if col not in table or "frame" not in table:
            continue
        v = table[col].to_numpy(dtype=float, na_value=np.nan)
        if not len(v) or not np.isfinite(v).all():
            continue
        t = (table.assign(_t=v * scale).groupby("frame", sort=True)["_t"].first()).astype(float)
        if len(t) < 2:
            continue
        step = np.diff(t.to_numpy()) / np.diff(t.index.to_numpy())
        if not (step > 0).all():
            continue
        return t - t.iloc[0]
    return None


def taus_for(span: int) -> list[int]:
    """Averaging lengths 1, 2, 4, ... frames with at least one pair of blocks."""
    out = []
    m = 1
    while 2 * m <= span:
        out.append(m)
        m *= 2
    return out


def allan_deviation(series: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation at ``τ = m`` frames, per row of ``series``.

    ``series`` is ``(ntracks, nframes)`` with NaN for missed frames. Returns
    ``(adev, npairs)``; ``adev`` is NaN where no pair of complete blocks exists.
    """
    s = np.asarray(series, dtype=np.float64)
    valid = np.isfinite(s)
    c = np.concatenate([np.zeros((s.shape[0], 1)), np.cumsum(np.where(valid, s, 0.0), 1)], 1)
    k = np.concatenate([np.zeros((s.shape[0], 1)), np.cumsum(valid, 1)], 1)
    blk = (c[:, m:] - c[:, :-m]) / m
    full = (k[:, m:] - k[:, :-m]) == m
    d = blk[:, m:] - blk[:, :-m]
    ok = full[:, m:] & full[:, :-m]
    npairs = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        avar = 0.5 * np.where(ok, d * d, 0.0).sum(1) / npairs
    return np.sqrt(np.where(npairs > 0, avar, np.nan)), npairs


def track_stats(linked, min_frames: int = 2, taus=None):
    """Per-track repeatability table of a linked centroid table.

    ``linked`` has ``frame, x, y, track`` (see :func:`spotcli.calibrate.tracks.add_tracks`)
    and optionally ``flux``, ``peak``, ``method``. Columns: ``track, frames,
    first_frame, last_frame, x_mean, y_mean, std_x, std_y, rms_radius, ptp_x,
    ptp_y, flux_mean, peak_mean`` and ``adev_x_<m>, adev_y_<m>`` for
    ``m = 1, 2, 4, ...`` frames (NaN where a track is too short). Tracks seen in
    fewer than ``min_frames`` frames are dropped. With per-frame times
    (``mjd`` or ``time_s``) the series use real time (module doc).
    """
    import pandas as pd

    times = frame_seconds(linked)
    dt = None
    if times is not None:
        step = np.diff(times.to_numpy()) / np.diff(times.index.to_numpy())
        dt = float(np.median(step))

    t = linked[linked["track"] >= 0]
    g = t.groupby("track", sort=True)
    x = g["x"]
    y = g["y"]
    out = pd.DataFrame(
        {
            "frames": g.size(),
            "first_frame": g["frame"].min(),
            "last_frame": g["frame"].max(),
            "x_mean": x.mean(),
            "y_mean": y.mean(),
            "std_x": x.std(ddof=1),
            "std_y": y.std(ddof=1),
        }
    )
    dx = t["x"] - x.transform("mean")
    dy = t["y"] - y.transform("mean")
    out["rms_radius"] = np.sqrt((dx * dx + dy * dy).groupby(t["track"]).mean())
    out["ptp_x"] = x.max() - x.min()
    out["ptp_y"] = y.max() - y.min()
    for col in ("flux", "peak"):
        out[f"{col}_mean"] = g[col].mean() if col in t else np.nan
    out = out[out["frames"] >= max(int(min_frames), 1)]
    if len(out):
        span = (out["last_frame"] - out["first_frame"] + 1).to_numpy()
        tracks = out.index.to_numpy()
        row = np.searchsorted(tracks, t["track"].to_numpy())
        keep = (row < tracks.size) & (tracks[np.minimum(row, tracks.size - 1)] == t["track"])
        row = row[keep]
        col = t["frame"].to_numpy()[keep] - out["first_frame"].to_numpy()[row]
        if dt is not None:
            ts = times.reindex(t["frame"].to_numpy()[keep]).to_numpy()
            t0 = times.reindex(out["first_frame"].to_numpy()).to_numpy()
            t1 = times.reindex(out["last_frame"].to_numpy()).to_numpy()
            out["duration_s"] = t1 - t0
            col = np.rint((ts - t0[row]) / dt).astype(np.int64)
            span = np.rint((t1 - t0) / dt).astype(np.int64) + 1
        L = int(span.max())
        for axis in ("x", "y"):
            dense = np.full((tracks.size, L), np.nan)
            dense[row, col] = t[axis].to_numpy()[keep]
            for m in taus if taus is not None else taus_for(L):
                out[f"adev_{axis}_{m}"] = allan_deviation(dense, m)[0]
    order = ["frames", "first_frame", "last_frame", "x_mean", "y_mean", "std_x", "std_y"]
    adev = sorted(
        (c for c in out.columns if c.startswith("adev_")),
        key=lambda c: (int(c.rsplit("_", 1)[1]), c),
    )
    rest = [c for c in out.columns if c not in order and c not in adev]
    out = out[order + rest + adev].reset_index()
    if dt is not None:
        out.attrs["frame_interval_s"] = dt
        out.attrs["tau_s"] = {
            int(c.rsplit("_", 1)[1]): int(c.rsplit("_", 1)[1]) * dt
            for c in adev
            if c.startswith("adev_x_")
        }
    return out


def repeatability(
    table,
    radius: float = 1.0,
    memory: int = 1,
    min_frames: int = 2,
    on_merge: str = "error",
    warn=None,
):
    """Link a single-method centroid table and return ``(linked, stats)``.

    With ``on_merge="drop"`` merging tracks are left out (track -1) instead of
    raising :class:`spotcli.calibrate.tracks.TrackMergeError`. Frame numbers
    are input-sequence indices: frames inside the run with no row (a skipped
    input, or no spot found) stay gaps in time, never renumbered; they are
    reported once through ``warn`` (default: a ``warning:`` line on stderr).
    """
    from spotcli.calibrate.tracks import add_tracks, frame_list, missing_frames

    if len(table):
        f = table["frame"].to_numpy()
        gone = missing_frames(f, int(np.min(f)))
        if gone.size:
            span = int(np.max(f) - np.min(f) + 1)
            msg = (
                f"{gone.size} of {span} frames of the run have no centroid row (frame "
                f"{frame_list(gone)}: a skipped input or no spot found); tracks bridge gaps of "
                f"up to --memory {memory} frames and the Allan deviation leaves out the blocks "
                "that contain them"
            )
            if warn is not None:
                warn(msg)
            else:
                import sys

                print(f"warning: {msg}", file=sys.stderr)
    linked = add_tracks(usable(table), radius=radius, memory=memory, on_merge=on_merge)
    return linked, track_stats(linked, min_frames=min_frames)


def compare_methods(stats_by_method: dict, radius: float = 1.0):
    """Wide table: one row per track of the first method, ``std_x``/``std_y``
    of every method in columns ``<method>_std_x``, ``<method>_std_y``
    (paper 003 Table 2, paper 000 Fig. 15).

    Tracks of the other methods are matched to the first method's tracks by
    mean position within ``radius`` px (KD-tree); unmatched cells are NaN.
    """
    import pandas as pd
    from scipy.spatial import cKDTree

    names = list(stats_by_method)
    if not names:
        return pd.DataFrame()
    ref = stats_by_method[names[0]]
    out = pd.DataFrame(
        {
            "track": ref["track"].to_numpy(),
            "x": ref["x_mean"].to_numpy(),
            "y": ref["y_mean"].to_numpy(),
            "frames": ref["frames"].to_numpy(),
            "flux": ref["flux_mean"].to_numpy(),
        }
    )
    ref_xy = np.column_stack([out["x"], out["y"]])
    for name in names:
        s = stats_by_method[name]
        sx = np.full(len(out), np.nan)
        sy = np.full(len(out), np.nan)
        if len(s) and len(out):
            d, j = cKDTree(np.column_stack([s["x_mean"], s["y_mean"]])).query(
                ref_xy, distance_upper_bound=radius
            )
            hit = np.isfinite(d)
            sx[hit] = s["std_x"].to_numpy()[j[hit]]
            sy[hit] = s["std_y"].to_numpy()[j[hit]]
        out[f"{name}_std_x"] = sx
        out[f"{name}_std_y"] = sy
    return out


def method_summary(stats_by_method: dict):
    """One row per method: tracks, median std x/y, median RMS radius, median ADEV(1)."""
    import pandas as pd

    rows = []
    for name, s in stats_by_method.items():
        rows.append(
            {
                "method": name,
                "tracks": len(s),
                "frames_median": float(s["frames"].median()) if len(s) else np.nan,
                "std_x_median": float(s["std_x"].median()) if len(s) else np.nan,
                "std_y_median": float(s["std_y"].median()) if len(s) else np.nan,
                "rms_radius_median": float(s["rms_radius"].median()) if len(s) else np.nan,
            }
        )
    return pd.DataFrame(rows)
