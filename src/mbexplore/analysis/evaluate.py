"""Checkpoint evaluation (thesis 5.1-5.5): the return of a saved model planning with PETS.

A checkpoint ``checkpoints/model_<step>.pt`` is loaded into a model built
exactly as training built it (:func:`mbexplore.runner.build.build_model`), and
an MPC agent (:func:`~mbexplore.runner.build.build_mpc_agent`) plans with the
task's reward, or a transfer variant's, and no exploration term: the thesis's
"evaluated without utilizing exploration". The model is not trained further.

The return of an episode is the environment's reward. For a reward variant,
a task that provides an environment for it (``Task.make_variant_env``) is
evaluated there; otherwise the variant's torch reward is summed over the real
transitions ``(action, next_obs)``: the reward such an environment would pay
where the variant's planning reward equals its environment's (rewards are
functions of the action and the next state; the dynamics and the termination
are the task's). A variant whose environment pays otherwise on some step (as
cart-pole's pays 1 on the falling step, its planning reward 0) needs its own
``make_variant_env`` to be scored as that environment pays; the built-in
variants (half-cheetah's and walker2d's) all have one.

Episode ``i`` of an evaluation uses environment and planner seeds derived
from ``(seed, i)``, the same for every checkpoint, so checkpoints are compared
on the same start states and an evaluation repeats exactly.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mbexplore.analysis.runs import (
    DEFAULT_VARIANT,
    EVALUATION_COLUMNS,
    AnalysisError,
    RunRecord,
    first_line,
    read_csv,
    write_csv,
)
from mbexplore.config import ConfigError, ExperimentConfig, parse_overrides, validate
from mbexplore.models import DynamicsModel
from mbexplore.runner.build import build_model, build_mpc_agent, resolve_device, seeded_generator
from mbexplore.runner.run_dir import exclusive_file_lock
from mbexplore.tasks import Task, get_task

EVALUATION_OVERRIDE_SECTIONS = ("planner", "device")
"""What an evaluation may change in a run's config: how it plans, and where.
The model's own settings must stay those its checkpoint was trained with."""


def episode_seeds(seed: int, episode: int) -> tuple[int, int]:
    """(environment reset seed, planner seed) of evaluation episode ``episode`` under ``seed``."""
    env_seed, plan_seed = np.random.SeedSequence([seed, episode]).generate_state(2)
    return int(env_seed), int(plan_seed)


def evaluation_config(config: ExperimentConfig, overrides: Sequence[str], device: str | None) -> ExperimentConfig:
    """The run's config with planner overrides (``planner.population_size=30``) and a device."""
    items = list(overrides)
    for item in items:
        key = item.split("=", 1)[0]
        if key.split(".")[0] not in EVALUATION_OVERRIDE_SECTIONS or key.startswith("device."):
            raise AnalysisError(
                f"override '{item}' cannot apply to a checkpoint evaluation "
                f"(allowed: planner.* keys and device; the model keeps its trained settings)"
            )
    try:
        changes = parse_overrides(items)
        data = config.model_dump(mode="json")
        for section, value in changes.items():
            if isinstance(value, dict):
                data[section] = {**data[section], **value}
            else:
                data[section] = value
        if device is not None:
            data["device"] = device
        return validate(data)
    except ConfigError as err:
        raise AnalysisError(str(err)) from None


def task_of(run: RunRecord) -> Task:
    """The run's task, built with the run's trial length."""
    try:
        return get_task(run.task, run.config.train.trial_length)
    except (KeyError, ConfigError) as err:
        raise AnalysisError(f"{run.path}: {err.args[0] if err.args else err}") from None


def listed_variants(task: Task) -> list[str]:
    """``default`` and the task's listed reward variants (what ``all`` evaluates)."""
    return [DEFAULT_VARIANT, *task.reward_variants]


def resolve_variants(task: Task, requested: Sequence[str]) -> list[str]:
    """The variants named (``all`` = the task's own reward and every listed variant), checked.

    A task's variants may be a family (halfcheetah's ``velocity_<v>`` for any
    speed): a name is valid when the task's ``reward_variants`` holds it.
    """
    listed = listed_variants(task)
    variants: list[str] = []
    for name in requested or [DEFAULT_VARIANT]:
        for item in (listed if name == "all" else [task.variant_name(name)]):
            if item != DEFAULT_VARIANT and item not in task.reward_variants:
                patterns = list(getattr(task.reward_variants, "patterns", ()))
                raise AnalysisError(
                    f"unknown task variant '{item}' for {task.name} (allowed: {', '.join(listed + patterns)}, all)"
                )
            if item not in variants:
                variants.append(item)
    return variants


