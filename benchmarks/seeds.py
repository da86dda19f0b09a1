"""Reproduce the seed papers' tables and figures for ``tc``, ``eiwa`` and ``wlc``.

    python benchmarks/seeds.py            # full run (>= 2000 trials per point, 500 frames)
    python benchmarks/seeds.py --quick    # small version (a minute or so)
    python benchmarks/seeds.py --only 000,002

Writes ``benchmarks/results/seeds_*.csv`` and ``seeds_*.png`` (``seeds_quick_*``
with ``--quick``, so a quick run never overwrites the full results) and prints each
paper's numbers beside ours. Every simulation choice the papers leave open is
listed in ``docs/seeds.md``; the constants below are where they are set.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spotcli.batch import Camera, from_cutouts  # noqa: E402
from spotcli.centroid import methods, run  # noqa: E402
from spotcli.centroid.template import calibrate as tc_calibrate  # noqa: E402
from spotcli.centroid.wlc import wlc_frame  # noqa: E402
from spotcli.flags import Flag  # noqa: E402
from spotcli.simulate import render_frame, simulate_batch, spot_fraction  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
PREFIX = "seeds"  #: output name prefix; ``--quick`` writes ``seeds_quick_*`` instead


# ----------------------------------------------------------------------------- helpers
def write_csv(name: str, rows: list[dict]) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.csv"
    with path.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return path


def table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n## {title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for r in rows:
        cells = [f"{c:.4f}" if isinstance(c, float) else str(c) for c in r]
        print("| " + " | ".join(cells) + " |")


def plt_or_none():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        return plt
    except ImportError:  # pragma: no cover
        print("matplotlib missing: PNGs skipped")
        return None


# ----------------------------------------------------------------------------- paper 000
P0_SIZE = 51  # image size (px), §III-A
P0_SIGMA = 1.25  # Gaussian radius (px)
P0_I0 = 255.0  # peak of eq. 1 (gray levels)
P0_CUT = 7  # spot cutout for tc and gf (px)
P0_N = 20  # tc subdivision
PAPER_T1 = {  # Table I: mean, std of the eq.-12 error (px)
    "cgt": (0.0025, 0.0014),
    "fcg": (0.0049, 0.0028),
    "gf": (0.0016, 0.0013),
    "tc": (0.0017, 0.0011),
}


def p0_images(n, noise, sp, rng, x=None, y=None):
    """51×51 gray images: pixel-integrated Gaussian of peak I0 (eq. 1-7), zero-mean
    Gaussian noise of std ``noise``, rounded to integer gray levels (not clipped),
    then salt (255) and pepper (0) at density ``sp``. Centres uniform over the
    central pixel (paper: 25.5 … 26.5 in 1-based coordinates)."""
    c = (P0_SIZE - 1) / 2
    x = c + rng.uniform(-0.5, 0.5, n) if x is None else np.asarray(x, dtype=np.float64)
    y = c + rng.uniform(-0.5, 0.5, n) if y is None else np.asarray(y, dtype=np.float64)
    flux = 2 * np.pi * P0_SIGMA**2 * P0_I0
    img = flux * spot_fraction(x, y, P0_SIGMA, P0_SIGMA, (P0_SIZE, P0_SIZE))
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    img = np.round(img)
    if sp > 0:
        hit = rng.random(img.shape) < sp
        img[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0.0, 255.0)
    return img, x, y


def p0_cutouts(img, size=P0_CUT):
    """Spot extraction for tc/gf: ``size``² cutout centred on the maximum of the
    3×3 box sum (the rule ``tc`` uses inside a cutout; a lone salt pixel of 255
    does not beat the ~1500 of a spot's 3×3 core)."""
    n, h, w = img.shape
    p = np.pad(img, ((0, 0), (1, 1), (1, 1)))
    f = sum(p[:, r : r + h, c : c + w] for r in range(3) for c in range(3))
    k = f.reshape(n, -1).argmax(axis=1)
    py, px = np.divmod(k, w)
    half = size // 2
    px = np.clip(px, half, w - 1 - half)
    py = np.clip(py, half, h - 1 - half)
    rr = py[:, None] + np.arange(-half, half + 1)[None, :]
    cc = px[:, None] + np.arange(-half, half + 1)[None, :]
    cut = img[np.arange(n)[:, None, None], rr[:, :, None], cc[:, None, :]]
    return cut, px - half, py - half


def p0_run(n, noise, sp, sigma_tc, rng, chunk=500, fine=False):
    """Errors (eq. 12) of cgt, fcg, gf, tc, tc+parabola for one noise setting."""
    errs = {k: [] for k in ("cgt", "fcg", "gf", "tc", "tc_refine", "tc_flagged", "tc_N100")}
    have_gf = "gf" in methods()
    for i in range(0, n, chunk):
        m = min(chunk, n - i)
        img, x, y = p0_images(m, noise, sp, rng)
        full = from_cutouts(img, background=0.0, noise=noise, camera=Camera())
        for name in ("cgt", "fcg"):
            o = run(name, full)
            errs[name].append(np.hypot(o["x"] - x, o["y"] - y))
        cut, cx0, cy0 = p0_cutouts(img)
        b = from_cutouts(cut, x0=cx0, y0=cy0, background=0.0, noise=noise, camera=Camera())
        if have_gf:
            o = run("gf", b)
            errs["gf"].append(np.hypot(o["x"] - x, o["y"] - y))
        o = run("tc", b, sigma=sigma_tc, N=P0_N, check=False)
        errs["tc"].append(np.hypot(o["x"] - x, o["y"] - y))
        o = run("tc", b, sigma=sigma_tc, N=P0_N, check=False, refine=True)
        errs["tc_refine"].append(np.hypot(o["x"] - x, o["y"] - y))
        o = run("tc", b, sigma=sigma_tc, N=P0_N, check=True)
        errs["tc_flagged"].append(((o["flag"] & Flag.FAILED) != 0).astype(float))
        if fine:
            o = run("tc", b, sigma=sigma_tc, N=100, check=False)
            errs["tc_N100"].append(np.hypot(o["x"] - x, o["y"] - y))
    return {k: np.concatenate(v) for k, v in errs.items() if v}


def paper000(trials: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    # sigma_mean: Gaussian fits of "collimator" spots = ideal spots (paper §II-B)
    img, _, _ = p0_images(64, 0.0, 0.0, rng)
    cut, cx0, cy0 = p0_cutouts(img)
    sigma_tc = tc_calibrate(from_cutouts(cut, background=0.0, noise=0.0))["sigma"]
    print(f"\n[000] tc template sigma (calibrated, point-sampled fit): {sigma_tc:.4f} px")
    t0 = time.perf_counter()
    res = {}
    rows = []
    settings = [("table1", 0.0, 0.0)]
    settings += [("fig6", s, 0.0) for s in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)]
    settings += [("fig8", 3.0, p) for p in (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03)]
    for tag, noise, sp in settings:
        e = p0_run(trials, noise, sp, sigma_tc, rng, fine=tag == "table1")
        res[(tag, noise, sp)] = e
        for k, v in e.items():
            if k == "tc_flagged":
                continue
            rows.append(
                {
                    "experiment": tag,
                    "noise_std": noise,
                    "salt_pepper": sp,
                    "method": k,
                    "mean_err": float(np.nanmean(v)),
                    "std_err": float(np.nanstd(v)),
                    "median_err": float(np.nanmedian(v)),
                    "failed": int(np.sum(~np.isfinite(v))),
                    "tc_check_flagged": float(np.mean(e["tc_flagged"])) if k == "tc" else "",
                    "trials": trials,
                }
            )
    write_csv(PREFIX + "_000", rows)
    e = res[("table1", 0.0, 0.0)]
    body = []
    for k in ("cgt", "fcg", "gf", "tc", "tc_refine", "tc_N100"):
        if k not in e:
            continue
        pm, ps = PAPER_T1.get(k, ("", ""))
        body.append([k, pm, float(np.nanmean(e[k])), ps, float(np.nanstd(e[k]))])
    # the paper's 144 = 12 × 12 positions (its Table IV): 25.5 … 26.5 in steps of 1/11
    # (1-based); with N = 22 every position lies on the template grid
    g = (P0_SIZE - 1) / 2 - 0.5 + np.arange(12) / 11
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    img, _, _ = p0_images(gx.size, 0.0, 0.0, rng, x=gx, y=gy)
    cut, cx0, cy0 = p0_cutouts(img)
    bg = from_cutouts(cut, x0=cx0, y0=cy0, background=0.0, noise=0.0)
    grid_rows = {}
    for label, name, kw in (
        ("cgt", "cgt", {}),
        ("gf", "gf", {}),
        ("tc N=22", "tc", {"sigma": sigma_tc, "N": 22, "check": False}),
        ("tc N=22 + parabola", "tc", {"sigma": sigma_tc, "N": 22, "check": False, "refine": True}),
    ):
        if name not in methods():
            continue
        src = from_cutouts(img, background=0.0, noise=0.0) if name == "cgt" else bg
        o = run(name, src, **kw)
        err = np.hypot(o["x"] - gx, o["y"] - gy)
        grid_rows[label] = err
        body.append(
            [
                f"{label} (144 grid positions)",
                PAPER_T1.get(label.split()[0], ("",))[0],
                float(np.nanmean(err)),
                PAPER_T1.get(label.split()[0], ("", ""))[1],
                float(np.nanstd(err)),
            ]
        )
        rows.append(
            {
                "experiment": "table1_grid144",
                "noise_std": 0.0,
                "salt_pepper": 0.0,
                "method": label,
                "mean_err": float(np.nanmean(err)),
                "std_err": float(np.nanstd(err)),
                "median_err": float(np.nanmedian(err)),
                "failed": int(np.sum(~np.isfinite(err))),
                "tc_check_flagged": "",
                "trials": gx.size,
            }
        )
    write_csv(PREFIX + "_000", rows)
    table(
        f"Paper 000 Table I (ideal spot, {trials} trials)",
        ["method", "paper mean", "ours mean", "paper std", "ours std"],
        body,
    )
    for fig, key, vals in (
        ("Fig. 6 (Gaussian noise std)", "fig6", (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)),
        (
            "Fig. 8 (salt & pepper density, noise std 3)",
            "fig8",
            (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03),
        ),
    ):
        body = []
        for v in vals:
            e = res[(key, v, 0.0)] if key == "fig6" else res[(key, 3.0, v)]
            body.append(
                [v]
                + [
                    f"{np.nanmean(e[k]):.4f} ± {np.nanstd(e[k]):.4f}"
                    for k in ("cgt", "fcg", "gf", "tc", "tc_refine")
                    if k in e
                ]
                + [f"{np.mean(e['tc_flagged']):.3f}"]
            )
        table(
            f"Paper 000 {fig}: mean ± std of the error (px); paper: plot only",
            ["level", "cgt", "fcg", "gf", "tc", "tc+parabola", "tc check flags"],
            body,
        )
    print(f"[000] {time.perf_counter() - t0:.1f} s")
    plt = plt_or_none()
    if plt:
        fig, ax = plt.subplots(2, 2, figsize=(10, 7), sharex="col")
        for col, (key, vals, lab) in enumerate(
            (
                ("fig6", (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0), "background noise std"),
                ("fig8", (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03), "salt & pepper density"),
            )
        ):
            for k in ("cgt", "fcg", "gf", "tc", "tc_refine"):
                es = [res[(key, v, 0.0)] if key == "fig6" else res[(key, 3.0, v)] for v in vals]
                if k not in es[0]:
                    continue
                ax[0, col].plot(vals, [np.nanmean(e[k]) for e in es], "o-", label=k)
                ax[1, col].plot(vals, [np.nanstd(e[k]) for e in es], "o-", label=k)
            ax[0, col].set_title(f"paper 000 {'Fig. 6' if col == 0 else 'Fig. 8'} (ours)")
            ax[0, col].set_ylabel("mean error (px)")
            ax[1, col].set_ylabel("std of error (px)")
            ax[1, col].set_xlabel(lab)
            for a in ax[:, col]:
                a.set_yscale("log")
                a.grid(alpha=0.3)
            ax[0, col].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(OUT / f"{PREFIX}_000.png", dpi=110)
        plt.close(fig)
    return res


# ----------------------------------------------------------------------------- paper 001
P1_SIGMA = 0.3  # Gaussian radius (px)
P1_FLUX = 2000.0  # total energy (LSB = e⁻, gain 1)
P1_READ = 1.0  # 1 LSB Gaussian noise
P1_SIZE = 9  # cutout (px)
P1_T = 6.0  # threshold of the comparison algorithm
PAPER_P1 = {
    "rms_thr": 0.0142,
    "rms_eiwa": 0.0094,
    "t_eiwa": 7.5,
    "t_iwcog": 30.1,
    "it_eiwa": 6,
    "it_iwcog": 17,
}


def p1_batches(trials, positions, rng, background=0.0):
    """One batch per sub-pixel position: x across one pixel, y a fixed random offset.
    ``background`` (e⁻ = LSB, Poisson) is 0 in the paper's setting."""
    cam = Camera(gain=1.0, read_noise=P1_READ)
    c = (P1_SIZE - 1) / 2
    out = []
    for k in range(positions):
        x = c - 0.5 + (k + 0.5) / positions
        y = c + rng.uniform(-0.5, 0.5)
        b, t = simulate_batch(
            trials,
            (P1_SIZE, P1_SIZE),
            sigma=P1_SIGMA,
            flux=P1_FLUX,
            background=background,
            camera=cam,
            x=x,
            y=y,
            rng=rng,
        )
        out.append((b, t))
    return out


def p1_metrics(est, truth):
    """Paper's 'average positioning rms': per-position RMS about the mean (random part,
    the S-curve being calibrated out, eq. 50-51), averaged over positions; plus the
    RMS about the truth (S-curve included)."""
    ex = np.array([e[0] for e in est])
    ey = np.array([e[1] for e in est])
    tx = np.array([t.x for t in truth])
    ty = np.array([t.y for t in truth])

    def rnd(a):
        return float(np.mean(np.sqrt(np.nanmean((a - np.nanmean(a, 1, keepdims=True)) ** 2, 1))))

    return {
        "rms_x": rnd(ex),
        "rms_y": rnd(ey),
        "rms_r": float(
            np.mean(
                np.sqrt(
                    np.nanmean(
                        (ex - np.nanmean(ex, 1, keepdims=True)) ** 2
                        + (ey - np.nanmean(ey, 1, keepdims=True)) ** 2,
                        1,
                    )
                )
            )
        ),
        "rms_truth_x": float(np.sqrt(np.nanmean((ex - tx) ** 2))),
        "rms_truth_y": float(np.sqrt(np.nanmean((ey - ty) ** 2))),
    }


def paper001(trials: int, positions: int = 20, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    data = p1_batches(trials, positions, rng)
    cases = [
        ("cgt T=6 (registry, T subtracted)", "cgt", {"threshold": P1_T}),
        ("threshold CG T=6 (paper: window CG)", "eiwa", {"threshold": P1_T, "max_iter": 0}),
        ("threshold CG T=3 (= eiwa default W0)", "eiwa", {"max_iter": 0}),
        ("threshold CG T=0", "eiwa", {"threshold": 0.0, "max_iter": 0}),
        ("eiwa (W0: T=6)", "eiwa", {"threshold": P1_T}),
        ("eiwa (W0: 3·noise)", "eiwa", {}),
        ("eiwa (W0: all > 0)", "eiwa", {"threshold": 0.0}),
        ("eiwa skip (W0: 3·noise)", "eiwa", {"skip": True}),
        ("eiwa skip cap 10 (W0: 3·noise)", "eiwa", {"skip": True, "max_iter": 10}),
        ("cg (whole 9×9)", "cg", {}),
        ("iwcog", "iwcog", {}),
    ]
    cases += [(f"eiwa alpha0={a}", "eiwa", {"alpha0": a}) for a in (0.002, 0.005, 0.01, 0.02)]
    rows = []
    for label, name, kw in cases:
        est, its = [], []
        for b, _ in data:
            o = run(name, b, **kw)
            est.append((o["x"], o["y"]))
            its.append(o.get("iterations", np.zeros(b.n)))
        m = p1_metrics(est, [t for _, t in data])
        rows.append({"case": label, "method": name, **m, "iterations": float(np.mean(its))})
    # timing on 1000 spots, as the paper's Table I
    b, _ = simulate_batch(
        1000,
        (P1_SIZE, P1_SIZE),
        sigma=P1_SIGMA,
        flux=P1_FLUX,
        camera=Camera(gain=1.0, read_noise=P1_READ),
        rng=rng,
    )
    tim = {}
    for key, name, kw in (
        ("cgt", "cgt", {"threshold": P1_T}),
        ("eiwa", "eiwa", {}),
        ("eiwa skip", "eiwa", {"skip": True}),
        ("iwcog", "iwcog", {}),
    ):
        run(name, b, **kw)
        best = np.inf
        for _ in range(40):  # best of 40: the machine is shared
            t0 = time.perf_counter()
            o = run(name, b, **kw)
            best = min(best, time.perf_counter() - t0)
        tim[key] = (best, float(np.mean(o.get("iterations", 0))))
    # sensitivity (not in the paper): a 2 LSB Poisson background, threshold 6 on the raw
    # values (= 4 above the background), the regime where the T = 6 window flickers
    bgdata = p1_batches(trials, positions, rng, background=2.0)
    for label, name, kw in (
        ("bg 2 LSB: threshold CG raw T=6", "eiwa", {"threshold": 4.0, "max_iter": 0}),
        ("bg 2 LSB: eiwa (W0: raw T=6)", "eiwa", {"threshold": 4.0}),
        ("bg 2 LSB: eiwa (W0: 3·noise)", "eiwa", {}),
        ("bg 2 LSB: threshold CG 3·noise", "eiwa", {"max_iter": 0}),
    ):
        est, its = [], []
        for b, _ in bgdata:
            o = run(name, b, **kw)
            est.append((o["x"], o["y"]))
            its.append(o["iterations"])
        m = p1_metrics(est, [t for _, t in bgdata])
        rows.append({"case": label, "method": name, **m, "iterations": float(np.mean(its))})
    write_csv(PREFIX + "_001", rows)
    write_csv(
        PREFIX + "_001_timing",
        [
            {
                "method": k,
                "ms_per_1000": v[0] * 1e3,
                "iterations": v[1],
                "ratio_to_cgt": v[0] / tim["cgt"][0],
            }
            for k, v in tim.items()
        ],
    )
    table(
        f"Paper 001 §III-C (σ=0.3, 2000 LSB, Poisson + 1 LSB; {positions} positions × {trials})",
        ["case", "RMS x (px)", "RMS y", "RMS 2-D", "RMS vs truth x (S-curve incl.)", "iterations"],
        [
            [
                r["case"],
                r["rms_x"],
                r["rms_y"],
                r["rms_r"],
                r["rms_truth_x"],
                f"{r['iterations']:.2f}",
            ]
            for r in rows
        ],
    )
    thr = next(r for r in rows if r["case"].startswith("threshold CG"))["rms_x"]
    eiw = next(r for r in rows if r["case"] == "eiwa (W0: 3·noise)")["rms_x"]
    table(
        "Paper 001 side by side",
        ["quantity", "paper", "ours"],
        [
            ["threshold algorithm RMS (px)", PAPER_P1["rms_thr"], thr],
            ["EIWA RMS (px)", PAPER_P1["rms_eiwa"], eiw],
            ["improvement", "33.9%", f"{100 * (thr - eiw) / thr:.1f}%"],
            ["time eiwa / cgt", PAPER_P1["t_eiwa"], tim["eiwa"][0] / tim["cgt"][0]],
            ["time eiwa skip / cgt", "-", tim["eiwa skip"][0] / tim["cgt"][0]],
            ["time iwcog / cgt", PAPER_P1["t_iwcog"], tim["iwcog"][0] / tim["cgt"][0]],
            ["iterations eiwa", PAPER_P1["it_eiwa"], f"{tim['eiwa'][1]:.2f}"],
            ["iterations eiwa skip", "-", f"{tim['eiwa skip'][1]:.2f}"],
            ["iterations iwcog", PAPER_P1["it_iwcog"], f"{tim['iwcog'][1]:.2f}"],
            [
                "ms per 1000 spots cgt/eiwa/iwcog",
                "11.7/87.4/352.3 (MATLAB)",
                "/".join(f"{tim[k][0] * 1e3:.2f}" for k in ("cgt", "eiwa", "iwcog")),
            ],
        ],
    )
    plt = plt_or_none()
    if plt:
        fig, ax = plt.subplots(figsize=(7, 4))
        for label, name, kw in cases[:2] + cases[4:6] + cases[7:8] + cases[10:11]:
            per = []
            for b, _t in data:
                o = run(name, b, **kw)
                per.append(np.nanstd(o["x"]))
            xs = [t.x[0] - (P1_SIZE - 1) / 2 for _, t in data]
            ax.plot(xs, per, "o-", label=label, ms=3)
        ax.set_xlabel("sub-pixel x position (px from pixel centre)")
        ax.set_ylabel("RMS of x about its mean (px)")
        ax.set_title("paper 001 Fig. 9(c) analogue (ours)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / f"{PREFIX}_001.png", dpi=110)
        plt.close(fig)
    return {"rows": rows, "timing": tim}


# ----------------------------------------------------------------------------- paper 002
P2_SHAPE = (512, 640)  # rows, columns
P2_MU = 1.5e5  # dark electrons per pixel (SH640 @ 25 °C)
P2_SD = 4.5e3  # dark noise (e⁻)
P2_SIGMA = 3.0  # spot Gaussian sigma: FWHM ≈ 7 px, gives the paper's 15 × 15 window
P2_NS_100PW = (
    3.8e8  # photoelectrons at 100 pW: eq. 6 → Δ ≈ 0.99 Δx0 full frame, 0.164 px max in 15×15
)
P2_X0, P2_Y0 = 121.8, 250.3
PAPER_P2 = {
    "rms_trad": 0.0437,
    "rms_wlc": 0.0032,
    "delta_full": 0.99,
    "delta_max_win": 0.055,
    "rms_theory": 0.0016,
}


def p2_frame(ns, rng, x0=P2_X0, y0=P2_Y0):
    """One frame: dark N(μ, σ²) per pixel (paper §2) + Poisson photoelectrons of the spot."""
    h, w = P2_SHAPE
    img = rng.normal(P2_MU, P2_SD, P2_SHAPE)
    r0, c0 = int(y0) - 20, int(x0) - 20
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r0 + 41, h), min(c0 + 41, w)
    spot = render_frame((r1 - r0, c1 - c0), [x0 - c0], [y0 - r0], [P2_SIGMA], [P2_SIGMA], [ns])
    img[r0:r1, c0:c1] += rng.poisson(spot)
    return img


def p2_model(ns, hh):
    """Noise-free expectation and white-noise RMS (fixed window) of the x centroid:
    ``{"full"|"raw"|"sub": (offset vs x0, rms)}``; includes the window truncation
    that eq. 6 leaves out."""
    h, w = P2_SHAPE
    S = render_frame(P2_SHAPE, [P2_X0], [P2_Y0], [P2_SIGMA], [P2_SIGMA], [ns])
    xx = np.broadcast_to(np.arange(w, dtype=np.float64), P2_SHAPE)
    out = {}
    cx, cy = int(np.rint(P2_X0)), int(np.rint(P2_Y0))
    win = np.zeros(P2_SHAPE, bool)
    win[cy - hh : cy + hh + 1, cx - hh : cx + hh + 1] = True
    for key, sel, mu in (
        ("full", np.ones(P2_SHAPE, bool), P2_MU),
        ("raw", win, P2_MU),
        ("sub", win, 0.0),
    ):
        wgt = (S + mu)[sel]
        ex = float((xx[sel] * wgt).sum() / wgt.sum())
        var = (P2_SD**2 + S[sel]) * (xx[sel] - ex) ** 2
        out[key] = (ex - P2_X0, float(np.sqrt(var.sum()) / wgt.sum()))
    return out


def full_cg(img):
    s = img.sum()
    return (img.sum(axis=0) @ np.arange(img.shape[1])) / s, (
        img.sum(axis=1) @ np.arange(img.shape[0])
    ) / s


def paper002(frames: int, seed: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    h, w = P2_SHAPE
    n = h * w
    rows = []
    traces = {}
    for pw in (500, 200, 100):
        ns = P2_NS_100PW * pw / 100
        xs = {k: [] for k in ("full", "wlc", "wlc_raw", "wlc_sub", "wlc3")}
        half = []
        for _ in range(frames):
            img = p2_frame(ns, rng)
            xs["full"].append(full_cg(img)[0])
            x, _, info = wlc_frame(img)
            xs["wlc"].append(x)
            half.append(info["half"])
            xs["wlc_raw"].append(wlc_frame(img, halfmax="raw")[0])
            xs["wlc_sub"].append(wlc_frame(img, subtract=True)[0])
            xs["wlc3"].append(wlc_frame(img, passes=3)[0])
        traces[pw] = xs
        frac_full = n * P2_MU / (n * P2_MU + ns)
        pred_full = P2_X0 - frac_full * (P2_X0 - (w - 1) / 2)  # eq. 6, E(x) = x0 - Δ
        hh = int(np.median(half))
        nw = (2 * hh + 1) ** 2
        frac_w = nw * P2_MU / (nw * P2_MU + ns)
        pred_w = P2_X0 - frac_w * (P2_X0 - np.rint(P2_X0))
        model = p2_model(ns, hh)
        for k, v in xs.items():
            v = np.asarray(v)
            mo, mr = model["sub" if k == "wlc_sub" else ("full" if k == "full" else "raw")]
            rows.append(
                {
                    "power_pW": pw,
                    "photoelectrons": ns,
                    "method": k,
                    "mean_x": float(np.nanmean(v)),
                    "offset_vs_truth": float(np.nanmean(v) - P2_X0),
                    "eq6_offset": float((pred_full if k == "full" else pred_w) - P2_X0)
                    if k in ("full", "wlc", "wlc_raw", "wlc3")
                    else 0.0,
                    "rms_eq21": float(np.nanstd(v)),
                    "eq19_rms": float(P2_SD * (n if k == "full" else nw) / (np.sqrt(3) * ns)),
                    "model_offset": mo,
                    "model_rms": mr,
                    "window": f"{2 * hh + 1}x{2 * hh + 1}" if k != "full" else f"{w}x{h}",
                    "failed": int(np.sum(~np.isfinite(v))),
                    "frames": frames,
                }
            )
    # eq. 6 against the domain offset Δx0 (paper Fig. 4): full-frame CG at several x0
    fig4 = []
    for x0 in (40.0, 121.8, 319.5, 480.3, 600.0):
        v = [full_cg(p2_frame(P2_NS_100PW, rng, x0=x0))[0] for _ in range(max(frames // 25, 4))]
        frac = n * P2_MU / (n * P2_MU + P2_NS_100PW)
        fig4.append(
            {
                "x0": x0,
                "dx0": x0 - (w - 1) / 2,
                "eq6_delta": frac * (x0 - (w - 1) / 2),
                "measured_delta": x0 - float(np.mean(v)),
                "rms": float(np.std(v)),
            }
        )
    # wlc's fluctuation depends on the sub-pixel position: the half-level pixel and the
    # re-centring pixel flip between frames for some positions (window jitter)
    pos = []
    per = max(frames // 10, 20)
    for _ in range(12):
        x0, y0 = 120 + rng.uniform(-0.5, 0.5), 250 + rng.uniform(-0.5, 0.5)
        v = {"background": [], "raw": [], "sub": []}
        hs = {"background": set(), "raw": set()}
        for _ in range(per):
            img = p2_frame(P2_NS_100PW, rng, x0=x0, y0=y0)
            for k in ("background", "raw"):
                x, _, info = wlc_frame(img, halfmax=k)
                v[k].append(x)
                hs[k].add(info["half"])
            v["sub"].append(wlc_frame(img, subtract=True)[0])
        pos.append(
            {
                "x0": x0,
                "y0": y0,
                "frames": per,
                **{f"rms_{k}": float(np.nanstd(a)) for k, a in v.items()},
                **{f"offset_{k}": float(np.nanmean(a) - x0) for k, a in v.items()},
                "halves_background": "/".join(map(str, sorted(hs["background"]))),
                "halves_raw": "/".join(map(str, sorted(hs["raw"]))),
            }
        )
    write_csv(PREFIX + "_002_positions", pos)
    table(
        f"Paper 002: wlc at 12 random sub-pixel positions (100 pW, {per} frames each)",
        [
            "x0",
            "y0",
            "RMS (halfmax=background)",
            "RMS (raw)",
            "RMS (subtract)",
            "offset (background)",
            "offset (subtract)",
            "half-widths bg/raw",
        ],
        [
            [
                r["x0"],
                r["y0"],
                r["rms_background"],
                r["rms_raw"],
                r["rms_sub"],
                r["offset_background"],
                r["offset_sub"],
                f"{r['halves_background']} / {r['halves_raw']}",
            ]
            for r in pos
        ]
        + [
            ["median", ""]
            + [
                float(np.median([abs(r[k]) for r in pos]))
                for k in ("rms_background", "rms_raw", "rms_sub", "offset_background", "offset_sub")
            ]
            + [""]
        ]
        + [
            [
                "mean",
                "",
                float(np.mean([r["rms_background"] for r in pos])),
                float(np.mean([r["rms_raw"] for r in pos])),
                float(np.mean([r["rms_sub"] for r in pos])),
                float(np.mean([abs(r["offset_background"]) for r in pos])),
                float(np.mean([abs(r["offset_sub"]) for r in pos])),
                "",
            ]
        ],
    )
    write_csv(PREFIX + "_002", rows)
    write_csv(PREFIX + "_002_eq6", fig4)
    table(
        f"Paper 002 (640×512, μ=1.5e5 e⁻, σ=4.5e3 e⁻, spot σ={P2_SIGMA} px, {frames} frames)",
        [
            "power",
            "method",
            "window",
            "offset x̄-x0 (px)",
            "eq. 6 offset",
            "model offset",
            "RMS eq. 21 (px)",
            "eq. 19 RMS",
            "model RMS",
        ],
        [
            [
                f"{r['power_pW']} pW",
                r["method"],
                r["window"],
                r["offset_vs_truth"],
                r["eq6_offset"],
                r["model_offset"],
                r["rms_eq21"],
                r["eq19_rms"],
                r["model_rms"],
            ]
            for r in rows
        ],
    )
    table(
        "Paper 002 eq. 6 vs measured full-frame offset (100 pW)",
        ["x0", "Δx0", "eq. 6 Δ", "measured Δ", "RMS"],
        [[r["x0"], r["dx0"], r["eq6_delta"], r["measured_delta"], r["rms"]] for r in fig4],
    )
    r100 = {r["method"]: r for r in rows if r["power_pW"] == 100}
    table(
        "Paper 002 side by side (100 pW)",
        ["quantity", "paper", "ours"],
        [
            [
                "full-frame Δ/Δx0 (eq. 6)",
                PAPER_P2["delta_full"],
                n * P2_MU / (n * P2_MU + P2_NS_100PW),
            ],
            ["full-frame CG RMS (px)", PAPER_P2["rms_trad"], r100["full"]["rms_eq21"]],
            ["wlc RMS (px)", PAPER_P2["rms_wlc"], r100["wlc"]["rms_eq21"]],
            [
                "wlc |offset| (px), paper: max 0.055",
                PAPER_P2["delta_max_win"],
                abs(r100["wlc"]["offset_vs_truth"]),
            ],
            ["wlc + subtract |offset| (px)", "-", abs(r100["wlc_sub"]["offset_vs_truth"])],
            ["eq. 19 RMS in the window (px)", PAPER_P2["rms_theory"], r100["wlc"]["eq19_rms"]],
        ],
    )
    plt = plt_or_none()
    if plt:
        fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
        tr = traces[100]
        ax[0].plot(tr["full"], lw=0.7)
        ax[0].set_title("full-frame CG, 100 pW (paper Fig. 6)")
        ax[1].plot(tr["wlc"], lw=0.7, label="wlc")
        ax[1].plot(tr["wlc_sub"], lw=0.7, label="wlc + subtract")
        ax[1].axhline(P2_X0, color="k", lw=0.5)
        ax[1].set_title("wlc, 100 pW (paper Fig. 7)")
        ax[1].legend(fontsize=7)
        for a in ax[:2]:
            a.set_xlabel("frame")
            a.set_ylabel("x (px)")
        pws = (100, 200, 500)
        for k in ("full", "wlc", "wlc_sub"):
            ax[2].plot(
                pws,
                [
                    next(r["rms_eq21"] for r in rows if r["power_pW"] == p and r["method"] == k)
                    for p in pws
                ],
                "o-",
                label=f"RMS {k}",
            )
            ax[2].plot(
                pws,
                [
                    abs(
                        next(
                            r["offset_vs_truth"]
                            for r in rows
                            if r["power_pW"] == p and r["method"] == k
                        )
                    )
                    for p in pws
                ],
                "s--",
                label=f"|offset| {k}",
            )
        ax[2].set_xscale("log")
        ax[2].set_yscale("log")
        ax[2].set_xlabel("received power (pW)")
        ax[2].set_ylabel("px")
        ax[2].legend(fontsize=6)
        ax[2].grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(OUT / f"{PREFIX}_002.png", dpi=110)
        plt.close(fig)
    return {"rows": rows, "eq6": fig4}


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small Monte Carlo (about a minute)")
    ap.add_argument("--only", default="000,001,002", help="comma list of papers")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    todo = set(a.only.split(","))
    global PREFIX
    PREFIX = "seeds_quick" if a.quick else "seeds"
    t0 = time.perf_counter()
    if "000" in todo:
        paper000(200 if a.quick else 2000)
    if "001" in todo:
        paper001(100 if a.quick else 1000, 10 if a.quick else 20)
    if "002" in todo:
        paper002(50 if a.quick else 500)
    print(f"\nall done in {time.perf_counter() - t0:.1f} s; outputs in {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
