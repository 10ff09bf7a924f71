"""mempose-train's history: one flushed line per record, kept whole across a SIGKILL and --resume;
held-out metrics in it; the bounded depth cache gives the same items as no cache."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from mempose.data.synth import main as synth_main
from mempose.train.cli import main as train_main
from mempose.train.dataset import NocsTrainDataset


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_log")
    assert synth_main(["--out", str(root), "--frames", "6", "--seed", "5", "--split", "train", "--no-progress"]) == 0
    return root


def train_argv(data, out, log, iters: int) -> list[str]:
    return ["--data", str(data), "--val-data", str(data), "--val-every", "2", "--iters", str(iters), "--batch", "2",
            "--out", str(out), "--log", str(log), "--log-every", "1", "--save-every", "4", "--threads", "1",
            "--no-progress", "--quiet"]


def log_records(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_log_survives_sigkill_and_resume_identical_to_a_straight_run(tmp_path, synth_root):
    straight_log = tmp_path / "straight.jsonl"
    assert train_main(train_argv(synth_root, tmp_path / "straight.pt", straight_log, 8)) == 0
    straight = log_records(straight_log)
    # iteration 0 (held-out only), then one line per iteration; metrics every 2 iterations
    assert [r["iter"] for r in straight] == list(range(9))
    assert all("val_rot_med" in r and "val_umeyama_rot_med" in r for r in straight if r["iter"] % 2 == 0)
    assert not any("val_rot_med" in r for r in straight if r["iter"] % 2)
    assert all("total" in r for r in straight[1:])

    out, log = tmp_path / "killed.pt", tmp_path / "killed.jsonl"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "mempose.train.trainer", *train_argv(synth_root, out, log, 8)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    # Kill after iteration 5's line is on disk: past the save at 4, before the save at 8.
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and len(log.read_text().splitlines()) >= 6:
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = log_records(log)
    assert len(written) >= 6 and written == straight[:len(written)]  # flushed as it came, not at the end

    assert train_main([*train_argv(synth_root, out, log, 8), "--resume"]) == 0
    assert log_records(log) == straight  # lines after the save at 4 redone once, not duplicated


def test_depth_cache_is_bounded_and_changes_no_item(synth_root):
    plain = NocsTrainDataset([synth_root], seed=3)
    one_frame = 640 * 480 * 4
    cached = NocsTrainDataset([synth_root], seed=3, depth_cache_bytes=2 * one_frame)
    for _ in range(2):  # second pass reads from the cache
        for index in range(len(plain)):
            a, b = plain[index], cached[index]
            for key, value in a.items():
                if isinstance(value, torch.Tensor):
                    assert torch.equal(value, b[key]), key
    assert len(cached._depth_cache) == 2 and cached._depth_cache_used == 2 * one_frame
    assert all(not depth.flags.writeable for depth in cached._depth_cache.values())
    assert np.isfinite(next(iter(cached._depth_cache.values()))).all()


def test_schedule_iters_lays_the_cycles_over_a_longer_run(tmp_path, synth_root):
    from mempose.train.trainer import TrainSettings, train

    common = dict(data=[str(synth_root)], preset="tiny", batch=2, seed=0, save_every=4, log_every=1,
                  progress=False, threads=1, cycles=1, base_lr=1e-5, max_lr=1e-3)
    part = train(TrainSettings(out=str(tmp_path / "part.pt"), iters=4, schedule_iters=8, **common))["history"]
    whole = train(TrainSettings(out=str(tmp_path / "whole.pt"), iters=8, **common))["history"]
    # The first 4 iterations of an 8-iteration schedule, not a 4-iteration one: same learning rates
    # and, since everything else is the same, the same losses.
    assert [r["lr"] for r in part] == [r["lr"] for r in whole[:4]]
    assert [r["total"] for r in part] == [r["total"] for r in whole[:4]]
    short = train(TrainSettings(out=str(tmp_path / "short.pt"), iters=4, **common))["history"]
    assert [r["lr"] for r in short] != [r["lr"] for r in part]
    assert train_main(["--data", str(synth_root), "--iters", "8", "--schedule-iters", "0", "--out",
                       str(tmp_path / "x.pt")]) == 2
