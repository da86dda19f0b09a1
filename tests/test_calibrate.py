"""S-curve calibration against truth: simulated sweeps (pixel-integrated
Gaussian, paper 001 eq. 28 as the analytic amplitude), calibrate on one sweep,
apply to an independent one (other seed, other phase offset)."""

import json

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2

from spotcli.calibrate import scurve as S
from spotcli.calibrate.sim import per_position_error, simulate_sweep, simulate_table, sweep_truth
from spotcli.centroid.registry import methods
from spotcli.flags import Flag

NPOS = 46  # 3 px of travel at 1/15 px per position
STEP = 1 / 15
START_A = (20.13, 30.41)
START_B = (50.62, 70.87)  # other phase offset on both axes
DIRECTION = (1.0, 0.55)  # diagonal: both axes sweep, rotation/scale fitted
SCALE = 1.003  # plate scale unknown to the calibration


def sweep(method, start, seed, noise=True, sigma=0.3, K=20, npos=NPOS, params=None, step=STEP):
    return simulate_sweep(
        method,
        start,
        seed,
        noise=noise,
        sigma=sigma,
        frames_per_position=K,
        positions=npos,
        step=step,
        direction=DIRECTION,
        scale=SCALE,
        params=params,
    )


def calibrate_a_apply_b(method, seeds, model="harmonic", **kw):
    """Calibrate on sweep A, apply to the independent sweep B (``kw`` go to
    :func:`sweep`). Returns the calibration and, per axis, B's per-position
    errors before and after correction and B's noise floor."""
    tA, _, cA = sweep(method, START_A, seeds[0], **kw)
    calib, _ = S.calibrate_sweep(tA, cA, model=model)
    tB, trB, cB = sweep(method, START_B, seeds[1], **kw)
    out = S.apply_calibration(tB, calib)
    errors = {}
    for axis in ("x", "y"):
        before, _ = per_position_error(out, trB, cB, axis)
        after, floor_b = per_position_error(out, trB, cB, f"{axis}_corr")
        errors[axis] = (before, after, floor_b)
    return calib, errors


def eq28_amplitude(sigma, terms=20):
    """Half peak-to-peak of paper 001 eq. 28 over the phase."""
    x0 = np.linspace(-0.5, 0.5, 4001)
    n = np.arange(1, terms + 1)[:, None]
    e = ((-1.0) ** n * np.exp(-2 * (np.pi * sigma * n) ** 2) * np.sin(2 * np.pi * x0 * n) / n).sum(
        0
    ) / np.pi
    return np.ptp(e) / 2


@pytest.mark.parametrize("method,sigma", [("cg", 0.3), ("cgt", 0.4)])
@pytest.mark.parametrize("model", ["harmonic", "lut"])
def test_noise_free_residual_falls_90_percent(method, sigma, model):
    _reduction(method, sigma, model, amplitude=eq28_amplitude(sigma))


@pytest.mark.skipif("fgf" not in methods(), reason="fgf not registered")
def test_noise_free_fgf_s_curve_removed():
    _reduction("fgf", 0.4, "harmonic", amplitude=None)


def _reduction(method, sigma, model, amplitude):
    calib, errors = calibrate_a_apply_b(method, (1, 2), model, noise=False, sigma=sigma, K=1)
    for axis, (before, after, _) in errors.items():
        r0, r1 = np.sqrt(np.mean(before**2)), np.sqrt(np.mean(after**2))
        assert r1 <= 0.1 * r0, (axis, r0, r1)
        if amplitude is not None:  # the analytic one (eq. 28, CG noise-free)
            assert calib["axes"][axis]["amplitude"][model] == pytest.approx(amplitude, rel=0.05)


def test_amplitude_sigma_dependence_eq29():
    """cg at sigma 0.3 vs 0.5: amplitude ratio as eq. 28 predicts (~0.05 vs ~0.002 px)."""
    amps = []
    for sigma in (0.3, 0.5):
        t, _, c = sweep("cg", START_A, 1, noise=False, sigma=sigma, K=1)
        amps.append(S.calibrate_sweep(t, c)[0]["axes"]["x"]["amplitude"]["harmonic"])
    assert amps[0] == pytest.approx(eq28_amplitude(0.3), rel=0.03)
    assert amps[1] == pytest.approx(eq28_amplitude(0.5), rel=0.15)


