"""Model uncertainty of every checkpoint on one fixed random-policy dataset (thesis figs. 5.3, 5.7, 5.11, 5.15).

The thesis evaluated each checkpoint's eq. 3.4 uncertainty (the mean over a
dataset of the eq. 3.1 disagreement) "on random state data". To compare
agents and seeds, every run of a task is scored on the *same* dataset: a few
trials of uniformly random actions on the task's environment (a trial is
``trial_length`` steps, the environment reset inside it when an episode ends,
as D_unc is collected), collected once with a fixed seed and stored as
``<data_dir>/<task>.npz`` (by default ``<run_root>/_uncertainty_data/``), then
reused by every later call.
"""

from __future__ import annotations

import io
import pickle
import zipfile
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
    first_line,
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


def collect_random_dataset(task: Task, trials: int, trial_length: int, seed: int) -> dict[str, np.ndarray]:
    """``trials`` trials of ``trial_length`` steps of uniform random actions: (trials x trial_length) transitions.

    The environment is reset whenever an episode ends, inside a trial too, as
    the training loop collects D_unc: on cart-pole, whose random episodes last
    ~25 steps, ten trials are 2,000 transitions, not ten episodes' ~250 near
    the start state. The environment is seeded at its first reset only
    (gymnasium style); the actions come from their own seeded generator.
    """
    env = task.make_env()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    low = np.asarray(env.action_space.low, dtype=np.float32)
    high = np.asarray(env.action_space.high, dtype=np.float32)
    observations, actions, next_observations = [], [], []
    seeded = False
    try:
        for _ in range(trials):
            done = True
            for _ in range(trial_length):
                if done:
                    obs, _ = env.reset(seed=None if seeded else seed)
                    seeded = True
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
DATASET_COLLECTION = "trials"
"""Marks datasets collected as trials of ``trial_length`` steps; earlier versions of
mbexplore collected whole episodes and wrote no mark, and such files are refused."""


