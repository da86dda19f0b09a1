"""One test per defect class of the outside reliability test (issue 9): the exact
one-line message and the exit code, through click's CliRunner."""

from __future__ import annotations

import io
import json
import os

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from spotcli.cli import cli
from spotcli.io import write_frames

EXAMPLE = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "examples", "stars"))
FRAME = os.path.join(EXAMPLE, "frame_00000.fits")  # 128x128, 15 stars


def invoke(*args, **kw):
    return CliRunner().invoke(cli, [str(a) for a in args], **kw)


def _error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.output
    return lines[0]


def _good(path, seed=0, x=20.3, y=25.6):
    from spotcli.batch import Camera
    from spotcli.simulate import expose, render_frame

    rng = np.random.default_rng(seed)
    img = expose(render_frame((48, 48), [x], [y], 1.1, 1.1, 2e4, 40.0), Camera(), rng)
    write_frames(path, img.astype(np.uint16))


# ------------------------------------------------------ absurd values, memory


@pytest.mark.parametrize(
    "args, message",
    [
        (["--threshold", "nan"], "--threshold: must be a finite number, got nan"),
        (["--threshold-adu", "nan"], "--threshold-adu: must be a finite number, got nan"),
        (["--gain", "nan"], "--gain: must be a finite number, got nan"),
        (["--saturation", "nan"], "--saturation: must be a finite number, got nan"),
        (["--read-noise", "inf"], "--read-noise: must be a finite number, got inf"),
        (
            ["--min-area", "50", "--max-area", "10"],
            "--min-area: 50 is larger than the maximum area 10",
        ),
        (["--deblend-cont", "2"], "--deblend-cont: must be in [0, 1], got 2"),
        (["--window", "100001"], "--window: cutout side 100001 does not fit the 128x128 frame"),
        (
            ["--background", "mesh", "--back-size", "100000"],
            "--back-size: mesh box 100000 px is larger than the 128x128 frame"
            " (use a smaller box or --background global)",
        ),
        (["--margin", "100"], "--margin: 100 px on each side does not fit the 128x128 frame"),
        (["--jobs", "0"], "--jobs: must be >= 1, got 0"),
        (["--frame-rate", "-1"], "--frame-rate: must be > 0, got -1"),
    ],
)
def test_absurd_settings_are_refused_before_the_run(tmp_path, args, message):
    out = tmp_path / "o.csv"
    r = invoke("centroid", FRAME, *args, "-o", out)
    assert r.exit_code == 2
    assert _error_line(r) == f"Error: {message}"
    assert not out.exists()


def test_no_spot_found_is_one_warning_exit_0_header_only(tmp_path):
    out = tmp_path / "o.csv"
    r = invoke("centroid", FRAME, "--threshold", "1e308", "-o", out, "-q")
    assert r.exit_code == 0
    assert r.stderr.strip().splitlines() == [
        "warning: no spots found in 1 frame (--threshold 1e+308 sigma; lower it, "
        "check --min-area 5, or --invert for dark spots)"
    ]
    t = pd.read_csv(out)
    assert t.empty and {"frame", "x", "y", "flag"} <= set(t.columns)


# ------------------------------------------------------------------ exit codes


