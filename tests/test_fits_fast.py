"""The raw FITS read path (``fits._fast_load``) against astropy's (``load`` with the
fast path off): same planes (values, dtype, NaN positions), full scale and meta."""

from pathlib import Path

import numpy as np
import pytest

from spotcli.io.formats import fits as ff
from spotcli.io.formats.base import ReadError

astropy_fits = pytest.importorskip("astropy.io.fits")

DATA = Path(__file__).resolve().parent / "data"


def _astropy_load(path, hdu=None):
    saved = ff._fast_load
    ff._fast_load = lambda p, h: None
    try:
        return ff.load(str(path), hdu)
    finally:
        ff._fast_load = saved


def _planes(opened, start=0):
    try:
        return list(opened.planes(start))
    finally:
        opened.close()


def _same(path, hdu=None, fast_expected=True):
    fast = ff._fast_load(str(path), hdu)
    assert (fast is not None) == fast_expected
    if fast is None:
        return
    ref = _astropy_load(path, hdu)
    assert fast.count == ref.count
    a, b = _planes(fast), _planes(ref)
    assert len(a) == len(b) == ref.count
    for p, q in zip(a, b, strict=True):
        assert p.index == q.index
        assert p.data.dtype == q.data.dtype and p.data.shape == q.data.shape
        np.testing.assert_array_equal(p.data, q.data)  # NaN at the same places
        assert np.array_equal(np.signbit(p.data), np.signbit(q.data))
        assert p.full_scale == q.full_scale or (np.isnan(p.full_scale) and np.isnan(q.full_scale))
        assert p.finite == q.finite  # "every pixel finite" is claimed only when true
        if p.finite:
            assert np.isfinite(p.data).all()
        hp, hq = p.meta.pop("header"), q.meta.pop("header")
        assert hp.tostring() == hq.tostring()
        assert p.meta == q.meta
    if ref.count > 1:  # planes from a start index
        a, b = _planes(ff._fast_load(str(path), hdu), 1), _planes(_astropy_load(path, hdu), 1)
        np.testing.assert_array_equal(a[0].data, b[0].data)


_DT = {8: np.uint8, 16: np.int16, 32: np.int32, 64: np.int64, -32: np.float32, -64: np.float64}


def _write(path, bitpix, shape, bscale=None, bzero=None, blank=None, extra=None, seed=0):
    rng = np.random.default_rng(seed)
    dt = np.dtype(_DT[bitpix])
    if dt.kind == "f":
        data = (rng.normal(0, 1e3, shape)).astype(dt)
        data.flat[::97] = np.nan
        data.flat[1] = -0.0
    else:
        info = np.iinfo(dt)
        data = rng.integers(info.min, info.max, shape, dtype=dt, endpoint=True)
        data.flat[0], data.flat[-1] = info.min, info.max
        if blank is not None:
            data.flat[::53] = blank
    hdu = astropy_fits.PrimaryHDU()
    hdu.data = data  # stored as is: the scaling cards are added below, unapplied
    h = hdu.header
    if bscale is not None:
        h["BSCALE"] = bscale
    if bzero is not None:
        h["BZERO"] = bzero
    if blank is not None:
        h["BLANK"] = blank
    for k, v in (extra or {}).items():
        h[k] = v
    hdu.writeto(path, overwrite=True, output_verify="silentfix")


CASES = [
    (bp, bs, bz, bl)
    for bp in (8, 16, 32, 64, -32, -64)
    for bs, bz in ((None, None), (1, None), (1.0, 2.0 ** (abs(bp) - 1)), (2.5, -3.25), (1e-3, 1e8))
    for bl in ((None, 7) if bp > 0 else (None,))
] + [(8, 1, -128, None), (16, 1e300, 0, None)]


@pytest.mark.parametrize("bitpix,bscale,bzero,blank", CASES)
def test_every_bitpix_and_scaling(tmp_path, bitpix, bscale, bzero, blank):
    p = tmp_path / "a.fits"
    _write(p, bitpix, (9, 13), bscale, bzero, blank, {"SATURATE": 1000.0, "EXPTIME": 2})
    _same(p)


