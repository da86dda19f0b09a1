"""One frame through detection: background and noise, hot/dead pixels,
threshold, components, deblending, cutouts. The single entry point the pipeline calls."""

from __future__ import annotations

#: detection settings this module reads, with the defaults used when ``settings``
#: lacks them (the declaration is spotcli/settings.py)
DEFAULTS = {
    "smooth": True,
    "deblend": True,
    "deblend_nthresh": 32,
    "deblend_cont": 0.005,
    "hot_pixels": True,
    "hot_sigma": 6.0,
    "min_area": 5,
    "max_area": None,
    "threshold_adu": None,
}


def _get(s, name):
    return getattr(s, name, DEFAULTS.get(name))


def detect_frame(
    data, bad, settings, saturation: float, window_scale: float = 1.0, scale: float | None = None
):
    """Detect spots in one calibrated frame and cut their batches.

    ``settings`` is a :class:`spotcli.settings.Settings` (or anything with its
    detection attributes; missing ones take :data:`DEFAULTS`). Returns
    ``(background, detection, [(indices, batch), ...])``; raises ValueError with a
    one-line reason for a frame that cannot be used. Hot/dead pixels found here
    (``hot_pixels``) are excluded like ``--mask`` pixels and flag ``BAD_PIXEL``;
    ``detection.hot`` holds them. ``scale`` is :func:`magnitude_scale` of ``data``
    when the caller already knows it (None: computed here).
    """
    try:
        return _detect_frame(data, bad, settings, saturation, window_scale, scale)
    except SystemError as exc:
        # A signal (Ctrl-C, SIGTERM) that lands while a numba kernel boxes its result
        # surfaces as SystemError("... returned a result with an exception set") caused
        # by the KeyboardInterrupt (measured: 1 in 5 interrupts of a loop of kernel
        # calls); give the interrupt back, or the run would skip the frame and go on.
        if isinstance(exc.__cause__, KeyboardInterrupt):
            raise exc.__cause__ from None
        raise


def _detect_frame(data, bad, settings, saturation, window_scale, scale=None):
    """:func:`detect_frame` itself."""
    from spotcli.detect.background import estimate_background
    from spotcli.detect.badpix import find_bad_pixels
    from spotcli.detect.components import detect
    from spotcli.detect.cutouts import cut_batches

    s = settings
    if data.ndim != 2 or min(data.shape) < 3:
        raise ValueError(f"image too small for detection ({'x'.join(map(str, data.shape[::-1]))})")
    if scale is None:
        scale = magnitude_scale(data)
    if scale != 1.0:
        return _detect_scaled(data, bad, s, saturation, window_scale, scale)
    bg = estimate_background(data, bad, s.background, s.back_size, s.back_filter)
    t_adu = _get(s, "threshold_adu")
    if t_adu is None and not bg.global_rms > 0:
        raise ValueError(
            f"constant frame (all pixels {bg.global_level * getattr(s, 'unscale', 1.0):g}):"
            " noise is 0, use --threshold-adu"
        )
    cam = s.camera()
    hot = None
    allbad = bad
    if _get(s, "hot_pixels") and bg.global_rms > 0:
        hot = find_bad_pixels(data, bg.level, bg.rms, bad, _get(s, "hot_sigma"), cam.gain)
        if hot.any():
            allbad = hot if bad is None else (bad | hot)
        else:
            hot = None
    det = detect(
        data,
        bg,
        allbad,
        s.threshold,
        t_adu,
        _get(s, "smooth"),
        _get(s, "min_area"),
        _get(s, "max_area"),
        deblend=_get(s, "deblend"),
        deblend_nthresh=int(_get(s, "deblend_nthresh")),
        deblend_cont=float(_get(s, "deblend_cont")),
        gain=cam.gain,
    )
    det.hot = hot
    batches = cut_batches(
        data, det, bg, allbad, s.window, s.margin, saturation, cam, window_scale, hot=hot
    )
    return bg, det, batches


