"""Dark, flat and bad-pixel mask correction ("darkflat": ``--dark``, ``--flat``, ``--mask``).

Named :class:`DarkFlat` so that "calibration" keeps one meaning in spotcli (the
S-curve, :mod:`spotcli.calibrate`); ``Calibration`` stays as an alias.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from spotcli.io.errors import Frame, InputError
from spotcli.io.frames import describe_shape, read_image


def _load(src, hdu, what: str) -> tuple[np.ndarray | None, str | None]:
    """(array, label) from a path or an array; label names it in messages."""
    if src is None:
        return None, None
    if isinstance(src, np.ndarray):
        a = np.asarray(src, dtype=np.float64)
        if a.ndim != 2:
            raise InputError(None, f"{what} must be a 2-D image, got shape {a.shape}")
        return a, what
    return read_image(src, hdu), os.fspath(src)


@dataclass
class DarkFlat:
    """Correction applied to every frame: ``(data - dark) / flat``, bad pixels masked.

    ``flat`` is normalised to mean 1 over its good pixels on load; flat pixels that
    are zero, negative or not finite become bad (and hold 1.0 so division is safe).
    ``bad`` is True for a bad pixel: non-zero ``--mask`` pixels, bad flat pixels and
    non-finite dark pixels.
    """

    dark: np.ndarray | None = None
    flat: np.ndarray | None = None
    bad: np.ndarray | None = None

    @classmethod
    def load(cls, dark=None, flat=None, mask=None, hdu=None) -> DarkFlat:
        """Read the dark / flat / mask frames (paths or 2-D arrays). Raises :class:`InputError`."""
        d, d_name = _load(dark, hdu, "--dark")
        f, f_name = _load(flat, hdu, "--flat")
        m, m_name = _load(mask, hdu, "--mask")
        named = [
            (a, opt, name)
            for a, opt, name in (
                (d, "--dark", d_name),
                (f, "--flat", f_name),
                (m, "--mask", m_name),
            )
            if a is not None
        ]
        for a, opt, name in named[1:]:
            a0, opt0, _ = named[0]
            if a.shape != a0.shape:
                raise InputError(
                    name, f"{opt} is {describe_shape(a)} but {opt0} is {describe_shape(a0)}"
                )
        bad = None
        if m is not None:
            bad = m != 0  # NaN counts as non-zero: bad
        if d is not None:
            dbad = ~np.isfinite(d)
            if dbad.all():
                raise InputError(d_name, "--dark has no finite pixels")
            if dbad.any():
                d = np.where(dbad, 0.0, d)
                bad = dbad if bad is None else bad | dbad
        if f is not None:
            finite = np.isfinite(f)
            if not finite.any():
                raise InputError(f_name, "--flat has no finite pixels")
            raw_mean = float(f[finite].mean())
            if not raw_mean > 0:
                raise InputError(
                    f_name, f"--flat has mean {raw_mean:.6g} <= 0 (is it a flat field?)"
                )
            fbad = ~finite | (np.where(finite, f, 0.0) <= 0)
            f = np.where(fbad, 1.0, f)
            f = f / float(f[~fbad].mean())
            f[fbad] = 1.0
            if fbad.any():
                bad = fbad if bad is None else bad | fbad
        return cls(dark=d, flat=f, bad=bad)

    def apply(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        """(corrected data, bad-pixel mask incl. NaN/inf pixels, or None when no
        pixel is bad) for ``frame``; see :meth:`apply_scan`."""
        data, bad, _ = self.apply_scan(frame)
        return data, bad

    def apply_scan(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """(corrected data, bad-pixel mask incl. NaN/inf pixels, or None when no
        pixel is bad, ``detect_frame``'s ``scale``: 1.0 when one pass found every pixel
        finite and of ordinary magnitude, else None, unknown) for ``frame``.

        Returns ``frame.data`` itself (no copy) when there is nothing to apply.
        Raises :class:`InputError` naming ``frame.file`` when shapes differ.
        """
        data = frame.data
        if frame.ordinary and self.dark is None and self.flat is None and self.bad is None:
            # integers below 2**60: finite, and magnitude_scale is 1.0 (0 or >= 1)
            return data, None, 1.0
        for a, opt in ((self.dark, "--dark"), (self.flat, "--flat"), (self.bad, "--mask")):
            if a is not None and a.shape != data.shape:
                raise InputError(
                    frame.file, f"frame is {describe_shape(data)} but {opt} is {describe_shape(a)}"
                )
        if self.dark is not None or self.flat is not None:
            with np.errstate(invalid="ignore", over="ignore"):
                if self.dark is not None:
                    data = data - self.dark
                if self.flat is not None:
                    data = data / self.flat
        finite = None  # unknown
        if self.bad is None:
            finite, ordinary = _scan(data)
            if finite and ordinary:
                return data, None, 1.0  # all finite, magnitude_scale 1.0: one pass for both
        if self.bad is None and (
            (frame.finite and self.dark is None and self.flat is None)
            or (finite is not False and np.isfinite(data.sum()))  # a NaN/inf makes the sum so
        ):
            return data, None, None  # every pixel finite, no mask: detection's fast paths
        bad = ~np.isfinite(data)
        if self.bad is not None:
            bad |= self.bad
        return data, bad, None


def _scan(data) -> tuple[bool | None, bool]:
    """(every pixel of ``data`` finite, its magnitude surely ordinary:
    ``detect_frame``'s ``magnitude_scale`` is 1.0) from one numba pass; (None, False)
    for data the kernel does not take (then the caller's usual passes run).

    The pass is the largest bit pattern of ``|value|`` (:mod:`spotcli.io._scan_kernels`):
    at least that of inf exactly when a pixel is NaN or inf; otherwise the largest
    ``|value|`` itself, and magnitude_scale returns 1.0 whenever that is 0 or within
    ``[2**-LIMIT_EXP, 2**LIMIT_EXP]`` (its own fallback test, which its
    sum-of-squares shortcut only anticipates)."""
    if data.dtype != np.float64 or data.ndim != 2 or not data.flags.c_contiguous:
        return None, False
    global _KERNELS
    if _KERNELS is None:
        from spotcli import jit

        _KERNELS = jit.kernels("spotcli.io._scan_kernels")
    m = _KERNELS.max_abs_bits(data.reshape(-1).view(np.int64))
    return m < _INF_BITS, m == 0 or _LO_BITS <= m <= _HI_BITS


def _bits(x: float) -> int:
    return int(np.float64(x).view(np.int64))


_INF_BITS = _bits(np.inf)
_LO_BITS = _bits(2.0**-60)  # frame.LIMIT_EXP (test_glue_speed checks they agree)
_HI_BITS = _bits(2.0**60)
_KERNELS = None


#: Old name, kept so existing code keeps working.
Calibration = DarkFlat
