"""spotcli.detect.components after issue 10's speed work (fused filter + threshold
pass, components as a union-find over the pixel list, per-label numba reductions):
every Detection field equals the previous implementation's, kept below verbatim as
the reference (``ref_*``, from commit bb3d317: full-frame detection image,
cv2.connectedComponents, numpy reductions), on the benchmark frames and on hostile
inputs (bad masks, NaN, hot pixels, saturated plateaus, blended pairs, big beams, a
noise flood, border spots, area cuts, mesh maps, threshold_adu, dense random masks)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from spotcli.batch import Camera
from spotcli.detect import components
from spotcli.detect.background import Background, estimate_background
from spotcli.detect.badpix import find_bad_pixels
from spotcli.detect.components import (
    BRANCH_AREA,
    CLEAN_AREA,
    CLEAN_INFLATE,
    FLOOD_FRACTION,
    FLOOD_PER_MPX,
    KERNEL_NOISE,
    PROMINENCE,
    SEXTRACTOR_KERNEL,
    Detection,
    flat_nonzero,
    kernels,
    scratch,
)
from spotcli.flags import Flag
from spotcli.simulate import expose, place_spots, render_frame

# ---------------------------------------------------------------------------
# reference: the previous implementation (bb3d317), unchanged but for the names
# ---------------------------------------------------------------------------


def ref_detection_image(img, level, bad=None, smooth=True, out=None) -> np.ndarray:
    """Background-subtracted (and, with ``smooth``, 3×3-filtered) float64 image;
    invalid pixels take the normalised-convolution value of their valid neighbours
    (0 where there is none). ``out``: a float64 array to fill when every pixel is
    valid (the result is then ``out``; else a new array)."""
    import cv2

    img = np.asarray(img, dtype=np.float64)
    if smooth and bad is None and np.ndim(level) == 0 and np.isfinite(img.sum()):
        # the common case in one numba pass (bitwise equal to the filter2D below)
        out = np.empty(img.shape) if out is None else out
        kernels().smooth_subtract(img, float(level), out)
        return out
    if out is not None:
        sub = np.subtract(img, level, out=scratch("detimg_sub", img.shape, np.float64))
    else:
        sub = img - level
    if bad is None and np.isfinite(sub.sum()):  # a finite sum: every pixel finite
        if smooth:
            return cv2.filter2D(
                sub, cv2.CV_64F, SEXTRACTOR_KERNEL, dst=out, borderType=cv2.BORDER_REFLECT
            )
        if out is None:
            return sub
        np.copyto(out, sub)
        return out
    valid = np.isfinite(sub) if bad is None else np.isfinite(sub) & ~bad
    sub = np.where(valid, sub, 0.0)
    if smooth or not valid.all():
        kern = SEXTRACTOR_KERNEL
        num = cv2.filter2D(sub, cv2.CV_64F, kern, borderType=cv2.BORDER_REFLECT)
        if valid.all():
            return num
        den = cv2.filter2D(
            valid.astype(np.float64), cv2.CV_64F, kern, borderType=cv2.BORDER_REFLECT
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            filt = np.where(den > 1e-9, num / den, 0.0)
        if smooth:
            return filt
        return np.where(valid, sub, filt)
    return sub


def ref_objects(pix, nlab: int, v: np.ndarray, ok: np.ndarray):
    """Per-label (0..nlab-1) area, bbox, brightest valid pixel (row, col) and flux of the
    labelled pixels ``pix = (rows, cols, label)`` (raster order) with values ``v``."""
    K = kernels()
    rows, cols, lab = pix
    area = np.bincount(lab, minlength=nlab)
    bbox = K.list_bbox(rows, cols, lab, nlab)
    key = np.where(ok, v, -np.inf)
    first = K.label_argmax(lab, key, nlab)  # brightest pixel, ties: first in raster order
    if lab.size:
        # Ties (a saturated plateau): the tied pixel nearest the plateau's centroid,
        # not the first in raster order (2+ px off on a saturated star).
        top = key[first][lab]
        tied = (key == top) & np.isfinite(key)
        cnt = np.bincount(lab[tied], minlength=nlab)
        if (cnt > 1).any():
            cr = np.bincount(lab[tied], weights=rows[tied], minlength=nlab) / np.maximum(cnt, 1)
            cc = np.bincount(lab[tied], weights=cols[tied], minlength=nlab) / np.maximum(cnt, 1)
            ti = np.flatnonzero(tied)
            d2 = (rows[ti] - cr[lab[ti]]) ** 2 + (cols[ti] - cc[lab[ti]]) ** 2
            o2 = ti[np.argsort(d2, kind="stable")]
            first[lab[o2][::-1]] = o2[::-1]
    pr = rows[first] if lab.size else np.zeros(nlab, np.int64)
    pc = cols[first] if lab.size else np.zeros(nlab, np.int64)
    flux = np.bincount(lab, weights=np.where(ok, v, 0.0), minlength=nlab)
    return area, bbox, pr, pc, flux


def ref_deblend_components(
    det: np.ndarray,
    labels: np.ndarray,
    ids: np.ndarray,
    thresh,
    noise,
    nthresh: int = 32,
    cont: float = 0.005,
    min_area: int = 5,
    gain: float = 1.0,
    smooth: bool = True,
    pix=None,
    inplace: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Split merged components (module docstring). Returns ``(new_labels, root)``:
    a label image with ids 1..m and, per new id (index 0 unused), the id in
    ``labels`` of the component it came from; only components in ``ids`` are kept.
    ``pix``: the labelled pixels (rows, cols, label) in raster order, if known;
    ``inplace``: overwrite ``labels`` (int32) with the result."""
    import cv2

    h, w = det.shape
    nlab = int(labels.max()) + 1 if labels.size else 1
    keep = np.zeros(nlab, bool)
    keep[ids] = True
    if pix is None:
        rows, cols = np.nonzero(labels)
        pix = (rows, cols, labels[rows, cols].astype(np.int64))
    prow, pcol, plab = pix
    # Candidates: components with >= 2 local maxima of the detection image (compared
    # in float32 with a replicated border, as cv2.dilate on the float32 image), only
    # at the labelled pixels.
    v32 = det[prow, pcol].astype(np.float32)
    lm = np.ones(prow.size, bool)
    for dr in (-1, 0, 1):
        rr = np.clip(prow + dr, 0, h - 1)
        for dc in (-1, 0, 1):
            if dr or dc:
                lm &= v32 >= det[rr, np.clip(pcol + dc, 0, w - 1)].astype(np.float32)
    # A branch must rise PROMINENCE filtered-noise σ above a level >= the threshold:
    # local maxima below that (noise bumps in a star's wings) cannot start one.
    knoise = KERNEL_NOISE if smooth else 1.0
    tl = thresh if np.ndim(thresh) == 0 else thresh[prow, pcol]
    nl = noise if np.ndim(noise) == 0 else noise[prow, pcol]
    lm &= det[prow, pcol] >= tl + PROMINENCE * knoise * nl
    nmax = np.bincount(plab[lm], minlength=nlab)
    cand = keep & (nmax >= 2)
    cand[0] = False
    leaf_c = None
    root_of = [0]  # leaf id -> component id
    if cand.any() and nthresh > 1:
        insel = cand[plab]
        rr, cc = prow[insel], pcol[insel]
        r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
        reg_c = np.zeros((r1 - r0, c1 - c0), bool)
        reg_c[rr - r0, cc - c0] = True
        lab_c = labels[r0:r1, c0:c1]
        det_c = det[r0:r1, c0:c1]
        t_c = thresh if np.ndim(thresh) == 0 else thresh[r0:r1, c0:c1]
        n_c = noise if np.ndim(noise) == 0 else noise[r0:r1, c0:c1]
        sig_c = knoise * np.sqrt(n_c**2 + np.maximum(det_c, 0.0) / max(gain, 1e-12))
        # Per-component peak, threshold at the peak and total flux.
        lr, lc = rr - r0, cc - c0  # raster order inside the crop, as np.nonzero(reg_c)
        ll = lab_c[lr, lc]
        dv = det_c[lr, lc]
        peak = np.full(nlab, -np.inf)
        np.maximum.at(peak, ll, dv)
        total = np.bincount(ll, weights=dv, minlength=nlab)
        tt = np.full(nlab, np.inf)
        tpix = np.broadcast_to(t_c, det_c.shape)[lr, lc]
        np.minimum.at(tt, ll, tpix)
        tt = np.where(np.isfinite(tt), np.maximum(tt, 1e-12), 1.0)
        logr = np.log(np.maximum(peak, tt) / tt)
        # Every candidate component starts as one leaf. The level loop works on the
        # region's pixels as 1-D arrays sorted by detection value (brightest first),
        # so the first pixel of each branch in that order is its peak.
        cid = np.flatnonzero(cand)
        lut = np.zeros(nlab, np.int64)
        lut[cid] = np.arange(1, cid.size + 1)
        root_of = [0, *cid.tolist()]
        o = np.argsort(-dv, kind="stable")
        lr, lc, ll, dv = lr[o], lc[o], ll[o], dv[o]
        levtab = tt[:, None] * np.exp(logr[:, None] * (np.arange(int(nthresh)) / nthresh))
        sig1 = sig_c[lr, lc]
        leaf_all = lut[ll]
        act = np.arange(lr.size)  # pixels above the previous level (levels only rise)
        above = np.zeros(reg_c.shape, np.uint8)
        for i in range(1, int(nthresh)):
            lev_a = levtab[ll[act], i]
            keep_a = dv[act] > lev_a
            above[lr[act], lc[act]] = keep_a
            act, lev_a = act[keep_a], lev_a[keep_a]
            if act.size < 2:
                break
            ns, sub = cv2.connectedComponents(above, connectivity=8, ltype=cv2.CV_32S)
            if ns <= 2:
                continue
            s1 = sub[lr[act], lc[act]]
            area = np.bincount(s1, minlength=ns)
            flux = np.bincount(s1, weights=dv[act], minlength=ns)
            first = np.zeros(ns, np.int64)
            pos = np.arange(act.size)
            first[s1[::-1]] = pos[::-1]  # last write wins: the brightest pixel of each branch
            pk = first[1:]
            comp = ll[act[pk]]
            parent_leaf = leaf_all[act[pk]]
            signif = (
                (area[1:] >= BRANCH_AREA)
                & (flux[1:] >= cont * total[comp])
                & (dv[act[pk]] - lev_a[pk] >= PROMINENCE * sig1[act[pk]])
                & (parent_leaf > 0)
            )
            cnt = np.bincount(parent_leaf[signif], minlength=len(root_of))
            split = cnt >= 2
            if not split.any():
                continue
            go = signif & split[parent_leaf]
            new_ids = np.arange(len(root_of), len(root_of) + int(go.sum()))
            root_of.extend(np.asarray(root_of)[parent_leaf[go]].tolist())
            sub_new = np.zeros(ns, np.int64)
            sub_new[1:][go] = new_ids
            # Pixels of split leaves: those in a significant branch take its new id, the
            # rest (below this level, or in a dropped branch) become unassigned.
            in_split = split[leaf_all]
            leaf_all[in_split] = 0
            leaf_all[act] = np.where(in_split[act], sub_new[s1], leaf_all[act])
        leaf_c = np.zeros(reg_c.shape, np.int64)
        leaf_c[lr, lc] = leaf_all
        # Grow the final leaves over the unassigned pixels of their own component.
        todo = reg_c & (leaf_c == 0)
        k8 = np.ones((3, 3), np.uint8)
        root_arr = np.asarray(root_of)
        for _ in range(max(r1 - r0, c1 - c0)):
            if not todo.any():
                break
            grown = cv2.dilate(leaf_c.astype(np.float32), k8).astype(np.int64)
            okg = todo & (grown > 0) & (root_arr[grown] == lab_c)
            if not okg.any():
                break
            leaf_c = np.where(okg, grown, leaf_c)
            todo &= ~okg
    # Final label image: deblended leaves first (ids 1..), then untouched components.
    root_arr = np.asarray(root_of, dtype=np.int64)
    used = np.unique(leaf_c[leaf_c > 0]) if leaf_c is not None else np.empty(0, np.int64)
    split_comp = np.zeros(nlab, bool)
    split_comp[root_arr[used]] = True
    plain = np.flatnonzero(keep & ~split_comp)
    plain = plain[plain > 0]
    # Order: by component id, siblings together (component order = raster order).
    roots = np.concatenate([root_arr[used], plain])
    kind = np.concatenate([used, -plain])  # >0 leaf id, <0 component id
    order = np.lexsort((np.abs(kind), roots))
    roots, kind = roots[order], kind[order]
    m = roots.size
    leaf_lut = np.zeros(len(root_of), np.int32)
    comp_lut = np.zeros(nlab, np.int32)
    newid = np.arange(1, m + 1, dtype=np.int32)
    leaf_lut[kind[kind > 0]] = newid[kind > 0]
    comp_lut[-kind[kind < 0]] = newid[kind < 0]
    # ``inplace``: relabel the caller's int32 label image itself (every labelled pixel
    # is in the list, so this equals a fresh image; a fresh one costs its page faults)
    out = labels if inplace and labels.dtype == np.int32 else np.zeros(labels.shape, np.int32)
    out[prow, pcol] = comp_lut[plab]  # split components map to 0 here ...
    if used.size:  # ... and their pixels take their leaf's id
        sub = out[r0:r1, c0:c1]
        sub[leaf_c > 0] = leaf_lut[leaf_c[leaf_c > 0]]
    return out, np.concatenate([[0], roots])


