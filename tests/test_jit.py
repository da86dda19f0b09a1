"""spotcli.jit: the first-compile note and a writable numba cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from spotcli import jit

ROOT = Path(__file__).resolve().parents[1]


def test_announce_says_once_per_method_and_only_when_not_cached(monkeypatch):
    said = []
    monkeypatch.setattr(jit, "_said", set())
    monkeypatch.setattr(jit, "_checked", {})
    jit.set_notify(said.append)
    try:

        class Cold:  # a dispatcher without a valid cache entry
            class _cache:
                class _cache_file:
                    @staticmethod
                    def _load_index():
                        return {}

        class Warm:
            class _cache:
                class _cache_file:
                    @staticmethod
                    def _load_index():
                        return {"sig": "entry"}

        jit.announce("gf", Warm())
        jit.announce("fgf", Cold())
        jit.announce("fgf", Cold())
        assert said == ["note: compiling numba kernels for fgf (first run only, ~10 s)"]
    finally:
        jit.set_notify(None)


def test_read_only_package_caches_under_the_user_cache_dir(tmp_path):
    """A copy of the package in a read-only directory: the first run compiles
    into $XDG_CACHE_HOME/spotcli/numba and says so once on stderr; the second
    run loads the cache and says nothing."""
    import shutil

    pkg = tmp_path / "site"
    shutil.copytree(ROOT / "spotcli", pkg / "spotcli", ignore=shutil.ignore_patterns("__pycache__"))
    for d, _, _ in os.walk(pkg):
        os.chmod(d, 0o555)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(pkg), XDG_CACHE_HOME=str(tmp_path / "cache"), NUMBA_NUM_THREADS="1")
    code = ""
    if hasattr(os, "geteuid") and os.geteuid() == 0:  # root writes through chmod 555
        code = (
            f"import spotcli.jit as j; w = j._writable;"
            f"j._writable = lambda d: not str(d).startswith({str(pkg)!r}) and w(d);"
        )
    code += (
        "import numpy as np; from spotcli.batch import from_cutouts; from spotcli.centroid import run;"
        "yy, xx = np.mgrid[0:7, 0:7]; d = 100 * np.exp(-((xx - 3.2)**2 + (yy - 2.9)**2) / 2) + 5;"
        "print(run('eiwa', from_cutouts(d[None], background=5.0, noise=1.0))['x'][0])"
    )
    try:
        runs = [
            subprocess.run(
                [sys.executable, "-c", code],
                env=env,
                cwd=tmp_path,
                capture_output=True,
                text=True,
                timeout=300,
            )
            for _ in range(2)
        ]
    finally:
        for d, _, _ in os.walk(pkg):
            os.chmod(d, 0o755)
    for r in runs:
        assert r.returncode == 0, r.stderr
        assert abs(float(r.stdout) - 3.2) < 0.1
    assert runs[0].stderr.count("note: compiling numba kernels for eiwa") == 1, runs[0].stderr
    assert "note:" not in runs[1].stderr
    assert any((tmp_path / "cache" / "spotcli" / "numba").rglob("*.nbi"))
    assert not list((pkg / "spotcli").rglob("*.nbi"))
    assert np.isfinite(float(runs[1].stdout))
