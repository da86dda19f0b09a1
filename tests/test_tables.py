"""spotcli.io.tables: every format round-trips exactly, streaming equals one-shot,
output errors are one line naming the output, and the old file survives them."""

import errno
import io
import os

import numpy as np
import pandas as pd
import pytest

from spotcli.errors import InputError, OutputError
from spotcli.io.tables import (
    fits_table_meta,
    format_csv,
    open_table,
    partial_path,
    read_table,
    table_format,
    write_table,
)

FORMATS = ["csv", "parquet", "fits", "ecsv"]
EXT = {"csv": ".csv", "parquet": ".parquet", "fits": ".fits", "ecsv": ".ecsv"}


def _table(n=50, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1000, n)
    x[:8] = [0.1, 1 / 3, 2.0, -0.0, 1e-300, 1e20, np.nan, np.inf]
    return pd.DataFrame(
        {
            "frame": np.arange(n, dtype=np.int64) // 7,
            "file": np.array(["a.fits", "b, c.fits", 'q"uote.fits'] * n, dtype=object)[:n],
            "x": x,
            "y": rng.normal(0, 1, n),
            "flux": np.round(rng.uniform(0, 1e4, n)),  # integral floats stay floats
            "flag": rng.integers(0, 1024, n).astype(np.int64),
            "method": np.array(["cg"] * n, dtype=object),
        }
    )


def _same(a, b):
    assert list(a.columns) == list(b.columns)
    for c in a.columns:
        va, vb = a[c].to_numpy(), b[c].to_numpy()
        if va.dtype.kind == "f":
            assert vb.dtype.kind == "f", c
            # bit-identical, NaN included (-0.0 keeps its sign)
            assert np.array_equal(va.view(np.int64), vb.astype(np.float64).view(np.int64)), c
        elif va.dtype.kind in "iu":
            assert np.array_equal(va, vb), c
        else:
            assert [str(v) for v in va] == [str(v) for v in vb], c


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_round_trips_exactly(tmp_path, fmt):
    df = _table()
    path = tmp_path / f"t{EXT[fmt]}"
    write_table(df, path, meta={"threshold": 5.0, "method": "cg"})
    back = read_table(path)
    _same(df, back)
    assert table_format(path) == fmt


def test_csv_floats_are_python_round_trip_text():
    df = _table()
    text = format_csv(df).decode()
    lines = text.splitlines()
    assert lines[0] == "frame,file,x,y,flux,flag,method"
    col = [line.rsplit(",", 4)[0].rsplit(",", 1)[1] for line in lines[1:]]  # file may hold a ,
    got = np.array([float(v) for v in col])
    assert np.array_equal(got, df.x.to_numpy(), equal_nan=True)
    assert col[:2] == [repr(0.1), repr(1 / 3)]
    assert '"b, c.fits"' in text and '"q""uote.fits"' in text


def test_streaming_writer_equals_one_shot_and_parquet_equals_csv(tmp_path):
    df = _table(200, seed=3)
    for fmt in FORMATS:
        one = tmp_path / f"one{EXT[fmt]}"
        write_table(df, one)
        many = tmp_path / f"many{EXT[fmt]}"
        w = open_table(many)
        for i in range(0, 200, 37):
            w.write(df.iloc[i : i + 37])
        assert not many.exists()  # nothing visible before close
        w.close()
        _same(read_table(one), read_table(many))
        if fmt == "csv":
            assert one.read_bytes() == many.read_bytes()
    _same(read_table(tmp_path / "one.csv"), read_table(tmp_path / "one.parquet"))


def test_fits_table_has_units_and_run_settings(tmp_path):
    from astropy.table import Table

    df = _table()
    path = tmp_path / "t.fits"
    write_table(df, path, meta={"threshold": 5.0, "method": "cg", "settings": {"gain": 2.0}})
    t = Table.read(path)
    assert str(t["x"].unit) == "pix" and str(t["flux"].unit) == "adu"
    meta = fits_table_meta(path)
    assert meta["settings"] == {"gain": 2.0} and meta["threshold"] == 5.0


def test_ecsv_keeps_metadata(tmp_path):
    from astropy.table import Table

    path = tmp_path / "t.ecsv"
    write_table(_table(), path, meta={"threshold": 5.0, "settings": {"gain": 2.0}})
    t = Table.read(path, format="ascii.ecsv")
    assert t.meta["threshold"] == 5.0 and t.meta["settings"]["gain"] == 2.0
    assert str(t["x"].unit) == "pix"


def test_abort_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("old\n")
    w = open_table(path)
    w.write(_table())
    w.abort()
    assert path.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["t.csv"]


def test_output_is_a_directory_or_missing_folder(tmp_path):
    with pytest.raises(OutputError, match="is a directory") as e:
        open_table(tmp_path)
    assert str(tmp_path) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(OutputError, match="does not exist"):
        open_table(tmp_path / "nope" / "t.csv")


