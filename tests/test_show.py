"""spotcli show: a PNG of the predicted size, the right frame of a multi-frame file."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("matplotlib")


def png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def stuck_table(data_dir):
    from spotcli.pipeline import execute

    return execute([str(data_dir / "trackpy" / "stuck_crop.tif")], "cg", output=None, jobs=1).table


def test_png_size_and_frame(stuck_table, tmp_path):
    from spotcli.display import show

    out = tmp_path / "f3.png"
    info = show(stuck_table, frame=3, output=out, cutouts=4, width=6.0, dpi=100)
    w, h = png_size(out)
    assert (w, h) == info["size"]
    assert w == 600
    assert info["frame_in_file"] == 3 and info["spots"] == int((stuck_table["frame"] == 3).sum())
    assert not list(tmp_path.glob(".tmp-*"))


def test_failed_rows_and_no_cutouts(stuck_table, tmp_path):
    from spotcli.display import show
    from spotcli.flags import Flag

    t = stuck_table[stuck_table["frame"] == 0].copy()
    t.loc[t.index[0], ["x", "y"]] = np.nan
    t.loc[t.index[0], "flag"] = int(Flag.FAILED)
    out = tmp_path / "a.png"
    info = show(t, output=out, cutouts=0, width=5.0, dpi=80)
    assert png_size(out) == info["size"]


def test_cli_show_and_errors(stuck_table, tmp_path):
    from spotcli.cli import cli

    csv = tmp_path / "t.csv"
    stuck_table.to_csv(csv, index=False)
    out = tmp_path / "s.png"
    r = CliRunner().invoke(cli, ["show", str(csv), "--frame", "2", "-o", str(out), "--dpi", "60"])
    assert r.exit_code == 0, r.output
    assert png_size(out)[0] == 480
    r = CliRunner().invoke(cli, ["show", str(csv), "--frame", "9", "-o", str(out)])
    assert r.exit_code == 2 and "--frame" in r.output and "frames 0..4" in r.output
    r = CliRunner().invoke(cli, ["show", str(csv), "-o", str(tmp_path / "x.gif")])
    assert r.exit_code == 2 and "unsupported picture format" in r.output
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    r = CliRunner().invoke(cli, ["show", str(bad), "-o", str(out)])
    assert r.exit_code == 2 and "bad.csv: the table has no 'x' column" in r.output
