#!/usr/bin/env python3
"""Golden CLAHE outputs from OpenCV (`cv2.createCLAHE(2.0, (8, 8)).apply`) for the test in
src/preprocess.rs. The inputs are an integer pattern recomputed in Rust, so only the outputs
are stored: tests/golden/clahe_{H}x{W}.u8 (raw bytes, row-major).

Usage: .venv/bin/python policy-plugins/usvla/reference/make_clahe_golden.py (opencv-python-headless)
"""

import pathlib

import cv2
import numpy as np

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "golden"


def pattern(h, w):
    y, x = np.mgrid[0:h, 0:w].astype(np.int64)
    return (((x * x + 3 * y * y + x * y) // 37 + (x ^ y) % 23) % 256).astype(np.uint8)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))
    for h, w in [(224, 224), (100, 130)]:
        out = clahe.apply(pattern(h, w))
        (OUT / f"clahe_{h}x{w}.u8").write_bytes(out.tobytes())
        print(f"cv2 {cv2.__version__}: clahe_{h}x{w}.u8, mean {out.mean():.3f}")


if __name__ == "__main__":
    main()
