"""Planning time per step of two versions of the code, side by side: an A/B of a change.

    git worktree add /tmp/before <commit-before>
    .venv/bin/python benchmarks/ab_planning.py --a /tmp/before/src --b src --threads 2
    .venv/bin/python benchmarks/ab_planning.py --a /tmp/before/src --b src \\
        --cases cartpole:pets:fp32,cartpole:explore:bf16 --rounds 3 --steps 8

Each measurement is a fresh process (``--child``) that imports ``mbexplore`` from
one of the two source trees (``PYTHONPATH``), builds the planner exactly as
``planning_speed.py`` does (thesis preset, random-weight model, normalizer fit
on random transitions), plans 2 untimed steps and then ``--steps`` timed ones.
The two trees alternate, case by case and round by round, so a machine that
drifts (other load, frequency) moves both sides alike; the medians over all
rounds are compared. Nothing is recorded: copy the table where it is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
DEFAULT_CASES = "cartpole:pets:fp32,cartpole:pets:bf16,cartpole:explore:bf16,halfcheetah:pets:fp32,halfcheetah:explore:bf16"
AGENTS, PRECISIONS = ("pets", "explore"), ("fp32", "bf16")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--a", metavar="SRC_DIR", help="source tree A (the folder holding mbexplore/)")
    p.add_argument("--b", metavar="SRC_DIR", help="source tree B")
    p.add_argument("--cases", default=DEFAULT_CASES, help="TASK:AGENT:PRECISION,... (agent pets|explore, precision fp32|bf16)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=8, help="timed steps per process")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--child", nargs=3, metavar=("TASK", "AGENT", "PRECISION"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is None:
        for side in ("a", "b"):
            tree = getattr(args, side)
            if tree is None or not (Path(tree) / "mbexplore" / "__init__.py").is_file():
                p.error(f"--{side} must be a source tree holding mbexplore/__init__.py (got {tree})")
        if args.rounds < 1 or args.steps < 1:
            p.error("--rounds and --steps must be >= 1")
        for case in args.cases.split(","):
            parts = case.split(":")
            if len(parts) != 3 or parts[1] not in AGENTS or parts[2] not in PRECISIONS:
                p.error(f"bad case '{case}' (expected TASK:AGENT:PRECISION, agent {'|'.join(AGENTS)}, "
                        f"precision {'|'.join(PRECISIONS)})")
    return args


def child(args) -> int:
    """One process: build one planning case from the mbexplore on sys.path and time it."""
    import types

    import torch

    sys.path.insert(0, str(BENCH_DIR))
    import planning_speed

    import mbexplore
    from mbexplore.runner.allocator import keep_freed_memory

    keep_freed_memory()
    torch.set_num_threads(args.threads)
    task_name, agent, precision = args.child
    tasks, skipped = planning_speed.available_tasks([task_name], "thesis")
    if not tasks:
        print(f"{task_name}: {skipped.get(task_name, 'not available')}", file=sys.stderr)
        return 3
    task = tasks[0]
    data = planning_speed.random_transitions(task, 500, 0)
    settings = types.SimpleNamespace(device="cpu", seed=0, preset="thesis", override=[], epsilon=0.5)
    case = planning_speed.build_planning_case(task, agent, precision, data, settings)
    case.act(2, record=False)
    print(json.dumps({"mbexplore": mbexplore.__file__, "seconds": case.act(args.steps)}))
    return 0


def run_child(args, case: tuple[str, str, str], side: str) -> list[float]:
    """One measuring process on tree ``side``; its step times. Stops the script, with the child's
    own error, if it fails or imported mbexplore from somewhere other than that tree."""
    tree = Path(getattr(args, side)).resolve()
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, __file__, "--child", *case, "--steps", str(args.steps), "--threads", str(args.threads)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    what = f"{':'.join(case)} on --{side} {tree}"
    if proc.returncode != 0:
        raise SystemExit(f"ab_planning: the child for {what} failed (exit {proc.returncode}):\n"
                         f"{proc.stderr[-3000:]}")
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    if not Path(report["mbexplore"]).resolve().is_relative_to(tree):
        raise SystemExit(f"ab_planning: the child for {what} imported mbexplore from {report['mbexplore']} "
                         "(an installed copy ahead of PYTHONPATH?), not from that tree")
    return report["seconds"]


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child is not None:
        return child(args)
    cases = [tuple(c.split(":")) for c in args.cases.split(",")]
    sys.path.insert(0, str(BENCH_DIR))
    import planning_speed

    _, skipped = planning_speed.available_tasks(sorted({case[0] for case in cases}), "thesis")
    for name, why in skipped.items():
        print(f"skipping the {name} cases: {why}", file=sys.stderr)
    cases = [case for case in cases if case[0] not in skipped]
    if not cases:
        print("ab_planning: no case to measure", file=sys.stderr)
        return 1
    times: dict[tuple, list[float]] = {(case, side): [] for case in cases for side in "ab"}
    for round_ in range(args.rounds):
        for case in cases:
            for side in "ab":
                times[(case, side)] += run_child(args, case, side)
        print(f"round {round_ + 1}/{args.rounds} done", file=sys.stderr)
    print(f"A = {args.a}, B = {args.b}; {args.rounds} rounds x {args.steps} steps per side, {args.threads} threads\n")
    print("| case | A median ms | B median ms | A / B |")
    print("|---|---|---|---|")
    for case in cases:
        a, b = (statistics.median(times[(case, side)]) * 1e3 for side in "ab")
        print(f"| {' '.join(case)} | {a:.1f} | {b:.1f} | {a / b:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
