"""The one table reader and writer of spotcli: CSV, Parquet, FITS binary table, ECSV.

Every command that writes or reads a result table goes through here
(``centroid``, ``detect``, ``apply``, ``repeatability``, ``calibrate``). The
format follows ``fmt`` or else the file's extension (``.csv``, ``.parquet`` /
``.pq``, ``.fits`` / ``.fit`` / ``.fts``, ``.ecsv``); ``'-'`` is stdout (CSV).

- :func:`read_table` reads any of them into a pandas DataFrame. Columns declared
  in :data:`spotcli.pipeline.SCHEMA` get their declared dtype back, so a
  CSV column of integral floats (``2``) is float64 again.
- :func:`write_table` writes a whole DataFrame atomically.
- :func:`open_table` is the streaming writer: ``.write(df)`` per chunk of rows,
  ``.close()`` moves the temporary file onto the destination (atomic replace),
  ``.abort()`` drops it. CSV and Parquet rows go to disk as they are written;
  FITS rows are spooled to a temporary Parquet file and written out batch by
  batch at ``close`` (the binary table's header needs the row count and the
  string widths), so memory stays bounded for these three. ECSV is written by
  astropy at ``close`` from the rows kept in memory (a text format for small
  tables; astropy has no appending ECSV writer).

CSV floats are the shortest text that reads back as the identical float64
(pyarrow's formatter, like Python's ``repr``: ``0.1``, ``2``, ``1e+20``,
``nan``, ``inf``), so a CSV and a Parquet file of one run agree exactly. It is
9x faster than pandas ``to_csv`` (0.03 s against 0.29 s for 40k rows × 14
columns, benchmarks/bench_scale.py). Strings are quoted only when needed.

An existing destination that is not a regular file (``/dev/null``, ``/dev/full``,
a FIFO) is never renamed onto (that would replace the device node with a plain
file): CSV is streamed straight into it, Parquet/FITS/ECSV are built in the
system temporary folder and copied into it at ``close``. The run's sidecar and
partial file are not written beside such a destination (see
:mod:`spotcli.pipeline`).

Output problems raise :class:`spotcli.errors.OutputError` with one line naming
the output: a folder that does not exist, the path is a directory, no
permission, disk full (ENOSPC), file too large (EFBIG).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import sys
import tempfile

import numpy as np

from spotcli.errors import InputError, OutputError

#: extension -> format
EXTENSIONS = {
    ".csv": "csv",
    ".parquet": "parquet",
    ".pq": "parquet",
    ".fits": "fits",
    ".fit": "fits",
    ".fts": "fits",
    ".ecsv": "ecsv",
}
FORMATS = ("csv", "parquet", "fits", "ecsv")


def table_format(path, fmt: str | None = None) -> str:
    """The format of ``path``: ``fmt`` if given, else from the extension (CSV if unknown)."""
    if fmt is not None:
        f = str(fmt).lower()
        if f == "pq":
            f = "parquet"
        if f not in FORMATS:
            from spotcli.errors import ParameterError

            raise ParameterError("fmt", f"unknown table format '{fmt}' (use {', '.join(FORMATS)})")
        return f
    name = os.fspath(path).lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return EXTENSIONS.get(os.path.splitext(name)[1], "csv")


def partial_path(path) -> str:
    """``run.csv`` -> ``run.partial.csv`` (the rows of an interrupted run)."""
    root, ext = os.path.splitext(os.fspath(path))
    return f"{root}.partial{ext}"


# ---------------------------------------------------------------- errors


def _output_error(path, exc: OSError) -> OutputError:
    code = getattr(exc, "errno", None)
    if code == errno.ENOSPC:
        problem = "cannot write: no space left on device (ENOSPC)"
    elif code == errno.EFBIG:
        problem = "cannot write: file too large for this file system (EFBIG)"
    elif code == errno.EDQUOT:
        problem = "cannot write: disk quota exceeded (EDQUOT)"
    elif code == errno.EISDIR:
        problem = "cannot write: it is a directory"
    elif code in (errno.EACCES, errno.EPERM):
        problem = "cannot write: permission denied"
    else:
        problem = f"cannot write: {exc.strerror or exc}"
    return OutputError(os.fspath(path), problem)


def _check_destination(path: str) -> str:
    """The destination folder; OutputError if ``path`` cannot become a file."""
    if os.path.isdir(path):
        raise OutputError(path, "cannot write: it is a directory (give a file name)")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError(path, f"cannot write: folder {folder} does not exist")
    return folder


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


# ---------------------------------------------------------------- CSV formatting


def _arrow_table(df, texts: list | None = None):
    """A pyarrow table of a DataFrame or a dict of columns; NaN stays NaN (not null).
    ``texts``: gets the distinct strings of the text columns (``None`` for a column
    given as a pyarrow array), for the CSV quoting check."""
    import pyarrow as pa

    if isinstance(df, dict):
        items = list(df.items())
    else:
        items = [(str(c), df[c].to_numpy()) for c in df.columns]
    return pa.table({k: _arrow_col(v, texts) for k, v in items})


def _arrow_col(v, texts: list | None = None):
    """One column as a pyarrow array, built from the numpy buffers (``pa.array`` on a
    numpy array imports pandas, 0.4 s). NaN stays NaN; in text columns ``None`` and
    a float NaN become null and anything else ``str(x)``. Constant runs (the
    ``file``/``method`` columns of a chunk) are converted once per run."""
    import pyarrow as pa

    if isinstance(v, pa.Array | pa.ChunkedArray):
        if texts is not None and (pa.types.is_string(v.type) or pa.types.is_large_string(v.type)):
            texts.append(None)
        return v
    v = np.asarray(v)
    kind = v.dtype.kind
    if v.ndim == 1 and (kind in "iu" or (kind == "f" and v.dtype.itemsize in (4, 8))):
        v = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("="))
        return pa.Array.from_buffers(pa.from_numpy_dtype(v.dtype), len(v), [None, pa.py_buffer(v)])
    if v.ndim == 1 and kind == "b":
        bits = np.packbits(v, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(v), [None, pa.py_buffer(bits)])
    if v.dtype == object or kind in "UST":
        if v.ndim == 1 and (kind in "US" or set(map(type, v.tolist())) <= {str, type(None)}):
            with contextlib.suppress(UnicodeError):  # (lone surrogates: pyarrow says why)
                return _text_runs(v, texts)
        values = [_text(x) for x in v.ravel()]
        if texts is not None:
            texts.append(values)
        return pa.array(values, type=pa.string())
    return pa.array(v, from_pandas=False)


def _text(x):
    return None if x is None or (isinstance(x, float) and x != x) else str(x)


def _text_runs(v: np.ndarray, texts: list | None = None):
    """A column of str / None (or a numpy text array) as a plain pyarrow string array,
    converted once per run of equal values (its buffers built with numpy)."""
    n = len(v)
    if n == 0:
        return _strings([], np.zeros(0, dtype=np.int64))
    change = np.empty(n, dtype=bool)
    change[0] = True
    np.not_equal(v[1:], v[:-1], out=change[1:], dtype=bool)
    starts = np.flatnonzero(change)
    values = [_text(v[i]) for i in starts]
    if texts is not None:
        texts.append(values)
    return _strings(values, np.diff(np.append(starts, n)))


def _strings(values: list, repeats: np.ndarray):
    """A pyarrow string array of a few Python strings (or None), each repeated
    ``repeats[i]`` times, from buffers."""
    import pyarrow as pa

    data = [b"" if x is None else x.encode("utf-8") for x in values]
    n = int(repeats.sum())
    sizes = np.repeat(np.array([len(b) for b in data], dtype=np.int64), repeats)
    ends = np.cumsum(sizes)
    if n and ends[-1] >= 2**31:  # pragma: no cover - over 2 GiB of text in one chunk
        return pa.array([x for x, r in zip(values, repeats, strict=True) for _ in range(r)])
    offsets = np.zeros(n + 1, dtype=np.int32)
    offsets[1:] = ends
    valid = None
    if any(x is None for x in values):
        ok = np.repeat(np.array([x is not None for x in values]), repeats)
        valid = pa.py_buffer(np.packbits(ok, bitorder="little"))
    body = b"".join(b * int(r) for b, r in zip(data, repeats, strict=True))
    return pa.Array.from_buffers(pa.string(), n, [valid, pa.py_buffer(offsets), pa.py_buffer(body)])


def _needs_quotes(s: str) -> bool:
    return any(c in s for c in ',"\n\r') or s != s.strip()


def _csv_header(names) -> bytes:
    out = []
    for n in names:
        n = str(n)
        out.append('"' + n.replace('"', '""') + '"' if _needs_quotes(n) else n)
    return (",".join(out) + "\n").encode()


def _quoting(table, texts: list | None = None) -> str:
    """``"needed"`` if a string of ``table`` must be quoted (then pyarrow quotes every
    string of the chunk), else ``"none"``. ``texts``: the distinct strings of its
    text columns as :func:`_arrow_table` listed them (no pyarrow.compute then)."""
    if texts is not None and all(t is not None for t in texts):
        return "needed" if any(_needs_quotes(u) for t in texts for u in t if u) else "none"
    import pyarrow as pa
    import pyarrow.compute as pc

    for col in table.columns:
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            uniq = pc.unique(col).to_pylist()
            if any(u is not None and _needs_quotes(u) for u in uniq):
                return "needed"
    return "none"


#: most rows pyarrow formats at once (its default is 1024; memory: the text of a batch)
CSV_BATCH = 1 << 16


def _csv_bytes(table, quote: str | None = None) -> bytes:
    """Rows of a pyarrow table as CSV text (no header), strings quoted only if needed."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    if quote is None:
        quote = _quoting(table)
    buf = pa.BufferOutputStream()
    # one batch for a worker's chunk (pyarrow's default 1024 rows cuts it in pieces and
    # casts every column per piece: 1600 rows x 22 columns 2.7 -> 2.5 ms); the text
    # does not depend on the batching
    rows = min(max(table.num_rows, 1), CSV_BATCH)
    opts = pcsv.WriteOptions(
        include_header=False, quoting_style=quote, delimiter=",", batch_size=rows
    )
    pcsv.write_csv(table, buf, opts)
    return buf.getvalue().to_pybytes()


