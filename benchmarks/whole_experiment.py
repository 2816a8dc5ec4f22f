"""The thesis's whole cart-pole experiment, timed: agents x seeds x steps in one `mbexplore sweep`.

    .venv/bin/python benchmarks/whole_experiment.py --record            # icem + bf16, 3 agents x 3 seeds x 3,000
    .venv/bin/python benchmarks/whole_experiment.py --keep /data/exp --workers 2 --record
    .venv/bin/python benchmarks/whole_experiment.py --keep /data/exp --workers 2 --resume --record  # after a kill
    .venv/bin/python benchmarks/whole_experiment.py --preset thesis --override planner.precision=fp32
    .venv/bin/python benchmarks/whole_experiment.py --preset tiny --steps 300 --seeds 0 \\
        --agents pets,explore-random                                    # smoke

Issue 6 asks for the thesis's cart-pole experiment (pets, explore-random,
explore-policy x 3 seeds x 3,000 steps; about 50 hours with the thesis's code
on the 2-core development CPU, ``--thesis-hours``) in at least 20x less wall
time, with returns no worse than the thesis's. This script starts
``python -m mbexplore sweep --tasks cartpole ...`` under a fresh run root,
times it from start to exit, then scores every agent at the thesis's marks
exactly as ``mbexplore report`` does (mean return of the episodes that ended
in the window before the mark, mean over seeds) next to the thesis's own runs.

The default preset is the one we recommend for speed: ``icem`` (8.5x fewer
model evaluations per step than the thesis's CEM) with bf16 planning.

With ``--keep DIR`` the experiment can outlive its process: every 30 s the
time spent so far is written to ``DIR/whole_experiment_segments.json``, and
``--resume`` (same arguments) continues the sweep there, finished runs
skipped, unfinished ones resumed from their checkpoints, and reports the sum
of all segments' times (at most 30 s per interruption go unrecorded; the
steps a killed run redoes after its last checkpoint are counted).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchlib
from mbexplore.analysis.reference import ReferenceRuns, find_reference_dir
from mbexplore.analysis.report import mark_table
from mbexplore.analysis.runs import discover_runs, group_runs
from mbexplore.config import load_config
from mbexplore.runner.build import resolve_device

TASK = "cartpole"
SEGMENTS_FILE = "whole_experiment_segments.json"
HEARTBEAT_S = 30.0
THESIS_HOURS = 50.0  # issue 6: the thesis's code, this experiment, the 2-core development CPU
TARGET_SPEEDUP = 20.0
THESIS_STEPS_AFTER_TRIAL = 3000  # the thesis's cart-pole runs: 3,000 steps after the random trial


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="icem", help="task preset for every run (default icem)")
    p.add_argument("--agents", default="pets,explore-random,explore-policy")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=None, help="train.num_steps (default: the preset's)")
    p.add_argument("--workers", type=int, default=None, help="sweep --workers (default: the sweep's own)")
    p.add_argument("--override", action="append", default=None, metavar="KEY=VALUE",
                   help="config override for every run (default: planner.precision=bf16); repeatable")
    p.add_argument("--thesis-hours", type=float, default=THESIS_HOURS,
                   help=f"the thesis code's wall time for this experiment (default {THESIS_HOURS:g})")
    p.add_argument("--keep", metavar="DIR", help="run root to keep (must not exist yet); default a temporary one")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted experiment in --keep DIR, adding up the time of its segments")
    benchlib.add_record_args(p)
    args = p.parse_args(argv)
    if args.override is None:
        args.override = ["planner.precision=bf16"]
    return args


def sweep_command(args, root: Path) -> list[str]:
    cmd = [sys.executable, "-m", "mbexplore", "sweep", "--tasks", TASK,
           "--agents", *[a for a in args.agents.split(",") if a],
           "--seeds", *[s for s in args.seeds.split(",") if s],
           "--out", str(root), "--preset", args.preset, "--refresh", "60"]
    if args.steps is not None:
        cmd += ["--steps", str(args.steps)]
    if args.workers is not None:
        cmd += ["--workers", str(args.workers)]
    return cmd + list(args.override)


def returns_table(root: Path) -> tuple[str, list[dict]]:
    """The report's marks table on the training-step axis, as markdown and as plain rows."""
    runs = discover_runs(root)
    by_agent = group_runs(runs)[TASK]
    table = mark_table(TASK, by_agent, "train", ReferenceRuns(find_reference_dir()))
    header = ["mark (thesis count)", "training step"]
    for agent in table.agents:
        header += [f"{agent}: mean ± std", f"thesis: {agent}"]
    rows, plain = [], []
    for row in table.rows:
        line = [row.mark.label, row.step]
        for agent in table.agents:
            cell = row.cells.get(agent)
            line.append("-" if cell is None else f"{cell.mean:.1f} ± {cell.std:.1f} (n={cell.n})")
            thesis = row.thesis.get(agent)
            line.append("-" if thesis is None else f"{thesis:.1f}")
            plain.append({"mark": row.mark.label, "agent": agent,
                          "mean": None if cell is None else cell.mean, "thesis": thesis})
        rows.append(line)
    return benchlib.markdown_table(header, rows), plain


