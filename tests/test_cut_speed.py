"""The numba cutouts and moment sums (issue 10) against the previous implementation.

``cutouts.cut_batches`` (windows, masks, flags, neighbours), ``moments.cg`` and the
shape/photometry columns (``columns.spot_columns``) were moved to numba kernels
(:mod:`spotcli.detect._cut_kernels`) with the promise of bit-identical results. The
oracle is the code of commit ``bb3d317`` loaded from git: every batch field and every
output column must be identical (NaN where NaN) on frames with spots at the border,
saturated spots, bad / NaN / hot pixels, deblended neighbours, a mesh background,
fixed and auto windows of several scales and margins, and no or one spot. The kernels'
sums are also checked against numpy's own on random arrays, and the fast paths
against the numpy fallbacks kept in the modules.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import types

import numpy as np
import pytest

from spotcli import pipeline
from spotcli.batch import Camera, SpotBatch, from_cutouts
from spotcli.centroid import moments, registry
from spotcli.detect import cutouts, detect_frame
from spotcli.settings import Settings
from spotcli.simulate import expose, place_spots, render_frame

FIELDS = ("data", "x0", "y0", "mask", "background", "noise", "peak", "npix", "flag")
FIELDS += ("footprint", "others", "neighbors")
CAM = Camera(gain=1.0, read_noise=5.0, offset=100.0)


def _module(read, name: str, path: str, repl=()) -> types.ModuleType:
    src = read(path)
    for a, b in repl:
        assert a in src, a
        src = src.replace(a, b)
    mod = types.ModuleType(name)
    mod.__file__ = f"<{read.commit}:{path}>"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


@pytest.fixture(scope="module")
def old(oracle_source):
    """batch, model, cutouts, moments and columns of the oracle commit."""
    names = ("cut_old_batch", "cut_old_model", "cut_old_cutouts")
    names += ("cut_old_moments", "cut_old_columns")
    b = _module(oracle_source, names[0], "spotcli/batch.py")
    _module(oracle_source, names[1], "spotcli/model.py")
    c = _module(
        oracle_source,
        names[2],
        "spotcli/detect/cutouts.py",
        [("from spotcli.batch import", f"from {b.__name__} import")],
    )
    stub = (
        "def register(*a, **k):\n    return lambda f: f\n\n\ndef Param(*a, **k):\n    return None\n"
    )
    pv = ("from spotcli.model import pixel_variance", f"from {names[1]} import pixel_variance")
    m = _module(
        oracle_source,
        names[3],
        "spotcli/centroid/moments.py",
        [("from spotcli.centroid.registry import Param, register", stub), pv],
    )
    cols = _module(oracle_source, names[4], "spotcli/columns.py", [pv])
    yield types.SimpleNamespace(cutouts=c, moments=m, columns=cols)
    for n in names:
        sys.modules.pop(n, None)


@contextlib.contextmanager
def _oracle_methods(old):
    """``pipeline.centroid_frame`` running the oracle's cg and spot_columns."""
    import spotcli.columns as columns

    registry.methods()
    saved = registry.REGISTRY["cg"], columns.spot_columns
    registry.REGISTRY["cg"] = dataclasses.replace(saved[0], func=old.moments.cg)
    columns.spot_columns = old.columns.spot_columns
    try:
        yield
    finally:
        registry.REGISTRY["cg"], columns.spot_columns = saved


def same_array(u, v, what=""):
    u, v = np.asarray(u), np.asarray(v)
    assert u.dtype == v.dtype and u.shape == v.shape, (what, u.dtype, v.dtype, u.shape, v.shape)
    assert u.tobytes() == v.tobytes(), what


def same_batches(new, ref):
    assert len(new) == len(ref)
    for (i, a), (j, b) in zip(new, ref, strict=True):
        same_array(i, j, "idx")
        assert type(a).__name__ == "SpotBatch" and isinstance(a, SpotBatch)
        for k in FIELDS:
            same_array(getattr(a, k), getattr(b, k), k)
            assert getattr(a, k).flags.c_contiguous == getattr(b, k).flags.c_contiguous, k
        assert a.saturation == b.saturation and a.camera == b.camera


def same_columns(new: dict, ref: dict):
    assert list(new) == list(ref)
    for k in ref:
        same_array(new[k], ref[k], k)


# ------------------------------------------------------------------ frames


def _frame(xy, shape=(200, 220), flux=2e4, sigma=1.2, seed=0, bg=100.0, grad=0.0):
    rng = np.random.default_rng(seed)
    x, y = (np.asarray(v, dtype=np.float64) for v in xy)
    e = render_frame(shape, x, y, sigma, sigma, flux, bg)
    if grad:
        yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
        e = e + grad * (xx + 0.5 * yy)
    return np.clip(expose(e, CAM, rng), 0, 65535).round()


