"""iso11146 against laserbeamsize (the oracle, run here and its published 2.5.0
numbers) and against the analytic D4σ = 4σ of elliptical Gaussians."""

from __future__ import annotations

import numpy as np
import pytest

from spotcli.batch import from_cutouts
from spotcli.centroid import run
from spotcli.flags import Flag

lbs = pytest.importorskip("laserbeamsize")


def gauss(shape, xc, yc, sx, sy, theta_deg, peak=1000.0):
    """Point-sampled elliptical Gaussian; ``sx`` along the axis at ``theta`` (from +x toward +y)."""
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    t = np.radians(theta_deg)
    u = (xx - xc) * np.cos(t) + (yy - yc) * np.sin(t)
    v = -(xx - xc) * np.sin(t) + (yy - yc) * np.cos(t)
    return peak * np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))


def lbs_beam(img):
    x, y, dmaj, dmin, phi = lbs.beam_size(img)
    return x, y, dmaj, dmin, -np.degrees(phi)  # lbs: CCW with y up; ours: +x toward +y


def one(img, **params):
    out = run("iso11146", from_cutouts(img), **params)
    return {k: v[0] for k, v in out.items()}


def test_t_hene_published(data_dir):
    """laserbeamsize 2.5.0 on t-hene: (651.3, 491.8), 368.7 / 346.5 px."""
    import cv2

    img = cv2.imread(str(data_dir / "laserbeamsize" / "t-hene.png"), cv2.IMREAD_UNCHANGED)
    o = one(img.astype(float))
    assert abs(o["x"] - 651.26) < 0.1 and abs(o["y"] - 491.84) < 0.1
    assert o["d_major"] == pytest.approx(368.74, rel=0.003)
    assert o["d_minor"] == pytest.approx(346.54, rel=0.003)
    # the 3-diameter area is taller than the 960-row frame
    assert o["flag"] & Flag.CLIPPED


def test_t_hene_pipeline(data_dir):
    """Through detection and the auto window (bbox × 6): the beam's row.

    With ``--no-hot-pixels`` the pixels are laserbeamsize's: its published
    numbers within 1.5 px and 3 % (also iso11146's default: Method.settings). With
    ``--hot-pixels`` detection masks the 3 corrupt
    pixels in the top-left corner (193, 210, 168 ADU among 0-5), which
    laserbeamsize counts into its corner noise: the oracle is then
    laserbeamsize on the frame with those pixels replaced (run here)."""
    import cv2

    from spotcli.pipeline import execute

    path = data_dir / "laserbeamsize" / "t-hene.png"

    def beam(**kw):
        t = execute([str(path)], "iso11146", output=None, jobs=1, **kw).table
        ok = t[np.isfinite(t["x"])]
        return ok.loc[ok["npix"].idxmax()]

    row = beam(hot_pixels=False)
    assert np.hypot(row["x"] - 651.26, row["y"] - 491.84) < 1.5
    assert row["d_major"] == pytest.approx(368.74, rel=0.03)
    assert row["d_minor"] == pytest.approx(346.54, rel=0.03)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(float)
    assert img[0, :3].min() > 150 and img[0, 3:6].max() < 10
    img[0, :3] = img[0, 3:6].mean()
    x, y, dmaj, dmin, _ = lbs_beam(img)
    row = beam(hot_pixels=True)
    assert np.hypot(row["x"] - x, row["y"] - y) < 0.1
    assert row["d_major"] == pytest.approx(dmaj, rel=0.002)
    assert row["d_minor"] == pytest.approx(dmin, rel=0.002)
    assert dmaj > 1.04 * 368.74  # the 3 pixels moved laserbeamsize's D4σ by > 4 %


def test_bad_pixels_interpolated_and_others():
    """Masked pixels inside the beam are interpolated (not dropped); ``others``
    pixels are kept by default and dropped with others=exclude."""
    rng = np.random.default_rng(9)
    img = 10.0 + gauss((121, 121), 60.2, 59.7, 12.0, 8.0, 35.0) + rng.normal(0, 1.0, (121, 121))
    ref = one(img)
    mask = np.ones_like(img, dtype=bool)
    mask[rng.integers(30, 90, 150), rng.integers(30, 90, 150)] = False  # scattered core pixels
    mask[55:58, 62:66] = False  # and a hole
    out = run("iso11146", from_cutouts(img, mask=mask))
    assert out["d_major"][0] == pytest.approx(ref["d_major"], rel=0.003)
    assert out["d_minor"][0] == pytest.approx(ref["d_minor"], rel=0.003)
    assert abs(out["x"][0] - ref["x"]) < 0.02
    b = from_cutouts(img + 500.0 * (np.hypot(*np.mgrid[-60:61, -60:61] - 20.0) < 3))
    b.others = np.hypot(*np.mgrid[-60:61, -60:61] - 20.0)[None] < 4
    inc = run("iso11146", b)
    exc = run("iso11146", b, others="exclude")
    assert exc["d_major"][0] == pytest.approx(ref["d_major"], rel=0.01)
    assert inc["d_major"][0] > exc["d_major"][0] * 1.02