def format_csv(df, header: bool = True) -> bytes:
    """A DataFrame (or dict of columns) as CSV bytes (round-trip floats, ``nan``)."""
    texts: list = []
    t = _arrow_table(df, texts)
    body = _csv_bytes(t, _quoting(t, texts)) if t.num_rows else b""
    return (_csv_header(t.column_names) if header else b"") + body


def csv_rows(cols: dict) -> bytes | None:
    """The CSV rows (no header) of a dict of columns when none of its strings needs
    quotes, else ``None``. Such rows are formatted one by one (a row's text does not
    depend on the others), so the rows of any subset of frames are the matching
    lines: what lets a worker format its frames and the main process only write them
    (:meth:`TableWriter.write_rows`), with the bytes :meth:`TableWriter.write` gives."""
    texts: list = []
    t = _arrow_table(cols, texts)
    if _quoting(t, texts) != "none":
        return None
    return _csv_bytes(t, "none") if t.num_rows else b""


# ---------------------------------------------------------------- reading


def _coerce(df):
    """Declared columns back to their declared dtypes (CSV loses float-ness of ``2``)."""
    from spotcli.pipeline import SCHEMA

    for name in df.columns:
        col = SCHEMA.get(name)
        if col is None:
            continue
        if len(df) == 0:
            df[name] = df[name].astype(col.dtype)
            continue
        kind = np.dtype(col.dtype).kind
        with contextlib.suppress(ValueError, TypeError):
            if kind == "f" and df[name].dtype.kind in "iub":
                df[name] = df[name].astype(np.float64)
            elif kind in "iu" and df[name].dtype.kind == "f":
                v = df[name].to_numpy()
                if np.isfinite(v).all() and (v == np.round(v)).all():
                    df[name] = v.astype(col.dtype)
    return df


