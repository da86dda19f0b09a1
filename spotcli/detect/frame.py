"""One frame through detection: background and noise, threshold, components,
cutouts. The single entry point the pipeline calls."""

from __future__ import annotations


def detect_frame(data, bad, settings, saturation: float, window_scale: float = 1.0):
    """Detect spots in one calibrated frame and cut their batches.

    ``settings`` is a :class:`spotcli.settings.Settings` (or anything with its
    detection attributes). Returns ``(background, detection, [(indices, batch),
    ...])``; raises ValueError with a one-line reason for a frame that cannot be used.
    """
    from spotcli.detect.background import estimate_background
    from spotcli.detect.components import detect
    from spotcli.detect.cutouts import cut_batches

    s = settings
    if data.ndim != 2 or min(data.shape) < 3:
        raise ValueError(f"image too small for detection ({'x'.join(map(str, data.shape[::-1]))})")
    bg = estimate_background(data, bad, s.background, s.back_size, s.back_filter)
    if s.threshold_adu is None and not bg.global_rms > 0:
        raise ValueError(
            f"constant frame (all pixels {bg.global_level:g}): noise is 0, use --threshold-adu"
        )
    det = detect(data, bg, bad, s.threshold, s.threshold_adu, s.smooth, s.min_area, s.max_area)
    batches = cut_batches(
        data, det, bg, bad, s.window, s.margin, saturation, s.camera(), window_scale
    )
    return bg, det, batches