def ref_clean(det, labels, nlab, ids, area, t, pix) -> np.ndarray:
    """Drop faint components explained by the wing of a large one (module docstring)."""
    big = ids[area[ids - 1] >= CLEAN_AREA]
    small = ids  # any component 10x smaller and fainter than a big one nearby
    if big.size == 0 or ids.size < 2:
        return ids
    K = kernels()
    rows, cols, lab = pix
    v = det[rows, cols]
    wv = np.maximum(v, 0.0)
    m0 = np.bincount(lab, weights=wv, minlength=nlab)
    mx = np.bincount(lab, weights=wv * cols, minlength=nlab) / np.maximum(m0, 1e-300)
    my = np.bincount(lab, weights=wv * rows, minlength=nlab) / np.maximum(m0, 1e-300)
    dx, dy = cols - mx[lab], rows - my[lab]
    sxx = np.bincount(lab, weights=wv * dx * dx, minlength=nlab) / np.maximum(m0, 1e-300)
    syy = np.bincount(lab, weights=wv * dy * dy, minlength=nlab) / np.maximum(m0, 1e-300)
    sxy = np.bincount(lab, weights=wv * dx * dy, minlength=nlab) / np.maximum(m0, 1e-300)
    first = K.label_argmax(lab, v, nlab)[1:]  # each label's brightest pixel
    pr, pc = rows[first], cols[first]
    pk = np.concatenate([[-np.inf], v[first]])
    tp = t if np.ndim(t) == 0 else t[pr, pc]
    tp = np.broadcast_to(tp, pr.shape)
    drop = np.zeros(nlab, bool)
    from scipy.spatial import cKDTree

    # (big, small) pairs within 6 wing σ of the big component's centre
    reach = 6.0 * np.sqrt(CLEAN_INFLATE * np.maximum(sxx[big], syy[big]))
    tree = cKDTree(np.c_[pc[small - 1], pr[small - 1]].astype(np.float64))
    hits = tree.query_ball_point(np.c_[mx[big], my[big]], reach)
    bi = np.repeat(big, [len(h) for h in hits])
    if bi.size == 0:
        return ids
    si = small[np.concatenate([np.asarray(h, dtype=np.int64) for h in hits])]
    a, b, d = (CLEAN_INFLATE * q[bi] for q in (sxx, sxy, syy))
    det2 = a * d - b * b
    ex = pc[si - 1] - mx[bi]
    ey = pr[si - 1] - my[bi]
    with np.errstate(invalid="ignore", divide="ignore"):
        r2 = (d * ex * ex - 2 * b * ex * ey + a * ey * ey) / det2
        wing = pk[bi] * np.exp(-0.5 * r2)
    hit = (det2 > 0) & (pk[si] < pk[bi]) & (area[si - 1] * 10 <= area[bi - 1])
    hit &= pk[si] - wing < tp[si - 1]
    drop[si[hit]] = True
    return ids[~drop[ids]]


