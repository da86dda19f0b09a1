"""Per-format readers: FITS (astropy), TIFF (tifffile), everything else (OpenCV).

Each reader is a generator of :class:`Plane` for one file, reading one plane
at a time (FITS through ``section`` (file seeks, no full read), TIFF page by page) so that
memory stays bounded by a few frames. A reader raises :class:`ReadError` with a
one-line problem; :func:`spotcli.io.frames.iter_frames` turns that (and any
unexpected library exception) into a :class:`~spotcli.io.Skipped`.

Colour to grey uses the ITU-R BT.601 luma weights ``Y = 0.299 R + 0.587 G +
0.114 B`` (the weights of OpenCV's ``cvtColor`` and PIL's ``convert("L")``),
computed in float64 without rounding; an alpha channel is ignored.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import struct
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from spotcli.io.errors import one_line
from spotcli.io.paths import FITS_EXTENSIONS, TIFF_EXTENSIONS

#: BT.601 luma weights for R, G, B.
GREY_WEIGHTS = (0.299, 0.587, 0.114)
COLOUR_NOTICE = "colour image converted to grey (Y = 0.299 R + 0.587 G + 0.114 B, alpha ignored)"

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


class ReadError(Exception):
    """One-line reason why a file (or a plane of it) cannot be read."""

    def __init__(self, problem: str):
        self.problem = one_line(problem)
        super().__init__(self.problem)


@dataclass
class Plane:
    """One 2-D plane as read, before --invert."""

    index: int  #: frame_in_file
    data: np.ndarray  #: 2-D, native dtype or float64 after colour conversion
    full_scale: float  #: saturation / invert full scale; inf for float data
    meta: dict = field(default_factory=dict)
    notice: str | None = None  #: one-time notice (e.g. colour converted)


# --------------------------------------------------------------------------- helpers


def sniff(path: str) -> str:
    """'fits', 'tiff' or 'cv2' from the file's first bytes (and name for gzip)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(80)
    except IsADirectoryError:
        raise ReadError("is a folder, not an image file") from None
    except FileNotFoundError:
        raise ReadError("no such file") from None
    except OSError as exc:
        raise ReadError(f"cannot open file ({exc.strerror or exc})") from None
    name = path.lower()
    if not head:
        raise ReadError("empty file (0 bytes)")
    if head.startswith(b"SIMPLE  ="):
        return "fits"
    if head[:2] == b"\x1f\x8b" and name.endswith(FITS_EXTENSIONS):
        return "fits"
    if head[:4] in _TIFF_MAGIC:
        return "tiff"
    if name.endswith(FITS_EXTENSIONS):
        raise ReadError("not a valid FITS file (it does not start with a SIMPLE card)")
    if name.endswith(TIFF_EXTENSIONS):
        raise ReadError("not a valid TIFF file (bad header)")
    return "cv2"


def int_full_scale(dtype: np.dtype, bits: int | None = None) -> float:
    """Largest value of an integer dtype, or of ``bits`` bits when fewer."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return 1.0
    if dtype.kind not in "ui":
        return np.inf
    top = float(np.iinfo(dtype).max)
    if bits and bits < dtype.itemsize * 8:
        top = float(2 ** (bits - (1 if dtype.kind == "i" else 0)) - 1)
    return top


def check_dtype(dtype: np.dtype) -> None:
    if np.dtype(dtype).kind not in "uifb":
        raise ReadError(f"unsupported data type {np.dtype(dtype)}")


def to_grey(rgb: np.ndarray, order: str = "RGB") -> np.ndarray:
    """(h, w, >=3) colour (channel ``order`` 'RGB' or 'BGR', alpha ignored) -> float64 grey."""
    wr, wg, wb = GREY_WEIGHTS
    c = rgb.astype(np.float64, copy=False)
    r, g, b = (
        (c[..., 0], c[..., 1], c[..., 2]) if order == "RGB" else (c[..., 2], c[..., 1], c[..., 0])
    )
    return wr * r + wg * g + wb * b


@contextlib.contextmanager
def quiet_astropy():
    """Silence astropy's header-verification and truncation warnings (no yield inside)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@contextlib.contextmanager