@pytest.mark.parametrize("shape", [(3, 9, 13), (1, 9, 13), (2, 1, 9, 13), (4, 1, 7), (5, 1)])
def test_cubes_and_degenerate_axes(tmp_path, shape):
    p = tmp_path / "c.fits"
    _write(p, 16, shape, 1, 32768)
    _same(p, 0)


def test_sep_image():
    _same(DATA / "sep" / "image.fits")


def test_astropy_kept_for_the_rest(tmp_path):
    # an extension, --hdu 1, gzip, an empty primary and a truncated file go through astropy
    p = tmp_path / "e.fits"
    astropy_fits.HDUList(
        [astropy_fits.PrimaryHDU(), astropy_fits.ImageHDU(np.ones((4, 5), np.int16))]
    ).writeto(p)
    _same(p, fast_expected=False)
    _same(p, 1, fast_expected=False)
    q = tmp_path / "g.fits.gz"
    astropy_fits.PrimaryHDU(np.ones((4, 5), np.int16)).writeto(q)
    _same(q, fast_expected=False)
    r = tmp_path / "t.fits"
    _write(r, 16, (40, 50))
    r.write_bytes(r.read_bytes()[:4000])
    _same(r, fast_expected=False)
    with pytest.raises(ff.ReadError, match="truncated"):
        ff.load(str(r))


def test_raw_header_card_values(tmp_path):
    p = tmp_path / "h.fits"
    _write(p, 16, (6, 7), 1, 32768, extra={"DATE-OBS": "2024-01-02T03:04:05", "MJD-OBS": 60311.5})
    fast = ff.load(str(p))
    (plane,) = _planes(fast)
    assert plane.meta["DATE-OBS"] == "2024-01-02T03:04:05" and plane.meta["MJD-OBS"] == 60311.5
    assert plane.meta["dtype"] == "uint16" and plane.full_scale == 65535.0
    hdr = plane.meta["header"]  # the raw cards; astropy's Header on demand
    assert isinstance(hdr, ff.RawHeader) and isinstance(hdr.astropy(), astropy_fits.Header)
    with astropy_fits.open(p) as hl:  # astropy's own scaled read as the oracle
        np.testing.assert_array_equal(plane.data, hl[0].data.astype(np.float64))


# ---------------------------------------------------------------- RawHeader


def _cards(*cards):
    body = "".join(c.ljust(80)[:80] for c in ("SIMPLE  =                    T", *cards, "END"))
    return (body + " " * (-len(body) % 2880)).encode("ascii")


VALUE_CARDS = [
    "BITPIX  =                   16 / array data type",
    "NAXIS   =                    2",
    "INTA    =                 +007/no space before the slash",
    "INTB    =                   -0",
    "BIGINT  = 123456789012345678901234567890",
    "FLTA    =                  1.5",
    "FLTB    =               1.5D-3 / Fortran exponent",
    "FLTC    =                 1E20",
    "FLTD    =                 -.25",
    "FLTE    =                   1.",
    "FLTF    =                 -0.0",
    "FLTG    =           2.5e+00   ",
    "FLTH    =     1.0000000000000002",
    "FLTI    =               1.5d10",
    "LOGA    =                    F / false",
    "LOGB    =  T",
    "STRA    = 'RA---TAN'",
    "STRB    = 'it''s  '           / quote doubled, trailing blanks",
    "STRC    = ''",
    "DATE-OBS= '2024-01-02T03:04:05.25'",
    "CPLX    = (1.5, -2)",
    "UNDEF   =",
    "SPACED  = - 5",
    "JUNK    = 5 x",
    "COMMENT a comment",
    "HISTORY a history card",
    "",
]