def ref_detect(
    img: np.ndarray,
    background: Background,
    bad: np.ndarray | None = None,
    threshold: float = 3.0,  # = spotcli.settings (tests/test_settings.py ties them)
    threshold_adu: float | None = None,
    smooth: bool = True,
    min_area: int = 5,
    max_area: int | None = None,
    *,
    deblend: bool = True,
    deblend_nthresh: int = 32,
    deblend_cont: float = 0.005,
    gain: float = 1.0,
) -> Detection:
    """Pixels of the detection image above ``threshold·rms`` (or ``threshold_adu``),
    grouped by ``cv2.connectedComponentsWithStats`` (8-connected), filtered by area
    and deblended (module docstring). ``bad`` pixels never set a peak or a flux."""
    import cv2

    h, w = img.shape
    img = np.asarray(img, dtype=np.float64)
    level, rms = background.level, background.rms
    t = threshold_adu if threshold_adu is not None else threshold * rms
    det = ref_detection_image(img, level, bad, smooth, out=scratch("det", img.shape, np.float64))
    above = np.greater(det, t, out=scratch("above", img.shape, bool))
    binary = above.view(np.uint8)
    # Labels without OpenCV's stats pass (6 ms of 1 Mpx): area and pixel lists from
    # the labelled pixels only; every later step works on these lists.
    nlab, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    flat = flat_nonzero(binary)
    prow, pcol = np.divmod(flat, w)
    plab = labels.ravel()[flat].astype(np.int64)
    area = np.bincount(plab, minlength=nlab)[1:]
    pix = (prow, pcol, plab)
    keep = area >= min_area
    if max_area is not None:
        keep &= area <= max_area
    ids = np.nonzero(keep)[0] + 1
    warning = None
    tiny = int((area < max(min_area, 5)).sum())
    mpx = img.size / 1e6
    if tiny > FLOOD_PER_MPX * mpx and tiny > FLOOD_FRACTION * area.size:
        warning = (
            f"{tiny / mpx:.0f} noise-like fragments per Mpx above the threshold: the noise"
            " is probably underestimated (clipped or quantised data?) or the background"
            " uneven; try a higher --threshold, --threshold-adu or --background mesh"
        )
    if ids.size > 1:
        ids = ref_clean(det, labels, nlab, ids, area, t, pix)
    if deblend and ids.size:
        labels, root = ref_deblend_components(
            det,
            labels,
            ids,
            t,
            rms,
            deblend_nthresh,
            deblend_cont,
            min_area,
            gain,
            smooth,
            pix,
            inplace=True,
        )
        nobj = root.size
        obj = np.arange(1, nobj)
    else:
        root = np.arange(nlab)
        nobj = nlab
        obj = ids
    keepl = labels[prow, pcol]
    sel = keepl > 0
    rows, cols, lab = prow[sel], pcol[sel], keepl[sel].astype(np.int64)
    lv = level if np.ndim(level) == 0 else level[rows, cols]
    iv = img[rows, cols]
    okv = np.isfinite(iv) if bad is None else np.isfinite(iv) & ~bad[rows, cols]
    oarea, bbox, pr, pc, flux = ref_objects((rows, cols, lab), nobj, iv - lv, okv)
    bbox = bbox[obj].astype(np.int64)
    r = root[obj]
    # siblings: the first object of each component is the parent of all
    _, first_idx, inv = np.unique(r, return_index=True, return_inverse=True)
    parent = first_idx[inv].astype(np.int64)
    sizes = np.bincount(inv)
    deblended = sizes[inv] > 1
    border = (bbox[:, 0] == 0) | (bbox[:, 1] == 0) | (bbox[:, 0] + bbox[:, 2] == w)
    border |= bbox[:, 1] + bbox[:, 3] == h
    flag = np.where(border, int(Flag.BORDER), 0) | np.where(deblended, int(Flag.DEBLENDED), 0)
    return Detection(
        labels=labels,
        label=obj.astype(np.int64),
        peak_x=pc[obj],
        peak_y=pr[obj],
        peak=img[pr[obj], pc[obj]],
        npix=oarea[obj].astype(np.int64),
        bbox=bbox,
        flux=flux[obj],
        flag=flag.astype(np.int64),
        threshold=float(t) if np.ndim(t) == 0 else threshold * background.global_rms,
        parent=parent,
        warning=warning,
    )