def quiet_tifffile():
    log = logging.getLogger("tifffile")
    old = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        log.setLevel(old)


def shape_text(shape) -> str:
    """'WxH' for 2-D, 'WxHxN...' in FITS axis order otherwise."""
    return "x".join(str(s) for s in reversed(shape))


# --------------------------------------------------------------------------- FITS

_FITS_META = ("DATE-OBS", "TIME-OBS", "MJD-OBS", "EXPTIME", "EXPOSURE")
_STORED = {8: np.uint8, 16: np.int16, 32: np.int32, 64: np.int64}


def _fits_open(path: str):
    from astropy.io import fits

    try:
        with quiet_astropy():
            return fits.open(path, memmap=False, lazy_load_hdus=True, mode="readonly")
    except OSError as exc:
        msg = one_line(exc)
        if "END" in msg or "Empty or corrupt" in msg or "truncat" in msg.lower():
            raise ReadError(f"truncated or corrupt FITS header ({msg})") from None
        raise ReadError(f"not a valid FITS file ({msg})") from None
    except Exception as exc:  # astropy raises several kinds on garbage
        raise ReadError(f"not a valid FITS file ({type(exc).__name__}: {one_line(exc)})") from None


def _is_image_hdu(h) -> bool:
    return bool(getattr(h, "is_image", False)) and int(h.header.get("NAXIS", 0)) > 0


def _hdu_kind(h) -> str:
    name = type(h).__name__
    return {"BinTableHDU": "a binary table", "TableHDU": "an ASCII table"}.get(name, name)


def _select_hdu(hdul, hdu):
    """(index, HDU) of the requested HDU or the first one holding image data."""
    if isinstance(hdu, str) and hdu.strip().lstrip("-").isdigit():
        hdu = int(hdu)
    with quiet_astropy():
        if hdu is not None:
            try:
                h = hdul[hdu]
            except (KeyError, IndexError):
                n = len(hdul)
                what = f"HDU {hdu}" if isinstance(hdu, int) else f"no HDU named '{hdu}'"
                if isinstance(hdu, int):
                    raise ReadError(f"{what} does not exist (file has {n} HDUs)") from None
                names = ", ".join(str(x.name) for x in hdul)
                raise ReadError(f"{what} (HDUs: {names})") from None
            idx = hdul.index_of(hdu) if not isinstance(hdu, int) else hdu
            if not getattr(h, "is_image", False):
                raise ReadError(f"HDU {hdu} is {_hdu_kind(h)}, not an image")
            if int(h.header.get("NAXIS", 0)) == 0:
                raise ReadError(f"HDU {hdu} holds no data (NAXIS = 0)")
            return idx, h
        kinds = []
        i = 0
        while True:
            try:
                h = hdul[i]
            except IndexError:
                break
            except Exception as exc:  # corrupt later header
                if not kinds:
                    raise
                kinds.append(f"unreadable HDU {i} ({type(exc).__name__})")
                break
            if _is_image_hdu(h):
                return i, h
            kinds.append("empty primary" if i == 0 else _hdu_kind(h))
            i += 1
    raise ReadError(f"no image HDU (found: {', '.join(kinds) or 'nothing'})")


def _fits_layout(h):
    """(shape as stored, shape squeezed to 2-D/3-D)."""
    hdr = h.header
    naxis = int(hdr["NAXIS"])
    shape = tuple(int(hdr[f"NAXIS{k}"]) for k in range(naxis, 0, -1))
    if any(s == 0 for s in shape):
        raise ReadError(f"image HDU holds no data (shape {shape_text(shape)})")
    keep = [k for k, s in enumerate(shape) if s != 1 or k >= len(shape) - 2]
    squeezed = tuple(shape[k] for k in keep)
    if len(squeezed) == 1:
        raise ReadError(f"1-D data ({squeezed[0]} values), not an image")
    if len(squeezed) > 3:
        raise ReadError(
            f"{len(squeezed)}-D data ({shape_text(shape)}) not supported: "
            "expected a 2-D image or a 3-D cube"
        )
    return shape, squeezed


