"""mempose.data.preprocess: crop rule, depth filling, back-projection, choose mapping, sampling."""
from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from mempose.data import preprocess as pp
from mempose.data.preprocess import (
    CAMERA25,
    REAL275,
    InstanceError,
    Intrinsics,
    backproject,
    fill_missing_depth,
    grid_choose_idx,
    instance_inputs,
    normalise_rgb,
    prepare_depth,
    sample_pixels,
    square_crop_box,
)
from mempose.runtime.manifest import CAMERA_INTRINSICS, REAL275_INTRINSICS, RGB_MEAN, RGB_STD


# ------------------------------------------------------------------------------------ intrinsics
def test_intrinsics_constants_match_the_manifest():
    assert REAL275.to_dict() == REAL275_INTRINSICS
    assert CAMERA25.to_dict() == CAMERA_INTRINSICS
    assert Intrinsics.REAL275 is REAL275 and Intrinsics.CAMERA25 is CAMERA25
    k = CAMERA25.as_matrix()
    np.testing.assert_allclose(k, [[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1]])


def test_intrinsics_validation():
    with pytest.raises(ValueError, match="positive"):
        Intrinsics(0.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError, match="finite"):
        Intrinsics(float("nan"), 500.0, 320.0, 240.0)
    assert Intrinsics.from_mapping({"fx": 1, "fy": 2, "cx": 3, "cy": 4, "depth_scale": 0.001}) == Intrinsics(1, 2, 3, 4)


# -------------------------------------------------------------------------------------- crop rule
@pytest.mark.parametrize(
    "bbox, expected",
    [
        ((100, 200, 150, 260), (85, 190, 165, 270)),  # max(50, 60) = 60 -> side 80, centre (125, 230)
        ((100, 200, 140, 240), (80, 180, 160, 260)),  # exactly 40 -> (1 + 1) * 40 = 80
        ((100, 200, 139, 239), (99, 199, 139, 239)),  # 39 -> side 40, centre (119, 219)
        ((10, 10, 21, 21), (0, 0, 40, 40)),  # centre (15, 15) -> (-5, -5) shifted to the corner
        ((0, 0, 480, 640), (20, 100, 460, 540)),  # 680 capped at 440, centred
        ((470, 630, 480, 640), (440, 600, 480, 640)),  # bottom-right corner: shifted up and left
        ((0, 600, 30, 640), (0, 560, 80, 640)),  # top-right corner: side 80, centre (15, 620)
        ((300, 0, 479, 100), (280, 0, 480, 200)),  # side 200, centre (389, 50): up by 9, right by 50
    ],
)
def test_square_crop_box_hand_cases(bbox, expected):
    assert square_crop_box(bbox) == expected


