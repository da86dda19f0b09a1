"""The command line through click's CliRunner: exact messages and exit codes."""

import io
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from spotcli.cli import cli
from spotcli.io import write_frames
from spotcli.settings import BY_NAME

EXAMPLE = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "examples", "stars"))


@pytest.fixture
def runner():
    return CliRunner()


def invoke(runner, *args):
    return runner.invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_centroid_example_writes_csv_and_sidecar(runner, tmp_path):
    out = tmp_path / "r.csv"
    r = invoke(runner, "centroid", EXAMPLE, "-m", "cg", "-o", out, "-q")
    assert r.exit_code == 0, r.output
    t = pd.read_csv(out)
    truth = pd.read_csv(os.path.join(EXAMPLE, "truth.csv"))
    assert len(t) == len(truth) == 75
    meta = json.loads((tmp_path / "r.meta.json").read_text())
    assert meta["method"] == "cg" and meta["frames"] == 5
    assert meta["settings"]["threshold"] == BY_NAME["threshold"].default
    assert not list(tmp_path.glob("*.tmp*"))  # atomic write left no temp file


def test_stdout_output_is_the_csv(runner):
    r = invoke(runner, "centroid", os.path.join(EXAMPLE, "frame_00000.fits"), "-o", "-", "-q")
    assert r.exit_code == 0
    t = pd.read_csv(io.StringIO(r.stdout))
    assert len(t) == 15 and t.method.eq("cg").all()


@pytest.mark.parametrize(
    "args, code, message",
    [
        (["centroid", "nope.fits"], 2, "Error: nope.fits: no such file or directory"),
        (
            ["centroid", EXAMPLE, "-m", "foo"],
            2,
            "Error: --method: 'foo' is not one of",
        ),
        (
            ["centroid", EXAMPLE, "-m", "cgt", "-p", "q=1"],
            2,
            "Error: --param q: method 'cgt' has no such parameter (parameters: threshold, k)",
        ),
        (
            ["centroid", EXAMPLE, "-m", "cgt", "-p", "k=abc"],
            2,
            "Error: --param k: expects a number, got 'abc'",
        ),
        (
            ["centroid", EXAMPLE, "-p", "novalue"],
            2,
            "Error: --param: expects KEY=VALUE, got 'novalue'",
        ),
        (
            ["centroid", EXAMPLE, "--window", "4"],
            2,
            "Error: --window: expects an odd integer >= 3 or 'auto', got '4'",
        ),
        (["centroid", EXAMPLE, "--threshold", "-1"], 2, "Error: --threshold: must be > 0, got -1"),
        (["centroid"], 2, "Error: INPUTS: missing argument"),
        (["calibrate", "s.csv", "--step", "1"], 2, "Error: --output: missing option"),
        (
            ["centroid", EXAMPLE, "--thresh", "3"],
            2,
            "Error: --thresh: no such option (did you mean --deblend-nthresh, --threshold,"
            " --threshold-adu?)",
        ),
        (
            ["simulate", "x", "--size", "12by4"],
            2,
            "Error: --size: expected WIDTHxHEIGHT, got '12by4'",
        ),
    ],
)
def test_usage_errors_are_one_line(runner, args, code, message):
    r = runner.invoke(cli, args)
    assert r.exit_code == code
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), r.stderr
    assert "Traceback" not in r.output


def test_empty_folder(runner, tmp_path):
    r = invoke(runner, "centroid", tmp_path)
    assert r.exit_code == 2
    assert r.stderr.strip().startswith(f"Error: {tmp_path}: no image files (")


def _good(path, seed=0):
    from spotcli.batch import Camera
    from spotcli.simulate import expose, render_frame

    rng = np.random.default_rng(seed)
    img = expose(render_frame((48, 48), [20.3], [25.6], 1.1, 1.1, 2e4, 40.0), Camera(), rng)
    write_frames(path, img.astype(np.uint16))


