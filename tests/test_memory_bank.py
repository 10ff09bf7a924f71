"""The NumPy MemoryBank against the torch CategoryMemory (same noise -> same buffers), hand-made
cases of every rule, persistence and the no-torch import of the runtime package."""
from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from onnx_helpers import export_and_open

import mempose.memory_bank.bank as bank_module
from mempose.memory_bank import (
    MEMORY_STRATEGIES,
    MemoryBank,
    MemoryBankError,
    bank_checksum,
    choose_update_slot,
    cosine_to_rows,
    gumbel_from_uniform,
)
from mempose.model.memory import CategoryMemory

REPO_ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- naive twins


def naive_cosine(entry, rows):
    out = []
    for row in rows:
        dot = 0.0
        row_sq = 0.0
        entry_sq = 0.0
        for a, b in zip(row, entry):
            dot += float(a) * float(b)
            row_sq += float(a) * float(a)
            entry_sq += float(b) * float(b)
        out.append(dot / max(math.sqrt(row_sq) * math.sqrt(entry_sq), 1e-12))
    return np.array(out)


def naive_gumbel(noise_row):
    return np.array([-math.log(-math.log(min(max(float(u), 1e-12), 1 - 1e-12))) for u in noise_row])


def naive_slot(similarity, noise_row, strategy, gumbel_scale, topk):
    sims = [float(s) for s in similarity]
    if strategy == "merge":
        scores = sims
    elif strategy == "merge_gumbel":
        scores = [s + gumbel_scale * g for s, g in zip(sims, naive_gumbel(noise_row))]
    else:
        k = min(topk, len(sims))
        order = sorted(range(len(sims)), key=lambda i: -sims[i])  # Python's sort is stable
        return order[min(int(float(noise_row[0]) * k), k - 1)]
    best = 0
    for i, s in enumerate(scores):
        if s > scores[best]:
            best = i
    return best


def test_cosine_matches_naive_loop():
    rng = np.random.default_rng(0)
    rows = rng.standard_normal((7, 5)).astype(np.float32)
    rows[3] = 0.0  # zero row: clamped norm gives similarity 0, not NaN
    entry = rng.standard_normal(5).astype(np.float32)
    sim = cosine_to_rows(entry, rows)
    assert sim.dtype == np.float64 and sim.shape == (7,)
    np.testing.assert_allclose(sim, naive_cosine(entry, rows), rtol=0, atol=1e-12)
    assert sim[3] == 0.0
    assert cosine_to_rows(rows[1], rows)[1] == pytest.approx(1.0, abs=1e-12)


def test_gumbel_matches_naive_and_torch():
    rng = np.random.default_rng(1)
    noise = rng.random((3, 9), dtype=np.float32)
    noise[0, 0], noise[0, 1] = 0.0, 1.0  # the clip keeps both ends finite
    g = gumbel_from_uniform(noise)
    assert g.dtype == np.float64 and np.all(np.isfinite(g))
    np.testing.assert_allclose(g, np.stack([naive_gumbel(r) for r in noise]), rtol=0, atol=1e-12)
    torch_g = torch_gumbel_of(noise)
    np.testing.assert_allclose(g, torch_g, rtol=0, atol=1e-12)


def torch_gumbel_of(noise):
    from mempose.model.memory import gumbel_from_uniform as torch_gumbel

    return torch_gumbel(torch.from_numpy(noise)).numpy()


@pytest.mark.parametrize("strategy", ["merge", "merge_gumbel", "merge_topk"])
def test_choose_slot_matches_naive(strategy):
    rng = np.random.default_rng(2)
    for trial in range(200):
        sim = rng.uniform(-1, 1, 12)
        if trial % 3 == 0:
            sim = np.round(sim, 1)  # plenty of ties: lowest index must win
        noise_row = rng.random(12, dtype=np.float32)
        got = choose_update_slot(sim, noise_row, strategy, 0.1, 4)
        assert got == naive_slot(sim, noise_row, strategy, 0.1, 4)


