"""Figures for the README: spotcli on real frames against other tools' results.

python benchmarks/realdata.py     # prints a markdown table, writes results/realdata.csv
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from spotcli.pipeline import run_centroid

DATA = os.path.join(os.path.dirname(__file__), "..", "tests", "data")


def matched(table, xr, yr, radius=1.0):
    t = table.dropna(subset=["x"])
    d, j = cKDTree(np.c_[t.x, t.y]).query(np.c_[xr, yr])
    ok = d < radius
    dx = t.x.values[j] - xr
    dy = t.y.values[j] - yr
    return ok, d, dx, dy


def main():
    rows = []
    cat = np.loadtxt(os.path.join(DATA, "sep", "image.cat"))
    good = cat[:, -1] == 0
    for method in ("cg", "iwcog"):
        t = run_centroid(
            [os.path.join(DATA, "sep", "image.fits")],
            method,
            background="mesh",
            threshold=1.5,
            smooth=True,
        ).table
        ok, _, dx, dy = matched(t, cat[good, 3] - 1, cat[good, 4] - 1)
        rows.append(
            {
                "data": "sep/image.fits vs SExtractor XWIN (FLAGS==0)",
                "method": method,
                "reference": int(good.sum()),
                "matched_1px": f"{ok.mean():.1%}",
                "median_dist_px": np.median(np.hypot(dx, dy)[ok]),
                "median_dx": np.median(dx[ok]),
                "median_dy": np.median(dy[ok]),
            }
        )
    ref = pd.read_csv(os.path.join(DATA, "trackpy", "expected_locate_frame1.csv"))
    for method in ("cg", "iwcog"):
        t = run_centroid(
            [os.path.join(DATA, "trackpy", "T76S3F00001.png")],
            method,
            invert=True,
            background="mesh",
            threshold=3,
            smooth=True,
            window=9,
        ).table
        ok, _, dx, dy = matched(t, ref.x.values, ref.y.values)
        rows.append(
            {
                "data": "trackpy T76S3F00001.png --invert vs tp.locate",
                "method": method,
                "reference": len(ref),
                "matched_1px": f"{ok.mean():.1%}",
                "median_dist_px": np.median(np.hypot(dx, dy)[ok]),
                "median_dx": np.median(dx[ok]),
                "median_dy": np.median(dy[ok]),
            }
        )
    for method in ("cg", "iwcog"):
        t = run_centroid(
            [os.path.join(DATA, "laserbeamsize", "t-hene.png")], method, min_area=1000
        ).table
        dx, dy = t.x.iloc[0] - 651, t.y.iloc[0] - 492
        rows.append(
            {
                "data": "laserbeamsize t-hene vs ISO 11146 centre (651, 492), rounded",
                "method": method,
                "reference": 1,
                "matched_1px": "-",
                "median_dist_px": np.hypot(dx, dy),
                "median_dx": dx,
                "median_dy": dy,
            }
        )
    df = pd.DataFrame(rows)
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    df.to_csv(os.path.join(os.path.dirname(__file__), "results", "realdata.csv"), index=False)
    print(df.to_markdown(index=False, floatfmt=".3f"))


if __name__ == "__main__":
    main()
