"""Repeatability of a simulated static run against the truth.

    OMP_NUM_THREADS=1 python benchmarks/lab_static.py [--frames 400]

Six spots of 2e3..1e5 e- (sigma 1.0 px, 20 e- sky, 5 e- read noise, 11x11
cutouts), ``--frames`` frames, 2 % of detections dropped at random (gaps).
``spotcli.calibrate.repeatability`` links them and reports per-track std; the
truth is

* cg: the linear error propagation of paper 001 eq. 8-9,
  ``var(x) = Σ (x_k - x̄)² var(i_k) / (Σ g_k)²``;
* gf, mle: the Cramér–Rao bound (``spotcli.crlb``), which an efficient
  estimator reaches;
* every method: an independent Monte Carlo of the same estimator at the same
  position (4000 cutouts, other seed).

Writes results/lab_static.csv and results/lab_static.md.
"""

from __future__ import annotations

import argparse
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from _lab import OUT, write_markdown  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from spotcli.batch import Camera  # noqa: E402
from spotcli.calibrate.repeatability import repeatability  # noqa: E402
from spotcli.calibrate.sim import cg_scatter_eq9, simulate_static, simulate_table  # noqa: E402
from spotcli.simulate import simulate_batch  # noqa: E402

SIGMA, SKY, RN, SHAPE = 1.0, 20.0, 5.0, (11, 11)
FLUX = np.array([2e3, 5e3, 1e4, 2e4, 5e4, 1e5])


def crlb(xc, yc, flux):
    from spotcli.crlb import crlb_xy

    batch, _ = simulate_batch(
        1,
        SHAPE,
        sigma=SIGMA,
        flux=flux,
        background=SKY,
        camera=Camera(read_noise=RN),
        x=[xc],
        y=[yc],
        seed=0,
    )
    cx, _ = crlb_xy(batch, [xc], [yc], SIGMA, SIGMA, flux, SKY, fit_sigma=True)
    return float(cx[0])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--methods", default="cg,cgt,iwcog,gf,mle,fgf,eiwa")
    a = ap.parse_args()
    rng = np.random.default_rng(7)
    k, n = FLUX.size, a.frames
    px = 20 + 25 * np.arange(k) + rng.uniform(-0.5, 0.5, k)
    py = 40 + rng.uniform(-0.5, 0.5, k)
    xc = px - (np.floor(px + 0.5) - SHAPE[1] // 2)
    yc = py - (np.floor(py + 0.5) - SHAPE[0] // 2)
    keep = rng.random(k * n) > 0.02
    rows = []
    for method in a.methods.split(","):
        t, _ = simulate_static(
            method,
            px,
            py,
            n,
            FLUX,
            sigma=SIGMA,
            background=SKY,
            camera=Camera(read_noise=RN),
            seed=11,
        )
        _, s = repeatability(t[keep], radius=1.0, memory=2)
        s = s.sort_values("x_mean").reset_index(drop=True)
        for i, r in s.iterrows():
            mc, _ = simulate_table(
                method,
                np.full(4000, px[i]),
                np.full(4000, py[i]),
                np.arange(4000),
                sigma=SIGMA,
                flux=FLUX[i],
                background=SKY,
                camera=Camera(read_noise=RN),
                seed=500 + i,
            )
            dof = r["frames"] - 1
            lo, hi = (np.sqrt(chi2.ppf(q, dof) / dof) for q in (0.0005, 0.9995))
            row = {
                "method": method,
                "flux": FLUX[i],
                "frames": int(r["frames"]),
                "std_x": r["std_x"],
                "std_y": r["std_y"],
                "adev_x_1": r["adev_x_1"],
                "mc_std_x": float(mc["x"].std(ddof=1)),
                "chi2_band_lo": lo,
                "chi2_band_hi": hi,
                "mean_minus_truth_x": r["x_mean"] - px[i],
            }
            if method == "cg":
                row["eq9_std_x"] = cg_scatter_eq9(xc[i], yc[i], SIGMA, FLUX[i], SKY, RN, SHAPE)[0]
            if method in ("gf", "mle"):
                row["crlb_x"] = crlb(xc[i], yc[i], FLUX[i])
            rows.append(row)
        print(method, "done", flush=True)
    df = pd.DataFrame(rows)
    df["ratio_mc"] = df["std_x"] / df["mc_std_x"]
    if "eq9_std_x" in df:
        df["ratio_eq9"] = df["std_x"] / df["eq9_std_x"]
    if "crlb_x" in df:
        df["ratio_crlb"] = df["std_x"] / df["crlb_x"]
    os.makedirs(OUT, exist_ok=True)
    df.to_csv(os.path.join(OUT, "lab_static.csv"), index=False)
    lines = [
        f"{n} frames, 2 % dropped; 99.9 % chi-square band of std/truth: "
        f"{df['chi2_band_lo'].iloc[0]:.3f} .. {df['chi2_band_hi'].iloc[0]:.3f}",
        "",
        "| method | flux (e-) | track std x | truth std x | truth | ratio | inside band "
        "| CRLB | std / CRLB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in df.iterrows():
        if r["method"] == "cg":
            ref, name = r["eq9_std_x"], "eq. 9"
        else:
            ref, name = r["mc_std_x"], "Monte Carlo"
        ratio = r["std_x"] / ref
        inside = r["chi2_band_lo"] < ratio < r["chi2_band_hi"]
        cr = r.get("crlb_x", np.nan)
        crs = "–" if not np.isfinite(cr) else f"{cr:.5f} | {r['std_x'] / cr:.3f}"
        lines.append(
            f"| {r['method']} | {r['flux']:.0f} | {r['std_x']:.5f} | {ref:.5f} | {name} | "
            f"{ratio:.3f} | {'yes' if inside else 'no'} | {crs if np.isfinite(cr) else '– | –'} |"
        )
    write_markdown("lab_static.md", lines)


if __name__ == "__main__":
    main()
