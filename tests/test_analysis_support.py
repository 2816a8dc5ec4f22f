"""Synthetic run directories for the analysis tests (no tests here).

Every file is written with the column names the training loop uses
(``RESULTS_COLUMNS``, ``UNCERTAINTY_COLUMNS``) and those of the analysis
commands (``EVALUATION_COLUMNS``, ``CHECKPOINT_UNCERTAINTY_COLUMNS``), so what
the plots and the report read back is exactly what a run would hold.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from mbexplore.analysis.runs import CHECKPOINT_UNCERTAINTY_COLUMNS, EVALUATION_COLUMNS
from mbexplore.config import load_config
from mbexplore.runner.run_dir import RESULTS_COLUMNS, UNCERTAINTY_COLUMNS

EPISODE_LENGTH = 100
NUM_STEPS = 1400
TRAININGS = list(range(200, NUM_STEPS + 1, 200))
D_UNC_REFRESHES = {200: 60, 800: 60}  # explore agents: D_unc collected after these trainings (size)
CHECKPOINTS = (600, 1400)


def episode_return(agent: str, seed: int, episode: int) -> float:
    """A distinct, known return for every episode."""
    bonus = {"pets": 0.0, "explore-random": 7.0}[agent]
    return float(10 * episode + 3 * seed + bonus + (episode % 3))


def d_unc_steps_until(agent: str, step: float) -> int:
    if agent == "pets":
        return 0
    return sum(size for at, size in D_UNC_REFRESHES.items() if at <= step)


def epsilon_at(seed: int, step: int) -> float:
    return float(np.exp(-(step - 200) / (300.0 + 50 * seed)))


def checkpoint_uncertainty_of(agent: str, seed: int, step: int) -> float:
    return float((1.0 if agent == "pets" else 0.5) * 1e-3 * (seed + 1) / step)


def evaluation_return(agent: str, seed: int, step: int, variant: str, episode: int) -> float:
    base = {"pets": 50.0, "explore-random": 60.0}[agent]
    shift = {"default": 0.0, "v2": -20.0, "v4": -30.0}[variant]
    return base + step / 100 + shift + 2 * seed + episode


def _write_csv(path: Path, columns, rows) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([row[c] for c in columns])


def make_run(root: Path, agent: str, seed: int, *, evaluation: bool = True, uncertainty: bool = True) -> Path:
    """A finished synthetic cart-pole run in ``root/cartpole/<agent>/seed_<seed>``."""
    path = root / "cartpole" / agent / f"seed_{seed}"
    path.mkdir(parents=True)
    config = load_config("cartpole", agent, preset="tiny", overrides=[f"seed={seed}", f"train.num_steps={NUM_STEPS}"])
    (path / "config.yaml").write_text(config.to_yaml())
    (path / "status.json").write_text(json.dumps({"status": "finished", "env_step": NUM_STEPS, "episodes": 14}))
    rows = []
    for episode in range(1, NUM_STEPS // EPISODE_LENGTH + 1):
        step = episode * EPISODE_LENGTH
        unc = d_unc_steps_until(agent, step)
        rows.append({
            "env_step": step, "episode": episode, "episode_reward": episode_return(agent, seed, episode),
            "episode_length": EPISODE_LENGTH, "wall_time": 0.1 * episode,
            "epsilon": 0.0 if agent == "pets" else epsilon_at(seed, max(step, 200)),
            "model_uncertainty": "nan", "uncertainty_env_steps": unc, "total_env_steps": step + unc,
        })
    _write_csv(path / "results.csv", RESULTS_COLUMNS, rows)
    explores = agent != "pets"
    rows = [{
        "env_step": s, "epsilon": epsilon_at(seed, s) if explores else 0.0, "model_uncertainty": 0.01,
        "uncertainty_full": 0.01, "uncertainty_trial": 0.01, "sigma_max": 0.02,
        "d_unc_refreshed": int(explores and s in D_UNC_REFRESHES), "d_unc_size": 60 if explores else 0,
        "uncertainty_sample_freq": 200 if explores else 0,
    } for s in TRAININGS]
    _write_csv(path / "uncertainty.csv", UNCERTAINTY_COLUMNS, rows)
    if uncertainty:
        _write_csv(path / "checkpoint_uncertainty.csv", CHECKPOINT_UNCERTAINTY_COLUMNS, [
            {"checkpoint": s, "model_uncertainty": checkpoint_uncertainty_of(agent, seed, s),
             "dataset": "synthetic.npz", "dataset_size": 100}
            for s in TRAININGS
        ])
    if evaluation:
        rows = []
        for step in CHECKPOINTS:
            variants = ["default", "v2", "v4"] if step == CHECKPOINTS[-1] else ["default", "v2"]
            for variant in variants:
                for episode in range(2):
                    rows.append({"checkpoint": step, "task_variant": variant, "episode": episode,
                                 "return": evaluation_return(agent, seed, step, variant, episode),
                                 "eval_seed": 1000 + episode})
        _write_csv(path / "evaluation.csv", EVALUATION_COLUMNS, rows)
    return path


SEEDS = {"pets": (0, 1, 2, 3), "explore-random": (0, 1, 2)}


def make_run_root(root: Path, **kwargs) -> Path:
    """Four pets seeds and three explore-random seeds of synthetic cart-pole runs."""
    for agent, seeds in SEEDS.items():
        for seed in seeds:
            make_run(root, agent, seed, **kwargs)
    return root
