"""`mbexplore sweep`: a grid on the local process pool, a resumed interrupted sweep, and a loopback Ray cluster."""

from __future__ import annotations

import dataclasses
import inspect
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import run_cli

from mbexplore.analysis.sweep import ProgressTable, plan_sweep, run_ray
from mbexplore.cli import main
from mbexplore.config import load_config
from mbexplore.runner.api import start_run
from mbexplore.runner.run_dir import RunDirectory

FAST = ["planner.population_size=20", "planner.num_iterations=1", "planner.horizon=5", "model_training.num_epochs=5"]
TINY = ["--preset", "tiny", "--steps", "210", *FAST]  # one model training at step 200, then 10 planned steps


def status(path):
    return json.loads((path / "status.json").read_text())


@pytest.mark.slow
def test_local_sweep_runs_the_grid_and_a_second_call_skips_it(tmp_path):
    out = tmp_path / "sweep"
    result = run_cli("sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "1", "--out", str(out),
                     "--workers", "2", "--refresh", "0.5", *TINY)
    assert result.returncode == 0, result.stderr
    runs = [out / "cartpole" / "pets" / f"seed_{s}" for s in (0, 1)]
    for seed, run in enumerate(runs):
        episodes = len((run / "results.csv").read_text().splitlines()) - 1  # rows after the header
        assert status(run) == {"status": "finished", "env_step": 210, "episodes": episodes} and episodes > 0
        config = (run / "config.yaml").read_text()
        assert f"seed: {seed}\n" in config and "population_size: 20\n" in config and "num_steps: 210\n" in config
    assert "cartpole/pets/seed_0" in result.stdout and "2 finished" in result.stdout
    assert re.search(r"\(local, 2 at a time, \d+ torch threads? each\)", result.stdout)  # cores // workers
    before = [(r / "results.csv").read_bytes() for r in runs]

    again = run_cli("sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "1", "--out", str(out), *TINY)
    assert again.returncode == 0, again.stderr
    assert "2 skipped" in again.stdout
    assert [(r / "results.csv").read_bytes() for r in runs] == before


@pytest.mark.slow
def test_interrupted_sweep_finishes_without_redoing_the_finished_run(tmp_path):
    out = tmp_path / "sweep"
    overrides = ["train.num_steps=210", *FAST]
    finished, unfinished = (out / "cartpole" / "pets" / f"seed_{s}" for s in (0, 1))
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["seed=0", *overrides]), finished).run(progress=False)
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["seed=1", *overrides]), unfinished).run(
        progress=False, until=200)  # stopped at the checkpoint of step 200, as a killed sweep leaves it
    assert status(unfinished)["status"] == "running" and (unfinished / "checkpoints" / "state.pt").is_file()
    results = finished / "results.csv"
    kept_bytes, kept_mtime = results.read_bytes(), results.stat().st_mtime_ns
    episodes_before = len((unfinished / "results.csv").read_text().splitlines())

    result = run_cli("sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "1", "--out", str(out),
                     "--workers", "1", "--refresh", "0.5", *TINY)
    assert result.returncode == 0, result.stderr
    assert results.read_bytes() == kept_bytes and results.stat().st_mtime_ns == kept_mtime
    assert status(unfinished)["status"] == "finished" and status(unfinished)["env_step"] == 210
    assert len((unfinished / "results.csv").read_text().splitlines()) >= episodes_before
    assert "1 finished, 1 skipped" in result.stdout


def _rows_without_wall_time(run):
    lines = (run / "results.csv").read_text().splitlines()
    column = lines[0].split(",").index("wall_time")
    return [[cell for i, cell in enumerate(line.split(",")) if i != column] for line in lines]


@pytest.mark.slow
def test_until_brings_a_sweep_forward_in_stages_with_the_uninterrupted_results(tmp_path):
    reference = tmp_path / "reference"
    config = load_config("cartpole", "pets", preset="tiny", overrides=["seed=0", "train.num_steps=210", *FAST])
    start_run(config, reference).run(progress=False)
    out = tmp_path / "sweep"
    run = out / "cartpole" / "pets" / "seed_0"
    grid = ["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out),
            "--workers", "1", "--refresh", "0.2", *TINY]

    staged = run_cli(*grid, "--until", "205")
    assert staged.returncode == 0, staged.stderr
    assert "every run stops at step 205 (--until)" in staged.stdout and "1 paused" in staged.stdout
    assert status(run)["status"] == "running" and status(run)["env_step"] == 205
    kept = (run / "results.csv").read_bytes()

    again = run_cli(*grid, "--until", "205")  # nothing left to do at this stage
    assert again.returncode == 0 and "1 skipped" in again.stdout
    assert (run / "results.csv").read_bytes() == kept

    final = run_cli(*grid)
    assert final.returncode == 0 and "1 finished" in final.stdout
    assert status(run)["status"] == "finished" and status(run)["env_step"] == 210
    assert _rows_without_wall_time(run) == _rows_without_wall_time(reference)


