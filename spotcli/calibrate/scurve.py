"""S-curve calibration from a sweep, and its application (paper 001 §III-C, §IV).

A sweep steps the spot across pixels in small commanded increments with ``K``
frames per position. Steps:

1. average the frames of each position (their std / √K is the noise estimate);
2. fit ``measured = offset + A · commanded + δ(φ)`` per axis, *jointly* with
   the periodic model ``δ``, so that the affine part (unknown turntable zero,
   plate scale, rotation) cannot absorb the S-curve;
3. ``φ = x - round(x) ∈ [-0.5, 0.5)`` is the pixel phase of the *measured*
   position, because that is all that is known when the correction is applied;
4. ``δ`` two ways: harmonic ``Σ_k s_k sin(2πkφ) [+ c_k cos(2πkφ)]`` (paper 001
   eq. 28-29 are the k = 1, 2 sine terms; cosines for asymmetric PSFs), and a
   periodic lookup table of ``nbins`` nodes with linear interpolation between
   them (eq. 50), fitted as hat functions in the same joint least squares;
5. correct with ``x̂ = x̃ - δ(φ(x̃))`` (eq. 51).

Safeguards: if the harmonic terms together are not significant (chi-square
test with the fit covariance, ``null_p``) the model is set to zero, so a method
without S-curve calibrates to the identity and adds no error; a method whose
measured phases leave more than half a pixel empty although the sweep covers it
(pixel locking) is refused, since no phase correction can undo it.

Interpretations (the paper leaves these open):

* eq. 29 gives ``ε_s`` as a function of the true phase ``x_0``; the correction
  has to be a function of the measured phase. At σ = 0.3 px the S-curve slope
  is ~0.3, so the difference matters (~0.02 px). The fit uses the measured
  phase directly, which models the inverse map; its harmonics beyond k = 2 are
  why ``order`` is selectable and defaults to 3 (at σ = 0.3 order 2 leaves
  0.0016 px of a 0.054 px S-curve, order 3 leaves 0.0005 px).
* the correction is per axis (δ_x depends on φ_x only), as eq. 29. A
  thresholded CG under noise is not separable (the threshold couples the axes);
  what that leaves is documented in docs/lab.md.
* a constant offset is not observable (unknown turntable zero): the harmonic
  model has no constant term and the table is constrained to mean zero.
* eq. 50 interpolates between consecutive measured points; we interpolate
  between fitted table nodes instead, which averages positions that share a
  phase (several pixels, several spots) and wraps periodically at φ = ±0.5.

Pixel convention: 0-based, pixel centres on integers, x = column, y = row.
"""

from __future__ import annotations

import numpy as np

from spotcli import errors as _errors
from spotcli.flags import Flag

FORMAT = "spotcli-calibration"
VERSION = 1
AXES = ("x", "y")


class CalibrationError(_errors.CalibrationError, ValueError):
    """The sweep cannot be calibrated (message says why and what to change).

    A :class:`spotcli.errors.CalibrationError` (exit 2); ``where`` (the file)
    is usually added by the caller, which knows it.
    """

    def __init__(self, problem: str, where=None):
        super().__init__(where, problem)


def _warner(warn):
    """``warn(msg)``, or by default one ``warning:`` line on stderr."""
    if warn is not None:
        return warn
    import sys

    return lambda msg: print(f"warning: {msg}", file=sys.stderr)


def phase(x) -> np.ndarray:
    """Pixel phase ``φ = x - round(x)`` in ``[-0.5, 0.5)`` (halves round up)."""
    x = np.asarray(x, dtype=np.float64)
    return x - np.floor(x + 0.5)


def harmonic_basis(phi, order: int, cos: bool = False) -> np.ndarray:
    """Columns ``sin(2πkφ)`` for k = 1..order, then ``cos(2πkφ)`` if ``cos``."""
    phi = np.asarray(phi, dtype=np.float64)[:, None]
    k = np.arange(1, order + 1)[None, :]
    cols = [np.sin(2 * np.pi * k * phi)]
    if cos:
        cols.append(np.cos(2 * np.pi * k * phi))
    return np.hstack(cols)


def lut_nodes(nbins: int) -> np.ndarray:
    """Table nodes ``-0.5 + j/nbins``, j = 0..nbins-1."""
    return -0.5 + np.arange(nbins) / nbins