# ---------------------------------------------------------------------------
# comparison
# ---------------------------------------------------------------------------

FIELDS = ("labels", "label", "peak_x", "peak_y", "peak", "npix", "bbox", "flux", "flag")
FIELDS += ("threshold", "parent", "warning")


def assert_same(new, ref):
    for f in FIELDS:
        a, b = getattr(new, f), getattr(ref, f)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f
            np.testing.assert_array_equal(a, b, err_msg=f)
        else:
            assert a == b or (a != a and b != b), f


def both(
    img,
    bg,
    bad=None,
    threshold=3.0,
    threshold_adu=None,
    smooth=True,
    min_area=5,
    max_area=None,
    **kw,
):
    args = (img, bg, bad, threshold, threshold_adu, smooth, min_area, max_area)
    new = components.detect(*args, **kw)
    ref = ref_detect(*args, **kw)
    assert_same(new, ref)
    return new


VARIANTS = [{}, {"deblend": False}, {"smooth": False}, {"smooth": False, "deblend": False}]


def check_all(img, bad=None, modes=("global", "auto", "mesh"), **kw):
    """Every variant on every background mode; returns the default detection."""
    out = None
    for mode in modes:
        bg = estimate_background(img, bad, mode)
        for v in VARIANTS:
            d = both(img, bg, bad, **{**kw, **v})
            if out is None:
                out = d
    return out


