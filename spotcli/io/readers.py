"""Old home of the per-format readers, kept for imports: see :mod:`spotcli.io.formats`."""

from spotcli.io.formats.base import (
    COLOUR_NOTICE,
    GREY_WEIGHTS,
    Plane,
    ReadError,
    check_dtype,
    int_full_scale,
    quiet_tifffile,
    shape_text,
    to_grey,
)
from spotcli.io.formats.base import quiet_warnings as quiet_astropy

__all__ = [
    "COLOUR_NOTICE",
    "GREY_WEIGHTS",
    "Plane",
    "ReadError",
    "check_dtype",
    "int_full_scale",
    "quiet_astropy",
    "quiet_tifffile",
    "shape_text",
    "to_grey",
]
