"""`mbexplore report`: one self-contained HTML file whose tables hold numbers computed here independently."""

from __future__ import annotations

import base64
import os
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from test_analysis_support import SEEDS, d_unc_steps_until, episode_return, make_run_root

from mbexplore.analysis.reference import THESIS_SETTINGS, ReferenceRuns, packaged_reference_dir
from mbexplore.analysis.report import bootstrap_iqm_interval, score_at
from mbexplore.cli import main

CARTPOLE_MARKS_REACHED = (200, 400, 600, 1000)  # thesis count; ours adds the 200-step random trial (runs: 1400)


class MarkCells(HTMLParser):
    """The report's table cells that carry the numbers as data attributes."""

    def __init__(self):
        super().__init__()
        self.cells = []
        self.images = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "td" and attrs.get("class") == "mark-cell":
            self.cells.append(attrs)
        if tag == "img":
            self.images.append(attrs["src"])


def expected_score(agent: str, seed: int, step: int, window: float, axis: str) -> float:
    """The mean return of the synthetic episodes ending in (step - window, step] on the axis."""
    values = []
    for episode in range(1, 15):
        end = episode * 100
        x = end if axis == "train" else end + d_unc_steps_until(agent, end)
        if step - window < x <= step:
            values.append(episode_return(agent, seed, episode))
    return float(np.mean(values))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = make_run_root(tmp_path_factory.mktemp("report") / "runs")
    out = root.parent / "out" / "report.html"
    assert main(["report", str(root), "--out", str(out), "--quiet"]) == 0
    text = out.read_text()
    parser = MarkCells()
    parser.feed(text)
    return text, parser


def test_report_tables_match_an_independent_computation(report):
    text, parser = report
    cells = {(c["data-axis"], int(c["data-mark"]), c["data-agent"]): c for c in parser.cells}
    for axis in ("train", "total"):
        for mark in CARTPOLE_MARKS_REACHED:
            for agent, seeds in SEEDS.items():
                cell = cells[(axis, mark, agent)]
                scores = np.array([expected_score(agent, s, mark + 200, 200, axis) for s in seeds])
                assert int(cell["data-n"]) == len(seeds)
                assert float(cell["data-mean"]) == pytest.approx(scores.mean())
                assert float(cell["data-std"]) == pytest.approx(scores.std())
                middle = np.sort(scores)[1:-1] if len(scores) == 4 else scores  # IQM: 4 seeds drop min and max
                assert float(cell["data-iqm"]) == pytest.approx(middle.mean())
                low, high = float(cell["data-ci-low"]), float(cell["data-ci-high"])
                assert scores.min() <= low <= float(cell["data-iqm"]) <= high <= scores.max()
                shown = f"{scores.mean():,.1f} ± {scores.std():,.1f} (n={len(seeds)})"
                assert shown in text
    # 3000 (+200) is beyond the runs' 1400 steps: no such row
    assert not any(int(c["data-mark"]) == 3000 for c in parser.cells)


def test_report_has_the_thesis_numbers_and_both_step_counts(report):
    text, _ = report
    # reference/README.md: cartpole pets 200: 19 · 400: 122 · 600: 200 · 1000: 200; random 200: 30 · 400: 133
    table = text.split('data-axis="train"><tr>')[1].split("</table>")[0]
    rows = re.findall(r"<tr>(.*?)</tr>", table)
    thesis_cells = [re.findall(r"<td>([^<]*)</td>", row)[-2:] for row in rows]
    assert thesis_cells == [["19", "30"], ["122", "133"], ["200", "190"], ["200", "200"]]
    assert "Return at the marks: training environment steps" in text
    assert "Return at the marks: all environment steps (training + D_unc)" in text
    # explore-random's steps in all at training steps 400 and 1200: 60 and 120 of them collecting D_unc
    assert "<td>460</td>" in table and "<td>1,320</td>" in table


def test_report_is_self_contained_with_figures_configs_and_command(report):
    text, parser = report
    assert len(parser.images) == 5
    for src in parser.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r"""(src|href)=["'](https?:|//)""", text)  # nothing loaded from elsewhere
    assert text.count("<details>") == 7 and "preset: tiny" in text and "agent: explore-random" in text
    command = re.search(r'<pre class="command">(.*?)</pre>', text).group(1)
    assert command.startswith("mbexplore report ") and command.endswith("report.html --x train --smooth 2")


