"""Ingest (spotcli.io): formats, real files, laziness, bad inputs, calibration, writers."""

from __future__ import annotations

import csv
import json
import os
import shutil
import struct
import subprocess
import sys
import tracemalloc
import warnings

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile
from astropy.io import fits

from spotcli import errors, io
from spotcli.io import Calibration, Frame, InputError, Skipped

# ----------------------------------------------------------------------------- helpers


def frames_of(paths, **kw) -> list:
    return list(io.iter_frames([os.fspath(p) for p in paths], **kw))


def only_frames(items) -> list[Frame]:
    assert all(isinstance(i, Frame) for i in items), [str(i) for i in items]
    return items


def ramp(shape, dtype, seed=0) -> np.ndarray:
    """Random values spanning the dtype's full range (both extremes present)."""
    rng = np.random.default_rng(seed)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        a = rng.normal(100.0, 50.0, shape).astype(dt)
        a.flat[0], a.flat[-1] = -1e4, 3e4
        return a
    info = np.iinfo(dt)
    a = rng.integers(info.min, info.max, size=shape, dtype=dt, endpoint=True)
    a.flat[0], a.flat[-1] = info.min, info.max
    return a


def write_tiff_packed(path, img: np.ndarray, bits: int = 12) -> None:
    """Minimal uncompressed grey TIFF with MSB-first ``bits``-bit packed samples."""
    h, w = img.shape
    bitrows = ((img[..., None].astype(np.uint32) >> np.arange(bits - 1, -1, -1)) & 1).astype(
        np.uint8
    )
    data = np.packbits(bitrows.reshape(h, w * bits), axis=1).tobytes()
    tags = [(256, 3, w), (257, 3, h), (258, 3, bits), (259, 3, 1), (262, 3, 1), (273, 4, 0),
            (277, 3, 1), (278, 3, h), (279, 4, len(data))]  # fmt: skip
    data_off = 8 + 2 + 12 * len(tags) + 4
    ifd = struct.pack("<H", len(tags))
    for tag, typ, val in tags:
        val = data_off if tag == 273 else val
        packed = struct.pack("<HH", val, 0) if typ == 3 else struct.pack("<I", val)
        ifd += struct.pack("<HHI", tag, typ, 1) + packed
    with open(path, "wb") as fh:
        fh.write(b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0) + data)


def full_scale(dtype) -> float:
    dt = np.dtype(dtype)
    return float(np.iinfo(dt).max) if dt.kind in "ui" else np.inf


INT_FLOAT = ["uint8", "int16", "uint16", "int32", "uint32", "float32", "float64"]


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("dtype", [*INT_FLOAT, "int8"])
def test_fits_roundtrip_image_and_cube(tmp_path, dtype):
    img = ramp((6, 7), dtype)
    cube = ramp((3, 6, 7), dtype, seed=1)
    fits.PrimaryHDU(img).writeto(tmp_path / "img.fits")
    fits.PrimaryHDU(cube).writeto(tmp_path / "cube.fits")
    out = only_frames(frames_of([tmp_path / "img.fits", tmp_path / "cube.fits"]))
    assert [(f.frame_in_file, f.index) for f in out] == [(0, 0), (0, 1), (1, 2), (2, 3)]
    assert np.array_equal(out[0].data, img.astype(np.float64))
    for k in range(3):
        assert out[1 + k].data.dtype == np.float64
        assert np.array_equal(out[1 + k].data, cube[k].astype(np.float64))
    assert out[0].meta["dtype"] == dtype
    assert out[0].saturation == full_scale(dtype)


@pytest.mark.parametrize("dtype", [*INT_FLOAT, "int8", "float16"])
def test_tiff_roundtrip_single_and_multipage(tmp_path, dtype):
    img = ramp((5, 9), dtype)
    stack = ramp((4, 5, 9), dtype, seed=2)
    tifffile.imwrite(tmp_path / "one.tif", img)
    tifffile.imwrite(tmp_path / "many.tiff", stack, photometric="minisblack")
    with tifffile.TiffFile(tmp_path / "many.tiff") as tf:
        assert len(tf.pages) == 4
    out = only_frames(frames_of([tmp_path / "one.tif", tmp_path / "many.tiff"]))
    assert [f.frame_in_file for f in out] == [0, 0, 1, 2, 3]
    assert np.array_equal(out[0].data, img.astype(np.float64))
    for k in range(4):
        assert np.array_equal(out[1 + k].data, stack[k].astype(np.float64))
    assert out[1].meta == {"dtype": dtype, "bit_depth": np.dtype(dtype).itemsize * 8}
    assert out[1].saturation == full_scale(dtype)


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32"])
def test_imagej_stack_roundtrip(tmp_path, dtype):
    stack = ramp((6, 8, 10), dtype, seed=3)
    tifffile.imwrite(tmp_path / "ij.tif", stack, imagej=True, metadata={"axes": "TYX"})
    with tifffile.TiffFile(tmp_path / "ij.tif") as tf:
        assert tf.is_imagej
    out = only_frames(frames_of([tmp_path / "ij.tif"]))
    assert len(out) == 6 == io.count_frames([str(tmp_path / "ij.tif")])
    for k, f in enumerate(out):
        assert f.frame_in_file == k
        assert np.array_equal(f.data, stack[k].astype(np.float64))


def test_imagej_truncated_stack_is_read_page_by_page(tmp_path):
    """ImageJ writes big stacks with only the first IFD; every frame must still come out."""
    stack = ramp((5, 12, 16), "uint16", seed=4)
    tifffile.imwrite(tmp_path / "trunc.tif", stack, imagej=True, truncate=True)
    with tifffile.TiffFile(tmp_path / "trunc.tif") as tif:
        assert len(tif.pages) == 1
    out = only_frames(frames_of([tmp_path / "trunc.tif"]))
    assert io.count_frames([str(tmp_path / "trunc.tif")]) == 5
    assert [f.frame_in_file for f in out] == list(range(5))
    assert np.array_equal(np.stack([f.data for f in out]), stack.astype(np.float64))


