"""Track linking and repeatability statistics against oracles: trackpy's own
link output, analytic Allan deviations, and the eq. 9 (paper 001) per-frame
scatter of the centre of gravity on simulated static runs."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2
from scipy.stats import f as fdist

from spotcli.batch import Camera
from spotcli.calibrate.repeatability import (
    allan_deviation,
    compare_methods,
    repeatability,
    track_stats,
    usable,
)
from spotcli.calibrate.sim import cg_scatter_eq9, simulate_static, simulate_table
from spotcli.calibrate.tracks import TrackMergeError, add_tracks, link_tracks
from spotcli.flags import Flag

#: a copy of ../shared/data/real/trackpy/expected_link_crop.csv (tests/data/SOURCE.md)
TRACKPY = Path(__file__).resolve().parent / "data" / "trackpy" / "expected_link_crop.csv"


def _same_partition(a, b) -> bool:
    t = pd.crosstab(np.asarray(a), np.asarray(b))
    return bool(((t > 0).sum(axis=1) == 1).all() and ((t > 0).sum(axis=0) == 1).all())


@pytest.mark.skipif(not TRACKPY.exists(), reason="trackpy reference data not available")
@pytest.mark.parametrize("memory,col", [(0, "particle_memory0"), (2, "particle_memory2")])
def test_link_matches_trackpy(memory, col):
    d = pd.read_csv(TRACKPY)
    ids = link_tracks(d["frame"], d["x"], d["y"], radius=5.0, memory=memory)
    assert _same_partition(ids, d[col])


def _static(n_frames=6, spots=((10.2, 10.1), (30.7, 12.3), (20.0, 40.9))):
    rows = [(f, k, x + 0.01 * f, y) for f in range(n_frames) for k, (x, y) in enumerate(spots)]
    return pd.DataFrame(rows, columns=["frame", "spot", "x", "y"])


def test_gap_within_memory_keeps_track():
    t = _static()
    t = t[~((t["frame"] == 2) & (t["spot"] == 1))]  # spot 1 missing in frame 2
    ids = link_tracks(t["frame"], t["x"], t["y"], radius=1.0, memory=1)
    assert _same_partition(ids, t["spot"])
    ids0 = link_tracks(t["frame"], t["x"], t["y"], radius=1.0, memory=0)
    assert len(set(ids0)) == 4  # without memory spot 1 splits in two


def test_gap_longer_than_memory_splits():
    t = _static(8)
    t = t[~((t["frame"].isin([2, 3])) & (t["spot"] == 0))]
    assert len(set(link_tracks(t["frame"], t["x"], t["y"], 1.0, memory=1))) == 4
    assert len(set(link_tracks(t["frame"], t["x"], t["y"], 1.0, memory=2))) == 3


def test_nan_rows_get_no_track():
    t = _static()
    t.loc[4, ["x", "y"]] = np.nan
    ids = link_tracks(t["frame"], t["x"], t["y"])
    assert ids[4] == -1 and (np.delete(ids, 4) >= 0).all()


def test_merging_tracks_raise_clear_error():
    # two spots drifting towards each other until both are within the radius
    f = np.repeat(np.arange(6), 2)
    x = np.ravel([(10 + 0.4 * i, 14 - 0.4 * i) for i in range(6)])
    with pytest.raises(TrackMergeError, match=r"tracks merge at frame \d+.*lower --radius"):
        link_tracks(f, x, np.zeros_like(x), radius=1.5)


def test_duplicate_detection_raises():
    t = pd.DataFrame({"frame": [0, 1, 1], "x": [5.0, 5.1, 5.4], "y": [5.0, 5.0, 5.0]})
    with pytest.raises(TrackMergeError, match="both within --radius 1 px of track 0"):
        link_tracks(t["frame"], t["x"], t["y"], radius=1.0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="radius"):
        link_tracks([0], [1.0], [1.0], radius=0)
    with pytest.raises(ValueError, match="memory"):
        link_tracks([0], [1.0], [1.0], memory=-1)


def test_allan_deviation_analytic():
    rng = np.random.default_rng(0)
    n = 4096
    white = rng.normal(0, 0.01, (20, n))
    for m in (1, 4, 16):
        adev, npairs = allan_deviation(white, m)
        assert npairs[0] == n - 2 * m + 1
        # white noise: sigma / sqrt(m); 20 series average the estimator scatter
        assert np.mean(adev) == pytest.approx(0.01 / np.sqrt(m), rel=0.05)
    drift = 1e-3 * np.arange(64.0)[None, :]
    for m in (1, 2, 8):  # linear drift: block means differ by rate·m exactly
        assert allan_deviation(drift, m)[0][0] == pytest.approx(1e-3 * m / np.sqrt(2))


def test_allan_skips_blocks_with_gaps():
    s = np.arange(10.0)[None, :]
    s[0, 4] = np.nan
    adev, npairs = allan_deviation(s, 2)
    # blocks [i, i+1] valid for i in 0..2 and 5..8; pairs (i, i+2) both valid: 0, 5, 6
    assert npairs[0] == 3 and adev[0] == pytest.approx(2 / np.sqrt(2))


def test_stats_columns_and_eq52():
    x = np.array([1.0, 1.2, 0.8, 1.0])
    y = np.array([2.0, 2.0, 2.3, 1.7])
    t = pd.DataFrame({"frame": np.arange(4), "x": x, "y": y, "track": 0, "flux": 1.0})
    s = track_stats(t).iloc[0]
    assert s["frames"] == 4 and s["std_x"] == pytest.approx(np.std(x, ddof=1))
    assert s["rms_radius"] == pytest.approx(np.sqrt(np.mean((x - 1) ** 2 + (y - 2) ** 2)))
    assert s["ptp_y"] == pytest.approx(0.6)
    assert {"adev_x_1", "adev_y_2"} <= set(s.index) and "adev_x_4" not in s.index


def test_failed_rows_ignored():
    t = _static().assign(flag=0)
    t.loc[0, "flag"] = int(Flag.FAILED)
    t.loc[0, ["x", "y"]] = np.nan
    assert len(usable(t)) == len(t) - 1


def _static_run(method, n_frames, seed, fluxes, sigma=0.8, rn=5.0, bg=20.0):
    rng = np.random.default_rng(seed)
    k = len(fluxes)
    px = 20 + 30 * np.arange(k) + rng.uniform(-0.5, 0.5, k)
    py = 50 + rng.uniform(-0.5, 0.5, k)
    table, truth = simulate_static(
        method,
        px,
        py,
        n_frames,
        fluxes,
        sigma=sigma,
        background=bg,
        camera=Camera(read_noise=rn),
        seed=seed,
    )
    return table, truth, px, py


def test_static_run_matches_eq9_scatter():
    """Per-track std equals the CG's known per-frame scatter (chi-square)."""
    fluxes = np.array([3e3, 1e4, 3e4, 1e5])
    n = 150
    table, truth, px, py = _static_run("cg", n, seed=3, fluxes=fluxes)
    table = table.drop(index=[5, 17, 300])  # missed detections must not break tracks
    linked, stats = repeatability(table, radius=1.0, memory=1)
    assert len(stats) == len(fluxes)
    stats = stats.sort_values("x_mean").reset_index(drop=True)
    alpha = 1e-3 / (2 * len(fluxes))  # two-sided, Bonferroni over tracks and axes
    for i, row in stats.iterrows():
        x0 = px[i] - (np.floor(px[i] + 0.5) - 5)
        y0 = py[i] - (np.floor(py[i] + 0.5) - 5)
        sx, sy = cg_scatter_eq9(x0, y0, 0.8, fluxes[i], 20.0, 5.0)
        dof = row["frames"] - 1
        for s_meas, s_true in ((row["std_x"], sx), (row["std_y"], sy)):
            q = dof * s_meas**2 / s_true**2
            assert chi2.ppf(alpha / 2, dof) < q < chi2.ppf(1 - alpha / 2, dof)
        # the mean is the truth within its standard error (S-curve negligible at sigma 0.8)
        assert abs(row["x_mean"] - px[i]) < 5 * sx / np.sqrt(row["frames"]) + 1e-3
        # white noise: Allan deviation at tau=1 is the std
        assert row["adev_x_1"] == pytest.approx(row["std_x"], rel=0.25)
    # brighter spots repeat better
    assert stats["std_x"].is_monotonic_decreasing


