"""The fifth round's per-frame changes (cutouts, cg + columns, detect_frame and
process_frame glue) against commit fab07aa's code, loaded from git in one process:
its kernel module (written to a temporary file so numba can cache it) and the
Python modules that call it. Every output must be bit for bit the same: the batches
(every field), the kernels' outputs on random and hostile inputs (NaN, inf, bad, hot
and mesh planes, clipped windows, int64 labels, all window sizes), and the FrameOut
of process_frame (columns, dtypes, object cells, statistics) on the benchmark's kind
of frame and on hostile ones."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
from _oracle import file_module

from spotcli import io
from spotcli.detect import cutouts
from spotcli.settings import Settings

HEAD = "fab07aa"


@pytest.fixture(scope="module")
def head():
    """fab07aa's _cut_kernels, cutouts, moments, frame and pipeline (as file modules,
    so numba caches the kernels), each calling the others of fab07aa (and today's code
    for the rest)."""
    kname = f"cut_kernels_{HEAD}"
    k = file_module(HEAD, "spotcli/detect/_cut_kernels.py", kname)
    names = [kname]
    c = file_module(
        HEAD,
        "spotcli/detect/cutouts.py",
        f"cutouts_{HEAD}",
        [('jit.kernels("spotcli.detect._cut_kernels")', f'jit.kernels("{kname}")')],
    )
    m = file_module(
        HEAD,
        "spotcli/centroid/moments.py",
        f"moments_{HEAD}",
        [
            ("from spotcli.centroid.registry import Param, register", _REG),
            ("from spotcli.detect.cutouts import kernels", f"from {c.__name__} import kernels"),
        ],
    )
    f = file_module(
        HEAD,
        "spotcli/detect/frame.py",
        f"frame_{HEAD}",
        [
            (
                "from spotcli.detect.cutouts import cut_batches",
                f"from {c.__name__} import cut_batches",
            )
        ],
    )
    p = file_module(
        HEAD,
        "spotcli/pipeline.py",
        f"pipeline_{HEAD}",
        [
            (
                "    from spotcli.detect import detect_frame\n",
                f"    from {f.__name__} import detect_frame\n",
            ),
            (
                "            from spotcli.centroid.moments import cg_columns\n",
                f"            from {m.__name__} import cg_columns\n",
            ),
        ],
    )
    names += [c.__name__, m.__name__, f.__name__, p.__name__]
    yield types.SimpleNamespace(kernels=k, cutouts=c, moments=m, frame=f, pipeline=p)
    for n in names:
        sys.modules.pop(n, None)


#: moments' registrations left out (the registry holds today's methods already)
_REG = """from spotcli.centroid.registry import Param


def register(*a, **k):
    return lambda f: f