def spots(rng, shape=(256, 256), n=60, sigma=1.2, flux=2e4, margin=10, min_sep=12):
    x, y = place_spots(n, shape, min_sep, margin, rng)
    cam = Camera(1.0, 5.0, 100.0)
    return expose(render_frame(shape, x, y, sigma, sigma, flux, 100.0), cam, rng, bit_depth=16)


def test_benchmark_frames_are_identical():
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from bench_pipeline import make_frames

    for f in make_frames(2):
        img = f.astype(np.float64)
        bg = estimate_background(img, None, "auto")
        for v in VARIANTS:
            d = both(img, bg, None, **v)
            assert d.n == 400


@pytest.mark.parametrize("seed", range(3))
def test_clean_frames_every_variant(seed):
    d = check_all(spots(np.random.default_rng(seed)).astype(np.float64))
    assert d.n >= 55


def test_uint16_and_strided_inputs():
    rng = np.random.default_rng(3)
    img = spots(rng, (200, 300)).astype(np.uint16)
    bg = estimate_background(img.astype(np.float64), None, "global")
    both(img, bg)
    big = np.zeros((400, 300))
    big[::2] = img
    both(big[::2], bg)
    both(np.asfortranarray(img.astype(np.float64)), bg)


def test_bad_masks_nan_and_hot_pixels():
    rng = np.random.default_rng(4)
    img = spots(rng).astype(np.float64)
    bad = rng.random(img.shape) < 0.01
    check_all(img, bad)
    nan = img.copy()
    nan[rng.random(img.shape) < 0.005] = np.nan
    check_all(nan, None, modes=("global",))  # NaN without a mask: detect finds them
    check_all(nan, ~np.isfinite(nan))
    inf = img.copy()
    inf[5, 7] = np.inf
    check_all(inf, None, modes=("global",))
    # hot and dead pixels from the hot-pixel finder
    hot_img = img.copy()
    u = rng.random(img.shape)
    hot_img[u < 0.001] = rng.uniform(600.0, 65535.0, int((u < 0.001).sum())).round()
    hot_img[(u >= 0.001) & (u < 0.002)] = 0.0
    bg = estimate_background(hot_img, None, "global")
    hot = find_bad_pixels(hot_img, bg.level, bg.rms, None, 6.0, 1.0)
    assert hot.any()
    check_all(hot_img, hot)
    check_all(hot_img, None)


