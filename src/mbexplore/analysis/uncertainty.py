"""Model uncertainty of every checkpoint on one fixed random-policy dataset (thesis figs. 5.3, 5.7, 5.11, 5.15).

The thesis evaluated each checkpoint's eq. 3.4 uncertainty (the mean over a
dataset of the eq. 3.1 disagreement) "on random state data". To compare
agents and seeds, every run of a task is scored on the *same* dataset: a few
trials of uniformly random actions on the task's environment, collected once
with a fixed seed and stored as ``<data_dir>/<task>.npz`` (by default
``<run_root>/_uncertainty_data/``), then reused by every later call.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mbexplore.analysis.evaluate import load_checkpoint_model, task_of
from mbexplore.analysis.runs import (
    CHECKPOINT_UNCERTAINTY_COLUMNS,
    UNCERTAINTY_DATA_DIRNAME,
    AnalysisError,
    RunRecord,
    run_root_of,
    write_csv,
)
from mbexplore.config import ConfigError
from mbexplore.runner.build import resolve_device
from mbexplore.runner.run_dir import atomic_write_bytes
from mbexplore.tasks import Task, get_task


@dataclass
class UncertaintyDataset:
    """Transitions of a uniformly random policy: ``obs`` (N, O), ``action`` (N, A), ``next_obs`` (N, O)."""

    path: Path
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)


def collect_random_dataset(task: Task, trajectories: int, seed: int) -> dict[str, np.ndarray]:
    """``trajectories`` episodes of uniform random actions; the env is seeded once (gymnasium style)."""
    env = task.make_env()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    low = np.asarray(env.action_space.low, dtype=np.float32)
    high = np.asarray(env.action_space.high, dtype=np.float32)
    observations, actions, next_observations = [], [], []
    try:
        for trajectory in range(trajectories):
            obs, _ = env.reset(seed=seed if trajectory == 0 else None)
            done = False
            while not done:
                action = rng.uniform(low, high).astype(np.float32)
                next_obs, _, terminated, truncated, _ = env.step(action)
                observations.append(obs)
                actions.append(action)
                next_observations.append(next_obs)
                obs, done = next_obs, bool(terminated or truncated)
    finally:
        env.close()
    return {
        "obs": np.asarray(observations, dtype=np.float32),
        "action": np.asarray(actions, dtype=np.float32),
        "next_obs": np.asarray(next_observations, dtype=np.float32),
    }


def dataset_file_name(task: str) -> str:
    return task.replace("/", "_").replace(":", "-") + ".npz"


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    """An ``.npz`` written atomically, its folder made if needed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


DEFAULT_TRAJECTORIES, DEFAULT_DATA_SEED = 10, 0


def load_or_collect_dataset(
    task: Task, task_name: str, data_dir: Path, trajectories: int | None = None, seed: int | None = None
) -> tuple[UncertaintyDataset, bool]:
    """The task's dataset in ``data_dir``, collected and saved (atomically) if it is not there yet.

    ``trajectories`` / ``seed``: how a new dataset is collected (None: the
    defaults). A saved dataset is reused as it is, so every run of a root is
    scored on the same data; asking for other values than it was collected
    with is an error rather than silently ignored.
    Returns the dataset and whether it was collected now.
    """
    path = data_dir / dataset_file_name(task_name)
    if path.is_file():
        with np.load(path) as data:
            if data["obs"].shape[1:] != (task.obs_dim,) or data["action"].shape[1:] != (task.action_dim,):
                raise AnalysisError(
                    f"{path} does not hold {task_name} transitions (obs {data['obs'].shape[1:]}, "
                    f"action {data['action'].shape[1:]}); remove it or pass another --data-dir"
                )
            saved = {"--trajectories": int(data["trajectories"]), "--data-seed": int(data["seed"])}
            asked = {"--trajectories": trajectories, "--data-seed": seed}
            clashes = [f"{flag} {saved[flag]}" for flag, value in asked.items() if value is not None and value != saved[flag]]
            if clashes:
                raise AnalysisError(
                    f"{path} was collected with {', '.join(clashes)} (asked: "
                    + ", ".join(f"{flag} {value}" for flag, value in asked.items() if value is not None)
                    + "); the runs of a root share one dataset: pass the same values, or remove it to collect anew"
                )
            return UncertaintyDataset(path, data["obs"], data["action"], data["next_obs"]), False
    trajectories = DEFAULT_TRAJECTORIES if trajectories is None else trajectories
    seed = DEFAULT_DATA_SEED if seed is None else seed
    arrays = collect_random_dataset(task, trajectories, seed)
    _write_npz(path, **arrays, task=np.asarray(task_name), seed=np.asarray(seed), trajectories=np.asarray(trajectories))
    return UncertaintyDataset(path, arrays["obs"], arrays["action"], arrays["next_obs"]), True


def d_unc_file_name(source: RunRecord) -> str:
    """Where scores on ``source``'s D_unc go in each scored run: one file per source, so a PETS run
    can be compared on the D_unc of several exploration runs (``<agent>_seed_<n>`` of the source)."""
    return f"checkpoint_uncertainty_d_unc_{source.agent}_seed_{source.seed}.csv"


