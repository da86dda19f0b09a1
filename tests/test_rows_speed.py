"""Rows formatted where they are computed (worker-side CSV), the arrow text columns
built without pyarrow.compute, and the CLI's start-up trims: byte-identical to the
previous writer (commit ``oracle_source.commit``) and to the column path."""

import subprocess
import sys
import types

import numpy as np
import pytest
from test_scale import _frames

from spotcli import pipeline
from spotcli.io import tables, write_frames
from spotcli.io.tables import csv_rows, format_csv, open_table
from spotcli.pipeline import FrameOut, UnitOut, execute


@pytest.fixture(scope="module")
def old_tables(oracle_source):
    mod = types.ModuleType("old_tables")
    exec(compile(oracle_source("spotcli/io/tables.py"), "old_tables.py", "exec"), mod.__dict__)
    return mod


def _chunk(n, rng, file="a.fits", method="cg"):
    return {
        "frame": np.full(n, 3, dtype=np.int64),
        "file": np.full(n, file, dtype=object),
        "spot": np.arange(n, dtype=np.int64),
        "x": rng.normal(100, 30, n),
        "y": np.where(rng.random(n) < 0.1, np.nan, rng.normal(0, 1e-300, n)),
        "flux": np.where(rng.random(n) < 0.1, np.inf, rng.normal(0, 1e20, n)),
        "peak": rng.integers(0, 65535, n).astype(np.float64),
        "f32": rng.normal(0, 1, n).astype(np.float32),
        "ok": rng.random(n) < 0.5,
        "method": np.full(n, method, dtype=object),
    }


TEXTS = [
    ["a.fits"],
    ["a.fits", "b.fits", "a.fits"],
    ["", "x"],
    [None, "x", None],
    ["café ü", "日本"],
    ["a,b.fits"],  # needs quotes
    ['say "hi"'],
    [" lead"],
    ["line\nbreak"],
    [float("nan"), "x"],
]


@pytest.mark.parametrize("values", TEXTS)
@pytest.mark.parametrize("runs", [1, 3])
def test_text_column_and_csv_equal_the_previous_writer(old_tables, values, runs):
    v = np.array([x for x in values for _ in range(runs)], dtype=object)
    new, old = tables._arrow_col(v), old_tables._arrow_col(v)
    assert new.type == old.type and new.to_pylist() == old.to_pylist()
    rng = np.random.default_rng(len(values))
    cols = {**_chunk(len(v), rng), "file": v}
    assert format_csv(cols) == old_tables.format_csv(cols)
    got = csv_rows(cols)
    if got is not None:  # no quoting: the rows alone
        assert got == old_tables.format_csv(cols, header=False)
    else:
        assert any(isinstance(x, str) and tables._needs_quotes(x) for x in values)


def test_numpy_text_and_empty_columns(old_tables):
    for v in (np.array(["a", "bb", "bb"]), np.array([], dtype=object), np.array([b"x", b"y"])):
        new, old = tables._arrow_col(v), old_tables._arrow_col(v)
        assert new.to_pylist() == old.to_pylist()


def test_streamed_writer_equals_the_previous_writer(old_tables, tmp_path):
    rng = np.random.default_rng(1)
    chunks = [_chunk(n, rng, f"f{i}.fits") for i, n in enumerate((5, 0, 17, 1))]
    chunks.append(_chunk(3, rng, "q,uote.fits"))
    chunks.append({k: v for k, v in _chunk(2, rng).items() if k != "x"})  # a missing column
    for mod, name in ((tables, "new.csv"), (old_tables, "old.csv")):
        w = mod.open_table(tmp_path / name)
        for c in chunks:
            w.write(c)
        w.close()
    assert (tmp_path / "new.csv").read_bytes() == (tmp_path / "old.csv").read_bytes()


def _unit(rng, sizes, file="a.fits"):
    frames, schema = [], None
    for i, n in enumerate(sizes):
        cols = _chunk(n, rng, file)
        cols["frame"][:] = i
        schema = {k: str(v.dtype) for k, v in cols.items()}
        fo = FrameOut(i, file, i, n=n, cols=cols)
        frames.append(fo)
    return UnitOut(frames, []), schema


