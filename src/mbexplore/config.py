"""The typed configuration of a run, and how presets and overrides become one.

A run's configuration is assembled in layers, later layers winning:

1. the schema defaults below (the thesis's shared settings),
2. the agent preset ``presets/agents/<agent>.yaml``,
3. the task preset ``presets/tasks/<task>/<preset>.yaml`` (the thesis's per-task
   hyperparameters, SPEC table), then its optional ``per_agent:`` section for
   this agent (so a tiny preset can cut an agent's D_unc trajectories),
4. a user YAML file (``--config FILE``),
5. ``key=value`` overrides from the command line.

OmegaConf parses and merges the layers (YAML files and dotted ``key=value``
lists); pydantic validates the merged result where it enters: an unknown key,
a wrong type or an out-of-range value raises :class:`ConfigError` with one line
naming the key and what is allowed, before anything is built or written. The
rest of the code trusts a validated :class:`ExperimentConfig`.
"""

from __future__ import annotations

import argparse
import re
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

AGENTS = ("pets", "explore-random", "explore-policy", "random")
"""Agents a run can use: PETS, the thesis's exploration agent with a random or
policy pi_u (Alg. 3.1), and a uniform-random baseline."""

EXPLORATION_AGENTS = ("explore-random", "explore-policy")

DEVICES = "auto, cpu, cuda, cuda:N"
"""The devices a run can name: ``auto`` is CUDA when torch sees a GPU, else the CPU."""
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device(name: str) -> str:
    """``name`` if it is one of :data:`DEVICES`, else ValueError naming the allowed ones."""
    if not isinstance(name, str) or not _DEVICE.match(name):
        raise ValueError(f"unknown device {name!r} (allowed: {DEVICES})")
    return name


def device_argument(name: str) -> str:
    """:func:`check_device` as an argparse ``type=``, for every command's ``--device``."""
    try:
        return check_device(name)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


class ConfigError(ValueError):
    """A configuration problem, stated in one line for the user."""


class MbexploreWarning(UserWarning):
    """Something the user should know that does not stop a command; the CLI prints it as
    one ``mbexplore: warning: ...`` line."""


class RunNeverTrainsWarning(MbexploreWarning):
    """A model-based run that ends inside its random trial (a sweep says so once, not per run)."""


def never_trains_message(config: ExperimentConfig) -> str | None:
    """Why a model-based run would never train a model, or None: it ends inside its random
    trial, so it acts at random throughout and leaves no snapshot to evaluate."""
    train = config.train
    # (num_steps = random_steps still trains once: the first training is at the trial's last step.)
    if config.agent == "random" or train.num_steps >= train.random_steps:
        return None
    return (f"train.num_steps={train.num_steps} ends inside the random trial of {train.random_steps} steps: "
            f"this {config.agent} run acts at random throughout and never trains a model "
            f"(give train.num_steps >= {train.random_steps})")


class _Section(BaseModel):
    # inf / nan are no learning rate, bound or weight: refused where they enter.
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic reads true as 1 for an int field: `seed=true` would silently be seed 1.
        if isinstance(value, bool):
            annotation = cls.model_fields[info.field_name].annotation
            if annotation is not bool and bool not in get_args(annotation):
                raise ValueError(f"expected {_expected(annotation)}, not a boolean")
        return value


def _expected(annotation: Any) -> str:
    """What a field takes, in words: 'an integer', 'a number', 'one of: fp32, bf16, fp16'."""
    if get_origin(annotation) is Literal:
        return "one of: " + ", ".join(str(a) for a in get_args(annotation))
    kinds = [a for a in (get_args(annotation) or (annotation,)) if a is not type(None)]
    words = {int: "an integer", float: "a number", str: "a string"}
    return " or ".join(words.get(a, getattr(a, "__name__", str(a))) for a in kinds)


