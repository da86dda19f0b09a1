"""The per-frame glue's fast paths (issue 10): DarkFlat.apply_scan's one numba pass
(every pixel finite + magnitude_scale known 1.0) against the plain path it
replaces (DarkFlat.apply, then detect_frame computing magnitude_scale itself), and
registry.run / spot_columns after their copy and check trims."""

import numpy as np
import pytest

from spotcli import io
from spotcli.batch import Camera
from spotcli.detect.frame import magnitude_scale
from spotcli.flags import Flag
from spotcli.io.darkflat import _scan
from spotcli.simulate import expose, render_frame


def _frame(seed=0, shape=(96, 128)):
    rng = np.random.default_rng(seed)
    x = rng.uniform(8, shape[1] - 8, 12)
    y = rng.uniform(8, shape[0] - 8, 12)
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    return expose(render_frame(shape, x, y, 1.3, 1.3, 2e4, 100.0), cam, rng, bit_depth=16).astype(
        np.float64
    )


class _Plain:
    """A calibration without apply_scan: process_frame takes the plain path."""

    def __init__(self, cal):
        self.cal = cal

    def apply(self, frame):
        return self.cal.apply(frame)


def _job(cal, method="cg"):
    from spotcli.pipeline import Job, _probe_schema
    from spotcli.settings import Settings

    job = Job(Settings(), method, {}, cal, None, {}, False)
    job.schema = _probe_schema(job, None)
    return job


