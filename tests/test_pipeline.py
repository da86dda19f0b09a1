"""End to end on simulated sequences: detection completeness, positions against truth,
mesh background against a known gradient, and frame-level error handling."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from spotcli.batch import Camera
from spotcli.detect import detect, estimate_background
from spotcli.flags import Flag
from spotcli.io import write_frames
from spotcli.pipeline import COLUMNS, execute, run_centroid
from spotcli.simulate import expose, render_frame, simulate_sequence, spot_fraction


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq")
    simulate_sequence(
        out,
        frames=4,
        shape=(128, 160),
        spots=20,
        min_sep=14,
        sigma_x=1.2,
        flux=2e4,
        background=100.0,
        camera=Camera(1.0, 5.0, 100.0),
        seed=7,
    )
    return out, pd.read_csv(out / "truth.csv")


def _match(table, truth):
    rows = []
    for f, t in truth.groupby("frame"):
        got = table[table.frame == f]
        d, j = cKDTree(np.c_[got.x, got.y]).query(np.c_[t.x_true, t.y_true])
        rows.append(
            pd.DataFrame(
                {
                    "d": d,
                    "dx": got.x.values[j] - t.x_true.values,
                    "dy": got.y.values[j] - t.y_true.values,
                }
            )
        )
    return pd.concat(rows)


def test_every_spot_found_and_cg_error_matches_noise_model(seq):
    out, truth = seq
    res = run_centroid([str(out)], "cg", window=9, gain=1.0, read_noise=5.0, offset=100.0)
    t = res.table
    assert list(t.columns[: len(COLUMNS)]) == COLUMNS
    assert res.frames == 4 and not res.skipped
    assert len(t) == len(truth)  # no false detections, none missed
    m = _match(t, truth)
    assert (m.d < 0.5).all()
    # Linearised CG noise for a 9x9 window (sky 100 e-, read noise 5 e-, 2e4 e-, sigma 1.2).
    frac = spot_fraction([4.0], [4.0], 1.2, 1.2, (9, 9))[0]
    var = 2e4 * frac + 100 + 25
    xx = np.arange(9)[None, :] - 4.0
    predicted = np.sqrt((xx**2 * var).sum()) / (2e4 * frac.sum())
    rms = np.sqrt(np.mean(m.dx**2))
    n = len(m)
    # 80 samples: allow 4 standard errors of an RMS plus 10% for the 0-0.5 px phase spread
    # and ADC rounding, which the centred-spot prediction does not include.
    assert rms == pytest.approx(predicted, rel=4 / np.sqrt(2 * n) + 0.10)


def test_detection_table_gives_peak_pixels(seq):
    out, truth = seq
    t = run_centroid([str(out)], None).table
    assert (t.method == "detect").all()
    m = _match(t, truth)
    # The peak pixel holds the true centre unless noise flips a near-tie with a neighbour.
    assert (np.abs(m.dx) < 1).all() and (np.abs(m.dy) < 1).all()
    assert ((np.abs(m.dx) <= 0.5) & (np.abs(m.dy) <= 0.5)).mean() > 0.9
    assert {"bbox_x", "bbox_y", "bbox_w", "bbox_h"} <= set(t.columns)


def test_global_background_and_noise_match_truth():
    rng = np.random.default_rng(1)
    img = expose(np.full((200, 200), 400.0), Camera(2.0, 3.0, 50.0), rng)
    bg = estimate_background(img)
    assert bg.global_level == pytest.approx(250.0, abs=0.2)  # 400/2 + 50
    assert bg.global_rms == pytest.approx(np.sqrt(400 + 9) / 2, rel=0.03)


def test_mesh_background_follows_a_gradient_that_global_cannot():
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:256, 0:256]
    sky = 100 + 0.5 * xx  # e-/px, 100..228
    x, y = np.array([40.3, 128.7, 200.1]), np.array([60.2, 128.4, 190.8])
    img = expose(render_frame((256, 256), x, y, 1.5, 1.5, 3e4, sky), Camera(), rng)
    mesh = estimate_background(img, mode="mesh", box=32)
    resid = mesh.level - sky
    assert np.median(np.abs(resid[16:-16, 16:-16])) < 1.0  # < 0.1 sigma of the noise
    det = detect(img, mesh, threshold=5)
    assert det.n == 3
    glob = estimate_background(img)
    assert detect(img, glob, threshold=5).n != 3 or abs(glob.global_level - 164) < 5


def test_flags_border_clipped_saturated_neighbor(tmp_path):
    rng = np.random.default_rng(3)
    x = np.array([1.2, 60.0, 100.0, 108.0])
    y = np.array([30.0, 60.0, 20.0, 20.0])
    flux = np.array([2e4, 4e5, 2e4, 2e4])
    img = expose(render_frame((128, 128), x, y, 1.2, 1.2, flux, 50.0), Camera(), rng, bit_depth=12)
    write_frames(tmp_path / "f.fits", img.astype(np.uint16), header={"SATURATE": 4095.0})
    t = run_centroid([str(tmp_path / "f.fits")], "cg", window=13).table
    assert len(t) == 4
    near = cKDTree(np.c_[t.x, t.y]).query(np.c_[x, y])[1]
    f = t.flag.values[near]
    assert f[0] & Flag.BORDER and f[0] & Flag.CLIPPED
    assert f[1] & Flag.SATURATED and not f[1] & Flag.BORDER
    assert f[2] & Flag.NEIGHBOR and f[3] & Flag.NEIGHBOR
    assert not f[1] & Flag.NEIGHBOR


def test_bad_frames_are_skipped_and_the_rest_kept(tmp_path):
    rng = np.random.default_rng(4)
    good = expose(render_frame((64, 64), [30.0], [30.0], 1.2, 1.2, 2e4, 50.0), Camera(), rng)
    write_frames(tmp_path / "a1.fits", good.astype(np.float32))
    write_frames(tmp_path / "a2.fits", np.full((64, 64), np.nan, np.float32))
    write_frames(tmp_path / "a3.fits", np.full((64, 64), 7.0, np.float32))
    write_frames(tmp_path / "a4.fits", good[:32].astype(np.float32))
    write_frames(tmp_path / "a5.fits", good.astype(np.float32))
    (tmp_path / "a6.fits").write_bytes(b"SIMPLE  =                    T" + b" " * 100)
    res = run_centroid([str(tmp_path)], "cg")
    assert res.frames == 2 and sorted(set(res.table.file)) == [
        str(tmp_path / "a1.fits"),
        str(tmp_path / "a5.fits"),
    ]
    problems = {s.file.rsplit("/", 1)[-1]: s.problem for s in res.skipped}
    assert set(problems) == {"a2.fits", "a3.fits", "a4.fits", "a6.fits"}
    assert "no finite pixels" in problems["a2.fits"]
    assert "constant frame" in problems["a3.fits"]
    assert "first frame was 64x64" in problems["a4.fits"]


def test_tc_style_calibration_hook_fills_unset_params(tmp_path, monkeypatch):
    """A method's tuning hook sees the eligible spots of frames in order until
    tune_min_spots (here: all 9 spots of 3 frames, fewer than 32, so one warning);
    its value is used and recorded, and the loop then runs with it fixed."""
    from spotcli.centroid import registry
    from spotcli.centroid.moments import iwcog

    seen = []

    def cal(batch, **kw):
        seen.append(batch.n)
        return {"sigma": 1.25}

    m = registry.REGISTRY["iwcog"]
    monkeypatch.setitem(
        registry.REGISTRY,
        "iwcog",
        registry.Method(m.name, iwcog, m.summary, m.paper, m.equation, m.params, m.family, cal),
    )
    simulate_sequence(tmp_path, frames=3, shape=(64, 64), spots=3, sigma_x=1.25, seed=1)
    warned = []
    res = execute([str(tmp_path)], "iwcog", output=None, jobs=1, warn=warned.append)
    assert sum(seen) == 9  # every eligible spot of the three frames, once
    assert res.method_params["sigma"] == 1.25 and res.calibrated == {"sigma": 1.25}
    assert res.tuning["sigma"]["value"] == 1.25 and res.tuning["sigma"]["count"] == 9
    assert res.calibrated_on.endswith("(9 spots)")
    assert len(warned) == 1 and "only 9" in warned[0]
    res = execute([str(tmp_path)], "iwcog", output=None, jobs=1, tune_min_spots=3)
    assert res.calibrated_on.endswith("frame 0 (3 spots)") and not res.warnings


def test_columns_are_fixed_before_the_first_row(tmp_path):
    """The output columns do not depend on which frames happen to have spots: a first
    frame without spots still gives the method's extras (err_x) for later frames."""
    rng = np.random.default_rng(5)
    empty = expose(np.full((64, 64), 100.0), Camera(1.0, 5.0, 100.0), rng)
    spot = expose(render_frame((64, 64), [30.3], [31.6], 1.2, 1.2, 2e4, 100.0), Camera(), rng)
    write_frames(tmp_path / "a0.fits", empty.astype(np.float32))
    write_frames(tmp_path / "a1.fits", spot.astype(np.float32))
    both = execute([str(tmp_path)], "cg", output=str(tmp_path / "r.csv"), jobs=1)
    alone = execute([str(tmp_path / "a1.fits")], "cg", output=None, jobs=1).table
    assert both.columns == list(alone.columns) and "err_x" in both.columns
    t = pd.read_csv(tmp_path / "r.csv")
    assert list(t.columns) == both.columns and len(t) == 1
    assert t.err_x.iloc[0] == pytest.approx(alone.err_x.iloc[0], rel=1e-12)


