"""Detection front end against SEP and photutils on the same frames (issue 8).

python benchmarks/detection.py [--quick]

Prints markdown tables and writes benchmarks/results/detection.{md,csv}:

1. false detections per Mpx on pure-noise 1024² frames of four sensor kinds,
   spotcli (with and without the 3×3 filter) beside SEP (sep.Background +
   sep.extract, its matched filter) and photutils (Background2D +
   detect_sources on the same 3×3-filtered image) at the same threshold number;
2. completeness against SNR (σ = 1.2 px spots);
3. accuracy with 0–5 % hot/dead pixels (σ = 1.2 px, 5000 e⁻, one spot per frame);
4. pair recall and position RMS/CRLB against separation (2.5σ–6σ);
5. detection frames/s on 1024² frames.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import pandas as pd

from spotcli.batch import Camera
from spotcli.detect import detect_frame
from spotcli.settings import Settings
from spotcli.simulate import expose, render_frame

RESULTS = os.path.join(os.path.dirname(__file__), "results")
SHAPE = (1024, 1024)


# ----------------------------------------------------------------------------- sensor kinds
def noise_frame(kind: str, rng, shape=SHAPE) -> tuple[np.ndarray, float]:
    """A pure-noise frame of one sensor kind and its saturation level."""
    if kind == "16bit_offset":  # 100 e- sky, 5 e- read noise, gain 1, offset 500
        return expose(np.full(shape, 100.0), Camera(1.0, 5.0, 500.0), rng, bit_depth=16), 65535.0
    if kind == "8bit_black0":  # black level 0, read noise 2.5 ADU: half the pixels clipped to 0
        return expose(np.zeros(shape), Camera(1.0, 2.5, 0.0), rng, False, bit_depth=8), 255.0
    if kind == "12bit_subadu":  # 0.4 ADU read noise on a 100 ADU offset
        return expose(np.zeros(shape), Camera(1.0, 0.4, 100.0), rng, False, bit_depth=12), 4095.0
    if kind == "hot_pixels":  # 16-bit frame with 0.1 % hot pixels (random amplitudes) + 0.1 % dead
        img = expose(np.full(shape, 100.0), Camera(1.0, 5.0, 500.0), rng, bit_depth=16)
        u = rng.random(shape)
        img[u < 0.001] = rng.uniform(600.0, 65535.0, int((u < 0.001).sum())).round()
        img[(u >= 0.001) & (u < 0.002)] = 0.0
        return img, 65535.0
    raise ValueError(kind)


KINDS = ("16bit_offset", "8bit_black0", "12bit_subadu", "hot_pixels")


def ours(img, sat, **kw):
    s = Settings(**kw)
    return detect_frame(img, None, s, sat)


def sep_count(img, thresh, minarea=5):
    import sep

    d = np.ascontiguousarray(img, dtype=np.float64)
    bkg = sep.Background(d)
    sep.set_extract_pixstack(10_000_000)
    sep.set_sub_object_limit(100_000)
    try:
        obj = sep.extract(d - bkg.back(), thresh, err=bkg.globalrms, minarea=minarea)
    except Exception:  # object/pixel stack overflow on a flood
        return np.nan
    return len(obj)


def photutils_count(img, thresh, minarea=5, smooth=True):
    from photutils.background import Background2D
    from photutils.segmentation import detect_sources
    from scipy.ndimage import convolve

    from spotcli.detect.components import SEXTRACTOR_KERNEL

    bkg = Background2D(img.astype(np.float64), 64, filter_size=3)
    sub = img - bkg.background
    if smooth:
        sub = convolve(sub, SEXTRACTOR_KERNEL, mode="reflect")
    seg = detect_sources(sub, thresh * bkg.background_rms, n_pixels=minarea)
    return 0 if seg is None else seg.nlabels


def false_detections(frames: int, thresholds, rng) -> pd.DataFrame:
    rows = []
    for kind in KINDS:
        imgs = [noise_frame(kind, rng) for _ in range(frames)]
        mpx = frames * SHAPE[0] * SHAPE[1] / 1e6
        for t in thresholds:
            row = {"sensor": kind, "threshold": t}
            for smooth in (True, False):
                for hot in (True, False):
                    n = sum(
                        ours(im, sat, threshold=t, smooth=smooth, hot_pixels=hot)[1].n
                        for im, sat in imgs
                    )
                    row[f"spotcli{'' if smooth else '_nosmooth'}{'' if hot else '_nohot'}"] = (
                        n / mpx
                    )
            row["sep"] = sum(sep_count(im, t) for im, _ in imgs) / mpx
            row["photutils"] = sum(photutils_count(im, t) for im, _ in imgs) / mpx
            row["noise_ours/true"] = _noise_ratio(kind, imgs[0][0])
            rows.append(row)
            print(row, flush=True)
    return pd.DataFrame(rows)


def _noise_ratio(kind, img):
    from spotcli.detect import estimate_background

    true = {
        "16bit_offset": np.sqrt(125 + 1 / 12),
        "8bit_black0": 2.5,
        "12bit_subadu": np.sqrt(0.16 + 1 / 12),
        "hot_pixels": np.sqrt(125 + 1 / 12),
    }[kind]
    return estimate_background(img).global_rms / true


# ----------------------------------------------------------------------------- completeness
def grid_frame(rng, flux, sigma=1.2, n_side=12, shape=(512, 512), bg=100.0, read=5.0):
    step = shape[0] // n_side
    c = np.arange(n_side) * step + step / 2
    x, y = np.meshgrid(c, c)
    x = x.ravel() + rng.uniform(-0.5, 0.5, x.size)
    y = y.ravel() + rng.uniform(-0.5, 0.5, y.size)
    img = expose(render_frame(shape, x, y, sigma, sigma, flux, bg), Camera(1.0, read, 100.0), rng)
    return img, x, y


def snr_of(flux, sigma=1.2, bg=100.0, read=5.0):
    """Optimal (matched-filter) S/N of a Gaussian spot on a flat background."""
    return flux / np.sqrt(4 * np.pi * sigma**2 * (bg + read**2) + flux)


def completeness(rng, frames=2, threshold=None) -> pd.DataFrame:
    from scipy.spatial import cKDTree

    rows = []
    for snr in (3, 4, 5, 6, 7, 8, 10, 15, 20):
        # solve snr_of(flux) = snr for flux
        var = 4 * np.pi * 1.2**2 * 125.0
        flux = (snr**2 + np.sqrt(snr**4 + 4 * snr**2 * var)) / 2
        found = {"spotcli": 0, "spotcli_nosmooth": 0, "sep": 0}
        total = 0
        for _ in range(frames):
            img, x, y = grid_frame(rng, flux)
            total += x.size
            for key, kw in (("spotcli", {}), ("spotcli_nosmooth", {"smooth": False})):
                if threshold is not None:
                    kw = {**kw, "threshold": threshold}
                det = ours(img, 65535.0, **kw)[1]
                if det.n:
                    d, _ = cKDTree(np.c_[det.peak_x, det.peak_y]).query(np.c_[x, y])
                    found[key] += int((d < 2).sum())
            import sep

            dd = np.ascontiguousarray(img, dtype=np.float64)
            b = sep.Background(dd)
            o = sep.extract(dd - b.back(), 5.0 if threshold is None else threshold, err=b.globalrms)
            if len(o):
                d, _ = cKDTree(np.c_[o["x"], o["y"]]).query(np.c_[x, y])
                found["sep"] += int((d < 2).sum())
        rows.append({"snr": snr, "flux_e": round(flux), **{k: v / total for k, v in found.items()}})
        print(rows[-1], flush=True)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- bad pixels
def bad_pixel_accuracy(rng, frames=100, fractions=(0.0, 0.01, 0.03, 0.05)) -> pd.DataFrame:
    """One σ = 1.2 px, 5000 e⁻ spot per 41² frame; a fraction of pixels set to 0 or
    saturation. Found = a detection within 1 px; RMS of cg/iwcog/gf over found spots."""
    from spotcli.centroid import run
    from spotcli.crlb import mortensen_var

    rows = []
    cam = Camera(1.0, 5.0, 100.0)
    for frac in fractions:
        for hot in (True, False):
            err = {"cg": [], "iwcog": [], "gf": [], "mle": []}
            found = 0
            for _ in range(frames):
                x0, y0 = 20 + rng.uniform(-0.5, 0.5, 2)
                img = expose(
                    render_frame((41, 41), [x0], [y0], 1.2, 1.2, 5000.0, 50.0),
                    cam,
                    rng,
                    bit_depth=16,
                )
                u = rng.random(img.shape)
                hit = u < frac
                img[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0.0, 65535.0)
                _, det, batches = ours(img, 65535.0, hot_pixels=hot, window=11)
                if not det.n:
                    continue
                k = int(np.argmin(np.hypot(det.peak_x - x0, det.peak_y - y0)))
                if np.hypot(det.peak_x[k] - x0, det.peak_y[k] - y0) > 1.5:
                    continue
                found += 1
                for idx, b in batches:
                    j = np.flatnonzero(idx == k)
                    if j.size:
                        sb = b.take(j)
                        for m in err:
                            try:
                                out = run(m, sb)
                            except Exception:
                                continue
                            err[m].append(np.hypot(out["x"][0] - x0, out["y"][0] - y0))
            crlb = float(np.sqrt(mortensen_var(5000.0, 1.2, 50.0 + 25.0)))
            row = {"bad_fraction": frac, "hot_pixels": hot, "found": found / frames}
            for m, e in err.items():
                e = np.asarray(e)
                e = e[np.isfinite(e)]
                row[f"{m}_rms"] = np.sqrt(np.mean(e**2) / 2) if e.size else np.nan
            row["crlb"] = crlb
            rows.append(row)
            print(row, flush=True)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- pairs
def pair_recall(rng, frames=100, seps=(3.0, 4.0, 4.8, 6.0, 7.2)) -> pd.DataFrame:
    """Two equal σ = 1.2 px, 2e4 e⁻ stars at ``sep`` px (random angle); both found =
    a detection within 1.5 px of each. SEP with its default deblending on the same
    frames. Position RMS per axis of gf (joint fit of the blend) and iwcog (neighbour
    pixels masked) over the pairs found, against the isolated-spot bound
    (Mortensen et al. 2010, ``spotcli.crlb.mortensen_var``); axis errors > 1 px are
    counted as outliers and left out of the RMS."""
    import sep

    from spotcli.centroid import run
    from spotcli.crlb import mortensen_var

    crlb = float(np.sqrt(mortensen_var(2e4, 1.2, 125.0)))
    rows = []
    for s in seps:
        both = {"spotcli": 0, "spotcli_nodeblend": 0, "sep": 0}
        err = {"gf": [], "iwcog": []}
        for _ in range(frames):
            a = rng.uniform(0, np.pi)
            cx, cy = 32 + rng.uniform(-0.5, 0.5, 2)
            x = np.array([cx - s / 2 * np.cos(a), cx + s / 2 * np.cos(a)])
            y = np.array([cy - s / 2 * np.sin(a), cy + s / 2 * np.sin(a)])
            img = expose(
                render_frame((64, 64), x, y, 1.2, 1.2, 2e4, 100.0), Camera(1.0, 5.0, 100.0), rng
            )
            for key, kw in (("spotcli", {}), ("spotcli_nodeblend", {"deblend": False})):
                _, det, batches = ours(img, 65535.0, **kw)
                ok = _both(det.peak_x, det.peak_y, x, y)
                both[key] += ok
                if key == "spotcli" and ok:
                    for m in err:
                        ex = np.concatenate([run(m, b)["x"] for _, b in batches])
                        ey = np.concatenate([run(m, b)["y"] for _, b in batches])
                        d = np.hypot(ex[:, None] - x, ey[:, None] - y)
                        j = np.nanargmin(np.where(np.isfinite(d), d, np.inf), axis=0)
                        err[m] += list(ex[j] - x) + list(ey[j] - y)
            d = np.ascontiguousarray(img, dtype=np.float64)
            b = sep.Background(d)
            o = sep.extract(d - b.back(), 5.0, err=b.globalrms)
            both["sep"] += _both(o["x"], o["y"], x, y)
        row = {"sep_px": s, "sep_sigma": s / 1.2, **{k: v / frames for k, v in both.items()}}
        for m, e in err.items():
            e = np.asarray(e, dtype=float)
            e = e[np.isfinite(e)]
            out = np.abs(e) > 1.0  # a position on the wrong star or a failed fit
            row[f"{m}_rms/crlb"] = np.sqrt(np.mean(e[~out] ** 2)) / crlb if e.size else np.nan
            row[f"{m}_outliers"] = int(out.sum())
        rows.append(row)
        print(rows[-1], flush=True)
    return pd.DataFrame(rows)


def _both(px, py, x, y, r=1.5):
    if len(px) < 2:
        return 0
    d = np.hypot(np.asarray(px)[:, None] - x[None, :], np.asarray(py)[:, None] - y[None, :])
    return int((d.min(axis=0) < r).all() and (d.argmin(axis=0)[0] != d.argmin(axis=0)[1]))


# ----------------------------------------------------------------------------- speed
def speed(rng, reps=5) -> pd.DataFrame:
    """frames/s per setting; ``reps`` interleaved rounds (SEP included), median per
    setting, so that load on a shared machine slows every setting alike."""
    import sep

    img, _, _ = grid_frame(rng, 2e4, n_side=20, shape=SHAPE)
    d = np.ascontiguousarray(img, dtype=np.float64)

    def sep_run():
        b = sep.Background(d)
        sep.extract(d - b.back(), 5.0, err=b.globalrms)

    runs = {
        label: (lambda kw=kw: ours(img, 65535.0, **kw))
        for label, kw in (
            ("default", {}),
            ("no deblend", {"deblend": False}),
            ("no hot pixels", {"hot_pixels": False}),
            ("no smooth", {"smooth": False}),
            ("bare (as before issue 8)", {"deblend": False, "hot_pixels": False, "smooth": False}),
            ("mesh background", {"background": "mesh"}),
        )
    }
    runs["SEP Background + extract"] = sep_run
    times = {k: [] for k in runs}
    for fn in runs.values():
        fn()
    for _ in range(max(reps, 3)):
        for k, fn in runs.items():
            t = time.perf_counter()
            fn()
            fn()
            times[k].append((time.perf_counter() - t) / 2)
    rows = [{"settings": k, "frames_per_s": 1 / float(np.median(v))} for k, v in times.items()]
    for r in rows:
        print(r, flush=True)
    return pd.DataFrame(rows)


def main(argv):
    quick = "--quick" in argv
    rng = np.random.default_rng(8)
    os.makedirs(RESULTS, exist_ok=True)
    parts = {
        "false detections per Mpx (pure noise, 1024², min_area 5)": false_detections(
            1 if quick else 3, (3.0, 4.0, 5.0) if quick else (2.0, 3.0, 4.0, 5.0), rng
        ),
        "completeness vs SNR (σ 1.2 px, 144 spots/frame)": completeness(rng, 1 if quick else 3),
        "bad pixels (σ 1.2 px, 5000 e⁻, 41² frames)": bad_pixel_accuracy(rng, 30 if quick else 200),
        "pairs of equal stars (σ 1.2 px, 2e4 e⁻)": pair_recall(rng, 30 if quick else 200),
        "detection speed (1024², 400 spots)": speed(rng, 2 if quick else 5),
    }
    md = []
    frames = []
    for title, df in parts.items():
        md.append(f"### {title}\n\n" + df.to_markdown(index=False, floatfmt=".3g") + "\n")
        frames.append(df.assign(table=title))
    text = "\n".join(md)
    print(text)
    with open(os.path.join(RESULTS, "detection.md"), "w") as f:
        f.write(text)
    pd.concat(frames, ignore_index=True).to_csv(os.path.join(RESULTS, "detection.csv"), index=False)


if __name__ == "__main__":
    main(sys.argv[1:])
