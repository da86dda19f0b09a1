"""Detection front end (issue 8): noise on awkward sensors, false detections,
deblending, neighbours, hot pixels, tuning. Oracles: the simulation's truth, SEP,
photutils."""

from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera
from spotcli.centroid import run
from spotcli.detect import detect_frame, estimate_background
from spotcli.detect.badpix import find_bad_pixels
from spotcli.flags import Flag
from spotcli.settings import Settings
from spotcli.simulate import expose, render_frame


def frame(kind, rng, shape=(512, 512)):
    if kind == "16bit_offset":
        return expose(np.full(shape, 100.0), Camera(1.0, 5.0, 500.0), rng, bit_depth=16), np.sqrt(
            125 + 1 / 12
        )
    if kind == "8bit_black0":
        return expose(np.zeros(shape), Camera(1.0, 2.5, 0.0), rng, False, bit_depth=8), 2.5
    if kind == "12bit_subadu":
        img = expose(np.zeros(shape), Camera(1.0, 0.7, 100.0), rng, False, bit_depth=12)
        return img, np.sqrt(0.49 + 1 / 12)
    if kind == "hot_pixels":
        img = expose(np.full(shape, 100.0), Camera(1.0, 5.0, 500.0), rng, bit_depth=16)
        u = rng.random(shape)
        img[u < 0.001] = rng.uniform(600.0, 65535.0, int((u < 0.001).sum())).round()
        img[(u >= 0.001) & (u < 0.002)] = 0.0
        return img, np.sqrt(125 + 1 / 12)
    raise ValueError(kind)


KINDS = ["16bit_offset", "8bit_black0", "12bit_subadu", "hot_pixels"]


def detect(img, sat=65535.0, **kw):
    return detect_frame(img, None, Settings(**kw), sat)


@pytest.mark.parametrize("kind", KINDS)
def test_noise_matches_truth_on_every_sensor_kind(kind):
    """σ within 5 % of the truth (σ² + 1/12 for quantised data) globally and in every
    mesh box; SEP's global rms is the oracle where it is right (unclipped frames)."""
    import sep

    img, true = frame(kind, np.random.default_rng(1))
    g = estimate_background(img)
    assert g.global_rms == pytest.approx(true, rel=0.05)
    m = estimate_background(img, mode="mesh", box=64)
    assert m.rms.min() > 0.85 * true and m.rms.max() < 1.15 * true
    s = sep.Background(np.ascontiguousarray(img, dtype=np.float64))
    if kind == "8bit_black0":
        assert s.globalrms < 0.5 * true  # the warning: SEP collapses on clipped data
    elif kind != "12bit_subadu":
        assert g.global_rms == pytest.approx(s.globalrms, rel=0.05)


def test_mesh_never_collapses_on_8bit_frames_and_constant_frames_are_named():
    rng = np.random.default_rng(2)
    img = expose(np.zeros((256, 256)), Camera(1.0, 0.3, 0.0), rng, False, bit_depth=8)
    img[:128] = 0  # a box of only zeros next to quantised noise
    m = estimate_background(img, mode="mesh", box=32)
    assert np.all(m.rms > 0) and np.all(np.isfinite(m.rms))
    nan = expose(np.full((256, 256), 50.0), Camera(1.0, 3.0, 10.0), rng, bit_depth=8)
    nan[64:192, 64:192] = np.nan
    m = estimate_background(nan, mode="mesh", box=32)
    assert np.all(m.rms > 0) and m.global_rms == pytest.approx(np.sqrt(59 + 1 / 12), rel=0.1)
    with pytest.raises(ValueError, match="constant frame"):
        detect(np.full((64, 64), 7.0))


@pytest.mark.parametrize("kind", KINDS)
def test_pure_noise_gives_no_false_detections_at_the_default_threshold(kind):
    """Target ≤ 1 per Mpx (benchmarks/detection.py: ≤ 0.32/Mpx on 6 Mpx); here 1 Mpx."""
    rng = np.random.default_rng(3)
    n = sum(detect(frame(kind, rng)[0])[1].n for _ in range(4))
    assert n <= 1


