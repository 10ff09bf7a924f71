"""mempose.eval.parity: pose differences of two real onnxruntime sessions on rendered objects, without torch."""
from __future__ import annotations

import json
import subprocess
import sys

PARITY_WITHOUT_TORCH = """
import json, sys
import numpy as np
sys.modules['torch'] = None  # any 'import torch' now raises ImportError
sys.modules['onnx'] = None
from mempose.eval.parity import accuracy_table, compare_sessions, rendered_test_batches
from mempose.runtime.session import PoseSession

TURN_DEG, SHIFT_CM = 2.0, 0.3


class Turned:
    '''A real session whose rotations are turned by TURN_DEG about z and translations shifted by SHIFT_CM.'''

    def __init__(self, session):
        self.session = session

    def predict(self, *args):
        poses = self.session.predict(*args)
        c, s = np.cos(np.radians(TURN_DEG)), np.sin(np.radians(TURN_DEG))
        poses.rotation = poses.rotation @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
        poses.translation = poses.translation + np.float32(SHIFT_CM / 100)
        return poses


reference = PoseSession(sys.argv[1])
batches = list(rendered_test_batches(4, reference.num_points, reference.image_size, reference.categories))
same = compare_sessions(reference, PoseSession(sys.argv[1]), objects=4, batches=batches)
turned = compare_sessions(reference, Turned(PoseSession(sys.argv[1])), objects=4)  # renders them itself
print(json.dumps({'same': same, 'turned': turned, 'table': accuracy_table(turned, label='turned'),
                  'objects': [len(b['category']) for b in batches]}))
"""


def test_compare_sessions_of_real_sessions_without_torch(tiny_model_dir):
    result = subprocess.run([sys.executable, "-c", PARITY_WITHOUT_TORCH, str(tiny_model_dir)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert sum(out["objects"]) == 4
    same, turned = out["same"], out["turned"]
    # one model, two sessions: identical poses
    assert same["objects"] == 4 and same["passed"] is True and same["fraction_within"] == 1.0
    assert same["rotation_deg"]["max"] == 0.0 and same["translation_cm"]["max"] == 0.0
    # 2 deg turn and 0.3 cm on every axis (0.52 cm): outside 1 deg and 0.5 cm, so it fails
    assert turned["objects"] == 4 and turned["passed"] is False and turned["fraction_within"] == 0.0
    assert turned["pose_solver"] == "regression"  # the export's default
    for stat in ("median", "max"):
        assert abs(turned["rotation_deg"][stat] - 2.0) < 1e-3
        assert abs(turned["translation_cm"][stat] - 0.3 * 3 ** 0.5) < 1e-3
    assert turned["size_cm"]["max"] == 0.0
    assert len(turned["per_object"]["rotation_deg"]) == 4 and len(turned["per_object"]["category"]) == 4
    assert turned["criterion"] == {"rotation_deg": 1.0, "translation_cm": 0.5, "min_fraction": 0.95}
    assert out["table"][0].startswith("  turned vs fp32 on 4 objects (mempose-synth test split, seed 9001")
    assert out["table"][-1].endswith("0.0% (need 95%): FAILED")


def test_compare_sessions_compares_the_poses_of_the_manifests_pose_solver(tiny_model_dir, tmp_path):
    """With umeyama (a limit every fit passes) the poses compared are the fits of the keypoint NOCS, which
    a turn of the regressed rotation and a shift of the regressed translation do not touch."""
    import os
    import shutil

    from mempose.runtime.manifest import MANIFEST_NAME, write_manifest

    model = tmp_path / "model"
    shutil.copytree(tiny_model_dir, model, copy_function=os.link)  # write_manifest replaces the manifest
    data = json.loads((model / MANIFEST_NAME).read_text())
    data["pose_solver"] = {"name": "umeyama", "max_residual": 1e9}
    data["files"] = list(data["files"])
    write_manifest(model, data)
    result = subprocess.run([sys.executable, "-c", PARITY_WITHOUT_TORCH, str(model)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    turned = json.loads(result.stdout)["turned"]
    assert turned["pose_solver"] == "umeyama" and turned["passed"] is True
    assert turned["rotation_deg"]["max"] == 0.0 and turned["translation_cm"]["max"] == 0.0
