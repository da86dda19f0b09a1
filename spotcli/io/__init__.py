"""Ingest and output: frames from FITS/TIFF/camera files, calibration, atomic writers.

Importing this package is cheap: astropy, tifffile, OpenCV and pandas load only
inside the functions that need them.

- :func:`expand_inputs` turns files, folders and glob patterns into a file list.
- :func:`iter_frames` lazily yields :class:`Frame` (or one :class:`Skipped` per
  unreadable file); :func:`count_frames` counts frames from headers only.
- :func:`read_image` and :class:`Calibration` handle ``--dark/--flat/--mask``.
- :func:`atomic_write_text`, :func:`atomic_write_csv`, :func:`write_json`,
  :func:`write_frames` write files atomically; :func:`to_jsonable` makes plain
  JSON types of numpy values, paths and dataclasses.

Colour to grey: ``Y = 0.299 R + 0.587 G + 0.114 B`` (ITU-R BT.601, as OpenCV's
``cvtColor``), in float64, alpha ignored.
"""

from spotcli.io.calibration import Calibration
from spotcli.io.errors import Frame, InputError, Skipped
from spotcli.io.frames import MIN_SIDE, count_frames, iter_frames, read_image
from spotcli.io.paths import IMAGE_EXTENSIONS, expand_inputs, natural_key
from spotcli.io.readers import GREY_WEIGHTS
from spotcli.io.writers import (
    atomic_write_csv,
    atomic_write_text,
    to_jsonable,
    write_frames,
    write_json,
)

__all__ = [
    "GREY_WEIGHTS",
    "IMAGE_EXTENSIONS",
    "MIN_SIDE",
    "Calibration",
    "Frame",
    "InputError",
    "Skipped",
    "atomic_write_csv",
    "atomic_write_text",
    "count_frames",
    "expand_inputs",
    "iter_frames",
    "natural_key",
    "read_image",
    "to_jsonable",
    "write_frames",
    "write_json",
]
