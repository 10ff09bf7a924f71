"""Tests for mempose.model.ops.rotation: 6D -> matrix (second vector = y-axis) and geodesic angle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from onnx_helpers import export_and_open
from torch import nn

from mempose.model.ops.rotation import (
    ortho6d_to_rotation,
    ortho6d_to_rotation_numpy,
    rotation_angle_deg,
    rotation_angle_deg_numpy,
)


def _rot_z(deg: float) -> torch.Tensor:
    rad = math.radians(deg)
    c, s = math.cos(rad), math.sin(rad)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_random_inputs_give_proper_rotations():
    torch.manual_seed(0)
    rot6d = torch.randn(4, 5, 6, dtype=torch.float64)
    rot = ortho6d_to_rotation(rot6d)
    assert rot.shape == (4, 5, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand(4, 5, 3, 3)
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(4, 5, dtype=torch.float64))


def test_second_vector_is_the_y_column():
    torch.manual_seed(1)
    rot6d = torch.randn(8, 6)
    rot = ortho6d_to_rotation(rot6d)
    b = rot6d[:, 3:]
    torch.testing.assert_close(rot[:, :, 1], b / b.norm(dim=1, keepdim=True))
    # The first vector lies in the x-y plane of the result, on the +x side.
    a = rot6d[:, :3]
    a_in_obj = (rot.transpose(1, 2) @ a.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(a_in_obj[:, 2], torch.zeros(8), atol=1e-5, rtol=0)
    assert (a_in_obj[:, 0] > 0).all()


def test_known_inputs():
    identity = ortho6d_to_rotation(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
    torch.testing.assert_close(identity, torch.eye(3))

    # a = 2 x_hat, b = 3 z_hat: y = z_hat, z = normalise(x_hat x z_hat) = -y_hat, x = y x z = x_hat,
    # i.e. +90 degrees about x.
    rot = ortho6d_to_rotation(torch.tensor([2.0, 0.0, 0.0, 0.0, 0.0, 3.0]))
    expected = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    torch.testing.assert_close(rot, expected)


def test_round_trip_and_invariances():
    rot = _rot_z(37.0) @ torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    rot6d = torch.cat((rot[:, 0], rot[:, 1]))
    torch.testing.assert_close(ortho6d_to_rotation(rot6d), rot)
    # Positive rescaling of either vector and any component of a along b change nothing.
    skewed = torch.cat((2.5 * rot[:, 0] + 0.7 * rot[:, 1], 0.3 * rot[:, 1]))
    torch.testing.assert_close(ortho6d_to_rotation(skewed), rot)


def test_parity_with_numpy_twin():
    torch.manual_seed(2)
    rot6d = torch.randn(3, 7, 6)
    expected = ortho6d_to_rotation_numpy(rot6d.numpy())
    np.testing.assert_allclose(ortho6d_to_rotation(rot6d).numpy(), expected, atol=1e-5)
    rot6d64 = rot6d.double()
    np.testing.assert_allclose(ortho6d_to_rotation(rot6d64).numpy(), expected, atol=1e-12)


def test_degenerate_input_is_finite_with_finite_gradients():
    rot6d = torch.zeros(2, 6, requires_grad=True)
    rot = ortho6d_to_rotation(rot6d)
    assert torch.isfinite(rot).all()
    rot.sum().backward()
    assert torch.isfinite(rot6d.grad).all()
    np.testing.assert_allclose(rot.detach().numpy(), ortho6d_to_rotation_numpy(np.zeros((2, 6))))


def test_rotation_angle_known_values_and_twin():
    assert rotation_angle_deg(_rot_z(30.0), _rot_z(0.0)).item() == pytest.approx(30.0, abs=1e-9)
    assert rotation_angle_deg(_rot_z(-170.0), _rot_z(20.0)).item() == pytest.approx(170.0, abs=1e-9)
    assert rotation_angle_deg(_rot_z(45.0), _rot_z(45.0)).item() == pytest.approx(0.0, abs=1e-5)
    assert rotation_angle_deg(_rot_z(180.0), torch.eye(3, dtype=torch.float64)).item() == pytest.approx(180.0)

    torch.manual_seed(3)
    rot_a = ortho6d_to_rotation(torch.randn(5, 6, dtype=torch.float64))
    rot_b = ortho6d_to_rotation(torch.randn(5, 6, dtype=torch.float64))
    np.testing.assert_allclose(
        rotation_angle_deg(rot_a, rot_b).numpy(), rotation_angle_deg_numpy(rot_a.numpy(), rot_b.numpy()), atol=1e-9
    )


class _Ortho6dModule(nn.Module):
    def forward(self, rot6d: torch.Tensor) -> torch.Tensor:
        return ortho6d_to_rotation(rot6d)


def test_onnx_export_matches_torch():
    torch.manual_seed(4)
    module = _Ortho6dModule()
    session = export_and_open(module, (torch.randn(2, 6),), ["rot6d"], ["rotation"])
    rot6d = torch.randn(5, 6)  # a different batch size than at export time
    (ort_out,) = session.run(None, {"rot6d": rot6d.numpy()})
    np.testing.assert_allclose(ort_out, module(rot6d).numpy(), atol=1e-4, rtol=0)
