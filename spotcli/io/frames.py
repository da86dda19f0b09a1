"""Lazy frame iteration over many sources, header-only counts, single-frame reads.

Sources are paths (any format of :mod:`spotcli.io.formats`) or
:class:`~spotcli.io.formats.ArraySource` (numpy arrays, see
:func:`spotcli.io.expand_inputs`).

Frame numbering: ``Frame.index`` is the frame's position in the whole input
sequence. A source whose header can be read counts its header's frames
(FITS ``NAXIS3``, TIFF pages, video ``CAP_PROP_FRAME_COUNT``, npy shape) whether
or not they can be decoded; one whose header cannot be read counts 1. So a
skipped file leaves a gap and every later frame keeps its number, which is what
lab pairing by frame index relies on; :func:`frame_counts` gives the same counts.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from spotcli.io.errors import Frame, InputError, Skipped, one_line
from spotcli.io.formats import ArraySource, Plane, ReadError, open_source, quick_count
from spotcli.io.formats.base import shape_text

#: Frames smaller than this along either axis are skipped: a spot needs a peak
#: pixel with a neighbour on each side.
MIN_SIDE = 3

INVERT_FLOAT_NOTICE = "--invert on float data: each frame is inverted about its own maximum"


def _name(source) -> str:
    return source if isinstance(source, ArraySource) else os.fspath(source)


def _sources(sources) -> list:
    if isinstance(sources, str | os.PathLike):
        return [sources]
    return list(sources)


def _unexpected(exc: Exception) -> str:
    return f"cannot read file ({type(exc).__name__}: {one_line(exc, 200)})"


def _to_float(data: np.ndarray) -> np.ndarray:
    data = np.asarray(data)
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


def _frame(plane: Plane, name: str, index: int, invert: bool, tell) -> Frame:
    h, w = np.shape(plane.data)
    if min(h, w) < MIN_SIDE:
        raise ReadError(
            f"image is {w}x{h} pixels: too small for spot detection "
            f"(needs at least {MIN_SIDE}x{MIN_SIDE})"
        )
    dt = np.asarray(plane.data).dtype
    finite = bool(plane.finite) or dt.kind in "iub"
    ordinary = not invert and (bool(plane.ordinary) or (dt.kind in "iub" and dt.itemsize <= 4))
    data = _to_float(plane.data)
    tell(plane.notice)
    if invert:
        if not np.isfinite(plane.full_scale):
            tell(INVERT_FLOAT_NOTICE)
        data = _invert(data, plane.full_scale)
    return Frame(
        data, name, plane.index, index, plane.meta, float(plane.full_scale), finite, ordinary
    )


def iter_frames(
    sources: Sequence,
    hdu: int | str | None = None,
    invert: bool = False,
    notify: Callable[[str], None] | None = None,
    start: int = 0,
) -> Iterator[Frame | Skipped]:
    """Lazily yield the frames of all ``sources`` in order.

    Memory stays bounded by a few frames: FITS planes are read through
    ``section``, TIFF pages and video frames one at a time, npy memory-mapped. A
    source that cannot be read yields ONE :class:`Skipped` (``frame_in_file``
    set when some of its frames were already yielded; ``index``/``frames`` give
    the frame indices it leaves out) and iteration continues. ``start`` is the
    input-sequence index of the first frame of ``sources[0]`` (for a worker
    given a slice of the inputs). ``notify(msg)`` is called once per distinct
    notice (colour converted to grey, --invert on float data). ``hdu`` applies
    to FITS only.

    ``invert``: ``data = full_scale - data`` where ``full_scale`` is the
    saturation level (the integer dtype's maximum, or ``2**bits - 1`` for fewer
    stored bits, a PGM's maxval, or the FITS ``SATURATE`` keyword) and, for
    float data, the frame's maximum finite value. ``Frame.saturation`` stays
    that full scale (``inf`` for float data).
    """
    told: set[str] = set()

    def tell(msg: str | None) -> None:
        if msg and msg not in told:
            told.add(msg)
            if notify is not None:
                notify(msg)

    first = int(start)
    for src in _sources(sources):
        name = _name(src)
        done = 0
        count = None
        try:
            opened = open_source(src, hdu)
            count = opened.count
            try:
                for plane in opened.planes(0):
                    yield _frame(plane, name, first + plane.index, invert, tell)
                    done = plane.index + 1
            finally:
                opened.close()
        except (KeyboardInterrupt, GeneratorExit):
            raise
        except Exception as exc:  # never let a library traceback escape for one bad file
            if isinstance(exc, ReadError):
                problem = exc.problem
                count = count if count is not None else exc.count
            else:
                problem = _unexpected(exc)
            # the file keeps the indices its header announced (1 if none), so later
            # frames follow frame_counts(); a damaged end after all of them: 0 more
            total = max(count, done) if count is not None else max(done, 1)
            yield Skipped(name, problem, done if done else None, first + done, total - done)
            first += total
            continue
        first += max(count, done)


def frame_counts(sources: Sequence, hdu: int | str | None = None) -> list[int]:
    """Frames per source from headers only (no pixel decoding), as :func:`iter_frames`
    numbers them: FITS ``NAXIS3``, TIFF page count, video ``CAP_PROP_FRAME_COUNT``,
    npy / array shape. A source whose header cannot be read counts 1."""
    out = []
    for src in _sources(sources):
        quick = quick_count(src, hdu)
        if quick is not None:
            out.append(quick)
            continue
        try:
            opened = open_source(src, hdu)
        except ReadError as exc:
            out.append(exc.count if exc.count else 1)
            continue
        except Exception:
            out.append(1)
            continue
        try:
            out.append(int(opened.count))
        finally:
            opened.close()
    return out


def count_frames(paths: Sequence, hdu: int | str | None = None) -> int | None:
    """Header-only count of the frames of the readable sources (unreadable ones count 0).

    Kept for callers that want a progress total; :func:`frame_counts` gives the
    per-source counts that the frame indices follow.
    """
    total = 0
    for src in _sources(paths):
        try:
            opened = open_source(src, hdu)
        except Exception:
            continue
        try:
            total += int(opened.count)
        finally:
            opened.close()
    return total


def read_frame(
    file,
    frame_in_file: int = 0,
    hdu: int | str | None = None,
    invert: bool = False,
    notify: Callable[[str], None] | None = None,
    index: int | None = None,
) -> Frame:
    """One frame of one source (for ``show`` and for workers), as :func:`iter_frames` makes it.

    ``index`` sets ``Frame.index`` (default: ``frame_in_file``). Raises
    :class:`InputError` naming the file (and frame) when it cannot be read.
    """
    name = _name(file)
    k = int(frame_in_file)
    if not isinstance(file, ArraySource) and not os.path.lexists(name):
        raise InputError(name, "no such file or directory")
    told: set[str] = set()

    def tell(msg):
        if msg and msg not in told and notify is not None:
            told.add(msg)
            notify(msg)

    try:
        opened = open_source(file, hdu)
        try:
            if not 0 <= k < opened.count:
                raise InputError(name, f"frame {k} does not exist (the file has {opened.count})")
            plane = next(iter(opened.planes(k)), None)
            if plane is None:
                raise ReadError(f"frame {k} could not be read")
            return _frame(plane, name, k if index is None else int(index), invert, tell)
        finally:
            opened.close()
    except ReadError as exc:
        where = name if k == 0 else f"{name}[{k}]"
        raise InputError(where, exc.problem) from None
    except InputError:
        raise
    except Exception as exc:
        raise InputError(name, _unexpected(exc)) from None


def read_image(
    path,
    hdu: int | str | None = None,
    notify: Callable[[str], None] | None = None,
) -> np.ndarray:
    """The first frame of ``path`` as a 2-D float64 array (for --dark/--flat/--mask).

    BSCALE/BZERO and colour->grey apply as in :func:`iter_frames`; no --invert
    and no minimum size. Raises :class:`InputError` naming the file.
    """
    name = _name(path)
    if not isinstance(path, ArraySource) and not os.path.lexists(name):
        raise InputError(name, "no such file or directory")
    try:
        opened = open_source(path, hdu)
        try:
            plane = next(iter(opened.planes(0)), None)
        finally:
            opened.close()
    except ReadError as exc:
        raise InputError(name, exc.problem) from None
    except Exception as exc:
        raise InputError(name, _unexpected(exc)) from None
    if plane is None:
        raise InputError(name, "no image data")
    if notify is not None and plane.notice:
        notify(plane.notice)
    return _to_float(plane.data)


def describe_shape(a: np.ndarray) -> str:
    """'WxH' of a 2-D array."""
    return shape_text(np.shape(a))