@pytest.mark.slow
def test_ray_sweep_on_a_loopback_cluster(tmp_path, monkeypatch):
    # Set before Ray is imported (it reads them then), and for the processes it starts.
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    # Ray imported earlier in this session without the variable would take 127.0.0.1 for the
    # machine's network address; keep it on loopback all the same.
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
    out = tmp_path / "sweep"
    jobs = plan_sweep(["cartpole"], ["pets", "explore-random"], [0], out, preset="tiny", steps=210, overrides=FAST)
    ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=2, log_to_driver=False)
    try:
        assert ray.nodes()[0]["NodeManagerAddress"] == "127.0.0.1"
        assert all(node["NodeManagerAddress"] == "127.0.0.1" for node in ray.nodes())
        table = ProgressTable(jobs, stream=io.StringIO())
        run_ray(jobs, table, cpus_per_run=1, max_retries=1, refresh=0.5)  # uses this connection, leaves it open
        assert ray.is_initialized()
    finally:
        ray.shutdown()
    assert [row.state for row in table.rows.values()] == ["finished", "finished"]
    for agent in ("pets", "explore-random"):
        run = out / "cartpole" / agent / "seed_0"
        assert status(run)["status"] == "finished" and status(run)["env_step"] == 210
    assert "2 finished" in table.stream.getvalue()


def _processes_titled(fragment: str) -> list[int]:
    """PIDs of this test process's descendants (the private Ray instance's workers, never another
    session's) whose command line (a Ray worker's is its process title) contains ``fragment``."""
    parent, titled = {}, []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as handle:  # "pid (comm) state ppid ...": comm may hold spaces
                    parent[int(entry)] = int(handle.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{entry}/cmdline", "rb") as handle:
                    if fragment.encode() in handle.read():
                        titled.append(int(entry))
            except (OSError, IndexError, ValueError):
                continue

    def descends_from_us(pid: int) -> bool:
        seen = set()
        while pid in parent and pid not in seen:
            seen.add(pid)
            pid = parent[pid]
            if pid == os.getpid():
                return True
        return False

    return [pid for pid in titled if descends_from_us(pid)]


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the Ray worker through /proc")
def test_a_ray_run_whose_worker_dies_is_retried_from_its_checkpoint(tmp_path, monkeypatch):
    """A lost run (its worker process killed mid-run) is retried by Ray, resumes from its last
    checkpoint and ends with exactly the results of an uninterrupted run."""
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
    overrides = ["train.num_steps=330", *FAST]
    reference = tmp_path / "reference"
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["seed=0", *overrides]), reference).run(progress=False)
    out = tmp_path / "sweep"
    jobs = plan_sweep(["cartpole"], ["pets"], [0], out, preset="tiny", overrides=overrides)
    run = out / "cartpole" / "pets" / "seed_0"
    killed: list[int] = []

    def kill_the_worker_after_a_checkpoint():
        deadline = time.time() + 240
        while time.time() < deadline and not killed:
            try:
                step = status(run).get("env_step", 0)
            except (OSError, ValueError):
                step = 0
            workers = _processes_titled("ray::execute_job")
            if step >= 250 and workers:  # resume state saved at the training of step 250
                for pid in workers:
                    os.kill(pid, signal.SIGKILL)
                killed.extend(workers)
            time.sleep(0.05)

    ray.init(address="local", _node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=1, log_to_driver=False)
    try:
        killer = threading.Thread(target=kill_the_worker_after_a_checkpoint, daemon=True)
        killer.start()
        table = ProgressTable(jobs, stream=io.StringIO())
        run_ray(jobs, table, cpus_per_run=1, max_retries=2, refresh=0.2)
        killer.join(timeout=5)
    finally:
        ray.shutdown()
    assert killed, "the run finished before its worker could be killed"
    assert [row.state for row in table.rows.values()] == ["finished"]
    assert status(run)["status"] == "finished" and status(run)["env_step"] == 330
    assert _rows_without_wall_time(run) == _rows_without_wall_time(reference)