def test_saturated_plateaus():
    rng = np.random.default_rng(12)
    x, y = [30.3, 10.0, 50.5, 63.0], [33.6, 10.0, 5.2, 63.0]
    img = expose(
        render_frame((64, 64), x, y, 1.0, 1.0, 3e4, 1.0), Camera(1, 2.5, 0), rng, bit_depth=8
    )
    assert (img == 255).sum() > 12
    d = check_all(img, modes=("global",))
    assert d.n == 4


@pytest.mark.parametrize("sep_px", [3.0, 4.0, 5.0, 6.0, 7.0])
def test_blended_pairs(sep_px):
    rng = np.random.default_rng(int(sep_px * 10))
    nsplit = 0
    for _ in range(6):
        a = rng.uniform(0, np.pi)
        cx, cy = 32 + rng.uniform(-0.5, 0.5, 2)
        x = np.array([cx - sep_px / 2 * np.cos(a), cx + sep_px / 2 * np.cos(a)])
        y = np.array([cy - sep_px / 2 * np.sin(a), cy + sep_px / 2 * np.sin(a)])
        f = rng.uniform(0.3, 1.0, 2) * 3e4
        img = expose(render_frame((64, 64), x, y, 1.2, 1.2, f, 100.0), Camera(1, 5, 100), rng)
        d = check_all(img, modes=("global",))
        nsplit += d.n == 2 and bool((d.flag & Flag.DEBLENDED).all())
    # many pairs in one frame, with a mesh map
    xs, ys = place_spots(40, (256, 256), 20, 10, rng)
    ang = rng.uniform(0, np.pi, xs.size)
    x = np.r_[xs - sep_px / 2 * np.cos(ang), xs + sep_px / 2 * np.cos(ang)]
    y = np.r_[ys - sep_px / 2 * np.sin(ang), ys + sep_px / 2 * np.sin(ang)]
    img = expose(render_frame((256, 256), x, y, 1.2, 1.2, 2e4, 100.0), Camera(1, 5, 100), rng)
    d = check_all(img)
    if sep_px >= 4.0:
        assert (d.flag & Flag.DEBLENDED).any()
    if sep_px >= 5.0:
        assert nsplit >= 4


def test_big_beams_and_real_laser_frames():
    rng = np.random.default_rng(13)
    beam = render_frame((512, 512), [256.0], [256.0], 60.0, 60.0, 3e7, 2.0)
    img = expose(beam, Camera(1, 1.0, 0), rng, bit_depth=8)
    d = check_all(img, modes=("global", "auto"))
    assert d.n == 1
    # a big beam with small faint neighbours (_clean) and the real frames
    b2 = render_frame(
        (256, 256),
        [128.0, 150.0, 100.0],
        [128.0, 128.0, 90.0],
        [15.0, 1.2, 1.2],
        [15.0, 1.2, 1.2],
        [3e6, 300.0, 2e3],
        20.0,
    )
    check_all(expose(b2, Camera(1, 2.0, 0), rng, bit_depth=12), modes=("global",))
    import cv2

    base = Path(__file__).parent / "data"
    for p in [
        *sorted((base / "laserbeamsize").glob("*.p*")),
        base / "cedar-detect" / "test_5mp_g100_e100ms_crop.bmp",
    ]:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64)
        if img.ndim == 3:
            img = img[..., 0]
        check_all(img, modes=("global", "auto"))


