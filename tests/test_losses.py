"""Tests for mempose.model.losses: hand-computed values, loop twins, masks, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mempose.model.losses import (
    MemPoseLoss,
    delta_loss,
    diversity_loss,
    nocs_loss,
    object_chamfer_loss,
    point_outlier_mask,
    pose_loss,
    reconstruction_loss,
    smooth_l1,
)
from mempose.model.ops.rotation import ortho6d_to_rotation

ROT_Z90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _nocs_to_cam(nocs: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(N, 3) NOCS points -> camera: p = R q |s| + t (column form), written per point."""
    return torch.stack([rot @ q * size.norm() + trans for q in nocs])


# ----------------------------------------------------------------------------- loop twins


def _pose_loss_np(pred_R, pred_t, pred_s, gt_R, gt_t, gt_s):
    total = 0.0
    batch = pred_R.shape[0]
    for b in range(batch):
        total += sum(np.linalg.norm(pred_R[b][:, c] - gt_R[b][:, c]) for c in range(3)) / 3.0
        total += np.linalg.norm(pred_t[b] - gt_t[b]) + np.linalg.norm(pred_s[b] - gt_s[b])
    return total / batch


def _diversity_np(kpts, th):
    batch, num = kpts.shape[:2]
    total = 0.0
    for b in range(batch):
        acc = 0.0
        for i in range(num):
            for j in range(num):
                if i != j:
                    acc += max(th - np.linalg.norm(kpts[b, i] - kpts[b, j]), 0.0) / th
        total += acc / (num * (num - 1))
    return total / batch


def _ocd_np(kpts, pts, mask=None):
    values = []
    for b in range(kpts.shape[0]):
        cand = pts[b] if mask is None or not mask[b].any() else pts[b][mask[b]]
        for k in kpts[b]:
            values.append(min(np.linalg.norm(k - p) for p in cand))
    return float(np.mean(values))


def _nocs_np(pred, kpts, gt_R, gt_t, gt_s, beta=0.1):
    values = []
    for b in range(pred.shape[0]):
        scale = np.linalg.norm(gt_s[b]) + 1e-8
        for m in range(pred.shape[1]):
            target = gt_R[b].T @ (kpts[b, m] - gt_t[b]) / scale
            acc = 0.0
            for axis in range(3):
                d = abs(pred[b, m, axis] - target[axis])
                acc += d * d / (2 * beta) if d <= beta else d - beta / 2
            values.append(acc)
    return float(np.mean(values))


def _recon_np(recon, pts, mask):
    """AG-Pose style: boolean-index the inliers per sample, skip empty samples, divide by B."""
    total = 0.0
    for b in range(recon.shape[0]):
        obs = pts[b][mask[b]]
        if obs.shape[0] == 0:
            continue
        obs_to_rec = np.mean([min(np.linalg.norm(p - r) for r in recon[b]) for p in obs])
        rec_to_obs = np.mean([min(np.linalg.norm(r - p) for p in obs) for r in recon[b]])
        total += 0.5 * obs_to_rec + 0.5 * rec_to_obs
    return total / recon.shape[0]


def _outlier_mask_np(pts, gt_R, gt_t, gt_s, model, th):
    mask = np.zeros(pts.shape[:2], dtype=bool)
    for b in range(pts.shape[0]):
        scale = np.linalg.norm(gt_s[b]) + 1e-8
        for n in range(pts.shape[1]):
            q = gt_R[b].T @ (pts[b, n] - gt_t[b]) / scale
            mask[b, n] = min(np.linalg.norm(q - c) for c in model[b]) < th
    return mask


def _random_rotations(batch: int) -> torch.Tensor:
    return ortho6d_to_rotation(torch.randn(batch, 6, dtype=torch.float64))


# ----------------------------------------------------------------------------- pose


