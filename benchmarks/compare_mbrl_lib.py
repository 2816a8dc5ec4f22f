"""Planning time per step, mbexplore against mbrl-lib 0.2.0, same hyperparameters, same run.

    bash benchmarks/mbrl_lib/setup_venv.sh                 # once: mbrl-lib in /tmp/mbrl-venv
    .venv/bin/python benchmarks/compare_mbrl_lib.py        # both tasks, 3 rounds x 20 steps each side
    .venv/bin/python benchmarks/compare_mbrl_lib.py --record
    .venv/bin/python benchmarks/compare_mbrl_lib.py --rounds 1 --steps 2 --warmup 1 \\
        --override planner.population_size=20 --override planner.num_particles=5   # smoke

Runs with mbexplore's virtualenv. For each task of ``--tasks`` (cart-pole,
half-cheetah) builds our four planners at the task's preset (pets and the
exploration agent with eps = 0.5, each in fp32 and bf16; see
planning_speed.py) and, in the same run, mbrl-lib's PETS planner through
``benchmarks/mbrl_lib/plan_step.py`` in the mbrl-lib virtualenv (a
subprocess). The two sides alternate: round r times ``--steps`` act() calls
of each of our planners, then starts plan_step.py for ``--steps`` calls (it
warms up on its own); odd rounds go the other way round. Medians are over
all rounds' steps. The hyperparameters handed to plan_step.py are read from
our resolved config, so ``--override`` changes both sides alike; a setting
that plan_step.py cannot reproduce stops the script.

Reports each of our planners' median, mbrl-lib's PETS median and the ratio
mbrl-lib time / our time (above 1: we are faster); and for each planner the
machine's floor: its model evaluations per step (counted) at the plain matmul
and activation rates measured in the same run, so a ratio target above
``mbrl-lib / floor`` cannot be met on this machine by any planner computing
the same evaluations.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

import benchlib
import planning_speed as ps
from mbexplore.config import ConfigError, ExperimentConfig
from mbexplore.tasks import Task

PLAN_STEP = benchlib.BENCH_DIR / "mbrl_lib" / "plan_step.py"

# The tasks plan_step.py can build on the mbrl-lib side (its TASKS), as titled in RESULTS.md.
TASK_TITLES = {"cartpole": "Cart-pole", "halfcheetah": "Half-cheetah"}

# Issue 6's targets for the ratio mbrl-lib PETS time / our time, on its 2-core CPU.
TARGETS = {("pets", "fp32"): 2.0, ("pets", "bf16"): 8.0, ("explore", "bf16"): 1.0}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="cartpole,halfcheetah",
                   help=f"comma-separated, of {', '.join(TASK_TITLES)} (default both; halfcheetah needs mbexplore[mujoco])")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    p.add_argument("--steps", type=int, default=20, help="timed act() calls per planner per round (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed act() calls first, each side (default 3)")
    p.add_argument("--agents", default="pets,explore")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument("--epsilon", type=float, default=0.5)
    p.add_argument("--preset", default="thesis")
    p.add_argument("--default-malloc", action="store_true",
                   help="leave glibc malloc's thresholds as they are (mbexplore train raises them)")
    p.add_argument("--threads", type=int, default=None, help="torch threads, both sides (default: torch's own here)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, applied to both sides (repeatable)")
    benchlib.add_mbrl_venv_args(p)
    p.add_argument("--timeout", type=float, default=1800, help="seconds allowed for one plan_step.py run")
    benchlib.add_record_args(p)
    return p.parse_args(argv)


def plan_step_flags(cfg: ExperimentConfig) -> list[str]:
    """plan_step.py's flags for exactly our config; refuses what it cannot mirror."""
    d, p = cfg.dynamics, cfg.planner
    problems = []
    if p.optimizer != "cem":
        problems.append(f"planner.optimizer={p.optimizer} (mbrl-lib side is CEM)")
    if d.activation != "silu":
        problems.append(f"dynamics.activation={d.activation} (plan_step.py uses SiLU)")
    if d.num_elites != d.ensemble_size:
        problems.append("dynamics.num_elites != ensemble_size (random weights: no elites on the mbrl-lib side)")
    if d.learn_logvar_bounds or (d.min_logvar, d.max_logvar) != (-10.0, 0.5):
        problems.append("log-variance bounds differ from mbrl-lib's fixed -10 / 0.5")
    if p.clipped_normal or not p.return_mean_elites:
        problems.append("plan_step.py uses clipped_normal=false, return_mean_elites=true")
    if d.propagation == "expectation":
        # Ours averages the members' means and samples nothing; mbrl-lib averages, then samples.
        problems.append("dynamics.propagation=expectation (computed differently on the mbrl-lib side)")
    elif (p.population_size * p.num_particles) % d.ensemble_size:
        problems.append(f"population_size x num_particles = {p.population_size * p.num_particles} is not a "
                        f"multiple of ensemble_size {d.ensemble_size} (mbrl-lib's {d.propagation} needs it)")
    if problems:
        raise ConfigError("cannot mirror this config on the mbrl-lib side: " + "; ".join(problems))
    return [
        "--population", str(p.population_size), "--particles", str(p.num_particles),
        "--horizon", str(p.horizon), "--iterations", str(p.num_iterations),
        "--elite-ratio", str(p.elite_ratio), "--alpha", str(p.alpha),
        "--ensemble-size", str(d.ensemble_size), "--hidden-size", str(d.hidden_size),
        "--num-layers", str(d.num_hidden_layers), "--propagation", d.propagation,
    ]


