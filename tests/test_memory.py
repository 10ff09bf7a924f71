"""Rules of MemPose's category memory on hand-made vectors whose results are known."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from onnx_helpers import export_and_open

from mempose.model.memory import CategoryMemory, gumbel_from_uniform


def small_memory(strategy: str = "merge", length: int = 3, dim: int = 2, cats: int = 2, **kw) -> CategoryMemory:
    torch.manual_seed(0)
    return CategoryMemory(num_categories=cats, length=length, feat_dim=dim, entry_dim=dim, strategy=strategy, **kw)


def fill_bank(mem: CategoryMemory, cat: int, rows: list[list[float]]) -> None:
    with torch.no_grad():
        mem.bank[cat] = torch.tensor(rows, dtype=torch.float32)
        mem.fill[cat] = mem.length


def test_buffers_are_state_not_parameters():
    mem = small_memory()
    names = dict(mem.named_parameters())
    assert not any("bank" in n or "fill" in n for n in names)
    state = mem.state_dict()
    assert {"bank", "fill", "fifo_ptr"} <= set(state)
    assert state["bank"].shape == (2, 3, 2)


def test_default_shapes_match_paper():
    mem = CategoryMemory()
    assert mem.bank.shape == (6, 96, 256)
    assert mem.strategy == "merge_gumbel" and mem.gumbel_scale == 0.1


def test_warmup_pushes_in_order_per_category():
    mem = small_memory()
    e = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    mem.update(torch.tensor([0, 1, 0]), e, noise=torch.rand(3, 3))
    assert mem.fill.tolist() == [2, 1]
    assert torch.equal(mem.bank[0, :2], torch.tensor([[1.0, 2.0], [5.0, 6.0]]))
    assert torch.equal(mem.bank[1, 0], torch.tensor([3.0, 4.0]))
    assert torch.equal(mem.bank[0, 2], torch.zeros(2))
    assert mem.warm().tolist() == [False, False]


def test_read_is_off_until_category_full_and_on_in_the_filling_step():
    mem = small_memory(length=2, dim=4)
    mem.train()
    glob = torch.randn(1, 5, 4)
    local = torch.randn(1, 5, 4)
    cat0 = torch.tensor([0])
    out = mem(glob, mem.make_entry(local), cat0)  # first push: read off
    assert torch.equal(out, glob)
    out = mem(glob, mem.make_entry(local), cat0)  # second push fills the buffer: update before read -> read on
    assert mem.fill.tolist() == [2, 0]
    assert not torch.allclose(out, glob)
    out1 = mem(glob, mem.make_entry(local), torch.tensor([1]))  # other category still warming up
    assert torch.equal(out1, glob)


def test_merge_averages_most_similar_row():
    mem = small_memory("merge")
    fill_bank(mem, 0, [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    mem.update(torch.tensor([0]), torch.tensor([[0.2, 0.9]]), noise=torch.rand(1, 3))
    expected = torch.tensor([[1.0, 0.0], [0.1, 0.95], [-1.0, 0.0]])
    assert torch.allclose(mem.bank[0], expected)
    assert mem.fill.tolist() == [3, 0]


def test_merge_gumbel_noise_can_redirect_update():
    mem = small_memory("merge_gumbel", gumbel_scale=0.1)
    fill_bank(mem, 0, [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    entry = torch.tensor([[1.0, 0.1]])  # cos: 0.995, 0.0995, -0.995
    # u close to 1 gives a large Gumbel value for row 1, u close to 0 a very negative one elsewhere.
    noise = torch.tensor([[0.01, 0.9999999, 0.01]])
    g = gumbel_from_uniform(noise)[0].numpy()
    cos = np.array([1.0, 0.1, -1.0]) / math.sqrt(1.01)
    assert int(np.argmax(cos + 0.1 * g)) == 1
    mem.update(torch.tensor([0]), entry, noise=noise)
    assert torch.allclose(mem.bank[0, 1], torch.tensor([0.5, 0.55]))
    assert torch.equal(mem.bank[0, 0], torch.tensor([1.0, 0.0]))


def test_merge_gumbel_with_neutral_noise_equals_merge():
    # Equal noise in every slot adds the same constant to every score.
    a, b = small_memory("merge_gumbel"), small_memory("merge")
    rows = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]
    fill_bank(a, 1, rows)
    fill_bank(b, 1, rows)
    e = torch.tensor([[0.3, 0.8]])
    n = torch.full((1, 3), 0.5)
    a.update(torch.tensor([1]), e, noise=n)
    b.update(torch.tensor([1]), e, noise=n)
    assert torch.equal(a.bank, b.bank)


def test_merge_topk_picks_by_noise_among_top_k():
    mem = small_memory("merge_topk", length=4, topk=2)
    fill_bank(mem, 0, [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.7, 0.7]])
    entry = torch.tensor([[1.0, 0.2]])  # most similar: row 0, then row 3
    mem.update(torch.tensor([0]), entry, noise=torch.tensor([[0.6, 0.0, 0.0, 0.0]]))  # floor(0.6*2)=1
    assert torch.allclose(mem.bank[0, 3], torch.tensor([0.85, 0.45]))
    assert torch.equal(mem.bank[0, 0], torch.tensor([1.0, 0.0]))
    mem.update(torch.tensor([0]), entry, noise=torch.tensor([[0.2, 0.0, 0.0, 0.0]]))  # floor(0.4)=0
    assert torch.allclose(mem.bank[0, 0], torch.tensor([1.0, 0.1]))


def test_fifo_overwrites_oldest_and_wraps():
    mem = small_memory("fifo")
    cat = torch.tensor([0])
    for v in range(1, 4):  # warm-up pushes 1, 2, 3
        mem.update(cat, torch.tensor([[float(v), 0.0]]))
    for v in range(4, 8):  # then 4 -> slot 0, 5 -> 1, 6 -> 2, 7 -> 0
        mem.update(cat, torch.tensor([[float(v), 0.0]]))
    assert mem.bank[0, :, 0].tolist() == [7.0, 5.0, 6.0]
    assert mem.fifo_ptr.tolist() == [1, 0]


def test_sequential_updates_within_a_batch():
    mem = small_memory("merge")
    fill_bank(mem, 0, [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    entries = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    mem.update(torch.tensor([0, 0]), entries)
    # Both merge into row 0 one after the other: unchanged value, but the second sees the first.
    assert torch.equal(mem.bank[0, 0], torch.tensor([1.0, 0.0]))
    entries = torch.tensor([[0.0, 0.8], [0.0, 0.4]])
    mem.update(torch.tensor([0, 0]), entries)
    assert torch.allclose(mem.bank[0, 1], torch.tensor([0.0, 0.5 * (0.5 * (1.0 + 0.8) + 0.4)]))


def warm_memory(strategy: str = "merge_gumbel", dim: int = 8, length: int = 5) -> CategoryMemory:
    mem = CategoryMemory(num_categories=3, length=length, feat_dim=dim, entry_dim=dim, strategy=strategy)
    with torch.no_grad():
        mem.bank.copy_(torch.randn(3, length, dim))
        mem.fill.fill_(length)
    return mem


def test_update_before_read():
    torch.manual_seed(1)
    mem = warm_memory()
    mem.eval()
    mem.set_inference_mode("update")
    glob, local = torch.randn(2, 6, 8), torch.randn(2, 6, 8)
    cat = torch.tensor([2, 0])
    before = mem.bank.clone()
    noise = torch.rand(2, 5)
    with torch.no_grad():
        out = mem(glob, mem.make_entry(local), cat, noise=noise)
    after = mem.bank.clone()
    assert not torch.equal(before, after)
    with torch.no_grad():
        assert torch.allclose(out, mem.read(glob, after[cat]), atol=1e-6)
        assert not torch.allclose(out, mem.read(glob, before[cat]), atol=1e-4)


def test_frozen_inference_leaves_buffers_unchanged():
    torch.manual_seed(2)
    mem = warm_memory()
    mem.eval()
    state = {k: v.clone() for k, v in mem.state_dict().items()}
    with torch.no_grad():
        mem(torch.randn(3, 6, 8), mem.make_entry(torch.randn(3, 6, 8)), torch.tensor([0, 1, 2]))
    for k, v in mem.state_dict().items():
        assert torch.equal(v, state[k]), k
    # Frozen also means no warm-up pushes for an empty category.
    empty = CategoryMemory(num_categories=2, length=4, feat_dim=8, entry_dim=8).eval()
    with torch.no_grad():
        empty(torch.randn(1, 6, 8), empty.make_entry(torch.randn(1, 6, 8)), torch.tensor([0]))
    assert empty.fill.tolist() == [0, 0]


@pytest.mark.parametrize("strategy", ["merge", "merge_gumbel", "merge_topk", "fifo"])
def test_reproducible_with_fixed_noise_source(strategy):
    results = []
    for _ in range(2):
        torch.manual_seed(3)
        mem = CategoryMemory(num_categories=2, length=4, feat_dim=8, entry_dim=8, strategy=strategy)
        gen = torch.Generator().manual_seed(123)
        data = torch.Generator().manual_seed(7)
        for _ in range(12):
            cats = torch.randint(0, 2, (3,), generator=data)
            mem.update(cats, torch.randn(3, 8, generator=data), generator=gen)
        results.append((mem.bank.clone(), mem.fill.clone()))
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])


def test_gumbel_different_noise_gives_different_bank():
    banks = []
    for seed in (1, 2):
        torch.manual_seed(3)
        mem = warm_memory("merge_gumbel", length=16)
        gen = torch.Generator().manual_seed(seed)
        data = torch.Generator().manual_seed(7)
        for _ in range(20):
            mem.update(torch.tensor([0]), torch.randn(1, 8, generator=data), generator=gen)
        banks.append(mem.bank.clone())
    assert not torch.equal(banks[0], banks[1])


def test_gradients_reach_entry_mlp_through_merged_rows_only():
    torch.manual_seed(4)
    mem = warm_memory("merge")
    mem.train()
    glob = torch.randn(2, 6, 8, requires_grad=True)
    local = torch.randn(2, 6, 8)
    out = mem(glob, mem.make_entry(local), torch.tensor([0, 1]))
    out.square().sum().backward()
    for name, p in mem.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert not mem.bank.requires_grad and mem.bank.grad is None


def test_read_seam_exports_to_onnx():
    torch.manual_seed(5)
    mem = CategoryMemory(num_categories=6, length=96, feat_dim=32, entry_dim=32).eval()

    class ReadSeam(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, global_feats, memory_rows):
            return self.m.read(global_feats, memory_rows)

    glob, rows = torch.randn(2, 96, 32), torch.randn(2, 96, 32)
    sess = export_and_open(ReadSeam(mem), (glob, rows), ["global_feats", "memory_rows"], ["aug_feats"])
    for b in (1, 3):
        g, r = torch.randn(b, 96, 32), torch.randn(b, 96, 32)
        (onnx_out,) = sess.run(None, {"global_feats": g.numpy(), "memory_rows": r.numpy()})
        with torch.no_grad():
            ref = mem.read(g, r).numpy()
        assert np.abs(onnx_out - ref).max() < 1e-5