@pytest.mark.parametrize("method", ["cgt", "iwcog"])
def test_static_run_matches_monte_carlo(method):
    """Non-linear estimators: the track std against an independent Monte Carlo
    of the same estimator at the same position (F-test)."""
    fluxes = np.array([5e3, 3e4])
    n = 120
    table, _, px, py = _static_run(method, n, seed=11, fluxes=fluxes)
    _, stats = repeatability(table)
    stats = stats.sort_values("x_mean").reset_index(drop=True)
    m = 1500
    for i, row in stats.iterrows():
        mc, _ = simulate_table(
            method,
            np.full(m, px[i]),
            np.full(m, py[i]),
            np.arange(m),
            sigma=0.8,
            flux=fluxes[i],
            background=20.0,
            camera=Camera(read_noise=5.0),
            seed=1000 + i,
        )
        for axis in ("x", "y"):
            ratio = row[f"std_{axis}"] ** 2 / mc[axis].var(ddof=1)
            lo, hi = fdist.ppf([2.5e-4, 1 - 2.5e-4], row["frames"] - 1, m - 1)
            assert lo < ratio < hi


def test_compare_methods_table():
    fluxes = np.array([5e3, 3e4])
    stats = {}
    for method in ("cg", "cgt"):
        table, *_ = _static_run(method, 30, seed=5, fluxes=fluxes)
        stats[method] = repeatability(table)[1]
    wide = compare_methods(stats)
    assert list(wide.columns[-4:]) == ["cg_std_x", "cg_std_y", "cgt_std_x", "cgt_std_y"]
    assert len(wide) == 2 and wide.notna().all().all()
    # thresholding removes background pixels: cgt repeats better than cg here
    assert (wide["cgt_std_x"] < wide["cg_std_x"]).all()


def test_add_tracks_keeps_columns():
    t = _static().assign(flux=1.0)
    out = add_tracks(t)
    assert list(out.columns) == [*t.columns, "track"]


def test_short_tracks_dropped_with_allan():
    t = _static(8)
    short = pd.DataFrame({"frame": [0, 1], "spot": 9, "x": [60.0, 60.1], "y": [5.0, 5.0]})
    t = pd.concat([short, t], ignore_index=True)  # a 2-frame track among 8-frame ones
    linked, stats = repeatability(t, min_frames=3)
    assert len(stats) == 3 and (stats["frames"] == 8).all()
    assert stats["adev_x_1"].to_numpy() == pytest.approx(0.01 / np.sqrt(2))  # drift 0.01/frame
