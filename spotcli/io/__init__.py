"""Ingest and output: frames from FITS/TIFF/npy/video/camera files, dark/flat, writers.

Importing this package is cheap: astropy, tifffile, OpenCV and pandas load only
inside the functions that need them.

- :func:`expand_inputs` turns files, folders, glob patterns and numpy arrays
  into a source list; each format lives in one module of :mod:`spotcli.io.formats`
  (extensions, magic bytes, reading, header-only counting).
- :func:`iter_frames` lazily yields :class:`Frame` (or one :class:`Skipped` per
  unreadable file); ``Frame.index`` is the position in the whole input sequence,
  so a skipped file leaves a gap. :func:`frame_counts` gives the per-source
  counts from headers only; :func:`read_frame` reads one frame.
- :func:`read_image` and :class:`DarkFlat` (alias ``Calibration``) handle
  ``--dark/--flat/--mask``.
- :func:`atomic_write_text`, :func:`atomic_write_csv`, :func:`write_json`,
  :func:`write_frames` write files atomically; :func:`to_jsonable` makes plain
  JSON types of numpy values, paths and dataclasses.

Colour to grey: ``Y = 0.299 R + 0.587 G + 0.114 B`` (ITU-R BT.601, as OpenCV's
``cvtColor``), in float64, alpha ignored.
"""

from spotcli.io.darkflat import Calibration, DarkFlat
from spotcli.io.errors import Frame, InputError, Skipped
from spotcli.io.formats import FORMATS, IMAGE_EXTENSIONS, ArraySource
from spotcli.io.formats.base import GREY_WEIGHTS
from spotcli.io.frames import (
    MIN_SIDE,
    count_frames,
    frame_counts,
    iter_frames,
    read_frame,
    read_image,
)
from spotcli.io.paths import expand_inputs, natural_key
from spotcli.io.writers import (
    atomic_write_csv,
    atomic_write_text,
    to_jsonable,
    write_frames,
    write_json,
)

__all__ = [
    "FORMATS",
    "GREY_WEIGHTS",
    "IMAGE_EXTENSIONS",
    "MIN_SIDE",
    "ArraySource",
    "Calibration",
    "DarkFlat",
    "Frame",
    "InputError",
    "Skipped",
    "atomic_write_csv",
    "atomic_write_text",
    "count_frames",
    "expand_inputs",
    "frame_counts",
    "iter_frames",
    "natural_key",
    "read_frame",
    "read_image",
    "to_jsonable",
    "write_frames",
    "write_json",
]
