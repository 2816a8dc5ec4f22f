"""Sweeps: a grid of tasks x agents x seeds under ``RUN_ROOT/<task>/<agent>/seed_<n>``.

Each cell is an ordinary run directory. A sweep started again picks up
where it stopped: finished runs are skipped (``status.json``), unfinished ones
resume from their last checkpoint (:func:`mbexplore.runner.api.resume_run`,
which reproduces the uninterrupted run exactly), missing ones start. A run
that exists keeps its own ``config.yaml``; the sweep warns when it differs
from what the sweep would have started, except that a longer
``train.num_steps`` (``--steps``) extends the run, as ``train --resume --steps``
does, finished runs included.

Two backends run the cells:

* ``local``: every run in its own spawned process, ``workers`` at a time,
  each with ``cores // workers`` torch threads (a process that dies fails
  its own run only);
* ``ray``: every run a Ray task with ``num_cpus`` / ``num_gpus``; a task that
  fails (a lost node, an exception) is retried by Ray and resumes from its
  checkpoint, so the run root must be on storage every node sees. Without an
  address a private Ray instance is started on 127.0.0.1 only.

While runs go on, the main process prints a table of every run's progress,
read from each run's ``status.json`` and ``results.csv``.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from mbexplore.analysis.runs import AnalysisError
from mbexplore.config import (AGENTS, ConfigError, ExperimentConfig, RunNeverTrainsWarning, load_config, load_run_config,
                              never_trains_message, validate)
from mbexplore.runner.run_dir import RunDirectory

RAY_INSTALL_HINT = "--backend ray needs Ray, which is not installed: pip install 'mbexplore[ray]' (or pip install 'ray>=2.40')"


@dataclass(frozen=True)
class SweepJob:
    """One cell of the grid; plain data, so it pickles to a worker process or a Ray task."""

    task: str
    agent: str
    seed: int
    run_dir: str
    config: dict  # the validated ExperimentConfig, as JSON-ready data
    threads: int = 1
    until: int | None = None  # stop (resumably) at this env step; None: run to train.num_steps
    visible_gpu: str | None = None  # local backend on several GPUs: the one GPU this run's process sees

    @property
    def label(self) -> str:
        return f"{self.task}/{self.agent}/seed_{self.seed}"

    @property
    def num_steps(self) -> int:
        return int(self.config["train"]["num_steps"])


def reached_stop(directory: RunDirectory, job: SweepJob) -> bool:
    """Finished, or paused at (or past) the sweep's ``--until`` step: nothing for this sweep to do."""
    status = directory.status()
    reached = int(status.get("env_step") or 0)
    if status.get("status") == "finished" and reached >= job.num_steps:
        return True  # (a finished run that the sweep extends has further to go)
    return job.until is not None and reached >= job.until


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def local_gpus() -> list[str]:
    """The GPUs a local sweep may spread its runs over: CUDA_VISIBLE_DEVICES's entries, or 0..N-1."""
    try:
        import torch

        count = torch.cuda.device_count()  # honours CUDA_VISIBLE_DEVICES
    except Exception:  # noqa: BLE001 - no usable CUDA: no GPUs
        return []
    listed = [d.strip() for d in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if d.strip()]
    return listed[:count] if listed else [str(i) for i in range(count)]


