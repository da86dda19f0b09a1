"""Thresholding, 8-connected components and deblending.

* **Pixel lists.** Everything after the threshold works on the list of pixels
  above it (raster order): with no bad pixels and a scalar level and threshold,
  one numba pass filters, thresholds and lists them without a full-frame
  detection image (``_kernels.smooth_threshold``); components are a union-find
  over the runs of the list, numbered as ``cv2.connectedComponents`` numbers
  them; the per-component reductions are numba passes over the list. The label
  image (``Detection.labels``) is filled from the list.
* **Detection image.** With ``smooth`` (default) the background-subtracted
  frame is convolved with SExtractor's ``default.conv`` 3×3 kernel, as a
  *normalised* convolution over the valid pixels (masked, NaN and hot pixels
  take no part; a masked pixel gets the mean of its valid neighbours, so a
  hole in a spot core does not split it). The threshold is in units of the
  raw-pixel background σ, as SExtractor's DETECT_THRESH (the filtered noise
  is 0.375 σ, so 5 σ on the filtered image is a 13 σ matched-filter S/N).
* **Deblending** (SExtractor, Bertin & Arnouts 1996 §2.2; Bertin's
  ``deblend.c`` logic, our code): ``nthresh`` levels spaced exponentially
  between the threshold and each component's peak; at every level a current
  object whose pixels above the level fall into ≥ 2 *significant* branches
  splits into those branches. A branch is significant if its detection-image
  flux is ≥ ``cont`` × the whole component's (any area, see ``BRANCH_AREA``);
  beyond SExtractor, its peak must also rise ≥ 3 σ (filtered noise incl.
  shot noise) above the level where it separates, so noise on the flat top
  of a large beam does not split it. Pixels of a split component below the
  final branches go to the branch they are connected to (grown outward over
  the component's pixels). Only components with ≥ 2 local maxima enter the
  level loop.
* **Cleaning** (SExtractor CLEAN, simplified): a component of ≥ 50 px models
  its wings as a Gaussian with its own second moments × 1.5 and its peak; a
  fainter component of at most a tenth of its area whose detection-image peak
  minus that wing is below the threshold is dropped (noise or fringes on the wing of a large beam
  or a bright star).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from spotcli.detect.background import Background
from spotcli.flags import Flag

#: SExtractor's default.conv: 3x3 "all-ground" kernel, FWHM = 2 px, normalised.
SEXTRACTOR_KERNEL = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], dtype=np.float64) / 16.0
#: noise of the filtered image / noise of a pixel (white noise): sqrt(Σ k²)
KERNEL_NOISE = float(np.sqrt((SEXTRACTOR_KERNEL**2).sum()))
#: a branch must rise this many filtered-noise σ above the level where it separates
PROMINENCE = 3.0
#: minimum pixels of a branch (SExtractor uses DETECT_MINAREA; 5 px keeps the
#: branches of two σ = 1.2 px stars 4 px apart below the split level: measured recall 0)
BRANCH_AREA = 1
#: a noise flood (Detection.warning): more than ``FLOOD_PER_MPX`` components per Mpx
#: smaller than 5 px (or min_area), making up more than ``FLOOD_FRACTION`` of all
#: components. Measured: 1600-31000/Mpx and > 98 % on floods from an underestimated σ;
#: 210/Mpx and 9 % on the dense trackpy colloid frame (344 real particles)
FLOOD_PER_MPX = 1000
FLOOD_FRACTION = 0.5
#: components of at least this many px clean the faint detections in their wings
CLEAN_AREA = 50
#: the wing model's variance is the component's second moments × this (heavier wings)
CLEAN_INFLATE = 1.5


_SCRATCH = threading.local()
_KERNELS = None


def flat_nonzero(mask: np.ndarray) -> np.ndarray:
    """np.flatnonzero of a sparse bool/uint8 array (numba, 8 bytes at a time; the byte
    order of the words is the machine's, so this is for little-endian hosts only)."""
    import sys

    flat = np.ascontiguousarray(mask).reshape(-1).view(np.uint8)
    if sys.byteorder != "little":
        return np.flatnonzero(flat)
    nw = flat.size // 8
    return kernels().flat_nonzero(flat[: 8 * nw].view(np.uint64), flat[8 * nw :])


def kernels():
    """spotcli.detect._kernels, imported once through spotcli.jit (numba cache set-up)."""
    global _KERNELS
    if _KERNELS is None:
        from spotcli import jit

        k = jit.kernels("spotcli.detect._kernels")
        # only kernels every detect() call compiles: a listed kernel that a run never
        # calls has no cache entry, and the note would come back on every run
        names = ("label_list", "object_stats")
        jit.announce("detection", *(getattr(k, n) for n in names))
        _KERNELS = k
    return _KERNELS


def scratch(key: str, shape, dtype) -> np.ndarray:
    """A reusable per-thread full-frame work array (uninitialised). Fresh 8 MB arrays
    cost their page faults on every frame (1024² float64: 1.5 ms to subtract a level
    into a new array, 0.6 ms into this one); only for temporaries that do not leave
    the function that asked for them."""
    cache = getattr(_SCRATCH, "arrays", None)
    if cache is None:
        cache = _SCRATCH.arrays = {}
    k = (key, tuple(shape), np.dtype(dtype).str)
    a = cache.get(k)
    if a is None:
        if len(cache) > 16:  # frame size changed many times: start over
            cache.clear()
        a = cache[k] = np.empty(shape, dtype)
    return a


@dataclass
class Detection:
    """Detected spots of one frame, one entry per kept (deblended) object."""

    labels: np.ndarray  #: (H, W) int32 label image (0 = background; deblended objects)
    label: np.ndarray  #: (n,) label id of each kept object in ``labels``
    peak_x: np.ndarray  #: (n,) column of the brightest valid pixel
    peak_y: np.ndarray  #: (n,) row of the brightest valid pixel
    peak: np.ndarray  #: (n,) brightest pixel value (ADU, background included)
    npix: np.ndarray  #: (n,) object area in pixels
    bbox: np.ndarray  #: (n, 4) x, y, width, height (OpenCV stats order)
    flux: np.ndarray  #: (n,) background-subtracted sum over the object's valid pixels (ADU)
    flag: np.ndarray  #: (n,) Flag.BORDER where the object touches the frame edge, DEBLENDED
    threshold: float  #: threshold used, ADU above background (scalar summary)
    #: (n,) spot index (0-based, this frame) of the first object split from the same
    #: component; a spot's own index if it was not deblended
    parent: np.ndarray | None = None
    warning: str | None = None  #: implausible-detection warning for this frame, or None
    #: (H, W) bool: hot/dead pixels found by detection (excluded everywhere), or None
    hot: np.ndarray | None = None

    def __post_init__(self):
        if self.parent is None:
            self.parent = np.arange(self.label.size, dtype=np.int64)

    @property
    def n(self) -> int:
        return self.label.size


def detection_image(img, level, bad=None, smooth=True, out=None) -> np.ndarray:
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


_NO_FILL = (np.empty(0, np.int64), np.empty(0, np.int32))
_ZERO = np.zeros(1)  # object_stats' level for values already subtracted
_ALL_OK = np.empty(0, bool)  # object_stats: every pixel valid


def _objects(pix, nlab: int, v: np.ndarray, ok: np.ndarray, fill=_NO_FILL):
    """Per-label (0..nlab-1) area, bbox, brightest valid pixel (row, col) and flux of the
    labelled pixels ``pix = (rows, cols, label)`` (raster order) with values ``v``.
    ``fill``: (flat indices of the pixels, flat int32 label image) to write the
    labels to, or empty arrays."""
    rows, cols, lab = pix
    area, bbox, first, flux = kernels().object_stats(rows, cols, lab, v, _ZERO, ok, nlab, *fill)
    if not lab.size:  # np.bincount's dtype for an empty list, as before
        flux = np.bincount(lab, weights=np.where(ok, v, 0.0), minlength=nlab)
    pr = rows[first] if lab.size else np.zeros(nlab, np.int64)
    pc = cols[first] if lab.size else np.zeros(nlab, np.int64)
    return area, bbox, pr, pc, flux


def _pixel_lists(labels: np.ndarray):
    """(rows, cols, label) of the labelled pixels of a label image, raster order."""
    flat = np.flatnonzero(labels)
    rows, cols = np.divmod(flat, labels.shape[1])
    return rows, cols, labels.ravel()[flat].astype(np.int64)


def _candidates(dv, lm, plab, nlab, keep, thresh, noise, prow, pcol, smooth, lm_above=False):
    """Components to deblend: >= 2 local maxima rising PROMINENCE filtered-noise σ
    above the threshold (``lm``: the listed pixels that are local maxima;
    ``lm_above``: only those above that level already, label_list's ``tlm``)."""
    # A branch must rise PROMINENCE filtered-noise σ above a level >= the threshold:
    # local maxima below that (noise bumps in a star's wings) cannot start one.
    if not lm_above:
        knoise = KERNEL_NOISE if smooth else 1.0
        tl = thresh if np.ndim(thresh) == 0 else thresh[prow, pcol]
        nl = noise if np.ndim(noise) == 0 else noise[prow, pcol]
        lm = lm & (dv >= tl + PROMINENCE * knoise * nl)
    nmax = np.bincount(plab[lm], minlength=nlab)
    cand = keep & (nmax >= 2)
    cand[0] = False
    return cand


def deblend_components(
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
    nlab = int(labels.max()) + 1 if labels.size else 1
    if pix is None:
        pix = _pixel_lists(labels)
    prow, pcol, plab = pix
    dv = det[prow, pcol]
    lm = kernels().local_max_image(det, prow, pcol)
    newl, root = _deblend_lists(
        labels.shape, pix, nlab, dv, lm, ids, thresh, noise, nthresh, cont, gain, smooth
    )
    out = labels if inplace and labels.dtype == np.int32 else np.zeros(labels.shape, np.int32)
    out[prow, pcol] = newl
    return out, root


def _deblend_lists(
    shape, pix, nlab, dv, lm, ids, thresh, noise, nthresh, cont, gain, smooth, lm_above=False
):
    """:func:`deblend_components` on the pixel lists: the new id of every listed pixel
    (0: dropped) and ``root``. ``dv``: detection-image values of the listed pixels,
    ``lm``: which of them are local maxima (float32, 8-neighbours); ``lm_above``: see
    :func:`_candidates`."""
    keep = np.zeros(nlab, bool)
    keep[ids] = True
    prow, pcol, plab = pix
    cand = _candidates(dv, lm, plab, nlab, keep, thresh, noise, prow, pcol, smooth, lm_above)
    if not cand.any() or nthresh <= 1:  # nothing to split: kept components renumbered
        plain = np.flatnonzero(keep)
        if plain.size == nlab - 1 and (plain.size == 0 or plain[0] == 1):
            # every component kept: the renumbering is the identity
            return plab.astype(np.int32), np.concatenate([[0], plain])
        comp_lut = np.zeros(nlab, np.int32)
        comp_lut[plain] = np.arange(1, plain.size + 1, dtype=np.int32)
        return comp_lut[plab], np.concatenate([[0], plain])
    knoise = KERNEL_NOISE if smooth else 1.0
    leaf_c = None
    root_of = [0]  # leaf id -> component id
    if cand.any() and nthresh > 1:
        insel = cand[plab]
        rr, cc = prow[insel], pcol[insel]
        r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
        # Per-component peak, threshold at the peak and total flux.
        ll = plab[insel]
        dv_c = dv[insel]
        n_c = noise if np.ndim(noise) == 0 else noise[rr, cc]
        sig_l = knoise * np.sqrt(n_c**2 + np.maximum(dv_c, 0.0) / max(gain, 1e-12))
        peak = np.full(nlab, -np.inf)
        np.maximum.at(peak, ll, dv_c)
        total = np.bincount(ll, weights=dv_c, minlength=nlab)
        tt = np.full(nlab, np.inf)
        tpix = np.broadcast_to(thresh, (ll.size,)) if np.ndim(thresh) == 0 else thresh[rr, cc]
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
        o = np.argsort(-dv_c, kind="stable")
        ll, dvs = ll[o], dv_c[o]
        levtab = tt[:, None] * np.exp(logr[:, None] * (np.arange(int(nthresh)) / nthresh))
        sig1 = np.broadcast_to(sig_l, (o.size,))[o]
        leaf_all = lut[ll]
        act = np.arange(o.size)  # pixels above the previous level (levels only rise)
        # Branches at each level: components of the pixels above it, by the list
        # kernel in the region's coordinates (the numbering cv2.connectedComponents
        # gives on the region's crop).
        K = kernels()
        hh, ww = r1 - r0, c1 - c0
        rflat = (rr - r0) * ww + (cc - c0)  # raster order; sorted position j is o[j]
        on = np.zeros(o.size, bool)
        lab_r = np.zeros(o.size, np.int64)
        for i in range(1, int(nthresh)):
            lev_a = levtab[ll[act], i]
            keep_a = dvs[act] > lev_a
            act, lev_a = act[keep_a], lev_a[keep_a]
            if act.size < 2:
                break
            on[:] = False
            on[o[act]] = True
            rl = np.flatnonzero(on)
            _, _, lab_rl, ns, _, area = K.label_list(rflat[rl], dv_c[rl], hh, ww, np.inf)
            if ns <= 2:
                continue
            lab_r[rl] = lab_rl
            s1 = lab_r[o[act]]
            flux = np.bincount(s1, weights=dvs[act], minlength=ns)
            first = np.zeros(ns, np.int64)
            pos = np.arange(act.size)
            first[s1[::-1]] = pos[::-1]  # last write wins: the brightest pixel of each branch
            pk = first[1:]
            comp = ll[act[pk]]
            parent_leaf = leaf_all[act[pk]]
            signif = (
                (area[1:] >= BRANCH_AREA)
                & (flux[1:] >= cont * total[comp])
                & (dvs[act[pk]] - lev_a[pk] >= PROMINENCE * sig1[act[pk]])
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
        # Grow the final leaves over the unassigned pixels of their own component
        # (per candidate pixel, raster order).
        leafp = np.empty(o.size, np.int64)
        leafp[o] = leaf_all
        root_arr = np.asarray(root_of, dtype=np.int64)
        leafp = K.grow_leaves(rr - r0, cc - c0, leafp, plab[insel], root_arr, hh, ww, max(hh, ww))
        leaf_c = leafp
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
    newl = comp_lut[plab]  # split components map to 0 here ...
    if used.size:  # ... and their pixels take their leaf's id
        newl[insel] = np.where(leaf_c > 0, leaf_lut[leaf_c], newl[insel])
    return newl, np.concatenate([[0], roots])


def _clean(dv, nlab, ids, area, t, pix) -> np.ndarray:
    """Drop faint components explained by the wing of a large one (module docstring).
    ``dv``: detection-image values of the labelled pixels ``pix``."""
    big = ids[area[ids - 1] >= CLEAN_AREA]
    if big.size == 0 or ids.size < 2:
        return ids
    # any component 10x smaller and fainter than a big one nearby: only those with
    # at most a tenth of the largest big area can be dropped
    small = ids[area[ids - 1] * 10 <= area[big - 1].max()]
    if small.size == 0:
        return ids
    K = kernels()
    rows, cols, lab = pix
    v = dv
    sel = np.zeros(nlab, bool)
    sel[big] = True  # moments of the big components only
    mx, my, sxx, syy, sxy, first = K.clean_moments(rows, cols, lab, v, nlab, sel)
    first = first[1:]  # each label's brightest pixel
    pr, pc = rows[first], cols[first]
    pk = np.concatenate([[-np.inf], v[first]])
    tp = t if np.ndim(t) == 0 else t[pr, pc]
    tp = np.broadcast_to(tp, pr.shape)
    drop = np.zeros(nlab, bool)
    # (big, small) pairs within 6 wing σ of the big component's centre
    reach = 6.0 * np.sqrt(CLEAN_INFLATE * np.maximum(sxx[big], syy[big]))
    px = pc[small - 1].astype(np.float64)
    py = pr[small - 1].astype(np.float64)
    bj, sj = K.ball_pairs(mx[big], my[big], reach, px, py)
    if bj.size == 0:
        return ids
    bi, si = big[bj], small[sj]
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


#: initial length of the fused pass's pixel lists, as a fraction of the frame
_LIST_FRACTION = 32


def _fast_list(img, level, t, smooth=True):
    """The pixels above ``t`` of the detection image (scalar level and threshold, no
    bad pixels) without a full-frame detection image: flat indices, detection and
    raw values (views of per-thread scratch() lists: they must not leave
    :func:`detect`); None where detection_image takes its general path (a pixel not
    finite; with ``smooth`` also a frame sum that is not), as before."""
    img = np.ascontiguousarray(img)
    cap = max(1024, img.size // _LIST_FRACTION)
    K = kernels()
    kern = K.smooth_threshold if smooth else K.subtract_threshold
    while True:
        bufs = getattr(_SCRATCH, "lists", None)  # the last three lists, if long enough
        if bufs is None or bufs[0].size != cap:
            bufs = _SCRATCH.lists = tuple(
                scratch(f"list_{k}", (cap,), dt)
                for k, dt in (("i", np.int64), ("d", float), ("r", float))
            )
        n, mx = kern(img, float(level), float(t), *bufs)
        if n <= cap:
            break
        cap = n
    if mx >= 0x7FF0000000000000:  # a value is not finite: nor is the sum
        return None
    if smooth:  # without the filter, finite values are enough (detection_image)
        amax = float(np.uint64(mx).view(np.float64))
        if amax * img.size > 1e307 and not np.isfinite(img.sum()):  # the sum overflows
            return None
    return bufs[0][:n], bufs[1][:n], bufs[2][:n]


def _gather(a: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """``a`` at the flat indices ``flat`` (C order)."""
    if a.flags.c_contiguous:
        return a.reshape(-1)[flat]
    return a[np.divmod(flat, a.shape[1])]


def _siblings(r: np.ndarray):
    """Per object, the index of the first object with the same root ``r`` and whether
    it has siblings (np.unique's answer; ``r`` is sorted, as detect makes it)."""
    if r.size == 0 or (r[1:] < r[:-1]).any():
        _, first_idx, inv = np.unique(r, return_index=True, return_inverse=True)
        return first_idx[inv].astype(np.int64), np.bincount(inv)[inv] > 1
    same = r[1:] == r[:-1]
    parent = np.arange(r.size, dtype=np.int64)
    parent[1:][same] = 0
    np.maximum.accumulate(parent, out=parent)
    deblended = np.zeros(r.size, bool)
    deblended[1:] = same
    deblended[:-1] |= same
    return parent, deblended


def detect(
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
    grouped in 8-connected components (numbered as ``cv2.connectedComponents``
    numbers them), filtered by area and deblended (module docstring). ``bad``
    pixels never set a peak or a flux.

    Everything after the threshold works on the list of pixels above it (raster
    order). In the common case (smoothing, no bad pixels, scalar level and
    threshold, finite frame) one numba pass filters and thresholds the frame
    without writing a full-frame detection image; components are a union-find over
    the list."""
    K = kernels()
    h, w = img.shape
    img = np.asarray(img, dtype=np.float64)
    level, rms = background.level, background.rms
    t = threshold_adu if threshold_adu is not None else threshold * rms
    fast = None
    if bad is None and np.ndim(level) == 0 and np.ndim(t) == 0 and img.size:
        fast = _fast_list(img, level, t, smooth)
    if fast is not None:
        flat, dv, iv = fast
        det = None
    else:
        det = detection_image(img, level, bad, smooth, out=scratch("det", img.shape, np.float64))
        above = np.greater(det, t, out=scratch("above", img.shape, bool))
        flat = flat_nonzero(above.view(np.uint8))
        dv = _gather(det, flat)
        iv = _gather(img, flat)
    # Components, and for the fused pass the local maxima among the listed pixels
    # that may start a branch (_candidates; without a detection image: scalars only).
    tlm = np.inf
    if det is None and deblend and np.ndim(rms) == 0:
        tlm = t + PROMINENCE * (KERNEL_NOISE if smooth else 1.0) * rms
    prow, pcol, plab, nlab, lm, area = K.label_list(flat, dv, h, w, float(tlm))
    area = area[1:]  # np.bincount(plab, minlength=nlab)[1:]
    pix = (prow, pcol, plab)
    keep = area >= min_area
    if max_area is not None:
        keep &= area <= max_area
    ids = np.flatnonzero(keep) + 1
    warning = None
    tiny = np.count_nonzero(area < max(min_area, 5))
    mpx = img.size / 1e6
    if tiny > FLOOD_PER_MPX * mpx and tiny > FLOOD_FRACTION * area.size:
        warning = (
            f"{tiny / mpx:.0f} noise-like fragments per Mpx above the threshold: the noise"
            " is probably underestimated (clipped or quantised data?) or the background"
            " uneven; try a higher --threshold, --threshold-adu or --background mesh"
        )
    if ids.size > 1:
        ids = _clean(dv, nlab, ids, area, t, pix)
    if deblend and ids.size:
        if det is None and tlm == np.inf:  # the fused pass with a noise map
            det = detection_image(img, level, bad, smooth)
        if det is not None:
            lm = K.local_max_image(det, prow, pcol)
        keepl, root = _deblend_lists(
            (h, w),
            pix,
            nlab,
            dv,
            lm,
            ids,
            t,
            rms,
            deblend_nthresh,
            deblend_cont,
            gain,
            smooth,
            # label_list's maxima are those at or above tlm, _candidates' level
            lm_above=det is None,
        )
        nobj = root.size
        obj = np.arange(1, nobj)
        sel = slice(1, nobj)  # = obj, as views
    else:
        keepl = plab.astype(np.int32)  # every component, as the label image had them
        root = np.arange(nlab)
        nobj = nlab
        obj = sel = ids
    labels = np.zeros((h, w), np.int32)
    # Objects over the whole list (the kernel also fills ``labels``): the dropped
    # pixels (id 0) only feed label 0's entries, which no object reads (each label's
    # reductions run in list order).
    if np.ndim(level) == 0:
        lv = np.full(1, level, np.float64)
    else:
        lv = level[prow, pcol].astype(np.float64, copy=False)
    if fast is not None:  # the fused pass: every value finite, no bad pixel
        okv = _ALL_OK
    else:
        okv = np.isfinite(iv) if bad is None else np.isfinite(iv) & ~bad[prow, pcol]
    oarea, bbox, first, flux = K.object_stats(
        prow, pcol, keepl, iv, lv, okv, nobj, flat, labels.reshape(-1)
    )
    if oarea[0] == keepl.size:  # no kept pixel: np.bincount's empty dtype, as before
        flux = np.zeros(nobj, np.int64)
    bbox = bbox[sel]
    fo = first[sel]  # each object's brightest valid pixel (index into the list)
    r = root[sel]
    # siblings: the first object of each component is the parent of all
    parent, deblended = _siblings(r)
    x0, y0 = bbox[:, 0], bbox[:, 1]
    border = (x0 == 0) | (y0 == 0) | (x0 + bbox[:, 2] == w) | (y0 + bbox[:, 3] == h)
    flag = np.where(border, int(Flag.BORDER), 0) | np.where(deblended, int(Flag.DEBLENDED), 0)
    return Detection(
        labels=labels,
        label=obj if obj.dtype == np.int64 else obj.astype(np.int64),
        peak_x=pcol[fo],
        peak_y=prow[fo],
        peak=iv[fo],  # = img at (peak_y, peak_x): iv lists img's values
        npix=oarea[sel],
        bbox=bbox,
        flux=flux[sel],
        flag=flag if flag.dtype == np.int64 else flag.astype(np.int64),
        threshold=float(t) if np.ndim(t) == 0 else threshold * background.global_rms,
        parent=parent,
        warning=warning,
    )