def test_choose_slot_rejects_fifo():
    with pytest.raises(ValueError):
        choose_update_slot(np.zeros(3), np.zeros(3), "fifo")


def test_rows_match_naive_loop():
    rng = np.random.default_rng(3)
    bank = MemoryBank(rng.standard_normal((4, 5, 3)), np.full(4, 5), np.zeros(4, np.int64))
    cats = np.array([2, 0, 2, 3])
    got = bank.rows(cats)
    want = np.stack([bank.state()["bank"][c] for c in cats.tolist()])
    assert got.shape == (4, 5, 3) and got.dtype == np.float32 and got.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(got, want)
    single = bank.rows(1)
    assert single.shape == (5, 3)
    single[:] = 99.0  # a copy: the bank is unaffected
    assert not np.any(bank.state()["bank"] == 99.0)
    with pytest.raises(ValueError):
        bank.rows(4)
    with pytest.raises(ValueError):
        bank.rows(np.array([0, -1]))


# --------------------------------------------------------------------------- parity with torch


def torch_memory(strategy, cats=6, length=96, dim=32, **kw):
    torch.manual_seed(0)
    return CategoryMemory(num_categories=cats, length=length, feat_dim=dim, entry_dim=dim, strategy=strategy, **kw)


def assert_same_state(bank: MemoryBank, mem: CategoryMemory, where: str = ""):
    state = bank.state()
    assert np.abs(state["bank"] - mem.bank.numpy()).max() <= 1e-6, where
    np.testing.assert_array_equal(state["fill"], mem.fill.numpy(), err_msg=where)
    np.testing.assert_array_equal(state["fifo_ptr"], mem.fifo_ptr.numpy(), err_msg=where)


@pytest.mark.parametrize("strategy", MEMORY_STRATEGIES)
def test_parity_with_torch_over_300_calls(strategy):
    K, L, D = 6, 96, 32
    rng = np.random.default_rng(10)
    mem = torch_memory(strategy, K, L, D)
    bank = MemoryBank.empty(K, L, D, strategy=strategy)
    first_warm_bank = None
    for call in range(300):
        batch = int(rng.integers(1, 5))
        cats = rng.integers(0, K, batch).astype(np.int64)
        entries = rng.standard_normal((batch, D)).astype(np.float32)
        noise = rng.random((batch, L), dtype=np.float32)
        mem.update(torch.from_numpy(cats), torch.from_numpy(entries), noise=torch.from_numpy(noise))
        bank.update(cats, entries, noise)
        assert_same_state(bank, mem, f"{strategy} call {call}")
        np.testing.assert_array_equal(bank.rows(cats), mem.bank[torch.from_numpy(cats)].numpy())
        np.testing.assert_array_equal(bank.warm(), mem.warm().numpy())
        if first_warm_bank is None and bank.warm().all():
            first_warm_bank = bank.state()["bank"]
    # The run covered warm-up of every category and a real stretch of the post-warm rule.
    assert first_warm_bank is not None and bank.warm().all()
    changed_rows = np.any(first_warm_bank != bank.state()["bank"], axis=-1).sum()
    assert changed_rows >= 20
    if strategy == "fifo":
        assert np.any(bank.state()["fifo_ptr"] > 0)
    else:
        assert np.all(bank.state()["fifo_ptr"] == 0)


def test_strategies_differ_on_the_same_stream():
    K, L, D = 2, 8, 16
    finals = {}
    for strategy in ("merge", "merge_gumbel", "merge_topk"):
        rng = np.random.default_rng(11)
        bank = MemoryBank.empty(K, L, D, strategy=strategy)
        for _ in range(60):
            bank.update(rng.integers(0, K, 2), rng.standard_normal((2, D)), rng.random((2, L), dtype=np.float32))
        finals[strategy] = bank.state()["bank"]
    assert not np.array_equal(finals["merge"], finals["merge_gumbel"])
    assert not np.array_equal(finals["merge"], finals["merge_topk"])


