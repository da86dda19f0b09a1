"""Scale-out: jobs 1, jobs 2 and Dask (LocalCluster, and a scheduler + worker pair
on loopback) give identical bytes; an interrupted run keeps the previous output
and writes a valid partial file; a closed stdout pipe is quiet; memory does not
grow with the run's length."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera
from spotcli.io import write_frames
from spotcli.io.tables import read_table
from spotcli.pipeline import execute, make_units
from spotcli.simulate import expose, place_spots, render_frame

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


def _frames(n, shape=(96, 128), spots=12, seed=0):
    rng = np.random.default_rng(seed)
    x, y = place_spots(spots, shape, 12, 8, rng)
    cam = Camera(1.0, 5.0, 100.0)
    out = []
    for _ in range(n):
        dx, dy = rng.normal(0, 0.3, 2)
        img = expose(render_frame(shape, x + dx, y + dy, 1.2, 1.2, 2e4, 100.0), cam, rng)
        out.append(img.astype(np.uint16))
    return np.array(out)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Six one-frame files, a bad file, a cube of 11 frames and a last file."""
    d = tmp_path_factory.mktemp("scale")
    fr = _frames(18)
    for i in range(6):
        write_frames(d / f"a{i}.fits", fr[i])
    (d / "a6.fits").write_bytes(b"SIMPLE  =                    T" + b" " * 50)
    write_frames(d / "b.fits", fr[6:17])
    write_frames(d / "c.fits", fr[17])
    return d


def _run(d, out, **kw):
    return execute([str(d)], "cg", output=str(out), **kw)


def test_units_do_not_depend_on_jobs():
    assert make_units([1, 1, 1, 1, 1, 9, 1]) == [
        [(0, 0, None), (1, 0, None), (2, 0, None), (3, 0, None)],
        [(4, 0, None)],
        [(5, 0, 4)],
        [(5, 4, 8)],
        [(5, 8, None)],
        [(6, 0, None)],
    ]


def test_jobs_and_dask_local_give_identical_bytes(inputs, tmp_path):
    r1 = _run(inputs, tmp_path / "j1.csv", jobs=1)
    r2 = _run(inputs, tmp_path / "j2.csv", jobs=2)
    r3 = _run(inputs, tmp_path / "dl.csv", jobs=2, scheduler="local")
    a = (tmp_path / "j1.csv").read_bytes()
    assert a == (tmp_path / "j2.csv").read_bytes() == (tmp_path / "dl.csv").read_bytes()
    assert r1.frames == r2.frames == r3.frames == 18
    # skipped-file reporting is the same, and frame indices leave the bad file's gap
    for r in (r1, r2, r3):
        assert [os.path.basename(s.file) for s in r.skipped] == ["a6.fits"]
    t = read_table(tmp_path / "j1.csv")
    assert sorted(set(t.frame)) == [0, 1, 2, 3, 4, 5, *range(7, 19)]
    assert (t.groupby("frame").spot.max() == 11).all()  # 12 spots in every frame
    # rows come out in input order
    assert (np.diff(t.frame.to_numpy()) >= 0).all()
    side = [json.loads((tmp_path / f"{n}.meta.json").read_text()) for n in ("j1", "j2", "dl")]
    for k in ("frames", "spots", "skipped", "frame_stats", "method_params", "columns"):
        assert side[0][k] == side[1][k] == side[2][k], k