def verdict(plain: list[dict]) -> str:
    """Ours against the thesis at the last mark where both have a value, per agent."""
    lines = []
    for agent in dict.fromkeys(r["agent"] for r in plain):
        both = [r for r in plain if r["agent"] == agent and r["mean"] is not None and r["thesis"] is not None]
        if both:
            last = both[-1]
            word = "no worse than" if last["mean"] >= last["thesis"] else "below"
            lines.append(f"- {agent} at mark {last['mark']}: {last['mean']:.1f}, {word} the thesis's {last['thesis']:.1f}")
    return "\n".join(lines) if lines else "(no mark with both ours and the thesis's value)"


def _write_segments(path: Path, segments: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(segments, indent=1))
    os.replace(tmp, path)


def run_sweep_timed(cmd: list[str], segments_path: Path | None,
                    earlier: list[dict]) -> tuple[int, float, bool]:
    """Run the sweep; (exit code, wall seconds of this segment plus the earlier ones, interrupted).

    With ``segments_path`` this segment's time so far is rewritten every
    :data:`HEARTBEAT_S` seconds, so a SIGKILL of this script loses at most that.

    The sweep runs in a session of its own (``benchlib.start_child``). A Ctrl-C,
    SIGTERM or hang-up of this script is passed on to it as one SIGTERM (the
    sweep's Ctrl-C), and the script waits while the sweep stops its workers; a
    second interrupt kills the sweep's whole session at once (its runs resume
    from their checkpoints). A ``kill`` of this script alone used to leave the
    sweep training on, unsupervised and untimed, and the ``--resume`` after it
    then found every run locked by that sweep.
    """
    segment = {"started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "seconds": 0.0, "complete": False}
    start = time.perf_counter()
    if segments_path is not None:
        _write_segments(segments_path, [*earlier, segment])  # --resume finds it even after an early kill
    interrupts = passed_on = 0
    proc: subprocess.Popen | None = None

    def pass_on(signum=None, frame=None):
        # Acts here rather than raising: an exception could land anywhere in the loop
        # below, a second one inside the handling of the first.
        nonlocal interrupts, passed_on
        if signum is not None:
            interrupts += 1
        if proc is None or passed_on == interrupts:
            return  # nothing new, or not started yet: passed on once it is
        passed_on = interrupts
        if interrupts == 1:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # the sweep's Ctrl-C: it stops its workers
        else:
            benchlib.kill_group(proc)  # the sweep and its workers, now

    # An ignored signal stays ignored (SIGHUP under nohup).
    watched = [s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP) if signal.getsignal(s) is not signal.SIG_IGN]
    previous = {sig: signal.signal(sig, pass_on) for sig in watched}
    try:
        proc = benchlib.start_child(cmd)
        pass_on()  # an interrupt that came while it started
        while True:
            try:
                returncode = proc.wait(timeout=HEARTBEAT_S)
                break
            except subprocess.TimeoutExpired:
                if segments_path is not None:
                    segment["seconds"] = time.perf_counter() - start
                    _write_segments(segments_path, [*earlier, segment])
    except BaseException:  # e.g. a full disk under the heartbeat: never leave the sweep running
        if proc is not None:
            benchlib.stop_child(proc, grace_s=120.0)
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    interrupted = interrupts > 0 and returncode != 0  # an interrupt as the sweep finished changes nothing
    segment["seconds"] = time.perf_counter() - start
    segment["complete"] = returncode == 0
    if segments_path is not None:
        _write_segments(segments_path, [*earlier, segment])
    return returncode, sum(s["seconds"] for s in earlier) + segment["seconds"], interrupted