def _scenarios():
    rng = np.random.default_rng(1)
    x, y = place_spots(60, (200, 220), 10, 6, rng)
    plain = _frame((x, y))
    border = _frame(
        (
            np.r_[0.2, 219.6, 50.3, 120.0, 0.8, 218.9, 1.5, 100.2, 60.0],
            np.r_[40.0, 100.4, 0.3, 199.5, 0.6, 198.8, 198.7, 100.0, 60.0],
        )
    )
    # close pairs and a triple: deblended siblings (and NEIGHBOR / others masking)
    bx = np.r_[40.0, 44.0, 100.0, 105.0, 102.5, 160.0, 166.0, 30.0, 33.0, 180.0]
    by = np.r_[50.0, 51.0, 100.0, 100.0, 104.3, 150.0, 150.0, 160.0, 160.0, 30.0]
    flux = np.r_[3e4, 2e4, 3e4, 3e4, 2.5e4, 3e4, 1e4, 2e4, 2e4, 2e4]
    blend = _frame((bx, by), flux=flux)
    bright = np.minimum(_frame((x[:20], y[:20]), flux=np.geomspace(1e4, 3e6, 20)), 20000.0)
    bad = plain.copy()
    bad[np.round(y[:6]).astype(int), np.round(x[:6]).astype(int)] = np.nan  # NaN spot cores
    bad[np.round(y[6:9]).astype(int) + 1, np.round(x[6:9]).astype(int)] = np.inf
    hot_r, hot_c = rng.integers(0, 200, 40), rng.integers(0, 220, 40)
    bad[hot_r, hot_c] = 60000.0  # hot pixels (some near spots)
    bad[y[9:12].astype(int), x[9:12].astype(int) - 1] = 0.0  # dead pixels
    mask = np.zeros(bad.shape, bool)
    mask[np.round(y[12:16]).astype(int), np.round(x[12:16]).astype(int) + 1] = True
    mask[:, 5] = True
    mesh = _frame((x, y), grad=0.5, seed=3)
    # clipped windows with a mesh level, NaN / masked / hot pixels and saturation
    bxy = (np.r_[0.2, 219.6, 50.3, 120.0, 2.8, 217.9], np.r_[40.0, 100.4, 0.3, 199.5, 1.6, 197.8])
    edge = _frame(bxy, grad=0.5, seed=6, flux=np.r_[2e4, 3e5, 2e4, 3e5, 2e4, 2e4])
    edge = np.minimum(edge, 30000.0)  # saturated pixels at the level itself
    edge[40, 0] = np.nan
    edge[0, 51] = np.inf
    edge[198, 216] = 60000.0  # hot pixel in a clipped window
    edge[101, 218] = 60000.0
    emask = np.zeros(edge.shape, bool)
    emask[199, 118:122] = True
    emask[1, 2] = True
    one = _frame(([101.3], [88.7]), seed=4)
    empty = _frame(([], []), seed=5)
    return {
        "plain": (plain, None, {}, 65535.0, 1.0),
        "border": (border, None, {}, 65535.0, 1.0),
        "blend": (blend, None, {}, 65535.0, 1.0),
        "saturated": (bright, None, {}, 20000.0, 1.0),
        "bad-hot-nan": (bad, mask, {}, 65535.0, 1.0),
        "bad-no-hot": (bad, mask, {"hot_pixels": False}, 65535.0, 1.0),
        "mesh": (mesh, None, {"background": "mesh", "back_size": 32}, 65535.0, 1.0),
        "edge-mesh-bad": (edge, emask, {"background": "mesh", "back_size": 32}, 30000.0, 1.0),
        "window7": (border, None, {"window": 7}, 65535.0, 1.0),
        "window9-blend": (blend, None, {"window": 9}, 65535.0, 1.0),
        "scale6": (blend, None, {}, 65535.0, 6.0),  # iso11146's window_scale
        "margin0": (plain, None, {"margin": 0}, 65535.0, 1.0),
        "margin5-mesh": (mesh, None, {"margin": 5, "background": "mesh"}, 65535.0, 2.5),
        "gain": (plain, None, {"gain": 2.5, "hot_pixels": False}, 65535.0, 1.0),
        "one": (one, None, {}, 65535.0, 1.0),
        "empty": (empty, None, {"threshold_adu": 1e6}, 65535.0, 1.0),
    }


SCENARIOS = _scenarios()