def test_report_without_reference(tmp_path):
    root = make_run_root(tmp_path / "runs", evaluation=False)
    out = tmp_path / "r.html"
    assert main(["report", str(root), "--out", str(out), "--no-reference", "--x", "total", "--smooth", "0",
                 "--quiet"]) == 0
    text = out.read_text()
    assert "thesis: " not in text and text.count("<img") == 3
    assert "--x total --no-reference --smooth 0</pre>" in text
    assert main(["report", str(root), "--out", str(tmp_path / "bad.html"), "--smooth", "-1"]) == 2
    assert not (tmp_path / "bad.html").exists()


def test_report_says_which_runs_are_finished_training_or_stopped(tmp_path):
    from mbexplore.runner.run_dir import RunDirectory

    root = make_run_root(tmp_path / "runs", evaluation=False)
    stopped = RunDirectory(root / "cartpole" / "pets" / "seed_1")
    stopped.write_status("running", env_step=1000, episodes=5)  # as --until or a crash leaves it
    training = RunDirectory(root / "cartpole" / "pets" / "seed_2")
    training.write_status("running", env_step=1200, episodes=6)
    held = training.lock()
    try:
        out = tmp_path / "r.html"
        assert main(["report", str(root), "--out", str(out), "--quiet"]) == 0
    finally:
        held.release()
    states = re.findall(r'<tr><td class="left">([^<]+)</td><td>(\d+)</td><td class="left">([^<]+)</td>', out.read_text())
    by_run = {(agent, int(seed)): state for agent, seed, state in states}
    assert by_run[("pets", 1)] == "stopped at step 1,000 (resumable)"
    assert by_run[("pets", 2)] == f"training (pid {os.getpid()})"
    assert by_run[("pets", 0)] == by_run[("explore-random", 2)] == "finished"
    assert len(by_run) == 7


def test_packaged_thesis_logs_reproduce_the_reference_readme_table():
    """The marks' windows (10% of the mark, at least ten trials; cart-pole 200 steps) give its numbers."""
    reference = ReferenceRuns(packaged_reference_dir())
    readme = {
        ("cartpole", "explore-policy"): [23, 130, 149, 200, 200],
        ("halfcheetah", "pets"): [28, 1444, 3508, 4358, 5925, 6464],
        ("walker2d", "explore-random"): [12, 204, 221, 287, 258],
        ("reacher", "explore-policy"): [-495, -84, -61, -63, -62],
    }
    for (task, agent), expected in readme.items():
        settings = reference.settings(task)
        got = []
        for mark in settings.marks:
            seeds = [score_at(x, y, mark + settings.trial_length, settings.window(mark)) for x, y in reference.returns(task, agent)]
            got.append(round(float(np.mean(seeds))))
        assert got == expected, (task, agent)
    assert set(THESIS_SETTINGS) == {"cartpole", "cheetah", "walker", "reacher"}
    assert len(list(packaged_reference_dir().glob("*/*/seed_*/results.csv"))) == 36


def test_a_mark_never_scores_the_random_trials_episodes():
    """Episodes ending inside the random trial (here its 200 steps) are not the agent's: a mark's
    window, and its fall-back to the last episode before it, start after the trial."""
    x, returns = np.array([100.0, 200.0, 260.0, 400.0]), np.array([5.0, 6.0, 50.0, 60.0])
    assert score_at(x, returns, 250, 100) == 6.0  # what a window reaching into the trial scored
    assert np.isnan(score_at(x, returns, 250, 100, after=200))
    assert score_at(x, returns, 300, 150, after=200) == 50.0
    assert score_at(x, returns, 420, 50, after=200) == 60.0
    assert score_at(x, returns, 399, 100, after=200) == 50.0  # the last one before, not the trial's


def test_bootstrap_interval_is_seeded_and_needs_two_values():
    values = np.array([1.0, 4.0, 2.0, 8.0, 5.0])
    assert bootstrap_iqm_interval(values) == bootstrap_iqm_interval(values)
    assert all(np.isnan(bootstrap_iqm_interval(np.array([3.0]))))


def test_report_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    assert not (tmp_path / "r.html").exists()
