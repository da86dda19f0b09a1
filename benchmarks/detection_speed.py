"""Detection speed by step (issue 10): one 1024² uint16 frame with 400 σ 1.2 px spots
(``bench_pipeline.make_frames``), default settings, one core, against SEP
(Background + extract) in the same process.

    python benchmarks/detection_speed.py [--rounds N]

Steps are timed separately with the inputs detect_frame gives them; every figure is
the median over rounds of the mean over the frames, and rounds interleave spotcli and
SEP so that a loaded machine slows both alike. Writes
``results/detection_speed.{md,csv}``. Run it from another checkout (``PYTHONPATH``)
for a before/after comparison: it only uses functions that existed before issue 10.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
# the process set-up of the command line (one thread per library, a reusing malloc),
# so that in-process figures, SEP's included, run as the CLI's workers do
from spotcli import runtime  # noqa: E402

runtime.configure()

import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_pipeline import make_frames, sep_frame, spotcli_frame  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def steps():
    """name -> function(frame) for each detection step, with its inputs prepared."""
    from spotcli.detect import detect_frame
    from spotcli.detect.background import estimate_background
    from spotcli.detect.badpix import find_bad_pixels
    from spotcli.detect.components import detect
    from spotcli.detect.cutouts import cut_batches
    from spotcli.settings import Settings

    s = Settings()
    cam = s.camera()
    prep = {}

    def bg(f, mode):
        return estimate_background(f, None, mode, s.back_size, s.back_filter)

    def det(f, **kw):
        b = prep[id(f)]
        return detect(f, b, None, s.threshold, None, **kw)

    def cut(f):
        b = prep[id(f)]
        d = prep[(id(f), "det")]
        return cut_batches(f, d, b, None, s.window, s.margin, 65535.0, cam)

    def prepare(frames):
        for f in frames:
            prep[id(f)] = bg(f, "auto")
            prep[(id(f), "det")] = det(f)

    return prepare, {
        "global background": lambda f: bg(f, "global"),
        "auto background": lambda f: bg(f, "auto"),
        "hot pixels": lambda f: find_bad_pixels(
            f, prep[id(f)].level, prep[id(f)].rms, None, s.hot_sigma, cam.gain
        ),
        "threshold + components (no filter, no deblending)": lambda f: det(
            f, smooth=False, deblend=False
        ),
        "threshold + components + 3×3 filter": lambda f: det(f, deblend=False),
        "threshold + components + filter + deblending": lambda f: det(f),
        "cutouts": cut,
        "detect_frame (all of the above)": lambda f: detect_frame(f, None, s, 65535.0),
        "detect + cg (pipeline.process_frame)": lambda f: spotcli_frame(f),
        "SEP Background + extract": sep_frame,
    }


def main(argv):
    rounds = int(argv[argv.index("--rounds") + 1]) if "--rounds" in argv else 7
    frames16 = make_frames(4)
    frames = [f.astype(np.float64) for f in frames16]
    prepare, fns = steps()
    prepare(frames)
    for fn in fns.values():  # warm-up (numba compile / cache load, imports)
        fn(frames[0])
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            src = frames16 if k.startswith("SEP") else frames
            t = time.perf_counter()
            for f in src:
                fn(f)
            times[k].append((time.perf_counter() - t) / len(src))
    med = {k: float(np.median(v)) for k, v in times.items()}
    sep_t = med["SEP Background + extract"]
    import pandas as pd

    df = pd.DataFrame(
        [
            {"step": k, "ms": 1e3 * v, "frames_per_s": 1 / v, "x_SEP": sep_t / v}
            for k, v in med.items()
        ]
    )
    import spotcli

    title = f"### detection speed by step (1024², 400 spots, one core; {spotcli.__file__})"
    text = title + "\n\n" + df.to_markdown(index=False, floatfmt=".3g") + "\n"
    print(text)
    if "--no-save" not in argv:
        os.makedirs(RESULTS, exist_ok=True)
        with open(os.path.join(RESULTS, "detection_speed.md"), "w") as fh:
            fh.write(text.replace(os.path.dirname(spotcli.__file__), "spotcli"))
        df.to_csv(os.path.join(RESULTS, "detection_speed.csv"), index=False)


if __name__ == "__main__":
    main(sys.argv[1:])
