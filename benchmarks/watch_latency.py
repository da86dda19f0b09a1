"""Latency of ``spotcli watch``: from a frame file being complete to its rows in the CSV.

python benchmarks/watch_latency.py [--files 8]   # markdown to stdout, results/watch_latency.md

``spotcli watch -m gf --settle 0.5 --poll 0.2`` runs as a subprocess on a temporary
folder; 128×128 FITS frames with 3 spots are dropped into it two ways: written
under ``.part`` and renamed (complete at the rename), and written in place in
two halves 0.3 s apart (complete after the second half). The peer for the
detection step is watchdog's inotify observer (when installed): the time from a
rename to its event, against the mean delay of a 0.2 s poll (0.1 s).
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def frame(k, rng):
    yy, xx = np.mgrid[0:128, 0:128]
    img = 100 + rng.normal(0, 3, (128, 128))
    for x, y in [(30.3, 40.7), (90.1, 20.2), (64.5, 100.9)]:
        img += 2000 * np.exp(-((xx - x - 0.1 * k) ** 2 + (yy - y) ** 2) / (2 * 1.5**2))
    return img.astype(np.float32)


def rows(path):
    try:
        with open(path) as fh:
            return sum(1 for _ in fh) - 1
    except FileNotFoundError:
        return -1


def run_watch(mode: str, nfiles: int) -> tuple[list[float], float]:
    from astropy.io import fits

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        d, out = Path(tmp) / "in", Path(tmp) / "out.csv"
        d.mkdir()
        fits.writeto(d / "f000.fits", frame(0, rng))
        env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        cmd = [sys.executable, "-m", "spotcli", "watch", str(d), "-o", str(out), "-m", "gf"]
        p = subprocess.Popen(cmd + ["--settle", "0.5", "--poll", "0.2", "-q"], env=env)
        t0 = time.time()
        while rows(out) < 3 and time.time() - t0 < 60:
            time.sleep(0.02)
        startup = time.time() - t0
        lat = []
        for k in range(1, nfiles + 1):
            n0 = rows(out)
            name = d / f"f{k:03d}.fits"
            if mode == "rename":
                fits.writeto(str(name) + ".part", frame(k, rng))
                os.rename(str(name) + ".part", name)
            else:
                buf = io.BytesIO()
                fits.HDUList([fits.PrimaryHDU(frame(k, rng))]).writeto(buf)
                b = buf.getvalue()
                with open(name, "wb") as fh:
                    fh.write(b[: len(b) // 2])
                    fh.flush()
                    time.sleep(0.3)
                    fh.write(b[len(b) // 2 :])
            t1 = time.time()
            while rows(out) < n0 + 3 and time.time() - t1 < 30:
                time.sleep(0.01)
            lat.append(time.time() - t1)
            time.sleep(0.3)
        p.send_signal(2)
        p.wait(20)
    return lat, startup


def watchdog_latency(n=20):
    try:
        from watchdog.events import FileSystemEventHandler
        from watchdog.observers import Observer
    except ImportError:
        return None
    seen = {}

    class H(FileSystemEventHandler):
        def on_any_event(self, e):
            p = getattr(e, "dest_path", "") or e.src_path
            if p.endswith(".fits") and p not in seen:
                seen[p] = time.time()

    lat = []
    with tempfile.TemporaryDirectory() as d:
        obs = Observer()
        obs.schedule(H(), d)
        obs.start()
        for k in range(n):
            p = os.path.join(d, f"g{k}.fits")
            with open(p + ".part", "wb") as fh:
                fh.write(os.urandom(70000))
            t = time.time()
            os.rename(p + ".part", p)
            while p not in seen and time.time() - t < 5:
                time.sleep(0.0005)
            lat.append(seen.get(p, np.nan) - t)
        obs.stop()
        obs.join()
    return lat


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=8)
    args = ap.parse_args()
    lines = [
        "| case | latency median (s) | range (s) | first file after start-up (s) |",
        "|---|---|---|---|",
    ]
    for mode, label in (
        ("rename", "written as .part, renamed"),
        ("inplace", "written in place, 2 halves 0.3 s apart"),
    ):
        lat, startup = run_watch(mode, args.files)
        lines.append(
            f"| {label} | {np.median(lat):.2f} | {min(lat):.2f}–{max(lat):.2f} | {startup:.2f} |"
        )
    wd = watchdog_latency()
    if wd is not None:
        lines.append("")
        lines.append(
            f"watchdog (inotify) event after a rename: median {1e3 * np.nanmedian(wd):.1f} ms; "
            "a 0.2 s poll: 100 ms mean, 200 ms max."
        )
    text = "\n".join(lines)
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "watch_latency.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
