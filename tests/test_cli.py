"""Every mempose-* command behaves alike on its command line: ``--version``, help text on every flag with no
reST markup, a usage error is exit 2 with ONE stderr line before any work, ``--threads 0`` is refused, and a
progress bar appears only on a terminal (never in a pipe, never with ``--quiet``).

The commands run as real subprocesses of the installed console scripts (and ptys for the terminal case);
the hostile backbone files are real torch pickles whose code would create a file if it were ever run.
"""
from __future__ import annotations

import fcntl
import os
import pickle
import pty
import re
import select
import struct
import subprocess
import sys
import termios
from pathlib import Path

import numpy as np
import pytest
from fsguard import assert_unchanged, snapshot

import mempose
from mempose.eval.metrics import SYNSET_NAMES

BIN = Path(sys.executable).parent
# command -> (a command line it would accept, run in a folder holding data/ and input.pt; its flags that
# take a thread count)
COMMANDS = {
    "mempose-export": (["input.pt", "-o", "model"], ()),
    "mempose-train": (["--data", "data", "--iters", "1", "--out", "ckpt.pt"], ("--threads",)),
    "mempose-init": (["--preset", "tiny", "--out", "ckpt.pt"], ()),
    "mempose-eval": (["data"], ()),
    "mempose-synth": (["--out", "out", "--frames", "1"], ()),
    "mempose-run": (["--images", "data", "--model", "model"], ("--threads",)),
}
TIMEOUT_S = 180
# an option or positional entry of argparse's help: "  -o OUT, --out OUT   text" (help inline or below)
HELP_ENTRY = re.compile(r"^  (?P<invocation>\S(?:\S| (?! ))*)(?: {2,}(?P<help>\S.*))?$")


def run(command: str, *args: str, cwd: Path | None = None, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / command), *args], capture_output=True, text=True, cwd=cwd,
                          timeout=TIMEOUT_S, **kwargs)


def flags_without_help(help_text: str) -> list[str]:
    """The entries of ``--help`` output that have no help text (inline or on the next, deeper line)."""
    lines = help_text.splitlines()
    bare = []
    for number, line in enumerate(lines):
        entry = HELP_ENTRY.match(line)
        if entry is None or line.startswith("usage:"):
            continue
        follows = lines[number + 1] if number + 1 < len(lines) else ""
        help_below = follows.startswith("    ") and follows.strip() != ""
        if not entry.group("help") and not help_below:
            bare.append(entry.group("invocation"))
    return bare


def option_names(help_text: str) -> set[str]:
    return {name for line in help_text.splitlines() if (entry := HELP_ENTRY.match(line))
            for name in re.findall(r"--[a-z0-9][a-z0-9-]*", entry.group("invocation"))}


def test_help_entry_parser_finds_bare_flags():
    """The checker itself: an entry with no help is found, with help inline or below it is not."""
    text = ("options:\n  -h, --help         show this help message and exit\n  --bare BARE\n"
            "  --long-name LONG_NAME\n                     help on the next line\n  --last\n")
    assert flags_without_help(text) == ["--bare BARE", "--last"]