def test_dense_real_frame_with_a_mesh():
    import cv2

    p = Path(__file__).parent / "data" / "trackpy" / "T76S3F00001.png"
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float64)
    img = img.max() - img
    check_all(img, modes=("mesh",), threshold=1.5)


def test_noise_flood_sets_the_warning():
    rng = np.random.default_rng(9)
    img = expose(np.zeros((256, 256)), Camera(1.0, 2.5, 0.0), rng, False, bit_depth=8)
    bg = estimate_background(img, None, "global")
    d = both(img, bg, None, threshold_adu=0.5, min_area=1, smooth=False)
    assert d.warning
    both(img, bg, None, threshold_adu=0.5, min_area=1)
    both(img, bg, None, threshold_adu=0.5, min_area=1, deblend=False)
    assert both(img, bg).warning is None


def test_borders_area_cuts_and_threshold_adu():
    rng = np.random.default_rng(21)
    x = [0.0, 63.0, 0.0, 63.0, 31.5, 0.2, 62.6, 20.0, 40.0]
    y = [0.0, 0.0, 63.0, 63.0, 0.0, 31.0, 40.0, 63.0, 20.0]
    img = expose(render_frame((64, 64), x, y, 1.5, 1.5, 2e4, 100.0), Camera(1, 5, 100), rng)
    d = check_all(img, modes=("global",))
    assert (d.flag & Flag.BORDER).sum() >= 6
    bg = estimate_background(img, None, "global")
    for kw in (
        {"min_area": 1},
        {"min_area": 3},
        {"min_area": 20},
        {"max_area": 30},
        {"min_area": 1, "max_area": 8},
        {"threshold_adu": 40.0},
        {"threshold_adu": 5.0, "min_area": 2},
        {"threshold": 10.0},
        {"deblend_nthresh": 1},
        {"deblend_nthresh": 8, "deblend_cont": 0.1},
        {"gain": 4.0},
    ):
        for v in VARIANTS:
            both(img, bg, None, **{**kw, **v})
    mesh = estimate_background(spots(rng), None, "mesh")
    img2 = spots(rng)
    both(img2, mesh, None, threshold_adu=30.0)
    both(img2, mesh, None, threshold_adu=30.0, smooth=False)