def test_pose_loss_hand_computed():
    eye = torch.eye(3, dtype=torch.float64)
    pred_R = torch.stack((eye, ROT_Z90))
    gt_R = torch.stack((ROT_Z90, ROT_Z90))
    pred_t = torch.tensor([[0.03, 0.04, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    gt_t = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    pred_s = torch.tensor([[0.1, 0.2, 0.32], [0.1, 0.1, 0.1]], dtype=torch.float64)
    gt_s = torch.tensor([[0.1, 0.2, 0.3], [0.1, 0.1, 0.1]], dtype=torch.float64)
    # Sample 0: columns of I - Rz90 have norms sqrt2, sqrt2, 0; |dt| = 0.05; |ds| = 0.02. Sample 1: 0.
    expected = (2 * math.sqrt(2) / 3 + 0.05 + 0.02) / 2
    assert pose_loss(pred_R, pred_t, pred_s, gt_R, gt_t, gt_s).item() == pytest.approx(expected, abs=1e-12)


def test_pose_loss_parity_zero_and_gradients():
    torch.manual_seed(0)
    args = [_random_rotations(4), torch.randn(4, 3, dtype=torch.float64), torch.rand(4, 3, dtype=torch.float64)]
    gts = [_random_rotations(4), torch.randn(4, 3, dtype=torch.float64), torch.rand(4, 3, dtype=torch.float64)]
    value = pose_loss(*args, *gts).item()
    assert value == pytest.approx(_pose_loss_np(*[a.numpy() for a in args + gts]), abs=1e-12)

    perfect = [g.clone().requires_grad_(True) for g in gts]
    loss = pose_loss(*perfect, *gts)
    assert loss.item() == 0.0
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in perfect)


# ----------------------------------------------------------------------------- diversity


def test_diversity_hand_computed():
    kpts = torch.tensor(
        [[[0.0, 0.0, 0.0], [0.005, 0.0, 0.0], [0.1, 0.0, 0.0]],
         [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.5, 0.0]]],
        dtype=torch.float64,
    )
    # Sample 0: only the pair at 5 mm counts, 1 - 0.5 = 0.5 in both orders -> 1 / (3 * 2).
    assert diversity_loss(kpts).item() == pytest.approx((1 / 6 + 0.0) / 2, abs=1e-12)
    coincident = torch.zeros(1, 2, 3, dtype=torch.float64)
    assert diversity_loss(coincident).item() == pytest.approx(1.0)


def test_diversity_zero_when_at_least_one_cm_apart():
    grid = torch.stack(torch.meshgrid(*(torch.arange(4, dtype=torch.float64),) * 3, indexing="ij"), -1)
    kpts = (0.01 * grid.reshape(1, 64, 3) + torch.tensor([0.3, -0.1, 0.5], dtype=torch.float64)).repeat(2, 1, 1)
    # Exactly 1 cm apart: zero up to the rounding of 0.01 in binary.
    assert diversity_loss(kpts).item() == pytest.approx(0.0, abs=1e-12)
    assert diversity_loss(1.5 * kpts).item() == 0.0


def test_diversity_parity_and_gradients():
    torch.manual_seed(1)
    kpts = (0.01 * torch.randn(3, 12, 3, dtype=torch.float64)).requires_grad_(True)
    value = diversity_loss(kpts, threshold=0.015)
    assert value.item() == pytest.approx(_diversity_np(kpts.detach().numpy(), 0.015), abs=1e-12)
    assert value.item() > 0
    (value + diversity_loss(torch.zeros(1, 3, 3, requires_grad=True))).backward()
    assert torch.isfinite(kpts.grad).all() and kpts.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- object chamfer


def test_object_chamfer_hand_computed_and_masks():
    kpts = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=torch.float64)
    pts = torch.tensor([[[0.0, 0.0, 0.3], [1.0, 0.4, 0.0], [5.0, 5.0, 5.0]]], dtype=torch.float64)
    assert object_chamfer_loss(kpts, pts).item() == pytest.approx(0.35, abs=1e-12)

    mask = torch.tensor([[False, True, True]])
    expected = (math.sqrt(1.16) + 0.4) / 2  # keypoint 0 must now use (1, 0.4, 0)
    assert object_chamfer_loss(kpts, pts, mask).item() == pytest.approx(expected, abs=1e-12)
    assert object_chamfer_loss(kpts, pts, mask.double()).item() == pytest.approx(expected, abs=1e-12)
    # A sample without inliers falls back to all of its points.
    assert object_chamfer_loss(kpts, pts, torch.zeros(1, 3)).item() == pytest.approx(0.35, abs=1e-12)