def test_a_sweep_of_runs_ending_inside_their_random_trial_says_so_once_per_task_and_agent(tmp_path):
    from mbexplore.analysis.sweep import plan_sweep

    told = []
    plan_sweep(["cartpole", "reacher"], ["pets", "explore-random", "random"], [0, 1, 2], tmp_path, preset="tiny",
               steps=10, overrides=["train.trial_length=20"], warn=told.append)
    reason = ("train.num_steps=10 ends inside the random trial of 20 steps: this {} run acts at random "
              "throughout and never trains a model (give train.num_steps >= 20)")
    assert told == [f"{task}/{agent}: {reason.format(agent)}"
                    for task in ("cartpole", "reacher") for agent in ("pets", "explore-random")]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--tasks", "cartpol", "--agents", "pets", "--seeds", "0"], "unknown task 'cartpol' (allowed: cartpole"),
        (["--tasks", "halfcheetah:velocity_4", "--agents", "pets", "--seeds", "0"], "train on a reward variant with"),
        (["--tasks", "cartpole", "--agents", "ppo", "--seeds", "0"], "unknown agent 'ppo' (allowed: pets"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "x"], "invalid seed 'x'"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "planner.horizn=3"], "unknown key 'planner.horizn'"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--preset", "huge"], "unknown preset 'huge'"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--address", "auto"], "--address applies to --backend ray"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--workers", "0"], "--workers must be >= 1"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--until", "0"], "--until must be >= 1 (got 0)"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "1", "seed=5"],
         "'seed=5' cannot be an override in a sweep: its seeds are --seeds"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "task=reacher"],
         "'task=reacher' cannot be an override in a sweep: its tasks are --tasks"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "agent=explore-random"],
         "'agent=explore-random' cannot be an override in a sweep: its agents are --agents"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "preset=tiny"],
         "'preset=tiny' cannot be an override in a sweep: its preset is --preset"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--steps", "9", "train.num_steps=20"],
         "train.num_steps is set twice, as 'train.num_steps=9' and 'train.num_steps=20'; --steps N is"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--backend", "ray", "--workers", "2"],
         "--workers applies to --backend local"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--preset", "tiny", "stray"],
         "unexpected argument 'stray' (overrides are key=value"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--cpus-per-run", "2"],
         "--cpus-per-run applies to --backend ray"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--refresh", "0"],
         "--max-retries must be >= 0 and --refresh a number of seconds > 0 (got 3, 0.0)"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--refresh", "nan"],
         "--refresh a number of seconds > 0 (got 3, nan)"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--refresh", "inf"],
         "--refresh a number of seconds > 0 (got 3, inf)"),
        # (checked before Ray is imported: these need no Ray)
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--backend", "ray", "--refresh", "nan"],
         "--refresh a number of seconds > 0 (got 3, nan)"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--backend", "ray", "--cpus-per-run", "nan"],
         "--cpus-per-run must be a number > 0 and --gpus-per-run one >= 0 (got nan, 0.0)"),
        (["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--backend", "ray", "--gpus-per-run", "inf"],
         "--cpus-per-run must be a number > 0 and --gpus-per-run one >= 0 (got 1.0, inf)"),
    ],
)
def test_sweep_bad_input_starts_nothing(tmp_path, capsys, args, fragment):
    out = tmp_path / "sweep"
    assert main(["sweep", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert not out.exists()


def test_a_sweep_into_a_folder_it_cannot_write_starts_nothing(tmp_path, capsys, monkeypatch):
    """--out under a file, or in a read-only folder: one line before any run starts (each run
    failing on its own would print one failure per run)."""
    from mbexplore.analysis import commands

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    grid = ["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "1", "--preset", "tiny"]
    assert main([*grid, "--out", str(blocker / "sweep")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{blocker} is a file, not a folder" in err[0], err
    locked = tmp_path / "read-only"
    locked.mkdir()
    real = commands.os.access  # as for a folder this user may not write (root may write anything)
    monkeypatch.setattr(commands.os, "access", lambda path, mode: False if (
        Path(path) == locked and mode & os.W_OK) else real(path, mode))
    assert main([*grid, "--out", str(locked / "sweep")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"the folder {locked} is not writable" in err[0], err
    assert list(locked.iterdir()) == []


def test_more_workers_than_cores_is_warned_about(tmp_path, capsys, monkeypatch):
    from mbexplore.analysis import sweep

    monkeypatch.setattr(sweep, "available_cores", lambda: 2)
    run = tmp_path / "cartpole" / "pets" / "seed_0"
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["train.num_steps=210"]), run)
    RunDirectory(run).write_status("finished", env_step=210, episodes=5)  # nothing to run
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(tmp_path),
                 "--preset", "tiny", "--steps", "210", "--workers", "3", "--refresh", "0.1"]) == 0
    captured = capsys.readouterr()
    assert "mbexplore: warning: --workers 3 on 2 cores: the runs share cores" in captured.err
    assert "1 skipped" in captured.out


def _seed_1_dies_the_others_report(job, connection):
    """A run process body for the test below (module level: spawned processes import it)."""
    if job.seed == 1:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer ends a process
    if job.seed == 2:
        os._exit(3)  # ends without a word, not killed
    connection.send(("outcome", {"outcome": "started", "finished": True, "env_step": 210, "last_return": 9.5}))
    connection.close()


def test_a_run_process_that_dies_fails_its_own_run_only(tmp_path):
    from mbexplore.analysis.sweep import run_job_in_process, run_local

    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1, 2, 3], tmp_path, preset="tiny", steps=210)
    table = ProgressTable(jobs, stream=io.StringIO(), started_at=0.0)
    run_local(jobs, 2, table, refresh=0.1, target=_seed_1_dies_the_others_report)
    states = {row.job.seed: (row.state, row.error) for row in table.rows.values()}
    assert states[0] == states[3] == ("finished", None)
    assert states[1][0] == "failed" and "ended without a result (killed by signal SIGKILL: e.g. out of memory)" in states[1][1]
    assert states[2][0] == "failed" and "ended without a result (exit code 3); run the sweep again" in states[2][1]
    assert inspect.signature(run_local).parameters["target"].default is run_job_in_process  # the default body


class _NeedsTwoArguments(Exception):
    """Pickles, but cannot be unpickled: its one stored argument does not fit its __init__."""

    def __init__(self, what, why):
        super().__init__(f"{what}: {why}")


def _reports_then_lingers_or_sends_what_cannot_be_read(job, connection):
    """A run process body for the test below: seed 0 reports (no episode finished: NaN) and takes
    a while to exit, as a real run's process does after importing torch; seed 1 sends an error
    that the sweep cannot read back."""
    if job.seed == 0:
        connection.send(("outcome", {"outcome": "started", "finished": False, "env_step": 50,
                                     "last_return": float("nan")}))
        connection.close()
        time.sleep(1.5)
    else:
        connection.send(("error", _NeedsTwoArguments("disk", "gone")))
        connection.close()


def test_a_run_that_reported_is_waited_for_without_spinning_and_an_unreadable_error_fails_it_alone(tmp_path):
    from mbexplore.analysis.sweep import _picklable, run_local

    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1], tmp_path, preset="tiny", steps=210)
    table = ProgressTable(jobs, stream=io.StringIO(), started_at=0.0)
    polls = []
    table.poll = lambda: polls.append(time.monotonic())
    run_local(jobs, 2, table, refresh=30.0, target=_reports_then_lingers_or_sends_what_cannot_be_read)
    # Each pass waits for something new (a result, an exit) or the 30 s refresh: a handful of passes,
    # not one per microsecond while seed 0's process lingers after its result.
    assert len(polls) <= 6, len(polls)
    rows = {row.job.seed: row for row in table.rows.values()}
    assert rows[0].state == "paused" and rows[0].last_return is None and rows[0].env_step == 50
    assert rows[1].state == "failed" and "the run's result could not be read back (TypeError" in rows[1].error
    # What a real run's process sends is checked the same way before it goes: as a RuntimeError.
    converted = _picklable(_NeedsTwoArguments("disk", "gone"))
    assert type(converted) is RuntimeError and str(converted) == "_NeedsTwoArguments: disk: gone"


