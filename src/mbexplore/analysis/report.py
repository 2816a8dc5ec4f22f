"""One self-contained HTML report of a run root: figures, tables of returns at marks, configs.

The return at a mark is computed per seed as in reference/README.md: the
mean return of the episodes that ended in the window before the mark (10% of
the mark but at least ten trials; cart-pole: the last 200 steps), or, when
none ended there, the last episode before it. Over the seeds the table gives
the mean ± std (population std, as in the figures) and the interquartile mean
(IQM: the mean of the middle 50% of the seeds' values) with a 95% percentile
bootstrap interval over seeds from a seeded generator.

The marks are the thesis's (its count starts after the random trial, so a
mark ``m`` is our training step ``m + initial_exploration_steps``); for other
tasks 10%, 25%, 50% and 100% of the run length. Only marks some run reached
are shown, once on the training-step axis and once on the axis of every
environment interaction (D_unc collection included).
"""

from __future__ import annotations

import base64
import html
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.stats import trim_mean

from mbexplore.analysis.plots import DEFAULT_SMOOTHING, X_LABELS, PlotResult, agent_order, make_figures
from mbexplore.analysis.reference import THESIS_SETTINGS, ReferenceRuns, thesis_task
from mbexplore.analysis.runs import RunRecord, group_runs
from mbexplore.runner.run_dir import atomic_write_text

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
GENERIC_MARK_FRACTIONS = (0.1, 0.25, 0.5, 1.0)


@dataclass(frozen=True)
class Mark:
    """A point of comparison. A thesis mark counts from the end of the random trial (add
    ``initial_exploration_steps`` for our count); other marks are in our count already."""

    label: int
    window: float
    thesis_mark: bool


def marks_for(task: str, runs: Sequence[RunRecord]) -> list[Mark]:
    thesis = thesis_task(task)
    if thesis in THESIS_SETTINGS:
        settings = THESIS_SETTINGS[thesis]
        return [Mark(m, settings.window(m), True) for m in settings.marks]
    longest = max(r.config.train.num_steps for r in runs)
    trial = max(r.config.train.trial_length for r in runs)
    marks = sorted({max(1, int(round(f * longest))) for f in GENERIC_MARK_FRACTIONS})
    return [Mark(m, max(0.1 * m, float(trial)), False) for m in marks]


def score_at(x: np.ndarray, returns: np.ndarray, step: float, window: float, after: float = -np.inf) -> float:
    """Mean return of the episodes ending in ``(step - window, step]``, else of the last one before;
    only episodes ending after ``after`` count (the random trial's are not the agent's)."""
    x, returns = np.asarray(x, float), np.asarray(returns, float)
    inside = (x > max(step - window, after)) & (x <= step)
    if inside.any():
        return float(returns[inside].mean())
    before = (x > after) & (x <= step)
    return float(returns[before][-1]) if before.any() else float("nan")


def interquartile_mean(values: np.ndarray) -> float:
    """The mean of the middle half: a quarter cut from each end, rounded down (scipy's trim_mean),
    so with fewer than 4 seeds nothing is cut and the IQM is the mean."""
    return float(trim_mean(np.asarray(values, float), 0.25))


