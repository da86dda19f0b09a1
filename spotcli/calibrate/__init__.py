"""Lab tools: repeatability of static runs and S-curve calibration from sweeps.

Papers 001 (§III-C, §IV, eq. 28-29, 50-52) and 003 (§3.5). Importing this
package imports numpy only; pandas/scipy load inside the functions.
"""

from spotcli.calibrate.repeatability import compare_methods, repeatability, track_stats
from spotcli.calibrate.scurve import (
    CalibrationError,
    apply_calibration,
    calibrate_sweep,
    load_calibration,
    save_calibration,
)
from spotcli.calibrate.tracks import TrackMergeError, add_tracks, link_tracks

__all__ = [
    "CalibrationError",
    "TrackMergeError",
    "add_tracks",
    "apply_calibration",
    "calibrate_sweep",
    "compare_methods",
    "link_tracks",
    "load_calibration",
    "repeatability",
    "save_calibration",
    "track_stats",
]
