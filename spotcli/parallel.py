"""Running units of work on a process pool or a Dask cluster, results in input order.

The unit of work is a list of ``(source, start, stop)`` frame ranges
(:func:`spotcli.pipeline.make_units`); a worker reads its frames itself and
returns their rows as numpy columns. At most ``2 × workers`` units are in flight,
so memory is bounded by the jobs in flight, not by the run's length. Results
are yielded in submission order, whatever order they finish in, which is what
makes the output byte-identical to a serial run.

- ``jobs == 1`` and no scheduler: in this process, no pool.
- ``jobs > 1``: a :class:`concurrent.futures.ProcessPoolExecutor` (fork start
  on Linux; the job description is sent once per worker). Workers ignore
  SIGINT, so Ctrl-C reaches only the main process, which then stops them.
- ``scheduler="local"``: a ``dask.distributed.LocalCluster`` of ``jobs``
  single-threaded worker processes; ``scheduler="tcp://host:port"``: an
  existing cluster. The job is scattered once (broadcast); the inputs must be on
  a file system every worker sees under the same paths.
"""

from __future__ import annotations

import os
from collections import deque

#: units in flight per worker
INFLIGHT = 2


def usable_cores() -> int:
    """Cores this process may run on (``os.sched_getaffinity``; cpu_count elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def resolve_jobs(jobs) -> int:
    """``"auto"``/``None``/0 -> usable cores; otherwise a positive int."""
    from spotcli.errors import ParameterError

    if jobs is None or (isinstance(jobs, str) and jobs.strip().lower() == "auto"):
        return usable_cores()
    try:
        n = int(jobs)
    except (TypeError, ValueError):
        raise ParameterError(
            "jobs", f"expected a number of processes or 'auto', got '{jobs}'"
        ) from None
    if n == 0:
        return usable_cores()
    if n < 0:
        raise ParameterError("jobs", f"must be at least 1 (or 'auto'), got {n}")
    return n


# ---------------------------------------------------------------- worker side

_STATE: dict = {}


def _init_worker(job, sources, names, offsets) -> None:
    import signal

    from spotcli import runtime

    runtime.configure()  # a forked worker inherits the CLI's; an API host's gets its own

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the parent's handler (fork copies it)
    _STATE.update(job=job, sources=sources, names=names, offsets=offsets)


def _pool_unit(unit):
    from spotcli.pipeline import run_unit

    st = _STATE
    return run_unit(st["job"], unit, st["sources"], st["names"], st["offsets"])


def _dask_unit(ctx, unit):
    """A unit on a Dask worker (``ctx`` = the scattered (job, sources, names, offsets))."""
    from spotcli import runtime
    from spotcli.pipeline import run_unit

    runtime.configure()  # the reusing malloc (once per worker process; idempotent)

    job, sources, names, offsets = ctx
    return run_unit(job, unit, sources, names, offsets)


# ---------------------------------------------------------------- driver side


def ordered_map(job, units, sources, names, offsets, jobs: int = 1, scheduler=None, signals=None):
    """Yield :func:`spotcli.pipeline.run_unit` of every unit, in order.

    ``signals`` (the pipeline's signal state: ``.defer_all``, ``.pending``): with a
    pool or a cluster, a SIGINT/SIGTERM is only recorded by the handler (raising it
    inside the executor's locks could hang the shutdown) and is turned into
    KeyboardInterrupt here, at the next poll (every 0.1 s)."""
    from spotcli import runtime
    from spotcli.pipeline import run_unit

    runtime.release_gc()  # the CLI's start-up is over (imports, kernels): see runtime
    if scheduler:
        yield from _dask_map(job, units, sources, names, offsets, jobs, scheduler, signals)
        return
    if jobs <= 1 or len(units) <= 1:
        for u in units:
            yield run_unit(job, u, sources, names, offsets)
        return
    yield from _pool_map(job, units, sources, names, offsets, jobs, signals)


def _wait(fut, signals, timeout_error):
    """``fut.result()``, polling for a recorded signal."""
    while True:
        if signals is not None and signals.pending is not None:
            raise KeyboardInterrupt(signals.pending)
        try:
            return fut.result(timeout=0.1)
        except timeout_error:
            continue


def _mp_context():
    """fork where there is one: workers start in milliseconds with spotcli already
    imported, and a script calling the API needs no ``if __name__ == "__main__"``
    guard (forkserver and spawn re-import the main module). Workers touch no lock
    the parent's threads might hold (they never print)."""
    import multiprocessing as mp

    if "fork" in mp.get_all_start_methods():
        return mp.get_context("fork")
    return mp.get_context("spawn")  # pragma: no cover - macOS/Windows


def _pool_map(job, units, sources, names, offsets, jobs: int, signals=None):
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import TimeoutError as FutureTimeout
    from concurrent.futures.process import BrokenProcessPool

    workers = min(jobs, len(units))
    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_mp_context(),
        initializer=_init_worker,
        initargs=(job, sources, names, offsets),
    )
    pending: deque = deque()
    todo = iter(units)
    ok = False
    if signals is not None:
        signals.defer_all = True
    try:
        for u in todo:
            pending.append((u, ex.submit(_pool_unit, u)))
            if len(pending) >= INFLIGHT * workers:
                break
        while pending:
            u, fut = pending.popleft()
            try:
                res = _wait(fut, signals, FutureTimeout)
            except BrokenProcessPool:
                raise
            except Exception as exc:  # a worker-side failure of one unit: skip its files
                res = _failed_unit(u, names, exc)
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt, ex.submit(_pool_unit, nxt)))
            yield res
            res = None  # not held while waiting for the next unit
        ok = True
    except BrokenProcessPool:
        from spotcli.errors import SpotcliError

        raise SpotcliError(
            None, "a worker process died (out of memory?); rerun with fewer --jobs"
        ) from None
    finally:
        if ok:
            ex.shutdown(wait=True)
        else:
            _kill_pool(ex)