def read_table(path, fmt: str | None = None):
    """Read a table written by spotcli (or any CSV/Parquet/FITS/ECSV table) as a DataFrame.

    Raises :class:`spotcli.errors.InputError` naming the file for a missing,
    empty or unreadable file.
    """
    import pandas as pd

    p = os.fspath(path)
    f = table_format(p, fmt)
    if p != "-" and not os.path.exists(p):
        raise InputError(p, "no such file")
    if p != "-" and os.path.isdir(p):
        raise InputError(p, "is a directory, not a table")
    try:
        if f == "csv":
            src = sys.stdin if p == "-" else p
            # pandas >= 3 parses floats exactly by default (and deprecates the option)
            kw = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
            df = pd.read_csv(src, **kw)
        elif f == "parquet":
            import pyarrow.parquet as pq

            df = pq.read_table(p).to_pandas()
        else:
            from astropy.table import Table

            from spotcli.io.readers import quiet_astropy

            with quiet_astropy():
                t = Table.read(p, format="fits" if f == "fits" else "ascii.ecsv")
            for name in t.colnames:
                if t[name].dtype.kind == "S":  # FITS strings: spotcli writes UTF-8 bytes
                    t[name] = np.char.decode(np.asarray(t[name]), "utf-8", "replace")
            df = t.to_pandas()
    except pd.errors.EmptyDataError:
        raise InputError(p, "empty file (no header line)") from None
    except (OSError, ValueError, UnicodeDecodeError, pd.errors.ParserError) as exc:
        from spotcli.errors import one_line

        kind = {"csv": "CSV", "parquet": "Parquet", "fits": "FITS table", "ecsv": "ECSV"}[f]
        raise InputError(p, f"cannot read as {kind}: {one_line(exc, 200)}") from None
    except Exception as exc:  # e.g. pyarrow.ArrowInvalid
        from spotcli.errors import one_line

        raise InputError(
            p, f"cannot read table ({type(exc).__name__}: {one_line(exc, 200)})"
        ) from None
    for name in df.columns:
        if df[name].dtype != object and str(df[name].dtype).startswith("string"):
            df[name] = df[name].astype(object)
    return _coerce(df)


