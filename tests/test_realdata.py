"""Real third-party frames against other tools' published results (tests/data/SOURCE.md)."""

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from spotcli.pipeline import run_centroid

DATA = os.path.join(os.path.dirname(__file__), "data")


def data(*parts):
    return os.path.join(DATA, *parts)


@pytest.fixture(scope="module")
def sextractor():
    cat = np.loadtxt(data("sep", "image.cat"))
    # Columns: NUMBER X_IMAGE Y_IMAGE XWIN_IMAGE YWIN_IMAGE ... FLAGS (1-based positions).
    return pd.DataFrame(
        {
            "x": cat[:, 1] - 1,
            "y": cat[:, 2] - 1,
            "xwin": cat[:, 3] - 1,
            "ywin": cat[:, 4] - 1,
            "flags": cat[:, -1].astype(int),
        }
    )


def test_sep_field_against_sextractor_catalogue(sextractor):
    """SExtractor ran with a 64 px mesh, 3x3 filter, DETECT_THRESH 1.5, MINAREA 5 and
    DEBLEND_MINCONT 1.0 (deblending off); spotcli with the same settings. iwcog is a
    Gaussian-windowed centroid like XWIN_IMAGE.

    Measured: 51 of 53 FLAGS==0 objects within 1 px (96%, as before issue 8); median
    distance to XWIN of those 0.078 px (0.073 before: the new noise estimate, 1.003x
    SExtractor's rms map against 1.023x, changes footprints and so the auto windows).
    The two misses are extended, blended objects. With spotcli's default deblending
    (contrast 0.005) one more object is split: 50/53."""
    res = run_centroid(
        [data("sep", "image.fits")],
        "iwcog",
        background="mesh",
        threshold=1.5,
        smooth=True,
        min_area=5,
        deblend_cont=1.0,
    )
    t = res.table.dropna(subset=["x"])
    ref = sextractor[sextractor["flags"] == 0]
    d, j = cKDTree(np.c_[t.x, t.y]).query(np.c_[ref.x, ref.y])
    ok = d < 1
    assert ok.sum() >= 51  # not worse than before issue 8
    dwin = np.hypot(t.x.values[j] - ref.xwin.values, t.y.values[j] - ref.ywin.values)[ok]
    assert np.median(dwin) < 0.1
    # No systematic shift: a 1-based/0-based slip would show up as 1 px here.
    assert abs(np.median(t.x.values[j][ok] - ref.xwin.values[ok])) < 0.05
    assert abs(np.median(t.y.values[j][ok] - ref.ywin.values[ok])) < 0.05


def test_sep_global_background_matches_sextractor_level():
    """The global clipped median and MAD sigma agree with SEP's global background and rms
    (SEP is SExtractor's background algorithm as a library) on the same real frame."""
    import sep

    from spotcli.detect import estimate_background
    from spotcli.io import read_image

    img = read_image(data("sep", "image.fits"))
    ours = estimate_background(img)
    theirs = sep.Background(np.ascontiguousarray(img, dtype=np.float64))
    assert ours.global_level == pytest.approx(theirs.globalback, rel=0.01)
    assert ours.global_rms == pytest.approx(theirs.globalrms, rel=0.1)


def test_laserbeamsize_hene_centre():
    """laserbeamsize's ISO 11146 centre of t-hene.pgm is (651, 492), printed rounded to integers.
    The CG of the connected component (whole beam) lands within 0.5 px of it."""
    res = run_centroid([data("laserbeamsize", "t-hene.png")], "cg", min_area=1000)
    t = res.table
    assert len(t) == 1
    x, y = t.x.iloc[0], t.y.iloc[0]
    assert abs(x - 651) <= 0.5 and abs(y - 492) <= 0.5


def test_trackpy_colloids_inverted_against_trackpy_locate():
    """trackpy's tp.locate(invert(T76S3F00001.png), 9, minmass=140) positions (344 particles)
    against spotcli --invert --background mesh --smooth --threshold 3 -m iwcog --window 9.

    Measured: 95% matched within 1 px, median distance 0.14 px, median offset < 0.01 px."""
    ref = pd.read_csv(data("trackpy", "expected_locate_frame1.csv"))  # columns y, x
    res = run_centroid(
        [data("trackpy", "T76S3F00001.png")],
        "iwcog",
        invert=True,
        background="mesh",
        threshold=3,
        smooth=True,
        window=9,
    )
    t = res.table.dropna(subset=["x"])
    d, j = cKDTree(np.c_[t.x, t.y]).query(np.c_[ref.x, ref.y])
    ok = d < 1
    assert ok.mean() > 0.9
    assert np.median(d[ok]) < 0.2
    assert abs(np.median(t.x.values[j][ok] - ref.x[ok])) < 0.03
    assert abs(np.median(t.y.values[j][ok] - ref.y[ok])) < 0.03