def _kill_pool(ex) -> None:
    """Stop a pool at once (interrupt): cancel queued units, terminate workers."""
    import contextlib

    procs = list(getattr(ex, "_processes", {}).values())
    with contextlib.suppress(Exception):
        # the queue's feeder thread must not block interpreter exit on dead workers
        ex._call_queue.cancel_join_thread()
    with contextlib.suppress(Exception):
        ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=1.0)
            if p.is_alive():
                p.kill()


def _failed_unit(unit, names, exc):
    from spotcli import io
    from spotcli.errors import one_line
    from spotcli.pipeline import UnitOut

    problem = f"internal error in a worker ({type(exc).__name__}: {one_line(exc, 200)})"
    frames = [io.Skipped(names[k], problem, start or None) for k, start, _ in unit]
    return UnitOut(frames, [])


def _dask_client(scheduler: str, jobs: int):
    import logging

    try:
        from distributed import Client, LocalCluster
    except ImportError:
        from spotcli.errors import ParameterError

        raise ParameterError(
            "scheduler", "needs dask.distributed: pip install 'spotcli[dask]'"
        ) from None
    if scheduler == "local":
        import signal

        # Worker processes start with SIGINT ignored (Python keeps an ignored SIGINT),
        # so Ctrl-C reaches only this process, which shuts the cluster down.
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            cluster = LocalCluster(
                n_workers=jobs,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.CRITICAL,
            )
        finally:
            signal.signal(signal.SIGINT, old)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout="10s"), None
    except Exception as exc:
        from spotcli.errors import ParameterError, one_line

        raise ParameterError(
            "scheduler",
            f"cannot connect to {scheduler} ({type(exc).__name__}: {one_line(exc, 150)})",
        ) from None


def _dask_map(job, units, sources, names, offsets, jobs: int, scheduler: str, signals=None):
    import contextlib

    from distributed import TimeoutError as DaskTimeout

    client, cluster = _dask_client(scheduler, jobs)
    done = False
    if signals is not None:
        signals.defer_all = True
    try:
        nthreads = sum(client.nthreads().values()) or 1
        ctx = client.scatter((job, sources, names, offsets), broadcast=True)
        pending: deque = deque()
        todo = iter(units)
        for u in todo:
            pending.append((u, client.submit(_dask_unit, ctx, u, pure=False)))
            if len(pending) >= INFLIGHT * nthreads:
                break
        while pending:
            u, fut = pending.popleft()
            try:
                res = _wait(fut, signals, DaskTimeout)
            except Exception as exc:
                res = _failed_unit(u, names, exc)
            finally:
                with contextlib.suppress(Exception):
                    fut.release()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt, client.submit(_dask_unit, ctx, nxt, pure=False)))
            yield res
            res = None
        done = True
    finally:
        wait = 5 if done else 1  # an interrupt must end within a second or two
        with contextlib.suppress(Exception):
            client.close(timeout=wait)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=wait)
