"""spotcli.detect.background after issue 10's fifth round (AVX2: the validation loops
of sample_runs and box_keys vectorised): every Background field bit for bit as
commit fab07aa computed it (background and its kernels loaded from git), on the
benchmark frames and on hostile inputs: values at the int32 and histogram limits,
-0.0, NaN/inf and masks (bool and uint8) in the global sample and in the coarse and
full meshes' boxes, non-integer values off the sample grids, 8-bit, 12-bit in 16,
float, float32, uint16, non-contiguous and tiny frames, gradients (mesh), bright
objects and saturation in the boxes."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from _oracle import file_module
from test_background_speed import IDENTITY_FRAMES, _identical, _run

from spotcli.batch import Camera
from spotcli.detect import background as bgmod
from spotcli.detect.background import estimate_background
from spotcli.simulate import expose, place_spots, render_frame

OLD = "fab07aa"


@pytest.fixture(scope="module")
def old():
    """background of commit fab07aa running that commit's kernel module (both as file
    modules, so numba's on-disk cache of the kernels is reused by later runs)."""
    kname = f"bg_oracle_kernels_{OLD}"
    file_module(OLD, "spotcli/detect/_bg_kernels.py", kname)
    g = file_module(
        OLD,
        "spotcli/detect/background.py",
        f"bg_oracle_background_{OLD}",
        [('jit.kernels("spotcli.detect._bg_kernels")', f'jit.kernels("{kname}")')],
    )
    yield g
    sys.modules.pop(kname, None)
    sys.modules.pop(g.__name__, None)


def _bench_frames(n=2, seed=0):
    """benchmarks/bench_pipeline.make_frames: 1024² uint16, 400 σ 1.2 px spots."""
    rng = np.random.default_rng(seed)
    sh = (1024, 1024)
    x, y = place_spots(400, sh, 20, 10, rng)
    cam = Camera(gain=1.0, read_noise=5.0, offset=100.0)
    return [
        expose(render_frame(sh, x, y, 1.2, 1.2, 2e4, 100.0), cam, rng, bit_depth=16).astype(
            np.uint16
        )
        for _ in range(n)
    ]