def test_square_crop_box_properties_on_random_boxes():
    rng = np.random.default_rng(0)
    for _ in range(500):
        y1, y2 = np.sort(rng.integers(0, 481, size=2))
        x1, x2 = np.sort(rng.integers(0, 641, size=2))
        if y2 == y1 or x2 == x1:
            continue
        top, left, bottom, right = square_crop_box((y1, x1, y2, x2))
        side = bottom - top
        assert side == right - left
        assert side == min((max(y2 - y1, x2 - x1) // 40 + 1) * 40, 440)
        assert 0 <= top and bottom <= 480 and 0 <= left and right <= 640
        # away from the borders the window is centred on the integer box centre
        centre_r, centre_c = (y1 + y2) // 2, (x1 + x2) // 2
        if side // 2 <= centre_r <= 480 - side // 2:
            assert top == centre_r - side // 2
        if side // 2 <= centre_c <= 640 - side // 2:
            assert left == centre_c - side // 2


def test_square_crop_box_small_image_and_bad_boxes():
    # an image smaller than 440 caps the side at its shorter edge (beyond AG-Pose, never hit at 640x480)
    assert square_crop_box((0, 0, 200, 300), image_hw=(240, 320)) == (0, 30, 240, 270)
    with pytest.raises(InstanceError, match="empty"):
        square_crop_box((10, 10, 10, 20))
    with pytest.raises(InstanceError):
        square_crop_box((1, 2, 3))


# ------------------------------------------------------------------------------------ depth fill
def _rows_below_top_loop(valid: np.ndarray) -> np.ndarray:
    out = np.ones(valid.shape, dtype=bool)
    for col in range(valid.shape[1]):
        top = 0
        for row in range(valid.shape[0]):
            if valid[row, col]:
                top = row
                break
        out[:top, col] = False
    return out


def test_top_mask_matches_loop_twin():
    rng = np.random.default_rng(1)
    valid = rng.random((37, 53)) > 0.9
    valid[:, 5] = False  # a column without any valid pixel stays all True
    np.testing.assert_array_equal(pp._rows_below_top(valid), _rows_below_top_loop(valid))


def test_fill_keeps_a_complete_plane_and_fills_small_holes():
    depth = np.full((120, 160), 0.8, dtype=np.float32)
    holes = depth.copy()
    holes[40:46, 60:66] = 0.0
    holes[80, 10:150:7] = np.nan
    before = holes.copy()
    filled = fill_missing_depth(holes)
    np.testing.assert_array_equal(holes[~np.isnan(before)], before[~np.isnan(before)])  # input untouched
    assert filled.dtype == np.float32 and filled.shape == depth.shape
    np.testing.assert_allclose(fill_missing_depth(depth), depth, atol=1e-6)
    np.testing.assert_allclose(filled, depth, atol=1e-6)


def test_fill_prefers_the_nearer_surface_and_leaves_the_top_empty():
    depth = np.zeros((100, 100), dtype=np.float32)
    depth[30:, :50] = 0.5  # near object on the left
    depth[30:, 50:] = 1.5  # far wall on the right
    depth[60:66, 47:53] = 0.0  # hole on the boundary
    filled = fill_missing_depth(depth)
    # the first dilation grows surfaces by its kernel radius (3 px for the near band), no further up
    assert np.all(filled[:27] == 0.0) and np.all(filled[27, :50] > 0) and np.all(filled[27, 50:] == 0)
    hole = filled[60:66, 47:53]
    assert np.all((hole >= 0.5 - 1e-5) & (hole <= 1.5 + 1e-5))
    # dilating the inverted depth spreads the *near* value into the boundary hole
    np.testing.assert_allclose(filled[60:66, 47:49], 0.5, atol=1e-5)
    assert np.all(filled[60:66, 49] < 0.52)
    np.testing.assert_allclose(filled[35:, 60:], 1.5, atol=1e-5)
    np.testing.assert_allclose(filled[35:, :40], 0.5, atol=1e-5)


def test_fill_drops_depth_beyond_max_depth():
    depth = np.full((60, 60), 3.5, dtype=np.float32)
    assert np.all(fill_missing_depth(depth) == 0.0)  # AG-Pose's 3 m inversion offset, documented
    np.testing.assert_allclose(fill_missing_depth(depth, max_depth=8.0), depth, atol=1e-5)


def test_prepare_depth_is_read_only_and_cleans_nan():
    depth = np.full((48, 64), 0.7, dtype=np.float32)
    depth[5, 5] = np.nan
    first = prepare_depth(depth)
    assert np.array_equal(prepare_depth(depth.copy()), first) and not first.flags.writeable
    assert first[5, 5] == pytest.approx(0.7)
    raw = prepare_depth(depth, fill_holes=False)
    assert raw[5, 5] == 0.0 and np.isnan(depth[5, 5]) and not raw.flags.writeable


# ---------------------------------------------------------------------------- back-projection
def test_backproject_hand_computed():
    intr = Intrinsics(500.0, 400.0, 320.0, 240.0)
    depth = np.zeros((480, 640), dtype=np.float32)
    depth[250, 330] = 2.0
    depth[240, 320] = 1.0
    depth[0, 0] = 0.5
    points = backproject(depth, intr, np.array([250, 240, 0]), np.array([330, 320, 0]))
    expected = [[0.04, 0.05, 2.0], [0.0, 0.0, 1.0], [-320 * 0.5 / 500, -240 * 0.5 / 400, 0.5]]
    assert points.dtype == np.float32
    np.testing.assert_allclose(points, expected, atol=1e-7)


def test_backproject_matches_loop_twin():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.2, 2.0, size=(48, 64)).astype(np.float32)
    rows = rng.integers(0, 48, 200)
    cols = rng.integers(0, 64, 200)
    intr = REAL275
    points = backproject(depth, intr, rows, cols)
    for i in range(200):
        z = float(depth[rows[i], cols[i]])
        ref = [(cols[i] - intr.cx) * z / intr.fx, (rows[i] - intr.cy) * z / intr.fy, z]
        np.testing.assert_allclose(points[i], ref, rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------------------- choose / rgb
def test_grid_choose_idx_hand_case_and_loop_twin():
    assert grid_choose_idx(np.array([10]), np.array([5]), 80)[0] == 28 * 224 + 14  # ratio 2.8
    assert grid_choose_idx(np.array([439]), np.array([439]), 440)[0] == 223 * 224 + 223
    for side in (40, 80, 120, 440):
        rows, cols = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
        got = grid_choose_idx(rows.ravel(), cols.ravel(), side)
        ratio = 224 / side
        ref = [math.floor(r * ratio) * 224 + math.floor(c * ratio) for r, c in zip(rows.ravel(), cols.ravel())]
        np.testing.assert_array_equal(got, ref)
        assert got.dtype == np.int64 and got.min() >= 0 and got.max() < 224 * 224


def test_normalise_rgb_values_and_layout():
    crop = np.zeros((4, 4, 3), dtype=np.uint8)
    crop[0, 1] = (255, 0, 128)
    out = normalise_rgb(crop)
    assert out.shape == (3, 4, 4) and out.dtype == np.float32
    for c, value in enumerate((255, 0, 128)):
        assert out[c, 0, 1] == pytest.approx((value / 255 - RGB_MEAN[c]) / RGB_STD[c], abs=1e-6)
        assert out[c, 3, 3] == pytest.approx(-RGB_MEAN[c] / RGB_STD[c], abs=1e-6)
    with pytest.raises(ValueError):
        normalise_rgb(crop.astype(np.float32))


# ----------------------------------------------------------------------------------- sampling
def test_sample_pixels_replacement_rule_and_determinism():
    few = sample_pixels(500, 1024, np.random.default_rng(3))
    assert few.shape == (1024,) and few.dtype == np.int64
    assert few.min() >= 0 and few.max() < 500 and len(np.unique(few)) < 1024  # with replacement
    many = sample_pixels(3000, 1024, np.random.default_rng(3))
    assert len(np.unique(many)) == 1024 and many.max() < 3000  # without replacement
    exact = sample_pixels(1024, 1024, np.random.default_rng(4))
    assert len(np.unique(exact)) < 1024  # == N still samples with replacement (AG-Pose: <=)
    np.testing.assert_array_equal(sample_pixels(3000, 1024, np.random.default_rng(3)), many)
    assert not np.array_equal(sample_pixels(3000, 1024, np.random.default_rng(5)), many)


def _scene(valid_pixels: int | None = None):
    """640x480 frame: a 60x80 box at 0.6 m (mask) in front of a 1.2 m wall; textured RGB."""
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    depth = np.full((480, 640), 1.2, dtype=np.float32)
    mask = np.zeros((480, 640), dtype=bool)
    mask[200:260, 300:380] = True
    depth[mask] = 0.6
    return rgb, depth, mask, (200, 300, 260, 380)


def _instance_inputs_twin(rgb, depth, mask, bbox, intr, num_points, image_size, rng):
    """Plain-loop reference of instance_inputs (no hole filling)."""
    y1, x1, y2, x2 = square_crop_box(bbox, rgb.shape[:2])
    side = y2 - y1
    candidates = []
    for r in range(y1, y2):
        for c in range(x1, x2):
            if mask[r, c] and depth[r, c] > 0:
                candidates.append((r, c))
    picks = rng.choice(len(candidates), size=num_points, replace=len(candidates) <= num_points)
    points, choose = [], []
    ratio = image_size / side
    for p in picks:
        r, c = candidates[p]
        z = float(depth[r, c])
        points.append([(c - intr.cx) * z / intr.fx, (r - intr.cy) * z / intr.fy, z])
        choose.append(math.floor((r - y1) * ratio) * image_size + math.floor((c - x1) * ratio))
    crop = cv2.resize(np.ascontiguousarray(rgb[y1:y2, x1:x2]), (image_size, image_size), interpolation=cv2.INTER_LINEAR)
    mean, std = np.array(RGB_MEAN), np.array(RGB_STD)
    rgb_norm = ((crop / 255.0 - mean) / std).transpose(2, 0, 1)
    return np.array(points), np.array(choose), rgb_norm, len(candidates)


@pytest.mark.parametrize("holes", [0, 4000])
def test_instance_inputs_matches_loop_twin(holes):
    rgb, depth, mask, bbox = _scene()
    if holes:  # punch holes so that fewer than N pixels are valid -> with replacement
        flat = np.flatnonzero(mask)
        depth.ravel()[flat[:holes]] = 0.0
    out = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(11), fill_holes=False)
    points, choose, rgb_ref, num_valid = _instance_inputs_twin(rgb, depth, mask, bbox, REAL275, 1024, 224,
                                                               np.random.default_rng(11))
    assert out["num_valid"] == num_valid == 4800 - holes
    assert out["crop_box"] == square_crop_box(bbox)
    assert out["points"].shape == (1024, 3) and out["points"].dtype == np.float32
    assert out["choose_idx"].shape == (1024,) and out["choose_idx"].dtype == np.int64
    assert out["rgb"].shape == (3, 224, 224) and out["rgb"].dtype == np.float32
    np.testing.assert_allclose(out["points"], points, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(out["choose_idx"], choose)
    np.testing.assert_allclose(out["rgb"], rgb_ref, atol=1e-5)
    # a repeated pixel repeats both its point and its grid index
    pixels = out["pixel_rows"] * 640 + out["pixel_cols"]
    _, first, inverse = np.unique(pixels, return_index=True, return_inverse=True)
    np.testing.assert_array_equal(out["points"], out["points"][first][inverse])
    np.testing.assert_array_equal(out["choose_idx"], out["choose_idx"][first][inverse])
    assert (len(np.unique(pixels)) < 1024) == (num_valid <= 1024)


def test_instance_inputs_deterministic_and_seed_dependent():
    rgb, depth, mask, bbox = _scene()
    a = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(5))
    b = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(5))
    c = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(6))
    for key in ("rgb", "points", "choose_idx"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["choose_idx"], c["choose_idx"])


