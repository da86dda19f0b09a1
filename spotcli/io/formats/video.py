"""Video files through OpenCV's ``VideoCapture`` (FFmpeg): ``.avi``, ``.mp4``, ``.mkv``.

Frames are decoded in order, one at a time. The frame count is the
container's ``CAP_PROP_FRAME_COUNT`` (no decoding) and ``meta["fps"]`` its
frame rate, which gives ``time_s``. OpenCV hands out BGR frames: a frame whose
three channels are equal (a grey video) is taken as grey, otherwise converted
to grey with a notice (BT.601). A video that cannot be opened is skipped; one
that stops decoding before its announced count keeps the frames read and the
rest is reported as skipped.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from spotcli.io.formats.base import COLOUR_NOTICE, Opened, Plane, ReadError, quiet_cv2, to_grey

NAME = "video"
LABEL = "AVI/MP4/MKV video"
EXTENSIONS = (".avi", ".mp4", ".mkv")
BAD_MAGIC = None  # containers vary: let the decoder judge


def sniff(head: bytes, name: str) -> bool:
    return (
        (head[:4] == b"RIFF" and head[8:12] == b"AVI ")
        or head[4:8] == b"ftyp"
        or head[:4] == b"\x1a\x45\xdf\xa3"  # EBML (Matroska / WebM)
    )


def _capture(cv2, path: str):
    """FFmpeg when OpenCV has it (no fallback: OpenCV's own AVI parser prints to
    stderr on damaged files), else whatever backend OpenCV picks."""
    with quiet_cv2(cv2):
        try:
            ffmpeg = cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG)
        except Exception:
            ffmpeg = False
        return cv2.VideoCapture(path, cv2.CAP_FFMPEG if ffmpeg else cv2.CAP_ANY)


def load(path: str, hdu=None) -> Opened:
    import cv2

    cap = _capture(cv2, path)
    if not cap.isOpened():
        cap.release()
        raise ReadError("cannot open video (truncated, undecodable or unsupported codec)")
    count = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    if count <= 0:
        cap.release()
        raise ReadError("video announces no frames (truncated or damaged container)")
    meta = {"dtype": "uint8", "bit_depth": 8}
    if np.isfinite(fps) and fps > 0:
        meta["fps"] = fps

    def planes(start: int = 0) -> Iterator[Plane]:
        with quiet_cv2(cv2):
            if start:
                cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        for i in range(start, count):
            with quiet_cv2(cv2):
                ok, img = cap.read()
            if not ok or img is None:
                raise ReadError(
                    f"video stops decoding at frame {i} of {count} (truncated or corrupt)"
                )
            if img.dtype != np.uint8:
                meta["dtype"] = str(img.dtype)
                meta["bit_depth"] = img.dtype.itemsize * 8
            full = float(np.iinfo(img.dtype).max) if img.dtype.kind in "ui" else np.inf
            notice = None
            if img.ndim == 3 and img.shape[2] >= 3:
                b, g, r = img[..., 0], img[..., 1], img[..., 2]
                if np.array_equal(b, g) and np.array_equal(b, r):
                    img = b
                else:
                    img, notice = to_grey(img, "BGR"), COLOUR_NOTICE
            elif img.ndim == 3:
                img = img[..., 0]
            yield Plane(i, img, full, dict(meta), notice)

    return Opened(count, planes, cap.release)
