"""Reading finished (or running) run directories for analysis.

Everything the analysis shows comes from the files a run directory holds
(see :mod:`mbexplore.runner.run_dir`) plus the two files the analysis
commands add to it:

* ``evaluation.csv`` (``mbexplore evaluate``): one row per evaluation episode,
  columns :data:`EVALUATION_COLUMNS`;
* ``checkpoint_uncertainty.csv`` (``mbexplore uncertainty``): one row per model
  checkpoint, columns :data:`CHECKPOINT_UNCERTAINTY_COLUMNS`.
"""

from __future__ import annotations

import csv
import io
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mbexplore.config import ConfigError, ExperimentConfig, load_run_config
from mbexplore.runner.run_dir import RESULTS_COLUMNS, UNCERTAINTY_COLUMNS, RunDirectory, atomic_write_text

EVALUATION_COLUMNS = ("checkpoint", "task_variant", "episode", "return", "eval_seed")
CHECKPOINT_UNCERTAINTY_COLUMNS = ("checkpoint", "model_uncertainty", "dataset", "dataset_size")
DEFAULT_VARIANT = "default"
UNCERTAINTY_DATA_DIRNAME = "_uncertainty_data"


def first_line(err: BaseException) -> str:
    """An exception's message cut to its first line (its type's name when it has none), for the
    one-line errors of the analysis commands."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


class AnalysisError(ValueError):
    """Bad input to an analysis command, stated in one line for the user."""


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict]) -> None:
    """Write a whole CSV file atomically (header, then one line per row)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_format(row[c]) for c in columns])
    atomic_write_text(path, out.getvalue())