def select_checkpoints(run: RunRecord, which: str) -> list[tuple[int, Path]]:
    """``final`` (the last model checkpoint), ``all``, or steps such as ``200`` or ``200,400``."""
    saved = run.directory.model_checkpoints()
    if not saved:
        raise AnalysisError(f"{run.path} has no model checkpoints (checkpoints/model_<step>.pt)")
    if which == "final":
        return saved[-1:]
    if which == "all":
        return saved
    by_step = dict(saved)
    chosen = []
    for part in which.split(","):
        try:
            step = int(part)
        except ValueError:
            raise AnalysisError(
                f"--checkpoint '{which}' is not a step, 'all' or 'final'"
                f" (steps here: {', '.join(str(s) for s, _ in saved)})"
            ) from None
        if step not in by_step:
            raise AnalysisError(
                f"{run.path} has no checkpoint at step {step} (allowed: {', '.join(str(s) for s, _ in saved)}, all, final)"
            )
        chosen.append((step, by_step[step]))
    return sorted(set(chosen))


def load_checkpoint_model(config: ExperimentConfig, task: Task, path: Path, device: torch.device) -> DynamicsModel:
    """The model of ``model_<step>.pt``, built as training built it, in eval mode."""
    init = seeded_generator(np.random.SeedSequence(0), torch.device("cpu"))  # weights are replaced below
    model = build_model(config, task, device, init)
    model.normalize_disagreement = config.exploration.normalize_variance
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        model.load_state_dict(checkpoint["model"])  # also refreshes the planning copy
    except (OSError, RuntimeError, KeyError, TypeError, ValueError, EOFError, pickle.UnpicklingError) as err:
        # A truncated or foreign file, or one of a model with other settings than the run's config.
        raise AnalysisError(f"cannot load the model checkpoint {path}: {first_line(err)}") from None
    model.eval()
    return model


@dataclass
class EpisodeResult:
    episode: int
    episode_return: float
    eval_seed: int
    length: int


def _transition_reward(reward_fn: Callable, action: np.ndarray, next_obs: np.ndarray) -> float:
    a = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
    s = torch.as_tensor(np.asarray(next_obs, dtype=np.float64)).reshape(1, -1)
    return float(reward_fn(a, s).reshape(-1)[0])


def run_episodes(
    config: ExperimentConfig,
    task: Task,
    model: DynamicsModel,
    variant: str,
    episodes: int,
    seed: int,
) -> list[EpisodeResult]:
    """``episodes`` episodes of PETS planning with ``model`` on ``variant`` (no exploration)."""
    device = model.delta_mask.device
    reward_fn = task.reward(variant)
    make_variant_env = getattr(task, "make_variant_env", None)
    env_pays_variant = variant == DEFAULT_VARIANT or make_variant_env is not None
    env = task.make_env() if variant == DEFAULT_VARIANT or make_variant_env is None else make_variant_env(variant)
    low = np.asarray(env.action_space.low, dtype=np.float32)
    high = np.asarray(env.action_space.high, dtype=np.float32)
    generator = torch.Generator(device=device)
    agent = build_mpc_agent(config, task, model, low, high, generator, reward_fn=reward_fn)
    results = []
    try:
        for episode in range(episodes):
            env_seed, plan_seed = episode_seeds(seed, episode)
            generator.manual_seed(plan_seed)
            obs, _ = env.reset(seed=env_seed)
            agent.reset()
            total, length, done = 0.0, 0, False
            while not done:
                action = agent.act(obs)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward) if env_pays_variant else _transition_reward(reward_fn, action, next_obs)
                length += 1
                obs, done = next_obs, bool(terminated or truncated)
            results.append(EpisodeResult(episode, total, env_seed, length))
    finally:
        env.close()
    return results


def merge_evaluation_rows(existing: list[dict], new: list[dict]) -> list[dict]:
    """``new`` replaces the rows of the (checkpoint, variant) pairs it covers; the rest stay."""
    replaced = {(int(r["checkpoint"]), r["task_variant"]) for r in new}
    kept = [r for r in existing if (int(r["checkpoint"]), r["task_variant"]) not in replaced]
    rows = kept + new
    return sorted(rows, key=lambda r: (int(r["checkpoint"]), r["task_variant"] != DEFAULT_VARIANT,
                                       r["task_variant"], int(r["episode"])))


@dataclass
class EvaluationPlan:
    """What to evaluate in one run, checked before anything runs."""

    run: RunRecord
    config: ExperimentConfig
    task: Task
    checkpoints: list[tuple[int, Path]]
    variants: list[str]
    device: torch.device


def record_evaluation_rows(path: Path, new: list[dict]) -> None:
    """Merge ``new`` into the ``evaluation.csv`` at ``path`` (atomically rewritten).

    The read, merge and write happen under a lock on the run's
    ``.evaluation.lock``, so two evaluations of one run finishing a checkpoint
    at the same moment both keep their rows; the training lock is not taken,
    since evaluating a run while it trains is a real use.
    """
    with exclusive_file_lock(path.parent / ".evaluation.lock"):
        rows = merge_evaluation_rows(read_csv(path, EVALUATION_COLUMNS), new)
        write_csv(path, EVALUATION_COLUMNS, rows)


