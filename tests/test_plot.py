"""Lab plots: the pooled Allan deviation against white noise, tick labels that do
not overlap, and the repeatability / S-curve pictures are written."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("matplotlib")

from spotcli.calibrate.plot import _log_ticks, plot_repeatability, pooled_adev  # noqa: E402
from spotcli.calibrate.repeatability import track_stats  # noqa: E402


def static_tracks(n_tracks=6, frames=400, sigma=0.05, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_tracks):
        rows.append(
            pd.DataFrame(
                {
                    "frame": np.arange(frames),
                    "track": k,
                    "x": 10.0 * k + rng.normal(0, sigma, frames),
                    "y": 5.0 + rng.normal(0, sigma, frames),
                    "flux": 1e3 * (k + 1) * 1.7,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def test_pooled_adev_white_noise():
    """White noise: ADEV(τ = m) = σ/√m within the plotted 1σ bars (a few of them)."""
    t = static_tracks(sigma=0.05)
    s = track_stats(t)
    m, ad, err = pooled_adev(s, "x")
    assert m[0] == 1 and np.all(np.isfinite(err)) and np.all(err > 0)
    z = (ad - 0.05 / np.sqrt(m)) / err
    assert np.all(np.abs(z) < 4), z
    assert err[-1] / ad[-1] > err[0] / ad[0]  # fewer blocks at long τ: wider bars


def _overlaps(fig, axis):
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in axis.get_ticklabels(which="both") if t.get_text()]
    boxes = [b for b in boxes if b.width > 0]
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :]), len(boxes)


@pytest.mark.parametrize("lo, hi", [(3e3, 4e4), (2.1e3, 2.9e3), (10.0, 3e6), (0.004, 0.06)])
def test_log_tick_labels_do_not_overlap(lo, hi):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4))
    ax.loglog(np.geomspace(lo, hi, 8), np.geomspace(lo, hi, 8), "o")
    _log_ticks(ax.xaxis, lo, hi)
    _log_ticks(ax.yaxis, lo, hi)
    for axis in (ax.xaxis, ax.yaxis):
        bad, n = _overlaps(fig, axis)
        assert not bad
        assert n >= 1  # something is labelled
    plt.close(fig)


def test_plot_repeatability_and_scurve_written(tmp_path):
    t = static_tracks(frames=128)
    s = track_stats(t)
    p = tmp_path / "rep.png"
    plot_repeatability({"gf": t}, {"gf": s}, p)
    assert p.stat().st_size > 20_000
    # with per-frame times: τ and the traces in seconds
    t2 = t.assign(time_s=t["frame"] * 0.05)
    s2 = track_stats(t2)
    assert s2.attrs["tau_s"][2] == pytest.approx(0.1)
    plot_repeatability({"gf": t2, "cg": t2}, {"gf": s2, "cg": s2}, tmp_path / "rep2.png")
    assert (tmp_path / "rep2.png").stat().st_size > 20_000