def test_photutils_and_sep_flood_on_clipped_8bit_noise_where_spotcli_does_not():
    """photutils (Background2D + detect_sources on the same 3×3-filtered image at the
    same threshold) floods on the clipped frame; spotcli's noise does not collapse."""
    from photutils.background import Background2D
    from photutils.segmentation import detect_sources
    from scipy.ndimage import convolve

    from spotcli.detect.components import SEXTRACTOR_KERNEL

    img = frame("8bit_black0", np.random.default_rng(4))[0]
    bkg = Background2D(img, 64, filter_size=3)
    conv = convolve(img - bkg.background, SEXTRACTOR_KERNEL, mode="reflect")
    seg = detect_sources(conv, 2.0 * bkg.background_rms, n_pixels=5)
    assert seg is not None and seg.n_labels > 100
    assert detect(img, 255.0, threshold=2.0)[1].n == 0


def pair_frame(rng, sep_px, flux=2e4):
    a = rng.uniform(0, np.pi)
    cx, cy = 32 + rng.uniform(-0.5, 0.5, 2)
    x = np.array([cx - sep_px / 2 * np.cos(a), cx + sep_px / 2 * np.cos(a)])
    y = np.array([cy - sep_px / 2 * np.sin(a), cy + sep_px / 2 * np.sin(a)])
    img = expose(render_frame((64, 64), x, y, 1.2, 1.2, flux, 100.0), Camera(1, 5, 100), rng)
    return img, x, y


def both_found(px, py, x, y):
    if len(px) < 2:
        return False
    d = np.hypot(np.asarray(px)[:, None] - x, np.asarray(py)[:, None] - y)
    return bool((d.min(axis=0) < 1.5).all() and d.argmin(axis=0)[0] != d.argmin(axis=0)[1])


@pytest.mark.parametrize("sep_px", [4.0, 5.0])
def test_pairs_of_equal_stars_are_deblended_at_least_as_often_as_by_sep(sep_px):
    """Issue goal: both found ≥ SEP's deblender and ≥ 0.9 at 4 px (σ 1.2 px)."""
    import sep

    rng = np.random.default_rng(5)
    ours = theirs = 0
    for _ in range(20):
        img, x, y = pair_frame(rng, sep_px)
        bg, det, batches = detect(img)
        ours += both_found(det.peak_x, det.peak_y, x, y)
        d = np.ascontiguousarray(img, dtype=np.float64)
        b = sep.Background(d)
        o = sep.extract(d - b.back(), 5.0, err=b.globalrms)
        theirs += both_found(o["x"], o["y"], x, y)
    assert ours >= 18 and ours >= theirs
    # the last frame: siblings share a parent and carry DEBLENDED
    if det.n == 2:
        assert det.parent.tolist() == [0, 0]
        assert (det.flag & Flag.DEBLENDED).all()


def test_cutouts_carry_footprint_others_and_neighbours_and_moments_mask_the_neighbour():
    rng = np.random.default_rng(6)
    img, x, y = pair_frame(rng, 4.5)
    _, det, batches = detect(img, window=11)
    assert det.n == 2
    ((idx, b),) = batches
    assert b.footprint is not None and b.others is not None and b.neighbors is not None
    assert not (b.footprint & b.others).any()
    assert (b.flag & Flag.NEIGHBOR).all()
    # neighbour peak in cutout coordinates = the other spot's peak pixel
    for k in range(2):
        nb = b.neighbors[k, 0]
        other = 1 - k
        assert nb[0] + b.x0[k] == det.peak_x[idx[other]]
        assert nb[1] + b.y0[k] == det.peak_y[idx[other]]
    out = run("iwcog", b)
    d = np.hypot(out["x"][:, None] - x, out["y"][:, None] - y).min(axis=1)
    assert (d < 0.3).all()


@pytest.mark.parametrize("sigma", [0.3, 0.5])
def test_undersampled_spots_survive_the_hot_pixel_finder(sigma):
    """σ 0.3-0.5 px spots put 47-82 % of their light in one pixel; their peak pixel
    must not be taken for a hot pixel (centred on the pixel = worst case)."""
    rng = np.random.default_rng(7)
    c = np.arange(8) * 30 + 15.0
    x, y = (v.ravel() for v in np.meshgrid(c, c))
    img = expose(
        render_frame((256, 256), x, y, sigma, sigma, 3000.0, 100.0), Camera(1, 5, 100), rng
    )
    bg = estimate_background(img)
    hot = find_bad_pixels(img, bg.level, bg.rms)
    assert not hot[y.astype(int), x.astype(int)].any()
    _, det, _ = detect(img)
    assert det.n == x.size


