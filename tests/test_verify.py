"""The export's verification re-runs torch with onnxruntime's keypoints only to tell a kNN neighbour
swap from an error: real errors after the keypoints, and errors in them, still fail.

Real exported graphs and onnxruntime sessions; the torch model is changed the way a broken export would
differ from its graphs (one weight of a module after, or of the keypoint detector before, the swap).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mempose.export.graphs import random_valid_inputs
from mempose.export.quantize import EXPORT_CHECK
from mempose.export.verify import KEYPOINT_TOLERANCE, VERIFY_TOLERANCE, _encoder_keypoints, _torch_run, verify_export
from mempose.geometry.fps import fps_index_chain
from mempose.model.network import MemPose
from mempose.runtime.session import PoseSession

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def verify(model: MemPose, model_dir) -> tuple[dict[str, float], list[str], list[str]]:
    rechecked: list[str] = []
    lines: list[str] = []
    diffs = verify_export(model, model_dir, frames=2, log=lines.append, rechecked=rechecked)
    return diffs, rechecked, lines


def test_a_faithful_export_passes_and_a_recheck_is_only_for_a_batch_over_the_tolerance(tiny_checkpoint,
                                                                                       tiny_model_dir):
    diffs, rechecked, lines = verify(MemPose.from_checkpoint(tiny_checkpoint), tiny_model_dir)
    assert max(diffs.values()) <= VERIFY_TOLERANCE
    # (here none is; a neighbour swap on another CPU would be re-checked and named in the log)
    swaps = [line for line in lines if "a kNN neighbour swap in GAFA" in line]
    assert len(swaps) == len(rechecked) and all("differs by" in line for line in swaps)


def test_torch_with_onnxruntime_keypoints_runs_on_them(tiny_checkpoint, tiny_model_dir):
    model = MemPose.from_checkpoint(tiny_checkpoint).eval()
    model.set_inference_memory("frozen")
    session = PoseSession(tiny_model_dir, **EXPORT_CHECK)
    inputs = random_valid_inputs(model, 2, np.random.default_rng(3))
    fps = fps_index_chain(inputs["points"], model.config.sa_npoints)
    onnx_keypoints = _encoder_keypoints(session, inputs, fps)
    _, torch_keypoints = _torch_run(model, inputs, fps, None)
    assert np.abs(onnx_keypoints - torch_keypoints).max() <= KEYPOINT_TOLERANCE  # two libraries, same points
    shifted = onnx_keypoints + np.float32(0.01)  # what goes in is what the rest of the network sees
    plain, _ = _torch_run(model, inputs, fps, None)
    moved, seen = _torch_run(model, inputs, fps, None, keypoints=shifted)
    assert np.array_equal(seen, torch_keypoints)  # the hook reports the detector's own keypoints
    # the network's keypoints (camera frame) are the ones put in, and everything after them moved
    np.testing.assert_allclose(moved["keypoints"].numpy() - plain["keypoints"].numpy(),
                               shifted - torch_keypoints, atol=1e-6)
    assert not torch.equal(moved["rotation"], plain["rotation"])
    assert all(not h for h in model.keypoint_detector._forward_hooks.values())  # the hook is removed again


def test_an_error_after_the_keypoints_is_not_explained_away(tiny_checkpoint, tiny_model_dir):
    model = MemPose.from_checkpoint(tiny_checkpoint)
    with torch.no_grad():  # the pose head differs from its graph, as a broken export would
        model.pose_estimator.translation_head[-1].bias.add_(1e-3)
    diffs, rechecked, lines = verify(model, tiny_model_dir)
    assert diffs["frozen/translation"] > VERIFY_TOLERANCE and diffs["update/translation"] > VERIFY_TOLERANCE
    assert rechecked == [] and any("not explained" in line for line in lines)


def test_an_error_in_the_keypoint_detector_gets_no_recheck(tiny_checkpoint, tiny_model_dir):
    model = MemPose.from_checkpoint(tiny_checkpoint)
    with torch.no_grad():  # other keypoint queries: the keypoints and their features move
        model.keypoint_detector.kpt_queries.add_(torch.randn(model.keypoint_detector.kpt_queries.shape,
                                                             generator=torch.Generator().manual_seed(0)))
    diffs, rechecked, lines = verify(model, tiny_model_dir)
    assert max(diffs.values()) > VERIFY_TOLERANCE
    assert rechecked == [] and not any("onnxruntime's keypoints" in line for line in lines)