def test_object_chamfer_parity_and_gradients():
    torch.manual_seed(2)
    kpts = torch.randn(3, 6, 3, dtype=torch.float64, requires_grad=True)
    pts = torch.randn(3, 20, 3, dtype=torch.float64)
    mask = torch.rand(3, 20) > 0.5
    mask[2] = False  # all-outlier sample
    for m in (None, mask):
        value = object_chamfer_loss(kpts, pts, m)
        ref = _ocd_np(kpts.detach().numpy(), pts.numpy(), None if m is None else m.numpy())
        assert value.item() == pytest.approx(ref, abs=1e-12)
    value.backward()
    assert torch.isfinite(kpts.grad).all()


# ----------------------------------------------------------------------------- NOCS


def test_smooth_l1_both_regimes():
    pred = torch.tensor([0.05, 0.3, -0.3, 0.1, 0.0], dtype=torch.float64)
    expected = torch.tensor([0.0025 / 0.2, 0.25, 0.25, 0.05, 0.0], dtype=torch.float64)
    torch.testing.assert_close(smooth_l1(pred, torch.zeros_like(pred)), expected)
    torch.testing.assert_close(smooth_l1(pred + 1.0, torch.ones_like(pred)), expected)


def test_nocs_loss_hand_computed():
    gt_t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    gt_s = torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)  # |s| = 0.5
    nocs = torch.tensor([[0.2, -0.1, 0.05], [-0.3, 0.25, 0.1]], dtype=torch.float64)
    kpts = _nocs_to_cam(nocs, ROT_Z90, gt_t, gt_s).unsqueeze(0)
    pred = nocs.clone().unsqueeze(0)
    pred[0, 0] += torch.tensor([0.05, 0.3, 0.0], dtype=torch.float64)  # quadratic, linear, zero
    args = (kpts, ROT_Z90[None], gt_t[None], gt_s[None])
    expected = (0.0125 + 0.25 + 0.0) / 2  # keypoint 1 is exact
    assert nocs_loss(pred, *args).item() == pytest.approx(expected, abs=1e-9)
    assert nocs_loss(nocs.unsqueeze(0), *args).item() == pytest.approx(0.0, abs=1e-12)


def test_nocs_loss_parity_and_keypoints_not_detached():
    torch.manual_seed(3)
    gt_R, gt_t, gt_s = _random_rotations(2), torch.randn(2, 3, dtype=torch.float64), torch.rand(2, 3, dtype=torch.float64)
    kpts = (gt_t.unsqueeze(1) + 0.1 * torch.randn(2, 7, 3, dtype=torch.float64)).requires_grad_(True)
    pred = (torch.rand(2, 7, 3, dtype=torch.float64) - 0.5).requires_grad_(True)
    value = nocs_loss(pred, kpts, gt_R, gt_t, gt_s)
    ref = _nocs_np(pred.detach().numpy(), kpts.detach().numpy(), gt_R.numpy(), gt_t.numpy(), gt_s.numpy())
    assert value.item() == pytest.approx(ref, abs=1e-12)
    value.backward()
    assert kpts.grad is not None and kpts.grad.abs().sum() > 0
    assert torch.isfinite(pred.grad).all()


# ----------------------------------------------------------------------------- reconstruction


def test_reconstruction_hand_computed_with_all_outlier_sample():
    pts = torch.tensor(
        [[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [9.0, 9.0, 9.0]],
         [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]],
        dtype=torch.float64,
    )
    recon = torch.tensor([[[0.0, 0.0, 0.1], [1.0, 0.0, 0.0]]], dtype=torch.float64).repeat(2, 1, 1)
    recon.requires_grad_(True)
    mask = torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    # Sample 0: obs->recon (0.1 + 0) / 2, recon->obs (0.1 + 0) / 2 -> 0.05. Sample 1 has no inlier: 0.
    loss = reconstruction_loss(recon, pts, mask)
    assert loss.item() == pytest.approx(0.05 / 2, abs=1e-12)
    assert loss.item() == pytest.approx(_recon_np(recon.detach().numpy(), pts.numpy(), mask.numpy() > 0.5), abs=1e-12)
    loss.backward()
    assert torch.isfinite(recon.grad).all()
    assert recon.grad[1].abs().sum() == 0  # the all-outlier sample gives no signal

    # Without a mask the far point (9, 9, 9) counts: its nearest recon point is (1, 0, 0).
    unmasked = reconstruction_loss(recon[:1], pts[:1])
    expected = 0.5 * (0.1 + 0.0 + math.sqrt(226.0)) / 3 + 0.5 * 0.05
    assert unmasked.item() == pytest.approx(expected, abs=1e-12)


