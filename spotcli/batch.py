"""The batch of spot cutouts: the only input a centroid algorithm sees.

A :class:`SpotBatch` holds ``n`` cutouts of equal shape ``(h, w)`` with their
integer origins in the full frame. Pixel ``(r, c)`` of cutout ``k`` is frame
pixel ``(y0[k] + r, x0[k] + c)``; with the package convention (0-based, pixel
centres on integers) the frame coordinate of that pixel centre is
``x = x0[k] + c``, ``y = y0[k] + r``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Camera model: ADU = electrons / gain + offset, read noise in electrons."""

    gain: float = 1.0  #: electrons per ADU
    read_noise: float = 0.0  #: electrons RMS
    offset: float = 0.0  #: ADU bias level already present in the data

    def variance_adu(self, adu: np.ndarray) -> np.ndarray:
        """Per-pixel variance in ADU^2 for Poisson plus read noise."""
        e = np.clip((adu - self.offset) * self.gain, 0.0, None)
        return (e + self.read_noise**2) / self.gain**2


@dataclass
class SpotBatch:
    """``n`` spot cutouts plus what detection knows about each.

    ``data`` is in ADU after dark/flat correction, background *not* subtracted;
    ``background`` and ``noise`` are detection's per-spot estimates (ADU). Pixels
    with ``mask == False`` (outside the frame, bad pixels, NaN) hold 0 and must
    be ignored by every method.
    """

    data: np.ndarray  #: (n, h, w) float64
    x0: np.ndarray  #: (n,) int, frame column of cutout column 0
    y0: np.ndarray  #: (n,) int, frame row of cutout row 0
    mask: np.ndarray  #: (n, h, w) bool, True = valid pixel
    background: np.ndarray  #: (n,) float, local background level (ADU)
    noise: np.ndarray  #: (n,) float, background noise sigma (ADU)
    peak: np.ndarray  #: (n,) float, peak pixel value (ADU, background included)
    npix: np.ndarray  #: (n,) int, pixels in the detected component
    flag: np.ndarray  #: (n,) int, detection flags (see spotcli.flags.Flag)
    saturation: float = np.inf  #: saturation level (ADU); pixels >= this are saturated
    camera: Camera = field(default_factory=Camera)
    #: optional (n, h, w) bool: pixels of the spot's own detected footprint (above threshold)
    footprint: np.ndarray | None = None
    #: optional (n, h, w) bool: pixels that belong to *other* detected spots (neighbours,
    #: deblended siblings); moment methods exclude them, joint fits model them
    others: np.ndarray | None = None
    #: optional (n, K, 2) float: cutout (x, y) of the neighbours' peaks inside the window,
    #: NaN-padded; joint fits (gf, mle) start a component at each
    neighbors: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.data, dtype=np.float64)
        if d.ndim != 3:
            raise ValueError(f"data must be (n, h, w), got shape {d.shape}")
        self.data = d
        n = d.shape[0]
        self.mask = np.broadcast_to(np.asarray(self.mask, dtype=bool), d.shape).copy()
        self.data = np.where(self.mask & np.isfinite(d), d, 0.0)
        self.mask &= np.isfinite(d)

        def vec(v, dtype):
            return np.broadcast_to(np.asarray(v, dtype=dtype), (n,)).copy()

        self.x0 = vec(self.x0, np.int64)
        self.y0 = vec(self.y0, np.int64)
        self.background = vec(self.background, np.float64)
        self.noise = vec(self.noise, np.float64)
        self.peak = vec(self.peak, np.float64)
        self.npix = vec(self.npix, np.int64)
        self.flag = vec(self.flag, np.int64)
        for name in ("footprint", "others"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, np.broadcast_to(np.asarray(v, dtype=bool), d.shape).copy())
        if self.neighbors is not None:
            nb = np.asarray(self.neighbors, dtype=np.float64)
            if nb.ndim != 3 or nb.shape[0] != n or nb.shape[2] != 2:
                raise ValueError(f"neighbors must be (n, K, 2), got shape {nb.shape}")
            self.neighbors = nb

    @classmethod
    def trusted(cls, **fields) -> SpotBatch:
        """A batch from arrays already in the form ``__post_init__`` gives them, without
        its checks and copies (detection's cutouts: fresh C-contiguous arrays of the
        final dtypes, ``data`` finite and 0 off ``mask``). Every field must be given."""
        b = object.__new__(cls)
        b.__dict__.update(fields)
        return b

    @property
    def n(self) -> int:
        return self.data.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape[1], self.data.shape[2]

    def __len__(self) -> int:
        return self.n

    def saturated(self) -> np.ndarray:
        """(n, h, w) bool: valid pixels at or above the saturation level."""
        return self.mask & (self.data >= self.saturation)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Local pixel-centre coordinates ``(xx, yy)`` of shape (h, w)."""
        h, w = self.shape
        yy, xx = np.mgrid[0:h, 0:w]
        return xx.astype(np.float64), yy.astype(np.float64)

    def subtracted(self) -> np.ndarray:
        """Background-subtracted data, 0 on invalid pixels."""
        return np.where(self.mask, self.data - self.background[:, None, None], 0.0)

    def take(self, idx) -> SpotBatch:
        """A sub-batch (index array or boolean mask)."""
        return SpotBatch(
            data=self.data[idx],
            x0=self.x0[idx],
            y0=self.y0[idx],
            mask=self.mask[idx],
            background=self.background[idx],
            noise=self.noise[idx],
            peak=self.peak[idx],
            npix=self.npix[idx],
            flag=self.flag[idx],
            saturation=self.saturation,
            camera=self.camera,
            footprint=None if self.footprint is None else self.footprint[idx],
            others=None if self.others is None else self.others[idx],
            neighbors=None if self.neighbors is None else self.neighbors[idx],
        )


def from_cutouts(
    data,
    x0=0,
    y0=0,
    mask=True,
    background=0.0,
    noise=None,
    saturation: float = np.inf,
    camera: Camera | None = None,
) -> SpotBatch:
    """Build a batch from bare cutouts (tests, simulations, scripting).

    ``noise`` defaults to a MAD estimate over each cutout's outer ring of pixels.
    """
    d = np.asarray(data, dtype=np.float64)
    if d.ndim == 2:
        d = d[None]
    m = np.broadcast_to(np.asarray(mask, dtype=bool), d.shape) & np.isfinite(d)
    n, npx = d.shape[0], d.shape[1] * d.shape[2]
    if noise is None:
        ring = np.ones(d.shape[1:], dtype=bool)
        ring[1:-1, 1:-1] = False
        vals = np.where(m & ring, d, np.nan).reshape(n, npx)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rings
            med = np.nanmedian(vals, axis=1, keepdims=True) if n else 0.0
            noise = 1.4826 * np.nanmedian(np.abs(vals - med), axis=1) if n else np.empty(0)
        noise = np.nan_to_num(noise, nan=0.0)
    peak = np.where(m, d, -np.inf).reshape(n, npx).max(axis=1, initial=-np.inf)
    return SpotBatch(
        data=d,
        x0=x0,
        y0=y0,
        mask=m,
        background=background,
        noise=noise,
        peak=peak,
        npix=m.reshape(n, npx).sum(axis=1),
        flag=0,
        saturation=saturation,
        camera=camera or Camera(),
    )
