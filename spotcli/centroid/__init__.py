"""Centroid algorithms, one module per family, all registered in
:mod:`spotcli.centroid.registry`. Importing this package imports every family
so that the registry is complete; the families import only numpy at module
level (numba and scipy load inside the functions that use them).
"""

from importlib import import_module

FAMILIES = ("moments", "gaussian", "fgf", "template", "eiwa", "wlc", "iso11146")

for _name in FAMILIES:
    import_module(f"{__name__}.{_name}")

from spotcli.centroid.registry import get, methods, parse_params, run  # noqa: E402

__all__ = ["get", "methods", "parse_params", "run", "FAMILIES"]
