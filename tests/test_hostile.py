"""Hostile inputs from the QA corpus: each is refused or skipped with one exact
line and the documented exit code (errors.py), nothing half-written."""

import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from spotcli.cli import cli


def run(args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.stderr.strip()


def spot_image(n=48, sky=20.0, amp=200.0, sigma=1.5):
    yy, xx = np.mgrid[:n, :n]
    img = sky + amp * np.exp(-((xx - 20.3) ** 2 + (yy - 25.7) ** 2) / (2 * sigma**2))
    return img.clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    import cv2

    d = tmp_path_factory.mktemp("img")
    img = spot_image()
    cv2.imwrite(str(d / "ok.png"), img)
    cv2.imwrite(str(d / "ok.jpg"), img)
    for ext in ("png", "jpg"):
        b = (d / f"ok.{ext}").read_bytes()
        (d / f"trunc.{ext}").write_bytes(b[: len(b) // 2])
    return d


# --- 3: truncated PNG / JPEG are skipped, before libpng/libjpeg decode them ---


@pytest.mark.parametrize(
    ("ext", "problem"),
    [
        ("jpg", "truncated JPEG file (no end-of-image marker in its {n} bytes)"),
        ("png", "truncated PNG file (no IEND chunk in its {n} bytes)"),
    ],
)
def test_truncated_image_skipped(images, tmp_path, ext, problem):
    bad = images / f"trunc.{ext}"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "spotcli",
            "centroid",
            "-q",
            "--jobs",
            "1",
            images / f"ok.{ext}",
            bad,
            "-o",
            tmp_path / "o.csv",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 1
    want = f"skipped {bad}: " + problem.format(n=bad.stat().st_size)
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("note: ")]  # jit notes
    assert lines == [want]  # no libjpeg "Premature end" line
    assert (tmp_path / "o.csv").exists()


def test_jpeg_structure_variants():
    """Progressive, restart-interval and trailing-byte JPEGs are complete; every cut is not."""
    import cv2

    from spotcli.io.formats.opencv import _jpeg_problem

    img = (np.random.default_rng(1).random((64, 80)) * 255).astype(np.uint8)
    for params in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], [cv2.IMWRITE_JPEG_RST_INTERVAL, 2]):
        b = cv2.imencode(".jpg", img, params)[1].tobytes()
        assert _jpeg_problem(b) is None
        assert _jpeg_problem(b + b"trailing") is None
        for k in (20, len(b) // 3, len(b) - 2, len(b) - 1):
            assert _jpeg_problem(b[:k]) == (
                f"truncated JPEG file (no end-of-image marker in its {k} bytes)"
            )
    b = bytearray(cv2.imencode(".jpg", img)[1].tobytes())
    at = len(b) // 2
    b[at : at + 2] = b"\xff\x10"  # a reserved marker code inside the scan: corrupt, not cut
    assert (
        _jpeg_problem(bytes(b))
        == f"corrupt JPEG data (invalid marker 0xFF10 at byte {at} of {len(b)})"
    )


# --- 8: method parameters that size allocations are bounded before the run ---


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    from astropy.io import fits

    p = tmp_path_factory.mktemp("frame") / "f.fits"
    fits.writeto(p, spot_image().astype(np.float32))
    return p


@pytest.mark.parametrize(
    ("method", "param", "line"),
    [
        ("fcg", "size=99999", "Error: --param size: must be in [1, 31], got 99999"),
        ("tc", "N=1000000", "Error: --param N: must be in [1, 1000], got 1000000"),
        ("tc", "search=1e9", "Error: --param search: must be in [0, 64], got 1e9"),
        ("gf", "quad=99", "Error: --param quad: must be in [1, 16], got 99"),
        (
            "tc",
            "N=1000",
            "Error: --param search: N=1000 with search=1 px gives 2001x2001 shifts on a 7x7"
            " spot image, more than 64 MiB of templates; lower N or search",
        ),
    ],
)
def test_allocation_params_refused(frame, tmp_path, method, param, line):
    out = tmp_path / "o.csv"
    extra = ["-p", "sigma=1"] if method == "tc" else []
    code, err = run(["centroid", "-q", frame, "-m", method, "-p", param, *extra, "-o", out])
    assert (code, err) == (2, line)
    assert not out.exists()


def test_tc_bank_bound_matches_allocation():
    """The refused grid is the one whose (S², shifts) bank exceeds BANK_MAX elements."""
    from spotcli.centroid import template
    from spotcli.errors import ParameterError

    template._check_bank(7, 20, 1.0)  # default: 41² shifts x 49 px
    k = template.shift_grid(7, 300, 1.0).size
    assert 49 * k * k > template.BANK_MAX
    with pytest.raises(ParameterError):
        template._check_bank(7, 300, 1.0)


# --- 9-11: simulate refuses non-finite numbers and huge frames; a full disk is one line ---

SIM = ["--size", "32x32", "--frames", "2", "--spots", "1", "--min-sep", "1"]


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (["--sigma", "nan"], "Error: --sigma: must be a finite number, got nan"),
        (["--sky", "nan"], "Error: --sky: must be a finite number, got nan"),
        (["--theta", "nan"], "Error: --theta: must be a finite number, got nan"),
        (["--peak", "nan"], "Error: --peak: must be a finite number, got nan"),
        (["--flux", "inf"], "Error: --flux: must be a finite number, got inf"),
        (["--start", "nan", "nan"], "Error: --start: must be a finite number, got nan"),
        (["--offset", "nan"], "Error: --offset: must be a finite number, got nan"),
        (["--read-noise", "inf"], "Error: --read-noise: must be a finite number, got inf"),
        (["--step-x", "nan"], "Error: --step-x: must be a finite number, got nan"),
        (["--flux", "1e300"], "Error: --flux: must be in [0, 1e+15], got 1e+300"),
        (["--frames", "1000000000"], "Error: --frames: must be in [1, 1e+06], got 1000000000"),
        (
            ["--frames", "100000", "--spots", "10000"],
            "Error: --frames: 100000 frames x 10000 spots is more than the 1e+08 truth rows"
            " simulate keeps in memory",
        ),
        (
            ["--size", "100000x100000"],
            "Error: --size: 100000x100000 is 1e+10 pixels per frame, more than the 67108864"
            " (8192x8192) that simulate renders in memory",
        ),
        (
            ["--size", "8000x8000", "--frames", "10", "--cube"],
            "Error: --size: 10 frames of 8000x8000 make a 6.4e+08-pixel cube, more than the"
            " 268435456 that fit in memory; write one file per frame (no --cube)",
        ),
    ],
)
def test_simulate_refuses(tmp_path, args, line):
    out = tmp_path / "sim"
    code, err = run(["simulate", out, *SIM, *args])
    assert (code, err) == (2, line)
    assert not out.exists()


