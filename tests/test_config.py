"""Configuration: presets, overrides and validation errors naming the key."""

from __future__ import annotations

import pytest

from mbexplore.config import ConfigError, load_config, task_presets
from mbexplore.tasks import TASKS

KNOWN = list(TASKS)


def test_thesis_cartpole_preset_carries_the_spec_table():
    cfg = load_config("cartpole", "pets", known_tasks=KNOWN)
    # The thesis's num_steps = 3,000 counted from the end of its random trial; ours counts the trial too.
    assert (cfg.train.trial_length, cfg.train.num_steps, cfg.train.freq_train_model) == (200, 3200, 50)
    assert (cfg.model_training.num_epochs, cfg.model_training.patience, cfg.model_training.batch_size) == (25, 25, 256)
    assert cfg.model_training.lr == pytest.approx(7.5e-4) and cfg.model_training.weight_decay == pytest.approx(3e-5)
    assert cfg.model_training.validation_ratio == 0
    p = cfg.planner
    assert (p.horizon, p.population_size, p.elite_ratio, p.num_iterations, p.alpha, p.num_particles) == (15, 350, 0.1, 5, 0.1, 20)
    d = cfg.dynamics
    assert (d.ensemble_size, d.num_elites, d.hidden_size, d.num_hidden_layers, d.propagation) == (5, 5, 200, 4, "random_model")
    assert cfg.train.random_steps == 200 and cfg.train.freq_model_checkpoint == 200


# SPEC's table: trial length, total steps, train every, epochs / patience, batch, lr, wd, val ratio,
# horizon, CEM population / elite ratio / iterations / alpha, model checkpoint every.
SPEC_TABLE = {
    "halfcheetah": (1000, 200_000, 1000, 12, 12, 32, 2.8e-4, 1e-4, 0.0, 15, 200, 0.16, 5, 0.12, 10_000),
    "walker2d": (1000, 200_000, 1000, 15, 25, 32, 4e-4, 1.7e-4, 0.05, 15, 250, 0.1, 5, 0.1, 10_000),
    "reacher": (150, 15_000, 150, 15, 15, 32, 4e-4, 1.7e-4, 0.05, 20, 250, 0.1, 5, 0.1, 600),
}


@pytest.mark.parametrize("agent", ["pets", "explore-random", "explore-policy"])
@pytest.mark.parametrize("task", sorted(SPEC_TABLE))
def test_thesis_mujoco_presets_carry_the_spec_table_for_every_agent(task, agent):
    """Matched configs: every agent of a task runs the thesis's exploration settings (SPEC)."""
    cfg = load_config(task, agent, known_tasks=KNOWN)
    t, m, p = cfg.train, cfg.model_training, cfg.planner
    # SPEC's total steps are the thesis's num_steps, counted after the random trial (one trial here).
    got = (t.trial_length, t.num_steps - t.trial_length, t.freq_train_model, m.num_epochs, m.patience, m.batch_size, m.lr,
           m.weight_decay, m.validation_ratio, p.horizon, p.population_size, p.elite_ratio, p.num_iterations,
           p.alpha, t.freq_model_checkpoint)
    assert got == pytest.approx(SPEC_TABLE[task])
    d = cfg.dynamics
    assert (d.ensemble_size, d.num_elites, d.propagation, p.num_particles) == (5, 5, "random_model", 20)


@pytest.mark.parametrize("agent", ["explore-random", "explore-policy"])
@pytest.mark.parametrize("task", ["halfcheetah", "walker2d", "reacher"])
def test_task_preset_settings_override_the_agent_preset(task, agent):
    """The agent preset holds the agent's defaults; what a task preset sets wins (the tiny
    MuJoCo presets collect one D_unc trajectory, not the agent default's three)."""
    assert load_config(task, agent, preset="tiny", known_tasks=KNOWN).exploration.num_uncertainty_trajectories == 1
    thesis = load_config(task, agent, known_tasks=KNOWN).exploration
    assert (thesis.num_uncertainty_trajectories, thesis.uncertainty_map, thesis.adaptive_uncertainty_freq) == (3, "log1p", True)


def test_overrides_are_typed_and_grouped():
    cfg = load_config("cartpole", overrides=["planner.horizon=20", "dynamics.ensemble_size=7", "dynamics.num_elites=3",
                                               "model_training.bootstrap=false", "train.freq_train_model=10"])
    assert cfg.planner.horizon == 20 and cfg.dynamics.ensemble_size == 7 and cfg.dynamics.num_elites == 3
    assert cfg.model_training.bootstrap is False and cfg.train.freq_train_model == 10


def test_booleans_still_set_boolean_fields_and_numbers_still_set_floats():
    cfg = load_config("cartpole", overrides=["dynamics.learn_logvar_bounds=true", "planner.alpha=0", "planner.elite_ratio=1"])
    assert cfg.dynamics.learn_logvar_bounds is True and cfg.planner.alpha == 0.0 and cfg.planner.elite_ratio == 1.0