#: Frames whose largest finite |value| lies outside [2**-LIMIT_EXP, 2**LIMIT_EXP]
#: are detected in a scaled space (:func:`magnitude_scale`): detection works in
#: float32 in places and squares the noise (rms² of 1e20 ADU overflows float32,
#: of 1e160 float64), so BSCALE = 1e300 frames used to overflow.
LIMIT_EXP = 60
#: the scaled frame's largest |value| is about 2**TARGET_EXP
TARGET_EXP = 20


def magnitude_scale(data) -> float:
    """1.0 for a frame of ordinary magnitude, else the power of two that brings its
    largest finite |value| to about 2**TARGET_EXP (exact in floating point: the
    scaled pixels are the same numbers with another exponent)."""
    import numpy as np

    flat = data.reshape(-1)
    if data.flags.c_contiguous and data.dtype == np.float64:
        # one BLAS pass (1 ms on 4 Mpx): sum of squares in range => every |value| is
        with np.errstate(over="ignore", invalid="ignore"):
            ss = float(np.dot(flat, flat))
        if flat.size * 2.0 ** (-2 * LIMIT_EXP) <= ss <= 2.0 ** (2 * LIMIT_EXP):
            return 1.0
    with np.errstate(invalid="ignore"):
        hi, lo = float(np.fmax.reduce(flat)), float(np.fmin.reduce(flat))  # NaN skipped
    if not (np.isfinite(hi) and np.isfinite(lo)):  # inf / all-NaN pixels: finite ones only
        finite = data[np.isfinite(data)]
        if finite.size == 0:
            return 1.0
        hi, lo = float(finite.max()), float(finite.min())
    amax = max(abs(hi), abs(lo))
    if amax == 0.0 or 2.0**-LIMIT_EXP <= amax <= 2.0**LIMIT_EXP:
        return 1.0
    import math

    # capped at 2**1023 (the largest power of two): a denormal frame (|value| < 1e-302)
    # still lands at >= 2**-51, inside the ordinary range
    return math.ldexp(1.0, min(TARGET_EXP - math.frexp(amax)[1], 1023))


def _detect_scaled(data, bad, s, saturation, window_scale, scale):
    """:func:`detect_frame` on ``data * scale`` (a power of two), everything
    returned converted back to the frame's ADU: the background, the detection's
    peak, flux and threshold, and the batches (data, background, noise, peak,
    saturation; camera unchanged). Settings in ADU (``threshold_adu``, the
    camera's gain and offset, ``saturation``) are scaled in; read noise is in e-."""
    import dataclasses

    import numpy as np

    from spotcli.batch import Camera

    cam = s.camera()
    scam = Camera(cam.gain / scale, cam.read_noise, cam.offset * scale)
    t_adu = _get(s, "threshold_adu")
    # unscale: messages give the frame's own values
    fields = {"threshold_adu": None if t_adu is None else t_adu * scale, "unscale": 1.0 / scale}
    view = _Scaled(s, scam, fields)
    sat = saturation if saturation is None else saturation * scale
    # gain / scale may pass float32's range (a Poisson term of 0 in scaled units: right)
    with np.errstate(over="ignore", under="ignore"):
        work = data * scale
        bg, det, batches = detect_frame(work, bad, view, sat, window_scale)
    inv = 1.0 / scale
    bg = dataclasses.replace(
        bg,
        level=bg.level * inv,
        rms=bg.rms * inv,
        global_level=bg.global_level * inv,
        global_rms=bg.global_rms * inv,
        step=bg.step * inv,
    )
    det.peak = det.peak * inv
    det.flux = det.flux * inv
    det.threshold = det.threshold * inv
    out = []
    for idx, b in batches:
        b = dataclasses.replace(
            b,
            data=b.data * inv,
            background=b.background * inv,
            noise=b.noise * inv,
            peak=b.peak * inv,
            saturation=saturation,
            camera=cam,
        )
        out.append((idx, b))
    return bg, det, out


class _Scaled:
    """``settings`` seen through the scaled space: ``camera()`` and ``fields`` replaced."""

    def __init__(self, settings, camera, fields):
        self._s, self._camera, self._fields = settings, camera, fields

    def camera(self):
        return self._camera

    def __getattr__(self, name):
        if name in self._fields:
            return self._fields[name]
        return getattr(self._s, name)