class DynamicsConfig(_Section):
    """The probabilistic ensemble (SPEC: 5 members, 4 hidden layers of 200, SiLU)."""

    ensemble_size: int = Field(5, ge=1, le=64)
    num_elites: int = Field(5, ge=1)
    hidden_size: int = Field(200, ge=1)
    num_hidden_layers: int = Field(4, ge=1)
    activation: Literal["silu", "relu", "tanh", "elu"] = "silu"
    propagation: Literal["random_model", "fixed_model", "expectation"] = "random_model"
    learn_logvar_bounds: bool = False
    min_logvar: float = -10.0
    max_logvar: float = 0.5

    @model_validator(mode="after")
    def _check(self) -> "DynamicsConfig":
        if self.num_elites > self.ensemble_size:
            raise ValueError(
                f"num_elites ({self.num_elites}) must be <= ensemble_size ({self.ensemble_size})"
            )
        if self.min_logvar >= self.max_logvar:
            raise ValueError(f"min_logvar ({self.min_logvar}) must be smaller than max_logvar ({self.max_logvar})")
        return self


class ModelTrainingConfig(_Section):
    """How the ensemble is fitted after each ``train.freq_train_model`` steps."""

    lr: float = Field(7.5e-4, gt=0)
    weight_decay: float = Field(3e-5, ge=0)
    batch_size: int = Field(256, ge=1)
    num_epochs: int = Field(25, ge=1)
    patience: int = Field(25, ge=1)
    validation_ratio: float = Field(0.0, ge=0, lt=1)
    bootstrap: bool = True
    improvement_threshold: float = Field(0.01, ge=0)


class PlannerConfig(_Section):
    """MPC with CEM over action sequences (thesis Alg. 2.2) and trajectory sampling."""

    optimizer: Literal["cem", "icem"] = "cem"
    horizon: int = Field(15, ge=1)
    population_size: int = Field(350, ge=2)
    num_iterations: int = Field(5, ge=1)
    elite_ratio: float = Field(0.1, gt=0, le=1)
    alpha: float = Field(0.1, ge=0, lt=1)
    clipped_normal: bool = Field(False, description="CEM only: clip samples instead of truncating (iCEM always clips)")
    return_mean_elites: bool = True
    num_particles: int = Field(20, ge=1)
    noise_beta: float = Field(2.0, ge=0, description="iCEM: colored-noise exponent (0 = white)")
    population_decay: float = Field(1.25, ge=1, description="iCEM: population shrinks by this factor per iteration")
    keep_elite_fraction: float = Field(0.3, ge=0, le=1, description="iCEM: share of elites carried over")
    precision: Literal["fp32", "bf16", "fp16"] = Field(
        "fp32", description="dtype of the model forward in planning; states and returns stay fp32"
    )
    kernel: Literal["auto", "torch"] = Field(
        "auto", description="CPU planning: auto = the whole forward (and PETS's model step around it) in a fused native kernel where it builds (bf16 on AMX, fp32 on AVX-512), torch = never"
    )


class TrainConfig(_Section):
    """The outer loop: how many environment steps, and when to train and checkpoint."""

    num_steps: int = Field(3000, ge=1)
    trial_length: int = Field(200, ge=1)
    initial_exploration_steps: int | None = Field(
        None, ge=0, description="random-action steps before the first training; null = trial_length"
    )
    freq_train_model: int = Field(50, ge=1)
    freq_model_checkpoint: int = Field(200, ge=1)

    @property
    def random_steps(self) -> int:
        """Steps of the initial random trial (SPEC: one trial of random actions)."""
        if self.initial_exploration_steps is None:
            return self.trial_length
        return self.initial_exploration_steps


class ExplorationConfig(_Section):
    """Ensemble-disagreement exploration (thesis ch. 3); used by the ``explore-*`` agents."""

    uncertainty_map: Literal["identity", "log1p", "sqrt", "tanh"] = "log1p"
    reward_map: Literal["identity", "log1p", "sqrt", "tanh"] = "identity"
    normalize_variance: bool = False
    num_uncertainty_trajectories: int = Field(3, ge=1)
    uncertainty_sample_freq: int | None = Field(None, ge=1)
    adaptive_uncertainty_freq: bool = True
    epsilon_smoothing: float = Field(1.0, gt=0, le=1)


