"""Re-create the derived (cropped) files in tests/data from ../shared/data/real.

Run from the repository root: ``python tests/data/derive.py [REAL_DATA_DIR]``.
Pixel values are copied unchanged; only the crops and containers are ours.
Crop origins are (x0, y0) = (column, row) of the crop's pixel (0, 0) in the original.
"""

import os
import shutil
import sys

import cv2
import numpy as np
import tifffile

REAL = sys.argv[1] if len(sys.argv) > 1 else os.path.join("..", "shared", "data", "real")
OUT = os.path.dirname(os.path.abspath(__file__))

#: name -> (source, x0, y0, width, height)
CROPS = {
    "trackpy/stuck_crop.tif": ("trackpy/stuck.tif", 320, 80, 96, 96),
    "laserbeamsize/TEM00_140mm_crop.pgm": ("laserbeamsize/TEM00_140mm.pgm", 620, 330, 160, 128),
    "laserbeamsize/t-hene_crop.pgm": ("laserbeamsize/t-hene.pgm", 551, 392, 201, 201),
    "cedar-detect/test_5mp_g100_e100ms_crop.bmp": (
        "cedar-detect/test_5mp_g100_e100ms.bmp",
        640,
        320,
        128,
        128,
    ),
}
COPIES = [
    "sep/image.fits",
    "sep/image.cat",
    "trackpy/T76S3F00001.png",
    "trackpy/expected_locate_frame1.csv",
    "trackpy/expected_link_crop.csv",
    "trackpy-examples/bulk_water_000.png",
    "laserbeamsize/reference_results.csv",
]
#: whole frames re-encoded losslessly as PNG (pixels unchanged)
REENCODED = {
    "laserbeamsize/astigmatic_beam_profile.png": "laserbeamsize/astigmatic_beam_profile.tif",
}


def main() -> None:
    for name in COPIES:
        os.makedirs(os.path.dirname(os.path.join(OUT, name)), exist_ok=True)
        shutil.copyfile(os.path.join(REAL, name), os.path.join(OUT, name))
    for name, (src, x0, y0, w, h) in CROPS.items():
        dst = os.path.join(OUT, name)
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        if src.endswith(".tif"):
            with tifffile.TiffFile(os.path.join(REAL, src)) as tif:
                stack = tif.asarray()[:, y0 : y0 + h, x0 : x0 + w]
                labels = tif.imagej_metadata["Labels"]
            stack = np.ascontiguousarray(stack)
            tifffile.imwrite(dst, stack, imagej=True, metadata={"axes": "TYX", "Labels": labels})
        else:
            img = cv2.imread(os.path.join(REAL, src), cv2.IMREAD_UNCHANGED)
            crop = np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w])
            if not cv2.imwrite(dst, crop):
                raise SystemExit(f"could not write {dst}")
        print(name, os.path.getsize(dst))
    for name, src in REENCODED.items():
        dst = os.path.join(OUT, name)
        if not cv2.imwrite(dst, tifffile.imread(os.path.join(REAL, src))):
            raise SystemExit(f"could not write {dst}")
        print(name, os.path.getsize(dst))


if __name__ == "__main__":
    main()