class GpuSpreader:
    """Gives each starting run of a local sweep the least-busy GPU, when there are several.

    Without it every ``auto``/``cuda`` run of a local sweep on a multi-GPU
    machine would land on ``cuda:0``. A run's process is shown only its GPU
    (CUDA_VISIBLE_DEVICES), where it is ``cuda:0``: its config.yaml keeps the
    device it was given, so it resumes anywhere (Ray does the same per task).
    A run configured for a given GPU (``cuda:1``) or the CPU is left alone.
    """

    def __init__(self, gpus: list[str]):
        self.gpus = list(gpus)
        self.load = {gpu: 0 for gpu in gpus} if len(gpus) > 1 else {}

    def _pinned_gpu(self, job: SweepJob) -> str | None:
        """The GPU a run configured for ``cuda:N`` runs on (it counts towards that GPU's load)."""
        device = str(job.config.get("device", "auto"))
        index = device.partition(":")[2]
        if device.startswith("cuda:") and index.isdigit() and int(index) < len(self.gpus):
            return self.gpus[int(index)]
        return None

    def assign(self, job: SweepJob) -> SweepJob:
        if not self.load:
            return job
        if str(job.config.get("device", "auto")) not in ("auto", "cuda"):
            pinned = self._pinned_gpu(job)
            if pinned is not None:
                self.load[pinned] += 1
            return job
        gpu = min(self.load, key=lambda g: self.load[g])  # the first of the least busy
        self.load[gpu] += 1
        return dataclasses.replace(job, visible_gpu=gpu)

    def release(self, job: SweepJob) -> None:
        gpu = job.visible_gpu if job.visible_gpu is not None else self._pinned_gpu(job)
        if gpu in self.load:
            self.load[gpu] -= 1


