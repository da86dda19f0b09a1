"""FITS images and cubes (astropy): ``.fits .fit .fts``, gzip'ed, and ``.fz`` tiles.

Planes are read one at a time through ``HDU.section`` (file seeks, no full
read). Scaled integer data (``BSCALE``/``BZERO``, and the unsigned and signed-
byte conventions) is read raw and scaled here in float64: astropy would scale a
16-bit image in float32, which overflows for ``BSCALE = 1e300`` and loses
precision for ``BZERO = 1e8`` (issue 9). ``BLANK`` pixels of integer data become
NaN. ``SATURATE`` sets the full scale. Tile-compressed images (``.fz``,
``CompImageHDU``) are decompressed by astropy; their header is the image header.
``meta["header"]`` is the HDU's astropy ``Header`` (shared by its planes). A plain
uncompressed primary image skips astropy altogether: its header is a
:class:`RawHeader` (the cards as read; the same values as astropy's ``Header``,
which ``.astropy()`` builds on demand) and each plane is one ``np.fromfile``
(bit-identical). astropy is then imported only for a header that needs it (a
string value read, a celestial WCS), not on the hot path.
"""

from __future__ import annotations

import os
import re
import sys
import threading
from collections.abc import Iterator

import numpy as np

from spotcli.errors import one_line
from spotcli.io.formats.base import (
    Opened,
    Plane,
    ReadError,
    check_dtype,
    quiet_warnings,
    shape_text,
)

NAME = "fits"
LABEL = "FITS"
EXTENSIONS = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fts.gz", ".fz")
BAD_MAGIC = "not a valid FITS file (it does not start with a SIMPLE card)"

_META = ("DATE-OBS", "TIME-OBS", "MJD-OBS", "EXPTIME", "EXPOSURE")
_STORED = {8: np.uint8, 16: np.int16, 32: np.int32, 64: np.int64}


def sniff(head: bytes, name: str) -> bool:
    if head.startswith(b"SIMPLE  ="):
        return True
    return head[:2] == b"\x1f\x8b" and name.lower().endswith(EXTENSIONS)


def _open_hdul(path: str):
    from astropy.io import fits

    try:
        with quiet_warnings():
            return fits.open(
                path,
                memmap=False,
                lazy_load_hdus=True,
                mode="readonly",
                do_not_scale_image_data=True,
            )
    except OSError as exc:
        msg = one_line(exc)
        if path.lower().endswith(".gz") and _gzipped(path):
            raise ReadError(f"truncated or corrupt gzip'ed FITS file ({msg})") from None
        if "END" in msg or "Empty or corrupt" in msg or "truncat" in msg.lower():
            raise ReadError(f"truncated or corrupt FITS header ({msg})") from None
        raise ReadError(f"not a valid FITS file ({msg})") from None
    except Exception as exc:  # astropy raises several kinds on garbage
        raise ReadError(f"not a valid FITS file ({type(exc).__name__}: {one_line(exc)})") from None


def _is_image(h) -> bool:
    return bool(getattr(h, "is_image", False)) and int(h.header.get("NAXIS", 0)) > 0


def _kind(h) -> str:
    name = type(h).__name__
    return {"BinTableHDU": "a binary table", "TableHDU": "an ASCII table"}.get(name, name)


def select_hdu(hdul, hdu):
    """(index, HDU) of the requested HDU or the first one holding image data."""
    if isinstance(hdu, str) and hdu.strip().lstrip("-").isdigit():
        hdu = int(hdu)
    with quiet_warnings():
        if hdu is not None:
            try:
                h = hdul[hdu]
            except (KeyError, IndexError):
                n = len(hdul)
                if isinstance(hdu, int):
                    raise ReadError(f"HDU {hdu} does not exist (file has {n} HDUs)") from None
                names = ", ".join(str(x.name) for x in hdul)
                raise ReadError(f"no HDU named '{hdu}' (HDUs: {names})") from None
            idx = hdul.index_of(hdu) if not isinstance(hdu, int) else hdu
            if not getattr(h, "is_image", False):
                raise ReadError(f"HDU {hdu} is {_kind(h)}, not an image")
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
            if _is_image(h):
                return i, h
            kinds.append("empty primary" if i == 0 else _kind(h))
            i += 1
    raise ReadError(f"no image HDU (found: {', '.join(kinds) or 'nothing'})")


def _layout(hdr):
    """(shape as stored, shape squeezed to 2-D/3-D)."""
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