def test_presets_are_listed():
    assert task_presets("cartpole")[0] == "thesis"
    assert "tiny" in task_presets("cartpole")


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"task": "cartpol"}, "unknown task 'cartpol' (allowed: cartpole"),
        ({"agent": "sac"}, "unknown agent 'sac' (allowed: pets, explore-random"),
        ({"overrides": ["planner.horizn=3"]}, "unknown key 'planner.horizn' (allowed here: optimizer, horizon"),
        ({"overrides": ["planner.horizon=abc"]}, "planner.horizon: Input should be a valid integer"),
        ({"overrides": ["planner.horizon=0"]}, "planner.horizon: Input should be greater than or equal to 1"),
        ({"overrides": ["train.num_steps=-5"]}, "train.num_steps: Input should be greater than or equal to 1 (got -5)"),
        ({"overrides": ["dynamics.propagation=ts2"]}, "dynamics.propagation: Input should be 'random_model', 'fixed_model' or 'expectation'"),
        ({"overrides": ["horizon"]}, "malformed override 'horizon'"),
        ({"overrides": ["dynamics.num_elites=9"]}, "num_elites (9) must be <= ensemble_size (5)"),
        ({"agent": "explore-random", "overrides": ["dynamics.ensemble_size=1", "dynamics.num_elites=1"]},
         "needs dynamics.ensemble_size >= 2"),
        ({"preset": "huge"}, "unknown preset 'huge' for task 'cartpole' (allowed: thesis, icem, tiny"),

        ({"overrides": ["train.trial_length=true"]}, "train.trial_length: expected an integer, not a boolean (got True)"),
        ({"overrides": ["planner.alpha=false"]}, "planner.alpha: expected a number, not a boolean"),
        ({"overrides": ["exploration.uncertainty_sample_freq=true"]},
         "exploration.uncertainty_sample_freq: expected an integer, not a boolean"),
    ],
)
def test_bad_configuration_is_one_line_naming_the_problem(kwargs, fragment):
    args = {"task": "cartpole", "agent": "pets", **kwargs}
    with pytest.raises(ConfigError) as info:
        load_config(args.pop("task"), args.pop("agent"), known_tasks=KNOWN, **args)
    message = str(info.value)
    assert fragment in message
    assert "\n" not in message


def test_a_task_without_presets_is_named_as_the_problem_without_known_tasks():
    """mbexplore.load_config (no known_tasks): a misspelt or custom task is the problem, not the preset."""
    with pytest.raises(ConfigError) as info:
        load_config("cartpol")
    assert str(info.value) == ("no presets for task 'cartpol' (tasks with presets: cartpole, halfcheetah, reacher, "
                               "walker2d); configure a task of your own with ExperimentConfig(task=...) directly")


def test_yaml_file_with_misspelled_key(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("planner:\n  population_size: 100\n  num_iteratons: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'planner.num_iteratons'"):
        load_config("cartpole", config_file=path, known_tasks=KNOWN)


def test_a_config_file_that_is_no_text_is_one_line(tmp_path):
    """A checkpoint given as --config by mistake (or a run's config.yaml overwritten by one)."""
    from mbexplore.config import load_run_config

    path = tmp_path / "model.pt"
    path.write_bytes(b"PK\x03\x04\x80\x02\xff\xfe binary")
    for load in (lambda: load_config("cartpole", config_file=path, known_tasks=KNOWN), lambda: load_run_config(path)):
        with pytest.raises(ConfigError) as info:
            load()
        assert str(info.value) == f"cannot read {path}: not a UTF-8 text (YAML) file"


def test_a_config_file_naming_another_task_agent_or_preset_than_the_command_line_is_refused(tmp_path):
    path = tmp_path / "mine.yaml"
    for line, fragment in [("task: reacher", "'task: reacher' conflicts with the command line ('cartpole')"),
                           ("agent: explore-random", "'agent: explore-random' conflicts with the command line ('pets')"),
                           ("preset: tiny", "'preset: tiny' conflicts with the command line ('thesis')")]:
        path.write_text(line + "\n")
        with pytest.raises(ConfigError) as info:
            load_config("cartpole", "pets", config_file=path, known_tasks=KNOWN)
        assert str(info.value) == f"{path}: {fragment}"
    path.write_text("task: cartpole\nagent: pets\n")  # the same as the command line: fine
    assert load_config("cartpole", "pets", config_file=path, known_tasks=KNOWN).task == "cartpole"


def test_yaml_file_applies_before_overrides(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("planner:\n  population_size: 100\n  horizon: 10\n")
    cfg = load_config("cartpole", config_file=path, overrides=["planner.horizon=12"], known_tasks=KNOWN)
    assert cfg.planner.population_size == 100 and cfg.planner.horizon == 12


def test_resolved_config_round_trips_through_yaml(tmp_path):
    from mbexplore.config import load_run_config

    cfg = load_config("cartpole", "pets", overrides=["seed=3", "planner.horizon=9"])
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml())
    assert load_run_config(path) == cfg


def test_readme_lists_every_setting():
    """The README's settings table names every key of the schema."""
    from pathlib import Path

    from pydantic import BaseModel

    from mbexplore.config import ExperimentConfig

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for section, field in ExperimentConfig.model_fields.items():
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            for key in field.annotation.model_fields:
                assert f"`{section}.{key}`" in readme or f"{section}.{key}`" in readme, f"{section}.{key}"
        else:
            assert f"`{section}`" in readme, section