"""


def same_array(u, v, what=""):
    u, v = np.asarray(u), np.asarray(v)
    assert u.dtype == v.dtype and u.shape == v.shape, (what, u.dtype, v.dtype, u.shape, v.shape)
    if u.dtype == object:
        assert list(u) == list(v) and [type(a) for a in u] == [type(b) for b in v], what
    else:
        assert u.tobytes() == v.tobytes(), what


# ------------------------------------------------------------------ cut_windows


def _cut_args(rng, shape, n, m, *, bad, hot, level, lab64, clipped):
    hh, ww = shape
    img = rng.normal(100.0, 5.0, shape)
    img[rng.random(shape) < 0.02] = np.nan
    img[rng.random(shape) < 0.01] = np.inf
    img[rng.random(shape) < 0.01] = -np.inf
    img[rng.random(shape) < 0.02] = 65535.0
    labels = rng.integers(0, 6, shape).astype(np.int64 if lab64 else np.int32)
    labels[rng.random(shape) < 0.5] = 0
    bd = rng.random(shape) < 0.05
    ht = rng.random(shape) < 0.03
    if level == "f64":
        lv = rng.normal(90.0, 3.0, shape)
        lv[rng.random(shape) < 0.01] = np.inf  # non-finite after the flattening
    elif level == "f32":
        lv = rng.normal(90.0, 3.0, shape).astype(np.float32)
    else:
        lv = cutouts._NO_LEVEL
    lo = -(n // 2) - 2 if clipped else 0
    y0 = rng.integers(lo, hh - n + 1 + (n // 2 + 2 if clipped else 0), m)
    x0 = rng.integers(lo, ww - n + 1 + (n // 2 + 2 if clipped else 0), m)
    own = rng.integers(0, 6, m).astype(np.int64)
    args = (
        img,
        bd if bad else cutouts._NO_PLANE,
        bad,
        ht if hot else cutouts._NO_PLANE,
        hot,
        labels,
        lv,
        level is not None,
        rng.normal(95.0, 2.0, m),
        y0.astype(np.int64),
        x0.astype(np.int64),
        own,
        float(rng.choice([65535.0, 120.0, np.inf])),
    )
    return args


def _cut_outs(m, n, rng):
    flags = rng.integers(0, 1 << 12, m).astype(np.int64)
    return (
        np.full((m, n, n), 7.0),
        np.ones((m, n, n), bool),
        np.ones((m, n, n), bool),
        np.ones((m, n, n), bool),
        flags,
    )


@pytest.mark.parametrize("level", [None, "f64", "f32"])
@pytest.mark.parametrize("bad, hot", [(False, False), (True, False), (False, True), (True, True)])
def test_cut_windows_equals_head(head, level, bad, hot):
    """cut_windows (prefetching the windows ahead) == fab07aa's on random frames: every
    window size 3..31, window counts around the prefetch distance, windows inside and
    clipped by the border, int32 and int64 labels."""
    k = cutouts.kernels()
    rng = np.random.default_rng(hash((level, bad, hot)) % 2**32)
    for n in (3, 5, 7, 9, 11, 13, 15, 21, 31):
        for m in (0, 1, 2, k.PREFETCH_AHEAD, k.PREFETCH_AHEAD + 1, 40):
            for lab64 in (False, True):
                shape = (int(rng.integers(n, 90)), int(rng.integers(n, 90)))
                args = _cut_args(
                    rng, shape, n, m, bad=bad, hot=hot, level=level, lab64=lab64, clipped=m > 2
                )
                seed = int(rng.integers(1 << 30))
                a = _cut_outs(m, n, np.random.default_rng(seed))
                b = _cut_outs(m, n, np.random.default_rng(seed))
                k.cut_windows(*args, *a)
                head.kernels.cut_windows(*args, *b)
                for u, v, what in zip(a, b, ("data", "mask", "foot", "oth", "flag"), strict=True):
                    same_array(u, v, (what, n, m))


def test_cut_windows_frame_edges(head):
    """Windows flush with every edge and corner (inside, the prefetch reaches the last
    element of the frame) and one pixel beyond (clipped)."""
    k = cutouts.kernels()
    rng = np.random.default_rng(9)
    for n in (3, 13):
        shape = (40, 33)
        hh, ww = shape
        ys = [0, 0, hh - n, hh - n, -1, hh - n + 1, 5, 0]
        xs = [0, ww - n, 0, ww - n, 3, ww - n + 1, -1, ww - n + 1]
        args = list(
            _cut_args(rng, shape, n, 1, bad=True, hot=True, level="f64", lab64=False, clipped=False)
        )
        args[8] = rng.normal(95.0, 2.0, len(ys))
        args[9] = np.array(ys, np.int64)
        args[10] = np.array(xs, np.int64)
        args[11] = rng.integers(0, 6, len(ys)).astype(np.int64)
        a = _cut_outs(len(ys), n, np.random.default_rng(1))
        b = _cut_outs(len(ys), n, np.random.default_rng(1))
        k.cut_windows(*args, *a)
        head.kernels.cut_windows(*args, *b)
        for u, v in zip(a, b, strict=True):
            same_array(u, v)


# ------------------------------------------------------------------ frames


def _bench_frame(seed=0, n=400, shape=(1024, 1024), xy=None):
    """The benchmark's kind of frame (bench_pipeline.make_frames); ``xy``: the spots."""
    from spotcli.batch import Camera
    from spotcli.simulate import expose, place_spots, render_frame

    rng = np.random.default_rng(seed)
    x, y = place_spots(n, shape, 20, 10, rng) if xy is None else xy
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    img = expose(render_frame(shape, x, y, 1.2, 1.2, 2e4, 100.0), cam, rng, bit_depth=16)
    return img.astype(np.uint16).astype(np.float64)