def _reports_its_visible_gpu(job, connection):
    """A run process body for the test below: what a run would see as its GPUs."""
    from mbexplore.analysis.sweep import show_only_its_gpu

    show_only_its_gpu(job)
    time.sleep(0.3 if job.seed < 2 else 0.0)  # the first two overlap, so they need different GPUs
    connection.send(("outcome", {"outcome": "started", "finished": True, "env_step": 210,
                                 "last_return": float(os.environ.get("CUDA_VISIBLE_DEVICES", "-1") or -1)}))
    connection.close()


def test_the_gpu_spreader_gives_the_least_busy_gpu_and_takes_it_back(tmp_path):
    from mbexplore.analysis.sweep import GpuSpreader

    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1, 2, 3, 4], tmp_path, preset="tiny", steps=210)
    spreader = GpuSpreader(["a", "b", "c"])
    given = [spreader.assign(job) for job in jobs[:3]]
    assert [job.visible_gpu for job in given] == ["a", "b", "c"] and spreader.load == {"a": 1, "b": 1, "c": 1}
    spreader.release(given[1])
    assert spreader.assign(jobs[3]).visible_gpu == "b"  # the one freed, not the first
    spreader.release(given[0])
    spreader.release(given[2])
    assert spreader.load == {"a": 0, "b": 1, "c": 0}
    assert spreader.assign(jobs[4]).visible_gpu == "a"
    cpu = dataclasses.replace(jobs[0], config={**jobs[0].config, "device": "cpu"})
    pinned = dataclasses.replace(jobs[1], config={**jobs[1].config, "device": "cuda:2"})
    assert spreader.assign(cpu).visible_gpu is None and spreader.assign(pinned).visible_gpu is None
    assert spreader.load == {"a": 1, "b": 1, "c": 1}  # the pinned run counts where it runs (cuda:2 = "c")
    spreader.release(pinned)
    spreader.release(cpu)
    assert spreader.load == {"a": 1, "b": 1, "c": 0}
    assert GpuSpreader(["only"]).assign(jobs[0]).visible_gpu is None


