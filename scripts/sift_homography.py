#!/usr/bin/env python3
"""OpenCV SIFT + ratio test (0.8) + RANSAC (3 px) on the homography set: per pair the share
of putative matches within 5 px of the ground truth and the mean corner error, then
AUC@3/5/10 of the corner errors. An independent check of the pairs' ground truth and the
issue's SIFT baseline; not part of the product.
    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install numpy opencv-python-headless
    /tmp/venv/bin/python scripts/sift_homography.py ../shared/data/homography
"""
import glob
import os
import sys

import cv2
import numpy as np


def corner_error(h, h_gt, w, hh):
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, hh - 1, 1], [0, hh - 1, 1]], float).T
    a, b = h_gt @ c, h @ c
    return np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).mean()


def auc(errors, t):
    e = np.r_[0.0, np.sort(errors)]
    r = np.r_[0.0, np.arange(1, len(errors) + 1) / len(errors)]
    i = np.searchsorted(e, t)
    return np.trapezoid(np.r_[r[:i], r[i - 1]], np.r_[e[:i], t]) / t


root = sys.argv[1]
sift = cv2.SIFT_create(8000)
errors = []
for d in sorted(os.listdir(root)):
    p = os.path.join(root, d)
    a = cv2.imread(sorted(glob.glob(p + "/1.*"))[0], cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(sorted(glob.glob(p + "/2.*"))[0], cv2.IMREAD_GRAYSCALE)
    h_gt = np.loadtxt(p + "/H_1_2")
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.8 * n.distance]
    pa = np.float32([ka[g.queryIdx].pt for g in good])
    pb = np.float32([kb[g.trainIdx].pt for g in good])
    q = np.c_[pa, np.ones(len(pa))] @ h_gt.T
    near = (np.linalg.norm(q[:, :2] / q[:, 2:] - pb, axis=1) < 5).mean() if len(pa) else 0.0
    h = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)[0] if len(pa) >= 4 else None
    err = corner_error(h, h_gt, a.shape[1], a.shape[0]) if h is not None else np.inf
    errors.append(err)
    print(f"{d:<20} {len(pa):5d} putative, {near:.2f} within 5 px of the truth, corner error {err:.1f} px")
print("AUC@3/5/10", " ".join(f"{auc(np.array(errors), t):.3f}" for t in (3, 5, 10)))
