"""Expanding the command-line inputs (files, folders, glob patterns) into a file list."""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Sequence

from spotcli.io.errors import InputError

#: Extensions picked up when scanning a folder (case-insensitive).
IMAGE_EXTENSIONS = (
    ".fits",
    ".fit",
    ".fts",
    ".tif",
    ".tiff",
    ".png",
    ".pgm",
    ".bmp",
    ".jpg",
    ".jpeg",
)
FITS_EXTENSIONS = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fts.gz", ".fz")
TIFF_EXTENSIONS = (".tif", ".tiff")

_GLOB_CHARS = re.compile(r"[*?\[]")
_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders digit runs by value: ``frame2 < frame10``; case-insensitive."""
    name = os.fspath(name)
    parts = _DIGITS.split(name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), name


def is_image_name(name: str) -> bool:
    return name.lower().endswith(IMAGE_EXTENSIONS)


def _scan_folder(folder: str) -> list[str]:
    with os.scandir(folder) as it:
        names = [e.name for e in it if is_image_name(e.name) and e.is_file()]
    return [os.path.join(folder, n) for n in sorted(names, key=natural_key)]


def expand_inputs(inputs: Sequence[str]) -> list[str]:
    """Expand files, folders and glob patterns, in the order given, de-duplicated.

    Folders are scanned non-recursively for :data:`IMAGE_EXTENSIONS` in natural
    sort order. A glob keeps every regular file it matches (natural order;
    folders it matches are scanned like folders). An explicitly named file is
    kept whatever its extension: its format is detected from its content.
    Raises :class:`InputError` for a path that does not exist, a folder without
    image files, or a glob that matches nothing.
    """
    if isinstance(inputs, str | os.PathLike):
        inputs = [inputs]
    out: list[str] = []
    seen: set[str] = set()

    def add(path: str) -> None:
        key = os.path.normcase(os.path.realpath(path))
        if key not in seen:
            seen.add(key)
            out.append(path)

    for raw in inputs:
        item = os.path.expanduser(os.fspath(raw))
        if os.path.isdir(item):
            files = _scan_folder(item)
            if not files:
                exts = ", ".join(IMAGE_EXTENSIONS)
                raise InputError(raw, f"no image files ({exts}) in folder")
            for f in files:
                add(f)
        elif os.path.exists(item):
            add(item)
        elif _GLOB_CHARS.search(item):
            matches = sorted(glob.glob(item), key=natural_key)
            files = []
            for m in matches:
                if os.path.isdir(m):
                    files += _scan_folder(m)
                elif os.path.isfile(m):
                    files.append(m)
            if not files:
                raise InputError(raw, "no files match this pattern")
            for f in files:
                add(f)
        else:
            raise InputError(raw, "no such file or directory")
    return out
