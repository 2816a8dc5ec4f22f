"""Learning tests: the agent actually learns (a reduced-cost preset, real CLI and real loop)."""

from __future__ import annotations

import csv

import pytest


@pytest.mark.slow
def test_tiny_preset_solves_cartpole(cli, tmp_path):
    """PETS with the `tiny` preset balances the pole for a whole 200-step episode within 800 steps:
    the thesis's mark 600 after its random trial, where its PETS runs' mean return was 200.

    (Within the preset's own 600 steps is too tight a bar for one seed: the float order of a
    matmul changes with the thread count, and at one thread seed 0 first reached 200 at step
    641, seeds 1 and 2 at 499 and 540; at two threads seed 0 did within 600.)
    """
    out = tmp_path / "run"
    result = cli("train", "cartpole", "--preset", "tiny", "--seed", "0", "--steps", "800", "--quiet", "device=cpu",
                 "--out", str(out))
    assert result.returncode == 0, result.stderr
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    random_trial = [float(r["episode_reward"]) for r in rows if int(r["env_step"]) <= 200]
    learned = [float(r["episode_reward"]) for r in rows if int(r["env_step"]) > 200]
    assert max(random_trial) < 100, "random actions should not balance the pole"
    assert max(learned) == 200.0, f"no 200-return episode within 800 steps: {learned}"


def _first_solved_step(out) -> int | None:
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    return next((int(r["env_step"]) for r in rows if int(r["env_step"]) > 200 and float(r["episode_reward"]) == 200.0),
                None)


@pytest.mark.slow
def test_tiny_preset_explore_random_solves_cartpole(cli, tmp_path):
    """The exploration agent (eq. 3.3, adaptive eps) with the `tiny` preset also balances the pole for
    a whole episode within 1,200 steps (the thesis's mark 1,000, where all its explore-random runs
    were at 200): exploring does not keep it from learning the task."""
    out = tmp_path / "run"
    result = cli("train", "cartpole", "--agent", "explore-random", "--preset", "tiny", "--seed", "0", "--quiet",
                 "--steps", "1200", "device=cpu", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert _first_solved_step(out) is not None, "no 200-return episode within 1,200 steps"


@pytest.mark.expensive
def test_icem_preset_solves_cartpole_within_800_steps(cli, tmp_path):
    """`--preset icem` (8.5x fewer model evaluations per step than the thesis's CEM) reaches a
    200-return episode within 800 steps, the random trial included (benchmarks/RESULTS.md: 553-616)."""
    out = tmp_path / "run"
    result = cli("train", "cartpole", "--preset", "icem", "--seed", "0", "--steps", "800", "--quiet", "device=cpu",
                 "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert _first_solved_step(out) is not None, "no 200-return episode within 800 steps"
