"""Learning tests: the agent actually learns (a reduced-cost preset, real CLI and real loop)."""

from __future__ import annotations

import csv

import pytest


@pytest.mark.slow
def test_tiny_preset_solves_cartpole(cli, tmp_path):
    """PETS with the `tiny` preset balances the pole for a whole 200-step episode within 600 steps."""
    out = tmp_path / "run"
    result = cli("train", "cartpole", "--preset", "tiny", "--seed", "0", "--quiet", "device=cpu", "--out", str(out))
    assert result.returncode == 0, result.stderr
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    random_trial = [float(r["episode_reward"]) for r in rows if int(r["env_step"]) <= 200]
    learned = [float(r["episode_reward"]) for r in rows if int(r["env_step"]) > 200]
    assert max(random_trial) < 100, "random actions should not balance the pole"
    assert max(learned) == 200.0, f"no 200-return episode within 600 steps: {learned}"
