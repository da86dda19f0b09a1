"""spotcli: sub-pixel centroiding of point-like spots.

Pixel convention (used everywhere in this package): coordinates are 0-based,
pixel ``i`` covers ``[i - 0.5, i + 0.5]`` so pixel centres sit on integers, and
``x`` is the column index, ``y`` the row index of a ``(row, col)`` numpy array.

Python API (see ``docs/api.md``)::

    import spotcli
    df = spotcli.centroid(image, method="gf", threshold=5)   # pandas DataFrame
    det = spotcli.detect("frames/")
    spotcli.methods()

Importing this package is cheap: heavy modules (pandas, astropy, OpenCV,
numba, scipy) load only inside the functions that need them.

``spotcli.centroid`` and ``spotcli.detect`` are also the names of subpackages
(the algorithms and the detection step). The subpackage modules are made
callable, so ``spotcli.centroid(image)`` is :func:`spotcli.api.centroid`
whether or not the subpackage has been imported, and
``import spotcli.centroid.moments`` keeps working.
"""

import sys as _sys
import types as _types

__version__ = "0.1.0"

__all__ = ["centroid", "detect", "methods", "errors", "SpotcliWarning", "__version__"]


class _CallableCentroid(_types.ModuleType):
    def __call__(self, source, method="cg", params=None, **settings):
        from spotcli.api import centroid

        return centroid(source, method, params, **settings)


class _CallableDetect(_types.ModuleType):
    def __call__(self, source, **settings):
        from spotcli.api import detect

        return detect(source, **settings)


_CALLABLE = {"centroid": _CallableCentroid, "detect": _CallableDetect}


class _Package(_types.ModuleType):
    """The ``spotcli`` module: when the import system binds the ``centroid`` /
    ``detect`` subpackage to this package, the subpackage becomes callable."""

    def __setattr__(self, name, value):
        cls = _CALLABLE.get(name)
        if cls is not None and type(value) is _types.ModuleType:
            value.__class__ = cls
            value.__doc__ = (value.__doc__ or "") + (
                f"\n\nCalled as a function, ``spotcli.{name}(...)`` is"
                f" :func:`spotcli.api.{name}` (the Python API)."
            )
        super().__setattr__(name, value)


def __getattr__(name):
    import importlib

    if name in _CALLABLE or name == "errors":
        return importlib.import_module(f"{__name__}.{name}")  # binds (and wraps) it
    if name == "methods":
        from spotcli.api import methods

        return methods
    if name == "SpotcliWarning":
        from spotcli.api import SpotcliWarning

        return SpotcliWarning
    raise AttributeError(f"module 'spotcli' has no attribute '{name}'")


def __dir__():
    return sorted(__all__)


_sys.modules[__name__].__class__ = _Package
for _name, _cls in _CALLABLE.items():  # already imported (e.g. by a reload)
    _mod = _sys.modules.get(f"{__name__}.{_name}")
    if _mod is not None and type(_mod) is _types.ModuleType:
        _mod.__class__ = _cls
del _name, _cls, _mod
