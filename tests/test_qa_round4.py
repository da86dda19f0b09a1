"""QA guard for the per-frame speed round (issue 10, round 4): results against 22b7d57.

Fingerprints of every output of detection (background, Detection fields,
hot-pixel mask, batches) and of the rows of ``spotcli.centroid`` /
``spotcli.detect`` on synthetic frames of many kinds (noise only, spots, blends,
saturation, hot/dead pixels, NaN, gradient -> mesh, 8-bit, float32, huge/tiny
magnitudes, tiny and odd shapes, non-contiguous / big-endian / transposed
input), recorded in ``data/qa_round4.json`` by running this file's helpers on
22b7d57 (``python tests/test_qa_round4.py --record`` with that tree on
PYTHONPATH). Integers must be equal; floats within the few ulp by which machines
differ (``_fingerprint``). On the machine that did the speed work, HEAD and
22b7d57 gave bit-identical results for every case.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import spotcli

sys.path.insert(0, str(Path(__file__).parent))  # _fingerprint, in a fresh process too
from _fingerprint import fingerprints, mismatches  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "qa_round4.json"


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


def _fields(prefix: str, o) -> dict:
    out = {}
    if dataclasses.is_dataclass(o):
        for fld in dataclasses.fields(o):
            v = getattr(o, fld.name)
            if (
                isinstance(v, np.ndarray | float | int | np.floating | np.integer | str)
                or v is None
            ):
                out[prefix + fld.name] = v
    return out


def detection_arrays(name: str, setting: str) -> dict:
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
    out = {**_fields("bg.", bg), **_fields("det.", det), "batches": len(batches)}
    for i, (idx, batch) in enumerate(batches):
        out[f"b{i}.idx"] = np.asarray(idx)
        out.update(_fields(f"b{i}.", batch))
    return out


def rows_arrays(name: str, method: str, settings: dict) -> dict:
    arr = _frames()[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if method == "detect":
            df = spotcli.detect(arr, **settings)
        else:
            df = spotcli.centroid(arr, method=method, **settings)
    out = {"columns": ",".join(df.columns), "rows": len(df)}
    for c in df.columns:
        if df[c].dtype.kind in "fiub":
            out[c] = df[c].to_numpy()
    return out


DET_CASES = [
    (k, s)
    for k in _frames()
    for s in SETTINGS
    if s == "default" or k in ("spots_u16", "blends", "hot_3pct", "nan_f64")
]


def _rid(run) -> str:
    name, method, s = run
    return f"{name}-{method}" + "".join(f"-{k}={v}" for k, v in s.items())


@functools.cache
def _reference() -> dict:
    return json.loads(REFERENCE.read_text())


@pytest.mark.parametrize("case", DET_CASES, ids=lambda c: f"{c[0]}-{c[1]}")
def test_detection_equals_22b7d57(case):
    key = f"{case[0]}-{case[1]}"
    assert mismatches(fingerprints(detection_arrays(*case)), _reference()["detection"][key]) == []


@pytest.mark.parametrize("run", RUNS, ids=_rid)
def test_rows_equal_22b7d57(run):
    # tc's correlations are matrix products whose last bits depend on OpenBLAS's
    # kernels and thread count: within the fingerprints' tolerance
    assert mismatches(fingerprints(rows_arrays(*run)), _reference()["rows"][_rid(run)]) == []


def test_fingerprints_see_one_ulp():
    """The guard can fail: 1 ulp passes, a change of 1e-9 of one position fails."""
    ref = fingerprints(rows_arrays("spots_u16", "cg", {}))
    got = rows_arrays("spots_u16", "cg", {})
    x = got["x"].copy()
    x[3] = np.nextafter(x[3], np.inf)
    assert mismatches(fingerprints({**got, "x": x}), ref) == []
    x[3] += 1e-9 * abs(x[3])
    bad = mismatches(fingerprints({**got, "x": x}), ref)
    assert len(bad) == 1 and bad[0].startswith("x: sums")
    flag = got["flag"].copy()
    flag[0] += 1
    bad = mismatches(fingerprints({**got, "flag": flag}), ref)
    assert len(bad) == 1 and bad[0].startswith("flag:")


if __name__ == "__main__":
    if "--record" in sys.argv:
        ref = {
            "detection": {f"{k}-{s}": fingerprints(detection_arrays(k, s)) for k, s in DET_CASES},
            "rows": {_rid(r): fingerprints(rows_arrays(*r)) for r in RUNS},
        }
        lines = [  # one case per line
            f"{json.dumps(sec)}: {{\n"
            + ",\n".join(
                f"{json.dumps(k)}: {json.dumps(v, sort_keys=True, separators=(',', ':'))}"
                for k, v in cases.items()
            )
            + "\n}"
            for sec, cases in ref.items()
        ]
        REFERENCE.write_text("{\n" + ",\n".join(lines) + "\n}\n")
        print(f"wrote {REFERENCE}")
