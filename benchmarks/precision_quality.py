"""Does reduced-precision planning cost plan quality on a trained model? (bf16 against fp32)

For a run directory's model (a checkpoint ``model_<step>.pt``, or the model of
the latest saved state), the planner optimises action sequences from the same
states twice per planner seed, once planning in fp32 and once in the reduced
precision, with the same random draws. Every resulting plan is then scored by
the *fp32* model (``--score-particles`` particles, the same noise for every
plan of a state), so both precisions are judged by one yardstick: the
expected return the full-precision model predicts for the plan.

The states: reset the task's environment with seeds ``--env-seed + i`` and
take a random number (0 to ``--random-steps``) of uniformly random actions, so
the states spread over the start of an episode.

Reported: each plan's fp32-model value, and over all plans the mean and
median of (reduced - fp32), next to the spread between two planner seeds of
the same precision (what "no worse" has to be measured against).

    .venv/bin/python benchmarks/precision_quality.py RUN_DIR [--checkpoint STEP] [--states 8]
        [--seeds 2] [--precision bf16] [--threads 1] [--record]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import benchlib


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--checkpoint", type=int, default=None,
                   help="model_<STEP>.pt to load (default: the model of checkpoints/state.pt)")
    p.add_argument("--states", type=int, default=8)
    p.add_argument("--seeds", type=int, default=2, help="planner seeds per state and precision")
    p.add_argument("--precision", default="bf16", choices=("bf16", "fp16"))
    p.add_argument("--score-particles", type=int, default=500)
    p.add_argument("--random-steps", type=int, default=20)
    p.add_argument("--env-seed", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    benchlib.add_record_args(p)
    return p.parse_args(argv)


def load_model_state(run_dir: Path, checkpoint: int | None) -> tuple[dict, int]:
    """The model's state dict and its step, from a checkpoint or the latest saved state."""
    if checkpoint is not None:
        path = run_dir / "checkpoints" / f"model_{checkpoint:08d}.pt"
        if not path.is_file():
            sys.exit(f"precision_quality: {path} does not exist")
        return torch.load(path, map_location="cpu", weights_only=True)["model"], checkpoint
    path = run_dir / "checkpoints" / "state.pt"
    if not path.is_file():
        sys.exit(f"precision_quality: {path} does not exist (give --checkpoint STEP)")
    state = torch.load(path, map_location="cpu", weights_only=False)
    return state["model"], int(state["env_step"])


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from mbexplore.analysis.evaluate import evaluation_config
    from mbexplore.config import load_run_config
    from mbexplore.planning.trajectory_sampling import TrajectorySampler
    from mbexplore.runner.build import build_model, build_mpc_agent, seeded_generator
    from mbexplore.tasks import get_task

    config = load_run_config(args.run_dir / "config.yaml")
    task = get_task(config.task, config.train.trial_length)
    model_state, step = load_model_state(args.run_dir, args.checkpoint)
    env = task.make_env()
    low, high = env.action_space.low, env.action_space.high
    device = torch.device("cpu")

    agents, models = {}, {}
    for precision in ("fp32", args.precision):
        cfg = evaluation_config(config, [f"planner.precision={precision}"], "cpu")
        model = build_model(cfg, task, device, seeded_generator(np.random.SeedSequence(0), device))
        model.load_state_dict(model_state)
        model.eval()
        generator = torch.Generator()
        agents[precision] = (build_mpc_agent(cfg, task, model, low, high, generator), generator)
        models[precision] = model
    score_generator = torch.Generator()
    scorer = TrajectorySampler(models["fp32"], task.reward_fn, task.termination_fn, args.score_particles,
                               score_generator)

    rng = np.random.default_rng(args.env_seed)
    rows, values, plan_seconds = [], {p: [] for p in agents}, {p: [] for p in agents}
    for i in range(args.states):
        obs, _ = env.reset(seed=args.env_seed + i)
        for _ in range(int(rng.integers(0, args.random_steps + 1))):
            obs, *_ = env.step(rng.uniform(low, high).astype(np.float32))
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        row = [i]
        for precision, (agent, generator) in agents.items():
            for s in range(args.seeds):
                generator.manual_seed(1000 * i + s)
                agent.reset()
                start = time.perf_counter()
                plan = agent.plan_actions(obs)
                plan_seconds[precision].append(time.perf_counter() - start)
                score_generator.manual_seed(7 + i)  # common random numbers for every plan of this state
                value = float(scorer.evaluate(obs_t, plan.float()[None])[0])
                values[precision].append(value)
                row.append(f"{value:.4f}")
        rows.append(row)
        print(" ".join(map(str, row)), flush=True)

    reduced = args.precision
    diffs = np.array(values[reduced]) - np.array(values["fp32"])
    # two planner seeds of one precision on one state: how much a plan moves by chance
    fp32 = np.array(values["fp32"]).reshape(args.states, args.seeds)
    seed_spread = np.abs(fp32[:, 1:] - fp32[:, :1]).ravel() if args.seeds > 1 else np.array([np.nan])
    summary = {
        "run_dir": str(args.run_dir), "step": step, "task": config.task, "agent": config.agent,
        "precision": reduced, "states": args.states, "seeds": args.seeds,
        "mean_value_fp32": float(np.mean(values["fp32"])), f"mean_value_{reduced}": float(np.mean(values[reduced])),
        "mean_diff": float(diffs.mean()), "median_diff": float(np.median(diffs)),
        "median_abs_seed_spread_fp32": float(np.median(seed_spread)),
        "median_plan_s": {p: statistics.median(t) for p, t in plan_seconds.items()},
        "values": values,
    }
    header = ["state", *[f"{p} seed {s}" for p in agents for s in range(args.seeds)]]
    body = "\n".join([
        f"Plans of `{config.task}` / `{config.agent}` at step {step} ({args.run_dir}), scored by the fp32 model "
        f"({args.score_particles} particles, common random numbers per state); {args.states} states x "
        f"{args.seeds} planner seeds; torch threads {args.threads}",
        "",
        benchlib.markdown_table(header, rows),
        "",
        f"- mean fp32-model value of the plans: fp32 {summary['mean_value_fp32']:.4f}, "
        f"{reduced} {summary[f'mean_value_{reduced}']:.4f}",
        f"- {reduced} - fp32 per plan: mean {summary['mean_diff']:.4f}, median {summary['median_diff']:.4f}; "
        f"median |seed 1 - seed 0| in fp32: {summary['median_abs_seed_spread_fp32']:.4f}",
        f"- median planning time per step: " + ", ".join(
            f"{p} {benchlib.fmt_ms(t)} ms" for p, t in summary["median_plan_s"].items()),
    ])
    print(body)
    benchlib.write_json(args.json, summary)
    if args.record:
        benchlib.append_results(f"precision_quality ({config.task}, {config.agent}, step {step})",
                                benchlib.machine_info(), body, smoke=args.states < 4, path=args.results_md)


if __name__ == "__main__":
    main()