def default_workers(cores: int | None = None) -> int:
    """Runs at a time on this machine: half its cores (planning and training each like 2 threads)."""
    return max(1, (cores or available_cores()) // 2)


def execute_job(job: SweepJob) -> dict[str, Any]:
    """Run one cell to its end: skip it when finished, resume it when started, else start it.

    Runs in a worker process or a Ray task; returns a summary of plain data.
    """
    import torch

    from mbexplore.runner.allocator import keep_freed_memory
    from mbexplore.runner.api import RunDirectoryError, resume_run, start_run

    keep_freed_memory()
    torch.set_num_threads(max(1, int(job.threads)))
    # plan_sweep told the user once; a worker would repeat it per run, in Python's two-line form.
    warnings.filterwarnings("ignore", category=RunNeverTrainsWarning)
    directory = RunDirectory(job.run_dir)
    if reached_stop(directory, job):
        status = directory.status()
        return {"outcome": "skipped", "env_step": status.get("env_step"), "episodes": status.get("episodes")}
    if directory.config_path.is_file():
        run = resume_run(directory.path, num_steps=job.num_steps)  # the run's own length, or the sweep's longer one
        outcome, resumed_at = "resumed", run.env_step
    else:
        try:
            run = start_run(validate(job.config), directory.path)
        except RunDirectoryError:
            if not directory.config_path.is_file():
                raise
            # Made a run by another process since the check above (another sweep over the same
            # runs?): train's hints (--resume, --overwrite, --out) do not apply to a sweep.
            raise RunDirectoryError(f"{directory.path} was started by another process meanwhile (another sweep "
                                    "over the same runs?); run this sweep again later to continue it") from None
        outcome, resumed_at = "started", 0
    summary = run.run(progress=False, until=job.until)  # gives the run directory's lock back, however it ends
    return {
        "outcome": outcome,
        "finished": directory.is_finished(),  # False: paused at the sweep's --until step
        "resumed_at": resumed_at,
        "env_step": summary.env_steps,
        "episodes": summary.episodes,
        "best_return": summary.best_return,
        "last_return": summary.last_return,
        "wall_time_s": summary.wall_time_s,
    }


# ----------------------------------------------------------------------------- planning


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def config_differences(existing: ExperimentConfig, requested: ExperimentConfig) -> list[str]:
    """Dotted keys whose values differ between two configs."""
    a, b = _flatten(existing.model_dump(mode="json")), _flatten(requested.model_dump(mode="json"))
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def parse_seeds(items: Sequence[str]) -> list[int]:
    seeds = []
    for item in items:
        try:
            seed = int(item)
        except ValueError:
            seed = -1
        if seed < 0:
            raise AnalysisError(f"invalid seed '{item}' (seeds are integers >= 0)")
        if seed not in seeds:
            seeds.append(seed)
    return seeds


def plan_sweep(
    tasks: Sequence[str],
    agents: Sequence[str],
    seeds: Sequence[int],
    out: str | Path,
    *,
    preset: str = "thesis",
    steps: int | None = None,
    overrides: Sequence[str] = (),
    threads: int = 1,
    until: int | None = None,
    warn: Callable[[str], None] | None = None,
) -> list[SweepJob]:
    """Validate the whole grid (every config, every existing run directory) and list its jobs.

    ``until``: every run stops (resumably) at that env step, so a grid can be
    brought forward in stages: all seeds to 1,000 steps, then all to the end.

    Raises :class:`AnalysisError` before anything is started or written.
    """
    from mbexplore.tasks import TASKS

    if not tasks or not agents or not seeds:
        raise AnalysisError("a sweep needs at least one each of --tasks, --agents and --seeds")
    if until is not None and until < 1:
        raise AnalysisError(f"--until must be >= 1 (got {until})")
    for task in tasks:
        if task not in TASKS:
            hint = ("; a sweep runs the tasks themselves: train on a reward variant with `mbexplore train`, "
                    "or evaluate a sweep's runs on it with `mbexplore evaluate --task`") if ":" in task else ""
            raise AnalysisError(f"unknown task '{task}' (allowed: {', '.join(TASKS)}){hint}")
    for agent in agents:
        if agent not in AGENTS:
            raise AnalysisError(f"unknown agent '{agent}' (allowed: {', '.join(AGENTS)})")
    grid_flags = {"seed": "its seeds are --seeds, one run each", "task": "its tasks are --tasks",
                  "agent": "its agents are --agents", "preset": "its preset is --preset"}
    for item in overrides:
        key = item.partition("=")[0].strip()
        if key in grid_flags:
            raise AnalysisError(f"'{item}' cannot be an override in a sweep: {grid_flags[key]}")
    root = Path(out).resolve()
    _require_folder(root, "--out")
    extra = ([f"train.num_steps={steps}"] if steps is not None else []) + list(overrides)
    jobs = []
    short_runs_told: set[tuple[str, str]] = set()  # (task, agent)
    for task in dict.fromkeys(tasks):
        for agent in dict.fromkeys(agents):
            for seed in dict.fromkeys(seeds):
                try:
                    config = load_config(task, agent, preset=preset, overrides=[f"seed={seed}", *extra],
                                         known_tasks=list(TASKS))
                except ConfigError as err:
                    raise AnalysisError(str(err)) from None
                run_dir = root / task / agent / f"seed_{seed}"
                for folder in (root / task, root / task / agent, run_dir):
                    _require_folder(folder, "a run path")
                job_config = _check_existing(run_dir, config, warn)
                jobs.append(SweepJob(task, agent, seed, str(run_dir), job_config, threads, until))
                reason = never_trains_message(validate(job_config))
                if reason is not None and warn is not None and (task, agent) not in short_runs_told:
                    short_runs_told.add((task, agent))  # once per task and agent here; the runs themselves keep quiet
                    warn(f"{task}/{agent}: {reason}")
    return jobs


def _require_folder(path: Path, what: str) -> None:
    if path.exists() and not path.is_dir():
        raise AnalysisError(f"{what} {path} is a file, not a folder; remove it or choose another --out")


def _check_existing(run_dir: Path, config: ExperimentConfig, warn: Callable[[str], None] | None) -> dict:
    """The config the cell's job runs with (JSON-ready): the sweep's for a new run; for an existing
    one its own ``config.yaml``, whose ``train.num_steps`` a longer one of the sweep's extends."""
    directory = RunDirectory(run_dir)
    if directory.config_path.is_file():
        try:
            existing = load_run_config(directory.config_path)
        except ConfigError as err:
            raise AnalysisError(f"{directory.config_path}: {err}") from None
        effective = existing.model_dump(mode="json")
        differs = config_differences(existing, config)
        if "train.num_steps" in differs and config.train.num_steps > existing.train.num_steps:
            differs.remove("train.num_steps")
            effective["train"]["num_steps"] = config.train.num_steps
            if warn is not None:
                warn(f"{run_dir}: extending the run from {existing.train.num_steps:,} to "
                     f"{config.train.num_steps:,} steps (the sweep's train.num_steps)")
        if differs and warn is not None:
            state = "finished" if directory.is_finished() else "unfinished"
            warn(f"{run_dir}: the {state} run there keeps its own config.yaml, which differs from the sweep's in "
                 f"{', '.join(differs)}")
        return effective
    if directory.holds_other_files():  # what start_run refuses too
        raise AnalysisError(f"{run_dir} holds files but no run (no config.yaml); remove them or choose another --out")
    return config.model_dump(mode="json")


# ----------------------------------------------------------------------------- progress


def _last_result(path: Path) -> tuple[int | None, float | None]:
    """(env_step, episode_reward) of the last complete row of a results.csv, read from its tail."""
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 4096))
            tail = handle.read().decode(errors="replace")
    except OSError:
        return None, None
    lines = tail.split("\n")
    complete = lines[:-1]  # a last line without its newline may be half-written
    for line in reversed(complete):
        cells = line.split(",")
        if len(cells) >= 3 and cells[0] != "env_step":
            try:
                return int(cells[0]), float(cells[2])
            except ValueError:
                continue
    return None, None