@pytest.mark.parametrize("command", COMMANDS)
def test_version_prints_the_command_and_mempose_version(command, tmp_path):
    done = run(command, "--version", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"{command} {mempose.__version__}"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", COMMANDS)
def test_help_documents_every_flag_without_rest_markup(command, tmp_path):
    done = run(command, "--help", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    assert text.startswith(f"usage: {command} ")
    assert flags_without_help(text) == []
    assert "``" not in text and ":func:" not in text and ":class:" not in text
    assert {"--version", "--quiet"} <= option_names(text)
    assert "default: None" not in text and "default: False" not in text  # no noise on on/off flags
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", COMMANDS)
def command_folder(tmp_path: Path) -> Path:
    """What COMMANDS' command lines name: an empty data/ folder and an input.pt no command may read."""
    (tmp_path / "data").mkdir()
    (tmp_path / "input.pt").write_bytes(b"never read")
    return tmp_path


@pytest.mark.parametrize("command", COMMANDS)
def test_unknown_flag_is_one_line_exit_2_before_any_work(command, tmp_path):
    before = snapshot(command_folder(tmp_path))
    valid_args, _ = COMMANDS[command]
    done = run(command, *valid_args, "--no-such-flag", cwd=tmp_path)  # the unknown flag alone is wrong
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [f"{command}: unrecognized arguments: --no-such-flag (see --help)"]
    assert done.stdout == ""
    assert_unchanged(before, tmp_path)


def test_missing_required_and_bad_choice_are_one_line(tmp_path):
    before = snapshot(tmp_path)
    missing = run("mempose-init", "--out", "x.pt", cwd=tmp_path)
    bad_choice = run("mempose-eval", "results", "--iou", "sideways", cwd=tmp_path)
    bad_type = run("mempose-export", "x.pt", "--opset", "seventeen", cwd=tmp_path)
    for done, reason in ((missing, "the following arguments are required: --preset"),
                         (bad_choice, "argument --iou: invalid choice: 'sideways'"),
                         (bad_type, "argument --opset: expected a whole number of at least 1, got 'seventeen'")):
        assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
        assert reason in done.stderr
    assert_unchanged(before, tmp_path)


@pytest.mark.parametrize("command, flag", [(c, f) for c, (_, flags) in COMMANDS.items() for f in flags])
@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_threads_below_one_is_refused_with_one_line(command, flag, value, tmp_path):
    before = snapshot(command_folder(tmp_path))
    valid_args, _ = COMMANDS[command]
    done = run(command, *valid_args, f"{flag}={value}", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"{command}: ") and flag in lines[0]
    assert ("at least 1" in lines[0]) if value != "two" else (repr(value) in lines[0])
    assert_unchanged(before, tmp_path)


# ------------------------------------------------------------------------------------ progress bars
def result_pickle(folder: Path, count: int = 3) -> Path:
    """``count`` result pickles: one bottle each, predicted exactly."""
    folder.mkdir()
    bottle = SYNSET_NAMES.index("bottle")
    rt = np.eye(4)
    rt[:3, :3] *= 0.2
    rt[2, 3] = 0.7
    for index in range(count):
        result = {
            "image_path": f"fake/{index:04d}", "gt_class_ids": np.array([bottle], dtype=np.int32),
            "gt_bboxes": np.ones((1, 4), dtype=np.int32), "gt_RTs": rt[None].copy(),
            "gt_scales": np.array([[0.5, 0.7, 0.5]]), "gt_handle_visibility": np.ones(1, dtype=np.int32),
            "pred_class_ids": np.array([bottle], dtype=np.int32), "pred_bboxes": np.ones((1, 4), dtype=np.int32),
            "pred_scores": np.array([0.9], dtype=np.float32), "pred_RTs": rt[None].astype(np.float32),
            "pred_scales": np.array([[0.5, 0.7, 0.5]], dtype=np.float32),
        }
        with open(folder / f"results_{index}.pkl", "wb") as handle:
            pickle.dump(result, handle)
    return folder


def run_with_terminal_stderr(command: str, *args: str, cwd: Path) -> tuple[int, str, str]:
    """Exit status, stdout (a pipe) and what reached stderr, a pty (a terminal to the command)."""
    controller, terminal = pty.openpty()
    # a 24 x 100 window, as a real terminal has (a new pty is 0 x 0, where tqdm draws an empty line)
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    try:
        proc = subprocess.Popen([str(BIN / command), *args], stdout=subprocess.PIPE, stderr=terminal, cwd=cwd)
        os.close(terminal)
        terminal = -1
        seen = b""
        while True:  # drain the pty while the command runs (a full pty would block it)
            ready, _, _ = select.select([controller], [], [], TIMEOUT_S)
            if not ready:
                proc.kill()
                pytest.fail(f"{command} wrote nothing to its terminal for {TIMEOUT_S} s")
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # EIO: the command closed its end
                break
            if not chunk:
                break
            seen += chunk
        stdout = proc.stdout.read().decode()
        proc.stdout.close()
        return proc.wait(timeout=TIMEOUT_S), stdout, seen.decode(errors="replace")
    finally:
        os.close(controller)
        if terminal >= 0:
            os.close(terminal)


def test_eval_draws_its_bar_only_on_a_terminal(tmp_path):
    results = result_pickle(tmp_path / "results")
    piped = run("mempose-eval", str(results), cwd=tmp_path)
    assert piped.returncode == 0, piped.stderr
    assert piped.stderr == ""  # stderr is a pipe: no bar
    assert "| mean |" in piped.stdout and "3 images evaluated" in piped.stdout

    code, stdout, terminal = run_with_terminal_stderr("mempose-eval", str(results), cwd=tmp_path)
    assert code == 0, terminal
    assert "pickles: 100%" in terminal and "3/3" in terminal
    assert stdout == piped.stdout  # the result is the same; only stderr shows the bar

    for flag in ("--quiet", "--no-progress"):
        code, stdout, terminal = run_with_terminal_stderr("mempose-eval", str(results), flag, cwd=tmp_path)
        assert code == 0 and terminal == "", terminal
        assert "| mean |" in stdout
    quiet = run("mempose-eval", str(results), "--quiet", cwd=tmp_path)
    assert quiet.stdout.startswith("| class |")  # the table alone: no summary line above it


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    from mempose.data.synth import main as synth_main

    root = tmp_path_factory.mktemp("synth")
    assert synth_main(["--out", str(root), "--frames", "2", "--seed", "3", "--split", "train", "--no-progress"]) == 0
    return root


def test_train_draws_its_bar_only_on_a_terminal(synth_root, tmp_path):
    args = ["--data", str(synth_root), "--iters", "1", "--batch", "2", "--threads", "1", "--device", "cpu"]
    piped = run("mempose-train", *args, "--out", "piped.pt", cwd=tmp_path)
    assert piped.returncode == 0, piped.stderr
    assert "train:" not in piped.stderr and "it/s" not in piped.stderr and "s/it" not in piped.stderr
    assert piped.stdout.startswith("trained to iteration 1 ")

    code, stdout, terminal = run_with_terminal_stderr("mempose-train", *args, "--out", "tty.pt", cwd=tmp_path)
    assert code == 0, terminal
    assert "train: 100%" in terminal and "1/1" in terminal
    assert stdout.startswith("trained to iteration 1 ")

    code, stdout, terminal = run_with_terminal_stderr("mempose-train", *args, "--out", "quiet.pt", "--quiet",
                                                      cwd=tmp_path)
    assert code == 0 and "train:" not in terminal, terminal
    assert stdout.startswith("trained to iteration 1 ")


# ------------------------------------------------------------------------------- hostile backbones
class CreatesAFile:
    """Unpickling this calls os.mkdir(path): the file appears only if a loader ran the pickle's code."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


@pytest.mark.parametrize("preset, flag", [("vits14", "--dinov2"), ("resnet18", "--resnet18")])
def test_hostile_backbone_file_is_refused_unrun_with_one_line(preset, flag, tmp_path):
    import torch

    marker = tmp_path / "pwned"
    weights = tmp_path / "weights.pth"
    torch.save({"conv1.weight": CreatesAFile(marker)}, weights)
    before = snapshot(tmp_path)
    done = run("mempose-init", "--preset", preset, "--out", "ckpt.pt", flag, str(weights), cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"mempose-init: {weights}: refused, not loaded: it asks for ")
    assert "mkdir" in lines[0] and "weights_only" not in lines[0]
    assert not marker.exists()
    assert_unchanged(before, tmp_path)  # no checkpoint written, nothing else touched


def test_export_quiet_prints_only_its_result_line(tiny_checkpoint, tmp_path):
    done = run("mempose-export", str(tiny_checkpoint), "-o", "model", "--no-verify", "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert re.fullmatch(rf"wrote {re.escape(str(tmp_path / 'model'))}: not verified \(--no-verify\), "
                        rf"\d+\.\d s\n", done.stdout), done.stdout
    assert (tmp_path / "model" / "manifest.json").is_file()


# ------------------------------------------------------------------------------ the helper itself
def test_helper_parser_help_states_defaults_and_hidden_choices_only():
    from mempose.cli_common import OneLineParser

    parser = OneLineParser(prog="mempose-x", description="d")
    parser.add_argument("--count", type=int, default=3, help="how many")
    parser.add_argument("--mode", choices=("a", "b"), default="a", metavar="MODE", help="which (one of two)")
    parser.add_argument("--path", default=None, help="a file")
    parser.add_argument("--flag", action="store_true", help="on or off")
    text = parser.format_help()
    assert "how many (default: 3)" in text
    assert "which (one of two; choices: a, b; default: a)" in " ".join(text.split())
    assert "a file\n" in text and "on or off\n" in text  # nothing added for None or an on/off flag


def test_helper_usage_error_is_one_line_and_run_cli_returns_2(capsys):
    from mempose.cli_common import UsageError, run_cli, usage_error

    assert usage_error("mempose-x", "first\n  second\n") == 2
    assert capsys.readouterr().err == "mempose-x: first; second\n"

    def body() -> int:
        raise UsageError("--flag: why")

    assert run_cli("mempose-x", body) == 2
    assert capsys.readouterr().err == "mempose-x: --flag: why\n"
    assert run_cli("mempose-x", lambda: 0) == 0


def test_helper_progress_enabled_needs_a_terminal_and_no_quiet(tmp_path):
    import argparse

    from mempose.cli_common import progress_enabled

    controller, terminal = pty.openpty()
    try:
        with open(terminal, "w", closefd=False) as tty, open(tmp_path / "log", "w") as log_file:
            plain = argparse.Namespace(quiet=False, no_progress=False)
            assert progress_enabled(plain, tty) is True
            assert progress_enabled(plain, log_file) is False
            assert progress_enabled(argparse.Namespace(quiet=True, no_progress=False), tty) is False
            assert progress_enabled(argparse.Namespace(quiet=False, no_progress=True), tty) is False
            assert progress_enabled(argparse.Namespace(quiet=False), tty) is True  # a command without the flag
        closed = open(tmp_path / "closed", "w")
        closed.close()
        assert progress_enabled(plain, closed) is False
    finally:
        os.close(controller)
        os.close(terminal)
