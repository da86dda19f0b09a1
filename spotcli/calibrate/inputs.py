"""Inputs of the lab commands: centroid tables, method selection, calibrations.

Every problem is a :class:`spotcli.errors.SpotcliError` naming the file (or
the option, as a parameter name) so the CLI prints one line and exits 2.
"""

from __future__ import annotations

import os

from spotcli.errors import CalibrationError, InputError, ParameterError

CENTROID_COLUMNS = ("frame", "x", "y")


def split_methods(value: str | None) -> list[str]:
    """``"cg, gf"`` → ``["cg", "gf"]``."""
    return [m.strip() for m in (value or "").split(",") if m.strip()]


def check_methods(names, param: str) -> None:
    """Every name is a registered method, else ParameterError naming ``param``."""
    from spotcli.centroid.registry import methods

    known = methods()
    bad = [n for n in names if n not in known]
    if bad:
        raise ParameterError(
            param, f"unknown method '{bad[0]}'; choose from: {', '.join(sorted(known))}"
        )


#: extensions that are always tables; FITS files are tables when they hold a binary table
TABLE_EXTENSIONS = (".csv", ".parquet", ".pq", ".ecsv")
FITS_EXTENSIONS = (".fits", ".fit", ".fts")


def is_table(path) -> bool:
    """``path`` names a centroid table (CSV, Parquet, ECSV, or a FITS file whose
    data is a binary table, as ``spotcli centroid --format fits`` writes), not frames."""
    p = os.fspath(path).lower()
    if p.endswith(TABLE_EXTENSIONS):
        return True
    if not p.endswith(FITS_EXTENSIONS) or not os.path.isfile(path):
        return False
    try:
        from astropy.io import fits

        with fits.open(path, memmap=True, lazy_load_hdus=True) as hdul:
            kinds = [type(h).__name__ for h in hdul]
            primary_empty = not hdul[0].header.get("NAXIS", 0)
    except Exception:  # unreadable: the frame reader reports it
        return False
    return primary_empty and "BinTableHDU" in kinds and "ImageHDU" not in kinds


def read_centroids(path, fmt: str | None = None):
    """A centroid table (from ``spotcli centroid``) with numeric frame, x, y."""
    import pandas as pd

    from spotcli.io.tables import read_table

    path = os.fspath(path)
    df = read_table(path, fmt)
    missing = [c for c in CENTROID_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(
            path,
            f"not a centroid table (missing column {', '.join(missing)}); "
            "make one with 'spotcli centroid'",
        )
    for col in CENTROID_COLUMNS:
        if df.empty or pd.api.types.is_numeric_dtype(df[col]):
            continue
        num = pd.to_numeric(df[col], errors="coerce")
        bad = num.isna() & df[col].notna()
        if bad.any():
            row = int(bad.to_numpy().argmax())
            raise InputError(
                path,
                f"column '{col}' is not numeric (data row {row + 1}: '{df[col].iloc[row]}')",
            )
        df[col] = num
    return df


def tables_by_method(paths, method: str | None, method_list: list[str], fmt=None) -> dict:
    """``{method: (table, source)}`` from centroid tables, honouring --method/--methods."""
    wanted = [method] if method else list(method_list)
    out: dict[str, tuple] = {}
    for path in paths:
        df = read_centroids(path, fmt)
        if "method" not in df.columns:  # a table from elsewhere: name it after the file
            df = df.assign(method=os.path.splitext(os.path.basename(path))[0])
        present = [str(m) for m in df["method"].dropna().unique()]
        if not wanted and len(present) > 1:
            raise InputError(
                path,
                f"contains several methods ({', '.join(sorted(present))}); pick one "
                "with --method or compare them with --methods " + ",".join(sorted(present)),
            )
        for m in present:
            if wanted and m not in wanted:
                continue
            if m in out:
                raise InputError(
                    path, f"method '{m}' is also in {out[m][1]}; give each method once"
                )
            out[m] = (df[df["method"] == m], path)
    missing = [m for m in wanted if m not in out]
    if missing:
        raise InputError(", ".join(map(str, paths)), f"no rows of method '{missing[0]}'")
    if not out:
        raise InputError(", ".join(map(str, paths)), "no centroid rows")
    return out


def load_calibration_for(path, method: str | None, force: bool = False) -> dict:
    """The S-curve calibration JSON at ``path``; refused (unless ``force``) when it
    was made for another method than ``method``."""
    from spotcli.calibrate.scurve import load_calibration

    path = os.fspath(path)
    try:
        calib = load_calibration(path)
    except FileNotFoundError:
        raise CalibrationError(path, "no such file or directory") from None
    except IsADirectoryError:
        raise CalibrationError(path, "is a directory, not a calibration JSON") from None
    except OSError as exc:
        raise CalibrationError(path, (exc.strerror or str(exc)).lower()) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CalibrationError(path, str(exc)) from None
    made_for = calib.get("method")
    if method is not None and made_for not in (None, method) and not force:
        raise CalibrationError(
            path,
            f"calibration was made for method '{made_for}', not '{method}';"
            " recalibrate, or use --force to apply anyway",
        )
    return calib
