"""Run directories: their layout, atomic writes, CSV logs, and their status.

Layout of ``runs/<task>/<agent>/seed_<n>/``::

    config.yaml            the fully resolved configuration
    status.json            {"status": "running" | "finished", "env_step": ...}
    results.csv            one row per finished training episode
    model_train.csv        one row per model training
    uncertainty.csv        one row per model training: eps and the eq. 3.4 uncertainties
    tensorboard/           TensorBoard event files
    .lock                  held (flock) by the one process training the run; holds "<pid> <host>" of it meanwhile
    evaluation.csv         written by ``mbexplore evaluate`` (its updates serialised by .evaluation.lock)
    checkpoints/
        state.pt           the latest full training state (everything a resume needs)
        model_<step>.pt    the model every ``freq_model_checkpoint`` steps after the random trial

Every file but the append-only CSV logs and TensorBoard's event files is
written to a temporary name and renamed into place, so a kill at any moment
leaves either the old or the new version. The CSV logs may end with rows
written after the last checkpoint (or half a row, after ``kill -9``); a resume
cuts them back to the row counts recorded in the checkpoint.

Only one process may train a run at a time: starting or resuming one takes an
exclusive ``flock`` on ``.lock`` (:meth:`RunDirectory.lock`), which the
operating system drops when that process ends, however it ends. A second
``train --resume`` or sweep on the same run is refused with one line, rather
than two processes appending to the same logs and overwriting each other's
checkpoints.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import secrets
import shutil
import socket
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

try:  # POSIX; elsewhere runs are not locked (see RunLock)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

RESULTS_COLUMNS = (
    "env_step", "episode", "episode_reward", "episode_length", "wall_time",
    "epsilon", "model_uncertainty", "uncertainty_env_steps", "total_env_steps",
)
UNCERTAINTY_COLUMNS = (
    "env_step", "epsilon", "model_uncertainty", "uncertainty_full", "uncertainty_trial",
    "sigma_max", "d_unc_refreshed", "d_unc_size", "uncertainty_sample_freq",
)
MODEL_TRAIN_COLUMNS = ("env_step", "epochs", "train_loss", "val_score", "num_train", "num_val", "duration_s")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_TOKEN_BYTES = 6
_TEMPORARY = re.compile(rf"^\.(?P<target>.+)\.[0-9a-f]{{{2 * _TOKEN_BYTES}}}\.tmp$")
"""``.<name>.<hex token>.tmp``: the names :func:`_create_temporary_beside` gives."""


def _create_temporary_beside(path: Path) -> tuple[int, Path]:
    """Create a new, empty file next to ``path`` under a random name; returns (fd, its path).

    Unlike ``tempfile.mkstemp`` (always mode 0600), the file is created with
    mode 0666 less the process's umask, as ``open(path, "w")`` would: the
    renamed result keeps that mode, so a run directory or report on a shared
    machine is as readable as every other file its user writes.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        candidate = path.parent / f".{path.name}.{secrets.token_hex(_TOKEN_BYTES)}.tmp"
        try:
            return os.open(candidate, flags, 0o666), candidate
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary file beside {path}")


def write_temporary_target(path: Path) -> str | None:
    """The file name a temporary of :func:`_create_temporary_beside` was for (what a process
    killed during an atomic write leaves behind), or None when ``path`` is no such temporary."""
    match = _TEMPORARY.match(path.name)
    return match["target"] if match else None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary_beside(path)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_torch_save(path: Path, obj: Any) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


class CsvLog:
    """An append-only CSV file with a fixed header; rows are flushed as they come."""

    def __init__(self, path: Path, columns: Sequence[str]):
        self.path, self.columns = path, tuple(columns)

    def ensure(self) -> None:
        if not self.path.exists():
            atomic_write_text(self.path, ",".join(self.columns) + "\n")

    def append(self, row: dict[str, Any]) -> None:
        missing = set(self.columns) - set(row)
        if missing:
            raise KeyError(f"row for {self.path.name} lacks {sorted(missing)}")
        line = io.StringIO()
        csv.writer(line, lineterminator="\n").writerow([_format(row[c]) for c in self.columns])
        with open(self.path, "a", newline="") as handle:
            handle.write(line.getvalue())
            handle.flush()

    def rows(self) -> list[dict[str, str]]:
        """Complete rows (a trailing half-written line, from a kill, is left out)."""
        if not self.path.exists():
            return []
        text = self.path.read_text()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines = lines[:-1]
        reader = csv.DictReader(io.StringIO("".join(lines)))
        return [row for row in reader if len(row) == len(self.columns) and None not in row.values()]

    def sync(self) -> None:
        """Force the appended rows to the disk (before a checkpoint that counts them is written)."""
        if self.path.exists():
            with open(self.path, "rb") as handle:
                os.fsync(handle.fileno())

    def truncate(self, num_rows: int) -> None:
        """Keep the header and the first ``num_rows`` complete rows (atomically).

        Fewer than ``num_rows`` rows means rows a checkpoint counted were lost, and
        the log cannot be continued as the uninterrupted run would have written it:
        RuntimeError, the file left as it is.
        """
        rows = self.rows()
        if len(rows) < num_rows:
            raise RuntimeError(
                f"{self.path} holds {len(rows)} rows but the checkpoint counts {num_rows}: rows were lost "
                "(a crash before they reached the disk?), so the run cannot continue exactly; start it anew "
                "with --overwrite"
            )
        rows = rows[:num_rows]
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")  # as ensure() and append() write lines
        writer.writerow(self.columns)
        for row in rows:
            writer.writerow([row[c] for c in self.columns])
        atomic_write_text(self.path, out.getvalue())


