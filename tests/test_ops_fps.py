"""Farthest point sampling: NumPy runtime, torch, plain-loop twin and open3d give one chain."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from mempose.geometry import fps as np_fps
from mempose.model.ops import fps as torch_fps

CHAIN = (512, 256, 128, 64)


def _random_cloud(seed=0, n=1024):
    return (np.random.default_rng(seed).normal(size=(n, 3)) * 0.05).astype(np.float32)


def _resampled_cloud(num_unique, seed=1, n=1024):
    """num_unique distinct points drawn with replacement to n rows (exact duplicates)."""
    rng = np.random.default_rng(seed)
    unique = (rng.uniform(-0.1, 0.1, size=(num_unique, 3))).astype(np.float32)
    rows = np.concatenate([np.arange(num_unique), rng.integers(0, num_unique, n - num_unique)])
    return unique[rng.permutation(rows)]


def _grid_cloud(shuffle_seed=None):
    """16 x 16 x 4 grid with spacing 1/64 m: every coordinate, difference and square is exact, so
    distances tie exactly and the lowest-index rule decides."""
    axes = np.meshgrid(np.arange(16), np.arange(16), np.arange(4), indexing="ij")
    grid = (np.stack(axes, -1).reshape(-1, 3) / 64.0).astype(np.float32)
    if shuffle_seed is not None:
        grid = grid[np.random.default_rng(shuffle_seed).permutation(len(grid))]
    return grid


CLOUDS = {
    "random": _random_cloud(),
    "duplicates_300_of_1024": _resampled_cloud(300),
    "grid_ties": _grid_cloud(),
    "grid_ties_shuffled": _grid_cloud(shuffle_seed=3),
    "only_100_unique": _resampled_cloud(100, seed=2),
}


def _naive_chain(points, npoints=CHAIN):
    chain, level = [], points
    for npoint in npoints:
        idx = np_fps.farthest_point_sample_naive(level, npoint)
        chain.append(idx)
        level = level[idx]
    return chain


def _rounding_order_triples(count=20, seed=0):
    """Float32 triples p for which (x^2 + y^2) + z^2 and x^2 + (y^2 + z^2) rank p against its
    coordinate rotation q = (z, x, y) differently. Returns (p, q, canonical winner 1 or 2)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, size=(200_000, 3)).astype(np.float32).astype(np.float64)
    q = p[:, [2, 0, 1]]
    sq = p * p
    sq_q = q * q
    left_p, left_q = (sq[:, 0] + sq[:, 1]) + sq[:, 2], (sq_q[:, 0] + sq_q[:, 1]) + sq_q[:, 2]
    right_p, right_q = sq[:, 0] + (sq[:, 1] + sq[:, 2]), sq_q[:, 0] + (sq_q[:, 1] + sq_q[:, 2])
    win_left = np.where(left_p >= left_q, 1, 2)
    win_right = np.where(right_p >= right_q, 1, 2)
    rows = np.flatnonzero(win_left != win_right)[:count]
    assert len(rows) == count
    return [(p[r], q[r], int(win_left[r])) for r in rows]


# ---------------------------------------------------------------------------------------------
# Hand-made inputs with known answers
# ---------------------------------------------------------------------------------------------


def test_known_answer_on_a_line():
    # x = 0, 1, 3, 2, 10: start 0 -> farthest is 10 (idx 4) -> min-dists 1, 9, 4 -> idx 2.
    pts = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [2, 0, 0], [10, 0, 0]], np.float32)
    expected = np.array([0, 2, 4])
    np.testing.assert_array_equal(np_fps.farthest_point_sample(pts, 3), expected)
    np.testing.assert_array_equal(np_fps.farthest_point_sample_naive(pts, 3), expected)
    got = torch_fps.farthest_point_sample(torch.from_numpy(pts)[None], 3)
    assert got.dtype == torch.int64 and got.tolist() == [expected.tolist()]


