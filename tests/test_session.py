"""PoseSession runs the encoder in chunks of max_batch objects with the unchunked results, in frozen and
in updating memory, and bounds the memory of a frame with many objects; its arguments are checked
before anything is read."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from fsguard import assert_unchanged, snapshot

from mempose.export.exporter import export_model
from mempose.model.config import get_preset
from mempose.model.network import MemPose
from mempose.runtime.session import DEFAULT_MAX_BATCH, PoseBatch, PoseSession

POSE_FIELDS = ("rotation", "translation", "size", "kpt_nocs", "keypoints")

# A fresh process (no torch imported): one PoseSession, random objects, a warm-up, then one timed
# predict; its peak RSS is VmHWM, reset just before the predict (clear_refs 5), so it is the predict's
# peak on top of the session and the inputs (rss_before_predict_mb). Not getrusage's ru_maxrss: Linux
# carries the forking parent's peak over exec into it (a pytest process with torch: 1.6 GB), and it
# cannot be reset.
PEAK_RSS_CHILD = """
import json, sys, time
import numpy as np
from mempose.runtime.session import PoseSession

model_dir, objects, max_batch = sys.argv[1], int(sys.argv[2]), None if sys.argv[3] == "None" else int(sys.argv[3])
session = PoseSession(model_dir, max_batch=max_batch, threads=int(sys.argv[4]))
rng = np.random.default_rng(0)
n, s = session.num_points, session.image_size
unique = rng.standard_normal((objects, n // 2, 3), dtype=np.float32) * 0.05 + np.float32([0.0, 0.0, 0.7])
pick = rng.integers(0, n // 2, size=(objects, n))
rgb = rng.standard_normal((objects, 3, s, s), dtype=np.float32)
points = np.take_along_axis(unique, pick[..., None], axis=1)
choose = np.take_along_axis(rng.integers(0, s * s, size=(objects, n // 2)), pick, axis=1)
category = rng.integers(0, len(session.categories), size=objects)
session.predict(rgb[:2], points[:2], choose[:2], category[:2])  # warm-up: kernels and pool threads
def status_mb(key):
    return int(next(line.split()[1] for line in open("/proc/self/status") if line.startswith(key))) / 1024
rss_before = status_mb("VmRSS:")
with open("/proc/self/clear_refs", "w") as handle:
    handle.write("5")  # VmHWM := VmRSS
start = time.perf_counter()
poses = session.predict(rgb, points, choose, category)
seconds = time.perf_counter() - start
assert np.isfinite(poses.rotation).all() and poses.rotation.shape == (objects, 3, 3)
print(json.dumps({"objects": objects, "max_batch": max_batch, "seconds": seconds,
                  "ms_per_object": seconds * 1e3 / objects, "peak_rss_mb": status_mb("VmHWM:"),
                  "rss_before_predict_mb": rss_before}))
"""


def predict_peak_rss(model_dir: Path, objects: int, max_batch: int | None, threads: int = 2) -> dict:
    """Peak RSS and time of one ``predict`` of ``objects`` random objects in a fresh process."""
    done = subprocess.run([sys.executable, "-c", PEAK_RSS_CHILD, str(model_dir), str(objects), str(max_batch),
                           str(threads)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def warm_model(tmp_path_factory) -> tuple[MemPose, Path]:
    """A tiny model whose bank is full for categories 0-4 and empty for 5, exported and verified: reads
    run for most objects, are skipped for the others, and updating memory merges into full rows."""
    root = tmp_path_factory.mktemp("session")
    torch.manual_seed(0)
    model = MemPose(get_preset("tiny"))
    mem = model.memory
    with torch.no_grad():
        mem.bank.copy_(torch.nn.functional.layer_norm(torch.randn(mem.bank.shape), (mem.entry_dim,)))
        mem.fill.copy_(torch.tensor([mem.length] * 5 + [0]))
        mem.bank[5] = 0
    model.save_checkpoint(root / "tiny.pt")
    report = export_model(root / "tiny.pt", root / "model", verify=True, verify_frames=1, log=lambda _: None)
    assert report.verified
    return model.eval(), report.out_dir


def random_objects(count: int, seed: int) -> dict[str, np.ndarray]:
    """Object-like inputs (a ~5 cm cloud 0.7 m away), every category present."""
    rng = np.random.default_rng(seed)
    unique = rng.normal(size=(count, 512, 3)) * rng.uniform(0.02, 0.08, size=(count, 1, 3)) + [0.0, 0.0, 0.7]
    pick = rng.integers(0, 512, size=(count, 1024))
    category = np.arange(count) % 6
    rng.shuffle(category)
    return {"rgb": rng.normal(size=(count, 3, 224, 224)).astype(np.float32),
            "points": np.take_along_axis(unique, pick[..., None], axis=1).astype(np.float32),
            "choose_idx": np.take_along_axis(rng.integers(0, 224 * 224, size=(count, 512)), pick, axis=1),
            "category": category.astype(np.int64)}


def predict(session: PoseSession, objects: dict[str, np.ndarray], noise: np.ndarray | None = None) -> PoseBatch:
    return session.predict(objects["rgb"], objects["points"], objects["choose_idx"], objects["category"], noise=noise)


def assert_same_poses(got: PoseBatch, want: PoseBatch, label: str) -> None:
    """Bit for bit: each object's encoder output does not depend on the other objects of its run."""
    for name in POSE_FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=f"{label}: {name}")


def assert_close_poses(got: PoseBatch, want: PoseBatch, label: str) -> None:
    """Runs of a single object: onnxruntime's kernels for a batch of one differ in the last bits
    (measured: encoder outputs 4e-7, rotation 1.8e-7, translation 1.6e-6 m of ~0.7 m)."""
    for name in POSE_FIELDS:
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-5, atol=1e-6,
                                   err_msg=f"{label}: {name}")


def test_chunked_encoder_gives_the_unchunked_poses_in_frozen_memory(warm_model):
    _, model_dir = warm_model
    objects = random_objects(23, seed=1)  # not a multiple of the chunk sizes
    whole = PoseSession(model_dir, max_batch=None)
    assert whole.bank.warm()[objects["category"]].sum() not in (0, 23)  # reads run and are skipped
    want = predict(whole, objects)
    for max_batch in (3, 5, DEFAULT_MAX_BATCH, 16, 64):  # 16: runs of 12 and 11, never 16 + 7
        assert_same_poses(predict(PoseSession(model_dir, max_batch=max_batch), objects), want,
                          f"max_batch {max_batch}")
    assert_close_poses(predict(PoseSession(model_dir, max_batch=1), objects), want, "max_batch 1")
    assert np.array_equal(whole.bank.state()["bank"], PoseSession(model_dir).bank.state()["bank"])  # frozen


def test_chunked_encoder_gives_the_unchunked_poses_and_bank_in_updating_memory(warm_model):
    _, model_dir = warm_model
    frames = [random_objects(21, seed=10 + i) for i in range(3)]
    noise = [np.random.default_rng(20 + i).random((21, 96), dtype=np.float32) for i in range(3)]
    whole = PoseSession(model_dir, memory_mode="update", max_batch=None)
    chunked = PoseSession(model_dir, memory_mode="update", max_batch=4)  # 21 objects: 5 runs of 4-5
    start = whole.bank.state()["bank"].copy()
    for index, (objects, frame_noise) in enumerate(zip(frames, noise)):
        assert_same_poses(predict(chunked, objects, frame_noise), predict(whole, objects, frame_noise),
                          f"frame {index}")
        for key, value in whole.bank.state().items():
            np.testing.assert_array_equal(chunked.bank.state()[key], value, err_msg=f"frame {index}: bank {key}")
    assert not np.array_equal(whole.bank.state()["bank"], start)  # the memory really changed
    assert (whole.bank.state()["fill"][5] > 0)  # and the empty category warmed up in batch order


@pytest.mark.parametrize("value", [0, -1, True, 2.5, "8"])
def test_max_batch_and_threads_out_of_range_are_refused_before_anything_is_read(tmp_path, value):
    missing = tmp_path / "no_model"  # not read: the argument is refused first
    before = snapshot(tmp_path)
    with pytest.raises(ValueError, match=r"max_batch must be None or an integer >= 1"):
        PoseSession(missing, max_batch=value)
    with pytest.raises(ValueError, match=r"threads must be None or an integer >= 1"):
        PoseSession(missing, threads=value)
    assert_unchanged(before, tmp_path)


def test_chunks_bound_the_memory_of_a_frame_with_many_objects(warm_model):
    """48 objects in fresh processes: runs of 4 objects peak far below one run of all 48."""
    _, model_dir = warm_model
    chunked = predict_peak_rss(model_dir, 48, 4)
    whole = predict_peak_rss(model_dir, 48, None)
    grown = {name: run["peak_rss_mb"] - run["rss_before_predict_mb"] for name, run in (("chunked", chunked),
                                                                                     ("whole", whole))}
    # measured: 82 MB over the session and inputs with runs of 4, 606 MB in one run
    assert grown["chunked"] < 150 and grown["whole"] > 3 * grown["chunked"], (chunked, whole)
