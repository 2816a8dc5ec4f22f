"""Exact resume after SIGKILL, and bit-identical determinism for a seed."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ARGS = ["train", "cartpole", "--preset", "tiny", "--quiet", "--steps", "450", "--seed", "2",
        "train.freq_model_checkpoint=100", "device=cpu"]


def _rows(run: Path) -> list[dict]:
    with open(run / "results.csv") as f:
        return [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]


def _model_rows(run: Path) -> list[dict]:
    with open(run / "model_train.csv") as f:
        return [{k: v for k, v in row.items() if k != "duration_s"} for row in csv.DictReader(f)]


SIGKILL_AT_STEP_320 = """
import os, signal, sys
from mbexplore.runner import loop
one_step = loop.TrainingRun._one_step
def killed_at_320(self, bar):
    if self.env_step == 320:
        os.kill(os.getpid(), signal.SIGKILL)
    return one_step(self, bar)
loop.TrainingRun._one_step = killed_at_320
from mbexplore.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_results(cli, tmp_path):
    reference = tmp_path / "reference"
    done = cli(*ARGS, "--out", str(reference))
    assert done.returncode == 0, done.stderr

    killed = tmp_path / "killed"
    # The child kills itself with SIGKILL at a fixed step (past the checkpoint at 300, before the one
    # at 400), however fast the machine: what a kill -9 or the OOM killer does, at a known point.
    result = subprocess.run([sys.executable, "-c", SIGKILL_AT_STEP_320, *ARGS, "--out", str(killed)],
                            capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert json.loads((killed / "status.json").read_text())["env_step"] == 300  # its last checkpoint

    resumed = cli("train", "--resume", str(killed))
    assert resumed.returncode == 0, resumed.stderr
    assert _rows(killed) == _rows(reference)
    assert _model_rows(killed) == _model_rows(reference)
    assert json.loads((killed / "status.json").read_text())["status"] == "finished"


@pytest.mark.slow
def test_same_seed_same_results_bit_for_bit(cli, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        result = cli(*ARGS[:5], "--steps", "300", "--seed", "5", "--out", str(out))
        assert result.returncode == 0, result.stderr
    assert _rows(a) == _rows(b)
    assert (a / "model_train.csv").exists() and _model_rows(a) == _model_rows(b)
    other = tmp_path / "c"
    assert cli(*ARGS[:5], "--steps", "300", "--seed", "6", "--out", str(other)).returncode == 0
    assert _rows(other) != _rows(a)


@pytest.mark.slow
def test_until_pauses_between_checkpoints_and_resume_redoes_nothing(cli, tmp_path):
    """`--until` stops at any step (here mid-episode, between two trainings) with the resume state written there."""
    short = [*ARGS[:5], "--steps", "330", "--seed", "3", "device=cpu"]
    reference = tmp_path / "reference"
    assert cli(*short, "--out", str(reference)).returncode == 0

    paused = tmp_path / "paused"
    first = cli(*[a for a in short if a != "--quiet"], "--until", "257", "--out", str(paused))
    assert first.returncode == 0, first.stderr
    assert "paused" in first.stdout and "at env step 257 of 330" in first.stdout
    assert json.loads((paused / "status.json").read_text()) == {"status": "running", "env_step": 257,
                                                                "episodes": len(_rows(paused))}
    status_before = (paused / "status.json").read_text()
    for refused, fragment in [(["--until", "257"], "--until 257 is not past the step the run has reached (257)"),
                              (["--agent", "explore-random", "--preset", "tiny"], "--agent, --preset cannot be combined with --resume"),
                              (["--out", str(tmp_path / "elsewhere")], "--out cannot be combined with --resume")]:
        result = cli("train", "--resume", str(paused), *refused)
        assert result.returncode == 2 and fragment in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert (paused / "status.json").read_text() == status_before
    resumed = cli("train", "--resume", str(paused))
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stdout and "at env step 257" in resumed.stdout
    assert _rows(paused) == _rows(reference)
    assert _model_rows(paused) == _model_rows(reference)
    assert json.loads((paused / "status.json").read_text())["status"] == "finished"


def test_until_below_one_is_refused(cli, tmp_path):
    result = cli("train", "cartpole", "--until", "0", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert result.stderr.strip() == "mbexplore: error: --until must be >= 1 (got 0)"
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ one process per run directory

TINY_OVERRIDES = ["train.num_steps=210", "planner.population_size=20", "planner.num_iterations=1",
                  "planner.horizon=5", "model_training.num_epochs=5", "device=cpu"]


def _tiny_config(seed: int = 0):
    from mbexplore.config import load_config

    return load_config("cartpole", "pets", preset="tiny", overrides=[f"seed={seed}", *TINY_OVERRIDES])


def test_a_run_directory_lock_has_one_holder_and_is_given_back(tmp_path):
    from mbexplore.runner.run_dir import RunDirectory, RunDirectoryInUse

    directory = RunDirectory(tmp_path / "run")
    first = directory.lock()
    assert first.held and directory.lock_path.read_text().strip() == f"{os.getpid()} {socket.gethostname()}"
    with pytest.raises(RunDirectoryInUse, match=rf"is being trained by another process \(pid {os.getpid()}\)"):
        directory.lock()  # flock: a second open of the file conflicts, also within one process
    first.release()
    assert not first.held
    assert directory.lock_path.read_text() == ""  # a clean release names no trainer
    directory.lock().release()  # free again


def test_a_run_names_its_trainer_only_while_one_lives(tmp_path):
    from mbexplore.runner.run_dir import RunDirectory

    directory = RunDirectory(tmp_path / "run")
    assert directory.trainer() is None  # no .lock yet
    held = directory.lock()
    assert directory.trainer() == f"pid {os.getpid()}"
    held.release()
    assert directory.trainer() is None
    # kill -9 leaves the file as it was: a pid whose process has ended is no trainer.
    # A pid above the kernel's pid_max is no process and can never become one (an ended child's
    # pid could be reused meanwhile).
    pid_max = Path("/proc/sys/kernel/pid_max")
    dead_pid = int(pid_max.read_text()) + 1 if pid_max.is_file() else 2**22 + 1
    directory.lock_path.write_text(f"{dead_pid} {socket.gethostname()}\n")
    assert directory.trainer() is None
    # A lock written by an earlier version (the pid alone) of a live process.
    directory.lock_path.write_text(f"{os.getpid()}\n")
    assert directory.trainer() == f"pid {os.getpid()}"
    # Another host's process cannot be checked from here: it is named with its host.
    directory.lock_path.write_text(f"{dead_pid} some-other-host\n")
    assert directory.trainer() == f"pid {dead_pid} on some-other-host"
    directory.lock_path.write_text("garbage\n")
    assert directory.trainer() is None


def test_a_run_describes_its_state_for_people(tmp_path):
    from mbexplore.runner.run_dir import RunDirectory

    directory = RunDirectory(tmp_path / "run")
    assert directory.describe_state() == "absent"
    directory.path.mkdir()
    assert directory.describe_state() == "empty"
    directory.write_status("running", env_step=4000, episodes=4)
    # status.json says running, but no process holds the lock: stopped by --until, Ctrl-C or a crash.
    assert directory.describe_state() == "stopped at step 4,000 (resumable)"
    held = directory.lock()
    assert directory.describe_state() == f"training (pid {os.getpid()})"
    held.release()
    directory.write_status("finished", env_step=5000, episodes=5)
    assert directory.describe_state() == "finished"


def test_a_folder_with_only_a_lock_counts_as_empty(tmp_path):
    from mbexplore.runner.run_dir import RunDirectory

    directory = RunDirectory(tmp_path / "run")
    assert not directory.holds_other_files()  # absent
    directory.path.mkdir()
    directory.lock().release()  # a lone .lock: a process killed right after creating the folder
    assert directory.lock_path.exists() and not directory.holds_other_files()
    (directory.path / ".config.yaml.0123456789ab.tmp").write_text("task: cartp")  # killed mid-write
    assert not directory.holds_other_files()
    (directory.path / "notes.txt").write_text("mine")
    assert directory.holds_other_files()


def test_a_run_killed_while_writing_its_first_config_can_be_started_again(tmp_path):
    from mbexplore.runner.api import start_run
    from mbexplore.runner.run_dir import RunDirectory

    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    directory.lock().release()
    (directory.path / ".config.yaml.0123456789ab.tmp").write_text("task: cartp")
    run = start_run(_tiny_config(), directory.path)
    run.close()
    assert sorted(p.name for p in directory.path.iterdir()) == [".lock", "config.yaml", "status.json"]


def test_a_run_can_start_in_the_working_folder_which_is_kept_not_recreated(tmp_path, monkeypatch):
    """``--out .``: an empty working folder (here with the .lock and a write temporary a killed start
    left) becomes the run, the same folder, not a re-created one the process is no longer in; a run
    there cannot be replaced with --overwrite from inside it."""
    from mbexplore.runner.api import RunDirectoryError, start_run
    from mbexplore.runner.run_dir import RunDirectory

    work = tmp_path / "work"
    work.mkdir()
    RunDirectory(work).lock().release()
    (work / ".status.json.0123456789ab.tmp").write_text("{")
    inode = work.stat().st_ino
    monkeypatch.chdir(work)
    run = start_run(_tiny_config(), ".")
    run.close()
    assert work.stat().st_ino == inode and Path.cwd() == work
    assert sorted(p.name for p in work.iterdir()) == [".lock", "config.yaml", "status.json"]
    with pytest.raises(RunDirectoryError, match="cannot --overwrite .: the command runs inside it"):
        start_run(_tiny_config(seed=1), ".", overwrite=True)
    monkeypatch.chdir(tmp_path)
    start_run(_tiny_config(seed=1), "work", overwrite=True).close()  # from outside it, it can
    assert "seed: 1" in (work / "config.yaml").read_text()


def test_a_run_folder_another_process_claims_while_this_one_builds_is_left_to_it(tmp_path, monkeypatch):
    """Two starts in one new folder at once: the one that takes the folder's lock first has it; the
    other gets the in-use error and neither deletes nor writes anything of the first's."""
    from mbexplore.runner import api
    from mbexplore.runner.run_dir import RunDirectory, RunDirectoryInUse

    run_dir = tmp_path / "run"
    real = api.TrainingRun
    claimed = []

    def building_while_another_process_claims_the_folder(config, directory, task=None):
        other = RunDirectory(run_dir)
        other.path.mkdir(parents=True)
        claimed.append(other.lock())  # the other start holds the lock, its config not yet written
        return real(config, directory, task)

    monkeypatch.setattr(api, "TrainingRun", building_while_another_process_claims_the_folder)
    with pytest.raises(RunDirectoryInUse, match="is being trained by another process"):
        api.start_run(_tiny_config(), run_dir)
    assert claimed[0].held and [p.name for p in run_dir.iterdir()] == [".lock"]
    claimed[0].release()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without a CUDA device")
def test_a_run_of_another_device_is_refused_on_resume_with_one_line_and_left_as_it_was(tmp_path):
    """Checkpointed random streams are the device's own: a CUDA run (or an ``auto`` run that got a
    GPU) cannot continue on a CPU machine; the refusal names why and touches nothing."""
    import torch

    from mbexplore.runner.api import RunDirectoryError, resume_run, start_run
    from mbexplore.runner.run_dir import RunDirectory

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).run(progress=False, until=200)
    directory = RunDirectory(run_dir)
    state = torch.load(directory.state_path, weights_only=False)
    assert state["device_type"] == "cpu"
    state["device_type"] = "cuda"  # what an `auto` run on a GPU machine saves
    torch.save(state, directory.state_path)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != ".lock"}
    with pytest.raises(RuntimeError, match="was saved on a cuda device and its random streams are that device's"):
        resume_run(run_dir)
    after = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before and directory.trainer() is None

    state["device_type"], state["version"] = "cpu", -1  # a checkpoint of another format
    torch.save(state, directory.state_path)
    with pytest.raises(RuntimeError, match=r"state.pt: checkpoint version -1 is not \d+"):
        resume_run(run_dir)

    config_text = directory.config_path.read_text()
    directory.config_path.write_text(config_text.replace("device: cpu", "device: cuda"))
    with pytest.raises(RunDirectoryError, match="trains on 'cuda' .* resume it on a machine where torch sees a CUDA"):
        resume_run(run_dir)


def test_a_run_on_a_gpu_index_this_machine_lacks_names_the_devices_it_may_use(tmp_path, monkeypatch):
    """A cuda:1 run resumed where torch sees one GPU: --device is refused with --resume (the
    config.yaml decides), so the line says which devices config.yaml may name instead."""
    import torch

    from mbexplore.runner.api import RunDirectoryError, resume_run, start_run
    from mbexplore.runner.run_dir import RunDirectory

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).run(progress=False, until=200)
    directory = RunDirectory(run_dir)
    directory.config_path.write_text(directory.config_path.read_text().replace("device: cpu", "device: cuda:1"))
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != ".lock"}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(RunDirectoryError, match=r"trains on 'cuda:1' \(its config.yaml\), but torch sees 1 CUDA device "
                                                r"here; .* set its config.yaml's device to one of cuda, cuda:0"):
        resume_run(run_dir)
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file() and p.name != ".lock"} == before
    assert directory.trainer() is None