def test_tuning_skipped_when_every_tuned_parameter_is_given(tmp_path, monkeypatch):
    """tc with -p sigma=...: no tuning pass at all, and never a warning naming no
    parameter; without it tuning runs and its low-count warning names sigma."""
    from spotcli.centroid import tuning

    calls = []
    real = tuning.tune

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(tuning, "tune", spy)
    simulate_sequence(tmp_path, frames=2, shape=(64, 64), spots=3, sigma_x=1.25, seed=2)
    res = execute([str(tmp_path)], "tc", {"sigma": 1.3}, output=None, jobs=1, warn=print)
    assert calls == [] and res.tuning == {} and res.method_params["sigma"] == 1.3
    assert not [w for w in res.warnings if "tuned" in w]
    res = execute([str(tmp_path)], "tc", output=None, jobs=1, warn=print)
    assert calls == [1] and abs(res.method_params["sigma"] - 1.25) < 0.15
    tuned = [w for w in res.warnings if w.startswith("tuned")]
    assert len(tuned) == 1 and tuned[0].startswith("tuned sigma of method 'tc' on only 6 ")


@pytest.mark.parametrize(
    "params",
    [{"shape": "round"}, {"model": "point"}, {"sigma": 1.2}, {"shape": "round", "sigma": 1.2}],
)
def test_crlb_follows_the_fitted_model(tmp_path, params):
    """--crlb with gf -p shape=round / model=point / sigma=...: the bound is crlb's own
    function for that model (crlb_options), not the default elliptical integrated one."""
    from spotcli.centroid import run
    from spotcli.crlb import add_crlb, crlb_options
    from spotcli.pipeline import frame_batches

    simulate_sequence(tmp_path, frames=1, shape=(64, 64), spots=4, sigma_x=1.2, seed=3)
    files = sorted(str(p) for p in tmp_path.glob("*.fits"))
    res = execute(files, "gf", params, output=None, jobs=1, crlb=True, gain=2.0, read_noise=3.0)
    got = res.table.sort_values("spot")
    # the oracle: the same batches through gf and add_crlb with the model's options
    from spotcli import io
    from spotcli.settings import Settings

    s = Settings(crlb=True, gain=2.0, read_noise=3.0)
    frame = next(io.iter_frames(files[:1]))
    data, bad = io.Calibration.load().apply(frame)
    _, det, batches = frame_batches(data, bad, s, np.inf)
    want = np.full(det.n, np.nan)
    plain = np.full(det.n, np.nan)
    for idx, batch in batches:
        out = run("gf", batch, **params)
        want[idx] = add_crlb(batch, dict(out), **crlb_options("gf", params))["crlb_x"]
        plain[idx] = add_crlb(batch, dict(out))["crlb_x"]
    assert det.n == 4 and np.isfinite(want).all()
    np.testing.assert_allclose(got.crlb_x.to_numpy(), want, rtol=1e-12)
    # the model matters: by far more than the match tolerance (for a symmetric spot the
    # position information is nearly orthogonal to the widths, so shape=round and a fixed
    # sigma move the bound by ~1e-9..1e-8 only; model=point by ~1e-2)
    assert np.all(np.abs(want / plain - 1) > 1e-11), np.abs(want / plain - 1)


