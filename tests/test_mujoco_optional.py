"""Without the ``mujoco`` extra: cart-pole works, the MuJoCo tasks are listed and say what to install.

MuJoCo's absence is simulated in a subprocess (``sys.modules["mujoco"] = None``
makes every ``import mujoco`` fail), so these run whether or not it is installed.
"""

from __future__ import annotations

import os
import subprocess
import sys

WITHOUT_MUJOCO = "import sys; sys.modules['mujoco'] = None; "


def _run(code: str, *args: str, cwd) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONHASHSEED="0")
    return subprocess.run([sys.executable, "-c", WITHOUT_MUJOCO + code, *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


CLI = "from mbexplore.cli import main; sys.exit(main(sys.argv[1:]))"


def test_tasks_are_listed_with_the_install_hint(tmp_path):
    result = _run(CLI, "tasks", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for name in ("cartpole:", "halfcheetah:", "walker2d:", "reacher:"):
        assert name in result.stdout
    assert result.stdout.count("(needs: pip install 'mbexplore[mujoco]')") == 3
    assert "velocity_2, velocity_4, velocity_8" in result.stdout and "backwards" in result.stdout


def test_training_a_mujoco_task_says_what_to_install(tmp_path):
    for task in ("halfcheetah", "walker2d:backwards", "reacher"):
        out = tmp_path / "run"
        result = _run(CLI, "train", task, "--preset", "tiny", "--quiet", "--out", str(out), cwd=tmp_path)
        assert result.returncode == 2
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "pip install 'mbexplore[mujoco]'" in lines[0], result.stderr
        assert not out.exists() and not (tmp_path / "runs").exists()


CARTPOLE_STEP = (
    "from mbexplore.tasks import get_task; import numpy as np; "
    "env = get_task('cartpole', 200).make_env(); env.reset(seed=0); "
    "print(env.step(np.zeros(1, dtype=np.float32))[1]); "
)


def test_cartpole_needs_no_mujoco(tmp_path):
    result = _run(CARTPOLE_STEP, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "1.0"


def test_cartpole_does_not_import_mujoco_where_it_is_installed(tmp_path):
    """The MuJoCo tasks load their simulator on first use: the CLI and a cart-pole step leave it
    unimported (it costs import time and, on a machine without GL, warnings)."""
    code = CARTPOLE_STEP + "import mbexplore.cli; print('mujoco' in sys.modules, 'gymnasium.envs.mujoco' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", "import sys; " + code], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300, env=dict(os.environ, PYTHONHASHSEED="0"))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["1.0", "False", "False"]