def test_an_overwrite_whose_delete_is_interrupted_leaves_no_half_deleted_run(tmp_path, monkeypatch):
    import shutil

    from mbexplore.runner import run_dir as run_dir_module
    from mbexplore.runner.api import start_run

    old = tmp_path / "run"
    start_run(_tiny_config(), old).run(progress=False, until=200)
    real_rmtree = shutil.rmtree

    def interrupted(path, *args, **kwargs):  # Ctrl-C after the first file
        first = next(p for p in Path(path).iterdir() if p.is_file())
        first.unlink()
        raise KeyboardInterrupt

    monkeypatch.setattr(run_dir_module.shutil, "rmtree", interrupted)
    with pytest.raises(KeyboardInterrupt):
        start_run(_tiny_config(), old, overwrite=True)
    monkeypatch.setattr(run_dir_module.shutil, "rmtree", real_rmtree)
    assert not old.exists()  # the old run went aside in one step; nothing half-deleted is left at --out
    assert [p.name.startswith(".run.removed-") for p in tmp_path.iterdir()] == [True]
    start_run(_tiny_config(), old).close()  # a new run starts there


def test_a_run_killed_before_its_first_checkpoint_restarts_without_its_old_tensorboard_events(tmp_path):
    from mbexplore.runner.api import resume_run, start_run

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).close()  # as a kill before the first checkpoint leaves it
    events = run_dir / "tensorboard" / "events.out.tfevents.old"
    events.parent.mkdir()
    events.write_bytes(b"episode rows of the random trial")
    resumed = resume_run(run_dir)
    assert resumed.env_step == 0 and not events.exists()
    resumed.close()