def _same(a, b):
    assert (a.skip, a.n, a.warning) == (b.skip, b.n, b.warning)
    assert (a.cols is None) == (b.cols is None)
    if a.cols is None:
        return
    assert list(a.cols) == list(b.cols)
    for k in a.cols:
        x, y = np.asarray(a.cols[k]), np.asarray(b.cols[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        if x.dtype.kind == "f":  # bit for bit, NaN positions included
            assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), k
        else:
            assert np.array_equal(x, y), k
    assert a.stats == b.stats or str(a.stats) == str(b.stats)


def _cases():
    base = _frame()
    nan = base.copy()
    nan[10, 20] = np.nan
    nan[30, 40] = np.inf
    return {
        "plain": base,
        "nan_inf": nan,
        "huge": base * 2.0**990,  # magnitude_scale must still scale
        "bscale_1e300": np.round(base - 100.0) * 1e300,
        "tiny": base * 2.0**-50,
        "tiny70": base * 2.0**-70,  # below the sum-of-squares range, amax inside: 1.0
        "denormal": base * 1e-310,
        "edge_hi": base * 2.0**40,
        "edge_58": base * 2.0**58,  # amax above 2**60: scaled
        "non_contiguous": _frame(1, (192, 256))[::2, ::2],
        "float32": base.astype(np.float32),
        "constant": np.full((32, 32), 3.0),
    }


@pytest.mark.parametrize("name", list(_cases()))
@pytest.mark.parametrize("finite", [False, True])
def test_scan_path_equals_plain_path(name, finite):
    from spotcli.pipeline import process_frame

    data = _cases()[name]
    cal = io.DarkFlat.load()
    fast, plain = _job(cal), _job(_Plain(cal))
    for job in (fast, plain):
        assert callable(getattr(job.cal, "apply_scan", None)) == (job is fast)
    a = process_frame(io.Frame(data, "mem", 0, 0, {}, 65535.0, finite=finite), fast)
    b = process_frame(io.Frame(data, "mem", 0, 0, {}, 65535.0, finite=finite), plain)
    _same(a, b)
    if name in ("plain", "huge", "tiny"):
        assert a.n > 0 and a.skip is None


def test_scan_path_with_dark_flat_mask():
    from spotcli.pipeline import process_frame

    rng = np.random.default_rng(3)
    shape = (96, 128)
    dark = rng.normal(100.0, 2.0, shape)
    flat = rng.uniform(0.9, 1.1, shape)
    mask = np.zeros(shape, bool)
    mask[5:9, 50:70] = True
    for data in (_cases()["plain"], _cases()["nan_inf"]):
        for kw in ({"dark": dark}, {"flat": flat}, {"mask": mask}, {"dark": dark, "flat": flat}):
            cal = io.DarkFlat.load(**kw)
            a = process_frame(io.Frame(data, "mem", 0, 0, {}, 65535.0), _job(cal))
            b = process_frame(io.Frame(data, "mem", 0, 0, {}, 65535.0), _job(_Plain(cal)))
            _same(a, b)


@pytest.mark.parametrize("name", list(_cases()))
def test_scan_against_numpy(name):
    data = _cases()[name]
    finite, ordinary = _scan(data)
    if data.dtype != np.float64 or not data.flags.c_contiguous:
        assert (finite, ordinary) == (None, False)
        return
    assert finite == bool(np.isfinite(data).all())
    if finite and ordinary:  # the claim apply_scan hands to detect_frame
        assert magnitude_scale(data) == 1.0
    if name in ("plain", "tiny", "edge_hi"):
        assert finite and ordinary
    if name in ("huge", "bscale_1e300", "denormal"):
        assert not ordinary and magnitude_scale(data) != 1.0
    cal = io.DarkFlat.load()
    frame = io.Frame(data, "mem", 0, 0, {}, 65535.0)
    d, bad, scale = cal.apply_scan(frame)
    d0, bad0 = cal.apply(frame)
    assert d is d0 is data and scale in (None, 1.0)
    assert (bad is None) == (bad0 is None) == bool(np.isfinite(data.sum()))
    if bad is not None:
        assert np.array_equal(bad, ~np.isfinite(data))


def test_scan_nan_anywhere():
    """The vectorised finiteness sum sees a NaN / inf at any position (loop tails)."""
    for n in (1, 3, 5, 17):
        for i in range(n):
            for bad in (np.nan, np.inf, -np.inf):
                a = np.ones((1, n))
                a[0, i] = bad
                assert _scan(a)[0] is False
        assert _scan(np.ones((1, n)))[0] is True


def test_run_contract_after_trim():
    """registry.run: NaN x or y, or FAILED from the method, give NaN x and y and
    FAILED; detection flags are OR-ed in; outputs are copies of the method's."""
    from spotcli.centroid import registry
    from spotcli.pipeline import frame_batches
    from spotcli.settings import Settings

    _, det, batches = frame_batches(_frame(), None, Settings(), 65535.0)
    batch = max((b for _, b in batches), key=lambda b: b.n)
    n = batch.n
    xs = np.arange(n, dtype=np.float64)
    ys = xs + 0.5
    fl = np.zeros(n, np.int64)
    xs[1], ys[2], fl[3] = np.nan, np.inf, int(Flag.FAILED)
    batch.flag = batch.flag.copy()
    batch.flag[4] |= int(Flag.BAD_PIXEL)

    @registry.register("_glue_test", summary="test", paper="none")
    def _m(b):
        return {"x": xs, "y": ys, "flag": fl}

    try:
        out = registry.run("_glue_test", batch)
    finally:
        registry.REGISTRY.pop("_glue_test", None)
    bad = np.zeros(n, bool)
    bad[[1, 2, 3]] = True
    assert np.array_equal(np.isnan(out["x"]), bad) and np.array_equal(np.isnan(out["y"]), bad)
    assert np.array_equal((out["flag"] & int(Flag.FAILED)) != 0, bad)
    assert out["flag"][4] & int(Flag.BAD_PIXEL)
    assert np.array_equal(out["flag"] & ~int(Flag.FAILED), batch.flag & ~int(Flag.FAILED))
    assert out["x"] is not xs and out["flag"] is not fl and np.isnan(xs).sum() == 1


def test_spot_columns_fresh_float_arrays():
    from spotcli.centroid import run
    from spotcli.columns import spot_columns
    from spotcli.pipeline import frame_batches
    from spotcli.settings import Settings

    _, det, batches = frame_batches(_frame(), None, Settings(), 65535.0)
    for _, batch in batches:
        out = run("cg", batch)
        cols = spot_columns(batch, dict(out))
        ids = set()
        for k, v in cols.items():
            assert v.dtype == np.float64 and v.shape == (batch.n,), k
            assert not any(v is o for o in out.values()), k
            ids.add(id(v))
        assert len(ids) == len(cols)


# ------------------------------------------- apply_scan against commit 22b7d57
def _round4_darkflat():
    """DarkFlat of commit 22b7d57 (the sum-of-squares scan) with its kernel module."""
    from _oracle import file_module

    file_module("22b7d57", "spotcli/io/_scan_kernels.py", "scan_oracle_kernels")
    return file_module(
        "22b7d57",
        "spotcli/io/darkflat.py",
        "scan_oracle_darkflat",
        [('"spotcli.io._scan_kernels"', '"scan_oracle_kernels"')],
    )


def _scan_frames():
    rng = np.random.default_rng(11)
    base = _frame()
    out = dict(_cases())
    for e in (-61, -60, 59, 60, 61):  # largest |value| around the magnitude limits
        for f in (np.nextafter(1.0, 0.0), 1.0, np.nextafter(1.0, 2.0)):
            a = rng.normal(0, 0.1, (16, 24)) * 2.0**e
            a[3, 4] = -f * 2.0**e  # the largest magnitude is negative
            out[f"edge_{e}_{f!r}"] = a
    out["zeros"] = np.zeros((8, 8))
    out["neg_zeros"] = np.full((8, 8), -0.0)
    out["neg_inf"] = base.copy()
    out["neg_inf"][-1, -1] = -np.inf
    out["neg_nan"] = base.copy()
    out["neg_nan"][0, 0] = -np.nan
    out["all_nan"] = np.full((6, 5), np.nan)
    out["max_float"] = np.full((4, 4), np.finfo(np.float64).max)
    out["negative"] = -base
    out["tiny_denormal_mix"] = np.r_[np.full(10, 5e-324), np.ones(6)].reshape(4, 4)
    out["odd_1x1"] = np.array([[3.0]])
    out["big_sum_overflow"] = np.full((64, 64), 1e306)  # finite, the sum overflows
    return out


@pytest.mark.parametrize("name", list(_scan_frames()))
def test_apply_scan_decisions_equal_round4(name):
    """apply_scan returns the same data object and bad mask as 22b7d57's, and the
    scale detection uses (apply_scan's, else magnitude_scale's) is the same; the
    new scan only claims 1.0 where magnitude_scale gives 1.0."""
    old = _round4_darkflat()
    data = _scan_frames()[name]
    for finite in (False, True):
        frame = io.Frame(data, "mem", 0, 0, {}, 65535.0, finite=finite and np.isfinite(data).all())
        with np.errstate(all="ignore"):
            d0, b0, s0 = old.DarkFlat.load().apply_scan(frame)
            d1, b1, s1 = io.DarkFlat.load().apply_scan(frame)
        assert d0 is d1
        assert (b0 is None) == (b1 is None)
        if b0 is not None:
            assert np.array_equal(b0, b1)
        with np.errstate(all="ignore"):
            ms = magnitude_scale(data)
        assert (s0 if s0 is not None else ms) == (s1 if s1 is not None else ms)
        assert s1 in (None, 1.0) and (s1 is None or ms == 1.0)


def test_scan_limits_follow_frame():
    """The scan's magnitude limits are frame.LIMIT_EXP's."""
    from spotcli.detect import frame
    from spotcli.io import darkflat

    lo = np.float64(2.0**-frame.LIMIT_EXP).view(np.int64)
    hi = np.float64(2.0**frame.LIMIT_EXP).view(np.int64)
    assert (darkflat._LO_BITS, darkflat._HI_BITS) == (lo, hi)


def _fits_raw(path, stored, bzero=None, bscale=None, blank=None):
    """A FITS file of ``stored`` (a numpy array) with the given scaling keywords,
    written with astropy (no spotcli writer in the loop)."""
    from astropy.io import fits

    hdu = fits.PrimaryHDU(stored)
    hdu.header["BITPIX"] = hdu.header["BITPIX"]
    for k, v in (("BZERO", bzero), ("BSCALE", bscale), ("BLANK", blank)):
        if v is not None:
            hdu.header[k] = v
    hdu.writeto(path)  # data stored as given: astropy leaves BZERO/BSCALE cards alone


@pytest.mark.parametrize(
    "name, kw, expect",
    [
        ("uint16", {"dtype": np.uint16}, True),  # int16 + BZERO 32768 (write_frames)
        ("uint8", {"dtype": np.uint8}, True),
        ("int16", {"dtype": np.int16}, True),
        ("int32", {"dtype": np.int32}, True),
        ("float32", {"dtype": np.float32}, False),
        ("int16 BZERO 0.5", {"raw": np.int16, "bzero": 0.5}, False),
        ("int16 BSCALE 2", {"raw": np.int16, "bscale": 2.0}, False),
        ("int16 BSCALE 1e300", {"raw": np.int16, "bscale": 1e300}, False),
        ("int16 BLANK", {"raw": np.int16, "blank": -32768}, False),
        ("int16 BZERO 7", {"raw": np.int16, "bzero": 7.0}, True),
    ],
)
def test_ordinary_frames_skip_the_scan(tmp_path, name, kw, expect):
    """A frame whose stored type makes every pixel an integer below 2**60
    (Frame.ordinary) gets apply_scan's answer without the pass: the same data, mask
    and scale as the scan gives, for every kind the readers produce; scaled, BLANK
    and float files are not ordinary and still scanned."""
    import dataclasses

    from spotcli.io.darkflat import DarkFlat
    from spotcli.io.writers import write_frames
    from spotcli.pipeline import read_segment
    from spotcli.settings import Settings

    img = _frame(3, (40, 56))
    img[5, 7] = 0.0
    path = str(tmp_path / "f.fits")
    if "dtype" in kw:
        write_frames(
            path,
            np.clip(img, 0, np.iinfo(np.int8).max if kw["dtype"] == np.uint8 else 3e4).astype(
                kw["dtype"]
            ),
        )
    else:
        stored = np.clip(img, -3e4, 3e4).astype(kw["raw"])
        stored[0, 0] = -32768  # a BLANK pixel where BLANK is set
        _fits_raw(path, stored, kw.get("bzero"), kw.get("bscale"), kw.get("blank"))
    (fr,) = list(read_segment(path, "f", 0, None, 0, Settings(), []))
    assert fr.ordinary is expect
    cal = DarkFlat(None, None, None)
    got = cal.apply_scan(fr)
    ref = cal.apply_scan(dataclasses.replace(fr, ordinary=False))
    assert got[0] is fr.data and ref[0] is fr.data
    assert (got[1] is None) == (ref[1] is None)
    if ref[1] is not None:
        assert np.array_equal(got[1], ref[1])
    assert got[2] == ref[2]
    if expect:
        assert got[2] == 1.0 and magnitude_scale(fr.data) == 1.0


def test_inverted_and_calibrated_frames_are_scanned(tmp_path):
    """--invert makes values full_scale - v: not marked ordinary; a dark, flat or
    mask always takes the scan (the corrected values are new numbers)."""
    from spotcli.io.darkflat import DarkFlat
    from spotcli.io.writers import write_frames
    from spotcli.pipeline import read_segment
    from spotcli.settings import Settings

    path = str(tmp_path / "f.fits")
    write_frames(path, _frame(4, (32, 32)).astype(np.uint16))
    (plain,) = list(read_segment(path, "f", 0, None, 0, Settings(), []))
    (inv,) = list(read_segment(path, "f", 0, None, 0, Settings(invert=True), []))
    assert plain.ordinary and not inv.ordinary
    dark = np.full((32, 32), np.nan)
    data, bad, scale = DarkFlat(dark, None, None).apply_scan(plain)
    assert bad is not None and bad.all() and scale is None


# ------------------------------------- process_frame glue against commit 22b7d57
@pytest.fixture(scope="module")
def old_pipeline(oracle_source):
    """22b7d57's pipeline.py (process_frame, centroid_frame, conform: np.full heads and
    puts) run over the current detection and kernels."""
    import sys
    import types

    g = types.ModuleType("glue_oracle_pipeline")
    sys.modules[g.__name__] = g  # dataclasses look their module up
    exec(compile(oracle_source("spotcli/pipeline.py"), "glue_oracle_pipeline", "exec"), g.__dict__)
    return g


def _glue_frames():
    base = _frame(3, (128, 160))
    sat = base.copy()
    sat[40:44, 50:54] = 65535.0
    return {
        "spots": base,
        "noise": np.random.default_rng(5).normal(100.0, 5.0, (64, 80)).round(),
        "saturated_nan": np.where(np.arange(160) == 7, np.nan, sat),
        "tiny": _frame(4, (24, 20)),
    }


@pytest.mark.parametrize(
    "method, settings",
    [("cg", {}), (None, {}), ("wcg", {}), ("cg", {"crlb": True}), ("cg", {"window": 9})],
)
def test_process_frame_equals_round4(old_pipeline, method, settings):
    """FrameOut of process_frame (columns, dtypes, order, object cells, stats, failed)
    equal to 22b7d57's glue on frames with and without spots."""
    from spotcli.pipeline import Job, _probe_schema, process_frame
    from spotcli.settings import Settings

    cal = io.Calibration.load()
    for schema in (True, False):
        job = Job(Settings(**settings), method, {}, cal, None, {}, False)
        job.schema = _probe_schema(job, None) if schema else {}
        for i, (name, img) in enumerate(_glue_frames().items()):
            meta = {"DATE-OBS": "2024-01-01T00:00:00", "EXPTIME": 1.5} if i % 2 else {}
            fr = io.Frame(img, f"f{i}.fits", i + 3, i, meta, 65535.0)
            a, b = process_frame(fr, job), old_pipeline.process_frame(fr, job)
            _same(a, b)
            assert (a.index, a.file, a.frame_in_file) == (b.index, b.file, b.frame_in_file)
            if a.cols is not None and a.n:
                for k in a.cols:
                    if a.cols[k].dtype == object:
                        assert list(a.cols[k]) == list(b.cols[k]), (name, k)
                        assert [type(v) for v in a.cols[k]] == [type(v) for v in b.cols[k]]
                want = int(np.count_nonzero(b.cols["flag"] & int(Flag.FAILED)))
                assert a.failed == want, name
            assert a.stats == b.stats, name
