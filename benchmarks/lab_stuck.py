"""Repeatability of every registered method on trackpy's ``stuck.tif`` (5 frames,
~44 fluorescent probes stuck to a surface): a real static sequence.

    OMP_NUM_THREADS=1 python benchmarks/lab_stuck.py

Detection and centroiding go through ``spotcli.pipeline.run_centroid`` with its
defaults; tracks are linked with radius 1 px, memory 1, merging tracks left out.
Writes ``results/lab_stuck.csv`` (one row per method and track),
``results/lab_stuck_summary.csv`` and ``results/lab_stuck.md`` (the table in
docs/lab.md). Only 5 frames: a std from 5 samples has a relative standard
error of about 35 %, so differences below ~1.5x between methods on one track
are not significant; the medians over ~40 tracks are.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from _lab import OUT, write_markdown  # noqa: E402

from spotcli.calibrate.repeatability import compare_methods, repeatability  # noqa: E402
from spotcli.centroid.registry import methods  # noqa: E402
from spotcli.pipeline import run_centroid  # noqa: E402

STUCK = os.path.join(
    os.path.dirname(__file__), "..", "..", "shared", "data", "real", "trackpy", "stuck.tif"
)


def main() -> None:
    stats, rows = {}, []
    for name in methods():
        res = run_centroid([STUCK], name)
        t = res.table
        _, s = repeatability(t, radius=1.0, memory=1, min_frames=5, on_merge="drop")
        stats[name] = s
        rows.append(
            {
                "method": name,
                "spots_per_frame": len(t) / max(res.frames, 1),
                "failed": res.failed,
                "tracks_5_frames": len(s),
                "std_x_median": s["std_x"].median(),
                "std_y_median": s["std_y"].median(),
                "rms_radius_median": s["rms_radius"].median(),
                "std_x_bright_median": s.nlargest(10, "flux_mean")["std_x"].median(),
                "std_y_bright_median": s.nlargest(10, "flux_mean")["std_y"].median(),
            }
        )
        print(f"{name:6s} {rows[-1]}", flush=True)
    summary = pd.DataFrame(rows)
    os.makedirs(OUT, exist_ok=True)
    pd.concat([s.assign(method=n) for n, s in stats.items()]).to_csv(
        os.path.join(OUT, "lab_stuck.csv"), index=False
    )
    summary.to_csv(os.path.join(OUT, "lab_stuck_summary.csv"), index=False)
    wide = compare_methods(stats)
    wide.to_csv(os.path.join(OUT, "lab_stuck_compare.csv"), index=False)
    lines = [
        "| method | tracks (5/5 frames) | median std x | median std y | median RMS radius "
        "| std x, 10 brightest | std y, 10 brightest |",
        "|---|---|---|---|---|---|---|",
    ]
    for _, r in summary.sort_values("rms_radius_median").iterrows():
        lines.append(
            f"| {r['method']} | {r['tracks_5_frames']} | {r['std_x_median']:.3f} | "
            f"{r['std_y_median']:.3f} | {r['rms_radius_median']:.3f} | "
            f"{r['std_x_bright_median']:.3f} | {r['std_y_bright_median']:.3f} |"
        )
    write_markdown("lab_stuck.md", lines)
    # frame-to-frame common motion: is the whole field moving (stage drift)?
    cg = stats.get("cg")
    if cg is not None:
        print("cg: adev_x_1 / std_x median", np.nanmedian(cg["adev_x_1"] / cg["std_x"]))


if __name__ == "__main__":
    main()
