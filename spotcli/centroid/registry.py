"""The method registry: one list that feeds ``--method``, ``--param``,
``spotcli methods``, the README table and the contract test.

A method is a plain function ``func(batch, **params) -> dict`` taking a whole
:class:`spotcli.batch.SpotBatch` and returning arrays of length ``n``: at least
``x``, ``y`` (full-frame, package pixel convention) and ``flag``, plus any
method-specific extras (``flux``, ``sigma_x``, ``iterations`` ...).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from spotcli.errors import ParameterError
from spotcli.flags import Flag
from spotcli.validate import Bounds, coerce


@dataclass(frozen=True)
class Param:
    """One method parameter, declared once: default, type, and what values it
    may take (checked in :meth:`check`, for ``--param``, the API and the config).

    ``low``/``high`` bound numbers (inclusive unless ``low_open``/``high_open``),
    ``odd`` asks for an odd integer, ``choices`` lists the allowed values, NaN and
    ±inf are refused. A ``None`` default means "unset" (``none``/``auto``/empty
    on the command line)."""

    name: str
    default: object
    help: str
    type: type = float
    choices: tuple | None = None
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    odd: bool = False

    @property
    def bounds(self) -> Bounds:
        return Bounds(
            low=self.low,
            high=self.high,
            low_open=self.low_open,
            high_open=self.high_open,
            odd=self.odd,
            choices=self.choices,
            nullable=self.default is None,
        )

    def check(self, value):
        """``value`` (text or a value) converted and checked; raises
        :class:`ParameterError` ``("param:<name>", problem)``."""
        if isinstance(value, str) and self.type is not str:
            if self.default is None and value.strip().lower() in ("none", "auto", ""):
                return None
        try:
            return coerce(f"param:{self.name}", value, self.type, self.bounds)
        except ParameterError as exc:
            raise ParameterError(f"param:{self.name}", exc.problem) from None

    def parse(self, text: str):
        """Convert a ``--param`` string (see :meth:`check`)."""
        return self.check(text)


@dataclass(frozen=True)
class Method:
    name: str
    func: Callable
    summary: str
    paper: str
    equation: str
    params: tuple[Param, ...] = ()
    family: str = ""
    #: optional ``tune(batch, **params) -> dict``: called by the pipeline on the
    #: first spots (or ``--tune-frames``) to fill parameters the user left unset
    #: (e.g. the template sigma of ``tc``); the values used are recorded in the
    #: run's sidecar JSON. (Not the S-curve ``calibrate``, nor darkflat correction.)
    tune: Callable | None = None
    #: ``--window auto`` cutout side = component bounding box × ``window_scale`` +
    #: margin (1 for spot methods; ISO 11146 integrates over 3 beam diameters)
    window_scale: float = 1.0
    #: preferred detection settings (``{"background": "global", "hot_pixels": False}``
    #: for iso11146), used by :func:`spotcli.pipeline.execute` for the settings the
    #: user did not give; otherwise the global default of :mod:`spotcli.settings`
    settings: dict = field(default_factory=dict, hash=False, compare=False)

    def defaults(self) -> dict:
        return {p.name: p.default for p in self.params}


REGISTRY: dict[str, Method] = {}

#: Spots per call of a method's function: larger batches are run in chunks of this size.
CHUNK = 4096
_FAILED = int(Flag.FAILED)


def register(
    name: str,
    *,
    summary: str,
    paper: str,
    equation: str = "",
    params: tuple[Param, ...] = (),
    tune: Callable | None = None,
    window_scale: float = 1.0,
    settings: dict | None = None,
):
    """Decorator adding ``func`` to the registry under ``name``."""

    def deco(func):
        if name in REGISTRY:
            raise ValueError(f"method '{name}' registered twice")
        family = func.__module__.rsplit(".", 1)[-1]
        REGISTRY[name] = Method(
            name,
            func,
            summary,
            paper,
            equation,
            tuple(params),
            family,
            tune,
            window_scale,
            dict(settings or {}),
        )
        return func

    return deco


def methods() -> dict[str, Method]:
    """All registered methods (importing every family module on first use)."""
    from spotcli import centroid  # noqa: F401  (imports the family modules)

    return REGISTRY


def get(name: str) -> Method:
    """The method ``name``; :class:`ParameterError` ``("method", ...)`` if unknown."""
    reg = methods()
    if name not in reg:
        raise ParameterError(
            "method", f"unknown method '{name}'; choose from: {', '.join(sorted(reg))}"
        )
    return reg[name]


def parse_params(method: Method, items) -> dict:
    """``["k=v", ...]`` or a mapping → checked keyword arguments (each value
    through :meth:`Param.check`); :class:`ParameterError` naming the parameter."""
    known = {p.name: p for p in method.params}
    out = {}
    pairs = items.items() if isinstance(items, dict) else [_split(s) for s in items]
    for key, value in pairs:
        if key not in known:
            hint = ", ".join(known) if known else "none"
            raise ParameterError(
                f"param:{key}", f"method '{method.name}' has no such parameter (parameters: {hint})"
            )
        out[key] = known[key].check(value)
    return out


def check(name: str, **params) -> None:
    """Check ``params`` against their declarations, then run ``name`` once on a
    synthetic spot so that a value only the method itself can refuse raises
    before a run, not once per frame (as :class:`ParameterError`)."""
    method = get(name)
    parse_params(method, params)
    try:
        run(name, _check_spot(), **params)
    except ParameterError:
        raise
    except ValueError as exc:
        raise ParameterError("params", str(exc)) from None


def _check_spot():
    from spotcli.batch import from_cutouts

    yy, xx = np.mgrid[0:9, 0:9]
    spot = 10.0 + 1e3 * np.exp(-((xx - 4.2) ** 2 + (yy - 3.9) ** 2) / 2.0)
    return from_cutouts(spot, background=10.0, noise=1.0)


def methods_with_errors() -> list[str]:
    """Methods that report ``err_x``/``err_y``, found by running each on the check
    spot (with a boolean ``err`` parameter switched on): the one list tests and
    docs use, so a method that gains uncertainties is picked up."""
    return list(_methods_with_errors())


@functools.cache
def _methods_with_errors() -> tuple[str, ...]:
    out = []
    for name, m in sorted(methods().items()):
        batch = _check_spot()
        params = dict(m.tune(batch, **m.defaults())) if m.tune else {}
        if any(p.name == "err" and p.type is bool for p in m.params):
            params["err"] = True
        res = run(name, batch, **params)
        if "err_x" in res and "err_y" in res:
            out.append(name)
    return tuple(out)


def resolve(name: str, items) -> dict:
    """``--param`` items of method ``name`` parsed and checked (see :func:`check`)."""
    parsed = parse_params(get(name), items)
    check(name, **parsed)
    return parsed


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ParameterError("params", f"expects KEY=VALUE, got '{item}'")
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
    return contract(name, batch, out)


def contract(name: str, batch, out: dict) -> dict[str, np.ndarray]:
    """:func:`run`'s output contract applied to method ``name``'s output ``out`` (a
    dict of its own, updated and returned)."""
    n = batch.n
    x = np.asarray(out["x"], dtype=np.float64).copy()
    y = np.asarray(out["y"], dtype=np.float64).copy()
    flag = np.asarray(out.get("flag", 0), dtype=np.int64) | batch.flag  # a new array
    if flag.shape != (n,):
        flag = np.broadcast_to(flag, (n,)).copy()
    bad = ~(np.isfinite(x) & np.isfinite(y)) | ((flag & _FAILED) != 0)
    if bad.any():
        x[bad] = np.nan
        y[bad] = np.nan
        flag[bad] |= _FAILED
    out.update(x=x, y=y, flag=flag)
    for k, v in out.items():
        v = np.asarray(v)
        if v.shape != (n,):
            raise RuntimeError(
                f"method '{name}' returned '{k}' of shape {v.shape}, expected ({n},)"
            )
        out[k] = v
    return out