def test_tiff_12bit_packed(tmp_path):
    img = np.random.default_rng(5).integers(0, 4096, (7, 10)).astype(np.uint16)
    img[0, 0], img[-1, -1] = 4095, 0
    write_tiff_packed(tmp_path / "p12.tif", img, 12)
    with tifffile.TiffFile(tmp_path / "p12.tif") as tif:
        assert tif.pages[0].bitspersample == 12
    (f,) = only_frames(frames_of([tmp_path / "p12.tif"]))
    assert np.array_equal(f.data, img.astype(np.float64))
    assert f.meta["bit_depth"] == 12
    assert f.saturation == 4095.0


def test_tiff_12bit_in_16bit_container(tmp_path):
    img = np.random.default_rng(6).integers(0, 4096, (3, 7, 10)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "c12.tif", img, photometric="minisblack")
    out = only_frames(frames_of([tmp_path / "c12.tif"]))
    assert np.array_equal(np.stack([f.data for f in out]), img.astype(np.float64))
    assert out[0].saturation == 65535.0  # the container's range: pass --saturation to override


@pytest.mark.parametrize("dtype", ["uint8", "uint16"])
def test_lzw_tiff_from_opencv(tmp_path, dtype):
    """OpenCV writes LZW TIFFs; tifffile needs imagecodecs for LZW, OpenCV decodes them."""
    pages = [ramp((20, 30), dtype, seed=k) for k in range(3)]
    assert cv2.imwritemulti(str(tmp_path / "lzw.tif"), pages)
    with tifffile.TiffFile(tmp_path / "lzw.tif") as tif:
        assert int(tif.pages[0].compression) == 5  # LZW
    out = only_frames(frames_of([tmp_path / "lzw.tif"]))
    assert [f.frame_in_file for f in out] == [0, 1, 2]
    for f, p in zip(out, pages, strict=True):
        assert np.array_equal(f.data, p.astype(np.float64))
    assert out[0].saturation == full_scale(dtype)


def test_tiff_rgb_converted_to_grey(tmp_path):
    rgb = ramp((6, 8, 3), "uint8", seed=7)
    tifffile.imwrite(tmp_path / "rgb.tif", rgb, photometric="rgb")
    notes = []
    (f,) = only_frames(frames_of([tmp_path / "rgb.tif"], notify=notes.append))
    expect = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    assert np.array_equal(f.data, expect)
    assert len(notes) == 1 and "grey" in notes[0]


def test_tiff_palette_through_colour_map(tmp_path):
    idx = np.array([[0, 1, 2], [2, 1, 0], [1, 1, 1]], np.uint8)
    cmap = np.zeros((3, 256), np.uint16)
    cmap[:, 1] = (65535, 0, 0)  # red
    cmap[:, 2] = (0, 0, 65535)  # blue
    tifffile.imwrite(tmp_path / "pal.tif", idx, photometric="palette", colormap=cmap)
    notes = []
    (f,) = only_frames(frames_of([tmp_path / "pal.tif"], notify=notes.append))
    lut = np.array([0.0, 0.299 * 65535, 0.114 * 65535])
    assert np.array_equal(f.data, lut[idx])
    assert len(notes) == 1 and "palette" in notes[0]
    assert f.saturation == 65535.0  # the colour map's range, not the 8-bit index range


@pytest.mark.parametrize(
    ("ext", "dtype"),
    [
        (".png", "uint8"),
        (".png", "uint16"),
        (".pgm", "uint8"),
        (".pgm", "uint16"),
        (".bmp", "uint8"),
    ],  # fmt: skip
)
def test_opencv_lossless_roundtrip(tmp_path, ext, dtype):
    img = ramp((11, 13), dtype, seed=8)
    path = str(tmp_path / f"img{ext}")
    assert cv2.imwrite(path, img)
    (f,) = only_frames(frames_of([path]))
    assert np.array_equal(f.data, img.astype(np.float64))
    assert f.meta["dtype"] == dtype
    assert f.saturation == full_scale(dtype)


