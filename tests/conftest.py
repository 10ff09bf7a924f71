"""Fixtures shared by the test files: an exported tiny model directory with a full memory bank, and
rendered frames in the NOCS layout (both session-scoped: built once per test run); one torch thread."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A tiny-preset checkpoint with random weights and a full (warm) random memory bank."""
    import torch

    from mempose.model.config import get_preset
    from mempose.model.network import MemPose

    root = tmp_path_factory.mktemp("tiny_ckpt")
    torch.manual_seed(0)
    model = MemPose(get_preset("tiny"))
    mem = model.memory
    with torch.no_grad():  # warm memory so that reads (and, when updating, merges) really happen
        mem.bank.copy_(torch.nn.functional.layer_norm(torch.randn(mem.bank.shape), (mem.entry_dim,)))
        mem.fill.fill_(mem.length)
    path = root / "tiny.pt"
    model.save_checkpoint(path)
    return path


@pytest.fixture(scope="session")
def tiny_model_dir(tiny_checkpoint, tmp_path_factory):
    """``tiny_checkpoint`` exported and verified (read-only by convention: copy it to tamper)."""
    from mempose.export.exporter import export_model

    out = tmp_path_factory.mktemp("tiny_model") / "model"
    return export_model(tiny_checkpoint, out, verify=True, verify_frames=1, log=lambda _: None).out_dir


@pytest.fixture(scope="session")
def rendered_frames(tmp_path_factory):
    """Four rendered held-out frames (two scenes) in the NOCS layout, with labels."""
    from mempose.data.synth import main as synth_main

    root = tmp_path_factory.mktemp("rendered")
    assert synth_main(["--out", str(root), "--frames", "4", "--seed", "5", "--split", "test",
                       "--frames-per-scene", "2", "--no-progress"]) == 0
    return root


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module of many small ops, restored afterwards.

    On the shared 2-core machine a second OpenMP thread that loses its core stalls every parallel op
    at the barrier (up to 100x slower for small modules); one thread is faster overall. A module opts in
    with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