def test_simulate_library_checks(tmp_path):
    from spotcli.errors import ParameterError
    from spotcli.simulate import simulate_sequence

    with pytest.raises(ParameterError, match=r"^sigma_x: must be a finite number, got nan$"):
        simulate_sequence(tmp_path / "s", frames=1, sigma_x=float("nan"))
    with pytest.raises(ParameterError, match=r"^background: must be a finite number"):
        simulate_sequence(tmp_path / "s", frames=1, background=float("inf"))
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(
    "exc",
    [
        OSError(28, "No space left on device"),
        OSError("Not enough space on disk: requested 131072, available 0."),  # astropy's
    ],
)
def test_simulate_full_disk(tmp_path, monkeypatch, exc):
    import spotcli.io

    def full(*a, **k):
        raise exc

    monkeypatch.setattr(spotcli.io, "write_frames", full)
    out = tmp_path / "sim"
    code, err = run(["simulate", out, *SIM])
    assert (code, err) == (2, f"Error: {out / 'frame_00000.fits'}: no space left on device")


# --- 12-14: lab commands check --plot, positions columns and --step first ---

STEP = 1 / 15


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    import pandas as pd

    from spotcli.calibrate.sim import simulate_table, sweep_truth

    d = tmp_path_factory.mktemp("lab")
    f, c, x, y = sweep_truth((20.13, 30.41), (1.0, 0.0), STEP, 46, 2)
    t, _ = simulate_table("cg", x, y, f, sigma=0.3, background=0.0, shot_noise=False)
    t.to_csv(d / "sweep.csv", index=False)
    pos = f // 2
    pd.DataFrame({"frame": f, "position": pos, "y_cmd": np.full(f.size, 30.0)}).to_csv(
        d / "pos_nox.csv", index=False
    )
    pd.DataFrame({"frame": f, "position": pos, "x_cmd": 20 + pos * STEP}).to_csv(
        d / "pos_x.csv", index=False
    )
    n = 12
    s, _ = simulate_table(
        "cg",
        np.tile([10.3, 40.8], n),
        np.tile([20.6, 60.4], n),
        np.repeat(np.arange(n), 2),
        np.tile(np.arange(2), n),
        sigma=0.8,
        flux=3e4,
        seed=1,
    )
    s.to_csv(d / "static.csv", index=False)
    return d


