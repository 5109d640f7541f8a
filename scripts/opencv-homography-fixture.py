#!/usr/bin/env python3
"""Writes runtime/testdata/opencv-find-homography.csv: matches under evd-adam's ground-truth
homography (a strong perspective) with 0.5 px of Gaussian noise, the homography that
cv2.findHomography(src, dst, cv2.RANSAC, 3.0) fits to them (OpenCV 4.5.5, of LoFTR's time:
RANSAC, then a DLT and 10 Levenberg-Marquardt steps on the RANSAC inliers) and its inlier
mask: the oracle of geometry::find_homography's refit on those inliers. Needs
opencv-python-headless==4.5.5.64 and numpy<2 (pip). Usage:
scripts/opencv-homography-fixture.py > runtime/testdata/opencv-find-homography.csv
"""
import sys
import cv2
import numpy as np

H = np.array([[-0.475719, 0.28239, -808.118], [-0.0337691, -2.62434, -12.0121], [0.000234167, 8.96558e-05, -2.96958]])
rng = np.random.default_rng(27)
n = 300
# Points as float32, the precision OpenCV converts them to, so that both sides read the same values.
src = (rng.random((n, 2)) * [600.0, 450.0]).astype(np.float32)
p = np.c_[src.astype(np.float64), np.ones(n)] @ H.T
dst = (p[:, :2] / p[:, 2:] + rng.normal(0.0, 0.5, (n, 2))).astype(np.float32)
h, mask = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
out = sys.stdout
out.write(f"# cv2.findHomography(src, dst, cv2.RANSAC, 3.0), OpenCV {cv2.__version__}: {int(mask.sum())} of {n} inliers; then x0,y0,x1,y1,inlier\n")
out.write("h," + ",".join(f"{v:.17g}" for v in h.ravel()) + "\n")
for s, d, m in zip(src, dst, mask.ravel()):
    out.write(f"{s[0]:.9g},{s[1]:.9g},{d[0]:.9g},{d[1]:.9g},{int(m)}\n")