# ---------------------------------------------------------------- writing


def _units(names, meta: dict | None) -> dict:
    from spotcli.pipeline import SCHEMA

    units = dict((meta or {}).get("units") or {})
    for n in names:
        if n not in units and n in SCHEMA and SCHEMA[n].unit:
            units[n] = SCHEMA[n].unit
    return units


def _astropy_table(df, meta: dict | None):
    from astropy.table import Table

    t = Table.from_pandas(df)
    for n in t.colnames:
        if t[n].dtype == object:
            t[n] = np.array([str(x) for x in t[n]], dtype=str)
    for n, u in _units(t.colnames, meta).items():
        if n in t.colnames:
            t[n].unit = u
    return t


def _write_astropy(df, tmp: str, f: str, meta: dict | None) -> None:
    """FITS: a SPOTS binary table with TUNITn, short settings as keywords and
    the whole run description as JSON in ``COMMENT SPOTMETA`` cards. ECSV: the
    run description in the YAML header."""
    from spotcli.io.readers import quiet_astropy
    from spotcli.io.writers import to_jsonable

    t = _astropy_table(df, meta)
    info = to_jsonable({k: v for k, v in (meta or {}).items() if k != "units"}, finite=True)
    with quiet_astropy():
        if f == "fits":
            from astropy.io import fits

            hdu = fits.BinTableHDU(t, name="SPOTS")
            for k, v in info.items():
                if isinstance(v, bool | int | float) or (isinstance(v, str) and len(v) <= 60):
                    if len(k) <= 8 and k.upper() not in hdu.header:
                        hdu.header[k.upper()] = v
            text = json.dumps(info, separators=(",", ":"))
            for i in range(0, len(text), 60):
                hdu.header.add_comment("SPOTMETA " + text[i : i + 60])
            fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(tmp, overwrite=True)
        else:
            t.meta.update(info)
            t.write(tmp, format="ascii.ecsv", overwrite=True)


def _fits_header_cards(header, meta: dict | None) -> None:
    """Short settings as keywords, the whole run description as ``COMMENT SPOTMETA``."""
    from spotcli.io.writers import to_jsonable

    info = to_jsonable({k: v for k, v in (meta or {}).items() if k != "units"}, finite=True)
    for k, v in info.items():
        if isinstance(v, bool | int | float) or (isinstance(v, str) and len(v) <= 60):
            if len(k) <= 8 and k.upper() not in header:
                header[k.upper()] = v
    text = json.dumps(info, separators=(",", ":"))
    for i in range(0, len(text), 60):
        header.add_comment("SPOTMETA " + text[i : i + 60])


def _fits_format(f, widths: dict) -> tuple[str, str]:
    """(TFORM, big-endian numpy dtype) of a pyarrow field."""
    import pyarrow as pa

    t = f.type
    if pa.types.is_boolean(t):
        return "L", "u1"
    if pa.types.is_floating(t):
        return ("E", ">f4") if t.bit_width == 32 else ("D", ">f8")
    if pa.types.is_integer(t):
        bits = t.bit_width
        if bits == 8 and not pa.types.is_signed_integer(t):
            return "B", "u1"
        return {16: ("I", ">i2"), 32: ("J", ">i4")}.get(bits, ("K", ">i8"))
    w = max(widths.get(f.name, 1), 1)
    return f"{w}A", f"S{w}"