def test_jpeg_matches_opencv_decode(tmp_path):
    img = ramp((16, 24), "uint8", seed=9)
    path = str(tmp_path / "img.jpg")
    assert cv2.imwrite(path, img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (f,) = only_frames(frames_of([path]))
    assert np.array_equal(f.data, cv2.imread(path, cv2.IMREAD_UNCHANGED).astype(np.float64))


def test_pgm_maxval_sets_saturation(tmp_path):
    img = np.array([[0, 1000, 4095], [5, 6, 7], [8, 9, 10]], dtype=">u2")
    path = tmp_path / "m.pgm"
    path.write_bytes(b"P5\n# a comment\n3 3\n4095\n" + img.tobytes())
    (f,) = only_frames(frames_of([path]))
    assert np.array_equal(f.data, img.astype(np.float64))
    assert f.saturation == 4095.0 and f.meta["bit_depth"] == 12


@pytest.mark.parametrize("fmt", ["fits", "tiff"])
@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32"])
def test_write_frames_roundtrip(tmp_path, fmt, dtype):
    stack = ramp((4, 9, 7), dtype, seed=10)
    path = tmp_path / f"sim.{'fits' if fmt == 'fits' else 'tif'}"
    io.write_frames(path, stack, fmt, header={"SATURATE": 200.0, "GAIN": np.float32(2.0)})
    if fmt == "fits":
        with fits.open(path) as hdul:
            assert hdul[0].data.dtype.str[1:] == np.dtype(dtype).str[1:]  # FITS is big-endian
            assert hdul[0].header["GAIN"] == 2.0
    else:
        with tifffile.TiffFile(path) as tif:
            assert tif.pages[0].dtype == np.dtype(dtype) and len(tif.pages) == 4
    out = only_frames(frames_of([path]))
    assert np.array_equal(np.stack([f.data for f in out]), stack.astype(np.float64))
    assert all(f.saturation == 200.0 for f in out)  # SATURATE keyword honoured
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_write_frames_single_image_and_bad_args(tmp_path):
    img = ramp((5, 6), "uint16")
    io.write_frames(tmp_path / "one.fits", img)
    (f,) = only_frames(frames_of([tmp_path / "one.fits"]))
    assert np.array_equal(f.data, img.astype(np.float64))
    with pytest.raises(ValueError, match="format"):
        io.write_frames(tmp_path / "x.dat", img)
    with pytest.raises(ValueError, match="shape"):
        io.write_frames(tmp_path / "x.fits", np.zeros(4))


# ----------------------------------------------------------------------------- FITS details


def test_sep_image_bscale_bzero_matches_astropy(data_dir, capfd):
    path = data_dir / "sep" / "image.fits"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (f,) = only_frames(frames_of([path]))
    assert not caught  # astropy's header-card warnings are silenced
    assert capfd.readouterr().err == ""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with fits.open(path) as hdul:
            ref = hdul[0].data
            raw = fits.getdata(path, do_not_scale_image_data=True)
    assert raw.dtype == np.dtype(">i2") and ref.dtype == np.float32
    # scaled in float64 (physical = BZERO + BSCALE * stored), not astropy's float32
    assert np.array_equal(f.data, raw.astype(np.float64) * 2.92273835509 + 3713.66692596)
    assert np.allclose(f.data, ref, rtol=1e-6, atol=0)
    assert f.data.shape == (256, 256)
    assert round(f.data.min()) == 6566 and round(f.data.max()) == 98215
    assert f.meta["dtype"] == "int16" and f.meta["bit_depth"] == 16
    assert f.meta["DATE-OBS"] == "26/10/92" and f.meta["EXPTIME"] == 1200.0
    assert f.meta["BSCALE"] == 2.92273835509 and f.meta["BZERO"] == 3713.66692596
    assert f.saturation == pytest.approx(2.92273835509 * 32767 + 3713.66692596)
    assert io.count_frames([str(path)]) == 1


def test_fits_scaled_cube_and_unsigned(tmp_path):
    raw = ramp((3, 5, 6), "int16", seed=11)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 0.5, -3.0
    hdu.header["DATE-OBS"], hdu.header["EXPTIME"] = "2024-01-02T03:04:05", 0.25
    hdu.writeto(tmp_path / "scaled.fits")
    u16 = ramp((2, 5, 6), "uint16", seed=12)
    fits.PrimaryHDU(u16).writeto(tmp_path / "u16.fits")
    out = only_frames(frames_of([tmp_path / "scaled.fits", tmp_path / "u16.fits"]))
    for k in range(3):
        assert np.array_equal(out[k].data, raw[k] * 0.5 - 3.0)
        assert out[k].meta["DATE-OBS"] == "2024-01-02T03:04:05" and out[k].meta["EXPTIME"] == 0.25
    assert out[0].saturation == 0.5 * 32767 - 3.0
    assert np.array_equal(out[3].data, u16[0].astype(np.float64))
    assert out[3].meta["dtype"] == "uint16" and out[3].saturation == 65535.0


def test_fits_hdu_selection(tmp_path):
    sci = ramp((5, 6), "float32")
    fits.HDUList(
        [
            fits.PrimaryHDU(),
            fits.BinTableHDU.from_columns([fits.Column("a", "J", array=[1])]),
            fits.ImageHDU(sci, name="SCI"),
        ]  # fmt: skip
    ).writeto(tmp_path / "ext.fits")
    p = str(tmp_path / "ext.fits")
    for hdu in (None, 2, "SCI", "sci", "2"):
        (f,) = only_frames(frames_of([p], hdu=hdu))
        assert np.array_equal(f.data, sci.astype(np.float64)) and f.meta["hdu"] == 2
    problems = {h: frames_of([p], hdu=h)[0].problem for h in (0, 1, 7, "NOPE")}
    assert problems == {
        0: "HDU 0 holds no data (NAXIS = 0)",
        1: "HDU 1 is a binary table, not an image",
        7: "HDU 7 does not exist (file has 3 HDUs)",
        "NOPE": "no HDU named 'NOPE' (HDUs: PRIMARY, , SCI)",
    }


def test_fits_leading_singleton_axes_squeezed(tmp_path):
    data = ramp((1, 1, 4, 5), "float32")
    fits.PrimaryHDU(data).writeto(tmp_path / "4d.fits")
    (f,) = only_frames(frames_of([tmp_path / "4d.fits"]))
    assert np.array_equal(f.data, data[0, 0].astype(np.float64))


def test_fits_cube_is_lazy(tmp_path):
    """200 planes of 128x128 int16: peak traced memory stays at a few float64 frames."""
    n, h, w = 200, 128, 128
    cube = np.random.default_rng(13).integers(0, 30000, (n, h, w)).astype(np.int16)
    hdu = fits.PrimaryHDU(cube)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 2.0, 5.0
    hdu.writeto(tmp_path / "cube.fits")
    del cube, hdu
    frame_bytes = h * w * 8
    tracemalloc.start()
    try:
        seen = 0
        checksum = 0.0
        for f in io.iter_frames([str(tmp_path / "cube.fits")]):
            assert f.frame_in_file == seen and f.data.shape == (h, w)
            checksum += float(f.data[0, 0])
            seen += 1
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert seen == n == io.count_frames([str(tmp_path / "cube.fits")])
    assert peak < 4 * frame_bytes, f"peak {peak / frame_bytes:.1f} frames"  # whole cube: 200


@pytest.mark.parametrize(
    "how", [{"photometric": "minisblack"}, {"imagej": True, "truncate": True}], ids=["pages", "ij"]
)
def test_multipage_tiff_is_lazy(tmp_path, how):
    n, h, w = 100, 128, 128
    stack = np.random.default_rng(14).integers(0, 4000, (n, h, w)).astype(np.uint16)
    tifffile.imwrite(tmp_path / "many.tif", stack, **how)
    del stack
    tracemalloc.start()
    try:
        seen = sum(1 for _ in io.iter_frames([str(tmp_path / "many.tif")]))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert seen == n
    assert peak < 4 * h * w * 8, f"peak {peak / (h * w * 8):.1f} frames"


# ----------------------------------------------------------------------------- real files


def test_stuck_crop_imagej_stack(data_dir):
    path = data_dir / "trackpy" / "stuck_crop.tif"
    with tifffile.TiffFile(path) as tif:
        assert tif.is_imagej and len(tif.pages) == 5
        ref = tif.asarray()
    out = only_frames(frames_of([path]))
    assert [f.frame_in_file for f in out] == [0, 1, 2, 3, 4]
    assert all(f.data.shape == (96, 96) for f in out)
    assert np.array_equal(np.stack([f.data for f in out]), ref.astype(np.float64))
    assert out[2].meta["label"] == "stuck-fluorescent-probes.tif:3"
    assert out[0].meta["dtype"] == "uint16" and out[0].saturation == 65535.0
    # background about 500 ADU with spots above it (trackpy/SOURCE.md)
    assert 470 < np.median(out[0].data) < 530 and out[0].data.max() > 540


def test_stuck_full_file_is_five_frames(real_data_dir, data_dir):
    path = real_data_dir / "trackpy" / "stuck.tif"
    out = only_frames(frames_of([path]))
    assert len(out) == 5 == io.count_frames([str(path)])
    assert all(f.data.shape == (512, 512) for f in out)
    crop = only_frames(frames_of([data_dir / "trackpy" / "stuck_crop.tif"]))
    for full, small in zip(out, crop, strict=True):  # the crop origin in SOURCE.md: x0=320, y0=80
        assert np.array_equal(full.data[80:176, 320:416], small.data)


def test_tem00_16bit_pgm(data_dir):
    path = data_dir / "laserbeamsize" / "TEM00_140mm_crop.pgm"
    assert path.read_bytes().startswith(b"P5\n160 128\n65535\n")
    (f,) = only_frames(frames_of([path]))
    ref = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert ref.dtype == np.uint16
    assert np.array_equal(f.data, ref.astype(np.float64))
    assert f.data.shape == (128, 160) and f.data.max() == 35408.0
    assert f.meta == {"dtype": "uint16", "bit_depth": 16} and f.saturation == 65535.0
    # the 12-bit camera data sits in the high bits: low nibble only 0, 8 or 9 (SOURCE.md)
    assert set(np.unique(ref % 16)) <= {0, 8, 9}


def test_rgba_png_to_grey_with_one_notice(data_dir, tmp_path):
    src = data_dir / "trackpy-examples" / "bulk_water_000.png"
    bgra = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    assert bgra.shape == (424, 640, 4)
    shutil.copy(src, tmp_path / "a.png")
    other = bgra.copy()
    other[..., 3] = 7  # a different alpha must not change the grey
    cv2.imwrite(str(tmp_path / "b.png"), other)
    notes = []
    out = only_frames(frames_of([tmp_path / "a.png", tmp_path / "b.png"], notify=notes.append))
    b, g, r = (bgra[..., k].astype(np.float64) for k in range(3))
    expect = 0.299 * r + 0.587 * g + 0.114 * b
    assert np.array_equal(out[0].data, expect) and np.array_equal(out[1].data, expect)
    assert notes == [
        "colour image converted to grey (Y = 0.299 R + 0.587 G + 0.114 B, alpha ignored)"
    ]
    assert out[0].meta["dtype"] == "uint8" and out[0].saturation == 255.0


def test_palette_bmp(data_dir):
    path = data_dir / "cedar-detect" / "test_5mp_g100_e100ms_crop.bmp"
    head = path.read_bytes()[:54]
    bpp = struct.unpack("<H", head[28:30])[0]
    palette_offset = struct.unpack("<I", head[10:14])[0]
    assert bpp == 8 and palette_offset == 54 + 256 * 4  # 8-bit with a 256-entry palette
    (f,) = only_frames(frames_of([path]))
    assert np.array_equal(f.data, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float64))
    assert f.data.shape == (128, 128) and f.data.max() == 255.0