def _frames():
    base = _bench_frame(1, 60, (256, 320))
    nan = base.copy()
    rng = np.random.default_rng(2)
    nan[rng.integers(0, 256, 30), rng.integers(0, 320, 30)] = np.nan
    nan[rng.integers(0, 256, 10), rng.integers(0, 320, 10)] = np.inf
    sat = base.copy()
    sat[sat > 3000] = 65535.0
    hot = base.copy()
    hot[rng.integers(0, 256, 40), rng.integers(0, 320, 40)] = 60000.0
    ex = np.r_[0.2, 79.6, 30.3, 50.0, 0.8, 78.9, 1.5, 40.2, 20.0, 22.5]
    ey = np.r_[20.0, 40.4, 0.3, 63.5, 0.6, 62.8, 62.7, 30.0, 30.0, 31.0]
    edge = _bench_frame(3, 0, (64, 80), (ex, ey))
    return {
        "bench": _bench_frame(),
        "spots": base,
        "nan": nan,
        "sat": sat,
        "hot": hot,
        "edge": edge,
    }


FRAMES = _frames()
SETTINGS = [
    {},
    {"background": "mesh", "back_size": 32},
    {"window": 9},
    {"gain": 2.5, "hot_pixels": False},
    {"deblend": False, "smooth": False},
]


@pytest.mark.parametrize("kw", SETTINGS, ids=str)
@pytest.mark.parametrize("name", list(FRAMES))
def test_detect_frame_equals_head(head, name, kw):
    """detect_frame's batches (every field) and detection == fab07aa's."""
    from spotcli.detect import detect_frame

    img = FRAMES[name]
    bad = ~np.isfinite(img) if not np.isfinite(img).all() else None
    s = Settings(**kw)
    bg0, det0, b0 = head.frame.detect_frame(img, bad, s, 65535.0)
    bg1, det1, b1 = detect_frame(img, bad, s, 65535.0)
    assert det0.n == det1.n and len(b0) == len(b1)
    for k in ("peak_x", "peak_y", "flux", "peak", "npix", "flag", "bbox", "label"):
        same_array(getattr(det1, k), getattr(det0, k), k)
    same_array(det1.hot if det1.hot is not None else [], det0.hot if det0.hot is not None else [])
    fields = ("data", "x0", "y0", "mask", "background", "noise", "peak", "npix", "flag")
    fields += ("footprint", "others", "neighbors")
    for (i0, x0), (i1, x1) in zip(b0, b1, strict=True):
        same_array(i1, i0, "idx")
        for f in fields:
            same_array(getattr(x1, f), getattr(x0, f), f)
        assert x1.saturation == x0.saturation and x1.camera == x0.camera


def _same_out(a, b):
    assert (a.skip, a.n, a.warning, a.failed) == (b.skip, b.n, b.warning, b.failed)
    assert (a.index, a.file, a.frame_in_file) == (b.index, b.file, b.frame_in_file)
    assert (a.cols is None) == (b.cols is None)
    if a.cols is not None:
        assert list(a.cols) == list(b.cols)
        for k in a.cols:
            same_array(a.cols[k], b.cols[k], k)
    assert repr(a.stats) == repr(b.stats)


@pytest.mark.parametrize(
    "method, kw",
    [
        ("cg", {}),
        ("cg", {"background": "mesh", "back_size": 32}),
        ("cg", {"window": 9}),
        ("cg", {"gain": 2.5}),
        ("cg", {"crlb": True}),
        (None, {}),
        ("wcg", {}),
    ],  # fmt: skip
    ids=str,
)
def test_process_frame_equals_head(head, method, kw):
    """process_frame's FrameOut == fab07aa's (its detection, cutouts, cg, glue), with
    and without a schema, with time keywords."""
    from spotcli.pipeline import Job, _probe_schema, process_frame

    cal = io.Calibration.load()
    for schema in (True, False):
        job = Job(Settings(**kw), method, {}, cal, None, {}, False)
        job.schema = _probe_schema(job, None) if schema else {}
        for i, img in enumerate(FRAMES.values()):
            meta = {"DATE-OBS": "2024-01-01T00:00:00", "EXPTIME": 1.5} if i % 2 else {}
            ok = bool(np.isfinite(img).all())
            for finite, ordinary in ((False, False), (ok, False), (ok, ok)):
                fr = io.Frame(img, f"f{i}.fits", i + 3, i, meta, 65535.0, finite, ordinary)
                _same_out(process_frame(fr, job), head.pipeline.process_frame(fr, job))