def test_stuck_probes_read_as_a_five_frame_sequence():
    """The (cropped) ImageJ stack of stuck probes: 5 frames, the same spots in each, and the
    frame-to-frame scatter of a static spot far below a pixel."""
    res = run_centroid([data("trackpy", "stuck_crop.tif")], "cg", window=7)
    t = res.table.dropna(subset=["x"])
    assert res.frames == 5 and sorted(t.frame_in_file.unique()) == [0, 1, 2, 3, 4]
    counts = t.groupby("frame").size()
    assert counts.nunique() == 1 and counts.iloc[0] >= 3
    first = t[t.frame == 0]
    for f in range(1, 5):
        other = t[t.frame == f]
        d, _ = cKDTree(np.c_[other.x, other.y]).query(np.c_[first.x, first.y])
        assert np.median(d) < 0.5


# ----------------------------------------------------------------------------- issue 8
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def _sep_count(img, thresh, minarea=5):
    import sep

    d = np.ascontiguousarray(img, dtype=np.float64)
    b = sep.Background(d)
    return len(sep.extract(d - b.back(), thresh, err=b.globalrms, minarea=minarea))


def test_hene_beam_is_one_spot_at_default_settings():
    """Issue 8: t-hene.pgm gave 227 rows; at default settings it is one spot whose CG is
    within 1 px of laserbeamsize's ISO 11146 centre (651, 492)."""
    t = run_centroid([data("laserbeamsize", "t-hene.png")], "cg").table
    assert len(t) == 1
    assert abs(t.x.iloc[0] - 651) <= 1 and abs(t.y.iloc[0] - 492) <= 1


def test_shack_hartmann_grid_no_more_detections_than_sep_and_every_lenslet_found():
    """A simulated 127-lenslet hexagonal Shack-Hartmann frame (8-bit, black level 0, one
    hot pixel in 1000): detections within SEP's count +15 % at the same threshold, every
    lenslet found within 1 px."""
    from spotcli.batch import Camera
    from spotcli.detect import detect_frame
    from spotcli.settings import Settings
    from spotcli.simulate import expose, render_frame

    rng = np.random.default_rng(11)
    pts = [(i + 0.5 * (j % 2), j * np.sqrt(3) / 2) for j in range(-7, 8) for i in range(-7, 8)]
    pts = np.array([p for p in pts if np.hypot(*p) <= 6.2]) * 28 + 200
    x = pts[:, 0] + rng.normal(0, 1.5, len(pts))
    y = pts[:, 1] + rng.normal(0, 1.5, len(pts))
    img = expose(
        render_frame((400, 400), x, y, 1.6, 1.6, 2e4, 2.0), Camera(8, 16, 0), rng, bit_depth=8
    )
    hot = rng.random(img.shape) < 0.001
    img[hot] = 255
    from spotcli.centroid import run

    _, det, batches = detect_frame(img, None, Settings(), 255.0)
    assert det.n <= 1.15 * _sep_count(img, Settings().threshold)
    cx = np.concatenate([run("cg", b)["x"] for _, b in batches])
    cy = np.concatenate([run("cg", b)["y"] for _, b in batches])
    d, _ = cKDTree(np.c_[cx, cy]).query(np.c_[x, y])
    assert (d <= 1.0).all()


def test_star_tracker_crop_gives_few_spots_and_keeps_stars_sep_and_daofinder_agree_on():
    """The cedar-detect 8-bit crop at --threshold 3: a handful of spots (not thousands);
    every star SEP (σ = P84.13 - P50) and DAOStarFinder both find is kept."""
    import sep
    from photutils.detection import DAOStarFinder

    from spotcli.io import read_image

    img = read_image(data("cedar-detect", "test_5mp_g100_e100ms_crop.bmp")).astype(np.float64)
    t = run_centroid([data("cedar-detect", "test_5mp_g100_e100ms_crop.bmp")], "cg", threshold=3)
    assert 1 <= len(t.table) <= 30
    d = np.ascontiguousarray(img)
    b = sep.Background(d)
    p50, p84 = np.percentile(d, [50, 84.13])
    o = sep.extract(d - b.back(), 3.0, err=p84 - p50, minarea=5)
    dao = DAOStarFinder(fwhm=3.0, threshold=3 * (p84 - p50))(d - b.back())
    a = np.c_[o["x"], o["y"]]
    dd, _ = cKDTree(np.c_[dao["x_centroid"], dao["y_centroid"]]).query(a)
    agreed = a[dd < 2]
    assert len(agreed) >= 1
    dd, _ = cKDTree(np.c_[t.table.x, t.table.y]).query(agreed)
    assert (dd < 2).all()


@pytest.mark.skipif(not (SHARED / "cedar-detect").is_dir(), reason="shared data not present")
def test_cedar_jpegs_with_mesh_background_are_processed_within_half_to_twice_sep():
    """Issue 8: 7 of 8 cedar JPEGs were skipped as constant frames with --background mesh.
    Now all are processed and the detections are within 0.5-2x SEP's (same threshold)."""
    from spotcli.io import read_image

    files = sorted((SHARED / "cedar-detect").glob("*.jpg"))
    res = run_centroid([str(f) for f in files], None, background="mesh")
    assert res.frames == len(files) and not res.skipped
    counts = res.table.groupby("file").size()
    for f in files:
        ref = _sep_count(read_image(str(f)).astype(np.float64), 3.0)
        assert 0.5 * ref <= counts[str(f)] <= 2 * ref