def test_real_palette_bmp_and_jpeg(real_data_dir):
    bmp = real_data_dir / "cedar-detect" / "test_5mp_g100_e10ms.bmp"
    jpg = real_data_dir / "cedar-detect" / "2019-07-29T204726_Alt40_Azi45_Try1.jpg"
    notes = []
    fb, fj = only_frames(frames_of([bmp, jpg], notify=notes.append))
    assert fb.data.shape == (960, 1280) and fj.data.shape == (768, 1024)
    assert np.array_equal(fj.data, cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE).astype(np.float64))
    assert notes == []  # both are grey


def test_colloid_png_invert(data_dir):
    path = data_dir / "trackpy" / "T76S3F00001.png"
    (plain,) = only_frames(frames_of([path]))
    (inv,) = only_frames(frames_of([path], invert=True))
    assert plain.data.min() == 95 and plain.data.max() == 139
    assert np.array_equal(inv.data, 255.0 - plain.data)
    assert inv.saturation == 255.0


def test_invert_float_uses_frame_max(tmp_path):
    a = np.array([[1.0, 2.0, np.nan], [4.0, -1.0, 0.5], [0.0, 0.0, 0.0]], dtype=np.float32)
    tifffile.imwrite(tmp_path / "f.tif", a)
    notes = []
    (f,) = only_frames(frames_of([tmp_path / "f.tif"], invert=True, notify=notes.append))
    assert np.array_equal(f.data, 4.0 - a.astype(np.float64), equal_nan=True)
    assert f.saturation == np.inf and len(notes) == 1


# ----------------------------------------------------------------------------- expansion


def test_folder_natural_sort_and_filtering(tmp_path):
    img = np.zeros((4, 4), np.uint8)
    names = ["frame10.png", "frame2.png", "frame1.png", "Frame3.PNG", "frame2b.tif", "x.fits"]
    for n in names:
        if n.endswith("fits"):
            fits.PrimaryHDU(img).writeto(tmp_path / n)
        elif n.endswith("tif"):
            tifffile.imwrite(tmp_path / n, img)
        else:
            cv2.imwrite(str(tmp_path / n), img)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "sub" / "frame0.png"), img)
    got = [os.path.basename(p) for p in io.expand_inputs([str(tmp_path)])]
    assert got == ["frame1.png", "frame2.png", "frame2b.tif", "Frame3.PNG", "frame10.png", "x.fits"]
    assert sorted(["a10", "a2", "a1b", "a1"], key=io.natural_key) == ["a1", "a1b", "a2", "a10"]


