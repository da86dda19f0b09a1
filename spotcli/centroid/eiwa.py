"""Energy-iteration window-adaptive centroid ``eiwa`` (paper 001, Bao et al. 2022, §III).

Start from the thresholded-CG window ``W0`` and its centroid (eq. 41). Each
iteration raises the accuracy-control threshold ``α_{n+1} = α_n + β`` and keeps
the pixels whose influence on the centroid (eq. 47)

    ∇δ_k = d_k·i_k / I_s + d_k·σ_ik / I_s,   σ_ik = sqrt(i_k / K)

exceeds it (eq. 48); the CG is recomputed on the new window (eq. 41, 49). The
iteration stops when the centroid moves by ``<= ε`` (eq. 39-40) or at the cap.

Interpretations of the paper (also in docs/seeds.md):

* ``i_k`` is the dark/background-subtracted value (eq. 35: ``μ_y' = μ_y - μ_dark``),
  i.e. ``data - batch.background``; the CG of eq. 41/49 weights by ``i_k`` itself
  (the threshold is *not* subtracted, unlike the ``cgt`` baseline).
* ``W0`` = valid pixels with ``i_k > T``, ``T = threshold`` if given, else
  ``k·noise`` (the ``cgt`` default threshold).
* ``d_k`` is the Euclidean distance of the pixel centre to the current 2-D
  centroid (the paper derives the 1-D x case and says y is identical; one window
  ROI' serves both axes in eq. 49).
* ``σ_ik = sqrt(max(i_k, 0)/K)`` with ``K = batch.camera.gain`` (e⁻/ADU), the
  shot-noise sigma in ADU (eq. 36 with the read-noise term left out, as eq. 47).
* ``α_0 = alpha0`` (default 0: the paper gives none), so the first iteration uses
  ``α_1 = β``. Windows only shrink (``W_{n+1} ⊆ W_n``). If a step would empty the
  window the previous window is kept and the spot counts as converged.
* The stopping rule is read literally: ``|c_{n+1} - c_n| <= ε`` (2-D shift),
  including the case where the window did not change. With ``α_0 = 0`` this stops
  at the first iteration unless some W0 pixel has an influence below ``β``, so
  EIWA then equals the W0 window CG. ``skip=True`` is the other reading: an
  iteration that removed no pixel does not count for the ε test, α keeps rising
  until the window changes and the change is ``<= ε`` (or the cap).

Flags: empty ``W0`` (no spot) → NaN + FAILED; cap reached → NOT_CONVERGED; final
window touching the cutout edge or a masked pixel → CLIPPED (position kept).
Extras: ``iterations``, ``npix`` (final window size), ``flux`` (window sum).
"""

from __future__ import annotations

import functools

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag


@functools.cache
def _kernel():
    """The numba kernel (compiled lazily, cached on disk)."""
    from spotcli import jit

    jit.configure()
    from numba import njit

    @njit(cache=True, nogil=True)
    def eiwa_kernel(data, mask, thr, pvar, gain, alpha0, beta, eps, max_iter, skip):
        n, h, w = data.shape
        xo = np.full(n, np.nan)
        yo = np.full(n, np.nan)
        it = np.zeros(n, np.int64)
        status = np.zeros(n, np.int64)  # 0 ok, 1 no spot, 2 not converged
        npix = np.zeros(n, np.int64)
        flux = np.zeros(n)
        edge = np.zeros(n, np.bool_)
        ex = np.full(n, np.nan)
        ey = np.full(n, np.nan)
        win = np.zeros((h, w), np.bool_)
        keep = np.zeros((h, w), np.bool_)  # candidate window W_{n+1}
        for s in range(n):
            sw = 0.0
            sx = 0.0
            sy = 0.0
            cnt = 0
            for r in range(h):
                for c in range(w):
                    v = data[s, r, c]
                    ok = mask[s, r, c] and v > thr[s]
                    win[r, c] = ok
                    if ok:
                        sw += v
                        sx += v * c
                        sy += v * r
                        cnt += 1
            if cnt == 0 or sw <= 0.0:
                status[s] = 1
                continue
            cx = sx / sw
            cy = sy / sw
            alpha = alpha0
            conv = False
            k = 0
            while k < max_iter:
                k += 1
                alpha += beta
                isum = sw
                nsw = 0.0
                nsx = 0.0
                nsy = 0.0
                ncnt = 0
                for r in range(h):
                    for c in range(w):
                        keep[r, c] = False
                        if win[r, c]:
                            v = data[s, r, c]
                            d = np.sqrt((c - cx) ** 2 + (r - cy) ** 2)
                            sig = np.sqrt(max(v, 0.0) / gain)
                            if d * (v + sig) / isum > alpha:
                                keep[r, c] = True
                                nsw += v
                                nsx += v * c
                                nsy += v * r
                                ncnt += 1
                if ncnt == 0 or nsw <= 0.0:
                    conv = True  # keep the previous window
                    break
                win[:, :] = keep
                nx = nsx / nsw
                ny = nsy / nsw
                shift = np.sqrt((nx - cx) ** 2 + (ny - cy) ** 2)
                changed = ncnt != cnt  # windows only shrink
                cx = nx
                cy = ny
                sw = nsw
                cnt = ncnt
                if skip and not changed:
                    conv = True  # stable so far; keep raising α
                    continue
                conv = shift <= eps
                if conv:
                    break
            it[s] = k
            xo[s] = cx
            yo[s] = cy
            npix[s] = cnt
            flux[s] = sw
            if not conv and max_iter > 0:
                status[s] = 2
            # window touching the cutout edge or an invalid pixel; CG error
            touch = False
            vx = 0.0
            vy = 0.0
            for r in range(h):
                for c in range(w):
                    if win[r, c]:
                        var = pvar[s, r, c]
                        vx += (c - cx) ** 2 * var
                        vy += (r - cy) ** 2 * var
                        if r == 0 or c == 0 or r == h - 1 or c == w - 1:
                            touch = True
                        elif not (
                            mask[s, r - 1, c]
                            and mask[s, r + 1, c]
                            and mask[s, r, c - 1]
                            and mask[s, r, c + 1]
                        ):
                            touch = True
            edge[s] = touch
            ex[s] = np.sqrt(vx) / sw
            ey[s] = np.sqrt(vy) / sw
        return xo, yo, it, status, npix, flux, edge, ex, ey

    return eiwa_kernel