RATE_WINDOW_S = 900.0
"""The progress table's seconds per step (and time left) are over about this much recent
wall time, so a pause, the first model training or a slower phase fades out of them."""


@dataclass
class RunProgress:
    job: SweepJob
    state: str = "queued"  # queued, running, finished, paused (at --until), skipped, failed
    env_step: int = 0
    last_return: float | None = None
    error: str | None = None
    # (time, env_step) when this sweep first saw the run running, then at each step
    # count it saw; only the samples the rate can still use are kept.
    samples: list[tuple[float, int]] = field(default_factory=list)

    def record(self, now: float, step: int) -> None:
        if not self.samples or step > self.samples[-1][1]:
            self.samples.append((now, step))

    def seconds_per_step(self, now: float, window: float = RATE_WINDOW_S) -> float | None:
        """Wall seconds per env step over about the last ``window`` seconds (planning and training).

        Measured from the last sample at least ``window`` old (the first one while the
        run is younger), up to ``now``: a run that stops advancing gets slower.
        """
        if not self.samples:
            return None
        # Anchored on a sample before the current step: on a preset that logs every 1,000
        # steps the newest old-enough sample is often the current step itself.
        older = [i for i, (t, step) in enumerate(self.samples) if t <= now - window and step < self.env_step]
        anchor = older[-1] if older else 0
        del self.samples[:anchor]  # nothing before the anchor is needed again
        t0, step0 = self.samples[0]
        if self.env_step <= step0:
            return None
        return (now - t0) / (self.env_step - step0)

    @property
    def target_step(self) -> int:
        """Where this sweep stops the run: its ``--until`` step, else the run's end."""
        total = self.job.num_steps
        return min(total, self.job.until) if self.job.until is not None else total