def _hostile():
    """Frames aimed at the changed loops (name, image, mask or None)."""
    rng = np.random.default_rng(1005)
    out = []
    b16 = _bench_frames(2)
    out += [("bench_f64_a", b16[0].astype(np.float64), None)]
    out += [("bench_f64_b", b16[1].astype(np.float64), None)]
    out += [("bench_u16", b16[0], None)]
    sh = (768, 720)  # > 4 * 2**17 px: the global sample is every 3rd pixel
    base = np.round(rng.normal(1000.0, 6.0, sh))
    # int32 conversion limits of the validation loops: |x| just below / at 2**31,
    # in the global sample (every 3rd pixel) and/or in the coarse boxes (every 4th)
    for name, v in (
        ("max_int32", 2.0**31 - 1),
        ("min_int32_plus1", -(2.0**31) + 1),
        ("at_2_31", 2.0**31),
        ("at_minus_2_31", -(2.0**31)),
        ("below_2_31_frac", 2.0**31 - 0.5),
        ("above_minus_2_31_frac", -(2.0**31) + 0.5),
        ("huge", 1e300),
    ):
        for r, c, tag in ((0, 0, "both"), (3, 3, "sample"), (4, 8, "coarse"), (1, 1, "off")):
            img = base.copy()
            img[r, c] = v
            out.append((f"{name}_{tag}", img, None))
    near = np.round(rng.normal(2.0**31 - 60, 5.0, sh))  # whole frame near the limit
    out.append(("near_max_int32", near, None))
    out.append(("near_min_int32", -near, None))
    shifted = near.copy()
    shifted[8, 4] = 2.0**31 + 3  # a coarse key that fits base + int32 but not int32
    out.append(("coarse_key_over_int32", shifted, None))
    lim = base.copy()
    lim[0, 0] = 900.0  # the sample minimum: the keys' base
    lim[4, 8] = 900.0 + 2**31 - 2  # coarse only: the keys' limit |value - base| <= 2**31 - 2
    out.append(("coarse_key_at_limit", lim.copy(), None))
    lim[4, 8] = 900.0 + 2**31 - 1
    out.append(("coarse_key_over_limit", lim.copy(), None))
    lim[4, 8] = 900.0 - 2**31 + 2
    out.append(("coarse_key_at_minus_limit", lim.copy(), None))
    lim[4, 8] = 900.0 - 2**31 + 1
    out.append(("coarse_key_over_minus_limit", lim.copy(), None))
    # many keys above the coarse boxes' histogram window (the radix sort), spanning
    # 1 to 4 bytes, below and above the sample minimum; a box with few (insertion)
    for name, span in (
        ("outliers_8bit", 200),
        ("outliers_16bit", 40000),
        ("outliers_31bit", 2**30),
    ):
        img = base.copy()
        co = img[4::12, ::4]  # coarse boxes only (rows 4, 8 mod 12 are not in the sample)
        sel = rng.random(co.shape) < 0.3
        co[sel] = 1000.0 + rng.integers(-span, span, int(sel.sum()))
        img[8::12, ::4][:2, :4] = 5000.0  # few outliers, one value repeated
        out.append((name, img, None))
    # non-finite and masked pixels where the loops look
    nan = base.copy()
    nan[::4, ::4][rng.random(nan[::4, ::4].shape) < 0.1] = np.nan
    nan[::3, ::3][rng.random(nan[::3, ::3].shape) < 0.05] = np.inf
    nan[0, 4] = -np.inf
    out.append(("nan_inf_on_grids", nan, None))
    m = rng.random(sh) < 0.07
    out.append(("mask_bool", base.copy(), m))
    out.append(("mask_uint8", base.copy(), m.astype(np.uint8)))
    mfrac = base.copy()
    mfrac[4, 4] += 0.25  # non-integer, but masked: still integer data
    mm = np.zeros(sh, bool)
    mm[4, 4] = True
    out.append(("masked_fraction", mfrac, mm))
    frac = base.copy()
    frac[8, 12] += 0.5  # non-integer in the coarse boxes only
    out.append(("fraction_coarse_only", frac, None))
    z = np.round(rng.normal(0.0, 1.5, sh))
    z[z == 0] = -0.0
    out.append(("negative_zero", z, None))
    # mesh paths: gradients, bright objects, saturation in the boxes
    yy, xx = np.mgrid[0:512, 0:512]
    g = expose(300.0 + 60.0 * xx / 512, Camera(1.0, 3.0, 100.0), rng, bit_depth=16)
    out.append(("gradient", g, None))
    gm = g.copy()
    gm[rng.random(g.shape) < 0.02] = np.nan
    out.append(("gradient_nan", gm, rng.random(g.shape) < 0.03))
    blob = 200.0 + 3e4 * np.exp(-((xx - 300.0) ** 2 + (yy - 200.0) ** 2) / (2 * 60.0**2))
    out.append(("bright_object", expose(blob, Camera(1.0, 4.0, 100.0), rng, bit_depth=16), None))
    sat = expose(20.0 + 400.0 * (xx > 256), Camera(1.0, 2.0, 10.0), rng, bit_depth=8)
    out.append(("saturated_half_8bit", sat, None))
    wide = np.round(rng.normal(5000.0, 900.0, (512, 512)))
    out.append(("wide_sigma", wide, None))
    hi12 = expose(np.full((512, 512), 40.0), Camera(1.0, 3.0, 100.0), rng, bit_depth=12) * 16.0
    out.append(("12bit_in_16", hi12, None))
    out.append(("float", 80.0 + rng.normal(0, 2.0, (512, 512)), None))
    out.append(("float32", b16[1][:512, :512].astype(np.float32), None))
    out.append(("fortran", np.asfortranarray(b16[1][:400, :300].astype(np.float64)), None))
    out.append(("strided_view", b16[0].astype(np.float64)[::2, 1::3], None))
    out.append(("odd_shape", np.round(rng.normal(50.0, 3.0, (97, 131))), None))
    return out


