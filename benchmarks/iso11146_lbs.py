"""iso11146 against laserbeamsize's ``beam_size`` on the real laser-beam frames.

python benchmarks/iso11146_lbs.py [REAL_DATA_DIR] [--no-hot-pixels] [--background-global]
    # markdown to stdout, results/iso11146_lbs[_nohot][_global].{csv,md}

Two ways per frame, both against ``lbs.beam_size(frame)`` (the ISO procedure on
the whole frame, run here in the same process):

* ``frame``: iso11146 on the whole frame as one cutout (the same pixels as lbs);
* ``pipeline``: ``spotcli.pipeline.execute`` with default detection and the
  auto window (bounding box × 6 + margin): the row of the beam (most pixels),
  against ``beam_size(frame)`` and against ``beam_size(cleaned)``, the frame
  with the hot pixels detection masked replaced by their 5×5 median (the
  pixels iso11146 actually sees; lbs has no bad-pixel handling).

Also the time per frame of both tools (iso11146 on the whole frame vs lbs).
Default data folder: ../shared/data/real (next to the repository).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
FILES = [
    "t-hene.pgm",
    "astigmatic_beam_profile.tif",
    "TEM00_150mm.pgm",
    "t-348mm.pgm",
    "t-414mm.pgm",
    "t-495mm.pgm",
    "t-580mm.pgm",
    "t-666mm.pgm",
    "t-770mm.pgm",
]


def main(real: Path, **settings) -> None:
    import laserbeamsize as lbs

    from spotcli.batch import from_cutouts
    from spotcli.centroid import run
    from spotcli.io import read_frame
    from spotcli.pipeline import execute

    rows = []
    for name in FILES:
        path = real / "laserbeamsize" / name
        if not path.exists():
            continue
        img = read_frame(str(path), 0).data.astype(np.float64)
        t0 = time.perf_counter()
        xl, yl, dl, ml, _ = lbs.beam_size(img)
        t_lbs = time.perf_counter() - t0
        t0 = time.perf_counter()
        o = run("iso11146", from_cutouts(img))
        t_iso = time.perf_counter() - t0
        from scipy.ndimage import median_filter

        from spotcli.detect import detect_frame
        from spotcli.settings import Settings

        hot = detect_frame(img, None, Settings(**settings), np.inf, 6.0)[1].hot
        clean = img.copy()
        if hot is not None:
            clean[hot] = median_filter(img, 5)[hot]
        xc, yc, dc, mc, _ = lbs.beam_size(clean)
        res = execute([str(path)], "iso11146", output=None, jobs=1, warn=lambda m: None, **settings)
        t = res.table[np.isfinite(res.table["x"])]
        p = t.loc[t["npix"].idxmax()] if len(t) else None
        ml = np.nan if ml is None else ml
        row = {
            "file": name,
            "lbs_x": xl,
            "lbs_y": yl,
            "lbs_d_major": dl,
            "lbs_d_minor": ml,
            "frame_dcentre_px": np.hypot(o["x"][0] - xl, o["y"][0] - yl),
            "frame_dmajor_pct": 100 * (o["d_major"][0] / dl - 1),
            "frame_dminor_pct": 100 * (o["d_minor"][0] / ml - 1),
            "frame_flag": int(o["flag"][0]),
            "pipeline_spots": len(res.table),
            "pipeline_dcentre_px": np.nan if p is None else np.hypot(p["x"] - xl, p["y"] - yl),
            "pipeline_dmajor_pct": np.nan if p is None else 100 * (p["d_major"] / dl - 1),
            "pipeline_dminor_pct": np.nan if p is None else 100 * (p["d_minor"] / ml - 1),
            "pipeline_flag": -1 if p is None else int(p["flag"]),
            "hot_pixels": 0 if hot is None else int(hot.sum()),
            "lbs_clean_d_major": dc,
            "lbs_clean_d_minor": mc,
            "clean_dcentre_px": np.nan if p is None else np.hypot(p["x"] - xc, p["y"] - yc),
            "clean_dmajor_pct": np.nan if p is None else 100 * (p["d_major"] / dc - 1),
            "clean_dminor_pct": np.nan if p is None else 100 * (p["d_minor"] / (mc or np.nan) - 1),
            "time_lbs_s": t_lbs,
            "time_iso_s": t_iso,
        }
        rows.append(row)
    df = pd.DataFrame(rows)
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    tag = ("_nohot" if settings.get("hot_pixels") is False else "") + (
        "_global" if settings.get("background") == "global" else ""
    )
    df.to_csv(out / f"iso11146_lbs{tag}.csv", index=False)
    lines = [
        "| file | lbs centre | lbs d_major / d_minor | whole frame: Δcentre px, Δd % | "
        "pipeline: spots, Δcentre px, Δd % | hot px | vs lbs on the cleaned frame |"
        " time iso / lbs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['file']} | ({r['lbs_x']:.1f}, {r['lbs_y']:.1f}) | {r['lbs_d_major']:.1f} / "
            f"{r['lbs_d_minor']:.1f} | {r['frame_dcentre_px']:.2f}, "
            f"{r['frame_dmajor_pct']:+.2f} / {r['frame_dminor_pct']:+.2f} | "
            f"{r['pipeline_spots']}, {r['pipeline_dcentre_px']:.2f}, "
            f"{r['pipeline_dmajor_pct']:+.1f} / {r['pipeline_dminor_pct']:+.1f} | "
            f"{r['hot_pixels']} | {r['clean_dcentre_px']:.2f}, {r['clean_dmajor_pct']:+.2f} / "
            f"{r['clean_dminor_pct']:+.2f} | "
            f"{r['time_iso_s'] / r['time_lbs_s']:.2f} |"
        )
    text = "\n".join(lines)
    (out / f"iso11146_lbs{tag}.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    default = HERE.parents[1] / "shared" / "data" / "real"
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    kw = {}
    if "--no-hot-pixels" in sys.argv:
        kw["hot_pixels"] = False
    if "--background-global" in sys.argv:
        kw["background"] = "global"
    main(Path(args[0]) if args else default, **kw)