def test_reconstruction_parity_and_float32_finiteness():
    torch.manual_seed(4)
    pts = torch.randn(4, 30, 3, dtype=torch.float64)
    recon = torch.randn(4, 12, 3, dtype=torch.float64)
    mask = torch.rand(4, 30) > 0.4
    mask[1] = False
    assert reconstruction_loss(recon, pts, mask).item() == pytest.approx(
        _recon_np(recon.numpy(), pts.numpy(), mask.numpy()), abs=1e-12
    )
    recon32 = recon.float().requires_grad_(True)
    loss = reconstruction_loss(recon32, pts.float(), torch.zeros(4, 30, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(recon32.grad).all()


def test_delta_loss_hand_computed():
    delta = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    assert delta_loss(delta).item() == pytest.approx(2.5)


# ----------------------------------------------------------------------------- outlier mask


def test_point_outlier_mask_hand_computed():
    gt_t = torch.tensor([0.1, -0.2, 0.8], dtype=torch.float64)
    gt_s = torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
    model = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]], dtype=torch.float64)
    nocs = torch.tensor(
        [[0.05, 0.0, 0.0], [0.2, 0.09, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.12], [0.0, 0.0, 0.08]],
        dtype=torch.float64,
    )
    pts = _nocs_to_cam(nocs, ROT_Z90, gt_t, gt_s).unsqueeze(0)
    expected = torch.tensor([[True, True, False, False, True]])
    args = (pts, ROT_Z90[None], gt_t[None], gt_s[None])
    assert torch.equal(point_outlier_mask(*args, model, threshold=0.1), expected)
    assert torch.equal(point_outlier_mask(*args, model[None], threshold=0.1), expected)
    # At 0.2 only the point 0.3 away from the model stays an outlier.
    wider = torch.tensor([[True, True, False, True, True]])
    assert torch.equal(point_outlier_mask(*args, model, threshold=0.2), wider)


def test_point_outlier_mask_parity():
    torch.manual_seed(5)
    gt_R, gt_t, gt_s = _random_rotations(2), torch.randn(2, 3, dtype=torch.float64), torch.rand(2, 3, dtype=torch.float64) + 0.1
    model = torch.rand(2, 25, 3, dtype=torch.float64) - 0.5
    pts = gt_t.unsqueeze(1) + 0.3 * torch.randn(2, 40, 3, dtype=torch.float64)
    mask = point_outlier_mask(pts, gt_R, gt_t, gt_s, model, threshold=0.1)
    ref = _outlier_mask_np(pts.numpy(), gt_R.numpy(), gt_t.numpy(), gt_s.numpy(), model.numpy(), 0.1)
    np.testing.assert_array_equal(mask.numpy(), ref)
    assert 0 < mask.sum() < mask.numel()


# ----------------------------------------------------------------------------- MemPoseLoss


def _perfect_sample(batch: int = 2):
    """GT poses, object points, and predictions that match them exactly."""
    torch.manual_seed(6)
    gt_R, gt_t = _random_rotations(batch), torch.randn(batch, 3, dtype=torch.float64)
    gt_s = torch.rand(batch, 3, dtype=torch.float64) + 0.1
    grid = torch.stack(torch.meshgrid(*(torch.linspace(-0.4, 0.4, 5, dtype=torch.float64),) * 3, indexing="ij"), -1)
    nocs = grid.reshape(-1, 3)  # 125 NOCS points, 0.2 apart
    points = torch.stack([_nocs_to_cam(nocs, gt_R[b], gt_t[b], gt_s[b]) for b in range(batch)])
    kpt_idx = torch.arange(0, 125, 5)
    pred = {
        "rotation": gt_R.clone(), "translation": gt_t.clone(), "size": gt_s.clone(),
        "keypoints": points[:, kpt_idx].clone(), "kpt_nocs": nocs[kpt_idx].expand(batch, -1, -1).clone(),
        "recon": points.clone(), "recon_delta": torch.zeros_like(points),
    }
    target = {"rotation": gt_R, "translation": gt_t, "size": gt_s, "points": points,
              "point_mask": torch.ones(batch, 125, dtype=torch.bool)}
    return pred, target