def _write_fits_stream(spool: str, tmp: str, schema, widths: dict, meta: dict | None) -> None:
    """A FITS file (empty primary HDU + one SPOTS binary table) written from the
    spooled rows one batch at a time: the header comes from astropy for a table
    of no rows, with NAXIS2 set; the rows are big-endian records (FITS 4.0 sec. 7.3),
    strings NUL-padded, logicals 'T'/'F'. Memory: one batch."""
    import pyarrow.parquet as pq
    from astropy.io import fits

    from spotcli.io.readers import quiet_astropy

    forms = [_fits_format(f, widths) for f in schema]
    units = _units(schema.names, meta)
    rec = np.dtype([(f.name, nd) for f, (_, nd) in zip(schema, forms, strict=True)])
    src = pq.ParquetFile(spool)
    nrows = src.metadata.num_rows
    with quiet_astropy():
        cols = [
            fits.Column(name=f.name, format=tf, unit=units.get(f.name) or None)
            for f, (tf, _) in zip(schema, forms, strict=True)
        ]
        hdu = fits.BinTableHDU.from_columns(cols, nrows=0, name="SPOTS")
        hdr = hdu.header
        hdr["NAXIS2"] = nrows
        _fits_header_cards(hdr, meta)
        head = fits.PrimaryHDU().header.tostring().encode() + hdr.tostring().encode()
    assert hdr["NAXIS1"] == rec.itemsize
    with open(tmp, "wb") as fh:
        fh.write(head)
        for batch in src.iter_batches(batch_size=65536):
            out = np.empty(batch.num_rows, dtype=rec)
            for i, f in enumerate(schema):
                v = batch.column(i).to_numpy(zero_copy_only=False)
                tf = forms[i][0]
                if tf == "L":
                    out[f.name] = np.where(v.astype(bool), ord("T"), ord("F"))
                elif tf.endswith("A"):
                    out[f.name] = [b"" if x is None else str(x).encode() for x in v]
                else:
                    out[f.name] = v
            fh.write(out.tobytes())
        size = nrows * rec.itemsize
        fh.write(b"\0" * (-size % 2880))
        fh.flush()
        os.fsync(fh.fileno())


def fits_table_meta(path) -> dict:
    """The run description stored in a spotcli FITS table (the SPOTMETA comment cards)."""
    from astropy.io import fits

    with fits.open(os.fspath(path)) as hdul:
        cards = [
            str(c)[len("SPOTMETA ") :]
            for c in hdul[1].header.get("COMMENT", [])
            if str(c).startswith("SPOTMETA ")
        ]
    return json.loads("".join(cards)) if cards else {}


