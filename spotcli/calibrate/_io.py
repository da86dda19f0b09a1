"""Atomic writes: ``spotcli.io`` when it provides them, else temp file + os.replace."""

from __future__ import annotations

import json
import os
import tempfile


def _tmp(path):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=d)
    os.close(fd)
    return tmp


def write_json(path, obj) -> None:
    try:
        from spotcli.io import write_json as _w
    except ImportError:
        _w = None
    if _w is not None:
        _w(path, obj)
        return
    tmp = _tmp(path)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_csv(df, path) -> None:
    try:
        from spotcli.io import atomic_write_csv as _w
    except ImportError:
        _w = None
    if _w is not None:
        _w(df, path)
        return
    tmp = _tmp(path)
    try:
        df.to_csv(tmp, index=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