def hat_basis(phi, nbins: int) -> np.ndarray:
    """(n, nbins) periodic linear-interpolation weights of the table nodes."""
    u = (phase(phi) + 0.5) * nbins
    j = np.floor(u).astype(np.int64) % nbins
    f = u - np.floor(u)
    out = np.zeros((u.size, nbins))
    rows = np.arange(u.size)
    out[rows, j] += 1 - f
    out[rows, (j + 1) % nbins] += f
    return out


def harmonic_eval(phi, sin, cos=()) -> np.ndarray:
    phi = np.asarray(phi, dtype=np.float64)
    d = np.zeros_like(phi)
    for k, s in enumerate(sin, 1):
        d += s * np.sin(2 * np.pi * k * phi)
    for k, c in enumerate(cos, 1):
        d += c * np.cos(2 * np.pi * k * phi)
    return d


def lut_eval(phi, delta) -> np.ndarray:
    """Periodic linear interpolation of the table (eq. 50)."""
    delta = np.asarray(delta, dtype=np.float64)
    return hat_basis(np.atleast_1d(phi).ravel(), delta.size) @ delta


def delta_axis(axis_cal: dict, phi, model: str) -> np.ndarray:
    """Correction ``δ(φ)`` of one calibrated axis with ``model`` (harmonic | lut)."""
    phi = np.asarray(phi, dtype=np.float64)
    if model == "harmonic":
        h = axis_cal["harmonic"]
        return harmonic_eval(phi, h["sin"], h.get("cos", []))
    if model == "lut":
        return lut_eval(phi, axis_cal["lut"]["delta"]).reshape(phi.shape)
    raise ValueError(f"model must be 'harmonic' or 'lut', got '{model}'")


# ---------------------------------------------------------------- commanded positions