def test_from_torch_state_then_continue_in_parity():
    class Holder(torch.nn.Module):
        def __init__(self, memory):
            super().__init__()
            self.memory = memory

    mem = torch_memory("merge_gumbel", cats=3, length=10, dim=8)
    rng = np.random.default_rng(12)
    for _ in range(20):  # part-way through warm-up, some categories warm
        cats = rng.integers(0, 3, 3)
        mem.update(torch.from_numpy(cats), torch.from_numpy(rng.standard_normal((3, 8)).astype(np.float32)))
    state = {k: v.numpy() for k, v in Holder(mem).state_dict().items()}
    bank = MemoryBank.from_torch_state(state, strategy="merge_gumbel", categories=["a", "b", "c"])
    assert bank.shape == (3, 10, 8) and bank.categories == ("a", "b", "c")
    assert_same_state(bank, mem)
    for _ in range(30):
        cats = rng.integers(0, 3, 2).astype(np.int64)
        entries = rng.standard_normal((2, 8)).astype(np.float32)
        noise = rng.random((2, 10), dtype=np.float32)
        mem.update(torch.from_numpy(cats), torch.from_numpy(entries), noise=torch.from_numpy(noise))
        bank.update(cats, entries, noise)
        assert_same_state(bank, mem)
    with pytest.raises(MemoryBankError, match="memory.bank"):
        MemoryBank.from_torch_state({}, strategy="merge")
    bad = dict(state, **{"memory.fill": np.full(3, 11, np.int64)})
    with pytest.raises(MemoryBankError, match="fill"):
        MemoryBank.from_torch_state(bad, strategy="merge")


def test_step_matches_torch_forward_with_onnx_read():
    """Runtime path (NumPy step + exported read + warm mask) equals the torch forward, both modes."""
    torch.manual_seed(13)
    K, L, C, M = 3, 6, 16, 5
    mem = CategoryMemory(num_categories=K, length=L, feat_dim=C, entry_dim=C, strategy="merge_gumbel").eval()

    class ReadSeam(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, global_feats, memory_rows):
            return self.m.read(global_feats, memory_rows)

    sess = export_and_open(ReadSeam(mem), (torch.randn(2, M, C), torch.randn(2, L, C)),
                           ["global_feats", "memory_rows"], ["aug_feats"])
    mem.eval()  # export restores the wrapper's (training) mode on every submodule

    mem.set_inference_mode("update")
    bank = MemoryBank.empty(K, L, C, strategy="merge_gumbel", mode="update")
    rng = np.random.default_rng(14)
    for frame in range(14):
        if frame == 10:  # switch both to the paper's frozen protocol
            mem.set_inference_mode("frozen")
            bank.mode = "frozen"
        batch = int(rng.integers(1, 4))
        cats = rng.integers(0, K, batch).astype(np.int64)
        glob = rng.standard_normal((batch, M, C)).astype(np.float32)
        local = torch.from_numpy(rng.standard_normal((batch, M, C)).astype(np.float32))
        noise = rng.random((batch, L), dtype=np.float32)
        with torch.no_grad():
            entries = mem.make_entry(local)
            want = mem(torch.from_numpy(glob), entries, torch.from_numpy(cats), noise=torch.from_numpy(noise))
        rows, warm = bank.step(cats, entries.numpy(), noise)
        assert rows.shape == (batch, L, C) and warm.shape == (batch,) and warm.dtype == bool
        (read,) = sess.run(None, {"global_feats": glob, "memory_rows": rows})
        got = np.where(warm[:, None, None], read, glob)
        assert np.abs(got - want.numpy()).max() < 1e-4, frame
        assert_same_state(bank, mem, f"frame {frame}")
    assert bank.warm().any()


# --------------------------------------------------------------------------- hand-made rules