HOSTILE = _hostile()
SETTINGS = (
    ("global", 64, 3),
    ("auto", 64, 3),
    ("auto", 128, 5),
    ("auto", 64, 1),
    ("auto", 64, 9),
    ("mesh", 64, 3),
    ("mesh", 32, 3),
    ("auto", 30, 1),
)
CASES = [(n, s) for n, _, _ in HOSTILE for s in SETTINGS]
CASES += [(n, s) for n, i, _ in IDENTITY_FRAMES if i.size <= 300_000 for s in SETTINGS[:6]]
CASES += [(n, s) for n, i, _ in IDENTITY_FRAMES if i.size > 300_000 for s in SETTINGS[:2]]
FRAMES = {n: (i, b) for n, i, b in IDENTITY_FRAMES + HOSTILE}


@pytest.mark.parametrize("name,setting", CASES, ids=[f"{n}-{s}" for n, s in CASES])
def test_bit_identical_to_fab07aa(old, name, setting):
    """Every Background field bit for bit as commit fab07aa computed it."""
    img, bad = FRAMES[name]
    if img.size > 300_000 and setting not in SETTINGS[:2] + SETTINGS[5:6]:
        pytest.skip("large frame: the default settings and the mesh only")
    new = _run(estimate_background, img, bad, *setting)
    ref = _run(old.estimate_background, img, bad, *setting)
    _identical(new, ref)


def test_hostile_frames_reach_the_paths():
    """The hostile set reaches the one-call path with and without coarse keys, the
    fallbacks and the mesh."""
    modes = {n: _run(estimate_background, i, b, "auto", 64, 3) for n, i, b in HOSTILE}
    assert modes["gradient"].mode == "mesh" and modes["gradient_nan"].mode == "mesh"
    assert modes["bench_f64_a"].mode == "global"
    r = bgmod._frame_runs(FRAMES["bench_f64_a"][0], None, 64)
    assert r is not None and r[6] is not None  # sample_runs with the coarse keys
    assert bgmod._frame_runs(FRAMES["at_2_31_sample"][0], None, 64) is None
    r = bgmod._frame_runs(FRAMES["at_2_31_coarse"][0], None, 64)
    assert r is not None and r[6] is not None  # a key of 2**31 - base
    r = bgmod._frame_runs(FRAMES["coarse_key_over_int32"][0], None, 64)
    assert r is not None and r[6] is not None  # base + int32, though not an int32
    names = ("fraction_coarse_only", "coarse_key_over_limit", "coarse_key_over_minus_limit")
    for name in names + ("huge_coarse",):
        r = bgmod._frame_runs(FRAMES[name][0], None, 64)
        assert r is not None and r[6] is None, name  # coarse keys refused: float cells
    for name in ("coarse_key_at_limit", "coarse_key_at_minus_limit"):
        r = bgmod._frame_runs(FRAMES[name][0], None, 64)
        assert r is not None and r[6] is not None and r[0] == 900.0, name
    r = bgmod._frame_runs(FRAMES["mask_bool"][0], FRAMES["mask_bool"][1], 64)
    assert r is not None and r[6] is not None
    k = bgmod._kernels()
    for name in ("outliers_8bit", "outliers_16bit", "outliers_31bit", "bench_f64_a"):
        r = bgmod._frame_runs(FRAMES[name][0], None, 64)
        keys, ny, nx = r[6]
        width = bgmod._hist_width(r[5])
        assert width > 0, name
        rest = (*r[:4], bgmod._tab(), ny, nx, 3, r[4], np.array([0.25, 0.1, 10.0]))
        # the counted runs give what the sorted rows give, bit for bit
        a = k.mesh_stats(keys.copy(), width, *rest)
        b = k.mesh_stats(np.sort(keys, axis=1), 0, *rest)
        for x, y in zip(a, b, strict=True):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), name
        if name != "bench_f64_a":  # boxes with many keys above the window
            mn = np.where(keys == bgmod._kernels().INVALID, 2**31, keys).min(axis=1)
            assert ((keys >= mn[:, None] + width) & (keys != k.INVALID)).sum(1).max() > 16