def test_a_run_whose_state_was_removed_is_refused_not_started_over(tmp_path):
    """A run that got somewhere but lost checkpoints/state.pt (pruned, copied without *.pt) keeps
    its logs: the resume refuses with one line, also when asked for more steps."""
    from mbexplore.runner.api import RunDirectoryError, resume_run, start_run

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).run(progress=False, until=210)
    (run_dir / "checkpoints" / "state.pt").unlink()
    files = lambda: {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}  # noqa: E731
    before = files()
    for num_steps in (None, 5000):
        with pytest.raises(RunDirectoryError, match=r"state.pt is missing, though the run had reached step 2\d\d: "
                                                     r"nothing to continue from; restore that file, or start"):
            resume_run(run_dir, num_steps=num_steps)
    assert files() == before and (run_dir / "tensorboard").is_dir()


def test_a_resume_clears_the_temporaries_of_a_trainer_killed_mid_write(tmp_path):
    from mbexplore.runner.api import resume_run, start_run

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).run(progress=False, until=210)
    trainers = [run_dir / "checkpoints" / ".state.pt.0123456789ab.tmp", run_dir / ".status.json.abcdef012345.tmp",
                run_dir / "checkpoints" / ".model_00000200.pt.00000000ffff.tmp"]
    others = [run_dir / ".evaluation.csv.0123456789ab.tmp", run_dir / "notes.tmp"]  # an evaluation's, a user's
    for path in trainers + others:
        path.write_bytes(b"partial")
    resume_run(run_dir).close()
    assert not any(p.exists() for p in trainers) and all(p.exists() for p in others)