def _fits_scaling(hdr):
    """(dtype str, bit depth, full scale, meta extras) from BITPIX/BSCALE/BZERO/SATURATE."""
    bitpix = int(hdr["BITPIX"])
    bscale = float(hdr.get("BSCALE", 1.0))
    bzero = float(hdr.get("BZERO", 0.0))
    extras = {}
    if bitpix < 0:
        dtype, bits, full = f"float{-bitpix}", -bitpix, np.inf
    else:
        stored = _STORED.get(bitpix)
        if stored is None:
            raise ReadError(f"invalid BITPIX = {bitpix}")
        info = np.iinfo(stored)
        if bscale == 1.0 and bitpix > 8 and bzero == 2.0 ** (bitpix - 1):
            dtype, full = f"uint{bitpix}", float(2**bitpix - 1)
        elif bscale == 1.0 and bitpix == 8 and bzero == -128.0:
            dtype, full = "int8", 127.0
        else:
            dtype = np.dtype(stored).name
            full = max(bscale * info.min + bzero, bscale * info.max + bzero)
            if bscale != 1.0 or bzero != 0.0:
                extras = {"BSCALE": bscale, "BZERO": bzero}
        bits = bitpix
    sat = hdr.get("SATURATE")
    if isinstance(sat, int | float) and not isinstance(sat, bool) and np.isfinite(sat):
        full = float(sat)
    return dtype, bits, full, extras


def _fits_check_size(path: str, h) -> None:
    try:
        info = h.fileinfo()
        start, span, size = int(info["datLoc"]), int(info["datSpan"]), int(h.size)
    except Exception:
        return  # compressed or unusual HDU: let the read itself fail
    actual = os.path.getsize(path)
    if actual < start + size:
        raise ReadError(f"truncated FITS file (expected {start + span} bytes, found {actual})")


def fits_count(path: str, hdu=None) -> int:
    hdul = _fits_open(path)
    try:
        _, h = _select_hdu(hdul, hdu)
        with quiet_astropy():
            _, sq = _fits_layout(h)
            if type(h).__name__ in ("PrimaryHDU", "ImageHDU") and not _gzipped(path):
                _fits_check_size(path, h)
        return 1 if len(sq) == 2 else sq[0]
    finally:
        hdul.close()


def fits_planes(path: str, hdu=None, first_only: bool = False) -> Iterator[Plane]:
    hdul = _fits_open(path)
    try:
        with quiet_astropy():
            idx, h = _select_hdu(hdul, hdu)
            hdr = h.header
            shape, sq = _fits_layout(h)
            dtype, bits, full, extras = _fits_scaling(hdr)
            if type(h).__name__ in ("PrimaryHDU", "ImageHDU") and not _gzipped(path):
                _fits_check_size(path, h)
            meta = {k: hdr[k] for k in _FITS_META if k in hdr and _plain(hdr[k])}
            meta.update(extras, hdu=idx, dtype=dtype, bit_depth=bits)
            plain_int = (
                int(hdr["BITPIX"]) > 0 and dtype == np.dtype(_STORED[int(hdr["BITPIX"])]).name
            )
            blank = hdr.get("BLANK") if plain_int and not extras else None
        n = 1 if len(sq) == 2 else sq[0]
        frame_axis = None if len(sq) == 2 else next(k for k, s in enumerate(shape) if s != 1)
        for i in range(1 if first_only else n):
            key = tuple(
                slice(None) if k >= len(shape) - 2 else (i if k == frame_axis else 0)
                for k in range(len(shape))
            )
            with quiet_astropy():
                plane = np.asarray(h.section[key])
            check_dtype(plane.dtype)
            if blank is not None and plane.dtype.kind in "ui":
                bad = plane == blank
                if bad.any():
                    plane = np.where(bad, np.nan, plane.astype(np.float64))
            yield Plane(i, plane, full, dict(meta))
    finally:
        hdul.close()


