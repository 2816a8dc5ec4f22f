"""The analysis subcommands of ``mbexplore`` (loaded by :data:`mbexplore.cli.COMMAND_MODULES`).

    mbexplore evaluate RUN_DIR... [--checkpoint STEP|all|final] [--episodes N] [--task VARIANT] [--seed S] [planner.key=value ...]
    mbexplore uncertainty RUN_DIR... [--data-dir DIR] [--d-unc-of EXPLORE_RUN]
    mbexplore sweep --tasks T... --agents A... --seeds S... --out RUN_ROOT [--backend local|ray] [key=value ...]
    mbexplore plot RUN_ROOT --out DIR [--x train|total] [--no-reference] [--reference-dir PATH]
    mbexplore report RUN_ROOT --out report.html [--x train|total] [--no-reference] [--reference-dir PATH]

Every problem with the input is one line on stderr, exit status 2, and
nothing written.
"""

from __future__ import annotations

import math
import os
import shlex
import sys
from pathlib import Path

from mbexplore.analysis.runs import AnalysisError
from mbexplore.config import DEVICES, ConfigError, device_argument
from mbexplore.runner.run_dir import atomic_write_text


def _fail(message: str) -> int:
    print(f"mbexplore: error: {message}", file=sys.stderr)
    return 2


def _say(args, message: str) -> None:
    if not getattr(args, "quiet", False):
        print(message, flush=True)


def _split_overrides(items) -> tuple[list[str], list[str]]:
    """(plain items, key=value overrides), in their order. An item with ``=`` that names an
    existing path is a path (ablation folders are often called ``lr=1e-3``)."""
    items = list(items or [])
    is_override = [("=" in i and not Path(i).exists()) for i in items]
    return ([i for i, o in zip(items, is_override) if not o], [i for i, o in zip(items, is_override) if o])


def _set_threads(args) -> None:
    if args.threads is None:
        return
    if args.threads < 1:
        raise AnalysisError(f"--threads must be >= 1 (got {args.threads})")
    import torch

    torch.set_num_threads(args.threads)


def _load_runs(paths):
    from mbexplore.analysis.runs import load_run

    if not paths:
        raise AnalysisError("no RUN_DIR given")
    return [load_run(p) for p in paths]


def _reference(args):
    from mbexplore.analysis.reference import ReferenceRuns, find_reference_dir

    if args.no_reference:
        return None
    root = find_reference_dir(args.reference_dir)
    if not root.is_dir():
        raise AnalysisError(f"reference dir '{root}' does not exist (give --reference-dir PATH, or --no-reference)")
    return ReferenceRuns(root)


# ----------------------------------------------------------------------------- handlers


def cmd_evaluate(args) -> int:
    """Checkpoint returns planning with PETS (no exploration) -> evaluation.csv in each run."""
    from mbexplore.analysis.evaluate import check_checkpoints_load, evaluate_run, plan_evaluation

    try:
        paths, overrides = _split_overrides(args.items)
        if args.episodes < 1:
            raise AnalysisError(f"--episodes must be >= 1 (got {args.episodes})")
        if args.seed < 0:
            raise AnalysisError(f"--seed must be >= 0 (got {args.seed})")
        _set_threads(args)
        runs = _load_runs(paths)
        for run in runs:  # evaluation.csv goes into the run: checked before hours of episodes
            _check_writable_location(run.path, "RUN_DIR")
        plans = [plan_evaluation(run, args.checkpoint, args.variants or [], overrides, args.device) for run in runs]
        for plan in plans:  # every checkpoint to be played loads, in every run, before any episode
            check_checkpoints_load(plan, args.episodes, args.seed, args.skip_done)
        for plan in plans:
            evaluate_run(plan, args.episodes, args.seed, report=lambda line: _say(args, line),
                         skip_done=args.skip_done)
            _say(args, f"wrote {plan.run.path / 'evaluation.csv'}")
    except (AnalysisError, ConfigError) as err:
        return _fail(str(err))
    except OSError as err:  # e.g. the disk filled up; each finished checkpoint's rows are kept (--skip-done)
        return _fail(f"cannot write the evaluation: {err}")
    return 0