def test_glob_files_order_and_dedup(tmp_path):
    img = np.zeros((4, 4), np.uint8)
    for n in ("s1.png", "s2.png", "s10.png", "t.png"):
        cv2.imwrite(str(tmp_path / n), img)
    d = str(tmp_path)
    got = io.expand_inputs([f"{d}/t.png", f"{d}/s*.png", d, f"{d}/./s2.png"])
    assert [os.path.basename(p) for p in got] == ["t.png", "s1.png", "s2.png", "s10.png"]
    assert got[0] == f"{d}/t.png"  # paths kept as given


def test_expand_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("x")
    cases = {
        str(tmp_path / "missing.fits"): "no such file or directory",
        str(tmp_path / "empty"): "no image files (FITS, TIFF, NumPy .npy, AVI/MP4/MKV video, "
        "PNG/PGM/PPM/PNM/BMP/JPEG) in folder",
        str(tmp_path / "*.fits"): "no files match this pattern",
    }
    for arg, problem in cases.items():
        with pytest.raises(InputError) as err:
            io.expand_inputs([arg])
        assert err.value.file == arg and err.value.problem == problem
        assert str(err.value) == f"{arg}: {problem}"


def test_input_error_str():
    e = InputError("a.fits", "bad\nthing  here")
    assert (
        str(e) == "a.fits: bad thing here" and e.file == "a.fits" and e.problem == "bad thing here"
    )
    assert str(InputError(None, "no file")) == "no file"


# ----------------------------------------------------------------------------- bad inputs


def _first_data_offset(data_dir) -> int:
    with tifffile.TiffFile(data_dir / "trackpy" / "stuck_crop.tif") as tif:
        return int(tif.pages[0].dataoffsets[0])


def _bad_files(tmp_path, data_dir) -> dict:
    """name -> expected problem (exact, or a prefix ending in '…')."""
    sep = (data_dir / "sep" / "image.fits").read_bytes()
    (tmp_path / "truncated.fits").write_bytes(sep[:80000])
    (tmp_path / "header_only_part.fits").write_bytes(sep[:1000])
    stuck = (data_dir / "trackpy" / "stuck_crop.tif").read_bytes()
    (tmp_path / "corrupt.tif").write_bytes(stuck[:8] + b"\xff" * 300)
    (tmp_path / "truncated.tif").write_bytes(stuck[:40000])
    fits.HDUList(
        [fits.PrimaryHDU(), fits.BinTableHDU.from_columns([fits.Column("x", "E", array=[1.0])])]
    ).writeto(tmp_path / "table.fits")
    fits.PrimaryHDU(np.arange(10.0)).writeto(tmp_path / "line.fits")
    fits.PrimaryHDU(np.ones((2, 3, 4, 5))).writeto(tmp_path / "4d.fits")
    fits.PrimaryHDU(np.ones((1, 1))).writeto(tmp_path / "1x1.fits")
    cv2.imwrite(str(tmp_path / "1x1.png"), np.zeros((1, 1), np.uint8))
    tifffile.imwrite(tmp_path / "complex.tif", np.ones((4, 4), np.complex64))
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"junk" * 50)
    (tmp_path / "text.fits").write_text("hello")
    (tmp_path / "notes.txt").write_text("hello")
    return {
        "truncated.fits": "truncated FITS file (expected 161280 bytes, found 80000)",
        "header_only_part.fits": "truncated or corrupt FITS header (…",
        "corrupt.tif": "not a valid TIFF file (…",
        "truncated.tif": "truncated TIFF file (ImageJ stack of 5 pages needs "
        f"{_first_data_offset(data_dir) + 5 * 96 * 96 * 2} bytes, found 40000)",
        "table.fits": "no image HDU (found: empty primary, a binary table)",
        "line.fits": "1-D data (10 values), not an image",
        "4d.fits": "4-D data (5x4x3x2) not supported: expected a 2-D image or a 3-D cube",
        "1x1.fits": "image is 1x1 pixels: too small for spot detection (needs at least 3x3)",
        "1x1.png": "image is 1x1 pixels: too small for spot detection (needs at least 3x3)",
        "complex.tif": "unsupported data type complex64",
        "empty.png": "empty file (0 bytes)",
        "garbage.png": "cannot decode .png image (unsupported format or corrupt file)",
        "text.fits": "not a valid FITS file (it does not start with a SIMPLE card)",
        "notes.txt": "cannot decode .txt image (unsupported format or corrupt file)",
        "nothere.fits": "no such file",
    }


def test_bad_files_each_give_one_skipped(tmp_path, data_dir, capfd):
    expected = _bad_files(tmp_path, data_dir)
    good = data_dir / "trackpy" / "T76S3F00001.png"
    paths = []
    for name in expected:
        paths += [str(tmp_path / name), str(good)]
    items = frames_of(paths)
    assert len(items) == 2 * len(expected)
    frames = [i for i in items if isinstance(i, Frame)]
    assert len(frames) == len(expected)  # good frames all there
    skipped = [i for i in items if isinstance(i, Skipped)]
    # each skipped file leaves a gap: its header's frame count (the truncated 5-page
    # ImageJ stack), else 1; every good frame keeps its position in the sequence
    gaps = [5 if s.file.endswith("truncated.tif") else 1 for s in skipped]
    assert [s.frames for s in skipped] == gaps
    assert [f.index for f in frames] == list(np.cumsum(gaps) + np.arange(len(gaps)))
    assert [s.index for s in skipped] == [f.index - g for f, g in zip(frames, gaps, strict=True)]
    assert io.frame_counts(paths) == [n for g in gaps for n in (g, 1)]
    for s, (name, problem) in zip(skipped, expected.items(), strict=True):
        assert s.file == str(tmp_path / name)
        assert "\n" not in s.problem and s.frame_in_file is None
        if problem.endswith("…"):
            assert s.problem.startswith(problem[:-1]), (name, s.problem)
        else:
            assert s.problem == problem, name
    assert capfd.readouterr().err == ""  # no library chatter on stderr


