"""Cut the batch of spot cutouts from a frame."""

from __future__ import annotations

import numpy as np

from spotcli.batch import Camera, SpotBatch
from spotcli.detect.background import Background
from spotcli.detect.components import Detection
from spotcli.flags import Flag

_KERNELS = None


def kernels():
    """spotcli.detect._cut_kernels, imported once through spotcli.jit (numba cache set-up)."""
    global _KERNELS
    if _KERNELS is None:
        from spotcli import jit

        k = jit.kernels("spotcli.detect._cut_kernels")
        names = ("cut_windows", "window_plan", "nearest_chebyshev", "window_pairs", "cg_sums")
        names += ("cg_finish", "shape_sums", "shape_finish", "cg_shape_sums")
        jit.announce("cutouts", *(getattr(k, n) for n in names))
        _KERNELS = k
    return _KERNELS


def _peaks(det: Detection) -> tuple[np.ndarray, np.ndarray] | None:
    """Peak columns and rows as int64 arrays, or None if they are not integers."""
    px, py = np.asarray(det.peak_x), np.asarray(det.peak_y)
    if px.dtype.kind not in "iu" or py.dtype.kind not in "iu":
        return None
    return (
        np.ascontiguousarray(px, dtype=np.int64),
        np.ascontiguousarray(py, dtype=np.int64),
    )


def window_sizes(
    det: Detection, window: int | str, margin: int = 2, scale: float = 1.0
) -> np.ndarray:
    """Side of each spot's square window: ``window`` (odd int) for all, or for
    ``"auto"`` the component bounding box × ``scale`` plus ``margin`` px each
    side, made odd, grown (up to 2×) to hold a neighbour's peak that lies at
    most 3 px beyond it."""
    if window == "auto":
        box = np.maximum(det.bbox[:, 2], det.bbox[:, 3])
        side = np.ceil(box * scale).astype(np.int64) + 2 * margin
        side = np.maximum(side, 5)
        side = side + (side % 2 == 0)
        if det.n > 1:
            # A neighbour peak just outside the window (<= 3 px beyond its edge): grow
            # the window to hold it (at most 2x), so a joint fit can model the blend
            # instead of fitting one spot beside half of another.
            pk = _peaks(det)
            if pk is not None:  # Chebyshev distance to the nearest other peak (exact)
                dn = kernels().nearest_chebyshev(*pk)
            else:
                from scipy.spatial import cKDTree

                pts = np.c_[det.peak_x, det.peak_y].astype(np.float64)
                dn = cKDTree(pts).query(pts, k=2, p=np.inf)[0][:, 1].astype(np.int64)
            half = side // 2
            grow = (dn > half) & (dn <= half + 3)
            half = np.where(grow, np.minimum(dn + 1, 2 * half), half)
            side = 2 * half + 1
        return side
    n = int(window)
    if n < 3 or n % 2 == 0:
        raise ValueError(f"--window must be an odd integer >= 3 or 'auto', got {window}")
    return np.full(det.n, n, dtype=np.int64)


def cut_batches(
    img: np.ndarray,
    det: Detection,
    background: Background,
    bad: np.ndarray | None = None,
    window: int | str = "auto",
    margin: int = 2,
    saturation: float = np.inf,
    camera: Camera | None = None,
    window_scale: float = 1.0,
    hot: np.ndarray | None = None,
) -> list[tuple[np.ndarray, SpotBatch]]:
    """One :class:`SpotBatch` per distinct window size, with the indices (into
    the detection arrays) of the spots it holds. Windows are centred on the peak
    pixel; pixels outside the frame or bad are masked (``CLIPPED``, ``MASKED``).
    A mesh background is flattened inside each window (``data - map + map(peak)``)
    so methods see a constant background ``batch.background``.

    ``hot``: hot/dead pixels found by detection (already in ``bad``); a window
    holding one gets ``BAD_PIXEL`` instead of ``MASKED``. Each batch carries
    ``footprint`` (the spot's own pixels in ``det.labels``), ``others`` (pixels of
    other detected objects, incl. deblended siblings) and ``neighbors`` (cutout
    x, y of the other objects' peak pixels inside the window, NaN-padded)."""
    sizes, neighbours = _plan(det, window, margin, window_scale)
    lvl_peak, rms_peak = background.at(det.peak_y, det.peak_x)
    fast = _fast(img, det, background, bad, hot)
    out = []
    for n in _classes(sizes):
        idx = np.nonzero(sizes == n)[0]
        args = (img, det, background, bad, int(n), idx, lvl_peak, rms_peak, saturation)
        kw = dict(camera=camera or Camera(), hot=hot, neighbors=neighbours.take(idx, axis=0))
        batch = _cut_numba(*args, **kw) if fast else _cut_numpy(*args, **kw)
        out.append((idx, batch))
    return out