def test_astigmatic_published(real_data_dir):
    """laserbeamsize 2.5.0 on the astigmatic beam: (365.8, 260.8), 232.9 / 65.3 px."""
    img = np.load(real_data_dir / "laserbeamsize" / "astigmatic_beam_profile.npy")
    o = one(img)
    assert abs(o["x"] - 365.84) < 0.1 and abs(o["y"] - 260.79) < 0.1
    assert o["d_major"] == pytest.approx(232.92, rel=0.003)
    assert o["d_minor"] == pytest.approx(65.30, rel=0.005)
    assert abs(abs(o["phi"]) - 89.1) < 0.5


def test_astigmatic_pipeline_global_background(real_data_dir):
    """Through detection with --background global: the published numbers within
    0.1 px and 0.5 % (the pixels detection masks in the core are interpolated)."""
    from spotcli.pipeline import execute

    path = real_data_dir / "laserbeamsize" / "astigmatic_beam_profile.tif"
    t = execute([str(path)], "iso11146", output=None, jobs=1, background="global").table
    row = t.loc[t["npix"].idxmax()]
    assert np.hypot(row["x"] - 365.84, row["y"] - 260.79) < 0.1
    assert row["d_major"] == pytest.approx(232.92, rel=0.005)
    assert row["d_minor"] == pytest.approx(65.30, rel=0.005)


@pytest.mark.parametrize(
    "sx, sy, theta",
    [
        (30.0, 12.0, 0.0),
        (25.0, 10.0, 30.0),
        (40.0, 38.0, -60.0),
        (3.0, 1.5, 45.0),
        (1.6, 1.2, 80.0),
    ],
)
def test_gaussian_analytic_and_lbs(sx, sy, theta):
    """D4σ = 4σ along the principal axes, φ = the axis angle, and laserbeamsize agrees."""
    rng = np.random.default_rng(7)
    side = int(12 * sx) | 1
    xc, yc = side / 2 + 0.37, side / 2 - 0.21
    img = 20.0 + gauss((side, side), xc, yc, sx, sy, theta) + rng.normal(0, 1.0, (side, side))
    o = one(img)
    assert abs(o["x"] - xc) < 0.02 * sx and abs(o["y"] - yc) < 0.02 * sx
    assert o["d_major"] == pytest.approx(4 * sx, rel=0.02)
    assert o["d_minor"] == pytest.approx(4 * sy, rel=0.02)
    assert o["d_minor"] / o["d_major"] == pytest.approx(sy / sx, rel=0.03)  # ISO ellipticity
    assert o["b"] / o["a"] == pytest.approx(o["d_minor"] / o["d_major"])
    if sx / sy > 1.2:
        assert abs((o["phi"] - theta + 90) % 180 - 90) < 1.0
    x, y, dmaj, dmin, _ = lbs_beam(img)
    assert np.hypot(o["x"] - x, o["y"] - y) < 0.05 * sx
    assert o["d_major"] == pytest.approx(dmaj, rel=0.02)
    assert o["d_minor"] == pytest.approx(dmin, rel=0.02)


def test_non_gaussian_beam_against_lbs():
    """A flat-topped, off-centre, rotated super-Gaussian plus a weak side lobe."""
    rng = np.random.default_rng(3)
    h, w = 300, 400
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    t = np.radians(25.0)
    u = (xx - 210.3) * np.cos(t) + (yy - 140.8) * np.sin(t)
    v = -(xx - 210.3) * np.sin(t) + (yy - 140.8) * np.cos(t)
    beam = 800.0 * np.exp(-(((u / 45.0) ** 2 + (v / 25.0) ** 2) ** 2))
    beam += 60.0 * np.exp(-((xx - 260) ** 2 + (yy - 170) ** 2) / (2 * 12.0**2))
    img = 30.0 + beam + rng.normal(0, 3.0, (h, w))
    o = one(img)
    x, y, dmaj, dmin, phi = lbs_beam(img)
    assert np.hypot(o["x"] - x, o["y"] - y) < 0.1
    assert o["d_major"] == pytest.approx(dmaj, rel=0.005)
    assert o["d_minor"] == pytest.approx(dmin, rel=0.005)
    assert abs(o["phi"] - phi) < 0.5