# ------------------------------------------------------------------ cg + columns


def _random_batch(rng, n, h, w, *, footprint, others, full, gain):
    from spotcli.batch import Camera, from_cutouts

    d = rng.normal(100.0, 5.0, (n, h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)
    amp = rng.uniform(-50, 5000, n)
    d += amp[:, None, None] * np.exp(
        -((xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2) / 3.0
    )
    mask = rng.random((n, h, w)) > (0.0 if full else 0.1)
    mask[: n // 3] = True  # some full windows in any case
    b = from_cutouts(d, x0=rng.integers(-5, 500, n), y0=rng.integers(-5, 500, n), mask=mask,
                     background=rng.normal(100.0, 2.0, n), camera=Camera(gain=gain))  # fmt: skip
    if footprint:
        b.footprint = d > 100.0 + 0.3 * amp[:, None, None]
    if others:
        o = np.zeros((n, h, w), bool)
        o[::3, :2, :] = True
        b.others = o & ~b.footprint if footprint else o
    b.noise[::5] = 0.0
    b.flag[::4] = 16  # FAILED from detection: NaN x, y
    b.data[min(3, n - 1)] = 0.0  # no flux: FAILED
    return b


@pytest.mark.parametrize(
    "footprint, others", [(True, True), (True, False), (False, True), (False, False)]
)
@pytest.mark.parametrize("full", [True, False])
@pytest.mark.parametrize("gain", [1.0, 0.7])
def test_cg_columns_equals_head(head, footprint, others, full, gain):
    """moments.cg_columns (its shape finish inside cg_finish, a full window's total taken
    once, the mask-free loop of full windows with a footprint) == fab07aa's, and cg() ==
    fab07aa's cg(), on random batches of every size around the four-spot groups."""
    from spotcli.centroid import moments

    rng = np.random.default_rng(int(footprint) + 2 * others + 4 * full + 8 * (gain == 1.0))
    for h, w in [(3, 3), (5, 9), (13, 13), (11, 11), (17, 15), (31, 31)]:
        for n in (1, 2, 4, 5, 9, 29):
            b = _random_batch(
                rng, n, h, w, footprint=footprint, others=others, full=full, gain=gain
            )
            got, ref = moments.cg_columns(b), head.moments.cg_columns(b)
            for u, v in zip(got, ref, strict=True):
                assert list(u) == list(v)
                for k in u:
                    same_array(u[k], v[k], (k, h, w, n))
            got, ref = moments.cg(b), head.moments.cg(b)
            assert list(got) == list(ref)
            for k in got:
                same_array(got[k], ref[k], k)
    b = _random_batch(rng, 5, 2, 7, footprint=False, others=False, full=True, gain=gain)
    assert moments.cg_columns(b) is None and head.moments.cg_columns(b) is None


def test_cg_columns_odd_flags_fall_back(head):
    """A batch whose flags are not int64 (n,) gets None (run + spot_columns then give
    what fab07aa's fused path gave)."""
    from spotcli import columns
    from spotcli.centroid import moments, registry

    rng = np.random.default_rng(3)
    b = _random_batch(rng, 7, 9, 9, footprint=True, others=True, full=False, gain=1.0)
    b.flag = b.flag.astype(np.int32)
    assert moments.cg_columns(b) is None
    ref = head.moments.cg_columns(b)
    out = registry.run("cg", b)
    for u, v in zip((out, columns.spot_columns(b, dict(out))), ref, strict=True):
        assert list(u) == list(v)
        for k in u:
            same_array(u[k], v[k], k)


def test_size_classes_equal_unique():
    """cut_batches' size classes (bincount for int64 sides) == np.unique's, on sides of
    any spread, one class, big sides, empty, and the types kept on np.unique."""
    rng = np.random.default_rng(12)
    cases = [rng.integers(3, 40, int(rng.integers(1, 500))) * 2 + 1 for _ in range(50)]
    cases += [np.full(7, 13, np.int64), np.array([3], np.int64), np.array([4001, 5, 5], np.int64)]
    cases += [
        np.empty(0, np.int64),
        np.array([7, 5], np.int32),
        np.array([5.0, 7.0]),
        np.array([-1, 3]),
    ]
    for a in cases:
        same_array(cutouts._classes(a), np.unique(a), a)