def _detect(name):
    img, mask, kw, sat, scale = SCENARIOS[name]
    s = Settings(**kw)
    bg, det, batches = detect_frame(img, mask, s, sat, scale)
    bad = mask
    if det.hot is not None:
        bad = det.hot if mask is None else (mask | det.hot)
    args = (img, det, bg, bad, s.window, s.margin, sat, s.camera(), scale)
    return s, det, batches, args


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_cut_batches_identical(old, name):
    s, det, batches, args = _detect(name)
    ref = old.cutouts.cut_batches(*args, hot=det.hot)
    same_batches(cutouts.cut_batches(*args, hot=det.hot), ref)
    same_batches(batches, ref)  # what detect_frame gives
    # the numpy fallback (other input dtypes) gives the same batches
    img = args[0].astype(np.float32)
    ref32 = old.cutouts.cut_batches(img, *args[1:], hot=det.hot)
    same_batches(cutouts.cut_batches(img, *args[1:], hot=det.hot), ref32)
    if name == "blend":
        assert (det.flag & 256).any()  # DEBLENDED
        assert any((b.others.any(axis=(1, 2))).any() for _, b in batches)
        assert any(np.isfinite(b.neighbors).any() for _, b in batches)
    if name == "border":
        assert any((b.flag & 4).any() for _, b in batches)  # CLIPPED
    if name == "bad-hot-nan":
        assert det.hot is not None and any((b.flag & 512).any() for _, b in batches)
        assert any((b.flag & 64).any() for _, b in batches)  # MASKED
    if name == "saturated":
        assert any((b.flag & 2).any() for _, b in batches)
    if name == "edge-mesh-bad":
        clipped = [b.flag[(b.flag & 4) > 0] for _, b in batches]
        assert any(((f & 64) > 0).any() for f in clipped)  # MASKED in a clipped window
        assert any(((f & 2) > 0).any() for f in clipped)  # SATURATED in a clipped window
    if name in ("mesh", "margin5-mesh", "edge-mesh-bad"):
        assert np.ndim(args[2].level) == 2
    if name == "one":
        assert det.n == 1
    if name == "empty":
        assert det.n == 0 and batches == []


MAIN = ("plain", "blend", "bad-hot-nan", "edge-mesh-bad")
CASES = [(n, m) for n in SCENARIOS for m in ("cg", "wcg", "iwcog")]
CASES += [(n, m) for n in MAIN for m in ("gf", "tc")]


@pytest.mark.parametrize(("name", "method"), CASES)
def test_columns_identical(old, name, method):
    """pipeline.centroid_frame on the new batches with the new cg / columns equals the
    oracle's batches, cg and columns (the other methods are today's code on both)."""
    s, det, batches, args = _detect(name)
    ref_batches = old.cutouts.cut_batches(*args, hot=det.hot)
    new = pipeline.centroid_frame(batches, det, method, {}, s)
    with _oracle_methods(old):
        ref = pipeline.centroid_frame(ref_batches, det, method, {}, s)
    same_columns(new, ref)
    if method == "cg" and det.n:
        assert np.isfinite(new["x"]).any() and np.isfinite(new["a"]).any()


def test_window_sizes_and_neighbours_identical(old):
    """window_sizes / neighbor_peaks on crowded peaks, incl. duplicate peaks and
    neighbours at equal distances (the k-d tree order decides those)."""
    rng = np.random.default_rng(7)
    ties = 0
    for trial in range(80):
        n = int(rng.integers(1, 4)) if trial % 11 == 0 else int(rng.integers(3, 120))
        px = rng.integers(0, 60 if trial % 2 else 300, n)
        py = rng.integers(0, 60, n)
        if trial % 5 == 0 and n >= 3:  # symmetric neighbours: ties in distance
            px[:3] = [30, 27, 33]
            py[:3] = [30, 30, 30]
        if trial % 7 == 0 and n >= 2:
            px[1], py[1] = px[0], py[0]  # duplicate peak
        bbox = np.c_[px, py, rng.integers(1, 12, n), rng.integers(1, 12, n)]
        det = types.SimpleNamespace(n=n, peak_x=px.astype(np.int64), peak_y=py.astype(np.int64))
        det.bbox = bbox.astype(np.int64)
        for window, margin, scale in (
            ("auto", 2, 1.0),
            ("auto", 0, 6.0),
            ("auto", 5, 2.5),
            ("auto", 1, 0.7),
            (7, 2, 1.0),
            (3, 2, 1.0),
            (15, 2, 1.0),
        ):
            a = cutouts.window_sizes(det, window, margin, scale)
            b = old.cutouts.window_sizes(det, window, margin, scale)
            same_array(a, b, "sizes")
            nb = old.cutouts.neighbor_peaks(det, b)
            same_array(cutouts.neighbor_peaks(det, a), nb, "nb")
            # the one-kernel plan cut_batches uses (the tree where distances tie)
            sizes, table = cutouts._plan(det, window, margin, scale)
            same_array(sizes, b, "plan sizes")
            same_array(table, nb, "plan nb")
            if n >= 2:
                w, h = (np.ascontiguousarray(det.bbox[:, c]) for c in (2, 3))
                fixed = 0 if window == "auto" else window
                args = (w, h, det.peak_x, det.peak_y, window == "auto", fixed, scale, margin)
                ties += cutouts.kernels().window_plan(*args)[2]
    assert ties > 0  # the tree fallback was taken


