"""ds9 region files: parsed back (by a plain parser and by astropy-regions), the
coordinates are x + 1, y + 1; colours follow the flags; frames are tagged."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from spotcli.flags import Flag
from spotcli.io.regions import RegionWriter, write_regions

SHAPE = re.compile(r"^(circle|ellipse)\(([^)]*)\)\s*#\s*color=(\w+)(?:\s+tag=\{frame (\d+)\})?")


def parse(path):
    rows = []
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# Region file format: DS9")
    assert "image" in lines
    for line in lines:
        m = SHAPE.match(line)
        if m:
            vals = [float(v) for v in m.group(2).split(",")]
            rows.append((m.group(1), vals, m.group(3), m.group(4)))
    return rows


def table(n=6, frame=0, seed=0):
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "frame": np.full(n, frame),
            "x": rng.uniform(0, 500, n),
            "y": rng.uniform(0, 300, n),
            "flag": np.array([0, int(Flag.CLIPPED), 0, int(Flag.NEIGHBOR), 0, 0])[:n],
        }
    )


def test_circles_coordinates_and_colours(tmp_path):
    df = table()
    df.loc[2, "x"] = 12.3456789  # decimals kept (>= 3)
    df["fwhm"] = 2.5
    p = tmp_path / "s.reg"
    assert write_regions(df, p) == 6
    rows = parse(p)
    assert len(rows) == 6
    for (shape, vals, color, tag), (_, r) in zip(rows, df.iterrows(), strict=True):
        assert shape == "circle"
        assert vals[0] == pytest.approx(r["x"] + 1, abs=5e-4)
        assert vals[1] == pytest.approx(r["y"] + 1, abs=5e-4)
        assert vals[2] == pytest.approx(2.5 / 1.1774, abs=1e-3)
        assert color == ("green" if r["flag"] == 0 else "yellow")
        assert tag is None  # one frame: no tags
    assert "13.346" in p.read_text()


def test_ellipses_failed_and_astropy_regions(tmp_path):
    df = table()
    df["a"] = 3.0
    df["b"] = 1.5
    df["theta"] = 30.0
    df.loc[5, ["x", "y"]] = np.nan
    df.loc[5, "flag"] = int(Flag.FAILED)
    df["peak_x"] = df["x"].fillna(100.0)
    df["peak_y"] = df["y"].fillna(50.0)
    p = tmp_path / "e.reg"
    write_regions(df, p)
    rows = parse(p)
    assert [r[0] for r in rows] == ["ellipse"] * 6
    assert rows[5][1][:2] == [101.0, 51.0] and rows[5][2] == "red"
    assert rows[0][1][2:] == [6.0, 3.0, 30.0]
    regions = pytest.importorskip("regions")
    reg = regions.Regions.read(str(p), format="ds9")
    assert len(reg) == 6
    for r, (_, row) in zip(reg, df.iterrows(), strict=True):
        x = row["x"] if np.isfinite(row["x"]) else row["peak_x"]
        y = row["y"] if np.isfinite(row["y"]) else row["peak_y"]
        # astropy-regions converts ds9's 1-based image coordinates to 0-based pixels
        assert r.center.x == pytest.approx(x, abs=5e-4)
        assert r.center.y == pytest.approx(y, abs=5e-4)
        assert r.angle.to_value("deg") == pytest.approx(30.0)


def test_streaming_several_frames_tagged_and_atomic(tmp_path):
    p = tmp_path / "m.reg"
    p.write_text("old")
    w = RegionWriter(p)
    w.add(table(frame=0, seed=1))
    assert p.read_text() == "old"  # nothing visible before close
    w.add(table(frame=1, seed=2))
    w.add(table(frame=7, seed=3).iloc[:0])  # an empty chunk
    w.close()
    rows = parse(p)
    assert len(rows) == 12
    assert [r[3] for r in rows] == ["0"] * 6 + ["1"] * 6
    assert not list(tmp_path.glob(".m.reg.*"))


def test_no_position_left_out_and_counted(tmp_path):
    df = table(3)
    df.loc[1, ["x", "y"]] = np.nan
    df.loc[1, "flag"] = int(Flag.FAILED)
    p = tmp_path / "f.reg"
    assert write_regions(df, p) == 2
    assert "# 1 spots without a position are not drawn" in p.read_text()


def test_bad_folder_is_one_line_error(tmp_path):
    from spotcli.errors import OutputError

    with pytest.raises(OutputError, match="does not exist"):
        RegionWriter(tmp_path / "nope" / "x.reg")
