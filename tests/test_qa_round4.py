"""QA guard for the per-frame speed round (issue 10, round 4): results against 22b7d57.

Digests of every output of detection (background, Detection fields, hot-pixel
mask, batches) and of the rows of ``spotcli.centroid`` / ``spotcli.detect`` on
synthetic frames of many kinds (noise only, spots, blends, saturation, hot/dead
pixels, NaN, gradient -> mesh, 8-bit, float32, huge/tiny magnitudes, tiny and
odd shapes, non-contiguous / big-endian / transposed input), recorded by
running this file's helpers on 22b7d57 (``python tests/test_qa_round4.py``
prints them). Any change of a bit fails.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import warnings

import numpy as np
import pytest

import spotcli


def _spots(h, w, n, seed, amp=800.0, sig=1.3, bg=100.0, noise=5.0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    img = bg + rng.normal(0.0, noise, (h, w))
    for _ in range(n):
        x0, y0 = rng.uniform(1, w - 2), rng.uniform(1, h - 2)
        a = amp * rng.uniform(0.3, 1.5)
        img += a * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sig**2))
    return img


@functools.cache
def _frames() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(4)
    f = {}
    b = _spots(160, 192, 40, 1)
    f["spots_u16"] = np.round(b).astype(np.uint16)
    f["noise_only"] = np.round(_spots(128, 128, 0, 2)).astype(np.uint16)
    f["blends"] = np.round(_spots(128, 128, 90, 3, sig=1.8)).astype(np.uint16)
    f["saturated"] = np.clip(np.round(_spots(128, 128, 20, 4, amp=2e4)), 0, 4095).astype(np.uint16)
    hot = np.round(_spots(128, 128, 20, 5))
    m = rng.random(hot.shape)
    hot[m < 0.015] = 65535
    hot[(m >= 0.015) & (m < 0.03)] = 0
    f["hot_3pct"] = hot.astype(np.uint16)
    nan = _spots(128, 128, 20, 6)
    nan[rng.random(nan.shape) < 0.01] = np.nan
    nan[40:43, 10:50] = np.nan
    f["nan_f64"] = nan
    yy, xx = np.mgrid[:256, :256]
    f["gradient_mesh"] = np.round(_spots(256, 256, 30, 7, bg=0.0) + 100 + 3.0 * xx).astype(
        np.uint16
    )
    f["u8"] = np.clip(_spots(96, 96, 12, 8, amp=150.0, bg=20.0, noise=2.0), 0, 255).astype(np.uint8)
    f["f32"] = b.astype(np.float32)
    f["huge"] = b * 1e200
    f["tiny"] = b * 1e-200
    f["negative"] = b - 1e4
    f["strided"] = np.round(b).astype(np.uint16)[::2, ::3]
    f["transposed"] = b.T
    f["bigendian"] = b.astype(">f8")
    f["odd_7x61"] = _spots(7, 61, 5, 9, sig=1.0)
    f["odd_3x40"] = _spots(3, 40, 2, 10, sig=0.8)
    f["tiny_5x5"] = _spots(5, 5, 1, 11, sig=0.8)
    f["quantised"] = np.round(_spots(64, 64, 4, 12, amp=30.0, bg=10.0, noise=1.0))
    return f


SETTINGS = {
    "default": {},
    "alloff": {"smooth": False, "deblend": False, "hot_pixels": False},
    "mesh": {"background": "mesh", "back_size": 32},
}
#: (frame, method, settings) for the API rows
RUNS = [(k, "detect", {}) for k in _frames()]
RUNS += [
    (k, m, {})
    for k in ("spots_u16", "blends", "hot_3pct", "nan_f64")
    for m in ("cg", "gf", "fgf", "tc")
]
RUNS += [
    ("spots_u16", m, {})
    for m in ("cgt", "wcg", "fcg", "iwcog", "mle", "ga", "eiwa", "wlc", "iso11146")
]
RUNS += [
    (k, "cg", {}) for k in ("gradient_mesh", "saturated", "f32", "strided", "huge", "tiny", "u8")
]
RUNS += [("blends", "cg", s) for s in SETTINGS.values() if s]
RUNS += [
    ("spots_u16", "gf", {"crlb": True}),
    ("hot_3pct", "mle", {"crlb": True, "gain": 2.0, "read_noise": 3.0}),
]


def _h(v) -> str:
    a = np.ascontiguousarray(v)
    if a.dtype == object:
        return hashlib.md5(repr(a.tolist()).encode()).hexdigest()[:12]
    return f"{a.dtype.str}{a.shape}:" + hashlib.md5(a.tobytes()).hexdigest()[:12]


def _digest_obj(o) -> str:
    parts = []
    if dataclasses.is_dataclass(o):
        for fld in dataclasses.fields(o):
            v = getattr(o, fld.name)
            if isinstance(v, np.ndarray):
                parts.append(f"{fld.name}={_h(v)}")
            elif isinstance(v, float | int | np.floating | np.integer):
                parts.append(f"{fld.name}={float(v).hex()}")
            elif v is None or isinstance(v, str):
                parts.append(f"{fld.name}={v}")
    return hashlib.md5(";".join(parts).encode()).hexdigest()[:16]


def detection_digest(name: str, setting: str) -> str:
    from spotcli.detect import detect_frame
    from spotcli.settings import Settings

    arr = _frames()[name]
    data = np.asarray(arr, dtype=np.float64)
    bad = ~np.isfinite(data)
    data = np.where(bad, 0.0, data)
    sat = float(np.iinfo(arr.dtype).max) if arr.dtype.kind in "ui" else np.inf
    bg, det, batches = detect_frame(
        data, bad if bad.any() else None, Settings(**SETTINGS[setting]), sat
    )
    out = [_digest_obj(bg), _digest_obj(det)]
    for idx, batch in batches:
        out.append(_h(idx) + _digest_obj(batch))
    return hashlib.md5("|".join(out).encode()).hexdigest()[:16]


def rows_digest(name: str, method: str, settings: dict) -> str:
    arr = _frames()[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if method == "detect":
            df = spotcli.detect(arr, **settings)
        else:
            df = spotcli.centroid(arr, method=method, **settings)
    parts = [",".join(df.columns)]
    for c in df.columns:
        if df[c].dtype.kind in "fiub":
            parts.append(_h(df[c].to_numpy()))
    return f"{len(df)}:" + hashlib.md5("|".join(parts).encode()).hexdigest()[:16]


DET_CASES = [
    (k, s)
    for k in _frames()
    for s in SETTINGS
    if s == "default" or k in ("spots_u16", "blends", "hot_3pct", "nan_f64")
]

#: recorded on 22b7d57 (python tests/test_qa_round4.py with that tree on PYTHONPATH)
EXPECTED_DET: dict[str, str] = {
    "spots_u16-default": "b81787d809d03a37",
    "spots_u16-alloff": "1e35e143da2cbf29",
    "spots_u16-mesh": "3a395398ac87a605",
    "noise_only-default": "4eb5b93ceb7649df",
    "blends-default": "3b89f300e8a63447",
    "blends-alloff": "dbefe74a8ef70385",
    "blends-mesh": "aecb14d35d28bfe5",
    "saturated-default": "cc9bdf8efb89fd03",
    "hot_3pct-default": "6ddcb5668a242489",
    "hot_3pct-alloff": "980148250c2d105f",
    "hot_3pct-mesh": "e3a468608c7897de",
    "nan_f64-default": "642849ad711d60b9",
    "nan_f64-alloff": "5b6e7705488dd9c3",
    "nan_f64-mesh": "63d9ed2850ce3837",
    "gradient_mesh-default": "55d191fe1ba6d899",
    "u8-default": "1936fc7ce62139da",
    "f32-default": "97cd5c6346dc902c",
    "huge-default": "52628e757a322dd6",
    "tiny-default": "4191cd082ec27bbd",
    "negative-default": "04553f68ef087291",
    "strided-default": "22fa9fc20103086f",
    "transposed-default": "a370767b25b1fb09",
    "bigendian-default": "9c3d691e7ce1bb0a",
    "odd_7x61-default": "1c526050161eda6b",
    "odd_3x40-default": "1b84f14e79248fa7",
    "tiny_5x5-default": "8b24596004c41c27",
    "quantised-default": "0c53900dd3161da5",
}
EXPECTED_ROWS: dict[str, str] = {
    "spots_u16-detect": "40:6cb4077ea057baa4",
    "noise_only-detect": "0:b12d7fdd964bf175",
    "blends-detect": "70:932777f1705bd610",
    "saturated-detect": "19:ecc7e6f52e986009",
    "hot_3pct-detect": "20:c8502b5d35ab2e79",
    "nan_f64-detect": "20:edabe70b331080a8",
    "gradient_mesh-detect": "26:cd27721ba844d64b",
    "u8-detect": "11:5441da74d5a19b34",
    "f32-detect": "40:c132a106d8620a20",
    "huge-detect": "40:2f4cdf5f48797da9",
    "tiny-detect": "33:2886377d27dc1e29",
    "negative-detect": "40:70c118668ff04e2e",
    "strided-detect": "36:7c08af8522aa4c16",
    "transposed-detect": "40:24845a6893df7aa4",
    "bigendian-detect": "40:bc125257b4b3586b",
    "odd_7x61-detect": "5:af0a7eb05b38627d",
    "odd_3x40-detect": "2:fcc1d05c272f0997",
    "tiny_5x5-detect": "1:793a225d4243ada0",
    "quantised-detect": "4:ed89ebf9e9ef8fd3",
    "spots_u16-cg": "40:81dd807eee9aa236",
    "spots_u16-gf": "40:86faee665410d020",
    "spots_u16-fgf": "40:c26d218f3b3ed0c8",
    "spots_u16-tc": "40:a2a916ff67083cee",
    "blends-cg": "70:3e706a94252c47f2",
    "blends-gf": "70:8a64c3bc9fce1de7",
    "blends-fgf": "70:6b9fefc099bd915f",
    "blends-tc": "70:6dce9d2353bcb950",
    "hot_3pct-cg": "20:b93f9c4e3eabb9d6",
    "hot_3pct-gf": "20:cad9a9aa709acfd2",
    "hot_3pct-fgf": "20:4f0b2864f10cb0f3",
    "hot_3pct-tc": "20:0560b3f1dc1277e6",
    "nan_f64-cg": "20:bbf1fac8b5c4b76f",
    "nan_f64-gf": "20:fd92ed5144209f70",
    "nan_f64-fgf": "20:77a30d3cdb668e6c",
    "nan_f64-tc": "20:5fba9c67fd244866",
    "spots_u16-cgt": "40:3ce5a71b744e615f",
    "spots_u16-wcg": "40:b76f0873bd8bddec",
    "spots_u16-fcg": "40:7ca9020400076728",
    "spots_u16-iwcog": "40:a2449144d6be0a80",
    "spots_u16-mle": "40:e34933f1795fd39f",
    "spots_u16-ga": "40:da9985b50df89c4d",
    "spots_u16-eiwa": "40:e47b754aaaca4b38",
    "spots_u16-wlc": "40:8145015e283664ff",
    "spots_u16-iso11146": "40:9735059eaa736b55",
    "gradient_mesh-cg": "26:91c427e68c499def",
    "saturated-cg": "19:1380c26b3be6a62d",
    "f32-cg": "40:1d9ac6cdba5e11ad",
    "strided-cg": "36:6a2b6dd0ad862d59",
    "huge-cg": "40:b89b2df2e06bf7c9",
    "tiny-cg": "33:d5f1c9c13b257e0c",
    "u8-cg": "11:c6d0cfe9ff25ab9d",
    "blends-cg-smooth=False-deblend=False-hot_pixels=False": "27:95606c13ca3de96c",
    "blends-cg-background=mesh-back_size=32": "70:7928a7fa6ed72165",
    "spots_u16-gf-crlb=True": "40:30d62818935c81b3",
    "hot_3pct-mle-crlb=True-gain=2.0-read_noise=3.0": "20:015066877963f626",
}


def _rid(run) -> str:
    name, method, s = run
    return f"{name}-{method}" + "".join(f"-{k}={v}" for k, v in s.items())


@pytest.mark.parametrize("case", DET_CASES, ids=lambda c: f"{c[0]}-{c[1]}")
def test_detection_equals_22b7d57(case):
    key = f"{case[0]}-{case[1]}"
    assert detection_digest(*case) == EXPECTED_DET[key]


def _one_blas_thread_digest(run) -> str:
    """rows_digest in a fresh process with one BLAS thread: tc's correlations are
    matrix products, whose last bits depend on how many threads OpenBLAS splits
    them over (the CLI always runs with one, spotcli.runtime); the digests were
    recorded with one."""
    import os
    import subprocess
    import sys

    code = (
        "import sys, importlib.util\n"
        f"spec = importlib.util.spec_from_file_location('qa4', {__file__!r})\n"
        "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)\n"
        f"print(m.rows_digest(*{run!r}))\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    return p.stdout.split()[-1]


@pytest.mark.parametrize("run", RUNS, ids=_rid)
def test_rows_equal_22b7d57(run):
    got = _one_blas_thread_digest(run) if run[1] == "tc" else rows_digest(*run)
    assert got == EXPECTED_ROWS[_rid(run)]


if __name__ == "__main__":
    det = {f"{k}-{s}": detection_digest(k, s) for k, s in DET_CASES}
    rows = {_rid(r): rows_digest(*r) for r in RUNS}
    print("EXPECTED_DET =", det)
    print("EXPECTED_ROWS =", rows)
