"""Accuracy of the joint (blended-pair) and rotated elliptical fits of gf/mle.

* Pairs of equal spots (σ 1.2 px, 5000 e⁻, sky 10 e⁻/px, read noise 3 e⁻,
  11x11 cutouts centred on spot 1, spot 2 at ``sep`` px in a random direction,
  its peak pixel given as ``batch.neighbors``): position RMS of spot 1 over the
  CRLB of the same spot alone (free σx, σy), for the joint fits, the single
  fits, and a plain joint least-squares oracle (scipy.optimize.least_squares,
  same model, started at the truth) on a subset of the same cutouts.
* 3 % hot/dead pixels, masked: RMS over the CRLB with the same mask.
* Rotated spots (σ 2.0/1.2 px, θ 30°, 15x15, sky 20 e⁻/px): mean a, b, θ
  errors and position RMS over the CRLB of the rotated model (crlb.fisher_rotated).

``python benchmarks/joint_elliptical.py [--n N] [--oracle M]``; writes
``benchmarks/results/joint_elliptical.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spotcli.batch import Camera, from_cutouts  # noqa: E402
from spotcli.centroid import run  # noqa: E402
from spotcli.crlb import add_crlb, crlb_xy  # noqa: E402
from spotcli.simulate import expose, simulate_batch, spot_fraction  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CAM = Camera(1.0, 3.0, 100.0)


def pairs(n, sep, seed, size=11, sigma=1.2, flux=5000.0, bg=10.0):
    rng = np.random.default_rng(seed)
    c = (size - 1) / 2
    x1, y1 = c + rng.uniform(-0.5, 0.5, n), c + rng.uniform(-0.5, 0.5, n)
    a = rng.uniform(0, 2 * np.pi, n)
    x2, y2 = x1 + sep * np.cos(a), y1 + sep * np.sin(a)
    f = spot_fraction(np.r_[x1, x2], np.r_[y1, y2], sigma, sigma, (size, size))
    b = from_cutouts(
        expose(flux * (f[:n] + f[n:]) + bg, CAM, rng),
        background=bg + 100,
        noise=np.sqrt(bg + 9),
        camera=CAM,
    )
    b.neighbors = np.stack([np.round(x2), np.round(y2)], 1)[:, None, :]
    iso = from_cutouts(flux * f[:n] + bg, background=bg + 100, noise=1.0, camera=CAM)
    cx, cy = crlb_xy(iso, x1, y1, sigma, sigma, flux, bg + 100)
    return b, (x1, y1, x2, y2), np.sqrt(np.mean(cx**2 + cy**2))


def oracle(b, truth, m):
    from scipy.optimize import least_squares

    x1, y1, x2, y2 = truth
    h, w = b.shape
    out = np.empty((m, 2))
    for i in range(m):

        def res(p, d=b.data[i]):
            f = spot_fraction([p[1], p[4]], [p[2], p[5]], [p[6]] * 2, [p[7]] * 2, (h, w))
            return (p[0] * f[0] + p[3] * f[1] + p[8] - d).ravel()

        r = least_squares(
            res, [5000, x1[i], y1[i], 5000, x2[i], y2[i], 1.2, 1.2, 110.0], method="lm"
        )
        out[i] = r.x[1:3]
    return out


def rms(dx, dy):
    return float(np.sqrt(np.nanmean(dx**2 + dy**2)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--oracle", type=int, default=500, help="cutouts for the scipy oracle")
    args = ap.parse_args(argv)
    n = args.n
    md = ["## Blended pairs (σ 1.2 px, 5000 e⁻): spot-1 RMS / isolated-spot CRLB", ""]
    md += ["| separation | fit | RMS/CRLB | failed |", "|---|---|---|---|"]
    for sep in (4.0, 5.0):
        b, t, crl = pairs(n, sep, seed=int(sep))
        for name, kw in (
            ("gf", {}),
            ("gf", {"weights": "camera"}),
            ("mle", {}),
            ("gf", {"joint": False}),
            ("mle", {"joint": False}),
        ):
            o = run(name, b, **kw)
            lab = name + (" " + " ".join(f"{k}={v}" for k, v in kw.items()) if kw else " (joint)")
            r = rms(o["x"] - t[0], o["y"] - t[1]) / crl
            md.append(f"| {sep:g} px | {lab} | {r:.3f} | {np.isnan(o['x']).mean():.3f} |")
        m = min(args.oracle, n)
        oo = oracle(b, t, m)
        o = run("gf", b.take(np.arange(m)))
        md.append(
            f"| {sep:g} px | scipy joint least squares (oracle, {m} cutouts) | "
            f"{rms(oo[:, 0] - t[0][:m], oo[:, 1] - t[1][:m]) / crl:.3f} | 0 |"
        )
        md.append(
            f"| {sep:g} px | gf (joint) on the oracle's cutouts | "
            f"{rms(o['x'] - t[0][:m], o['y'] - t[1][:m]) / crl:.3f} | |"
        )
    md += [
        "",
        "## 3 % hot/dead pixels, masked: RMS / CRLB with the same mask (σ 1.2, 5000 e⁻, 9x9)",
        "",
    ]
    md += ["| fit | clean | 3 % masked |", "|---|---|---|"]
    b, tr = simulate_batch(n, (9, 9), sigma=1.2, flux=5000, background=10.0, camera=CAM, seed=3)
    rng = np.random.default_rng(5)
    bad = rng.random(b.data.shape) < 0.03
    bb = b.take(np.arange(n))
    bb.data = np.where(bad, np.where(rng.random(bad.shape) < 0.5, 0.0, 65535.0), b.data)
    bb.mask = b.mask & ~bad
    for name in ("gf", "mle"):
        row = []
        for batch in (b, bb):
            cx, cy = crlb_xy(batch, tr.x, tr.y, 1.2, 1.2, 5000.0, 110.0)
            o = run(name, batch)
            row.append(rms(o["x"] - tr.x, o["y"] - tr.y) / np.sqrt(np.mean(cx**2 + cy**2)))
        md.append(f"| {name} | {row[0]:.3f} | {row[1]:.3f} |")
    md += ["", "## Rotated spots (σ 2.0/1.2 px, θ 30°, 15x15): shape errors and RMS / CRLB", ""]
    md += [
        "| flux (e⁻) | fit | a − 2.0 (%) | b − 1.2 (%) | θ − 30° | RMS_x/CRLB | RMS_y/CRLB |",
        "|---|---|---|---|---|---|---|",
    ]
    for flux in (2e4, 1e3):
        b, tr = simulate_batch(
            n,
            (15, 15),
            sigma=2.0,
            sigma_y=1.2,
            theta=30.0,
            flux=flux,
            background=20.0,
            camera=CAM,
            seed=7,
        )
        for name, kw in (("gf", {}), ("gf", {"weights": "camera"}), ("mle", {})):
            o = add_crlb(b, run(name, b, shape="elliptical", **kw))
            lab = f"{name} shape=elliptical" + (" weights=camera" if kw else "")
            rx = np.sqrt(np.nanmean((o["x"] - tr.x) ** 2) / np.nanmean(o["crlb_x"] ** 2))
            ry = np.sqrt(np.nanmean((o["y"] - tr.y) ** 2) / np.nanmean(o["crlb_y"] ** 2))
            md.append(
                f"| {flux:g} | {lab} | {100 * (np.nanmean(o['a']) / 2 - 1):+.2f} | "
                f"{100 * (np.nanmean(o['b']) / 1.2 - 1):+.2f} | {np.nanmean(o['theta']) - 30:+.2f} | "
                f"{rx:.3f} | {ry:.3f} |"
            )
        o = add_crlb(b, run("mle", b))
        rx = np.sqrt(np.nanmean((o["x"] - tr.x) ** 2) / np.nanmean(o["crlb_x"] ** 2))
        md.append(f"| {flux:g} | mle shape=axes (wrong model) | | | | {rx:.3f} | |")
    text = "\n".join(md) + "\n"
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "joint_elliptical.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