def test_edge_cases_empty_full_tiny_and_random_masks():
    rng = np.random.default_rng(22)
    img = rng.normal(100.0, 5.0, (64, 80))
    bg = estimate_background(img, None, "global")
    both(img, bg, None, threshold_adu=1e6)  # nothing above
    for v in VARIANTS:
        both(img, bg, None, threshold_adu=-1e6, **v)  # one component: the frame
    for shape in ((3, 3), (3, 7), (7, 3), (1, 9), (9, 1), (2, 2)):
        small = rng.normal(100.0, 5.0, shape)
        small[shape[0] // 2, shape[1] // 2] += 200
        for v in VARIANTS:
            both(small, bg, None, threshold_adu=-3.0, min_area=1, **v)
            both(small, bg, None, threshold_adu=20.0, min_area=1, **v)
    # dense random masks: labelling order and connectivity against OpenCV
    for p in (-2.0, -0.5, 0.0, 0.5, 1.0, 2.0):
        noise = rng.normal(100.0, 5.0, (97, 131))
        for v in VARIANTS:
            both(
                noise,
                bg,
                None,
                threshold_adu=p * 5.0 * (KERNEL_NOISE if v.get("smooth", True) else 1.0),
                min_area=1,
                **v,
            )


def test_public_deblend_components_is_unchanged():
    rng = np.random.default_rng(31)
    xs, ys = place_spots(16, (128, 128), 20, 10, rng)
    x, y = np.r_[xs - 2.2, xs + 2.2], np.r_[ys, ys + 0.5]
    img = expose(render_frame((128, 128), x, y, 1.2, 1.2, 2e4, 100.0), Camera(1, 5, 100), rng)
    bg = estimate_background(img, None, "global")
    det = components.detection_image(img, bg.level, None, True)
    import cv2

    n, labels = cv2.connectedComponents(
        (det > 3 * bg.rms).view(np.uint8), connectivity=8, ltype=cv2.CV_32S
    )
    ids = np.arange(1, n)
    a = components.deblend_components(det, labels.copy(), ids, 3 * bg.rms, bg.rms)
    b = ref_deblend_components(det, labels.copy(), ids, 3 * bg.rms, bg.rms)
    assert a[0].max() > n - 1  # some pairs split
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("smooth", [True, False])
def test_label_list_matches_opencv_and_the_dilate_local_maxima(smooth):
    """The kernel itself: labels equal cv2.connectedComponents' (8-connected) and the
    local maxima the float32 8-neighbour test on the full detection image (replicated
    border), above ``tlm``, on spot frames, blended pairs and dense random masks."""
    import cv2

    rng = np.random.default_rng(41)
    imgs = [spots(rng, (128, 160)), rng.normal(100.0, 5.0, (61, 77))]
    xs, ys = place_spots(20, (128, 128), 20, 8, rng)
    pairs = render_frame((128, 128), np.r_[xs - 2, xs + 2], np.r_[ys, ys + 1], 1.2, 1.2, 2e4, 100)
    imgs.append(expose(pairs, Camera(1, 5, 100), rng))
    K = kernels()
    for img in imgs:
        img = img.astype(np.float64)
        bg = estimate_background(img, None, "global")
        det = components.detection_image(img, bg.level, None, smooth)
        for t in (3 * bg.rms, 0.0, -3 * bg.rms, 10 * bg.rms):
            above = det > t
            flat = np.flatnonzero(above)
            dv = det.ravel()[flat]
            tlm = t + PROMINENCE * (KERNEL_NOISE if smooth else 1.0) * bg.rms
            rows, cols, lab, nlab, lm, area = K.label_list(flat, dv, *img.shape, float(tlm))
            assert np.array_equal(area, np.bincount(lab, minlength=nlab))
            n, ref = cv2.connectedComponents(above.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
            assert nlab == n
            np.testing.assert_array_equal(lab, ref.ravel()[flat])
            np.testing.assert_array_equal(rows * img.shape[1] + cols, flat)
            h, w = img.shape
            v32 = dv.astype(np.float32)
            old = np.ones(flat.size, bool)
            for dr in (-1, 0, 1):
                rr = np.clip(rows + dr, 0, h - 1)
                for dc in (-1, 0, 1):
                    if dr or dc:
                        old &= v32 >= det[rr, np.clip(cols + dc, 0, w - 1)].astype(np.float32)
            old &= dv >= tlm
            np.testing.assert_array_equal(lm, old)
            plain = K.label_list(flat, dv, h, w, np.inf)
            assert not plain[4].any()
            np.testing.assert_array_equal(plain[5], area)


def test_an_interrupt_inside_a_numba_call_stays_an_interrupt(monkeypatch):
    """numba turns a Ctrl-C that lands while a kernel boxes its result into
    SystemError(...) caused by the KeyboardInterrupt; detect_frame gives back the
    KeyboardInterrupt (the pipeline would skip the frame and go on), and leaves other
    SystemErrors alone."""
    from spotcli.detect import frame as frame_mod
    from spotcli.settings import Settings

    img = spots(np.random.default_rng(51), (64, 64), 4)

    def interrupted(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from e

    monkeypatch.setattr(components, "detect", interrupted)
    with pytest.raises(KeyboardInterrupt):
        frame_mod.detect_frame(img, None, Settings(), 65535.0)

    def other(*a, **k):
        raise SystemError("something else")

    monkeypatch.setattr(components, "detect", other)
    with pytest.raises(SystemError, match="something else"):
        frame_mod.detect_frame(img, None, Settings(), 65535.0)


def test_blended_pairs_with_masks_mesh_and_deblending_settings():
    """The level loop (list labelling per level) and the leaf growth on many pairs,
    through both detection paths (no mask; mask and NaN), every background mode and
    other deblending settings."""
    rng = np.random.default_rng(61)
    xs, ys = place_spots(60, (256, 256), 25, 2, rng)
    ang = rng.uniform(0, np.pi, xs.size)
    d = rng.uniform(3.0, 6.0, xs.size) / 2
    x = np.r_[xs - d * np.cos(ang), xs + d * np.cos(ang)]
    y = np.r_[ys - d * np.sin(ang), ys + d * np.sin(ang)]
    f = np.r_[rng.uniform(0.2, 1.0, xs.size), rng.uniform(0.2, 1.0, xs.size)] * 3e4
    img = expose(render_frame((256, 256), x, y, 1.2, 1.2, f, 100.0), Camera(1, 5, 100), rng)
    out = check_all(img)
    assert (out.flag & Flag.DEBLENDED).sum() >= 40
    bad = rng.random(img.shape) < 0.01
    nan = img.copy()
    nan[bad] = np.nan
    check_all(img, bad)
    check_all(nan, None, modes=("global",))
    bg = estimate_background(img, None, "global")
    for kw in ({"deblend_nthresh": 64}, {"deblend_cont": 0.05}, {"gain": 0.5}, {"min_area": 1}):
        both(img, bg, None, **kw)
