"""fgf (paper 003 §2.3-2.4) against a slow literal reference, truth and gf."""

from __future__ import annotations

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import run
from spotcli.crlb import crlb_xy
from spotcli.flags import Flag
from spotcli.simulate import simulate_batch, spot_fraction


def fgf_reference(I, use, T=3.0):
    """Obvious numpy version of paper 003 §2.4 for one cutout (same documented
    interpretations as spotcli.centroid.fgf): np.linalg.lstsq on eq. 15."""
    h, w = I.shape
    rr, cc = np.nonzero(use)
    v = I[rr, cc]
    order = np.argsort(-v, kind="stable")
    r0, c0 = rr[order[0]], cc[order[0]]

    def solve(sel):
        X = cc[sel] - c0
        Y = rr[sel] - r0
        i = v[sel]
        A = i[:, None] * np.stack([X**2, Y**2, X, Y, np.ones_like(X)], 1)
        m, n, p, q, k = np.linalg.lstsq(A, -i * np.log(i), rcond=None)[0]
        if m <= 0 or n <= 0:
            return None
        return -p / (2 * m) + c0, -q / (2 * n) + r0, m, n, p**2 / (4 * m) + q**2 / (4 * n) - k

    def spans(sel):
        return len(set(rr[sel])) >= 3 and len(set(cc[sel])) >= 3

    for cnt in range(5, len(v) + 1):
        sel = order[:cnt]
        if spans(sel) and (res := solve(sel)) is not None:
            break
    xc, yc, m, n, lnA = res
    S = np.exp(lnA - m * (cc - xc) ** 2 - n * (rr - yc) ** 2)
    with np.errstate(divide="ignore"):  # an exact model pixel: SNR = inf, as the kernel
        snr = S / np.abs(v - S)
    sel = list(np.flatnonzero(snr > T))
    rest = [j for j in np.argsort(-snr, kind="stable") if j not in sel]
    while True:
        if len(sel) >= 5 and spans(np.array(sel)) and (res := solve(np.array(sel))) is not None:
            return res[0], res[1], 1 / np.sqrt(2 * res[2])
        sel.append(rest.pop(0))


def test_noise_free_point_gaussian_is_exact():
    rng = np.random.default_rng(0)
    n = 30
    x = 5 + rng.uniform(-1, 1, n)
    y = 5 + rng.uniform(-1, 1, n)
    s = rng.uniform(0.5, 2.0, n)
    data = 3000 * 2 * np.pi * s[:, None, None] ** 2 * spot_fraction(x, y, s, s, (11, 11), "point")
    o = run("fgf", from_cutouts(data))
    np.testing.assert_allclose(o["x"], x, atol=1e-9)
    np.testing.assert_allclose(o["y"], y, atol=1e-9)
    np.testing.assert_allclose(o["sigma_x"], s, rtol=1e-9)
    np.testing.assert_allclose(o["amplitude"], 3000, rtol=1e-8)


def test_matches_slow_reference():
    cam = Camera(read_noise=8.0)
    b, t = simulate_batch(
        60, (11, 11), sigma=0.8, flux=2e4, camera=cam, shot_noise=False, sampling="point", seed=1
    )
    o = run("fgf", b)
    I = b.subtracted()
    for k in range(b.n):
        xr, yr, sr = fgf_reference(I[k], b.mask[k] & (I[k] > 0))
        assert abs(o["x"][k] - xr) < 1e-8
        assert abs(o["y"][k] - yr) < 1e-8
        assert abs(o["sigma_x"][k] - sr) < 1e-8


def test_close_to_gf_at_paper_settings(paper003_batch):
    """Paper 003 §3.3: σ = 0.7, brightness 0.7 of a 12-bit full scale, noise
    0.001 of full scale, point sampling: fgf within 10 % of gf."""
    b, t = paper003_batch(400, 0.7, seed=2)
    f = run("fgf", b)
    g = run("gf", b, model="point")
    ef = np.sqrt(np.mean(np.r_[f["x"] - t.x, f["y"] - t.y] ** 2))
    eg = np.sqrt(np.mean(np.r_[g["x"] - t.x, g["y"] - t.y] ** 2))
    assert ef < 1.10 * eg


def test_saturation_excluded_and_flagged(paper003_batch):
    b, t = paper003_batch(200, 1.8, seed=3)
    o = run("fgf", b)
    assert np.all(o["flag"] & Flag.SATURATED)
    assert np.all(np.isfinite(o["x"]))
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 0.01


