"""Commands that need an optional extra say which one (exit 2), in an environment that lacks it."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from fsguard import assert_unchanged, snapshot

# Makes the named top-level modules unimportable, as in a runtime-only install.
_BLOCK = """
import sys
BLOCKED = {blocked!r}
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}")
sys.meta_path.insert(0, Block())
"""


def _run_entry(function: str, args: list[str], blocked: tuple[str, ...], cwd) -> subprocess.CompletedProcess:
    code = textwrap.dedent(_BLOCK.format(blocked=blocked)) + textwrap.dedent(f"""
    sys.argv = ["cmd", *{args!r}]
    from mempose import entry_points
    code = entry_points.{function}()
    assert not any(name.split(".")[0] in BLOCKED for name in sys.modules), "a blocked module was imported"
    raise SystemExit(code)
    """)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize("function, command, extra, blocked", [
    ("export_main", "mempose-export", "train", ("torch", "onnx", "open3d")),
    ("train_main", "mempose-train", "train", ("torch",)),
    ("init_main", "mempose-init", "train", ("torch",)),
    ("synth_main", "mempose-synth", "synth", ("open3d",)),
])
def test_a_command_without_its_extra_exits_2_with_the_install_line(tmp_path, function, command, extra, blocked):
    (tmp_path / "ckpt.pt").write_bytes(b"not used")
    before = snapshot(tmp_path)
    done = _run_entry(function, ["ckpt.pt", "--out", "out"], blocked, tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{command}: needs ")
    assert f"pip install 'mempose[{extra}]'" in lines[0]
    assert_unchanged(before, tmp_path)


def test_a_command_with_its_extra_runs_its_main(tmp_path):
    done = _run_entry("export_main", ["--help"], (), tmp_path)
    assert done.returncode == 0 and "usage: mempose-export" in done.stdout
