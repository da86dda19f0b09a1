"""The io format registry: npy, video, .fz/.fits.gz/.ppm/.pnm, arrays, and issue 9's defects.

Oracles: the arrays written (exact round trips), astropy/tifffile/OpenCV reading
the same files, a plain windowed centre of gravity on the truth-rendered frames
(video), float64 arithmetic done here (FITS scaling).
"""

from __future__ import annotations

import gzip
import os
import shutil
import struct
import tracemalloc

import cv2
import numpy as np
import pytest
import tifffile
from astropy.io import fits

from spotcli import errors, io
from spotcli.io import Frame, Skipped
from spotcli.simulate import render_frame


def items_of(sources, **kw) -> list:
    return list(io.iter_frames([os.fspath(p) if isinstance(p, os.PathLike) else p
                                for p in sources], **kw))  # fmt: skip


def spot_frames(k: int, shape=(64, 80), seed=0, peak=180.0, background=10.0):
    """``k`` frames of 6 well separated Gaussian spots (sigma 1.5 px) and their truth."""
    rng = np.random.default_rng(seed)
    h, w = shape
    xs = np.linspace(10, w - 10, 6)[None, :] + rng.uniform(-0.5, 0.5, (k, 6))
    ys = np.array([15.0, 45.0] * 3)[None, :] + rng.uniform(-0.5, 0.5, (k, 6))
    flux = 2 * np.pi * 1.5**2 * peak
    frames = np.stack(
        [render_frame(shape, xs[i], ys[i], 1.5, 1.5, flux, background) for i in range(k)]
    )
    return frames, xs, ys


def cg(img, x, y, r=5):
    """Windowed centre of gravity above the frame median (the test's own estimator)."""
    xi, yi = int(round(x)), int(round(y))
    c = np.clip(img[yi - r : yi + r + 1, xi - r : xi + r + 1] - np.median(img), 0, None)
    yy, xx = np.mgrid[yi - r : yi + r + 1, xi - r : xi + r + 1]
    return (c * xx).sum() / c.sum(), (c * yy).sum() / c.sum()


def write_avi(path, frames, fps=12.5, colour=False) -> None:
    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), isColor=colour)
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


# ----------------------------------------------------------------------------- npy


def test_npy_roundtrip_2d_and_3d_stack(tmp_path):
    frames, _, _ = spot_frames(5)
    stack = np.round(frames * 100).astype(np.uint16)  # 16-bit camera counts
    one = frames[0].astype(np.float32)
    np.save(tmp_path / "stack.npy", stack)
    np.save(tmp_path / "one.npy", one)
    srcs = [tmp_path / "stack.npy", tmp_path / "one.npy"]
    assert io.frame_counts([str(p) for p in srcs]) == [5, 1]
    out = items_of(srcs)
    assert all(isinstance(f, Frame) for f in out)
    assert [(f.frame_in_file, f.index) for f in out] == [(k, k) for k in range(5)] + [(0, 5)]
    for k in range(5):
        assert np.array_equal(out[k].data, stack[k].astype(np.float64))
    assert np.array_equal(out[5].data, one.astype(np.float64))
    assert out[0].meta["dtype"] == "uint16" and out[0].saturation == 65535.0
    assert out[5].saturation == np.inf
    f3 = io.read_frame(str(tmp_path / "stack.npy"), 3)
    assert np.array_equal(f3.data, stack[3].astype(np.float64)) and f3.frame_in_file == 3


def test_npy_is_memory_mapped(tmp_path):
    n, h, w = 100, 128, 128
    np.save(tmp_path / "big.npy", np.zeros((n, h, w), np.uint16))
    tracemalloc.start()
    try:
        assert io.frame_counts([str(tmp_path / "big.npy")]) == [n]
        count_peak = tracemalloc.get_traced_memory()[1]
        seen = sum(1 for _ in io.iter_frames([str(tmp_path / "big.npy")]))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert seen == n
    assert count_peak < h * w * 8  # header only: less than one float64 frame
    assert peak < 4 * h * w * 8, f"peak {peak / (h * w * 8):.1f} frames"  # whole file: 25


