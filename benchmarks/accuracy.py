"""Monte Carlo accuracy of the Gaussian family against truth and the CRLB.

Part 1 reproduces paper 003's four sweeps (§3.3, Figs. 4-7) for
``cg, wcg, ga, gf, fgf, mle``: error vs position in the pixel, Gaussian
radius, noise level and brightness. Paper settings: point-sampled Gaussian
(eq. 22), brightness as a fraction of a 12-bit full scale (4095 ADU), Gaussian
noise as a fraction of full scale; ``gf``/``mle`` use ``model=point`` to match.
The paper's purely Gaussian noise is simulated as a camera of very high gain
(1e5 e⁻/ADU, so shot noise is negligible) with read noise ``σ_g``; the camera
model given to ``mle`` and the CRLB adds the 1/12 ADU² quantisation variance.

Part 2 is the CRLB table on pixel-integrated spots (the default model):
Gaussian noise, Poisson + read noise, the photon-noise regime (bright spot,
no background: unweighted LS ≈ 4/3 x MLE) and undersampled σ = 0.3 spots.

Run ``python benchmarks/accuracy.py [--quick] [--n N]``; writes (``--quick``: ``accuracy_quick*``)
``benchmarks/results/accuracy_*.csv``, ``accuracy_sweeps.png``,
``accuracy.md`` and prints the markdown tables.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spotcli.batch import Camera  # noqa: E402
from spotcli.centroid import run  # noqa: E402
from spotcli.crlb import crlb_xy  # noqa: E402
from spotcli.flags import Flag  # noqa: E402
from spotcli.simulate import simulate_batch  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
FS = 4095.0  # 12-bit full scale (ADU)
G = 1e5  # e-/ADU: "Gaussian noise only" camera
#: label -> (method, params); fgf(snr=noise) is the alternative reading of eq. 20,
#: fgf(fallback=false) the pure paper behaviour (no fixed-sigma refit)
PAPER_METHODS = {
    "cg": ("cg", {}),
    "wcg": ("wcg", {}),
    "ga": ("ga", {}),
    "gf": ("gf", {"model": "point"}),
    "fgf": ("fgf", {}),
    "fgf(snr=noise)": ("fgf", {"snr": "noise"}),
    "fgf(fallback=false)": ("fgf", {"fallback": False}),
    "mle": ("mle", {"model": "point"}),
}


def paper_batch(n, seed, *, sigma, bright=0.7, noise=0.001, x=None, y=None, shape=(11, 11)):
    """Paper 003 §3.1 spots: peak ``bright`` x full scale, noise ``noise`` x full scale."""
    rng = np.random.default_rng(seed)
    sigma = np.broadcast_to(np.asarray(sigma, float), (n,)).copy()
    h, w = shape
    if x is None:
        x = (w - 1) / 2 + rng.uniform(-0.5, 0.5, n)
    if y is None:
        y = (h - 1) / 2 + rng.uniform(-0.5, 0.5, n)
    flux_adu = bright * FS * 2 * np.pi * sigma**2
    rn_e = noise * FS * G
    cam = Camera(gain=G, read_noise=rn_e)
    b, t = simulate_batch(
        n,
        shape,
        sigma=sigma,
        flux=flux_adu * G,
        camera=cam,
        bit_depth=12,
        sampling="point",
        x=x,
        y=y,
        rng=rng,
    )
    # analysis camera: read noise plus the 1/12 ADU^2 quantisation variance
    b.camera = Camera(gain=G, read_noise=float(np.sqrt(rn_e**2 + G**2 / 12)))
    b.noise = np.full(n, np.sqrt((noise * FS) ** 2 + 1 / 12))
    cx, cy = crlb_xy(b, t.x, t.y, t.sigma_x, t.sigma_y, flux_adu, 0.0, sampling="point")
    return b, t, cx, cy


def score(o, t, cx, cy):
    ex, ey = o["x"] - t.x, o["y"] - t.y
    good = np.isfinite(ex)
    rms = np.sqrt(np.mean(np.r_[ex[good], ey[good]] ** 2)) if good.any() else np.nan
    crlb = np.sqrt(np.nanmean(np.r_[cx, cy] ** 2))
    return {
        "mean_err": float(np.mean(np.hypot(ex[good], ey[good]))) if good.any() else np.nan,
        "rms_axis": float(rms),
        "crlb": float(crlb),
        "ratio": float(rms / crlb),
        "ratio_se": float(rms / crlb / np.sqrt(4 * max(good.sum(), 1))),
        "failed": float(1 - good.mean()),
        "sigma_fixed": float(np.mean((o["flag"] & Flag.SIGMA_COLLAPSE) > 0)),
    }


def sweeps(n, quick):
    k = 5 if quick else 11
    rows = []
    # 1. position within the pixel (Fig. 4): x from 5 to 6, y = 5.5, sigma = 0.5
    for xv in np.linspace(5.0, 6.0, k):
        b, t, cx, cy = paper_batch(n, 1, sigma=0.5, x=np.full(n, xv), y=np.full(n, 5.5))
        rows += [
            ("position", xv, m, score(run(mm, b, **kw), t, cx, cy))
            for m, (mm, kw) in PAPER_METHODS.items()
        ]
    # 2. Gaussian radius 0.5-2 (Fig. 5)
    for s in np.linspace(0.5, 2.0, 4 if quick else 16):
        b, t, cx, cy = paper_batch(n, 2, sigma=s, shape=(15, 15))
        rows += [
            ("radius", s, m, score(run(mm, b, **kw), t, cx, cy))
            for m, (mm, kw) in PAPER_METHODS.items()
        ]
    # 3. noise level 0-0.03 (Fig. 6), radius uniform in [0.5, 1.2]
    for nz in np.linspace(0.0, 0.03, 4 if quick else 11):
        rng = np.random.default_rng(3)
        b, t, cx, cy = paper_batch(n, 3, sigma=rng.uniform(0.5, 1.2, n), noise=nz)
        rows += [
            ("noise", nz, m, score(run(mm, b, **kw), t, cx, cy))
            for m, (mm, kw) in PAPER_METHODS.items()
        ]
    # 4. brightness 0.15-2 of saturation (Fig. 7), sigma 0.7
    for br in np.linspace(0.15, 2.0, 4 if quick else 12):
        b, t, cx, cy = paper_batch(n, 4, sigma=0.7, bright=br)
        rows += [
            ("brightness", br, m, score(run(mm, b, **kw), t, cx, cy))
            for m, (mm, kw) in PAPER_METHODS.items()
        ]
    return rows


def crlb_table(n):
    """(regime, method label, score) on pixel-integrated spots."""
    out = []

    def case(regime, shape, sigma, flux, bg, cam, shot=True, methods=(), known=False, seed=0):
        b, t = simulate_batch(
            n, shape, sigma=sigma, flux=flux, background=bg, camera=cam, shot_noise=shot, seed=seed
        )
        rn = None if shot else cam.read_noise
        cx, cy = crlb_xy(
            b,
            t.x,
            t.y,
            sigma,
            sigma,
            flux / cam.gain,
            bg / cam.gain + cam.offset,
            shot_noise=shot,
            read_noise=rn,
            fit_sigma=not known,
        )
        for label, m, kw in methods:
            t0 = time.perf_counter()
            o = run(m, b, **kw)
            s = score(o, t, cx, cy)
            s["time"] = time.perf_counter() - t0
            out.append((regime, label, s))

    std = [
        ("cg", "cg", {}),
        ("wcg", "wcg", {}),
        ("ga", "ga", {}),
        ("gf", "gf", {}),
        ("fgf", "fgf", {}),
        ("fgf(snr=noise)", "fgf", {"snr": "noise"}),
        ("fgf(fallback=false)", "fgf", {"fallback": False}),
        ("mle", "mle", {}),
    ]
    for s in (0.5, 1.0, 2.0):
        shape = (15, 15) if s >= 2 else (11, 11)
        # Gaussian noise: 10 ADU read noise on a camera of negligible shot noise
        case(
            f"Gaussian noise σ={s}",
            shape,
            s,
            5000.0 * G,
            0.0,
            Camera(gain=G, read_noise=10 * G),
            methods=std,
            seed=10,
        )
        case(
            f"Poisson+read σ={s}",
            shape,
            s,
            2000.0,
            10.0,
            Camera(gain=1.0, read_noise=2.0),
            methods=std,
            seed=11,
        )
    case(
        "photon regime σ=1 (F=2e4, b=0)",
        (11, 11),
        1.0,
        2e4,
        0.0,
        Camera(),
        methods=[
            ("gf (unweighted LS)", "gf", {}),
            ("gf weights=camera", "gf", {"weights": "camera"}),
            ("mle", "mle", {}),
        ],
        seed=12,
    )
    case(
        "undersampled σ=0.3, free σ",
        (7, 7),
        0.3,
        3000.0,
        5.0,
        Camera(gain=1.0, read_noise=1.0),
        methods=[("gf", "gf", {}), ("mle", "mle", {}), ("cg", "cg", {})],
        seed=13,
    )
    case(
        "undersampled σ=0.3, σ known",
        (7, 7),
        0.3,
        3000.0,
        5.0,
        Camera(gain=1.0, read_noise=1.0),
        known=True,
        methods=[("gf sigma=0.3", "gf", {"sigma": 0.3}), ("mle sigma=0.3", "mle", {"sigma": 0.3})],
        seed=14,
    )
    return out


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    titles = {
        "position": "x position (px), σ=0.5 (paper 003 Fig. 4)",
        "radius": "Gaussian radius σ (px) (Fig. 5)",
        "noise": "noise σ_g / full scale (Fig. 6)",
        "brightness": "brightness / saturation (Fig. 7)",
    }
    for ax, sweep in zip(axes.ravel(), titles, strict=True):
        for m in PAPER_METHODS:
            pts = [(v, s["mean_err"]) for sw, v, mm, s in rows if sw == sweep and mm == m]
            v, e = np.array(pts).T
            ax.plot(v, e, marker="o", ms=3, label=m)
        pts = [
            (v, s["crlb"] * np.sqrt(np.pi / 2))
            for sw, v, mm, s in rows
            if sw == sweep and mm == "gf"
        ]
        v, e = np.array(pts).T
        ax.plot(v, e, "k--", lw=1, label="CRLB (as mean radial error)")
        ax.set_yscale("log")
        ax.set_xlabel(titles[sweep])
        ax.set_ylabel("mean centroid error (px)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sweep_table(rows, sweep, vals, cell):
    """Markdown rows: one per method, one ``cell(stats)`` per sweep value."""
    out = [
        "| method | " + " | ".join(f"{v:.3g}" for v in vals) + " |",
        "|---|" + "---|" * len(vals),
    ]
    for m in PAPER_METHODS:
        d = {v: s for sw, v, mm, s in rows if sw == sweep and mm == m}
        out.append(f"| {m} | " + " | ".join(cell(d[v]) for v in vals) + " |")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small run (CI / smoke test)")
    ap.add_argument("--n", type=int, default=None, help="spots per point (default 2000, quick 300)")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    n = args.n or (300 if args.quick else 2000)
    prefix = "accuracy_quick" if args.quick else "accuracy"  # --quick never overwrites the full run
    RESULTS.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run("gf", simulate_batch(4, (7, 7), seed=0)[0])  # compile the kernels outside the timings

    rows = sweeps(n, args.quick)
    with open(RESULTS / f"{prefix}_sweeps.csv", "w") as f:
        f.write("sweep,value,method,mean_err,rms_axis,crlb,ratio,failed,sigma_fixed\n")
        for sw, v, m, s in rows:
            f.write(
                f"{sw},{v:.5g},{m},{s['mean_err']:.6g},{s['rms_axis']:.6g},{s['crlb']:.6g},"
                f"{s['ratio']:.4f},{s['failed']:.4f},{s['sigma_fixed']:.4f}\n"
            )
    if not args.no_plot:
        plot(rows, RESULTS / f"{prefix}_sweeps.png")

    md = [
        f"## Paper 003 sweeps: RMS error / CRLB ({n} spots per point; point-sampled, "
        "gf/mle model=point)\n"
    ]
    for sweep in ("position", "radius", "noise", "brightness"):
        vals = sorted({v for sw, v, _, _ in rows if sw == sweep})
        md.append(f"\n**{sweep}**\n")
        md += _sweep_table(
            rows, sweep, vals, lambda s: f"{s['ratio']:.2f}" + ("*" if s["failed"] > 0.01 else "")
        )
        md.append("\n(* = more than 1 % of spots failed, ratio over the rest)")
        if sweep == "noise":
            md.append("\nfailed / sigma fixed (Flag.SIGMA_COLLAPSE) spots, %:\n")
            md += _sweep_table(
                rows,
                sweep,
                vals,
                lambda s: f"{100 * s['failed']:.1f} / {100 * s['sigma_fixed']:.1f}",
            )

    table = crlb_table(n)
    with open(RESULTS / f"{prefix}_crlb.csv", "w") as f:
        f.write("regime,method,rms_axis,crlb,ratio,ratio_se,failed,sigma_fixed,spots_per_s\n")
        for reg, lab, s in table:
            f.write(
                f"{reg},{lab},{s['rms_axis']:.6g},{s['crlb']:.6g},{s['ratio']:.4f},"
                f"{s['ratio_se']:.4f},{s['failed']:.4f},{s['sigma_fixed']:.4f},"
                f"{n / s['time']:.0f}\n"
            )
    md.append(
        f"\n## RMS error / CRLB, pixel-integrated spots ({n} spots per regime; "
        "± = 1σ statistical error of the ratio)\n"
    )
    md.append("| regime | method | RMS (px) | CRLB (px) | RMS/CRLB | failed | σ fixed |")
    md.append("|---|---|---|---|---|---|---|")
    for reg, lab, s in table:
        md.append(
            f"| {reg} | {lab} | {s['rms_axis']:.4f} | {s['crlb']:.4f} | "
            f"{s['ratio']:.3f} ± {s['ratio_se']:.3f} | {100 * s['failed']:.1f} % | "
            f"{100 * s['sigma_fixed']:.1f} % |"
        )
    photon = {lab: s for reg, lab, s in table if reg.startswith("photon")}
    ls, ml = photon["gf (unweighted LS)"], photon["mle"]
    md.append(
        f"\nPhoton-noise regime: unweighted LS / MLE = "
        f"{ls['rms_axis'] / ml['rms_axis']:.3f} (theory 4/3 = 1.333, Mortensen 2010)."
    )
    text = "\n".join(md) + "\n"
    (RESULTS / f"{prefix}.md").write_text(text)
    print(text)
    print(f"[{time.perf_counter() - t0:.0f} s]")


if __name__ == "__main__":
    main()