def test_clipped_by_frame_matches_lbs_on_the_frame():
    """A beam at the frame edge: the window reaches outside (masked pixels), which must
    give what laserbeamsize gives on the frame itself."""
    rng = np.random.default_rng(5)
    frame = 10.0 + gauss((200, 260), 40.0, 90.0, 22.0, 15.0, 20.0) + rng.normal(0, 1.0, (200, 260))
    pad = 80
    win = np.zeros((200 + 2 * pad, 260 + 2 * pad))
    mask = np.zeros_like(win, dtype=bool)
    win[pad:-pad, pad:-pad] = frame
    mask[pad:-pad, pad:-pad] = True
    out = run("iso11146", from_cutouts(win, x0=-pad, y0=-pad, mask=mask, noise=1.0))
    x, y, dmaj, dmin, _ = lbs_beam(frame)
    assert np.hypot(out["x"][0] - x, out["y"][0] - y) < 0.05
    assert out["d_major"][0] == pytest.approx(dmaj, rel=0.002)
    assert out["d_minor"][0] == pytest.approx(dmin, rel=0.002)
    assert out["flag"][0] & Flag.CLIPPED


def test_batch_equals_one_by_one_and_failures():
    rng = np.random.default_rng(11)
    imgs = [
        5.0
        + gauss((41, 41), 20.3 + k * 0.1, 19.8, 2.0 + k, 1.5 + 0.5 * k, 15.0 * k)
        + rng.normal(0, 0.5, (41, 41))
        for k in range(4)
    ]
    imgs.append(np.full((41, 41), 5.0))  # nothing there: FAILED, NaN
    batch = from_cutouts(np.stack(imgs), x0=[0, 100, 200, 300, 400], y0=7)
    out = run("iso11146", batch)
    for k, img in enumerate(imgs[:4]):
        o = run("iso11146", from_cutouts(img, x0=100 * k, y0=7))
        for key in ("x", "y", "d_major", "d_minor", "phi"):
            assert out[key][k] == pytest.approx(o[key][0], rel=1e-9, abs=1e-9)
    assert out["flag"][4] & Flag.FAILED and np.isnan(out["x"][4])
    assert np.isnan(out["d_major"][4])


def test_bad_parameters():
    b = from_cutouts(gauss((21, 21), 10, 10, 2, 2, 0))
    with pytest.raises(ValueError, match="'k'"):
        run("iso11146", b, k=-1.0)
    with pytest.raises(ValueError, match="'corner_fraction'"):
        run("iso11146", b, corner_fraction=0.5)
    from spotcli.centroid.registry import get, parse_params

    # every parameter is declared, so -p reaches it from the command line
    items = ["others=auto", "area=ellipse", "background=corners", "k=2.5", "max_iter=30"]
    assert parse_params(get("iso11146"), items)["others"] == "auto"


def test_shack_hartmann_grid_through_pipeline():
    """A lenslet-array frame: neighbouring spots inside the 6×bbox windows are other
    detections of about the spot's own flux, dropped by others=auto (the default):
    D4σ = 4σ; with others=include they would be counted in."""
    from spotcli.pipeline import execute

    rng = np.random.default_rng(4)
    h = w = 160
    img = 50.0 + rng.normal(0, 2.0, (h, w))
    centres = [
        (20.0 + 24 * i + 0.3 * j, 20.0 + 24 * j + 0.2 * i) for i in range(6) for j in range(6)
    ]
    for cx, cy in centres:
        img += gauss((h, w), cx, cy, 2.4, 1.8, 30.0, peak=3000.0)
    t = execute([img], "iso11146", output=None, jobs=1, warn=lambda m: None)  # others=auto
    t = t.table
    assert len(t) == 36
    inner = t[(t["x"] > 30) & (t["x"] < 130) & (t["y"] > 30) & (t["y"] < 130)]
    assert len(inner) >= 9
    assert np.allclose(inner["d_major"], 4 * 2.4, rtol=0.03)
    assert np.allclose(inner["d_minor"], 4 * 1.8, rtol=0.03)
    ref = np.array(centres)
    d = np.hypot(
        inner["x"].to_numpy()[:, None] - ref[:, 0], inner["y"].to_numpy()[:, None] - ref[:, 1]
    )
    assert d.min(axis=1).max() < 0.05
    t2 = execute(
        [img], "iso11146", {"others": "include"}, output=None, jobs=1, warn=lambda m: None
    ).table
    inner2 = t2[(t2["x"] > 30) & (t2["x"] < 130) & (t2["y"] > 30) & (t2["y"] < 130)]
    assert inner2["d_major"].median() > 1.2 * 4 * 2.4  # the neighbours would be counted in