def test_a_local_sweep_on_several_gpus_gives_each_run_the_least_busy_one(tmp_path, monkeypatch):
    from mbexplore.analysis.sweep import run_local

    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1, 2], tmp_path, preset="tiny", steps=210)
    cpu_job = plan_sweep(["cartpole"], ["pets"], [3], tmp_path, preset="tiny", steps=210, overrides=["device=cpu"])
    table = ProgressTable([*jobs, *cpu_job], stream=io.StringIO(), started_at=0.0)
    run_local([*jobs, *cpu_job], 2, table, refresh=0.1, target=_reports_its_visible_gpu, gpus=["4", "7"])
    seen = {row.job.seed: row.last_return for row in table.rows.values()}
    assert {seen[0], seen[1]} == {4.0, 7.0}  # running together: one GPU each
    assert seen[2] in (4.0, 7.0)  # started when one of them was free again
    assert seen[3] == -1.0  # a CPU run is shown no GPU of its own choosing
    one = ProgressTable(jobs, stream=io.StringIO(), started_at=0.0)
    run_local(jobs, 2, one, refresh=0.1, target=_reports_its_visible_gpu, gpus=["0"])
    assert {row.last_return for row in one.rows.values()} == {-1.0}  # one GPU: nothing to spread


def test_the_ray_backend_gets_its_resources_per_run_as_numbers(tmp_path, monkeypatch):
    """What cmd_sweep hands run_ray (a list of GPUs there once made Ray refuse every sweep)."""
    from mbexplore.analysis import sweep

    seen = {}
    monkeypatch.setattr(sweep, "run_ray", lambda jobs, table, **kwargs: seen.update(kwargs))
    monkeypatch.setattr(sweep, "import_ray", lambda private=False: None)
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(tmp_path / "s"),
                 "--backend", "ray", "--gpus-per-run", "0.5", "--cpus-per-run", "2", "--preset", "tiny"]) == 0
    assert seen["gpus_per_run"] == 0.5 and seen["cpus_per_run"] == 2.0
    assert isinstance(seen["gpus_per_run"], float) and isinstance(seen["cpus_per_run"], float)


def test_a_run_another_process_starts_between_the_check_and_the_start_gets_a_sweeps_message(tmp_path, monkeypatch):
    from mbexplore.analysis.sweep import execute_job
    from mbexplore.runner import api

    job = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", steps=210)[0]

    def beaten_to_it(config, path, **kwargs):
        Path(path).mkdir(parents=True, exist_ok=True)
        (Path(path) / "config.yaml").write_text("task: cartpole\n")  # the other process's run
        raise api.RunDirectoryError(f"{path} already holds an unfinished run; use --resume to continue it, "
                                    "--overwrite to replace it, or another --out")

    monkeypatch.setattr(api, "start_run", beaten_to_it)
    with pytest.raises(api.RunDirectoryError, match=r"was started by another process meanwhile \(another sweep over "
                                                    r"the same runs\?\); run this sweep again later to continue it"):
        execute_job(job)