def test_a_resume_whose_logs_lost_rows_the_checkpoint_counts_is_refused(tmp_path):
    """A crash that lost logged rows (they are on the disk before the state that counts them, so
    only a damaged disk does this) stops the resume with one line and leaves the files as they were."""
    from mbexplore.runner.api import resume_run, start_run

    run_dir = tmp_path / "run"
    start_run(_tiny_config(), run_dir).run(progress=False, until=210)
    lines = (run_dir / "results.csv").read_text().splitlines(keepends=True)
    assert len(lines) >= 3
    (run_dir / "results.csv").write_text("".join(lines[:-1]))  # the last episode's row gone
    files = lambda: {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != ".lock"}  # noqa: E731
    before = files()
    with pytest.raises(RuntimeError, match=r"results.csv holds \d+ rows but the checkpoint counts \d+: rows were lost"):
        resume_run(run_dir)
    assert files() == before
    from mbexplore.runner.run_dir import RunDirectory

    RunDirectory(run_dir).lock().release()  # the refused resume gave the lock back


@pytest.mark.slow
def test_a_run_being_trained_is_neither_resumed_nor_replaced_by_another_process(cli, tmp_path):
    from mbexplore.runner.api import resume_run, start_run
    from mbexplore.runner.run_dir import RunDirectoryInUse

    run_dir = tmp_path / "run"
    paused = start_run(_tiny_config(), run_dir)
    assert paused.lock.held  # from start_run on
    paused.run(progress=False, until=200)
    assert paused.lock is None  # given back when run() returns
    logs_before = {name: (run_dir / name).read_bytes() for name in ("results.csv", "model_train.csv")}

    holder = resume_run(run_dir)  # now this object trains the run
    with pytest.raises(RunDirectoryInUse):
        resume_run(run_dir)
    with pytest.raises(RunDirectoryInUse):
        start_run(_tiny_config(), run_dir, overwrite=True)
    refused = cli("train", "--resume", str(run_dir), "--quiet")
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"mbexplore: error: {run_dir} is being trained by another process (pid {os.getpid()}); "
        "wait for it to end or stop it, then resume"
    ]
    replaced = cli("train", "cartpole", "--preset", "tiny", "--out", str(run_dir), "--overwrite", "--quiet")
    assert replaced.returncode == 2 and "is being trained by another process" in replaced.stderr
    # Nothing of the held run was touched: not cut back by a resume, not deleted by --overwrite.
    assert {name: (run_dir / name).read_bytes() for name in logs_before} == logs_before
    assert (run_dir / "checkpoints" / "state.pt").is_file()

    holder.run(progress=False)
    assert json.loads((run_dir / "status.json").read_text())["status"] == "finished"
    # The object paused at step 200 is stale now: it may not write over the finished run.
    with pytest.raises(RunDirectoryInUse, match="was saved at step 210 by another process since this run object saved or loaded step 200"):
        paused.run(progress=False)
    assert json.loads((run_dir / "status.json").read_text())["env_step"] == 210