def main(argv=None) -> int:
    args = parse_args(argv)
    earlier: list[dict] = []
    if args.resume:
        if not args.keep or not (Path(args.keep) / SEGMENTS_FILE).exists():
            print(f"--resume needs --keep DIR of an earlier run of this script ({SEGMENTS_FILE} in it)",
                  file=sys.stderr)
            return 2
        earlier = json.loads((Path(args.keep) / SEGMENTS_FILE).read_text())
    elif args.keep and Path(args.keep).exists():
        print(f"--keep {args.keep} exists already; the experiment needs a fresh run root (or --resume)",
              file=sys.stderr)
        return 2
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mbexplore-experiment-")) / "runs"
    segments_path = None
    if args.keep:
        root.mkdir(parents=True, exist_ok=True)
        segments_path = root / SEGMENTS_FILE
    device_name = next((o.split("=", 1)[1] for o in reversed(args.override) if o.startswith("device=")), "auto")
    info = benchlib.machine_info(device=str(resolve_device(device_name)))
    cmd = sweep_command(args, root)
    print(" ".join(cmd), file=sys.stderr)
    if earlier and earlier[-1]["complete"]:
        # The sweep finished in an earlier segment: report it, run nothing.
        returncode, wall_s, segments = 0, sum(s["seconds"] for s in earlier), len(earlier)
    else:
        returncode, wall_s, interrupted = run_sweep_timed(cmd, segments_path, earlier)
        segments = len(earlier) + 1
        if interrupted:
            again = (f"the same command with --resume (--keep {args.keep})" if args.keep
                     else "nothing to continue: without --keep the runs were temporary")
            print(f"interrupted after {wall_s:.0f} s; {again}", file=sys.stderr)
            if not args.keep:
                shutil.rmtree(root.parent, ignore_errors=True)
            return 130
    try:
        if returncode != 0:
            print(f"the sweep failed (exit {returncode}) after {wall_s:.0f} s", file=sys.stderr)
            return 1
        table, plain = returns_table(root)
    finally:
        if not args.keep:
            shutil.rmtree(root.parent, ignore_errors=True)
    speedup = args.thesis_hours * 3600.0 / wall_s
    agents = {a for a in args.agents.split(",") if a}
    # The sweep's own overrides may set the trial (train.trial_length, train.initial_exploration_steps).
    train = load_config(TASK, "pets", preset=args.preset, overrides=list(args.override)).train
    steps = args.steps if args.steps is not None else train.num_steps
    # The thesis's 3,000 steps came after its random trial; our num_steps counts the trial too.
    whole = (agents >= {"pets", "explore-random", "explore-policy"} and len([x for x in args.seeds.split(",") if x]) >= 3
             and steps >= train.random_steps + THESIS_STEPS_AFTER_TRIAL)
    met = ("met" if speedup >= TARGET_SPEEDUP else "not met") if whole else "n/a: not the whole experiment"
    body = (f"The cart-pole experiment as one sweep: `{' '.join(cmd[3:])}`\n\n"
            f"Wall time {wall_s:.0f} s ({wall_s / 3600:.2f} h"
            + (f", the sum of {segments} segments: interrupted, then continued with --resume" if segments > 1 else "")
            + f"); the thesis's code: about {args.thesis_hours:g} h, "
            f"so {speedup:.1f}x (issue 6 target >= {TARGET_SPEEDUP:g}x: {met}).\n\n"
            "Returns at the thesis's marks (per seed the mean return of the episodes ending in the window before "
            "the mark, then mean ± std over seeds; the thesis's columns are its own runs):\n\n"
            + (table if plain else "(no run reached a thesis mark)") + "\n\n" + verdict(plain))
    print(body)
    benchlib.write_json(args.json, {"machine": info, "command": benchlib.command_line(), "sweep": cmd,
                                    "wall_s": wall_s, "segments": segments, "speedup": speedup,
                                    "returns": plain})
    if args.record:
        benchlib.append_results("whole_experiment (cart-pole)", info, body, smoke=not whole, path=args.results_md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
