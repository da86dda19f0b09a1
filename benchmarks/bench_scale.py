"""End-to-end throughput of ``spotcli centroid`` against jobs, beside SEP in the same run.

1024x1024 uint16 frames with 400 spots (sigma 1.2), one FITS file per frame.

- SEP (Background + extract, in-process, one core) on the same frames: the peer,
  timed at the start and again at the end; ratios use the faster of the two.
- In-process detect + cg on one core (``pipeline.process_frame``), with the
  default detection settings and with each default (matched filter, deblending,
  hot-pixel rejection) turned off, to give what each costs. Like SEP's, the
  uint16 -> float64 conversion of each frame is inside the timing; the frame is
  made by the readers' own function (``io.frames._frame``), so it is marked, as a
  camera frame read from a file is, as integer data that needs no calibration scan.
- The CLI end to end (a fresh process, imports and start-up included) with
  ``--jobs 1``, ``2``, ``auto`` and ``--scheduler local``; gf too.
- A long run (``--long`` frames, the same files again as hard links) with
  ``--jobs 1`` and ``2``: its wall time, and the rate once start-up is paid,
  ``(N_long - N) / (t_long - t_N)``.
- Peak memory (max RSS of the run, workers included) against the run's length.

In-process figures use CPU time (``time.process_time``), so other load on the
machine disturbs them less; CLI figures are wall-clock, best of ``--repeat``.

    python benchmarks/bench_scale.py [--frames 200] [--repeat 2] [--long 2000]

Prints a markdown table and writes results/bench_scale.csv and .md.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
# the process set-up of the command line (one thread per library, a reusing malloc),
# so that in-process figures, SEP's included, run as the CLI's workers do
from spotcli import runtime  # noqa: E402

runtime.configure()

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from spotcli.batch import Camera  # noqa: E402
from spotcli.simulate import expose, place_spots, render_frame  # noqa: E402

SHAPE = (1024, 1024)
NSPOTS = 400
HERE = os.path.dirname(os.path.abspath(__file__))

#: a run of the CLI that reports its own peak RSS (VmHWM: reset at exec, unlike
#: ru_maxrss, which keeps the forking parent's size) and its largest worker's
_RSS = (
    "import atexit, resource, runpy, sys\n"
    "def report():\n"
    "    hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]\n"
    "    me = resource.getrusage(resource.RUSAGE_SELF)\n"
    "    ch = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "    cpu = me.ru_utime + me.ru_stime, ch.ru_utime + ch.ru_stime\n"
    "    print('PEAK_RSS_KB', hwm, ch.ru_maxrss, *cpu, file=sys.stderr, flush=True)\n"
    "atexit.register(report)\n"  # the entry point leaves through atexit + os._exit
    "sys.argv = ['spotcli'] + sys.argv[1:]\n"
    "runpy.run_module('spotcli', run_name='__main__')\n"
)


def make_frames(folder, n, shape=SHAPE, spots=NSPOTS, seed=0, cube=False):
    from spotcli.io import write_frames

    rng = np.random.default_rng(seed)
    x, y = place_spots(spots, shape, 20, 10, rng)
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    base = [
        expose(render_frame(shape, x, y, 1.2, 1.2, 2e4, 100.0), cam, rng, bit_depth=16).astype(
            np.uint16
        )
        for _ in range(min(n, 8))
    ]
    os.makedirs(folder, exist_ok=True)
    if cube:
        write_frames(os.path.join(folder, "cube.fits"), np.array([base[i % 8] for i in range(n)]))
        return [base[0]]
    for i in range(n):
        write_frames(os.path.join(folder, f"f{i:05d}.fits"), base[i % len(base)])
    return base


def sep_fps(frames, repeat=3):
    import sep

    def one(img):
        data = img.astype(np.float64)
        bkg = sep.Background(data)
        return len(sep.extract(data - bkg, 5.0, err=bkg.globalrms, minarea=5))

    one(frames[0])
    best = np.inf
    for _ in range(repeat):
        t = time.process_time()
        for f in frames:
            one(f)
        best = min(best, time.process_time() - t)
    return len(frames) / best


def inprocess_fps(frames, method="cg", repeat=3, **settings):
    """detect + method on one core through pipeline.process_frame (frames in memory)."""
    from spotcli import io
    from spotcli.io.formats.base import Plane
    from spotcli.io.frames import _frame
    from spotcli.pipeline import Job, _probe_schema, process_frame
    from spotcli.settings import Settings

    s = Settings(**settings)
    job = Job(s, method, {}, io.Calibration.load(), None, {}, False, None, 1.0)
    job.schema = _probe_schema(job, None)

    def one(i, f):  # the readers' float64 conversion inside the timing, as SEP's is
        return process_frame(_frame(Plane(0, f, 65535.0), "mem", i, False, print), job).n

    one(0, frames[0])
    best, n = np.inf, 0
    for _ in range(repeat):
        t = time.process_time()
        n = sum(one(i, f) for i, f in enumerate(frames))
        best = min(best, time.process_time() - t)
    return len(frames) / best, n / len(frames)


def cli_run(folder, out, *args, repeat=1):
    """Wall time and peak RSS of ``spotcli centroid folder -o out args``."""
    best, rss, wrss, cpu = np.inf, 0, 0, (np.inf, np.inf)
    cmd = [sys.executable, "-c", _RSS, "centroid", folder, "-o", out, "-q", *args]
    for _ in range(repeat):
        t = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t
        if p.returncode not in (0, 1):
            raise RuntimeError(p.stderr)
        best = min(best, dt)
        for line in p.stderr.splitlines():
            if line.startswith("PEAK_RSS_KB"):
                f = line.split()
                rss, wrss = max(rss, int(f[1])), max(wrss, int(f[2]))
                if float(f[3]) + float(f[4]) < sum(cpu):
                    cpu = (float(f[3]), float(f[4]))
    return best, (rss / 1024, wrss / 1024, cpu)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--long", type=int, default=2000, help="frames of the long run (0: none)")
    a = ap.parse_args()
    from spotcli.parallel import usable_cores

    tmp = tempfile.mkdtemp(prefix="bench_scale_")
    rows = []
    try:
        folder = os.path.join(tmp, "frames")
        frames = make_frames(folder, a.frames)
        sep = sep_fps(frames)  # the 8 distinct frames (the files repeat them)
        rows.append({"run": "SEP Background+extract, in-process, 1 core", "frames_per_s": sep})
        variants = [
            ("in-process detect+cg, 1 core, defaults", {}),
            ("  without the matched filter (--no-smooth)", {"smooth": False}),
            ("  without deblending (--no-deblend)", {"deblend": False}),
            ("  without hot-pixel rejection (--no-hot-pixels)", {"hot_pixels": False}),
            (
                "  without all three",
                {"smooth": False, "deblend": False, "hot_pixels": False},
            ),
        ]
        for name, kw in variants:
            fps, n = inprocess_fps(frames, **kw)
            rows.append({"run": name, "frames_per_s": fps, "spots_per_frame": n})
        out = os.path.join(tmp, "out.csv")
        ref, cpu1 = None, np.nan
        runs = [("1", []), ("2", []), ("auto", [])]
        if not a.no_dask:
            runs.append(("2", ["--scheduler", "local"]))
        for jobs, extra in runs:
            dt, rss = cli_run(folder, out, "--jobs", jobs, *extra, repeat=a.repeat)
            data = open(out, "rb").read()
            ref = data if ref is None else ref
            label = f"CLI --jobs {jobs}" + (" --scheduler local" if extra else "")
            n = usable_cores() if jobs == "auto" else int(jobs)
            if jobs == "auto":
                label += f" ({n})"
            main_cpu, work_cpu = rss[2]
            total = main_cpu + work_cpu
            cpu1 = cpu1 if jobs != "1" else total
            rows.append(
                {
                    "run": label,
                    "frames_per_s": a.frames / dt,
                    "cpu_s": total,
                    "main_cpu_s": main_cpu,
                    # what the run would give on an idle machine: the CPU work spread
                    # over min(jobs, cores) cores, or the main process's share if larger
                    "idle_speedup_est": cpu1 / max(main_cpu, total / min(n, usable_cores())),
                    "peak_rss_mb": rss[0],
                    "worker_rss_mb": rss[1],
                    "identical_bytes": data == ref,
                }
            )
        off = ["--no-smooth", "--no-deblend", "--no-hot-pixels"]
        for jobs in ("1", "auto"):
            dt, rss = cli_run(folder, out, "--jobs", jobs, *off, repeat=a.repeat)
            rows.append(
                {
                    "run": f"CLI --jobs {jobs}, the three detection defaults off",
                    "frames_per_s": a.frames / dt,
                    "peak_rss_mb": rss[0],
                    "worker_rss_mb": rss[1],
                }
            )
        ngf = min(a.frames, 200)
        gfdir = os.path.join(tmp, "gf")
        os.makedirs(gfdir)
        for i in range(ngf):
            shutil.copy(os.path.join(folder, f"f{i:05d}.fits"), gfdir)
        for jobs in ("1", "auto"):
            dt, rss = cli_run(gfdir, out, "-m", "gf", "--jobs", jobs, repeat=1)
            rows.append(
                {
                    "run": f"CLI -m gf --jobs {jobs}",
                    "frames_per_s": ngf / dt,
                    "fits_per_s": ngf * NSPOTS / dt,
                    "peak_rss_mb": rss[0],
                    "worker_rss_mb": rss[1],
                }
            )
        if a.long > a.frames:
            # a long run (the same files again, as hard links: inputs are deduplicated by
            # their real path): its wall time, and
            # the rate once start-up is paid, (N_long - N) / (t_long - t_N) against
            # the --frames run of the same --jobs
            longdir = os.path.join(tmp, "long")
            os.makedirs(longdir)
            for i in range(a.long):
                src = os.path.join(folder, f"f{i % a.frames:05d}.fits")
                os.link(src, os.path.join(longdir, f"l{i:05d}.fits"))
            for jobs in ("1", "2"):
                short = next(r for r in rows if r["run"] == f"CLI --jobs {jobs}")
                dt, rss = cli_run(longdir, out, "--jobs", jobs, repeat=a.repeat)
                t_short = a.frames / short["frames_per_s"]
                rows.append(
                    {
                        "run": f"CLI --jobs {jobs}, {a.long} frames",
                        "frames_per_s": a.long / dt,
                        "cpu_s": sum(rss[2]),
                        "main_cpu_s": rss[2][0],
                        "peak_rss_mb": rss[0],
                        "worker_rss_mb": rss[1],
                    }
                )
                rows.append(
                    {
                        "run": f"CLI --jobs {jobs}, after start-up ({a.long} - {a.frames} frames)",
                        "frames_per_s": (a.long - a.frames) / (dt - t_short),
                    }
                )
        # memory against run length: 256x256 frames with 50 spots, one cube
        for n in (300, 3000):
            d = os.path.join(tmp, f"mem{n}")
            make_frames(d, n, shape=(256, 256), spots=50, seed=3, cube=True)
            for jobs in ("1", "2"):
                dt, rss = cli_run(d, out, "--jobs", jobs, repeat=1)
                rows.append(
                    {
                        "run": f"memory: {n} frames 256x256, {n * 50} rows, --jobs {jobs}",
                        "frames_per_s": n / dt,
                        "peak_rss_mb": rss[0],
                        "worker_rss_mb": rss[1],
                    }
                )
            shutil.rmtree(d)
        sep_end = sep_fps(frames)  # SEP again: the machine's speed drifts over a run
        rows.insert(1, {"run": "SEP again, at the end of the run", "frames_per_s": sep_end})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    import pandas as pd

    sep = max(sep, sep_end)  # ratios against the faster of the two SEP figures
    df = pd.DataFrame(rows)
    df["x_SEP"] = df["frames_per_s"] / sep
    res = os.path.join(HERE, "results")
    os.makedirs(res, exist_ok=True)
    df.to_csv(os.path.join(res, "bench_scale.csv"), index=False)
    head = (
        f"{a.frames} frames of 1024x1024 uint16, {NSPOTS} spots (sigma 1.2), one FITS file each; "
        f"{usable_cores()} usable cores; load average {os.getloadavg()[0]:.1f}"
    )
    md = head + "\n\n" + df.to_markdown(index=False, floatfmt=".2f")
    with open(os.path.join(res, "bench_scale.md"), "w") as fh:
        fh.write(md + "\n")
    print(md)
    print(json.dumps({"sep_fps": sep, "sep_fps_end": sep_end}))


if __name__ == "__main__":
    main()