def test_repeatability_plot_checked_first(lab, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run(
        ["repeatability", "-q", lab / "static.csv", "--plot", "nodir/p.png", "-o", "r.csv"]
    )
    assert (code, err) == (2, "Error: --plot: nodir/p.png: folder nodir does not exist")
    assert not (tmp_path / "r.csv").exists()
    code, err = run(["repeatability", "-q", lab / "static.csv", "--plot", "p.xyz", "-o", "r.csv"])
    assert code == 2 and err.startswith(
        "Error: --plot: p.xyz: cannot save .xyz plots (use one of: "
    )
    assert not (tmp_path / "r.csv").exists()


def test_calibrate_plot_checked_first(lab, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["calibrate", "-q", lab / "sweep.csv", "--positions", lab / "pos_x.csv", "-o", "c.json"]
    code, err = run([*args, "--plot", "nodir/s.png"])
    assert (code, err) == (2, "Error: --plot: nodir/s.png: folder nodir does not exist")
    assert not (tmp_path / "c.json").exists()
    assert run(args)[0] == 0  # the same sweep with x_cmd alone (1-D) calibrates


def test_calibrate_positions_missing_x(lab, tmp_path):
    pos = lab / "pos_nox.csv"
    code, err = run(
        ["calibrate", "-q", lab / "sweep.csv", "--positions", pos, "-o", tmp_path / "c.json"]
    )
    assert (code, err) == (
        2,
        f"Error: {pos}: missing column x_cmd (y_cmd alone never changes: 30 in every row;"
        " found: frame, position, y_cmd)",
    )
    assert not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("step", ["nan", "inf"])
def test_calibrate_step_finite(lab, tmp_path, step):
    out = tmp_path / "c.json"
    code, err = run(
        [
            "calibrate",
            "-q",
            lab / "sweep.csv",
            "--step",
            step,
            "--frames-per-position",
            "2",
            "-o",
            out,
        ]
    )
    assert (code, err) == (2, f"Error: --step: must be a finite number, got {step}")
    assert not out.exists()


# --- 15-16: watch refuses bad timings and non-CSV outputs before it starts ---


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (["-o", "w.csv", "--poll", "nan"], "Error: --poll: must be a finite number, got nan"),
        (["-o", "w.csv", "--settle", "nan"], "Error: --settle: must be a finite number, got nan"),
        (
            ["-o", "w.parquet"],
            "Error: w.parquet: watch appends CSV only (this name means parquet); write to a"
            " .csv and convert the table afterwards",
        ),
        (
            ["-o", "w.fits"],
            "Error: w.fits: watch appends CSV only (this name means fits); write to a"
            " .csv and convert the table afterwards",
        ),
        (
            ["-o", "w.csv.gz"],
            "Error: w.csv.gz: watch appends CSV only (this name means gzip); write to a"
            " .csv and convert the table afterwards",
        ),
    ],
)
def test_watch_refuses_before_start(tmp_path, monkeypatch, args, line):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "in").mkdir()
    r = CliRunner().invoke(cli, ["watch", "in", *args], catch_exceptions=False)
    assert (r.exit_code, r.stderr.strip()) == (2, line)  # not even the "watching" line
    assert list(tmp_path.iterdir()) == [tmp_path / "in"]


