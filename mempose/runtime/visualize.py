"""Draw 9-DoF poses on a frame: the 3D box (12 edges) and the object axes, projected with the intrinsics.

Predictions are drawn thick in their category's colour with a label; where the frame has labels, the
ground truth is drawn under them, thin and white with thin axes, so that a wrong yaw shows as two
sets of axes pointing apart.
"""
from __future__ import annotations

import cv2
import numpy as np

# Box corner signs in the order used for the edges below.
CORNER_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * 0.5
BOX_EDGES = ((0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7))
# BGR colours per category index; axes x red, y green, z blue.
CATEGORY_COLOURS = ((255, 170, 0), (0, 200, 255), (255, 0, 200), (0, 255, 120), (180, 120, 255), (80, 80, 255))
AXIS_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0))
GROUND_TRUTH_COLOUR = (255, 255, 255)


def project(points_cam: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(K, 3) camera-frame points (z forward) -> (K, 2) pixel coordinates (u = column, v = row)."""
    z = np.clip(points_cam[:, 2], 1e-6, None)
    return np.stack([points_cam[:, 0] * fx / z + cx, points_cam[:, 1] * fy / z + cy], axis=1)


def box_corners(rotation: np.ndarray, translation: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of the metric box ``size`` posed by (R, t), camera frame."""
    return (CORNER_SIGNS * size) @ rotation.T + translation


def draw_pose(image_bgr: np.ndarray, rotation: np.ndarray, translation: np.ndarray, size: np.ndarray,
              intrinsics: tuple[float, float, float, float], colour=(0, 255, 0), label: str | None = None,
              thickness: int = 2, antialiased: bool = True) -> None:
    """Draw in place: box edges in ``colour``, axes (half the box extents) x red, y green, z blue."""
    line_type = cv2.LINE_AA if antialiased else cv2.LINE_8
    fx, fy, cx, cy = intrinsics
    corners = project(box_corners(rotation, translation, size), fx, fy, cx, cy)
    pts = np.round(corners).astype(np.int32)
    for a, b in BOX_EDGES:
        cv2.line(image_bgr, tuple(int(v) for v in pts[a]), tuple(int(v) for v in pts[b]), colour, thickness,
                 line_type)
    axis_ends = translation + (rotation * (0.5 * np.asarray(size))).T  # rows: end of x, y, z axes
    origin_end = project(np.vstack([translation[None], axis_ends]), fx, fy, cx, cy)
    origin = tuple(int(v) for v in np.round(origin_end[0]))
    for axis in range(3):
        end = tuple(int(v) for v in np.round(origin_end[axis + 1]))
        cv2.arrowedLine(image_bgr, origin, end, AXIS_COLOURS[axis], thickness, line_type, tipLength=0.15)
    if label:
        top = pts[np.argmin(pts[:, 1])]
        cv2.putText(image_bgr, label, (int(top[0]), max(12, int(top[1]) - 6)), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    colour, 1, cv2.LINE_AA)


def draw_ground_truth(image_bgr: np.ndarray, gt: dict, intrinsics: tuple[float, float, float, float]) -> int:
    """Draw in place every labelled object of a frame (its NOCS-style ``gt`` dict: ``rotations`` (K, 3, 3)
    without scale, ``translations`` (K, 3) m, ``scales`` (K,), ``sizes`` (K, 3) NOCS extents, so the
    metric box is scale x size), thin and white, and a legend; returns how many were drawn."""
    if not all(key in gt for key in ("rotations", "translations", "scales", "sizes")):
        return 0
    rotations = np.asarray(gt["rotations"], dtype=np.float64).reshape(-1, 3, 3)
    translations = np.asarray(gt["translations"], dtype=np.float64).reshape(-1, 3)
    scales = np.asarray(gt["scales"], dtype=np.float64).reshape(-1)
    sizes = np.asarray(gt["sizes"], dtype=np.float64).reshape(-1, 3)
    drawn = 0
    for rotation, translation, scale, size in zip(rotations, translations, scales, sizes):
        if translation[2] <= 0 or not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            continue  # behind the camera or unlabelled: nothing to project
        # 1-pixel lines without anti-aliasing: crisp under the thick predictions, exactly white
        draw_pose(image_bgr, rotation, translation, scale * size, intrinsics, GROUND_TRUTH_COLOUR, thickness=1,
                  antialiased=False)
        drawn += 1
    if drawn:
        cv2.putText(image_bgr, "white: ground truth", (8, image_bgr.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    GROUND_TRUTH_COLOUR, 1, cv2.LINE_8)
    return drawn