def d_unc_dataset(source: RunRecord, data_dir: Path) -> UncertaintyDataset:
    """The D_unc an exploration run held at its last saved state, kept as an ``.npz`` in ``data_dir``.

    Scoring other runs' checkpoints on it compares their models on the data
    the exploration run computed its last eq. 3.4 uncertainty (and eps) from
    (issue 3: PETS's uncertainty next to the exploration agents'). D_unc is
    refreshed during a run, so earlier trainings may have used other data.
    """
    state_path = source.directory.state_path
    if not state_path.is_file():
        raise AnalysisError(f"{source.path} has no saved training state ({state_path})")
    state = torch.load(state_path, map_location="cpu", weights_only=False)
    d_unc = (state.get("exploration") or {}).get("d_unc")
    if d_unc is None:
        raise AnalysisError(f"{source.path} holds no D_unc (only explore-random and explore-policy runs collect one)")
    name = f"d_unc_{dataset_file_name(source.task)[:-4]}_{source.agent}_seed_{source.seed}_step_{state['env_step']}.npz"
    path = data_dir / name
    obs, action = np.asarray(d_unc["obs"], dtype=np.float32), np.asarray(d_unc["action"], dtype=np.float32)
    if not path.is_file():
        _write_npz(path, obs=obs, action=action, source=np.asarray(str(source.path)), env_step=np.asarray(state["env_step"]))
    return UncertaintyDataset(path, obs, action, np.empty((0, obs.shape[1]), dtype=np.float32))


def model_uncertainty(model, dataset: UncertaintyDataset, device: torch.device) -> float:
    """Eq. 3.4: the mean over the dataset of the eq. 3.1 disagreement (as the training loop computes it)."""
    obs = torch.as_tensor(dataset.obs, device=device)
    action = torch.as_tensor(dataset.action, device=device)
    return float(model.disagreement(obs, action).double().mean())


def default_data_dir(runs: Sequence[RunRecord]) -> Path:
    return run_root_of(runs) / UNCERTAINTY_DATA_DIRNAME


def checkpoint_uncertainties(
    runs: Sequence[RunRecord],
    data_dir: Path | None = None,
    trajectories: int | None = None,
    data_seed: int | None = None,
    device: str = "auto",
    report: Callable[[str], None] | None = None,
    d_unc_of: RunRecord | None = None,
) -> dict[Path, list[dict]]:
    """Score every checkpoint of every run; writes ``checkpoint_uncertainty.csv`` in each run.

    With ``d_unc_of`` (an exploration run of the same task), the dataset is
    that run's D_unc instead, and the rows go to :func:`d_unc_file_name`.
    Everything is checked (tasks, checkpoints, the device) before any
    dataset is collected or any file written.
    """
    try:
        where = resolve_device(device)
    except RuntimeError as err:
        raise AnalysisError(str(err)) from None
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir(runs)
    tasks, dynamics_of = {}, {}
    for run in runs:
        if run.agent == "random":
            raise AnalysisError(f"{run.path}: a random-agent run has no model checkpoints to score")
        if not run.directory.model_checkpoints():
            raise AnalysisError(f"{run.path} has no model checkpoints (checkpoints/model_<step>.pt)")
        tasks.setdefault(run.task, task_of(run))
        # Runs trained on a reward variant (<task>:<variant>) share their task's dynamics, so its data.
        base = run.task.partition(":")[0]
        dynamics_of.setdefault(base, tasks[run.task] if base == run.task else get_task(base, run.config.train.trial_length))
    if d_unc_of is not None:
        source_task = d_unc_of.task.partition(":")[0]
        if set(dynamics_of) != {source_task}:
            others = sorted(set(dynamics_of) - {source_task})
            raise AnalysisError(f"--d-unc-of {d_unc_of.path} holds {source_task} data; the runs include {', '.join(others)}")
        dataset = d_unc_dataset(d_unc_of, data_dir)
        if report is not None:
            report(f"D_unc of {d_unc_of.label}: {len(dataset)} transitions -> {dataset.path}")
        return _score_checkpoints(runs, {source_task: dataset}, tasks, where, d_unc_file_name(d_unc_of), report)
    datasets = {}
    for name, task in dynamics_of.items():
        try:
            datasets[name], collected = load_or_collect_dataset(task, name, data_dir, trajectories, data_seed)
        except ConfigError as err:  # e.g. the task's environment needs an extra that is not installed
            raise AnalysisError(f"cannot collect random-policy data for {name}: {err}") from None
        if report is not None:
            verb = "collected" if collected else "reusing"
            report(f"{verb} {len(datasets[name])} random-policy transitions of {name}: {datasets[name].path}")
    return _score_checkpoints(runs, datasets, tasks, where, "checkpoint_uncertainty.csv", report)


def _score_checkpoints(
    runs: Sequence[RunRecord],
    datasets: dict[str, UncertaintyDataset],
    tasks: dict[str, Task],
    where: torch.device,
    file_name: str,
    report: Callable[[str], None] | None,
) -> dict[Path, list[dict]]:
    written = {}
    for run in runs:
        dataset = datasets[run.task.partition(":")[0]]
        rows = []
        for step, path in run.directory.model_checkpoints():
            model = load_checkpoint_model(run.config, tasks[run.task], path, where)
            rows.append({
                "checkpoint": step,
                "model_uncertainty": model_uncertainty(model, dataset, where),
                "dataset": str(dataset.path),
                "dataset_size": len(dataset),
            })
        write_csv(run.path / file_name, CHECKPOINT_UNCERTAINTY_COLUMNS, rows)
        written[run.path] = rows
        if report is not None:
            report(f"{run.label}: {len(rows)} checkpoints -> {run.path / file_name}")
    return written
