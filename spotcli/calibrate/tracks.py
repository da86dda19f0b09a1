"""Link per-frame detections into tracks (nearest neighbour, KD-tree).

One KD-tree query per frame (``scipy.spatial.cKDTree``), no per-spot Python
loop: each detection of frame ``f`` is matched to the nearest *active* track
within ``radius`` px. A track stays active for ``memory`` missing frames, so a
spot that drops out of a frame keeps its identity (trackpy's ``memory``).

Ambiguity is an error, not a guess: a detection within ``radius`` of two
tracks, or two detections within ``radius`` of one track, means the tracks
merge (or ``radius`` is too large) and :class:`TrackMergeError` says where.
Pixel convention: 0-based, pixel centres on integers, x = column, y = row.
"""

from __future__ import annotations

import numpy as np


class TrackMergeError(ValueError):
    """Two tracks come within the link radius of each other."""


def missing_frames(frames, first: int = 0, last: int | None = None) -> np.ndarray:
    """Frame numbers in ``first..last`` (default: the largest present) with no row.

    Frame numbers are input-sequence indices (``spotcli.io``): a skipped input
    or a frame without a detected spot leaves a gap, and later frames keep their
    numbers, so pairing by frame number stays correct across the gap.
    """
    f = np.unique(np.asarray(frames, dtype=np.int64))
    if f.size == 0:
        return f
    last = int(f.max()) if last is None else int(last)
    every = np.arange(int(first), last + 1)
    return every[~np.isin(every, f)]


def frame_list(frames, limit: int = 6) -> str:
    """'3, 7-9, 12 and 4 more' for a sorted set of frame numbers."""
    f = np.unique(np.asarray(frames, dtype=np.int64))
    if f.size == 0:
        return "none"
    starts = np.flatnonzero(np.r_[True, np.diff(f) != 1])
    ends = np.r_[starts[1:], f.size] - 1
    runs = [f"{f[a]}" if a == b else f"{f[a]}-{f[b]}" for a, b in zip(starts, ends, strict=True)]
    more = len(runs) - limit
    return ", ".join(runs[:limit]) + (f" and {more} more" if more > 0 else "")