def _format(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


class RunDirectoryInUse(RuntimeError):
    """Another process holds the run's lock (one line for the user)."""


class RunLock:
    """An exclusive, non-blocking ``flock`` on a run directory's ``.lock`` file.

    Held until :meth:`release` or until the holding process exits (the kernel
    drops it, also after ``kill -9``), so a lock is never left stale. The file
    holds the holder's pid and host name while it is held, for the message a
    second process gets and for :meth:`RunDirectory.trainer`. Where ``fcntl``
    does not exist (Windows) this does nothing.
    """

    def __init__(self, path: Path):
        self.path = path
        self._handle = None

    def acquire(self) -> "RunLock":
        if fcntl is None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+")
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = parse_lock_holder(handle.read())
            handle.close()
            who = "unknown" if holder is None else _describe_holder(*holder)
            raise RunDirectoryInUse(
                f"{self.path.parent} is being trained by another process (pid {who}); "
                "wait for it to end or stop it, then resume"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()} {socket.gethostname()}\n")
        handle.flush()
        self._handle = handle
        return self

    @property
    def held(self) -> bool:
        return self._handle is not None

    def release(self) -> None:
        if self._handle is not None:
            # Empty the file while still holding the lock: a run left by a clean
            # exit then names no trainer (after kill -9 the pid stays, of a dead process).
            self._handle.seek(0)
            self._handle.truncate()
            self._handle.close()  # closing the descriptor drops the flock
            self._handle = None


def parse_lock_holder(text: str) -> tuple[int, str | None] | None:
    """``"<pid> <host>"`` (or an older lock's ``"<pid>"``) -> (pid, host or None); None if empty or unreadable."""
    fields = text.split()
    if not fields or not fields[0].isdigit():
        return None
    return int(fields[0]), (fields[1] if len(fields) > 1 else None)


def _describe_holder(pid: int, host: str | None) -> str:
    return f"{pid}" if host in (None, socket.gethostname()) else f"{pid} on {host}"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    except OSError:
        return False
    return True


@contextlib.contextmanager
def exclusive_file_lock(path: Path) -> Iterator[None]:
    """Hold a blocking, exclusive ``flock`` on ``path`` (created if missing) for the block.

    For short read-merge-write updates of one file by processes that may run
    at the same moment (two ``evaluate`` commands on one run): the second waits
    for the first's write instead of merging into the version before it.
    Where ``fcntl`` does not exist (Windows) this does nothing.
    """
    if fcntl is None:  # pragma: no cover - Windows
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


class RunDirectory:
    """One run's folder (see the module docstring for its layout)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # paths
    @property
    def config_path(self) -> Path:
        return self.path / "config.yaml"

    @property
    def status_path(self) -> Path:
        return self.path / "status.json"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def state_path(self) -> Path:
        return self.checkpoint_dir / "state.pt"

    @property
    def tensorboard_dir(self) -> Path:
        return self.path / "tensorboard"

    @property
    def lock_path(self) -> Path:
        return self.path / ".lock"

    def lock(self) -> RunLock:
        """Take the run's lock (:class:`RunDirectoryInUse` when another process holds it)."""
        return RunLock(self.lock_path).acquire()

    TRAINER_FILES = ("config.yaml", "status.json", "results.csv", "model_train.csv", "uncertainty.csv")

    def remove_trainer_temporaries(self) -> list[Path]:
        """Delete what a trainer killed during an atomic write left: ``.<file>.<hex>.tmp`` of
        its own files (the state and model checkpoints can be as large as the replay buffer).

        Only for the lock's holder: the temporaries of an evaluation writing
        ``evaluation.csv`` meanwhile (under its own lock) are not the trainer's and stay.
        Returns the paths removed.
        """
        removed = []
        for folder, is_ours in ((self.path, lambda name: name in self.TRAINER_FILES),
                                (self.checkpoint_dir, lambda name: name == "state.pt" or name.startswith("model_"))):
            if not folder.is_dir():
                continue
            for p in folder.iterdir():
                target = write_temporary_target(p)
                if target is not None and is_ours(target):
                    p.unlink(missing_ok=True)
                    removed.append(p)
        return removed

    def model_checkpoint_path(self, env_step: int) -> Path:
        return self.checkpoint_dir / f"model_{env_step:08d}.pt"

    def model_checkpoints(self) -> list[tuple[int, Path]]:
        """(env_step, path) of every saved model, in step order."""
        if not self.checkpoint_dir.is_dir():
            return []
        found = []
        for p in self.checkpoint_dir.glob("model_*.pt"):
            try:
                found.append((int(p.stem.split("_")[1]), p))
            except (IndexError, ValueError):
                continue
        return sorted(found)

    def csv_log(self, name: str, columns: Sequence[str]) -> CsvLog:
        return CsvLog(self.path / name, columns)

    # status
    def status(self) -> dict[str, Any]:
        """``{"status": "absent" | "empty" | "running" | "finished", ...}``."""
        if not self.path.exists():
            return {"status": "absent"}
        if not self.status_path.exists():
            return {"status": "empty"}
        try:
            return json.loads(self.status_path.read_text())
        except (OSError, json.JSONDecodeError):
            return {"status": "running"}

    def write_status(self, status: str, **extra: Any) -> None:
        atomic_write_text(self.status_path, json.dumps({"status": status, **extra}, indent=1) + "\n")

    def is_finished(self) -> bool:
        return self.status().get("status") == "finished"

    def holds_run(self) -> bool:
        """Whether a run was started here: a ``config.yaml``, or a status of one running or finished."""
        return self.config_path.is_file() or self.status()["status"] in ("running", "finished")

    def remove_write_temporaries(self) -> list[Path]:
        """Delete every ``.<file>.<hex>.tmp`` in the folder itself (a start killed while writing its
        first files), for a new run's holder of the lock. Returns the paths removed."""
        removed = [p for p in self.path.iterdir() if p.is_file() and write_temporary_target(p) is not None]
        for p in removed:
            p.unlink(missing_ok=True)
        return removed

    def holds_other_files(self) -> bool:
        """Whether the folder holds anything besides a ``.lock`` and the temporaries of
        atomic writes: that is what a process killed right after creating the folder
        (or while writing its first config.yaml) leaves, and counts as an empty
        folder (a run may start there)."""
        return self.path.is_dir() and any(
            p != self.lock_path and write_temporary_target(p) is None for p in self.path.iterdir()
        )

    def trainer(self) -> str | None:
        """Which process trains this run now, as ``"pid N"`` (``"pid N on HOST"`` for another
        host, which this one cannot check), or None when none does.

        Read from ``.lock`` without locking it, so asking never gets in the way
        of a process starting to train. On this host a pid whose process has
        ended (a trainer killed with ``kill -9`` leaves its pid behind) counts
        as none.
        """
        try:
            holder = parse_lock_holder(self.lock_path.read_text())
        except OSError:
            return None
        if holder is None:
            return None
        pid, host = holder
        if host in (None, socket.gethostname()) and not _process_alive(pid):
            return None
        return f"pid {_describe_holder(pid, host)}"

    def describe_state(self) -> str:
        """One phrase for people: ``finished``, ``training (pid N)``, or
        ``stopped at step N (resumable)`` for a run no process trains (``--until``,
        Ctrl-C, a crash or a reboot: ``status.json`` still says running)."""
        status = self.status()
        if status.get("status") in ("absent", "empty", "finished"):
            return status["status"]
        trainer = self.trainer()
        if trainer is not None:
            return f"training ({trainer})"
        return f"stopped at step {int(status.get('env_step') or 0):,} (resumable)"

    def remove(self) -> None:
        """Delete the run directory: first renamed aside (one atomic step), then deleted,
        so an interrupted or failed delete (Ctrl-C, a file held open on NFS) leaves a
        hidden ``.<name>.removed-*`` sibling behind, never a half-deleted run."""
        path = Path(os.path.abspath(self.path))  # "runs/x/.." has no name of its own to rename by
        aside = path.with_name(f".{path.name}.removed-{secrets.token_hex(4)}")
        os.replace(path, aside)
        shutil.rmtree(aside, ignore_errors=True)