@register(
    "eiwa",
    summary="Energy-iteration window-adaptive CG: drop pixels of low centroid influence",
    paper="paper 001 (Bao et al. 2022) §III",
    equation="eq. 47-48: d_k(i_k + sqrt(i_k/K))/I_s > α_n, α_{n+1} = α_n + β; CG eq. 41, 49",
    params=(
        Param("threshold", None, "W0 threshold above background in ADU (default: k·noise)"),
        Param("k", 3.0, "W0 threshold in units of the background noise when not given", low=0),
        Param("beta", 0.0005, "accuracy-control step β (px)", low=0),
        Param("alpha0", 0.0, "initial control threshold α_0 (px)", low=0),
        Param("eps", 0.005, "stop when the centroid moves by <= eps (px)", low=0, low_open=True),
        Param("max_iter", 50, "iteration cap", int, low=1),
        Param("skip", False, "don't test ε on iterations that left the window unchanged", bool),
    ),
)
def eiwa(batch, threshold=None, k=3.0, beta=0.0005, alpha0=0.0, eps=0.005, max_iter=50, skip=False):
    """EIWA centroid (paper 001 eq. 41, 47-49); see the module docstring.

    ``err_x``/``err_y``: linear propagation of the CG over the final window (held
    fixed), per-pixel variance ``noise² + max(i_k, 0)/gain`` (:func:`spotcli.model.pixel_variance`).
    Pixels crossing the un-subtracted threshold add scatter this misses: measured
    err/scatter 0.86 at 1e4 e⁻, 0.70 at 3e3 e⁻, 0.55 at 1e3 e⁻ (σ 0.5-1.2 px).
    """
    if beta < 0:
        raise ValueError(f"parameter 'beta' must be >= 0, got {beta}")
    if eps < 0:
        raise ValueError(f"parameter 'eps' must be >= 0, got {eps}")
    if max_iter < 0:
        raise ValueError(f"parameter 'max_iter' must be >= 0, got {max_iter}")
    gain = float(batch.camera.gain)
    if not gain > 0:
        raise ValueError(f"camera gain must be > 0, got {gain}")
    if threshold is not None:
        thr = np.full(batch.n, float(threshold))
    else:
        thr = k * batch.noise
    from spotcli.model import pixel_variance

    sub = np.ascontiguousarray(batch.subtracted())
    pvar = pixel_variance(batch, np.clip(sub, 0.0, None))
    from spotcli import jit

    jit.announce("eiwa", _kernel())
    xo, yo, it, status, npix, flux, edge, ex, ey = _kernel()(
        sub,
        np.ascontiguousarray(batch.mask),
        np.ascontiguousarray(thr, dtype=np.float64),
        np.ascontiguousarray(pvar, dtype=np.float64),
        gain,
        float(alpha0),
        float(beta),
        float(eps),
        int(max_iter),
        bool(skip),
    )
    flag = (
        np.where(status == 1, int(Flag.FAILED), 0)
        | np.where(status == 2, int(Flag.NOT_CONVERGED), 0)
        | np.where(edge & (status != 1), int(Flag.CLIPPED), 0)
    )
    return {
        "x": xo + batch.x0,
        "y": yo + batch.y0,
        "flag": flag,
        "iterations": it,
        "npix": npix,
        "flux": flux,
        "err_x": ex,
        "err_y": ey,
    }