def test_a_paused_run_object_cuts_the_rows_a_killed_resume_left_after_its_step(tmp_path):
    """A run object paused at step 200 (its lock given back), then resumed by another process
    that logged rows and died before its next save: the status still names step 200, so the
    paused object may go on, but the dead trainer's rows are in no saved state and would be
    logged twice. The paused object cuts them, as a resume does, and ends as the
    uninterrupted run."""
    from mbexplore.runner.api import resume_run, start_run

    reference = tmp_path / "reference"
    start_run(_tiny_config(), reference).run(progress=False)
    run_dir = tmp_path / "run"
    paused = start_run(_tiny_config(), run_dir)
    paused.run(progress=False, until=200)
    other = resume_run(run_dir)
    other.model_log.append(dict(_model_rows_with_all_columns(run_dir)[-1]))  # a training it logged
    other.close()
    with open(run_dir / "results.csv", "a") as f:
        f.write("231,7,")  # and the start of an episode's row it was writing when it was killed
    assert json.loads((run_dir / "status.json").read_text())["env_step"] == 200
    paused.run(progress=False)
    assert json.loads((run_dir / "status.json").read_text())["status"] == "finished"
    assert _rows(run_dir) == _rows(reference)
    assert _model_rows(run_dir) == _model_rows(reference)


def _model_rows_with_all_columns(run: Path) -> list[dict]:
    with open(run / "model_train.csv") as f:
        return list(csv.DictReader(f))