# ------------------------------------------------------------------ kernels vs numpy


def test_kernel_sums_match_numpy():
    """The kernels' sums in numpy's order: pairwise (any length), axis sums, einsum."""
    k = cutouts.kernels()
    rng = np.random.default_rng(3)
    for n in list(range(0, 300)) + [500, 1000, 1999, 5000, 20000, 70000, 122888]:
        a = rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8, n)
        a[rng.random(n) < 0.2] = -0.0
        same_array(0.0 + k.pairwise(a, 0, n), a.sum(), f"pairwise {n}")
        if n >= 3:
            same_array(0.0 + k.pairwise(a, 1, n - 2), a[1:-1].sum(), f"pairwise off {n}")
    for h, w in [(3, 3), (5, 7), (13, 13), (11, 12), (31, 31), (3, 40), (64, 64)]:
        m = 9
        d = rng.standard_normal((m, h, w)) * 10.0 ** rng.integers(-5, 5, (m, h, w))
        d[rng.random(d.shape) < 0.3] = 0.0
        ones = np.ones((m, h, w), bool)
        bg = rng.standard_normal(m)
        s_out = np.zeros_like(d)
        m_out = np.ones((m, h, w), bool)
        full = np.empty(m, bool)
        tot, colp, rowp = np.empty(m), np.empty((m, w)), np.empty((m, h))
        k.cg_sums(d, ones, ones, False, bg, s_out, m_out, full, tot, colp, rowp)
        assert full.all() and not s_out.any()  # full windows: s = d - bg, not stored
        sub = d - bg[:, None, None]
        same_array(tot, sub.sum(axis=(1, 2)))
        same_array(colp, sub.sum(axis=1))
        same_array(rowp, sub.sum(axis=2))


