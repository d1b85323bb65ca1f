"""Every script in ``examples/`` runs as written, in its ``--fast`` mode, and does what it says.

Each runs in its own process (as a user would run it); together they take well under a minute.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
COVERED = {"render_gif.py", "train_deploy.py", "compare_two.py", "custom_controller.py", "sb3_ppo.py"}


def _run(script: str, *args: str) -> str:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(EXAMPLES / script), "--fast", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_every_example_is_tested():
    assert {p.name for p in EXAMPLES.glob("*.py")} == COVERED


def test_render_gif(tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "example.gif"
    _run("render_gif.py", "--out", str(out))
    frames = iio.imread(out, index=None)
    assert frames.ndim == 4 and frames.shape[1:3] == (700, 700) and len(frames) > 1
    assert frames.std() > 0                       # something was drawn


def test_train_deploy(tmp_path):
    out = tmp_path / "policy.npz"
    stdout = _run("train_deploy.py", "--out", str(out))
    header = json.loads(out.with_suffix(".json").read_text())
    assert header["format"] == "sldmpc-policy-v1" and header["scenario"] == "paper_real"
    match = re.search(r"collisions (\d+), final formation error ([\d.]+) m, J_cl ([\d.]+)", stdout)
    assert match and np.isfinite(float(match.group(3)))


def test_compare_two():
    stdout = _run("compare_two.py")
    rows = [line for line in stdout.splitlines() if line.startswith("| lqr |") or line.startswith("| cbf |")]
    assert len(rows) == 2
    assert all(len(row.split("|")) == 8 for row in rows)


def test_custom_controller_in_process_and_as_entry_point():
    stdout = _run("custom_controller.py")
    in_process = re.search(r"registered in-process: .* final formation error ([\d.]+) m", stdout)
    plugin = re.search(r"soft-lqr, seed 0, 40 steps .*?final formation error: ([\d.]+) m", stdout, flags=re.S)
    assert in_process and plugin, stdout
    # the same controller found through the entry point group, run by the CLI: the same episode
    assert in_process.group(1) == plugin.group(1)


def test_sb3_ppo():
    stdout = _run("sb3_ppo.py")
    match = re.search(r"trained PPO ([\d.]+), random actions ([\d.]+)", stdout)
    assert match and all(np.isfinite(float(g)) for g in match.groups())


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_readme_quick_start_runs_as_written():
    quick_start = _python_blocks(ROOT / "README.md")[0]
    assert len(quick_start.strip().splitlines()) <= 10
    assert quick_start in _python_blocks(ROOT / "docs" / "getting-started.md")    # the site shows the same code
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", quick_start], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    collisions, final_error, cost = done.stdout.split()
    # what the comment beside the print promises: no collision, and the formation reached
    assert int(collisions) == 0 and float(final_error) <= 0.10 and np.isfinite(float(cost))
