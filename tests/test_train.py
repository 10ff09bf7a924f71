"""mempose-train on real synthetic NOCS-layout files: loss goes down, resume is exact, DDP keeps banks equal."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mempose.categories import NOCS
from mempose.data.synth import main as synth_main
from mempose.model.checkpoint import read_checkpoint
from mempose.model.config import get_preset
from mempose.model.losses import LOSS_TERMS
from mempose.model.network import MemPose
from mempose.safe_pickle import load_data_pickle
from mempose.train.cli import main as train_main
from mempose.train.dataset import NocsTrainDataset
from mempose.train.trainer import TrainSettings, batch_stream, epoch_batches, train


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    assert synth_main(["--out", str(root), "--frames", "8", "--seed", "3", "--split", "train", "--no-progress"]) == 0
    return root


def settings(out, data, **kw) -> TrainSettings:
    base = dict(data=[str(data)], out=str(out), preset="tiny", iters=6, batch=4, seed=0, save_every=3,
                log_every=1, progress=False, threads=1)
    base.update(kw)
    return TrainSettings(**base)


def test_epoch_batches_cover_items_once_and_are_seeded():
    batches = epoch_batches(10, 3, seed=1, epoch=0)
    flat = np.concatenate(batches)
    assert len(batches) == 3 and len(set(flat.tolist())) == 9
    assert all(np.array_equal(a, b) for a, b in zip(batches, epoch_batches(10, 3, seed=1, epoch=0)))
    assert not all(np.array_equal(a, b) for a, b in zip(batches, epoch_batches(10, 3, seed=1, epoch=1)))
    stream = batch_stream(list(range(10)), 3, seed=1, start_iter=4, rank=0, world=1)
    iteration, epoch, idx = next(stream)
    assert (iteration, epoch) == (4, 1) and np.array_equal(idx, epoch_batches(10, 3, 1, 1)[1])


def test_training_lowers_the_loss(tmp_path, synth_root):
    summary = train(settings(tmp_path / "ckpt.pt", synth_root, iters=24, max_lr=1e-3, base_lr=1e-3, cycles=1,
                             save_every=24))
    totals = [h["total"] for h in summary["history"]]
    assert len(totals) == 24
    assert np.mean(totals[-6:]) < 0.8 * np.mean(totals[:6]), totals
    model = MemPose.from_checkpoint(tmp_path / "ckpt.pt")
    assert model.train_meta["iterations"] == 24
    assert int(model.memory.fill.sum()) == 24 * 4  # every sample pushed one entry (warm-up)


def test_resume_continues_bit_for_bit(tmp_path, synth_root):
    straight = tmp_path / "straight.pt"
    train(settings(straight, synth_root, iters=6))
    split = tmp_path / "split.pt"
    train(settings(split, synth_root, iters=3))
    train(settings(split, synth_root, iters=6, resume=True))
    a, b = read_checkpoint(straight), read_checkpoint(split)
    assert a["train_meta"]["iterations"] == b["train_meta"]["iterations"] == 6
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert a["extra"]["history"] == b["extra"]["history"]


def test_loss_weights_change_on_resume_from_that_iteration_and_stay(tmp_path, synth_root):
    """A later cycle with another loss balance: ``--loss-weight`` on a resume applies from the saved
    iteration on (each logged total is the sum of that iteration's terms with the weights in force), is
    recorded once in the history and saved in the config, and a resume without the flag keeps it."""
    new_weights = {"nocs": 6.0, "pose": 0.5}
    changed = tmp_path / "changed.pt"
    train(settings(changed, synth_root, iters=3))
    summary = train(settings(changed, synth_root, iters=6, resume=True, loss_weights=new_weights))
    preset = get_preset("tiny").loss_weights
    assert preset["nocs"] != 6.0 and preset["pose"] != 0.5
    saved = {**preset, **new_weights}
    assert MemPose.from_checkpoint(changed).config.loss_weights == saved
    history = summary["history"]
    assert [r for r in history if "loss_weights" in r] == [{"iter": 3, "loss_weights": saved}]
    for record in (r for r in history if "total" in r):
        weights = preset if record["iter"] <= 3 else saved
        expected = sum(weights[name] * record[name] for name in LOSS_TERMS)
        assert record["total"] == pytest.approx(expected, rel=1e-5), record
    # 3 -> 4 with the flag, 4 -> 6 without it: the same run to the bit, the change recorded once
    stepped = tmp_path / "stepped.pt"
    train(settings(stepped, synth_root, iters=3))
    train(settings(stepped, synth_root, iters=4, resume=True, loss_weights=new_weights))
    train(settings(stepped, synth_root, iters=6, resume=True))
    a, b = read_checkpoint(changed), read_checkpoint(stepped)
    assert a["config"] == b["config"] and a["extra"]["history"] == b["extra"]["history"]
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert a["train_meta"]["last_loss"]["iter"] == 6


@pytest.fixture(scope="module")
def hidden_handle_root(synth_root, tmp_path_factory):
    """synth_root's frames with every mug's handle labelled hidden (the label pickles rewritten)."""
    root = tmp_path_factory.mktemp("hidden_handle")
    shutil.copytree(synth_root, root, dirs_exist_ok=True)
    mug = NOCS.class_id("mug")
    for path in root.rglob("*_label.pkl"):
        label = load_data_pickle(path)
        label["handle_visibility"] = np.where(np.asarray(label["class_ids"]) == mug, 0,
                                              np.asarray(label["handle_visibility"]))
        with open(path, "wb") as handle:
            pickle.dump(label, handle)
    return root


def test_symmetric_hidden_handle_turned_on_by_resume_applies_from_there_and_stays(tmp_path, hidden_handle_root):
    """``symmetric_hidden_handle`` on a resume: recorded once in the history, saved in the settings, kept
    by a later resume without it (3 -> 8 with it equals 3 -> 4 with it, 4 -> 8 without, to the bit), and
    it changes the training where hidden-handle mugs are drawn (3 -> 8 without it differs)."""
    data = hidden_handle_root
    drawn = NocsTrainDataset([str(data)], seed=0, augment=False)
    mug = drawn.categories.index("mug")
    hidden_mugs = 0
    for iteration, epoch, indices in batch_stream(drawn, 4, 0, 3, 0, 1):
        if iteration >= 8:
            break
        drawn.set_epoch(epoch)
        hidden_mugs += sum(int(drawn[int(i)]["category"]) == mug for i in indices)
    assert hidden_mugs > 0  # else the runs below could not differ

    def run(name, steps):
        out = tmp_path / f"{name}.pt"
        train(settings(out, data, iters=3))
        for iters, flag in steps:
            summary = train(settings(out, data, iters=iters, resume=True, symmetric_hidden_handle=flag))
        return read_checkpoint(out), summary

    turned_on, summary = run("on", [(8, True)])
    stepped, _ = run("stepped", [(4, True), (8, False)])
    plain, _ = run("plain", [(8, False)])
    assert [r for r in summary["history"] if "symmetric_hidden_handle" in r] == [
        {"iter": 3, "symmetric_hidden_handle": True}]
    assert json.loads(stepped["train_meta"]["settings"])["symmetric_hidden_handle"] is True
    assert json.loads(plain["train_meta"]["settings"])["symmetric_hidden_handle"] is False
    assert turned_on["extra"]["history"] == stepped["extra"]["history"]
    for key, value in turned_on["state_dict"].items():
        assert torch.equal(value, stepped["state_dict"][key]), key
    assert any(not torch.equal(value, plain["state_dict"][key]) for key, value in turned_on["state_dict"].items())
    with pytest.raises(ValueError, match="symmetric_hidden_handle"):
        train(settings(tmp_path / "other.pt", data, iters=2, symmetric_hidden_handle=True),
              dataset=NocsTrainDataset([str(data)], seed=0))


def test_instance_weights_given_on_resume_apply_from_there_and_stay(tmp_path, synth_root):
    """``instance_weights`` on a resume: recorded once in the history, saved in the settings, kept by a
    later resume without them (3 -> 6 with them equals 3 -> 4 with, 4 -> 6 without, to the bit), and
    they change which instances train (3 -> 6 without them differs)."""
    weights = {"mug": 20.0, "laptop": 0.05}

    def run(name, steps):
        out = tmp_path / f"{name}.pt"
        train(settings(out, synth_root, iters=3))
        for iters, given in steps:
            summary = train(settings(out, synth_root, iters=iters, resume=True, instance_weights=given))
        return read_checkpoint(out), summary

    turned_on, summary = run("on", [(6, weights)])
    stepped, _ = run("stepped", [(4, weights), (6, {})])
    plain, _ = run("plain", [(6, {})])
    assert [r for r in summary["history"] if "instance_weights" in r] == [{"iter": 3, "instance_weights": weights}]
    assert json.loads(stepped["train_meta"]["settings"])["instance_weights"] == weights
    assert json.loads(plain["train_meta"]["settings"])["instance_weights"] == {}
    assert turned_on["extra"]["history"] == stepped["extra"]["history"]
    for key, value in turned_on["state_dict"].items():
        assert torch.equal(value, stepped["state_dict"][key]), key
    assert any(not torch.equal(value, plain["state_dict"][key]) for key, value in turned_on["state_dict"].items())
    with pytest.raises(ValueError, match="instance_weights"):
        train(settings(tmp_path / "other.pt", synth_root, iters=2, instance_weights=weights),
              dataset=NocsTrainDataset([str(synth_root)], seed=0))


def test_cli_trains_and_reports_usage_errors(tmp_path, synth_root, capsys):
    out = tmp_path / "cli.pt"
    log = tmp_path / "log.jsonl"
    code = train_main(["--data", str(synth_root), "--iters", "2", "--batch", "2", "--out", str(out),
                       "--log", str(log), "--log-every", "1", "--no-progress", "--threads", "1"])
    assert code == 0 and out.exists() and len(log.read_text().splitlines()) == 2
    assert train_main(["--data", str(synth_root), "--iters", "2", "--batch", "64", "--out", str(tmp_path / "x.pt"),
                       "--no-progress"]) == 2
    assert "fewer than one batch" in capsys.readouterr().err


def _ddp_worker(rank: int, world: int, port: int, data: str, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        s = settings(os.path.join(out_dir, "ddp.pt"), data, iters=3, batch=4, save_every=3)
        summary = train(s, dataset=NocsTrainDataset([data], seed=0))
        bank = summary["model"].memory.bank.numpy()
        np.save(os.path.join(out_dir, f"bank{rank}.npy"), bank)
        np.save(os.path.join(out_dir, f"fill{rank}.npy"), summary["model"].memory.fill.numpy())
        weights = torch.cat([p.detach().flatten() for p in summary["model"].parameters()]).numpy()
        np.save(os.path.join(out_dir, f"weights{rank}.npy"), weights)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed not built")
def test_ddp_two_ranks_keep_identical_memory(tmp_path, synth_root):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, port, str(synth_root), str(tmp_path)), nprocs=2, join=True)
    bank0, bank1 = np.load(tmp_path / "bank0.npy"), np.load(tmp_path / "bank1.npy")
    assert np.array_equal(bank0, bank1)
    fill = np.load(tmp_path / "fill0.npy")
    assert np.array_equal(fill, np.load(tmp_path / "fill1.npy")) and fill.sum() == 3 * 4  # all ranks' entries
    assert np.array_equal(np.load(tmp_path / "weights0.npy"), np.load(tmp_path / "weights1.npy"))
    assert (tmp_path / "ddp.pt").exists()
