"""mempose.train.dataset: items, determinism, runtime parity, inlier mask, canonicalisation, augmentation."""
from __future__ import annotations

import math
import pickle
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mempose.data.frames import read_nocs_frame
from mempose.data.preprocess import REAL275, instance_inputs
from mempose.train.dataset import (
    NocsTrainDataset,
    adjust_brightness,
    adjust_hue,
    adjust_saturation,
    canonical_symmetric_rotation,
    color_jitter,
    rgb_add_noise,
)

H, W = 480, 640
INTR = REAL275


def rot_x(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def write_frame(root: Path, stem: str, objects, coord=True, visibility=None) -> None:
    """A NOCS-layout frame of flat box fronts at depth z_front in front of a 1.2 m wall.

    objects: list of dicts with instance_id, class_id, centre (x, y) metres, half (metres), z_front,
    rotation (3, 3) and depth of the box centre behind its front; the coord map is the exact NOCS
    position R^T (p - t) / scale of every object pixel.
    """
    base = root / stem
    base.parent.mkdir(parents=True, exist_ok=True)
    rows, cols = np.mgrid[0:H, 0:W]
    depth = np.full((H, W), 1.2)
    ids = np.full((H, W), 255, dtype=np.uint8)
    nocs = np.zeros((H, W, 3))
    object_px = np.zeros((H, W), dtype=bool)
    label = {k: [] for k in ("instance_ids", "class_ids", "bboxes", "model_list", "translations", "rotations",
                             "scales", "sizes")}
    for obj in objects:
        z = obj["z_front"]
        x = (cols - INTR.cx) * z / INTR.fx
        y = (rows - INTR.cy) * z / INTR.fy
        inside = (np.abs(x - obj["centre"][0]) <= obj["half"]) & (np.abs(y - obj["centre"][1]) <= obj["half"])
        depth[inside] = z
        ids[inside] = obj["instance_id"]
        t = np.array([obj["centre"][0], obj["centre"][1], z + obj["half"]])
        scale = 2 * obj["half"] * math.sqrt(3)  # unit box diagonal in NOCS
        points = np.stack([x, y, np.full_like(x, z)], axis=-1)
        label_nocs = ((points[inside] - t) @ obj["rotation"]) / scale
        # optionally store the coord map in another NOCS frame: label = gain * coord + offset
        nocs[inside] = (label_nocs - np.asarray(obj.get("coord_offset", 0.0))) / obj.get("coord_gain", 1.0)
        object_px |= inside
        r, c = np.nonzero(inside)
        label["instance_ids"].append(obj["instance_id"])
        label["class_ids"].append(obj["class_id"])
        label["bboxes"].append([r.min(), c.min(), r.max() + 1, c.max() + 1])
        label["model_list"].append(f"model_{obj['instance_id']}")
        label["translations"].append(t)
        label["rotations"].append(obj["rotation"])
        label["scales"].append(scale)
        label["sizes"].append(np.full(3, 1 / math.sqrt(3)))
    if visibility is not None:
        label["handle_visibility"] = visibility
    rng = np.random.default_rng(zlib.crc32(stem.encode()))
    cv2.imwrite(f"{base}_color.png", rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8))
    cv2.imwrite(f"{base}_depth.png", np.round(depth * 1000).astype(np.uint16))
    cv2.imwrite(f"{base}_mask.png", np.repeat(ids[:, :, None], 3, axis=2))
    if coord:
        stored = nocs + 0.5
        stored[:, :, 2] = 1.0 - stored[:, :, 2]
        image = np.round(np.clip(stored, 0, 1) * 255).astype(np.uint8)[:, :, ::-1].copy()
        image[~object_px] = 0
        cv2.imwrite(f"{base}_coord.png", image)
    with open(f"{base}_label.pkl", "wb") as handle:
        pickle.dump({k: np.asarray(v) if k != "model_list" else v for k, v in label.items()}, handle)


def obj(instance_id, class_id, centre=(0.0, 0.0), half=0.045, z_front=0.6, rotation=None):
    return {"instance_id": instance_id, "class_id": class_id, "centre": centre, "half": half, "z_front": z_front,
            "rotation": np.eye(3) if rotation is None else rotation}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("nocs")
    tilt = rot_x(25) @ rot_z(10)
    write_frame(root, "scene_1/0000", [obj(1, 1, (-0.1, 0.0), rotation=tilt @ rot_y(40)),
                                       obj(2, 3, (0.1, 0.05), rotation=rot_z(30))], visibility=[1, 0])
    write_frame(root, "scene_1/0001", [obj(1, 6, (0.0, 0.0)), obj(2, 2, (0.15, -0.1), half=0.001)])
    write_frame(root, "scene_1/0002", [obj(1, 1, (-0.1, 0.0), rotation=tilt @ rot_y(-70)),
                                       obj(2, 3, (0.1, 0.05), rotation=rot_z(30) @ rot_y(50))], coord=False)
    write_frame(root, "scene_2/0000", [obj(3, 5, (0.0, 0.0), half=0.001)])  # nothing usable in this frame
    return root