def test_mempose_loss_zero_at_perfect_prediction_with_finite_gradients():
    pred, target = _perfect_sample()
    pred = {k: v.requires_grad_(True) for k, v in pred.items()}
    total, terms = MemPoseLoss()(pred, target)
    assert set(terms) == {"pose", "div", "ocd", "rec", "nocs", "delta"}
    assert total.item() == pytest.approx(0.0, abs=1e-9)
    for value in terms.values():
        assert value.item() == pytest.approx(0.0, abs=1e-9)
    total.backward()
    for tensor in pred.values():
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all()


def test_mempose_loss_weights_and_terms():
    pred, target = _perfect_sample()
    torch.manual_seed(7)
    pred = {k: v + 0.02 * torch.randn_like(v) for k, v in pred.items()}
    pred["keypoints"][:, 1] = pred["keypoints"][:, 0] + 0.004  # one close pair so L_div > 0
    target["point_mask"] = torch.rand(2, 125) > 0.3
    criterion = MemPoseLoss()
    assert criterion.weights == {"pose": 0.3, "div": 10.0, "ocd": 2.0, "rec": 15.0, "nocs": 2.0, "delta": 1.0}
    total, terms = criterion(pred, target)
    mask = target["point_mask"]
    expected_terms = {
        "pose": pose_loss(pred["rotation"], pred["translation"], pred["size"],
                          target["rotation"], target["translation"], target["size"]),
        "div": diversity_loss(pred["keypoints"]),
        "ocd": object_chamfer_loss(pred["keypoints"], target["points"], mask),
        "rec": reconstruction_loss(pred["recon"], target["points"], mask),
        "nocs": nocs_loss(pred["kpt_nocs"], pred["keypoints"], target["rotation"], target["translation"], target["size"]),
        "delta": delta_loss(pred["recon_delta"]),
    }
    for name, value in expected_terms.items():
        assert terms[name].item() == pytest.approx(value.item(), abs=1e-12)
        assert value.item() > 0
    weighted = sum(criterion.weights[n] * v.item() for n, v in expected_terms.items())
    assert total.item() == pytest.approx(weighted, abs=1e-12)

    # AG-Pose's variant: L_ocd on all points; and without a mask everything is an inlier.
    _, terms_all = MemPoseLoss(ocd_uses_mask=False)(pred, target)
    assert terms_all["ocd"].item() == pytest.approx(object_chamfer_loss(pred["keypoints"], target["points"]).item())
    del target["point_mask"]
    _, terms_nomask = criterion(pred, target)
    assert terms_nomask["rec"].item() == pytest.approx(reconstruction_loss(pred["recon"], target["points"]).item())


def test_nearest_dist_matches_full_matrix_min_in_value_and_gradient():
    from mempose.model.losses import _nearest_dist, _pairwise_dist

    torch.manual_seed(0)
    query = torch.randn(2, 40, 3, dtype=torch.float64, requires_grad=True)
    ref = torch.randn(2, 50, 3, dtype=torch.float64, requires_grad=True)
    valid = torch.rand(2, 50) > 0.3
    fast = _nearest_dist(query, ref, valid)
    slow = _pairwise_dist(query, ref).masked_fill(~valid.unsqueeze(1), float("inf")).min(dim=2).values
    assert torch.allclose(fast, slow, atol=1e-12)
    g_fast = torch.autograd.grad(fast.sum(), (query, ref))
    g_slow = torch.autograd.grad(slow.sum(), (query, ref))
    for a, b in zip(g_fast, g_slow):
        assert torch.allclose(a, b, atol=1e-12)
