"""Wall-clock time from starting `mbexplore train cartpole` to its first 200-return episode.

    .venv/bin/python benchmarks/time_to_solve.py                       # pets, thesis preset, seeds 0,1,2
    .venv/bin/python benchmarks/time_to_solve.py --preset icem --seeds 0,1,2 --record
    .venv/bin/python benchmarks/time_to_solve.py --with-mbrl-lib       # and mbrl-lib's own PETS, same seeds
    .venv/bin/python benchmarks/time_to_solve.py --seeds 0 --steps 210 --timeout 120 \\
        --override planner.population_size=20                       # smoke

For each seed, starts ``python -m mbexplore train cartpole --agent A --seed S
--preset P --steps N --quiet --out DIR [key=value ...]`` as a subprocess,
polls DIR/results.csv (appended one row per episode; a row cut off mid-write
is skipped until it is whole) every ``--poll`` seconds, and stops the run at the first episode whose return
reaches ``--target``. The time counted is from the subprocess's start
(interpreter start-up and imports included) to the poll that sees that row;
the run's own ``wall_time`` column for the episode is reported beside it.

With ``--with-mbrl-lib`` it also runs ``benchmarks/mbrl_lib/time_to_solve.py``
(mbrl-lib's own PETS with its own cart-pole preset, in the mbrl-lib virtualenv,
which is created first if missing) for the same seeds, alternating with ours
seed by seed, and reports the ratio of the medians (mbrl-lib / ours). This is
the issue's comparison as a new user meets it, each library at its own
cart-pole preset: the hyperparameters differ (mbrl-lib's preset has 7 ensemble
members and a 5,000-step cap), unlike the planning comparisons of
``compare_mbrl_lib.py``. Both sides run on the same device (``--device``).

A Ctrl-C, SIGTERM or hang-up stops the run in progress (each side's runs sit
in sessions of their own and are stopped by this script) and exits 130.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchlib

MBRL_TTS = benchlib.BENCH_DIR / "mbrl_lib" / "time_to_solve.py"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--agent", default="pets")
    p.add_argument("--preset", default="thesis")
    p.add_argument("--steps", type=int, default=None,
                   help="cap on environment steps (train.num_steps; default: the preset's, 3,200 for thesis and icem)")
    p.add_argument("--target", type=float, default=200.0, help="episode return that counts as solved (default 200)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per seed before giving up (default 3600)")
    p.add_argument("--poll", type=float, default=0.5, help="seconds between looks at results.csv (default 0.5)")
    p.add_argument("--device", default="auto",
                   help="where both sides' models run (default auto: CUDA if present, else the CPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="OMP_NUM_THREADS / MKL_NUM_THREADS for the runs (default: unset, torch's own)")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for mbexplore train (repeatable)")
    p.add_argument("--keep", metavar="DIR", help="keep the run directories under DIR")
    p.add_argument("--with-mbrl-lib", action="store_true", help="also time mbrl-lib's own PETS on the same seeds")
    benchlib.add_mbrl_venv_args(p)
    p.add_argument("--mbrl-override", action="append", default=[], metavar="KEY=VALUE",
                   help="hydra override for the mbrl-lib side (repeatable; e.g. for a smoke run)")
    benchlib.add_record_args(p)
    args = p.parse_args(argv)
    from mbexplore.config import load_config
    from mbexplore.runner.build import resolve_device

    if args.steps is None:
        args.steps = load_config("cartpole", args.agent, preset=args.preset).train.num_steps
    try:  # resolved once here, so that both sides run on the same device
        args.device = str(resolve_device(args.device))
    except (RuntimeError, ValueError) as err:
        p.error(f"--device: {err}")
    return args


def child_env(threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    return env


def read_episodes(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = []
        for row in csv.DictReader(f):
            try:
                rows.append({"env_step": int(row["env_step"]), "episode": int(row["episode"]),
                             "episode_reward": float(row["episode_reward"]), "wall_time": float(row["wall_time"])})
            except (KeyError, TypeError, ValueError):
                continue
        return rows


def solve_ours(args, seed: int, root: Path) -> dict:
    run_dir = root / f"seed_{seed}"
    cmd = [sys.executable, "-m", "mbexplore", "train", "cartpole", "--agent", args.agent, "--seed", str(seed),
           "--preset", args.preset, "--steps", str(args.steps), "--out", str(run_dir), "--overwrite", "--quiet"]
    cmd += ["--device", args.device, *args.override]
    log_path = root / f"seed_{seed}.log"
    result = {"seed": seed, "solved": False, "wall_s": None, "env_step": None, "episode": None,
              "run_wall_time_s": None, "episodes": 0, "best_return": None, "exit": None}
    with log_path.open("w") as log:
        start = time.perf_counter()
        proc = None
        try:
            proc = benchlib.start_child(cmd, stdout=log, stderr=subprocess.STDOUT, env=child_env(args.threads))
            while True:
                rows = read_episodes(run_dir / "results.csv")
                result["episodes"] = len(rows)
                if rows:
                    result["best_return"] = max(r["episode_reward"] for r in rows)
                hit = next((r for r in rows if r["episode_reward"] >= args.target), None)
                if hit is not None:
                    result.update(solved=True, wall_s=time.perf_counter() - start, env_step=hit["env_step"],
                                  episode=hit["episode"], run_wall_time_s=hit["wall_time"])
                    break
                if proc.poll() is not None:
                    result["exit"] = proc.returncode
                    break
                if time.perf_counter() - start > args.timeout:
                    result["exit"] = "timeout"
                    break
                time.sleep(args.poll)
        finally:
            if proc is not None:
                benchlib.stop_child(proc)  # SIGTERM: mbexplore's Ctrl-C path, exits cleanly
    if not result["solved"]:
        result["elapsed_s"] = time.perf_counter() - start
        if result["exit"] not in (0, "timeout"):
            result["log_tail"] = log_path.read_text()[-2000:]
    return result


def solve_mbrl(args, seed: int, root: Path, python: Path) -> dict:
    out_json = root / f"mbrl_seed_{seed}.json"
    cmd = [str(python), str(MBRL_TTS), "--seeds", str(seed), "--target", str(args.target), "--timeout",
           str(args.timeout), "--poll", str(args.poll), "--device", args.device, "--json", str(out_json)]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    for item in args.mbrl_override:
        cmd += ["--override", item]
    err_path = root / f"mbrl_seed_{seed}.stderr"
    with err_path.open("w") as err:
        proc = None
        try:
            proc = benchlib.start_child(cmd, stdout=subprocess.DEVNULL, stderr=err, env=child_env(args.threads))
            returncode = proc.wait()
        finally:
            if proc is not None:  # SIGTERM: the mbrl-lib script then stops its own worker before it exits
                benchlib.stop_child(proc, grace_s=30.0)
    if returncode != 0 or not out_json.exists():
        raise RuntimeError(f"mbrl_lib/time_to_solve.py failed ({returncode}):\n{err_path.read_text()[-3000:]}")
    return json.loads(out_json.read_text())["results"][0]


def median_or_none(results: list[dict]) -> float | None:
    """The median over seeds when every seed solved; None otherwise (an unsolved seed has no time)."""
    if results and all(r["solved"] for r in results):
        return statistics.median(r["wall_s"] for r in results)
    return None


def describe(r: dict) -> str:
    if r["solved"]:
        return f"solved in {r['wall_s']:.1f} s (episode ending at env step {r['env_step']})"
    return f"not solved (exit {r['exit']}, best return {r['best_return']}, {r['episodes']} episodes)"


def run_seeds(args, seeds: list[int], root: Path, mbrl_python: Path | None,
              ours: list[dict], theirs: list[dict]) -> None:
    """Each seed on both sides, the order alternating seed by seed; results appended to ``ours``/``theirs``."""
    for i, seed in enumerate(seeds):
        order = ["ours", "mbrl"] if i % 2 == 0 else ["mbrl", "ours"]
        for side in order:
            if side == "ours":
                r = solve_ours(args, seed, root)
                ours.append(r)
                print(f"mbexplore seed {seed}: {describe(r)}", file=sys.stderr)
                if "log_tail" in r:
                    print(r["log_tail"], file=sys.stderr)
            elif mbrl_python is not None:
                r = solve_mbrl(args, seed, root, mbrl_python)
                theirs.append(r)
                print(f"mbrl-lib  seed {seed}: {describe(r)}", file=sys.stderr)


def main(argv=None) -> int:
    args = parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mbexplore-tts-"))
    root.mkdir(parents=True, exist_ok=True)
    import torch  # for the machine description only; the runs are subprocesses

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    info = benchlib.machine_info(device=args.device)
    mbrl_python = benchlib.mbrl_venv_python(args) if args.with_mbrl_lib else None
    ours, theirs = [], []
    try:
        with benchlib.signals_as_interrupt():
            run_seeds(args, seeds, root, mbrl_python, ours, theirs)
    except KeyboardInterrupt:
        print(f"time_to_solve: interrupted; {len(ours)} of our runs and {len(theirs)} of mbrl-lib's were "
              "done, nothing recorded", file=sys.stderr)
        return 130
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    ours.sort(key=lambda r: r["seed"])
    theirs.sort(key=lambda r: r["seed"])
    fmt_s = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
    rows = [["mbexplore", r["seed"], "yes" if r["solved"] else "no", fmt_s(r["wall_s"]), r["env_step"] or "-",
             fmt_s(r["run_wall_time_s"]), fmt_s(r["best_return"])] for r in ours]
    rows += [["mbrl-lib", r["seed"], "yes" if r["solved"] else "no", fmt_s(r["wall_s"]), r["env_step"] or "-",
              "-", fmt_s(r["best_return"])] for r in theirs]
    med_ours, med_theirs = median_or_none(ours), median_or_none(theirs)
    desc = (f"`mbexplore train cartpole --agent {args.agent} --preset {args.preset} --steps {args.steps} "
            f"--device {args.device}" + (" " + " ".join(args.override) if args.override else "") + "`")
    body = (f"Time to the first episode with return >= {args.target:g}: {desc}"
            + (" against mbrl-lib 0.2.0's PETS with its own pets_cartpole preset, on the same device"
               + (f" (overrides: {' '.join(args.mbrl_override)})" if args.mbrl_override else "")
               if args.with_mbrl_lib else "")
            + "\n\n" + benchlib.markdown_table(
                ["library", "seed", "solved", "wall s to solve", "env step", "run's own wall_time s", "best return"],
                rows)
            + f"\n\nmbexplore median: {fmt_s(med_ours)} s"
            + (f"; mbrl-lib median: {fmt_s(med_theirs)} s" if args.with_mbrl_lib else "")
            + (f"; mbrl-lib / mbexplore: {med_theirs / med_ours:.1f}x" if med_ours and med_theirs else "")
            + " (a median is given only when every seed solved). mbexplore's env step counts the random "
              "trial; mbrl-lib's does not (its initial random steps are outside its step counter).")
    print(body)
    report = {"machine": info, "command": benchlib.command_line(), "args": vars(args), "mbexplore": ours,
              "mbrl_lib": theirs, "median_s": med_ours, "mbrl_lib_median_s": med_theirs}
    benchlib.write_json(args.json, report)
    if args.record:
        notes = [] if args.threads is None else [f"- OMP_NUM_THREADS={args.threads} for the runs"]
        benchlib.append_results("time_to_solve", info, body, smoke=len(seeds) < 3 or args.steps < 1000,
                                notes=notes, path=args.results_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