def test_bad_page_after_good_pages(tmp_path):
    stack = ramp((3, 64, 64), "uint16", seed=15)
    tifffile.imwrite(tmp_path / "cut.tif", stack, photometric="minisblack")
    data = (tmp_path / "cut.tif").read_bytes()
    with tifffile.TiffFile(tmp_path / "cut.tif") as tif:
        end_of_page1 = tif.pages[1].dataoffsets[0] + tif.pages[1].databytecounts[0]
        page2 = tif.pages[2].dataoffsets[0]
    assert page2 >= end_of_page1
    # tifffile writes page 0's IFD first and the later IFDs after all pixel data, so a cut
    # inside page 2's data leaves page 0 readable and its next-IFD pointer dangling.
    (tmp_path / "cut.tif").write_bytes(data[: page2 + 100])
    items = frames_of([tmp_path / "cut.tif"])
    assert [type(i).__name__ for i in items] == ["Frame", "Skipped"]
    assert np.array_equal(items[0].data, stack[0].astype(np.float64))
    assert items[1].frame_in_file == 1
    assert items[1].problem.startswith("truncated TIFF file (next page expected at byte ")
    # tifffile lists one page: the frame numbers follow that header count, as frame_counts
    assert (items[1].index, items[1].frames) == (1, 0) and io.frame_counts([items[1].file]) == [1]


def test_all_nan_frame_survives(tmp_path):
    a = np.full((8, 9), np.nan, np.float32)
    fits.PrimaryHDU(a).writeto(tmp_path / "nan.fits")
    (f,) = only_frames(frames_of([tmp_path / "nan.fits"], invert=True))
    assert f.data.shape == (8, 9) and np.isnan(f.data).all()


def test_fits_blank_becomes_nan(tmp_path):
    a = np.array([[1, 2, 3], [4, -99, 6], [7, 8, 9]], np.int16)
    hdu = fits.PrimaryHDU(a)
    hdu.header["BLANK"] = -99
    hdu.writeto(tmp_path / "blank.fits")
    (f,) = only_frames(frames_of([tmp_path / "blank.fits"]))
    assert np.isnan(f.data[1, 1]) and np.nansum(f.data) == 40


def test_read_image_errors(tmp_path, data_dir):
    files = _bad_files(tmp_path, data_dir)
    for name in ("truncated.fits", "table.fits", "corrupt.tif", "nothere.fits"):
        with pytest.raises(InputError) as err:
            io.read_image(tmp_path / name)
        assert err.value.file == str(tmp_path / name)
        problem = files[name].rstrip("…")
        if name == "nothere.fits":
            problem = "no such file or directory"
        assert err.value.problem.startswith(problem)
    img = io.read_image(data_dir / "trackpy" / "stuck_crop.tif")  # first frame of a stack
    assert img.shape == (96, 96) and img.dtype == np.float64
    assert np.array_equal(img, tifffile.imread(data_dir / "trackpy" / "stuck_crop.tif", key=0))


def test_count_frames_mixed(tmp_path, data_dir):
    fits.PrimaryHDU(np.zeros((7, 4, 4), np.float32)).writeto(tmp_path / "c.fits")
    _bad_files(tmp_path, data_dir)
    paths = [
        str(tmp_path / "c.fits"),
        str(data_dir / "trackpy" / "stuck_crop.tif"),
        str(data_dir / "sep" / "image.fits"),
        str(data_dir / "trackpy" / "T76S3F00001.png"),
        str(tmp_path / "truncated.fits"),  # 0: the size check is header-only too
        str(tmp_path / "table.fits"),  # 0
        str(tmp_path / "corrupt.tif"),  # 0
    ]
    assert io.count_frames(paths) == 7 + 5 + 1 + 1


