"""Pipeline speed: detect + cg (``pipeline.process_frame``, the per-frame function every
run uses) on a 1024x1024 uint16 frame with 400 spots (sigma 1.2),
beside SEP (Background + extract) and photutils (detect_sources + SourceCatalog) on the
same frames in the same process.

    python benchmarks/bench_pipeline.py            # prints a table, writes results/bench_pipeline.csv
    pytest benchmarks/bench_pipeline.py --benchmark-only   # the same through pytest-benchmark

Runs on one core (OMP/BLAS threads pinned to 1 before numpy loads).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
# the process set-up of the command line (one thread per library, a reusing malloc),
# so that in-process figures, SEP's included, run as the CLI's workers do
from spotcli import runtime  # noqa: E402

runtime.configure()

import time  # noqa: E402

import numpy as np  # noqa: E402

from spotcli.batch import Camera  # noqa: E402
from spotcli.simulate import expose, place_spots, render_frame  # noqa: E402

SHAPE = (1024, 1024)
NSPOTS = 400


def make_frames(n=5, seed=0):
    rng = np.random.default_rng(seed)
    x, y = place_spots(NSPOTS, SHAPE, 20, 10, rng)
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    frames = []
    for _ in range(n):
        img = expose(render_frame(SHAPE, x, y, 1.2, 1.2, 2e4, 100.0), cam, rng, bit_depth=16)
        frames.append(img.astype(np.uint16))
    return frames


_JOBS: dict = {}


def spotcli_frame(img, **settings):
    """One frame through ``pipeline.process_frame`` (detection with the given
    settings, default ones otherwise, then cg and the shape/photometry columns)."""
    from spotcli import io
    from spotcli.io.formats.base import Plane
    from spotcli.io.frames import _frame
    from spotcli.pipeline import Job, _probe_schema, process_frame
    from spotcli.settings import Settings

    key = tuple(sorted(settings.items()))
    if key not in _JOBS:
        job = Job(Settings(**settings), "cg", {}, io.Calibration.load(), None, {}, False)
        job.schema = _probe_schema(job, None)
        _JOBS[key] = job
    # as the readers make it: float64, marked finite and ordinary for integer data
    frame = _frame(Plane(0, img, 65535.0), "mem", 0, False, print)
    out = process_frame(frame, _JOBS[key])
    return int(np.isfinite(out.cols["x"]).sum()) if out.cols else 0


def sep_frame(img):
    import sep

    data = img.astype(np.float64)
    bkg = sep.Background(data)
    sub = data - bkg
    objs = sep.extract(sub, 5.0, err=bkg.globalrms, minarea=5)
    return len(objs)


def photutils_frame(img):
    from photutils.segmentation import SourceCatalog, detect_sources

    data = img.astype(np.float64)
    from astropy.stats import sigma_clipped_stats

    _, med, std = sigma_clipped_stats(data)
    sub = data - med
    seg = detect_sources(sub, 5.0 * std, n_pixels=5)
    cat = SourceCatalog(sub, seg)
    return len(cat.x_centroid)


def spotcli_mesh_frame(img):
    return spotcli_frame(img, background="mesh")


def spotcli_plain_frame(img):
    return spotcli_frame(img, smooth=False, deblend=False, hot_pixels=False, background="global")


PEERS = {
    "spotcli detect+cg, default settings": spotcli_frame,
    "spotcli detect+cg, mesh background": spotcli_mesh_frame,
    "spotcli detect+cg, global background, no smooth/deblend/hot pixels": spotcli_plain_frame,
    "SEP Background+extract": sep_frame,
    "photutils detect_sources+SourceCatalog": photutils_frame,
}


def time_it(fn, frames, repeat=3):
    fn(frames[0])  # warm up (imports, caches)
    best = np.inf
    for _ in range(repeat):
        t = time.process_time()  # CPU time: other load on the machine disturbs it less
        n = sum(fn(f) for f in frames)
        best = min(best, time.process_time() - t)
    return best / len(frames), n / len(frames)


def main():
    import pandas as pd

    frames = make_frames()
    rows = []
    for name, fn in PEERS.items():
        dt, n = time_it(fn, frames)
        rows.append(
            {"tool": name, "frames_per_s": 1 / dt, "spots_per_s": n / dt, "spots_per_frame": n}
        )
    df = pd.DataFrame(rows)
    base = df.loc[0, "frames_per_s"]
    df["spotcli_speedup"] = base / df["frames_per_s"]
    os.makedirs(os.path.join(os.path.dirname(__file__), "results"), exist_ok=True)
    df.to_csv(os.path.join(os.path.dirname(__file__), "results", "bench_pipeline.csv"), index=False)
    print(f"1024x1024 uint16, {NSPOTS} spots, sigma 1.2, one core")
    print(
        df.to_markdown(index=False, floatfmt=".1f")
        if _has_tabulate()
        else df.to_string(index=False)
    )


def _has_tabulate():
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


# pytest-benchmark entry points
def test_spotcli(benchmark):
    frames = make_frames(1)
    benchmark(spotcli_frame, frames[0])


def test_sep(benchmark):
    frames = make_frames(1)
    benchmark(sep_frame, frames[0])


def test_photutils(benchmark):
    frames = make_frames(1)
    benchmark(photutils_frame, frames[0])


if __name__ == "__main__":
    main()
