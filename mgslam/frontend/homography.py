"""Where points of one image lie in another after a large motion: an ORB feature homography.

Relocalization aligns a keyframe's patches into a lost frame; a quick rotation moves them by
hundreds of pixels, beyond the reach of Lucas-Kanade from their own positions. Under a rotation
the image motion is a homography (approximately so when the camera also translates a little),
so ORB matches and a RANSAC homography give starting points that the alignment refines.
"""

from __future__ import annotations

import cv2
import numpy as np

ORB_FEATURES = 1000
MIN_MATCHES = 15  # RANSAC inliers below which the homography is not trusted
RANSAC_PX = 5.0


def homography_guess(source: np.ndarray, target: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (N, 2) of grey image ``source`` moved into grey image ``target`` by the ORB
    homography between the two; the points themselves where no homography is found."""
    orb = cv2.ORB_create(ORB_FEATURES)
    kp_s, des_s = orb.detectAndCompute(source, None)
    kp_t, des_t = orb.detectAndCompute(target, None)
    if des_s is None or des_t is None or len(kp_s) < MIN_MATCHES or len(kp_t) < MIN_MATCHES:
        return points
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des_s, des_t)
    if len(matches) < MIN_MATCHES:
        return points
    src = np.float32([kp_s[m.queryIdx].pt for m in matches])
    dst = np.float32([kp_t[m.trainIdx].pt for m in matches])
    h, inliers = cv2.findHomography(src, dst, cv2.RANSAC, RANSAC_PX)
    if h is None or inliers is None or int(inliers.sum()) < MIN_MATCHES:
        return points
    moved = cv2.perspectiveTransform(np.asarray(points, np.float64).reshape(-1, 1, 2), h)
    return moved.reshape(-1, 2)