@dataclass
class ProgressTable:
    """The live table of a sweep: one line per run, redrawn in place on a terminal."""

    jobs: Sequence[SweepJob]
    stream: TextIO = field(default_factory=lambda: sys.stdout)
    clock: Callable[[], float] = time.time
    started_at: float | None = None  # default: the clock at construction
    rows: dict[str, RunProgress] = field(init=False)
    quiet_interval: float = 60.0
    _drawn_lines: int = field(default=0, init=False)
    _last_key: tuple | None = field(default=None, init=False)
    _last_steps: tuple | None = field(default=None, init=False)
    _last_print: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if self.started_at is None:
            self.started_at = self.clock()
        self.rows = {job.run_dir: RunProgress(job) for job in self.jobs}
        for row in self.rows.values():
            directory = RunDirectory(row.job.run_dir)
            if reached_stop(directory, row.job):
                row.state = "skipped"
                row.env_step = int(directory.status().get("env_step") or 0)
                row.last_return = _last_result(directory.path / "results.csv")[1]

    def poll(self) -> None:
        """Read every unfinished run's progress from its files."""
        for row in self.rows.values():
            if row.state in ("finished", "paused", "skipped", "failed"):
                continue
            directory = RunDirectory(row.job.run_dir)
            status = directory.status()
            step = int(status.get("env_step") or 0)
            result_step, result_return = _last_result(directory.path / "results.csv")
            if result_step is not None:
                step = max(step, result_step)
                row.last_return = result_return
            row.env_step = step
            try:
                touched = directory.status_path.stat().st_mtime >= self.started_at - 1
            except OSError:
                touched = False
            if touched:
                row.state = "running"
                row.record(self.clock(), step)

    def finish(self, job: SweepJob, outcome: dict | None, error: BaseException | None = None) -> None:
        row = self.rows[job.run_dir]
        if error is not None:
            row.state, row.error = "failed", _one_line(error)
            return
        if outcome.get("outcome") == "skipped":
            row.state = "skipped"
        else:
            row.state = "finished" if outcome.get("finished", True) else "paused"
        row.env_step = int(outcome.get("env_step") or row.env_step)
        last = outcome.get("last_return")
        if last is not None and math.isfinite(last):  # NaN: no episode finished yet (e.g. --until inside the first)
            row.last_return = last

    def lines(self) -> list[str]:
        width = max(len("run"), *(len(r.job.label) for r in self.rows.values()))
        now = self.clock()
        out = [f"{'run':<{width}}  {'state':<8}  {'steps':>19}  {'last return':>11}  {'s/step':>6}  {'left':>7}"]
        for row in self.rows.values():
            total = row.job.num_steps
            percent = 100.0 * row.env_step / total if total else 0.0
            steps = f"{row.env_step}/{total} ({percent:3.0f}%)"
            ret = "-" if row.last_return is None else f"{row.last_return:.1f}"
            rate = row.seconds_per_step(now) if row.state == "running" else None
            per_step = "-" if rate is None else f"{rate:.2f}"
            left = "-" if rate is None else _duration(rate * max(0, row.target_step - row.env_step))
            out.append(f"{row.job.label:<{width}}  {row.state:<8}  {steps:>19}  {ret:>11}  {per_step:>6}  {left:>7}")
        counts = {s: sum(r.state == s for r in self.rows.values()) for s in ("finished", "paused", "skipped", "failed", "running", "queued")}
        out.append(", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"; {now - self.started_at:.0f} s")
        return out

    def draw(self, force: bool = False) -> None:
        """Redraw in place on a terminal; elsewhere print the table when a run's state changes."""
        lines = self.lines()
        if self.stream.isatty():
            if self._drawn_lines:
                self.stream.write(f"\x1b[{self._drawn_lines}F\x1b[J")
            self.stream.write("\n".join(lines) + "\n")
            self._drawn_lines = len(lines)
        else:
            # Off a terminal (a log file): print when a run changes state, and at most
            # every `quiet_interval` seconds while runs only advance.
            states = tuple(r.state for r in self.rows.values())
            steps = tuple(r.env_step for r in self.rows.values())
            due = self.clock() - self._last_print >= self.quiet_interval and steps != self._last_steps
            if force or states != self._last_key or due:
                self.stream.write("\n".join(lines) + "\n\n")
                self._last_key, self._last_steps, self._last_print = states, steps, self.clock()
        self.stream.flush()

    @property
    def failures(self) -> list[RunProgress]:
        return [r for r in self.rows.values() if r.state == "failed"]


def _duration(seconds: float) -> str:
    """A short wall-time estimate: 45 s, 12 min, 3 h 05."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{seconds / 60:.0f} min"
    hours, minutes = divmod(int(round(seconds / 60)), 60)
    return f"{hours} h {minutes:02d}"


def _one_line(error: BaseException) -> str:
    cause = getattr(error, "cause", None) or error  # a RayTaskError carries the task's exception
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''}"


# ----------------------------------------------------------------------------- backends


def show_only_its_gpu(job: SweepJob) -> None:
    """In a run's own process, before CUDA starts there: the job's one GPU, which it sees as cuda:0."""
    if job.visible_gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = job.visible_gpu


def run_job_in_process(job: SweepJob, connection) -> None:
    """A run's own process: one job, and its outcome (or its exception) sent back through the pipe."""
    show_only_its_gpu(job)
    try:
        result = ("outcome", execute_job(job))
    except BaseException as error:  # noqa: BLE001 - reported to the sweep, as one line
        result = ("error", _picklable(error))
    try:
        connection.send(result)
    finally:
        connection.close()


def _picklable(error: BaseException) -> BaseException:
    """``error`` if the sweep can read it back from the pipe, else a RuntimeError saying the same."""
    try:
        pickle.loads(pickle.dumps(error))  # loads too: an __init__ needing more than its args fails only there
        return error
    except Exception:  # noqa: BLE001 - e.g. an exception holding a lock or an open file
        return RuntimeError(f"{type(error).__name__}: {error}")


def _receive(receiver) -> tuple | bool:
    """What a run's process sent, False when it sent nothing; a message that cannot be read is its error."""
    try:
        return receiver.recv()
    except (EOFError, OSError):
        return False  # the process ended without sending: see _outcome_of
    except Exception as error:  # noqa: BLE001 - one run's unreadable result fails that run, not the sweep
        return ("error", RuntimeError(f"the run's result could not be read back ({type(error).__name__}: {error})"))


def run_local(
    jobs: Sequence[SweepJob],
    workers: int,
    table: ProgressTable,
    refresh: float = 2.0,
    target: Callable[[SweepJob, Any], None] = run_job_in_process,
    gpus: list[str] | None = None,
) -> None:
    """Every job in its own spawned process, ``workers`` at a time.

    One process per run, not a pool: a process that dies without a word
    (the kernel's out-of-memory killer, a crash in native code) fails its own
    run only; in a ``ProcessPoolExecutor`` it would break the pool and fail
    every run in flight. ``target`` is the process body (tests replace it).
    ``gpus`` (default :func:`local_gpus`): with several, the runs are spread
    over them (:class:`GpuSpreader`).
    """
    queue = [j for j in jobs if table.rows[j.run_dir].state != "skipped"]
    if not queue:
        table.draw()
        return
    context = multiprocessing.get_context("spawn")
    spreader = GpuSpreader(local_gpus() if gpus is None else gpus)
    running: dict[Any, list] = {}  # process -> [job, receiving end, result or None]
    try:
        while queue or running:
            while queue and len(running) < workers:
                job = spreader.assign(queue.pop(0))
                receiver, sender = context.Pipe(duplex=False)
                process = context.Process(target=target, args=(job, sender), name=f"mbexplore {job.label}")
                # Listed before it starts: an interrupt right after start() still finds it to stop.
                running[process] = [job, receiver, None]
                process.start()
                sender.close()  # the child holds its own end: EOF here when it is gone
            # A receiving end that has delivered stays readable (at EOF) once the child closes it:
            # waited on only until then, or the loop would spin while the child exits.
            ready = multiprocessing.connection.wait(
                [p.sentinel for p in running] + [entry[1] for entry in running.values() if entry[2] is None],
                timeout=refresh)
            for process, entry in running.items():
                if entry[2] is None and entry[1] in ready:
                    entry[2] = _receive(entry[1])
                if process.sentinel in ready:
                    process.join()  # its exit is done but may not be reaped yet: exitcode None, sentinel ready
            for process in [p for p in running if p.exitcode is not None]:
                job, receiver, result = running.pop(process)
                if result is None and receiver.poll():
                    result = _receive(receiver)
                receiver.close()
                process.join()
                spreader.release(job)
                table.finish(job, *_outcome_of(process, result))
            table.poll()
            table.draw()
    except BaseException:
        # Interrupted (Ctrl-C, or SIGTERM via the CLI): the runs in flight stop
        # too, rather than training on unsupervised; each resumes from its last
        # saved state (written after every model training) when the sweep is run again.
        _stop_processes(list(running))
        raise
    table.draw()


def _outcome_of(process, result) -> tuple[dict | None, BaseException | None]:
    """(outcome, error) of a run's ended process from what it sent (None or False: nothing)."""
    if result:
        kind, payload = result
        return (payload, None) if kind == "outcome" else (None, payload)
    code = process.exitcode
    if code is not None and code < 0:
        how = f"killed by signal {signal.Signals(-code).name}" + (": e.g. out of memory" if -code == signal.SIGKILL else "")
    else:
        how = f"exit code {code}"
    return None, RuntimeError(f"the run's process ended without a result ({how}); run the sweep again to resume it")


def _stop_processes(processes: Sequence, timeout: float = 30.0) -> None:
    """Terminate the runs' processes now and wait for them to end (killed if they do not)."""
    processes = [p for p in processes if p.pid is not None]  # one interrupted before it started: nothing to stop
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout)
        if process.is_alive():
            process.kill()
            process.join()


