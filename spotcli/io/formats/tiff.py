"""TIFF (tifffile): single and multi-page, ImageJ stacks, packed 10/12/14-bit, palette.

Pages are decoded one at a time. An ImageJ stack written with only its first
IFD ("truncated") is memory-mapped. Packed integers without ``imagecodecs`` are
unpacked with numpy; LZW and other codecs tifffile lacks are decoded with
OpenCV's libtiff. A broken IFD chain or pixel data past the end of the file is
reported, not silently dropped; a file with no pages is one clear line.
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Iterator

import numpy as np

from spotcli.errors import one_line
from spotcli.io.formats.base import (
    COLOUR_NOTICE,
    Opened,
    Plane,
    ReadError,
    check_dtype,
    int_full_scale,
    quiet_tifffile,
    to_grey,
)

NAME = "tiff"
LABEL = "TIFF"
EXTENSIONS = (".tif", ".tiff")
BAD_MAGIC = "not a valid TIFF file (bad header)"

_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_CHECK_REDUCED = 64  #: files with at most this many pages are checked for thumbnails


def sniff(head: bytes, name: str) -> bool:
    return head[:4] in _MAGIC


def _open_tif(path: str):
    import tifffile

    try:
        with quiet_tifffile():
            return tifffile.TiffFile(path)
    except Exception as exc:
        raise ReadError(f"not a valid TIFF file ({one_line(exc)})") from None


def _page_grey(arr: np.ndarray, page) -> tuple[np.ndarray, str | None]:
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


def _full_scale(tif, page, dtype) -> tuple[float, int]:
    bits = int(getattr(page, "bitspersample", 0) or np.dtype(dtype).itemsize * 8)
    full = int_full_scale(dtype, bits) if np.dtype(dtype).kind in "uib" else np.inf
    with contextlib.suppress(Exception):
        sat = (tif.shaped_metadata or ({},))[0].get("SATURATE")
        if sat is not None and np.isfinite(float(sat)):
            full = float(sat)
    return full, bits


def _unpack_bits(tif, page) -> np.ndarray:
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


def _cv2_page(path: str, k: int, page, i: int) -> tuple[np.ndarray, str | None]:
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


def _check_chain(tif, last, size: int, found: int) -> None:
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


def _check_page(page, i: int, size: int) -> None:
    """Raise if the page's pixel data extends past the end of the file."""
    try:
        ends = [
            int(o) + int(c) for o, c in zip(page.dataoffsets, page.databytecounts, strict=False)
        ]
    except Exception:
        return
    if ends and max(ends) > size:
        raise ReadError(f"truncated TIFF file (page {i} needs {max(ends)} bytes, found {size})")


def load(path: str, hdu=None) -> Opened:
    tif = _open_tif(path)
    try:
        with quiet_tifffile():
            pages = tif.pages
            npages = len(pages)
            if npages == 0:
                raise ReadError("TIFF file holds no pages (no image data)")
            first = pages.first if hasattr(pages, "first") else pages[0]
            ij = tif.imagej_metadata if tif.is_imagej else None
            images = int((ij or {}).get("images", 1))
            labels = (ij or {}).get("Labels") if ij else None
            # reduced-resolution pages (thumbnails) are left out; parsing every IFD
            # costs ~1 ms a page, so only short files are checked (long stacks hold frames)
            keep = (
                [k for k in range(npages) if not getattr(pages[k], "is_reduced", False)]
                if npages <= _CHECK_REDUCED
                else range(npages)
            )
    except BaseException:
        tif.close()
        raise
    base = {"dtype": str(first.dtype)}
    size = os.path.getsize(path)
    if images > npages == 1:
        # ImageJ stack with only the first IFD written ("truncated"): memory map it.
        need = 0
        with contextlib.suppress(Exception):
            need = int(first.dataoffsets[0]) + images * int(first.nbytes)
        if need > size:
            tif.close()
            raise ReadError(
                f"truncated TIFF file (ImageJ stack of {images} pages needs {need} bytes, "
                f"found {size})",
                count=images,
            )
        return Opened(
            images, lambda start=0: _imagej(path, tif, first, labels, base, start), tif.close
        )

    def planes(start: int = 0) -> Iterator[Plane]:
        i = start
        for k in keep[start:]:
            with quiet_tifffile():
                page = pages[k]
                _check_page(page, i, size)
                decoded = None
                try:
                    arr = page.asarray()
                except NotImplementedError:
                    arr = _unpack_bits(tif, page)  # packed 10/12/14-bit without imagecodecs
                except Exception as exc:
                    if "imagecodecs" not in str(exc):
                        raise ReadError(f"corrupt TIFF page {i} ({one_line(exc, 200)})") from None
                    decoded = _cv2_page(path, k, page, i)  # e.g. LZW without imagecodecs
                    arr = decoded[0]
            check_dtype(arr.dtype)
            grey, notice = decoded if decoded is not None else _page_grey(arr, page)
            full, bits = _full_scale(tif, page, arr.dtype)
            if notice is not None and notice.startswith("palette"):
                full = int_full_scale(page.colormap.dtype)  # grey is in colour-map units
            meta = {**base, "dtype": str(arr.dtype), "bit_depth": bits}
            if labels and i < len(labels):
                meta["label"] = labels[i]
            yield Plane(i, grey, full, meta, notice)
            i += 1
        if start == 0 or i > start:
            _check_chain(tif, pages[npages - 1], size, i)

    return Opened(len(keep), planes, tif.close)


def _imagej(path, tif, first, labels, base, start: int) -> Iterator[Plane]:
    import tifffile

    with quiet_tifffile():
        try:
            stack = tifffile.memmap(path, series=0, mode="r")
        except Exception:
            stack = tif.series[0].asarray()
    stack = stack.reshape((-1, *first.shape))
    check_dtype(stack.dtype)
    full, bits = _full_scale(tif, first, stack.dtype)
    for i in range(start, stack.shape[0]):
        grey, notice = _page_grey(np.array(stack[i]), first)
        meta = {**base, "bit_depth": bits}
        if labels and i < len(labels):
            meta["label"] = labels[i]
        yield Plane(i, grey, full, meta, notice)