def test_item_keys_shapes_dtypes(data_root):
    dataset = NocsTrainDataset([str(data_root)], intrinsics=INTR)
    assert len(dataset) == 4
    item = dataset[0]
    expected = {
        "rgb": ((3, 224, 224), torch.float32), "points": ((1024, 3), torch.float32),
        "choose_idx": ((1024,), torch.int64), "category": ((), torch.int64), "rotation": ((3, 3), torch.float32),
        "translation": ((3,), torch.float32), "size": ((3,), torch.float32), "point_mask": ((1024,), torch.bool),
        "handle_visibility": ((), torch.int64),
    }
    assert set(item) == set(expected) | {"stem"}
    for key, (shape, dtype) in expected.items():
        assert tuple(item[key].shape) == shape and item[key].dtype == dtype, key
    assert item["stem"] == (data_root / "scene_1/0000").as_posix()
    assert 0 <= int(item["choose_idx"].min()) and int(item["choose_idx"].max()) < 224 * 224
    batch = torch.utils.data.default_collate([dataset[0], dataset[2]])
    assert batch["points"].shape == (2, 1024, 3) and batch["stem"][1].endswith("scene_1/0002")


def test_determinism_for_seed_epoch_index(data_root):
    a = NocsTrainDataset(data_root, intrinsics=INTR, seed=3)
    b = NocsTrainDataset(data_root, intrinsics=INTR, seed=3)
    first = a[2]
    again = b[2]
    for key in ("rgb", "points", "choose_idx", "rotation", "point_mask"):
        assert torch.equal(first[key], again[key]), key
    a.set_epoch(1)
    assert not torch.equal(a[2]["choose_idx"], first["choose_idx"])
    a.set_epoch(0)
    assert torch.equal(a[2]["points"], first["points"])
    other_seed = NocsTrainDataset(data_root, intrinsics=INTR, seed=4)
    assert not torch.equal(other_seed[2]["choose_idx"], first["choose_idx"])


@pytest.mark.parametrize("index, epoch", [(0, 0), (2, 5)])
def test_training_preprocessing_equals_runtime_preprocessing(data_root, index, epoch):
    dataset = NocsTrainDataset(data_root, augment=False, seed=7, intrinsics=INTR)
    dataset.set_epoch(epoch)
    item = dataset[index]
    # the runtime path: read the frame, then instance_inputs with the same generator stream
    root_index, stem = dataset.frames[index]
    frame = read_nocs_frame(data_root, stem, intrinsics=INTR)
    rng = np.random.default_rng((7, epoch, index))
    k = int(rng.permutation(len(frame.instances))[0])
    inst = frame.instances[k]
    runtime = instance_inputs(frame.rgb, frame.depth_m, frame.mask_of(inst), inst.bbox, frame.intrinsics, rng=rng)
    np.testing.assert_array_equal(item["rgb"].numpy(), runtime["rgb"])
    np.testing.assert_array_equal(item["points"].numpy(), runtime["points"])
    np.testing.assert_array_equal(item["choose_idx"].numpy(), runtime["choose_idx"])
    assert int(item["category"]) == ["bottle", "bowl", "camera", "can", "laptop", "mug"].index(inst.category)


def test_augmentation_changes_inputs_not_sampling_or_labels(data_root):
    plain = NocsTrainDataset(data_root, augment=False, intrinsics=INTR)[0]
    aug = NocsTrainDataset(data_root, augment=True, intrinsics=INTR)[0]
    assert torch.equal(plain["choose_idx"], aug["choose_idx"])  # noise is drawn after the sampling
    delta = (aug["points"] - plain["points"]).abs()
    assert float(delta.max()) <= 0.005 + 1e-6 and float(delta.std()) > 0.0005
    assert not torch.equal(plain["rgb"], aug["rgb"])
    for key in ("rotation", "translation", "size", "category", "handle_visibility"):
        assert torch.equal(plain[key], aug[key]), key


