"""The thesis's own runs, for comparison curves and tables.

Layout (``shared/reference/thesis_runs``, and a compact copy shipped in
``mbexplore/analysis/thesis_reference``): ``<task>/<agent>/seed_<n>/`` with
``results.csv`` (``env_step``, ``episode_reward``, ``step``) and, for the
exploration agents, ``uncertainty_log.npz`` (``full``, ``trial``, ``ext``: one
eq. 3.4 value per model training). The thesis's names differ from ours
(:data:`THESIS_TASK_NAMES`, :data:`THESIS_AGENT_NAMES`), and its ``env_step``
counts from the end of the initial random trial: :meth:`ReferenceRuns.returns`
shifts it by that trial's length so it lines up with our step count, which
includes the trial.
"""

from __future__ import annotations

import os
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from mbexplore.analysis.runs import AnalysisError, first_line

REFERENCE_ENV_VAR = "MBEXPLORE_REFERENCE_DIR"

THESIS_TASK_NAMES = {
    "cartpole": "cartpole",
    "halfcheetah": "cheetah",
    "cheetah": "cheetah",
    "walker2d": "walker",
    "walker": "walker",
    "reacher": "reacher",
    "reacher3d": "reacher",
    "reacher7dof": "reacher",
}
"""Our task name -> the folder of the thesis's runs of that task."""

THESIS_AGENT_NAMES = {
    "pets": "pets",
    "explore-random": "random_uncertainty",
    "explore-policy": "policy_uncertainty",
}
"""Our agent name -> the thesis's."""


@dataclass(frozen=True)
class ThesisTaskSettings:
    """What the thesis's logs of one task need to be read on our step count (SPEC table)."""

    trial_length: int  # = initial_exploration_steps, the unlogged random trial
    freq_train_model: int
    marks: tuple[int, ...]  # reference/README.md, in the thesis's count (after the random trial)
    fixed_window: int | None = None  # cartpole: the last 200 steps before a mark

    def window(self, mark: float) -> float:
        """Episodes ending in ``(mark - window, mark]`` are averaged at a mark.

        These windows reproduce every number of reference/README.md's table
        from the thesis's logs: 10% of the mark but at least ten trials;
        cartpole a fixed 200 steps.
        """
        if self.fixed_window is not None:
            return float(self.fixed_window)
        return max(0.1 * mark, 10.0 * self.trial_length)


THESIS_SETTINGS = {
    "cartpole": ThesisTaskSettings(200, 50, (200, 400, 600, 1000, 3000), fixed_window=200),
    "cheetah": ThesisTaskSettings(1000, 1000, (10_000, 25_000, 50_000, 100_000, 150_000, 200_000)),
    "walker": ThesisTaskSettings(1000, 1000, (10_000, 50_000, 100_000, 150_000, 200_000)),
    "reacher": ThesisTaskSettings(150, 150, (1_500, 3_000, 4_500, 9_000, 15_000)),
}


def thesis_task(task: str) -> str | None:
    """The thesis's name of ``task`` (``halfcheetah`` -> ``cheetah``), or None.

    A task trained on a reward variant (``halfcheetah:velocity_4``) is none of the thesis's.
    """
    return THESIS_TASK_NAMES.get(task.lower())


def packaged_reference_dir() -> Path:
    return Path(str(resources.files("mbexplore.analysis") / "thesis_reference"))


def repo_reference_dir() -> Path:
    """``../shared/reference/thesis_runs`` next to a source checkout of the repository."""
    return Path(__file__).resolve().parents[3].parent / "shared" / "reference" / "thesis_runs"


def find_reference_dir(option: str | Path | None = None) -> Path:
    """The thesis runs to compare with: ``option``, else ``$MBEXPLORE_REFERENCE_DIR``, else the
    shared folder next to the repository, else the copy shipped with the package."""
    for candidate in (option, os.environ.get(REFERENCE_ENV_VAR) or None):
        if candidate is not None:
            return Path(candidate)
    shared = repo_reference_dir()
    if shared.is_dir():
        return shared
    return packaged_reference_dir()


@contextmanager
def _reading(path: Path):
    """Turn what a broken reference file raises (a git-lfs pointer, a cut-short copy, a column
    missing) into one :class:`~mbexplore.analysis.runs.AnalysisError` line naming the file."""
    try:
        yield
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise AnalysisError(
            f"cannot read the thesis reference file {path}: {first_line(err)} (--no-reference goes without it)"
        ) from None


@dataclass
class ReferenceRuns:
    """The thesis's runs in one reference folder."""

    root: Path

    def seeds(self, task: str, agent: str) -> list[Path]:
        """Seed folders of our ``task`` and ``agent`` in the thesis's runs ([] when it has none)."""
        t, a = thesis_task(task), THESIS_AGENT_NAMES.get(agent)
        if t is None or a is None:
            return []
        folder = self.root / t / a
        if not folder.is_dir():
            return []
        return sorted((p for p in folder.glob("seed_*") if (p / "results.csv").is_file()), key=lambda p: p.name)

    def settings(self, task: str) -> ThesisTaskSettings | None:
        t = thesis_task(task)
        return THESIS_SETTINGS.get(t) if t else None

    def returns(self, task: str, agent: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per seed: (episode end in our step count, episode return)."""
        settings = self.settings(task)
        curves = []
        for seed_dir in self.seeds(task, agent):
            path = seed_dir / "results.csv"
            with _reading(path):
                data = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True))
                steps, returns = data["env_step"].astype(float), data["episode_reward"].astype(float)
            curves.append((steps + settings.trial_length, returns))
        return curves

    def epsilon(self, task: str, agent: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per seed: (training step in our count, eps) recomputed from the logged D_unc uncertainty.

        eps follows eq. 3.2 on the logged ``ext`` values: the uncertainty over
        the largest value so far, clamped to [0, 1]; the k-th training happened
        ``k * freq_train_model`` steps after the random trial.
        """
        settings = self.settings(task)
        curves = []
        for seed_dir in self.seeds(task, agent):
            path = seed_dir / "uncertainty_log.npz"
            if not path.is_file() or agent not in ("explore-random", "explore-policy"):
                continue
            with _reading(path), np.load(path) as data:
                ext = np.asarray(data["ext"], dtype=float)
            # fmax: a NaN entry (a broken evaluation) leaves the running maximum as it was, as our
            # own eq. 3.2 does, rather than turning every later eps into NaN.
            with np.errstate(divide="ignore", invalid="ignore"):
                eps = np.clip(ext / np.fmax.accumulate(ext), 0.0, 1.0)
            steps = settings.trial_length + settings.freq_train_model * np.arange(ext.size, dtype=float)
            curves.append((steps, eps))
        return curves
