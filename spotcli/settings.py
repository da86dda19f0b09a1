"""Every detection, camera and run setting, declared once.

:data:`SETTINGS` is the one declaration (name, type, default, range, help,
flag spelling). From it come the :class:`Settings` dataclass (validated on
construction; recorded in the sidecar JSON), the click options of every
command that reads frames (:mod:`spotcli.cli.options`), the config-file keys
and the checks against the frame size (:func:`check_frame`).

Errors are :class:`spotcli.errors.ParameterError` naming the setting
(``threshold``); the CLI turns the name into its flag (``--threshold``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from spotcli.batch import Camera
from spotcli.errors import ParameterError
from spotcli.validate import Bounds, coerce

#: Value kinds beyond plain int/float/str/bool.
PATH, WINDOW, HDU = "path", "window", "hdu"


@dataclass(frozen=True)
class Setting:
    """One setting. ``type`` is int, float, str, bool or one of
    :data:`PATH`, :data:`WINDOW` (odd int >= 3 or ``"auto"``), :data:`HDU`
    (index or name). ``pair`` gives a bool the ``--x/--no-x`` flag pair;
    ``aliases`` are hidden old spellings that keep working."""

    name: str
    type: object
    default: object
    help: str
    bounds: Bounds = field(default_factory=Bounds)
    group: str = "detection"
    pair: bool = False
    aliases: tuple[str, ...] = ()
    metavar: str | None = None

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def nullable(self) -> bool:
        return self.default is None or self.bounds.nullable

    def coerce(self, value):
        """``value`` converted and checked; :class:`ParameterError` naming the setting."""
        if value is None and self.nullable:
            return None
        if self.type is PATH:
            import os

            return os.fspath(value)
        if self.type is HDU:
            s = str(value).strip()
            return int(s) if s.lstrip("-").isdigit() else s
        if self.type is WINDOW:
            if isinstance(value, str) and value.strip().lower() == "auto":
                return "auto"
            try:
                return coerce(self.name, value, int, Bounds(low=3, odd=True))
            except ParameterError:
                raise ParameterError(
                    self.name, f"expects an odd integer >= 3 or 'auto', got '{value}'"
                ) from None
        b = dataclasses.replace(self.bounds, nullable=self.nullable)
        return coerce(self.name, value, self.type, b)


P = Bounds(low=0, low_open=True)  #: > 0, finite
NN = Bounds(low=0)  #: >= 0, finite

#: The declaration. Groups: ``input`` (how frames are read and corrected),
#: ``detection``, ``camera`` (the noise model every uncertainty depends on),
#: ``centroid`` (options of ``spotcli centroid`` only).
SETTINGS: tuple[Setting, ...] = (
    Setting("hdu", HDU, None, "FITS HDU (index or name); default: first image HDU.", group="input"),
    Setting("invert", bool, False, "Dark spots on a bright background.", group="input"),
    Setting("dark", PATH, None, "Dark frame, subtracted (darkflat correction).", group="input"),
    Setting(
        "flat",
        PATH,
        None,
        "Flat field, divided, normalised to mean 1 (darkflat correction).",
        group="input",
    ),
    Setting("mask", PATH, None, "Bad-pixel mask: non-zero = bad.", group="input"),
    Setting(
        "background",
        str,
        "auto",
        "Global level, a local mesh map like SExtractor, or auto (mesh on a smooth gradient).",
        Bounds(choices=("auto", "global", "mesh")),
    ),
    Setting("back_size", int, 64, "Mesh box size (px); at most the frame size.", Bounds(low=4)),
    Setting("back_filter", int, 3, "Median filter over the mesh (boxes).", Bounds(low=1)),
    Setting("threshold", float, 3.0, "Detection threshold in sigma above background.", P),
    Setting(
        "threshold_adu",
        float,
        None,
        "Absolute threshold in ADU above background (overrides --threshold).",
        P,
    ),
    Setting("smooth", bool, True, "Smooth with a 3x3 kernel before thresholding.", pair=True),
    Setting("deblend", bool, True, "Split touching spots (multi-threshold deblending).", pair=True),
    Setting("deblend_nthresh", int, 32, "Deblending: threshold levels.", Bounds(low=1, high=1024)),
    Setting(
        "deblend_cont",
        float,
        0.005,
        "Deblending: minimum flux fraction of a branch to split it off.",
        Bounds(low=0, high=1),
    ),
    Setting(
        "hot_pixels",
        bool,
        True,
        "Find and mask hot/dead pixels and cosmic rays (flag BAD_PIXEL).",
        pair=True,
    ),
    Setting("hot_sigma", float, 6.0, "Hot-pixel / cosmic-ray threshold (sigma).", P),
    Setting("min_area", int, 5, "Minimum component area (px).", Bounds(low=1)),
    Setting("max_area", int, None, "Maximum component area (px).", Bounds(low=1)),
    Setting(
        "window",
        WINDOW,
        "auto",
        "Cutout side N (odd), centred on the peak, or 'auto' (bounding box + margin).",
        metavar="N|auto",
    ),
    Setting("margin", int, 2, "Margin (px) around the bounding box for --window auto.", NN),
    Setting("gain", float, 1.0, "Camera gain (e-/ADU).", P, group="camera"),
    Setting("read_noise", float, 0.0, "Read noise (e- RMS).", NN, group="camera"),
    Setting("offset", float, 0.0, "Bias offset (ADU).", group="camera"),
    Setting(
        "saturation",
        float,
        None,
        "Saturation level (ADU); default: SATURATE header or dtype maximum.",
        P,
        group="camera",
    ),
    Setting(
        "pixel_size",
        float,
        None,
        "Pixel size (um), recorded with the results.",
        P,
        group="camera",
        aliases=("--pixel-um",),
    ),
    Setting(
        "crlb",
        bool,
        False,
        "Add crlb_x, crlb_y: the Cramer-Rao bound of each spot under the camera model.",
        group="centroid",
    ),
    Setting(
        "tune_min_spots",
        int,
        32,
        "Tuning a method's parameters: eligible spots to collect over the frames.",
        Bounds(low=1),
        group="centroid",
    ),
)

BY_NAME: dict[str, Setting] = {s.name: s for s in SETTINGS}
#: Setting names whose default is the camera model (see :func:`camera_is_default`).
CAMERA = ("gain", "read_noise", "offset")


def validate(values: dict) -> dict:
    """``values`` (setting name → value) converted and checked, including the
    relations between settings (``min_area <= max_area``)."""
    out = {}
    for key, value in values.items():
        if key not in BY_NAME:
            raise ParameterError(key, f"unknown setting (known: {', '.join(BY_NAME)})")
        out[key] = BY_NAME[key].coerce(value)
    lo, hi = out.get("min_area", BY_NAME["min_area"].default), out.get("max_area")
    if hi is not None and lo is not None and lo > hi:
        raise ParameterError("min_area", f"{lo} is larger than the maximum area {hi}")
    return out


def _post_init(self) -> None:
    checked = validate(dataclasses.asdict(self))
    for k, v in checked.items():
        object.__setattr__(self, k, v)


def _camera(self) -> Camera:
    """The camera model (gain, read noise, offset) these settings describe."""
    return Camera(self.gain, self.read_noise, self.offset)


#: Every option that changes the numbers; validated on construction
#: (:class:`ParameterError`), recorded in the sidecar JSON.
Settings = dataclasses.make_dataclass(
    "Settings",
    [(s.name, object, field(default=s.default)) for s in SETTINGS],
    namespace={"__post_init__": _post_init, "camera": _camera, "__module__": __name__},
)
Settings.__doc__ = "Every detection, camera and run setting (see :data:`SETTINGS`)."


def defaults() -> dict:
    """Setting name → default."""
    return {s.name: s.default for s in SETTINGS}


def names(*groups: str) -> list[str]:
    """Setting names of ``groups`` (all when none is given), in declaration order."""
    return [s.name for s in SETTINGS if not groups or s.group in groups]


def camera_is_default(settings) -> bool:
    """True when gain, read noise and offset are all left at their defaults."""
    return all(getattr(settings, k) == BY_NAME[k].default for k in CAMERA)


def check_frame(settings, shape: tuple[int, ...], explicit=None) -> None:
    """Refuse sizes that cannot fit a frame of ``shape`` (rows, cols) before
    anything is allocated: a fixed ``window`` or ``2 * margin + 1`` larger than
    the frame's shorter side, a mesh ``back_size`` larger than its longer side
    (its boxes are padded to ``back_size``², 80 GB for 100000), a mesh
    ``back_filter`` wider than the mesh (scipy's median filter allocates a
    ``back_filter``² footprint: 9 GB for 100000), ``min_area`` larger than the frame.

    Only values the user gave are refused (``explicit``: their names; default:
    the settings whose value differs from the declared default). A default never
    makes a usage error: a frame too small for the defaults is left to the
    detection, which works on it or skips it with its own reason."""
    h, w = int(shape[0]), int(shape[1])
    size = f"the {w}x{h} frame"
    if explicit is None:
        given = {s.name for s in SETTINGS if getattr(settings, s.name, s.default) != s.default}
    else:
        given = set(explicit)
    if "window" in given and isinstance(settings.window, int) and settings.window > min(h, w):
        raise ParameterError("window", f"cutout side {settings.window} does not fit {size}")
    if "margin" in given and settings.window == "auto" and 2 * settings.margin + 1 > min(h, w):
        raise ParameterError("margin", f"{settings.margin} px on each side does not fit {size}")
    box = settings.back_size
    if "back_size" in given and settings.background == "mesh" and box > max(h, w):
        raise ParameterError(
            "back_size",
            f"mesh box {box} px is larger than {size} (use a smaller box or --background global)",
        )
    mesh = settings.background == "mesh" or (settings.background == "auto" and box <= max(h, w))
    if "back_filter" in given and mesh and settings.back_filter > 1:
        ny, nx = -(-h // box), -(-w // box)
        if settings.back_filter > max(ny, nx):
            raise ParameterError(
                "back_filter",
                f"{settings.back_filter} boxes is wider than the {nx}x{ny} background mesh"
                f" of {size} (boxes of {box} px)",
            )
    if "min_area" in given and settings.min_area > h * w:
        raise ParameterError("min_area", f"{settings.min_area} px is more than {size} holds")