def test_labels(data_root):
    dataset = NocsTrainDataset(data_root, augment=False, intrinsics=INTR)
    frame = read_nocs_frame(data_root, "scene_1/0000", intrinsics=INTR)
    for epoch in range(6):
        dataset.set_epoch(epoch)
        item = dataset[0]
        k = [i.category for i in frame.instances].index(
            ["bottle", "bowl", "camera", "can", "laptop", "mug"][int(item["category"])])
        gt = frame.gt
        np.testing.assert_allclose(item["translation"].numpy(), gt["translations"][k], atol=1e-7)
        np.testing.assert_allclose(item["size"].numpy(), gt["scales"][k] * gt["sizes"][k], rtol=1e-6)
        assert int(item["handle_visibility"]) == int(gt["handle_visibility"][k])
        rotation = item["rotation"].numpy().astype(np.float64)
        if frame.instances[k].category == "bottle":
            np.testing.assert_allclose(rotation, canonical_symmetric_rotation(gt["rotations"][k]), atol=1e-6)
        else:  # the camera keeps its rotation
            np.testing.assert_allclose(rotation, gt["rotations"][k], atol=1e-7)


def test_point_mask_from_coord_map(tmp_path):
    write_frame(tmp_path, "0000", [obj(1, 3, (0.0, 0.0), rotation=rot_y(30) @ rot_x(20))])
    dataset = NocsTrainDataset(tmp_path, augment=False, fill_holes=False, intrinsics=INTR)
    assert bool(dataset[0]["point_mask"].all())  # consistent coord map: every point is an inlier
    # corrupt the coord of the left half of the object, and blank a stripe (background coord)
    coord = cv2.imread(str(tmp_path / "0000_coord.png"), cv2.IMREAD_UNCHANGED)
    columns = np.flatnonzero(coord.any(axis=(0, 2)))
    middle = (columns[0] + columns[-1]) // 2
    coord[:, : middle] = np.where(coord[:, : middle] > 0, 255 - coord[:, : middle], 0)
    coord[:, middle + 10: middle + 14] = 0
    cv2.imwrite(str(tmp_path / "0000_coord.png"), coord)
    item = dataset[0]
    cols = (item["points"][:, 0].numpy() * INTR.fx / item["points"][:, 2].numpy() + INTR.cx).round().astype(int)
    mask = item["point_mask"].numpy()
    flipped = cols < middle
    stripe = (cols >= middle + 10) & (cols < middle + 14)
    assert flipped.any() and stripe.any()
    # a flipped coordinate lands > 0.1 away unless the NOCS value was near the cube centre
    assert mask[flipped].mean() < 0.2
    assert not mask[stripe].any()
    assert mask[~flipped & ~stripe].all()
    (tmp_path / "0000_coord.png").unlink()
    assert bool(dataset[0]["point_mask"].all())  # no coord map: all points count as inliers


def test_mug_coord_map_in_the_tight_box_frame(tmp_path):
    # REAL275 / CAMERA25 mugs: label frame re-centred and rescaled w.r.t. the coord map's frame
    shifted = {"coord_gain": 1.2, "coord_offset": (0.15, 0.0, 0.0)}
    write_frame(tmp_path, "0000", [{**obj(1, 6, (0.0, 0.0)), **shifted}])
    write_frame(tmp_path, "0001", [{**obj(1, 3, (0.0, 0.0)), **shifted}])
    dataset = NocsTrainDataset(tmp_path, augment=False, fill_holes=False, intrinsics=INTR)
    assert bool(dataset[0]["point_mask"].all())  # mug: coord mapped onto the label frame first
    assert float(dataset[1]["point_mask"].float().mean()) < 0.5  # camera: frames must agree as they are


def test_point_mask_with_hole_filling_is_mostly_inliers(data_root):
    item = NocsTrainDataset(data_root, augment=True, intrinsics=INTR)[0]
    assert float(item["point_mask"].float().mean()) > 0.9  # only blurred mask-border depths fail


def test_fallback_to_another_instance_and_frame(data_root, caplog):
    dataset = NocsTrainDataset(data_root, augment=False, intrinsics=INTR)
    with caplog.at_level("INFO", logger="mempose.train.dataset"):
        for epoch in range(8):
            dataset.set_epoch(epoch)
            # frame 1: instance 2 has ~5 pixels, so the mug (instance 1) is always the sample
            assert int(dataset[1]["category"]) == 5
            # frame 3 has no usable instance: the item comes from the next frame (index 0)
            assert dataset[3]["stem"].endswith("scene_1/0000")
    assert "has no instance with >= 16 valid points" in caplog.text
    assert "only" in caplog.text and "valid depth pixels" in caplog.text
    with pytest.raises(IndexError):
        dataset[4]