def _classes(sizes: np.ndarray) -> np.ndarray:
    """``np.unique(sizes)`` (the window sides, ascending); through ``bincount`` for the
    int64 sides the plan gives (3x faster on 400 spots)."""
    if type(sizes) is np.ndarray and sizes.dtype == np.int64 and sizes.ndim == 1 and sizes.size:
        if sizes.min() >= 0:
            return np.flatnonzero(np.bincount(sizes))
    return np.unique(sizes)


def _plan(det: Detection, window, margin, scale) -> tuple[np.ndarray, np.ndarray]:
    """``window_sizes`` and ``neighbor_peaks`` (same arrays), in one numba call
    (``_cut_kernels.window_plan``) for integer peaks and boxes."""
    auto = window == "auto"
    if not auto:
        window_sizes(det, window)  # the check of a fixed window
    px, py, bbox = det.peak_x, det.peak_y, det.bbox
    if not (
        all(type(a) is np.ndarray and a.dtype == np.int64 for a in (px, py, bbox))
        and px.ndim == 1
        and px.shape == py.shape
        and bbox.shape == (px.size, 4)
        and type(margin) is int
        and isinstance(scale, (int, float))
    ):
        sizes = window_sizes(det, window, margin, scale)
        return sizes, neighbor_peaks(det, sizes)
    w, h = (np.ascontiguousarray(bbox[:, c]) for c in (2, 3))
    px, py = np.ascontiguousarray(px), np.ascontiguousarray(py)
    fixed = 0 if auto else int(window)
    sizes, table, ties = kernels().window_plan(w, h, px, py, auto, fixed, float(scale), margin)
    if ties:  # neighbours at equal distances: the k-d tree's order decides
        return sizes, _neighbor_peaks_tree(det, sizes)
    return sizes, table


def _fast(img, det, background, bad, hot) -> bool:
    """Whether :func:`_cut_numba` takes these inputs (the dtypes detection gives)."""
    shape = np.shape(img)

    def plane(a, kinds):  # the kernels flatten their planes: C order only
        return (
            isinstance(a, np.ndarray)
            and a.shape == shape
            and a.dtype.kind in kinds
            and a.flags.c_contiguous
        )

    lvl = background.level
    return (
        isinstance(img, np.ndarray)
        and img.ndim == 2
        and img.dtype == np.float64
        and img.flags.c_contiguous
        and (bad is None or plane(bad, "b"))
        and (hot is None or plane(hot, "b"))
        and plane(det.labels, "iu")
        and all(np.asarray(a).dtype == np.int64 for a in (det.label, det.peak_x, det.peak_y))
        and np.asarray(det.flag).dtype == np.int64
        and (np.ndim(lvl) == 0 or (plane(lvl, "f") and np.asarray(lvl).itemsize >= 4))
    )


def _cut_numba(img, det, background, bad, n, idx, lvl_peak, rms_peak, saturation, **kw):
    """One size class of windows in one numba pass (``_cut_kernels.cut_windows``);
    the same batch as :func:`_cut_numpy`."""
    half = n // 2
    y0 = det.peak_y[idx] - half
    x0 = det.peak_x[idx] - half
    m = idx.size
    data = np.empty((m, n, n))
    mask = np.empty((m, n, n), bool)
    foot = np.empty((m, n, n), bool)
    oth = np.empty((m, n, n), bool)
    flag = det.flag[idx]  # a new array: the kernel ORs the window's bits in
    mesh = np.ndim(background.level) != 0
    lp = np.asarray(lvl_peak[idx], dtype=np.float64)
    hot = kw["hot"]
    kernels().cut_windows(
        img,
        _NO_PLANE if bad is None else bad,
        bad is not None,
        _NO_PLANE if hot is None else hot,
        hot is not None,
        det.labels,
        background.level if mesh else _NO_LEVEL,
        mesh,
        lp,
        y0,
        x0,
        det.label[idx],
        float(saturation),
        data,
        mask,
        foot,
        oth,
        flag,
    )
    return SpotBatch.trusted(
        data=data,
        x0=x0,
        y0=y0,
        mask=mask,
        background=lp,
        noise=np.asarray(rms_peak[idx], dtype=np.float64),
        peak=np.asarray(det.peak[idx], dtype=np.float64),
        npix=np.asarray(det.npix[idx], dtype=np.int64),
        flag=flag,
        saturation=saturation,
        camera=kw["camera"],
        footprint=foot,
        others=oth,
        neighbors=kw["neighbors"],
    )


#: stand-ins for an absent bad/hot plane or mesh level (the kernel neither reads nor
#: writes them; writeable, or numba would compile a read-only variant)
_NO_PLANE = np.zeros((1, 1), bool)
_NO_LEVEL = np.zeros((1, 1))