def cmd_uncertainty(args) -> int:
    """Eq. 3.4 of every checkpoint on one random-policy dataset per task -> checkpoint_uncertainty.csv."""
    from mbexplore.analysis.uncertainty import checkpoint_uncertainties, default_data_dir

    try:
        paths, overrides = _split_overrides(args.items)
        if overrides:
            raise AnalysisError(f"unexpected override '{overrides[0]}' (uncertainty takes run directories only)")
        if args.trajectories is not None and args.trajectories < 1:
            raise AnalysisError(f"--trajectories must be >= 1 (got {args.trajectories})")
        if args.data_seed is not None and args.data_seed < 0:
            raise AnalysisError(f"--data-seed must be >= 0 (got {args.data_seed})")
        if args.d_unc_of and (args.trajectories is not None or args.data_seed is not None):
            raise AnalysisError("--trajectories and --data-seed shape a random-policy dataset; "
                                "--d-unc-of scores on the D_unc of a run instead (use one or the other)")
        _set_threads(args)
        runs = _load_runs(paths)
        source = _load_runs([args.d_unc_of])[0] if args.d_unc_of else None
        # Where the datasets and each run's scores go, checked before anything is collected.
        _check_writable_location(Path(args.data_dir) if args.data_dir else default_data_dir(runs), "--data-dir")
        for run in runs:
            _check_writable_location(run.path, "RUN_DIR")
        checkpoint_uncertainties(runs, data_dir=args.data_dir, trajectories=args.trajectories,
                                 data_seed=args.data_seed, device=args.device, report=lambda line: _say(args, line),
                                 d_unc_of=source)
    except (AnalysisError, ConfigError) as err:
        return _fail(str(err))
    except OSError as err:  # e.g. the disk filled up: every file is written whole or not at all
        return _fail(f"cannot write the model uncertainties: {err}")
    return 0