def _format(value) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_csv(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    """Complete rows of a CSV log (a half-written last line is left out); [] when absent."""
    return RunDirectory(path.parent).csv_log(path.name, columns).rows()


def columns_as_arrays(rows: list[dict[str, str]], columns: Sequence[str]) -> dict[str, np.ndarray]:
    """Numeric columns as float arrays (``nan`` for cells that are not numbers)."""
    arrays = {}
    for column in columns:
        values = []
        for row in rows:
            try:
                values.append(float(row[column]))
            except (TypeError, ValueError):
                values.append(float("nan"))
        arrays[column] = np.asarray(values, dtype=float)
    return arrays


@dataclass
class RunRecord:
    """One run directory and its resolved configuration."""

    path: Path
    config: ExperimentConfig
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def task(self) -> str:
        return self.config.task

    @property
    def agent(self) -> str:
        return self.config.agent

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def directory(self) -> RunDirectory:
        return RunDirectory(self.path)

    @property
    def label(self) -> str:
        return f"{self.task}/{self.agent}/seed_{self.seed}"

    def results(self) -> dict[str, np.ndarray]:
        """``results.csv`` as arrays, one entry per training episode."""
        if "results" not in self._cache:
            rows = read_csv(self.path / "results.csv", RESULTS_COLUMNS)
            self._cache["results"] = columns_as_arrays(rows, RESULTS_COLUMNS)
        return self._cache["results"]

    def uncertainty(self) -> dict[str, np.ndarray]:
        """``uncertainty.csv`` as arrays, one entry per model training."""
        if "uncertainty" not in self._cache:
            rows = read_csv(self.path / "uncertainty.csv", UNCERTAINTY_COLUMNS)
            self._cache["uncertainty"] = columns_as_arrays(rows, UNCERTAINTY_COLUMNS)
        return self._cache["uncertainty"]

    def evaluation_rows(self) -> list[dict[str, str]]:
        return read_csv(self.path / "evaluation.csv", EVALUATION_COLUMNS)

    def checkpoint_uncertainty(self) -> dict[str, np.ndarray]:
        rows = read_csv(self.path / "checkpoint_uncertainty.csv", CHECKPOINT_UNCERTAINTY_COLUMNS)
        return columns_as_arrays(rows, ("checkpoint", "model_uncertainty", "dataset_size"))

    def uncertainty_datasets(self) -> set[tuple[str, str]]:
        """The (dataset file, size) pairs this run's checkpoint uncertainties were scored on."""
        rows = read_csv(self.path / "checkpoint_uncertainty.csv", CHECKPOINT_UNCERTAINTY_COLUMNS)
        return {(row["dataset"], row["dataset_size"]) for row in rows}

    def training_steps(self) -> int:
        """Training-environment steps done so far (status.json, or the last episode's end)."""
        status = self.directory.status()
        steps = [int(status.get("env_step", 0) or 0)]
        ends = self.results()["env_step"]
        if ends.size:
            steps.append(int(ends[-1]))
        return max(steps)

    def total_steps_at(self, env_steps: np.ndarray) -> np.ndarray:
        """All environment interactions (training + D_unc collection) at the given training steps.

        D_unc is collected right after the model training at a step, so a
        training at step ``s`` counts its collection at ``s`` (``uncertainty.csv``:
        ``d_unc_size`` transitions whenever ``d_unc_refreshed``).
        """
        env_steps = np.asarray(env_steps, dtype=float)
        unc = self.uncertainty()
        if unc["env_step"].size == 0:
            return env_steps.copy()
        collected = np.cumsum(np.nan_to_num(unc["d_unc_refreshed"]) * np.nan_to_num(unc["d_unc_size"]))
        index = np.searchsorted(unc["env_step"], env_steps, side="right") - 1
        extra = np.where(index >= 0, collected[np.clip(index, 0, None)], 0.0)
        return env_steps + extra


def load_run(path: str | Path) -> RunRecord:
    """The run in ``path``; :class:`AnalysisError` if it is not a run directory."""
    path = Path(path)
    config_path = path / "config.yaml"
    if not config_path.is_file():
        raise AnalysisError(f"{path} is not a run directory (no config.yaml; expected a folder made by mbexplore train or sweep)")
    try:
        config = load_run_config(config_path)
    except ConfigError as err:
        raise AnalysisError(f"{config_path}: {err}") from None
    return RunRecord(path=path, config=config)


def discover_runs(root: str | Path) -> list[RunRecord]:
    """Every run directory below ``root`` (folders with a config.yaml), sorted by task, agent, seed.

    Folders whose config.yaml is not an mbexplore run configuration are
    skipped with a warning on stderr.
    """
    root = Path(root)
    if not root.is_dir():
        raise AnalysisError(f"run root '{root}' does not exist or is not a folder")
    runs = []
    for config_path in sorted(root.rglob("config.yaml")):
        relative = config_path.relative_to(root).parts
        if any(part.startswith((".", "_")) for part in relative[:-1]):
            continue  # _uncertainty_data, hidden folders
        try:
            runs.append(load_run(config_path.parent))
        except AnalysisError as err:
            print(f"mbexplore: warning: skipping {err}", file=sys.stderr)
    for results_path in sorted(root.rglob("results.csv")):
        relative = results_path.relative_to(root).parts
        if not (results_path.parent / "config.yaml").is_file() and not any(p.startswith((".", "_")) for p in relative[:-1]):
            print(f"mbexplore: warning: skipping {results_path.parent}: results.csv but no config.yaml", file=sys.stderr)
    if not runs:
        raise AnalysisError(f"no run directories under '{root}' (a run directory holds config.yaml and results.csv)")
    runs.sort(key=lambda r: (r.task, r.agent, r.seed, str(r.path)))
    # Two runs of one task, agent and seed (two sweeps' roots under one folder) would be
    # averaged as if they were two seeds.
    for first, second in zip(runs, runs[1:]):
        if (first.task, first.agent, first.seed) == (second.task, second.agent, second.seed):
            raise AnalysisError(
                f"'{root}' holds two runs of {first.task}/{first.agent}/seed_{first.seed} ({first.path} and "
                f"{second.path}); give the root of one sweep, whose runs are one per task, agent and seed"
            )
    return runs


def group_runs(runs: Sequence[RunRecord]) -> dict[str, dict[str, list[RunRecord]]]:
    """``{task: {agent: [runs sorted by seed]}}``."""
    grouped: dict[str, dict[str, list[RunRecord]]] = {}
    for run in runs:
        grouped.setdefault(run.task, {}).setdefault(run.agent, []).append(run)
    for agents in grouped.values():
        for seeds in agents.values():
            seeds.sort(key=lambda r: r.seed)
    return grouped


def run_root_of(runs: Sequence[RunRecord]) -> Path:
    """The run root shared by ``runs``.

    A run in ``<root>/<task>/<agent>/seed_<n>`` (the layout of ``train`` and
    ``sweep``) has root ``<root>``; otherwise its parent folder counts. The
    common path of those is the root.
    """
    roots = []
    for run in runs:
        path = run.path.resolve()
        parts = path.parts
        if len(parts) >= 4 and parts[-1] == f"seed_{run.seed}" and parts[-2] == run.agent and parts[-3] == run.task:
            roots.append(path.parents[2])
        else:
            roots.append(path.parent)
    return Path(os.path.commonpath([str(r) for r in roots]))