def test_instance_inputs_fills_holes_by_default():
    rgb, depth, mask, bbox = _scene()
    depth[220:226, 320:326] = 0.0  # a small dropout inside the object
    raw = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(0), fill_holes=False)
    filled = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(0))
    assert raw["num_valid"] == 4800 - 36 and filled["num_valid"] == 4800
    np.testing.assert_allclose(filled["points"][:, 2], 0.6, atol=1e-5)


def test_instance_inputs_too_few_points_and_nan_depth():
    rgb, depth, mask, bbox = _scene()
    depth[mask] = np.nan  # NaN = no depth
    keep = np.argwhere(mask)[:7]
    depth[keep[:, 0], keep[:, 1]] = 0.6
    with pytest.raises(InstanceError, match=r"only 7 valid depth pixels in the mask \(need 16\)"):
        instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(0), fill_holes=False)
    out = instance_inputs(rgb, depth, mask, bbox, REAL275, rng=np.random.default_rng(0), fill_holes=False,
                          min_points=7)
    assert out["num_valid"] == 7 and np.isfinite(out["points"]).all()
    assert issubclass(InstanceError, ValueError)


def test_instance_inputs_rejects_bad_shapes():
    rgb, depth, mask, bbox = _scene()
    with pytest.raises(InstanceError, match="sizes differ"):
        instance_inputs(rgb, depth[:-1], mask, bbox, REAL275)
    with pytest.raises(InstanceError, match="uint8"):
        instance_inputs(rgb.astype(np.float32), depth, mask, bbox, REAL275)


def test_modules_do_not_import_torch():
    code = ("import sys; import mempose.data.preprocess, mempose.data.frames; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
