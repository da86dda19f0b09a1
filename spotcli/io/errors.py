"""Input error type and the two things the frame iterator yields."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spotcli.errors import InputError, one_line  # noqa: F401 (re-exported)


@dataclass
class Frame:
    """One 2-D image of the run and where it came from."""

    data: np.ndarray  #: 2-D float64; BSCALE/BZERO, --invert and colour->grey applied
    file: str  #: source path as given/expanded
    frame_in_file: int  #: 0-based index within the file (cube plane / TIFF page / video frame)
    #: 0-based position in the whole input sequence: a skipped file leaves a gap
    #: (it consumes its header frame count, or 1 when its header is unreadable)
    index: int
    #: "dtype", "bit_depth"; FITS: "header" (astropy Header, or for a plain primary image
    #: spotcli.io.formats.fits.RawHeader: the same keyword -> value lookups, ``.astropy()``
    #: gives the Header), "hdu", DATE-OBS, EXPTIME, BSCALE/BZERO; video: "fps"; ImageJ: "label"
    meta: dict = field(default_factory=dict)
    saturation: float = np.inf  #: default saturation level (inf for float data)
    #: every pixel is known finite from the stored type (integers without BLANK or an
    #: overflowing scale), so no pass over the pixels needs to check
    finite: bool = False
    #: every pixel is an integer of magnitude below 2**60 by the stored type (camera
    #: integers, FITS integers with BSCALE 1 and an integer BZERO): finite, and
    #: detection's magnitude_scale is 1.0, so the calibration scan is not needed
    ordinary: bool = False


@dataclass
class Skipped:
    """A file (or the rest of a file, from ``frame_in_file`` on) that could not be read."""

    file: str
    problem: str  #: one line, e.g. "truncated FITS file (expected 161280 bytes, found 80000)"
    frame_in_file: int | None = None
    index: int | None = None  #: input-sequence index of the first frame not read
    #: frame indices the skip leaves out: the rest of the header's count, or 1 for a
    #: file whose header is unreadable (0 when only a damaged end follows every frame)
    frames: int | None = None

    def __str__(self) -> str:
        where = self.file if self.frame_in_file is None else f"{self.file}[{self.frame_in_file}]"
        return f"{where}: {self.problem}"
