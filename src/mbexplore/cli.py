"""The ``mbexplore`` command line. Nothing else in the package imports this module.

    mbexplore train TASK --agent pets --seed 0 [--steps N] [--out DIR] [key=value ...]
    mbexplore train --resume RUN_DIR
    mbexplore tasks
    mbexplore config TASK [--agent A] [--preset P] [key=value ...]

Every problem with the input is reported as one line on stderr with exit
status 2, before any run directory is created.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
import threading
import warnings
from pathlib import Path

from mbexplore.config import (AGENTS, DEVICES, ConfigError, ExperimentConfig, MbexploreWarning, device_argument,
                              load_config, task_presets)
from mbexplore.runner.allocator import keep_freed_memory


COMMAND_MODULES = ("mbexplore.analysis.commands", "mbexplore.render")
"""Modules adding subcommands: each has ``register(subparsers)``, which adds its
parsers and sets ``handler=function(args) -> exit code`` on them."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _fail(message: str) -> int:
    print(f"mbexplore: error: {message}", file=sys.stderr)
    return 2


def _version_line() -> str:
    """mbexplore's version and the versions of what a bug report needs (torch's build names its CUDA)."""
    from importlib.metadata import PackageNotFoundError, version

    import mbexplore

    parts = [f"mbexplore {mbexplore.__version__}"]
    for package in ("torch", "gymnasium", "mujoco"):
        try:
            parts.append(f"{package} {version(package)}")
        except PackageNotFoundError:
            parts.append(f"{package} not installed")
    return ", ".join(parts)


