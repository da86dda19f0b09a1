"""Speed of the Gaussian family: spots/s per method, one core.

7x7 and 11x11 cutouts, 1e4 and 1e5 spots (σ = 1, 3000 e⁻, background 10 e⁻,
read noise 2 e⁻), each method timed on the whole batch after a warm-up call
(numba compilation and cache load excluded). Times are process CPU time
(``time.process_time``, single-threaded), best of 2-3 runs, so that other
jobs on a shared machine distort them less than wall time. ``photutils.centroids.centroid_2dg``
runs on a subset of the same cutouts in the same run; the ratios are printed.

A second table times the shapes and joint fits where they matter: rotated
spots (σ 2.0/1.2 px, θ 30°, 2e4 e⁻, 15x15) fitted with shape=axes (the default)
and shape=elliptical, and pairs 4 px apart (σ 1.2, 5000 e⁻, 11x11) fitted
jointly (``batch.neighbors`` set) and singly (``joint=false``).

``python benchmarks/bench_fit.py [--quick] [--all] [--photutils N]``; writes
``benchmarks/results/bench_fit.csv``, ``bench_fit.md`` and ``bench_fit_shapes.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spotcli.batch import Camera  # noqa: E402
from spotcli.centroid import methods, run  # noqa: E402
from spotcli.simulate import simulate_batch  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CASES = {
    "cg": ("cg", {}),
    "wcg": ("wcg", {}),
    "ga": ("ga", {}),
    "fgf": ("fgf", {}),
    "gf": ("gf", {}),
    "gf model=point": ("gf", {"model": "point"}),
    "gf sigma=1": ("gf", {"sigma": 1.0}),
    "gf weights=camera": ("gf", {"weights": "camera"}),
    "mle": ("mle", {}),
    "gf shape=round": ("gf", {"shape": "round"}),
    "gf shape=elliptical": ("gf", {"shape": "elliptical"}),
    "mle shape=elliptical": ("mle", {"shape": "elliptical"}),
}


def timed(name, kw, batch, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        o = run(name, batch, **kw)
        best = min(best, time.process_time() - t0)
    return best, o


def photutils_rate(batch, n):
    from photutils.centroids import centroid_2dg

    sub = batch.subtracted()[:n]
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for c in sub:
            centroid_2dg(c)
    return n / (time.process_time() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1e4 spots only, 7x7 and 11x11")
    ap.add_argument("--all", action="store_true", help="also time every other registered method")
    ap.add_argument("--photutils", type=int, default=300, help="spots for centroid_2dg")
    args = ap.parse_args(argv)
    cases = dict(CASES)
    if args.all:
        for m in methods():
            if m not in {v[0] for v in cases.values()}:
                cases[m] = (m, {})
    sizes = (10_000,) if args.quick else (10_000, 100_000)
    cam = Camera(gain=1.0, read_noise=2.0)
    warm = simulate_batch(50, (7, 7), sigma=1.0, flux=3000, background=10, camera=cam, seed=0)[0]
    for name, kw in cases.values():
        try:
            run(name, warm, **kw)
        except ValueError:
            pass
    rows = []
    for shape in ((7, 7), (11, 11)):
        for n in sizes:
            b, t = simulate_batch(n, shape, sigma=1.0, flux=3000, background=10, camera=cam, seed=1)
            rate = {}
            iters = {}
            for label, (name, kw) in cases.items():
                try:
                    dt, o = timed(name, kw, b, 2 if n >= 100_000 else 3)
                except ValueError as e:  # e.g. a method needing calibration parameters
                    print(f"skip {label}: {e}")
                    continue
                rate[label] = n / dt
                iters[label] = float(np.mean(o["iterations"])) if "iterations" in o else np.nan
            pu = photutils_rate(b, min(args.photutils, n))
            rate["photutils centroid_2dg"] = pu
            for label, r in rate.items():
                rows.append(
                    (
                        f"{shape[0]}x{shape[1]}",
                        n,
                        label,
                        r,
                        iters.get(label, np.nan),
                        r / pu,
                        r / rate["gf"],
                    )
                )
            print(
                f"{shape} n={n}: gf {rate['gf']:.0f}/s, fgf {rate['fgf']:.0f}/s, "
                f"mle {rate['mle']:.0f}/s, photutils {pu:.0f}/s"
            )
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RESULTS / "bench_fit.csv", "w") as f:
        f.write("cutout,n,method,spots_per_s,mean_iterations,x_photutils,x_gf\n")
        for r in rows:
            f.write(f"{r[0]},{r[1]},{r[2]},{r[3]:.0f},{r[4]:.2f},{r[5]:.1f},{r[6]:.2f}\n")
    md = [
        "| cutout | spots | method | spots/s | iterations | × photutils | × gf |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        it = "" if np.isnan(r[4]) else f"{r[4]:.1f}"
        md.append(f"| {r[0]} | {r[1]:,} | {r[2]} | {r[3]:,.0f} | {it} | {r[5]:,.1f} | {r[6]:.2f} |")
    text = (
        "## Fit speed, one core (`OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1`, process CPU time)\n\n"
        + "\n".join(md)
        + "\n"
    )
    (RESULTS / "bench_fit.md").write_text(text)
    print(text)
    shapes_table(10_000 if args.quick else 30_000)


def pair_cutouts(n, sep=4.0, size=11, seed=0):
    """Cutouts centred on spot 1 of an equal pair ``sep`` px apart, random direction."""
    from spotcli.batch import from_cutouts
    from spotcli.simulate import expose, spot_fraction

    rng = np.random.default_rng(seed)
    c = (size - 1) / 2
    x1, y1 = c + rng.uniform(-0.5, 0.5, n), c + rng.uniform(-0.5, 0.5, n)
    a = rng.uniform(0, 2 * np.pi, n)
    x2, y2 = x1 + sep * np.cos(a), y1 + sep * np.sin(a)
    f = spot_fraction(np.r_[x1, x2], np.r_[y1, y2], 1.2, 1.2, (size, size))
    cam = Camera(1.0, 3.0, 100.0)
    b = from_cutouts(expose(5000 * (f[:n] + f[n:]) + 10, cam, rng), background=110, camera=cam)
    b.neighbors = np.stack([np.round(x2), np.round(y2)], 1)[:, None, :]
    return b


def shapes_table(n):
    cam = Camera(1.0, 3.0, 100.0)
    rot = simulate_batch(
        n, (15, 15), sigma=2.0, sigma_y=1.2, theta=30.0, flux=2e4, background=20, camera=cam, seed=2
    )[0]
    pair = pair_cutouts(n)
    cases = [
        ("rotated 15x15", "gf", {}, rot),
        ("rotated 15x15", "gf", {"shape": "round"}, rot),
        ("rotated 15x15", "gf", {"shape": "elliptical"}, rot),
        ("rotated 15x15", "gf", {"shape": "elliptical", "model": "point"}, rot),
        ("rotated 15x15", "mle", {}, rot),
        ("rotated 15x15", "mle", {"shape": "elliptical"}, rot),
        ("pair 4 px 11x11", "gf", {"joint": False}, pair),
        ("pair 4 px 11x11", "gf", {}, pair),
        ("pair 4 px 11x11", "mle", {"joint": False}, pair),
        ("pair 4 px 11x11", "mle", {}, pair),
    ]
    md = [
        "| spots | method | params | spots/s | × first row of the group |",
        "|---|---|---|---|---|",
    ]
    ref = {}
    for group, name, kw, b in cases:
        run(name, b.take(np.arange(20)), **kw)  # compile / load the cache
        dt, _ = timed(name, kw, b, 2)
        key = (group, name)
        ref.setdefault(key, n / dt)
        label = " ".join(f"{k}={v}" for k, v in kw.items()) or "(default)"
        md.append(f"| {group} | {name} | {label} | {n / dt:,.0f} | {n / dt / ref[key]:.2f} |")
    text = (
        f"## Shapes and joint fits, one core ({n:,} spots, process CPU time)\n\n"
        + "\n".join(md)
        + "\n"
    )
    (RESULTS / "bench_fit_shapes.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