def test_import_is_light():
    code = (
        "import sys, spotcli.io; "
        "print(sorted(m for m in ('astropy', 'tifffile', 'cv2', 'pandas', 'scipy') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ----------------------------------------------------------------------------- calibration


def _frame(data, file="f.fits") -> Frame:
    return Frame(np.asarray(data, np.float64), file, 0, 0, {}, np.inf)


def test_calibration_dark_flat_mask(tmp_path):
    rng = np.random.default_rng(16)
    dark = rng.uniform(90, 110, (6, 8)).astype(np.float32)
    flat = rng.uniform(0.5, 1.5, (6, 8)).astype(np.float32)
    flat[1, 2] = 0.0
    flat[3, 3] = np.nan
    mask = np.zeros((6, 8), np.uint8)
    mask[5, 7] = 1
    fits.PrimaryHDU(dark).writeto(tmp_path / "dark.fits")
    tifffile.imwrite(tmp_path / "flat.tif", flat)
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    cal = Calibration.load(tmp_path / "dark.fits", tmp_path / "flat.tif", tmp_path / "mask.png")
    good = np.isfinite(flat) & (flat > 0)
    norm = flat.astype(np.float64) / flat[good].astype(np.float64).mean()
    assert cal.flat[good].mean() == pytest.approx(1.0, abs=1e-15)
    raw = rng.uniform(200, 4000, (6, 8))
    raw[0, 0] = np.nan
    data, bad = cal.apply(_frame(raw))
    expect_bad = np.zeros((6, 8), bool)
    expect_bad[[1, 3, 5, 0], [2, 3, 7, 0]] = True
    assert np.array_equal(bad, expect_bad)
    ok = ~expect_bad
    with np.errstate(divide="ignore", invalid="ignore"):
        expect = (raw - dark) / norm
    assert np.allclose(data[ok], expect[ok], rtol=1e-14, atol=0)
    assert np.isfinite(data[1, 2]) and np.isfinite(data[3, 3])  # no inf from the zero flat pixel


def test_calibration_nothing_is_identity():
    raw = np.array([[1.0, np.inf, 3.0], [4.0, 5.0, np.nan], [7.0, 8.0, 9.0]])
    f = _frame(raw)
    data, bad = Calibration().apply(f)
    assert data is f.data
    assert np.array_equal(bad, ~np.isfinite(raw))


def test_calibration_errors(tmp_path):
    fits.PrimaryHDU(np.zeros((4, 6), np.float32)).writeto(tmp_path / "dark46.fits")
    fits.PrimaryHDU(np.ones((5, 6), np.float32)).writeto(tmp_path / "flat56.fits")
    fits.PrimaryHDU(-np.ones((4, 6), np.float32)).writeto(tmp_path / "negflat.fits")
    fits.PrimaryHDU(np.full((4, 6), np.nan, np.float32)).writeto(tmp_path / "nanflat.fits")
    d = str(tmp_path / "dark46.fits")
    with pytest.raises(InputError) as err:
        Calibration.load(dark=d, flat=str(tmp_path / "flat56.fits"))
    assert str(err.value) == f"{tmp_path / 'flat56.fits'}: --flat is 6x5 but --dark is 6x4"
    with pytest.raises(InputError, match=r"--flat has mean -1 <= 0"):
        Calibration.load(flat=str(tmp_path / "negflat.fits"))
    with pytest.raises(InputError, match="--flat has no finite pixels"):
        Calibration.load(flat=str(tmp_path / "nanflat.fits"))
    with pytest.raises(InputError, match="no such file"):
        Calibration.load(mask=str(tmp_path / "nomask.png"))
    cal = Calibration.load(dark=d)
    with pytest.raises(InputError) as err:
        cal.apply(_frame(np.zeros((512, 256)), file="big.fits"))
    assert str(err.value) == "big.fits: frame is 256x512 but --dark is 6x4"


# ----------------------------------------------------------------------------- writers


def test_atomic_write_csv_exact_roundtrip(tmp_path):
    rng = np.random.default_rng(17)
    df = pd.DataFrame(
        {
            "frame": np.arange(50),
            "file": ["a,b.fits"] * 50,
            "x": rng.normal(100, 50, 50),
            "y": rng.uniform(0, 1, 50) * 1e-9,
            "flag": rng.integers(0, 8, 50),
        }
    )
    df.loc[3, "x"] = np.nan
    path = tmp_path / "out.csv"
    path.write_text("old")
    io.atomic_write_csv(df, path)
    # pandas >= 3 parses floats round-trip by default (and deprecates the option)
    opts = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
    back = pd.read_csv(path, **opts)
    pd.testing.assert_frame_equal(back, df, check_exact=True)
    rows = list(csv.reader(path.read_text().splitlines()))
    assert rows[0] == ["frame", "file", "x", "y", "flag"] and rows[4][2] == "nan"
    assert float(rows[1][3]) == df["y"][0]  # repr-exact text
    assert os.listdir(tmp_path) == ["out.csv"]


def test_atomic_write_failure_keeps_old_file(tmp_path):
    class Boom:
        def to_csv(self, fh, **kw):
            fh.write("partial")
            raise RuntimeError("disk full")

    path = tmp_path / "out.csv"
    path.write_text("old content")
    with pytest.raises(RuntimeError):
        io.atomic_write_csv(Boom(), path)
    assert path.read_text() == "old content"
    assert os.listdir(tmp_path) == ["out.csv"]


def test_atomic_write_stdout_and_mode(tmp_path, capsys):
    io.atomic_write_text("-", "hello\n")
    io.atomic_write_csv(pd.DataFrame({"a": [1.5]}), "-")
    assert capsys.readouterr().out == "hello\na\n1.5\n"
    io.atomic_write_text(tmp_path / "t.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(tmp_path / "t.txt").st_mode & 0o777 == 0o666 & ~umask


def test_unwritable_destination_is_an_input_error(tmp_path):
    target = tmp_path / "nope" / "out.csv"
    with pytest.raises(InputError) as err:
        io.atomic_write_text(target, "x")
    assert str(err.value) == f"{target}: cannot write: folder {tmp_path / 'nope'} does not exist"


def test_write_json_numpy_types(tmp_path):
    obj = {
        "n": np.int64(3),
        "x": np.float32(0.5),
        "ok": np.bool_(True),
        "arr": np.arange(3),
        "path": tmp_path,
        "sat": np.inf,
        "t": (1, 2),
    }
    io.write_json(tmp_path / "s.json", obj)
    text = (tmp_path / "s.json").read_text()
    assert text.startswith('{\n  "n": 3,')
    back = json.loads(text)
    assert back == {"n": 3, "x": 0.5, "ok": True, "arr": [0, 1, 2], "path": str(tmp_path),
                    "sat": float("inf"), "t": [1, 2]}  # fmt: skip


def test_to_jsonable_finite_turns_non_finite_into_none():
    obj = {"a": np.float64(np.nan), "b": (1.0, np.inf), 3: np.float32(-np.inf), "c": np.int64(2)}
    assert io.to_jsonable(obj, finite=True) == {"a": None, "b": [1.0, None], "3": None, "c": 2}
    kept = io.to_jsonable(obj)
    assert np.isnan(kept["a"]) and kept["b"] == [1.0, np.inf] and kept["3"] == -np.inf


# ----------------------------------------------------------------------------- lab pairing


def _sweep_files(folder, K=3, npos=30, step=0.1):
    """A noise-free 1-D sweep, one FITS file per frame; returns the file list."""
    from spotcli.simulate import render_frame

    folder.mkdir()
    p = np.repeat(np.arange(npos), K)
    for f, pos in enumerate(p):
        x, y = 9.0 + pos * step, 11.3 + 0.4 * pos * step
        img = render_frame((24, 24), x, y, 0.6, 0.6, 1000.0).astype(np.float32)
        fits.PrimaryHDU(img).writeto(folder / f"f{f:03d}.fits")
    return sorted(str(q) for q in folder.iterdir())


def _centroid_table(files) -> pd.DataFrame:
    """frame, x, y of the brightest spot of each frame (7x7 centre of gravity)."""
    rows = []
    for item in io.iter_frames(files):
        if isinstance(item, Skipped):
            continue
        d = item.data
        r, c = np.unravel_index(np.argmax(d), d.shape)
        w = d[r - 3 : r + 4, c - 3 : c + 4]
        yy, xx = np.mgrid[r - 3 : r + 4, c - 3 : c + 4]
        rows.append((item.index, (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()))
    return pd.DataFrame(rows, columns=["frame", "x", "y"])


def test_sweep_with_a_corrupt_file_pairs_by_frame_index(tmp_path):
    from spotcli.calibrate import scurve as S

    files = _sweep_files(tmp_path / "sweep")
    full = _centroid_table(files)
    ref, _ = S.calibrate_sweep(full, S.commanded_from_step(full["frame"], 0.1, 3), order=2)
    (tmp_path / "sweep" / "f040.fits").write_bytes(b"broken" * 500)  # position 13 loses a frame
    cut = _centroid_table(files)
    assert 40 not in set(cut["frame"]) and cut["frame"].max() == 89  # a gap, not a renumbering
    said = []
    cmd = S.commanded_from_step(cut["frame"], 0.1, 3, warn=said.append)
    assert said == [
        "1 of 90 sweep frames have no centroid row (frame 40: a skipped input or no spot "
        "found); paired by frame number, 1 of 30 positions average fewer than 3 frames"
    ]
    calib, pts = S.calibrate_sweep(cut, cmd, order=2, warn=said.append)
    # the same positions: identical noise-free frames, so the same fit as without the gap
    for axis in ("x", "y"):
        a, b = calib["axes"][axis], ref["axes"][axis]
        assert a["affine"]["slope"] == pytest.approx(b["affine"]["slope"], abs=1e-9)
        assert a["harmonic"]["sin"] == pytest.approx(b["harmonic"]["sin"], abs=1e-9)
    assert calib["conditions"]["frames_used"] == 89
    assert pts.loc[pts["position"] == 13, "n"].item() == 2
    # a positions table: the commanded frame without a centroid row is named in a warning
    sweep = pd.DataFrame({"frame": np.arange(90), "x_cmd": np.repeat(np.arange(30), 3) * 0.1})
    said.clear()
    via_table, _ = S.calibrate_sweep(cut, S.commanded_from_table(sweep), order=2, warn=said.append)
    assert len(said) == 1 and said[0].startswith("1 of 90 commanded frames have no centroid row")
    assert "(frame 40:" in said[0] and via_table["warnings"] == said
    assert via_table["axes"]["x"]["harmonic"]["sin"] == pytest.approx(
        ref["axes"]["x"]["harmonic"]["sin"], abs=1e-9
    )


def test_pairing_refuses_frames_without_commanded_position(tmp_path, capfd):
    from spotcli.calibrate import scurve as S

    t = pd.DataFrame({"frame": np.arange(12), "x": np.arange(12) * 0.1, "y": 5.0})
    sweep = pd.DataFrame({"frame": np.r_[0:5, 6:12], "x_cmd": np.r_[0:5, 6:12] * 0.1})
    with pytest.raises(S.CalibrationError, match=r"1 of 12 frames .* no commanded position"):
        S.calibrate_sweep(t, S.commanded_from_table(sweep))
    assert issubclass(S.CalibrationError, errors.CalibrationError)
    # the last frames missing cannot be told from a wrong K: refused, not guessed
    with pytest.raises(S.CalibrationError, match="or its last frames are missing"):
        S.commanded_from_step(np.arange(11), 0.1, 3)
    # without a warn callback the warning is one 'warning:' line on stderr
    S.commanded_from_step(np.r_[0:4, 5:12], 0.1, 3)
    err = capfd.readouterr().err
    assert err.startswith("warning: 1 of 12 sweep frames") and err.count("\n") == 1


def test_repeatability_warns_about_gaps(capfd):
    from spotcli.calibrate.repeatability import repeatability

    frames = np.r_[0:10, 12:20]
    t = pd.DataFrame({"frame": frames, "x": 5.0 + 0.01 * np.sin(frames), "y": 7.0, "flag": 0})
    said = []
    _, stats = repeatability(t, memory=2, warn=said.append)
    assert said == [
        "2 of 20 frames of the run have no centroid row (frame 10-11: a skipped input or no "
        "spot found); tracks bridge gaps of up to --memory 2 frames and the Allan deviation "
        "leaves out the blocks that contain them"
    ]
    assert len(stats) == 1 and stats["last_frame"].item() == 19 and stats["frames"].item() == 18
    repeatability(t.assign(frame=np.arange(18)))
    assert capfd.readouterr().err == ""


def test_indices_follow_frame_counts_on_bad_files(tmp_path, data_dir):
    """Frame.index = offset of its source (cumulated frame_counts) + frame_in_file, and a
    Skipped covers exactly up to the next source's offset, for every kind of bad file."""
    names = list(_bad_files(tmp_path, data_dir))
    stack = ramp((3, 64, 64), "uint16", seed=15)
    tifffile.imwrite(tmp_path / "cut.tif", stack, photometric="minisblack")
    with tifffile.TiffFile(tmp_path / "cut.tif") as tif:
        page2 = tif.pages[2].dataoffsets[0]
    (tmp_path / "cut.tif").write_bytes((tmp_path / "cut.tif").read_bytes()[: page2 + 100])
    good = [data_dir / "trackpy" / "stuck_crop.tif", data_dir / "sep" / "image.fits"]
    paths = []
    for k, n in enumerate(names):
        src = good[k % 2]
        shutil.copy(src, tmp_path / f"good{k}{src.suffix}")
        paths += [str(tmp_path / n), str(tmp_path / f"good{k}{src.suffix}")]
    paths.append(str(tmp_path / "cut.tif"))
    counts = io.frame_counts(paths)
    offsets = dict(zip(paths, np.r_[0, np.cumsum(counts)[:-1]].tolist(), strict=True))
    ends = dict(zip(paths, np.cumsum(counts).tolist(), strict=True))
    for item in io.iter_frames(paths):
        if isinstance(item, Frame):
            assert item.index == offsets[item.file] + item.frame_in_file
        else:
            assert item.index == offsets[item.file] + (item.frame_in_file or 0), str(item)
            assert item.index + item.frames == ends[item.file], str(item)
