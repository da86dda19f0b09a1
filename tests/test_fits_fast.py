"""The raw FITS read path (``fits._fast_load``) against astropy's (``load`` with the
fast path off): same planes (values, dtype, NaN positions), full scale and meta."""

from pathlib import Path

import numpy as np
import pytest

from spotcli.io.formats import fits as ff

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
    assert isinstance(plane.meta["header"], astropy_fits.Header)
    with astropy_fits.open(p) as hl:  # astropy's own scaled read as the oracle
        np.testing.assert_array_equal(plane.data, hl[0].data.astype(np.float64))