def _gzipped(path: str) -> bool:
    with open(path, "rb") as fh:
        return fh.read(2) == b"\x1f\x8b"


def _plain(v) -> bool:
    return isinstance(v, str | int | float | bool)


# --------------------------------------------------------------------------- TIFF


def _tiff_open(path: str):
    import tifffile

    try:
        with quiet_tifffile():
            return tifffile.TiffFile(path)
    except Exception as exc:
        raise ReadError(f"not a valid TIFF file ({one_line(exc)})") from None


def _tiff_page_grey(arr: np.ndarray, page) -> tuple[np.ndarray, str | None]:
    """A decoded page -> 2-D array (colour -> grey with a notice)."""
    photometric = int(getattr(page, "photometric", 1) or 1)
    samples = int(getattr(page, "samplesperpixel", 1) or 1)
    planar = int(getattr(page, "planarconfig", 1) or 1)
    if photometric == 3 and getattr(page, "colormap", None) is not None and arr.ndim == 2:
        rgb = np.moveaxis(page.colormap[:, arr], 0, -1)
        return to_grey(rgb), "palette TIFF converted to grey through its colour map"
    if samples > 1:
        if planar == 2 and arr.ndim == 3:
            arr = np.moveaxis(arr, 0, -1)
        if arr.ndim != 3:
            raise ReadError(f"unsupported TIFF page shape {arr.shape}")
        if photometric in (2, 6) and arr.shape[-1] >= 3:
            return to_grey(arr, "RGB"), COLOUR_NOTICE
        arr = arr[..., 0]  # grey plus extra samples (e.g. alpha)
    arr = np.squeeze(arr) if arr.ndim > 2 else arr
    if arr.ndim != 2:
        raise ReadError(f"unsupported TIFF page shape {arr.shape}")
    return arr, None


def _tiff_full_scale(tif, page, dtype) -> tuple[float, int]:
    bits = int(getattr(page, "bitspersample", 0) or np.dtype(dtype).itemsize * 8)
    full = int_full_scale(dtype, bits) if np.dtype(dtype).kind in "uib" else np.inf
    with contextlib.suppress(Exception):
        sat = (tif.shaped_metadata or ({},))[0].get("SATURATE")
        if sat is not None and np.isfinite(float(sat)):
            full = float(sat)
    return full, bits


def _unpack_bits_page(tif, page) -> np.ndarray:
    """Decode an uncompressed, grey, MSB-first bit-packed page (e.g. 12-bit) with numpy.

    tifffile needs the optional ``imagecodecs`` package for packed integers; this
    covers the common camera case (one sample, no compression, FillOrder 1).
    """
    bits = int(page.bitspersample)
    if not (
        int(page.compression) == 1
        and int(page.samplesperpixel) == 1
        and int(getattr(page, "fillorder", 1) or 1) == 1
        and 1 < bits < 16
    ):
        raise ReadError(f"unsupported packed {bits}-bit TIFF (install imagecodecs)")
    h, w = int(page.imagelength), int(page.imagewidth)
    fh = tif.filehandle
    chunks = []
    for offset, nbytes in zip(page.dataoffsets, page.databytecounts, strict=False):
        fh.seek(int(offset))
        chunks.append(fh.read(int(nbytes)))
    row_bytes = (w * bits + 7) // 8
    raw = np.frombuffer(b"".join(chunks), dtype=np.uint8)
    if raw.size < row_bytes * h:
        raise ReadError(f"truncated {bits}-bit TIFF page ({raw.size} of {row_bytes * h} bytes)")
    rows = np.unpackbits(raw[: row_bytes * h].reshape(h, row_bytes), axis=1)[:, : w * bits]
    weights = (1 << np.arange(bits - 1, -1, -1)).astype(np.uint16)
    return (rows.reshape(h, w, bits).astype(np.uint16) * weights).sum(axis=2, dtype=np.uint16)


