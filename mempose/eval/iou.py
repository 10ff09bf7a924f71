"""3D box IoU of the NOCS evaluation, in two variants.

Conventions
-----------
* ``rts``: (..., 4, 4) similarity transforms object -> camera for column vectors,
  ``p_cam = rts[:3, :3] @ p_obj + rts[:3, 3]``, with the 3x3 block ``s * R`` (scale folded into the
  rotation) and the last row ``[0, 0, 0, 1]``. Camera frame OpenCV (x right, y down, z forward),
  metres.
* ``scales``: (..., 3) box extents (x, y, z) in the object frame. The metric box is ``s * scales``;
  how the size is split between ``s`` and ``scales`` does not matter.
* Corners: 8 per box, in the fixed sign order :data:`CORNER_SIGNS`. Corner ``k`` of one box is paired
  with corner ``k`` of the other (same sign pattern in the respective object frames), which the
  original variant depends on.
* Symmetric search: the *first* box (the prediction) is right-multiplied by a rotation about its
  own object y axis by ``2 pi i / num_rotations``, ``i = 0 .. num_rotations - 1`` (``i = 0`` is the
  unrotated pose), and the largest IoU is kept. The second box (the GT) is never rotated.

Variants (:data:`IOU_VARIANTS`)
-------------------------------
``"original"``
    The reference evaluator (NOCS, SPD, DPDN, AG-Pose). After mapping the corners to the camera, it
    takes the min and max over the **three coordinates of each corner** rather than over the eight
    corners of each coordinate. Each box thus becomes an 8-dimensional interval box (dimension ``k``
    = ``[min(x_k, y_k, z_k), max(x_k, y_k, z_k)]`` of corner ``k``), and the IoU is the ratio of
    8-D volumes. It depends on the absolute position and on the corner labelling, and is positive
    for most disjoint pairs. Kept only so that numbers compare with published tables.
``"corrected"``
    Min and max over the eight corners per coordinate: the ordinary IoU of the two camera-frame
    axis-aligned bounding boxes (CATRE). Still not an oriented-box IoU.

All arithmetic is float64. Pairwise results are stored as float32, as the reference does before
it compares them with thresholds.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CORNER_SIGNS",
    "IOU_VARIANTS",
    "NUM_SYMMETRY_ROTATIONS",
    "box_corners_nocs_order",
    "interval_box_iou",
    "interval_boxes",
    "iou_3d",
    "pairwise_iou_3d",
    "y_rotations",
]

IOU_VARIANTS = ("original", "corrected")

#: Number of rotations about y tried for symmetric classes (18 degree steps).
NUM_SYMMETRY_ROTATIONS = 20

#: (8, 3) sign pattern of the box corners, in the reference's order. Only the pairing matters, but
#: keeping the order keeps the float products in the same sequence.
CORNER_SIGNS = np.array(
    [
        [+1.0, +1.0, +1.0],
        [+1.0, +1.0, -1.0],
        [-1.0, +1.0, +1.0],
        [-1.0, +1.0, -1.0],
        [+1.0, -1.0, +1.0],
        [+1.0, -1.0, -1.0],
        [-1.0, -1.0, +1.0],
        [-1.0, -1.0, -1.0],
    ]
)


def _check_variant(variant: str) -> str:
    if variant not in IOU_VARIANTS:
        raise ValueError(f"unknown IoU variant {variant!r}; expected one of {IOU_VARIANTS}")
    return variant


def box_corners_nocs_order(rts: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Camera-frame corners of boxes ``(+-sx/2, +-sy/2, +-sz/2)`` mapped by ``rts``, in the NOCS
    evaluator's corner order (:data:`CORNER_SIGNS`; ``runtime.visualize`` draws boxes from (R, t, size)).

    Args:
        rts: (..., 4, 4) object -> camera transforms (column vectors).
        scales: (..., 3) box extents in the object frame; broadcast against ``rts``.

    Returns:
        (..., 8, 3) float64 corners, row ``k`` has the sign pattern ``CORNER_SIGNS[k]``.
    """
    rts = np.asarray(rts, dtype=np.float64)
    scales = np.asarray(scales, dtype=np.float64)
    local = CORNER_SIGNS * (scales[..., None, :] / 2.0)  # (..., 8, 3)
    homogeneous = np.concatenate([local, np.ones(local.shape[:-1] + (1,))], axis=-1)  # (..., 8, 4)
    # Row-vector form of rts @ [p; 1] for every corner at once.
    mapped = homogeneous @ np.swapaxes(rts, -1, -2)  # (..., 8, 4)
    return mapped[..., :3] / mapped[..., 3:]


