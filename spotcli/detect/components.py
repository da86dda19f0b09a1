"""Thresholding and OpenCV connected components (8-connected)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spotcli.detect.background import Background
from spotcli.flags import Flag

#: SExtractor's default.conv: 3x3 "all-ground" kernel, FWHM = 2 px, normalised.
SEXTRACTOR_KERNEL = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], dtype=np.float64) / 16.0


@dataclass
class Detection:
    """Connected components of one frame, one entry per kept component."""

    labels: np.ndarray  #: (H, W) int32 label image (0 = background, kept and dropped components)
    label: np.ndarray  #: (n,) label id of each kept component
    peak_x: np.ndarray  #: (n,) column of the brightest pixel
    peak_y: np.ndarray  #: (n,) row of the brightest pixel
    peak: np.ndarray  #: (n,) brightest pixel value (ADU, background included)
    npix: np.ndarray  #: (n,) component area in pixels
    bbox: np.ndarray  #: (n, 4) x, y, width, height (OpenCV stats order)
    flux: np.ndarray  #: (n,) background-subtracted sum over the component (ADU)
    flag: np.ndarray  #: (n,) Flag.BORDER where the component touches the frame edge
    threshold: float  #: threshold used, ADU above background (scalar summary)

    @property
    def n(self) -> int:
        return self.label.size


def detect(
    img: np.ndarray,
    background: Background,
    bad: np.ndarray | None = None,
    threshold: float = 5.0,
    threshold_adu: float | None = None,
    smooth: bool = False,
    min_area: int = 5,
    max_area: int | None = None,
) -> Detection:
    """Pixels above ``background + threshold·rms`` (or ``+ threshold_adu``),
    optionally after SExtractor's 3x3 smoothing, grouped by
    ``cv2.connectedComponentsWithStats`` (8-connected) and filtered by area."""
    import cv2

    h, w = img.shape
    img = np.asarray(img, dtype=np.float64)
    level, rms = background.level, background.rms
    t = threshold_adu if threshold_adu is not None else threshold * rms
    if smooth:
        sub = img - level
        valid = np.isfinite(sub) if bad is None else np.isfinite(sub) & ~bad
        sub[~valid] = 0.0
        det = cv2.filter2D(sub, cv2.CV_64F, SEXTRACTOR_KERNEL, borderType=cv2.BORDER_REFLECT)
        above = det > t
    else:
        # NaN compares False, so invalid pixels never pass the threshold.
        above = img > level + t
    if bad is not None:
        above &= ~bad
    binary = above.view(np.uint8)
    nlab, labels, stats, _ = cv2.connectedComponentsWithStats(
        binary, connectivity=8, ltype=cv2.CV_32S
    )
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = area >= min_area
    if max_area is not None:
        keep &= area <= max_area
    ids = np.nonzero(keep)[0] + 1
    # Brightest pixel of each component: sort the labelled pixels by (label, -value).
    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    vals = img[rows, cols] - (level if np.ndim(level) == 0 else level[rows, cols])
    order = np.lexsort((-vals, lab))
    first = np.searchsorted(lab[order], np.arange(1, nlab))
    pr = np.zeros(nlab, dtype=np.int64)
    pc = np.zeros(nlab, dtype=np.int64)
    if nlab > 1 and rows.size:
        pr[1:] = rows[order][first]
        pc[1:] = cols[order][first]
    flux = np.bincount(lab, weights=vals, minlength=nlab)
    bbox = stats[ids, :4].astype(np.int64)
    border = (bbox[:, 0] == 0) | (bbox[:, 1] == 0) | (bbox[:, 0] + bbox[:, 2] == w)
    border |= bbox[:, 1] + bbox[:, 3] == h
    return Detection(
        labels=labels,
        label=ids,
        peak_x=pc[ids],
        peak_y=pr[ids],
        peak=img[pr[ids], pc[ids]],
        npix=area[ids - 1].astype(np.int64),
        bbox=bbox,
        flux=flux[ids],
        flag=np.where(border, int(Flag.BORDER), 0).astype(np.int64),
        threshold=float(t) if np.ndim(t) == 0 else threshold * background.global_rms,
    )
