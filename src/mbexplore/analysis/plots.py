"""The thesis's chapter-5 figures for a run root, from the files in its run directories.

Per task:

* ``<task>_training_return``: episode return vs steps, mean ± std over seeds on
  a common step grid, Gaussian-smoothed (figs. 5.1, 5.5, 5.9, 5.13), with the
  thesis's curves dashed where the task is one of the thesis's;
* ``<task>_epsilon``: eps over training (``uncertainty.csv``; figs. 5.2, 5.6, 5.10, 5.14);
* ``<task>_model_uncertainty``: eq. 3.4 on the fixed random-policy dataset at
  every checkpoint (``checkpoint_uncertainty.csv``; figs. 5.3, 5.7, 5.11, 5.15);
* ``<task>_checkpoint_evaluation``: return of each checkpoint planning without
  exploration (``evaluation.csv``, task's own reward; figs. 5.4, 5.8, 5.12, 5.16);
* ``<task>_transfer``: return of the last evaluated checkpoint on each reward
  variant (``evaluation.csv``; figs. 5.17, 5.18).

A run trained on a reward variant (``halfcheetah:velocity_2``) is a task of its
own here, its files named with ``-`` for the ``:`` (:func:`figure_stem`).
A figure whose data no run has is left out. The x axis is training steps
(``train``: the training environment's interactions, the random trial
included) or every interaction (``total``: D_unc collection included).
Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot
state), and each plot function returns a :class:`PlotResult` whose curves and
bars are the numbers drawn.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy.ndimage import gaussian_filter1d

from mbexplore.analysis.reference import THESIS_AGENT_NAMES, ReferenceRuns
from mbexplore.analysis.runs import DEFAULT_VARIANT, RunRecord, group_runs
from mbexplore.config import AGENTS, EXPLORATION_AGENTS
from mbexplore.runner.run_dir import atomic_write_bytes

X_LABELS = {
    "train": "training environment steps",
    "total": "all environment steps (training + D_unc)",
}
GRID_POINTS = 200
DEFAULT_SMOOTHING = 2.0
"""Standard deviation of the Gaussian filter on the training-return curves, in grid points
(:data:`GRID_POINTS` across the x range: one is 1/199 of it, about 0.5%)."""


@dataclass
class Curve:
    """One drawn line: the mean over seeds (and their std) on a step grid."""

    label: str
    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    num_seeds: int
    reference: bool = False
    # The shaded band, when not mean +- std (the uncertainty figure's log axis
    # shows the seeds' min-max: mean - std goes below 0 where seeds differ tenfold).
    low: np.ndarray | None = None
    high: np.ndarray | None = None


@dataclass
class Bar:
    """One drawn bar: the mean over seeds of a per-seed value, with the seeds' std."""

    group: str
    label: str
    mean: float
    std: float
    num_seeds: int


def figure_stem(task: str, kind: str) -> str:
    """``<task>_<kind>``, with a reward variant's ``:`` as ``-`` (``halfcheetah-velocity_2_transfer``):
    a ``:`` is not allowed in Windows file names and is read as a host by scp and rsync."""
    return f"{task.replace(':', '-')}_{kind}"


@dataclass
class PlotResult:
    """A figure and the numbers it shows."""

    name: str  # file stem: figure_stem(task, kind)
    task: str
    kind: str
    figure: Figure
    curves: list[Curve] = field(default_factory=list)
    bars: list[Bar] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # also drawn on the figure

    @property
    def axes(self):
        return self.figure.axes[0]

    def png_bytes(self, dpi: int = 130) -> bytes:
        buffer = io.BytesIO()
        self.figure.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
        return buffer.getvalue()

    def save(self, out_dir: Path) -> list[Path]:
        """``<name>.png`` and ``<name>.pdf`` in ``out_dir``, each written atomically."""
        paths = []
        for fmt in ("png", "pdf"):
            buffer = io.BytesIO()
            self.figure.savefig(buffer, format=fmt, dpi=150, bbox_inches="tight")
            path = Path(out_dir) / f"{self.name}.{fmt}"
            atomic_write_bytes(path, buffer.getvalue())
            paths.append(path)
        return paths


# ----------------------------------------------------------------------------- numbers


def agent_order(agents) -> list[str]:
    """Known agents in their usual order, then any others alphabetically."""
    known = [a for a in AGENTS if a in agents]
    return known + sorted(a for a in agents if a not in AGENTS)


