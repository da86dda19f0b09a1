"""S-curve of every registered method, and what calibration leaves of it.

    OMP_NUM_THREADS=1 python benchmarks/lab_scurve.py [--methods cg,cgt,...] [--sigmas 0.3,0.5]

For each method and sigma (pixel-integrated Gaussian, 11x11 cutouts, 2e4 e-):
sweep A (start 20.13, 30.41) and an independent sweep B (start 50.62, 70.87,
other seed), 46 positions 1/15 px apart along direction (1, 0.55) with plate
scale 1.003. Harmonic model of order 3 fitted on A, applied to B.

* noise-free: S-curve amplitude, per-position RMS error of B against truth
  before/after correction, reduction in %;
* noisy (20 e- sky, 5 e- read noise, K = 20 frames per position): the same,
  plus B's noise floor (per-position standard error) and the expected residual
  ``sqrt(floor_B² + calibration_error²)``, both from the data.

Writes results/lab_scurve.csv and results/lab_scurve.md.
"""

from __future__ import annotations

import argparse
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from _lab import OUT, write_markdown  # noqa: E402

from spotcli.calibrate import scurve as S  # noqa: E402
from spotcli.calibrate.sim import per_position_error, simulate_sweep  # noqa: E402
from spotcli.centroid.registry import methods  # noqa: E402


def per_position(table, truth, cmd, col):
    """RMS over positions of the per-position mean error, and the noise floor."""
    m, floor = per_position_error(table, truth, cmd, col)
    return float(np.sqrt(np.nanmean(m**2))), float(floor)


def one(method, sigma, noise):
    K = 20 if noise else 1
    kw = {"noise": noise, "sigma": sigma, "frames_per_position": K}
    tA, _, cA = simulate_sweep(method, (20.13, 30.41), 1 + 10 * noise, **kw)
    tB, trB, cB = simulate_sweep(method, (50.62, 70.87), 2 + 10 * noise, **kw)
    row = {"method": method, "sigma": sigma, "noise": noise, "K": K}
    try:
        calib, _ = S.calibrate_sweep(tA, cA)
    except S.CalibrationError as exc:
        row["error"] = str(exc)
        return row
    out = S.apply_calibration(tB, calib)
    ax = calib["axes"]["x"]
    r0, _ = per_position(out, trB, cB, "x")
    r1, floor = per_position(out, trB, cB, "x_corr")
    row.update(
        amplitude=ax["amplitude"]["harmonic"],
        amplitude_err=ax["amplitude_err"],
        significant=ax["harmonic"]["significant"],
        rms_before=r0,
        rms_after=r1,
        reduction_pct=100 * (1 - r1 / r0) if r0 > 0 else np.nan,
        floor_B=floor if noise else np.nan,
        expected_after=np.hypot(floor, ax["calibration_error"] or 0.0) if noise else np.nan,
        failed_B=int(out["x"].isna().sum()),
        warnings="; ".join(ax.get("warnings", [])),
    )
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--methods", default=",".join(methods()))
    ap.add_argument("--sigmas", default="0.3,0.4,0.5,1.0")
    a = ap.parse_args()
    rows = []
    for m in a.methods.split(","):
        for s in map(float, a.sigmas.split(",")):
            for noise in (False, True):
                rows.append(one(m, s, noise))
                r = rows[-1]
                print(
                    f"{m:6s} σ={s:.1f} noise={noise!s:5s} amp={r.get('amplitude', np.nan):.4f} "
                    f"before={r.get('rms_before', np.nan):.5f} after={r.get('rms_after', np.nan):.5f} "
                    f"expected={r.get('expected_after', np.nan):.5f} {r.get('error', '')}",
                    flush=True,
                )
    df = pd.DataFrame(rows)
    os.makedirs(OUT, exist_ok=True)
    df.to_csv(os.path.join(OUT, "lab_scurve.csv"), index=False)
    lines = [
        "| method | σ | S-curve amplitude | noise-free RMS before → after | reduction "
        "| noisy (K=20) RMS before → after | expected floor |",
        "|---|---|---|---|---|---|---|",
    ]
    for (m, s), g in df.groupby(["method", "sigma"], sort=False):
        nf = g[~g["noise"]].iloc[0]
        nz = g[g["noise"]].iloc[0]

        def cell(r, key, fmt="{:.4f}"):
            v = r.get(key, np.nan)
            return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else fmt.format(v)

        if isinstance(nf.get("error"), str):
            lines.append(
                f"| {m} | {s:g} | calibration refused: {nf['error'].split(' (')[0]} | | | | |"
            )
            continue
        lines.append(
            f"| {m} | {s:g} | {cell(nf, 'amplitude')} | {cell(nf, 'rms_before')} → "
            f"{cell(nf, 'rms_after')} | "
            f"{cell(nf, 'reduction_pct', '{:.1f} %') if nf['rms_before'] > 1e-4 else '–'} | "
            f"{cell(nz, 'rms_before')} → {cell(nz, 'rms_after')} | {cell(nz, 'expected_after')} |"
        )
    write_markdown("lab_scurve.md", lines)


if __name__ == "__main__":
    main()
