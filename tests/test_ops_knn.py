"""kNN, three-NN and inverse-distance interpolation: known answers, naive twins, ONNX parity."""


import numpy as np
import pytest
import torch
from onnx_helpers import export_and_open

from mempose.model.ops.knn import (
    interpolate_features,
    interpolate_features_naive,
    knn,
    knn_naive,
    pairwise_sq_dists,
    pairwise_sq_dists_naive,
    three_interpolate,
    three_interpolate_weights,
    three_nn,
    three_nn_naive,
)


def _line(xs):
    pts = torch.zeros(1, len(xs), 3)
    pts[0, :, 0] = torch.tensor(xs)
    return pts


def test_pairwise_sq_dists_known_and_naive():
    query = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]])
    ref = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, -2.0, 1.0]]])
    expected = torch.tensor([[[1.0, 14.0, 5.0], [13.0, 0.0, 21.0]]])
    assert torch.equal(pairwise_sq_dists(query, ref), expected)
    torch.manual_seed(0)
    query, ref = torch.randn(2, 20, 3), torch.randn(2, 30, 3)
    # Same element-wise formula and order: bit-identical to the loop twin.
    assert torch.equal(pairwise_sq_dists(query, ref), pairwise_sq_dists_naive(query, ref))


def test_three_nn_known_answer():
    ref = _line([0.0, 1.0, 2.0, 3.0])
    dist, idx = three_nn(_line([0.875]), ref)
    assert idx.tolist() == [[[1, 0, 2]]]
    torch.testing.assert_close(dist, torch.tensor([[[0.125, 0.875, 1.125]]]))


def test_knn_nearest_first_and_naive_parity():
    torch.manual_seed(1)
    query, ref = torch.randn(2, 40, 3), torch.randn(2, 100, 3)
    for k in (1, 5, 16):
        near_sq, idx = knn(query, ref, k)
        assert near_sq.shape == idx.shape == (2, 40, k) and idx.dtype == torch.int64
        assert (near_sq[..., 1:] >= near_sq[..., :-1]).all()
        naive_sq, naive_idx = knn_naive(query, ref, k)
        assert torch.equal(idx, naive_idx)
        assert torch.equal(near_sq, naive_sq)
    # A precomputed distance matrix gives the same answer.
    near_sq, idx = knn(query, ref, 5, sq_dists=pairwise_sq_dists(query, ref))
    assert torch.equal(idx, knn_naive(query, ref, 5)[1])
    with pytest.raises(ValueError):
        knn(query, ref[:, :4], 5)


def test_three_nn_parity():
    torch.manual_seed(2)
    query, ref = torch.randn(2, 64, 3), torch.randn(2, 16, 3)
    dist, idx = three_nn(query, ref)
    naive_dist, naive_idx = three_nn_naive(query, ref)
    assert torch.equal(idx, naive_idx)
    torch.testing.assert_close(dist, naive_dist, atol=1e-7, rtol=0)


def test_weights_known_answer():
    dist = torch.tensor([[[1.0, 2.0, 4.0]]])
    # 1/d = 1, 1/2, 1/4 -> sum 7/4 -> 4/7, 2/7, 1/7 (the 1e-8 is far below float32 resolution here).
    expected = torch.tensor([[[4.0, 2.0, 1.0]]]) / 7
    torch.testing.assert_close(three_interpolate_weights(dist), expected)
    weights = three_interpolate_weights(torch.rand(3, 50, 3))
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 50))


def test_interpolation_reproduces_features_on_reference_points():
    torch.manual_seed(3)
    ref = torch.randn(2, 32, 3)
    ref_feats = torch.randn(2, 32, 6)
    # Querying the reference points themselves: distance 0 -> weight ~1 -> the point's own feature.
    out = interpolate_features(ref, ref, ref_feats)
    torch.testing.assert_close(out, ref_feats, atol=1e-5, rtol=0)


def test_interpolation_parity_and_gradient():
    torch.manual_seed(4)
    query, ref = torch.randn(2, 48, 3), torch.randn(2, 12, 3)
    ref_feats = torch.randn(2, 12, 5)
    out = interpolate_features(query, ref, ref_feats)
    assert out.shape == (2, 48, 5)
    naive = interpolate_features_naive(query, ref, ref_feats)
    torch.testing.assert_close(out, naive, atol=1e-5, rtol=0)
    # Linear in the features: gradcheck in float64 through gather + weighted sum.
    dist, idx = three_nn(query.double(), ref.double())
    weight = three_interpolate_weights(dist)
    feats64 = ref_feats.double().requires_grad_()
    torch.autograd.gradcheck(lambda f: three_interpolate(f, idx, weight), (feats64,))
    # Distances carry no gradient (like the CUDA op).
    query_req = query.clone().requires_grad_()
    assert not three_nn(query_req, ref)[0].requires_grad


class _InterpAndKnn(torch.nn.Module):
    def forward(self, query, ref, ref_feats):
        near_sq, idx = knn(query, ref, 16)
        return interpolate_features(query, ref, ref_feats), near_sq, idx


def test_onnx_export_matches_torch():
    torch.manual_seed(5)
    query, ref, ref_feats = torch.randn(2, 256, 3), torch.randn(2, 64, 3), torch.randn(2, 64, 32)
    module = _InterpAndKnn()
    names = ["query", "ref", "ref_feats", "interp", "near_sq", "idx"]
    session = export_and_open(module, (query[:1], ref[:1], ref_feats[:1]), names[:3], names[3:])
    for batch in (1, 2):
        feeds = {
            "query": query[:batch].numpy(),
            "ref": ref[:batch].numpy(),
            "ref_feats": ref_feats[:batch].numpy(),
        }
        outs = session.run(None, feeds)
        refs = module(query[:batch], ref[:batch], ref_feats[:batch])
        np.testing.assert_allclose(outs[0], refs[0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(outs[1], refs[1].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_array_equal(outs[2], refs[2].numpy())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(6)
    query, ref, ref_feats = torch.randn(2, 128, 3), torch.randn(2, 32, 3), torch.randn(2, 32, 8)
    dist, idx = three_nn(query.cuda(), ref.cuda())
    assert torch.equal(idx.cpu(), three_nn(query, ref)[1])
    out = interpolate_features(query.cuda(), ref.cuda(), ref_feats.cuda())
    expected = interpolate_features(query, ref, ref_feats)
    torch.testing.assert_close(out.cpu(), expected, atol=1e-5, rtol=0)