def test_failed_spots_are_data_exit_0(monkeypatch):
    """FAILED spots no longer make the run exit 1 (they are flagged and counted)."""
    from spotcli import pipeline

    def fake(inputs, method, params, **kw):
        return pipeline.RunResult(table=None, frames=1, spots=3, failed=3)

    monkeypatch.setattr(pipeline, "execute", fake)
    r = invoke("centroid", FRAME, "-q")
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize(
    "args",
    [
        ["centroid", "nope.fits"],
        ["detect", "nope.fits"],
        ["apply", "nope.csv", "-c", "nope.json"],
        ["calibrate", "nope.csv", "--step", "0.1", "--frames-per-position", "2", "-o", "c.json"],
        ["repeatability", "nope.csv"],
    ],
)
def test_missing_input_is_exit_2_from_every_command(args, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = invoke(*args)
    assert r.exit_code == 2
    line = _error_line(r)
    assert line.startswith("Error: nope.") and "no such file" in line


def test_missing_calibration_and_positions_files_are_exit_2(tmp_path):
    t = tmp_path / "t.csv"
    pd.DataFrame({"frame": [0, 1], "x": [1.0, 2.0], "y": [1.0, 1.0]}).to_csv(t, index=False)
    r = invoke("apply", t, "-c", tmp_path / "none.json")
    assert r.exit_code == 2
    assert _error_line(r) == f"Error: {tmp_path / 'none.json'}: no such file or directory"
    r = invoke("calibrate", t, "--positions", tmp_path / "p.csv", "-o", tmp_path / "c.json")
    assert r.exit_code == 2
    assert _error_line(r) == f"Error: {tmp_path / 'p.csv'}: no such file"


def test_empty_folder_is_exit_2_from_repeatability_too(tmp_path):
    r = invoke("repeatability", tmp_path)
    assert r.exit_code == 2
    assert _error_line(r).startswith(f"Error: {tmp_path}: no image files")


@pytest.mark.parametrize(
    "exc, line",
    [
        (KeyboardInterrupt(), "Error: interrupted"),
        ("interrupted", "Error: o.partial.csv: interrupted; rows of 3 frames kept"),
    ],
)
def test_interrupt_is_one_line_exit_130(monkeypatch, exc, line):
    from spotcli import pipeline
    from spotcli.errors import Interrupted

    if exc == "interrupted":
        exc = Interrupted("o.partial.csv", "interrupted; rows of 3 frames kept")

    def fake(*a, **kw):
        raise exc

    monkeypatch.setattr(pipeline, "execute", fake)
    r = invoke("centroid", FRAME, "-q")
    assert r.exit_code == 130
    assert _error_line(r) == line


def test_closed_stdout_pipe_ends_quietly_with_0(monkeypatch):
    from spotcli import pipeline

    def fake(*a, **kw):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(pipeline, "execute", fake)
    r = invoke("centroid", FRAME, "-o", "-")
    assert r.exit_code == 0 and r.stderr == ""


def test_internal_error_is_one_line_exit_3(monkeypatch):
    from spotcli import pipeline

    def fake(*a, **kw):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(pipeline, "execute", fake)
    r = invoke("centroid", FRAME, "-q")
    assert r.exit_code == 3
    assert _error_line(r) == (
        "Error: internal error: RuntimeError: boom second line "
        "(a bug: rerun with SPOTCLI_DEBUG=1 and report the traceback)"
    )


# -------------------------------------------------------------------- messages


def test_repeatability_bad_csv_names_the_file(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("frame,x,y\n0,1.5,2\n1,abc,2\n")
    r = invoke("repeatability", p)
    assert r.exit_code == 2
    assert _error_line(r) == f"Error: {p}: column 'x' is not numeric (data row 2: 'abc')"


def test_repeatability_over_a_folder_names_every_skipped_file(tmp_path):
    for i in range(4):
        _good(tmp_path / f"f{i}.fits", i)
    (tmp_path / "f4.fits").write_bytes(b"SIMPLE  = T")
    (tmp_path / "f5.tif").write_bytes(b"II*\x00garbage")
    r = invoke("repeatability", tmp_path, "-m", "cg", "-q")
    assert r.exit_code == 1, r.output
    skipped = sorted(ln.split(":")[0] for ln in r.stderr.splitlines() if ln.startswith("skipped"))
    assert skipped == [f"skipped {tmp_path / 'f4.fits'}", f"skipped {tmp_path / 'f5.tif'}"]


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--spots", "1000", "--size", "16x16"],
            "--size: cannot place spots in a 16x16 frame: spots stay 8 px from the border,"
            " so the frame must be at least 17x17",
        ),
        (
            ["--spots", "1000", "--size", "64x64"],
            "--spots: could not place 1000 spots 15 px apart in a 64x64 frame",
        ),
    ],
)
def test_simulate_says_why_spots_do_not_fit(tmp_path, args, message):
    r = invoke("simulate", tmp_path / "s", *args)
    assert r.exit_code == 2
    assert _error_line(r).startswith(f"Error: {message}")


@pytest.mark.parametrize(
    "toml, problem",
    [
        ("[camera]\ngain = nan\n", "[camera] gain: must be a finite number, got nan"),
        (
            "[centroid]\nwindow = 4\n",
            "[centroid] window: expects an odd integer >= 3 or 'auto', got '4'",
        ),
        ("[centroid]\nthreshold = 'x'\n", "[centroid] threshold: 'x' is not a valid float."),
        ("[centroid]\nmethod = 'nope'\n", "[centroid] method: 'nope' is not one of"),
        ("[detect]\nmin_area = 0\n", "[detect] min_area: must be >= 1, got 0"),
    ],
)
def test_bad_config_value_names_file_and_option(tmp_path, toml, problem):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    r = invoke("--config", cfg, "detect" if "[detect]" in toml else "centroid", FRAME)
    assert r.exit_code == 2
    assert _error_line(r).startswith(f"Error: {cfg}: {problem}")


# ----------------------------------------------------------------- consistency


