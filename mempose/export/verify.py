"""The export's check: the exported directory run as ``mempose-run`` runs it, against torch.

:func:`verify_export` runs the onnxruntime pipeline (:class:`mempose.runtime.session.PoseSession`, the
same code ``mempose-run`` uses) and torch ``forward`` on the same random valid inputs and memory noise,
frame after frame, in frozen and in updating memory mode, and compares every pose output and the memory
state; then the read graph on warm random rows (an empty bank would skip it). ``VERIFY_TOLERANCE``
(largest absolute difference) is what the manifest's ``verification.passed`` is judged by.

One discontinuity of the network is told apart from an export error. GAFA takes each keypoint's k
nearest points; the keypoints are computed values, a few 1e-7 m apart between the two libraries, and
when a keypoint's k-th and (k+1)-th nearest points are nearly equidistant that shift swaps them and
GAFA's output jumps (seen on a trained tiny model: 1e-2 in its features, 1.2e-4 in kpt_nocs, while
torch fp32 and float64 agreed to 3e-5). So a batch that differs by more than the tolerance is run
again in torch from the same state with onnxruntime's keypoints put in (a forward hook on the
keypoint detector), provided those agree with torch's to ``KEYPOINT_TOLERANCE``; the re-run's
differences are the batch's, and the batch is counted in ``rechecked``. A real error downstream of
the keypoints still shows in the re-run, and one in or before them in the keypoint check.
"""
from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mempose.conventions import MEMORY_MODES
from mempose.export.graphs import random_valid_inputs
from mempose.export.quantize import EXPORT_CHECK
from mempose.geometry.fps import fps_index_chain
from mempose.model.network import MemPose
from mempose.runtime.manifest import POSE_HEAD_OUTPUTS
from mempose.runtime.session import PoseSession

VERIFY_TOLERANCE = 1e-4
KEYPOINT_TOLERANCE = 1e-5  # metres (centred frame): how far the keypoints a re-run takes may differ


def _torch_run(torch_model: MemPose, inputs: dict[str, np.ndarray], fps: list[np.ndarray], noise: np.ndarray | None,
               keypoints: np.ndarray | None = None) -> tuple[dict[str, torch.Tensor], np.ndarray]:
    """torch ``forward`` on one batch -> (outputs, the keypoint detector's keypoints); with ``keypoints``
    given, the detector's keypoints are replaced by them (everything after it runs on them)."""
    seen: list[torch.Tensor] = []

    def hook(_module, _args, out):
        seen.append(out[0])
        return out if keypoints is None else (torch.from_numpy(keypoints), *out[1:])

    handle = torch_model.keypoint_detector.register_forward_hook(hook)
    try:
        with torch.no_grad():
            ref = torch_model(*(torch.from_numpy(inputs[k]) for k in ("rgb", "points", "choose_idx", "category")),
                              fps_idx=[torch.from_numpy(f) for f in fps],
                              noise=None if noise is None else torch.from_numpy(noise))
    finally:
        handle.remove()
    return ref, seen[0].numpy()


def _batch_diffs(got, ref: dict[str, torch.Tensor], session: PoseSession, torch_model: MemPose,
                 mode: str) -> dict[str, float]:
    diffs = {f"{mode}/{key}": float(np.abs(getattr(got, key) - ref[key].numpy()).max()) for key in POSE_HEAD_OUTPUTS}
    if torch_model.memory is not None:
        state = session.bank.state()
        diffs[f"{mode}/memory_bank"] = float(np.abs(state["bank"] - torch_model.memory.bank.numpy()).max())
        if not np.array_equal(state["fill"], torch_model.memory.fill.numpy()):
            diffs[f"{mode}/memory_fill"] = float("inf")
    return diffs


def _encoder_keypoints(session: PoseSession, inputs: dict[str, np.ndarray], fps: list[np.ndarray]) -> np.ndarray:
    """onnxruntime's keypoints (the encoder graph's output, centred frame) for one batch."""
    encoder = session.sessions["encoder"]
    feeds = {"rgb": inputs["rgb"], "points": inputs["points"], "choose_idx": inputs["choose_idx"],
             **{f"fps_idx{level}": idx for level, idx in enumerate(fps)}}
    (keypoints,) = encoder.run(["keypoints"], {port.name: feeds[port.name] for port in encoder.get_inputs()})
    return keypoints