def cmd_sweep(args) -> int:
    """Run (or continue) a grid of runs with a live progress table."""
    from mbexplore.analysis import sweep

    try:
        tasks, task_overrides = _split_overrides(args.tasks)
        agents, agent_overrides = _split_overrides(args.agents)
        seed_items, seed_overrides = _split_overrides(args.seeds)
        overrides = task_overrides + agent_overrides + seed_overrides + _split_overrides(args.items)[1]
        stray = _split_overrides(args.items)[0]
        if stray:
            raise AnalysisError(f"unexpected argument '{stray[0]}' (overrides are key=value, e.g. planner.horizon=20)")
        seeds = sweep.parse_seeds(seed_items)
        _check_writable_location(Path(args.out), "--out")  # one line now, not one failure per run later
        if args.max_retries < 0 or not math.isfinite(args.refresh) or args.refresh <= 0:
            raise AnalysisError(f"--max-retries must be >= 0 and --refresh a number of seconds > 0 "
                                f"(got {args.max_retries}, {args.refresh})")
        if args.backend == "local":
            for flag, value in (("--address", args.address), ("--gpus-per-run", args.gpus_per_run),
                                ("--cpus-per-run", args.cpus_per_run)):
                if value is not None:
                    raise AnalysisError(f"{flag} applies to --backend ray (the local backend uses --workers)")
            workers = args.workers if args.workers is not None else sweep.default_workers()
            if workers < 1:
                raise AnalysisError(f"--workers must be >= 1 (got {workers})")
            cores = sweep.available_cores()
            threads = max(1, cores // workers)
            if workers > cores:
                print(f"mbexplore: warning: --workers {workers} on {cores} core{'s' if cores != 1 else ''}: "
                      "the runs share cores and each goes slower (results are unchanged)", file=sys.stderr)
        else:
            if args.workers is not None:
                raise AnalysisError("--workers applies to --backend local (Ray places runs by --cpus-per-run and --gpus-per-run)")
            cpus = 1.0 if args.cpus_per_run is None else args.cpus_per_run
            gpus = 0.0 if args.gpus_per_run is None else args.gpus_per_run
            if not (math.isfinite(cpus) and math.isfinite(gpus)) or cpus <= 0 or gpus < 0:
                raise AnalysisError(f"--cpus-per-run must be a number > 0 and --gpus-per-run one >= 0 (got {cpus}, {gpus})")
            sweep.import_ray(private=not args.address)
            threads = max(1, int(cpus))
        warn = lambda line: print(f"mbexplore: warning: {line}", file=sys.stderr)  # noqa: E731
        jobs = sweep.plan_sweep(tasks, agents, seeds, args.out, preset=args.preset, steps=args.steps,
                                overrides=overrides, threads=threads, until=args.until, warn=warn)
    except (AnalysisError, ConfigError) as err:
        return _fail(str(err))
    except KeyboardInterrupt:  # while Ray starts or the grid is checked: no run has started
        print("\ninterrupted before any run started", file=sys.stderr)
        return 130

    table = sweep.ProgressTable(jobs)
    where = (f"local, {workers} at a time, {threads} torch thread{'s' if threads != 1 else ''} each"
             if args.backend == "local" else f"ray ({args.address or 'private instance on 127.0.0.1'})")
    spread_over = sweep.local_gpus() if args.backend == "local" else []
    if len(spread_over) > 1 and any(job.config.get("device", "auto") in ("auto", "cuda") for job in jobs):
        where += f", the runs spread over GPUs {', '.join(spread_over)}"
    stage = f"; every run stops at step {args.until} (--until)" if args.until is not None else ""
    print(f"sweep: {len(jobs)} run{'s' if len(jobs) != 1 else ''} under {Path(args.out).resolve()} ({where}){stage}",
          flush=True)
    try:
        if args.backend == "local":
            sweep.run_local(jobs, workers, table, refresh=args.refresh)
        else:
            sweep.run_ray(jobs, table, address=args.address, cpus_per_run=cpus, gpus_per_run=gpus,
                          max_retries=args.max_retries, refresh=args.refresh)
    except AnalysisError as err:  # e.g. a private Ray instance that did not stay on loopback
        return _fail(str(err))
    except KeyboardInterrupt:
        print("\ninterrupted; run the same sweep command again to continue (runs resume from their checkpoints)",
              file=sys.stderr)
        return 130
    for row in table.failures:
        print(f"mbexplore: run {row.job.run_dir} failed: {row.error}", file=sys.stderr)
    return 1 if table.failures else 0


def cmd_plot(args) -> int:
    """The chapter-5 figure set of a run root, as PNG and PDF."""
    from mbexplore.analysis.plots import make_figures
    from mbexplore.analysis.runs import discover_runs

    try:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise AnalysisError(f"--out {out} is a file; give a folder for the figures")
        _check_writable_location(out, "--out")
        reference = _reference(args)
        _check_smooth(args)
        runs = discover_runs(args.root)
    except (AnalysisError, ConfigError) as err:
        return _fail(str(err))
    try:
        figures = make_figures(runs, args.x, reference, smoothing=args.smooth)  # reads the reference files
    except AnalysisError as err:
        return _fail(str(err))
    if not figures:
        return _fail(f"the runs under {args.root} have no data to plot yet (no finished episode)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        earlier = _figures_written_before(out)
        # Listed before any is written, so a plot that fails midway leaves every
        # figure it may have written on the list for the next plot to clear.
        coming = [f"{figure.name}.{fmt}" for figure in figures for fmt in ("png", "pdf")]
        atomic_write_text(out / FIGURE_LIST, "".join(f"{name}\n" for name in sorted(earlier | set(coming))))
        for figure in figures:
            figure.save(out)
            _say(args, f"wrote {out / figure.name}.png and .pdf")
            for warning in figure.warnings:
                print(f"mbexplore: warning: {figure.name}: {warning}", file=sys.stderr)
        # Figures an earlier `mbexplore plot` wrote here that this one did not (a task
        # or a kind of data no longer under the root) would otherwise sit beside the
        # new set as if current. Only files named in the list are removed.
        for name in sorted(earlier - set(coming)):
            if (out / name).is_file():
                (out / name).unlink()
                _say(args, f"removed {out / name} (an earlier plot's; not in this one)")
        atomic_write_text(out / FIGURE_LIST, "".join(f"{name}\n" for name in coming))
    except OSError as err:  # e.g. the disk filled up: each figure is written whole or not at all
        return _fail(f"cannot write the figures to {out}: {err}")
    return 0


FIGURE_LIST = ".mbexplore-figures"
"""The file in a ``plot --out`` folder naming the figures the last plot wrote there."""


def _figures_written_before(out: Path) -> set[str]:
    """The figure file names the last ``mbexplore plot`` into ``out`` listed (plain names only)."""
    try:
        lines = (out / FIGURE_LIST).read_text().splitlines()
    except (FileNotFoundError, UnicodeDecodeError):
        return set()
    return {name for name in lines if name and name == Path(name).name and name.endswith((".png", ".pdf"))}


def _add_smooth_option(parser) -> None:
    parser.add_argument("--smooth", type=float, default=2.0, metavar="SIGMA",
                        help="Gaussian smoothing of the training curves: its std in grid points, 200 across the x range "
                             "(about 0.5%% of it each; default 2; 0 = none)")


def _check_smooth(args) -> None:
    if not (math.isfinite(args.smooth) and args.smooth >= 0):
        raise AnalysisError(f"--smooth must be a number >= 0 (got {args.smooth})")


def _check_writable_location(path: Path, flag: str) -> None:
    """The nearest existing folder at or above ``path`` is a writable folder, checked before any
    work, so that writing the results cannot fail after it."""
    for place in (path, *path.parents):
        if place.exists():
            if not place.is_dir():
                raise AnalysisError(f"{flag} {path}: {place} is a file, not a folder")
            if not os.access(place, os.W_OK):
                raise AnalysisError(f"{flag} {path}: the folder {place} is not writable")
            return


def _report_command(args) -> str:
    """The command that makes this report again, from the parsed arguments (however it was called)."""
    words = ["mbexplore", "report", str(args.root), "--out", str(args.out), "--x", args.x]
    if args.no_reference:
        words.append("--no-reference")
    elif args.reference_dir:
        words += ["--reference-dir", str(args.reference_dir)]
    words += ["--smooth", f"{args.smooth:g}"]
    return shlex.join(words)


def cmd_report(args) -> int:
    """One self-contained HTML report: figures, tables at the thesis's marks, configs."""
    from mbexplore.analysis.report import build_report, write_report
    from mbexplore.analysis.runs import discover_runs

    try:
        out = Path(args.out)
        if out.is_dir():
            raise AnalysisError(f"--out {out} is a folder; give a file name such as report.html")
        _check_writable_location(out.parent, "--out")
        reference = _reference(args)
        _check_smooth(args)
        runs = discover_runs(args.root)
    except (AnalysisError, ConfigError) as err:
        return _fail(str(err))
    command = _report_command(args)
    try:
        report = build_report(runs, root=Path(args.root), command=command, x_axis=args.x, reference=reference,
                              smoothing=args.smooth)
    except AnalysisError as err:  # a thesis reference file that cannot be read
        return _fail(str(err))
    try:
        write_report(report, out)
    except OSError as err:
        return _fail(f"cannot write the report to {out}: {err}")
    _say(args, f"wrote {out} ({len(report.figures)} figures, {len(runs)} runs)")
    return 0


# ----------------------------------------------------------------------------- parsers


def _add_reference_options(parser) -> None:
    parser.add_argument("--x", choices=["train", "total"], default="train",
                        help="x axis: training steps, or every environment interaction (D_unc included)")
    parser.add_argument("--no-reference", action="store_true", help="leave out the thesis's curves")
    parser.add_argument("--reference-dir", metavar="PATH",
                        help="the thesis's runs (default: $MBEXPLORE_REFERENCE_DIR, ../shared/reference/thesis_runs "
                             "next to the repository, else the copy shipped with mbexplore)")


def register(subparsers) -> None:
    """Add evaluate, uncertainty, sweep, plot and report to the ``mbexplore`` command line."""
    evaluate = subparsers.add_parser(
        "evaluate", help="return of checkpoint models planning with PETS (no exploration)",
        description="Evaluate model checkpoints with PETS planning (no exploration) on the task or a reward "
                    "variant; writes evaluation.csv in each run directory.")
    evaluate.add_argument("items", nargs="+", metavar="RUN_DIR [planner.key=value ...]",
                          help="run directories, then planner overrides for the evaluation")
    evaluate.add_argument("--checkpoint", default="final", metavar="STEP|all|final",
                          help="which checkpoints: a step (or steps, comma-separated), all, or final (default)")
    evaluate.add_argument("--episodes", type=int, default=3, help="episodes per checkpoint and variant (default 3)")
    evaluate.add_argument("--task", dest="variants", action="append", metavar="VARIANT",
                          help="reward variant (default: the task's own, 'default'); repeat it, or 'all'")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes (default 0)")
    evaluate.add_argument("--skip-done", action="store_true",
                          help="skip checkpoints and variants that evaluation.csv already holds with these "
                               "--episodes (or more) of this --seed, e.g. to continue an interrupted evaluation")
    evaluate.add_argument("--device", type=device_argument, default=None,
                          help=f"where the model runs: {DEVICES} (default: the run's setting)")
    evaluate.add_argument("--threads", type=int, metavar="N", help="CPU threads for torch (default: torch's choice)")
    evaluate.add_argument("--quiet", action="store_true")
    evaluate.set_defaults(handler=cmd_evaluate)

    uncertainty = subparsers.add_parser(
        "uncertainty", help="eq. 3.4 model uncertainty of every checkpoint on fixed random-policy data",
        description="Score every model checkpoint's uncertainty (eq. 3.4) on one random-policy dataset per task, "
                    "shared by all runs; writes checkpoint_uncertainty.csv in each run directory.")
    uncertainty.add_argument("items", nargs="+", metavar="RUN_DIR", help="run directories")
    uncertainty.add_argument("--data-dir", metavar="DIR",
                             help="where the datasets are kept (default: <run root>/_uncertainty_data)")
    uncertainty.add_argument("--trajectories", type=int,
                             help="random-policy trials in a newly collected dataset (default 10; a saved one is reused)")
    uncertainty.add_argument("--data-seed", type=int,
                             help="seed of a newly collected dataset (default 0; a saved one is reused)")
    uncertainty.add_argument("--d-unc-of", metavar="RUN_DIR",
                             help="score on this exploration run's D_unc (its last saved one) instead; "
                                  "writes checkpoint_uncertainty_d_unc_<agent>_seed_<n>.csv (of that run)")
    uncertainty.add_argument("--device", type=device_argument, default="auto", help=f"{DEVICES} (default auto)")
    uncertainty.add_argument("--threads", type=int, metavar="N", help="CPU threads for torch (default: torch's choice)")
    uncertainty.add_argument("--quiet", action="store_true")
    uncertainty.set_defaults(handler=cmd_uncertainty)

    sweep = subparsers.add_parser(
        "sweep", help="run a grid of tasks x agents x seeds (resumable)",
        description="Run a grid of runs under RUN_ROOT/<task>/<agent>/seed_<n>: finished runs are skipped, "
                    "unfinished ones resume from their checkpoints.")
    sweep.add_argument("items", nargs="*", metavar="key=value", help="config overrides for every run")
    sweep.add_argument("--tasks", nargs="+", required=True, metavar="TASK")
    sweep.add_argument("--agents", nargs="+", required=True, metavar="AGENT")
    sweep.add_argument("--seeds", nargs="+", required=True, metavar="SEED")
    sweep.add_argument("--out", required=True, metavar="RUN_ROOT")
    sweep.add_argument("--steps", type=int, help="environment steps per run (train.num_steps)")
    sweep.add_argument("--until", type=int, metavar="STEP",
                       help="stop every run at this env step, resumable (bring a grid forward in stages)")
    sweep.add_argument("--preset", default="thesis", help="task preset (default thesis)")
    sweep.add_argument("--backend", choices=["local", "ray"], default="local")
    sweep.add_argument("--workers", type=int, help="local: runs at a time (default: half the cores)")
    sweep.add_argument("--address", help="ray: cluster address ('auto' or host:port; default: a private instance on 127.0.0.1)")
    sweep.add_argument("--cpus-per-run", type=float, help="ray: CPUs per run (default 1)")
    sweep.add_argument("--gpus-per-run", type=float, help="ray: GPUs per run, may be fractional (default 0)")
    sweep.add_argument("--max-retries", type=int, default=3, help="ray: retries of a failed run (default 3)")
    sweep.add_argument("--refresh", type=float, default=2.0, help="seconds between progress updates (default 2)")
    sweep.set_defaults(handler=cmd_sweep)

    plot = subparsers.add_parser(
        "plot", help="the thesis's figures for a run root (PNG and PDF)",
        description="Training return, epsilon, checkpoint uncertainty, checkpoint evaluation and transfer "
                    "figures for every task under RUN_ROOT.")
    plot.add_argument("root", metavar="RUN_ROOT")
    plot.add_argument("--out", required=True, metavar="DIR",
                      help="folder for the figures; the figures an earlier plot wrote there and this one does not "
                           "are removed (one --out per run root)")
    _add_reference_options(plot)
    _add_smooth_option(plot)
    plot.add_argument("--quiet", action="store_true")
    plot.set_defaults(handler=cmd_plot)

    report = subparsers.add_parser(
        "report", help="one self-contained HTML report of a run root",
        description="Figures, returns at the thesis's marks (mean ± std, IQM with a bootstrap 95% CI), "
                    "run configurations and the command, in one HTML file.")
    report.add_argument("root", metavar="RUN_ROOT")
    report.add_argument("--out", required=True, metavar="FILE")
    _add_reference_options(report)
    _add_smooth_option(report)
    report.add_argument("--quiet", action="store_true")
    report.set_defaults(handler=cmd_report)