@pytest.mark.parametrize("keep", [None, (0, 2), (1,), (0, 1, 3), (3,)])
def test_formatted_rows_of_any_kept_frames_equal_writing_their_columns(tmp_path, keep):
    rng = np.random.default_rng(2)
    unit, schema = _unit(rng, (4, 0, 7, 3))
    kept = [fo for i, fo in enumerate(unit.frames) if keep is None or i in keep]
    cols = [fo.cols for fo in kept if fo.n]
    ref = open_table(tmp_path / "ref.csv")
    if cols:
        ref.write({k: np.concatenate([c[k] for c in cols]) for k in schema})
    pipeline._header_only(ref, schema)
    ref.close()
    pipeline._format_rows(unit, schema)
    assert unit.csv is not None and all(fo.cols is None for fo in unit.frames if fo.n)
    spans = [(fo.span, fo.n) for fo in kept if fo.n]
    w = open_table(tmp_path / "new.csv")
    if spans:
        w.write_rows(pipeline._kept(unit.csv, spans), sum(n for _, n in spans), schema)
    pipeline._header_only(w, schema)
    w.close()
    assert (tmp_path / "new.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    assert w.rows == sum(fo.n for fo in kept)


def test_rows_that_need_quotes_keep_their_columns():
    unit, schema = _unit(np.random.default_rng(3), (2, 3), file="a,b.fits")
    pipeline._format_rows(unit, schema)
    assert unit.csv is None and all(fo.cols is not None and fo.span is None for fo in unit.frames)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One-frame files (one named with a comma: the column path), a truncated cube
    (skipped)."""
    d = tmp_path_factory.mktemp("rows")
    fr = _frames(16, shape=(64, 96), spots=6, seed=4)
    for i in range(5):
        write_frames(d / f"a{i}.fits", fr[i])
    write_frames(d / "a5, comma.fits", fr[5])
    write_frames(d / "b.fits", fr[6:15])
    data = (d / "b.fits").read_bytes()
    (d / "b.fits").write_bytes(data[: len(data) - 3 * 64 * 96 * 2])  # last frames cut off
    write_frames(d / "c.fits", fr[15])
    return d


def test_cli_path_equals_the_column_path(runs, tmp_path, monkeypatch):
    """The worker-formatted CSV equals what the main process wrote from the columns
    (``_format_rows`` off), for jobs 1 and 2; the counts are the API's."""
    ref = tmp_path / "ref.csv"
    with monkeypatch.context() as m:
        m.setattr(pipeline, "_format_rows", lambda out, schema: None)
        execute([str(runs)], "cg", output=str(ref), jobs=1)
    api = execute([str(runs)], "cg", output=None, jobs=1)
    assert b'"' in ref.read_bytes()  # the comma's unit is quoted
    for jobs in (1, 2):
        res = execute([str(runs)], "cg", output=str(tmp_path / "r.csv"), jobs=jobs)
        assert (tmp_path / "r.csv").read_bytes() == ref.read_bytes(), jobs
        assert res.frames == api.frames and res.spots == api.spots == len(api.table)
        assert res.failed == api.failed
        assert [s.file for s in res.skipped] == [s.file for s in api.skipped]
        assert res.skipped and res.frames == 7


def test_header_only_when_no_frame_has_rows(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    write_frames(d / "n.fits", np.full((32, 32), 100, dtype=np.uint16))
    execute([str(d)], "cg", output=str(tmp_path / "e.csv"), jobs=1)
    head = (tmp_path / "e.csv").read_bytes()
    assert head.startswith(b"frame,file,") and head.count(b"\n") == 1


_EXTRAS = """
import sys
from spotcli import runtime
runtime.configure()
import numpy as np
from spotcli.centroid import registry
registry.check("cg")  # loads numba and the cg kernels
gone = [m for m in ("cffi", "scipy.linalg") if m in sys.modules]
finder = [f for f in sys.meta_path if type(f).__name__ == "_NumbaExtras"]
import numba

@numba.njit(cache=False)
def dot(a, b):
    return np.dot(a, b)

a = np.arange(3.0)
print(gone, finder, dot(a, a))
"""


def test_cli_refuses_numbas_unused_extras_only_to_numba(tmp_path):
    pytest.importorskip("scipy.linalg")
    out = subprocess.run(
        [sys.executable, "-c", _EXTRAS], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert out.returncode == 0, out.stderr
    # neither was imported, the finder is gone, and a kernel using the BLAS still works
    assert out.stdout.split() == ["[]", "[]", "5.0"], out.stdout


def test_api_process_is_left_alone(tmp_path):
    code = "import sys; import spotcli.centroid.registry as r; r.check('cg');"
    code += "print([type(f).__name__ for f in sys.meta_path if 'Numba' in type(f).__name__])"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
