"""Background level and noise of a frame.

``global``: one sigma-clipped median over the frame with a MAD-based sigma
(σ = 1.4826·MAD, 3σ clipping until stable, at most 10 rounds), computed on an
evenly strided subsample of at most 2¹⁵ finite pixels for speed (the
statistical error of the MAD σ is then about 0.5%).

``mesh``: a local map like SExtractor/SEP: clipped statistics (see
``_box_stats``) in boxes of ``box`` px, a ``filter``×``filter`` median filter over the mesh, then
bicubic interpolation back to full resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_SAMPLES = 1 << 15


@dataclass
class Background:
    level: np.ndarray | float  #: scalar (global) or (H, W) map (mesh), ADU
    rms: np.ndarray | float  #: scalar or (H, W) map, ADU
    mode: str
    global_level: float  #: scalar summary: median of the level
    global_rms: float  #: scalar summary: median of the rms

    def at(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Level and rms at integer pixel positions."""
        if np.ndim(self.level) == 0:
            n = np.shape(rows)
            return np.full(n, float(self.level)), np.full(n, float(self.rms))
        return self.level[rows, cols], self.rms[rows, cols]


def clipped_stats(
    values: np.ndarray, nsigma: float = 3.0, max_iter: int = 5
) -> tuple[float, float]:
    """Sigma-clipped median and MAD-based sigma of a 1-D array of finite values.

    Clips at ``nsigma`` about the median until the median and sigma move by
    less than 1e-3 sigma, or ``max_iter`` rounds.
    """
    v = values
    med, sig = np.nan, np.nan
    for _ in range(max_iter):
        if v.size == 0:
            break
        new_med = float(np.median(v))
        new_sig = 1.4826 * float(np.median(np.abs(v - new_med)))
        if new_sig == 0:
            # Quantised, nearly constant data: fall back to the standard deviation.
            new_sig = float(np.std(v))
        converged = abs(new_med - med) < 1e-3 * new_sig and abs(new_sig - sig) < 1e-3 * new_sig
        med, sig = new_med, new_sig
        if converged or sig == 0:
            break
        v = v[np.abs(v - med) <= nsigma * sig]
    return med, sig


def _subsample(img: np.ndarray, bad: np.ndarray | None) -> np.ndarray:
    step = max(1, int(np.ceil(np.sqrt(img.size / MAX_SAMPLES))))
    sub = img[::step, ::step]
    ok = np.isfinite(sub)
    if bad is not None:
        ok &= ~bad[::step, ::step]
    return sub[ok]


def _box_stats(img: np.ndarray, bad: np.ndarray | None, box: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-box level and sigma, vectorised over all boxes.

    Start from the median and MAD of each box, then three rounds of 3σ clipping
    with the clipped mean and standard deviation (masked sums, no per-box
    medians). σ is corrected for the 3σ truncation (÷0.9866). Boxes of 32 px or
    more (even) are sampled every second pixel in each direction.
    """
    h, w = img.shape
    ny, nx = -(-h // box), -(-w // box)
    step = 2 if box >= 32 and box % 2 == 0 else 1
    b = box // step
    sub = img[::step, ::step]
    valid = np.isfinite(sub) if bad is None else np.isfinite(sub) & ~bad[::step, ::step]
    pad = np.full((ny * b, nx * b), np.nan)
    sh, sw = sub.shape
    pad[:sh, :sw] = np.where(valid, sub, np.nan)
    cells = pad.reshape(ny, b, nx, b).transpose(0, 2, 1, 3).reshape(ny, nx, b * b)
    finite = np.isfinite(cells)
    if finite.all():
        med = np.median(cells, axis=2)
        sig = 1.4826 * np.median(np.abs(cells - med[..., None]), axis=2)
    else:
        med = np.nanmedian(cells, axis=2)
        sig = 1.4826 * np.nanmedian(np.abs(cells - med[..., None]), axis=2)
    vals = np.where(finite, cells, 0.0)
    level = med
    for _ in range(3):
        keep = finite & (np.abs(vals - level[..., None]) <= 3.0 * sig[..., None])
        cnt = keep.sum(axis=2)
        mean = (vals * keep).sum(axis=2) / np.maximum(cnt, 1)
        var = ((vals - mean[..., None]) ** 2 * keep).sum(axis=2) / np.maximum(cnt - 1, 1)
        ok = cnt > 2
        level = np.where(ok, mean, level)
        sig = np.where(ok, np.sqrt(var) / 0.9866, sig)
    return level, sig


def estimate_background(
    img: np.ndarray,
    bad: np.ndarray | None = None,
    mode: str = "global",
    box: int = 64,
    filter_size: int = 3,
) -> Background:
    """Background level and noise (see module docstring). Raises ValueError on
    a frame with no usable pixels."""
    if mode == "global":
        vals = _subsample(img, bad)
        if vals.size == 0:
            raise ValueError("frame has no finite pixels")
        med, sig = clipped_stats(vals)
        return Background(med, sig, "global", med, sig)
    if mode != "mesh":
        raise ValueError(f"background mode must be 'global' or 'mesh', got '{mode}'")
    from scipy.ndimage import median_filter

    if box < 4:
        raise ValueError(f"background box size must be at least 4 px, got {box}")
    import warnings

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        med, sig = _box_stats(img, bad, box)
    if not np.isfinite(med).any():
        raise ValueError("frame has no finite pixels")
    # Empty boxes take the global value, then the mesh is median-filtered (SExtractor BACK_FILTERSIZE).
    gmed, gsig = np.nanmedian(med), np.nanmedian(sig)
    med = np.where(np.isfinite(med), med, gmed)
    sig = np.where(np.isfinite(sig), sig, gsig)
    if filter_size > 1:
        med = median_filter(med, size=filter_size, mode="nearest")
        sig = median_filter(sig, size=filter_size, mode="nearest")
    h, w = img.shape
    # Interpolate box centres to pixels: bicubic on the mesh, box centres aligned.
    level = _upsample(med, (h, w), box)
    rms = _upsample(sig, (h, w), box)
    return Background(level, rms, "mesh", float(gmed), float(gsig))


def _upsample(mesh: np.ndarray, shape, box: int) -> np.ndarray:
    """Bicubic interpolation of a mesh whose node (j, i) sits at the centre of
    box (j, i), i.e. pixel ((j + 0.5)·box - 0.5, (i + 0.5)·box - 0.5).

    ``cv2.resize`` by an integer factor maps destination pixel d to source
    coordinate (d + 0.5)/box - 0.5, which is exactly that alignment; edges
    replicate the outermost nodes."""
    import cv2

    h, w = shape
    ny, nx = mesh.shape
    full = cv2.resize(mesh.astype(np.float64), (nx * box, ny * box), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(full[:h, :w])
