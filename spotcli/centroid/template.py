"""Template correlation family: ``tc`` (paper 000, Meng et al. 2023, §II-B).

The spot cutout is compared with a set of *comparable images*: a Gaussian
template (eq. 1, ``I0 = 255``, ``sigma = sigma_mean``) sampled at the pixel
centres of the cutout after shifting it by every multiple of ``1/N`` px (the
N-fold subdivided template of Fig. 3, sampled every N sub-pixels). The Pearson
correlation coefficient (eq. 10) is computed against every shift and the shift
with the largest PCC is the answer (eq. 11).

Interpretations of the paper (also in docs/seeds.md):

* **Spot image.** The paper extracts an ``m × n`` spot image from the frame. Here
  it is a square of side ``size`` (default ``2·ceil(3σ)+1``, at most the cutout
  side) centred on the maximum of the 3 × 3 box sum inside the cutout, so a hot
  pixel does not win and an integer shift of the spot shifts the answer exactly.
  Pixels of that square outside the cutout are invalid (masked PCC) and the spot
  gets ``Flag.CLIPPED``.
* **Shift grid.** Eq. 11 (``Δ = (ind - m·N/2)/N``, ``ind = 0 … m·N-1``) spans the
  whole spot image, i.e. ``(m·N)²`` candidates; the paper's FPGA trace shows
  about 40 × 40 for a 5 × 5 spot (N = 8). Shifts are measured from the centre of
  the spot image and lie on the grid ``k/N`` (the integer pixel positions are on
  it). ``search`` limits the grid to ``|Δ| <= search`` px (default 1 px = 41 × 41
  shifts at N = 20: the centre of a spot is within ~0.5 px of its peak pixel);
  ``search=0`` gives the paper's full range. An argmax on the edge of the
  searched range, or a centre beyond the cutout's outer pixel edges, means the
  spot lies outside: NaN + ``Flag.FAILED``.
* **Template sampling.** "Sampling the template every N pixels" is read as point
  samples of the continuous Gaussian (``sampling="point"``, default); the
  pixel-integrated template of eq. 3-5 (``sampling="integrated"``) is offered
  as an option. ``sigma`` always means the sigma of that template model.
* **sigma_mean.** The paper averages Gaussian-fit radii of collimator spots.
  :func:`calibrate` does the same on the brightest spots of a frame with a small
  batched Levenberg-Marquardt fit of the *same* model as the template (so a
  point-sampled template gets the point-sampled fit sigma, ≈ sqrt(σ² + 1/12)
  for a pixel-integrated spot). It is registered as ``calibrate=`` and called by
  the pipeline when ``sigma`` is unset; calling ``tc`` directly with
  ``sigma=None`` calibrates on the batch itself (no fit → every spot FAILED).
* **Batching.** PCCs of all spots against all shifts are one matrix product of
  zero-mean unit-norm vectors (``(n, P) @ (P, K)``); spots with masked pixels use
  the masked form of eq. 10 (three products, template statistics over the valid
  pixels only).
* **Beyond the paper:** ``refine=True`` puts a parabola through the PCC peak and
  its neighbours along each axis (sub-grid vertex). ``check=True`` (default)
  flags a spot whose best-fit residual is inconsistent with the noise model plus
  a template-shape tolerance ``sigma_tol`` (a template sigma that does not fit),
  or whose matched amplitude has ``snr < min_snr`` (no spot): NaN + FAILED.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from spotcli.centroid.registry import Param, register
from spotcli.flags import Flag

_CHUNK = 2048  # spots per matrix product (bounds the (chunk, K) PCC buffer)


# ----------------------------------------------------------------------------- templates
def shift_grid(n_pix: int, N: int, search: float) -> np.ndarray:
    """Candidate shifts (px, from the cutout centre) along one axis of ``n_pix`` pixels.

    ``search > 0``: ``k/N`` for ``|k/N| <= search``; ``search == 0``: eq. 11's
    full range ``ind/N - n_pix/2`` for ``ind = 0 … n_pix·N - 1``.
    """
    if search and search > 0:
        k = int(np.floor(search * N + 1e-9))
        return np.arange(-k, k + 1, dtype=np.float64) / N
    return np.arange(n_pix * N, dtype=np.float64) / N - n_pix / 2.0


def _profile(n_pix: int, shifts: np.ndarray, sigma: float, sampling: str) -> np.ndarray:
    """(n_pix, K) 1-D template profile: pixel ``c`` for centre ``(n_pix-1)/2 + shift``."""
    if sampling in ("point", "integrated"):
        from spotcli.model import axis_profile

        # the unit-flux profile scaled so that the peak of a centred profile is ~1
        centre = (n_pix - 1) / 2.0 + np.asarray(shifts, dtype=np.float64)
        return axis_profile(centre, sigma, n_pix, sampling).T * (np.sqrt(2 * np.pi) * sigma)
    raise ValueError(f"parameter 'sampling' must be 'point' or 'integrated', got '{sampling}'")


@lru_cache(maxsize=16)
def templates(h: int, w: int, N: int, sigma: float, search: float, sampling: str = "point"):
    """Comparable images for an ``(h, w)`` cutout (paper 000 Fig. 3).

    Returns ``(T, That, dx, dy)``: ``T`` (P, K) raw templates with I0 = 255,
    ``That`` the same centred and normalised to unit norm (eq. 10 denominators),
    and the (Ky,), (Kx,) shift grids; column ``k = iy·Kx + ix``.
    """
    dx = shift_grid(w, N, search)
    dy = shift_grid(h, N, search)
    gx = _profile(w, dx, sigma, sampling)  # (w, Kx)
    gy = _profile(h, dy, sigma, sampling)  # (h, Ky)
    T = 255.0 * (gy[:, None, :, None] * gx[None, :, None, :]).reshape(h * w, dy.size * dx.size)
    Tc = T - T.mean(axis=0, keepdims=True)
    nrm = np.sqrt((Tc * Tc).sum(axis=0, keepdims=True))
    That = Tc / np.where(nrm > 0, nrm, 1.0)
    for a in (T, That, dx, dy):
        a.setflags(write=False)
    return T, That, dx, dy


def _pcc_chunks(data, mask, sigma: float, N: int, search: float, sampling: str):
    """Yield ``(idx, rho, vs)`` per chunk of spots: ``rho`` (m, K) eq. 10 for spots
    ``idx``, ``vs = Σ (spot - mean)²``. Full spots: one product of normalised vectors;
    spots with invalid pixels: the masked form (template sums over valid pixels)."""
    n, h, w = data.shape
    T, That, _, _ = templates(h, w, int(N), float(sigma), float(search), sampling)
    P, K = T.shape
    chunk = max(1, min(_CHUNK, BANK_MAX // (4 * K)))  # (chunk, K) buffers stay bounded
    s = data.reshape(n, P)
    m = mask.reshape(n, P)
    full = m.all(axis=1)
    idx_full = np.flatnonzero(full)
    for i in range(0, idx_full.size, chunk):
        j = idx_full[i : i + chunk]
        sc = s[j] - s[j].mean(axis=1, keepdims=True)
        v = (sc * sc).sum(axis=1)
        sc /= np.sqrt(np.where(v > 0, v, 1.0))[:, None]
        rho = sc @ That
        rho[v <= 0] = np.nan
        yield j, rho, v
    idx_m = np.flatnonzero(~full)
    if idx_m.size:
        T2 = T * T
        for i in range(0, idx_m.size, chunk):
            j = idx_m[i : i + chunk]
            mk = m[j].astype(np.float64)
            s0 = np.where(m[j], s[j], 0.0)
            nv = np.maximum(mk.sum(axis=1), 1)[:, None]
            ss = s0.sum(axis=1)[:, None]
            v = (s0 * s0).sum(axis=1)[:, None] - ss * ss / nv
            st = mk @ T
            vt = mk @ T2 - st * st / nv
            cov = s0 @ T - ss * st / nv
            with np.errstate(invalid="ignore", divide="ignore"):
                rho = cov / np.sqrt(np.maximum(v * vt, 0.0))
            rho[~np.isfinite(rho)] = -np.inf
            rho[v[:, 0] <= 0] = np.nan
            yield j, rho, v[:, 0]


def pcc(batch, sigma: float, N: int = 20, search: float = 1.0, sampling: str = "point"):
    """(n, Ky, Kx) Pearson correlation (eq. 10) of every spot with every shifted template.

    Also returns ``(dx, dy, vs)`` with ``vs = Σ (spot - mean)²`` over valid pixels.
    Invalid pixels (``mask == False``) are left out of both spot and template sums.
    Holds all ``n × K`` coefficients: for inspection and tests; ``tc`` works per chunk.
    """
    h, w = batch.shape
    _, _, dx, dy = templates(h, w, int(N), float(sigma), float(search), sampling)
    rho = np.empty((batch.n, dy.size * dx.size))
    vs = np.empty(batch.n)
    for j, r, v in _pcc_chunks(batch.data, batch.mask, sigma, N, search, sampling):
        rho[j] = r
        vs[j] = v
    return rho.reshape(batch.n, dy.size, dx.size), dx, dy, vs


# ----------------------------------------------------------------------------- calibration
def fit_gaussian(data, mask, sampling: str = "point", n_iter: int = 40):
    """Batched Levenberg-Marquardt fit of ``A·G(x, y, s) + B`` to (n, h, w) cutouts.

    ``G`` is the point-sampled (peak 1) or pixel-integrated (peak ~1) Gaussian of
    :func:`_profile`. Returns a dict of (n,) arrays ``x, y, sigma, amp, bg, ok``
    in cutout coordinates. Used for the template sigma (paper 000 §II-B: "fitting
    the captured laser spots to the Gaussian function") and as the reference
    Gaussian fit of the seed benchmarks; not a replacement for the ``gf`` family.
    """
    from scipy.special import erf

    d = np.asarray(data, dtype=np.float64)
    m = np.broadcast_to(np.asarray(mask, dtype=bool), d.shape).astype(np.float64)
    n, h, w = d.shape
    xc = np.arange(w, dtype=np.float64)
    yc = np.arange(h, dtype=np.float64)
    # start: background = low quartile of valid pixels, moments of the excess
    flat = np.where(m > 0, d, np.nan).reshape(n, -1)
    bg = np.nanpercentile(flat, 25, axis=1)
    e = np.clip(d - bg[:, None, None], 0, None) * m
    tot = np.maximum(e.sum(axis=(1, 2)), 1e-12)
    x = (e.sum(axis=1) @ xc) / tot
    y = (e.sum(axis=2) @ yc) / tot
    r2 = (xc[None, None, :] - x[:, None, None]) ** 2 + (yc[None, :, None] - y[:, None, None]) ** 2
    s = np.sqrt(np.clip((e * r2).sum(axis=(1, 2)) / tot / 2.0, 0.09, 0.25 * min(h, w) ** 2))
    amp = np.nanmax(flat, axis=1) - bg
    p = np.stack([x, y, np.log(s), amp, bg], axis=1)
    lam = np.full(n, 1e-2)
    sq2pi = np.sqrt(2 * np.pi)

    def model(p, jac):
        x, y, ls, a, b = (p[:, i] for i in range(5))
        s = np.exp(ls)
        if sampling == "point":
            ux = (xc[None, :] - x[:, None]) / s[:, None]
            uy = (yc[None, :] - y[:, None]) / s[:, None]
            gx, gy = np.exp(-0.5 * ux**2), np.exp(-0.5 * uy**2)
            dgx_dx, dgy_dy = gx * ux / s[:, None], gy * uy / s[:, None]
            dgx_dls, dgy_dls = gx * ux**2, gy * uy**2
        else:
            k = sq2pi * s[:, None]

            def axis(c, c0):
                up = (c[None, :] + 0.5 - c0[:, None]) / s[:, None]
                um = (c[None, :] - 0.5 - c0[:, None]) / s[:, None]
                big = 0.5 * (erf(up / np.sqrt(2)) - erf(um / np.sqrt(2)))
                pp, pm = np.exp(-0.5 * up**2) / sq2pi, np.exp(-0.5 * um**2) / sq2pi
                g = big * k
                dg_dc0 = -(pp - pm) / s[:, None] * k
                dg_dls = -(pp * up - pm * um) * k + g
                return g, dg_dc0, dg_dls

            gx, dgx_dx, dgx_dls = axis(xc, x)
            gy, dgy_dy, dgy_dls = axis(yc, y)
        G = gy[:, :, None] * gx[:, None, :]
        f = a[:, None, None] * G + b[:, None, None]
        if not jac:
            return f, None
        J = np.empty((n, h, w, 5))
        J[..., 0] = a[:, None, None] * gy[:, :, None] * dgx_dx[:, None, :]
        J[..., 1] = a[:, None, None] * dgy_dy[:, :, None] * gx[:, None, :]
        J[..., 2] = a[:, None, None] * (
            dgy_dls[:, :, None] * gx[:, None, :] + gy[:, :, None] * dgx_dls[:, None, :]
        )
        J[..., 3] = G
        J[..., 4] = 1.0
        return f, J

    def cost(p):
        f, _ = model(p, False)
        return (((d - f) ** 2) * m).sum(axis=(1, 2))

    c = cost(p)
    for _ in range(n_iter):
        f, J = model(p, True)
        r = (d - f) * m
        Jm = J * m[..., None]
        A = np.einsum("nhwi,nhwj->nij", Jm, J)
        g = np.einsum("nhwi,nhw->ni", Jm, r)
        dia = np.einsum("nii->ni", A)
        A2 = A + lam[:, None, None] * (dia[:, :, None] * np.eye(5) + 1e-12 * np.eye(5))
        try:
            step = np.linalg.solve(A2, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.zeros_like(p)
        step = np.where(np.isfinite(step), step, 0.0)
        step[:, 2] = np.clip(step[:, 2], -0.5, 0.5)
        pn = p + step
        cn = cost(pn)
        better = cn < c
        p = np.where(better[:, None], pn, p)
        c = np.where(better, cn, c)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        lam = np.clip(lam, 1e-9, 1e9)
    sig = np.exp(p[:, 2])
    ok = (
        np.isfinite(p).all(axis=1)
        & (p[:, 3] > 0)
        & (sig > 0.05)
        & (sig < max(h, w))
        & (p[:, 0] > -0.5)
        & (p[:, 0] < w - 0.5)
        & (p[:, 1] > -0.5)
        & (p[:, 1] < h - 0.5)
    )
    return {"x": p[:, 0], "y": p[:, 1], "sigma": sig, "amp": p[:, 3], "bg": p[:, 4], "ok": ok}


def calibrate(batch, sampling="point", max_spots=64, **_) -> dict:
    """sigma_mean for ``tc``: median Gaussian-fit sigma of the brightest clean spots.

    Paper 000 §II-B fits several collimator spots and averages the radii; the
    median is used here so that a few blended or hot-pixel spots do not pull it.
    Returns ``{"sigma": nan}`` when no spot can be fitted (the pipeline then
    reports that the parameter could not be calibrated).
    """
    clean = (batch.flag & (Flag.SATURATED | Flag.NEIGHBOR | Flag.FAILED | Flag.BORDER)) == 0
    idx = np.flatnonzero(clean)
    if idx.size == 0:
        idx = np.arange(batch.n)
    idx = idx[np.argsort(-(batch.peak[idx] - batch.background[idx]), kind="stable")][:max_spots]
    if idx.size == 0:
        return {"sigma": float("nan")}
    fit = fit_gaussian(batch.data[idx], batch.mask[idx], sampling=sampling)
    good = fit["ok"]
    if not good.any():
        return {"sigma": float("nan")}
    return {"sigma": float(np.median(fit["sigma"][good]))}


def calibrate_spots(batch, sampling="point", **_) -> dict:
    """Per-spot Gaussian-fit sigma (NaN where the fit fails) of the same model as
    the template: the ``per_spot`` variant of :func:`calibrate` used by
    :func:`spotcli.centroid.tuning.tune`, which pools and medians them."""
    if batch.n == 0:
        return {"sigma": np.empty(0)}
    fit = fit_gaussian(batch.data, batch.mask, sampling=sampling)
    return {"sigma": np.where(fit["ok"], fit["sigma"], np.nan)}


calibrate.per_spot = calibrate_spots


# ----------------------------------------------------------------------------- method
#: most float64 elements of the (S², shifts) template bank (PCC chunks shrink to it)
BANK_MAX = 2**23  # 64 MiB


def _check_bank(S: int, N: int, search: float) -> None:
    """Refuse a shift grid whose template bank would not fit in memory (a
    :class:`ParameterError` before the allocation, naming ``search`` or ``N``)."""
    from spotcli.errors import ParameterError

    k = shift_grid(S, N, search).size
    shifts = k * k
    if S * S * shifts > BANK_MAX:
        name = "search" if search > 0 else "N"
        what = f"search={search:g} px" if search > 0 else "search=0 (the whole spot image)"
        raise ParameterError(
            f"param:{name}",
            f"N={N} with {what} gives {k}x{k} shifts on a {S}x{S} spot image, more than"
            f" {BANK_MAX // 2**20 * 8} MiB of templates; lower N or search",
        )


def _extract(batch, sigma: float, size: int):
    """Spot images for the PCC: ``size``² windows centred on each spot's peak pixel.

    The peak is the maximum of the 3×3 box sum of the valid pixels (one hot pixel
    does not win over a spot). ``size = 0``: ``2·ceil(3σ) + 1``; never larger than the
    largest odd number <= the cutout side. Pixels outside the cutout are invalid.
    Returns ``(data, mask, px, py, clipped)``; ``(px, py)`` are the window centres
    (cutout pixels), ``clipped`` marks windows reaching outside the cutout.
    """
    n, h, w = batch.data.shape
    lim = min(h, w) if min(h, w) % 2 else min(h, w) - 1
    S = int(size) if size and size > 0 else 2 * int(np.ceil(3.0 * sigma)) + 1
    S = max(1, min(S if S % 2 else S + 1, lim))
    d = np.where(batch.mask, batch.data, 0.0)
    p = np.pad(d, ((0, 0), (1, 1), (1, 1)))
    box = sum(p[:, r : r + h, c : c + w] for r in range(3) for c in range(3))
    box = np.where(batch.mask, box, -np.inf).reshape(n, -1)
    py, px = np.divmod(box.argmax(axis=1), w)
    a = S // 2
    if S == h == w:  # the window is the cutout itself when the peak is central
        central = (px == a) & (py == a)
    else:
        central = np.zeros(n, bool)
    if central.all():
        return batch.data, batch.mask, px, py, np.zeros(n, bool)
    rr = py[:, None] + np.arange(-a, a + 1)[None, :]
    cc = px[:, None] + np.arange(-a, a + 1)[None, :]
    inside = ((rr >= 0) & (rr < h))[:, :, None] & ((cc >= 0) & (cc < w))[:, None, :]
    ii = np.arange(n)[:, None, None]
    r3 = np.clip(rr, 0, h - 1)[:, :, None]
    c3 = np.clip(cc, 0, w - 1)[:, None, :]
    data = np.where(inside, batch.data[ii, r3, c3], 0.0)
    mask = inside & batch.mask[ii, r3, c3]
    return data, mask, px, py, ~inside.all(axis=(1, 2))


def _fit_errors(data, mask, var, ux, uy, sigma, sampling):
    """1-sigma ``(err_x, err_y)`` of the fixed-sigma LS fit ``A·T(x - ux, y - uy) + B``.

    The PCC argmax is that least-squares fit (free amplitude and offset, fixed
    template sigma; docs/seeds.md), so its covariance is the unweighted-LS
    sandwich ``(JᵀJ)⁻¹ JᵀVJ (JᵀJ)⁻¹`` with ``J = [A ∂T/∂x, A ∂T/∂y, T, 1]`` at the
    found centre ``(ux, uy)`` (window coordinates), ``A`` the LS amplitude and
    ``V = diag(var)`` over the valid window pixels.
    """
    n, S, _ = data.shape

    def prof(u):  # (n, S) profile and its derivative w.r.t. the centre
        from spotcli.model import axis_profile

        g, dg, _ = axis_profile(u, np.full(len(u), sigma), S, sampling, deriv=True)
        if sampling == "point":  # peak-1 template
            return g * (np.sqrt(2 * np.pi) * sigma), dg * (np.sqrt(2 * np.pi) * sigma)
        return g, dg

    gx, dgx = prof(ux)
    gy, dgy = prof(uy)
    m = mask.astype(np.float64)
    T = gy[:, :, None] * gx[:, None, :] * m
    nv = np.maximum(m.sum(axis=(1, 2)), 1.0)
    tm = T.sum(axis=(1, 2)) / nv
    tc_ = (T - tm[:, None, None]) * m
    with np.errstate(invalid="ignore", divide="ignore"):
        A = (tc_ * data).sum(axis=(1, 2)) / (tc_ * tc_).sum(axis=(1, 2))
    J = np.stack(
        [
            A[:, None, None] * gy[:, :, None] * dgx[:, None, :] * m,
            A[:, None, None] * dgy[:, :, None] * gx[:, None, :] * m,
            T,
            m,
        ],
        axis=-1,
    ).reshape(n, S * S, 4)
    v = (var * m).reshape(n, S * S, 1)
    Jt = J.transpose(0, 2, 1)
    H = Jt @ J
    B = Jt @ (J * v)
    ok = np.isfinite(H).all(axis=(1, 2)) & (np.abs(np.linalg.det(np.nan_to_num(H))) > 0)
    Hi = np.linalg.inv(np.where(ok[:, None, None], H, np.eye(4)))
    C = Hi @ B @ Hi
    return np.where(ok, np.sqrt(C[:, 0, 0]), np.nan), np.where(ok, np.sqrt(C[:, 1, 1]), np.nan)


def _noise_var(batch, data) -> np.ndarray:
    """(n, h, w) expected pixel variance (ADU²): background noise + signal shot + 1/12."""
    sig = np.clip(data - batch.background[:, None, None], 0.0, None) / batch.camera.gain
    return batch.noise[:, None, None] ** 2 + sig + 1.0 / 12.0


@register(
    "tc",
    summary="Template correlation: argmax of the Pearson coefficient over 1/N-px shifts",
    paper="paper 000 (Meng et al. 2023) §II-B",
    equation="eq. 10 (PCC), eq. 11 (Δ = (ind - mN/2)/N)",
    params=(
        Param(
            "sigma",
            None,
            "template sigma in px (default: calibrated Gaussian-fit sigma)",
            low=0,
            low_open=True,
        ),
        Param("N", 20, "subdivision: shifts on a 1/N px grid", int, low=1, high=1000),
        Param(
            "search",
            1.0,
            "search half-width in px around the peak pixel (0: eq. 11 range)",
            low=0,
            high=64,
        ),
        Param(
            "size",
            0,
            "spot image side in px (0: 2·ceil(3σ)+1, at most the cutout)",
            int,
            low=0,
            high=1024,
        ),
        Param("refine", False, "parabola through the PCC peak (beyond the paper)", bool),
        Param(
            "sampling",
            "point",
            "template: point samples or pixel-integrated",
            str,
            ("point", "integrated"),
        ),
        Param("check", True, "flag no-spot / template-sigma mismatch as FAILED", bool),
        Param(
            "sigma_tol",
            0.25,
            "tolerated relative template-sigma error for the check",
            low=0,
            low_open=True,
        ),
        Param("min_snr", 5.0, "minimum matched-template S/N for the check", low=0),
    ),
    tune=calibrate,
)
def tc(
    batch,
    sigma=None,
    N=20,
    search=1.0,
    size=0,
    refine=False,
    sampling="point",
    check=True,
    sigma_tol=0.25,
    min_snr=5.0,
):
    """Template-correlation centroid (paper 000 eq. 10-11); see the module docstring.

    Extras: ``pcc`` (max PCC), ``snr`` (matched-template S/N), ``sigma`` (template
    sigma used). ``err_x``/``err_y``: LS sandwich covariance of the equivalent
    fixed-sigma fit at the found centre (:func:`_fit_errors`), plus the 1/N grid's
    quantisation ``1/(N·sqrt(12))`` in quadrature unless ``refine``.
    """
    N = int(N)
    if N < 1:
        raise ValueError(f"parameter 'N' must be >= 1, got {N}")
    if search < 0:
        raise ValueError(f"parameter 'search' must be >= 0, got {search}")
    if sigma is None:
        sigma = calibrate(batch, sampling=sampling)["sigma"]
        if not np.isfinite(sigma):  # nothing fits: no spot in the batch → every spot fails
            nan = np.full(batch.n, np.nan)
            return {
                "x": nan,
                "y": nan,
                "flag": np.full(batch.n, int(Flag.FAILED)),
                "pcc": nan,
                "snr": nan,
                "sigma": nan,
            }
    sigma = float(sigma)
    if not sigma > 0:
        raise ValueError(f"parameter 'sigma' must be > 0, got {sigma}")
    h, w = batch.shape
    data, mask, px, py, clipped = _extract(batch, sigma, int(size))
    n, S, _ = data.shape
    _check_bank(S, N, float(search))
    _, _, dx, dy = templates(S, S, N, sigma, float(search), sampling)
    Ky, Kx = dy.size, dx.size
    best = np.full(n, np.nan)
    vs = np.zeros(n)
    iy = np.zeros(n, dtype=np.int64)
    ix = np.zeros(n, dtype=np.int64)
    ox = np.zeros(n)
    oy = np.zeros(n)
    for j, rho, v in _pcc_chunks(data, mask, sigma, N, float(search), sampling):
        ok = v > 0
        k = rho.argmax(axis=1)
        rows = np.arange(j.size)
        b = rho[rows, k]
        ky, kx = np.divmod(k, Kx)
        best[j] = np.where(ok & np.isfinite(b), b, np.nan)
        vs[j] = v
        iy[j], ix[j] = ky, kx
        if refine:
            inner = (kx > 0) & (kx < Kx - 1) & (ky > 0) & (ky < Ky - 1)
            r = rows[inner]
            kk = k[inner]
            r0 = rho[r, kk]
            for o, lo, hi in (
                (ox, rho[r, kk - 1], rho[r, kk + 1]),
                (oy, rho[r, kk - Kx], rho[r, kk + Kx]),
            ):
                den = lo - 2 * r0 + hi
                with np.errstate(invalid="ignore", divide="ignore"):
                    val = np.where(den < 0, 0.5 * (lo - hi) / den, 0.0)
                o[j[inner]] = np.clip(np.nan_to_num(val), -0.5, 0.5)
    edge = (ix == 0) | (ix == Kx - 1) | (iy == 0) | (iy == Ky - 1)
    # sub-window centre = (px, py); shifts are measured from it
    x = px + dx[ix] + ox / N + batch.x0
    y = py + dy[iy] + oy / N + batch.y0
    fail = ~np.isfinite(best) | edge
    # a centre beyond the outer pixel edges of the cutout: the spot is off the frame
    lx, ly = x - batch.x0, y - batch.y0
    fail |= (lx < -0.5) | (lx > w - 0.5) | (ly < -0.5) | (ly > h - 0.5)
    m = mask.reshape(n, -1)
    nv = m.sum(axis=1)
    var = np.where(m, _noise_var(batch, data).reshape(n, -1), 0.0)
    mean_var = var.sum(axis=1) / np.maximum(nv, 1)
    rb = np.clip(np.where(np.isfinite(best), best, 0.0), 0.0, 1.0)
    snr = rb * np.sqrt(np.maximum(vs, 0.0) / np.maximum(mean_var, 1e-300))
    if check:
        r = 1.0 + float(sigma_tol)
        shape = 1.0 - (2.0 * r / (1.0 + r * r)) ** 2
        rss = np.maximum(vs, 0.0) * (1.0 - rb**2)
        dof = np.maximum(nv - 4, 1)
        expect = mean_var * dof + 5.0 * mean_var * np.sqrt(2.0 * dof)
        mismatch = rss > expect + shape * np.maximum(vs, 0.0)
        fail |= mismatch | (snr < min_snr)
    a = S // 2
    ex, ey = _fit_errors(
        data, mask, var.reshape(n, S, S), lx - px + a, ly - py + a, sigma, sampling
    )
    if not refine:  # the answer is rounded to the 1/N grid: + uniform quantisation
        ex, ey = np.hypot(ex, 1.0 / (np.sqrt(12.0) * N)), np.hypot(ey, 1.0 / (np.sqrt(12.0) * N))
    fail |= ~(np.isfinite(ex) & np.isfinite(ey))
    # after the last `fail |=`: a NaN position is always FAILED (the raw contract)
    flag = np.where(fail, int(Flag.FAILED), 0) | np.where(clipped, int(Flag.CLIPPED), 0)
    return {
        "x": np.where(fail, np.nan, x),
        "y": np.where(fail, np.nan, y),
        "flag": flag,
        "pcc": np.where(np.isfinite(best), best, np.nan),
        "snr": snr,
        "sigma": np.full(n, sigma),
        "err_x": np.where(fail, np.nan, ex),
        "err_y": np.where(fail, np.nan, ey),
    }