PRIVATE_RAY_ENVIRONMENT = {
    # Ray on Linux replaces a loopback node address by the machine's network address unless
    # clusters are switched off (then it stays on 127.0.0.1, single node); read when Ray is imported.
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_USAGE_STATS_ENABLED": "0",  # send no usage statistics anywhere unless the user asked
}


def import_ray(private: bool = False):
    """Import Ray (:class:`AnalysisError` with the install command when it is missing).

    ``private``: the sweep will start its own instance on this machine, so Ray
    is set up (before its first import) to stay on the loopback interface.
    """
    if private:
        # The loopback setting is forced (a private instance must not listen on the network);
        # the usage-statistics one only defaults, the user may have opted in.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = PRIVATE_RAY_ENVIRONMENT["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"]
        for key, value in PRIVATE_RAY_ENVIRONMENT.items():
            os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError:
        raise AnalysisError(RAY_INSTALL_HINT) from None
    return ray


LOOPBACK = "127.0.0.1"


def start_private_loopback_ray(ray) -> None:
    """A Ray instance of this process's own on 127.0.0.1: loopback only, no dashboard.

    Ray reads ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` once, when it is first
    imported: imported earlier in the process (a notebook, the user's own code),
    it would take 127.0.0.1 for the machine's network address. So the driver's
    copy of that setting is switched off for this start too (the processes Ray
    starts read the environment, set by :func:`import_ray`), and the address
    Ray bound is checked: anything but loopback is shut down and refused.
    """
    try:
        from ray._private import ray_constants
    except ImportError:  # a Ray that moved it: the check below still holds
        ray_constants = None
    previous = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    if ray_constants is not None and previous is not None:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        ray.init(address="local", _node_ip_address=LOOPBACK, include_dashboard=False, log_to_driver=False)
    finally:
        if ray_constants is not None and previous is not None:
            ray_constants.ENABLE_RAY_CLUSTER = previous
    bound = sorted({node["NodeManagerAddress"] for node in ray.nodes()})
    if bound != [LOOPBACK]:
        ray.shutdown()
        raise AnalysisError(f"the private Ray instance bound {', '.join(bound)}, not {LOOPBACK}; start Python with "
                            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 set before Ray is imported, or give --address")


def run_ray(
    jobs: Sequence[SweepJob],
    table: ProgressTable,
    *,
    address: str | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    max_retries: int = 3,
    refresh: float = 2.0,
) -> None:
    """Every job a Ray task, retried (from its checkpoint) on failure.

    Uses the Ray connection of this process if there is one; else connects to
    ``address`` (``auto`` or ``host:port``); else starts a Ray instance bound
    to 127.0.0.1, shut down again at the end.
    """
    ray = import_ray(private=not address)
    started_here = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            start_private_loopback_ray(ray)
        started_here = True
    try:
        # A lost worker or node is retried by Ray regardless; of the run's own exceptions only
        # the I/O errors may go away (a full or flaky disk). The others (a run in use, a config
        # or checkpoint refused) would fail the same way again after rebuilding the run each time.
        remote = ray.remote(execute_job).options(
            num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=max_retries, retry_exceptions=[OSError]
        )
        refs = {}
        for job in jobs:
            if table.rows[job.run_dir].state == "skipped":
                continue
            threaded = dataclasses.replace(job, threads=max(1, int(cpus_per_run)))
            refs[remote.remote(threaded)] = job
        waiting = list(refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=len(waiting), timeout=refresh)
            for ref in done:
                try:
                    table.finish(refs[ref], ray.get(ref))
                except Exception as err:  # the task's exception after its retries
                    table.finish(refs[ref], None, err)
            table.poll()
            table.draw()
        table.draw()
    finally:
        if started_here:
            ray.shutdown()