def verify_export(model: MemPose, out_dir: Path, frames: int = 3, batch: int = 2, seed: int = 0,
                  log: Callable[[str], None] = print, rechecked: list[str] | None = None) -> dict[str, float]:
    """Largest |onnxruntime - torch| per output (and for the bank), frozen and updating memory.

    Runs ``frames`` batches of random valid inputs through both pipelines with the same memory noise.
    A batch re-run with onnxruntime's keypoints (module docstring) is appended to ``rechecked``.
    """
    diffs: dict[str, float] = {}
    for mode in MEMORY_MODES:
        torch_model = copy.deepcopy(model).eval()
        torch_model.set_inference_memory(mode)
        session = PoseSession(out_dir, memory_mode=mode, **EXPORT_CHECK)
        rng = np.random.default_rng(seed)
        for frame in range(frames):
            inputs = random_valid_inputs(model, batch, rng)
            noise = None
            if torch_model.memory is not None:
                noise = rng.random((batch, torch_model.memory.length), dtype=np.float32)
            fps = fps_index_chain(inputs["points"], model.config.sa_npoints)
            before = copy.deepcopy(torch_model) if mode == "update" else torch_model  # the bank moves in update
            ref, torch_keypoints = _torch_run(torch_model, inputs, fps, noise)
            got = session.predict(inputs["rgb"], inputs["points"], inputs["choose_idx"], inputs["category"],
                                  fps_idx=fps, noise=noise)
            batch_diffs = _batch_diffs(got, ref, session, torch_model, mode)
            if max(batch_diffs.values()) > VERIFY_TOLERANCE:
                keypoints = _encoder_keypoints(session, inputs, fps)
                keypoint_diff = float(np.abs(keypoints - torch_keypoints).max())
                if keypoint_diff <= KEYPOINT_TOLERANCE:
                    rerun, _ = _torch_run(before, inputs, fps, noise, keypoints=keypoints)
                    rerun_diffs = _batch_diffs(got, rerun, session, before, mode)
                    worst = max(batch_diffs, key=batch_diffs.get)
                    explained = max(rerun_diffs.values()) <= VERIFY_TOLERANCE
                    log(f"  {mode} batch {frame}: {worst} differs by {batch_diffs[worst]:.3e}; torch again with "
                        f"onnxruntime's keypoints ({keypoint_diff:.1e} m from torch's): "
                        f"{max(rerun_diffs.values()):.3e}, "
                        + ("a kNN neighbour swap in GAFA, not an export error" if explained else "not explained"))
                    if explained:  # the batch's differences are the re-run's, and torch goes on from it
                        batch_diffs, torch_model = rerun_diffs, before
                        if rechecked is not None:
                            rechecked.append(f"{mode}/{frame}")
            for key, value in batch_diffs.items():
                diffs[key] = max(diffs.get(key, 0.0), value)
    if model.memory is not None:  # the read graph on warm random rows (an empty bank would skip it)
        session = PoseSession(out_dir, **EXPORT_CHECK)
        rng = np.random.default_rng(seed + 1)
        glob = rng.normal(size=(batch, model.config.num_keypoints, model.config.feat_dim)).astype(np.float32)
        rows = rng.normal(size=(batch, model.memory.length, model.memory.entry_dim)).astype(np.float32)
        (got,) = session.sessions["memory_read"].run(None, {"global_feats": glob, "memory_rows": rows})
        with torch.no_grad():
            ref = model.read_memory(torch.from_numpy(glob), torch.from_numpy(rows)).numpy()
        diffs["memory_read/aug_feats"] = float(np.abs(got - ref).max())
    for key, value in diffs.items():
        log(f"  max |onnx - torch| {key:28s} {value:.3e}")
    return diffs
