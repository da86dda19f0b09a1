"""Atomic output: text, CSV, JSON and image sequences (FITS cube / multi-page TIFF).

Every file is written to a temporary file in the destination folder and then
moved into place with :func:`os.replace`, so a reader never sees half a file
and an interrupted run leaves the old file intact. ``'-'`` means stdout. A destination
that cannot be written (missing folder, no permission) raises :class:`InputError`.

An existing destination that is not a regular file (a character device such as
``/dev/null``, a FIFO, a socket) is never replaced: renaming onto it would turn
the device node into a plain file. Text goes straight to it; a binary format
that needs a seekable file (FITS, TIFF) is built in the system temporary folder
and copied into it. A write error there (ENOSPC from ``/dev/full``) is an
:class:`spotcli.errors.OutputError` naming the destination.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable

import numpy as np

from spotcli.io.errors import InputError


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def is_special(path) -> bool:
    """``path`` exists and is not a regular file (a device, FIFO or socket; symlinks
    followed): it must be written in place, never replaced by a rename."""
    import stat

    try:
        return not stat.S_ISREG(os.stat(os.fspath(path)).st_mode)
    except (OSError, ValueError):
        return False


def replace_target(path) -> str:
    """The file an atomic replace must land on: a symlink's target (so the link
    stays a link), else ``path`` itself."""
    path = os.fspath(path)
    return os.path.realpath(path) if os.path.islink(path) else path


def copy_into(src: str, dest: str) -> None:
    """Stream the file ``src`` into the existing non-regular ``dest`` (no rename, no
    truncation of a device). OutputError naming ``dest`` on a write error."""
    import shutil

    from spotcli.io.tables import _output_error

    try:
        with open(src, "rb") as fi, open(dest, "wb") as fo:
            shutil.copyfileobj(fi, fo, 1 << 20)
    except OSError as exc:
        raise _output_error(dest, exc) from None


@contextlib.contextmanager
def _special_path(path: str):
    """A temp path in the system temp folder, copied into the device ``path`` on success."""
    fd, tmp = tempfile.mkstemp(prefix="spotcli-", suffix=".tmp")
    os.close(fd)
    try:
        yield tmp
        copy_into(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


@contextlib.contextmanager
def _atomic_path(path: str | os.PathLike):
    """Yield a temp path next to ``path``; on success rename it onto ``path``.

    For an existing non-regular ``path`` (device, FIFO): a temp file elsewhere,
    copied into it (see :func:`is_special`)."""
    path = os.fspath(path)
    if is_special(path):
        with _special_path(path) as tmp:
            yield tmp
        return
    name, path = path, replace_target(path)  # errors name what the user gave
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        if not os.path.isdir(folder):
            raise InputError(name, f"cannot write: folder {folder} does not exist") from None
        raise InputError(name, f"cannot write: {exc.strerror or exc}") from None
    os.close(fd)
    try:
        yield tmp
        mode = os.stat(path).st_mode & 0o7777 if os.path.exists(path) else 0o666 & ~_umask()
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _write_via(path, write: Callable) -> None:
    """``write(fh)`` to stdout for '-' else atomically to ``path`` (text, utf-8, '\\n')."""
    if os.fspath(path) == "-":
        write(sys.stdout)
        sys.stdout.flush()
        return
    if is_special(path):  # a device or FIFO: written in place, streamed
        from spotcli.io.tables import _output_error

        try:
            with open(path, "w", encoding="utf-8", newline="") as fh:
                write(fh)
        except OSError as exc:
            raise _output_error(path, exc) from None
        return
    with _atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` atomically ('-' = stdout)."""
    _write_via(path, lambda fh: fh.write(text))


def atomic_write_csv(df, path) -> None:
    """Write a pandas DataFrame as CSV atomically ('-' = stdout), without the index.

    Floats are written by pandas' default formatter, which uses Python's shortest
    round-trip ``repr``: reading back with ``pd.read_csv(..., float_precision=
    "round_trip")`` gives the identical float64. NaN is written as ``nan``.
    """
    _write_via(path, lambda fh: df.to_csv(fh, index=False, lineterminator="\n", na_rep="nan"))


def _json_default(o):
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if isinstance(o, set | frozenset | tuple):
        return list(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


def to_jsonable(obj, *, finite: bool = False):
    """Recursively convert numpy types, paths and dataclasses to plain JSON types.

    ``finite=True`` also turns non-finite floats (NaN, ±inf) into ``None``, for
    strict JSON (calibration files); otherwise they are kept.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, finite=finite) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [to_jsonable(v, finite=finite) for v in obj]
    if isinstance(obj, float):
        return None if finite and not math.isfinite(obj) else obj
    if isinstance(obj, str | int | bool) or obj is None:
        return obj
    return to_jsonable(_json_default(obj), finite=finite)


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON atomically ('-' = stdout); numpy types converted.

    Non-finite floats are written as Python's ``NaN``/``Infinity`` (read back by
    :func:`json.load`).
    """
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=True) + "\n"
    atomic_write_text(path, text)


def _fits_header(header: dict | None):
    from astropy.io import fits

    hdr = fits.Header()
    for key, value in (header or {}).items():
        if isinstance(value, tuple):
            value = (to_jsonable(value[0]), *value[1:])
        else:
            value = to_jsonable(value)
            if isinstance(value, float) and not math.isfinite(value):
                continue  # FITS cannot hold inf/NaN header values
        hdr[key] = value
    return hdr


def write_frames(path, frames: np.ndarray, fmt: str | None = None, header: dict | None = None):
    """Write an ``(n, h, w)`` or ``(h, w)`` array as a FITS cube or multi-page TIFF.

    The format is ``fmt`` ('fits' or 'tiff') or else the extension. The dtype is
    kept (uint8, uint16, int16, int32, float32, float64, ...; FITS stores uint16
    as int16 with BZERO = 32768, as astropy does). ``header`` goes into the FITS
    header, or into the TIFF's JSON description (tifffile "shaped" metadata;
    read back by :func:`tifffile.TiffFile.shaped_metadata`). Atomic.
    """
    frames = np.asarray(frames)
    if frames.ndim not in (2, 3):
        raise ValueError(f"frames must be (n, h, w) or (h, w), got shape {frames.shape}")
    if fmt is None:
        name = os.fspath(path).lower()
        if name.endswith((".fits", ".fit", ".fts")):
            fmt = "fits"
        elif name.endswith((".tif", ".tiff")):
            fmt = "tiff"
        else:
            raise ValueError(f"cannot tell the format of '{path}': use .fits or .tif, or fmt=")
    fmt = fmt.lower()
    if fmt in ("tif",):
        fmt = "tiff"
    if fmt not in ("fits", "tiff"):
        raise ValueError(f"fmt must be 'fits' or 'tiff', got '{fmt}'")
    with _atomic_path(path) as tmp:
        if fmt == "fits":
            from astropy.io import fits

            fits.PrimaryHDU(data=frames, header=_fits_header(header)).writeto(tmp, overwrite=True)
        else:
            import tifffile

            meta = {k: to_jsonable(v) for k, v in (header or {}).items()}
            meta = {
                k: v for k, v in meta.items() if not (isinstance(v, float) and not math.isfinite(v))
            }
            tifffile.imwrite(tmp, frames, photometric="minisblack", metadata=meta or None)