def test_one_corrupt_file_in_a_folder_is_skipped_and_named(runner, tmp_path):
    for i in range(1, 6):
        _good(tmp_path / f"f{i}.fits", i)
    data = (tmp_path / "f3.fits").read_bytes()
    (tmp_path / "f3.fits").write_bytes(data[: len(data) // 2])
    (tmp_path / "f10.tif").write_bytes(b"II*\x00garbage")
    out = tmp_path / "out.csv"
    r = invoke(runner, "centroid", tmp_path, "-o", out)
    assert r.exit_code == 1
    t = pd.read_csv(out)
    assert sorted(os.path.basename(f) for f in t.file) == [
        "f1.fits",
        "f2.fits",
        "f4.fits",
        "f5.fits",
    ]
    assert np.allclose(t.x, 20.3, atol=0.1) and np.allclose(t.y, 25.6, atol=0.1)
    skipped = [ln for ln in r.stderr.splitlines() if ln.startswith("skipped /")]
    assert len(skipped) == 2
    assert skipped[0].startswith(f"skipped {tmp_path / 'f3.fits'}: truncated FITS file")
    assert skipped[1].startswith(f"skipped {tmp_path / 'f10.tif'}:")
    meta = json.loads((tmp_path / "out.meta.json").read_text())
    assert {os.path.basename(s["file"]) for s in meta["skipped"]} == {"f3.fits", "f10.tif"}


def test_only_bad_input_exits_1_with_empty_table(runner, tmp_path):
    (tmp_path / "a.fits").write_bytes(b"SIMPLE  = T")
    out = tmp_path / "o.csv"
    r = invoke(runner, "centroid", tmp_path / "a.fits", "-o", out, "-q")
    assert r.exit_code == 1
    assert r.stderr.startswith(f"skipped {tmp_path / 'a.fits'}:")
    assert pd.read_csv(out).empty


def test_config_file_sets_defaults_and_flags_override(runner, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[camera]\ngain = 2.5\nread_noise = 4\n[centroid]\nwindow = 7\nmethod = "cgt"\n')
    out = tmp_path / "r.csv"
    r = invoke(runner, "--config", cfg, "centroid", EXAMPLE, "-o", out, "-q", "--window", "9")
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "r.meta.json").read_text())
    assert meta["settings"]["gain"] == 2.5 and meta["settings"]["read_noise"] == 4
    assert meta["settings"]["window"] == 9 and meta["method"] == "cgt"
    assert meta["config"] == str(cfg)


def test_config_typos_are_errors(runner, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[camera]\ngian = 2.5\n")
    r = runner.invoke(cli, ["--config", str(cfg), "centroid", EXAMPLE])
    assert r.exit_code == 2
    assert (
        r.stderr.strip()
        == f"Error: {cfg}: unknown key 'gian' in [camera] (known: gain, read_noise, offset, saturation, pixel_size)"
    )


def test_spotcli_toml_in_working_folder_is_used(runner, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "spotcli.toml").write_text("[centroid]\nthreshold = 7.5\n")
    r = invoke(runner, "centroid", os.path.abspath(EXAMPLE), "-o", "r.csv", "-q")
    assert r.exit_code == 0
    assert json.loads((tmp_path / "r.meta.json").read_text())["settings"]["threshold"] == 7.5


def test_methods_lists_every_registered_method(runner):
    from spotcli.centroid import methods

    r = invoke(runner, "methods", "--format", "markdown")
    assert r.exit_code == 0
    names = {ln.split("|")[1].strip() for ln in r.stdout.splitlines()[2:]}
    assert names == set(methods())


def test_every_command_has_help_and_is_in_the_readme(runner):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    for name, cmd in cli.commands.items():
        assert cmd.help, name
        assert f"spotcli {name}" in readme, f"README does not document 'spotcli {name}'"
        assert invoke(runner, name, "--help").exit_code == 0


def test_simulate_then_centroid_round_trip(runner, tmp_path):
    sim = tmp_path / "sim"
    r = invoke(
        runner,
        "simulate",
        sim,
        "--frames",
        "3",
        "--spots",
        "5",
        "--size",
        "96x64",
        "--format",
        "tiff",
        "--cube",
        "--seed",
        "3",
    )
    assert r.exit_code == 0
    assert sorted(p.name for p in sim.iterdir()) == ["frames.tif", "truth.csv"]
    out = tmp_path / "r.csv"
    assert invoke(runner, "centroid", sim, "-o", out, "-q").exit_code == 0
    t, truth = pd.read_csv(out), pd.read_csv(sim / "truth.csv")
    assert len(t) == 15 and sorted(t.frame_in_file.unique()) == [0, 1, 2]
    for f in range(3):
        a = t[t.frame == f].sort_values("x")
        b = truth[truth.frame == f].sort_values("x_true")
        assert np.allclose(a.x.values, b.x_true.values, atol=0.1)


def test_simulated_sweep_writes_positions(runner, tmp_path):
    sim = tmp_path / "sw"
    r = invoke(
        runner,
        "simulate",
        sim,
        "--frames",
        "6",
        "--spots",
        "1",
        "--size",
        "32x32",
        "--step-x",
        "0.25",
        "--frames-per-position",
        "2",
        "--start",
        "10",
        "12",
    )
    assert r.exit_code == 0
    pos = pd.read_csv(sim / "positions.csv")
    assert pos.position.tolist() == [0, 0, 1, 1, 2, 2]
    assert np.allclose(pos.x_cmd, [10, 10, 10.25, 10.25, 10.5, 10.5]) and np.allclose(pos.y_cmd, 12)
    truth = pd.read_csv(sim / "truth.csv")
    assert np.allclose(truth.x_true, pos.x_cmd)


class _FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_only_on_a_terminal_and_not_when_quiet():
    from spotcli.report import Reporter

    with Reporter(stream=io.StringIO()).progress() as tick:
        assert tick is None  # not a terminal
    with Reporter(quiet=True, stream=_FakeTTY()).progress() as tick:
        assert tick is None
    stream = _FakeTTY()
    with Reporter(stream=stream).progress() as tick:
        assert callable(tick)
        tick(3, 10)


def test_detect_command_writes_peak_pixels(runner, tmp_path):
    out = tmp_path / "d.csv"
    r = invoke(runner, "detect", EXAMPLE, "-o", out, "-q")
    assert r.exit_code == 0
    t = pd.read_csv(out)
    truth = pd.read_csv(os.path.join(EXAMPLE, "truth.csv"))
    assert len(t) == len(truth) and (t.method == "detect").all()
    assert np.all(t.x == np.round(t.x)) and {"bbox_w", "bbox_h"} <= set(t.columns)


def test_calibration_for_another_method_is_refused_before_the_run(runner, tmp_path):
    cal = tmp_path / "cal.json"
    axes = {"x": {"harmonic": {"sin": [0.0]}}}
    cal.write_text(json.dumps({"format": "spotcli-calibration", "method": "gf", "axes": axes}))
    r = runner.invoke(
        cli,
        ["centroid", EXAMPLE, "-m", "cg", "--calibration", str(cal), "-o", str(tmp_path / "o.csv")],
    )
    assert r.exit_code == 2
    assert r.stderr.strip() == (
        f"Error: {cal}: calibration was made for method 'gf', not 'cg'; recalibrate, or use --force to apply anyway"
    )
    assert not (tmp_path / "o.csv").exists()

    r = runner.invoke(cli, ["centroid", EXAMPLE, "--calibration", str(tmp_path / "none.json")])
    assert r.exit_code == 2
    assert r.stderr.strip() == f"Error: {tmp_path / 'none.json'}: no such file or directory"


@pytest.mark.parametrize(
    "method, param, message",
    [
        ("gf", "sigma=0", "--param sigma: must be > 0, got 0"),
        ("eiwa", "beta=-1", "--param beta: must be >= 0, got -1"),
        ("tc", "sigma=-1", "--param sigma: must be > 0, got -1"),
        ("iwcog", "sigma=0", "--param sigma: must be > 0, got 0"),
        ("iwcog", "sigma=nan", "--param sigma: must be a finite number, got nan"),
        ("fcg", "size=4", "--param size: must be odd, got 4"),
        ("wlc", "passes=5", "--param passes: must be one of 2, 3, got '5'"),
    ],
)
def test_nonsense_parameter_values_are_usage_errors_before_the_run(
    runner, tmp_path, method, param, message
):
    r = runner.invoke(
        cli, ["centroid", EXAMPLE, "-m", method, "-p", param, "-o", str(tmp_path / "o.csv")]
    )
    assert r.exit_code == 2
    assert r.stderr.strip() == f"Error: {message}"
    assert not (tmp_path / "o.csv").exists()
