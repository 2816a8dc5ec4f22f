"""`mbexplore evaluate` and `mbexplore uncertainty` on a real tiny cart-pole run."""

from __future__ import annotations

import csv
import dataclasses
import shutil
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from mbexplore.analysis.evaluate import (
    already_evaluated,
    episode_seeds,
    load_checkpoint_model,
    merge_evaluation_rows,
    record_evaluation_rows,
    run_episodes,
)
from mbexplore.analysis.runs import CHECKPOINT_UNCERTAINTY_COLUMNS, EVALUATION_COLUMNS, AnalysisError, read_csv, write_csv
from mbexplore.cli import main
from mbexplore.config import load_run_config
from mbexplore.runner.build import build_model, seeded_generator
from mbexplore.runner.run_dir import exclusive_file_lock
from mbexplore.tasks import get_task
from mbexplore.tasks.cartpole import cartpole_reward

FAST_PLANNER = ["planner.population_size=20", "planner.num_iterations=1", "planner.horizon=5"]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A 260-step PETS run with model checkpoints at 200 and 260 (in <root>/cartpole/pets/seed_0)."""
    from conftest import run_cli

    root = tmp_path_factory.mktemp("evaluate") / "runs"
    run = root / "cartpole" / "pets" / "seed_0"
    result = run_cli("train", "cartpole", "--preset", "tiny", "--steps", "260", "--quiet", "--threads", "1", "--out", str(run),
                     "train.freq_model_checkpoint=100", "planner.population_size=30", "planner.num_particles=5")
    assert result.returncode == 0, result.stderr
    return run


@pytest.fixture
def checkpointed_run(tmp_path):
    """A run directory with a config and (empty) model checkpoints at 200 and 260: enough for
    everything an evaluation checks before it loads a model."""
    from mbexplore.config import load_config

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_text(load_config("cartpole", "pets", preset="tiny").to_yaml())
    for step in (200, 260):
        (run / "checkpoints" / f"model_{step:08d}.pt").write_bytes(b"")
    return run


def read_rows(path):
    with open(path) as handle:
        reader = csv.DictReader(handle)
        return reader.fieldnames, list(reader)


@pytest.mark.slow
def test_evaluate_writes_reproducible_rows_per_checkpoint(trained_run, capsys):
    args = ["evaluate", str(trained_run), "--checkpoint", "all", "--episodes", "1", "--quiet", *FAST_PLANNER]
    assert main(args) == 0
    columns, rows = read_rows(trained_run / "evaluation.csv")
    assert tuple(columns) == EVALUATION_COLUMNS
    assert [(r["checkpoint"], r["task_variant"], r["episode"]) for r in rows] == [("200", "default", "0"), ("260", "default", "0")]
    assert all(int(r["eval_seed"]) == episode_seeds(0, 0)[0] for r in rows)  # the same start for every checkpoint
    assert all(1 <= float(r["return"]) <= 200 for r in rows)

    # Again, final checkpoint only: the same number, and its rows replaced rather than added.
    assert main(["evaluate", str(trained_run), "--episodes", "1", "--quiet", *FAST_PLANNER]) == 0
    _, again = read_rows(trained_run / "evaluation.csv")
    assert again == rows


def test_already_evaluated_needs_the_requested_episodes_of_the_seed():
    def rows(checkpoint, variant, episodes, seed):
        return [{"checkpoint": str(checkpoint), "task_variant": variant, "episode": str(e), "return": "1.0",
                 "eval_seed": str(episode_seeds(seed, e)[0])} for e in episodes]

    table = (rows(200, "default", [0, 1], 0) + rows(400, "default", [0], 0) + rows(600, "default", [0, 1], 7)
             + rows(800, "velocity_2", [0, 1], 0) + rows(800, "default", [0, 1, 2], 0))
    # 400 holds only episode 0; 600 is of another seed; 800's three episodes include the two asked for.
    assert already_evaluated(table, episodes=2, seed=0) == {(200, "default"), (800, "velocity_2"), (800, "default")}
    assert already_evaluated(table, episodes=2, seed=7) == {(600, "default")}
    assert already_evaluated(table, episodes=3, seed=0) == {(800, "default")}
    assert already_evaluated(table, episodes=1, seed=0) == {(200, "default"), (400, "default"), (800, "velocity_2"),
                                                             (800, "default")}
    assert already_evaluated([], episodes=1, seed=0) == set()


@pytest.mark.slow
def test_two_evaluations_of_one_run_at_the_same_moment_keep_both_their_rows(tmp_path, monkeypatch):
    import mbexplore.analysis.evaluate as evaluate_module

    path = tmp_path / "evaluation.csv"

    def rows(checkpoint, variant):
        return [{"checkpoint": checkpoint, "task_variant": variant, "episode": 0, "return": 1.5, "eval_seed": 7}]

    record_evaluation_rows(path, rows(100, "default"))
    # The writer says when it asks for the lock, so that "still waiting" below means blocked
    # on the lock, not merely slow to start (a slow start alone could pass without any lock).
    asking = threading.Event()

    def announced_lock(lock_path):
        asking.set()
        return exclusive_file_lock(lock_path)

    monkeypatch.setattr(evaluate_module, "exclusive_file_lock", announced_lock)
    # Another evaluation is between its read and its write of evaluation.csv ...
    with exclusive_file_lock(tmp_path / ".evaluation.lock"):
        other_rows = read_csv(path, EVALUATION_COLUMNS)
        writer = threading.Thread(target=record_evaluation_rows, args=(path, rows(200, "default")))
        writer.start()
        assert asking.wait(timeout=30), "record_evaluation_rows never asked for the evaluation lock"
        writer.join(timeout=0.5)
        assert writer.is_alive()  # ... so this one waits for it instead of merging into the old file
        write_csv(path, EVALUATION_COLUMNS, merge_evaluation_rows(other_rows, rows(100, "backwards")))
    writer.join(timeout=10)
    assert not writer.is_alive()
    kept = {(int(r["checkpoint"]), r["task_variant"]) for r in read_csv(path, EVALUATION_COLUMNS)}
    assert kept == {(100, "default"), (100, "backwards"), (200, "default")}


def test_skip_done_continues_an_evaluation_without_redoing_it(trained_run, capsys):
    run = trained_run.parent / "seed_skip"
    shutil.copytree(trained_run, run)
    (run / "evaluation.csv").unlink(missing_ok=True)
    assert main(["evaluate", str(run), "--checkpoint", "200", "--episodes", "1", "--quiet", *FAST_PLANNER]) == 0
    # Mark the stored return: a pair that is skipped keeps it, a recomputed one loses it.
    columns, rows = read_rows(run / "evaluation.csv")
    first = dict(rows[0])
    rows[0]["return"] = "-12345.0"
    with open(run / "evaluation.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)

    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--skip-done", *FAST_PLANNER]) == 0
    out = capsys.readouterr().out
    assert "checkpoint 200 default: already in evaluation.csv, skipped" in out
    _, after = read_rows(run / "evaluation.csv")
    assert [(r["checkpoint"], r["return"]) for r in after][0] == ("200", "-12345.0")
    assert [r["checkpoint"] for r in after] == ["200", "260"]

    # Two episodes were never stored for 200: --skip-done recomputes it, to the first run's number.
    assert main(["evaluate", str(run), "--checkpoint", "200", "--episodes", "2", "--skip-done", "--quiet",
                 *FAST_PLANNER]) == 0
    _, again = read_rows(run / "evaluation.csv")
    at_200 = [r for r in again if r["checkpoint"] == "200"]
    assert [r["episode"] for r in at_200] == ["0", "1"]
    assert at_200[0]["return"] == first["return"]
    # Asking for fewer episodes than stored skips the pair and keeps all of them.
    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--skip-done", "--quiet",
                 *FAST_PLANNER]) == 0
    _, kept = read_rows(run / "evaluation.csv")
    assert kept == again


@pytest.mark.slow
def test_a_variant_without_its_own_environment_is_scored_with_its_torch_reward(trained_run):
    """Power-of-two scaling changes no CEM ranking, so the same episode is planned: its return doubles."""
    config = load_run_config(trained_run / "config.yaml")
    config.planner.population_size, config.planner.num_iterations, config.planner.horizon = 20, 1, 5
    base = get_task("cartpole", config.train.trial_length)
    double = lambda a, s: 2.0 * cartpole_reward(a, s)  # noqa: E731
    task = dataclasses.replace(base, reward_variants={"same": cartpole_reward, "double": double})
    # The checkpoint after the first training: a weak model, short episodes, a quick test.
    model = load_checkpoint_model(config, task, trained_run / "checkpoints" / "model_00000200.pt", torch.device("cpu"))
    default = run_episodes(config, task, model, "default", 1, seed=3)[0]
    same = run_episodes(config, task, model, "same", 1, seed=3)[0]
    doubled = run_episodes(config, task, model, "double", 1, seed=3)[0]
    # The torch reward on real transitions is the env's, except on the step the pole falls
    # (the env pays 1 there, cartpole_reward 0: the thesis's code does the same).
    fell = default.length < config.train.trial_length
    assert same.episode_return == default.episode_return - fell and same.length == default.length
    assert doubled.episode_return == 2 * same.episode_return and doubled.length == default.length

    # A task with an environment for the variant is paid by that environment.
    with_env = dataclasses.replace(
        task, make_variant_env=lambda variant: gym.wrappers.TransformReward(base.make_env(), lambda r: 3.0 * r))
    tripled = run_episodes(config, with_env, model, "double", 1, seed=3)[0]
    assert tripled.episode_return == 3 * default.episode_return


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--checkpoint", "999"], "no checkpoint at step 999 (allowed: 200, 260, all, final)"),
        (["--checkpoint", "last"], "is not a step, 'all' or 'final'"),
        (["--task", "backwards"], "unknown task variant 'backwards' for cartpole (allowed: default, all)"),
        (["dynamics.hidden_size=3"], "cannot apply to a checkpoint evaluation"),
        (["planner.horizon=0"], "planner.horizon"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--seed", "-2"], "--seed must be >= 0 (got -2)"),
    ],
)
def test_evaluate_bad_input_is_one_line_and_writes_nothing(checkpointed_run, capsys, extra, fragment):
    run = checkpointed_run
    assert main(["evaluate", str(run), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not (run / "evaluation.csv").exists()


def test_evaluate_a_folder_that_is_no_run(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a run directory" in err[0]


@pytest.mark.slow
def test_uncertainty_scores_every_checkpoint_on_one_shared_dataset(trained_run, tmp_path, capsys):
    root = trained_run.parents[2]
    other = root / "cartpole" / "explore-random" / "seed_0"  # a second run of the task (a copy will do)
    if not other.exists():
        shutil.copytree(trained_run, other)
    assert main(["uncertainty", str(trained_run), "--quiet"]) == 0
    data_file = root / "_uncertainty_data" / "cartpole.npz"
    assert data_file.is_file()
    first_mtime = data_file.stat().st_mtime_ns
    columns, rows = read_rows(trained_run / "checkpoint_uncertainty.csv")
    assert tuple(columns) == CHECKPOINT_UNCERTAINTY_COLUMNS
    assert [r["checkpoint"] for r in rows] == ["200", "260"]

    # Independently: eq. 3.4 = the mean eq. 3.1 disagreement of the checkpoint's model on the dataset.
    config = load_run_config(trained_run / "config.yaml")
    task = get_task("cartpole", config.train.trial_length)
    with np.load(data_file) as data:
        obs, action = torch.as_tensor(data["obs"]), torch.as_tensor(data["action"])
    # Ten trials of trial_length steps (the env reset inside a trial), not ten ~25-step episodes.
    assert int(rows[0]["dataset_size"]) == len(obs) == 10 * config.train.trial_length
    for row in rows:
        model = build_model(config, task, torch.device("cpu"), seeded_generator(np.random.SeedSequence(1), torch.device("cpu")))
        model.load_state_dict(torch.load(trained_run / "checkpoints" / f"model_{int(row['checkpoint']):08d}.pt")["model"])
        with torch.no_grad():
            members = model.predict_all_members(obs, action)[0]  # (B, N, O)
        expected = members.var(dim=0, unbiased=True).mean(dim=-1).double().mean()
        assert float(row["model_uncertainty"]) == pytest.approx(float(expected), rel=1e-6)
    assert float(rows[1]["model_uncertainty"]) != float(rows[0]["model_uncertainty"])

    # A later call, on both runs: the same dataset is reused, so the same model scores the same.
    assert main(["uncertainty", str(trained_run), str(other), "--quiet"]) == 0
    assert data_file.stat().st_mtime_ns == first_mtime
    _, rows_other = read_rows(other / "checkpoint_uncertainty.csv")
    assert rows_other == rows
    # The saved dataset's own values are accepted; others are refused, nothing rewritten.
    assert main(["uncertainty", str(trained_run), "--trajectories", "10", "--data-seed", "0", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["uncertainty", str(trained_run), "--trajectories", "20", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "was collected with --trajectories 10 (asked: --trajectories 20)" in err[0]
    assert data_file.stat().st_mtime_ns == first_mtime


@pytest.mark.parametrize("extra, fragment", [
    ([], "is not a run directory"),
    (["--data-seed", "-1"], "--data-seed must be >= 0 (got -1)"),
    (["--trajectories", "0"], "--trajectories must be >= 1 (got 0)"),
    (["--d-unc-of", "elsewhere", "--trajectories", "5"], "use one or the other"),
])
def test_uncertainty_bad_input(tmp_path, capsys, extra, fragment):
    assert main(["uncertainty", str(tmp_path / "none"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0]
    assert list(tmp_path.iterdir()) == []  # no run folder, no _uncertainty_data beside it


@pytest.fixture(scope="module")
def explore_run(trained_run):
    """A 260-step explore-random run beside ``trained_run``; its D_unc was collected at the first training."""
    from conftest import run_cli

    run = trained_run.parents[1] / "explore-random" / "seed_1"
    result = run_cli("train", "cartpole", "--agent", "explore-random", "--seed", "1", "--preset", "tiny", "--steps", "260",
                     "--quiet", "--threads", "1", "--out", str(run), "train.freq_model_checkpoint=100",
                     "planner.population_size=30", "planner.num_particles=5")
    assert result.returncode == 0, result.stderr
    return run


def test_extending_a_resumed_exploration_run_extends_its_d_unc_interval_cap(explore_run, tmp_path):
    """A resume with a larger --steps loads the saved D_unc schedule but caps its adaptive
    interval at the new num_steps / 10 (counted after the random trial), not the old one."""
    import shutil

    from mbexplore.runner.api import resume_run

    copy = tmp_path / "run"
    shutil.copytree(explore_run, copy)
    resumed = resume_run(copy)
    random_steps = resumed.config.train.random_steps  # the cap counts the steps after the random trial
    assert resumed.sampling.num_steps == 260 - random_steps
    resumed.close()
    saved = torch.load(copy / "checkpoints" / "state.pt", weights_only=False)["exploration"]["sampling"]
    run = resume_run(copy, num_steps=5000)
    assert run.env_step == 260 and run.sampling.num_steps == 5000 - random_steps
    assert run.sampling.last_collection_step == saved["last_collection_step"] is not None
    run.sampling.collected(run.env_step, epsilon=0.01)  # trial / 0.01 is far beyond the cap
    assert run.sampling.frequency == (5000 - random_steps) // 10
    run.close()


@pytest.mark.slow
def test_uncertainty_on_an_exploration_runs_d_unc(trained_run, explore_run, tmp_path):
    """PETS's checkpoints scored on the D_unc the exploration run measured itself on (issue 3)."""
    data_dir = tmp_path / "data"
    assert main(["uncertainty", str(trained_run), str(explore_run), "--d-unc-of", str(explore_run),
                 "--data-dir", str(data_dir), "--quiet"]) == 0
    state = torch.load(explore_run / "checkpoints" / "state.pt", weights_only=False)
    d_unc = state["exploration"]["d_unc"]
    (saved,) = data_dir.glob("d_unc_cartpole_explore-random_seed_1_step_260.npz")
    with np.load(saved) as data:
        np.testing.assert_array_equal(data["obs"], d_unc["obs"])
    obs, action = torch.as_tensor(d_unc["obs"]), torch.as_tensor(d_unc["action"])
    for run in (trained_run, explore_run):
        columns, rows = read_rows(run / "checkpoint_uncertainty_d_unc_explore-random_seed_1.csv")
        assert tuple(columns) == CHECKPOINT_UNCERTAINTY_COLUMNS
        assert [r["checkpoint"] for r in rows] == ["200", "260"]
        config = load_run_config(run / "config.yaml")
        for row in rows:
            model = load_checkpoint_model(config, get_task("cartpole", config.train.trial_length),
                                          run / "checkpoints" / f"model_{int(row['checkpoint']):08d}.pt", torch.device("cpu"))
            with torch.no_grad():
                members = model.predict_all_members(obs, action)[0]
            expected = members.var(dim=0, unbiased=True).mean(dim=-1).double().mean()
            assert float(row["model_uncertainty"]) == pytest.approx(float(expected), rel=1e-6)
            assert int(row["dataset_size"]) == len(obs)
    # The exploration run's own last eq. 3.4 value was computed by its final model on this D_unc.
    with open(explore_run / "uncertainty.csv") as f:
        last = list(csv.DictReader(f))[-1]
    _, own = read_rows(explore_run / "checkpoint_uncertainty_d_unc_explore-random_seed_1.csv")
    assert float(own[-1]["model_uncertainty"]) == pytest.approx(float(last["model_uncertainty"]), rel=1e-5)


