"""Ball query and gather/group: hand-made answers, naive twins, ONNX parity."""


import numpy as np
import pytest
import torch
from onnx_helpers import export_and_open

from mempose.model.ops.ball_query import ball_query, ball_query_naive
from mempose.model.ops.group import (
    gather_points,
    gather_points_naive,
    group_points,
    group_points_naive,
)
from mempose.model.ops.knn import pairwise_sq_dists


def _line(xs):
    """(1, len(xs), 3) points on the x axis (values exact in binary)."""
    pts = torch.zeros(1, len(xs), 3)
    pts[0, :, 0] = torch.tensor(xs)
    return pts


def test_known_answer():
    points = _line([0.0, 0.5, 1.0, 1.5, 2.0, 0.25])
    queries = _line([0.0, 10.0, 1.5])
    # q=0, r=1: hits 0 (d=0), 1 (0.5), 5 (0.25); x=1.0 lies on the sphere (strict <) -> no hit.
    got = ball_query(queries, points, radius=1.0, nsample=4)
    assert got.dtype == torch.int64 and got.shape == (1, 3, 4)
    assert got[0, 0].tolist() == [0, 1, 5, 0]  # padded with the first hit
    assert got[0, 1].tolist() == [0, 0, 0, 0]  # no hit at all -> zeros (CUDA op convention)
    # q=1.5, r=1: x=0.5 is exactly 1.0 away (miss); hits 2, 3, 4 in point order, then padding.
    assert got[0, 2].tolist() == [2, 3, 4, 2]
    assert ball_query_naive(queries, points, 1.0, 4).tolist() == got.tolist()


def test_first_hits_in_point_order_when_ball_is_full():
    points = _line([0.3, 0.0, 0.2, 0.1, 0.4])
    got = ball_query(_line([0.0]), points, radius=1.0, nsample=3)
    assert got[0, 0].tolist() == [0, 1, 2]  # point order, not distance order


def test_boundary_is_strict():
    points = _line([0.5, 0.25])
    got = ball_query(_line([0.0]), points, radius=0.5, nsample=2)
    assert got[0, 0].tolist() == [1, 1]


def test_centre_is_always_a_hit():
    torch.manual_seed(0)
    points = torch.randn(2, 200, 3) * 0.05
    centre_idx = torch.randint(0, 200, (2, 40))
    centres = gather_points(points, centre_idx)
    # A radius far below the point spacing: the centre (distance exactly 0) is the only hit.
    got = ball_query(centres, points, radius=1e-6, nsample=4)
    assert torch.equal(got, centre_idx.unsqueeze(-1).expand(-1, -1, 4))
    # With room for every point, the centre is among the slots.
    got = ball_query(centres, points, radius=0.05, nsample=200)
    assert (got == centre_idx.unsqueeze(-1)).any(-1).all()


@pytest.mark.parametrize("radius,nsample", [(0.005, 4), (0.02, 8), (0.05, 16), (1.0, 32)])
def test_parity_with_naive(radius, nsample):
    torch.manual_seed(1)
    points = torch.randn(2, 256, 3) * 0.05
    # Half the queries are points of the cloud, half are not (those can have no hit).
    queries = torch.cat([points[:, :32], torch.randn(2, 32, 3) * 0.05], dim=1)
    got = ball_query(queries, points, radius, nsample)
    expected = ball_query_naive(queries, points, radius, nsample)
    assert torch.equal(got, expected)
    # Every slot is a hit (or a query without any hit holds zeros).
    sq = pairwise_sq_dists(queries, points)
    has_hit = (sq < radius * radius).any(-1, keepdim=True)
    slot_sq = sq.gather(-1, got)
    assert ((slot_sq < radius * radius) | ~has_hit).all()


def test_shared_distance_matrix_gives_same_result():
    torch.manual_seed(2)
    points = torch.randn(2, 300, 3) * 0.05
    queries = points[:, ::3]
    sq = pairwise_sq_dists(queries, points)
    for radius, nsample in [(0.01, 16), (0.02, 32)]:
        direct = ball_query(queries, points, radius, nsample)
        shared = ball_query(queries, points, radius, nsample, sq_dists=sq)
        assert torch.equal(direct, shared)


def test_nsample_larger_than_points_raises():
    with pytest.raises(ValueError):
        ball_query(torch.zeros(1, 2, 3), torch.zeros(1, 4, 3), 0.1, 5)


def test_gather_and_group_parity_and_gradient():
    torch.manual_seed(3)
    feats = torch.randn(2, 50, 7, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 50, (2, 12))
    nbr_idx = torch.randint(0, 50, (2, 12, 5))
    assert torch.equal(gather_points(feats, idx), gather_points_naive(feats, idx))
    assert torch.equal(group_points(feats, nbr_idx), group_points_naive(feats, nbr_idx))
    assert group_points(feats, nbr_idx).shape == (2, 12, 5, 7)
    torch.autograd.gradcheck(lambda f: group_points(f, nbr_idx), (feats,))
    torch.autograd.gradcheck(lambda f: gather_points(f, idx), (feats,))


class _QueryAndGroup(torch.nn.Module):
    """Ball query at two radii sharing one distance matrix, then grouping (one SA layer's ops)."""

    def forward(self, points, centre_idx):
        centres = gather_points(points, centre_idx)
        sq = pairwise_sq_dists(centres, points)
        small = ball_query(centres, points, 0.02, 16, sq_dists=sq)
        large = ball_query(centres, points, 0.04, 32, sq_dists=sq)
        return small, large, group_points(points, large) - centres.unsqueeze(2)


def test_onnx_export_matches_torch():
    torch.manual_seed(4)
    points = torch.randn(2, 1024, 3) * 0.05
    centre_idx = torch.stack([torch.randperm(1024)[:512].sort().values for _ in range(2)])
    module = _QueryAndGroup()
    names = ["points", "centre_idx", "small", "large", "grouped"]
    session = export_and_open(module, (points[:1], centre_idx[:1]), names[:2], names[2:])
    for batch in (1, 2):
        feeds = {"points": points[:batch].numpy(), "centre_idx": centre_idx[:batch].numpy()}
        outs = session.run(None, feeds)
        refs = module(points[:batch], centre_idx[:batch])
        np.testing.assert_array_equal(outs[0], refs[0].numpy())
        np.testing.assert_array_equal(outs[1], refs[1].numpy())
        np.testing.assert_allclose(outs[2], refs[2].numpy(), atol=1e-4, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(6)
    points = torch.randn(2, 256, 3) * 0.05
    queries = points[:, ::4]
    expected = ball_query(queries, points, 0.03, 16)
    got = ball_query(queries.cuda(), points.cuda(), 0.03, 16)
    assert got.is_cuda and torch.equal(got.cpu(), expected)
    feats = torch.randn(2, 256, 5)
    assert torch.equal(group_points(feats.cuda(), got).cpu(), group_points(feats, expected))
