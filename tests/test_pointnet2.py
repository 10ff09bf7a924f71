"""PointNet2MSG: spec widths, FPS-chain equivalence, permutations, ONNX parity, training step."""


import numpy as np
import onnx
import pytest
import torch
from onnx_helpers import export_onnx

from mempose.geometry.fps import fps_index_chain as numpy_fps_chain
from mempose.model.pointnet2 import PointNet2MSG
from mempose.runtime.ort_env import open_session

# agpose_spec.md section 3, with the input width of every SharedMLP written out.
SPEC_SA_MLPS = [[3, 16, 16, 32], [67, 32, 32, 64], [131, 64, 64, 128], [259, 128, 128, 256]]
SPEC_FP_MLPS = [[768, 512, 512], [640, 256, 256], [320, 256, 256], [256, 128, 128]]

#: A tiny preset whose balls hold every point of the searched level (nsample = level size), so the
#: "first nsample in point order" rule never drops a point and the output is order-equivariant.
FULL_BALL_PRESET = dict(
    npoints=(32, 16, 8, 4),
    radii=((0.02, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, 0.4)),
    nsamples=((64, 64), (32, 32), (16, 16), (8, 8)),
    sa_mlps=(((8,), (8,)), ((8,), (8,)), ((16,), (16,)), ((16,), (16,))),
    fp_mlps=((16,), (16,), (16,), (12,)),
    num_input_points=64,
)


def _cloud(batch, n=1024, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(batch, n, 3)) * np.array([0.05, 0.04, 0.03])
    return (pts - pts.mean(axis=1, keepdims=True)).astype(np.float32)


def _chain(points_np, npoints=(512, 256, 128, 64)):
    return [torch.from_numpy(idx) for idx in numpy_fps_chain(points_np, npoints)]


#: Default geometry (N, npoints, radii, nsamples) with 4x narrower MLPs: same ops, cheaper tests.
NARROW_PRESET = dict(
    sa_mlps=(((4, 4, 8),) * 2, ((8, 8, 16),) * 2, ((16, 16, 32),) * 2, ((32, 32, 64),) * 2),
    fp_mlps=((128, 128), (64, 64), (64, 64), (32, 32)),
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PointNet2MSG().eval()


@pytest.fixture(scope="module")
def narrow_model():
    torch.manual_seed(1)
    return PointNet2MSG(**NARROW_PRESET).eval()


@pytest.fixture(scope="module")
def cloud_and_output(model):
    """A B=2 cloud, its NumPy FPS chain and the default model's output (computed once)."""
    pts = _cloud(2)
    chain = _chain(pts)
    with torch.no_grad():
        out = model(torch.from_numpy(pts), chain)
    return pts, chain, out


def test_widths_match_spec(model):
    sa_convs = [
        [m for m in mlp.modules() if isinstance(m, torch.nn.Conv2d)]
        for sa in model.sa_layers
        for mlp in sa.mlps
    ]
    for level, widths in enumerate(SPEC_SA_MLPS):
        for convs in sa_convs[2 * level : 2 * level + 2]:
            assert [c.in_channels for c in convs] + [convs[-1].out_channels] == widths
            assert all(c.bias is None and c.kernel_size == (1, 1) for c in convs)
    for fp, widths in zip(model.fp_layers, SPEC_FP_MLPS):
        convs = [m for m in fp.modules() if isinstance(m, torch.nn.Conv1d)]
        assert [c.in_channels for c in convs] + [convs[-1].out_channels] == widths
    # Hand count: bias-free conv weights plus BN weight and bias per output channel.
    expected = 0
    for widths in [w for w in SPEC_SA_MLPS for _ in range(2)] + SPEC_FP_MLPS:
        expected += sum(a * b + 2 * b for a, b in zip(widths[:-1], widths[1:]))
    assert sum(p.numel() for p in model.parameters()) == expected
    assert model.out_channels == 128


def test_output_shape_and_fps_chain_equivalence(model, cloud_and_output):
    pts, _, out_given = cloud_and_output
    with torch.no_grad():
        out_internal = model(torch.from_numpy(pts))  # torch FPS inside the module
    assert out_given.shape == (2, 1024, 128) and out_given.dtype == torch.float32
    assert torch.equal(out_given, out_internal)


def test_coarsest_level_row_order_does_not_matter(narrow_model):
    # The 64 coarsest centres are only FP interpolation sources: their row order is irrelevant.
    pts = _cloud(1, seed=1)
    points = torch.from_numpy(pts)
    chain = _chain(pts)
    shuffled = chain[:3] + [chain[3][:, torch.randperm(64)]]
    with torch.no_grad():
        out = narrow_model(points, chain)
        torch.testing.assert_close(narrow_model(points, shuffled), out, atol=1e-5, rtol=0)


def test_batch_order_equivariance(narrow_model):
    pts = _cloud(2, seed=2)
    points = torch.from_numpy(pts)
    chain = _chain(pts)
    with torch.no_grad():
        out = narrow_model(points, chain)
        out_swapped = narrow_model(points.flip(0), [idx.flip(0) for idx in chain])
    assert out.shape == (2, 1024, 32)
    torch.testing.assert_close(out_swapped, out.flip(0), atol=1e-5, rtol=0)


def test_input_order_equivariance_with_full_balls():
    torch.manual_seed(3)
    net = PointNet2MSG(**FULL_BALL_PRESET).eval()
    pts = _cloud(1, n=64, seed=3) * 2.0
    chain = _chain(pts, FULL_BALL_PRESET["npoints"])
    perm = torch.randperm(64)
    inverse = torch.argsort(perm)
    # Same centres in the same rows, addressed through the permuted cloud.
    permuted_chain = [inverse[chain[0]]] + chain[1:]
    points = torch.from_numpy(pts)
    with torch.no_grad():
        out = net(points, chain)
        out_perm = net(points[:, perm], permuted_chain)
    assert out.shape == (1, 64, 12)
    torch.testing.assert_close(out_perm, out[:, perm], atol=1e-5, rtol=0)


def test_bad_configs_raise():
    with pytest.raises(ValueError):
        PointNet2MSG(npoints=(512, 256, 128))  # one level short
    with pytest.raises(ValueError):
        PointNet2MSG(nsamples=((16, 32), (16, 32), (16, 32), (16, 200)))  # 200 > 128 points
    with pytest.raises(ValueError):
        PointNet2MSG(radii=((0.01,), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16)))  # scales mismatch
    with pytest.raises(ValueError):
        PointNet2MSG(npoints=(512, 256, 128, 2), nsamples=((16, 32),) * 3 + ((2, 2),))