def test_d_unc_of_a_pets_run_is_one_clear_error(trained_run, tmp_path, capsys):
    data_dir = tmp_path / "data"
    assert main(["uncertainty", str(trained_run), "--d-unc-of", str(trained_run), "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no D_unc" in err[0], err
    assert not data_dir.exists()


def test_d_unc_of_a_run_whose_state_is_cut_short_is_one_line(trained_run, tmp_path, capsys):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    state = copy / "checkpoints" / "state.pt"
    state.write_bytes(state.read_bytes()[:1000])
    data_dir = tmp_path / "data"
    assert main(["uncertainty", str(trained_run), "--d-unc-of", str(copy), "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot read {state}" in err[0], err
    assert not data_dir.exists()


def test_random_policy_data_is_trials_of_trial_length_steps_with_resets_inside():
    from mbexplore.analysis.uncertainty import collect_random_dataset

    task = get_task("cartpole", 200)
    data = collect_random_dataset(task, trials=3, trial_length=200, seed=5)
    assert data["obs"].shape == (600, 4) and data["action"].shape == (600, 1) and data["next_obs"].shape == (600, 4)
    # Random cart-pole episodes end after a few dozen steps: many resets inside the three trials,
    # seen as rows whose obs does not continue the previous row's next_obs.
    resets = int((np.abs(data["obs"][1:] - data["next_obs"][:-1]).max(axis=1) > 0).sum())
    assert resets > 3
    again = collect_random_dataset(task, trials=3, trial_length=200, seed=5)
    for key in data:
        np.testing.assert_array_equal(data[key], again[key])
    other = collect_random_dataset(task, trials=3, trial_length=200, seed=6)
    assert not np.array_equal(data["obs"], other["obs"])


def _written_files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def test_uncertainty_refuses_a_dataset_collected_as_episodes_and_writes_nothing(trained_run, tmp_path, capsys):
    run = tmp_path / "runs" / "cartpole" / "pets" / "seed_0"
    shutil.copytree(trained_run, run)
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    old = data_dir / "cartpole.npz"
    np.savez(old, obs=np.zeros((5, 4), np.float32), action=np.zeros((5, 1), np.float32),
             next_obs=np.zeros((5, 4), np.float32), task=np.asarray("cartpole"), seed=np.asarray(0),
             trajectories=np.asarray(10))  # as mbexplore wrote them before trials
    before = _written_files(tmp_path)
    assert main(["uncertainty", str(run), "--data-dir", str(data_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "collected by an earlier mbexplore as whole episodes" in err[0], err
    assert _written_files(tmp_path) == before


def test_uncertainty_with_a_data_dir_that_is_a_file_is_one_clear_error(trained_run, tmp_path, capsys):
    run = tmp_path / "runs" / "cartpole" / "pets" / "seed_0"
    shutil.copytree(trained_run, run)
    (tmp_path / "data").write_text("not a folder")
    before = _written_files(tmp_path)
    assert main(["uncertainty", str(run), "--data-dir", str(tmp_path / "data")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0], err
    assert _written_files(tmp_path) == before


def test_a_checkpoint_that_does_not_load_is_one_clear_error_before_anything_is_written(
    trained_run, checkpointed_run, tmp_path, capsys
):
    # Two runs: the first loads, the second's checkpoints are empty files. Nothing is written for either.
    good = tmp_path / "runs" / "cartpole" / "pets" / "seed_0"
    shutil.copytree(trained_run, good)
    bad = tmp_path / "runs" / "cartpole" / "pets" / "seed_1"
    shutil.copytree(checkpointed_run, bad)
    before = _written_files(tmp_path)
    assert main(["uncertainty", str(good), str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mbexplore: error: cannot load the model checkpoint "), err
    assert "model_00000200.pt" in err[0]
    assert _written_files(tmp_path) == before  # no dataset collected, no checkpoint_uncertainty.csv
    assert main(["evaluate", str(bad), "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load the model checkpoint" in err[0] and "model_00000260.pt" in err[0], err
    assert not (bad / "evaluation.csv").exists()


def test_evaluate_checks_every_checkpoint_before_any_episode(trained_run, tmp_path, capsys):
    """--checkpoint all where a later checkpoint is cut short, and a second run after a good
    one: the command fails on the broken file before any row of any run is written."""
    run = tmp_path / "runs" / "cartpole" / "pets" / "seed_0"
    shutil.copytree(trained_run, run)
    (run / "evaluation.csv").unlink(missing_ok=True)
    last = run / "checkpoints" / "model_00000260.pt"
    whole = last.read_bytes()
    last.write_bytes(whole[: len(whole) // 2])
    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load the model checkpoint" in err[0] and "model_00000260.pt" in err[0], err
    assert not (run / "evaluation.csv").exists()  # checkpoint 200 loads, but was not played either
    good = tmp_path / "runs" / "cartpole" / "pets" / "seed_1"
    shutil.copytree(trained_run, good)
    (good / "evaluation.csv").unlink(missing_ok=True)
    assert main(["evaluate", str(good), str(run), "--episodes", "1", "--quiet"]) == 2
    capsys.readouterr()
    assert not (good / "evaluation.csv").exists()


def test_skip_done_does_not_load_the_checkpoints_it_skips(trained_run, tmp_path, capsys):
    """A checkpoint evaluated already and cut short since: --skip-done leaves it alone (and
    succeeds); without it the command is refused before any episode, evaluation.csv as it was."""
    run = tmp_path / "runs" / "cartpole" / "pets" / "seed_0"
    shutil.copytree(trained_run, run)
    (run / "evaluation.csv").unlink(missing_ok=True)
    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--quiet", *FAST_PLANNER]) == 0
    evaluated = (run / "evaluation.csv").read_bytes()
    last = run / "checkpoints" / "model_00000260.pt"
    last.write_bytes(last.read_bytes()[:100])
    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--skip-done", "--quiet",
                 *FAST_PLANNER]) == 0
    assert main(["evaluate", str(run), "--checkpoint", "all", "--episodes", "1", "--quiet", *FAST_PLANNER]) == 2
    assert "model_00000260.pt" in capsys.readouterr().err
    assert (run / "evaluation.csv").read_bytes() == evaluated


def test_d_unc_of_an_exploration_run_saved_before_its_first_collection(trained_run, tmp_path, capsys):
    # An explore run's state before its first training holds no D_unc yet (a PETS run's state stands in).
    source = tmp_path / "runs" / "cartpole" / "explore-random" / "seed_0"
    shutil.copytree(trained_run, source)
    config = (source / "config.yaml").read_text()
    (source / "config.yaml").write_text(config.replace("agent: pets", "agent: explore-random", 1))
    assert main(["uncertainty", str(trained_run), "--d-unc-of", str(source), "--data-dir", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no D_unc yet" in err[0] and "continue it first" in err[0], err
    assert not (tmp_path / "d").exists()


def test_evaluation_overrides_may_set_the_device_but_not_inside_it():
    from mbexplore.analysis.evaluate import evaluation_config
    from mbexplore.analysis.runs import AnalysisError
    from mbexplore.config import load_config

    config = load_config("cartpole", "pets", preset="tiny")
    assert evaluation_config(config, ["device=cpu", "planner.horizon=4"], None).planner.horizon == 4
    with pytest.raises(AnalysisError, match=r"override 'device.x=1' cannot apply .*allowed: planner\.\* keys and device"):
        evaluation_config(config, ["device.x=1"], None)


def test_one_speed_has_one_variant_name():
    from mbexplore.analysis.evaluate import resolve_variants
    from mbexplore.config import load_config

    task = get_task("halfcheetah", 1000)
    assert resolve_variants(task, ["velocity_2", "velocity_2.0", "velocity_02", "default", "velocity_1e1"]) == [
        "velocity_2", "default", "velocity_10"]
    assert get_task("halfcheetah:velocity_4.0", 1000).name == "halfcheetah:velocity_4"
    assert load_config("halfcheetah:velocity_4.0", "pets", preset="tiny").task == "halfcheetah:velocity_4"
    assert load_config("halfcheetah:velocity_-1.50", "pets", preset="tiny").task == "halfcheetah:velocity_-1.5"


def _deny_writing(monkeypatch, folder):
    """os.access as for a folder this user may not write (tests may run as root, who may write anything)."""
    from mbexplore.analysis import commands

    real = commands.os.access
    monkeypatch.setattr(commands.os, "access", lambda path, mode: False if (
        Path(path) == Path(folder) and mode & commands.os.W_OK) else real(path, mode))


def test_evaluate_a_run_folder_that_is_not_writable_fails_before_any_episode(checkpointed_run, capsys, monkeypatch):
    _deny_writing(monkeypatch, checkpointed_run)
    assert main(["evaluate", str(checkpointed_run)]) == 2  # the empty checkpoints would not load: checked first
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"the folder {checkpointed_run} is not writable" in err[0], err


def test_uncertainty_with_a_data_dir_that_is_not_writable_fails_before_collecting(trained_run, tmp_path, capsys,
                                                                                   monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    _deny_writing(monkeypatch, data)
    assert main(["uncertainty", str(trained_run), "--data-dir", str(data)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--data-dir {data}: the folder {data} is not writable" in err[0], err
    assert list(data.iterdir()) == []


def test_a_run_folder_named_like_an_override_is_a_run_folder(checkpointed_run, tmp_path, capsys):
    ablation = tmp_path / "lr=1e-3"
    shutil.copytree(checkpointed_run, ablation)
    assert main(["evaluate", str(ablation), "--checkpoint", "999"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint at step 999" in err[0], err


@pytest.mark.parametrize(("problem", "fragment"), [
    ("cut_short", "remove it to collect anew"),
    ("episodes", "was collected by an earlier mbexplore as whole episodes"),
    ("other_task", "does not hold cartpole transitions (obs (17,), action (1,))"),
    ("other_trial_length", "was collected with trials of 150 steps, the runs have trial_length 200"),
    ("other_seed", "was collected with --data-seed 4 (asked: --data-seed 5)"),
    ("foreign", "lacks action, next_obs, seed, trajectories: not a dataset mbexplore saved"),
])
def test_a_saved_uncertainty_dataset_that_does_not_fit_is_one_line_naming_the_fix(tmp_path, problem, fragment):
    """The D_unc-like random dataset kept in --data-dir is checked against the runs it scores before
    any model is scored on it."""
    from mbexplore.analysis.uncertainty import DATASET_COLLECTION, _saved_dataset, _write_npz

    task = get_task("cartpole", 200)
    path = tmp_path / "cartpole.npz"
    arrays = {"obs": np.zeros((6, 4), np.float32), "action": np.zeros((6, 1), np.float32),
              "next_obs": np.zeros((6, 4), np.float32), "collection": np.array(DATASET_COLLECTION),
              "trial_length": np.array(200), "trajectories": np.array(3), "seed": np.array(4)}
    assert _saved_dataset(task, "cartpole", path, None, None, 200) is None  # none saved yet
    _write_npz(path, **arrays)
    assert len(_saved_dataset(task, "cartpole", path, 3, 4, 200).obs) == 6  # a fitting one is used
    if problem == "cut_short":
        path.write_bytes(path.read_bytes()[:50])
    elif problem == "episodes":
        _write_npz(path, **{k: v for k, v in arrays.items() if k != "collection"})
    elif problem == "other_task":
        _write_npz(path, **{**arrays, "obs": np.zeros((6, 17), np.float32)})
    elif problem == "foreign":
        _write_npz(path, obs=arrays["obs"])
    elif problem == "other_trial_length":
        _write_npz(path, **{**arrays, "trial_length": np.array(150)})
    with pytest.raises(AnalysisError) as info:
        _saved_dataset(task, "cartpole", path, None, 5 if problem == "other_seed" else None, 200)
    assert fragment in str(info.value) and "\n" not in str(info.value)