@pytest.mark.parametrize(
    ("code", "text"), [(errno.ENOSPC, "no space left"), (errno.EFBIG, "too large")]
)
@pytest.mark.parametrize("fmt", ["csv", "parquet", "fits"])
def test_disk_full_and_file_too_large_are_one_line(tmp_path, monkeypatch, code, text, fmt):
    import pyarrow.parquet as pq

    path = tmp_path / f"t{EXT[fmt]}"
    path.write_text("old\n")

    def boom(*a, **k):
        raise OSError(code, os.strerror(code))

    w = open_table(path)
    if fmt == "csv":
        w._fh.close()  # the real temp file handle, replaced by one that fails
        monkeypatch.setattr(w, "_fh", type("F", (), {"write": boom, "close": lambda s: None})())
    else:
        monkeypatch.setattr(pq.ParquetWriter, "write_table", boom)
    with pytest.raises(OutputError, match=text) as e:
        w.write(_table())
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)
    assert path.read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_append_adds_rows_and_one_header(tmp_path):
    path = tmp_path / "w.csv"
    df = _table(10)
    for part in (df.iloc[:4], df.iloc[4:]):
        w = open_table(path, append=True)
        w.write(part)
        w.close()
    _same(read_table(path), df)


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_table(tmp_path / "missing.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(InputError, match="empty") as e:
        read_table(tmp_path / "empty.csv")
    assert "empty.csv" in str(e.value)
    (tmp_path / "bad.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match="bad.parquet"):
        read_table(tmp_path / "bad.parquet")


def test_partial_path_and_stdout(capsysbinary):
    assert partial_path("out/run.csv") == "out/run.partial.csv"
    assert partial_path("run.parquet") == "run.partial.parquet"
    write_table(_table(10), "-")
    out = capsysbinary.readouterr().out
    _same(pd.read_csv(io.BytesIO(out)), _table(10))


def test_every_column_a_method_writes_is_declared_once():
    """pipeline.SCHEMA is the one declaration: every column any method (and detect)
    writes is in it, with the dtype the rows really have, and a FITS table carries
    its unit."""
    from spotcli.batch import Camera
    from spotcli.centroid.registry import methods
    from spotcli.pipeline import SCHEMA, execute
    from spotcli.simulate import expose, render_frame

    rng = np.random.default_rng(0)
    img = expose(
        render_frame((96, 96), [30.2, 60.7], [40.1, 50.3], 1.3, 1.3, 2e4, 100.0),
        Camera(1.0, 5.0, 100.0),
        rng,
    )
    for name in [*methods(), None]:
        t = execute([img], name, output=None, jobs=1, warn=lambda m: None).table
        assert len(t) == 2, name
        for c in t.columns:
            assert c in SCHEMA, (name, c)
            if SCHEMA[c].dtype == "object":  # pandas 3 makes them its str dtype
                assert pd.api.types.is_string_dtype(t[c]) or t[c].dtype == object, (name, c)
            else:
                assert np.dtype(SCHEMA[c].dtype) == t[c].dtype, (name, c, t[c].dtype)


# ---------------------------------------------------------------- devices and FIFOs


def _node(path, minor):
    """A private character device node (1, minor): 3 = null, 7 = full. Never the real ones."""
    import stat

    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, minor))
    except (PermissionError, OSError) as exc:
        pytest.skip(f"cannot make a device node here ({exc})")
    return str(path)


def _is_chr(path):
    import stat

    return stat.S_ISCHR(os.lstat(path).st_mode)


@pytest.fixture(scope="module")
def spot_fits(tmp_path_factory):
    from astropy.io import fits

    d = tmp_path_factory.mktemp("dev")
    yy, xx = np.mgrid[0:64, 0:64]
    img = 100 + np.random.default_rng(0).normal(0, 3, (64, 64))
    img += 3e3 * np.exp(-((xx - 30.3) ** 2 + (yy - 20.6) ** 2) / (2 * 1.5**2))
    fits.writeto(d / "g.fits", img.astype("f4"))
    return str(d / "g.fits")


@pytest.mark.parametrize("fmt", FORMATS)
def test_full_device_is_an_error_and_stays_a_device(spot_fits, tmp_path, fmt):
    from click.testing import CliRunner

    from spotcli.cli import cli as main

    full = _node(tmp_path / "full", 7)
    null = _node(tmp_path / "null", 3)
    r = CliRunner().invoke(
        main, ["centroid", spot_fits, "-o", full, "--format", fmt, "--regions", null]
    )
    assert r.exit_code == 2, r.output
    line = [ln for ln in r.output.splitlines() if ln.startswith("Error")]
    assert line == [f"Error: {full}: cannot write: no space left on device (ENOSPC)"], r.output
    r = CliRunner().invoke(main, ["centroid", spot_fits, "-o", null, "--format", fmt])
    assert r.exit_code == 0, r.output
    assert _is_chr(full) and _is_chr(null)
    assert sorted(os.listdir(tmp_path)) == ["full", "null"]  # no sidecar, no temp file left


