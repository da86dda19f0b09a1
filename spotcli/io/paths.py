"""Expanding the inputs (files, folders, glob patterns, numpy arrays) into a source list."""

from __future__ import annotations

import glob
import os
import re

import numpy as np

from spotcli.io.errors import InputError
from spotcli.io.formats import IMAGE_EXTENSIONS, ArraySource, describe, is_image_name

__all__ = ["IMAGE_EXTENSIONS", "expand_inputs", "is_image_name", "natural_key"]

_GLOB_CHARS = re.compile(r"[*?\[]")
_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders digit runs by value: ``frame2 < frame10``; case-insensitive."""
    name = os.fspath(name)
    parts = _DIGITS.split(name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


def _scan_folder(folder: str) -> list[str]:
    """Image files of a folder (not recursive), natural order.

    A symlink with an image name is kept even when it is dangling or loops, so
    that reading names it as skipped instead of dropping it (issue 9).
    """
    names = []
    with os.scandir(folder) as it:
        for e in it:
            if not is_image_name(e.name):
                continue
            try:
                if e.is_symlink() or e.is_file():
                    names.append(e.name)
            except OSError:  # e.g. ELOOP while following: keep it, the reader names it
                names.append(e.name)
    return [os.path.join(folder, n) for n in sorted(names, key=natural_key)]


def expand_inputs(inputs) -> list:
    """Expand files, folders, glob patterns and numpy arrays, in order, de-duplicated.

    Folders are scanned non-recursively for :data:`IMAGE_EXTENSIONS` (the
    extensions of the format registry) in natural sort order. A glob keeps every
    file it matches (natural order; folders it matches are scanned like
    folders). An explicitly named file is kept whatever its extension: its
    format is detected from its content. A numpy array (2-D = one frame, 3-D =
    frames) becomes an :class:`~spotcli.io.formats.ArraySource` named
    ``<array K>``. Raises :class:`InputError` for a path that does not exist, a
    folder without image files, or a glob that matches nothing.
    """
    if isinstance(inputs, str | os.PathLike | np.ndarray):
        inputs = [inputs]
    out: list = []
    seen: set[str] = set()
    n_arrays = 0

    def add(path: str) -> None:
        try:
            key = os.path.normcase(os.path.realpath(path))
        except OSError:  # a symlink loop on some platforms
            key = os.path.normcase(os.path.abspath(path))
        if key not in seen:
            seen.add(key)
            out.append(path)

    for raw in inputs:
        if isinstance(raw, ArraySource):
            out.append(raw)
            continue
        if isinstance(raw, np.ndarray):
            out.append(ArraySource(f"<array {n_arrays}>", raw))
            n_arrays += 1
            continue
        if not isinstance(raw, str | os.PathLike):
            raise InputError(None, f"input {raw!r} is not a path or a numpy array")
        item = os.path.expanduser(os.fspath(raw))
        if os.path.isdir(item):
            files = _scan_folder(item)
            if not files:
                raise InputError(os.fspath(raw), f"no image files ({describe()}) in folder")
            for f in files:
                add(f)
        elif os.path.lexists(item):  # a dangling link too: reading names it
            add(item)
        elif _GLOB_CHARS.search(item):
            matches = sorted(glob.glob(item), key=natural_key)
            files = []
            for m in matches:
                if os.path.isdir(m):
                    files += _scan_folder(m)
                elif os.path.lexists(m) and not os.path.isdir(m):
                    files.append(m)
            if not files:
                raise InputError(os.fspath(raw), "no files match this pattern")
            for f in files:
                add(f)
        else:
            raise InputError(os.fspath(raw), "no such file or directory")
    if not out:
        raise InputError(None, "no inputs given")
    return out