def _saved_dataset(
    task: Task, task_name: str, path: Path, trajectories: int | None, seed: int | None, trial_length: int
) -> UncertaintyDataset | None:
    """The dataset saved at ``path``, checked against the task and the values asked; None if there is none."""
    if not path.is_file():
        return None
    try:
        data = dict(np.load(path))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # e.g. a copy cut short
        raise AnalysisError(f"cannot read {path} ({err}); remove it to collect anew") from None
    missing = sorted({"obs", "action", "next_obs", "trajectories", "seed"} - data.keys())
    if missing:
        raise AnalysisError(f"{path} lacks {', '.join(missing)}: not a dataset mbexplore saved; remove it to collect anew")
    if "collection" not in data or str(data["collection"]) != DATASET_COLLECTION or "trial_length" not in data:
        raise AnalysisError(
            f"{path} was collected by an earlier mbexplore as whole episodes, not trials of trial_length "
            "steps; remove it to collect anew (or pass another --data-dir)"
        )
    if data["obs"].shape[1:] != (task.obs_dim,) or data["action"].shape[1:] != (task.action_dim,):
        raise AnalysisError(
            f"{path} does not hold {task_name} transitions (obs {data['obs'].shape[1:]}, "
            f"action {data['action'].shape[1:]}); remove it or pass another --data-dir"
        )
    if int(data["trial_length"]) != trial_length:
        raise AnalysisError(
            f"{path} was collected with trials of {int(data['trial_length'])} steps, the runs have "
            f"trial_length {trial_length}; remove it or pass another --data-dir"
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
    return UncertaintyDataset(path, data["obs"], data["action"], data["next_obs"])


def load_or_collect_dataset(
    task: Task,
    task_name: str,
    data_dir: Path,
    trial_length: int,
    trajectories: int | None = None,
    seed: int | None = None,
) -> tuple[UncertaintyDataset, bool]:
    """The task's dataset in ``data_dir``, collected and saved (atomically) if it is not there yet.

    ``trial_length``: the steps of one trial (the runs' ``train.trial_length``);
    ``trajectories`` / ``seed``: how a new dataset is collected (None: the
    defaults). A saved dataset is reused as it is, so every run of a root is
    scored on the same data; asking for other values than it was collected
    with is an error rather than silently ignored.
    Returns the dataset and whether it was collected now.
    """
    path = data_dir / dataset_file_name(task_name)
    saved = _saved_dataset(task, task_name, path, trajectories, seed, trial_length)
    if saved is not None:
        return saved, False
    return collect_and_save_dataset(task, task_name, data_dir, trial_length, trajectories, seed), True


def collect_and_save_dataset(
    task: Task,
    task_name: str,
    data_dir: Path,
    trial_length: int,
    trajectories: int | None = None,
    seed: int | None = None,
) -> UncertaintyDataset:
    """Collect the task's random-policy dataset and save it (atomically) in ``data_dir``,
    replacing any file there (:func:`load_or_collect_dataset` reuses one instead)."""
    path = data_dir / dataset_file_name(task_name)
    trajectories = DEFAULT_TRAJECTORIES if trajectories is None else trajectories
    seed = DEFAULT_DATA_SEED if seed is None else seed
    arrays = collect_random_dataset(task, trajectories, trial_length, seed)
    _write_npz(path, **arrays, task=np.asarray(task_name), seed=np.asarray(seed), trajectories=np.asarray(trajectories),
               trial_length=np.asarray(trial_length), collection=np.asarray(DATASET_COLLECTION))
    return UncertaintyDataset(path, arrays["obs"], arrays["action"], arrays["next_obs"])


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
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as err:  # e.g. a copy cut short
        raise AnalysisError(f"cannot read {state_path}: {first_line(err)}") from None
    d_unc = (state.get("exploration") or {}).get("d_unc")
    if d_unc is None:
        if source.agent in ("explore-random", "explore-policy"):
            raise AnalysisError(
                f"{source.path} holds no D_unc yet: saved at step {state.get('env_step')}, before it collected one "
                "(after its first model training); continue it first"
            )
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
    Everything is checked before any dataset is collected or any file
    written: the device, the data folder, the tasks, every checkpoint (each
    is loaded), saved datasets, and that the environment of every dataset
    still to collect can be built (e.g. MuJoCo installed).
    """
    try:
        where = resolve_device(device)
    except RuntimeError as err:
        raise AnalysisError(str(err)) from None
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir(runs)
    if data_dir.exists() and not data_dir.is_dir():
        raise AnalysisError(f"the data folder {data_dir} is a file, not a folder (--data-dir)")
    tasks, dynamics_of, trial_length_of = {}, {}, {}
    for run in runs:
        if run.agent == "random":
            raise AnalysisError(f"{run.path}: a random-agent run has no model checkpoints to score")
        if not run.directory.model_checkpoints():
            raise AnalysisError(f"{run.path} has no model checkpoints (checkpoints/model_<step>.pt)")
        tasks.setdefault(run.task, task_of(run))
        # Runs trained on a reward variant (<task>:<variant>) share their task's dynamics, so its data.
        base = run.task.partition(":")[0]
        trial_length = run.config.train.trial_length
        if trial_length_of.setdefault(base, trial_length) != trial_length:
            raise AnalysisError(
                f"the {base} runs have trial lengths {trial_length_of[base]} and {trial_length}, and share one "
                "dataset of trials; score them in separate calls with separate --data-dir"
            )
        dynamics_of.setdefault(base, tasks[run.task] if base == run.task else get_task(base, trial_length))
    models = {
        run.path: [(step, load_checkpoint_model(run.config, tasks[run.task], path, where))
                   for step, path in run.directory.model_checkpoints()]
        for run in runs
    }
    if d_unc_of is not None:
        source_task = d_unc_of.task.partition(":")[0]
        if set(dynamics_of) != {source_task}:
            others = sorted(set(dynamics_of) - {source_task})
            raise AnalysisError(f"--d-unc-of {d_unc_of.path} holds {source_task} data; the runs include {', '.join(others)}")
        dataset = d_unc_dataset(d_unc_of, data_dir)
        if report is not None:
            report(f"D_unc of {d_unc_of.label}: {len(dataset)} transitions -> {dataset.path}")
        return _score_checkpoints(runs, models, {source_task: dataset}, where, d_unc_file_name(d_unc_of), report)
    datasets, to_collect = {}, []
    for name, task in dynamics_of.items():
        saved = _saved_dataset(task, name, data_dir / dataset_file_name(name), trajectories, data_seed,
                               trial_length_of[name])
        if saved is not None:
            datasets[name] = saved
            if report is not None:
                report(f"reusing {len(saved)} random-policy transitions of {name}: {saved.path}")
            continue
        try:
            task.make_env().close()
        except ConfigError as err:  # e.g. the task's environment needs an extra that is not installed
            raise AnalysisError(f"cannot collect random-policy data for {name}: {err}") from None
        to_collect.append(name)
    for name in to_collect:
        datasets[name] = collect_and_save_dataset(dynamics_of[name], name, data_dir, trial_length_of[name],
                                                  trajectories, data_seed)
        if report is not None:
            report(f"collected {len(datasets[name])} random-policy transitions of {name}: {datasets[name].path}")
    return _score_checkpoints(runs, models, datasets, where, "checkpoint_uncertainty.csv", report)


def _score_checkpoints(
    runs: Sequence[RunRecord],
    models: dict[Path, list[tuple[int, object]]],
    datasets: dict[str, UncertaintyDataset],
    where: torch.device,
    file_name: str,
    report: Callable[[str], None] | None,
) -> dict[Path, list[dict]]:
    """Score every run's loaded checkpoints, then write every run's CSV (none if a score fails)."""
    written = {}
    for run in runs:
        dataset = datasets[run.task.partition(":")[0]]
        written[run.path] = [
            {
                "checkpoint": step,
                "model_uncertainty": model_uncertainty(model, dataset, where),
                # Absolute, so runs scored from different working folders compare by it.
                "dataset": str(dataset.path.resolve()),
                "dataset_size": len(dataset),
            }
            for step, model in models[run.path]
        ]
    for run in runs:
        write_csv(run.path / file_name, CHECKPOINT_UNCERTAINTY_COLUMNS, written[run.path])
        if report is not None:
            count = len(written[run.path])
            report(f"{run.label}: {count} checkpoint{'' if count == 1 else 's'} -> {run.path / file_name}")
    return written