class ExperimentConfig(_Section):
    """One run: a task, an agent, a seed, and the settings of every component."""

    task: str
    agent: Literal["pets", "explore-random", "explore-policy", "random"] = "pets"
    preset: str = "thesis"
    seed: int = Field(0, ge=0)
    device: str = "auto"  # one of DEVICES
    dynamics: DynamicsConfig = DynamicsConfig()
    model_training: ModelTrainingConfig = ModelTrainingConfig()
    planner: PlannerConfig = PlannerConfig()
    train: TrainConfig = TrainConfig()
    exploration: ExplorationConfig = ExplorationConfig()

    @field_validator("device")
    @classmethod
    def _check_device(cls, name: str) -> str:
        return check_device(name)

    @model_validator(mode="after")
    def _check(self) -> "ExperimentConfig":
        if self.agent in EXPLORATION_AGENTS and self.dynamics.ensemble_size < 2:
            raise ValueError(
                f"agent {self.agent} needs dynamics.ensemble_size >= 2: the exploration reward "
                "is the variance across ensemble members (eq. 3.1), undefined for one member"
            )
        return self

    def to_yaml(self) -> str:
        """The fully resolved configuration, as written to a run's ``config.yaml``."""
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# --------------------------------------------------------------------------- loading

PRESET_ROOT = resources.files("mbexplore") / "presets"
_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*=.*$")


def task_presets(task: str) -> list[str]:
    """Names of the presets shipped for ``task`` (``thesis`` first)."""
    folder = PRESET_ROOT / "tasks" / task
    if not folder.is_dir():
        return []
    names = sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))
    return sorted(names, key=lambda n: (n != "thesis", n))


