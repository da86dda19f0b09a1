"""Simulated centroid tables for static runs and sweeps (tests, benchmarks).

Each spot of each frame is simulated as its own cutout with
:func:`spotcli.simulate.simulate_batch` (pixel-integrated Gaussian, shot and
read noise), placed in the frame so that the cutout's centre pixel is the one
containing the spot, and centroided with :func:`spotcli.centroid.registry.run`.
The result is a table in the centroid-CSV schema plus the truth, without
writing or detecting frames. :func:`simulate_static` and :func:`simulate_sweep`
are the static runs and S-curve sweeps of the tests and ``benchmarks/lab_*``;
:func:`per_position_error` and :func:`cg_scatter_eq9` are their truths.
"""

from __future__ import annotations

import numpy as np

from spotcli.batch import Camera


def simulate_table(
    method: str,
    x,
    y,
    frame,
    spot=None,
    *,
    sigma=0.4,
    flux=2e4,
    background=20.0,
    camera: Camera | None = None,
    shape=(11, 11),
    shot_noise: bool = True,
    seed=None,
    params: dict | None = None,
):
    """Centroid table (schema of ``spotcli centroid``) and truth for spots at
    frame coordinates ``x``, ``y`` (one row each) in frames ``frame``.

    Returns ``(table, truth)``; ``truth`` has ``frame, spot, x_true, y_true,
    flux_true``. ``flux`` may be per row. Noise-free when ``shot_noise`` is
    False and the camera has no read noise.
    """
    import pandas as pd

    from spotcli.centroid.registry import run
    from spotcli.simulate import simulate_batch

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = x.size
    frame = np.broadcast_to(np.asarray(frame, dtype=np.int64), (n,))
    spot = np.zeros(n, dtype=np.int64) if spot is None else np.broadcast_to(spot, (n,))
    h, w = shape
    x0 = np.floor(x + 0.5).astype(np.int64) - w // 2
    y0 = np.floor(y + 0.5).astype(np.int64) - h // 2
    batch, truth = simulate_batch(
        n,
        shape,
        sigma=sigma,
        flux=flux,
        background=background,
        camera=camera,
        shot_noise=shot_noise,
        x=x - x0,
        y=y - y0,
        seed=seed,
    )
    batch.x0 = x0
    batch.y0 = y0
    out = run(method, batch, **(params or {}))
    table = pd.DataFrame(
        {
            "frame": frame,
            "file": "sim",
            "frame_in_file": frame,
            "spot": spot,
            "x": out["x"],
            "y": out["y"],
            "flux": out.get("flux", np.full(n, np.nan)),
            "background": batch.background,
            "peak": batch.peak,
            "npix": batch.npix,
            "flag": out["flag"],
            "method": method,
        }
    )
    for k, v in out.items():
        if k not in table:
            table[k] = v
    tr = pd.DataFrame(
        {"frame": frame, "spot": spot, "x_true": x, "y_true": y, "flux_true": truth.flux}
    )
    return table, tr


def sweep_truth(
    start, direction, step: float, positions: int, frames_per_position: int, scale: float = 1.0
):
    """Frame-by-frame truth of a 1-D sweep: commanded ``c = p·step`` for
    position ``p``, true position ``start + scale·c·direction`` (``scale``
    models an unknown plate scale). Returns ``(frame, c, x, y)``."""
    p = np.repeat(np.arange(positions), frames_per_position)
    c = p * step
    d = np.asarray(direction, dtype=np.float64)
    return (
        np.arange(p.size),
        c,
        start[0] + scale * c * d[0],
        start[1] + scale * c * d[1],
    )


def simulate_static(method, x, y, frames: int, flux, *, seed=None, **kw):
    """A static run: spot ``i`` at the frame position ``x[i], y[i]`` with flux
    ``flux[i]`` in each of ``frames`` frames (frame-major rows, ``spot`` = i).
    ``kw`` go to :func:`simulate_table`; returns its ``(table, truth)``."""
    k = len(x)
    return simulate_table(
        method,
        np.tile(x, frames),
        np.tile(y, frames),
        np.repeat(np.arange(frames), k),
        np.tile(np.arange(k), frames),
        flux=np.tile(flux, frames),
        seed=seed,
        **kw,
    )


def simulate_sweep(
    method,
    start,
    seed,
    *,
    noise: bool = True,
    sigma=0.3,
    frames_per_position: int = 20,
    positions: int = 46,
    step: float = 1 / 15,
    direction=(1.0, 0.55),
    scale: float = 1.003,
    params: dict | None = None,
):
    """A 1-D sweep (:func:`sweep_truth`, default 46 positions 1/15 px apart along
    (1, 0.55), plate scale 1.003) of one 2e4 e- spot, centroided with ``method``.

    ``noise``: 20 e- sky, 5 e- read noise and shot noise; otherwise noise-free.
    Returns ``(table, truth, commanded)`` (``commanded`` from
    :func:`spotcli.calibrate.scurve.commanded_from_step`).
    """
    from spotcli.calibrate.scurve import commanded_from_step

    f, _, x, y = sweep_truth(start, direction, step, positions, frames_per_position, scale=scale)
    table, truth = simulate_table(
        method,
        x,
        y,
        f,
        sigma=sigma,
        flux=2e4,
        background=20.0 if noise else 0.0,
        camera=Camera(read_noise=5.0 if noise else 0.0),
        shot_noise=noise,
        seed=seed,
        params=params,
    )
    return table, truth, commanded_from_step(f, step, frames_per_position)


def per_position_error(table, truth, commanded, col: str):
    """Error of ``col`` (``x``, ``y``, ``x_corr``, ...) against the truth, per
    commanded position: the per-position means with their overall mean removed
    (array, one per position), and the noise floor ``sqrt(mean(var/K))`` of
    those means (NaN with one frame per position)."""
    import pandas as pd

    pos = commanded.set_index("frame").loc[table["frame"], "position"].to_numpy()
    e = pd.Series(table[col].to_numpy() - truth[col[0] + "_true"].to_numpy())
    g = e.groupby(pos)
    m = g.mean()
    return (m - m.mean()).to_numpy(), np.sqrt(np.mean(g.var(ddof=1) / g.size()))


def cg_scatter_eq9(xc, yc, sigma, flux, background, read_noise, shape=(11, 11)):
    """Per-frame std (x, y) of the CG of a spot at cutout position ``xc, yc``
    from the linear error model, paper 001 eq. 8-9:
    var(x) = Σ (x_k - x̄)² var(i_k) / (Σ g_k)², gain 1."""
    from spotcli.simulate import spot_fraction

    g = flux * spot_fraction(xc, yc, sigma, sigma, shape)[0]
    var = g + background + read_noise**2
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    s = g.sum()
    xb, yb = (g * xx).sum() / s, (g * yy).sum() / s
    return (
        np.sqrt(((xx - xb) ** 2 * var).sum()) / s,
        np.sqrt(((yy - yb) ** 2 * var).sum()) / s,
    )