def _cv2_tiff_page(path: str, k: int, page, i: int) -> tuple[np.ndarray, str | None]:
    """Decode IFD ``k`` with OpenCV's libtiff when tifffile lacks the codec (LZW, ...)."""
    import cv2

    ok, mats = cv2.imreadmulti(path, start=k, count=1, flags=cv2.IMREAD_UNCHANGED)
    if not ok or not mats:
        codec = getattr(getattr(page, "compression", None), "name", "this")
        raise ReadError(
            f"TIFF page {i} uses {codec} compression, which needs the 'imagecodecs' package"
        )
    arr = mats[0]
    if arr.ndim == 3 and arr.shape[2] >= 3:
        return to_grey(arr, "BGR"), COLOUR_NOTICE
    return (arr[..., 0] if arr.ndim == 3 else arr), None


def _tiff_check_chain(tif, last, size: int, found: int) -> None:
    """Raise if the IFD chain points past the end of the file (truncated multi-page TIFF).

    tifffile stops quietly at a broken chain; without this check the missing pages
    of a truncated file would vanish without a word.
    """
    try:
        t = tif.tiff
        fh = tif.filehandle
        fh.seek(int(last.offset))
        (ntags,) = struct.unpack(t.tagnoformat, fh.read(t.tagnosize))
        fh.seek(int(last.offset) + t.tagnosize + ntags * t.tagsize)
        (nxt,) = struct.unpack(t.offsetformat, fh.read(t.offsetsize))
    except Exception:
        return
    if nxt >= size:
        raise ReadError(
            f"truncated TIFF file (next page expected at byte {nxt}, file has {size} bytes; "
            f"{found} pages read)"
        )


def _tiff_check_page(page, i: int, size: int) -> None:
    """Raise if the page's pixel data extends past the end of the file."""
    try:
        ends = [
            int(o) + int(c) for o, c in zip(page.dataoffsets, page.databytecounts, strict=False)
        ]
    except Exception:
        return
    if ends and max(ends) > size:
        raise ReadError(f"truncated TIFF file (page {i} needs {max(ends)} bytes, found {size})")


def _tiff_pages(tif):
    pages = [p for p in tif.pages if not getattr(p, "is_reduced", False)]
    return pages


def tiff_count(path: str) -> int:
    tif = _tiff_open(path)
    try:
        with quiet_tifffile():
            n = len(_tiff_pages(tif))
            if tif.is_imagej and n == 1:
                n = max(n, int((tif.imagej_metadata or {}).get("images", 1)))
        return n
    finally:
        tif.close()


def tiff_planes(path: str, first_only: bool = False) -> Iterator[Plane]:
    tif = _tiff_open(path)
    try:
        with quiet_tifffile():
            pages = tif.pages
            first = pages.first if hasattr(pages, "first") else pages[0]
            npages = len(pages)
            ij = tif.imagej_metadata if tif.is_imagej else None
            images = int((ij or {}).get("images", 1))
            labels = (ij or {}).get("Labels") if ij else None
        base = {"dtype": str(first.dtype)}
        if images > npages == 1 and not first_only:
            # ImageJ stack with only the first IFD written ("truncated"): memory map it.
            yield from _tiff_truncated(path, tif, first, images, labels, base)
            return
        size = os.path.getsize(path)
        i = 0
        for k in range(npages):
            with quiet_tifffile():
                page = pages[k]
                if getattr(page, "is_reduced", False):
                    continue
                _tiff_check_page(page, i, size)
                decoded = None
                try:
                    arr = page.asarray()
                except NotImplementedError:
                    arr = _unpack_bits_page(tif, page)  # packed 10/12/14-bit without imagecodecs
                except Exception as exc:
                    if "imagecodecs" not in str(exc):
                        raise ReadError(f"corrupt TIFF page {i} ({one_line(exc, 200)})") from None
                    decoded = _cv2_tiff_page(path, k, page, i)  # e.g. LZW without imagecodecs
                    arr = decoded[0]
            check_dtype(arr.dtype)
            grey, notice = decoded if decoded is not None else _tiff_page_grey(arr, page)
            full, bits = _tiff_full_scale(tif, page, arr.dtype)
            if notice is not None and notice.startswith("palette"):
                full = int_full_scale(page.colormap.dtype)  # grey is in colour-map units
            meta = {**base, "dtype": str(arr.dtype), "bit_depth": bits}
            if labels and i < len(labels):
                meta["label"] = labels[i]
            yield Plane(i, grey, full, meta, notice)
            i += 1
            if first_only:
                return
        _tiff_check_chain(tif, pages[npages - 1], size, i)
    finally:
        tif.close()


