"""ds9 region files of the spots (``--regions FILE.reg``).

One shape per spot in ds9 ``image`` coordinates: 1-based, pixel centres on
integers, so the package's 0-based ``(x, y)`` is written as ``(x + 1, y + 1)``
with 3 decimals (ds9 region syntax, ds9 reference manual "Regions"). A spot with
``a``, ``b``, ``theta`` (σ along the principal axes, degrees from +x toward +y)
is an ellipse of semi-axes ``2a``, ``2b`` (for iso11146 that is the beam
radius d/2), angle ``theta`` (ds9 measures from +x toward +y too); otherwise a
circle of radius ``2σ = fwhm / 1.1774`` if ``fwhm`` exists, else
:data:`DEFAULT_RADIUS`. Colour by flag: 0 green, warning bits yellow, FAILED
red. A FAILED spot has no position; it is drawn at its detection peak when the
table has one (``peak_x``/``peak_y``), else left out and counted in a comment.

When the rows come from more than one frame, each shape carries
``tag={frame K}`` (ds9 can show or hide a tag group). The file is written to a
temporary name next to the destination and moved into place by :meth:`close`;
an existing destination that is not a regular file (``/dev/null``, a FIFO) is
never renamed onto: the file is built in the system temporary folder and
copied into it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np

from spotcli.errors import OutputError
from spotcli.flags import Flag

DEFAULT_RADIUS = 5.0  #: px, for tables with neither a/b/theta nor fwhm
MIN_RADIUS = 1.5  #: px, so that undersampled spots stay visible

HEADER = (
    "# Region file format: DS9 version 4.1\n"
    "# spotcli: image coordinates are 1-based (x + 1, y + 1 of the table)\n"
    'global color=green dashlist=8 3 width=1 font="helvetica 10 normal roman" select=1 '
    "highlite=1 dash=0 fixed=0 edit=1 move=1 delete=1 include=1 source=1\n"
    "image\n"
)


def _col(df, name):
    return df[name].to_numpy(dtype=np.float64) if name in df.columns else None


def _shapes(df) -> tuple[list[str], np.ndarray, int]:
    """The region lines (without tag) of a table, their frames, and how many rows had no position."""
    n = len(df)
    x, y = _col(df, "x"), _col(df, "y")
    if x is None or y is None:
        raise OutputError(None, "regions: the table has no x, y columns")
    flag = df["flag"].to_numpy(dtype=np.int64) if "flag" in df.columns else np.zeros(n, np.int64)
    failed = (flag & int(Flag.FAILED)) != 0
    px, py = _col(df, "peak_x"), _col(df, "peak_y")
    if px is not None and py is not None:
        use = ~(np.isfinite(x) & np.isfinite(y))
        x = np.where(use, px, x)
        y = np.where(use, py, y)
    ok = np.isfinite(x) & np.isfinite(y)
    color = np.where(failed, "red", np.where(flag != 0, "yellow", "green"))
    a, b, th = _col(df, "a"), _col(df, "b"), _col(df, "theta")
    ell = np.zeros(n, dtype=bool)
    if a is not None and b is not None and th is not None:
        ell = np.isfinite(a) & np.isfinite(b) & np.isfinite(th) & (a > 0) & (b > 0)
    fwhm = _col(df, "fwhm")
    r = np.full(n, DEFAULT_RADIUS)
    if fwhm is not None:
        r = np.where(np.isfinite(fwhm) & (fwhm > 0), fwhm / 1.1774, r)
    r = np.maximum(r, MIN_RADIUS)
    frames = df["frame"].to_numpy() if "frame" in df.columns else np.zeros(n, dtype=np.int64)
    lines = []
    for i in np.flatnonzero(ok):
        if ell[i]:
            shape = (
                f"ellipse({x[i] + 1:.3f},{y[i] + 1:.3f},{max(2 * a[i], MIN_RADIUS):.3f},"
                f"{max(2 * b[i], MIN_RADIUS):.3f},{th[i]:.3f})"
            )
        else:
            shape = f"circle({x[i] + 1:.3f},{y[i] + 1:.3f},{r[i]:.3f})"
        lines.append(f"{shape} # color={color[i]}")
    return lines, frames[ok], int((~ok).sum())


class RegionWriter:
    """Streaming ds9 region writer: ``add(df)`` per chunk of rows, ``close()`` at the end
    (atomic), ``abort()`` to drop the file. Also a context manager."""

    def __init__(self, path):
        from spotcli.io.writers import is_special, replace_target

        self.path = os.fspath(path)
        self.special = is_special(self.path)
        self._target = replace_target(self.path)  # a symlink's target; the link stays
        folder = os.path.dirname(os.path.abspath(self._target))
        try:
            fd, self._tmp = tempfile.mkstemp(
                prefix=f".{os.path.basename(self._target)}.",
                suffix=".tmp",
                dir=None if self.special else folder,
            )
        except OSError as exc:
            problem = (
                f"folder {folder} does not exist" if not os.path.isdir(folder) else exc.strerror
            )
            raise OutputError(self.path, f"cannot write regions: {problem}") from None
        self._fh = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        self._fh.write(HEADER)
        self._first_frame = None
        self._several = False
        self._missing = 0
        self.count = 0

    def add(self, df) -> None:
        """Append the shapes of the rows of ``df`` (a table chunk)."""
        lines, frames, missing = _shapes(df)
        self._missing += missing
        if not lines:
            return
        if self._first_frame is None:
            self._first_frame = frames[0]
        if not self._several and (frames != self._first_frame).any():
            self._retag()
        if self._several:
            lines = [f"{s} tag={{frame {f}}}" for s, f in zip(lines, frames, strict=True)]
        self._fh.write("\n".join(lines) + "\n")
        self.count += len(lines)

    def _retag(self) -> None:
        """A second frame appeared: tag the lines already written with the first one."""
        self._several = True
        self._fh.close()
        with open(self._tmp, encoding="utf-8") as fh:
            old = fh.read().splitlines()
        head = HEADER.count("\n")
        body = [f"{s} tag={{frame {self._first_frame}}}" for s in old[head:]]
        self._fh = open(self._tmp, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._fh.write("\n".join(old[:head] + body) + "\n")

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self._fh is None:
            return
        if self._missing:
            self._fh.write(f"# {self._missing} spots without a position are not drawn\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._fh = None
        if self.special:  # a device / FIFO: copied into it, never renamed onto
            from spotcli.io.writers import copy_into

            try:
                copy_into(self._tmp, self.path)
            finally:
                self.abort()
            return
        try:
            if os.path.exists(self._target):
                os.chmod(self._tmp, os.stat(self._target).st_mode & 0o7777)
            else:
                umask = os.umask(0)
                os.umask(umask)
                os.chmod(self._tmp, 0o666 & ~umask)
            os.replace(self._tmp, self._target)
        except OSError as exc:
            self.abort()
            raise OutputError(self.path, f"cannot write regions: {exc.strerror}") from None

    def abort(self) -> None:
        """Drop the temporary file; the destination is left as it was."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        with contextlib.suppress(OSError):
            os.unlink(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def write_regions(df, path) -> int:
    """Write the whole table ``df`` as a region file; returns the shapes written."""
    with RegionWriter(path) as w:
        w.add(df)
    return w.count