def test_dataset_constructor_errors(tmp_path):
    with pytest.raises(ValueError, match="no training frames"):
        NocsTrainDataset([str(tmp_path)])
    with pytest.raises(ValueError, match="not found"):
        NocsTrainDataset([str(tmp_path / "missing")])


def test_instance_weights_draw_a_class_that_much_more_often(data_root):
    """``instance_weights``: a frame's instance is drawn with probability proportional to its class's
    weight (the first of :meth:`instance_order`, a full permutation); without them the order is the
    uniform permutation of before, draw for draw; the items follow."""
    uniform = NocsTrainDataset(data_root, augment=False, intrinsics=INTR)
    weighted = NocsTrainDataset(data_root, augment=False, intrinsics=INTR, instance_weights={"camera": 3})
    frame = uniform.read_frame(0)  # a bottle (instance 1) and a camera (instance 2)
    assert [inst.category for inst in frame.instances] == ["bottle", "camera"]
    np.testing.assert_array_equal(uniform.instance_order(frame, np.random.default_rng(5)),
                                  np.random.default_rng(5).permutation(2))
    rng = np.random.default_rng(0)
    orders = np.array([weighted.instance_order(frame, rng) for _ in range(20000)])
    assert all(sorted(order) == [0, 1] for order in orders[:100])
    assert np.mean(orders[:, 0] == 1) == pytest.approx(0.75, abs=0.015)
    cameras = {}
    for name, dataset in (("uniform", uniform), ("weighted", weighted)):
        picks = []
        for epoch in range(60):
            dataset.set_epoch(epoch)
            picks.append(int(dataset[0]["category"]))
        cameras[name] = picks.count(2)  # network id of the camera
    assert cameras["weighted"] >= cameras["uniform"] + 10, cameras
    with pytest.raises(ValueError, match="'teapot': not a class of the set nocs"):
        NocsTrainDataset(data_root, intrinsics=INTR, instance_weights={"teapot": 2})
    with pytest.raises(ValueError, match="must be a finite number above 0"):
        NocsTrainDataset(data_root, intrinsics=INTR, instance_weights={"mug": 0})


# ------------------------------------------------------------------------- canonicalisation
def _canonical_by_search(rotation, steps=7200):
    """Naive twin: the yaw variant R Ry(psi) with the largest x-z trace, by brute force over psi."""
    best, best_score = None, -np.inf
    for k in range(steps):
        candidate = rotation @ rot_y(360.0 * k / steps)
        score = candidate[0, 0] + candidate[2, 2]
        if score > best_score:
            best, best_score = candidate, score
    return best