def test_broken_wcs_warning_names_the_file(tmp_path):
    """A singular CD matrix: one warning line 'file: unusable celestial WCS ...', no ra/dec,
    kept apart from the detection warning."""
    from astropy.io import fits

    rng = np.random.default_rng(4)
    img = expose(render_frame((64, 64), [30.3], [31.6], 1.2, 1.2, 2e4, 100.0), Camera(), rng)
    h = fits.Header()
    h.update(CTYPE1="RA---TAN", CTYPE2="DEC--TAN", CRPIX1=32, CRPIX2=32, CRVAL1=10, CRVAL2=20)
    h.update(CD1_1=1e-4, CD1_2=1e-4, CD2_1=1e-4, CD2_2=1e-4)  # rank 1
    path = tmp_path / "bad_wcs.fits"
    fits.writeto(path, img.astype(np.float32), h)
    warned = []
    res = execute([str(path)], "cg", output=None, jobs=1, warn=warned.append)
    wcs = [w for w in warned if "WCS" in w]
    assert len(wcs) == 1 and wcs[0].startswith(f"{path}: unusable celestial WCS"), warned
    assert "ra" not in res.table.columns and len(res.table) == 1


LBS = __import__("pathlib").Path(__file__).resolve().parent / "data" / "laserbeamsize"


