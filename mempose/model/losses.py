"""Training losses of MemPose (paper section 3.3) with AG-Pose's exact formulas (spec section 7).

Conventions
-----------
* Everything is in the **camera frame, metres** unless stated otherwise: the caller maps the network
  outputs back through the centroid and the augmentation inverse before calling these.
* Rotations use the column-vector convention. A NOCS point ``q`` maps to the camera as
  ``p_cam = R @ q * |s| + t`` and back as ``q = R^T (p_cam - t) / |s|``, with ``s`` the metric
  bounding-box extents (3,) and ``|s|`` its diagonal length. For row-stacked points (B, N, 3) the
  inverse is ``((p - t) / |s|) @ R``.
* Distances are plain (non-squared) Euclidean norms. Every loss is a scalar averaged over the batch.
* ``torch.linalg.vector_norm`` has a zero subgradient at the zero vector, so a perfect prediction
  gives finite (zero) gradients.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = [
    "pose_loss",
    "diversity_loss",
    "object_chamfer_loss",
    "smooth_l1",
    "nocs_loss",
    "reconstruction_loss",
    "delta_loss",
    "point_outlier_mask",
    "MemPoseLoss",
]


def _pairwise_dist(points_a: torch.Tensor, points_b: torch.Tensor) -> torch.Tensor:
    """(B, P, 3), (B, Q, 3) -> (B, P, Q) Euclidean distances (explicit difference, not the
    ``|a|^2 + |b|^2 - 2ab`` expansion, which loses precision for points a few mm apart)."""
    return torch.linalg.vector_norm(points_a.unsqueeze(2) - points_b.unsqueeze(1), dim=-1)


def _nearest_dist(query: torch.Tensor, ref: torch.Tensor, ref_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Distance from each query point to its nearest (valid) reference point: (B, P, 3), (B, Q, 3) -> (B, P).

    Same value and gradient as ``_pairwise_dist(query, ref).min(-1)`` (a min passes its gradient to
    the arg-min pair only), but the (B, P, Q) matrix is built without autograd and only the chosen
    pairs are differentiated: the reconstruction Chamfer (960 x 1024 pairs) was the largest single cost
    of a training step. Rows whose sample has no valid reference return an arbitrary finite distance.
    """
    with torch.no_grad():
        sq = (query.unsqueeze(2) - ref.unsqueeze(1)).square().sum(-1)  # (B, P, Q), explicit differences
        if ref_valid is not None:
            sq = sq.masked_fill(~ref_valid.unsqueeze(1), float("inf"))
        nearest = sq.argmin(dim=2)  # (B, P)
    chosen = torch.gather(ref, 1, nearest.unsqueeze(-1).expand(-1, -1, ref.shape[-1]))
    return torch.linalg.vector_norm(query - chosen, dim=-1)


def pose_loss(
    pred_R: torch.Tensor,
    pred_t: torch.Tensor,
    pred_s: torch.Tensor,
    gt_R: torch.Tensor,
    gt_t: torch.Tensor,
    gt_s: torch.Tensor,
) -> torch.Tensor:
    """L_pose: L2 distances of rotation columns, translation and size (not squared).

    ``mean_b mean_col |R_hat[:, col] - R[:, col]| + mean_b |t_hat - t| + mean_b |s_hat - s|``.

    Args:
        pred_R, gt_R: (B, 3, 3) rotations (columns = object axes in the camera frame).
        pred_t, gt_t: (B, 3) translations, metres.
        pred_s, gt_s: (B, 3) metric extents, metres.

    Returns:
        Scalar tensor.
    """
    # Norm over dim -2 (the rows) gives one norm per column.
    rot_term = torch.linalg.vector_norm(pred_R - gt_R, dim=-2).mean()
    trans_term = torch.linalg.vector_norm(pred_t - gt_t, dim=-1).mean()
    size_term = torch.linalg.vector_norm(pred_s - gt_s, dim=-1).mean()
    return rot_term + trans_term + size_term