def agent_color(agent: str) -> str:
    if agent in AGENTS:
        return f"C{AGENTS.index(agent)}"
    return f"C{len(AGENTS) + sum(map(ord, agent)) % 6}"


def aggregate(
    curves: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    interpolate: bool = True,
    points: int = GRID_POINTS,
    smoothing: float = 0.0,
    upper: float | None = None,
    with_range: bool = False,
) -> tuple[np.ndarray, ...] | None:
    """Mean and std over seeds of curves ``(x, y)`` on a common grid: (grid, mean, std),
    and with ``with_range`` also the seeds' min and max at each grid point.

    With ``interpolate`` the grid is ``points`` steps evenly spaced from the
    earliest first x to the last x every seed reached, each seed linearly
    interpolated onto it; otherwise the seeds must share their x values (as
    trainings and checkpoints do) and the grid is those values, kept only where
    every seed has one. ``smoothing`` > 0 applies a Gaussian filter of that
    standard deviation (in grid points) to the mean and the std. ``upper``
    caps the interpolated grid's last x.
    """
    curves = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves]
    curves = [(x[np.isfinite(y)], y[np.isfinite(y)]) for x, y in curves]
    curves = [(x, y) for x, y in curves if x.size]
    if not curves:
        return None
    if interpolate:
        low = min(x[0] for x, _ in curves)
        high = min(x[-1] for x, _ in curves)
        if upper is not None:
            high = min(high, upper)
        grid = np.array([high]) if high <= low else np.linspace(low, high, points)
        values = np.stack([np.interp(grid, x, y) for x, y in curves])
    else:
        grid = curves[0][0]
        for x, _ in curves[1:]:
            grid = np.intersect1d(grid, x)
        if grid.size == 0:
            return None
        values = np.stack([np.array([y[np.flatnonzero(x == g)[-1]] for g in grid]) for x, y in curves])
    mean, std = values.mean(axis=0), values.std(axis=0)
    low, high = values.min(axis=0), values.max(axis=0)
    if smoothing > 0 and grid.size > 1:
        mean, std, low, high = (gaussian_filter1d(a, smoothing, mode="nearest") for a in (mean, std, low, high))
    return (grid, mean, std, low, high) if with_range else (grid, mean, std)


def _x_of(run: RunRecord, train_steps: np.ndarray, x_axis: str) -> np.ndarray:
    return np.asarray(train_steps, float) if x_axis == "train" else run.total_steps_at(train_steps)


def _new_figure(title: str, xlabel: str, ylabel: str) -> Figure:
    figure = Figure(figsize=(7.0, 4.2), layout="constrained")
    ax = figure.subplots()
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return figure


def _draw_curve(ax, curve: Curve, color: str) -> None:
    if curve.reference:
        ax.plot(curve.x, curve.mean, linestyle="--", color=color, linewidth=1.2, label=curve.label)
        return
    # The legend says how many seeds a curve averages (a seed without data yet drops out).
    seeds = f"{curve.num_seeds} seed{'s' if curve.num_seeds != 1 else ''}"
    ax.plot(curve.x, curve.mean, color=color, linewidth=1.8, label=f"{curve.label} ({seeds})")
    if curve.num_seeds > 1:
        low = curve.mean - curve.std if curve.low is None else curve.low
        high = curve.mean + curve.std if curve.high is None else curve.high
        ax.fill_between(curve.x, low, high, color=color, alpha=0.2, linewidth=0)


def _finish_legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")


# ----------------------------------------------------------------------------- figures


def plot_training_return(
    task: str,
    runs_by_agent: dict[str, list[RunRecord]],
    x_axis: str = "train",
    reference: ReferenceRuns | None = None,
    smoothing: float = DEFAULT_SMOOTHING,
) -> PlotResult | None:
    """Episode return vs steps per agent (mean ± std over seeds, smoothed), thesis curves dashed."""
    figure = _new_figure(f"{task}: training return (mean ± std over seeds)", X_LABELS[x_axis], "episode return")
    ax = figure.axes[0]
    result = PlotResult(figure_stem(task, "training_return"), task, "training_return", figure)
    x_max = 0.0
    for agent in agent_order(runs_by_agent):
        column = "env_step" if x_axis == "train" else "total_env_steps"
        seeds = [(r.results()[column], r.results()["episode_reward"]) for r in runs_by_agent[agent]]
        summary = aggregate(seeds, smoothing=smoothing)
        if summary is None:
            continue
        curve = Curve(agent, *summary, num_seeds=sum(x.size > 0 for x, _ in seeds))
        result.curves.append(curve)
        _draw_curve(ax, curve, agent_color(agent))
        x_max = max(x_max, float(curve.x[-1]))
    if not result.curves:
        return None
    if reference is not None:
        for agent in agent_order(runs_by_agent):
            if agent not in THESIS_AGENT_NAMES:
                continue
            _add_reference_curve(ax, result, agent, reference.returns(task, agent), x_max, smoothing=smoothing)
        if x_axis == "total" and any(c.reference for c in result.curves):
            ax.annotate("thesis curves: training steps (its D_unc steps were not logged)",
                        xy=(0.01, 0.01), xycoords="axes fraction", fontsize="x-small", alpha=0.7)
    _finish_legend(ax)
    return result