def test_known_answer_ties_and_repeats():
    # Two locations, each twice. The far location's lowest index (2) wins the tie; then every
    # min-distance is 0 and argmax's first-max rule picks index 0 again.
    pts = np.array([[0, 0, 0], [0, 0, 0], [1, 1, 1], [1, 1, 1]], np.float32)
    expected = [0, 0, 2]
    assert np_fps.farthest_point_sample(pts, 3).tolist() == expected
    assert np_fps.farthest_point_sample_naive(pts, 3).tolist() == expected
    assert torch_fps.farthest_point_sample(torch.from_numpy(pts)[None], 3).tolist() == [expected]
    # npoint > N follows the same rule.
    assert np_fps.farthest_point_sample(pts, 6).tolist() == [0, 0, 0, 0, 0, 2]


def test_equidistant_tie_goes_to_lowest_index():
    # Points 1..4 all at squared distance 1 from the start: index 1 wins.
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, 1]], np.float32)
    assert np_fps.farthest_point_sample(pts, 2).tolist() == [0, 1]
    assert torch_fps.farthest_point_sample(torch.from_numpy(pts)[None], 2).tolist() == [[0, 1]]


def test_summation_order_is_left_to_right():
    # Clouds {origin, p, q} where only the summation order decides which of p, q is farther.
    for p, q, winner in _rounding_order_triples():
        pts = np.stack([np.zeros(3), p, q]).astype(np.float32)
        expected = [0, winner]
        assert np_fps.farthest_point_sample(pts, 2).tolist() == expected
        assert np_fps.farthest_point_sample_naive(pts, 2).tolist() == expected
        got = torch_fps.farthest_point_sample(torch.from_numpy(pts)[None], 2)
        assert got.tolist() == [expected]


def test_float64_input_is_rounded_to_float32_first():
    pts64 = np.random.default_rng(5).normal(size=(300, 3)) * 0.05
    pts32 = pts64.astype(np.float32)
    np.testing.assert_array_equal(
        np_fps.farthest_point_sample(pts64, 100), np_fps.farthest_point_sample(pts32, 100)
    )
    got64 = torch_fps.farthest_point_sample(torch.from_numpy(pts64)[None], 100)
    got32 = torch_fps.farthest_point_sample(torch.from_numpy(pts32)[None], 100)
    assert torch.equal(got64, got32)


# ---------------------------------------------------------------------------------------------
# Parity: NumPy vs torch vs naive on whole chains
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_chain_parity_numpy_torch_naive(name):
    pts = CLOUDS[name]
    chain_np = np_fps.fps_index_chain(pts)
    chain_torch = torch_fps.fps_index_chain(torch.from_numpy(pts)[None])
    chain_naive = _naive_chain(pts)
    for level, npoint in enumerate(CHAIN):
        assert chain_np[level].shape == (npoint,) and chain_np[level].dtype == np.int64
        assert chain_torch[level].shape == (1, npoint) and chain_torch[level].dtype == torch.int64
        np.testing.assert_array_equal(chain_np[level], chain_naive[level])
        np.testing.assert_array_equal(chain_np[level], chain_torch[level][0].numpy())
        assert np.all(np.diff(chain_np[level]) >= 0), "levels are sorted ascending"
        assert chain_np[level].max() < (1024 if level == 0 else CHAIN[level - 1])


def test_batched_numpy_and_torch_equal_per_cloud():
    names = sorted(CLOUDS)
    stacked = np.stack([CLOUDS[n] for n in names])
    chain_np = np_fps.fps_index_chain(stacked)
    chain_torch = torch_fps.fps_index_chain(torch.from_numpy(stacked))
    for b, name in enumerate(names):
        single = np_fps.fps_index_chain(CLOUDS[name])
        for level in range(len(CHAIN)):
            np.testing.assert_array_equal(chain_np[level][b], single[level])
            np.testing.assert_array_equal(chain_torch[level][b].numpy(), single[level])


