"""Fast Gaussian fitting (FGF), paper 003 §2.3–2.4, eq. 12–21.

Two closed-form passes of the log-linear weighted least squares of eq. 15::

    min Σ_{i∈U} ( I_i (m x_i² + n y_i² + p x_i + q y_i + k + ln I_i) )²

solved from the 5x5 normal equations (eq. 16) and mapped back with eq. 17
(``x_c = -p/2m``, ``σ_x = 1/sqrt(2m)``, ``A = exp(p²/4m + q²/4n - k)``).

1. Pass 1: ``U`` = the five brightest usable pixels (§2.4 (2)(i)).
2. The pass-1 model gives ``Ŝ_i`` (eq. 18), ``N̂_i = I_i - Ŝ_i`` (eq. 19) and
   ``SNR_i = |Ŝ_i / N̂_i|`` for every usable pixel.
3. Pass 2: ``U = {SNR_i > T}`` (eq. 21), ``T = 3`` (§3.2); FGF again.

Interpretations (the paper leaves these open):

* ``I_i`` is the background-subtracted intensity ``data - batch.background``;
  the paper's simulations have no background (eq. 22). Only pixels with
  ``I_i > 0`` can enter the logarithm: "usable" = valid, unsaturated
  (§2.4 (1): saturated pixels are excluded), ``I_i > 0``.
* The star area of §2.4 (1) is the cutout: the detection stage already
  removed components of fewer than 5 pixels; we additionally require at least
  ``min_pixels = 5`` usable pixels (else NaN + ``FAILED``).
* Eq. 20 is missing from the text. We read it from the definition under
  eq. 11 (``r_i = S_i / N_i``, SNR = ``|r_i|``) with the eq. 18–19 estimates:
  ``SNR_i = Ŝ_i / |I_i - Ŝ_i|``. Note this selects pixels where the pass-1
  model fits well, which includes bright pixels but is a per-pixel random
  draw, not a noise-level threshold.
* §3.2 requires ``|U| ≥ 5`` but does not say what happens otherwise; we then
  add usable pixels in decreasing SNR order.
* The paper does not notice that eq. 15 is singular when U spans fewer than
  3 distinct columns or rows (``X² = X`` on two columns): an undersampled
  spot (σ ≈ 0.5) centred between two columns has exactly that as its five
  brightest pixels. Both passes therefore add pixels (pass 1 by brightness,
  pass 2 by SNR) until U spans 3 rows and 3 columns and the fit has a maximum
  (m, n > 0). Only pixels above ``T x batch.noise`` may be added; if none is
  left the spot fails (NaN + ``FAILED``) instead of returning a log fit
  through pure noise (which gave ~1 % errors of ~1 px in the noise sweep).
* Fallback beyond the paper (``fallback=True``, default; ``fallback=False``
  is exactly the paper behaviour above; kernel in ``_fgf_kernel.py``).
  An axis is *bad* when pass 1 cannot be solved on it (its pixels span < 3
  distinct coordinates, eq. 16 singular, or no maximum) or its width is
  ill-determined: ``SE(m)/m > rse_max`` (0.2) with ``cov = batch.noise² M⁻¹``
  of eq. 16 (the eq. 15 rows ``I a`` have residual noise ≈ noise per pixel).
  The bad axis's σ is then fixed and the reduced eq. 15 (same rows and
  weights, the known ``I m X²`` term moved to the target) solved for the
  rest; the other axis stays free if then well determined, else both widths
  are fixed to one value. Pass 2 selects U with that model, first tries the
  free system again (kept if both widths are well determined) and otherwise
  solves the reduced one. The final position of a reduced fit carries
  ``Flag.SIGMA_COLLAPSE`` (``sigma_fixed`` column); the spot fails only when
  no reduced system can be solved.
* Which σ: the value (16 widths 0.2 .. min(h, w)/4 px, geometric, then a
  parabola in ln σ) whose reduced fit minimises ``Σ (I - Ŝ)²`` over *all*
  valid pixels of the window: the pixels the log cannot use (noise level,
  ``I ≤ 0``) are what tells a narrow spot from a wide one. The widest grid
  value wins only for flat data → ``FAILED`` (same rule as ``gf``). This
  per-spot profile measured best in the paper's noise sweep, where each spot
  has its own σ ∈ [0.5, 1.2]: 1.1-1.2x CRLB on the refitted spots, against
  4-10x for the batch median σ (the same pixel rules; right only when all
  spots share one σ) and 15-40x for the other axis's σ (σ_x = σ_y fitted
  jointly; first prototype, before the pixel rules below: the other axis of
  such a spot is as undersampled).
* Pixels of the fallback: a log fit is ruined by one noise pixel (3 σ
  exceedances are common in a window) that the widths can no longer absorb.
  With the fallback on, pass-1 growth beyond the five brightest pixels and
  pass-2 growth take only pixels adjacent (8-neighbourhood) to U; the reduced
  pass 1 uses the pixels of U above ``5 x batch.noise`` plus, if that leaves
  too few rows/columns, the brightest usable pixels adjacent to them.
* Last check (fallback on): a free fit whose widths differ by more than 1.5x
  and whose model exceeds some valid pixel by more than ``5 x noise``
  (wings the data do not have: a noise pixel made the third column of the
  wide axis, σ off by 100-300 %, errors ~1 px) is refitted with the wide
  axis bad.
* Coordinates are taken relative to the brightest pixel before building the
  normal equations (same solution in exact arithmetic, better conditioning).
* The model is point-sampled (eq. 4 at pixel centres), as in the paper; on
  pixel-integrated data of σ ≲ 0.7 this gives a small S-curve bias.
* ``m ≤ 0`` or ``n ≤ 0`` (no maximum) after growing U → NaN + ``FAILED``
  (unless the fallback refits it);
  a centre outside the window or a width above ``min(h, w)/4`` (window
  smaller than the spot, same rule as ``gf``) → NaN + ``FAILED``.

Package pixel convention: 0-based, pixel centres on integers, x = column.
"""