def _scaling(hdr):
    """(dtype name, bit depth, full scale, bscale, bzero, meta extras)."""
    bitpix = int(hdr["BITPIX"])
    bscale = float(hdr.get("BSCALE", 1.0))
    bzero = float(hdr.get("BZERO", 0.0))
    extras = {}
    if bitpix < 0:
        dtype, full = f"float{-bitpix}", np.inf
        if bscale != 1.0 or bzero != 0.0:
            extras = {"BSCALE": bscale, "BZERO": bzero}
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
    sat = hdr.get("SATURATE")
    if isinstance(sat, int | float) and not isinstance(sat, bool) and np.isfinite(sat):
        full = float(sat)
    return dtype, abs(bitpix), full, bscale, bzero, extras


def _check_size(path: str, h) -> None:
    try:
        info = h.fileinfo()
        start, span, size = int(info["datLoc"]), int(info["datSpan"]), int(h.size)
    except Exception:
        return  # compressed or unusual HDU: let the read itself fail
    actual = os.path.getsize(path)
    if actual < start + size:
        raise ReadError(f"truncated FITS file (expected {start + span} bytes, found {actual})")


def _gzipped(path: str) -> bool:
    with open(path, "rb") as fh:
        return fh.read(2) == b"\x1f\x8b"


def _plain(v) -> bool:
    return isinstance(v, str | int | float | bool)


def quick_count(path: str, hdu=None) -> int | None:
    """Frames of a plain FITS file whose primary HDU holds the image, from its raw
    header cards (~20x faster than astropy on small files); ``None`` when the
    file needs astropy (extensions, gzip, ``--hdu`` other than 0, odd headers).
    Agrees with :func:`load` (a truncated file counts its header's frames)."""
    if hdu not in (None, 0, "0"):
        return None
    want = {b"SIMPLE", b"BITPIX", b"NAXIS", b"GROUPS"}
    cards: dict[str, int] = {}
    try:
        with open(path, "rb") as fh:
            for _ in range(36):  # up to 36 header blocks (1296 cards)
                block = fh.read(2880)
                if len(block) < 2880:
                    return None
                for i in range(0, 2880, 80):
                    key = block[i : i + 8].rstrip()
                    if key == b"END":
                        return _quick_layout(cards)
                    if block[i + 8 : i + 10] == b"= " and (key in want or key[:5] == b"NAXIS"):
                        value = block[i + 10 : i + 80].split(b"/")[0].strip()
                        if key in (b"SIMPLE", b"GROUPS"):
                            cards[key.decode()] = value == b"T"
                        else:
                            cards[key.decode()] = int(value)
    except (OSError, ValueError):
        return None
    return None


def _quick_layout(cards: dict) -> int | None:
    if not cards.get("SIMPLE") or cards.get("GROUPS") or cards.get("BITPIX") not in _BITPIX:
        return None
    naxis = cards.get("NAXIS", 0)
    if not naxis or any(f"NAXIS{k}" not in cards for k in range(1, naxis + 1)):
        return None  # the image is in an extension (or the header is odd): ask astropy
    try:
        _, sq = _layout(cards)
    except ReadError:
        return None
    return 1 if len(sq) == 2 else sq[0]


_BITPIX = (8, 16, 32, 64, -32, -64)


def _fast_header(path: str, hdu):
    """(header, data offset) of a plain uncompressed primary image, read from the raw
    header blocks; ``None`` when the file needs astropy (gzip, ``--hdu`` other than 0,
    an empty primary, random groups, odd headers). The header is a :class:`RawHeader`
    (no astropy import) when every card is plain, else astropy's ``Header``."""
    if hdu not in (None, 0, "0"):
        return None
    try:
        with open(path, "rb") as fh:
            raw = b""
            for n in range(1, 37):  # up to 36 header blocks (1296 cards)
                block = fh.read(2880)
                if len(block) < 2880 or (n == 1 and not block.startswith(b"SIMPLE  =")):
                    return None
                raw += block
                if any(block[i : i + 8] == b"END     " for i in range(0, 2880, 80)):
                    break
            else:
                return None
    except OSError:
        return None
    try:
        with quiet_warnings():
            hdr = RawHeader.parse(raw)
            if hdr is None:
                from astropy.io import fits

                hdr = fits.Header.fromstring(raw)
            if hdr.get("SIMPLE") is not True or hdr.get("GROUPS") is True:
                return None
            if int(hdr.get("NAXIS", 0)) == 0 or int(hdr["BITPIX"]) not in _BITPIX:
                return None
            if int(hdr.get("PCOUNT", 0)) != 0 or int(hdr.get("GCOUNT", 1)) != 1:
                return None
    except Exception:
        return None
    return hdr, n * 2880