def _random_batch(rng, n, h, w, footprint=True, others=True):
    d = rng.normal(100.0, 5.0, (n, h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)
    amp = rng.uniform(-50, 5000, n)
    d += amp[:, None, None] * np.exp(
        -((xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2) / 3.0
    )
    mask = rng.random((n, h, w)) > 0.1
    mask[: n // 4] = True
    b = from_cutouts(d, x0=rng.integers(0, 500, n), y0=rng.integers(0, 500, n), mask=mask,
                     background=rng.normal(100.0, 2.0, n), camera=Camera(gain=rng.choice([1.0, 0.7])))  # fmt: skip
    if footprint:
        b.footprint = d > 100.0 + 0.3 * amp[:, None, None]
    if others:
        o = np.zeros((n, h, w), bool)
        o[::3, :2, :] = True
        b.others = o & ~b.footprint if footprint else o
    b.noise[::5] = 0.0
    return b


@pytest.mark.parametrize("footprint", [True, False])
@pytest.mark.parametrize("others", [True, False])
def test_fast_paths_match_numpy(footprint, others):
    """cg, shape_moments, window_flux and spot_columns: numba path == numpy path."""
    from spotcli import columns

    rng = np.random.default_rng(11)
    for h, w in [(3, 3), (5, 9), (13, 13), (17, 15)]:
        b = _random_batch(rng, 37, h, w, footprint, others)
        assert moments.fast_batch(b)
        same_columns(moments.cg(b), moments._cg_numpy(b))
        sub = b.subtracted()
        same_columns(columns.shape_moments(b), columns.shape_moments(b, sub))
        for u, v in zip(columns.window_flux(b), columns.window_flux(b, sub), strict=True):
            same_array(u, v)
    # layouts the kernels do not take keep the numpy code
    b = _random_batch(rng, 5, 2, 7, footprint, others)
    assert not moments.fast_batch(b)
    same_columns(moments.cg(b), moments._cg_numpy(b))


def test_fast_paths_match_oracle(old):
    rng = np.random.default_rng(5)
    for h, w in [(3, 3), (7, 7), (13, 13), (2, 9), (1, 5)]:
        for fp, ot in [(True, True), (False, True), (False, False)]:
            b = (
                _random_batch(rng, 23, h, w, fp, ot)
                if h > 2
                else _random_batch(rng, 23, h, w, False, False)
            )
            same_columns(moments.cg(b), old.moments.cg(b))
            out = moments.cg(b)
            from spotcli import columns

            same_columns(columns.spot_columns(b, dict(out)), old.columns.spot_columns(b, dict(out)))
            same_columns(columns.spot_columns(b, {}), old.columns.spot_columns(b, {}))


def test_non_contiguous_frame_is_cut_like_its_copy():
    """The kernels flatten their planes; a strided frame (data[::2, ::2]) reaching
    process_frame was skipped as 'internal error (TypingError ...)'."""
    from spotcli import io
    from spotcli.pipeline import Job, process_frame
    from spotcli.settings import Settings

    rng = np.random.default_rng(4)
    big = 100.0 + rng.normal(0, 3, (256, 256))
    yy, xx = np.mgrid[0:256, 0:256]
    for cx, cy in ((40.3, 60.7), (90.2, 30.4), (100.6, 100.1)):
        big += 4e3 * np.exp(-((xx - 2 * cx) ** 2 + (yy - 2 * cy) ** 2) / (2 * 2.4**2))
    view = big[::2, ::2]
    assert not view.flags.c_contiguous
    job = Job(Settings(), "cg", {}, io.Calibration.load(), None, {}, False)
    got = process_frame(io.Frame(view, "mem", 0, 0, {}, 65535.0), job)
    ref = process_frame(io.Frame(np.ascontiguousarray(view), "mem", 0, 0, {}, 65535.0), job)
    assert got.skip is None and got.n == ref.n == 3
    for k, v in ref.cols.items():
        np.testing.assert_array_equal(got.cols[k], v, err_msg=k)


# ------------------------------------------------------------------ fused cg + columns


def _run_and_columns(b):
    from spotcli import columns

    out = registry.run("cg", b)
    return out, columns.spot_columns(b, dict(out))


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_cg_columns_identical(old, name):
    """moments.cg_columns == run("cg") + spot_columns per batch, and the frame's columns
    through centroid_frame (which takes cg_columns) == the oracle's."""
    s, det, batches, args = _detect(name)
    for _, b in batches:
        got, ref = moments.cg_columns(b), _run_and_columns(b)
        for u, v in zip(got, ref, strict=True):
            same_columns(u, v)
    ref_batches = old.cutouts.cut_batches(*args, hot=det.hot)
    new = pipeline.centroid_frame(batches, det, "cg", {}, s)
    with _oracle_methods(old):
        ref = pipeline.centroid_frame(ref_batches, det, "cg", {}, s)
    same_columns(new, ref)


@pytest.mark.parametrize("footprint", [True, False])
@pytest.mark.parametrize("others", [True, False])
def test_cg_columns_random_batches(old, footprint, others):
    """cg_columns on random batches (masked pixels, neighbours, noise 0, gain != 1,
    FAILED spots) == run + spot_columns == the oracle's cg and columns."""
    rng = np.random.default_rng(21)
    for h, w in [(3, 3), (5, 9), (13, 13), (17, 15), (31, 31)]:
        b = _random_batch(rng, 29, h, w, footprint, others)
        b.flag[::4] = 16  # FAILED from detection: NaN x, y
        b.data[3] = 0.0  # no flux: FAILED
        got = moments.cg_columns(b)
        ref = _run_and_columns(b)
        for u, v in zip(got, ref, strict=True):
            same_columns(u, v)
        o = dict(old.moments.cg(b))
        same_columns(got[1], old.columns.spot_columns(b, dict(ref[0])))
        for k in ("flux", "err_x", "err_y"):
            same_array(got[0][k], o[k], k)
    b = _random_batch(rng, 5, 2, 7, False, False)
    assert moments.cg_columns(b) is None  # layouts the kernels do not take


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 9])
def test_shape_finish_groups_of_four(old, n):
    """shape_finish's cross sums four spots at a time (and the rest one by one): the
    oracle's columns for every batch size around a multiple of four."""
    from spotcli import columns

    rng = np.random.default_rng(40 + n)
    for h, w in [(3, 3), (7, 11), (13, 13)]:
        b = _random_batch(rng, n, h, w, n % 2 == 0, n % 3 == 0)
        out = moments.cg(b)
        same_columns(columns.spot_columns(b, dict(out)), old.columns.spot_columns(b, dict(out)))
        got = moments.cg_columns(b)
        same_columns(got[1], old.columns.spot_columns(b, dict(got[0])))