def test_api_table_equals_the_file_and_parquet_equals_csv(inputs, tmp_path):
    api = execute([str(inputs)], "cg", output=None, jobs=2).table
    _run(inputs, tmp_path / "r.csv", jobs=1)
    _run(inputs, tmp_path / "r.parquet", jobs=2)
    csv, pq = read_table(tmp_path / "r.csv"), read_table(tmp_path / "r.parquet")
    for other in (csv, pq):
        assert list(other.columns) == list(api.columns)
        for c in api.columns:
            a, b = api[c].to_numpy(), other[c].to_numpy()
            if a.dtype.kind == "f":
                assert np.array_equal(a, b.astype(float), equal_nan=True), c
            else:
                assert [str(v) for v in a] == [str(v) for v in b], c


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dask_scheduler_and_worker_on_loopback(inputs, tmp_path):
    pytest.importorskip("distributed")
    dask = shutil.which("dask")
    if dask is None:
        pytest.skip("no dask command")
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    common = ["--no-dashboard"]
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), *common],
                env=ENV,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        procs.append(
            subprocess.Popen(
                [dask, "worker", addr, "--nworkers", "2", "--nthreads", "1", *common],
                env=ENV,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(addr, timeout="5s") as c:
                    if len(c.nthreads()) >= 2:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail("dask worker did not connect within 60 s")
            time.sleep(0.5)
        _run(inputs, tmp_path / "tcp.csv", scheduler=addr)
        _run(inputs, tmp_path / "j1.csv", jobs=1)
        assert (tmp_path / "tcp.csv").read_bytes() == (tmp_path / "j1.csv").read_bytes()
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.fixture(scope="module")
def long_cube(tmp_path_factory):
    d = tmp_path_factory.mktemp("long")
    fr = _frames(40, shape=(128, 128), spots=20, seed=5)
    write_frames(d / "long.fits", np.concatenate([fr] * 10))  # 400 frames
    return d / "long.fits"


@pytest.mark.parametrize(
    ("jobs", "sig"), [("1", signal.SIGINT), ("2", signal.SIGINT), ("2", signal.SIGTERM)]
)
def test_sigint_keeps_old_output_and_writes_a_partial_file(long_cube, tmp_path, jobs, sig):
    out = tmp_path / "run.csv"
    out.write_text("old\n")
    cmd = [sys.executable, "-m", "spotcli", "centroid", str(long_cube), "-o", str(out)]
    p = subprocess.Popen(
        [*cmd, "--jobs", jobs, "-m", "gf"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until rows are being written
        tmp = [f for f in os.listdir(tmp_path) if f.startswith(".run.csv.")]
        if tmp and os.path.getsize(tmp_path / tmp[0]) > 0:
            break
        if p.poll() is not None:
            pytest.fail(f"run ended before it could be interrupted: {p.stderr.read()}")
        time.sleep(0.05)
    p.send_signal(sig)
    try:
        _, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail("the interrupted run did not exit within 30 s")
    assert p.returncode == 130, err
    assert out.read_text() == "old\n"
    assert "Traceback" not in err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0], err
    part = read_table(tmp_path / "run.partial.csv")
    meta = json.loads((tmp_path / "run.partial.meta.json").read_text())
    assert meta["interrupted"] is True
    assert meta["frames"] == part.frame.nunique() > 0 and meta["spots"] == len(part)
    assert meta["last_frame"]["frame"] == part.frame.max()
    # complete frames only: every frame holds all 20 spots, in order
    assert (part.groupby("frame").spot.count() == 20).all()
    assert (part.frame.unique() == np.arange(meta["frames"])).all()
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_closed_stdout_pipe_is_quiet(long_cube):
    cmd = [sys.executable, "-m", "spotcli", "centroid", str(long_cube), "-o", "-", "--jobs", "2"]
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    head = [p.stdout.readline() for _ in range(3)]
    p.stdout.close()  # like `| head -3`
    err = p.stderr.read().decode()
    p.stderr.close()
    p.wait(timeout=60)
    assert head[0].startswith(b"frame,file,")
    assert p.returncode == 0, err
    assert err == "", err


def _peak(path, frames):
    import tracemalloc

    tracemalloc.start()
    execute([str(path)], "cg", output=str(path.with_suffix(".csv")), jobs=1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_memory_does_not_grow_with_the_run(tmp_path):
    fr = _frames(10, shape=(128, 128), spots=40, seed=9)
    write_frames(tmp_path / "short.fits", np.concatenate([fr] * 2))  # 20 frames
    write_frames(tmp_path / "long.fits", np.concatenate([fr] * 20))  # 200 frames
    _peak(tmp_path / "short.fits", 20)  # warm-up: imports and caches
    short = _peak(tmp_path / "short.fits", 20)
    long = _peak(tmp_path / "long.fits", 200)
    assert long <= 1.3 * short, (short, long)


def test_interface_rejects_bad_jobs(inputs, tmp_path):
    from spotcli.errors import ParameterError

    with pytest.raises(ParameterError, match="jobs"):
        _run(inputs, tmp_path / "x.csv", jobs="many")
    assert not Path(tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    ("fmt", "jobs", "scheduler"),
    [
        ("csv", 1, None),
        ("csv", 2, None),
        ("csv", 2, "local"),
        ("parquet", 2, None),
        ("fits", 1, None),
        ("ecsv", 1, None),
    ],
)
def test_a_run_without_rows_writes_the_header(inputs, tmp_path, fmt, jobs, scheduler):
    out = tmp_path / f"none.{fmt}"
    r = _run(inputs, out, jobs=jobs, scheduler=scheduler, threshold=1e308)
    assert r.frames == 18 and r.spots == 0
    t = read_table(out)
    assert len(t) == 0 and list(t.columns) == r.columns and "x" in r.columns
    assert t["x"].dtype == np.float64 and t["frame"].dtype == np.int64
    if fmt == "csv":
        assert out.read_text() == ",".join(r.columns) + "\n"


@pytest.mark.parametrize("fmt", ["csv", "parquet", "fits", "ecsv"])
def test_interrupt_before_any_frame_writes_a_header_only_partial(
    inputs, tmp_path, monkeypatch, fmt
):
    from spotcli import parallel
    from spotcli.errors import Interrupted

    def interrupted(*a, **k):
        raise KeyboardInterrupt
        yield  # a generator, like the real one

    monkeypatch.setattr(parallel, "ordered_map", interrupted)
    out = tmp_path / f"run.{fmt}"
    with pytest.raises(Interrupted, match="before any frame finished") as e:
        _run(inputs, out)
    assert not out.exists()
    part = read_table(tmp_path / f"run.partial.{fmt}")
    assert len(part) == 0 and list(part.columns) == e.value.result.columns
    meta = json.loads((tmp_path / "run.partial.meta.json").read_text())
    assert meta["interrupted"] is True and meta["last_frame"] is None and meta["frames"] == 0


# ------------------------------------------ the script's quick exit (spotcli.__main__)


def _script(args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "spotcli", *args], capture_output=True, env=ENV, **kw
    )


def test_script_exit_codes_and_streams_survive_the_quick_exit(inputs, tmp_path):
    # stdout streamed to a pipe: every byte arrives, the same bytes as the file
    out = tmp_path / "f.csv"
    ref = _script(["centroid", str(inputs), "-o", str(out), "--jobs", "1", "-q"])
    piped = _script(["centroid", str(inputs), "-o", "-", "--jobs", "2", "-q"])
    assert ref.returncode == piped.returncode == 1  # a6.fits is skipped: exit 1
    assert piped.stdout == out.read_bytes() and out.stat().st_size > 1000
    assert b"a6.fits" in piped.stderr and piped.stderr.endswith(b"\n")
    assert json.loads(out.with_suffix(".meta.json").read_text())["frames"] == 18
    usage = _script(["centroid", str(inputs), "--jobs", "-3", "-o", str(tmp_path / "u.csv")])
    assert usage.returncode == 2 and usage.stderr.startswith(b"Error:")
    version = _script(["--version"])
    assert version.returncode == 0 and version.stdout.startswith(b"spotcli")


def test_quick_exit_runs_atexit_and_keeps_sys_exit_semantics():
    code = (
        "import atexit, sys; from spotcli.__main__ import _leave; "
        "atexit.register(lambda: print('bye', flush=False)); "
        "print('unflushed', end=''); _leave(sys.argv[1] if sys.argv[1] != '7' else 7)"
    )
    p = subprocess.run([sys.executable, "-c", code, "7"], capture_output=True, text=True)
    assert p.returncode == 7 and p.stdout == "unflushedbye\n"
    p = subprocess.run([sys.executable, "-c", code, "boom"], capture_output=True, text=True)
    assert p.returncode == 1 and p.stderr == "boom\n" and p.stdout == "unflushedbye\n"
