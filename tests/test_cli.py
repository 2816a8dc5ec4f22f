"""The command line: bad input fails with one line and creates nothing; runs land in their folders."""

from __future__ import annotations

import csv
import json

import pytest
import torch

TINY = ["--preset", "tiny", "--quiet"]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["train", "cartpol"], "unknown task 'cartpol'"),
        (["train", "cartpole", "--agent", "ppo"], "unknown agent 'ppo'"),
        (["train", "cartpole", "planner.horizn=3"], "unknown key 'planner.horizn'"),
        (["train", "cartpole", "planner.horizon"], "malformed override 'planner.horizon'"),
        (["train", "cartpole", "--steps", "-5"], "train.num_steps: Input should be greater than or equal to 1"),
        (["train", "cartpole", "--seed", "x"], "invalid int value: 'x'"),
        (["train", "cartpole", "--device", "tpu"], "unknown device 'tpu' (allowed: auto, cpu, cuda, cuda:N)"),
        (["train", "cartpole", "device=gpu"], "unknown device 'gpu' (allowed: auto, cpu, cuda, cuda:N)"),
        (["train", "cartpole", "task=halfcheetah"], "'task=halfcheetah' cannot be an override: give the task as TASK"),
        (["train", "cartpole", "preset=tiny"], "'preset=tiny' cannot be an override: give the preset as --preset"),
        (["train", "cartpole", "agent=random"], "'agent=random' cannot be an override: give the agent as --agent"),
        (["train", "cartpole", "model_training.lr=.inf"], "model_training.lr: Input should be a finite number"),
        (["train", "cartpole", "dynamics.min_logvar=.nan"], "dynamics.min_logvar: Input should be a finite number"),
        (["train", "cartpole", "--bogus"], "unrecognized arguments: --bogus (see mbexplore train --help)"),
        (["train"], "missing TASK"),
        (["train", "cartpole", "--threads", "0"], "--threads must be >= 1"),
        (["train", "cartpole", "seed=true"], "seed: expected an integer, not a boolean"),
        (["train", "cartpole", "planner.precision=false"], "expected one of: fp32, bf16, fp16, not a boolean"),
        (["train", "cartpole", "--seed", "3", "seed=5"], "seed is set twice, as 'seed=3' and 'seed=5'; --seed N is seed=N"),
        (["train", "cartpole", "--steps", "9", "train.num_steps=20"],
         "train.num_steps is set twice, as 'train.num_steps=9' and 'train.num_steps=20'; --steps N is"),
        (["train", "cartpole", "--device", "cpu", "device=auto"], "device is set twice, as 'device=cpu' and 'device=auto'"),
        (["train", "cartpole", "planner.horizon=5", "planner.horizon=6"], "planner.horizon is set twice"),
        (["train", "--resume"], "run is not a run directory (no config.yaml)"),  # --resume --out DIR (added below)
        (["train", "cartpole", "planner.horizon=3", "--resume"], "overrides cannot be combined with --resume"),
        (["train", "cartpole", "--resume", "--agent", "explore-random"],  # with --out, which names the folder
         "TASK, --agent cannot be combined with --resume"),
        (["train", "cartpole", "--resume", "planner.horizon=3"],
         "overrides cannot be combined with --resume: a resumed run keeps its config.yaml ('planner.horizon=3' "
         "was read as --resume's RUN_DIR)"),
        (["train", "cartpole", "--config", "/nonexistent/mine.yaml"], "config file '/nonexistent/mine.yaml' does not exist"),
        (["train", "cartpole", "dynamics.min_logvar=1", "dynamics.max_logvar=0.5"],
         "min_logvar (1.0) must be smaller than max_logvar (0.5)"),
    ],
)
def test_bad_input_exits_nonzero_with_one_line_and_no_run_dir(cli, tmp_path, args, fragment):
    out = tmp_path / "run"
    result = cli(*args, "--out", str(out), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert fragment in lines[0]
    assert not out.exists() and not (tmp_path / "runs").exists()


def test_resume_takes_the_run_directory_from_its_argument_or_out(cli, tmp_path):
    bare = cli("train", "--resume", cwd=tmp_path)
    assert bare.returncode == 2
    assert bare.stderr.strip().splitlines() == [
        "mbexplore: error: --resume needs a run directory: mbexplore train --resume RUN_DIR"]
    run = tmp_path / "run"
    paused = cli("train", "cartpole", *TINY, "--steps", "210", "--until", "205", "--out", str(run), cwd=tmp_path)
    assert paused.returncode == 0, paused.stderr
    resumed = cli("train", "--resume", "--out", str(run), "--quiet", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    status = json.loads((run / "status.json").read_text())
    assert (status["status"], status["env_step"]) == ("finished", 210)


def test_misspelled_key_in_yaml_file(cli, tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("train:\n  num_step: 10\n")
    result = cli("train", "cartpole", "--config", str(path), cwd=tmp_path)
    assert result.returncode == 2
    assert "unknown key 'train.num_step'" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_a_binary_config_file_is_one_line_for_train_and_config(cli, tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"\x80\x02\xff\xfe not yaml")
    for command in ("train", "config"):
        result = cli(command, "cartpole", "--config", str(path), cwd=tmp_path)
        assert result.returncode == 2, result.stderr
        assert result.stderr.strip().splitlines() == [f"mbexplore: error: cannot read {path}: not a UTF-8 text (YAML) file"]
    assert not (tmp_path / "runs").exists()


def test_version_names_mbexplore_and_the_libraries_a_bug_report_needs(cli):
    import re
    from pathlib import Path

    import mbexplore

    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    declared = re.search(r'^version = "([^"]+)"$', pyproject, re.MULTILINE).group(1)  # tomllib: Python 3.11+
    result = cli("--version")
    assert result.returncode == 0, result.stderr
    line = result.stdout.strip()
    assert line.startswith(f"mbexplore {declared}, torch {torch.__version__.split('+')[0]}")
    from importlib.metadata import version

    # The test environment installs both (the [mujoco] extra), so their versions are named.
    assert mbexplore.__version__ == declared
    assert line.endswith(f", gymnasium {version('gymnasium')}, mujoco {version('mujoco')}"), line


def test_tasks_lists_tasks_and_presets(cli):
    result = cli("tasks")
    assert result.returncode == 0
    assert "cartpole" in result.stdout and "thesis" in result.stdout and "tiny" in result.stdout


def test_train_writes_the_run_directory_and_refuses_to_overwrite(cli, tmp_path):
    result = cli("train", "cartpole", "--seed", "1", "--steps", "260", *TINY, "train.freq_model_checkpoint=100", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    run = tmp_path / "runs" / "cartpole" / "pets" / "seed_1"
    for name in ("config.yaml", "results.csv", "model_train.csv", "uncertainty.csv", "status.json", "checkpoints/state.pt"):
        assert (run / name).exists(), name
    assert sorted(p.name for p in (run / "checkpoints").glob("model_*.pt")) == [
        "model_00000200.pt", "model_00000260.pt"]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    with open(run / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["env_step", "episode", "episode_reward", "episode_length", "wall_time",
                             "epsilon", "model_uncertainty", "uncertainty_env_steps", "total_env_steps"]
    assert all(float(r["epsilon"]) == 0.0 and r["total_env_steps"] == r["env_step"] for r in rows)  # PETS
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert "num_steps: 260" in (run / "config.yaml").read_text()
    # model trainings at 200 and 250 (every 50 steps after the 200-step random trial)
    with open(run / "model_train.csv") as f:
        assert [int(r["env_step"]) for r in csv.DictReader(f)] == [200, 250]

    again = cli("train", "cartpole", "--seed", "1", "--steps", "260", *TINY, cwd=tmp_path)
    assert again.returncode == 2 and "already holds a finished run" in again.stderr
    assert "--overwrite" in again.stderr
    resumed = cli("train", "--resume", str(run), cwd=tmp_path)
    assert resumed.returncode == 0 and "already finished" in resumed.stdout
    replaced = cli("train", "cartpole", "--seed", "1", "--steps", "210", *TINY, "--overwrite", cwd=tmp_path)
    assert replaced.returncode == 0, replaced.stderr
    assert "num_steps: 210" in (run / "config.yaml").read_text()
    for log in ("results.csv", "model_train.csv", "uncertainty.csv"):
        assert b"\r" not in (run / log).read_bytes(), log  # one line ending throughout


def test_overwrite_never_deletes_what_is_not_a_run(cli, tmp_path):
    """--overwrite replaces run directories only: a folder of other files, or a file, is refused
    with one line and left as it was."""
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "thesis.tex").write_text("keep me")
    refused = cli("train", "cartpole", *TINY, "--out", str(folder), "--overwrite", cwd=tmp_path)
    assert refused.returncode == 2 and "holds files that are not a run" in refused.stderr
    assert "Traceback" not in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
    assert (folder / "thesis.tex").read_text() == "keep me"
    a_file = tmp_path / "results.txt"
    a_file.write_text("keep me too")
    refused = cli("train", "cartpole", *TINY, "--out", str(a_file), cwd=tmp_path)
    assert refused.returncode == 2 and "is a file, not a directory" in refused.stderr
    assert a_file.read_text() == "keep me too"


def test_end_of_run_summary_counts_training_steps_and_every_interaction(cli, tmp_path):
    """The summary line gives both counts: training steps, and all interactions including D_unc."""
    import torch

    out = tmp_path / "run"
    result = cli("train", "cartpole", "--agent", "explore-random", "--preset", "tiny", "--steps", "260",
                 "--out", str(out), "planner.population_size=20", "planner.num_iterations=1", "planner.horizon=5")
    assert result.returncode == 0, result.stderr
    state = torch.load(out / "checkpoints" / "state.pt", weights_only=False)
    collected = state["exploration"]["uncertainty_env_steps"]
    assert collected > 0
    assert (f"260 training steps (200 of them the random trial) and {260 + collected} environment interactions "
            f"in all ({collected} collecting D_unc)") in result.stdout


def test_overrides_may_stand_before_the_task(capsys):
    """`mbexplore config planner.horizon=20 cartpole` reads cartpole as the task; a second task
    is one error line naming it."""
    from mbexplore.cli import main

    assert main(["config", "planner.horizon=20", "cartpole"]) == 0
    shown = capsys.readouterr().out
    assert "task: cartpole" in shown and "horizon: 20" in shown
    assert main(["config", "cartpole", "halfcheetah"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'halfcheetah'" in err[0]


def test_config_refuses_an_unknown_reward_variant_as_train_does(cli, tmp_path):
    result = cli("config", "cartpole:nosuch", cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown reward variant 'nosuch' for task cartpole" in lines[0], result.stderr


def test_config_shows_what_train_would_run_with_its_options(cli, tmp_path):
    result = cli("config", "cartpole", "--seed", "3", "--steps", "77", "--device", "cpu", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "seed: 3\n" in result.stdout and "num_steps: 77\n" in result.stdout and "device: cpu\n" in result.stdout


def test_an_out_that_cannot_be_created_is_one_line(cli, tmp_path):
    (tmp_path / "afile").write_text("x")
    for out, reason in [(tmp_path / "afile" / "run", "Not a directory"), (tmp_path / ("a" * 300), "File name too long")]:
        result = cli("train", "cartpole", *TINY, "--steps", "250", "--out", str(out), cwd=tmp_path)
        assert result.returncode == 2
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and f"cannot create the run directory {out}: {reason}" in lines[0], result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_resuming_a_run_of_a_users_own_task_from_the_command_line_names_the_python_call(cli, tmp_path):
    from mbexplore.config import ExperimentConfig

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(ExperimentConfig(task="point-goal").to_yaml())
    before = sorted(p.name for p in run.iterdir())
    result = cli("train", "--resume", str(run), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "trained the task 'point-goal'" in lines[0], result.stderr
    assert "mbexplore.resume_run(path, task=your_task)" in lines[0]
    assert sorted(p.name for p in run.iterdir() if p.name != ".lock") == before



def test_ctrl_c_while_a_run_is_being_set_up_says_how_to_go_on(tmp_path, monkeypatch, capsys):
    """Ctrl-C while the run is built or its checkpoint loaded (seconds for a large buffer) ends with
    one line and status 130, not a traceback; a run already made is resumed, one never made restarted."""
    from mbexplore.cli import main
    from mbexplore.runner import api

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(api, "start_run", interrupted)
    out = tmp_path / "run"
    assert main(["train", "cartpole", *TINY, "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip() == "interrupted before training began; start it again with: the same command"
    out.mkdir()
    (out / "config.yaml").write_text("task: cartpole\n")
    monkeypatch.setattr(api, "resume_run", interrupted)
    assert main(["train", "--resume", str(out), "--quiet"]) == 130
    assert capsys.readouterr().err.strip() == f"interrupted before training began; start it again with: mbexplore train --resume {out}"


def test_the_random_agent_trains_no_model_and_has_none_to_evaluate(tmp_path, capsys):
    """`--agent random`: the thesis's random baseline acts uniformly, logs its episodes, saves no model;
    evaluate and uncertainty say in one line that it has nothing to score."""
    from mbexplore.cli import main

    run = tmp_path / "run"
    assert main(["train", "cartpole", "--agent", "random", "--steps", "250", *TINY, "--out", str(run)]) == 0
    with open(run / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(float(r["episode_reward"]) == int(r["episode_reward"].split(".")[0]) > 0 for r in rows)
    assert not list((run / "checkpoints").glob("model_*.pt"))
    assert (run / "model_train.csv").read_text().count("\n") == 1  # its header: no training
    assert (run / "checkpoints" / "state.pt").is_file()
    capsys.readouterr()
    for command in (["evaluate", str(run)], ["uncertainty", str(run)]):
        assert main(command) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "a random-agent run has no model" in err[0], err


def test_main_called_from_python_leaves_the_callers_warning_display_as_it_was(capsys):
    import warnings

    from mbexplore.cli import main

    before = warnings.showwarning
    assert main(["tasks"]) == 0
    assert warnings.showwarning is before