def _floor_bound(after, floor_b, cal_err, order):
    """Upper 99.9% bound of the RMS after correction on an independent sweep:
    B's own per-position noise (chi-square, NPOS - 1 dof) plus the calibration's
    estimation error (chi-square, ``order`` dof), both derived from the data."""
    n = after.size
    return np.sqrt(
        floor_b**2 * chi2.ppf(0.999, n - 1) / (n - 1) + cal_err**2 * chi2.ppf(0.999, order) / order
    )


@pytest.mark.parametrize("method,sigma", [("cg", 0.3), ("cgt", 0.4)])
def test_noisy_residual_reaches_noise_floor(method, sigma):
    calib, errors = calibrate_a_apply_b(method, (11, 12), sigma=sigma)
    for axis, (before, after, floor_b) in errors.items():
        ax = calib["axes"][axis]
        assert ax["harmonic"]["significant"]
        r1 = np.sqrt(np.mean(after**2))
        assert r1 < _floor_bound(after, floor_b, ax["calibration_error"], ax["harmonic"]["order"])
        # and it cannot beat the noise: lower chi-square bound
        assert r1 > floor_b * np.sqrt(chi2.ppf(0.001, NPOS - 1) / (NPOS - 1))
        assert np.sqrt(np.mean(before**2)) > 5 * r1
        # the calibration's own floor estimate is the per-frame scatter / sqrt(K)
        assert ax["noise_floor"] == pytest.approx(floor_b, rel=0.25)


# gf integrates the Gaussian over the pixel: no S-curve even at sigma 0.4. fgf's
# closed form fits the pixel values as point samples, which leaves an S-curve
# of ~0.013 px at sigma 0.4 (calibrated below) but none at sigma 1.0.
NULL = [("cg", 1.0), ("iwcog", 1.0)] + [
    (m, s) for m, s in (("gf", 0.4), ("fgf", 1.0)) if m in methods()
]


@pytest.mark.parametrize("method,sigma", NULL)
def test_null_calibration_adds_no_error(method, sigma):
    """Methods without S-curve: the calibration must not add error."""
    calib, errors = calibrate_a_apply_b(method, (21, 22), sigma=sigma)
    for axis, (before, after, _) in errors.items():
        ax = calib["axes"][axis]
        r0, r1 = np.sqrt(np.mean(before**2)), np.sqrt(np.mean(after**2))
        bound = np.sqrt(r0**2 + ax["calibration_error"] ** 2 * chi2.ppf(0.999, 3) / 3)
        assert r1 <= bound
        assert ax["amplitude"]["harmonic"] < 3 * ax["amplitude_err"] + 1e-12


def test_affine_fit_recovers_scale_and_direction():
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1)
    calib, _ = S.calibrate_sweep(t, c)
    (sx,) = calib["axes"]["x"]["affine"]["slope"]
    (sy,) = calib["axes"]["y"]["affine"]["slope"]
    # SVD-reduced command is centred; slope·|c| equals true travel per commanded px
    assert abs(sy / sx) == pytest.approx(DIRECTION[1] / DIRECTION[0], rel=1e-3)


def test_two_dimensional_commands_with_rotation():
    """Raster of commanded (x, y) seen through a rotated, scaled detector."""
    rng = np.random.default_rng(4)
    gx, gy = np.meshgrid(np.arange(0, 2.01, 0.2), np.arange(0, 2.01, 0.2))
    cx, cy = gx.ravel() + 0.013 * rng.standard_normal(gx.size), gy.ravel()
    th = np.deg2rad(2.0)
    x = 40.2 + 1.01 * (np.cos(th) * cx - np.sin(th) * cy)
    y = 60.7 + 1.01 * (np.sin(th) * cx + np.cos(th) * cy)
    f = np.arange(x.size)
    t, tr = simulate_table("cg", x, y, f, sigma=0.3, flux=2e4, background=0.0, shot_noise=False)
    cmd = S.commanded_from_table(pd.DataFrame({"frame": f, "x_cmd": cx, "y_cmd": cy}))
    calib, _ = S.calibrate_sweep(t, cmd, order=4)
    out = S.apply_calibration(t, calib)
    for a in ("x", "y"):
        e0 = out[a] - tr[f"{a}_true"]
        e1 = out[f"{a}_corr"] - tr[f"{a}_true"]
        assert np.std(e1) < 0.1 * np.std(e0)


