"""Speed of tc, eiwa, wlc beside cg, cgt, iwcog and gf: spots per second, one core.

    OMP_NUM_THREADS=1 python benchmarks/bench_seeds.py [--n 20000] [--repeat 5]

7 × 7 cutouts of σ = 1.2 px spots (5000 e⁻ on 100 e⁻ background, 3 e⁻ read
noise). Each method is timed through ``registry.run`` (the contract checks
included), best of ``--repeat`` after one warm-up call (numba compilation and
template caches excluded). Also times the bare matrix product inside ``tc`` and
the bare numba kernel inside ``eiwa`` to show what limits each. Writes
``benchmarks/results/seeds_speed.csv``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spotcli.batch import Camera  # noqa: E402
from spotcli.centroid import eiwa as eiwa_mod  # noqa: E402
from spotcli.centroid import methods, run  # noqa: E402
from spotcli.centroid.template import templates  # noqa: E402
from spotcli.simulate import simulate_batch  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"


def best_time(fn, repeat):
    fn()
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args(argv)
    b, t = simulate_batch(
        a.n, (7, 7), sigma=1.2, flux=5000, background=100, seed=0, camera=Camera(read_noise=3.0)
    )
    sig = 1.234  # ≈ sqrt(1.2² + 1/12), the calibrated point-template sigma
    cases = [
        ("cg", "cg", {}),
        ("cgt", "cgt", {}),
        ("tc N=20", "tc", {"sigma": sig}),
        ("tc N=20 refine", "tc", {"sigma": sig, "refine": True}),
        ("tc N=20 no check", "tc", {"sigma": sig, "check": False}),
        ("tc N=8 search=0 (eq. 11 full range)", "tc", {"sigma": sig, "N": 8, "search": 0.0}),
        ("tc N=20 search=0 (eq. 11 full range)", "tc", {"sigma": sig, "search": 0.0}),
        ("eiwa", "eiwa", {}),
        ("wlc", "wlc", {"subtract": True}),
        ("iwcog", "iwcog", {}),
    ]
    if "gf" in methods():
        cases.append(("gf", "gf", {}))
    rows = []
    for label, name, kw in cases:
        n = a.n if "search=0" not in label and name not in ("iwcog",) else min(a.n, 4000)
        sub = b.take(np.arange(n))
        dt = best_time(lambda sub=sub, name=name, kw=kw: run(name, sub, **kw), a.repeat)
        o = run(name, sub, **kw)
        err = np.sqrt(np.nanmean((o["x"] - t.x[:n]) ** 2 + (o["y"] - t.y[:n]) ** 2))
        rows.append(
            {
                "case": label,
                "spots": n,
                "seconds": dt,
                "spots_per_s": n / dt,
                "rms_err_px": float(err),
            }
        )
    # what limits tc: the bare (n, 49) @ (49, K) product and the argmax over K
    _, That, dx, dy = templates(7, 7, 20, sig, 1.0, "point")
    S = np.random.default_rng(0).standard_normal((2048, 49))
    dt = best_time(lambda: S @ That, a.repeat)
    rows.append(
        {
            "case": f"tc bare GEMM (2048×49)@(49×{That.shape[1]})",
            "spots": 2048,
            "seconds": dt,
            "spots_per_s": 2048 / dt,
            "rms_err_px": "",
        }
    )
    R = S @ That
    dt = best_time(lambda: R.argmax(axis=1), a.repeat)
    rows.append(
        {
            "case": "tc bare argmax over K",
            "spots": 2048,
            "seconds": dt,
            "spots_per_s": 2048 / dt,
            "rms_err_px": "",
        }
    )
    # what limits eiwa: the bare kernel vs the batch preparation
    k = eiwa_mod._kernel()
    sub = np.ascontiguousarray(b.subtracted())
    thr = 3.0 * b.noise
    dt = best_time(lambda: k(sub, b.mask, thr, 1.0, 0.0, 0.0005, 0.005, 50, False), a.repeat)
    rows.append(
        {
            "case": "eiwa bare numba kernel",
            "spots": a.n,
            "seconds": dt,
            "spots_per_s": a.n / dt,
            "rms_err_px": "",
        }
    )
    dt = best_time(lambda: b.subtracted(), a.repeat)
    rows.append(
        {
            "case": "batch.subtracted() (input copy)",
            "spots": a.n,
            "seconds": dt,
            "spots_per_s": a.n / dt,
            "rms_err_px": "",
        }
    )
    OUT.mkdir(parents=True, exist_ok=True)
    with (OUT / "seeds_speed.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    cg = next(r for r in rows if r["case"] == "cg")["spots_per_s"]
    print("| case | spots | spots/s | × cg time | RMS error (px) |")
    print("|---|---|---|---|---|")
    for r in rows:
        e = f"{r['rms_err_px']:.4f}" if r["rms_err_px"] != "" else ""
        print(
            f"| {r['case']} | {r['spots']} | {r['spots_per_s']:,.0f} | "
            f"{cg / r['spots_per_s']:.1f} | {e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