def test_hot_and_dead_pixels_are_masked_and_every_spot_still_found():
    """Issue goal: with 3 % bad pixels (0 or saturation) every spot is found and cg keeps
    ≤ 1.2× its clean accuracy (end to end: detection + cutout + method)."""
    rng = np.random.default_rng(8)
    cam = Camera(1.0, 5.0, 100.0)
    err = {0.0: [], 0.03: []}
    found = 0
    for _ in range(40):
        x0, y0 = 20 + rng.uniform(-0.5, 0.5, 2)
        clean = expose(
            render_frame((41, 41), [x0], [y0], 1.2, 1.2, 5000.0, 50.0), cam, rng, bit_depth=16
        )
        for frac in err:
            img = clean.copy()
            hit = rng.random(img.shape) < frac
            img[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0.0, 65535.0)
            _, det, batches = detect(img, window=11)
            k = np.argmin(np.hypot(det.peak_x - x0, det.peak_y - y0)) if det.n else None
            if frac and k is not None and np.hypot(det.peak_x[k] - x0, det.peak_y[k] - y0) <= 1.5:
                found += 1
            for idx, b in batches:
                j = np.flatnonzero(idx == k)
                if j.size:
                    o = run("cg", b.take(j))
                    err[frac].append(np.hypot(o["x"][0] - x0, o["y"][0] - y0))
                    if frac:
                        assert (
                            b.flag[j[0]] & Flag.BAD_PIXEL
                            or not hit[
                                b.y0[j[0]] : b.y0[j[0]] + 11, b.x0[j[0]] : b.x0[j[0]] + 11
                            ].any()
                        )
    assert found == 40
    rms = {f: np.sqrt(np.mean(np.square(e))) for f, e in err.items()}
    assert rms[0.03] <= 1.2 * rms[0.0]


def test_flood_of_detections_sets_one_warning_line():
    img = frame("8bit_black0", np.random.default_rng(9), (256, 256))[0]
    _, det, _ = detect(img, 255.0, threshold_adu=0.5, min_area=1, smooth=False)
    assert det.warning and "\n" not in det.warning and "--threshold" in det.warning
    assert detect(img, 255.0)[1].warning is None
    # a dense real frame (344 colloids, trackpy) is not a flood
    from pathlib import Path

    from spotcli.io import read_image

    dense = read_image(str(Path(__file__).parent / "data" / "trackpy" / "T76S3F00001.png"))
    dense = dense.max() - dense.astype(np.float64)
    _, det, _ = detect(dense, 255.0, background="mesh", threshold=1.5)
    assert det.n > 300 and det.warning is None


def test_tuning_uses_only_eligible_spots():
    """The issue's example: an 8-bit, black-level-0 frame with one real spot and noise
    blobs must not tune tc's σ to the blobs; the value matches the clean-spot fit."""
    from spotcli.centroid.template import fit_gaussian
    from spotcli.centroid.tuning import eligible, tune

    rng = np.random.default_rng(10)
    truth = render_frame((96, 96), [48.3], [40.6], 1.15, 1.15, 1.5e4, 20.0)
    blobs = render_frame((96, 96), [20.0, 75.0], [70.0, 20.0], 0.6, 0.6, 300.0, 0.0)
    img = expose(truth + blobs, Camera(10.0, 25.0, 0.0), rng, bit_depth=8)
    _, det, batches = detect(img, 255.0, threshold=1.0, min_area=2)
    bs = [b for _, b in batches]
    assert sum(b.n for b in bs) >= 2  # the blobs are detected at this low threshold ...
    assert sum(int(eligible(b).sum()) for b in bs) == 1  # ... but not eligible
    res = tune("tc", {}, bs)
    assert res["sigma"]["count"] == 1
    b = [b for b in bs if eligible(b).any()][0]
    ref = fit_gaussian(b.data[eligible(b)], b.mask[eligible(b)])["sigma"][0]
    assert res["sigma"]["value"] == pytest.approx(ref, rel=1e-6)
    assert res["sigma"]["value"] == pytest.approx(np.sqrt(1.15**2 + 1 / 12), rel=0.1)
    assert tune("tc", {"sigma": 1.0}, bs) == {}
    empty = tune("tc", {}, [b.take(np.flatnonzero(~eligible(b))) for b in bs])
    assert empty["sigma"]["count"] == 0