def test_apply_writes_nan_the_same_to_stdout_and_to_a_file(tmp_path):
    from spotcli.calibrate.sim import simulate_table, sweep_truth

    f, _, x, y = sweep_truth((20.13, 30.41), (1.0, 0.0), 1 / 15, 30, 2)
    t, _ = simulate_table("cg", x, y, f, sigma=0.3, background=0.0, shot_noise=False)
    t.loc[3, "x"] = np.nan
    src = tmp_path / "sweep.csv"
    t.to_csv(src, index=False)
    cal = tmp_path / "cal.json"
    args = ["--step", str(1 / 15), "--frames-per-position", "2", "-o", cal, "-q"]
    assert invoke("calibrate", src, *args).exit_code == 0
    out = tmp_path / "o.csv"
    assert invoke("apply", src, "-c", cal, "-o", out).exit_code == 0
    r = invoke("apply", src, "-c", cal, "-o", "-")
    assert r.exit_code == 0
    assert r.stdout == out.read_text()
    assert ",nan," in r.stdout


def test_config_is_accepted_after_the_subcommand(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[camera]\ngain = 2.5\n")
    out = tmp_path / "r.csv"
    for args in (
        ["centroid", FRAME, "--config", cfg, "-o", out, "-q"],
        ["centroid", FRAME, f"--config={cfg}", "-o", out, "-q"],
    ):
        r = invoke(*args)
        assert r.exit_code == 0, r.output
        meta = json.loads((tmp_path / "r.meta.json").read_text())
        assert meta["settings"]["gain"] == 2.5 and meta["config"] == str(cfg)


def test_tables_are_plain_full_text_when_stderr_is_not_a_terminal():
    from spotcli.report import print_table

    buf = io.StringIO()
    long = "not calibrated because the axis did not move by 0.5 px"
    print_table(buf, "title", ["axis", "state"], [["x", long], ["y", "ok"]])
    text = buf.getvalue()
    assert long in text and "…" not in text
    assert text.splitlines() == [
        "title",
        "axis                                                   state",
        "   x  not calibrated because the axis did not move by 0.5 px",
        "   y                                                      ok",
    ]


def test_summary_shows_the_camera_model_and_says_when_it_is_the_default(tmp_path):
    r = invoke("centroid", FRAME, "-o", tmp_path / "a.csv")
    assert r.exit_code == 0
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("camera")]
    assert line.split(None, 1)[1] == (
        "gain 1 e-/ADU, read noise 0 e-, offset 0 ADU "
        "(default; give --gain/--read-noise/--offset: mle, --crlb, snr, err use it)"
    )
    r = invoke("centroid", FRAME, "-o", tmp_path / "b.csv", "--gain", "2", "--read-noise", "3")
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("camera")]
    assert line.split(None, 1)[1] == "gain 2 e-/ADU, read noise 3 e-, offset 0 ADU"


def test_verbose_prints_diagnostics(tmp_path):
    r = invoke("centroid", FRAME, "-o", tmp_path / "a.csv", "-q", "-v")
    assert r.exit_code == 0
    debug = [ln for ln in r.stderr.splitlines() if ln.startswith("debug:")]
    assert debug[0].startswith("debug: settings hdu=None, invert=False")
    assert any(ln.startswith("debug: frame 0 (") and "15 spots" in ln for ln in debug)
    r = invoke("centroid", FRAME, "-o", tmp_path / "b.csv", "-q")
    assert not [ln for ln in r.stderr.splitlines() if ln.startswith("debug:")]


def test_pixel_size_is_the_one_name_and_pixel_um_a_hidden_alias(tmp_path):
    help_text = invoke("calibrate", "--help").stdout
    assert "--pixel-size" in help_text and "--pixel-um" not in help_text
    t = tmp_path / "t.csv"
    pd.DataFrame({"frame": [0], "x": [1.0], "y": [1.0]}).to_csv(t, index=False)
    a = tmp_path / "a.csv"
    pd.DataFrame({"frame": [0], "angle_x": [0.0]}).to_csv(a, index=False)
    for flag in ("--pixel-size", "--pixel-um"):
        r = invoke("calibrate", t, "--angles", a, "--focal-length-mm", "25", flag, "nan", "-o", "c")
        assert r.exit_code == 2
        assert _error_line(r) == "Error: --pixel-size: must be a finite number, got nan"


def test_tune_frames_and_its_old_name(monkeypatch):
    from spotcli import pipeline

    seen = []

    def fake(inputs, method, params, **kw):
        seen.append(kw["tune_inputs"])
        return pipeline.RunResult(table=None)

    monkeypatch.setattr(pipeline, "execute", fake)
    for flag in ("--tune-frames", "--calibration-frames"):
        assert invoke("centroid", FRAME, "-m", "tc", flag, FRAME, "-q").exit_code == 0
    assert seen == [[FRAME], [FRAME]]
    assert "--calibration-frames" not in invoke("centroid", "--help").stdout