def _tiff_truncated(path, tif, first, images, labels, base) -> Iterator[Plane]:
    import tifffile

    size = os.path.getsize(path)
    need = 0
    with contextlib.suppress(Exception):
        need = int(first.dataoffsets[0]) + images * int(first.nbytes)
    if need > size:
        raise ReadError(
            f"truncated TIFF file (ImageJ stack of {images} pages needs {need} bytes, found {size})"
        )
    with quiet_tifffile():
        try:
            stack = tifffile.memmap(path, series=0, mode="r")
        except Exception:
            stack = tif.series[0].asarray()
    stack = stack.reshape((-1, *first.shape))
    check_dtype(stack.dtype)
    full, bits = _tiff_full_scale(tif, first, stack.dtype)
    for i in range(stack.shape[0]):
        grey, notice = _tiff_page_grey(np.array(stack[i]), first)
        meta = {**base, "bit_depth": bits}
        if labels and i < len(labels):
            meta["label"] = labels[i]
        yield Plane(i, grey, full, meta, notice)


# --------------------------------------------------------------------------- OpenCV

_PNM_HEADER = re.compile(
    rb"^P([1-6])\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s+"
    rb"(?:#[^\n]*\n\s*)*(\d+)"
)


def _pnm_maxval(path: str) -> int | None:
    try:
        with open(path, "rb") as fh:
            m = _PNM_HEADER.match(fh.read(512))
    except OSError:
        return None
    return int(m.group(4)) if m and m.group(1) in (b"2", b"3", b"5", b"6") else None


def _cv2_imread_quiet(cv2, path: str):
    """``cv2.imread(path, IMREAD_UNCHANGED)`` with OpenCV's own WARN/ERROR logging muted."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    old = None
    if log is not None:
        with contextlib.suppress(Exception):
            old = log.getLogLevel()
            log.setLogLevel(log.LOG_LEVEL_FATAL)
    try:
        return cv2.imread(path, cv2.IMREAD_UNCHANGED)
    finally:
        if old is not None:
            with contextlib.suppress(Exception):
                log.setLogLevel(old)


def cv2_planes(path: str) -> Iterator[Plane]:
    import cv2

    img = _cv2_imread_quiet(cv2, path)
    ext = os.path.splitext(path)[1].lower() or "(no extension)"
    if img is None:
        raise ReadError(f"cannot decode {ext} image (unsupported format or corrupt file)")
    check_dtype(img.dtype)
    dtype = img.dtype
    notice = None
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] == 2:
        img = img[..., 0]  # grey + alpha
    elif img.ndim == 3:
        img = to_grey(img, "BGR")
        notice = COLOUR_NOTICE
    if img.ndim != 2:
        raise ReadError(f"unsupported image shape {img.shape}")
    bits = dtype.itemsize * 8
    full = int_full_scale(dtype) if dtype.kind in "ui" else np.inf
    if ext in (".pgm", ".ppm", ".pnm"):
        maxval = _pnm_maxval(path)
        if maxval:
            full, bits = float(maxval), int(maxval).bit_length()
    yield Plane(0, img, full, {"dtype": str(dtype), "bit_depth": bits}, notice)


# --------------------------------------------------------------------------- dispatch


def planes(path: str, hdu=None, first_only: bool = False) -> Iterator[Plane]:
    kind = sniff(path)
    if kind == "fits":
        return fits_planes(path, hdu, first_only)
    if kind == "tiff":
        return tiff_planes(path, first_only)
    return cv2_planes(path)


def count(path: str, hdu=None) -> int:
    kind = sniff(path)
    if kind == "fits":
        return fits_count(path, hdu)
    if kind == "tiff":
        return tiff_count(path)
    return 1