def test_fifo_gets_the_same_bytes_as_a_file(spot_fits, tmp_path):
    import threading

    from spotcli.pipeline import execute

    execute([spot_fits], "cg", output=str(tmp_path / "ref.csv"))
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = {}

    def reader():
        with open(fifo, "rb") as fh:
            got["data"] = fh.read()

    t = threading.Thread(target=reader)
    t.start()
    execute([spot_fits], "cg", output=str(fifo))
    t.join(30)
    assert got["data"] == (tmp_path / "ref.csv").read_bytes()
    assert os.path.exists(tmp_path / "ref.meta.json")
    assert sorted(os.listdir(tmp_path)) == ["pipe", "ref.csv", "ref.meta.json"]


def test_writers_and_regions_write_into_devices(tmp_path):
    from spotcli.io import atomic_write_text, write_frames, write_json
    from spotcli.io.regions import write_regions

    full = _node(tmp_path / "full", 7)
    null = _node(tmp_path / "null", 3)
    df = pd.DataFrame({"frame": [0], "x": [1.0], "y": [2.0], "flag": [0]})
    for write in (
        lambda p: write_json(p, {"a": 1}),
        lambda p: atomic_write_text(p, "hello\n"),
        lambda p: write_frames(p, np.zeros((2, 4, 4), np.uint16), fmt="fits"),
        lambda p: write_regions(df, p),
    ):
        write(null)
        with pytest.raises(OutputError, match="no space left on device"):
            write(full)
    assert _is_chr(full) and _is_chr(null)
    assert sorted(os.listdir(tmp_path)) == ["full", "null"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_symlinked_output_replaces_the_target_and_keeps_the_link(tmp_path, fmt):
    from spotcli.io import write_json
    from spotcli.io.regions import write_regions

    (tmp_path / "data").mkdir()
    target = tmp_path / "data" / f"run{EXT[fmt]}"
    target.write_text("old\n")
    link = tmp_path / f"latest{EXT[fmt]}"
    link.symlink_to(target)
    df = _table(20)
    write_table(df, link)
    assert link.is_symlink() and os.readlink(link) == str(target)
    _same(read_table(target), df)
    for name, write in (
        ("j.json", lambda p: write_json(p, {"a": 1})),
        ("r.reg", lambda p: write_regions(df.assign(flag=0), p)),
    ):
        (tmp_path / "data" / name).write_text("old\n")
        (tmp_path / name).symlink_to(tmp_path / "data" / name)
        write(tmp_path / name)
        assert (tmp_path / name).is_symlink()
        assert (tmp_path / "data" / name).read_text() != "old\n"


# ---------------------------------------------------- columns to arrow without pandas


def _arrow_col_reference(v):
    """The previous implementation (pa.array per column, text via a list), as the oracle."""
    import pyarrow as pa

    v = np.asarray(v)
    if v.dtype == object or v.dtype.kind in "UST":
        return pa.array(
            [None if x is None or (isinstance(x, float) and x != x) else str(x) for x in v],
            type=pa.string(),
        )
    return pa.array(v, from_pandas=False)


@pytest.mark.parametrize(
    "col",
    [
        np.array(["a.fits"] * 5 + ["b.fits"] * 3 + ["a.fits"] * 2, dtype=object),
        np.array(["x", None, None, "y", "x", "é/ü.fits"], dtype=object),
        np.array([1, 1.0, True, np.nan, np.nan, None, "s", b"b"], dtype=object),  # mixed: as before
        np.array([], dtype=object),
        np.array(["u", "u", "v"]),
        np.array([b"s", b"s"]),
        np.array([0.1, -0.0, np.nan, np.inf, 1e-300]),
        np.arange(12.0)[::3],
        np.array([1.5, np.nan], dtype=np.float32),
        np.array([-(2**62), 3], dtype=np.int64),
        np.array([7, 9], dtype=np.uint8),
        np.array([True, False, True] * 5),
    ],
)
def test_arrow_columns_equal_the_reference(col):
    from spotcli.io.tables import _arrow_col

    got, want = _arrow_col(col), _arrow_col_reference(col)
    assert got.type == want.type and len(got) == len(want)
    assert got.null_count == want.null_count
    g, w = got.to_pylist(), want.to_pylist()
    assert all(a == b or (a != a and b != b) for a, b in zip(g, w, strict=True))
    assert format_csv({"c": col}) == format_csv({"c": want})


def test_byte_swapped_columns_are_written():
    t = {"x": np.array([1.5, -2.25], dtype=">f8"), "n": np.array([3, 4], dtype=">i4")}
    assert format_csv(t) == b"x,n\n1.5,3\n-2.25,4\n"


def test_csv_output_does_not_import_pandas(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys, numpy as np; from spotcli.io.tables import open_table; "
        "w = open_table(sys.argv[1]); "
        "w.write({'frame': np.arange(3), 'file': np.array(['a'] * 3, dtype=object), "
        "'x': np.array([0.1, np.nan, 2.0])}); w.close(); print('pandas' in sys.modules)"
    )
    p = tmp_path / "o.csv"
    out = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
    assert p.read_bytes() == b"frame,file,x\n0,a,0.1\n1,a,nan\n2,a,2\n"
