"""Real third-party frames against other tools' published results (tests/data/SOURCE.md)."""

import os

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
    """SExtractor ran with a 64 px mesh, 3x3 filter, DETECT_THRESH 1.5 and MINAREA 5;
    spotcli with the same settings. iwcog is a Gaussian-windowed centroid like XWIN_IMAGE.

    Measured: 51 of 53 FLAGS==0 objects within 1 px (96%); median offset to XWIN about
    0.07 px. The two misses are extended, blended objects that SExtractor deblends and
    spotcli (connected components, no deblending) merges."""
    res = run_centroid(
        [data("sep", "image.fits")],
        "iwcog",
        background="mesh",
        threshold=1.5,
        smooth=True,
        min_area=5,
    )
    t = res.table.dropna(subset=["x"])
    ref = sextractor[sextractor["flags"] == 0]
    d, j = cKDTree(np.c_[t.x, t.y]).query(np.c_[ref.x, ref.y])
    ok = d < 1
    assert ok.mean() >= 0.9
    dwin = np.hypot(t.x.values[j] - ref.xwin.values, t.y.values[j] - ref.ywin.values)[ok]
    assert np.median(dwin) < 0.15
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