def filled(strategy="merge", rows=None, length=3, dim=2, cats=2, **kw) -> MemoryBank:
    bank = MemoryBank.empty(cats, length, dim, strategy=strategy, **kw)
    if rows is not None:
        state = bank.state()
        state["bank"][0] = np.asarray(rows, dtype=np.float32)
        state["fill"][0] = length
        bank = MemoryBank(state["bank"], state["fill"], state["fifo_ptr"], strategy=strategy, **kw)
    return bank


def test_warmup_pushes_in_order_per_category():
    bank = filled()
    bank.update(np.array([0, 1, 0]), np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]), np.full((3, 3), 0.5))
    state = bank.state()
    assert state["fill"].tolist() == [2, 1]
    np.testing.assert_array_equal(state["bank"][0], [[1, 2], [5, 6], [0, 0]])
    np.testing.assert_array_equal(state["bank"][1, 0], [3, 4])
    assert bank.warm().tolist() == [False, False]
    bank.update(np.array([0, 0]), np.array([[7.0, 8.0], [1.0, 2.0]]))  # fills, then merges at once
    state = bank.state()
    assert state["fill"].tolist() == [3, 1] and bank.warm().tolist() == [True, False]
    np.testing.assert_array_equal(state["bank"][0], [[1, 2], [5, 6], [7, 8]])  # [1,2] merged into itself


def test_merge_averages_most_similar_row():
    bank = filled("merge", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    bank.update(np.array([0]), np.array([[0.2, 0.9]]))
    np.testing.assert_allclose(bank.state()["bank"][0], [[1.0, 0.0], [0.1, 0.95], [-1.0, 0.0]], atol=1e-7)
    assert bank.state()["fill"].tolist() == [3, 0]


def test_merge_gumbel_noise_can_redirect_update():
    bank = filled("merge_gumbel", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], gumbel_scale=0.1)
    noise = np.array([[0.01, 0.9999999, 0.01]], dtype=np.float32)  # huge Gumbel value on row 1
    bank.update(np.array([0]), np.array([[1.0, 0.1]]), noise)  # plain merge would pick row 0
    np.testing.assert_allclose(bank.state()["bank"][0, 1], [0.5, 0.55], atol=1e-7)
    np.testing.assert_array_equal(bank.state()["bank"][0, 0], [1.0, 0.0])
    neutral = filled("merge_gumbel", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    plain = filled("merge", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    for b in (neutral, plain):  # equal noise everywhere shifts every score alike
        b.update(np.array([0]), np.array([[0.3, 0.8]]), np.full((1, 3), 0.5, np.float32))
    np.testing.assert_array_equal(neutral.state()["bank"], plain.state()["bank"])


def test_merge_topk_picks_by_noise_among_top_k():
    bank = filled("merge_topk", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.7, 0.7]], length=4, topk=2)
    entry = np.array([[1.0, 0.2]])  # most similar: row 0, then row 3
    bank.update(np.array([0]), entry, np.array([[0.6, 0, 0, 0]], np.float32))  # floor(1.2) = 1 -> row 3
    np.testing.assert_allclose(bank.state()["bank"][0, 3], [0.85, 0.45], atol=1e-7)
    np.testing.assert_array_equal(bank.state()["bank"][0, 0], [1.0, 0.0])
    bank.update(np.array([0]), entry, np.array([[0.2, 0, 0, 0]], np.float32))  # floor(0.4) = 0 -> row 0
    np.testing.assert_allclose(bank.state()["bank"][0, 0], [1.0, 0.1], atol=1e-7)
    top = filled("merge_topk", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.7, 0.7]], length=4, topk=2)
    top.update(np.array([0]), entry, np.array([[0.9999999, 0, 0, 0]], np.float32))  # clamped to k-1
    np.testing.assert_allclose(top.state()["bank"][0, 3], [0.85, 0.45], atol=1e-7)


