"""CLI of the lab commands: exact messages and exit codes, files written,
end-to-end calibrate -> apply against simulated truth."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from spotcli.calibrate.sim import simulate_table, sweep_truth
from spotcli.cli import cli

STEP = 1 / 15
STEP_ARGS = ["--step", str(STEP), "--frames-per-position", "2"]  # the sweep as --step


def run(args):
    r = CliRunner().invoke(cli, args, catch_exceptions=False)
    return r.exit_code, r.output


def _lines(out):
    return [ln for ln in out.splitlines() if ln.startswith("Error:")]


@pytest.fixture(scope="module")
def sweep_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    f, c, x, y = sweep_truth((20.13, 30.41), (1.0, 0.55), STEP, 46, 2, scale=1.002)
    t, tr = simulate_table("cg", x, y, f, sigma=0.3, background=0.0, shot_noise=False)
    t.to_csv(d / "sweep.csv", index=False)
    tr.to_csv(d / "truth.csv", index=False)
    pos = f // 2
    pd.DataFrame(
        {"frame": f, "position": pos, "x_cmd": 20 + pos * STEP, "y_cmd": 30 + 0.55 * pos * STEP}
    ).to_csv(d / "positions.csv", index=False)
    # turntable angles for f = 25 mm, pixel 5.3 um, one px per commanded px
    theta = np.rad2deg(np.arctan(pos * STEP * 5.3 / 25e3))
    pd.DataFrame({"frame": f, "angle_x": theta}).to_csv(d / "angles.csv", index=False)
    return d


@pytest.fixture(scope="module")
def static_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("static")
    n, px, py = 12, np.array([10.3, 40.8, 70.1]), np.array([20.6, 22.2, 60.4])
    for method in ("cg", "cgt"):
        t, _ = simulate_table(
            method,
            np.tile(px, n),
            np.tile(py, n),
            np.repeat(np.arange(n), 3),
            np.tile(np.arange(3), n),
            sigma=0.8,
            flux=[3e3, 1e4, 3e4] * n,
            seed=1,
        )
        t.to_csv(d / f"{method}.csv", index=False)
    pd.concat([pd.read_csv(d / "cg.csv"), pd.read_csv(d / "cgt.csv")]).to_csv(
        d / "mixed.csv", index=False
    )
    return d


def test_help_lists_lab_commands_with_examples():
    code, out = run(["--help"])
    assert code == 0
    for name in ("repeatability", "calibrate", "apply"):
        assert name in out
        c, text = run([name, "--help"])
        assert c == 0 and "Examples:" in text


def test_import_is_light():
    code = (
        "import sys, spotcli.cli;"
        "print([m for m in ('pandas','scipy','matplotlib') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_repeatability_csv(static_files, tmp_path):
    out = tmp_path / "tracks.csv"
    code, text = run(["repeatability", str(static_files / "cg.csv"), "-o", str(out)])
    assert code == 0, text
    s = pd.read_csv(out)
    assert len(s) == 3 and (s["frames"] == 12).all() and (s["method"] == "cg").all()
    assert {"std_x", "std_y", "rms_radius", "ptp_x", "adev_x_1", "adev_y_4"} <= set(s.columns)
    assert "repeatability, method cg" in text


def test_repeatability_compare_two_csvs(static_files, tmp_path):
    cmp = tmp_path / "cmp.csv"
    code, text = run(
        [
            "repeatability",
            str(static_files / "cg.csv"),
            str(static_files / "cgt.csv"),
            "--compare",
            str(cmp),
        ]
    )
    assert code == 0, text
    w = pd.read_csv(cmp)
    assert {"cg_std_x", "cg_std_y", "cgt_std_x", "cgt_std_y"} <= set(w.columns) and len(w) == 3
    assert "summary" in text


def test_repeatability_methods_from_mixed_csv(static_files):
    code, _ = run(["repeatability", str(static_files / "mixed.csv"), "--methods", "cg,cgt", "-q"])
    assert code == 0


def test_repeatability_mixed_without_method(static_files):
    p = str(static_files / "mixed.csv")
    code, out = run(["repeatability", p])
    assert code == 2
    assert _lines(out) == [
        f"Error: {p}: contains several methods (cg, cgt); pick one with --method or compare "
        "them with --methods cg,cgt"
    ]


def test_repeatability_merging_tracks(tmp_path):
    f = np.repeat(np.arange(6), 3)
    x = np.ravel([(10 + 0.4 * i, 14 - 0.4 * i, 40.0 + 0.01 * i) for i in range(6)])
    p = tmp_path / "merge.csv"
    pd.DataFrame({"frame": f, "x": x, "y": 5.0, "flag": 0, "method": "cg"}).to_csv(p, index=False)
    code, out = run(["repeatability", str(p), "--radius", "1.5"])
    assert code == 2
    (line,) = _lines(out)
    assert line.startswith(f"Error: {p} (method cg): tracks merge at frame 4")
    assert line.endswith("or leave them out with --drop-merged")
    code, out = run(
        ["repeatability", str(p), "--radius", "1.5", "--drop-merged", "--min-frames", "2"]
    )
    assert code == 0 and "detections of merging tracks left out" in out


def test_repeatability_not_a_centroid_csv(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("a,b\n1,2\n")
    code, out = run(["repeatability", str(p)])
    assert code == 2
    assert _lines(out) == [
        f"Error: {p}: not a centroid table (missing column frame, x, y); make one with "
        "'spotcli centroid'"
    ]


def test_repeatability_frames_through_pipeline(tmp_path):
    sim = tmp_path / "sim"
    code, out = run(
        [
            "simulate",
            str(sim),
            "--frames",
            "8",
            "--spots",
            "4",
            "--size",
            "96x96",
            "--sigma",
            "1.0",
            "--seed",
            "2",
        ]
    )
    assert code == 0, out
    stats = tmp_path / "st.csv"
    code, out = run(["repeatability", str(sim), "--methods", "cg,cgt", "-o", str(stats), "-q"])
    assert code == 0, out
    s = pd.read_csv(stats)
    assert set(s["method"]) == {"cg", "cgt"} and (s.groupby("method").size() == 4).all()
    assert (s["frames"] == 8).all() and (s["std_x"] < 0.1).all()


@pytest.mark.parametrize(
    "form",
    [
        STEP_ARGS,
        ["--positions", "{d}/positions.csv"],
        ["--angles", "{d}/angles.csv", "--focal-length-mm", "25", "--pixel-size", "5.3"],
    ],
)
def test_calibrate_then_apply(sweep_files, tmp_path, form):
    d = sweep_files
    cal = tmp_path / "cal.json"
    args = [a.format(d=d) for a in form]
    code, out = run(["calibrate", str(d / "sweep.csv"), *args, "-o", str(cal)])
    assert code == 0, out
    calib = json.loads(cal.read_text())
    assert calib["method"] == "cg" and calib["axes"]["x"]["amplitude"]["harmonic"] > 0.04
    corr = tmp_path / "corr.csv"
    code, out = run(["apply", str(d / "sweep.csv"), "-c", str(cal), "-o", str(corr)])
    assert code == 0, out
    t, tr = pd.read_csv(corr), pd.read_csv(d / "truth.csv")
    for a in ("x", "y"):
        e0 = t[a] - tr[f"{a}_true"]
        e1 = t[f"{a}_corr"] - tr[f"{a}_true"]
        assert np.std(e1) < 0.1 * np.std(e0)


def test_calibrate_plot_and_points(sweep_files, tmp_path):
    pytest.importorskip("matplotlib")
    png, pts = tmp_path / "s.png", tmp_path / "pts.csv"
    code, out = run(
        [
            "calibrate",
            str(sweep_files / "sweep.csv"),
            *STEP_ARGS,
            "-o",
            str(tmp_path / "c.json"),
            "--plot",
            str(png),
            "--points",
            str(pts),
            "-q",
        ]
    )
    assert code == 0, out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {"phase_x", "scurve_x", "model_x", "sem_x"} <= set(pd.read_csv(pts).columns)


def test_plot_without_matplotlib(sweep_files, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    code, out = run(
        [
            "calibrate",
            str(sweep_files / "sweep.csv"),
            *STEP_ARGS,
            "-o",
            str(tmp_path / "c.json"),
            "--plot",
            str(tmp_path / "s.png"),
            "-q",
        ]
    )
    assert code == 2
    assert _lines(out) == [
        "Error: --plot: needs matplotlib: pip install 'spotcli[plot]' (or pip install matplotlib)"
    ]


def test_apply_other_method_needs_force(sweep_files, tmp_path):
    d = sweep_files
    cal = tmp_path / "cal.json"
    run(
        [
            "calibrate",
            str(d / "sweep.csv"),
            "--positions",
            str(d / "positions.csv"),
            "-o",
            str(cal),
            "-q",
        ]
    )
    other = tmp_path / "gf.csv"
    pd.read_csv(d / "sweep.csv").assign(method="gf").to_csv(other, index=False)
    code, out = run(["apply", str(other), "-c", str(cal), "-o", str(tmp_path / "o.csv")])
    assert code == 2
    assert _lines(out) == [
        f"Error: {other}: calibration was made for method 'cg' but the table has method 'gf'; "
        "recalibrate, or use --force to apply anyway"
    ]
    code, out = run(["apply", str(other), "-c", str(cal), "--force", "-o", str(tmp_path / "o.csv")])
    assert code == 0 and "warning: applied a calibration for 'cg' to method gf" in out


def test_apply_bad_calibration_file(sweep_files, tmp_path):
    p = tmp_path / "x.json"
    p.write_text("[1, 2]")
    code, out = run(["apply", str(sweep_files / "sweep.csv"), "-c", str(p)])
    assert code == 2
    assert _lines(out) == [
        f'Error: {p}: not a spotcli calibration (missing "format": "spotcli-calibration")'
    ]


def _calib(d, *extra):
    return run(["calibrate", str(d / "sweep.csv"), *extra, "-o", str(d / "tmp.json"), "-q"])


def test_calibrate_bad_input(sweep_files, tmp_path):
    d = sweep_files
    # sweep CSV does not match the frames
    short = tmp_path / "pos.csv"
    pd.read_csv(d / "positions.csv").head(50).to_csv(short, index=False)
    code, out = _calib(d, "--positions", str(short))
    assert code == 2
    assert _lines(out) == [
        f"Error: {short}: 42 of 92 frames of the centroid CSV have no commanded position "
        "(e.g. frame 50, 51, 52); the sweep does not match the frames"
    ]
    code, out = _calib(d, "--step", str(STEP), "--frames-per-position", "5")
    assert code == 2 and "not a whole number of positions of --frames-per-position 5" in out
    # no or two forms of commanded positions: usage errors
    code, out = _calib(d)
    assert code == 2 and "give the commanded positions once" in out
    code, out = _calib(d, "--step", "0.1", "--positions", str(d / "positions.csv"))
    assert code == 2 and "(got --positions, --step)" in out
    code, out = _calib(d, "--angles", str(d / "angles.csv"))
    assert code == 2 and "Error: --angles: needs --focal-length-mm and --pixel-size" in out


def test_calibrate_too_few_positions_and_coverage(sweep_files, tmp_path):
    t = pd.read_csv(sweep_files / "sweep.csv")
    few = tmp_path / "few.csv"
    t.head(10).to_csv(few, index=False)  # 5 positions, 0.33 px
    code, out = run(
        [
            "calibrate",
            str(few),
            *STEP_ARGS,
            "-o",
            str(tmp_path / "c.json"),
        ]
    )
    assert code == 2
    assert _lines(out) == [
        f"Error: {few}: too few positions to fit order 3 (3 harmonic + 2 affine parameters): "
        "need at least 6 positions, got 5"
    ]
    code, out = run(
        [
            "calibrate",
            str(few),
            *STEP_ARGS,
            "--order",
            "1",
            "-o",
            str(tmp_path / "c.json"),
        ]
    )
    assert code == 2
    (line,) = _lines(out)
    assert "phase coverage incomplete: the positions never cross a pixel boundary" in line
    assert "x moves 0.2" in line and "|" in line


def test_calibrate_mixed_methods(sweep_files, tmp_path):
    t = pd.read_csv(sweep_files / "sweep.csv")
    mixed = tmp_path / "mixed.csv"
    pd.concat([t, t.assign(method="gf")]).to_csv(mixed, index=False)
    args = STEP_ARGS
    code, out = run(["calibrate", str(mixed), *args, "-o", str(tmp_path / "c.json")])
    assert code == 2
    assert _lines(out) == [
        f"Error: {mixed}: contains several methods (cg, gf); pick one with --method"
    ]
    code, out = run(
        ["calibrate", str(mixed), *args, "--methods", "cg,gf", "-o", str(tmp_path / "c.json")]
    )
    assert code == 2 and "must contain {method}" in out
    code, out = run(
        [
            "calibrate",
            str(mixed),
            *args,
            "--methods",
            "cg,gf",
            "-q",
            "-o",
            str(tmp_path / "c_{method}.json"),
        ]
    )
    assert code == 0, out
    assert (tmp_path / "c_cg.json").exists() and (tmp_path / "c_gf.json").exists()


def test_every_lab_option_is_documented():
    """docs/lab.md names every option of the three commands (detection options
    are documented with 'spotcli centroid')."""
    from pathlib import Path

    import click

    from spotcli.cli.options import detection_options

    doc = (Path(__file__).parents[1] / "docs" / "lab.md").read_text(encoding="utf-8")

    @detection_options
    def probe(**kw):
        pass

    shared = {o for p in probe.__click_params__ for o in p.opts} | {"--format", "--verbose"}
    for name in ("repeatability", "calibrate", "apply"):
        assert f"spotcli {name}" in doc
        for p in cli.commands[name].params:
            if isinstance(p, click.Option):
                for o in p.opts:
                    if o.startswith("--") and o not in shared:
                        assert o in doc, f"{name} {o} is not in docs/lab.md"


def test_csv_without_method_column_named_after_file(static_files, tmp_path):
    p = tmp_path / "other_tool.csv"
    pd.read_csv(static_files / "cg.csv")[["frame", "x", "y"]].to_csv(p, index=False)
    out = tmp_path / "t.csv"
    code, text = run(["repeatability", str(p), "-o", str(out), "-q"])
    assert code == 0, text
    assert set(pd.read_csv(out)["method"]) == {"other_tool"}


def test_repeatability_reads_parquet_and_fits_tables(static_files, tmp_path):
    """A centroid table in any --format is a table, not frames (a FITS binary table too)."""
    from spotcli.io.tables import write_table

    t = pd.read_csv(static_files / "cg.csv")
    ref = None
    for ext in ("parquet", "fits", "ecsv"):
        p = tmp_path / f"cg.{ext}"
        write_table(t, p)
        out = tmp_path / f"tracks_{ext}.csv"
        code, text = run(["repeatability", str(p), "-o", str(out), "-q"])
        assert code == 0, text
        s = pd.read_csv(out)
        assert len(s) == 3
        if ref is None:
            ref = s
        assert np.allclose(s["std_x"], ref["std_x"]) and np.allclose(s["x_mean"], ref["x_mean"])