def run_theirs(python: Path, flags: list[str], args, round_index: int) -> dict:
    cmd = [str(python), str(PLAN_STEP), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--threads", str(torch.get_num_threads()), "--seed", str(args.seed + round_index),
           "--device", args.device, *flags]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"plan_step.py failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    return json.loads(lines[-1])


def compare_task(task: Task, args, python: Path, ps_args: argparse.Namespace) -> tuple[str, dict]:
    """One task's alternating rounds, ours against mbrl-lib: the markdown body and the JSON report part."""
    cfg0 = ps.case_config(task.name, "pets", "fp32", ps_args)
    mirrored = plan_step_flags(cfg0)
    flags = mirrored + ["--task", task.name]
    data = ps.random_transitions(task, 1000, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        if task.name != "cartpole":
            # mbrl-lib 0.2.0 cannot build its own half-cheetah (see plan_step.py):
            # its normalizer gets our random transitions, same observation layout.
            transitions = Path(tmp) / f"{task.name}_transitions.npz"
            np.savez(transitions, obs=data["obs"], action=data["action"], next_obs=data["next_obs"])
            flags += ["--transitions", str(transitions)]
        cases = [ps.build_planning_case(task, agent, precision, data, ps_args)
                 for agent in args.agents.split(",") for precision in args.precisions.split(",")]
        for case in cases:  # each case gets the same mirrored settings as the mbrl-lib side
            assert plan_step_flags(case.cfg) == mirrored, case.label
            case.act(args.warmup, record=False)

        theirs_times: list[float] = []
        theirs_meta = None
        for r in range(args.rounds):
            sides = ["ours", "theirs"] if r % 2 == 0 else ["theirs", "ours"]
            for side in sides:
                if side == "ours":
                    for case in cases:
                        case.act(args.steps)
                else:
                    out = run_theirs(python, flags, args, r)
                    theirs_meta = out
                    theirs_times += out["results"][0]["step_times_s"]
            print(f"{task.name}: round {r + 1}/{args.rounds} done", file=sys.stderr)

        # After the timed rounds (each count makes one untimed act()): the machine's floor for
        # the evaluations each planner makes (planning_speed.planning_floor).
        floors = {case.label: ps.planning_floor(case, ps.count_model_evaluations(case)) for case in cases}

    theirs = benchlib.summarize(theirs_times)
    rows, report_rows = [], []
    pets_by_precision = {c.precision: c for c in cases if c.agent == "pets"}
    for case in cases:
        ours = benchlib.summarize(case.times)
        ratio = theirs["median_s"] / ours["median_s"]
        floor = floors[case.label]
        target = TARGETS.get((case.agent, case.precision))
        vs_pets = pets_by_precision.get(case.precision)
        explore_over_pets = (ours["median_s"] / benchlib.summarize(vs_pets.times)["median_s"]
                             if case.agent == "explore" and vs_pets else None)
        rows.append([
            case.agent, case.precision, benchlib.fmt_ms(ours["median_s"]), benchlib.fmt_ms(theirs["median_s"]),
            benchlib.fmt_ratio(ratio), "-" if target is None else f">= {target:g}x" if target > 1 else "> 1x",
            "-" if target is None else ("yes" if ratio >= target and (target > 1 or ratio > 1) else "no"),
            benchlib.fmt_ratio(explore_over_pets), f"{floor['model_evaluations']:,}",
            benchlib.fmt_ms(floor["floor_s"]), benchlib.fmt_ratio(ours["median_s"] / floor["floor_s"]),
            benchlib.fmt_ratio(theirs["median_s"] / floor["floor_s"]),
        ])
        report_rows.append({"agent": case.agent, "precision": case.precision, "ours": ours,
                            "ours_step_times_s": case.times, "ratio_mbrl_over_ours": ratio,
                            "target_ratio": target, "explore_over_pets": explore_over_pets, "floor": floor})
    p = cfg0.planner
    shape = f"{p.population_size} x {p.num_particles} x {p.horizon} x {p.num_iterations}"
    body = (
        f"{TASK_TITLES.get(task.name, task.name)} planning per step, ours against mbrl-lib "
        f"{theirs_meta['mbrl_version']} PETS (pop x particles x horizon x iters = {shape}, elite ratio "
        f"{p.elite_ratio:g}, alpha {p.alpha:g}, {cfg0.dynamics.ensemble_size} members of "
        f"{cfg0.dynamics.num_hidden_layers} x {cfg0.dynamics.hidden_size} SiLU, {cfg0.dynamics.propagation}; "
        f"{args.rounds} alternating rounds x {args.steps} steps each side; torch threads "
        f"{torch.get_num_threads()} both sides; mbrl-lib side: torch {theirs_meta['torch_version']}, "
        f"hydra {theirs_meta['hydra_version']})\n\n"
        + benchlib.markdown_table(
            ["ours", "precision", "ours median ms", "mbrl-lib PETS median ms", "mbrl-lib / ours",
             "issue 6 target", "met", "explore / our pets", "model evals/step", "floor ms", "ours / floor",
             "mbrl-lib / floor"], rows)
        + f"\n\nmbrl-lib PETS: median {benchlib.fmt_ms(theirs['median_s'])} ms, q1–q3 "
          f"{benchlib.fmt_ms(theirs['q1_s'])}–{benchlib.fmt_ms(theirs['q3_s'])} ms over {theirs['n']} steps. "
          "`floor`: the row's model evaluations per step (counted at the ensemble) at this machine's plain "
          "matmul rate of that dtype plus its activations at the in-place activation's rate, nothing else "
          "(planning_speed.planning_floor); `mbrl-lib / floor` on a pets row is the highest mbrl-lib / ours "
          "ratio any planner making those evaluations could reach here."
    )
    report = {"task": task.name, "plan_step_flags": flags,
              "mbrl_lib": {**theirs, "step_times_s": theirs_times,
                           "meta": {k: v for k, v in theirs_meta.items() if k != "results"}},
              "ours": report_rows}
    return body, report


def main(argv=None) -> int:
    args = parse_args(argv)
    ps.apply_process_settings(args)
    try:  # resolved once: plan_step.py, on the mbrl-lib side, knows no "auto"
        args.device = str(ps.resolve_device(args.device))
    except (RuntimeError, ValueError) as err:
        print(f"compare_mbrl_lib: --device: {err}", file=sys.stderr)
        return 2
    names = [t for t in args.tasks.split(",") if t]
    unknown = [t for t in names if t not in TASK_TITLES]
    if unknown:
        raise ConfigError(f"--tasks: unknown {', '.join(unknown)}; allowed: {', '.join(TASK_TITLES)}")
    tasks, skipped = ps.available_tasks(names, args.preset)
    for name, why in skipped.items():
        print(f"skipping {name}: {why}", file=sys.stderr)
    if not tasks:
        print("compare_mbrl_lib: no task to measure", file=sys.stderr)
        return 1
    # planning_speed's case builder reads these fields.
    ps_args = argparse.Namespace(preset=args.preset, device=args.device, seed=args.seed, override=args.override,
                                 epsilon=args.epsilon)
    for task in tasks:  # every task mirrorable before anything is installed or timed
        plan_step_flags(ps.case_config(task.name, "pets", "fp32", ps_args))
    python = benchlib.mbrl_venv_python(args)
    info = benchlib.machine_info(device=args.device)
    bodies, reports = [], []
    for task in tasks:
        body, report = compare_task(task, args, python, ps_args)
        print(body)
        bodies.append(body)
        reports.append(report)
    benchlib.write_json(args.json, {"machine": info, "command": benchlib.command_line(), "args": vars(args),
                                    "skipped": skipped, "tasks": reports})
    if args.record:
        smoke = args.rounds * args.steps < 20 or args.warmup < 3
        notes = [f"- overrides (both sides): {' '.join(args.override)}"] if args.override else []
        notes += [f"- skipped {name}: {why}" for name, why in skipped.items()]
        title = f"compare_mbrl_lib ({args.preset} preset: {', '.join(t.name for t in tasks)}; device {args.device})"
        benchlib.append_results(title, info, "\n\n".join(bodies), smoke=smoke, notes=notes, path=args.results_md)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ConfigError as err:
        print(f"compare_mbrl_lib: {err}", file=sys.stderr)
        sys.exit(2)