def link_tracks(
    frame, x, y, radius: float = 1.0, memory: int = 1, on_merge: str = "error"
) -> np.ndarray:
    """Track id (0, 1, ...) for every detection; -1 where x or y is NaN.

    ``on_merge="error"`` raises :class:`TrackMergeError` on an ambiguous match;
    ``"drop"`` gives every track involved (and the ambiguous detections) id -1
    instead, so the other tracks of a real run can still be used.

    ``frame`` is the frame number of each detection (any integers; a missing
    frame number, e.g. a skipped input, counts as a missed frame: the input-
    sequence index of ``spotcli.io`` leaves that gap instead of renumbering). A track last seen in frame ``f0``
    can continue in frame ``f`` if ``f - f0 - 1 <= memory``. The track position
    used for matching is its last measured position (follows slow drift and
    sweeps whose step per frame is below ``radius``).
    """
    from scipy.spatial import cKDTree

    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if memory < 0:
        raise ValueError(f"memory must be >= 0, got {memory}")
    if on_merge not in ("error", "drop"):
        raise ValueError(f"on_merge must be 'error' or 'drop', got '{on_merge}'")
    drop = on_merge == "drop"
    merged: set[int] = set()
    frame = np.asarray(frame, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = frame.size
    ids = np.full(n, -1, dtype=np.int64)
    good = np.isfinite(x) & np.isfinite(y)
    rows = np.flatnonzero(good)
    if rows.size == 0:
        return ids
    rows = rows[np.argsort(frame[rows], kind="stable")]
    fr = frame[rows]
    starts = np.flatnonzero(np.r_[True, fr[1:] != fr[:-1]])
    ends = np.r_[starts[1:], rows.size]

    pos = np.empty((0, 2))  # active track positions
    tid = np.empty(0, dtype=np.int64)  # their ids
    last = np.empty(0, dtype=np.int64)  # frame last seen
    next_id = 0
    for a, b in zip(starts, ends, strict=True):
        f = fr[a]
        r = rows[a:b]
        pts = np.column_stack([x[r], y[r]])
        alive = f - last - 1 <= memory
        pos, tid, last = pos[alive], tid[alive], last[alive]
        assign = np.full(r.size, -1, dtype=np.int64)
        if tid.size:
            tree = cKDTree(pos)
            k = 2 if tid.size > 1 else 1
            d, j = tree.query(pts, k=k, distance_upper_bound=radius)
            d = d.reshape(r.size, k)
            j = j.reshape(r.size, k)
            hit = np.isfinite(d[:, 0])
            bad = np.zeros(r.size, dtype=bool)
            if k == 2:
                two = np.flatnonzero(np.isfinite(d[:, 1]))
                if two.size and not drop:
                    i = two[0]
                    _merge(
                        f, pts[i], pos[j[i, 0]], pos[j[i, 1]], tid[j[i, 0]], tid[j[i, 1]], radius
                    )
                bad[two] = True
                merged.update(tid[j[two, 0]].tolist() + tid[j[two, 1]].tolist())
            counts = np.bincount(j[hit, 0], minlength=tid.size)
            if (counts > 1).any():
                t = int(np.flatnonzero(counts > 1)[0])
                both = np.flatnonzero(hit & (j[:, 0] == t))[:2]
                if not drop:
                    raise TrackMergeError(
                        f"tracks merge at frame {f}: spots at {_xy(pts[both[0]])} and "
                        f"{_xy(pts[both[1]])} are both within --radius {radius:g} px of track "
                        f"{tid[t]} at {_xy(pos[t])}; lower --radius (the spots are "
                        f"{np.hypot(*(pts[both[0]] - pts[both[1]])):.2f} px apart)"
                    )
                multi = np.flatnonzero(counts > 1)
                bad |= hit & np.isin(j[:, 0], multi)
                merged.update(tid[multi].tolist())
            hit &= ~bad
            claimed = j[hit, 0]
            assign[hit] = tid[claimed]
            pos[claimed] = pts[hit]
            last[claimed] = f
        new = assign < 0
        if tid.size:
            new &= ~bad
        nn = int(new.sum())
        if nn:
            assign[new] = np.arange(next_id, next_id + nn)
            next_id += nn
            pos = np.vstack([pos, pts[new]])
            tid = np.r_[tid, assign[new]]
            last = np.r_[last, np.full(nn, f)]
        ids[r] = assign
    if merged:
        ids[np.isin(ids, list(merged))] = -1
    return ids


def _xy(p) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f})"


def _merge(f, p, a, b, ta, tb, radius):
    raise TrackMergeError(
        f"tracks merge at frame {f}: the spot at {_xy(p)} is within --radius {radius:g} px "
        f"of tracks {ta} at {_xy(a)} and {tb} at {_xy(b)}; lower --radius "
        f"(the tracks are {np.hypot(*(a - b)):.2f} px apart)"
    )


def add_tracks(
    table, radius: float = 1.0, memory: int = 1, column: str = "track", on_merge: str = "error"
):
    """Copy of a centroid table with a ``track`` column (see :func:`link_tracks`).

    Rows with NaN x/y (``Flag.FAILED``) get track -1. Tracks are numbered in
    order of first appearance.
    """
    out = table.copy()
    ids = link_tracks(out["frame"].to_numpy(), out["x"], out["y"], radius, memory, on_merge)
    out[column] = ids
    finite = np.isfinite(out["x"].to_numpy(float)) & np.isfinite(out["y"].to_numpy(float))
    out.attrs["dropped"] = int(((ids < 0) & finite).sum())  # detections of merged tracks
    return out
