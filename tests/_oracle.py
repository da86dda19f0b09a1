"""Code of an earlier commit, for the speed tests' bit-identity checks.

A speed rewrite is checked against the code it replaced, run in the same process on
the same machine (float last bits are the machine's, so results recorded elsewhere
cannot be compared bit for bit): ``git_show`` reads a file as of a commit, and
``file_module`` loads it as a module from a file, so numba caches its kernels.
A test that needs a missing commit (a shallow clone, a source archive) is skipped.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def git_show(commit: str, path: str) -> str:
    """``path`` (relative to the repository) as of ``commit``."""
    try:
        return subprocess.run(
            ["git", "show", f"{commit}:{path}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"commit {commit} is not available (shallow clone?)")


def file_module(commit: str, path: str, name: str, replace=()) -> types.ModuleType:
    """``path`` as of ``commit``, imported as module ``name`` from a file in a fixed
    temporary directory (rewritten only when it differs, so numba's on-disk cache of
    its kernels is reused by later runs). ``replace``: ``(old, new)`` edits of the
    source, each of which must apply (e.g. the name of the kernel module it loads)."""
    src = git_show(commit, path)
    for old, new in replace:
        assert old in src, f"{commit}:{path} has no {old!r}"
        src = src.replace(old, new)
    d = Path(tempfile.gettempdir()) / f"spotcli_oracle_{commit}"
    d.mkdir(exist_ok=True)
    fpath = d / f"{name}.py"
    if not fpath.exists() or fpath.read_text() != src:
        fpath.write_text(src)
    spec = importlib.util.spec_from_file_location(name, fpath)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses and numba look their module up
    spec.loader.exec_module(mod)
    return mod