_COMMENTARY = ("", "COMMENT", "HISTORY")
_KEYWORD = re.compile(rb"[A-Z0-9_-]*")
_INT = re.compile(r" *([+-]?\d+) *(?:/.*)?")
_FLOAT = re.compile(r" *([+-]?(?:\.\d+|\d+\.\d*|\d+(?=[eEdD]))(?:[eEdD][+-]?\d+)?) *(?:/.*)?")
_BOOL = re.compile(r" *([FT]) *(?:/.*)?")
#: a string value that might be a record-valued keyword card (astropy renames the keyword)
_RVKC = re.compile(r" *' *[a-zA-Z_]\w*(?:\.\w+)* *:")
_END = b"END" + b" " * 77


class RawHeader:
    """A plain FITS header read from its cards without astropy: keyword -> value,
    read-only, with astropy ``Header``'s values (``int``/``float``/``bool`` parsed
    here by astropy's rules; strings, comments and anything unusual by astropy's
    own ``Header``, built on first need by :meth:`astropy`). :meth:`parse` gives
    ``None`` for a header astropy should read (non-ASCII, HIERARCH, CONTINUE,
    duplicate or malformed keywords, record-valued cards)."""

    __slots__ = ("_raw", "_cards", "_index", "_values", "_astropy")

    def __init__(self, raw: bytes, cards: list, index: dict):
        self._raw = raw
        self._cards = cards  #: (keyword, 80-character card image) in order, END excluded
        self._index = index  #: keyword -> position of its card (value cards only)
        self._values: dict = {}
        self._astropy = None

    @classmethod
    def parse(cls, raw: bytes):
        if not raw.isascii():
            return None
        cards: list = []
        index: dict = {}
        for i in range(0, len(raw), 80):
            card = raw[i : i + 80]
            if card == _END:
                return cls(raw, cards, index)
            if card.startswith(b"END "):
                return None
            field = card[:8]
            key = field.rstrip()
            if (
                not _KEYWORD.fullmatch(key)
                or b" " in key
                or key in (b"HIERARCH", b"CONTINUE")
                or min(card) < 0x20
                or max(card) > 0x7E
            ):
                return None
            k = key.decode()
            text = card.decode()
            if k in _COMMENTARY:
                cards.append((k, text))
                continue
            if card[8:10] != b"= " or k in index or _RVKC.match(text, 10):
                return None
            index[k] = len(cards)
            cards.append((k, text))
        return None

    def astropy(self):
        """The same header as an astropy ``Header`` (built once)."""
        if self._astropy is None:
            from astropy.io import fits

            with quiet_warnings():
                self._astropy = fits.Header.fromstring(self._raw)
        return self._astropy

    def keys(self):
        return [k for k, _ in self._cards]

    def __iter__(self):
        return iter(self.keys())

    def __len__(self) -> int:
        return len(self._cards)

    def __contains__(self, key) -> bool:
        key = str(key).upper()
        return key in self._index or (key in _COMMENTARY and key in self.keys())

    def __getitem__(self, key):
        key = str(key).upper()
        if key in self._values:
            return self._values[key]
        pos = self._index.get(key)
        if pos is None:
            return self.astropy()[key]  # commentary cards, or astropy's KeyError
        text = self._cards[pos][1][10:]
        m = _INT.fullmatch(text)
        if m:
            v = int(m.group(1))
        elif (m := _FLOAT.fullmatch(text)) is not None:
            v = float(m.group(1).translate(_FIX_FP))
        elif (m := _BOOL.fullmatch(text)) is not None:
            v = m.group(1) == "T"
        else:
            v = self.astropy()[key]  # strings, complex, undefined, or astropy's error
        self._values[key] = v
        return v

    def get(self, key, default=None):
        return self[key] if key in self else default

    def images(self, keyword: re.Pattern) -> tuple:
        """The card images whose keyword matches ``keyword`` (in order)."""
        return tuple(c for k, c in self._cards if k and keyword.match(k))

    def tostring(self) -> str:
        return self.astropy().tostring()

    def __repr__(self) -> str:
        return "\n".join(c for _, c in self._cards)