def commanded_from_step(
    frames, step: float, frames_per_position: int, settle: int = 0, first_frame: int = 0, warn=None
):
    """Commanded position of each frame of an evenly stepped sweep.

    Frame ``f`` belongs to position ``p = (f - first_frame) // K`` with commanded
    coordinate ``c = p · step`` (a 1-D sweep; its direction on the detector is
    fitted). Frame numbers are input-sequence indices (``spotcli.io``; 0 = the
    first input frame), so a skipped input leaves a gap and the frames after it
    keep their position. Frames of the sweep with no centroid row are reported
    through ``warn`` (default: a ``warning:`` line on stderr); their positions
    are averaged over the frames that remain. Raises :class:`CalibrationError`
    if the frames do not span a whole number of positions (wrong K, or the last
    frames of the sweep are missing) or a frame precedes ``first_frame``.
    """
    import pandas as pd

    from spotcli.calibrate.tracks import frame_list, missing_frames

    K = int(frames_per_position)
    if K < 1:
        raise CalibrationError(f"--frames-per-position must be >= 1, got {K}")
    if not np.isfinite(step):
        from spotcli.errors import ParameterError

        raise ParameterError("step", f"must be a finite number, got {step}")
    if not step:
        raise CalibrationError("--step must be non-zero")
    if settle >= K:
        from spotcli.errors import ParameterError

        raise ParameterError("settle", f"{settle} drops every frame (a position has {K} frames)")
    f = np.unique(np.asarray(frames, dtype=np.int64))
    if f.size == 0:
        raise CalibrationError("the centroid table has no rows")
    first = int(first_frame)
    if f.min() < first:
        raise CalibrationError(f"frame {f.min()} comes before the sweep's first frame {first}")
    nframes = int(f.max() - first + 1)
    if nframes % K:
        raise CalibrationError(
            f"the centroid table spans {nframes} frames ({first}..{f.max()}), not a whole "
            f"number of positions of --frames-per-position {K} ({nframes / K:.2f}); "
            "the sweep does not match the frames, or its last frames are missing"
        )
    allf = np.arange(first, f.max() + 1)
    p = (allf - first) // K
    gone = missing_frames(f, first)
    if gone.size:
        short = np.unique((gone - first) // K)
        _warner(warn)(
            f"{gone.size} of {nframes} sweep frames have no centroid row (frame "
            f"{frame_list(gone)}: a skipped input or no spot found); paired by frame "
            f"number, {short.size} of {nframes // K} positions average fewer than {K} frames"
        )
    return pd.DataFrame(
        {
            "frame": allf,
            "position": p,
            "cmd_0": p * float(step),
            "settled": (allf - first) % K >= settle,
        }
    )


_X_NAMES = ("x_cmd", "cmd_x", "x_commanded", "x")
_Y_NAMES = ("y_cmd", "cmd_y", "y_commanded", "y")
_AX_NAMES = ("angle_x", "theta_x", "az", "azimuth", "angle")
_AY_NAMES = ("angle_y", "theta_y", "el", "elevation")


def _pick(df, names):
    for n in names:
        if n in df.columns:
            return n
    return None


def commanded_from_table(
    sweep,
    source: str = "positions",
    focal_length_mm: float | None = None,
    pixel_um: float | None = None,
    angle_unit: str = "deg",
):
    """Normalise a sweep CSV (``frame`` or ``file`` → commanded position).

    ``source="positions"``: columns ``x_cmd``/``y_cmd`` (or ``cmd_x``, ``x``...)
    in px. ``source="angles"``: turntable angles ``angle_x``/``angle_y`` (or
    ``theta_x``, ``az``/``el``, ``angle``) converted with
    ``Δpx = f · tan θ / pixel``. An optional ``position`` column groups frames;
    otherwise frames with equal commanded coordinates form one position.
    """
    import pandas as pd

    key = "frame" if "frame" in sweep.columns else "file" if "file" in sweep.columns else None
    if key is None:
        raise CalibrationError("needs a 'frame' or 'file' column")
    if source == "positions":
        cols = [c for c in (_pick(sweep, _X_NAMES), _pick(sweep, _Y_NAMES)) if c]
        if not cols:
            raise CalibrationError(
                f"needs commanded position columns x_cmd/y_cmd (found: {', '.join(sweep.columns)})"
            )
        cmd = sweep[cols].to_numpy(np.float64)
    elif source == "angles":
        cols = [c for c in (_pick(sweep, _AX_NAMES), _pick(sweep, _AY_NAMES)) if c]
        if not cols:
            raise CalibrationError(
                f"needs turntable angle columns angle_x/angle_y (found: {', '.join(sweep.columns)})"
            )
        if not focal_length_mm or not pixel_um:
            raise CalibrationError("angles need --focal-length-mm and --pixel-size")
        scale = {"deg": np.pi / 180, "arcsec": np.pi / 180 / 3600, "rad": 1.0}[angle_unit]
        theta = sweep[cols].to_numpy(np.float64) * scale
        cmd = focal_length_mm * 1e3 * np.tan(theta) / pixel_um
    else:
        raise ValueError(f"source must be 'positions' or 'angles', got '{source}'")
    if not np.isfinite(cmd).all():
        raise CalibrationError("commanded positions contain empty or non-numeric values")
    if len(cmd) and (cmd == cmd[:1]).all():  # nothing moves: a dropped or mis-named column
        names = _X_NAMES if source == "positions" else _AX_NAMES
        other = _Y_NAMES if source == "positions" else _AY_NAMES
        if len(cols) == 1:
            lost = names[0] if cols[0] in other else other[0]
            raise CalibrationError(
                f"missing column {lost} ({cols[0]} alone never changes: "
                f"{sweep[cols[0]].iloc[0]:g} in every row; found: {', '.join(sweep.columns)})"
            )
        raise CalibrationError(
            f"the commanded positions never change ({', '.join(cols)} the same in every row)"
        )
    out = pd.DataFrame({key: sweep[key].to_numpy()})
    if key == "frame":
        out["frame"] = out["frame"].astype(np.int64)
    if out[key].duplicated().any():
        dup = out[key][out[key].duplicated()].iloc[0]
        raise CalibrationError(f"{key} {dup} appears twice")
    for i in range(cmd.shape[1]):
        out[f"cmd_{i}"] = cmd[:, i]
    if "position" in sweep.columns:
        out["position"] = sweep["position"].to_numpy(np.int64)
    else:
        r = np.round(cmd, 9)
        change = np.r_[True, (r[1:] != r[:-1]).any(axis=1)]
        out["position"] = np.cumsum(change) - 1
    return out


def _attach(table, commanded, settle: int, warn=None):
    """Join the commanded positions to the centroid rows by frame number (or file).

    Refuses centroid frames without a commanded position; warns about commanded
    frames without a centroid row (a skipped input), refuses when that is most.
    """
    import pandas as pd

    from spotcli.calibrate.tracks import frame_list

    key = "frame" if "frame" in commanded.columns else "file"
    cmd = commanded.copy()
    if key == "file":
        tf = table["file"].astype(str)
        cf = cmd["file"].astype(str)
        if not tf.isin(set(cf)).any():
            import os

            tf = tf.map(os.path.basename)
            cmd["file"] = cf.map(os.path.basename)
        table = table.assign(file=tf.to_numpy())
    if "settled" not in cmd.columns:
        rank = cmd.groupby("position").cumcount()
        cmd["settled"] = rank >= settle
    have = table[key].drop_duplicates()
    missing = have[~have.isin(set(cmd[key]))]
    if len(missing):
        ex = ", ".join(map(str, missing.iloc[:3]))
        raise CalibrationError(
            f"{len(missing)} of {len(have)} frames of the centroid CSV have no commanded "
            f"position (e.g. {key} {ex}); the sweep does not match the frames"
        )
    lost = ~cmd[key].isin(set(have))
    unused = int(lost.sum())
    if unused > len(cmd) // 2:
        raise CalibrationError(
            f"{unused} of {len(cmd)} commanded frames have no centroid; the sweep does not "
            "match the frames"
        )
    if unused and key == "frame" and "settled" in commanded.columns:
        pass  # commanded_from_step already said which frames are missing
    elif unused:
        which = (
            frame_list(cmd.loc[lost, key])
            if key == "frame"
            else ", ".join(map(str, cmd.loc[lost, key].iloc[:3])) + (" ..." if unused > 3 else "")
        )
        _warner(warn)(
            f"{unused} of {len(cmd)} commanded {key}s have no centroid row ({key} {which}: "
            "a skipped input or no spot found); the others are paired by "
            f"{key}, the positions concerned average fewer frames"
        )
    merged = pd.merge(table, cmd, on=key, how="inner", validate="many_to_one")
    kept = merged[merged["settled"]]
    if len(merged) and not len(kept):
        from spotcli.errors import ParameterError

        most = int(cmd.groupby("position").size().max())
        raise ParameterError(
            "settle", f"{settle} drops every frame (a position has at most {most} frames)"
        )
    return kept, int(unused)


def position_means(
    table, commanded, radius: float = 1.0, memory: int = 1, settle: int = 0, warn=None
):
    """Average the frames of every (track, position): ``n``, ``x``, ``y``,
    ``std_x``, ``std_y``, ``sem_x``, ``sem_y`` and the commanded ``cmd_*``.

    A single spot per frame is track 0; several are linked into tracks
    (:func:`spotcli.calibrate.tracks.link_tracks`) and share the S-curve.
    """
    from spotcli.calibrate.repeatability import usable
    from spotcli.calibrate.tracks import link_tracks

    t = usable(table)
    if t.empty:
        raise CalibrationError("no centroid rows with a position (all FAILED?)")
    t, unused = _attach(t, commanded, settle, warn)
    if t["frame"].duplicated().any():
        t = t.assign(track=link_tracks(t["frame"].to_numpy(), t["x"], t["y"], radius, memory))
    else:
        t = t.assign(track=0)
    cmd_cols = [c for c in t.columns if c.startswith("cmd_")]
    g = t.groupby(["track", "position"], sort=True)
    m = g[["x", "y", *cmd_cols]].mean()
    m["n"] = g.size()
    for a in AXES:
        m[f"std_{a}"] = g[a].std(ddof=1)
        m[f"sem_{a}"] = m[f"std_{a}"] / np.sqrt(m["n"])
    m = m.reset_index()
    m.attrs["unused_frames"] = unused
    return m


# ---------------------------------------------------------------- fitting


def _command_matrix(means) -> np.ndarray:
    """Commanded coordinates reduced to their independent directions (SVD):
    a diagonal 1-D sweep given as (x_cmd, y_cmd) becomes one column."""
    c = means[[k for k in means.columns if k.startswith("cmd_")]].to_numpy(np.float64)
    c = c - c.mean(axis=0)
    if not c.size:
        return np.zeros((len(means), 0))
    u, s, _ = np.linalg.svd(c, full_matrices=False)
    keep = s > 1e-9 * max(s.max(), 1e-300)
    return u[:, keep] * s[keep]


def _affine_design(means) -> np.ndarray:
    tr = means["track"].to_numpy()
    _, inv = np.unique(tr, return_inverse=True)
    onehot = np.eye(inv.max() + 1)[inv]
    return np.hstack([onehot, _command_matrix(means)])


def _fit(X, m):
    """OLS: coefficients, residuals, residual variance, covariance."""
    beta = _lstsq(X, m)
    e = m - X @ beta
    dof = X.shape[0] - X.shape[1]
    s2 = float(e @ e) / dof if dof > 0 else np.nan
    cov = (s2 if np.isfinite(s2) else 0.0) * np.linalg.pinv(X.T @ X)
    return beta, e, s2, cov


def _lstsq(X, m):
    beta, *_ = np.linalg.lstsq(X, m, rcond=None)
    return beta


def _resid_stats(r) -> dict:
    return {"rms": float(np.sqrt(np.mean(r * r))), "ptp": float(np.ptp(r))}


def coverage_bar(phi, width: int = 20) -> str:
    """Text picture of which phase bins in [-0.5, 0.5) hold positions."""
    b = np.floor((phase(phi) + 0.5) * width).astype(int) % width
    occ = np.zeros(width, dtype=bool)
    occ[b] = True
    return "-0.5 |" + "".join("#" if o else "." for o in occ) + "| 0.5"


def max_phase_gap(phi) -> float:
    """Largest circular gap between the distinct phases (1.0 for one phase)."""
    p = np.unique(np.round(phase(phi), 9))
    if p.size < 2:
        return 1.0
    gaps = np.diff(np.r_[p, p[0] + 1.0])
    return float(gaps.max())


def fit_axis(
    means, axis: str, order: int = 3, cos: bool = False, lut_bins: int = 16, null_p: float = 1e-3
) -> dict:
    """Fit the harmonic model and the table of one axis; see the module doc.

    If the harmonic terms together are not significant (chi-square p-value
    above ``null_p``) they are all set to zero (``null_p = 0`` keeps them).
    """
    m = means[axis].to_numpy(np.float64)
    phi = phase(m)
    A = _affine_design(means)
    n, pa = A.shape
    H = harmonic_basis(phi, order, cos)
    ph = H.shape[1]
    terms = f"order {order}" + (" with cosine terms" if cos else "")
    need = pa + ph + 1
    if n < need:
        raise CalibrationError(
            f"too few positions to fit {terms} on {axis} ({ph} harmonic + {pa} affine "
            f"parameters): need at least {need} positions, got {n}"
        )
    distinct = np.unique(np.round(phi, 6)).size
    if distinct < ph + 1:
        raise CalibrationError(
            f"the positions sample only {distinct} distinct {axis} phases; {terms} needs at "
            f"least {ph + 1} (use a smaller --step or a lower --order)"
        )
    X = np.hstack([A, H])
    if np.linalg.matrix_rank(X) < X.shape[1]:
        raise CalibrationError(
            f"the {axis} phases and commanded positions do not separate the S-curve from the "
            f"affine fit for {terms}; cover more pixels or lower --order"
        )
    beta, e, s2, cov = _fit(X, m)
    herr = np.sqrt(np.clip(np.diag(cov)[pa:], 0, None))
    keep = np.ones(ph, dtype=bool)
    p_value = None
    if np.isfinite(s2) and s2 > 0:
        # joint test of all harmonic terms (chi-square with the fit covariance):
        # an S-curve indistinguishable from noise calibrates to the identity, so
        # calibration adds no error where there is none (null test)
        from scipy.stats import chi2 as _chi2

        hc = cov[pa:, pa:]
        stat = float(beta[pa:] @ np.linalg.pinv(hc) @ beta[pa:])
        p_value = float(_chi2.sf(stat, ph))
        if null_p > 0 and p_value > null_p:
            keep[:] = False
            beta = np.r_[_lstsq(A, m), np.zeros(ph)]
            e = m - A @ beta[:pa]
    dof = n - pa - int(keep.sum())
    hb = beta[pa:]
    sin = hb[:order]
    cosv = hb[order:] if cos else np.array([])
    r_h = m - A @ beta[:pa]  # the S-curve points

    if n < pa + lut_bins:
        lut = None
    else:
        L = hat_basis(phi, lut_bins)
        supported = L.sum(axis=0) >= 0.2  # a node needs real data, not a 1e-6 tail
        Ls = L[:, supported]
        w = 1e3 * max(np.abs(X).max(), 1.0)
        XL = np.vstack([np.hstack([A, Ls]), np.r_[np.zeros(pa), np.full(Ls.shape[1], w)]])
        bl = _lstsq(XL, np.r_[m, 0.0])
        rms_lut = float(np.sqrt(np.mean((m - XL[:-1] @ bl) ** 2)))
        nodes = lut_nodes(lut_bins)
        delta = np.zeros(lut_bins)
        delta[supported] = bl[pa:]
        if not supported.all():
            delta[~supported] = np.interp(
                nodes[~supported], nodes[supported], delta[supported], period=1.0
            )
        lut = {
            "bins": int(lut_bins),
            "phase": lut_nodes(lut_bins).tolist(),
            "delta": delta.tolist(),
            "supported": bool(supported.all()),
            "rms_fit": rms_lut,
        }

    warn = []
    gap = max_phase_gap(phi)
    if gap > 0.5:
        raise CalibrationError(
            f"the {axis} positions this method measures never fall in {gap:.2f} of the pixel "
            f"({coverage_bar(phi)}) although the sweep covers it: the method locks to pixel "
            "centres, which no phase correction can undo; use a method with a smaller S-curve"
        )
    if gap > 0.25:
        warn.append(
            f"{axis}: measured phases leave a gap of {max_phase_gap(phi):.2f} px "
            f"({coverage_bar(phi)}): the estimator pulls positions towards pixel centres; "
            "the model is extrapolated there"
        )
    sem = means[f"sem_{axis}"].to_numpy(np.float64)
    grid = np.linspace(-0.5, 0.5, 1001)
    d_h = harmonic_eval(grid, sin, cosv)
    before = _resid_stats(m - A @ _lstsq(A, m))
    after = {}
    for name, delta in (
        ("harmonic", harmonic_eval(phi, sin, cosv)),
        ("lut", lut_eval(phi, lut["delta"]) if lut else None),
    ):
        if delta is None:
            continue
        c = m - delta
        after[name] = _resid_stats(c - A @ _lstsq(A, c))
    floor = float(np.sqrt(np.nanmean(sem**2))) if np.isfinite(sem).any() else None
    chi2 = None
    ok = np.isfinite(sem) & (sem > 0)
    if floor and ok.sum() > n // 2 and dof > 0:
        chi2 = float(np.mean((e[ok] / sem[ok]) ** 2) * n / dof)
        if chi2 > 10:
            warn.append(
                f"{axis}: the harmonic fit leaves {np.sqrt(np.mean(e * e)):.4f} px RMS, "
                f"{np.sqrt(chi2):.1f}x the noise floor: the error is not a smooth function of "
                "the pixel phase (raise --order, try --model lut, or check the sweep)"
            )
    amp_err = float(np.sqrt(np.sum(herr[:order] ** 2))) if np.isfinite(s2) else None
    out = {
        "positions": int(n),
        "harmonic": {
            "order": int(order),
            "sin": sin.tolist(),
            "cos": cosv.tolist(),
            "sin_err": herr[:order].tolist(),
            "cos_err": herr[order:].tolist(),
            "significant": bool(keep.all()),
            "p_value": p_value,
            "rms_fit": float(np.sqrt(np.mean(e * e))),
            "chi2_red": chi2,
        },
        "lut": lut,
        "amplitude": {
            "harmonic": float(np.ptp(d_h) / 2),
            "lut": float(np.ptp(lut["delta"]) / 2) if lut else None,
        },
        "amplitude_err": amp_err,
        # RMS over phase of the harmonic model's own estimation error: an
        # independent sweep corrected with it reaches sqrt(floor² + this²)
        "calibration_error": (float(np.sqrt(np.sum(herr**2) / 2)) if keep.all() else 0.0)
        if np.isfinite(s2)
        else None,
        "affine": {
            "offset": beta[: int(means["track"].nunique())].tolist(),
            "slope": beta[int(means["track"].nunique()) : pa].tolist(),
        },
        "before": before,
        "after": after,
        "noise_floor": floor,
        "coverage": {"max_gap": max_phase_gap(phi), "bar": coverage_bar(phi)},
        "warnings": warn,
    }
    out["_points"] = {"phase": phi, "resid": r_h, "sem": sem}
    return out


def _swept_axes(means, axes, order, lut_bins, model):
    """Axes to calibrate; raise with the coverage when the phases are incomplete.

    Coverage is judged on the sweep's positions (affine fit of measured on
    commanded, which does not see the S-curve), not on the measured phases: an
    estimator with a strong S-curve pulls positions towards pixel centres and
    may never report some phases, which is not a fault of the sweep.
    """
    A = _affine_design(means)
    info = {}
    for a in AXES:
        v = means[a].to_numpy(np.float64)
        pred = A @ _lstsq(A, v)
        info[a] = (float(np.ptp(pred)), max_phase_gap(pred), coverage_bar(pred))
    need_gap = min(1.0 / (2 * order), 2.0 / lut_bins if model == "lut" else 1.0)
    if axes == "auto":
        chosen = [a for a in AXES if info[a][0] >= 0.5]
        if not chosen:
            cov = "; ".join(
                f"{a} moves {info[a][0]:.3f} px, phase coverage {info[a][2]}" for a in AXES
            )
            raise CalibrationError(
                "phase coverage incomplete: the positions never cross a pixel boundary ("
                + cov
                + "); the sweep must move the spot across at least one full pixel"
            )
    else:
        chosen = list(axes)
    for a in chosen:
        rng, gap, bar = info[a]
        if gap > need_gap + 1e-9:
            raise CalibrationError(
                f"phase coverage incomplete on {a}: {bar} (largest gap {gap:.3f} of a pixel, "
                f"at most {need_gap:.3f} allowed for {model} order {order}"
                + (f", {lut_bins} bins" if model == "lut" else "")
                + "); sweep across a full pixel in smaller steps"
                + (f", or leave {a} out with --axes" if axes == "auto" else "")
            )
    return chosen


def calibrate_sweep(
    table,
    commanded,
    *,
    method: str | None = None,
    order: int = 3,
    cos: bool = False,
    lut_bins: int = 16,
    model: str = "harmonic",
    axes="auto",
    radius: float = 1.0,
    memory: int = 1,
    settle: int = 0,
    null_p: float = 1e-3,
    conditions: dict | None = None,
    warn=None,
):
    """Calibrate the S-curve of one method from a sweep.

    Centroid rows are paired with ``commanded`` by frame number (the input-
    sequence index) or file; gaps are reported through ``warn`` (default: a
    ``warning:`` line on stderr) and kept in ``calibration["warnings"]``.

    ``table`` is a centroid table (one method, or pick it with ``method``);
    ``commanded`` comes from :func:`commanded_from_step` or
    :func:`commanded_from_table`. Returns ``(calibration, points)``: the
    calibration dict (JSON-ready, see :func:`save_calibration`) and a
    per-(track, position) DataFrame of S-curve points for plotting.
    """
    if order < 1:
        raise CalibrationError(f"--order must be >= 1, got {order}")
    if lut_bins < 2:
        raise CalibrationError(f"--lut-bins must be >= 2, got {lut_bins}")
    if model not in ("harmonic", "lut"):
        raise CalibrationError(f"--model must be harmonic or lut, got '{model}'")
    table, method = select_method(table, method)
    said: list[str] = []
    out = _warner(warn)

    def tell(msg: str) -> None:
        said.append(msg)
        out(msg)

    means = position_means(table, commanded, radius=radius, memory=memory, settle=settle, warn=tell)
    pa = _affine_design(means).shape[1]
    ph = order * (2 if cos else 1)
    terms = f"order {order}" + (" with cosine terms" if cos else "")
    need = pa + ph + 1
    if len(means) < need:
        raise CalibrationError(
            f"too few positions to fit {terms} ({ph} harmonic + {pa} affine parameters): "
            f"need at least {need} positions, got {len(means)}"
        )
    chosen = _swept_axes(means, axes, order, lut_bins, model)
    points = means.copy()
    result_axes = {}
    for a in AXES:
        if a not in chosen:
            result_axes[a] = None
            continue
        fit = fit_axis(means, a, order=order, cos=cos, lut_bins=lut_bins, null_p=null_p)
        if model == "lut" and fit["lut"] is None:
            need = fit["positions"] + 1
            raise CalibrationError(
                f"too few positions for a {lut_bins}-bin table on {a}: need at least "
                f"{len(np.unique(means['track'])) + _command_matrix(means).shape[1] + lut_bins} "
                f"positions, got {need - 1}; lower --lut-bins or use --model harmonic"
            )
        p = fit.pop("_points")
        points[f"phase_{a}"] = p["phase"]
        points[f"scurve_{a}"] = p["resid"]
        points[f"model_{a}"] = delta_axis(fit, p["phase"], model)
        result_axes[a] = fit
    cond = {
        "positions": int(means["position"].nunique()),
        "tracks": int(means["track"].nunique()),
        "frames_per_position": float(means["n"].median()),
        "frames_used": int(means["n"].sum()),
        "settle": int(settle),
        "commanded_frames_without_centroid": int(means.attrs.get("unused_frames", 0)),
        "flux_median": _median(table, "flux"),
        "peak_median": _median(table, "peak"),
    }
    for extra in ("sigma_x", "sigma_y"):
        if extra in table:
            cond[f"{extra}_median"] = _median(table, extra)
    cond.update(conditions or {})
    calib = {
        "format": FORMAT,
        "version": VERSION,
        "method": method,
        "model": model,
        "order": int(order),
        "cos": bool(cos),
        "lut_bins": int(lut_bins),
        "null_p": float(null_p),
        "axes": result_axes,
        "conditions": cond,
        "warnings": said,
    }
    return calib, points


def _median(table, col):
    if col not in table:
        return None
    v = np.nanmedian(table[col].to_numpy(np.float64)) if len(table) else np.nan
    return float(v) if np.isfinite(v) else None


def select_method(table, method: str | None):
    """Rows of one method; error if several are mixed and none is chosen."""
    if "method" not in table.columns:
        return table, method
    present = [str(m) for m in table["method"].dropna().unique()]
    if method is None:
        if len(present) > 1:
            raise CalibrationError(
                f"contains several methods ({', '.join(sorted(present))}); pick one with --method"
            )
        return table, present[0] if present else None
    if method not in present:
        raise CalibrationError(
            f"has no rows of method '{method}' (methods: {', '.join(sorted(present)) or 'none'})"
        )
    return table[table["method"] == method], method


# ---------------------------------------------------------------- apply, file I/O


def apply_calibration(table, calib: dict, force: bool = False, model: str | None = None):
    """Add ``x_corr``, ``y_corr`` to a centroid table (eq. 51, ``x̂ = x̃ - δ(φ(x̃))``).

    Raw columns are kept. An axis the calibration does not cover is copied
    unchanged. A table whose ``method`` differs from the calibration's raises
    ValueError unless ``force`` (then it is applied anyway). ``model``
    overrides the calibration's default model (harmonic | lut).
    """
    _check(calib)
    cm = calib.get("method")
    if "method" in table.columns and cm is not None:
        present = sorted({str(m) for m in table["method"].dropna().unique()})
        other = [m for m in present if m != cm]
        if other and not force:
            raise ValueError(
                f"calibration was made for method '{cm}' but the table has method "
                f"{', '.join(repr(m) for m in other)}; recalibrate, or use --force to apply anyway"
            )
    model = model or calib.get("model", "harmonic")
    out = table.copy()
    for a in AXES:
        v = out[a].to_numpy(np.float64)
        ac = calib["axes"].get(a)
        if ac is None:
            out[f"{a}_corr"] = v
            continue
        if model == "lut" and not ac.get("lut"):
            raise ValueError(f"calibration has no lookup table for {a}; use the harmonic model")
        with np.errstate(invalid="ignore"):
            out[f"{a}_corr"] = v - delta_axis(ac, phase(v), model)
    bad = (
        out["flag"].fillna(0).astype(np.int64).to_numpy() & int(Flag.FAILED)
        if "flag" in out
        else np.zeros(len(out), dtype=np.int64)
    ).astype(bool)
    out.loc[bad, ["x_corr", "y_corr"]] = np.nan
    return out


def _check(calib: dict) -> None:
    if not isinstance(calib, dict) or calib.get("format") != FORMAT:
        raise ValueError('not a spotcli calibration (missing "format": "spotcli-calibration")')
    if int(calib.get("version", 0)) > VERSION:
        raise ValueError(
            f"calibration version {calib.get('version')} is newer than this spotcli ({VERSION})"
        )
    axes = calib.get("axes") or {}
    if not any(axes.get(a) for a in AXES):
        raise ValueError("calibration has no calibrated axis")
    for a in AXES:
        ac = axes.get(a)
        if ac and not ("harmonic" in ac and "sin" in ac["harmonic"]):
            raise ValueError(f"calibration axis {a} has no harmonic coefficients")


def save_calibration(path, calib: dict) -> None:
    """Write the calibration JSON atomically (non-finite numbers as ``null``)."""
    from spotcli.io import to_jsonable, write_json

    write_json(path, to_jsonable(calib, finite=True))


def load_calibration(path) -> dict:
    """Read and validate a calibration JSON (ValueError with the reason)."""
    import json

    try:
        with open(path, encoding="utf-8") as fh:
            calib = json.load(fh)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
    _check(calib)
    return calib