def test_canonical_rotation_is_a_rotation_and_matches_search_twin():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                             [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                             [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        canon = canonical_symmetric_rotation(rotation)
        np.testing.assert_allclose(canon.T @ canon, np.eye(3), atol=1e-9)
        assert np.linalg.det(canon) == pytest.approx(1.0)
        np.testing.assert_allclose(canon[:, 1], rotation[:, 1], atol=1e-12)  # symmetry axis unchanged
        assert canon[0, 2] - canon[2, 0] == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(canon, _canonical_by_search(rotation), atol=2e-3)


def test_canonical_rotation_removes_yaw():
    base = rot_x(35) @ rot_z(-20)
    a = canonical_symmetric_rotation(base @ rot_y(10))
    b = canonical_symmetric_rotation(base @ rot_y(-140))
    np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_allclose(canonical_symmetric_rotation(rot_y(77)), np.eye(3), atol=1e-12)
    flipped = rot_x(180)  # a_x = a_y = 0: every yaw ties, returned unchanged instead of NaN
    np.testing.assert_array_equal(canonical_symmetric_rotation(flipped), flipped)
    assert canonical_symmetric_rotation(np.eye(3, dtype=np.float32)).dtype == np.float32


def test_dataset_rotation_label_is_yaw_free_for_bottle_not_camera(data_root):
    dataset = NocsTrainDataset(data_root, augment=False, intrinsics=INTR)
    labels = {}
    for frame_index in (0, 2):
        for epoch in range(10):
            dataset.set_epoch(epoch)
            item = dataset[frame_index]
            labels[(frame_index, int(item["category"]))] = item["rotation"].numpy()
    assert {(0, 0), (0, 2), (2, 0), (2, 2)} <= set(labels)
    # GT rotations of the bottle differ by a yaw about y: same label; the camera's do not collapse
    np.testing.assert_allclose(labels[(0, 0)], labels[(2, 0)], atol=1e-5)
    assert np.abs(labels[(0, 2)] - labels[(2, 2)]).max() > 0.1


def test_hidden_handle_mug_label_is_yaw_free_only_when_asked(tmp_path):
    """``symmetric_hidden_handle``: a mug whose handle is hidden gets the bottle's canonical label (two
    yaws of it, one label); a visible-handle mug, and a camera labelled handle_visibility 0 (not a
    handle-rule class), keep their rotations; without the option every mug keeps its own (AG-Pose)."""
    tilt = rot_x(20) @ rot_z(-15)
    frames = {"hidden_a": (6, tilt @ rot_y(35), 0), "hidden_b": (6, tilt @ rot_y(-120), 0),
              "visible": (6, tilt @ rot_y(35), 1), "camera": (3, tilt @ rot_y(35), 0)}
    for stem, (class_id, rotation, visibility) in frames.items():
        write_frame(tmp_path, f"scene_1/{stem}", [obj(1, class_id, rotation=rotation)], visibility=[visibility])
    labels = {}
    for option in (False, True):
        dataset = NocsTrainDataset(tmp_path, augment=False, intrinsics=INTR, symmetric_hidden_handle=option)
        assert len(dataset) == 4
        for index in range(4):
            item = dataset[index]
            stem = item["stem"].rsplit("/", 1)[-1]
            assert int(item["handle_visibility"]) == frames[stem][2]
            labels[(option, stem)] = item["rotation"].numpy().astype(np.float64)
    for stem, (_, rotation, _) in frames.items():
        np.testing.assert_allclose(labels[(False, stem)], rotation, atol=1e-6)
        if stem.startswith("hidden"):
            np.testing.assert_allclose(labels[(True, stem)], canonical_symmetric_rotation(rotation), atol=1e-6)
        else:
            np.testing.assert_allclose(labels[(True, stem)], rotation, atol=1e-6)
    np.testing.assert_allclose(labels[(True, "hidden_a")], labels[(True, "hidden_b")], atol=1e-5)
    assert np.abs(labels[(True, "hidden_a")] - frames["hidden_a"][1]).max() > 0.1  # the rule did change it


# ----------------------------------------------------------------------------- colour augmentation
def test_colour_adjustments_hand_cases():
    image = np.zeros((2, 2, 3), dtype=np.uint8)
    image[0, 0] = (255, 0, 0)
    image[0, 1] = (100, 50, 20)
    np.testing.assert_array_equal(adjust_brightness(image, 1.0), image)
    np.testing.assert_array_equal(adjust_brightness(image, 0.5)[0, 1], (50, 25, 10))
    gray = adjust_saturation(image, 0.0)
    assert np.all(gray[..., 0] == gray[..., 1]) and np.all(gray[..., 1] == gray[..., 2])
    assert gray[0, 0, 0] == round(255 * 0.299)
    cyan = adjust_hue(np.full((1, 1, 3), (255, 0, 0), dtype=np.uint8), 0.5)
    assert cyan[0, 0, 0] < 10 and cyan[0, 0, 1] > 245 and cyan[0, 0, 2] > 245
    assert np.abs(adjust_hue(image, 0.0).astype(int) - image).max() <= 2


def test_color_jitter_and_rgb_noise_are_deterministic_uint8():
    image = np.random.default_rng(0).integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
    for fn in (color_jitter, rgb_add_noise):
        a = fn(image, np.random.default_rng(1))
        b = fn(image, np.random.default_rng(1))
        c = fn(image, np.random.default_rng(2))
        assert a.dtype == np.uint8 and a.shape == image.shape
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c)
    # the always-on HSV step raises saturation and value of a mid-grey-ish colour image
    flat = np.full((32, 32, 3), (120, 80, 60), dtype=np.uint8)
    hsv_before = cv2.cvtColor(flat, cv2.COLOR_RGB2HSV).astype(int)
    noisy = [rgb_add_noise(flat, np.random.default_rng(s)) for s in range(20)]
    mean_after = np.mean([cv2.cvtColor(n, cv2.COLOR_RGB2HSV).astype(int)[..., 1:].mean(axis=(0, 1)) for n in noisy],
                         axis=0)
    assert np.all(mean_after > hsv_before[0, 0, 1:] * 1.1)