def bootstrap_iqm_interval(values: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES,
                           seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% percentile bootstrap interval of the IQM over ``values`` (nan with fewer than 2)."""
    values = np.asarray(values, float)
    if values.size < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    samples = values[rng.integers(0, values.size, size=(resamples, values.size))]
    statistics = trim_mean(samples, 0.25, axis=1)
    low, high = np.percentile(statistics, [2.5, 97.5])
    return float(low), float(high)


@dataclass
class MarkCell:
    """One agent at one mark: the per-seed scores and their summaries."""

    scores: np.ndarray
    steps: float  # mean over seeds of the step on the other axis at this point (total or training)

    @property
    def n(self) -> int:
        return int(self.scores.size)

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def std(self) -> float:
        return float(self.scores.std())

    @property
    def iqm(self) -> float:
        return interquartile_mean(self.scores)

    @property
    def ci(self) -> tuple[float, float]:
        return bootstrap_iqm_interval(self.scores)


@dataclass
class MarkRow:
    mark: Mark
    step: int  # on the table's axis, in our count
    cells: dict[str, MarkCell] = field(default_factory=dict)
    thesis: dict[str, float] = field(default_factory=dict)


@dataclass
class MarkTable:
    task: str
    x_axis: str
    agents: list[str]
    rows: list[MarkRow]


def _steps_reached(run: RunRecord, x_axis: str) -> float:
    steps = run.training_steps()
    return float(steps) if x_axis == "train" else float(run.total_steps_at(np.array([steps]))[0])


def _step_on_the_other_axis(run: RunRecord, step: float, x_axis: str) -> float:
    """Where ``step`` of the table's axis lies on the other one: all interactions at a training
    step, or the training step at which the interactions reach ``step`` (D_unc collections jump
    the total, so interpolating between episode ends would miss them)."""
    if x_axis == "train":
        return float(run.total_steps_at(np.array([step]))[0])
    training = np.arange(int(run.training_steps()) + 1, dtype=float)
    index = np.searchsorted(run.total_steps_at(training), step, side="right") - 1
    return float(training[max(int(index), 0)])


def mark_table(
    task: str, runs_by_agent: dict[str, list[RunRecord]], x_axis: str, reference: ReferenceRuns | None = None
) -> MarkTable:
    """Returns at the task's marks on one axis (``train`` or ``total``), per agent over seeds."""
    all_runs = [r for runs in runs_by_agent.values() for r in runs]
    agents = agent_order(runs_by_agent)
    rows = []
    for mark in marks_for(task, all_runs):
        row = None
        for agent in agents:
            scores, other_steps = [], []
            for run in runs_by_agent[agent]:
                step = mark.label + (run.config.train.random_steps if mark.thesis_mark else 0)
                if _steps_reached(run, x_axis) < step:
                    continue
                results = run.results()
                x = results["env_step"] if x_axis == "train" else results["total_env_steps"]
                score = score_at(x, results["episode_reward"], step, mark.window, after=run.config.train.random_steps)
                if np.isfinite(score):
                    scores.append(score)
                    other_steps.append(_step_on_the_other_axis(run, step, x_axis))
                row = row or MarkRow(mark, step)
            if scores:
                row.cells[agent] = MarkCell(np.asarray(scores), float(np.mean(other_steps)))
        if row is None or not row.cells:
            continue
        if reference is not None and x_axis == "train" and mark.thesis_mark:
            settings = reference.settings(task)
            for agent in agents:
                seeds = reference.returns(task, agent)
                values = [score_at(x, y, mark.label + settings.trial_length, mark.window, after=settings.trial_length)
                          for x, y in seeds]
                values = [v for v in values if np.isfinite(v)]
                if values:
                    row.thesis[agent] = float(np.mean(values))
        rows.append(row)
    return MarkTable(task, x_axis, agents, rows)


# ----------------------------------------------------------------------------- HTML

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f3f3f3; } td.left, th.left { text-align: left; }
figure { margin: 1em 0; } figure img { max-width: 100%; }
pre { background: #f7f7f7; padding: .7em; overflow-x: auto; font-size: .85em; }
.note { color: #555; font-size: .9em; }
"""


def _num(value: float, digits: int = 1) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:,.{digits}f}"


def _cell_html(agent: str, table: MarkTable, row: MarkRow) -> str:
    cell = row.cells.get(agent)
    if cell is None:
        return "<td>–</td><td>–</td>"
    low, high = cell.ci
    attrs = (f'data-task="{html.escape(table.task)}" data-axis="{table.x_axis}" data-mark="{row.mark.label}" '
             f'data-agent="{html.escape(agent)}" data-n="{cell.n}" data-mean="{cell.mean!r}" data-std="{cell.std!r}" '
             f'data-iqm="{cell.iqm!r}" data-ci-low="{low!r}" data-ci-high="{high!r}" data-other-steps="{cell.steps!r}"')
    ci = f" [{_num(low)}, {_num(high)}]" if np.isfinite(low) else ""
    return (f'<td class="mark-cell" {attrs}>{_num(cell.mean)} ± {_num(cell.std)} (n={cell.n})</td>'
            f"<td>{_num(cell.iqm)}{ci}</td>")


def table_html(table: MarkTable) -> str:
    other = "all environment steps" if table.x_axis == "train" else "training steps"
    head = ['<th class="left">mark (thesis count)</th>', f"<th>{html.escape(X_LABELS[table.x_axis])}</th>"]
    for agent in table.agents:
        head.append(f'<th>{html.escape(agent)}: mean ± std</th><th>{html.escape(agent)}: IQM [95% CI]</th>')
        head.append(f"<th>{html.escape(agent)}: {other}</th>")
    with_thesis = any(row.thesis for row in table.rows)
    if with_thesis:
        head.extend(f"<th>thesis: {html.escape(a)}</th>" for a in table.agents)
    body = []
    for row in table.rows:
        label = f"{row.mark.label:,}" if row.mark.thesis_mark else "–"
        cells = [f'<td class="left">{label}</td>', f"<td>{row.step:,}</td>"]
        for agent in table.agents:
            cells.append(_cell_html(agent, table, row))
            cell = row.cells.get(agent)
            cells.append(f"<td>{_num(cell.steps, 0) if cell else '–'}</td>")
        if with_thesis:
            cells.extend(f"<td>{_num(row.thesis.get(a, float('nan')), 0)}</td>" for a in table.agents)
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f'<table class="marks" data-axis="{table.x_axis}"><tr>{"".join(head)}</tr>{"".join(body)}</table>'


def _runs_table(runs: Sequence[RunRecord]) -> str:
    rows = []
    for run in runs:
        status = run.directory.describe_state()
        steps = run.training_steps()
        total = run.total_steps_at(np.array([steps]))[0]
        episodes = run.results()["episode_reward"].size
        rows.append(
            f'<tr><td class="left">{html.escape(run.agent)}</td><td>{run.seed}</td><td class="left">{html.escape(status)}</td>'
            f"<td>{steps:,}</td><td>{total:,.0f}</td><td>{episodes}</td>"
            f'<td class="left">{html.escape(str(run.path))}</td></tr>'
        )
    return ('<table class="runs"><tr><th class="left">agent</th><th>seed</th><th class="left">status</th>'
            "<th>training steps</th><th>all environment steps</th><th>episodes</th>"
            f'<th class="left">run directory</th></tr>{"".join(rows)}</table>')


def _figure_html(figure: PlotResult) -> str:
    data = base64.b64encode(figure.png_bytes()).decode()
    return (f'<figure data-figure="{html.escape(figure.name)}"><img alt="{html.escape(figure.name)}" '
            f'src="data:image/png;base64,{data}"><figcaption class="note">{html.escape(figure.name)}'
            + "".join(f"<br><strong>warning:</strong> {html.escape(w)}" for w in figure.warnings)
            + "</figcaption></figure>")


@dataclass
class Report:
    html: str
    tables: list[MarkTable]
    figures: list[PlotResult]


def build_report(
    runs: Sequence[RunRecord],
    *,
    root: Path,
    command: str,
    x_axis: str = "train",
    reference: ReferenceRuns | None = None,
    smoothing: float = DEFAULT_SMOOTHING,
) -> Report:
    """The report's HTML and the numbers in it (``smoothing``: as :func:`make_figures`)."""
    figures = make_figures(runs, x_axis, reference, smoothing=smoothing)
    other_tasks = {r.task for r in runs if thesis_task(r.task) not in THESIS_SETTINGS}
    tables = []
    parts = [
        "<!DOCTYPE html><html><head><meta charset=\"utf-8\">",
        f"<title>mbexplore report: {html.escape(str(root))}</title><style>{_STYLE}</style></head><body>",
        f"<h1>mbexplore report: {html.escape(str(root))}</h1>",
        f'<p class="note">Made {time.strftime("%Y-%m-%d %H:%M:%S")} by</p><pre class="command">{html.escape(command)}</pre>',
        '<p class="note">Returns at a mark: per seed, the mean return of the episodes that ended in the window '
        "before it (10% of the mark, at least ten trials; cart-pole the last 200 steps), then over seeds the mean ± "
        "std and the interquartile mean with a 95% bootstrap interval over seeds (the IQM cuts a quarter of the "
        "seeds from each end, rounded down: with fewer than 4 seeds it is the mean). Marks are the thesis's, whose "
        "step count starts after the initial random trial: the training step shown adds that trial. "
        + ("The thesis columns are its own runs at the same marks. " if reference is not None else "")
        + (f"A task the thesis did not run ({', '.join(sorted(other_tasks))}) has its marks at "
           f"{', '.join(f'{f:.0%}' for f in GENERIC_MARK_FRACTIONS)} of its longest run instead, each with the window "
           "of 10% of the mark or one trial, whichever is longer." if other_tasks else "")
        + "</p>",
    ]
    for task, runs_by_agent in sorted(group_runs(runs).items()):
        task_runs = [r for agent in agent_order(runs_by_agent) for r in runs_by_agent[agent]]
        parts.append(f'<h2 id="{html.escape(task)}">{html.escape(task)}</h2>')
        parts.append("<h3>Runs</h3>" + _runs_table(task_runs))
        for axis in ("train", "total"):
            table = mark_table(task, runs_by_agent, axis, reference)
            tables.append(table)
            parts.append(f"<h3>Return at the marks: {html.escape(X_LABELS[axis])}</h3>")
            parts.append(table_html(table) if table.rows else '<p class="note">No run reached a mark yet.</p>')
        parts.append("<h3>Figures</h3>")
        parts.extend(_figure_html(f) for f in figures if f.task == task)
        parts.append("<h3>Run configurations</h3>")
        for run in task_runs:
            text = run.directory.config_path.read_text()
            parts.append(f"<details><summary>{html.escape(run.label)}</summary><pre>{html.escape(text)}</pre></details>")
    parts.append("</body></html>\n")
    return Report("".join(parts), tables, figures)


def write_report(report: Report, path: Path) -> None:
    atomic_write_text(Path(path), report.html)
