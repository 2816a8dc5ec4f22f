"""`mbexplore plot`: the figure set on synthetic run directories, read back from the figures' data."""

from __future__ import annotations

import numpy as np
import pytest
from test_analysis_support import (
    CHECKPOINTS,
    SEEDS,
    TRAININGS,
    checkpoint_uncertainty_of,
    epsilon_at,
    evaluation_return,
    make_run_root,
)

from mbexplore.analysis.plots import make_figures, plot_training_return
from mbexplore.analysis.reference import ReferenceRuns, packaged_reference_dir
from mbexplore.analysis.runs import discover_runs, group_runs
from mbexplore.cli import main


@pytest.fixture
def run_root(tmp_path):
    return make_run_root(tmp_path / "runs")


@pytest.fixture
def reference():
    return ReferenceRuns(packaged_reference_dir())


def figures_by_kind(figures):
    return {f.kind: f for f in figures}


def test_training_return_is_mean_and_std_over_seeds_with_thesis_curves(run_root, reference):
    runs = discover_runs(run_root)
    by_agent = group_runs(runs)["cartpole"]
    result = plot_training_return("cartpole", by_agent, "train", reference, smoothing=0.0)
    ax = result.axes
    assert ax.get_xlabel() == "training environment steps" and ax.get_ylabel() == "episode return"
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels == ["pets (4 seeds)", "explore-random (3 seeds)", "thesis: pets", "thesis: explore-random"]
    assert [line.get_linestyle() for line in ax.get_lines()] == ["-", "-", "--", "--"]

    # Independently: each seed's (episode end, return) interpolated on the curve's grid.
    pets = next(c for c in result.curves if c.label == "pets")
    seeds = []
    for seed in SEEDS["pets"]:
        rows = np.genfromtxt(run_root / "cartpole" / "pets" / f"seed_{seed}" / "results.csv", delimiter=",", names=True)
        seeds.append(np.interp(pets.x, rows["env_step"], rows["episode_reward"]))
    assert pets.num_seeds == 4
    np.testing.assert_allclose(pets.mean, np.mean(seeds, axis=0))
    np.testing.assert_allclose(pets.std, np.std(seeds, axis=0))
    assert pets.x[0] == 100 and pets.x[-1] == 1400

    # The thesis's pets curve: its episode ends shifted by the 200-step random trial, cut at our last step.
    thesis = next(c for c in result.curves if c.label == "thesis: pets")
    first_ends = []
    for seed in range(3):
        rows = np.genfromtxt(packaged_reference_dir() / "cartpole" / "pets" / f"seed_{seed}" / "results.csv",
                             delimiter=",", names=True)
        first_ends.append(rows["env_step"][0] + 200)
    assert thesis.reference and thesis.num_seeds == 3
    assert thesis.x[0] == min(first_ends) and thesis.x[-1] == 1400  # every thesis seed ran past our 1,400

    smoothed = plot_training_return("cartpole", by_agent, "train", None, smoothing=3.0)
    assert [line.get_label() for line in smoothed.axes.get_lines()] == ["pets (4 seeds)", "explore-random (3 seeds)"]
    raw, smooth = pets.mean, smoothed.curves[0].mean
    assert np.abs(np.diff(smooth)).max() < np.abs(np.diff(raw)).max()  # the Gaussian filter smooths


def test_total_axis_includes_the_uncertainty_data_steps(run_root):
    runs = discover_runs(run_root)
    result = plot_training_return("cartpole", group_runs(runs)["cartpole"], "total", None, smoothing=0.0)
    assert result.axes.get_xlabel() == "all environment steps (training + D_unc)"
    curves = {c.label: c for c in result.curves}
    assert curves["pets"].x[-1] == 1400
    assert curves["explore-random"].x[-1] == 1400 + 120  # two D_unc collections of 60 steps