def test_fifo_overwrites_oldest_and_wraps():
    bank = filled("fifo")
    for v in range(1, 4):  # warm-up pushes 1, 2, 3; the pointer stays at 0
        bank.update(np.array([0]), np.array([[float(v), 0.0]]))
        assert bank.state()["fifo_ptr"].tolist() == [0, 0]
    for v in range(4, 8):  # 4 -> slot 0, 5 -> 1, 6 -> 2, 7 -> 0
        bank.update(np.array([0]), np.array([[float(v), 0.0]]))
    assert bank.state()["bank"][0, :, 0].tolist() == [7.0, 5.0, 6.0]
    assert bank.state()["fifo_ptr"].tolist() == [1, 0]


def test_sequential_updates_within_a_batch():
    bank = filled("merge", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    bank.update(np.array([0, 0]), np.array([[0.0, 0.8], [0.0, 0.4]]))
    # The second entry merges into the row the first one already changed.
    np.testing.assert_allclose(bank.state()["bank"][0, 1], [0.0, 0.5 * (0.5 * (1.0 + 0.8) + 0.4)], atol=1e-7)


def test_frozen_step_leaves_bank_unchanged_and_draws_no_noise():
    rng = np.random.default_rng(20)
    bank = MemoryBank(rng.standard_normal((3, 4, 2)), np.array([4, 2, 0]), np.zeros(3, np.int64),
                      strategy="merge_gumbel", seed=1)
    before = bank.state()
    rows, warm = bank.step(np.array([0, 1, 2]), rng.standard_normal((3, 2)))
    for key, value in bank.state().items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)
    np.testing.assert_array_equal(rows, before["bank"][[0, 1, 2]])
    assert warm.tolist() == [True, False, False]
    # The generator did not advance: the next draw is the first draw of seed 1.
    np.testing.assert_array_equal(bank.new_noise(1), np.random.default_rng(1).random((1, 4), dtype=np.float32))
    with pytest.raises(ValueError):
        bank.step(np.array([0]), np.zeros((1, 3)))
    with pytest.raises(ValueError):
        bank.mode = "training"


def test_update_then_read_in_update_mode():
    rng = np.random.default_rng(21)
    bank = MemoryBank(rng.standard_normal((3, 5, 8)), np.full(3, 5), np.zeros(3, np.int64),
                      strategy="merge_gumbel", mode="update")
    before = bank.state()["bank"]
    cats = np.array([2, 0])
    rows, warm = bank.step(cats, rng.standard_normal((2, 8)), rng.random((2, 5), dtype=np.float32))
    after = bank.state()["bank"]
    assert not np.array_equal(before, after)
    np.testing.assert_array_equal(rows, after[cats])  # the read sees this step's update
    assert not np.array_equal(rows, before[cats])
    assert warm.tolist() == [True, True]


def test_update_applies_whatever_the_mode():
    bank = filled("merge", mode="frozen")
    bank.update(np.array([1]), np.array([[1.0, 1.0]]))
    assert bank.state()["fill"].tolist() == [0, 1]


def test_noise_drawn_from_seeded_generator_for_every_entry():
    rng = np.random.default_rng(22)
    cats = [rng.integers(0, 2, 3) for _ in range(10)]
    entries = [rng.standard_normal((3, 4)) for _ in range(10)]
    auto = MemoryBank.empty(2, 4, 4, strategy="merge_gumbel", seed=5)
    explicit = MemoryBank.empty(2, 4, 4, strategy="merge_gumbel")
    stream = np.random.default_rng(5)
    for c, e in zip(cats, entries):
        auto.update(c, e)
        explicit.update(c, e, stream.random((3, 4), dtype=np.float32))  # one row per entry, warm or not
    np.testing.assert_array_equal(auto.state()["bank"], explicit.state()["bank"])
    twin = auto.copy()  # copies carry the generator state
    c, e = np.array([0, 1]), rng.standard_normal((2, 4))
    auto.update(c, e)
    twin.update(c, e)
    np.testing.assert_array_equal(auto.state()["bank"], twin.state()["bank"])
    twin.update(c, e)
    assert not np.array_equal(auto.state()["bank"], twin.state()["bank"])  # independent buffers