def test_several_spots_share_one_s_curve():
    f, c, x, y = sweep_truth(START_A, DIRECTION, STEP, NPOS, 1)
    xs = np.r_[x, x + 30.37, x + 11.81]
    ys = np.r_[y, y + 5.22, y + 40.6]
    fs = np.r_[f, f, f]
    t, tr = simulate_table("cg", xs, ys, fs, sigma=0.3, background=0.0, shot_noise=False)
    calib, pts = S.calibrate_sweep(t, S.commanded_from_step(f, STEP, 1))
    assert calib["conditions"]["tracks"] == 3 and pts["track"].nunique() == 3
    assert len(calib["axes"]["x"]["affine"]["offset"]) == 3
    out = S.apply_calibration(t, calib)
    e0 = out["x"] - tr["x_true"]
    e1 = out["x_corr"] - tr["x_true"]
    assert np.std(
        e1 - e1.groupby(pts["track"].reindex(out.index).fillna(0)).transform("mean")
    ) < 0.1 * np.std(e0)


def test_angles_conversion():
    theta = np.repeat(np.deg2rad(np.arange(5) * 0.001), 2)  # radians
    sw = pd.DataFrame({"frame": np.arange(10), "angle_x": theta})
    cmd = S.commanded_from_table(sw, "angles", focal_length_mm=25.0, pixel_um=5.3, angle_unit="rad")
    assert cmd["cmd_0"].to_numpy() == pytest.approx(25e3 * np.tan(theta) / 5.3)
    assert list(cmd["position"]) == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    with pytest.raises(S.CalibrationError, match="--focal-length-mm and --pixel-size"):
        S.commanded_from_table(sw, "angles")


def test_phase_convention():
    assert S.phase([0.5, -0.5, 1.49, 2.0, -0.7]) == pytest.approx([-0.5, -0.5, 0.49, 0.0, 0.3])
    nodes = S.lut_nodes(4)
    assert S.lut_eval(nodes, [1.0, 2.0, 3.0, 4.0]) == pytest.approx([1, 2, 3, 4])
    assert S.lut_eval([0.375], [1.0, 2.0, 3.0, 4.0])[0] == pytest.approx(2.5)  # wraps 4 -> 1


def test_json_roundtrip_and_apply(tmp_path):
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1)
    calib, _ = S.calibrate_sweep(t, c)
    p = tmp_path / "cal.json"
    S.save_calibration(p, calib)
    loaded = S.load_calibration(p)
    assert loaded["method"] == "cg" and json.loads(p.read_text())["format"] == S.FORMAT
    t.loc[3, ["x", "y"]] = np.nan
    t.loc[3, "flag"] = int(Flag.FAILED)
    a = S.apply_calibration(t, loaded)
    b = S.apply_calibration(t, calib)
    assert np.allclose(a["x_corr"], b["x_corr"], equal_nan=True)
    assert list(a.columns[: len(t.columns)]) == list(t.columns)  # raw columns kept
    assert np.isnan(a.loc[3, "x_corr"]) and (a["x"].equals(t["x"]))


def test_apply_refuses_other_method():
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1)
    calib, _ = S.calibrate_sweep(t, c)
    other = t.assign(method="iwcog")
    with pytest.raises(ValueError, match="made for method 'cg'.*--force"):
        S.apply_calibration(other, calib)
    assert "x_corr" in S.apply_calibration(other, calib, force=True)


def test_load_rejects_other_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('{"a": 1}')
    with pytest.raises(ValueError, match="not a spotcli calibration"):
        S.load_calibration(p)
    p.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        S.load_calibration(p)


# ------------------------------------------------------------------ bad input


def test_too_few_positions_for_order():
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1, npos=8, step=0.37)
    with pytest.raises(S.CalibrationError, match=r"need at least 9 positions, got 8"):
        S.calibrate_sweep(t, c, order=3, cos=True)


def test_incomplete_phase_coverage_shows_coverage():
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1, npos=6)  # 0.33 px travel
    with pytest.raises(S.CalibrationError, match=r"never cross a pixel boundary.*\|[#.]+\|"):
        S.calibrate_sweep(t, c, order=1)
    t, _, c = sweep("cg", START_A, 1, noise=False, K=1, npos=9)  # 0.54 px in x
    with pytest.raises(S.CalibrationError, match=r"phase coverage incomplete on x: -0.5 \|"):
        S.calibrate_sweep(t, c, order=3)


def test_sweep_not_matching_frames():
    t, _, _ = sweep("cg", START_A, 1, noise=False, K=3, npos=10)
    with pytest.raises(S.CalibrationError, match="not a whole number of positions"):
        S.commanded_from_step(t["frame"], STEP, 4)
    sw = pd.DataFrame({"frame": np.arange(20), "x_cmd": np.arange(20) * 0.1})
    with pytest.raises(S.CalibrationError, match="10 of 30 frames .* no commanded position"):
        S.calibrate_sweep(t, S.commanded_from_table(sw))