def _add_reference_curve(ax, result: "PlotResult", agent: str, seeds, x_max: float, **aggregate_options) -> None:
    """The thesis's seeds of ``agent``, cut at our runs' last x, as one dashed mean ± std curve.

    Interpolated curves keep each seed's first point past ``x_max`` too, so
    the mean reaches ``x_max`` even where a seed's episode ends straddle it
    (runs still in progress stop between the thesis's episode ends).
    """
    if aggregate_options.get("interpolate", True):
        # A seed whose first point lies past x_max has nothing to show there.
        ends = [(x, y, np.searchsorted(x, x_max) + 1) for x, y in seeds if x.size and x[0] <= x_max]
        seeds = [(x[:end], y[:end]) for x, y, end in ends]
        aggregate_options = {**aggregate_options, "upper": x_max}
    else:
        seeds = [(x[x <= x_max], y[x <= x_max]) for x, y in seeds]
    summary = aggregate(seeds, **aggregate_options)
    if summary is None:
        return
    curve = Curve(f"thesis: {agent}", *summary, num_seeds=len(seeds), reference=True)
    result.curves.append(curve)
    _draw_curve(ax, curve, agent_color(agent))


def plot_epsilon(
    task: str,
    runs_by_agent: dict[str, list[RunRecord]],
    x_axis: str = "train",
    reference: ReferenceRuns | None = None,
) -> PlotResult | None:
    """eps (eq. 3.2) after every model training, per exploration agent."""
    figure = _new_figure(f"{task}: exploration weight epsilon", X_LABELS[x_axis], "epsilon (eq. 3.2)")
    ax = figure.axes[0]
    result = PlotResult(figure_stem(task, "epsilon"), task, "epsilon", figure)
    agents = [a for a in agent_order(runs_by_agent) if a in EXPLORATION_AGENTS]
    x_max = 0.0
    for agent in agents:
        seeds = []
        for run in runs_by_agent[agent]:
            unc = run.uncertainty()
            seeds.append((_x_of(run, unc["env_step"], x_axis), unc["epsilon"]))
        summary = aggregate(seeds, interpolate=x_axis == "total")
        if summary is None:
            continue
        curve = Curve(agent, *summary, num_seeds=sum(x.size > 0 for x, _ in seeds))
        result.curves.append(curve)
        _draw_curve(ax, curve, agent_color(agent))
        x_max = max(x_max, float(curve.x[-1]))
    if not result.curves:
        return None
    if reference is not None:
        for agent in agents:
            _add_reference_curve(ax, result, agent, reference.epsilon(task, agent), x_max, interpolate=False)
        if x_axis == "total" and any(c.reference for c in result.curves):
            ax.annotate("thesis curves: training steps (its D_unc steps were not logged)",
                        xy=(0.01, 0.01), xycoords="axes fraction", fontsize="x-small", alpha=0.7)
    ax.set_ylim(-0.03, 1.03)
    _finish_legend(ax)
    return result