def test_npy_bad_files_are_named(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "line.npy", np.arange(10.0))
    np.save(tmp_path / "cplx.npy", np.ones((4, 4), np.complex64))
    good = np.arange(64.0).reshape(8, 8)
    np.save(tmp_path / "cut.npy", np.stack([good] * 4))
    data = (tmp_path / "cut.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[: len(data) - 300])
    (tmp_path / "fake.npy").write_bytes(b"not numpy at all")
    names = ["obj", "line", "cplx", "cut", "fake"]
    out = items_of([tmp_path / f"{n}.npy" for n in names])
    assert [type(i).__name__ for i in out] == ["Skipped"] * 5
    problems = [s.problem for s in out]
    assert problems[0].startswith("not a usable .npy file (")
    assert problems[1] == "1-D data (shape (10,)), not an image"
    assert problems[2] == "unsupported data type complex64"
    assert problems[3] == "truncated .npy file (shorter than its header says)"
    assert problems[4] == "not a valid .npy file (it does not start with \\x93NUMPY)"


# ----------------------------------------------------------------------------- video


def test_mjpg_avi_roundtrip_positions(tmp_path):
    frames, xs, ys = spot_frames(8, seed=1)
    u8 = np.clip(np.round(frames), 0, 255).astype(np.uint8)
    write_avi(tmp_path / "run.avi", u8, fps=12.5)
    assert io.expand_inputs([str(tmp_path)]) == [str(tmp_path / "run.avi")]
    assert io.frame_counts([str(tmp_path / "run.avi")]) == [8]
    notes = []
    out = items_of([tmp_path / "run.avi"], notify=notes.append)
    assert all(isinstance(f, Frame) for f in out) and len(out) == 8
    assert notes == []  # a grey video: OpenCV's equal BGR channels are taken as grey
    assert [f.index for f in out] == list(range(8))
    assert out[0].meta["fps"] == 12.5 and out[0].saturation == 255.0
    err = [
        np.hypot(*np.subtract(cg(f.data, xs[k, j], ys[k, j]), (xs[k, j], ys[k, j])))
        for k, f in enumerate(out)
        for j in range(6)
    ]
    # MJPG is lossy: positions within 0.15 px of the truth (issue 12)
    assert max(err) < 0.15, max(err)
    again = io.read_frame(str(tmp_path / "run.avi"), 5)
    assert np.array_equal(again.data, out[5].data) and again.meta["fps"] == 12.5


def test_colour_video_converted_once(tmp_path):
    frames, _, _ = spot_frames(3, seed=2)
    u8 = np.clip(np.round(frames), 0, 255).astype(np.uint8)
    bgr = np.stack([u8, u8 // 2, u8 // 3], axis=-1)  # blue spots, not grey
    write_avi(tmp_path / "c.avi", bgr, colour=True)
    notes = []
    out = items_of([tmp_path / "c.avi"], notify=notes.append)
    assert len(out) == 3 and all(isinstance(f, Frame) for f in out)
    assert notes == [io.formats.base.COLOUR_NOTICE]


def test_truncated_avi_is_skipped_and_named(tmp_path, capfd):
    frames, _, _ = spot_frames(10, seed=3)
    u8 = np.clip(np.round(frames), 0, 255).astype(np.uint8)
    write_avi(tmp_path / "a.avi", u8)
    data = (tmp_path / "a.avi").read_bytes()
    (tmp_path / "half.avi").write_bytes(data[: len(data) * 7 // 10])
    (tmp_path / "stub.avi").write_bytes(data[:300])
    np.save(tmp_path / "after.npy", u8[0])
    out = items_of([tmp_path / n for n in ("half.avi", "stub.avi", "after.npy")])
    kinds = [type(i).__name__ for i in out]
    k = kinds.index("Skipped")
    assert 0 < k < 10 and kinds[k:] == ["Skipped", "Skipped", "Frame"]
    half, stub, after = out[k:]
    # the frames decoded before the cut are kept, the rest is named as skipped
    assert half.file == str(tmp_path / "half.avi") and half.frame_in_file == k
    assert half.problem == f"video stops decoding at frame {k} of 10 (truncated or corrupt)"
    assert (half.index, half.frames) == (k, 10 - k)
    assert stub.file == str(tmp_path / "stub.avi") and stub.frame_in_file is None
    assert stub.problem == "cannot open video (truncated, undecodable or unsupported codec)"
    assert (stub.index, stub.frames) == (10, 1)
    assert after.index == 11  # later frames keep their place in the sequence
    assert capfd.readouterr().err == ""  # no FFmpeg / OpenCV chatter


# ----------------------------------------------------------------------------- FITS family


def test_folder_finds_every_registered_format(tmp_path):
    img = np.arange(48, dtype=np.uint8).reshape(6, 8)
    fits.PrimaryHDU(img).writeto(tmp_path / "a.fits")
    with gzip.open(tmp_path / "b.fits.gz", "wb") as fh:
        fits.PrimaryHDU(img).writeto(fh)
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(img.astype(np.int16))]).writeto(
        tmp_path / "c.fz"
    )
    assert cv2.imwrite(str(tmp_path / "d.ppm"), np.dstack([img] * 3))
    shutil.copy(tmp_path / "d.ppm", tmp_path / "e.pnm")
    np.save(tmp_path / "f.npy", img)
    write_avi(tmp_path / "g.avi", np.stack([np.kron(img, np.ones((8, 8), np.uint8))] * 2))
    (tmp_path / "h.txt").write_text("not an image")
    got = [os.path.basename(p) for p in io.expand_inputs([str(tmp_path)])]
    assert got == ["a.fits", "b.fits.gz", "c.fz", "d.ppm", "e.pnm", "f.npy", "g.avi"]
    out = items_of(io.expand_inputs([str(tmp_path)]))
    assert all(isinstance(f, Frame) for f in out), [str(s) for s in out]
    for f in out[:6]:  # the PPM/PNM are colour: BT.601 weights sum to 1 within rounding
        assert np.allclose(f.data, img, rtol=1e-12, atol=0), f.file
    assert io.frame_counts(io.expand_inputs([str(tmp_path)])) == [1] * 6 + [2]


def test_fz_tile_compressed_cube_with_header(tmp_path):
    cube = np.random.default_rng(4).integers(-3000, 30000, (3, 20, 24)).astype(np.int16)
    comp = fits.CompImageHDU(cube, name="SCI")
    comp.header["DATE-OBS"] = "2026-01-02T03:04:05"
    comp.header["EXPTIME"] = 2.5
    comp.header["CRPIX1"] = 12.0
    fits.HDUList([fits.PrimaryHDU(), comp]).writeto(tmp_path / "cube.fz")
    p = str(tmp_path / "cube.fz")
    assert io.frame_counts([p]) == [3]
    for hdu in (None, 1, "SCI"):
        out = items_of([p], hdu=hdu)
        assert [f.frame_in_file for f in out] == [0, 1, 2]
        assert np.array_equal(np.stack([f.data for f in out]), cube.astype(np.float64))
    f = out[1]
    assert isinstance(f.meta["header"], fits.Header) and f.meta["header"]["CRPIX1"] == 12.0
    assert f.meta["DATE-OBS"] == "2026-01-02T03:04:05" and f.meta["EXPTIME"] == 2.5
    assert f.meta["hdu"] == 1 and f.saturation == 32767.0


def test_fits_header_in_meta(tmp_path):
    hdu = fits.PrimaryHDU(np.zeros((2, 5, 6), np.float32))
    hdu.header["CTYPE1"], hdu.header["CTYPE2"] = "RA---TAN", "DEC--TAN"
    hdu.writeto(tmp_path / "w.fits")
    out = items_of([tmp_path / "w.fits"])
    # a plain primary image: the fast reader's RawHeader, astropy's Header on demand
    assert all(isinstance(f.meta["header"].astropy(), fits.Header) for f in out)
    assert out[0].meta["header"]["CTYPE1"] == "RA---TAN"
    assert out[0].meta["header"] is out[1].meta["header"]  # one header per file, not a copy


# ----------------------------------------------------------------------------- arrays


def test_numpy_arrays_as_inputs(tmp_path):
    one = np.arange(30.0).reshape(5, 6)
    stack = np.arange(3 * 30, dtype=np.uint16).reshape(3, 5, 6)
    np.save(tmp_path / "x.npy", one)
    srcs = io.expand_inputs([one, stack, str(tmp_path / "x.npy")])
    assert [str(s) for s in srcs] == ["<array 0>", "<array 1>", str(tmp_path / "x.npy")]
    assert io.frame_counts(srcs) == [1, 3, 1]
    out = items_of(srcs, invert=True)
    assert [(f.file, f.frame_in_file, f.index) for f in out] == [
        ("<array 0>", 0, 0),
        ("<array 1>", 0, 1),
        ("<array 1>", 1, 2),
        ("<array 1>", 2, 3),
        (str(tmp_path / "x.npy"), 0, 4),
    ]
    assert np.array_equal(out[0].data, 29.0 - one)  # float data: inverted about its max
    assert np.array_equal(out[2].data, 65535.0 - stack[1])
    assert one[0, 0] == 0.0 and stack[0, 0, 0] == 0  # the caller's arrays are untouched
    assert np.array_equal(io.read_frame(srcs[1], 2).data, stack[2].astype(np.float64))
    assert io.expand_inputs(stack)[0].array is stack
    bad = items_of(io.expand_inputs([np.zeros((2, 2, 2, 2))]))
    assert isinstance(bad[0], Skipped) and bad[0].file == "<array 0>"


def test_start_offsets_the_indices(tmp_path):
    np.save(tmp_path / "s.npy", np.zeros((3, 4, 4)))
    out = items_of([tmp_path / "s.npy"], start=100)
    assert [f.index for f in out] == [100, 101, 102]


# ----------------------------------------------------------------------------- issue 9 defects


def test_fits_bscale_1e300_read_in_float64(tmp_path):
    raw = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.int16)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 1e300, 0.0
    hdu.writeto(tmp_path / "huge.fits")
    (f,) = items_of([tmp_path / "huge.fits"])
    assert isinstance(f, Frame), str(f)
    assert np.isfinite(f.data).all()  # astropy's float32 scaling gives inf everywhere
    assert np.array_equal(f.data, raw * 1e300)
    assert f.saturation == 32767 * 1e300


def test_fits_bzero_1e8_keeps_precision(tmp_path):
    raw = np.random.default_rng(5).integers(-32768, 32767, (16, 16)).astype(np.int16)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 1.0, 1e8
    hdu.writeto(tmp_path / "offset.fits")
    (f,) = items_of([tmp_path / "offset.fits"])
    assert np.array_equal(f.data - 1e8, raw.astype(np.float64))  # every count kept exactly
    with fits.open(tmp_path / "offset.fits") as hdul:  # what the old float32 path gave
        assert not np.array_equal(hdul[0].data.astype(np.float64) - 1e8, raw)


def test_fits_blank_on_scaled_data(tmp_path):
    raw = np.array([[1, 2, 3], [4, -32768, 6], [7, 8, 9]], np.int16)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"], hdu.header["BLANK"] = 2.0, 10.0, -32768
    hdu.writeto(tmp_path / "blank.fits")
    (f,) = items_of([tmp_path / "blank.fits"])
    assert np.isnan(f.data[1, 1]) and np.nansum(f.data) == 2 * 40 + 8 * 10


def test_symlink_loop_and_dangling_link_are_named(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((4, 4)))
    np.save(tmp_path / "c.npy", np.ones((4, 4)))
    os.symlink("loop.fits", tmp_path / "loop.fits")
    os.symlink("gone.fits", tmp_path / "b_dangling.fits")
    srcs = io.expand_inputs([str(tmp_path)])
    assert [os.path.basename(s) for s in srcs] == ["a.npy", "b_dangling.fits", "c.npy", "loop.fits"]
    out = items_of(srcs)
    assert [type(i).__name__ for i in out] == ["Frame", "Skipped", "Frame", "Skipped"]
    assert out[1].file == str(tmp_path / "b_dangling.fits")
    assert out[1].problem == "dangling symlink (its target gone.fits does not exist)"
    assert out[3].problem == "symlink loop (too many levels of symbolic links)"
    assert [out[0].index, out[2].index] == [0, 2]
    assert io.frame_counts(srcs) == [1, 1, 1, 1]


def test_zero_page_tiff_is_one_clear_line(tmp_path):
    (tmp_path / "zero.tif").write_bytes(b"II*\x00" + struct.pack("<I", 0))
    (s,) = items_of([tmp_path / "zero.tif"])
    assert isinstance(s, Skipped) and s.problem == "TIFF file holds no pages (no image data)"
    with pytest.raises(errors.InputError, match="holds no pages"):
        io.read_image(tmp_path / "zero.tif")


def test_missing_input_and_empty_folder_are_input_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    for arg in (str(tmp_path / "nope.fits"), str(tmp_path / "empty"), str(tmp_path / "*.npy")):
        with pytest.raises(errors.InputError) as err:
            io.expand_inputs([arg])
        assert isinstance(err.value, errors.SpotcliError) and str(err.value).startswith(arg)
    with pytest.raises(errors.InputError, match="no inputs given"):
        io.expand_inputs([])
    with pytest.raises(errors.InputError, match="no such file"):
        io.read_frame(str(tmp_path / "nope.fits"), 0)
    np.save(tmp_path / "s.npy", np.zeros((2, 4, 4)))
    with pytest.raises(errors.InputError, match=r"frame 5 does not exist \(the file has 2\)"):
        io.read_frame(str(tmp_path / "s.npy"), 5)


def test_corrupt_file_mid_run_leaves_a_gap(tmp_path):
    for k in range(6):
        fits.PrimaryHDU(np.full((2, 5, 5), k, np.int16)).writeto(tmp_path / f"f{k:02d}.fits")
    data = (tmp_path / "f03.fits").read_bytes()
    (tmp_path / "f03.fits").write_bytes(data[: 2880 + 50])  # header + half the pixel data
    (tmp_path / "f04.fits").write_bytes(b"garbage" * 100)  # no header at all
    srcs = io.expand_inputs([str(tmp_path)])
    assert io.frame_counts(srcs) == [2, 2, 2, 2, 1, 2]  # f03 by its header, f04 counts 1
    out = items_of(srcs)
    frames = [i for i in out if isinstance(i, Frame)]
    skipped = [i for i in out if isinstance(i, Skipped)]
    assert [os.path.basename(s.file) for s in skipped] == ["f03.fits", "f04.fits"]
    assert skipped[0].problem.startswith("truncated FITS file (expected ")
    assert skipped[1].problem == "not a valid FITS file (it does not start with a SIMPLE card)"
    assert [(s.index, s.frames) for s in skipped] == [(6, 2), (8, 1)]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4, 5, 9, 10]
    assert [int(f.data[0, 0]) for f in frames] == [0, 0, 1, 1, 2, 2, 5, 5]


def test_frame_counts_read_headers_only(tmp_path):
    n, h, w = 200, 128, 128
    fits.PrimaryHDU(np.zeros((n, h, w), np.int16)).writeto(tmp_path / "cube.fits")
    tifffile.imwrite(
        tmp_path / "pages.tif", np.zeros((20, h, w), np.uint16), photometric="minisblack"
    )
    tracemalloc.start()
    try:
        counts = io.frame_counts([str(tmp_path / "cube.fits"), str(tmp_path / "pages.tif")])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert counts == [n, 20]
    assert peak < h * w * 8, f"counting allocated {peak} bytes"  # < one float64 frame


def test_laserbeamsize_npy_equals_its_tiff(real_data_dir):
    """issue 12: the .npy laserbeamsize ships was rejected; it holds the TIFF's pixels."""
    folder = real_data_dir / "laserbeamsize"
    npy, tif = folder / "astigmatic_beam_profile.npy", folder / "astigmatic_beam_profile.tif"
    (f,) = items_of([npy])
    assert isinstance(f, Frame), str(f)
    assert f.data.shape == (512, 640) and f.meta["dtype"] == "float64"
    assert np.array_equal(f.data, tifffile.imread(tif).astype(np.float64))
    assert str(npy) in [str(p) for p in io.expand_inputs([str(folder)])]


def test_truncated_fz_and_gz_are_named(tmp_path):
    cube = np.random.default_rng(6).integers(0, 3000, (4, 64, 64)).astype(np.int16)
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(cube)]).writeto(tmp_path / "c.fz")
    data = (tmp_path / "c.fz").read_bytes()
    (tmp_path / "c.fz").write_bytes(data[: len(data) // 2])
    with gzip.open(tmp_path / "g.fits.gz", "wb") as fh:
        fits.PrimaryHDU(cube).writeto(fh)
    data = (tmp_path / "g.fits.gz").read_bytes()
    (tmp_path / "g.fits.gz").write_bytes(data[: len(data) // 2])
    out = items_of([tmp_path / "c.fz", tmp_path / "g.fits.gz"])
    assert [type(i).__name__ for i in out] == ["Frame", "Skipped", "Skipped"]
    assert np.array_equal(out[0].data, cube[0].astype(np.float64))
    assert out[1].frame_in_file == 1 and (out[1].index, out[1].frames) == (1, 3)
    assert out[1].problem.startswith("truncated or corrupt FITS data in plane 1 (")
    assert out[2].problem.startswith("truncated or corrupt gzip'ed FITS file (")
    assert out[2].index == 4


def test_fits_quick_count_agrees_with_astropy(tmp_path, data_dir):
    """The raw-card FITS count (frame_counts' fast path) equals the astropy count or defers."""
    from spotcli.io.formats import ReadError
    from spotcli.io.formats import fits as fitsfmt

    files = {
        "img": fits.PrimaryHDU(np.zeros((5, 6), np.int16)),
        "cube": fits.PrimaryHDU(np.zeros((7, 5, 6), np.float32)),
        "lead1": fits.PrimaryHDU(np.zeros((1, 1, 4, 5), np.uint16)),
        "mid1": fits.PrimaryHDU(np.zeros((3, 1, 4, 5), np.uint8)),
        "line": fits.PrimaryHDU(np.zeros(10)),
        "4d": fits.PrimaryHDU(np.zeros((2, 3, 4, 5))),
        "ext": fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(np.zeros((4, 4, 4)))]),
        "fz": fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(np.zeros((3, 8, 8), np.int16))]),
    }
    paths = []
    for name, h in files.items():
        h.writeto(tmp_path / f"{name}.fits")
        paths.append(tmp_path / f"{name}.fits")
    data = (tmp_path / "cube.fits").read_bytes()
    (tmp_path / "cut.fits").write_bytes(data[: 2880 + 100])
    paths += [tmp_path / "cut.fits", data_dir / "sep" / "image.fits"]
    quick = {}
    for p in paths:
        try:
            opened = fitsfmt.load(str(p))
            slow = opened.count
            opened.close()
        except ReadError as exc:
            slow = exc.count
        quick[p.stem] = fitsfmt.quick_count(str(p))
        assert quick[p.stem] in (None, slow), p.stem
    assert quick == {"img": 1, "cube": 7, "lead1": 1, "mid1": 3, "line": None, "4d": None,
                     "ext": None, "fz": None, "cut": 7, "image": 1}  # fmt: skip
    assert fitsfmt.quick_count(str(tmp_path / "cube.fits"), hdu=1) is None
