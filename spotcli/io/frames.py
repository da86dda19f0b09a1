"""Lazy frame iteration over many files, frame counting and single-image reads."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from spotcli.io.errors import Frame, InputError, Skipped, one_line
from spotcli.io.readers import Plane, ReadError, count, planes, shape_text

#: Frames smaller than this along either axis are skipped: a spot needs a peak
#: pixel with a neighbour on each side.
MIN_SIDE = 3

INVERT_FLOAT_NOTICE = "--invert on float data: each frame is inverted about its own maximum"
_CV2_EXTENSIONS = (".png", ".pgm", ".ppm", ".pnm", ".bmp", ".jpg", ".jpeg")


def _unexpected(exc: Exception) -> str:
    return f"cannot read file ({type(exc).__name__}: {one_line(exc, 200)})"


def _to_float(plane: Plane) -> np.ndarray:
    data = np.asarray(plane.data)
    if data.dtype == np.bool_:
        data = data.view(np.uint8)
    return np.ascontiguousarray(data, dtype=np.float64)


def _invert(data: np.ndarray, full_scale: float) -> np.ndarray:
    """``full_scale - data``; for float data (infinite full scale) the frame's finite max."""
    if not np.isfinite(full_scale):
        finite = data[np.isfinite(data)]
        full_scale = float(finite.max()) if finite.size else 0.0
    np.subtract(full_scale, data, out=data)
    return data


def iter_frames(
    paths: Sequence[str],
    hdu: int | str | None = None,
    invert: bool = False,
    notify: Callable[[str], None] | None = None,
) -> Iterator[Frame | Skipped]:
    """Lazily yield the frames of all ``paths`` in order.

    Memory stays bounded by a few frames: FITS planes are read one at a time
    through ``section`` (file seeks, no full read), TIFF pages one at a time. A file that
    cannot be read yields ONE :class:`Skipped` (with ``frame_in_file`` set when
    some of its frames were already yielded) and iteration continues with the
    next file. ``notify(msg)`` is called once per distinct notice per run (colour
    converted to grey, --invert on float data). ``hdu`` applies to FITS only.

    ``invert``: ``data = full_scale - data`` where ``full_scale`` is the
    saturation level (the integer dtype's maximum, or ``2**bits - 1`` for fewer
    stored bits, a PGM's maxval, or the FITS ``SATURATE`` keyword) and, for
    float data, the frame's maximum finite value. ``Frame.saturation`` stays
    that full scale (``inf`` for float data).
    """
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    told: set[str] = set()

    def tell(msg: str | None) -> None:
        if msg and msg not in told:
            told.add(msg)
            if notify is not None:
                notify(msg)

    index = 0
    for raw in paths:
        path = os.fspath(raw)
        done = 0
        try:
            with contextlib.closing(planes(path, hdu)) as it:
                for plane in it:
                    h, w = np.shape(plane.data)
                    if min(h, w) < MIN_SIDE:
                        raise ReadError(
                            f"image is {w}x{h} pixels: too small for spot detection "
                            f"(needs at least {MIN_SIDE}x{MIN_SIDE})"
                        )
                    data = _to_float(plane)
                    tell(plane.notice)
                    if invert:
                        if not np.isfinite(plane.full_scale):
                            tell(INVERT_FLOAT_NOTICE)
                        data = _invert(data, plane.full_scale)
                    yield Frame(data, path, plane.index, index, plane.meta, float(plane.full_scale))
                    index += 1
                    done += 1
        except ReadError as exc:
            yield Skipped(path, exc.problem, done if done else None)
        except (KeyboardInterrupt, GeneratorExit):
            raise
        except Exception as exc:  # never let a library traceback escape for one bad file
            yield Skipped(path, _unexpected(exc), done if done else None)


def count_frames(paths: Sequence[str], hdu: int | str | None = None) -> int | None:
    """Cheap, header-only count of the frames :func:`iter_frames` will yield.

    Unreadable files count 0 (they become a :class:`Skipped`). Returns ``None``
    if counting itself fails unexpectedly.
    """
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    total = 0
    try:
        for raw in paths:
            path = os.fspath(raw)
            if path.lower().endswith(_CV2_EXTENSIONS):
                total += 1 if os.path.isfile(path) else 0
                continue
            try:
                total += count(path, hdu)
            except ReadError:
                pass
            except Exception:
                pass
    except Exception:
        return None
    return total


def read_image(
    path: str | os.PathLike,
    hdu: int | str | None = None,
    notify: Callable[[str], None] | None = None,
) -> np.ndarray:
    """The first frame of ``path`` as a 2-D float64 array (for --dark/--flat/--mask).

    BSCALE/BZERO and colour->grey apply as in :func:`iter_frames`; no --invert.
    Raises :class:`InputError` naming the file.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(path, "no such file or directory")
    try:
        with contextlib.closing(planes(path, hdu, first_only=True)) as it:
            plane = next(it, None)
    except ReadError as exc:
        raise InputError(path, exc.problem) from None
    except Exception as exc:
        raise InputError(path, _unexpected(exc)) from None
    if plane is None:
        raise InputError(path, "no image data")
    if notify is not None and plane.notice:
        notify(plane.notice)
    return _to_float(plane)


def describe_shape(a: np.ndarray) -> str:
    """'WxH' of a 2-D array."""
    return shape_text(np.shape(a))
