"""The frame API: ``Predictor.predict`` on rendered RGB-D frames (real PNGs read back), against torch."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import zlib

import numpy as np
import pytest

from mempose import Intrinsics, Predictor
from mempose.data.frames import read_nocs_frame
from mempose.data.preprocess import instance_inputs, prepare_depth
from mempose.runtime.manifest import MANIFEST_NAME, ManifestError, write_manifest


@pytest.fixture(scope="module")
def frame(rendered_frames):
    stems = sorted(p.relative_to(rendered_frames).as_posix()[: -len("_color.png")]
                   for p in rendered_frames.rglob("*_color.png"))
    return read_nocs_frame(rendered_frames, stems[0])


@pytest.fixture(scope="module")
def predictor(tiny_model_dir):
    return Predictor(tiny_model_dir, threads=1)


def instances_of(frame):
    return [(frame.mask_of(inst), inst.category) for inst in frame.instances]


def torch_poses(checkpoint, frame, seed, mean=None):
    """The torch model on the same preprocessing (same sampling generator, same order)."""
    import torch

    from mempose.model.network import MemPose

    model = MemPose.from_checkpoint(checkpoint)
    rng = np.random.default_rng(seed)
    depth = prepare_depth(frame.depth_m)
    extra = {} if mean is None else {"rgb_mean": mean}
    prepared = [instance_inputs(frame.rgb, depth, frame.mask_of(i), _tight_box(frame.mask_of(i)), frame.intrinsics,
                                rng=rng, fill_holes=False, **extra) for i in frame.instances]
    stack = lambda key, dtype: torch.from_numpy(np.stack([p[key] for p in prepared]).astype(dtype))
    cats = torch.tensor([model.config.categories.index(i.category) for i in frame.instances])
    with torch.no_grad():
        out = model(stack("rgb", np.float32), stack("points", np.float32), stack("choose_idx", np.int64), cats)
    return out


def _tight_box(mask):
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def test_poses_equal_torch_on_the_same_preprocessing(predictor, tiny_checkpoint, frame):
    poses = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics.as_matrix(), instances_of(frame), seed=7)
    ref = torch_poses(tiny_checkpoint, frame, seed=7)
    assert len(poses) == len(frame.instances) > 0
    for k, pose in enumerate(poses):
        assert pose.ok, pose.error
        assert pose.instance_id == k + 1 and pose.category == frame.instances[k].category
        np.testing.assert_allclose(pose.R, ref["rotation"][k].numpy(), atol=1e-4)
        np.testing.assert_allclose(pose.t, ref["translation"][k].numpy(), atol=1e-4)
        np.testing.assert_allclose(pose.size, ref["size"][k].numpy(), atol=1e-4)
        np.testing.assert_allclose(pose.T[:3, :3], pose.R)
        np.testing.assert_allclose(pose.T[:3, 3], pose.t)
        np.testing.assert_allclose(pose.sRT[:3, :3], pose.R * np.linalg.norm(pose.size))
        assert set(pose.timing_ms) >= {"preprocess", "sampling", "encoder", "memory_read", "pose_head"}


def test_seed_rule_and_input_forms_give_the_same_poses(predictor, frame):
    K = frame.intrinsics
    by_list = predictor.predict(frame.rgb, frame.depth_m, K, instances_of(frame), seed=(0, 3))
    again = predictor.predict(frame.rgb, frame.depth_m, K.as_matrix(), instances_of(frame), seed=(0, 3))
    id_map = np.zeros(frame.rgb.shape[:2], np.int32)
    names = {}
    for k, inst in enumerate(frame.instances):
        id_map[frame.mask_of(inst)] = k + 1
        names[k + 1] = inst.category
    by_map = predictor.predict(frame.rgb, frame.depth_m, K, (id_map, names), seed=(0, 3))
    millimetres = np.round(frame.depth_m * 1000).astype(np.uint16)
    by_uint16 = predictor.predict(frame.rgb, millimetres, K, instances_of(frame), depth_scale=0.001, seed=(0, 3))
    for a, b, c, d in zip(by_list, again, by_map, by_uint16):
        assert a.ok and b.ok and c.ok and d.ok
        np.testing.assert_array_equal(a.T, b.T)
        np.testing.assert_array_equal(a.T, c.T)  # synthetic depth is whole millimetres
        np.testing.assert_allclose(a.T, d.T, atol=1e-5)


def test_no_instances_is_an_empty_list(predictor, frame):
    assert predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, []) == []


@pytest.mark.parametrize("change, argument", [
    (lambda f: {"rgb": f.rgb.astype(np.float32)}, "rgb must be"),
    (lambda f: {"rgb": f.rgb[:, :, :2]}, "rgb must be"),
    (lambda f: {"depth": f.depth_m[:-1]}, "differ in size"),
    (lambda f: {"depth": f.depth_m[..., None]}, "depth must be an"),
    (lambda f: {"depth": f.depth_m.astype(np.int32)}, "depth must be float32"),
    (lambda f: {"depth": (f.depth_m * 1000).astype(np.uint16)}, "depth_scale is needed"),
    (lambda f: {"K": np.eye(2)}, "K: K must be a finite 3x3"),
    (lambda f: {"K": [[0, 0, 320], [0, 500, 240], [0, 0, 1]]}, "focal lengths must be positive"),
    (lambda f: {"instances": [(np.ones((4, 4), bool), "mug")]}, r"instances\[0\]: mask must be"),
    (lambda f: {"instances": [(f.mask_of(f.instances[0]).astype(np.uint8), "mug")]}, r"instances\[0\]: mask"),
    (lambda f: {"instances": "mug"}, "instances must be"),
])
def test_wrong_arguments_raise_value_error_naming_them(predictor, frame, change, argument):
    args = {"rgb": frame.rgb, "depth": frame.depth_m, "K": frame.intrinsics, "instances": instances_of(frame)}
    args.update(change(frame))
    with pytest.raises(ValueError, match=argument):
        predictor.predict(args["rgb"], args["depth"], args["K"], args["instances"])


def test_one_bad_object_is_recorded_and_the_others_are_posed(predictor, frame):
    good = instances_of(frame)[0]
    tiny = np.zeros_like(good[0])
    tiny[good[0].nonzero()[0][0], good[0].nonzero()[1][0]] = True  # one pixel
    poses = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics,
                              [good, (np.zeros_like(good[0]), "mug"), (good[0], "teapot"), (tiny, good[1])])
    assert [p.status for p in poses] == ["ok", "error", "error", "error"]
    assert poses[1].error == "empty mask"
    assert "unknown category 'teapot'" in poses[2].error
    assert "valid depth pixels" in poses[3].error
    assert poses[1].R is None and poses[1].T is None


def test_objects_beyond_the_depth_limit_name_it(tiny_model_dir, frame):
    far = np.where(frame.depth_m > 0, frame.depth_m + 3.0, 0).astype(np.float32)  # everything 3 m farther
    near_limit = Predictor(tiny_model_dir, threads=1)
    pose = near_limit.predict(frame.rgb, far, frame.intrinsics, instances_of(frame)[:1])[0]
    assert pose.status == "error" and "3 m depth limit" in pose.error and "max_depth" in pose.error
    far_limit = Predictor(tiny_model_dir, threads=1, max_depth=8.0)
    assert far_limit.predict(frame.rgb, far, frame.intrinsics, instances_of(frame)[:1])[0].ok


def test_the_manifest_is_the_preprocessing_contract(tiny_model_dir, tiny_checkpoint, frame, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model)
    data = json.loads((model / MANIFEST_NAME).read_text())
    data["preprocessing"]["rgb_mean"] = [0.3, 0.3, 0.3]
    data["preprocessing"]["min_valid_points"] = 1000
    data["files"] = list(data["files"])
    write_manifest(model, data)
    custom = Predictor(model, threads=1)
    assert custom.rgb_mean == (0.3, 0.3, 0.3) and custom.min_valid_points == 1000
    items = instances_of(frame)
    counts = [int((m & (frame.depth_m > 0)).sum()) for m, _ in items]
    poses = custom.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7)
    for pose, count in zip(poses, counts):
        if count < 1000:  # the contract's minimum, not the code's 16
            assert pose.status == "error" and "need 1000" in pose.error
    ok = [k for k, pose in enumerate(poses) if pose.ok]
    assert ok, "some object of the frame has 1000 valid pixels"
    ref = torch_poses(tiny_checkpoint, frame, seed=7, mean=(0.3, 0.3, 0.3))
    default = Predictor(tiny_model_dir, threads=1).predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7)
    for k in ok:
        np.testing.assert_allclose(poses[k].R, ref["rotation"][k].numpy(), atol=1e-4)
        assert not np.allclose(poses[k].R, default[k].R, atol=1e-6)


def test_memory_carries_across_predictors(tiny_model_dir, frame, tmp_path):
    updating = Predictor(tiny_model_dir, memory="update", threads=1)
    for seed in range(3):
        updating.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=seed)
    saved = tmp_path / "bank.npz"
    updating.save_memory(saved)
    with pytest.raises(ValueError, match="model's own bank"):
        updating.save_memory(tiny_model_dir / "memory_bank.npz")
    resumed = Predictor(tiny_model_dir, memory="update", threads=1, memory_bank=saved)
    state_a, state_b = updating.session.bank.state(), resumed.session.bank.state()
    for key in state_a:
        np.testing.assert_array_equal(state_a[key], state_b[key])
    a = updating.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=9)
    frozen_from_saved = Predictor(tiny_model_dir, threads=1, memory_bank=saved)
    b = frozen_from_saved.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=9)
    fresh = Predictor(tiny_model_dir, threads=1).predict(frame.rgb, frame.depth_m, frame.intrinsics,
                                                           instances_of(frame), seed=9)
    assert not np.allclose(b[0].R, fresh[0].R, atol=1e-7)  # the saved bank is really used
    assert a[0].ok and b[0].ok
    tampered = tmp_path / "tampered.npz"
    tampered.write_bytes(saved.read_bytes()[:-10])
    with pytest.raises(ManifestError, match="tampered.npz"):
        Predictor(tiny_model_dir, threads=1, memory_bank=tampered)


def test_plain_onnxruntime_sessions_work_before_and_after_a_predictor(tiny_model_dir, frame, tmp_path):
    # A robot process that also runs its own detector: nothing mempose does may break it.
    np.save(tmp_path / "rgb.npy", frame.rgb)
    np.save(tmp_path / "depth.npy", frame.depth_m)
    np.save(tmp_path / "mask.npy", frame.mask_of(frame.instances[0]))
    code = textwrap.dedent(f"""
        import numpy as np, onnxruntime as ort
        from mempose import Predictor
        graph = {str(tiny_model_dir / "pose_head.onnx")!r}
        before = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
        predictor = Predictor({str(tiny_model_dir)!r}, threads=1)
        rgb, depth = np.load({str(tmp_path / "rgb.npy")!r}), np.load({str(tmp_path / "depth.npy")!r})
        mask = np.load({str(tmp_path / "mask.npy")!r})
        pose = predictor.predict(rgb, depth, {frame.intrinsics.as_matrix().tolist()!r},
                                 [(mask, {frame.instances[0].category!r})])[0]
        after = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
        print(pose.status, len(before.get_inputs()), len(after.get_inputs()))
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["ok", "4", "4"]


