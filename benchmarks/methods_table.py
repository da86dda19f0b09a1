"""The README's algorithm table: every registered method, accuracy as a multiple of the
CRLB in three regimes and speed on one core, in one run.

    python benchmarks/methods_table.py [--n 2000]   # writes results/methods_table.{csv,md}

Regimes (pixel-integrated spots, centres uniform over a pixel, 11x11 cutouts):
  A  Poisson + read noise, sigma 1.0 px, 2000 e-, sky 10 e-/px, read noise 2 e-
  B  Gaussian read noise only (10 ADU), sigma 1.0 px, 5000 ADU
  C  undersampled: sigma 0.5 px, otherwise as A
The CRLB is that of the same pixel model and camera (spotcli.crlb, sigma free).
Speed: 10^4 spots on 7x7 cutouts (sigma 1.0), best of 3, one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy import G, score  # noqa: E402

from spotcli.batch import Camera  # noqa: E402
from spotcli.centroid import methods, run  # noqa: E402
from spotcli.crlb import crlb_xy  # noqa: E402
from spotcli.simulate import simulate_batch  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
REGIMES = {
    "A Poisson+read σ=1": dict(sigma=1.0, flux=2000.0, bg=10.0, cam=Camera(1.0, 2.0)),
    "B Gaussian noise σ=1": dict(
        sigma=1.0, flux=5000.0 * G, bg=0.0, cam=Camera(G, 10 * G), shot=False
    ),
    "C Poisson+read σ=0.5": dict(sigma=0.5, flux=2000.0, bg=10.0, cam=Camera(1.0, 2.0)),
}


def params_for(name, batch):
    m = methods()[name]
    return m.tune(batch, **m.defaults()) if m.tune else {}


def accuracy(name, n, regime, seed):
    r = REGIMES[regime]
    shot = r.get("shot", True)
    b, t = simulate_batch(
        n,
        (11, 11),
        sigma=r["sigma"],
        flux=r["flux"],
        background=r["bg"],
        camera=r["cam"],
        shot_noise=shot,
        seed=seed,
    )
    cam = r["cam"]
    cx, cy = crlb_xy(
        b,
        t.x,
        t.y,
        r["sigma"],
        r["sigma"],
        r["flux"] / cam.gain,
        r["bg"] / cam.gain + cam.offset,
        shot_noise=shot,
        read_noise=None if shot else cam.read_noise,
    )
    return score(run(name, b, **params_for(name, b)), t, cx, cy)


def speed(name, n=10_000):
    b, _ = simulate_batch(
        n, (7, 7), sigma=1.0, flux=5000.0, background=10.0, camera=Camera(1.0, 2.0), seed=1
    )
    p = params_for(name, b)
    run(name, b.take(slice(0, 64)), **p)  # compile / warm up
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        run(name, b, **p)
        best = min(best, time.perf_counter() - t0)
    return n / best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="spots per regime")
    args = ap.parse_args(argv)
    rows = []
    for name, m in methods().items():
        row = {"method": name, "paper": m.paper}
        for i, regime in enumerate(REGIMES):
            s = accuracy(name, args.n, regime, seed=100 + i)
            fail = f" ({s['failed']:.0%} failed)" if s["failed"] > 0.01 else ""
            row[regime] = f"{s['ratio']:.2f}{fail}"
        row["spots/s (7x7)"] = f"{speed(name):,.0f}"
        rows.append(row)
        print(row, flush=True)
    df = pd.DataFrame(rows)
    RESULTS.mkdir(exist_ok=True)
    df.to_csv(RESULTS / "methods_table.csv", index=False)
    md = df.to_markdown(index=False)
    (RESULTS / "methods_table.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
