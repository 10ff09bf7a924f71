"""Reading the next frame while a frame is posed: :class:`~mempose.runtime.prefetch.ReadAhead` on its own
(order, exceptions at their item, one item ahead, close with a read in flight, a daemon thread that never
keeps a process alive) and in mempose-run, whose outputs with and without ``--no-prefetch`` are the same
(a corrupt frame in the middle, ``--strict``, ``--resume``, SIGINT to a real subprocess).

Real PNG frames, the tiny exported model (tests/conftest.py), real onnxruntime sessions and signals.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_run_resume import outputs
from test_run_safety import (
    CHILD_TIMEOUT_S,
    run_args,
    run_child,
    six_frames,
    start_run,
    strict_json_file,
    strict_json_lines,
    wait_for_lines,
)

from mempose.runtime.cli import main as run_main
from mempose.runtime.predictor import STAGES
from mempose.runtime.prefetch import CLOSE_WAIT_S, ReadAhead

EVENT_TIMEOUT_S = 30  # a wait for what must happen (generous: the host is loaded)
# How long a read that must NOT start is given to start anyway: the reads here are instant, so a
# reader that runs ahead too far would start the next one within microseconds.
RUN_AHEAD_CHANCE_S = 0.2
READER_THREAD = "mempose-read-ahead"


# ------------------------------------------------------------------------------------------ module
class GatedReads:
    """A read function that records the number of items consumed when each read starts, signals the
    start (``started[name]``) and returns only once the test opens ``gates[name]``."""

    def __init__(self, names: list[str], gated: bool = True) -> None:
        self.started = {name: threading.Event() for name in names}
        self.gates = {name: threading.Event() for name in names}
        if not gated:
            for gate in self.gates.values():
                gate.set()
        self.consumed = 0  # the test counts what it took
        self.consumed_at_start: dict[str, int] = {}

    def __call__(self, name: str) -> str:
        self.consumed_at_start[name] = self.consumed
        self.started[name].set()
        assert self.gates[name].wait(EVENT_TIMEOUT_S), f"gate of {name} never opened"
        return name.upper()


def reader_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == READER_THREAD and t.is_alive()]


def test_items_come_in_order_with_each_value():
    names = [f"frame_{i}" for i in range(7)]
    with ReadAhead(str.upper, names) as reader:
        assert list(reader) == [(name, name.upper()) for name in names]
        assert next(reader, None) is None and reader.next_name is None
    assert list(ReadAhead(str.upper, [])) == []


def test_an_exception_is_delivered_at_its_own_item_and_reading_goes_on():
    raised = {}

    def read(name: str) -> str:
        if name == "b":
            raised[name] = ValueError(f"{name}: cannot decode")
            raise raised[name]
        return name.upper()

    with ReadAhead(read, ["a", "b", "c"]) as reader:
        items = list(reader)
    assert [name for name, _ in items] == ["a", "b", "c"]
    assert items[0][1] == "A" and items[2][1] == "C"
    assert items[1][1] is raised["b"]  # the very exception, for the consumer to raise with its message


def test_at_most_one_item_is_read_ahead_of_the_consumer():
    names = ["a", "b", "c", "d"]
    reads = GatedReads(names)
    with ReadAhead(reads, names) as reader:
        for number, name in enumerate(names):
            assert reads.started[name].wait(EVENT_TIMEOUT_S)
            # item `number` starts once `number` items are taken: one ahead of the one in use
            assert reads.consumed_at_start[name] == number
            reads.gates[name].set()
            if number + 1 < len(names):  # its read ended: the next must wait until this one is taken
                assert not reads.started[names[number + 1]].wait(RUN_AHEAD_CHANCE_S)
            assert reader.next_name == name
            reads.consumed += 1  # counted before taking it: the next read may start inside next()
            assert next(reader) == (name, name.upper())
    assert reads.consumed_at_start == {name: number for number, name in enumerate(names)}


def test_close_with_a_read_in_flight_returns_promptly_and_starts_no_other_read():
    names = ["a", "b", "c"]
    reads = GatedReads(names)
    reads.gates["a"].set()
    reader = ReadAhead(reads, names)
    assert next(reader) == ("a", "A")
    assert reads.started["b"].wait(EVENT_TIMEOUT_S)  # b's read is in flight, blocked on its gate
    start = time.monotonic()
    reader.close()
    assert time.monotonic() - start < CLOSE_WAIT_S + 1.0
    assert reader.reading  # left to its daemon thread
    assert next(reader, None) is None and reader.next_name is None
    reads.gates["b"].set()
    reader.close()  # again: waits for the thread, which now ends without reading c
    assert not reader.reading
    assert not reads.started["c"].is_set()


def test_close_while_idle_ends_the_thread():
    reader = ReadAhead(str.upper, ["a", "b", "c"])
    assert next(reader) == ("a", "A")
    reader.close()
    assert not reader.reading and next(reader, None) is None


def test_a_read_that_never_ends_does_not_keep_the_process_alive(tmp_path):
    """A real interpreter whose read blocks forever exits once its main thread is done (daemon thread)."""
    script = ("import threading\n"
              "from mempose.runtime.prefetch import ReadAhead\n"
              "started, never = threading.Event(), threading.Event()\n"
              "def read(name):\n"
              "    if name == 'b':\n"
              "        started.set()\n"
              "        never.wait()\n"
              "    return name\n"
              "reader = ReadAhead(read, ['a', 'b'])\n"
              "assert next(reader) == ('a', 'a')\n"
              f"assert started.wait({EVENT_TIMEOUT_S})\n"
              "reader.close()\n"
              "assert reader.reading\n"
              "print('done')\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "done\n"


# ------------------------------------------------------------------------------------- mempose-run
@pytest.fixture(scope="module")
def frames_with_a_corrupt_one(rendered_frames, tmp_path_factory):
    """The four rendered frames, the second one's colour PNG cut short (a frame error in the middle)."""
    root = tmp_path_factory.mktemp("prefetch") / "frames"
    shutil.copytree(rendered_frames, root)
    stems = (root / "test_list.txt").read_text().split()
    color = root / f"{stems[1]}_color.png"
    color.write_bytes(color.read_bytes()[:200])
    return root, stems