class TableWriter:
    """Streaming table output; see :func:`open_table`."""

    def __init__(self, path, fmt: str | None = None, meta: dict | None = None, append=False):
        self.path = os.fspath(path)
        self.fmt = table_format(self.path, fmt)
        self.meta = dict(meta or {})
        self.append = append
        self.rows = 0
        self.closed = False
        self.broken_pipe = False
        self._names = None
        self._pending: list = []  # ECSV rows (as pyarrow tables)
        self._spool = None  # FITS: rows spooled to a Parquet file, written out at close
        self._widths: dict[str, int] = {}  # FITS: the longest string (bytes) per column
        self._pq = None
        self._fh = None
        self.tmp = None
        self.special = False
        self._target = self.path
        if self.path == "-":
            if self.fmt != "csv":
                raise OutputError("-", f"stdout takes CSV only, not {self.fmt}")
            self._fh = sys.stdout.buffer
            return
        folder = _check_destination(self.path)
        from spotcli.io.writers import is_special, replace_target

        #: an existing device / FIFO / socket: written in place, never renamed onto
        self.special = is_special(self.path)
        if self.special and not append:
            if self.fmt == "csv":  # streamed straight into it
                try:
                    self._fh = open(self.path, "wb")  # noqa: SIM115
                except OSError as exc:
                    raise _output_error(self.path, exc) from None
                return
            # Parquet/FITS/ECSV: built in the system temp folder, copied in at close
            fd, self.tmp = tempfile.mkstemp(prefix="spotcli-", suffix=".tmp")
            os.close(fd)
            return
        if append:
            if self.fmt != "csv":
                raise OutputError(self.path, "appending works for CSV only")
            try:
                self._fh = open(self.path, "ab")
            except OSError as exc:
                raise _output_error(self.path, exc) from None
            if not self.special and self._fh.tell() > 0:
                import pandas as pd

                with contextlib.suppress(Exception):
                    self._names = list(pd.read_csv(self.path, nrows=0).columns)
            return
        # a symlink: its target is replaced, the link stays
        self._target = replace_target(self.path)
        folder = os.path.dirname(os.path.abspath(self._target))
        base = os.path.basename(self._target)
        try:
            fd, self.tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=".tmp", dir=folder)
        except OSError as exc:
            raise _output_error(self.path, exc) from None
        os.close(fd)
        if self.fmt == "csv":
            self._fh = open(self.tmp, "wb")

    # -- writing
    def write(self, df) -> None:
        """Append rows (a DataFrame or a dict of equal-length columns)."""
        if self.closed or self.broken_pipe:
            return
        texts: list = []
        t = _arrow_table(df, texts)
        if self._names is None:
            self._names = list(t.column_names)
            header = True
        elif t.num_rows == 0:
            return
        else:
            if list(t.column_names) != self._names:
                t = _reorder(t, self._names)
                texts = None  # columns dropped: the quoting check reads the table
            header = False
        try:
            if self.fmt == "csv":
                data = (_csv_header(self._names) if header else b"") + (
                    _csv_bytes(t, _quoting(t, texts)) if t.num_rows else b""
                )
                self._put(data)
            elif self.fmt == "parquet":
                import pyarrow.parquet as pq

                if self._pq is None:
                    self._schema = t.schema.with_metadata(_pq_meta(self.meta))
                    self._pq = pq.ParquetWriter(self.tmp, self._schema)
                if t.num_rows or self.rows == 0:
                    self._pq.write_table(t.cast(self._schema))
            elif self.fmt == "fits":
                self._spool_rows(t)
            else:
                self._pending.append(t)
        except BrokenPipeError as exc:
            self._broken(exc)
            return
        except OSError as exc:
            self.abort()
            raise _output_error(self.path, exc) from None
        self.rows += t.num_rows

    def write_rows(self, data: bytes, nrows: int, names) -> None:
        """Append CSV rows already formatted by :func:`csv_rows` (columns ``names``,
        the header first if nothing was written yet); the same bytes as
        :meth:`write` of those rows."""
        if self.closed or self.broken_pipe:
            return
        if self.fmt != "csv":
            raise ValueError(f"formatted CSV rows cannot go into a {self.fmt} table")
        head = b""
        if self._names is None:
            self._names = list(names)
            head = _csv_header(self._names)
        elif nrows == 0:
            return
        try:
            self._put(head + data if head else data)
        except BrokenPipeError as exc:
            self._broken(exc)
            return
        except OSError as exc:
            self.abort()
            raise _output_error(self.path, exc) from None
        self.rows += nrows

    def _put(self, data) -> None:
        self._fh.write(data)
        if self.path == "-" or self.append:
            self._fh.flush()

    def _broken(self, exc) -> None:
        if self.path != "-":  # a FIFO whose reader went away: an output error
            self.abort()
            raise _output_error(self.path, exc) from None
        self._pipe_closed()

    def _spool_rows(self, t) -> None:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        if self._spool is None:
            self._spool_schema = t.schema
            self._spool = pq.ParquetWriter(self.tmp + ".spool", t.schema)
        t = t.cast(self._spool_schema)
        for f in t.schema:
            if pa.types.is_string(f.type) and t.num_rows:
                w = pc.max(pc.binary_length(t.column(f.name))).as_py() or 0
                self._widths[f.name] = max(self._widths.get(f.name, 1), w)
        self._spool.write_table(t)

    def _pipe_closed(self) -> None:
        """stdout's reader went away: stop writing, and keep Python quiet at exit."""
        self.broken_pipe = True
        with contextlib.suppress(OSError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)

    def close(self, to: str | None = None) -> str | None:
        """Finish the file and move it onto the destination (or onto ``to``). Returns the path."""
        if self.closed:
            return None
        self.closed = True
        dest = self.path if to is None or self.special else os.fspath(to)
        try:
            if self.path == "-":
                if not self.broken_pipe:
                    if self._names is None:
                        self._fh.write(b"")
                    with contextlib.suppress(BrokenPipeError):
                        self._fh.flush()
                return None
            if self.fmt == "csv":
                if self._names is None and not self.append:
                    self._fh.write(b"")  # no rows, no columns: an empty file
                self._fh.flush()
                if not self.append and not self.special:
                    os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None
                if self.append or self.special:
                    return dest
            elif self.fmt == "parquet":
                if self._pq is None:
                    import pyarrow as pa
                    import pyarrow.parquet as pq

                    pq.write_table(pa.table({}), self.tmp)
                else:
                    self._pq.close()
            elif self.fmt == "fits":
                if self._spool is None:
                    _write_astropy(_empty_frame(self._names), self.tmp, "fits", self.meta)
                else:
                    self._spool.close()
                    self._spool = None
                    _write_fits_stream(
                        self.tmp + ".spool", self.tmp, self._spool_schema, self._widths, self.meta
                    )
                    os.unlink(self.tmp + ".spool")
            else:
                import pyarrow as pa

                df = (
                    pa.concat_tables(self._pending).to_pandas()
                    if self._pending
                    else _empty_frame(self._names)
                )
                self._pending = []
                _write_astropy(df, self.tmp, self.fmt, self.meta)
            if self.special:
                from spotcli.io.writers import copy_into

                copy_into(self.tmp, dest)  # OutputError naming dest
                self._drop()
                return dest
            real = self._target if to is None else dest
            mode = os.stat(real).st_mode & 0o7777 if os.path.exists(real) else 0o666 & ~_umask()
            os.chmod(self.tmp, mode)
            try:
                os.replace(self.tmp, real)
            except OSError as exc:
                if exc.errno != errno.EXDEV:  # a partial file beside a link to another disk
                    raise
                import shutil

                shutil.move(self.tmp, real)
            self.tmp = None
            return dest
        except OSError as exc:
            self._drop()
            raise _output_error(dest, exc) from None
        except BaseException:
            self._drop()
            raise

    def abort(self) -> None:
        """Drop what was written; the destination is left as it was."""
        self.closed = True
        self._drop()

    def _drop(self) -> None:
        with contextlib.suppress(Exception):
            if self._pq is not None:
                self._pq.close()
        with contextlib.suppress(Exception):
            if self._fh is not None and self.path != "-":
                self._fh.close()
        with contextlib.suppress(Exception):
            if self._spool is not None:
                self._spool.close()
        self._fh = None
        if self.tmp is not None:
            for p in (self.tmp, self.tmp + ".spool"):
                with contextlib.suppress(OSError):
                    os.unlink(p)
            self.tmp = None

    def __enter__(self):
        return self

    def __exit__(self, et, ev, tb):
        if et is None:
            self.close()
        else:
            self.abort()