def test_sweep_refuses_a_folder_with_stray_files(tmp_path, capsys):
    stray = tmp_path / "sweep" / "cartpole" / "pets" / "seed_0"
    stray.mkdir(parents=True)
    (stray / "notes.txt").write_text("mine")
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(tmp_path / "sweep")]) == 2
    assert "holds files but no run" in capsys.readouterr().err
    assert sorted(p.name for p in stray.iterdir()) == ["notes.txt"]


def test_ray_backend_without_ray_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    out = tmp_path / "sweep"
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out), "--backend", "ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'mbexplore[ray]'" in err[0]
    assert not out.exists()


def test_progress_table_reads_status_and_results(tmp_path):
    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1], tmp_path, preset="tiny", steps=400)
    run = RunDirectory(jobs[0].run_dir)
    run.path.mkdir(parents=True)
    run.write_status("running", env_step=200, episodes=3)
    (run.path / "results.csv").write_text("env_step,episode,episode_reward\n180,3,17.0\n250,4,42.5\n260,5,9")
    table = ProgressTable(jobs, stream=io.StringIO(), started_at=0.0)
    table.poll()
    lines = table.lines()
    assert "cartpole/pets/seed_0" in lines[1] and "running" in lines[1] and "250/400 ( 62%)" in lines[1]
    assert lines[1].split()[-3] == "42.5"  # the half-written last row is not read (then s/step, left)
    assert "queued" in lines[2] and "0/400" in lines[2]


def test_progress_table_estimates_the_time_left_from_the_steps_it_saw(tmp_path):
    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1], tmp_path, preset="tiny", steps=400, until=300)
    run = RunDirectory(jobs[0].run_dir)
    run.path.mkdir(parents=True)
    now = [1000.0]
    table = ProgressTable(jobs, stream=io.StringIO(), clock=lambda: now[0], started_at=0.0)
    run.write_status("running", env_step=100, episodes=1)
    table.poll()
    header, first, queued = table.lines()[:3]
    assert header.split()[-2:] == ["s/step", "left"]
    assert first.split()[-2:] == ["-", "-"]  # no step seen yet: no rate
    now[0] += 150.0
    run.write_status("running", env_step=160, episodes=2)
    table.poll()
    first = table.lines()[1]
    # 60 steps in 150 s: 2.5 s/step; 140 steps to its --until 300: 350 s.
    assert first.split()[-3:] == ["2.50", "6", "min"]
    assert table.lines()[2].split()[-2:] == ["-", "-"]  # queued
    # Much later, 200 steps: the rate is over the last 15 minutes, from the last
    # sample at least that old (160 at t = 1150), not from the first sighting.
    now[0] = 2200.0
    run.write_status("running", env_step=200, episodes=3)
    table.poll()
    assert table.lines()[1].split()[-3] == f"{(2200 - 1150) / (200 - 160):.2f}"
    table.finish(jobs[0], {"outcome": "resumed", "finished": False, "env_step": 300})
    assert table.lines()[1].split()[-2:] == ["-", "-"]  # paused: nothing left to estimate


def test_duration_texts():
    from mbexplore.analysis.sweep import _duration

    assert [_duration(x) for x in (44.6, 90, 3599, 3600, 11_100)] == ["45 s", "2 min", "60 min", "1 h 00", "3 h 05"]


def test_progress_table_skips_runs_already_at_the_until_step(tmp_path):
    jobs = plan_sweep(["cartpole"], ["pets"], [0, 1], tmp_path, preset="tiny", steps=400, until=250)
    assert [job.until for job in jobs] == [250, 250]
    for job, step in zip(jobs, (250, 240)):
        run = RunDirectory(job.run_dir)
        run.path.mkdir(parents=True)
        run.write_status("running", env_step=step, episodes=3)
    table = ProgressTable(jobs, stream=io.StringIO(), started_at=0.0)
    assert [row.state for row in table.rows.values()] == ["skipped", "queued"]
    table.finish(jobs[1], {"outcome": "resumed", "finished": False, "env_step": 250})
    assert [row.state for row in table.rows.values()] == ["skipped", "paused"]
    assert "1 paused, 1 skipped" in table.lines()[-1]


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_table_redraws_in_place_on_a_terminal(tmp_path):
    jobs = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", steps=400)
    table = ProgressTable(jobs, stream=Terminal())
    table.draw()
    table.draw()
    text = table.stream.getvalue()
    assert text.count("cartpole/pets/seed_0") == 2 and text.count("\x1b[3F\x1b[J") == 1  # up 3 lines, clear, redraw


