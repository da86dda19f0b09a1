"""Robust self-calibration ("tuning") of method parameters (issue 8 item 6).

A method's ``tune`` hook (e.g. ``tc``'s template σ, paper 000 §II-B: the mean
Gaussian-fit radius of collimator spots) must only see spots that can be
trusted: :func:`eligible` keeps high-S/N, isolated, unflagged spots, and
:func:`tune` pools them over as many batches (frames) as the caller collected
and returns, per parameter, the median value, the number of spots it rests on
and their scatter (1.4826·MAD), after a 3-scatter rejection of outliers.
The pipeline collects eligible spots over frames until ``tune_min_spots`` and
warns when the count stays below it.
"""

from __future__ import annotations

import numpy as np

from spotcli.flags import Flag

#: minimum peak S/N ((peak - background) / noise) of a spot used for tuning (a
#: σ 1.2 px spot at peak S/N 8 has a total S/N of about 40; noise blobs stay below 5)
MIN_SNR = 8.0
#: minimum detected area (px): a one-pixel event is not a spot profile
MIN_NPIX = 3
#: flags that disqualify a spot
EXCLUDE = (
    Flag.SATURATED
    | Flag.NEIGHBOR
    | Flag.FAILED
    | Flag.BORDER
    | Flag.CLIPPED
    | Flag.MASKED
    | Flag.BAD_PIXEL
    | Flag.DEBLENDED
)
#: at most this many spots are passed to a hook (the brightest)
MAX_SPOTS = 256


def eligible(batch, min_snr: float = MIN_SNR) -> np.ndarray:
    """(n,) bool: spots fit to tune on: peak S/N ≥ ``min_snr`` (8), area ≥ 3 px, no
    other spot's pixels in the window, none of the :data:`EXCLUDE` flags."""
    with np.errstate(invalid="ignore", divide="ignore"):
        snr = (batch.peak - batch.background) / batch.noise
    ok = np.isfinite(snr) & (snr >= min_snr)
    ok &= (batch.flag & int(EXCLUDE)) == 0
    ok &= batch.npix >= MIN_NPIX
    others = getattr(batch, "others", None)
    if others is not None:
        ok &= ~others.any(axis=(1, 2))
    return ok


def _per_spot(hook, batch, kwargs) -> dict[str, np.ndarray]:
    """Per-spot values of every parameter the hook sets: its ``per_spot`` variant
    if it has one, else the hook on each spot alone."""
    fn = getattr(hook, "per_spot", None)
    if fn is not None:
        return {k: np.asarray(v, dtype=float) for k, v in fn(batch, **kwargs).items()}
    vals: dict[str, list] = {}
    for i in range(batch.n):
        for k, v in hook(batch.take(np.array([i])), **kwargs).items():
            vals.setdefault(k, []).append(float(v))
    return {k: np.asarray(v) for k, v in vals.items()}


def robust_value(v: np.ndarray) -> dict:
    """``{"value", "count", "scatter"}``: median after rejecting values more than 3
    scatters (1.4826·MAD) from the median; NaN value when nothing is finite."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"value": float("nan"), "count": 0, "scatter": float("nan")}
    med = np.median(v)
    sc = 1.4826 * np.median(np.abs(v - med))
    if sc > 0:
        v = v[np.abs(v - med) <= 3 * sc]
        med = np.median(v)
        sc = 1.4826 * np.median(np.abs(v - med))
    return {"value": float(med), "count": int(v.size), "scatter": float(sc)}


def tune(method, params: dict, batches) -> dict[str, dict]:
    """Tune the parameters of ``method`` (a registry Method or name) that ``params``
    leaves unset (missing or None) from the eligible spots of ``batches``.

    Returns ``{param: {"value", "count", "scatter"}}`` (empty if the method has no
    hook or every tunable parameter is set). ``count`` 0 means no eligible spot
    could be used (value NaN); the caller decides whether that is an error.
    """
    from spotcli.centroid import get

    m = get(method) if isinstance(method, str) else method
    hook = getattr(m, "tune", None) or getattr(m, "calibrate", None)
    if hook is None:
        return {}
    kwargs = {**m.defaults(), **{k: v for k, v in (params or {}).items() if v is not None}}
    pooled: list = []
    for b in batches:
        if b.n == 0:
            continue
        ok = eligible(b)
        if ok.any():
            pooled.append(b.take(np.flatnonzero(ok)))
    values: dict[str, list] = {}
    if pooled:
        snr = np.concatenate([(b.peak - b.background) / b.noise for b in pooled])
        order = np.argsort(-snr, kind="stable")[:MAX_SPOTS]
        keep = np.zeros(snr.size, bool)
        keep[order] = True
        start = 0
        for b in pooled:
            sel = np.flatnonzero(keep[start : start + b.n])
            start += b.n
            if sel.size:
                for k, v in _per_spot(hook, b.take(sel), kwargs).items():
                    values.setdefault(k, []).append(v)
    out = {}
    names = set(values)
    if not names:  # nothing eligible: the parameters without a default, count 0
        names = {p.name for p in m.params if p.default is None}
    for k in sorted(names):
        if (params or {}).get(k) is not None:
            continue
        v = np.concatenate(values[k]) if k in values else np.empty(0)
        out[k] = robust_value(v)
    return out