def plan_evaluation(
    run: RunRecord, checkpoint: str, variants: Sequence[str], overrides: Sequence[str], device: str | None
) -> EvaluationPlan:
    config = evaluation_config(run.config, overrides, device)
    if config.agent == "random":
        raise AnalysisError(f"{run.path}: a random-agent run has no model to evaluate")
    task = task_of(run)
    try:
        where = resolve_device(config.device)
        task.make_env().close()  # an environment that cannot be built (a missing extra) fails here, not midway
    except (RuntimeError, ConfigError) as err:
        raise AnalysisError(f"{run.path}: {err}") from None
    return EvaluationPlan(run, config, task, select_checkpoints(run, checkpoint), resolve_variants(task, variants), where)


def pending_work(plan: EvaluationPlan, episodes: int, seed: int, skip_done: bool) -> list[tuple[int, Path, list[str]]]:
    """``(step, checkpoint path, variants to play)`` of each checkpoint with something to play:
    all of ``plan``'s, less the pairs ``evaluation.csv`` holds already when ``skip_done``
    (:func:`already_evaluated`)."""
    path = plan.run.path / "evaluation.csv"
    done = already_evaluated(read_csv(path, EVALUATION_COLUMNS), episodes, seed) if skip_done else set()
    work = []
    for step, checkpoint_path in plan.checkpoints:
        todo = [variant for variant in plan.variants if (step, variant) not in done]
        if todo:
            work.append((step, checkpoint_path, todo))
    return work


def check_checkpoints_load(plan: EvaluationPlan, episodes: int, seed: int, skip_done: bool) -> None:
    """Load every checkpoint that :func:`evaluate_run` will play (AnalysisError naming the first
    that does not load), so a broken one (a copy cut short) stops the command before any
    episode is played or any row written, not after the good ones."""
    for _, checkpoint_path, _ in pending_work(plan, episodes, seed, skip_done):
        load_checkpoint_model(plan.config, plan.task, checkpoint_path, plan.device)


def already_evaluated(rows: list[dict], episodes: int, seed: int) -> set[tuple[int, str]]:
    """The (checkpoint, variant) pairs of ``rows`` that hold episodes 0..episodes-1 of ``seed`` (or more).

    An evaluation episode is fixed by (seed, episode) (:func:`episode_seeds`), so
    such a pair would be recomputed to the same returns by the same command; a
    pair stored with more episodes keeps them.
    """
    expected = {episode: episode_seeds(seed, episode)[0] for episode in range(episodes)}
    found: dict[tuple[int, str], dict[int, int]] = {}
    for r in rows:
        found.setdefault((int(r["checkpoint"]), r["task_variant"]), {})[int(r["episode"])] = int(r["eval_seed"])
    return {pair for pair, seeds in found.items() if all(seeds.get(e) == s for e, s in expected.items())}


def evaluate_run(
    plan: EvaluationPlan,
    episodes: int,
    seed: int,
    report: Callable[[str], None] | None = None,
    skip_done: bool = False,
) -> list[dict]:
    """Evaluate every checkpoint and variant of ``plan``; ``evaluation.csv`` is rewritten
    (atomically) after each checkpoint and variant, so it never holds half an evaluation.

    ``skip_done`` leaves out the (checkpoint, variant) pairs that ``evaluation.csv``
    already holds with these episodes (or more) of this seed (:func:`already_evaluated`),
    so an interrupted evaluation continues where it stopped. It cannot tell rows written
    with other planner overrides apart: those would be kept as they are.
    """
    path = plan.run.path / "evaluation.csv"
    to_play = {step: todo for step, _, todo in pending_work(plan, episodes, seed, skip_done)}
    all_new = []
    for step, checkpoint_path in plan.checkpoints:
        todo = to_play.get(step, [])
        if len(todo) < len(plan.variants) and report is not None:
            skipped = [variant for variant in plan.variants if variant not in todo]
            report(f"{plan.run.label} checkpoint {step} {', '.join(skipped)}: already in evaluation.csv, skipped")
        if not todo:
            continue
        model = load_checkpoint_model(plan.config, plan.task, checkpoint_path, plan.device)
        for variant in todo:
            results = run_episodes(plan.config, plan.task, model, variant, episodes, seed)
            new = [
                {"checkpoint": step, "task_variant": variant, "episode": r.episode,
                 "return": r.episode_return, "eval_seed": r.eval_seed}
                for r in results
            ]
            record_evaluation_rows(path, new)
            all_new.extend(new)
            if report is not None:
                returns = [r.episode_return for r in results]
                report(
                    f"{plan.run.label} checkpoint {step} {variant}: return {np.mean(returns):.1f}"
                    f" (over {len(returns)} episode{'s' if len(returns) != 1 else ''})"
                )
    return all_new
