"""The method registry: one list that feeds ``--method``, ``--param``,
``spotcli methods``, the README table and the contract test.

A method is a plain function ``func(batch, **params) -> dict`` taking a whole
:class:`spotcli.batch.SpotBatch` and returning arrays of length ``n``: at least
``x``, ``y`` (full-frame, package pixel convention) and ``flag``, plus any
method-specific extras (``flux``, ``sigma_x``, ``iterations`` ...).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from spotcli.flags import Flag


@dataclass(frozen=True)
class Param:
    name: str
    default: object
    help: str
    type: type = float
    choices: tuple | None = None

    def parse(self, text: str):
        """Convert a ``--param`` string; raise ValueError naming the parameter."""
        if self.type is bool:
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"parameter '{self.name}' expects true/false, got '{text}'")
        if self.type in (int, float) and text.strip().lower() in ("none", "auto", ""):
            if self.default is None:
                return None
        try:
            value = self.type(text)
        except (TypeError, ValueError):
            raise ValueError(
                f"parameter '{self.name}' expects {self.type.__name__}, got '{text}'"
            ) from None
        if self.choices is not None and value not in self.choices:
            raise ValueError(
                f"parameter '{self.name}' must be one of {', '.join(map(str, self.choices))},"
                f" got '{text}'"
            )
        return value


@dataclass(frozen=True)
class Method:
    name: str
    func: Callable
    summary: str
    paper: str
    equation: str
    params: tuple[Param, ...] = ()
    family: str = ""
    #: optional ``calibrate(batch, **params) -> dict``: called once by the pipeline
    #: on the first frame (or ``--calibration-frames``) to fill parameters the
    #: user left unset (e.g. the template sigma of ``tc``); the values used are
    #: recorded in the run's sidecar JSON.
    calibrate: Callable | None = None
    #: ``--window auto`` cutout side = component bounding box × ``window_scale`` +
    #: margin (1 for spot methods; ISO 11146 integrates over 3 beam diameters)
    window_scale: float = 1.0

    def defaults(self) -> dict:
        return {p.name: p.default for p in self.params}


REGISTRY: dict[str, Method] = {}

#: Spots per call of a method's function: larger batches are run in chunks of this size.
CHUNK = 4096


def register(
    name: str,
    *,
    summary: str,
    paper: str,
    equation: str = "",
    params: tuple[Param, ...] = (),
    calibrate: Callable | None = None,
    window_scale: float = 1.0,
):
    """Decorator adding ``func`` to the registry under ``name``."""

    def deco(func):
        if name in REGISTRY:
            raise ValueError(f"method '{name}' registered twice")
        family = func.__module__.rsplit(".", 1)[-1]
        REGISTRY[name] = Method(
            name, func, summary, paper, equation, tuple(params), family, calibrate, window_scale
        )
        return func

    return deco


def methods() -> dict[str, Method]:
    """All registered methods (importing every family module on first use)."""
    from spotcli import centroid  # noqa: F401  (imports the family modules)

    return REGISTRY


def get(name: str) -> Method:
    reg = methods()
    if name not in reg:
        raise ValueError(f"unknown method '{name}'; choose from: {', '.join(sorted(reg))}")
    return reg[name]


def parse_params(method: Method, items) -> dict:
    """``["k=v", ...]`` or a mapping → validated keyword arguments."""
    known = {p.name: p for p in method.params}
    out = {}
    pairs = items.items() if isinstance(items, dict) else [_split(s) for s in items]
    for key, value in pairs:
        if key not in known:
            hint = ", ".join(known) if known else "none"
            raise ValueError(
                f"method '{method.name}' has no parameter '{key}' (parameters: {hint})"
            )
        out[key] = known[key].parse(value) if isinstance(value, str) else value
    return out


def check(name: str, **params) -> None:
    """Run ``name`` once on a synthetic spot so that a nonsense parameter value
    (``sigma=-1``) raises its ValueError before a run, not once per frame."""
    from spotcli.batch import from_cutouts

    yy, xx = np.mgrid[0:9, 0:9]
    spot = 10.0 + 1e3 * np.exp(-((xx - 4.2) ** 2 + (yy - 3.9) ** 2) / 2.0)
    run(name, from_cutouts(spot, background=10.0, noise=1.0), **params)


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ValueError(f"--param expects key=value, got '{item}'")
    key, value = item.split("=", 1)
    return key.strip(), value.strip()


def run(name: str, batch, **params) -> dict[str, np.ndarray]:
    """Run a method on a batch and enforce the output contract.

    * ``x``, ``y`` are float arrays, NaN together, and NaN exactly where
      ``Flag.FAILED`` is set;
    * the detection flags of the batch are OR-ed into ``flag``.
    """
    method = get(name)
    kwargs = method.defaults()
    kwargs.update(params)
    n = batch.n
    if n == 0:
        return {"x": np.empty(0), "y": np.empty(0), "flag": np.empty(0, dtype=np.int64)}
    with np.errstate(all="ignore"):
        if n <= CHUNK:
            out = dict(method.func(batch, **kwargs))
        else:
            # Spots are independent: chunks keep the temporaries in cache and bounded.
            parts = [
                method.func(batch.take(slice(i, i + CHUNK)), **kwargs) for i in range(0, n, CHUNK)
            ]
            out = {
                k: np.concatenate([np.broadcast_to(p[k], (len(p["x"]),)) for p in parts])
                for k in parts[0]
            }
    x = np.asarray(out["x"], dtype=np.float64).copy()
    y = np.asarray(out["y"], dtype=np.float64).copy()
    flag = np.asarray(out.get("flag", 0), dtype=np.int64) | batch.flag
    flag = np.broadcast_to(flag, (n,)).copy()
    bad = ~(np.isfinite(x) & np.isfinite(y)) | (flag & Flag.FAILED).astype(bool)
    x[bad] = np.nan
    y[bad] = np.nan
    flag[bad] |= Flag.FAILED
    out.update(x=x, y=y, flag=flag)
    for k, v in out.items():
        v = np.asarray(v)
        if v.shape != (n,):
            raise RuntimeError(
                f"method '{name}' returned '{k}' of shape {v.shape}, expected ({n},)"
            )
        out[k] = v
    return out