def _cut_numpy(img, det, background, bad, n, idx, lvl_peak, rms_peak, saturation, **kw):
    """One size class of windows by numpy fancy indexing (any input dtypes)."""
    hot = kw["hot"]
    h, w = img.shape
    half = n // 2
    y0 = det.peak_y[idx] - half
    x0 = det.peak_x[idx] - half
    rows = y0[:, None] + np.arange(n)
    cols = x0[:, None] + np.arange(n)
    in_r = (rows >= 0) & (rows < h)
    in_c = (cols >= 0) & (cols < w)
    rr = np.clip(rows, 0, h - 1)[:, :, None]
    cc = np.clip(cols, 0, w - 1)[:, None, :]
    inside = in_r[:, :, None] & in_c[:, None, :]
    raw = img[rr, cc]
    data = raw.astype(np.float64, copy=False)
    good = inside & np.isfinite(raw)  # valid pixels, looked up in the windows only
    if bad is not None:
        good &= ~bad[rr, cc]
    if np.ndim(background.level):
        data = data - background.level[rr, cc] + lvl_peak[idx, None, None]
    lab = det.labels[rr, cc]
    own = det.label[idx][:, None, None]
    footprint = inside & (lab == own)
    others = inside & (lab != 0) & (lab != own)
    flag = det.flag[idx].copy()
    flag |= np.where((~inside).any(axis=(1, 2)), int(Flag.CLIPPED), 0)
    if hot is not None:
        hw = inside & hot[rr, cc]
        flag |= np.where(hw.any(axis=(1, 2)), int(Flag.BAD_PIXEL), 0)
        user_bad = inside & ~good & ~hw
    else:
        user_bad = inside & ~good
    flag |= np.where(user_bad.any(axis=(1, 2)), int(Flag.MASKED), 0)
    flag |= np.where(others.any(axis=(1, 2)), int(Flag.NEIGHBOR), 0)
    flag |= np.where((good & (raw >= saturation)).any(axis=(1, 2)), int(Flag.SATURATED), 0)
    return SpotBatch(
        data=np.where(good, data, 0.0),
        x0=x0,
        y0=y0,
        mask=good,
        background=lvl_peak[idx],
        noise=rms_peak[idx],
        peak=det.peak[idx],
        npix=det.npix[idx],
        flag=flag,
        saturation=saturation,
        camera=kw["camera"],
        footprint=footprint,
        others=others,
        neighbors=kw["neighbors"],
    )


def neighbor_peaks(det: Detection, sizes: np.ndarray) -> np.ndarray:
    """(n, K, 2) cutout (x, y) of the other objects' peak pixels inside each spot's
    window (side ``sizes``, centred on its peak), NaN-padded; K >= 1, sorted by distance.

    Neighbours of one spot at the same distance keep the order of the k-d tree's pair
    list (:func:`_neighbor_peaks_tree`); without such ties the pairs come from a
    direct scan (numba), the same result."""
    n = det.n
    if n < 2:
        return np.full((n, 1, 2), np.nan)
    pk = _peaks(det)
    half = sizes // 2
    if pk is None or np.asarray(half).dtype.kind not in "iu":
        return _neighbor_peaks_tree(det, sizes)
    i, j = kernels().window_pairs(*pk, np.ascontiguousarray(half, dtype=np.int64))
    if i.size == 0:
        return np.full((n, 1, 2), np.nan)
    pts = np.c_[det.peak_x, det.peak_y].astype(np.float64)
    dist = np.hypot(*(pts[j] - pts[i]).T)
    order = np.lexsort((dist, i))
    i, j, dist = i[order], j[order], dist[order]
    if ((i[1:] == i[:-1]) & (dist[1:] == dist[:-1])).any():
        return _neighbor_peaks_tree(det, sizes)  # ties: the tree's order decides
    return _neighbor_table(det, pts, half, i, j)


def _neighbor_table(det: Detection, pts, half, i, j) -> np.ndarray:
    """The (n, K, 2) table of :func:`neighbor_peaks` from its pairs sorted by (i, distance)."""
    n = det.n
    start = np.searchsorted(i, np.arange(n))
    rank = np.arange(i.size) - start[i]
    K = int(rank.max()) + 1
    out = np.full((n, K, 2), np.nan)
    x0 = det.peak_x - half
    y0 = det.peak_y - half
    out[i, rank, 0] = pts[j, 0] - x0[i]
    out[i, rank, 1] = pts[j, 1] - y0[i]
    return out


def _neighbor_peaks_tree(det: Detection, sizes: np.ndarray) -> np.ndarray:
    """:func:`neighbor_peaks` through a k-d tree's pair list (the reference)."""
    from scipy.spatial import cKDTree

    n = det.n
    pts = np.c_[det.peak_x, det.peak_y].astype(np.float64)
    half = sizes // 2
    pairs = cKDTree(pts).query_pairs(float(half.max()), p=np.inf, output_type="ndarray")
    if pairs.size == 0:
        return np.full((n, 1, 2), np.nan)
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    d = np.abs(pts[j] - pts[i])
    inwin = (d <= half[i][:, None]).all(axis=1)
    i, j = i[inwin], j[inwin]
    if i.size == 0:
        return np.full((n, 1, 2), np.nan)
    dist = np.hypot(*(pts[j] - pts[i]).T)
    order = np.lexsort((dist, i))
    return _neighbor_table(det, pts, half, i[order], j[order])
