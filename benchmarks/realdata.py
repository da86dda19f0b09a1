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
SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "real")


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
            deblend_cont=1.0,  # default.sex: DEBLEND_MINCONT 1.0 (deblending off)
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
    rows += issue8_rows()
    df = pd.DataFrame(rows)
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    df.to_csv(os.path.join(os.path.dirname(__file__), "results", "realdata.csv"), index=False)
    print(df.to_markdown(index=False, floatfmt=".3f"))


def _sep(img, thresh, err=None):
    import sep

    d = np.ascontiguousarray(img, dtype=np.float64)
    b = sep.Background(d)
    return sep.extract(d - b.back(), thresh, err=b.globalrms if err is None else err, minarea=5)


def issue8_rows():
    """Issue 8's real-frame checks at default settings (cedar frames from the shared
    folder when present)."""
    import glob

    from photutils.detection import DAOStarFinder

    from spotcli.io import read_image

    rows = []
    t = run_centroid([os.path.join(DATA, "laserbeamsize", "t-hene.png")], "cg").table
    rows.append(
        {
            "data": "t-hene.png, default settings (issue 8: was 227 rows)",
            "method": "cg",
            "reference": 1,
            "matched_1px": f"{len(t)} rows",
            "median_dist_px": float(np.hypot(t.x.iloc[0] - 651, t.y.iloc[0] - 492)),
            "median_dx": float(t.x.iloc[0] - 651),
            "median_dy": float(t.y.iloc[0] - 492),
        }
    )
    cedar = os.path.join(SHARED, "cedar-detect")
    if not os.path.isdir(cedar):
        return rows
    for f in sorted(glob.glob(os.path.join(cedar, "*.jpg"))) + sorted(
        glob.glob(os.path.join(cedar, "*.bmp"))
    ):
        img = read_image(f).astype(np.float64)
        name = os.path.basename(f)
        mesh = run_centroid([f], None, background="mesh").table
        ref_mesh = len(_sep(img, 3.0))
        t3 = run_centroid([f], None, threshold=3).table
        p50, p84 = np.percentile(img, [50, 84.13])
        o = _sep(img, 3.0, err=max(p84 - p50, 0.5))
        d = np.ascontiguousarray(img)
        import sep

        dao = DAOStarFinder(fwhm=3.0, threshold=3 * max(p84 - p50, 0.5))(
            d - sep.Background(d).back()
        )
        a = np.c_[o["x"], o["y"]]
        if dao is not None and len(a):
            dd, _ = cKDTree(np.c_[dao["x_centroid"], dao["y_centroid"]]).query(a)
            agreed = a[dd < 2]
        else:
            agreed = np.empty((0, 2))
        kept = 0
        if len(agreed) and len(t3):
            dd, _ = cKDTree(np.c_[t3.x, t3.y]).query(agreed)
            kept = int((dd < 2).sum())
        rows.append(
            {
                "data": f"cedar {name}: --threshold 3 rows; SEP+DAO stars kept",
                "method": "detect",
                "reference": len(agreed),
                "matched_1px": f"{len(t3)} rows, {kept}/{len(agreed)} kept",
                "median_dist_px": np.nan,
                "median_dx": np.nan,
                "median_dy": np.nan,
            }
        )
        rows.append(
            {
                "data": f"cedar {name}: --background mesh rows / SEP (3σ, mesh)",
                "method": "detect",
                "reference": ref_mesh,
                "matched_1px": f"{len(mesh)} rows = {len(mesh) / max(ref_mesh, 1):.2f}x SEP",
                "median_dist_px": np.nan,
                "median_dx": np.nan,
                "median_dy": np.nan,
            }
        )
    return rows


if __name__ == "__main__":
    main()