_FIX_FP = str.maketrans("dD", "eE")


def _fast_load(path: str, hdu) -> Opened | None:
    """:func:`load` without astropy's HDU machinery for a plain primary image:
    each plane is one ``np.fromfile`` of the stored big-endian values, scaled as
    :func:`load` scales astropy's (bit-identical); ``None`` to use astropy."""
    got = _fast_header(path, hdu)
    if got is None:
        return None
    hdr, start = got
    try:
        with quiet_warnings():
            shape, sq = _layout(hdr)
            dtype, bits, full, bscale, bzero, extras = _scaling(hdr)
            meta = {k: hdr[k] for k in _META if k in hdr and _plain(hdr[k])}
            bitpix = int(hdr["BITPIX"])
            blank = hdr.get("BLANK") if bitpix > 0 else None
    except Exception:
        return None  # let astropy's path say what is wrong
    if not isinstance(blank, int) or isinstance(blank, bool):
        blank = None
    stored = np.dtype(_STORED[bitpix] if bitpix > 0 else f"f{-bitpix // 8}").newbyteorder(">")
    plane = int(np.prod(shape[-2:]))
    count = 1 if len(sq) == 2 else sq[0]
    if os.path.getsize(path) < start + int(np.prod(shape)) * stored.itemsize:
        return None  # truncated: astropy's path raises the message
    meta.update(extras, hdu=0, dtype=dtype, bit_depth=bits, header=hdr)
    scaled = bscale != 1.0 or bzero != 0.0
    finite = _finite(bitpix, blank, bscale, bzero)
    ordinary = _ordinary(bitpix, blank, bscale, bzero)
    fh = open(path, "rb")
    kernel = _kernel(bitpix, blank, scaled)
    if kernel is not None:
        mode = 2 if bscale != 1.0 else (1 if scaled else 0)
        has_blank = blank is not None
        nbytes = plane * stored.itemsize
        native = np.dtype(f"u{stored.itemsize}")

    def planes(first: int = 0) -> Iterator[Plane]:
        for i in range(first, count):
            fh.seek(start + i * plane * stored.itemsize)
            if kernel is not None:  # one pass: read bytes, swap, scale into a fresh array
                buf = _buffer(nbytes)
                if fh.readinto(buf) < nbytes:
                    raise ReadError(f"truncated or corrupt FITS data in plane {i}")
                data = np.empty(shape[-2:], np.float64)
                kernel(buf.view(native), mode, has_blank, blank or 0, bscale, bzero, data.ravel())
                yield Plane(i, data, full, dict(meta), finite=finite, ordinary=ordinary)
                continue
            raw = np.fromfile(fh, dtype=stored, count=plane)
            if raw.size < plane:
                raise ReadError(f"truncated or corrupt FITS data in plane {i}")
            data = _physical(raw.reshape(shape[-2:]), blank, scaled, bscale, bzero)
            yield Plane(i, data, full, dict(meta), finite=finite, ordinary=ordinary)

    return Opened(count, planes, fh.close)


_KERNELS: dict | None = None
_scratch = threading.local()


def _kernel(bitpix: int, blank, scaled: bool):
    """The numba kernel of :mod:`._fits_kernels` turning stored big-endian integers of
    ``bitpix`` into :func:`_physical`'s float64 (bit-identical), or ``None`` to use
    numpy: floats, unscaled data without BLANK (returned as stored), a big-endian
    machine, a BLANK outside the stored range, or numba unavailable. numba is not
    imported for this (~0.5 s): the kernels serve once something else (detection)
    has imported it, and the first frames of a run read through numpy (same bits)."""
    global _KERNELS
    if bitpix <= 0 or not (scaled or blank is not None) or sys.byteorder != "little":
        return None
    if _KERNELS is None and "numba" not in sys.modules:
        return None
    if blank is not None:
        info = np.iinfo(_STORED[bitpix])
        if not info.min <= blank <= info.max:
            return None
    if _KERNELS is None:
        try:
            from spotcli import jit

            k = jit.kernels("spotcli.io.formats._fits_kernels")
            _KERNELS = dict.fromkeys((8, 16, 32, 64), k.physical)
        except Exception:  # numba missing or broken: numpy's path
            _KERNELS = {}
    kernel = _KERNELS.get(bitpix)
    if kernel is not None:
        from spotcli import jit

        jit.announce("FITS reading", kernel)
    return kernel