def plot_model_uncertainty(
    task: str, runs_by_agent: dict[str, list[RunRecord]], x_axis: str = "train"
) -> PlotResult | None:
    """Eq. 3.4 on the fixed random-policy dataset at every checkpoint, per agent."""
    figure = _new_figure(f"{task}: model uncertainty on random-policy data (mean; band: seeds' min-max)",
                         X_LABELS[x_axis].replace("steps", "steps at the checkpoint"),
                         "model uncertainty (eq. 3.4)")
    ax = figure.axes[0]
    result = PlotResult(figure_stem(task, "model_uncertainty"), task, "model_uncertainty", figure)
    for agent in agent_order(runs_by_agent):
        seeds = []
        for run in runs_by_agent[agent]:
            data = run.checkpoint_uncertainty()
            if data["checkpoint"].size:
                seeds.append((_x_of(run, data["checkpoint"], x_axis), data["model_uncertainty"]))
        summary = aggregate(seeds, interpolate=x_axis == "total", with_range=True)
        if summary is None:
            continue
        grid, mean, std, low, high = summary
        curve = Curve(agent, grid, mean, std, num_seeds=len(seeds), low=low, high=high)
        result.curves.append(curve)
        _draw_curve(ax, curve, agent_color(agent))
        ax.plot(curve.x, curve.mean, "o", color=agent_color(agent), markersize=3)
    if not result.curves:
        return None
    datasets = set().union(*(run.uncertainty_datasets() for runs in runs_by_agent.values() for run in runs))
    if len(datasets) > 1:
        # Eq. 3.4 of one model differs from dataset to dataset: curves scored on
        # different ones do not compare (`mbexplore uncertainty` scores a set of
        # runs on one dataset per task; runs scored apart may not share it).
        # Told apart by the file's absolute path and size as scoring recorded them
        # (older files hold the path as given); a file removed and collected anew
        # at the same path with the same size is not told apart.
        files = sorted({name for name, _ in datasets})
        warning = (f"the runs were scored on {len(datasets)} different random-policy datasets "
                   f"({', '.join(files)}), so their curves do not compare; score them together with "
                   "`mbexplore uncertainty RUN_DIR...`")
        result.warnings.append(warning)
        ax.set_title(f"{ax.get_title()}\nscored on {len(datasets)} different datasets: not comparable",
                     color="tab:red")
    if all(np.all(c.mean > 0) for c in result.curves):
        ax.set_yscale("log")
    _finish_legend(ax)
    return result


def _evaluation_means(run: RunRecord) -> dict[tuple[int, str], float]:
    """(checkpoint, variant) -> mean return over the evaluation episodes of one run."""
    sums: dict[tuple[int, str], list[float]] = {}
    for row in run.evaluation_rows():
        try:
            key = (int(row["checkpoint"]), row["task_variant"])
            sums.setdefault(key, []).append(float(row["return"]))
        except (TypeError, ValueError):
            continue
    return {key: float(np.mean(values)) for key, values in sums.items()}


def _draw_bars(ax, groups: list[str], bars: list[Bar], agents: list[str], seeds_per_agent: dict[str, int]) -> None:
    """Grouped bars; a bar over fewer seeds than its agent has runs says so ("1 of 3 seeds"),
    since checkpoints evaluated for some seeds only are otherwise indistinguishable."""
    width = 0.8 / max(1, len(agents))
    for i, agent in enumerate(agents):
        mine = [b for b in bars if b.label == agent]
        if not mine:
            continue
        positions = [groups.index(b.group) - 0.4 + width * (i + 0.5) for b in mine]
        ax.bar(positions, [b.mean for b in mine], width, yerr=[b.std for b in mine], capsize=3,
               color=agent_color(agent), label=agent)
        for x, bar in zip(positions, mine):
            if bar.num_seeds < seeds_per_agent.get(agent, 0):
                ax.annotate(f"{bar.num_seeds} of {seeds_per_agent[agent]} seeds", (x, bar.mean + bar.std),
                            xytext=(0, 3), textcoords="offset points", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(groups)))


def _bars_from(values: dict[str, dict[str, list[float]]], groups: list[str], agents: list[str]) -> list[Bar]:
    bars = []
    for agent in agents:
        for group in groups:
            seeds = values.get(agent, {}).get(group, [])
            if seeds:
                bars.append(Bar(group, agent, float(np.mean(seeds)), float(np.std(seeds)), len(seeds)))
    return bars


