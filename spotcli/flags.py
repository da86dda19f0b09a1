"""Per-spot quality flags: a bit field, OR-ed together in the ``flag`` column.

A flag never hides a number: a spot whose position could not be computed has
``x = y = NaN`` and the ``FAILED`` bit set; other bits are warnings about a
position that *was* computed.
"""

from enum import IntFlag


class Flag(IntFlag):
    BORDER = 1  #: the detected component touches the frame border
    SATURATED = 2  #: the cutout contains pixels at or above the saturation level
    CLIPPED = 4  #: the cutout window was clipped by the frame border (pixels masked)
    NEIGHBOR = 8  #: another detected component has pixels inside the window
    FAILED = 16  #: the method could not produce a position; x and y are NaN
    NOT_CONVERGED = 32  #: an iterative method hit its iteration cap (position kept)
    MASKED = 64  #: bad pixels (``--mask``, NaN) inside the window were excluded
    SIGMA_COLLAPSE = 128  #: the width was ill-determined (gf/mle: ran to its bound; fgf: singular axis); refitted with sigma fixed
    DEBLENDED = 256  #: split from a merged component (``parent`` names it)
    BAD_PIXEL = 512  #: hot/dead pixels or cosmic-ray hits were found in the window and excluded


FLAG_DOC = {f.name: (int(f), (Flag.__dict__.get("__doc__") or "")) for f in Flag}


def describe(value: int) -> str:
    """Human-readable ``A|B`` names for a flag value (``""`` for 0)."""
    return "|".join(f.name for f in Flag if value & f)