def test_epsilon_uncertainty_and_bar_figures(run_root, reference):
    figures = figures_by_kind(make_figures(discover_runs(run_root), "train", reference))
    assert set(figures) == {"training_return", "epsilon", "model_uncertainty", "checkpoint_evaluation", "transfer"}

    eps = figures["epsilon"]
    assert [c.label for c in eps.curves] == ["explore-random", "thesis: explore-random"]  # only exploring agents
    mine = eps.curves[0]
    np.testing.assert_array_equal(mine.x, TRAININGS)
    expected = [np.mean([epsilon_at(seed, s) for seed in SEEDS["explore-random"]]) for s in TRAININGS]
    np.testing.assert_allclose(mine.mean, expected)
    assert eps.axes.get_ylabel() == "epsilon (eq. 3.2)"
    thesis = eps.curves[1]
    assert thesis.mean[0] == 1.0 and np.all((thesis.mean >= 0) & (thesis.mean <= 1))
    # The thesis's eps after its k-th training (k from 0) at trial_length + k * freq_train_model.
    np.testing.assert_array_equal(thesis.x[:3], [200, 250, 300])

    unc = figures["model_uncertainty"]
    assert [c.label for c in unc.curves] == ["pets", "explore-random"]
    for curve in unc.curves:
        expected = [np.mean([checkpoint_uncertainty_of(curve.label, seed, s) for seed in SEEDS[curve.label]])
                    for s in TRAININGS]
        np.testing.assert_allclose(curve.mean, expected)
        per_seed = np.array([[checkpoint_uncertainty_of(curve.label, seed, s) for s in TRAININGS]
                             for seed in SEEDS[curve.label]])
        np.testing.assert_allclose(curve.low, per_seed.min(axis=0))  # the band on the log axis: min-max
        np.testing.assert_allclose(curve.high, per_seed.max(axis=0))
        assert np.all(curve.low > 0)
    assert unc.axes.get_yscale() == "log"
    assert unc.axes.get_ylabel() == "model uncertainty (eq. 3.4)"

    bars = figures["checkpoint_evaluation"]
    assert len(bars.bars) == 4 and len(bars.axes.patches) == 4  # 2 checkpoints x 2 agents
    assert [t.get_text() for t in bars.axes.get_xticklabels()] == [str(s) for s in CHECKPOINTS]
    assert bars.axes.get_xlabel() == "checkpoint (training environment steps)"
    for bar in bars.bars:
        per_seed = [np.mean([evaluation_return(bar.label, seed, int(bar.group), "default", e) for e in range(2)])
                    for seed in SEEDS[bar.label]]
        assert bar.mean == pytest.approx(np.mean(per_seed)) and bar.std == pytest.approx(np.std(per_seed))
    heights = sorted(p.get_height() for p in bars.axes.patches)
    assert heights == pytest.approx(sorted(b.mean for b in bars.bars))
    assert not bars.axes.texts  # every bar is over all seeds of its agent

    transfer = figures["transfer"]
    assert len(transfer.axes.patches) == 4  # variants v2, v4 x 2 agents
    assert [t.get_text() for t in transfer.axes.get_xticklabels()] == ["v2", "v4"]
    v2_pets = next(b for b in transfer.bars if b.group == "v2" and b.label == "pets")
    expected = np.mean([np.mean([evaluation_return("pets", s, 1400, "v2", e) for e in range(2)]) for s in SEEDS["pets"]])
    assert v2_pets.mean == pytest.approx(expected)  # the last checkpoint's, not the one at 600


def test_figures_without_their_files_are_left_out(tmp_path):
    root = make_run_root(tmp_path / "runs", evaluation=False, uncertainty=False)
    kinds = {f.kind for f in make_figures(discover_runs(root), "train", None)}
    assert kinds == {"training_return", "epsilon"}