def test_onnx_export_matches_torch(model, cloud_and_output):
    pts, chain, expected = cloud_and_output
    names = ["points", "fps_idx0", "fps_idx1", "fps_idx2", "fps_idx3"]
    blob = export_onnx(model, (torch.from_numpy(pts[:1]), tuple(idx[:1] for idx in chain)), names, ["point_feats"])
    graph = onnx.load_from_string(blob).graph
    assert [i.name for i in graph.input] == names
    assert {node.domain for node in graph.node} <= {"", "ai.onnx"}, "no custom ops"
    assert not {"Loop", "If"} & {node.op_type for node in graph.node}
    session = open_session(blob)
    for batch in (1, 2):
        feeds = {"points": pts[:batch]}
        feeds.update({n: idx[:batch].numpy() for n, idx in zip(names[1:], chain)})
        (got,) = session.run(None, feeds)
        assert got.shape == (batch, 1024, 128)
        # Eval mode treats samples independently, so the B=2 torch output serves both batches.
        np.testing.assert_allclose(got, expected[:batch].numpy(), atol=1e-4, rtol=0)


def test_training_step_reaches_every_parameter():
    torch.manual_seed(5)
    net = PointNet2MSG().train()
    pts = _cloud(1, seed=5)
    points = torch.from_numpy(pts)
    chain = _chain(pts)
    target = torch.randn(1, 1024, 128)
    out_before = net(points, chain)
    loss = torch.nn.functional.mse_loss(out_before, target)
    loss.backward()
    for name, param in net.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    torch.optim.SGD(net.parameters(), lr=0.1).step()
    with torch.no_grad():
        out_after = net(points, chain)
    assert not torch.allclose(out_after, out_before.detach())
    assert torch.nn.functional.mse_loss(out_after, target) < loss


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(model, cloud_and_output):
    pts, chain, expected = cloud_and_output
    net = PointNet2MSG().eval()
    net.load_state_dict(model.state_dict())
    net.cuda()
    with torch.no_grad():
        out_given = net(torch.from_numpy(pts).cuda(), [idx.cuda() for idx in chain])
        out_internal = net(torch.from_numpy(pts).cuda())  # torch FPS on the GPU
    assert torch.equal(out_given, out_internal)
    torch.testing.assert_close(out_given.cpu(), expected, atol=1e-4, rtol=0)
