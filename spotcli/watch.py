"""Live folder mode (``spotcli watch``): centroid each frame file as it lands.

The frames already in the folder are processed first (in natural order), then
each new file once it is complete, each with one call of
:func:`spotcli.pipeline.execute` (``output=None``); its rows are appended at
once to the output table (CSV, flushed) with the global ``frame`` index
continuing across files. Parameters a method tunes on its first frames (the
``tc`` template σ) are fixed from the first file and reused for every later one.

A file counts as complete when its size and modification time have not
changed for ``settle`` seconds (cameras and copy tools write in pieces).
Hidden and partial names are never read: a leading ``.``, a trailing ``~``, or
the suffixes ``.part``, ``.partial``, ``.tmp``, ``.crdownload``, ``.swp`` (write
to such a name and rename when done: the rename makes the file appear complete).
A file that cannot be read is skipped, named once, and the watch goes on;
Ctrl-C or SIGTERM ends it with every row written so far kept (the file being
processed at that moment is not written).

Mechanism: polling ``os.scandir`` every ``poll`` seconds. The settle check has
to look at the file's size over time whatever tells us it exists, so an
inotify/watchdog event would save at most one poll interval (0.2 s by
default) against a settle time of 0.5 s; polling needs no dependency and also
works on network shares (NFS/SMB), where inotify sees no remote writes.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from spotcli.errors import InputError, Interrupted, OutputError, SpotcliError

PARTIAL_SUFFIXES = (".part", ".partial", ".tmp", ".crdownload", ".swp", ".download")


def ignored(name: str) -> bool:
    """Hidden or partial file names that the watch never reads."""
    low = name.lower()
    return name.startswith(".") or name.endswith("~") or low.endswith(PARTIAL_SUFFIXES)


@dataclass
class FileDone:
    """One processed (or skipped) file."""

    file: str
    frames: int = 0
    spots: int = 0
    failed: int = 0
    first_frame: int = 0
    seconds: float = 0.0  #: processing time
    latency: float = 0.0  #: from the file's last modification to its rows flushed
    skipped: str | None = None  #: why the file (or some of its frames) was skipped


@dataclass
class WatchResult:
    output: str
    files: list = field(default_factory=list)  #: FileDone, in processing order
    frames: int = 0
    spots: int = 0
    failed: int = 0
    skipped: list = field(default_factory=list)  #: (file, problem)
    tuned: dict = field(default_factory=dict)  #: parameters fixed from the first file
    interrupted: bool = False


class _Stop(Exception):
    pass


class _Guard:
    """SIGINT/SIGTERM → KeyboardInterrupt, deferred while rows are being written."""

    def __init__(self):
        self.depth = 0
        self.pending = False

    def handler(self, signum, frame):
        if self.depth:
            self.pending = True
        else:
            raise KeyboardInterrupt

    def __enter__(self):
        self.depth += 1

    def __exit__(self, *exc):
        self.depth -= 1
        if not self.depth and self.pending:
            self.pending = False
            raise KeyboardInterrupt
        return False


def scan(folder: str, skip=frozenset()) -> dict[str, tuple[int, int]]:
    """Candidate frame files of ``folder`` not in ``skip``: path → (size, mtime_ns)."""
    from spotcli.io.formats import is_image_name

    out = {}
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        raise InputError(folder, "the folder disappeared") from None
    for e in entries:
        if e.path in skip or ignored(e.name) or not is_image_name(e.name):
            continue
        try:
            if not e.is_file():
                continue
            st = e.stat()
        except OSError:  # vanished between listing and stat
            continue
        out[e.path] = (st.st_size, st.st_mtime_ns)
    return out


def check_options(output, poll: float, settle: float, folder=None) -> None:
    """Refuse what would only fail after the watch has started: a missing
    ``folder``; a ``poll`` or ``settle`` time that is NaN, infinite or not
    positive (``settle`` may be 0); an output into a missing folder; and an
    output the watch cannot append to (rows are appended as CSV text, so a
    .parquet/.fits/.ecsv/.gz name would get plain CSV inside)."""
    import math

    from spotcli.errors import OutputError, ParameterError
    from spotcli.io.tables import table_format

    if folder is not None and not os.path.isdir(folder):
        raise InputError(folder, "not a folder" if os.path.exists(folder) else "no such folder")
    for name, value, low in (("poll", poll, "> 0"), ("settle", settle, ">= 0")):
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParameterError(name, f"must be a number of seconds, got {value!r}") from None
        if not math.isfinite(v):
            raise ParameterError(name, f"must be a finite number, got {value}")
        if v < 0 or (name == "poll" and v == 0):
            raise ParameterError(name, f"must be {low} seconds, got {value}")
    fmt = table_format(output)
    name = os.fspath(output)
    if os.path.isdir(name):
        raise OutputError(name, "cannot write: it is a directory (give a file name)")
    parent = os.path.dirname(os.path.abspath(name))
    if not os.path.isdir(parent):
        raise OutputError(name, f"cannot write: folder {parent} does not exist")
    if fmt != "csv" or name.lower().endswith(".gz"):
        kind = "gzip" if fmt == "csv" else fmt
        raise OutputError(
            name,
            f"watch appends CSV only (this name means {kind}); write to a .csv and convert the"
            " table afterwards",
        )


def watch(
    folder,
    output,
    method: str | None = "cg",
    params: dict | None = None,
    *,
    poll: float = 0.2,
    settle: float = 0.5,
    existing: bool = True,
    stop: Callable[[], bool] | None = None,
    on_file: Callable[[FileDone, WatchResult], None] | None = None,
    on_idle: Callable[[WatchResult], None] | None = None,
    warn: Callable[[str], None] | None = None,
    notify: Callable[[str], None] | None = None,
    **settings,
) -> WatchResult:
    """Watch ``folder`` and append every frame's rows to ``output`` (CSV) until
    ``stop()`` is true or Ctrl-C / SIGTERM. ``existing=False`` skips the files
    already there. ``on_file`` is called after each file, ``on_idle`` after
    each poll without work (for a live display). ``settings`` and ``params`` as
    for :func:`spotcli.pipeline.execute`. Returns a :class:`WatchResult`
    (``interrupted`` when ended by a signal: the normal end of a watch)."""
    from spotcli.io.paths import natural_key
    from spotcli.io.tables import open_table
    from spotcli.pipeline import execute

    warn, notify = _once(warn), _once(notify)  # one line per message for the whole watch
    folder = os.fspath(folder)
    check_options(output, poll, settle, folder)
    out_abs = os.path.abspath(os.fspath(output))
    params = dict(params or {})
    writer = open_table(output, "csv", append=True)
    result = WatchResult(output=os.fspath(output))
    offset = _next_frame(out_abs)
    done: set[str] = set()
    if not existing:
        done |= set(scan(folder))
    seen: dict[str, tuple[int, int]] = {}

    guard = _Guard()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, guard.handler)
        except ValueError:  # not the main thread: no signal handling
            break
    job = {  # what every file's _process shares
        "guard": guard,
        "execute": execute,
        "method": method,
        "params": params,
        "settings": settings,
        "writer": writer,
        "result": result,
        "warn": warn,
        "notify": notify,
    }
    try:
        while True:
            if stop is not None and stop():
                break
            now = time.time_ns()
            cur = scan(folder, done)
            ready = []
            for path, (size, mtime) in cur.items():
                if path in done or os.path.abspath(path) == out_abs:
                    continue
                prev = seen.get(path)
                seen[path] = (size, mtime)
                stable = prev == (size, mtime) or (prev is None and existing)
                if size > 0 and stable and (now - mtime) >= settle * 1e9:
                    ready.append(path)
            ready.sort(key=lambda p: (cur[p][1], natural_key(os.path.basename(p))))
            if existing and not result.files:
                ready.sort(key=lambda p: natural_key(os.path.basename(p)))
            if not ready:
                if on_idle is not None:
                    on_idle(result)
                time.sleep(poll)
                continue
            for path in ready:
                done.add(path)
                seen.pop(path, None)
                fd = _process(path, cur[path][1], offset, **job)
                offset = max(offset, fd.first_frame + fd.frames)
                if on_file is not None:
                    on_file(fd, result)
                if stop is not None and stop():
                    raise _Stop
    except (KeyboardInterrupt, Interrupted):
        result.interrupted = True
    except _Stop:
        pass
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        writer.close()
    return result


def _process(
    path,
    mtime_ns,
    offset,
    *,
    guard,
    execute,
    method,
    params,
    settings,
    writer,
    result,
    warn,
    notify,
) -> FileDone:
    """One file through the pipeline; its rows appended and flushed."""
    import numpy as np

    t0 = time.time()
    fd = FileDone(file=path, first_frame=offset)
    say = warn
    if result.tuned:  # the pipeline re-checks tuning on every call; those lines are not news
        out = warn if warn is not None else (lambda m: print(f"warning: {m}", file=sys.stderr))

        def say(msg):
            if not msg.startswith("tuned "):
                out(msg)

    try:
        run = execute(
            [path], method, params, output=None, jobs=1, warn=say, notify=notify, **settings
        )
    except Interrupted:
        raise
    except OutputError:
        raise
    except SpotcliError as exc:
        fd.skipped = exc.problem
        result.skipped.append((path, exc.problem))
        fd.seconds = time.time() - t0
        result.files.append(fd)
        return fd
    if run.calibrated and not result.tuned:
        result.tuned = dict(run.calibrated)
        params.update(run.calibrated)  # tuned once, reused for every later file
    for sk in run.skipped:
        problem = getattr(sk, "problem", str(sk))
        fd.skipped = problem
        result.skipped.append((path, problem))
    table = run.table
    if table is not None and len(table):
        table = table.copy()
        table["frame"] = table["frame"].to_numpy(np.int64) + offset
        with guard:  # a signal now would cut a CSV line in half: it waits for the flush
            writer.write(table)
    n_in_file = _frames_in(run, table)
    fd.frames = n_in_file
    fd.spots = 0 if table is None else len(table)
    fd.failed = int(run.failed)
    fd.seconds = time.time() - t0
    fd.latency = time.time() - mtime_ns / 1e9
    result.frames += int(run.frames)
    result.spots += fd.spots
    result.failed += fd.failed
    result.files.append(fd)
    return fd


def _once(fn):
    """``fn`` called at most once per distinct message (None stays None)."""
    if fn is None:
        return None
    seen: set[str] = set()

    def call(msg):
        if msg not in seen:
            seen.add(msg)
            fn(msg)

    return call


def _frames_in(run, table) -> int:
    """Frames the file held (processed or skipped), for the next file's frame offset."""
    n = int(run.frames) + sum(int(getattr(s, "frames", None) or 0) for s in run.skipped)
    if table is not None and len(table):
        n = max(n, int(table["frame_in_file"].max()) + 1)
    return n


def _next_frame(path: str) -> int:
    """Continue the global frame index of an output that already has rows."""
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return 0
    try:
        import pandas as pd

        f = pd.read_csv(path, usecols=["frame"])["frame"]
        return int(f.max()) + 1 if len(f) else 0
    except Exception:  # unreadable or no frame column: start at 0 (the writer will complain)
        return 0
