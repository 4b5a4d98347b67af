#!/usr/bin/env python3
"""OpenCV StereoSGBM reference for depthfill's matcher, and the figures both are judged by.

usage: stereo_reference.py DATASET_DIR [--ours DISP.pfm] [--sgbm-out DISP.pfm] [--json]
                           [--time N]

DATASET_DIR holds a KITTI-style frame (left.png, right.png, gt_disp.png = disparity x 256,
0 = no truth) or a Middlebury scene (im0.png, im1.png, disp0.pfm, inf = no truth).
Both images are read as grey levels. SGBM settings: blockSize 5, P1 = 8*25, P2 = 32*25, 128 disparities, uniqueness 10,
speckle window 100 / range 2, 3-way mode. D1: |d - truth| > 3 px and > 5 % of truth, an
invalid (0) pixel counting as wrong, over the pixels with truth. Density: valid share of
those pixels. MAE: over the pixels with truth that the matcher measured.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def read_pfm(path):
    with open(path, "rb") as f:
        kind = f.readline().strip()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    chans = 3 if kind == b"PF" else 1
    return np.flipud(data.reshape(h, w, chans)[:, :, 0]).astype(np.float32)


def write_pfm(path, d):
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1.0\n" % (d.shape[1], d.shape[0]))
        f.write(np.flipud(d).astype("<f4").tobytes())


def load(dir_):
    d = Path(dir_)
    if (d / "gt_disp.png").exists():
        left, right = d / "left.png", d / "right.png"
        gt = cv2.imread(str(d / "gt_disp.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    else:
        left, right = d / "im0.png", d / "im1.png"
        gt = read_pfm(d / "disp0.pfm")
        gt[~np.isfinite(gt)] = 0.0
    grey = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (left, right)]
    return grey[0], grey[1], gt


def sgbm(left, right):
    m = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5, P1=8 * 25,
                              P2=32 * 25, uniquenessRatio=10, speckleWindowSize=100,
                              speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d = m.compute(left, right).astype(np.float32) / 16.0
    d[d <= 0] = 0.0
    return d


def figures(d, gt):
    has = gt > 0
    valid = d > 0
    err = np.abs(d - gt)
    bad = has & (~valid | ((err > 3.0) & (err > 0.05 * gt)))
    meas = has & valid
    return {
        "d1": float(bad.sum() / has.sum()),
        "density": float(meas.sum() / has.sum()),
        "mae_px": float(err[meas].mean()) if meas.any() else None,
        "truth_pixels": int(has.sum()),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--ours")
    ap.add_argument("--sgbm-out")
    ap.add_argument("--time", type=int, default=0, help="time SGBM over N runs (2 threads)")
    a = ap.parse_args()
    left, right, gt = load(a.dir)
    cv2.setNumThreads(2)
    d = sgbm(left, right)
    out = {"dataset": Path(a.dir).name, "opencv": cv2.__version__, "sgbm": figures(d, gt)}
    if a.time:
        ts = []
        for _ in range(a.time):
            t = time.perf_counter()
            sgbm(left, right)
            ts.append(time.perf_counter() - t)
        out["sgbm"]["seconds_median"] = float(np.median(ts))
    if a.sgbm_out:
        write_pfm(a.sgbm_out, d)
    if a.ours:
        ours = read_pfm(a.ours)
        ours[~np.isfinite(ours)] = 0.0
        out["ours"] = figures(ours, gt)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
