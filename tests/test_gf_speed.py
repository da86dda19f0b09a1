"""The faster gf/mle path (issue 10) against the previous implementation.

The kernels of :mod:`spotcli.centroid._lm_kernel` and the driver
:func:`spotcli.centroid.gaussian.fit_batch` were reworked for speed (the
unrolled HC2 sandwich, the q = 1 least-squares evaluation, no second
Cholesky inverse, the profiles of the last accepted step reused, the kernel
module cached) with the promise of bit-identical results. The oracle is the
code of commit ``bb3d317`` loaded from git; every output column of ``gf`` and
``mle`` must be identical (NaN where NaN) on a detected frame like the
benchmark one and on the special cases (saturation, fixed widths, weights,
camera-model errors, collapse refits, bad pixels, joint groups, shapes).
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera, from_cutouts
from spotcli.centroid import gaussian
from spotcli.simulate import expose, render_frame, simulate_batch, spot_fraction


@pytest.fixture(scope="module")
def old(oracle_source):
    """``gaussian`` of the oracle commit, running the oracle's kernel module.

    The kernel source goes to a fixed temporary directory and is rewritten only
    when it differs, so numba's on-disk cache of it (keyed by path and mtime)
    saves the compilation on later runs."""
    d = Path(tempfile.gettempdir()) / f"spotcli_gf_oracle_{oracle_source.commit}"
    d.mkdir(exist_ok=True)
    kpath = d / "gf_oracle_lm_kernel.py"
    ksrc = oracle_source("spotcli/centroid/_lm_kernel.py")
    if not kpath.exists() or kpath.read_text() != ksrc:
        kpath.write_text(ksrc)
    spec = importlib.util.spec_from_file_location("gf_oracle_lm_kernel", kpath)
    k = importlib.util.module_from_spec(spec)
    sys.modules["gf_oracle_lm_kernel"] = k
    spec.loader.exec_module(k)
    src = oracle_source("spotcli/centroid/gaussian.py")
    src = src.replace('"spotcli.centroid._lm_kernel"', '"gf_oracle_lm_kernel"')
    src = src.replace(
        "from spotcli.centroid.registry import Param, register",
        "from spotcli.centroid.registry import Param\n\n"
        "def register(*a, **kw):\n    return lambda f: f",
    )
    assert '"gf_oracle_lm_kernel"' in src and "def register(" in src
    g = types.ModuleType("gf_oracle_gaussian")
    g.__file__ = str(d / "gf_oracle_gaussian.py")
    exec(compile(src, g.__file__, "exec"), g.__dict__)
    yield g
    sys.modules.pop("gf_oracle_lm_kernel", None)


def assert_identical(a: dict, b: dict):
    assert a.keys() == b.keys()
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert np.array_equal(x, y, equal_nan=True), (key, np.flatnonzero(x != y)[:5])


def both(old, method, batch, **kw):
    with np.errstate(all="ignore"):
        a = getattr(old, method)(batch, **kw)
        b = getattr(gaussian, method)(batch, **kw)
    assert_identical(a, b)
    return b


@pytest.fixture(scope="module")
def frame_batches():
    """Batches detected on a 256² frame like the benchmark's (σ 1.2, 2e4 e⁻,
    100 e⁻ sky, read noise 5 e⁻, 16 bit), with a few close pairs."""
    from spotcli.detect import detect_frame
    from spotcli.settings import Settings

    rng = np.random.default_rng(7)
    n = 40
    x = rng.uniform(12, 244, n)
    y = rng.uniform(12, 244, n)
    x[:4], y[:4] = x[4:8] + 3.5, y[4:8] + 1.0  # blends: joint fits
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    flux = np.r_[np.full(n - 3, 2e4), 1e7, 1e7, 300.0]  # two saturated, one faint
    img = expose(render_frame((256, 256), x, y, 1.2, 1.2, flux, 100.0), cam, rng, bit_depth=16)
    _, det, batches = detect_frame(img.astype(float), None, Settings(), 65535.0)
    assert det.n >= 30
    return [b for _, b in batches]


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"err": "model"},
        {"err": "robust"},
        {"weights": "camera"},
        {"sigma": 1.2},
        {"tol": 1e-3, "max_iter": 3},
        {"model": "point"},
        {"shape": "round"},
        {"shape": "elliptical"},
        {"joint": False},
    ],
)
def test_gf_frame_identical(old, frame_batches, kw):
    for b in frame_batches:
        both(old, "gf", b, **kw)


@pytest.mark.parametrize("kw", [{}, {"sigma": 1.2}, {"joint": False}])
def test_mle_frame_identical(old, frame_batches, kw):
    for b in frame_batches:
        both(old, "mle", b, **kw)


def test_frame_has_the_special_cases(old, frame_batches):
    """The frame exercises what it should: saturated spots, joint groups."""
    outs = [gaussian.gf(b) for b in frame_batches]
    assert any((o["ncomp"] > 1).any() for o in outs)
    assert any(b.saturated().any() for b in frame_batches)


@pytest.mark.parametrize("method", ["gf", "mle"])
@pytest.mark.parametrize(
    "case",
    ["camera", "undersampled", "bad_pixels", "saturated", "maxiter", "tiny", "wide"],
)
def test_cutout_cases_identical(old, method, case):
    cam = Camera(gain=2.0, read_noise=3.0, offset=50.0)
    kw = {}
    if case == "undersampled":  # collapse refits at the batch median width
        b, _ = simulate_batch(60, (7, 7), sigma=0.3, flux=3e3, background=20, seed=1)
    elif case == "bad_pixels":
        b, _ = simulate_batch(60, (9, 9), sigma=1.1, flux=5e3, background=30, seed=2, camera=cam)
        rng = np.random.default_rng(3)
        b.mask = b.mask & (rng.random(b.mask.shape) > 0.1)
    elif case == "saturated":
        b, _ = simulate_batch(
            40, (11, 11), sigma=1.5, flux=4e5, background=10, seed=4, bit_depth=12
        )
    elif case == "maxiter":
        b, _ = simulate_batch(40, (9, 9), sigma=1.2, flux=2e3, background=10, seed=5)
        kw = {"max_iter": 2}
    elif case == "tiny":  # 5x5 windows, faint: failures and edge hits
        b, _ = simulate_batch(80, (5, 5), sigma=1.0, flux=80, background=30, seed=6)
    elif case == "wide":  # wider than the window: WIDE status
        b, _ = simulate_batch(30, (7, 7), sigma=3.0, flux=2e4, background=5, seed=7)
    else:
        b, _ = simulate_batch(60, (13, 13), sigma=1.2, flux=2e4, background=100, seed=8, camera=cam)
    both(old, method, b, **kw)


def test_pairs_and_hostile_neighbours_identical(old):
    rng = np.random.default_rng(11)
    n, size = 40, 11
    c = (size - 1) / 2
    x1, y1 = c + rng.uniform(-0.5, 0.5, n), c + rng.uniform(-0.5, 0.5, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    x2, y2 = x1 + 3.0 * np.cos(ang), y1 + 3.0 * np.sin(ang)
    f = spot_fraction(np.r_[x1, x2], np.r_[y1, y2], 1.2, 1.2, (size, size))
    adu = expose(5000.0 * (f[:n] + f[n:]) + 10.0, Camera(read_noise=3.0), rng)
    b = from_cutouts(adu, background=10.0, noise=np.sqrt(19.0))
    nb = np.stack([np.round(x2), np.round(y2)], axis=1)[:, None, :]
    nb[::5] = np.nan  # some without a neighbour
    nb[1::7] = [[c, c]]  # on the spot's own peak: ignored
    b.neighbors = nb
    for kw in ({}, {"shape": "round"}, {"max_group": 1}, {"sigma": 1.2}):
        both(old, "gf", b, **kw)
    both(old, "mle", b)


def test_start_and_noise_free_identical(old):
    h = w = 9
    rng = np.random.default_rng(12)
    x = 4 + rng.uniform(-1, 1, 20)
    y = 4 + rng.uniform(-1, 1, 20)
    data = 3000.0 * spot_fraction(x, y, 1.1, 1.3, (h, w), "integrated") + 5.0
    b = from_cutouts(data, background=5.0)
    start = np.c_[
        np.full(20, 2500.0), x + 0.2, y - 0.1, np.full(20, 1.0), np.full(20, 1.0), np.full(20, 4.0)
    ]
    a = old.fit_batch(b, start=start)
    assert_identical(a, gaussian.fit_batch(b, start=start))
    both(old, "gf", b)


@pytest.fixture(scope="module")
def old_crlb(oracle_source):
    """``spotcli.crlb`` of the oracle commit (numpy only)."""
    m = types.ModuleType("gf_oracle_crlb")
    m.__file__ = "gf_oracle_crlb.py"
    exec(compile(oracle_source("spotcli/crlb.py"), m.__file__, "exec"), m.__dict__)
    return m


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"mask": True},
        {"fit_sigma": "round"},
        {"fit_sigma": False, "sampling": "point"},
        {"shot_noise": False},
        {"fit_sigma": "round", "sampling": "point", "mask": True},
    ],
)
def test_fisher_kernel_identical(old_crlb, kw):
    """The numba Fisher matrices equal the numpy ones bit for bit (also with NaN
    inputs, zero variance and negative model values)."""
    from spotcli.crlb import fisher

    rng = np.random.default_rng(13)
    k, h, w = 40, 9, 11
    x, y = rng.uniform(2, 8, k), rng.uniform(2, 6, k)
    sx, sy = rng.uniform(0.3, 2, k), rng.uniform(0.3, 2, k)
    f, b, rn = rng.uniform(10, 1e5, k), rng.uniform(-50, 100, k), rng.uniform(0, 10, k)
    f[0], b[1], rn[2] = np.nan, -1e6, 0.0
    if kw.pop("mask", False):
        kw["mask"] = rng.random((k, h, w)) > 0.2
    a = old_crlb.fisher((h, w), x, y, sx, sy, f, b, rn, **kw)
    c = fisher((h, w), x, y, sx, sy, f, b, rn, **kw)
    assert c.shape == a.shape and np.array_equal(a, c, equal_nan=True)


@pytest.mark.parametrize("kw", [{}, {"sigma": 1.2}, {"shape": "round"}, {"model": "point"}])
def test_crlb_columns_identical(old_crlb, frame_batches, kw):
    """``add_crlb`` on the detected frame (saturated pixels masked) as before."""
    from spotcli.crlb import add_crlb, crlb_options

    for b in frame_batches:
        with np.errstate(all="ignore"):
            out = gaussian.gf(b, **kw)
            a = old_crlb.add_crlb(b, dict(out), **crlb_options("gf", kw))
            c = add_crlb(b, dict(out), **crlb_options("gf", kw))
        for key in ("crlb_x", "crlb_y"):
            assert np.array_equal(a[key], c[key], equal_nan=True), key
        assert np.isfinite(c["crlb_x"]).sum() > 0.8 * b.n