def run_in_process(model: Path, images: Path, out: Path, *extra: str) -> int:
    code = run_main(run_args(model, images, out, "--vis", *extra))
    assert reader_threads() == []  # main returned: its reader thread ended (joined, not left behind)
    return code


def test_outputs_with_and_without_prefetch_are_the_same(tiny_model_dir, frames_with_a_corrupt_one, tmp_path):
    root, stems = frames_with_a_corrupt_one
    assert run_in_process(tiny_model_dir, root, tmp_path / "plain", "--no-prefetch") == 1
    assert run_in_process(tiny_model_dir, root, tmp_path / "ahead") == 1
    plain, ahead = outputs(tmp_path / "plain", None), outputs(tmp_path / "ahead", None)
    assert ahead == plain
    assert [r["frame"] for r in ahead["poses"]] == stems
    assert [r["status"] for r in ahead["poses"]] == ["ok", "error", "ok", "ok"]
    assert "_color.png" in ahead["poses"][1]["error"]
    assert len(ahead["results"]) == len(ahead["vis"]) == 3
    for record in strict_json_lines(tmp_path / "ahead" / "poses.jsonl"):  # the same stages, the wait timed
        assert set(record["timing_ms"]) == set(STAGES)
        assert record["status"] != "ok" or record["timing_ms"]["preprocess"] > 0
    summary = strict_json_file(tmp_path / "ahead" / "summary.json")
    assert summary["settings"]["no_prefetch"] is False and "read ahead" in summary["fps_definition"]
    assert strict_json_file(tmp_path / "plain" / "summary.json")["settings"]["no_prefetch"] is True


def test_strict_stops_at_the_failure_and_resume_completes_the_same_run(tiny_model_dir, frames_with_a_corrupt_one,
                                                                       tmp_path):
    root, stems = frames_with_a_corrupt_one
    assert run_in_process(tiny_model_dir, root, tmp_path / "plain", "--strict", "--no-prefetch") == 1
    assert run_in_process(tiny_model_dir, root, tmp_path / "ahead", "--strict") == 1
    strict = outputs(tmp_path / "ahead", None)
    assert strict == outputs(tmp_path / "plain", None)
    assert [r["frame"] for r in strict["poses"]] == stems[:2]  # the frame read ahead was dropped
    assert len(strict["results"]) == 1
    # --resume starts at the first frame not written, read ahead from there; the whole run equals a plain one
    assert run_in_process(tiny_model_dir, root, tmp_path / "ahead", "--resume") == 1
    assert run_in_process(tiny_model_dir, root, tmp_path / "whole", "--no-prefetch") == 1
    assert outputs(tmp_path / "ahead", None) == outputs(tmp_path / "whole", None)
    assert strict_json_file(tmp_path / "ahead" / "summary.json")["resumed_after_lines"] == 2


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return six_frames(tmp_path_factory)


def test_sigint_mid_run_exits_130_with_complete_outputs_that_resume(tiny_model_dir, frames, tmp_path):
    bank = tmp_path / "bank.npz"

    def args(out: Path, *extra: str) -> list[str]:
        return run_args(tiny_model_dir, frames, out, "--vis", "--update-memory",
                        "--save-memory", str(bank.with_name(f"{out.name}.npz")), *extra)

    assert run_main(args(tmp_path / "reference", "--no-prefetch")) == 0
    expected = outputs(tmp_path / "reference", bank.with_name("reference.npz"))

    out = tmp_path / "out"
    child = start_run(args(out))  # reading ahead (the default)
    wait_for_lines(out / "poses.jsonl", 1, child)
    os.kill(child.pid, signal.SIGINT)
    assert child.wait(timeout=CHILD_TIMEOUT_S) == 130
    assert "interrupted (SIGINT) after" in child.stderr.read()
    lines = len(strict_json_lines(out / "poses.jsonl"))
    summary = strict_json_file(out / "summary.json")
    assert summary["interrupted"] is True and summary["frames"] == lines < 6

    resumed = run_child(args(out, "--resume"))
    assert resumed.returncode == 0, resumed.stderr
    assert outputs(out, bank.with_name("out.npz")) == expected
    assert strict_json_file(out / "summary.json")["resumed_after_lines"] == lines
