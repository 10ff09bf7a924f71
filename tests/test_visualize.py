"""Visualisations: the ground-truth boxes drawn under the predictions lie on the objects of a rendered
frame (real PNG and label files), and mempose-run --vis draws them into its PNGs."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from mempose.data.frames import read_nocs_frame
from mempose.runtime.cli import main as run_main
from mempose.runtime.visualize import GROUND_TRUTH_COLOUR, box_corners, draw_ground_truth, project


def stems(root):
    return sorted(p.relative_to(root).as_posix()[: -len("_color.png")] for p in root.rglob("*_color.png"))


@pytest.fixture(scope="module")
def frame(rendered_frames):
    return read_nocs_frame(rendered_frames, stems(rendered_frames)[0])


def test_ground_truth_boxes_cover_their_objects_masks(frame):
    """The 2-D hull of each projected metric box (scale x NOCS size, R, t) holds its object's mask:
    a wrong convention (size without scale, R transposed) would leave much of the mask outside."""
    gt, intr = frame.gt, frame.intrinsics
    k = (intr.fx, intr.fy, intr.cx, intr.cy)
    assert len(gt["instance_ids"]) >= 3
    for index, instance_id in enumerate(gt["instance_ids"]):
        mask = frame.instance_mask == instance_id
        if mask.sum() < 200:  # hardly visible: too few pixels to judge
            continue
        size = float(gt["scales"][index]) * np.asarray(gt["sizes"][index], dtype=np.float64)
        corners = project(box_corners(np.asarray(gt["rotations"][index], np.float64),
                                      np.asarray(gt["translations"][index], np.float64), size), *k)
        hull = np.zeros(mask.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(np.round(corners).astype(np.int32)), 1)
        inside = (hull.astype(bool) & mask).sum() / mask.sum()
        assert inside > 0.97, (instance_id, inside)
        wrong = project(box_corners(np.asarray(gt["rotations"][index], np.float64),
                                    np.asarray(gt["translations"][index], np.float64), 0.5 * size), *k)
        small = np.zeros(mask.shape, np.uint8)
        cv2.fillConvexPoly(small, cv2.convexHull(np.round(wrong).astype(np.int32)), 1)
        assert (small.astype(bool) & mask).sum() / mask.sum() < inside  # the test can tell a wrong size


def test_draw_ground_truth_draws_every_object_and_skips_a_frame_without_labels(frame):
    image = np.zeros_like(frame.rgb)
    intr = frame.intrinsics
    drawn = draw_ground_truth(image, frame.gt, (intr.fx, intr.fy, intr.cx, intr.cy))
    assert drawn == len(frame.gt["instance_ids"])
    assert (image == GROUND_TRUTH_COLOUR).all(axis=-1).sum() > 100 * drawn
    assert draw_ground_truth(np.zeros_like(frame.rgb), {"instance_ids": [1]}, (500.0, 500.0, 320.0, 240.0)) == 0


def test_run_vis_png_has_the_ground_truth_and_the_predictions(tiny_model_dir, rendered_frames, tmp_path):
    out = tmp_path / "out"
    assert run_main(["--images", str(rendered_frames), "--model", str(tiny_model_dir), "--out", str(out),
                     "--vis", "--no-progress", "--threads", "1"]) == 0
    first = stems(rendered_frames)[0]
    vis = cv2.imread(str(out / "vis" / (first.replace("/", "__") + ".png")))
    color = cv2.imread(str(rendered_frames / (first + "_color.png")))
    assert vis is not None and vis.shape == color.shape
    white = (vis == GROUND_TRUTH_COLOUR).all(axis=-1) & ~(color == GROUND_TRUTH_COLOUR).all(axis=-1)
    assert white.sum() > 500  # the thin white boxes and the legend
    assert ((vis != color).any(axis=-1) & ~white).sum() > 2000  # and the predictions' coloured boxes
