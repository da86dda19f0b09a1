"""Process set-up for batch runs (the CLI and its pool workers).

spotcli's parallelism is one process per job (``--jobs``), so every library that
would start threads of its own is held to one per process:

* **BLAS** (numpy's, scipy's and OpenCV's OpenBLAS, MKL, OpenMP): an idle
  OpenBLAS thread server *spins* after each call. A single ``np.dot`` on a 1 Mpx
  frame made a ``--jobs 1`` run use 1.7 cores, and two such processes on two
  cores starved each other (``--jobs 2`` no faster than ``--jobs 1``).
* **OpenCV**'s own ``parallel_for`` pool (``cv2.setNumThreads``).
* **glibc malloc**: full-frame temporaries (8 MB per 1 Mpx float64 array) are
  allocated and freed on every frame; by default each one is a fresh ``mmap``
  whose pages are faulted in and zeroed again (8-12 ms of system time per
  frame). A high mmap/trim threshold keeps freed memory in the heap for the
  next frame.

* **numba's optional extras**: at its first kernel load numba sets up CFFI support
  (``cffi.FFI()`` builds a C parser, ~70 ms) and checks for SciPy's BLAS by importing
  ``scipy.linalg`` (~90 ms). No spotcli kernel calls a CFFI function or numba's BLAS
  (``np.dot``/``np.linalg`` in a kernel), so in the CLI those two imports are
  refused when (and only when) numba's own module set-up asks for them
  (:class:`_NumbaExtras`); every other import of them works as usual, and so does
  a later kernel that needs the BLAS (numba imports it again then). Its one
  effect: numba's ``np.correlate``/``np.convolve`` would use its own loop, which no
  spotcli kernel calls. ``SPOTCLI_NUMBA_EXTRAS=1`` turns this off.

* **the cyclic garbage collector** during start-up: importing numba and loading its
  cached kernels make ~115k long-lived objects, and the full collections they trigger
  traverse them all (two per run, 18 ms and 100 ms; the second fell in the first
  unit of frames). :func:`hold_gc` (the CLI's first call) turns collection off;
  :func:`release_gc` (when the frame loop starts, :func:`spotcli.parallel.ordered_map`,
  or at once for commands without one) moves every object made so far into the
  permanent generation (``gc.freeze``) and turns collection back on, so later
  collections see only the run's own objects; forked workers inherit that (the
  pattern the ``gc.freeze`` documentation gives for fork). ``SPOTCLI_NO_GC_FREEZE=1``
  turns this off.

Environment variables the user set are respected (``setdefault``); the malloc
tuning is skipped where there is no glibc. Only the command line calls
:func:`configure`: the Python API leaves its host process alone.
"""

from __future__ import annotations

import contextlib
import os
import sys

#: thread-count variables of the BLAS/OpenMP libraries and OpenCV
THREAD_VARS = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)
#: glibc mallopt parameters (malloc.h) and the values used
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 1 << 30  # allocations below 1 GiB come from the heap
TRIM_THRESHOLD = 1 << 31  # freed heap memory is kept for reuse up to 2 GiB

_DONE = False


def configure() -> None:
    """One thread per library and a reusing allocator; idempotent. Call before
    numpy is imported for the thread limits to take effect."""
    global _DONE
    if _DONE:
        return
    _DONE = True
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    _tune_malloc()
    if not os.environ.get("SPOTCLI_NUMBA_EXTRAS") and "numba" not in sys.modules:
        sys.meta_path.insert(0, _NumbaExtras())


_GC_HELD = False


def hold_gc() -> None:
    """No cyclic garbage collection until :func:`release_gc` (the CLI's start-up only:
    the Python API never calls this)."""
    global _GC_HELD
    if _GC_HELD or os.environ.get("SPOTCLI_NO_GC_FREEZE"):
        return
    import gc

    if gc.isenabled():
        gc.disable()
        _GC_HELD = True


def release_gc() -> None:
    """After :func:`hold_gc`: freeze the objects made so far and collect again (once;
    a no-op otherwise)."""
    global _GC_HELD
    if not _GC_HELD:
        return
    _GC_HELD = False
    import gc

    gc.freeze()
    gc.enable()


class _NumbaExtras:
    """A meta-path finder refusing ``cffi`` and ``scipy.linalg`` to numba's module-level
    set-up (``numba.core.typing.cffi_utils``, ``numba.np.arraymath``); it removes
    itself once both were refused."""

    #: module -> the numba module whose set-up (module code) may not import it
    REFUSE = {"cffi": "numba.core.typing.cffi_utils", "scipy.linalg": "numba.np.arraymath"}

    def __init__(self):
        self.left = dict(self.REFUSE)

    def find_spec(self, name, path=None, target=None):
        who = self.left.get(name)
        if who is None:
            return None
        f = sys._getframe(1)
        while f is not None:
            if f.f_code.co_name == "<module>" and f.f_globals.get("__name__") == who:
                del self.left[name]
                if not self.left:
                    with contextlib.suppress(ValueError):
                        sys.meta_path.remove(self)
                raise ImportError(f"{name} is not loaded for numba by spotcli (unused)")
            f = f.f_back
        return None

    def find_module(self, name, path=None):  # pragma: no cover - Python < 3.4 protocol
        return None


def _tune_malloc() -> None:
    if not sys.platform.startswith("linux") or os.environ.get("SPOTCLI_NO_MALLOPT"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl, no libc symbol: leave malloc alone
        return
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