def _read_config_file(path: Path) -> str:
    """A configuration file's text; one :class:`ConfigError` line when it cannot be read
    (no permission, a folder, not UTF-8 text such as a checkpoint given by mistake)."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"cannot read {path}: not a UTF-8 text (YAML) file") from None
    except OSError as err:
        raise ConfigError(f"cannot read {path}: {err.strerror or err}") from None


def _load_yaml(text: str, where: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{where}: not valid YAML ({str(err).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {type(data).__name__}")
    return data


OPTION_OF_KEY = {"seed": "--seed", "train.num_steps": "--steps", "device": "--device"}
"""Settings the commands also take as options, which they pass on as the override ``key=N``."""


def parse_overrides(overrides: list[str]) -> dict[str, Any]:
    """Turn ``["planner.horizon=20", ...]`` into a nested dict (values parsed as YAML).

    A key given twice is refused, not decided by order: with an option that sets it
    too (``--seed 3 seed=5``), one of the two would be silently unused.
    """
    given: dict[str, str] = {}
    for item in overrides:
        if not _OVERRIDE.match(item):
            raise ConfigError(
                f"malformed override '{item}': expected key=value with a dotted key, "
                "e.g. planner.horizon=20"
            )
        key = item.partition("=")[0]
        if key in given:
            option = f"; {OPTION_OF_KEY[key]} N is {key}=N" if key in OPTION_OF_KEY else ""
            raise ConfigError(f"{key} is set twice, as '{given[key]}' and '{item}'{option}: give it once")
        given[key] = item
    try:
        return OmegaConf.to_container(OmegaConf.from_dotlist(list(overrides)))  # type: ignore[return-value]
    except OmegaConfBaseException as err:
        raise ConfigError(f"malformed override: {str(err).splitlines()[0]}") from None


def _format_error(err: ValidationError) -> str:
    parts = []
    for item in err.errors():
        loc = ".".join(str(p) for p in item["loc"])
        if item["type"] == "extra_forbidden":
            allowed = _allowed_keys(item["loc"][:-1])
            parts.append(f"unknown key '{loc}' (allowed here: {', '.join(allowed)})")
        elif item["type"] == "missing":
            parts.append(f"missing key '{loc}'")
        else:
            msg = item["msg"].removeprefix("Value error, ")
            got = item.get("input")
            shown = "" if isinstance(got, dict) or not loc else f" (got {got!r})"
            parts.append(f"{loc + ': ' if loc else ''}{msg}{shown}")
    return "invalid configuration: " + "; ".join(parts)


def _allowed_keys(loc: tuple) -> list[str]:
    model: type[BaseModel] = ExperimentConfig
    for part in loc:
        field = model.model_fields.get(str(part))
        if field is None or not isinstance(field.annotation, type) or not issubclass(
            field.annotation, BaseModel
        ):
            return []
        model = field.annotation
    return list(model.model_fields)


def validate(data: dict[str, Any]) -> ExperimentConfig:
    """Validate a plain nested dict; raise :class:`ConfigError` with one line on failure."""
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(err)) from None


def load_config(
    task: str,
    agent: str = "pets",
    *,
    preset: str = "thesis",
    config_file: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    known_tasks: list[str] | None = None,
) -> ExperimentConfig:
    """Assemble and validate a run configuration from its layers (see module docstring)."""
    from mbexplore.tasks import TASKS, canonical_task_name, get_task  # here: mbexplore.tasks imports this module

    # "<task>:<variant>" trains on a reward variant of <task> (tasks.get_task) with <task>'s presets,
    # named by the variant's one spelling (velocity_4.0 -> velocity_4: one run directory per reward).
    task = canonical_task_name(task)
    base_task = task.partition(":")[0]
    if known_tasks is not None and base_task not in known_tasks:
        raise ConfigError(f"unknown task '{base_task}' (allowed: {', '.join(known_tasks)})")
    if known_tasks is not None and ":" in task:
        get_task(task, 1)  # an unknown reward variant: ConfigError naming the allowed ones
    if agent not in AGENTS:
        raise ConfigError(f"unknown agent '{agent}' (allowed: {', '.join(AGENTS)})")
    presets = task_presets(base_task)
    if not presets:
        raise ConfigError(
            f"no presets for task '{base_task}' (tasks with presets: {', '.join(sorted(TASKS))}); "
            "configure a task of your own with ExperimentConfig(task=...) directly"
        )
    if preset not in presets:
        raise ConfigError(f"unknown preset '{preset}' for task '{base_task}' (allowed: {', '.join(presets)})")
    task_layer = _load_yaml(
        (PRESET_ROOT / "tasks" / base_task / f"{preset}.yaml").read_text(), f"preset {base_task}/{preset}"
    )
    per_agent = task_layer.pop("per_agent", {}) or {}
    agent_file = PRESET_ROOT / "agents" / f"{agent}.yaml"
    agent_layer = _load_yaml(agent_file.read_text(), f"agent preset {agent}") if agent_file.is_file() else {}
    # The agent's own defaults first, so a task preset's settings (e.g. a tiny
    # preset's single D_unc trajectory) override them.
    layers: list[dict[str, Any]] = [
        {"task": task, "agent": agent, "preset": preset},
        agent_layer,
        task_layer,
        per_agent.get(agent, {}) or {},
    ]
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"config file '{path}' does not exist")
        user = _load_yaml(_read_config_file(path), str(path))
        if isinstance(user.get("task"), str):
            user["task"] = canonical_task_name(user["task"])
        for key in ("task", "agent", "preset"):
            if key in user and user[key] != layers[0][key]:
                raise ConfigError(
                    f"{path}: '{key}: {user[key]}' conflicts with the command line ('{layers[0][key]}')"
                )
        layers.append(user)
    override_layer = parse_overrides(list(overrides))
    for key in ("task", "agent", "preset"):
        if key in override_layer and override_layer[key] != layers[0][key]:
            flag = {"task": "TASK", "agent": "--agent", "preset": "--preset"}[key]
            raise ConfigError(
                f"'{key}={override_layer[key]}' cannot be an override: give the {key} as {flag} "
                f"(now '{layers[0][key]}'), which also chooses the presets"
            )
    layers.append(override_layer)
    try:
        merged = OmegaConf.to_container(OmegaConf.merge(*[OmegaConf.create(x) for x in layers]))
    except OmegaConfBaseException as err:
        raise ConfigError(f"cannot merge configuration: {str(err).splitlines()[0]}") from None
    return validate(merged)  # type: ignore[arg-type]


def load_run_config(path: str | Path) -> ExperimentConfig:
    """Read back a run directory's resolved ``config.yaml``."""
    path = Path(path)
    return validate(_load_yaml(_read_config_file(path), str(path)))