def test_a_failing_run_is_reported_and_the_sweep_exits_1(tmp_path):
    out = tmp_path / "sweep"
    broken = out / "cartpole" / "pets" / "seed_0"
    config = load_config("cartpole", "pets", preset="tiny", overrides=["seed=0", "train.num_steps=210", *FAST])
    start_run(config, broken)  # config.yaml and status.json, as a run killed at once leaves them
    (broken / "checkpoints").mkdir()
    (broken / "checkpoints" / "state.pt").write_bytes(b"not a checkpoint")
    result = run_cli("sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out),
                     "--workers", "1", "--refresh", "0.2", *TINY)
    assert result.returncode == 1
    assert "1 failed" in result.stdout
    lines = [line for line in result.stderr.splitlines() if "failed:" in line]
    assert len(lines) == 1 and str(broken) in lines[0]


def test_an_existing_run_with_another_config_is_kept_with_a_warning(tmp_path):
    run = tmp_path / "cartpole" / "pets" / "seed_0"
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["planner.horizon=7"]), run)
    warnings = []
    jobs = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", warn=warnings.append)
    assert len(jobs) == 1 and len(warnings) == 1
    assert "keeps its own config.yaml" in warnings[0] and "planner.horizon" in warnings[0]
    assert "horizon: 7\n" in (run / "config.yaml").read_text()


def test_a_longer_steps_extends_existing_runs_and_a_shorter_one_is_warned_about(tmp_path):
    run = tmp_path / "cartpole" / "pets" / "seed_0"
    start_run(load_config("cartpole", "pets", preset="tiny", overrides=["train.num_steps=400"]), run)
    RunDirectory(run).write_status("finished", env_step=400, episodes=8)
    warnings = []
    (job,) = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", steps=600, warn=warnings.append)
    assert job.num_steps == 600 and warnings == [f"{run}: extending the run from 400 to 600 steps (the sweep's train.num_steps)"]
    table = ProgressTable([job], stream=io.StringIO(), started_at=0.0)
    assert table.rows[job.run_dir].state == "queued"  # finished at 400, but the sweep goes on to 600
    table.poll()
    assert "400/600" in table.lines()[1]
    warnings.clear()
    (job,) = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", steps=300, warn=warnings.append)
    # Shorter: the run keeps its own length (and the table says so), with a warning.
    assert job.num_steps == 400 and len(warnings) == 1 and "train.num_steps" in warnings[0]
    table = ProgressTable([job], stream=io.StringIO(), started_at=0.0)
    assert table.rows[job.run_dir].state == "skipped" and "400/400" in table.lines()[1]
    assert "num_steps: 400\n" in (run / "config.yaml").read_text()


@pytest.mark.slow
def test_a_sweep_with_a_longer_steps_continues_a_finished_run_as_one_run(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out), "--workers", "1",
            "--preset", "tiny", *FAST]
    assert run_cli(*args, "--steps", "210").returncode == 0
    run = out / "cartpole" / "pets" / "seed_0"
    before = (run / "results.csv").read_text()
    longer = run_cli(*args, "--steps", "260")
    assert longer.returncode == 0, longer.stderr
    assert "extending the run from 210 to 260 steps" in longer.stderr
    assert status(run)["status"] == "finished" and status(run)["env_step"] == 260
    assert "num_steps: 260\n" in (run / "config.yaml").read_text()
    assert (run / "results.csv").read_text().startswith(before)
    assert "1 finished" in longer.stdout


def test_a_folder_holding_only_a_lock_is_a_run_to_start(tmp_path):
    run = tmp_path / "cartpole" / "pets" / "seed_0"
    run.mkdir(parents=True)
    (run / ".lock").write_text("")  # a run killed right after creating its folder
    (job,) = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny")
    assert job.run_dir == str(run)


