"""Simulated centroid tables for static runs and sweeps (tests, benchmarks).

Each spot of each frame is simulated as its own cutout with
:func:`spotcli.simulate.simulate_batch` (pixel-integrated Gaussian, shot and
read noise), placed in the frame so that the cutout's centre pixel is the one
containing the spot, and centroided with :func:`spotcli.centroid.registry.run`.
The result is a table in the centroid-CSV schema plus the truth, without
writing or detecting frames.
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