@pytest.mark.filterwarnings("ignore")  # astropy's VerifyWarning for the junk cards
def test_raw_header_values_are_astropys():
    raw = _cards(*VALUE_CARDS)
    ours = ff.RawHeader.parse(raw)
    assert ours is not None
    ref = astropy_fits.Header.fromstring(raw)
    assert ours.keys() == list(ref.keys()) and len(ours) == len(ref)
    for key in ref:
        if key in ("", "COMMENT", "HISTORY"):
            assert key in ours
            continue
        try:
            want = ref[key]
        except Exception as exc:  # an unparsable value: the same error class
            with pytest.raises(type(exc)):
                ours[key]  # noqa: B018
            continue
        got = ours[key]
        assert type(got) is type(want) and (got == want or (got != got and want != want)), key
        if isinstance(got, float):
            assert np.signbit(got) == np.signbit(want)
        assert ours.get(key.lower()) == want or isinstance(want, type(ref["UNDEF"]))
    assert "NOPE" not in ours and ours.get("NOPE", 3) == 3
    with pytest.raises(KeyError):
        ours["NOPE"]  # noqa: B018
    assert ours.tostring() == ref.tostring()


@pytest.mark.parametrize(
    "card",
    [
        "HIERARCH ESO DET DIT = 1.5",
        "LONGSTR = 'abc&'",
        "naxis3  =                    1",
        "NAXIS1  =                   10",  # a duplicate keyword
        "DP1     = 'AXIS.1: 1'",  # a record-valued keyword card
        "BAD KEY =                    1",
        "NOEQUAL                      1",
        "END     garbage",
    ],
)
def test_raw_header_leaves_odd_headers_to_astropy(tmp_path, card):
    extra = ["CONTINUE  'def'"] if card.startswith("LONGSTR") else []
    raw = _cards(
        "BITPIX  =                   16",
        "NAXIS   =                    2",
        "NAXIS1  =                   10",
        "NAXIS2  =                    4",
        card,
        *extra,
    )
    assert ff.RawHeader.parse(raw) is None
    p = tmp_path / "odd.fits"
    p.write_bytes(raw + b"\0" * 2880)
    got = ff._fast_header(str(p), None)
    if got is not None:  # astropy's own Header then
        assert isinstance(got[0], astropy_fits.Header)


def test_raw_header_non_ascii_goes_to_astropy():
    raw = bytearray(
        _cards(
            "BITPIX  =                   16", "NAXIS   =                    0", "OBJECT  = 'M31'"
        )
    )
    raw[80 * 3 + 12] = 0xE9
    assert ff.RawHeader.parse(bytes(raw)) is None


def test_fast_read_imports_no_astropy(tmp_path):
    import subprocess
    import sys

    p = tmp_path / "a.fits"
    _write(p, 16, (6, 7), 1, 32768, extra={"EXPTIME": 2.5, "SATURATE": 60000})
    code = (
        "import sys; from spotcli.io.formats import fits as ff; o = ff.load(sys.argv[1]); "
        "pl = list(o.planes(0)); o.close(); "
        "assert pl[0].meta['EXPTIME'] == 2.5 and pl[0].full_scale == 60000.0; "
        "print('astropy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "bitpix,bscale,bzero,blank,finite",
    [
        (16, 1, 32768, None, True),
        (16, None, None, None, True),
        (16, 1, 32768, 7, False),  # BLANK pixels become NaN
        (-32, None, None, None, False),  # float data may hold NaN
        (16, 1e300, 0, None, True),
    ],
)
def test_finite_frames_skip_the_finite_check(tmp_path, bitpix, bscale, bzero, blank, finite):
    from spotcli import io

    p = tmp_path / "f.fits"
    _write(p, bitpix, (9, 13), bscale, bzero, blank)
    (frame,) = list(io.iter_frames([str(p)]))
    assert frame.finite is finite
    data, bad = io.DarkFlat.load().apply(frame)
    assert data is frame.data
    want = ~np.isfinite(frame.data)
    assert (bad is None and not want.any()) or np.array_equal(bad, want)