class _VersionAction(argparse.Action):
    """``--version``: the versions are looked up only when asked for, not at every command's start."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print mbexplore's version and those of torch, gymnasium and mujoco, then exit")

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version_line())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mbexplore", description="Sample-efficient model-based RL: PETS with ensemble-disagreement exploration.")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    train = sub.add_parser("train", help="train an agent on a task", description="Train an agent on a task.")
    train.add_argument("items", nargs="*", metavar="TASK [key=value ...]",
                       help="the task, then config overrides such as planner.horizon=20")
    train.add_argument("--agent", default="pets", help=f"one of: {', '.join(AGENTS)} (default pets)")
    train.add_argument("--seed", type=int, default=None, help="the run's seed (default 0)")
    train.add_argument("--preset", default="thesis", help="task preset (default thesis; see `mbexplore tasks`)")
    train.add_argument("--config", dest="config_file", metavar="FILE", help="a YAML file of settings, applied before key=value overrides")
    train.add_argument("--steps", type=int, help="environment steps, same as train.num_steps=N")
    train.add_argument("--until", type=int, metavar="STEP",
                       help="stop at this env step (at train.num_steps if that comes first), resumable with "
                            "--resume (default: train.num_steps)")
    train.add_argument("--out", metavar="DIR", help="run directory (default runs/<task>/<agent>/seed_<n>)")
    train.add_argument("--device", type=device_argument, default=None, help=f"where models run: {DEVICES} (default auto)")
    train.add_argument("--resume", nargs="?", const=True, default=False, metavar="RUN_DIR",
                       help="continue an interrupted run from its last checkpoint")
    train.add_argument("--overwrite", action="store_true", help="replace an existing run in the run directory")
    train.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    train.add_argument("--threads", type=int, metavar="N",
                       help="CPU threads for torch (default: torch's choice; 1 is fastest on a busy machine)")

    sub.add_parser("tasks", help="list the tasks and their presets")

    show = sub.add_parser("config", help="print the resolved configuration of a run without starting it",
                          description="Print the configuration `mbexplore train` would run with these arguments "
                                      "(the config.yaml it would write), without starting anything.")
    show.add_argument("items", nargs="*", metavar="TASK [key=value ...]",
                      help="the task, then config overrides such as planner.horizon=20")
    show.add_argument("--agent", default="pets", help=f"one of: {', '.join(AGENTS)} (default pets)")
    show.add_argument("--seed", type=int, default=None, help="the run's seed (default 0)")
    show.add_argument("--preset", default="thesis", help="task preset (default thesis)")
    show.add_argument("--config", dest="config_file", metavar="FILE", help="a YAML file of settings")
    show.add_argument("--steps", type=int, help="environment steps, same as train.num_steps=N")
    show.add_argument("--device", type=device_argument, default=None, help=f"{DEVICES} (default auto)")
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name is None or not (module_name + ".").startswith(err.name + "."):
                raise  # a module that exists but fails to import is a bug, not an absence
            continue
        module.register(sub)
    return parser


def _split_items(items: list[str]) -> tuple[str | None, list[str]]:
    """TASK (the first item that is not key=value) and the rest, in their order: the overrides
    may stand before or after it (a second non-override item is left to the override parser,
    which names it as an error)."""
    for i, item in enumerate(items):
        if "=" not in item:
            return item, items[:i] + items[i + 1 :]
    return None, list(items)


def _config_from_args(args, task: str, overrides: list[str]) -> ExperimentConfig:
    from mbexplore.tasks import TASKS

    # The options become overrides of their keys; one also given as key=value is refused there.
    extra = list(overrides)
    if getattr(args, "seed", None) is not None:
        extra.insert(0, f"seed={args.seed}")
    if getattr(args, "steps", None) is not None:
        extra.insert(0, f"train.num_steps={args.steps}")
    if getattr(args, "device", None) is not None:
        extra.insert(0, f"device={args.device}")
    return load_config(task, args.agent, preset=args.preset, config_file=args.config_file,
                       overrides=extra, known_tasks=list(TASKS))


def cmd_train(args) -> int:
    from mbexplore.runner.api import RunDirectoryError, default_run_dir, resume_run, start_run
    from mbexplore.runner.run_dir import RunDirectory

    task, overrides = _split_items(args.items)
    if args.until is not None and args.until < 1:
        return _fail(f"--until must be >= 1 (got {args.until})")
    if args.threads is not None:
        if args.threads < 1:
            return _fail(f"--threads must be >= 1 (got {args.threads})")
        import torch

        torch.set_num_threads(args.threads)
    path: Path | None = None
    try:
        if args.resume is not False:
            # --resume's RUN_DIR is optional, so argparse hands it an override that follows it.
            swallowed = isinstance(args.resume, str) and "=" in args.resume and not Path(args.resume).exists()
            if overrides or swallowed:
                return _fail("overrides cannot be combined with --resume: a resumed run keeps its config.yaml"
                             + (f" ('{args.resume}' was read as --resume's RUN_DIR)" if swallowed else ""))
            # A resumed run keeps its config.yaml: options that would shape a new run
            # are refused rather than silently ignored.
            # With the folder named (RUN_DIR or --out), TASK, --agent and --seed would name another.
            named = isinstance(args.resume, str) or args.out is not None
            ignored = [name for name, given in [
                ("TASK", named and task is not None),
                ("--agent", named and args.agent != "pets"),
                ("--seed", named and args.seed is not None),
                ("--preset", args.preset != "thesis"), ("--config", args.config_file is not None),
                ("--device", args.device is not None), ("--overwrite", args.overwrite),
                ("--out", isinstance(args.resume, str) and args.out is not None),
            ] if given]
            if ignored:
                return _fail(f"{', '.join(ignored)} cannot be combined with --resume: a resumed run keeps its "
                             "config.yaml (allowed with it: --steps, --until, --threads, --quiet; the run's folder "
                             "as RUN_DIR, as --out DIR, or as TASK [--agent A] [--seed N])")
            if isinstance(args.resume, str):
                path = Path(args.resume)
            elif args.out is not None:  # --resume --out DIR: the folder the run went to
                path = Path(args.out)
            elif task is not None:
                path = default_run_dir(_config_from_args(args, task, []))
            else:
                return _fail("--resume needs a run directory: mbexplore train --resume RUN_DIR")
            directory = RunDirectory(path)
            if directory.is_finished() and (args.steps is None):
                print(f"{path}: run already finished ({directory.status().get('env_step')} steps); nothing to do")
                return 0
            reached = directory.status().get("env_step")
            if args.until is not None and isinstance(reached, int) and args.until <= reached:
                return _fail(f"--until {args.until} is not past the step the run has reached ({reached})")
            run = resume_run(path, num_steps=args.steps)
            if not args.quiet:
                print(f"resuming {path} at env step {run.env_step}")
        else:
            if task is None:
                return _fail("missing TASK: mbexplore train TASK [--agent A] [key=value ...] (see mbexplore tasks)")
            config = _config_from_args(args, task, overrides)
            path = Path(args.out) if args.out else default_run_dir(config)
            run = start_run(config, path, overwrite=args.overwrite)
    except (ConfigError, RunDirectoryError, RuntimeError) as err:
        return _fail(str(err))
    except KeyboardInterrupt:  # while building or loading: nothing trained yet, the folder as it was or resumable
        resumable = path is not None and RunDirectory(path).config_path.is_file()
        again = f"mbexplore train --resume {path}" if resumable else "the same command"
        print(f"\ninterrupted before training began; start it again with: {again}", file=sys.stderr)
        return 130
    except OSError as err:  # e.g. --out in a folder this user cannot write, or a name too long
        where = f" ({err.filename})" if err.filename and str(err.filename) != str(path) else ""
        doing = "resume the run in" if args.resume is not False else "create the run directory"
        return _fail(f"cannot {doing} {path}: {err.strerror or err}{where}")
    try:
        summary = run.run(progress=not args.quiet, until=args.until)
    except KeyboardInterrupt:
        print(f"\ninterrupted; continue with: mbexplore train --resume {run.run_dir.path}", file=sys.stderr)
        return 130
    if not run.run_dir.is_finished():
        if not args.quiet:
            print(f"paused {summary.run_dir} at env step {summary.env_steps} of {run.config.train.num_steps} (--until); "
                  f"continue with: mbexplore train --resume {run.run_dir.path}")
        return 0
    if not args.quiet:
        first = f" (first at step {summary.first_best_step})" if summary.first_best_step is not None else ""
        print(
            f"finished {summary.run_dir}: {summary.env_steps} training steps "
            f"({min(run.config.train.random_steps, summary.env_steps)} of them the random trial) and "
            f"{summary.env_steps + run.uncertainty_env_steps} environment interactions in all "
            f"({run.uncertainty_env_steps} collecting D_unc), {summary.episodes} episodes, "
            f"best return {summary.best_return:.1f}{first}, last {summary.last_return:.1f}, "
            f"wall time {summary.wall_time_s:.0f} s"
        )
    return 0


def cmd_tasks(args) -> int:
    from mbexplore.tasks import TASKS

    for name, factory in TASKS.items():
        presets = task_presets(name)
        cfg = load_config(name, "pets", preset=presets[0])
        task = factory(cfg.train.trial_length)
        print(f"{name}: {task.description}")
        print(f"    presets: {', '.join(presets)}")
        print(f"    thesis preset: {cfg.train.num_steps} steps, trials of {cfg.train.trial_length}, "
              f"horizon {cfg.planner.horizon}, CEM {cfg.planner.population_size} x {cfg.planner.num_iterations} iterations")
        if task.reward_variants:
            print(f"    reward variants: {', '.join(task.reward_variants)}")
    print(f"agents: {', '.join(AGENTS)}")
    return 0


def cmd_config(args) -> int:
    task, overrides = _split_items(args.items)
    if task is None:
        return _fail("missing TASK")
    try:
        config = _config_from_args(args, task, overrides)
    except ConfigError as err:
        return _fail(str(err))
    print(config.to_yaml(), end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    # Overrides may stand anywhere, also after options: collect what argparse leaves.
    args, extra = parser.parse_known_args(argv)
    unknown = [item for item in extra if item.startswith("-") or not hasattr(args, "items")]
    if unknown:
        where = f"mbexplore {args.command}" if getattr(args, "command", None) else "mbexplore"
        return _fail(f"unrecognized arguments: {' '.join(unknown)} (see {where} --help)")
    if extra:
        args.items = list(args.items) + extra
    handlers = {"train": cmd_train, "tasks": cmd_tasks, "config": cmd_config}
    handler = handlers.get(args.command) or args.handler
    keep_freed_memory()  # planning reuses freed memory instead of refaulting it (runner/allocator.py)
    # For this command only: main() called from Python (a notebook, the tests) leaves the
    # caller's warning display as it found it.
    previous_show_warning, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        with terminate_as_interrupt():
            return handler(args)
    finally:
        warnings.showwarning = previous_show_warning


_default_show_warning = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """mbexplore's own warnings as one line, without the source location meant for developers."""
    if issubclass(category, MbexploreWarning):
        print(f"mbexplore: warning: {message}", file=sys.stderr if file is None else file)
    else:
        _default_show_warning(message, category, filename, lineno, file, line)


@contextlib.contextmanager
def terminate_as_interrupt():
    """Within: SIGTERM (``kill PID``, a batch scheduler's stop) ends a command as Ctrl-C does.

    Python's default for SIGTERM is to die on the spot: a sweep then left its
    worker processes training on unsupervised, and a second sweep could start
    the same runs beside them. As a KeyboardInterrupt, the commands' own
    handling runs: ``sweep`` stops its workers, ``train`` says how to resume.
    """
    if threading.current_thread() is not threading.main_thread():  # signals go to the main thread only
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
