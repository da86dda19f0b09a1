"""Simulator of Gaussian spots on a camera: the source of ground truth.

Spot model (package pixel convention, :mod:`spotcli.model`): a 2-D Gaussian of
total signal ``flux`` electrons centred at ``(x, y)`` with principal widths
``sigma_x``, ``sigma_y`` and the ``sigma_x`` axis at ``theta`` degrees from +x
toward +y; pixel ``(r, c)`` covers ``[c - 0.5, c + 0.5] x [r - 0.5, r + 0.5]``.
``sampling="integrated"`` (default) integrates the Gaussian over each pixel
(error functions when ``theta = 0``; erf along x and Gauss–Legendre quadrature
along y when rotated); ``sampling="point"`` samples the density at the pixel
centre (the variant some papers use). The camera adds a uniform background
(e⁻/px), Poisson shot noise, Gaussian read noise (e⁻), converts to ADU with
``gain`` (e⁻/ADU) and ``offset`` (ADU), then optionally quantises and clips to
``bit_depth`` bits.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spotcli.batch import Camera, SpotBatch, from_cutouts
from spotcli.model import axis_profile, covariance, gauss_pixels, spot_fraction

__all__ = ["axis_profile", "spot_fraction", "expose", "salt_and_pepper", "simulate_batch"]


def expose(expected_e, camera: Camera, rng, shot_noise=True, bit_depth=None) -> np.ndarray:
    """Electrons → ADU with shot noise, read noise, gain, offset, quantisation."""
    e = np.asarray(expected_e, dtype=np.float64)
    if shot_noise:
        e = rng.poisson(np.clip(e, 0, None)).astype(np.float64)
    if camera.read_noise > 0:
        e = e + rng.normal(0.0, camera.read_noise, e.shape)
    adu = e / camera.gain + camera.offset
    if bit_depth:
        adu = np.clip(np.round(adu), 0, 2**bit_depth - 1)
    return adu


def salt_and_pepper(adu: np.ndarray, density: float, full_scale: float, rng) -> np.ndarray:
    """Set a fraction ``density`` of pixels to 0 or ``full_scale`` at random (paper 000 §III-C)."""
    if density <= 0:
        return adu
    out = adu.copy()
    hit = rng.random(out.shape) < density
    out[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0.0, full_scale)
    return out


@dataclass
class Truth:
    x: np.ndarray  #: frame x of each spot
    y: np.ndarray
    flux: np.ndarray  #: electrons
    sigma_x: np.ndarray
    sigma_y: np.ndarray
    #: deg, angle of the sigma_x axis from +x toward +y
    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))


def simulate_batch(
    n: int,
    shape=(11, 11),
    *,
    sigma=1.0,
    sigma_y=None,
    theta=0.0,
    flux=1e4,
    background=0.0,
    camera: Camera | None = None,
    shot_noise=True,
    bit_depth=None,
    sampling="integrated",
    salt_pepper=0.0,
    offset_range=0.5,
    x=None,
    y=None,
    seed=None,
    rng=None,
) -> tuple[SpotBatch, Truth]:
    """``n`` independent cutouts with one spot each, for Monte Carlo.

    Centres default to the cutout centre plus a uniform offset in
    ``[-offset_range, offset_range)``. ``flux`` and ``background`` are in
    electrons; the batch's ``background`` is the true level in ADU, ``noise``
    the true background noise in ADU, ``saturation`` the ADC full scale.
    ``theta`` (deg) rotates the ``sigma`` axis from +x toward +y.
    """
    camera = camera or Camera()
    rng = rng if rng is not None else np.random.default_rng(seed)
    h, w = shape
    if x is None:
        x = (w - 1) / 2 + rng.uniform(-offset_range, offset_range, n)
    if y is None:
        y = (h - 1) / 2 + rng.uniform(-offset_range, offset_range, n)
    x = np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy()
    y = np.broadcast_to(np.asarray(y, dtype=np.float64), (n,)).copy()
    sx = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (n,)).copy()
    sy = sx.copy() if sigma_y is None else np.broadcast_to(np.asarray(sigma_y, float), (n,)).copy()
    th = np.broadcast_to(np.asarray(theta, dtype=np.float64), (n,)).copy()
    f = np.broadcast_to(np.asarray(flux, dtype=np.float64), (n,)).copy()
    expected = f[:, None, None] * spot_fraction(x, y, sx, sy, shape, sampling, th) + background
    adu = expose(expected, camera, rng, shot_noise, bit_depth)
    full = 2.0**bit_depth - 1 if bit_depth else np.inf
    adu = salt_and_pepper(adu, salt_pepper, full if bit_depth else adu.max(), rng)
    bg_adu = background / camera.gain + camera.offset
    noise = np.sqrt((background if shot_noise else 0.0) + camera.read_noise**2) / camera.gain
    batch = from_cutouts(adu, background=bg_adu, noise=noise, saturation=full, camera=camera)
    return batch, Truth(x, y, f, sx, sy, th)


def render_frame(
    shape, x, y, sigma_x, sigma_y, flux, background=0.0, sampling="integrated", theta=0.0
):
    """Expected electrons of a full frame with several spots (no noise).

    Axis-aligned spots: the separable model ``frame = Ey.T @ (flux · Ex)``, one
    matrix product. Rotated spots (``theta`` ≠ 0, deg): each is rendered in a
    box of ±(8σ_max + 1) px around it (holding all but ~1e-15 of its flux) and
    the boxes are added into the frame.
    """
    h, w = shape
    x, y, sx, sy, f, th = np.broadcast_arrays(
        *(
            np.atleast_1d(np.asarray(v, dtype=np.float64))
            for v in (x, y, sigma_x, sigma_y, flux, theta)
        )
    )
    rot = (th % 180.0) != 0.0
    frame = np.zeros((h, w))
    if (~rot).any():
        i = np.flatnonzero(~rot)
        ex = axis_profile(x[i], sx[i], w, sampling) * f[i, None]
        ey = axis_profile(y[i], sy[i], h, sampling)
        frame += ey.T @ ex
    if rot.any():
        i = np.flatnonzero(rot)
        half = int(np.ceil(8.0 * max(sx[i].max(), sy[i].max()))) + 1
        c0 = np.round(x[i]).astype(np.int64) - half
        r0 = np.round(y[i]).astype(np.int64) - half
        side = 2 * half + 1
        cxx, cyy, cxy = covariance(sx[i], sy[i], th[i])
        boxes = f[i, None, None] * gauss_pixels(
            x[i] - c0, y[i] - r0, cxx, cyy, cxy, (side, side), sampling
        )
        rr = r0[:, None, None] + np.arange(side)[None, :, None]
        cc = c0[:, None, None] + np.arange(side)[None, None, :]
        rr, cc = np.broadcast_arrays(rr, cc)
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        np.add.at(frame, (rr[inside], cc[inside]), boxes[inside])
    return frame + background


def place_spots(n, shape, min_sep, margin, rng, max_tries=10000) -> tuple[np.ndarray, np.ndarray]:
    """Random positions at least ``min_sep`` px apart and ``margin`` px from the border."""
    h, w = shape
    if min(w, h) - 1 - 2 * margin < 0:
        from spotcli.errors import ParameterError

        side = int(2 * margin + 1)
        raise ParameterError(
            "size",
            f"cannot place spots in a {w:g}x{h:g} frame: spots stay {margin:g} px from the border,"
            f" so the frame must be at least {side}x{side}",
        )
    xs: list[float] = []
    ys: list[float] = []
    tries = 0
    while len(xs) < n and tries < max_tries:
        tries += 1
        cx = rng.uniform(margin, w - 1 - margin)
        cy = rng.uniform(margin, h - 1 - margin)
        if all((cx - a) ** 2 + (cy - b) ** 2 >= min_sep**2 for a, b in zip(xs, ys, strict=True)):
            xs.append(cx)
            ys.append(cy)
    if len(xs) < n:
        from spotcli.errors import ParameterError

        raise ParameterError(
            "spots",
            f"could not place {n} spots {min_sep:g} px apart in a {w:g}x{h:g} frame"
            f" ({len(xs)} fit); lower --spots or --min-sep, or use a larger --size",
        )
    return np.array(xs), np.array(ys)


def sweep_offsets(frames: int, step_x: float, step_y: float, per_position: int):
    """Commanded offset of each frame of a sweep: position ``p = frame // K``
    moves by ``p·step`` px. Returns (position, dx, dy) arrays."""
    if per_position < 1:
        raise ValueError(f"frames per position must be >= 1, got {per_position}")
    pos = np.arange(frames) // per_position
    return pos, pos * step_x, pos * step_y


#: most pixels one simulated frame may have (8192 x 8192: ~0.5 GiB per float64 plane)
MAX_PIXELS = 8192 * 8192
#: most pixels a --cube stack may hold in memory (all frames are stacked first)
MAX_CUBE_PIXELS = 2**28
#: most frames / spots per frame / truth rows (frames x spots) of one call
MAX_FRAMES, MAX_SPOTS, MAX_TRUTH_ROWS = 10**6, 10**5, 10**8
#: largest flux / peak / background in e- (numpy's Poisson draw needs lam < ~9e18)
MAX_SIGNAL = 1e15


def check_shape(shape, frames: int = 1, cube: bool = False, name: str = "shape") -> None:
    """Refuse a frame (or cube) too large to render in memory, before anything is
    allocated or written (:class:`ParameterError` naming ``name``)."""
    from spotcli.errors import ParameterError

    h, w = (int(v) for v in shape)
    if h < 1 or w < 1:
        raise ParameterError(name, f"must be positive, got {w}x{h}")
    if h * w > MAX_PIXELS:
        raise ParameterError(
            name,
            f"{w}x{h} is {h * w:.3g} pixels per frame, more than the {MAX_PIXELS} (8192x8192)"
            " that simulate renders in memory",
        )
    if cube and frames * h * w > MAX_CUBE_PIXELS:
        raise ParameterError(
            name,
            f"{frames} frames of {w}x{h} make a {frames * h * w:.3g}-pixel cube, more than the"
            f" {MAX_CUBE_PIXELS} that fit in memory; write one file per frame (no --cube)",
        )


def _check_args(values: dict) -> None:
    """Every numeric argument of :func:`simulate_sequence` finite and in range
    (NaN would reach the Poisson draw as 'lam value too large')."""
    from spotcli.validate import Bounds, coerce

    pos, nonneg, anyf = Bounds(low=0, low_open=True), Bounds(low=0), Bounds()
    signal = Bounds(low=0, high=MAX_SIGNAL, nullable=True)  # below numpy's Poisson limit
    rules = {
        "min_sep": nonneg,
        "sigma_x": pos,
        "sigma_y": Bounds(low=0, low_open=True, nullable=True),
        "theta": anyf,
        "flux": signal,
        "peak": signal,
        "background": signal,
        "salt_pepper": Bounds(low=0, high=1),
        "step_x": anyf,
        "step_y": anyf,
        "margin": nonneg,
    }
    for key, bounds in rules.items():
        coerce(key, values[key], float, bounds)
    for key, high in (("frames", MAX_FRAMES), ("spots", MAX_SPOTS), ("frames_per_position", None)):
        coerce(key, values[key], int, Bounds(low=1, high=high))
    if values["frames"] * values["spots"] > MAX_TRUTH_ROWS:
        from spotcli.errors import ParameterError

        raise ParameterError(
            "frames",
            f"{values['frames']} frames x {values['spots']} spots is more than the"
            f" {MAX_TRUTH_ROWS:.0e} truth rows simulate keeps in memory",
        )
    cam = values["camera"]
    coerce("gain", cam.gain, float, pos)
    coerce("read_noise", cam.read_noise, float, nonneg)
    coerce("offset", cam.offset, float, anyf)
    if values["start"] is not None:
        for v in values["start"]:
            coerce("start", v, float, anyf)


def simulate_sequence(
    outdir,
    *,
    frames: int = 10,
    shape=(256, 256),
    spots: int = 10,
    min_sep: float = 15.0,
    sigma_x: float = 1.2,
    sigma_y: float | None = None,
    theta: float = 0.0,
    flux: float | None = 2e4,
    peak: float | None = None,
    background: float = 100.0,
    camera: Camera | None = None,
    shot_noise: bool = True,
    bit_depth: int | None = 16,
    salt_pepper: float = 0.0,
    sampling: str = "integrated",
    fmt: str = "fits",
    cube: bool = False,
    seed: int | None = 0,
    step_x: float = 0.0,
    step_y: float = 0.0,
    frames_per_position: int = 1,
    start: tuple[float, float] | None = None,
    margin: float = 8.0,
) -> dict:
    """Write a frame sequence plus ``truth.csv`` (and ``positions.csv`` for a
    sweep) into ``outdir``. Spot positions are drawn once (a static scene); a
    sweep (``step_x``/``step_y`` ≠ 0) moves every spot by the commanded offset
    of its position. Deterministic for a given ``seed``. ``flux`` is the total
    signal in electrons; alternatively ``peak`` is the Gaussian amplitude in
    electrons (flux = 2π·σx·σy·peak); ``theta`` (deg) rotates the ``sigma_x``
    axis from +x toward +y. Returns a summary dict.
    """
    import os

    import pandas as pd

    from spotcli.io import atomic_write_csv, write_frames

    camera = camera or Camera()
    _check_args(locals())
    check_shape(shape, frames, cube)
    sy = sigma_x if sigma_y is None else sigma_y
    if peak is not None:
        flux = 2 * np.pi * sigma_x * sy * peak
        if not flux <= MAX_SIGNAL:
            from spotcli.errors import ParameterError

            raise ParameterError("peak", f"gives a flux of {flux:.3g} e-, more than {MAX_SIGNAL:g}")
    if flux is None or flux < 0:
        raise ValueError("give a non-negative --flux or --peak")
    rng = np.random.default_rng(seed)
    h, w = shape
    pos, dx, dy = sweep_offsets(frames, step_x, step_y, frames_per_position)
    travel_x, travel_y = abs(dx[-1]), abs(dy[-1])
    if start is not None:
        bx, by = np.array([start[0]]), np.array([start[1]])
        if spots != 1:
            raise ValueError("--start places one spot; use --spots 1")
    else:
        if travel_x > w - 2 * margin or travel_y > h - 2 * margin:
            raise ValueError(
                f"sweep travel ({travel_x:g}, {travel_y:g}) px does not fit a {w}x{h} frame"
            )
        bx, by = place_spots(spots, (h - travel_y, w - travel_x), min_sep, margin, rng)
        bx = bx + (np.minimum(dx.min(), 0) * -1)
        by = by + (np.minimum(dy.min(), 0) * -1)
    _write(outdir, os.makedirs, outdir, exist_ok=True)
    full = 2.0**bit_depth - 1 if bit_depth else np.inf
    dtype = np.uint8 if bit_depth and bit_depth <= 8 else np.uint16 if bit_depth else np.float32
    ext = {"fits": "fits", "tiff": "tif"}[fmt]
    stack = []
    files = []
    for f in range(frames):
        x = bx + dx[f]
        y = by + dy[f]
        expected = render_frame(shape, x, y, sigma_x, sy, flux, background, sampling, theta)
        adu = expose(expected, camera, rng, shot_noise, bit_depth)
        adu = salt_and_pepper(adu, salt_pepper, full if bit_depth else float(adu.max()), rng)
        img = adu.astype(dtype)
        if cube:
            stack.append(img)
        else:
            name = os.path.join(outdir, f"frame_{f:05d}.{ext}")
            _write(name, write_frames, name, img, fmt, header=_header(full))
            files.append(name)
    if cube:
        name = os.path.join(outdir, f"frames.{ext}")
        _write(name, write_frames, name, np.stack(stack), fmt, header=_header(full))
        files.append(name)
    ns = len(bx)
    truth = pd.DataFrame(
        {
            "frame": np.repeat(np.arange(frames), ns),
            "spot": np.tile(np.arange(ns), frames),
            "x_true": (bx[None, :] + dx[:, None]).ravel(),
            "y_true": (by[None, :] + dy[:, None]).ravel(),
            "flux": float(flux),
            "sigma_x": float(sigma_x),
            "sigma_y": float(sy),
            "theta": float(theta),
        }
    )
    name = os.path.join(outdir, "truth.csv")
    _write(name, atomic_write_csv, truth, name)
    if step_x or step_y:
        positions = pd.DataFrame(
            {"frame": np.arange(frames), "position": pos, "x_cmd": bx[0] + dx, "y_cmd": by[0] + dy}
        )
        name = os.path.join(outdir, "positions.csv")
        _write(name, atomic_write_csv, positions, name)
    return {"files": files, "frames": frames, "spots": len(bx), "saturation": full}


def _write(name, func, *args, **kw):
    """``func(*args, **kw)``; an OSError (full disk, no permission) becomes one
    :class:`OutputError` line naming the file."""
    import errno

    from spotcli.errors import OutputError

    try:
        return func(*args, **kw)
    except OSError as exc:
        text = str(exc)
        if exc.errno == errno.ENOSPC or "space" in text.lower():
            raise OutputError(name, "no space left on device") from None
        raise OutputError(name, (exc.strerror or text).lower()) from None


def _header(full: float) -> dict:
    return {"SATURATE": float(full)} if np.isfinite(full) else {}
