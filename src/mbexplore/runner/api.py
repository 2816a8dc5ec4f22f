"""Starting and resuming runs: the entry points the CLI and Python users call."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from mbexplore.config import ExperimentConfig, load_run_config
from mbexplore.runner.loop import RunSummary, TrainingRun, write_config
from mbexplore.runner.run_dir import RunDirectory, RunLock
from mbexplore.tasks import TASKS, Task


class RunDirectoryError(RuntimeError):
    """The run directory cannot be used as asked (one line for the user)."""


def default_run_dir(config: ExperimentConfig, root: str | Path = "runs") -> Path:
    """``runs/<task>/<agent>/seed_<n>``."""
    return Path(root) / config.task / config.agent / f"seed_{config.seed}"


def start_run(
    config: ExperimentConfig, run_dir: str | Path, *, task: Task | None = None, overwrite: bool = False
) -> TrainingRun:
    """A new run in ``run_dir``. An existing run there is replaced only with ``overwrite``.

    The returned run holds the directory's lock until its ``run()`` returns
    (or ``close()``, or the process's end);
    :class:`~mbexplore.runner.run_dir.RunDirectoryInUse` when another process
    trains there.
    """
    directory = RunDirectory(run_dir)
    if directory.path.exists() and not directory.path.is_dir():
        raise RunDirectoryError(f"{directory.path} is a file, not a directory; choose another --out")
    status = directory.status()["status"]
    is_run = directory.holds_run()
    if not is_run and directory.holds_other_files():
        # --overwrite deletes a run directory, never a folder of other files.
        raise RunDirectoryError(f"{directory.path} holds files that are not a run; choose another --out")
    if is_run and not overwrite:
        hint = "--resume to continue it, " if status == "running" else ""
        what = "a finished run" if status == "finished" else "an unfinished run"
        raise RunDirectoryError(
            f"{directory.path} already holds {what}; use {hint}--overwrite to replace it, or another --out"
        )
    if is_run:
        _refuse_replacing_the_working_folder(directory)
    run = TrainingRun(config, directory, task)  # builds everything before anything is written
    run.lock = _claim_run_directory(directory, overwrite)
    write_config(directory, config)
    directory.write_status("running", env_step=0, episodes=0)
    return run


def _refuse_replacing_the_working_folder(directory: RunDirectory) -> None:
    """A run that holds the process's working folder (``--out .``) cannot be replaced: the
    process would go on working in the deleted folder."""
    if Path.cwd().resolve().is_relative_to(directory.path.resolve()):
        raise RunDirectoryError(
            f"cannot --overwrite {directory.path}: the command runs inside it; run it from another folder"
        )


def _claim_run_directory(directory: RunDirectory, overwrite: bool) -> RunLock:
    """Make (or keep) the folder, take its lock, and with ``overwrite`` replace the run in it.

    The lock comes first and every check is made again under it: two processes
    starting a run in the same new folder at once cannot both pass, and a run
    that another process made while this one was building is never deleted
    (only ``--overwrite`` replaces a run). An empty folder, or one with only a
    ``.lock`` and write temporaries (a start killed early), is kept and tidied,
    not re-created, so ``--out .`` works. Returns the held lock.
    """
    directory.path.mkdir(parents=True, exist_ok=True)
    lock = directory.lock()  # RunDirectoryInUse while another process trains or starts a run here
    try:
        is_run = directory.holds_run()  # again, under the lock
        if is_run and not overwrite:
            raise RunDirectoryError(
                f"{directory.path} was made a run by another process meanwhile; use --overwrite to replace it, "
                "or another --out"
            )
        if not is_run and directory.holds_other_files():
            raise RunDirectoryError(f"{directory.path} holds files that are not a run; choose another --out")
        if not is_run:
            directory.remove_write_temporaries()
            return lock
        _refuse_replacing_the_working_folder(directory)
        # The old run goes in one step (renamed aside, its lock with it), then the new folder
        # is made and locked; a process that made a run there in between wins.
        directory.remove()
        directory.path.mkdir(parents=True, exist_ok=True)
        replaced, lock = lock, directory.lock()
        replaced.release()
        if directory.config_path.is_file():
            raise RunDirectoryError(
                f"{directory.path} was made a run by another process meanwhile; choose another --out"
            )
    except BaseException:
        lock.release()
        raise
    return lock


def resume_run(run_dir: str | Path, *, task: Task | None = None, num_steps: int | None = None) -> TrainingRun:
    """Continue the run in ``run_dir`` from its last checkpoint (or from the start if it has none).

    ``num_steps`` may extend a run beyond its configured length. Like
    :func:`start_run`, the run holds the directory's lock until ``run()`` returns.
    """
    directory = RunDirectory(run_dir)
    if not directory.config_path.is_file():
        raise RunDirectoryError(f"{directory.path} is not a run directory (no config.yaml)")
    # Taken before anything is read: loading a checkpoint cuts the logs back to it,
    # which must never happen under a process still training the run.
    lock = directory.lock()
    try:
        directory.remove_trainer_temporaries()
        config = load_run_config(directory.config_path)
        if task is None and config.task.partition(":")[0] not in TASKS:
            raise RunDirectoryError(
                f"{directory.path} trained the task '{config.task}', which is not one of mbexplore's "
                f"({', '.join(TASKS)}); resume a run of your own Task from Python: "
                "mbexplore.resume_run(path, task=your_task)"
            )
        if config.device.startswith("cuda") and not torch.cuda.is_available():
            # --device is refused with --resume: the checkpointed random streams are the device's own
            # (a CUDA generator's state does not load into a CPU one), so a run continues where it began.
            raise RunDirectoryError(
                f"{directory.path} trains on '{config.device}' (its config.yaml) and its checkpointed random "
                "streams are that device's; resume it on a machine where torch sees a CUDA device (here: none)"
            )
        index = config.device.partition(":")[2]
        if config.device.startswith("cuda") and index.isdigit() and int(index) >= torch.cuda.device_count():
            # Any CUDA device continues the run's streams; only the index is this machine's.
            count = torch.cuda.device_count()
            raise RunDirectoryError(
                f"{directory.path} trains on '{config.device}' (its config.yaml), but torch sees {count} CUDA "
                f"device{'s' * (count != 1)} here; to go on on another GPU, set its config.yaml's device to one of "
                f"cuda, {', '.join(f'cuda:{i}' for i in range(count))} and resume again"
            )
        if num_steps is not None and num_steps != config.train.num_steps:
            if num_steps < config.train.num_steps:
                raise RunDirectoryError(
                    f"--steps {num_steps} is below the run's train.num_steps={config.train.num_steps}; "
                    "a resume can only extend"
                )
            config.train.num_steps = num_steps
        run = TrainingRun(config, directory, task)
        if not run.load_checkpoint():
            status = directory.status()
            reached = status.get("env_step")
            if status.get("status") == "finished" or (isinstance(reached, int) and reached > 0):
                # status.json counts steps only once a state.pt holding them was written: the
                # state was removed since (pruned, or a copy without *.pt). Starting over would
                # delete the logs of a run that got somewhere.
                raise RunDirectoryError(
                    f"{directory.state_path} is missing, though the run had reached step {reached}: nothing "
                    "to continue from; restore that file, or start the run again with --overwrite "
                    "(its logs are left as they are)"
                )
            # Killed before its first checkpoint: start over, keeping nothing half-done
            # (TensorBoard too: a writer starting at step 0 purges no earlier events).
            for log in (run.results, run.model_log, run.uncertainty_log):
                log.path.unlink(missing_ok=True)
            shutil.rmtree(directory.tensorboard_dir, ignore_errors=True)
        # A finished run resumed without more steps stays "finished": run() only
        # returns its summary, and a caller that never calls it leaves no run
        # looking unfinished.
        if not (directory.is_finished() and run.env_step >= config.train.num_steps):
            # The status first: a kill between the two leaves an extended run "running" at
            # its old length (resumable), never "finished" under a config that asks for more.
            directory.write_status("running", env_step=run.env_step, episodes=run.episode)
        write_config(directory, config)
    except BaseException:
        lock.release()
        raise
    run.lock = lock
    return run


def train(
    config: ExperimentConfig,
    *,
    task: Task | None = None,
    run_dir: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> RunSummary:
    """Train one run to completion and return its summary (the Python API)."""
    path = Path(run_dir) if run_dir is not None else default_run_dir(config)
    return start_run(config, path, task=task, overwrite=overwrite).run(progress=progress)