def interval_boxes(corners: np.ndarray, variant: str = "original") -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper ends of the interval box the chosen IoU variant builds from corners.

    Args:
        corners: (..., 8, 3) camera-frame corners (:func:`box_corners_nocs_order`).
        variant: ``"original"``: per corner over its 3 coordinates -> (..., 8) each;
            ``"corrected"``: per coordinate over the 8 corners -> (..., 3) each.

    Returns:
        ``(lower, upper)``, each (..., 8) or (..., 3).
    """
    reduce_axis = -1 if _check_variant(variant) == "original" else -2
    return corners.min(axis=reduce_axis), corners.max(axis=reduce_axis)


def interval_box_iou(
    lower_1: np.ndarray, upper_1: np.ndarray, lower_2: np.ndarray, upper_2: np.ndarray
) -> np.ndarray:
    """IoU of two interval boxes of any dimension K (last axis), broadcast over leading axes.

    The intersection is 0 as soon as one per-dimension overlap is negative; a zero-volume union
    gives NaN (0 / 0), as in the reference.

    Args:
        lower_1, upper_1: (..., K) ends of the first boxes.
        lower_2, upper_2: (..., K) ends of the second boxes.

    Returns:
        (...) float64 IoU.
    """
    overlap = np.minimum(upper_1, upper_2) - np.maximum(lower_1, lower_2)
    intersection = np.where(overlap.min(axis=-1) < 0, 0.0, np.prod(overlap, axis=-1))
    volume_1 = np.prod(upper_1 - lower_1, axis=-1)
    volume_2 = np.prod(upper_2 - lower_2, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return intersection / (volume_1 + volume_2 - intersection)


def y_rotations(num_rotations: int = NUM_SYMMETRY_ROTATIONS) -> np.ndarray:
    """Homogeneous rotations about the y axis by ``2 pi i / num_rotations``.

    Returns:
        (num_rotations, 4, 4) float64, ``[[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]]``
        (right-handed: z turns towards x for a positive angle). Entry 0 is exactly the identity.
    """
    angles = 2.0 * np.pi * np.arange(num_rotations, dtype=np.float64) / float(num_rotations)
    cos, sin = np.cos(angles), np.sin(angles)
    rotations = np.zeros((num_rotations, 4, 4))
    rotations[:, 0, 0] = cos
    rotations[:, 0, 2] = sin
    rotations[:, 2, 0] = -sin
    rotations[:, 2, 2] = cos
    rotations[:, 1, 1] = 1.0
    rotations[:, 3, 3] = 1.0
    return rotations


def pairwise_iou_3d(
    pred_rts: np.ndarray,
    pred_scales: np.ndarray,
    gt_rts: np.ndarray,
    gt_scales: np.ndarray,
    gt_symmetric: np.ndarray | None = None,
    variant: str = "original",
    num_rotations: int = NUM_SYMMETRY_ROTATIONS,
) -> np.ndarray:
    """IoU of every prediction with every GT box.

    Args:
        pred_rts: (P, 4, 4) predicted transforms.
        pred_scales: (P, 3) predicted extents.
        gt_rts: (G, 4, 4) GT transforms.
        gt_scales: (G, 3) GT extents.
        gt_symmetric: (G,) bool, True where the pair gets the y-rotation search (the rule is the
            caller's: see :func:`mempose.eval.metrics.iou_symmetric_flags`). None = no search.
        variant: ``"original"`` (reference quirk) or ``"corrected"`` (axis-aligned).
        num_rotations: steps of the symmetric search.

    Returns:
        (P, G) float32 IoU. Symmetric columns hold ``max(0, max_i IoU_i)`` over the rotations, NaN
        candidates ignored (the reference's running ``max`` starting at 0).
    """
    _check_variant(variant)
    pred_rts = np.asarray(pred_rts, dtype=np.float64).reshape(-1, 4, 4)
    gt_rts = np.asarray(gt_rts, dtype=np.float64).reshape(-1, 4, 4)
    pred_scales = np.asarray(pred_scales, dtype=np.float64).reshape(-1, 3)
    gt_scales = np.asarray(gt_scales, dtype=np.float64).reshape(-1, 3)
    num_pred, num_gt = len(pred_rts), len(gt_rts)
    if gt_symmetric is None:
        gt_symmetric = np.zeros(num_gt, dtype=bool)
    gt_symmetric = np.asarray(gt_symmetric, dtype=bool).reshape(num_gt)
    if num_pred == 0 or num_gt == 0:
        return np.zeros((num_pred, num_gt), dtype=np.float32)

    gt_lower, gt_upper = interval_boxes(box_corners_nocs_order(gt_rts, gt_scales), variant)  # (G, K)
    # Only pay for the rotation search when some GT needs it.
    rotations = y_rotations(num_rotations) if gt_symmetric.any() else np.eye(4)[None]
    rotated_rts = pred_rts[:, None] @ rotations[None]  # (P, R, 4, 4); R = 1 or num_rotations
    pred_lower, pred_upper = interval_boxes(box_corners_nocs_order(rotated_rts, pred_scales[:, None]), variant)
    ious = interval_box_iou(
        pred_lower[:, :, None], pred_upper[:, :, None], gt_lower[None, None], gt_upper[None, None]
    )  # (P, R, G)
    unrotated = ious[:, 0]
    # NaN > 0 is False, so NaN candidates drop out like in a running max that starts at 0.
    searched = np.where(ious > 0, ious, 0.0).max(axis=1)
    return np.where(gt_symmetric[None], searched, unrotated).astype(np.float32)


def iou_3d(
    rt_1: np.ndarray,
    scales_1: np.ndarray,
    rt_2: np.ndarray,
    scales_2: np.ndarray,
    symmetric: bool = False,
    variant: str = "original",
    num_rotations: int = NUM_SYMMETRY_ROTATIONS,
) -> float:
    """IoU of one box pair (box 1 = prediction, rotated by the symmetric search; box 2 = GT).

    Args:
        rt_1, rt_2: (4, 4) transforms. scales_1, scales_2: (3,) extents.
        symmetric: run the y-rotation search. variant: see the module docstring.

    Returns:
        The float32 IoU as a Python float.
    """
    value = pairwise_iou_3d(
        np.asarray(rt_1)[None], np.asarray(scales_1)[None], np.asarray(rt_2)[None],
        np.asarray(scales_2)[None], np.array([symmetric]), variant, num_rotations,
    )
    return float(value[0, 0])
