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


def detect_frame(data, bad, settings, saturation: float, window_scale: float = 1.0):
    """Detect spots in one calibrated frame and cut their batches.

    ``settings`` is a :class:`spotcli.settings.Settings` (or anything with its
    detection attributes; missing ones take :data:`DEFAULTS`). Returns
    ``(background, detection, [(indices, batch), ...])``; raises ValueError with a
    one-line reason for a frame that cannot be used. Hot/dead pixels found here
    (``hot_pixels``) are excluded like ``--mask`` pixels and flag ``BAD_PIXEL``;
    ``detection.hot`` holds them.
    """
    from spotcli.detect.background import estimate_background
    from spotcli.detect.badpix import find_bad_pixels
    from spotcli.detect.components import detect
    from spotcli.detect.cutouts import cut_batches

    s = settings
    if data.ndim != 2 or min(data.shape) < 3:
        raise ValueError(f"image too small for detection ({'x'.join(map(str, data.shape[::-1]))})")
    bg = estimate_background(data, bad, s.background, s.back_size, s.back_filter)
    t_adu = _get(s, "threshold_adu")
    if t_adu is None and not bg.global_rms > 0:
        raise ValueError(
            f"constant frame (all pixels {bg.global_level:g}): noise is 0, use --threshold-adu"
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