def test_a_run_object_interrupted_inside_a_step_is_refused_and_the_run_resumes_exactly(tmp_path):
    """Ctrl-C in a Python session lands inside a step (planning, a model training): that object's
    state may be half updated, so run() again is refused with what to do; resume_run continues
    from the last save and reproduces the uninterrupted run."""
    from mbexplore.runner.api import resume_run, start_run
    from mbexplore.runner.loop import RunInterrupted

    reference = tmp_path / "reference"
    start_run(_tiny_config(), reference).run(progress=False)
    run_dir = tmp_path / "run"
    run = start_run(_tiny_config(), run_dir)
    one_step = run._one_step

    def interrupted_inside_step_205(bar):
        if run.env_step == 204:
            run.env_step += 1  # part of the step done, as a KeyboardInterrupt inside it leaves it
            raise KeyboardInterrupt
        one_step(bar)

    run._one_step = interrupted_inside_step_205
    with pytest.raises(KeyboardInterrupt):
        run.run(progress=False)
    assert run.lock is None and json.loads((run_dir / "status.json").read_text())["env_step"] == 200
    with pytest.raises(RunInterrupted, match=r"interrupted inside step 205, .*last save \(step 200\) with "
                                             r"mbexplore.resume_run"):
        run.run(progress=False)
    resume_run(run_dir).run(progress=False)
    assert json.loads((run_dir / "status.json").read_text())["status"] == "finished"
    assert _rows(run_dir) == _rows(reference)


def test_an_icem_run_paused_mid_episode_resumes_exactly(tmp_path):
    """iCEM carries its elites from step to step within an episode: they are checkpointed with the
    agent, so a run paused mid-episode goes on as the uninterrupted one (the model's losses, which
    depend on every state collected, match to the bit)."""
    from mbexplore.config import load_config
    from mbexplore.runner.api import resume_run, start_run

    icem = {"planner.optimizer": "icem", "planner.num_iterations": "2", "planner.keep_elite_fraction": "0.5",
            "train.num_steps": "260"}
    overrides = [o for o in TINY_OVERRIDES if o.partition("=")[0] not in icem] + [f"{k}={v}" for k, v in icem.items()]
    config = lambda: load_config("cartpole", "pets", preset="tiny", overrides=overrides)  # noqa: E731
    reference = tmp_path / "reference"
    start_run(config(), reference).run(progress=False)
    paused = tmp_path / "paused"
    run = start_run(config(), paused)
    run.run(progress=False, until=207)
    assert run.mpc_agent.optimizer.kept_elites is not None  # paused with elites to carry on
    resume_run(paused).run(progress=False)
    assert _rows(paused) == _rows(reference)
    assert len(_model_rows(reference)) >= 2 and _model_rows(paused) == _model_rows(reference)


def test_a_run_object_interrupted_in_its_until_save_is_refused_as_interrupted_and_resumes_exactly(tmp_path):
    """Ctrl-C inside the save that --until makes (after the state, before status.json) is no other
    process: run() again says the object was interrupted, and resume_run continues exactly."""
    from mbexplore.runner.api import resume_run, start_run
    from mbexplore.runner.loop import RunInterrupted

    reference = tmp_path / "reference"
    start_run(_tiny_config(), reference).run(progress=False)
    run_dir = tmp_path / "run"
    run = start_run(_tiny_config(), run_dir)
    write_status = run.run_dir.write_status

    def interrupted_at_205(status, **fields):
        if fields.get("env_step") == 205:
            raise KeyboardInterrupt
        write_status(status, **fields)

    run.run_dir.write_status = interrupted_at_205
    with pytest.raises(KeyboardInterrupt):
        run.run(progress=False, until=205)
    run.run_dir.write_status = write_status
    with pytest.raises(RunInterrupted, match=r"interrupted inside step 205, .*last save \(step 205\)"):
        run.run(progress=False)
    resume_run(run_dir).run(progress=False)
    assert _rows(run_dir) == _rows(reference)