def test_mixed_methods_need_method():
    t1, _, c = sweep("cg", START_A, 1, noise=False, K=1)
    t2, _, _ = sweep("cgt", START_A, 1, noise=False, K=1)
    both = pd.concat([t1, t2], ignore_index=True)
    with pytest.raises(S.CalibrationError, match=r"several methods \(cg, cgt\); pick one"):
        S.calibrate_sweep(both, c)
    calib, _ = S.calibrate_sweep(both, c, method="cgt")
    assert calib["method"] == "cgt"


def test_pixel_locking_is_refused():
    """iwcog with a weight as narrow as a sigma-0.3 spot reports only the middle of
    each pixel (measured-phase gap > 0.5 px although the sweep covers every phase)."""
    t, _, c = sweep("iwcog", START_A, 1, noise=False, K=1, params={"sigma": 0.5})
    with pytest.raises(
        S.CalibrationError,
        match=r"never fall in 0.\d+ of the pixel \(-0.5 \|[#.]+\| 0.5\).*locks to pixel centres",
    ):
        S.calibrate_sweep(t, c)


def test_strong_s_curve_warns_about_gap():
    t, _, c = sweep("iwcog", START_A, 1, noise=False, K=1, sigma=0.4, params={"sigma": 0.55})
    calib, _ = S.calibrate_sweep(t, c)
    assert any("pulls positions towards pixel centres" in w for w in calib["axes"]["x"]["warnings"])


@pytest.mark.slow
@pytest.mark.parametrize(
    "method,sigma,order,start_b",
    [
        ("cg", 0.3, 4, START_B),
        # cgt's threshold couples the axes (the x error depends on the y phase
        # too), so a per-axis calibration only transfers fully to a sweep with
        # the same x/y phase relation; with another one it leaves ~0.0005 px
        ("cgt", 0.4, 8, (START_A[0] + 30, START_A[1] + 40)),
    ],
)
def test_noise_floor_monte_carlo(method, sigma, order, start_b):
    """Over many independent A/B pairs the residual after correction averages
    the derived floor sqrt(floor_B² + calibration_error²) (mean square ratio 1
    within its standard error), not just below a bound."""
    ratios = []
    for seed in range(12):
        tA, _, cA = sweep(method, START_A, 100 + seed, sigma=sigma)
        calib, _ = S.calibrate_sweep(tA, cA, order=order)
        tB, trB, cB = sweep(method, start_b, 200 + seed, sigma=sigma)
        out = S.apply_calibration(tB, calib)
        for axis in ("x", "y"):
            after, floor_b = per_position_error(out, trB, cB, f"{axis}_corr")
            expected2 = floor_b**2 + calib["axes"][axis]["calibration_error"] ** 2
            ratios.append(np.mean(after**2) / expected2)
    r = np.asarray(ratios)
    assert r.mean() == pytest.approx(1.0, abs=4 * r.std(ddof=1) / np.sqrt(r.size))


def test_settle_drops_first_frames_of_each_position():
    """A turntable still ringing in the first frame after each move: --settle 1."""
    t, tr, c = sweep("cg", START_A, 1, noise=False, K=3)
    first = (t["frame"] % 3) == 0
    t.loc[first, "x"] += 0.2
    bad, _ = S.calibrate_sweep(t, c)
    good, _ = S.calibrate_sweep(t, S.commanded_from_step(t["frame"], STEP, 3, settle=1))
    assert good["conditions"]["frames_used"] == 2 * NPOS
    ref, _ = S.calibrate_sweep(*sweep("cg", START_A, 1, noise=False, K=1)[::2])
    assert good["axes"]["x"]["harmonic"]["sin"] == pytest.approx(
        ref["axes"]["x"]["harmonic"]["sin"], abs=1e-6
    )
    assert bad["axes"]["x"]["affine"]["offset"][0] != pytest.approx(
        good["axes"]["x"]["affine"]["offset"][0], abs=0.01
    )
    # the same through a positions table (rank within each position)
    sw = pd.DataFrame({"frame": c["frame"], "position": c["position"], "x_cmd": c["cmd_0"]})
    via_csv, _ = S.calibrate_sweep(t, S.commanded_from_table(sw), settle=1)
    assert via_csv["conditions"]["frames_used"] == 2 * NPOS