def test_plot_command_writes_png_and_pdf(run_root, tmp_path, capsys):
    out = tmp_path / "figures"
    assert main(["plot", str(run_root), "--out", str(out), "--x", "total", "--quiet"]) == 0
    names = sorted(p.name for p in out.iterdir() if p.name != ".mbexplore-figures")
    kinds = ["checkpoint_evaluation", "epsilon", "model_uncertainty", "training_return", "transfer"]
    assert names == sorted(f"cartpole_{k}.{ext}" for k in kinds for ext in ("png", "pdf"))
    assert (out / "cartpole_training_return.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "cartpole_training_return.pdf").read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["plot", "{missing}", "--out", "{out}"], "does not exist"),
        (["plot", "{root}", "--out", "{out}", "--reference-dir", "{missing}"], "reference dir"),
        (["plot", "{empty}", "--out", "{out}"], "no run directories under"),
        (["plot", "{root}", "--out", "{out}", "--smooth", "inf"], "--smooth must be a number >= 0 (got inf)"),
        (["plot", "{root}", "--out", "{out}", "--smooth", "nan"], "--smooth must be a number >= 0 (got nan)"),
        (["plot", "{root}", "--out", "{afile}/figs"], "is a file, not a folder"),
        (["report", "{root}", "--out", "{afile}/r.html"], "is a file, not a folder"),
        (["plot", "{root}", "--out", "{afile}"], "is a file; give a folder for the figures"),
        (["report", "{root}", "--out", "{empty}"], "is a folder; give a file name such as report.html"),
    ],
)
def test_plot_bad_input_is_one_line_and_writes_nothing(run_root, tmp_path, capsys, args, fragment):
    (tmp_path / "empty").mkdir()
    (tmp_path / "afile").write_text("x")
    values = {"missing": str(tmp_path / "nope"), "out": str(tmp_path / "figs"), "root": str(run_root),
              "empty": str(tmp_path / "empty"), "afile": str(tmp_path / "afile")}
    assert main([a.format(**values) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not (tmp_path / "figs").exists() and (tmp_path / "afile").read_text() == "x"


@pytest.mark.parametrize("command", ["plot", "report"])
@pytest.mark.parametrize("broken", ["lfs_pointer_results", "cut_short_npz"])
def test_a_broken_thesis_reference_file_is_one_line_naming_it(run_root, tmp_path, capsys, command, broken):
    """A reference copy with a git-lfs pointer for a results.csv, or an uncertainty log cut short:
    one line naming the file and --no-reference, exit 2, nothing written."""
    import shutil

    copy = tmp_path / "reference"
    shutil.copytree(packaged_reference_dir(), copy)
    if broken == "lfs_pointer_results":
        bad = copy / "cartpole" / "pets" / "seed_1" / "results.csv"
        bad.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:0123\nsize 812\n")
    else:
        bad = copy / "cartpole" / "random_uncertainty" / "seed_0" / "uncertainty_log.npz"
        bad.write_bytes(bad.read_bytes()[:40])
    out = tmp_path / ("figs" if command == "plot" else "report.html")
    assert main([command, str(run_root), "--out", str(out), "--reference-dir", str(copy), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot read the thesis reference file {bad}" in err[0] and "--no-reference" in err[0], err
    assert not out.exists() or (command == "plot" and not any(out.glob("*.png")))


def test_a_nan_in_the_thesis_uncertainty_log_leaves_the_rest_of_its_epsilon_curve(tmp_path):
    """eq. 3.2 on the logged values with a running maximum that skips a NaN (fmax): only that
    training's eps is missing."""
    import shutil

    copy = tmp_path / "reference"
    shutil.copytree(packaged_reference_dir(), copy)
    path = copy / "cartpole" / "random_uncertainty" / "seed_0" / "uncertainty_log.npz"
    with np.load(path) as data:
        arrays = dict(data)
    clean = ReferenceRuns(copy).epsilon("cartpole", "explore-random")[0][1]
    arrays["ext"] = np.asarray(arrays["ext"], dtype=float)
    arrays["ext"][3] = np.nan
    np.savez(path, **arrays)
    eps = ReferenceRuns(copy).epsilon("cartpole", "explore-random")[0][1]
    assert np.isnan(eps[3]) and np.isfinite(np.delete(eps, 3)).all()
    np.testing.assert_array_equal(np.delete(eps, 3)[:3], clean[:3])


def test_a_root_holding_one_run_twice_is_refused_rather_than_averaged_as_two_seeds(run_root, tmp_path, capsys):
    import shutil

    outer = tmp_path / "outer"
    shutil.copytree(run_root, outer / "first")
    shutil.copytree(run_root, outer / "second")
    assert main(["plot", str(outer), "--out", str(tmp_path / "figs")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds two runs of cartpole/explore-random/seed_0" in err[0], err
    assert not (tmp_path / "figs").exists()


def test_a_folder_with_results_but_no_config_is_named_in_a_warning(run_root, capsys):
    (run_root / "cartpole" / "pets" / "seed_0" / "config.yaml").unlink()
    runs = discover_runs(run_root)
    assert len(runs) == sum(len(s) for s in SEEDS.values()) - 1
    assert "seed_0: results.csv but no config.yaml" in capsys.readouterr().err


def test_transfer_bars_compare_seeds_at_one_checkpoint(run_root):
    # One pets seed evaluated v2 again at a later checkpoint: the others lack it, so the bar stays at
    # the latest checkpoint every seed has instead of mixing checkpoints.
    seed = SEEDS["pets"][0]
    with open(run_root / "cartpole" / "pets" / f"seed_{seed}" / "evaluation.csv", "a") as handle:
        handle.write("2000,v2,0,-999.0,7\n")
    transfer = figures_by_kind(make_figures(discover_runs(run_root), "train", None))["transfer"]
    v2_pets = next(b for b in transfer.bars if b.group == "v2" and b.label == "pets")
    expected = np.mean([np.mean([evaluation_return("pets", s, 1400, "v2", e) for e in range(2)]) for s in SEEDS["pets"]])
    assert v2_pets.mean == pytest.approx(expected) and v2_pets.num_seeds == len(SEEDS["pets"])
    assert "(checkpoint 1,400)" in transfer.figure.axes[0].get_title()


def test_transfer_bars_at_different_checkpoints_say_which(run_root):
    """Every explore-random seed evaluated v2 at a later checkpoint than pets's latest: each bar
    stands at its own latest common checkpoint, and the figure says which, bar by bar."""
    for seed in SEEDS["explore-random"]:
        with open(run_root / "cartpole" / "explore-random" / f"seed_{seed}" / "evaluation.csv", "a") as handle:
            handle.write("2000,v2,0,-5.0,7\n")
    transfer = figures_by_kind(make_figures(discover_runs(run_root), "train", None))["transfer"]
    assert "(checkpoints differ, see below)" in transfer.figure.axes[0].get_title()
    [warning] = transfer.warnings
    assert "explore-random on v2 at 2,000" in warning and "pets on v2 at 1,400" in warning
    v2 = next(b for b in transfer.bars if b.group == "v2" and b.label == "explore-random")
    assert v2.mean == -5.0


def test_plot_rejects_an_unknown_axis(run_root, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["plot", str(run_root), "--out", str(tmp_path / "figs"), "--x", "wall"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice: 'wall'" in err[0] and "train" in err[0]


def test_plot_commands_default_smoothing_is_the_librarys():
    """The CLI states its default without importing matplotlib; it must be plots.DEFAULT_SMOOTHING."""
    from mbexplore.analysis.plots import DEFAULT_SMOOTHING
    from mbexplore.cli import build_parser

    args = build_parser().parse_args(["plot", "root", "--out", "figs"])
    assert args.smooth == DEFAULT_SMOOTHING


def test_a_checkpoint_evaluated_for_some_seeds_only_is_labelled_so(run_root):
    """A bar over fewer seeds than its agent has runs says how many, e.g. an old evaluation of one seed."""
    seed = SEEDS["pets"][0]
    evaluation = run_root / "cartpole" / "pets" / f"seed_{seed}" / "evaluation.csv"
    with open(evaluation, "a") as handle:
        handle.write("2000,default,0,123.0,7\n")
    figures = figures_by_kind(make_figures(discover_runs(run_root), "train", None))
    bars = figures["checkpoint_evaluation"]
    lone = [b for b in bars.bars if b.group == "2000"]
    assert [(b.label, b.num_seeds, b.mean) for b in lone] == [("pets", 1, 123.0)]
    assert [t.get_text() for t in bars.axes.texts] == [f"1 of {len(SEEDS['pets'])} seeds"]


def test_a_reward_variants_figures_have_file_names_without_a_colon(run_root):
    by_agent = group_runs(discover_runs(run_root))["cartpole"]
    result = plot_training_return("halfcheetah:velocity_2", by_agent, "train", None, smoothing=0.0)
    assert result.name == "halfcheetah-velocity_2_training_return"
    assert "halfcheetah:velocity_2" in result.axes.get_title()  # people still read the task's own name


def test_a_new_plot_removes_the_figures_an_earlier_plot_wrote_and_it_did_not(run_root, tmp_path, capsys):
    """Plotting into the same folder again after the runs lost their evaluations and uncertainty
    scores leaves only the current figures, not the earlier plot's as if current; files the plot
    did not write stay."""
    out = tmp_path / "figures"
    assert main(["plot", str(run_root), "--out", str(out), "--quiet"]) == 0
    (out / "notes.png").write_bytes(b"the user's own")
    (out / "cartpole_epsilon_old.png").write_bytes(b"a look-alike the plot never wrote")
    smaller = make_run_root(tmp_path / "runs2", evaluation=False, uncertainty=False)
    assert main(["plot", str(smaller), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    figures = sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".pdf"))
    assert figures == sorted(["notes.png", "cartpole_epsilon_old.png"]
                             + [f"cartpole_{k}.{ext}" for k in ("epsilon", "training_return") for ext in ("png", "pdf")])
    assert "removed" in said and "cartpole_transfer.pdf" in said


def test_uncertainty_scored_on_different_datasets_is_flagged(run_root, tmp_path, capsys):
    """Model-uncertainty curves of runs scored on different random-policy datasets do not compare:
    the figure says so in its title and as a warning (stderr for plot, the caption in the report);
    runs scored on one dataset carry no warning."""
    from mbexplore.analysis.report import build_report

    figure = figures_by_kind(make_figures(discover_runs(run_root), "train", None))["model_uncertainty"]
    assert figure.warnings == [] and "not comparable" not in figure.axes.get_title()
    one = sorted(run_root.glob("cartpole/*/seed_*/checkpoint_uncertainty.csv"))[0]
    one.write_text(one.read_text().replace("synthetic.npz", "elsewhere/other.npz"))
    figure = figures_by_kind(make_figures(discover_runs(run_root), "train", None))["model_uncertainty"]
    assert len(figure.warnings) == 1 and "elsewhere/other.npz" in figure.warnings[0]
    assert "2 different datasets: not comparable" in figure.axes.get_title()
    assert main(["plot", str(run_root), "--out", str(tmp_path / "figs"), "--quiet"]) == 0
    assert "warning: cartpole_model_uncertainty: the runs were scored on 2 different" in capsys.readouterr().err
    report = build_report(discover_runs(run_root), root=run_root, command="mbexplore report", reference=None)
    assert "<strong>warning:</strong> the runs were scored on 2 different" in report.html


def test_a_plot_failing_midway_leaves_its_figures_listed_for_the_next(run_root, tmp_path, monkeypatch, capsys):
    """A plot that fails after writing some figures (a full disk) has listed them first, so the
    next plot into that folder still removes those it does not make."""
    from mbexplore.analysis.plots import PlotResult

    out = tmp_path / "figures"
    save = PlotResult.save

    def save_then_fail(self, out_dir):
        if self.kind == "transfer":
            raise OSError(28, "No space left on device")
        return save(self, out_dir)

    monkeypatch.setattr(PlotResult, "save", save_then_fail)
    assert main(["plot", str(run_root), "--out", str(out), "--quiet"]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert (out / "cartpole_checkpoint_evaluation.png").exists()
    monkeypatch.setattr(PlotResult, "save", save)
    smaller = make_run_root(tmp_path / "runs2", evaluation=False, uncertainty=False)
    assert main(["plot", str(smaller), "--out", str(out), "--quiet"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == ["cartpole_epsilon.png", "cartpole_training_return.png"]