def test_fewer_unique_points_than_samples():
    """100 distinct locations, 512 samples: the first-picked index of every location, then 0s."""
    pts = CLOUDS["only_100_unique"]
    idx = np_fps.farthest_point_sample(pts, 512)
    _, first_rows = np.unique(pts, axis=0, return_index=True)
    distinct = np.unique(idx)
    # Equal min-distances among duplicates resolve to the lowest index: each location's first row.
    np.testing.assert_array_equal(distinct, np.sort(first_rows))
    assert 0 in first_rows
    assert np.count_nonzero(idx == 0) == 512 - 100 + 1
    np.testing.assert_array_equal(idx[: 512 - 100 + 1], 0)


def test_chain_indexes_previous_level():
    pts = CLOUDS["random"]
    chain = np_fps.fps_index_chain(pts)
    level_pts = pts
    for level, idx in enumerate(chain):
        direct = np_fps.farthest_point_sample(level_pts, CHAIN[level])
        np.testing.assert_array_equal(idx, direct)
        level_pts = level_pts[idx]


def test_bad_arguments():
    with pytest.raises(ValueError):
        np_fps.farthest_point_sample(np.zeros((10, 2), np.float32), 4)
    with pytest.raises(ValueError):
        np_fps.farthest_point_sample(np.zeros((10, 3), np.float32), 0)
    with pytest.raises(ValueError):
        np_fps.farthest_point_sample(np.zeros((10, 3), np.float32), 4, backend="cuda")
    with pytest.raises(ValueError):
        torch_fps.farthest_point_sample(torch.zeros(10, 3), 4)


def test_runtime_module_does_not_import_torch():
    code = "import sys, mempose.geometry.fps; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_torch_cuda_matches_numpy():
    stacked = np.stack([CLOUDS[n] for n in sorted(CLOUDS)])
    chain_np = np_fps.fps_index_chain(stacked)
    chain_cuda = torch_fps.fps_index_chain(torch.from_numpy(stacked).cuda())
    for a, b in zip(chain_np, chain_cuda):
        assert b.is_cuda
        np.testing.assert_array_equal(a, b.cpu().numpy())


# ---------------------------------------------------------------------------------------------
# open3d backend: offered only because it reproduces the canonical chain in every case here
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_open3d_backend_matches_numpy(name):
    pytest.importorskip("open3d")
    pts = CLOUDS[name]
    chain_np = np_fps.fps_index_chain(pts)
    chain_o3d = np_fps.fps_index_chain(pts, backend="open3d")
    for a, b in zip(chain_np, chain_o3d):
        assert b.dtype == np.int64
        np.testing.assert_array_equal(a, b)


def test_open3d_backend_small_cases():
    pytest.importorskip("open3d")
    for p, q, winner in _rounding_order_triples():
        pts = np.stack([np.zeros(3), p, q]).astype(np.float32)
        assert np_fps.farthest_point_sample(pts, 2, backend="open3d").tolist() == [0, winner]
    pts = np.array([[0, 0, 0], [0, 0, 0], [1, 1, 1], [1, 1, 1]], np.float32)
    assert np_fps.farthest_point_sample(pts, 3, backend="open3d").tolist() == [0, 0, 2]
    # npoint >= N goes through NumPy (open3d would return the whole cloud, ignoring repeats).
    assert np_fps.farthest_point_sample(pts, 4, backend="open3d").tolist() == [0, 0, 0, 2]
    stacked = np.stack([CLOUDS["random"], CLOUDS["only_100_unique"]])
    np.testing.assert_array_equal(
        np_fps.farthest_point_sample(stacked, 512, backend="open3d"),
        np_fps.farthest_point_sample(stacked, 512),
    )


def test_open3d_raw_output_differs_when_locations_run_out():
    """Documents why the backend pads: raw open3d returns fewer points once locations run out."""
    o3d = pytest.importorskip("open3d")
    pts = CLOUDS["only_100_unique"].astype(np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert len(cloud.farthest_point_down_sample(512, start_index=0).points) == 100