def test_saturated_star_peak_is_the_plateau_centre():
    rng = np.random.default_rng(12)
    img = expose(
        render_frame((64, 64), [30.3], [33.6], 1.0, 1.0, 3e4, 1.0),
        Camera(1, 2.5, 0),
        rng,
        bit_depth=8,
    )
    assert (img == 255).sum() > 4
    _, det, _ = detect(img, 255.0)
    assert det.n == 1
    assert abs(det.peak_x[0] - 30.3) <= 1 and abs(det.peak_y[0] - 33.6) <= 1


def test_auto_background_uses_the_mesh_on_vignetting_and_the_global_level_on_a_beam():
    rng = np.random.default_rng(13)
    yy, xx = np.mgrid[0:512, 0:512]
    vignetted = 20.0 + 6.0 * np.exp(-((xx - 256) ** 2 + (yy - 256) ** 2) / (2 * 200.0**2))
    img = expose(vignetted, Camera(1, 2.0, 0), rng, bit_depth=8)
    assert estimate_background(img, mode="auto").mode == "mesh"
    beam = render_frame((512, 512), [256.0], [256.0], 60.0, 60.0, 3e7, 2.0)
    img = expose(beam, Camera(1, 1.0, 0), rng, bit_depth=8)
    assert estimate_background(img, mode="auto").mode == "global"
    _, det, _ = detect(img, 255.0)
    assert det.n == 1
    flat = expose(np.full((512, 512), 20.0), Camera(1, 2.0, 0), rng, bit_depth=8)
    assert estimate_background(flat, mode="auto").mode == "global"


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_slow_false_detections_per_mpx_on_16_mpx_of_noise(kind):
    """The benchmark's figure at full size: <= 1 false detection per Mpx (issue goal)."""
    rng = np.random.default_rng(14)
    n = sum(detect(frame(kind, rng, (1024, 1024))[0])[1].n for _ in range(16))
    assert n / 16.8 <= 1.0


@pytest.mark.slow
def test_slow_pair_recall_at_4px_beats_sep_over_200_pairs():
    import sep

    rng = np.random.default_rng(15)
    ours = theirs = 0
    for _ in range(200):
        img, x, y = pair_frame(rng, 4.0)
        det = detect(img)[1]
        ours += both_found(det.peak_x, det.peak_y, x, y)
        d = np.ascontiguousarray(img, dtype=np.float64)
        b = sep.Background(d)
        o = sep.extract(d - b.back(), 5.0, err=b.globalrms)
        theirs += both_found(o["x"], o["y"], x, y)
    assert ours >= 0.9 * 200 and ours >= theirs


@pytest.mark.parametrize(
    "name", ["astigmatic_beam_profile.png", "t-hene.png"], ids=["astigmatic", "t-hene"]
)
def test_no_bad_pixels_inside_a_real_laser_beam(name, monkeypatch):
    """Speckle and fringes 10-15 % below their neighbours in a beam's core are light, not
    dead pixels (the σ-only test flagged 379 on the astigmatic beam). Beam = the frame
    smoothed by a σ = 3 px Gaussian above 13.5 % of its maximum over the background
    (the 1/e² contour). The row-0
    camera-metadata pixels of t-hene lie outside it and may stay flagged."""
    import cv2

    from spotcli.detect import badpix

    path = Path(__file__).parent / "data" / "laserbeamsize" / name
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float64)
    bg, det, _ = detect(img)
    med = cv2.GaussianBlur(img, (0, 0), 3.0) - bg.global_level
    beam = med > 0.135 * med.max()
    assert beam.sum() > 1000
    hot = det.hot if det.hot is not None else np.zeros(img.shape, bool)
    assert not (hot & beam).any(), f"{int((hot & beam).sum())} bad pixels in the beam"
    # the test can fail: without the ratio criterion the astigmatic core is riddled
    monkeypatch.setattr(badpix, "DEAD_RATIO", np.inf)
    old = find_bad_pixels(img, bg.level, bg.rms)
    if name.startswith("astigmatic"):
        assert (old & beam).sum() > 100
