"""spotcli watch as a subprocess: a file dropped into the folder gets its rows in
OUT within a few seconds, and they survive Ctrl-C (SIGINT, exit 0)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from spotcli.watch import ignored, scan


def frame(shift=0.0, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:96, 0:96]
    img = 100.0 + rng.normal(0, 3, (96, 96))
    for x, y in [(20.3, 30.7), (70.1, 15.2), (48.5, 75.9)]:
        img += 2000 * np.exp(-((xx - x - shift) ** 2 + (yy - y) ** 2) / (2 * 1.5**2))
    return img.astype(np.float32)


def write_fits(path, data):
    from astropy.io import fits

    tmp = str(path) + ".part"  # written under a partial name, then renamed into place
    fits.writeto(tmp, data, overwrite=True)
    os.replace(tmp, path)


def rows(path):
    try:
        with open(path) as fh:
            return max(sum(1 for _ in fh) - 1, 0)
    except FileNotFoundError:
        return 0


def wait_rows(path, n, timeout):
    t0 = time.monotonic()
    while rows(path) < n and time.monotonic() - t0 < timeout:
        time.sleep(0.05)
    return rows(path)


def test_ignored_names(tmp_path):
    for name in (".f.fits", "f.fits~", "f.fits.part", "f.fits.tmp", "F.FITS.PART", "x.crdownload"):
        assert ignored(name), name
    assert not ignored("frame_001.fits")
    (tmp_path / "a.fits").write_bytes(b"x")
    (tmp_path / ".b.fits").write_bytes(b"x")
    (tmp_path / "c.fits.part").write_bytes(b"x")
    (tmp_path / "notes.txt").write_bytes(b"x")
    assert [os.path.basename(p) for p in scan(str(tmp_path))] == ["a.fits"]


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a subprocess")
def test_watch_subprocess(tmp_path):
    import pandas as pd

    folder = tmp_path / "in"
    folder.mkdir()
    out = tmp_path / "out.csv"
    write_fits(folder / "f000.fits", frame(0.0, 1))
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "spotcli",
            "watch",
            str(folder),
            "-o",
            str(out),
            "-m",
            "cg",
            "--settle",
            "0.3",
            "-q",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_rows(out, 3, 60) == 3  # the frame already there
        (folder / ".hidden.fits").write_bytes(b"not a frame")
        (folder / "bad.fits").write_bytes(b"SIMPLE  = nonsense")
        write_fits(folder / "f001.fits", frame(0.25, 2))
        assert wait_rows(out, 6, 20) == 6  # the new file, within a few seconds
        write_fits(folder / "f002.fits", frame(0.5, 3))
        assert wait_rows(out, 9, 20) == 9
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "bad.fits" in err and "hidden" not in err
    t = pd.read_csv(out)
    assert len(t) == 9
    assert sorted(t["frame"].unique()) == [0, 1, 2]  # global frame index continues
    assert set(t["file"].map(os.path.basename)) == {"f000.fits", "f001.fits", "f002.fits"}
    # the spots moved by the shift written into each file
    x = t.sort_values(["frame", "x"]).groupby("frame")["x"].min().to_numpy()
    assert np.allclose(np.diff(x), 0.25, atol=0.05)


def test_watch_library_stop_and_tuning_reuse(tmp_path):
    """In-process: stop() ends the watch; a tuned parameter (tc sigma) is fixed once."""
    from spotcli.watch import watch

    folder = tmp_path / "in"
    folder.mkdir()
    for k in range(2):
        write_fits(folder / f"f{k}.fits", frame(0.1 * k, k))
    out = tmp_path / "o.csv"
    seen = []
    t0 = time.monotonic()
    res = watch(
        folder,
        out,
        "tc",
        poll=0.05,
        settle=0.0,
        on_file=lambda fd, r: seen.append(fd),
        stop=lambda: len(seen) >= 2 or time.monotonic() - t0 > 60,
    )
    assert [os.path.basename(f.file) for f in res.files] == ["f0.fits", "f1.fits"]
    assert "sigma" in res.tuned and res.frames == 2 and rows(out) == 6
    # a second watch (new files only) on the same output continues the frame index
    import threading

    threading.Timer(0.3, write_fits, (folder / "f2.fits", frame(0.2, 5))).start()
    seen.clear()
    t0 = time.monotonic()
    res2 = watch(
        folder,
        out,
        "cg",
        poll=0.05,
        settle=0.0,
        existing=False,
        on_file=lambda fd, r: seen.append(fd),
        stop=lambda: len(seen) >= 1 or time.monotonic() - t0 > 30,
    )
    assert [os.path.basename(f.file) for f in res2.files] == ["f2.fits"]
    assert res2.files[0].first_frame == 2
