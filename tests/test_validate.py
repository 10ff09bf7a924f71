"""The learning curve's held-out metrics (mempose.train.validate) on real rendered frames."""
from __future__ import annotations

import numpy as np
import pytest

from mempose.categories import get_category_set
from mempose.data.synth import main as synth_main
from mempose.train.validate import heldout_metrics, load_heldout


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    root = tmp_path_factory.mktemp("heldout")
    assert synth_main(["--out", str(root), "--frames", "6", "--seed", "7", "--split", "test", "--no-progress"]) == 0
    return load_heldout([root], get_category_set("nocs"), num_points=1024, image_size=224)


def yaw(angle_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_every_instance_is_loaded_with_the_sets_symmetry(heldout):
    names = np.array(heldout.categories)[heldout.category.numpy()]
    assert len(heldout) >= 15 and heldout.rgb.shape[1:] == (3, 224, 224)
    assert (heldout.symmetry[np.isin(names, ["bottle", "bowl", "can"])] == 1).all()
    assert (heldout.symmetry[np.isin(names, ["camera", "laptop"])] == 0).all()


def test_ground_truth_scores_perfectly_and_a_yaw_error_only_counts_for_asymmetric_classes(heldout):
    perfect = heldout_metrics(heldout.gt_rts.copy(), heldout)
    assert perfect["val_10d5cm"] == 100.0 and perfect["val_5d2cm"] == 100.0
    assert perfect["val_rot_med"] < 1e-3 and perfect["val_trans_med"] < 1e-6

    turned = heldout.gt_rts.copy()
    turned[:, :3, :3] = turned[:, :3, :3] @ yaw(30.0)  # 30 degrees about the object's up axis
    metrics = heldout_metrics(turned, heldout)
    names = set(np.array(heldout.categories)[heldout.category.numpy()])
    for name in names & {"bottle", "bowl", "can"}:
        assert metrics[f"val_10d5cm_{name}"] == 100.0
    for name in names & {"camera", "laptop"}:
        assert metrics[f"val_10d5cm_{name}"] == 0.0
        assert metrics[f"val_rot_med_{name}"] == pytest.approx(30.0, abs=1e-6)

    broken = heldout.gt_rts.copy()
    broken[0, 0, 3] = np.nan  # a non-finite prediction is never within a threshold
    worst = heldout_metrics(broken, heldout)
    assert worst["val_10d5cm"] < 100.0


def test_both_pose_solvers_from_one_pass_of_the_shipped_model(heldout):
    """The umeyama poses of the learning curve are the fit of the head's NOCS to its keypoints in the
    camera frame: with the trained model they agree with the regression where the fit is taken (a fit in
    the keypoints' centred frame would be off by the object's distance), both get the symmetric
    classes' up axis within a few degrees, and the regression poses are predict_heldout's."""
    from pathlib import Path

    from mempose.model.network import MemPose
    from mempose.train.validate import predict_heldout, predict_heldout_poses

    model = MemPose.from_checkpoint(Path(__file__).resolve().parents[1] / "models" / "tiny.pt")
    poses = predict_heldout_poses(model, heldout, solvers=("regression", "umeyama"))
    assert np.array_equal(poses["regression"], predict_heldout(model, heldout))
    regressed, fitted = poses["regression"], poses["umeyama"]
    moved = ~np.isclose(fitted, regressed, rtol=0, atol=1e-12).all(axis=(1, 2))
    assert moved.mean() > 0.5, moved.mean()  # most objects take the fit (docs/shipped_model.md)
    distance = np.linalg.norm(fitted[moved, :3, 3] - regressed[moved, :3, 3], axis=-1)
    assert np.median(distance) < 0.02 and distance.max() < 0.1, distance
    scale = np.cbrt(np.linalg.det(fitted[:, :3, :3]))
    assert np.allclose(scale, np.cbrt(np.linalg.det(regressed[:, :3, :3])))  # the size stays the regressed one
    a = heldout_metrics(regressed, heldout)
    b = heldout_metrics(fitted, heldout, prefix="val_umeyama_")
    assert set(b) == {"val_umeyama_" + k[len("val_"):] for k in a if k != "val_instances"}
    for name in ("bottle", "bowl", "can"):  # 2-4 deg on the 60 held-out frames, either solver
        assert b[f"val_umeyama_rot_med_{name}"] < 10.0 and a[f"val_rot_med_{name}"] < 10.0, name
    with pytest.raises(ValueError, match="pose solver must be one of"):
        predict_heldout_poses(model, heldout, solvers=("ransac",))