def diversity_loss(keypoints: torch.Tensor, threshold: float = 0.01) -> torch.Tensor:
    """L_div: penalise keypoint pairs closer than ``threshold`` metres.

    With ``d_ij = min(|k_i - k_j| + [i == j], th)``, the loss is
    ``sum_ij (1 - d_ij / th) / (M (M - 1))`` averaged over the batch; the +1 on the diagonal takes
    the self-pairs out. It is 0 once all keypoints are at least ``th`` apart and 1 when they coincide.

    Args:
        keypoints: (B, M, 3) keypoints, metres (any frame; distances are frame-invariant up to scale).
        threshold: th, metres (AG-Pose 0.01).

    Returns:
        Scalar tensor.
    """
    num_kpts = keypoints.shape[1]
    dist = _pairwise_dist(keypoints, keypoints)
    eye = torch.eye(num_kpts, dtype=dist.dtype, device=dist.device)
    dist = (dist + eye).clamp(max=threshold)
    per_sample = (1.0 - dist / threshold).sum(dim=(1, 2)) / (num_kpts * (num_kpts - 1))
    return per_sample.mean()


def object_chamfer_loss(
    keypoints: torch.Tensor, points: torch.Tensor, point_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """L_ocd: mean over keypoints of the distance to the nearest observed object point.

    The MemPose paper takes the nearest point among the object points *without outliers*; AG-Pose's
    code uses all observed points. Here: with ``point_mask`` only its inliers are candidates, without
    it all points are. A sample whose mask has no inlier at all falls back to all of its points (so
    its keypoints still get pulled onto the observation rather than receiving no signal).

    Args:
        keypoints: (B, M, 3) predicted keypoints, camera frame, metres.
        points: (B, N, 3) observed points, camera frame, metres.
        point_mask: optional (B, N) bool or 0/1 float, True/1 = inlier.

    Returns:
        Scalar tensor (mean over keypoints and batch).
    """
    candidate = None
    if point_mask is not None:
        inlier = point_mask > 0.5 if point_mask.is_floating_point() else point_mask.bool()
        has_inlier = inlier.any(dim=1, keepdim=True)  # (B, 1)
        candidate = inlier | ~has_inlier  # every sample keeps >= 1 candidate
    return _nearest_dist(keypoints, points, candidate).mean()


def smooth_l1(pred: torch.Tensor, target: torch.Tensor, beta: float = 0.1) -> torch.Tensor:
    """Element-wise SmoothL1: ``d^2 / (2 beta)`` if ``|d| <= beta`` else ``|d| - beta / 2``.

    Args:
        pred, target: tensors of the same shape.

    Returns:
        Tensor of that shape (no reduction).
    """
    abs_diff = (pred - target).abs()
    return torch.where(abs_diff > beta, abs_diff - 0.5 * beta, abs_diff * abs_diff / (2.0 * beta))


def nocs_loss(
    pred_kpt_nocs: torch.Tensor,
    keypoints_cam: torch.Tensor,
    gt_R: torch.Tensor,
    gt_t: torch.Tensor,
    gt_s: torch.Tensor,
    beta: float = 0.1,
) -> torch.Tensor:
    """L_nocs: SmoothL1 between predicted keypoint NOCS and the keypoints mapped to NOCS by the GT.

    Target ``q = R_gt^T (k_cam - t_gt) / (|s_gt| + 1e-8)`` (column form). ``keypoints_cam`` is **not**
    detached, as in AG-Pose: the loss also moves the keypoints towards where the NOCS head thinks
    they are.

    Args:
        pred_kpt_nocs: (B, M, 3) predicted NOCS of the keypoints.
        keypoints_cam: (B, M, 3) predicted keypoints, camera frame, metres.
        gt_R: (B, 3, 3) GT rotation; gt_t: (B, 3) metres; gt_s: (B, 3) metric extents.
        beta: SmoothL1 threshold (AG-Pose 0.1).

    Returns:
        Scalar: SmoothL1 summed over xyz, averaged over keypoints and batch.
    """
    scale = torch.linalg.vector_norm(gt_s, dim=-1)[:, None, None] + 1e-8
    # Row-stacked points: ((k - t) / |s|) @ R == R^T (k - t) / |s| per point.
    target_nocs = ((keypoints_cam - gt_t.unsqueeze(1)) / scale) @ gt_R
    return smooth_l1(pred_kpt_nocs, target_nocs, beta).sum(dim=-1).mean()


def reconstruction_loss(
    recon: torch.Tensor, points: torch.Tensor, point_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """L_rec: object-aware symmetric Chamfer distance between reconstruction and observation.

    Per sample ``0.5 * mean_{inlier p} min_r |p - r| + 0.5 * mean_r min_{inlier p} |r - p|`` with
    non-squared distances. A sample without inliers contributes 0, but the sum is still divided by
    the full batch size B (AG-Pose behaviour). Done by masking, without a data-dependent branch.

    Args:
        recon: (B, R, 3) reconstructed points, camera frame, metres.
        points: (B, N, 3) observed points, camera frame, metres.
        point_mask: optional (B, N) bool or 0/1 float, True/1 = inlier; ``None`` = all points
            (AG-Pose's plain Chamfer for HouseCat6D).

    Returns:
        Scalar tensor.
    """
    if point_mask is None:
        inlier = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    else:
        inlier = point_mask > 0.5 if point_mask.is_floating_point() else point_mask.bool()
    inlier_f = inlier.to(points.dtype)
    num_inliers = inlier_f.sum(dim=1)  # (B,)

    obs_to_recon = _nearest_dist(points, recon)  # (B, N)
    obs_term = (obs_to_recon * inlier_f).sum(dim=1) / num_inliers.clamp_min(1.0)

    # All-outlier samples get an arbitrary finite distance here and are zeroed below.
    recon_to_obs = _nearest_dist(recon, points, inlier)  # (B, R)
    has_inlier = (num_inliers > 0).to(points.dtype)
    recon_term = torch.where(has_inlier[:, None] > 0, recon_to_obs, torch.zeros_like(recon_to_obs))
    recon_term = recon_term.mean(dim=1)

    per_sample = (0.5 * obs_term + 0.5 * recon_term) * has_inlier
    return per_sample.sum() / recon.shape[0]


def delta_loss(recon_delta: torch.Tensor) -> torch.Tensor:
    """L_delta: mean L2 norm of the reconstruction offsets (B, R, 3) -> scalar (metres)."""
    return torch.linalg.vector_norm(recon_delta, dim=-1).mean()


def point_outlier_mask(
    points: torch.Tensor,
    gt_R: torch.Tensor,
    gt_t: torch.Tensor,
    gt_s: torch.Tensor,
    model_points: torch.Tensor,
    threshold: float = 0.1,
) -> torch.Tensor:
    """AG-Pose's ``pc_mask``: observed points that lie near the CAD model in NOCS space.

    Each point goes to NOCS as ``q = R^T (p - t) / (|s| + 1e-8)`` and is an inlier when its distance
    to the nearest CAD-model point is strictly below ``threshold`` (NOCS units, i.e. a fraction of
    the bbox diagonal; the REAL275 config uses 0.1, the dataset class default is 0.2).

    Args:
        points: (B, N, 3) observed points, camera frame, metres.
        gt_R: (B, 3, 3); gt_t: (B, 3) metres; gt_s: (B, 3) metric extents.
        model_points: (B, K, 3) or (K, 3) CAD-model points in NOCS space.
        threshold: inlier distance in NOCS units.

    Returns:
        (B, N) bool mask, True = inlier.
    """
    scale = torch.linalg.vector_norm(gt_s, dim=-1)[:, None, None] + 1e-8
    nocs_points = ((points - gt_t.unsqueeze(1)) / scale) @ gt_R
    if model_points.dim() == 2:
        model_points = model_points.unsqueeze(0).expand(points.shape[0], -1, -1)
    nearest = _pairwise_dist(nocs_points, model_points.to(nocs_points.dtype)).min(dim=2).values
    return nearest < threshold


# the weighted terms of MemPoseLoss, by the names of its weights (MemPoseConfig.loss_weights' keys)
LOSS_TERMS = ("pose", "div", "ocd", "rec", "nocs", "delta")


class MemPoseLoss(nn.Module):
    """Weighted sum of the MemPose training losses.

    ``total = pose * L_pose + div * L_div + ocd * L_ocd + rec * L_rec + nocs * L_nocs
    + delta * L_delta``. The first five weights are the paper's; ``delta`` is AG-Pose's
    reconstruction-offset regulariser. (AG-Pose combines synthetic and real sub-batches as
    (30 L_syn + 10 L_real) / 40; that mixing is the trainer's job, not this module's.)

    Keys read from ``pred`` (all predictions already in the camera frame, metres):
        ``rotation`` (B, 3, 3), ``translation`` (B, 3), ``size`` (B, 3) metric extents,
        ``keypoints`` (B, M, 3), ``kpt_nocs`` (B, M, 3), ``recon`` (B, R, 3), ``recon_delta`` (B, R, 3).
    Keys read from ``target``:
        ``rotation`` (B, 3, 3), ``translation`` (B, 3), ``size`` (B, 3), ``points`` (B, N, 3) camera
        frame, and optionally ``point_mask`` (B, N) (bool or 0/1 float; see
        :func:`point_outlier_mask`). Without ``point_mask`` every point counts as an inlier.

    Args:
        pose, div, ocd, rec, nocs, delta: loss weights.
        div_threshold: diversity threshold, metres.
        nocs_beta: SmoothL1 threshold of the NOCS loss.
        ocd_uses_mask: whether L_ocd only looks at ``point_mask`` inliers (the paper's
            "without outliers"; True) or at all points (AG-Pose's code; False).
    """

    def __init__(
        self,
        pose: float = 0.3,
        div: float = 10.0,
        ocd: float = 2.0,
        rec: float = 15.0,
        nocs: float = 2.0,
        delta: float = 1.0,
        div_threshold: float = 0.01,
        nocs_beta: float = 0.1,
        ocd_uses_mask: bool = True,
    ) -> None:
        super().__init__()
        self.weights = dict(zip(LOSS_TERMS, (pose, div, ocd, rec, nocs, delta)))
        self.div_threshold = div_threshold
        self.nocs_beta = nocs_beta
        self.ocd_uses_mask = ocd_uses_mask

    def forward(
        self, pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """
        Returns:
            total: scalar weighted sum.
            terms: the **unweighted** scalar terms, keys ``pose``, ``div``, ``ocd``, ``rec``,
                ``nocs``, ``delta``.
        """
        point_mask = target.get("point_mask")
        terms = {
            "pose": pose_loss(
                pred["rotation"], pred["translation"], pred["size"],
                target["rotation"], target["translation"], target["size"],
            ),
            "div": diversity_loss(pred["keypoints"], self.div_threshold),
            "ocd": object_chamfer_loss(
                pred["keypoints"], target["points"], point_mask if self.ocd_uses_mask else None
            ),
            "rec": reconstruction_loss(pred["recon"], target["points"], point_mask),
            "nocs": nocs_loss(
                pred["kpt_nocs"], pred["keypoints"],
                target["rotation"], target["translation"], target["size"], self.nocs_beta,
            ),
            "delta": delta_loss(pred["recon_delta"]),
        }
        total = sum(self.weights[name] * value for name, value in terms.items())
        return total, terms