def test_atomic_writes_keep_the_users_umask_and_leave_nothing_behind(tmp_path, monkeypatch):
    from mbexplore.runner import run_dir as run_dir_module

    target = tmp_path / "status.json"
    previous = os.umask(0o077)
    try:
        run_dir_module.atomic_write_text(target, "private\n")
        assert target.stat().st_mode & 0o777 == 0o600
        os.umask(0o022)
        run_dir_module.atomic_write_text(target, "shared\n")
        assert target.stat().st_mode & 0o777 == 0o644  # what open(path, "w") gives; mkstemp would give 0600
    finally:
        os.umask(previous)
    assert target.read_text() == "shared\n"

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(run_dir_module.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        run_dir_module.atomic_write_text(target, "lost\n")
    assert target.read_text() == "shared\n"  # the old version stays whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]  # and no temporary file is left


@pytest.mark.slow
def test_a_run_directory_is_readable_like_any_file_its_user_writes(cli, tmp_path):
    previous = os.umask(0o022)
    try:
        result = cli(*ARGS[:5], "--steps", "150", "--out", str(tmp_path / "run"))
    finally:
        os.umask(previous)
    assert result.returncode == 0, result.stderr
    files = [p for p in (tmp_path / "run").rglob("*") if p.is_file()]
    assert any(p.name == "state.pt" for p in files) and any(p.name == "config.yaml" for p in files)
    modes = {str(p.relative_to(tmp_path)): oct(p.stat().st_mode & 0o777) for p in files}
    assert set(modes.values()) == {"0o644"}, modes


def test_a_run_made_by_another_process_while_this_one_builds_is_not_deleted(tmp_path, monkeypatch):
    """start_run checks for an existing run, builds (slow), then takes the lock: a run another
    process made and finished in between is looked at again under the lock, not removed."""
    from mbexplore.runner import api
    from mbexplore.runner.run_dir import RunDirectory

    run_dir = tmp_path / "run"
    real = api.TrainingRun

    def building_while_another_process_finishes(config, directory, task=None):
        other = RunDirectory(run_dir)
        other.path.mkdir(parents=True, exist_ok=True)
        other.config_path.write_text(config.to_yaml())
        other.write_status("finished", env_step=210, episodes=5)
        return real(config, directory, task)

    monkeypatch.setattr(api, "TrainingRun", building_while_another_process_finishes)
    with pytest.raises(api.RunDirectoryError, match="was made a run by another process meanwhile"):
        api.start_run(_tiny_config(), run_dir)
    assert RunDirectory(run_dir).status() == {"status": "finished", "env_step": 210, "episodes": 5}
    assert RunDirectory(run_dir).trainer() is None  # the lock was given back


def test_resuming_a_finished_run_without_more_steps_leaves_it_finished(tmp_path):
    """resume_run on a finished run that asks for no more steps does not mark it running (a caller
    that never calls run() left it looking unfinished); run() returns the same summary and writes
    no row; asked for more steps, it is running until they are done."""
    from mbexplore.runner.api import resume_run, start_run
    from mbexplore.runner.run_dir import RunDirectory

    run_dir = tmp_path / "run"
    config = _tiny_config()
    first = start_run(config, run_dir).run(progress=False)
    directory = RunDirectory(run_dir)
    rows = _rows(run_dir)
    resumed = resume_run(run_dir)
    assert directory.status()["status"] == "finished"
    again = resumed.run(progress=False)
    assert again.env_steps == first.env_steps and _rows(run_dir) == rows
    assert directory.status()["status"] == "finished"
    longer = resume_run(run_dir, num_steps=config.train.num_steps + 20)
    assert directory.status()["status"] == "running"
    longer.close()


def test_a_model_based_run_that_ends_inside_its_random_trial_warns(tmp_path):
    """It would act at random throughout and never train: said once, as a warning (a smoke
    run may want exactly that); a random-agent run of the same length, and a model-based run
    as long as its trial (it trains once, at the trial's last step), say nothing."""
    import warnings

    from mbexplore.config import RunNeverTrainsWarning, load_config
    from mbexplore.runner.api import start_run

    def warnings_of(agent: str, steps: int) -> list[str]:
        config = load_config("cartpole", agent, preset="tiny", overrides=[*TINY_OVERRIDES[1:], f"train.num_steps={steps}"])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            start_run(config, tmp_path / f"{agent}-{steps}").close()
        return [str(w.message) for w in caught if issubclass(w.category, RunNeverTrainsWarning)]

    assert warnings_of("pets", 150) == [
        "train.num_steps=150 ends inside the random trial of 200 steps: this pets run acts at random "
        "throughout and never trains a model (give train.num_steps >= 200)"]
    assert warnings_of("random", 150) == []
    assert warnings_of("pets", 200) == []


@pytest.mark.parametrize("steps", [10**13, 10**18])  # numpy: MemoryError; "array is too big" (ValueError)
def test_a_run_too_long_for_the_memory_is_one_config_error_and_writes_nothing(tmp_path, steps):
    from mbexplore.config import ConfigError, load_config
    from mbexplore.runner.api import start_run

    config = load_config("cartpole", "pets", preset="tiny", overrides=[*TINY_OVERRIDES[1:], f"train.num_steps={steps}"])
    with pytest.raises(ConfigError, match=rf"train.num_steps={steps}: a replay buffer of that many transitions "
                                          r"does not fit in this machine's memory"):
        start_run(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()