def test_import_mempose_and_the_api_names_never_import_torch():
    code = ("import sys; import mempose; from mempose import Predictor, PoseSession, Intrinsics, ObjectPose; "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx', 'open3d')]; "
            "from mempose.model import MemPose; assert 'torch' in sys.modules; print('ok')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_intrinsics_from_a_matrix():
    k = Intrinsics.from_matrix([[600.0, 0, 320.5], [0, 601.0, 240.25], [0, 0, 1]])
    assert (k.fx, k.fy, k.cx, k.cy) == (600.0, 601.0, 320.5, 240.25)
    with pytest.raises(ValueError, match="skew|must be"):
        Intrinsics.from_matrix([[600.0, 1.0, 320.5], [0, 601.0, 240.25], [0, 0, 1]])


def test_frame_id_seed_matches_mempose_run_rule(predictor, frame):
    # mempose-run's documented rule: seed=(run seed, crc32(frame name)).
    seed = (0, zlib.crc32(frame.path.encode()))
    a = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=seed)
    b = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=seed)
    np.testing.assert_array_equal(a[0].T, b[0].T)


def test_a_predictor_around_an_open_session_gives_the_same_poses(predictor, frame):
    from mempose.runtime.predictor import Predictor as PredictorClass

    wrapped = PredictorClass.from_session(predictor.session, max_depth=predictor.max_depth)
    assert wrapped.session is predictor.session and wrapped.categories == predictor.categories
    seed = (0, zlib.crc32(frame.path.encode()))
    a = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=seed)
    b = wrapped.predict(frame.rgb, frame.depth_m, frame.intrinsics, instances_of(frame), seed=seed)
    assert a and all(np.array_equal(p.T, q.T) for p, q in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="max_depth"):
        PredictorClass.from_session(predictor.session, max_depth=-1.0)