def _buffer(nbytes: int) -> np.ndarray:
    """A reusable byte buffer of ``nbytes`` (per thread; its contents never escape)."""
    buf = getattr(_scratch, "buf", None)
    if buf is None or buf.size < nbytes:
        buf = _scratch.buf = np.empty(nbytes, np.uint8)
    return buf[:nbytes]


def _physical(raw: np.ndarray, blank, scaled: bool, bscale: float, bzero: float) -> np.ndarray:
    """Stored values to physical ones, in float64 (FITS 4.0 eq. 3: BZERO + BSCALE ×
    stored), BLANK (integers only) to NaN; unscaled data without BLANK as stored.
    One home for the fast reader and the astropy one, so both give the same bits."""
    if blank is not None or (scaled and bscale != 1.0):
        data = raw.astype(np.float64)
        if blank is not None:
            data[raw == blank] = np.nan
        if scaled:
            data *= bscale
            data += bzero
        return data
    if scaled:  # BSCALE = 1: float64(stored) + BZERO in one pass
        return np.add(raw, bzero, dtype=np.float64)
    return raw


def _finite(bitpix: int, blank, bscale: float, bzero: float) -> bool:
    """Integer data without BLANK whose physical values cannot overflow float64:
    ``|BSCALE| * 2**bits + |BZERO|`` bounds every ``BZERO + BSCALE * stored``."""
    if bitpix <= 0 or blank is not None:
        return False
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.isfinite(abs(bscale) * 2.0**bitpix + abs(bzero)))


def _ordinary(bitpix: int, blank, bscale: float, bzero: float) -> bool:
    """Integer data without BLANK whose physical values are integers of magnitude
    below 2**60: BSCALE 1, an integer BZERO, ``2**bits + |BZERO| <= 2**60``
    (Frame.ordinary)."""
    return (
        0 < bitpix <= 32
        and blank is None
        and bscale == 1.0
        and float(bzero).is_integer()
        and 2.0**bitpix + abs(bzero) <= 2.0**60
    )


def load(path: str, hdu=None) -> Opened:
    fast = _fast_load(path, hdu)
    if fast is not None:
        return fast
    hdul = _open_hdul(path)
    count = None
    try:
        with quiet_warnings():
            idx, h = select_hdu(hdul, hdu)
            hdr = h.header
            shape, sq = _layout(hdr)
            count = 1 if len(sq) == 2 else sq[0]
            dtype, bits, full, bscale, bzero, extras = _scaling(hdr)
            if type(h).__name__ in ("PrimaryHDU", "ImageHDU") and not _gzipped(path):
                _check_size(path, h)
            meta = {k: hdr[k] for k in _META if k in hdr and _plain(hdr[k])}
            meta.update(extras, hdu=idx, dtype=dtype, bit_depth=bits, header=hdr)
            if idx > 0:  # an extension: time keywords often sit in the primary header only
                meta["primary_header"] = hdul[0].header
            is_int = int(hdr["BITPIX"]) > 0
            blank = hdr.get("BLANK") if is_int else None
            if not isinstance(blank, int) or isinstance(blank, bool):
                blank = None
    except ReadError as exc:
        hdul.close()
        exc.count = count
        raise
    except BaseException:
        hdul.close()
        raise
    scaled = bscale != 1.0 or bzero != 0.0
    finite = _finite(int(hdr["BITPIX"]), blank, bscale, bzero)
    ordinary = _ordinary(int(hdr["BITPIX"]), blank, bscale, bzero)
    frame_axis = None if len(sq) == 2 else next(k for k, s in enumerate(shape) if s != 1)

    def planes(start: int = 0) -> Iterator[Plane]:
        for i in range(start, count):
            key = tuple(
                slice(None) if k >= len(shape) - 2 else (i if k == frame_axis else 0)
                for k in range(len(shape))
            )
            try:
                with quiet_warnings():
                    raw = np.asarray(h.section[key])
            except Exception as exc:  # damaged tiles or a short file
                raise ReadError(
                    f"truncated or corrupt FITS data in plane {i} "
                    f"({type(exc).__name__}: {one_line(exc, 160)})"
                ) from None
            check_dtype(raw.dtype)
            data = _physical(raw, blank, scaled, bscale, bzero)
            yield Plane(i, data, full, dict(meta), finite=finite, ordinary=ordinary)

    return Opened(count, planes, hdul.close)
