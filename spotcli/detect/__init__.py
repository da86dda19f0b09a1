"""Detection: background and noise, thresholding, OpenCV connected components,
and cutting the spot batch that the centroid algorithms see."""

from spotcli.detect.background import Background, estimate_background
from spotcli.detect.components import Detection, detect
from spotcli.detect.cutouts import cut_batches
from spotcli.detect.frame import detect_frame

__all__ = [
    "Background",
    "estimate_background",
    "Detection",
    "detect",
    "cut_batches",
    "detect_frame",
]