def _reorder(t, names):
    import pyarrow as pa

    cols = []
    for n in names:
        if n in t.column_names:
            cols.append(t.column(n))
        else:
            cols.append(pa.nulls(t.num_rows))
    return pa.table(cols, names=names)


def _empty_frame(names):
    import pandas as pd

    return pd.DataFrame(columns=names or [])


def _pq_meta(meta: dict) -> dict:
    from spotcli.io.writers import to_jsonable

    return {b"spotcli": json.dumps(to_jsonable(meta, finite=True)).encode()}


def open_table(path, fmt: str | None = None, meta: dict | None = None, append: bool = False):
    """A streaming :class:`TableWriter` onto ``path`` ('-' = stdout, CSV).

    ``meta`` (the run's settings; ``"units"``: column -> unit overrides) goes into
    the FITS header, the ECSV header and the Parquet schema metadata. ``append``
    (CSV only) adds rows to an existing file, flushed at each write, with the
    header only if the file is new (``watch``). Raises OutputError at once for
    an output that cannot be written.
    """
    return TableWriter(path, fmt, meta, append)


def write_table(df, path, fmt: str | None = None, meta: dict | None = None) -> None:
    """Write a whole DataFrame atomically (``'-'``: CSV to stdout)."""
    w = open_table(path, fmt, meta)
    try:
        w.write(df)
    except BaseException:
        w.abort()
        raise
    w.close()
