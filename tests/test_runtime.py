"""spotcli.runtime: the process set-up of the command line (threads, malloc)."""

import os
import subprocess
import sys

import pytest

from spotcli import runtime

PROBE = (
    "import os, sys\n"
    "from spotcli import runtime\n"
    "runtime.configure()\n"
    "import numpy as np\n"
    "a = np.ones((2048, 2048)); del a\n"  # allocate and free a large array
    "print(' '.join(os.environ[v] for v in runtime.THREAD_VARS))\n"
)


def _run(env_extra):
    env = {k: v for k, v in os.environ.items() if k not in runtime.THREAD_VARS}
    env.update(env_extra)
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    return p.stdout.split()


def test_one_thread_per_library_by_default():
    assert _run({}) == ["1"] * len(runtime.THREAD_VARS)


def test_user_thread_settings_are_kept():
    got = _run({"OPENBLAS_NUM_THREADS": "4", "OMP_NUM_THREADS": "3"})
    assert got[:2] == ["4", "3"] and got[2:] == ["1"] * (len(runtime.THREAD_VARS) - 2)


def test_malloc_tuning_can_be_turned_off():
    assert _run({"SPOTCLI_NO_MALLOPT": "1"}) == ["1"] * len(runtime.THREAD_VARS)


@pytest.mark.parametrize("args", [["-m", "spotcli", "--version"]])
def test_entry_point_runs(args):
    p = subprocess.run([sys.executable, *args], capture_output=True, text=True)
    assert p.returncode == 0 and "spotcli" in p.stdout


def test_configure_is_idempotent(monkeypatch):
    monkeypatch.setattr(runtime, "_DONE", True)
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    runtime.configure()  # already done: changes nothing
    assert "OPENBLAS_NUM_THREADS" not in os.environ


def test_second_run_compiles_nothing(tmp_path):
    """Every kernel a plain run uses is found again in numba's cache by the next
    process: a kernel made by a closure per variant (the FITS byte-swap kernels
    were) missed the cache on every run and was compiled anew, ~0.45 s of each
    run's start-up. Both integer widths a camera writes are read."""
    import numpy as np

    from spotcli.io import write_frames
    from spotcli.simulate import render_frame

    img = render_frame(
        (64, 64), np.array([20.3, 40.7]), np.array([30.1, 22.9]), 1.3, 1.3, 4e3, 100.0
    )
    write_frames(str(tmp_path / "a.fits"), np.round(img).astype(np.uint16))
    write_frames(str(tmp_path / "b.fits"), np.round(img).astype(np.int32))
    cmd = [
        sys.executable,
        "-m",
        "spotcli",
        "centroid",
        str(tmp_path),
        "-o",
        str(tmp_path / "o.csv"),
        "-q",
    ]
    env = {**os.environ, "NUMBA_DEBUG_CACHE": "1"}
    runs = [subprocess.run(cmd, capture_output=True, text=True, env=env) for _ in range(2)]
    assert all(p.returncode == 0 for p in runs), runs[-1].stderr
    assert "data loaded" in runs[1].stdout + runs[1].stderr  # the cache is in use
    saved = [ln for ln in (runs[1].stdout + runs[1].stderr).splitlines() if "saved" in ln]
    assert saved == []


# --- the garbage collector held during the CLI's start-up ---------------------------

GC_PROBE = r"""
import gc, json, sys
from spotcli import runtime
runtime.hold_gc()
held = not gc.isenabled()
from spotcli import pipeline
seen = []
run_unit = pipeline.run_unit
def spy(*a, **k):
    seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
    return run_unit(*a, **k)
pipeline.run_unit = spy
from spotcli.cli import main
sys.argv = ["spotcli", *sys.argv[1:]]
try:
    main()
except SystemExit:
    pass
print(json.dumps({"held": held, "seen": seen, "end": gc.isenabled()}))
"""


def _gc_probe(args, env_extra=None):
    env = dict(os.environ, **(env_extra or {}))
    p = subprocess.run(
        [sys.executable, "-c", GC_PROBE, *args], capture_output=True, text=True, env=env
    )
    assert p.returncode == 0, p.stderr
    import json

    return json.loads(p.stdout.strip().splitlines()[-1])


def _tiny_frames(tmp_path, n=2):
    import numpy as np

    rng = np.random.default_rng(0)
    imgs = (100 + rng.normal(0, 3, (n, 48, 48))).astype(np.uint16)
    imgs[:, 20:23, 20:23] += 2000
    paths = []
    for k, img in enumerate(imgs):
        p = tmp_path / f"f{k}.fits"
        _write_fits(p, img)
        paths.append(str(p))
    return paths


def _write_fits(path, img):
    from astropy.io import fits

    fits.PrimaryHDU(img).writeto(path)


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_gc_held_until_the_frame_loop(tmp_path, jobs):
    paths = _tiny_frames(tmp_path, 3)
    out = str(tmp_path / "o.csv")
    got = _gc_probe(["centroid", *paths, "-m", "cg", "-q", "-o", out, "--jobs", jobs])
    assert got["held"] and got["end"]
    if jobs == "1":  # units run in this process: collection is back on, objects frozen
        assert got["seen"] and all(on and frozen for on, frozen in got["seen"])


def test_gc_released_for_commands_without_frame_loop():
    got = _gc_probe(["methods"])
    assert got["held"] and got["end"] and not got["seen"]


def test_gc_hold_can_be_turned_off():
    got = _gc_probe(["methods"], {"SPOTCLI_NO_GC_FREEZE": "1"})
    assert not got["held"] and got["end"]


def test_hold_release_in_process(monkeypatch):
    import gc

    monkeypatch.delenv("SPOTCLI_NO_GC_FREEZE", raising=False)
    runtime.release_gc()  # not held: nothing happens
    assert gc.isenabled()
    try:
        runtime.hold_gc()
        assert not gc.isenabled()
        runtime.hold_gc()  # idempotent
        from spotcli import parallel

        list(parallel.ordered_map(None, [], [], [], []))  # the loop's start releases it
        assert gc.isenabled() and gc.get_freeze_count() > 0
        runtime.release_gc()  # once
        assert gc.isenabled()
    finally:
        gc.unfreeze()
        gc.enable()