@pytest.mark.parametrize("snr", ["residual", "noise"])
def test_snr_modes_run(snr):
    b, t = simulate_batch(50, (9, 9), sigma=1.0, flux=5000, background=10, seed=4, sampling="point")
    o = run("fgf", b, snr=snr)
    assert np.all(np.isfinite(o["x"]))
    assert np.all(o["npix_fit"] >= 5)
    assert np.sqrt(np.mean((o["x"] - t.x) ** 2)) < 0.1


def test_bad_params():
    b, _ = simulate_batch(2, (7, 7), seed=0)
    with pytest.raises(ValueError, match="min_pixels"):
        run("fgf", b, min_pixels=3)
    with pytest.raises(ValueError, match="snr"):
        run("fgf", b, snr="x")
    with pytest.raises(ValueError, match="rse_max"):
        run("fgf", b, rse_max=0)


def _between_columns(n, noise, seed):
    """Paper 003 §3.1 spots of σ = 0.5 centred between two columns (x ≈ 4.5),
    y anywhere in its pixel: peak 0.7 of a 12-bit full scale, Gaussian noise
    ``noise`` x full scale (high-gain camera), point-sampled, 11x11."""
    fs, gain = 4095.0, 1e5
    rng = np.random.default_rng(seed)
    x = 4.5 + rng.uniform(-0.05, 0.05, n)
    y = 5.0 + rng.uniform(-0.5, 0.5, n)
    flux = 0.7 * fs * 2 * np.pi * 0.5**2
    rn = noise * fs * gain
    b, t = simulate_batch(
        n,
        (11, 11),
        sigma=0.5,
        flux=flux * gain,
        camera=Camera(gain=gain, read_noise=rn),
        bit_depth=12,
        sampling="point",
        x=x,
        y=y,
        rng=rng,
    )
    # the fit's and the CRLB's camera: read noise plus 1/12 ADU² quantisation
    b.camera = Camera(gain=gain, read_noise=float(np.sqrt(rn**2 + gain**2 / 12)))
    b.noise = np.full(n, np.sqrt((noise * fs) ** 2 + 1 / 12))
    cx, cy = crlb_xy(b, t.x, t.y, 0.5, 0.5, flux, 0.0, sampling="point")
    return b, t, np.sqrt(np.mean(np.r_[cx, cy] ** 2))


def _rms(o, t, sel):
    return np.sqrt(np.mean(np.r_[o["x"][sel] - t.x[sel], o["y"][sel] - t.y[sel]] ** 2))


@pytest.mark.parametrize("noise", [0.006, 0.012])
def test_fallback_fixes_two_column_spots(noise):
    """σ = 0.5 between two columns: the 5 brightest pixels span 2 columns and
    the third column is noise, so the paper path (fallback=False) fails; the
    fixed-sigma refit gives every spot a position within 1.5x the CRLB
    (free-σ CRLB of the point-sampled model) and flags SIGMA_COLLAPSE."""
    b, t, crlb = _between_columns(300, noise, seed=7)
    paper = run("fgf", b, fallback=False)
    failed = ~np.isfinite(paper["x"])
    assert failed.mean() > 0.9
    assert np.all(paper["flag"][failed] & Flag.FAILED)
    o = run("fgf", b)
    assert np.all(np.isfinite(o["x"]) & np.isfinite(o["y"]))
    sc = (o["flag"] & Flag.SIGMA_COLLAPSE) > 0
    assert sc[failed].mean() > 0.5  # the rest: pass 2 determined both widths again
    assert not np.any(o["flag"] & Flag.FAILED)
    assert _rms(o, t, np.ones(b.n, bool)) <= 1.5 * crlb
    assert _rms(o, t, sc) <= 1.5 * crlb
    assert abs(np.median(o["sigma_x"][sc]) - 0.5) < 0.05  # the profile finds the width


def test_fallback_leaves_well_sampled_spots_alone():
    """σ = 1, high SNR: every fit is healthy, so fallback on/off agree exactly
    and nothing is flagged."""
    cam = Camera(read_noise=8.0)
    b, _ = simulate_batch(
        100, (11, 11), sigma=1.0, flux=2e4, camera=cam, shot_noise=False, sampling="point", seed=5
    )
    on, off = run("fgf", b), run("fgf", b, fallback=False)
    np.testing.assert_array_equal(on["x"], off["x"])
    np.testing.assert_array_equal(on["y"], off["y"])
    assert not np.any(on["flag"] & Flag.SIGMA_COLLAPSE)
    assert not np.any(on["sigma_fixed"])
