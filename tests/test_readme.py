"""The README's Python API block runs as it is written, on a real exported model and a rendered frame."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from mempose.data.synth import main as synth_main

README = Path(__file__).resolve().parents[1] / "README.md"


def python_api_block() -> str:
    section = README.read_text().split("## Python API", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    return block


def test_the_python_api_section_is_short_and_runs(tiny_model_dir, tmp_path):
    code = python_api_block()
    assert len(code.strip().splitlines()) <= 15
    demo = tmp_path / "out" / "demo"
    demo.mkdir(parents=True)
    (demo / "model").symlink_to(tiny_model_dir, target_is_directory=True)
    assert synth_main(["--out", str(demo / "data"), "--frames", "1", "--seed", "100", "--split", "test",
                       "--no-progress"]) == 0
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    meta = (demo / "data" / "test" / "scene_1" / "0000_meta.txt").read_text().split("\n")
    lines = [line for line in done.stdout.splitlines() if line and not line.startswith((" ", "["))]
    assert len(lines) == len([m for m in meta if m.strip()]) > 0
    assert all(line.split()[1] == "ok" for line in lines), done.stdout