def test_watch_output_folder_checked_first(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "in").mkdir()
    r = CliRunner().invoke(cli, ["watch", "in", "-o", "nodir/w.csv"], catch_exceptions=False)
    want = f"Error: nodir/w.csv: cannot write: folder {tmp_path / 'nodir'} does not exist"
    assert (r.exit_code, r.stderr.strip()) == (2, want)


def test_watch_library_checks(tmp_path):
    from spotcli.errors import ParameterError
    from spotcli.watch import watch

    for kw, msg in (
        ({"poll": float("inf")}, "poll: must be a finite number, got inf"),
        ({"poll": 0.0}, "poll: must be > 0 seconds, got 0.0"),
        ({"settle": -1.0}, "settle: must be >= 0 seconds, got -1.0"),
    ):
        with pytest.raises(ParameterError) as e:
            watch(tmp_path, tmp_path / "w.csv", stop=lambda: True, **kw)
        assert str(e.value) == msg


@pytest.mark.parametrize(
    ("args", "flag", "value"),
    [
        (["--positions", "pos_x.csv", "--null-p", "nan"], "--null-p", "nan"),
        (["--positions", "pos_x.csv", "--radius", "nan"], "--radius", "nan"),
        (
            ["--angles", "pos_x.csv", "--focal-length-mm", "nan", "--pixel-size", "5.3"],
            "--focal-length-mm",
            "nan",
        ),
    ],
)
def test_lab_float_flags_finite(lab, tmp_path, monkeypatch, args, flag, value):
    """click's FloatRange lets NaN through; every float flag of the lab commands refuses it."""
    monkeypatch.chdir(lab)
    out = tmp_path / "c.json"
    code, err = run(["calibrate", "-q", "sweep.csv", *args, "-o", out])
    assert (code, err) == (2, f"Error: {flag}: must be a finite number, got {value}")
    assert not out.exists()
    code, err = run(
        ["repeatability", "-q", "static.csv", "--radius", "inf", "-o", tmp_path / "r.csv"]
    )
    assert (code, err) == (2, "Error: --radius: must be a finite number, got inf")


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (
            ["--positions", "pos_x.csv", "--settle", "1000"],
            "Error: --settle: 1000 drops every frame (a position has at most 2 frames)",
        ),
        (
            ["--step", str(STEP), "--frames-per-position", "2", "--settle", "2"],
            "Error: --settle: 2 drops every frame (a position has 2 frames)",
        ),
    ],
)
def test_calibrate_settle_drops_everything(lab, tmp_path, monkeypatch, args, line):
    monkeypatch.chdir(lab)
    out = tmp_path / "c.json"
    assert run(["calibrate", "-q", "sweep.csv", *args, "-o", out]) == (2, line)
    assert not out.exists()


def test_lab_outputs_checked_first(lab, tmp_path, monkeypatch):
    """A second output into a missing folder fails before the first is written."""
    monkeypatch.chdir(tmp_path)
    missing = tmp_path / "nodir"
    code, err = run(
        [
            "calibrate",
            "-q",
            lab / "sweep.csv",
            "--positions",
            lab / "pos_x.csv",
            "-o",
            "c.json",
            "--points",
            "nodir/p.csv",
        ]
    )
    assert (code, err) == (2, f"Error: nodir/p.csv: cannot write: folder {missing} does not exist")
    code, err = run(
        ["repeatability", "-q", lab / "static.csv", "-o", "r.csv", "--compare", "nodir/x.csv"]
    )
    assert (code, err) == (2, f"Error: nodir/x.csv: cannot write: folder {missing} does not exist")
    assert list(tmp_path.iterdir()) == []