def test_refused_update_leaves_state_untouched():
    bank = filled("merge", [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    before = bank.state()
    with pytest.raises(ValueError, match="category index 2"):
        bank.update(np.array([0, 2]), np.ones((2, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        bank.update(np.array([0, 0]), np.array([[1.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match="noise"):
        bank.update(np.array([0]), np.ones((1, 2)), np.ones((1, 4)))
    with pytest.raises(ValueError, match="entries"):
        bank.update(np.array([0]), np.ones((1, 3)))
    for key, value in bank.state().items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)


def test_constructor_validation():
    z = np.zeros((2, 3, 4), np.float32)
    with pytest.raises(ValueError, match="strategy"):
        MemoryBank(z, np.zeros(2, np.int64), np.zeros(2, np.int64), strategy="lru")
    with pytest.raises(ValueError, match="fill"):
        MemoryBank(z, np.array([0, 4]), np.zeros(2, np.int64))
    with pytest.raises(ValueError, match="fifo_ptr"):
        MemoryBank(z, np.zeros(2, np.int64), np.array([0, 3]))
    with pytest.raises(ValueError, match="category names"):
        MemoryBank(z, np.zeros(2, np.int64), np.zeros(2, np.int64), categories=["a"])
    with pytest.raises(ValueError, match="integers"):
        MemoryBank(z, np.zeros(2), np.zeros(2, np.int64))
    bank = MemoryBank.empty(6, 96, 64)
    assert (bank.num_categories, bank.length, bank.dim) == (6, 96, 64)
    assert bank.strategy == "merge_gumbel" and bank.gumbel_scale == 0.1 and bank.mode == "frozen"


# --------------------------------------------------------------------------- persistence


def saved_bank(tmp_path, shape=(3, 5, 4), categories=("bottle", "bowl", "mug")) -> tuple[MemoryBank, Path]:
    rng = np.random.default_rng(30)
    K, L, D = shape
    bank = MemoryBank(rng.standard_normal(shape), rng.integers(0, L + 1, K), rng.integers(0, L, K),
                      strategy="merge_topk", gumbel_scale=0.2, topk=3, categories=categories)
    path = tmp_path / "memory_bank.npz"
    bank.save(path)
    return bank, path


def test_save_load_round_trip(tmp_path):
    bank, path = saved_bank(tmp_path)
    loaded = MemoryBank.load(path, expected_shape=(3, 5, 4), expected_categories=["bottle", "bowl", "mug"],
                             mode="update")
    for key, value in bank.state().items():
        np.testing.assert_array_equal(loaded.state()[key], value, err_msg=key)
        assert loaded.state()[key].dtype == value.dtype
    assert (loaded.strategy, loaded.gumbel_scale, loaded.topk) == ("merge_topk", 0.2, 3)
    assert loaded.categories == ("bottle", "bowl", "mug") and loaded.mode == "update"
    with np.load(path, allow_pickle=False) as archive:
        assert set(archive.files) == {"bank", "fill", "fifo_ptr", "metadata"}
        meta = json.loads(str(archive["metadata"]))
    assert meta["format_version"] == 1 and meta["shape"] == [3, 5, 4]
    assert meta["sha256"] == bank_checksum(*[bank.state()[k] for k in ("bank", "fill", "fifo_ptr")])
    assert sorted(os.listdir(tmp_path)) == ["memory_bank.npz"]  # no temp file left behind
    # Saving over an existing file replaces it.
    loaded.update(np.array([0]), np.ones((1, 4)))
    loaded.save(path)
    np.testing.assert_array_equal(MemoryBank.load(path).state()["bank"], loaded.state()["bank"])


def test_save_failure_mid_write_keeps_original(tmp_path, monkeypatch):
    bank, path = saved_bank(tmp_path)
    original = path.read_bytes()

    def broken_savez(file, **arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    bank.update(np.array([0]), np.ones((1, 4)))
    with pytest.raises(OSError, match="disk full"):
        bank.save(path)
    assert path.read_bytes() == original
    assert sorted(os.listdir(tmp_path)) == ["memory_bank.npz"]
    with pytest.raises(OSError):
        bank.save(tmp_path / "fresh.npz")
    assert sorted(os.listdir(tmp_path)) == ["memory_bank.npz"]  # nothing under the new name either


def test_save_failure_at_rename_keeps_original(tmp_path, monkeypatch):
    bank, path = saved_bank(tmp_path)
    original = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError("rename failed")

    monkeypatch.setattr(bank_module.os, "replace", broken_replace)
    bank.update(np.array([1]), np.ones((1, 4)))
    with pytest.raises(OSError, match="rename failed"):
        bank.save(path)
    assert path.read_bytes() == original
    assert sorted(os.listdir(tmp_path)) == ["memory_bank.npz"]


def expect_error(path, *fragments, **load_kw):
    with pytest.raises(MemoryBankError) as info:
        MemoryBank.load(path, **load_kw)
    message = str(info.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, message
    assert isinstance(info.value, ValueError) and info.value.path == str(path)
    return message


def test_load_missing_file(tmp_path):
    expect_error(tmp_path / "nope.npz", "missing file")
    expect_error(tmp_path, "not a regular file")


@pytest.mark.parametrize("cut", [lambda size: size // 2, lambda size: 10, lambda size: 0],
                         ids=["half", "10-bytes", "empty"])
def test_load_truncated_file(tmp_path, cut):
    _, path = saved_bank(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[:cut(len(data))])
    expect_error(path, "truncated or corrupt")


def _write_text(path):
    path.write_text("hello, not an archive")


def _write_npy(path):
    np.save(path, np.zeros(3))


def _write_npz_without_fill(path):
    np.savez(path, bank=np.zeros((1, 1, 1), np.float32))


@pytest.mark.parametrize("name, write, fragment", [
    ("bank.npz", _write_text, "not a readable npz"),
    ("single.npy", _write_npy, "not an npz archive"),
    ("other.npz", _write_npz_without_fill, "no array 'fill'"),
], ids=["text", "npy", "no-fill"])
def test_load_not_an_npz(tmp_path, name, write, fragment):
    path = tmp_path / name
    write(path)
    expect_error(path, fragment)


def test_load_flipped_byte_is_caught(tmp_path):
    _, path = saved_bank(tmp_path, shape=(6, 96, 16), categories=None)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the bank array, the largest member
    path.write_bytes(bytes(data))
    expect_error(path, "corrupt")


def rewrite(path, meta_changes=None, **array_changes):
    """Rewrite an archive with some arrays / metadata fields replaced (zip CRCs stay valid)."""
    with np.load(path, allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    meta = json.loads(str(arrays["metadata"]))
    meta.update(meta_changes or {})
    arrays.update(array_changes)
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)


def _flipped_bank_bit(state):
    tampered = state["bank"]
    tampered.view(np.uint32)[1, 2, 3] ^= 1  # one flipped bit, same dtype and shape
    return {}, {"bank": tampered}


def _fill_out_of_range(state):
    bad_fill = state["fill"].copy()
    bad_fill[0] = 6
    return {"sha256": bank_checksum(state["bank"], bad_fill, state["fifo_ptr"])}, {"fill": bad_fill}


# Each case rewrites a fresh archive: (state -> (metadata changes, array changes)), message fragments.
TAMPERED_CONTENTS = {
    "checksum": (_flipped_bank_bit, ("checksum mismatch",)),
    "format-version": (lambda state: ({"format_version": 2}, {}), ("format version 2",)),
    "fill-dtype": (lambda state: ({}, {"fill": state["fill"].astype(np.int32)}), ("fill is int32",)),
    "shape": (lambda state: ({"shape": [3, 5, 5]}, {}), ("does not match its metadata shape",)),
    "fill-range": (_fill_out_of_range, ("fill", "outside [0, L=5]")),
    "strategy": (lambda state: ({"strategy": "lru"}, {}), ("invalid contents", "lru")),
}


@pytest.mark.parametrize("case", TAMPERED_CONTENTS)
def test_load_bad_contents(tmp_path, case):
    tamper, fragments = TAMPERED_CONTENTS[case]
    bank, path = saved_bank(tmp_path)
    meta_changes, array_changes = tamper(bank.state())
    rewrite(path, meta_changes, **array_changes)
    expect_error(path, *fragments)


def test_load_wrong_expected_shape(tmp_path):
    _, path = saved_bank(tmp_path, shape=(6, 96, 64), categories=None)
    expect_error(path, "bank (6, 96, 64) does not match the manifest's (6, 96, 256)", expected_shape=(6, 96, 256))
    assert MemoryBank.load(path, expected_shape=(6, 96, 64)).shape == (6, 96, 64)


def test_load_wrong_categories(tmp_path):
    _, path = saved_bank(tmp_path)
    expect_error(path, "unknown: ['mug']", "missing: ['can']", expected_categories=["bottle", "bowl", "can"])
    expect_error(path, "do not match", expected_categories=["bowl", "bottle", "mug"])  # order is the index
    (tmp_path / "unnamed").mkdir()
    _, unnamed = saved_bank(tmp_path / "unnamed", categories=None)
    expect_error(unnamed, "no category names", expected_categories=["bottle", "bowl", "mug"])


# --------------------------------------------------------------------------- runtime import


def test_import_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import mempose.memory_bank as mb\n"
        "import numpy as np\n"
        "b = mb.MemoryBank.empty(2, 3, 4, strategy='merge', seed=0)\n"
        "b.update(np.array([0, 1]), np.ones((2, 4)))\n"
        "assert b.state()['fill'].tolist() == [1, 1]\n"
        "assert sys.modules['torch'] is None\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


# --------------------------------------------------------------------------- hostile archives
def write_members(path, **members) -> None:
    """An npz-like zip of raw ``<name>.npy`` members (bytes written as given)."""
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(f"{name}.npy", data)


def npy_bytes(array, **kw) -> bytes:
    handle = io.BytesIO()
    np.save(handle, array, **kw)
    return handle.getvalue()


def test_members_are_checked_from_their_headers_before_they_are_read(tmp_path):
    """(A real deflate bomb, with peak RSS, is in test_hostile_files.py.)"""
    bank, path = saved_bank(tmp_path)
    state = {key: npy_bytes(value) for key, value in bank.state().items()}
    state["metadata"] = npy_bytes(np.array(json.dumps(bank.metadata())))
    arrays = bank_module.read_bank_archive(path, expected_shape=(3, 5, 4))
    assert set(arrays) == {"bank", "fill", "fifo_ptr", "metadata"} and arrays["bank"].shape == (3, 5, 4)

    cases = [
        ({"bank": state["bank"] + b"\0" * 8},
         "member bank.npy is {} bytes uncompressed but its header (float32 (3, 5, 4)) implies {}"),
        ({"fill": npy_bytes(np.zeros(4, np.int64))}, "fill (4,) and fifo_ptr (3,) must both be (3,)"),
        ({"fifo_ptr": npy_bytes(np.array([None, 1, 2], dtype=object), allow_pickle=True)},
         "member fifo_ptr.npy holds Python objects"),
        ({"metadata": npy_bytes(np.array("x" * (bank_module.MAX_METADATA_BYTES // 4 + 1)))},
         "metadata is <U262145 () (1048580 bytes), expected one string of at most 1048576 bytes"),
        ({"metadata": npy_bytes(np.zeros(3))}, "metadata is float64 (3,)"),
        ({"bank": npy_bytes(np.zeros((3, 5, 4), ">f4"))}, "bank is >f4 (3, 5, 4), expected float32"),
    ]
    for change, reason in cases:
        members = {**state, **change}
        write_members(path, **members)
        if "{}" in reason:
            size = len(members["bank"])
            reason = reason.format(size, size - 8)
        expect_error(path, reason)
