"""numba set-up shared by every kernel module: a writable cache and a one-time note.

numba compiles a kernel on its first call and caches the machine code on disk
(``cache=True``), next to the source in ``__pycache__``. Two things go wrong
for a user: the first run of gf/fgf/... sits silent for ~10 s, and when the
package directory is not writable (a system or container install) nothing is
cached and every run compiles again.

* :func:`configure` (call before numba is imported; :func:`kernels` does it)
  points ``NUMBA_CACHE_DIR`` at the user cache directory
  (``$XDG_CACHE_HOME/spotcli/numba``, ``~/.cache/spotcli/numba``;
  ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%`` on Windows) when the package
  directory is not writable. An explicit ``NUMBA_CACHE_DIR`` is respected.
* :func:`announce` is called with the dispatchers a method is about to run:
  when none of them has a valid cache entry it prints, once per process and
  method, ``note: compiling numba kernels for <method> (first run only, ~10 s)``
  to the notify callback (:func:`set_notify`; default one stderr line).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path

_notify: Callable[[str], None] | None = None
_said: set[str] = set()
_checked: dict[object, bool] = {}


def set_notify(fn: Callable[[str], None] | None) -> None:
    """Route the compile note to ``fn`` (``None``: one line on stderr)."""
    global _notify
    _notify = fn


def user_cache_dir() -> Path:
    """The per-user cache directory of spotcli (not created)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = str(Path.home() / "Library" / "Caches")
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "spotcli"


def _writable(d: Path) -> bool:
    """True if numba could write its cache in ``d`` (created if missing)."""
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(d, os.W_OK | os.X_OK)


def configure() -> str | None:
    """Choose the numba cache directory; returns it (``None`` = numba's default,
    next to the sources). Reloads numba's configuration if it is imported."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    here = Path(__file__).resolve().parent
    if all(_writable(d / "__pycache__") for d in (here, here / "centroid")):
        return None
    target = user_cache_dir() / "numba"
    if not _writable(target):
        return None  # nowhere to cache: numba compiles in memory each run
    os.environ["NUMBA_CACHE_DIR"] = str(target)
    if "numba" in sys.modules:
        sys.modules["numba"].config.reload_config()
    return str(target)


def kernels(module: str):
    """Import a kernel module after :func:`configure` (use this, not a bare import)."""
    configure()
    return importlib.import_module(module)


def _cached(dispatcher) -> bool:
    """Whether numba has a valid on-disk cache entry for ``dispatcher``."""
    key = dispatcher  # dispatchers live as long as their module: no id() reuse
    if key not in _checked:
        try:
            # numba's own index check: empty when missing or stale (source changed)
            _checked[key] = bool(dispatcher._cache._cache_file._load_index())
        except Exception:  # private numba API moved: assume cached, stay quiet
            _checked[key] = True
    return _checked[key]


def announce(method: str, *dispatchers) -> None:
    """Say once per process that ``method``'s kernels compile now: none of them is cached."""
    if method in _said:
        return
    # any kernel of the group cached: not a first run (a kernel these frames never
    # needed has no cache entry, and would otherwise bring the note on every run)
    if not dispatchers or any(_cached(d) for d in dispatchers):
        _said.add(method)
        return
    _said.add(method)
    msg = f"note: compiling numba kernels for {method} (first run only, ~10 s)"
    if _notify is not None:
        _notify(msg)
    else:
        print(msg, file=sys.stderr)