def _with_pose_solver(tiny_model_dir, target, solver):
    shutil.copytree(tiny_model_dir, target)
    data = json.loads((target / MANIFEST_NAME).read_text())
    data["pose_solver"] = solver
    data["files"] = list(data["files"])
    write_manifest(target, data)
    return target


def _recording(predictor):
    """The graphs' outputs of each call, kept as they pass (the session itself runs)."""
    batches = []
    run_graphs = predictor.session.predict
    predictor.session.predict = lambda *args, **kwargs: batches.append(run_graphs(*args, **kwargs)) or batches[-1]
    return batches


def test_the_umeyama_solver_fits_the_heads_keypoint_nocs_and_keeps_its_size(predictor, tiny_model_dir, frame,
                                                                           tmp_path):
    from mempose.geometry.pose_solver import solve_poses
    from mempose.geometry.umeyama import umeyama_similarity

    assert predictor.pose_solver == "regression"  # the export's default, the paper's
    items = instances_of(frame)
    regressed = predictor.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7)
    assert all(p.ok and p.pose_from == "regression" for p in regressed)
    # The argument overrides the manifest; the residual limit is then the library's.
    overridden = Predictor(tiny_model_dir, threads=1, pose_solver="umeyama")
    batches = _recording(overridden)
    poses = overridden.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7)
    (batch,) = batches
    rotation, translation, _, fitted = solve_poses("umeyama", batch.rotation, batch.translation, batch.size,
                                                   batch.kpt_nocs, batch.keypoints)
    for k, pose in enumerate(poses):
        np.testing.assert_array_equal(pose.R, rotation[k])
        np.testing.assert_array_equal(pose.t, translation[k])
        assert pose.pose_from == ("umeyama" if fitted[k] else "regression")
    # A manifest whose limit admits every fit (this model's weights are random, its fits poor).
    everything = Predictor(_with_pose_solver(tiny_model_dir, tmp_path / "all", {"name": "umeyama",
                                                                              "max_residual": 1e9}), threads=1)
    assert everything.pose_solver == "umeyama" and everything.pose_solver_max_residual == 1e9
    batches = _recording(everything)
    poses = everything.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7)
    (batch,) = batches
    _, rotation, translation = umeyama_similarity(batch.kpt_nocs, batch.keypoints)
    assert len(poses) == len(items) > 0
    for k, (pose, plain) in enumerate(zip(poses, regressed)):
        assert pose.ok and pose.pose_from == "umeyama", pose.error
        np.testing.assert_array_equal(pose.R, rotation[k])
        np.testing.assert_array_equal(pose.t, translation[k])
        np.testing.assert_array_equal(plain.R, batch.rotation[k])  # the same graphs' outputs, regressed
        np.testing.assert_allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose.R) == pytest.approx(1.0)
        np.testing.assert_array_equal(pose.size, plain.size)
        np.testing.assert_allclose(pose.sRT[:3, :3], pose.R * np.linalg.norm(pose.size))
        assert not np.allclose(pose.R, plain.R, atol=1e-3)
    # A limit of 0 admits none: the regression's poses, bit for bit.
    none = Predictor(_with_pose_solver(tiny_model_dir, tmp_path / "none", {"name": "umeyama", "max_residual": 0.0}),
                     threads=1)
    for pose, plain in zip(none.predict(frame.rgb, frame.depth_m, frame.intrinsics, items, seed=7), regressed):
        assert pose.pose_from == "regression" and np.array_equal(pose.T, plain.T)
    assert Predictor(tmp_path / "all", threads=1, pose_solver="regression").pose_solver == "regression"


def test_an_unknown_pose_solver_is_refused_before_the_model_is_read(tmp_path):
    with pytest.raises(ValueError, match="pose solver must be one of regression, umeyama, got 'ransac'"):
        Predictor(tmp_path / "no_model_here", pose_solver="ransac")