from __future__ import annotations

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag


@register(
    "fgf",
    summary="Fast Gaussian fitting: two closed-form log-linear passes, SNR pixel selection",
    paper="paper 003 §2.3-2.4 (Wan et al. 2018)",
    equation="min Σ [I (ln I - ln S)]², eq. 12-17; U = {SNR > T}, eq. 19-21",
    params=(
        Param("T", 3.0, "SNR threshold of the second pass (paper 003 §3.2)", low=0),
        Param("min_pixels", 5, "minimum pixels in U (paper 003 §3.2)", int, low=1),
        Param(
            "snr",
            "residual",
            "'residual': SNR = S/|I-S| (eq. 19 literal); 'noise': SNR = S/batch.noise",
            str,
            ("residual", "noise"),
        ),
        Param(
            "grow_k", 3.0, "pixels added to make eq. 15 solvable must exceed grow_k x noise", low=0
        ),
        Param(
            "fallback",
            True,
            "refit a singular / ill-determined axis with its sigma fixed (beyond the paper;"
            " false = paper behaviour)",
            bool,
        ),
        Param(
            "rse_max",
            0.2,
            "fallback: an axis is ill-determined when SE(m)/m > rse_max",
            low=0,
            low_open=True,
        ),
        Param(
            "err",
            False,
            "add err_x/err_y (delta method; costs about a third of fgf's speed)",
            bool,
        ),
    ),
)
def fgf(
    batch, T=3.0, min_pixels=5, snr="residual", grow_k=3.0, fallback=True, rse_max=0.2, err=False
):
    """Paper 003's two-pass FGF star centroiding (eq. 12–21); see module docstring.

    ``err_x``/``err_y`` (with ``err=True``; off by default because it costs
    about a third of the speed that is fgf's reason to exist): delta method through the final eq. 15 weighted LS
    (``var(ln I) = var/I²``, ``cov θ = M⁻¹ (Σ I² var b bᵀ) M⁻¹``) to ``x_c = -p/2m``;
    fallback widths held fixed (``_fgf_kernel._fgf_err``). The random pixel set U
    is held fixed too: err/scatter 0.93 at 1e4 e⁻, 0.73 at 3e3 e⁻ (σ 1.2 px).
    """
    from spotcli import jit

    k = jit.kernels("spotcli.centroid._fgf_kernel")
    if int(min_pixels) < 5:
        raise ValueError(f"parameter 'min_pixels' must be >= 5, got {min_pixels}")
    if snr not in ("residual", "noise"):
        raise ValueError(f"parameter 'snr' must be 'residual' or 'noise', got '{snr}'")
    if not float(rse_max) > 0:
        raise ValueError(f"parameter 'rse_max' must be > 0, got {rse_max}")
    n = batch.n
    sig_noise = np.ascontiguousarray(batch.noise, dtype=np.float64)
    out = np.empty((n, 13))
    jit.announce("fgf", k.fgf_batch)
    k.fgf_batch(
        batch.data,
        batch.mask,
        np.ascontiguousarray(batch.background, dtype=np.float64),
        float(min(batch.saturation, 1e300)),
        float(T),
        int(min_pixels),
        sig_noise if snr == "noise" else np.zeros(n),
        float(grow_k) * sig_noise,
        bool(fallback),
        float(rse_max),
        sig_noise,
        float(batch.camera.gain) if err else -1.0,
        out,
    )
    ok = out[:, 6] == k.OK
    flag = np.where(ok, 0, int(Flag.FAILED)) | np.where(out[:, 7] > 0, int(Flag.SATURATED), 0)
    flag |= np.where(ok & (out[:, 8] != k.FREE), int(Flag.SIGMA_COLLAPSE), 0)
    h, w = batch.shape
    inside = ok & (out[:, 0] >= -0.5) & (out[:, 0] <= w - 0.5)
    inside &= (out[:, 1] >= -0.5) & (out[:, 1] <= h - 0.5)
    # window smaller than the spot: same rule as gf (sigma > min(h, w)/4)
    inside &= (out[:, 2] <= 0.25 * min(h, w)) & (out[:, 3] <= 0.25 * min(h, w))
    flag |= np.where(ok & ~inside, int(Flag.FAILED), 0)
    nan = np.where(inside, 1.0, np.nan)
    sx, sy, A = out[:, 2], out[:, 3], out[:, 4]
    res = {
        "x": (out[:, 0] + batch.x0) * nan,
        "y": (out[:, 1] + batch.y0) * nan,
        "flag": flag,
        "sigma_x": sx * nan,
        "sigma_y": sy * nan,
        "amplitude": A * nan,
        "flux": 2 * np.pi * sx * sy * A * nan,
        "npix_fit": np.where(ok, out[:, 5], 0).astype(np.int64),
        "sigma_fixed": ok & (out[:, 8] != k.FREE),
    }
    if err:
        res["err_x"] = out[:, 11] * nan
        res["err_y"] = out[:, 12] * nan
    return res