@pytest.mark.parametrize("name", ["astigmatic_beam_profile.png", "t-hene.png"])
def test_iso11146_method_defaults_match_laserbeamsize(tmp_path, name):
    """`spotcli centroid BEAM -m iso11146` with no detection option: the method's preferred
    settings (global background, no hot-pixel masking; laserbeamsize uses every pixel)
    give laserbeamsize 2.5's beam_size on the raw frame within 1.5 px and 3 %. An explicit
    --hot-pixels (or a config-file value) still wins and is recorded in the sidecar."""
    import json

    import cv2
    from click.testing import CliRunner

    lbs = pytest.importorskip("laserbeamsize")
    from spotcli.cli import cli

    path = LBS / name
    xc, yc, dmaj, dmin, _ = lbs.beam_size(cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
    out = tmp_path / "b.csv"

    def run(*extra, config=None):
        args = ([f"--config={config}"] if config else []) + ["centroid", str(path)]
        r = CliRunner().invoke(cli, [*args, "-m", "iso11146", "-o", str(out), *extra])
        assert r.exit_code == 0, r.output
        return pd.read_csv(out), json.loads(out.with_suffix(".meta.json").read_text())["settings"]

    t, s = run()
    row = t.iloc[int(np.nanargmin(np.hypot(t.x - xc, t.y - yc)))]
    assert s["background"] == "global" and s["hot_pixels"] is False
    assert abs(row.x - xc) < 1.5 and abs(row.y - yc) < 1.5
    assert abs(row.d_major / dmaj - 1) < 0.03 and abs(row.d_minor / dmin - 1) < 0.03
    assert not row.flag & int(Flag.BAD_PIXEL)
    _, s = run("--hot-pixels")
    assert s["hot_pixels"] is True and s["background"] == "global"
    cfg = tmp_path / "c.toml"
    cfg.write_text("[centroid]\nhot_pixels = true\nbackground = 'mesh'\n")
    _, s = run(config=cfg)
    assert s["hot_pixels"] is True and s["background"] == "mesh"


def test_method_settings_only_fill_what_was_not_given():
    from spotcli.centroid import get
    from spotcli.pipeline import resolve_settings

    m = get("iso11146")
    assert m.settings == {"background": "global", "hot_pixels": False}
    s = resolve_settings(m, {"threshold": 5.0})
    assert (s.background, s.hot_pixels, s.threshold) == ("global", False, 5.0)
    s = resolve_settings(m, {"hot_pixels": True, "background": "auto"}, explicit={"hot_pixels"})
    assert (s.background, s.hot_pixels) == ("global", True)
    s = resolve_settings(get("cg"), {})
    assert (s.background, s.hot_pixels) == ("auto", True)  # the global defaults


def test_interrupt_inside_a_kernel_is_not_a_skipped_frame(monkeypatch):
    """numba hands a Ctrl-C that lands in a kernel back as a SystemError caused by
    the KeyboardInterrupt: the run must stop, not skip the frame and go on."""
    from spotcli import io, pipeline
    from spotcli.settings import Settings

    def boom(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as ki:
            raise SystemError("<numba dispatcher> returned a result with an exception set") from ki

    monkeypatch.setattr(pipeline, "frame_batches", boom)
    job = pipeline.Job(Settings(), "cg", {}, io.Calibration.load(), None, {}, False)
    frame = io.Frame(np.zeros((16, 16)), "mem", 0, 0, {}, 65535.0)
    with pytest.raises(KeyboardInterrupt):
        pipeline.process_frame(frame, job)
    monkeypatch.setattr(pipeline, "frame_batches", lambda *a, **k: 1 / 0)
    assert "ZeroDivisionError" in pipeline.process_frame(frame, job).skip