def test_finite_bound():
    assert ff._finite(16, None, 1.0, 32768.0) and ff._finite(64, None, 1.0, 0.0)
    assert not ff._finite(32, None, 1e300, 0.0)  # 2**31 * 1e300 overflows float64
    assert not ff._finite(16, 7, 1.0, 0.0) and not ff._finite(-64, None, 1.0, 0.0)


# --- the numba read kernels (_fits_kernels) against numpy's _physical ---------------


def _via_kernel(be, blank, bscale, bzero):
    pytest.importorskip("numba")  # imported: the read kernels serve (see fits._kernel)
    scaled = bscale != 1.0 or bzero != 0.0
    bitpix = be.dtype.itemsize * 8
    kernel = ff._kernel(bitpix, blank, scaled)
    assert kernel is not None
    out = np.empty(be.shape, np.float64)
    mode = 2 if bscale != 1.0 else (1 if scaled else 0)
    u = np.frombuffer(be.tobytes(), dtype=f"u{be.dtype.itemsize}")
    kernel(u, mode, blank is not None, blank or 0, bscale, bzero, out.ravel())
    return out


@pytest.mark.parametrize("bitpix", [8, 16, 32, 64])
def test_read_kernel_bits_equal_numpy(bitpix):
    rng = np.random.default_rng(bitpix)
    dt = np.dtype(_DT[bitpix])
    info = np.iinfo(dt)
    x = rng.integers(info.min, info.max, (37, 41), dtype=dt, endpoint=True)
    edge = [info.min, info.max, info.min + 1, info.max - 1, 0, 1, -1 if info.min else 2]
    x.flat[: len(edge)] = edge
    be = x.astype(dt.newbyteorder(">"))
    scalings = [(1.0, 0.0), (1.0, 2.0 ** (bitpix - 1)), (2.5, -3.25), (1e-3, 1e8), (-1.0, 0.0)]
    scalings += [(-0.7, 0.0), (1e300, 0.0), (float(rng.random()), float(rng.normal() * 1e5))]
    for bscale, bzero in scalings:
        for blank in (None, int(x.flat[7]), 0, int(info.max)):
            scaled = bscale != 1.0 or bzero != 0.0
            if blank is None and not scaled:
                assert ff._kernel(bitpix, None, False) is None  # returned as stored
                continue
            with np.errstate(over="ignore"):
                ref = ff._physical(be, blank, scaled, bscale, bzero)
                got = _via_kernel(be, blank, bscale, bzero)
            assert got.dtype == ref.dtype == np.float64
            assert np.array_equal(got.view(np.uint64), ref.view(np.uint64)), (bscale, bzero, blank)


def test_read_kernel_left_out():
    pytest.importorskip("numba")
    assert ff._kernel(-32, None, True) is None and ff._kernel(-64, None, True) is None
    assert ff._kernel(16, 40000, True) is None  # BLANK outside int16: numpy's path
    assert ff._kernel(16, None, True) is not None and ff._kernel(8, 3, False) is not None


@pytest.mark.parametrize("bitpix,bscale,bzero,blank", [(16, 1, 32768, None), (32, 2.5, 1, 7)])
def test_read_kernel_cube_and_truncated(tmp_path, bitpix, bscale, bzero, blank):
    p = tmp_path / "k.fits"
    _write(p, bitpix, (4, 9, 13), bscale, bzero, blank)
    _same(p)
    planes = _planes(ff._fast_load(str(p), None))
    assert all(q.data.flags.c_contiguous and q.data.dtype == np.float64 for q in planes)
    assert len({id(q.data) for q in planes}) == 4 and not np.shares_memory(
        planes[0].data, planes[1].data
    )
    opened = ff._fast_load(str(p), None)
    with open(p, "r+b") as fh:  # shortened after opening: the last plane is cut
        fh.truncate(2880 + (3 * 9 * 13 + 5) * (bitpix // 8))
    got = opened.planes()
    for _ in range(3):
        next(got)
    with pytest.raises(ReadError, match="plane 3"):
        next(got)
    opened.close()