def test_sweep_paths_that_are_files_are_one_clear_error(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(tmp_path / "file"),
                 "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "is a file, not a folder" in err[0]
    root = tmp_path / "root"
    (root / "cartpole").mkdir(parents=True)
    (root / "cartpole" / "pets").write_text("x")
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(root),
                 "--preset", "tiny"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a run path" in err[0] and "pets is a file, not a folder" in err[0]
    assert sorted(p.name for p in root.rglob("*")) == ["cartpole", "pets"]


def test_the_rate_stays_known_between_the_sparse_progress_of_long_episodes(tmp_path):
    (job,) = plan_sweep(["cartpole"], ["pets"], [0], tmp_path, preset="tiny", steps=5000)
    row = ProgressTable([job], stream=io.StringIO(), started_at=0.0).rows[job.run_dir]
    row.env_step = 0
    row.record(0.0, 0)
    row.env_step = 1000
    row.record(1000.0, 1000)  # a 1,000-step episode ended
    assert row.seconds_per_step(1899.0) == pytest.approx(1.899)
    # Past the window the newest old-enough sample is the current step itself: anchored before it.
    assert row.seconds_per_step(1901.0) == pytest.approx(1.901)
    assert row.seconds_per_step(3000.0) == pytest.approx(3.0)  # no progress since: slower


@pytest.mark.slow
def test_a_private_ray_instance_stays_on_loopback_even_if_ray_was_imported_without_the_setting(monkeypatch):
    """As in a notebook that imported Ray before mbexplore: Ray's copy of the cluster setting is on
    (Linux's default), which would make it take 127.0.0.1 for the machine's network address."""
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants

    from mbexplore.analysis.sweep import import_ray, start_private_loopback_ray

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "1")
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", True)
    assert not ray.is_initialized()
    import_ray(private=True)  # the environment for the processes Ray starts
    assert os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0"
    start_private_loopback_ray(ray)
    try:
        assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}
        assert ray_constants.ENABLE_RAY_CLUSTER is True  # given back as it was found
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_ray_backend_without_an_address_starts_and_stops_a_private_loopback_instance(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "sweep"
    result = run_cli("sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out),
                     "--backend", "ray", "--refresh", "0.5", *TINY)
    assert result.returncode == 0, result.stderr
    assert "(ray (private instance on 127.0.0.1))" in result.stdout and "1 finished" in result.stdout
    assert status(out / "cartpole" / "pets" / "seed_0")["status"] == "finished"


@pytest.mark.slow
def test_sigterm_stops_a_local_sweep_and_its_runs_and_the_sweep_continues_later(tmp_path):
    """SIGTERM to the sweep's own process (``kill PID``, a scheduler's stop) ends its worker
    processes too; before, they trained on unsupervised beside any sweep started next."""
    from mbexplore.runner.run_dir import RunDirectory

    out = tmp_path / "sweep"
    run = out / "cartpole" / "pets" / "seed_0"
    args = ["--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out), "--workers", "1",
            "--refresh", "0.2", "--preset", "tiny", "--steps", "3000", *FAST]
    proc = subprocess.Popen([sys.executable, "-m", "mbexplore", "sweep", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONHASHSEED="0"))
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        try:
            if status(run).get("env_step", 0) >= 250:  # resume states saved at 200 and 250
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)  # to the sweep process alone, not its process group
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "interrupted; run the same sweep command again to continue" in stderr
    RunDirectory(run).lock().release()  # no worker holds the run any more
    stopped_at = status(run)["env_step"]
    logs = (run / "results.csv").read_bytes(), (run / "model_train.csv").read_bytes()
    time.sleep(1.0)
    assert (status(run)["env_step"], (run / "results.csv").read_bytes(),
            (run / "model_train.csv").read_bytes()) == (stopped_at, *logs)

    again = run_cli("sweep", *args, "--until", str(stopped_at + 50))
    assert again.returncode == 0, again.stderr
    assert status(run) == {"status": "running", "env_step": stopped_at + 50, "episodes": status(run)["episodes"]}


def test_a_private_ray_instance_is_kept_on_the_loopback_interface_whatever_the_environment(monkeypatch):
    pytest.importorskip("ray")
    from mbexplore.analysis.sweep import import_ray

    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "1")  # would let Ray use the network address
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "1")  # the user's own choice, kept
    import_ray(private=True)
    assert os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0"
    assert os.environ["RAY_USAGE_STATS_ENABLED"] == "1"


def test_ctrl_c_while_a_sweep_is_planned_is_one_line(tmp_path, capsys, monkeypatch):
    from mbexplore.analysis import sweep

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "plan_sweep", interrupted)
    out = tmp_path / "sweep"
    assert main(["sweep", "--tasks", "cartpole", "--agents", "pets", "--seeds", "0", "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip() == "interrupted before any run started"
    assert not out.exists()
