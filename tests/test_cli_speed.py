"""The command line's per-frame path outside the detection kernels (FITS read kernel,
CSV formatting): bit- and byte-identical to commit :data:`BASE` (``git show``), in
one process, on hostile inputs."""

import types
from pathlib import Path

import numpy as np
import pytest
from _oracle import git_show

from spotcli.io import tables
from spotcli.io.formats import fits as ff

BASE = "fab07aa"
ROOT = Path(__file__).resolve().parents[1]


def _source(path: str) -> str:
    return git_show(BASE, path)


@pytest.fixture(scope="module")
def old_kernels():
    pytest.importorskip("numba")
    src = _source("spotcli/io/formats/_fits_kernels.py")
    # no cache for a module without a file; the same code otherwise
    src = src.replace("cache=True", "cache=False").replace('"cache": True', '"cache": False')
    mod = types.ModuleType("old_fits_kernels")
    exec(compile(src, "old_fits_kernels.py", "exec"), mod.__dict__)
    return mod


@pytest.mark.parametrize("width", [1, 2, 4, 8])
def test_read_kernel_same_bits_as_base(old_kernels, width):
    from spotcli import jit

    new = jit.kernels("spotcli.io.formats._fits_kernels").physical
    rng = np.random.default_rng(width)
    native = np.dtype(f"u{width}")
    u = rng.integers(0, np.iinfo(native).max, 4099, dtype=native, endpoint=True)
    info = np.iinfo(native)
    edge = [0, 1, info.max, info.max - 1, info.max // 2, info.max // 2 + 1]  # +-0, -1, extremes
    u[: len(edge)] = edge
    signed = u.view(f"i{width}") if width > 1 else u
    blanks = [0, int(signed[3]), int(signed[7]), -1, int(np.iinfo(signed.dtype).min)]
    scalings = [(1.0, 0.0), (1.0, 2.0 ** (8 * width - 1)), (2.5, -3.25), (1e-3, 1e8)]
    scalings += [
        (-0.7, 0.0),
        (1e300, 0.0),
        (1.0, -128.0),
        (float(rng.random()), 1e5 * rng.normal()),
    ]
    for bscale, bzero in scalings:
        mode = 2 if bscale != 1.0 else (1 if bzero != 0.0 else 0)
        for has_blank, blank in [(False, 0)] + [(True, b) for b in blanks]:
            a = np.empty(u.size)
            b = np.empty(u.size)
            with np.errstate(over="ignore"):
                old_kernels.physical(u, mode, has_blank, blank, bscale, bzero, a)
                new(u, mode, has_blank, blank, bscale, bzero, b)
            assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), (bscale, bzero, blank)


def test_read_kernel_on_benchmark_frame(old_kernels, tmp_path):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from bench_pipeline import make_frames
    except ImportError:
        pytest.skip("benchmarks/bench_pipeline.py not found")
    finally:
        sys.path.pop(0)
    data = make_frames(1)[0]
    be = (data.astype(np.int32) - 32768).astype(">i2")
    u = np.frombuffer(be.tobytes(), dtype=np.uint16)
    from spotcli import jit

    new = jit.kernels("spotcli.io.formats._fits_kernels").physical
    a = np.empty(u.size)
    b = np.empty(u.size)
    old_kernels.physical(u, 1, False, 0, 1.0, 32768.0, a)
    new(u, 1, False, 0, 1.0, 32768.0, b)
    assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    assert np.array_equal(b.reshape(data.shape), data.astype(np.float64))
    assert ff._kernel(16, None, True) is not None


@pytest.fixture(scope="module")
def old_tables():
    mod = types.ModuleType("old_tables_base")
    src = _source("spotcli/io/tables.py")
    exec(compile(src, "old_tables_base.py", "exec"), mod.__dict__)
    return mod


def _cols(n, rng):
    x = rng.normal(0, 1e3, n)
    x[::7] = np.nan
    x[1::11] = np.inf
    x[2::13] = -0.0
    x[3::17] = 1e20
    x[4::19] = 5e-324
    x[5::23] = np.round(x[5::23])
    files = np.array(["/data/a.fits"] * (n // 2) + ["/data/b c.fits"] * (n - n // 2), object)
    return {
        "frame": np.arange(n, dtype=np.int64),
        "file": files,
        "x": x,
        "y": rng.random(n).astype(np.float32),
        "flag": rng.integers(-(2**62), 2**62, n),
        "ok": rng.random(n) < 0.5,
        "method": np.array(["cg"] * n, object),
        "note": np.array([None, "a", float("nan"), "b"] * (n // 4) + ["z"] * (n % 4), object),
    }


@pytest.mark.parametrize("n", [0, 1, 5, 1023, 1024, 1025, 3000, 70000])
def test_csv_bytes_same_as_base(old_tables, n):
    rng = np.random.default_rng(n)
    cols = _cols(n, rng)
    assert tables.format_csv(cols) == old_tables.format_csv(cols)
    assert tables.csv_rows(cols) == old_tables.csv_rows(cols)
    quoted = dict(cols, file=np.array(['a,"b"'] * n, object))
    assert tables.format_csv(quoted) == old_tables.format_csv(quoted)
    assert tables.csv_rows(quoted) == old_tables.csv_rows(quoted)
    assert (tables.csv_rows(quoted) is None) == (n > 0)
    numpy_text = dict(cols, file=np.array([np.str_("s")] * n, object))  # not plain str
    assert tables.format_csv(numpy_text) == old_tables.format_csv(numpy_text)


def test_csv_batch_cap(monkeypatch, old_tables):
    rng = np.random.default_rng(3)
    cols = _cols(5000, rng)
    monkeypatch.setattr(tables, "CSV_BATCH", 7)  # many batches: the same text
    assert tables.format_csv(cols) == old_tables.format_csv(cols)