def plot_checkpoint_evaluation(
    task: str, runs_by_agent: dict[str, list[RunRecord]], x_axis: str = "train"
) -> PlotResult | None:
    """Grouped bars: per checkpoint, each agent's evaluation return (no exploration) over seeds."""
    values: dict[str, dict[str, list[float]]] = {}
    totals: dict[int, dict[str, list[float]]] = {}  # step -> agent -> each seed's interactions by then
    for agent, runs in runs_by_agent.items():
        for run in runs:
            for (step, variant), mean in _evaluation_means(run).items():
                if variant == DEFAULT_VARIANT:
                    values.setdefault(agent, {}).setdefault(str(step), []).append(mean)
                    totals.setdefault(step, {}).setdefault(agent, []).append(
                        float(run.total_steps_at(np.array([step]))[0]))
    if not values:
        return None
    steps = sorted(totals)
    groups = [str(s) for s in steps]
    agents = agent_order(values)
    figure = _new_figure(f"{task}: checkpoint evaluation without exploration",
                         "checkpoint (training environment steps)", "evaluation return (mean ± std over seeds)")
    ax = figure.axes[0]
    result = PlotResult(figure_stem(task, "checkpoint_evaluation"), task, "checkpoint_evaluation", figure)
    result.bars = _bars_from(values, groups, agents)
    _draw_bars(ax, groups, result.bars, agents, {a: len(r) for a, r in runs_by_agent.items()})
    if x_axis == "total":
        # Per agent: PETS collects no D_unc, so its total is its training steps.
        ax.set_xticklabels([
            str(s) + "".join(f"\n{agent}: {np.mean(totals[s][agent]):,.0f}" for agent in agents if agent in totals[s])
            for s in steps
        ])
        ax.set_xlabel("checkpoint: training steps (below: all environment steps, mean over seeds)")
    else:
        ax.set_xticklabels(groups)
    _finish_legend(ax)
    return result


def _natural_key(name: str) -> list:
    """``velocity_2`` before ``velocity_10``."""
    return [(0, float(part), "") if part.replace(".", "", 1).isdigit() else (1, 0.0, part)
            for part in re.split(r"(\d+(?:\.\d+)?)", name) if part]


def plot_transfer(task: str, runs_by_agent: dict[str, list[RunRecord]]) -> PlotResult | None:
    """Grouped bars: per reward variant, each agent's return at the latest checkpoint that every
    seed evaluated on that variant has (seeds are not averaged across checkpoints; a seed
    without it is left out, and the bar says how many seeds it holds)."""
    values: dict[str, dict[str, list[float]]] = {}
    steps_used: set[int] = set()
    step_of: dict[tuple[str, str], int] = {}
    for agent, runs in runs_by_agent.items():
        by_variant: dict[str, list[dict[int, float]]] = {}
        for run in runs:
            per_run: dict[str, dict[int, float]] = {}
            for (step, variant), mean in _evaluation_means(run).items():
                if variant != DEFAULT_VARIANT:
                    per_run.setdefault(variant, {})[step] = mean
            for variant, means in per_run.items():
                by_variant.setdefault(variant, []).append(means)
        for variant, seeds in by_variant.items():
            common = set.intersection(*(set(means) for means in seeds))
            step = max(common) if common else max(max(means) for means in seeds)
            steps_used.add(step)
            step_of[(agent, variant)] = step
            chosen = [means[step] for means in seeds if step in means]
            values.setdefault(agent, {})[variant] = chosen
    if not values:
        return None
    groups = sorted({v for per_agent in values.values() for v in per_agent}, key=_natural_key)
    agents = agent_order(values)
    at = f"checkpoint {next(iter(steps_used)):,}" if len(steps_used) == 1 else "checkpoints differ, see below"
    figure = _new_figure(f"{task}: transfer to other rewards ({at})",
                         "reward variant", "evaluation return (mean ± std over seeds)")
    ax = figure.axes[0]
    result = PlotResult(figure_stem(task, "transfer"), task, "transfer", figure)
    if len(steps_used) > 1:
        # Each bar is the latest checkpoint all of its seeds have: agents trained to other lengths
        # (or evaluated at other checkpoints) then stand at other steps; say which, bar by bar.
        result.warnings.append("bars at different checkpoints: " + "; ".join(
            f"{agent} on {variant} at {step_of[(agent, variant)]:,}"
            for variant in groups for agent in agents if (agent, variant) in step_of))
    result.bars = _bars_from(values, groups, agents)
    _draw_bars(ax, groups, result.bars, agents, {a: len(r) for a, r in runs_by_agent.items()})
    ax.set_xticklabels(groups)
    _finish_legend(ax)
    return result


def make_figures(
    runs: Sequence[RunRecord],
    x_axis: str = "train",
    reference: ReferenceRuns | None = None,
    smoothing: float = DEFAULT_SMOOTHING,
) -> list[PlotResult]:
    """Every figure the runs have data for, task by task."""
    figures = []
    for task, runs_by_agent in sorted(group_runs(runs).items()):
        for made in (
            plot_training_return(task, runs_by_agent, x_axis, reference, smoothing),
            plot_epsilon(task, runs_by_agent, x_axis, reference),
            plot_model_uncertainty(task, runs_by_agent, x_axis),
            plot_checkpoint_evaluation(task, runs_by_agent, x_axis),
            plot_transfer(task, runs_by_agent),
        ):
            if made is not None:
                figures.append(made)
    return figures
