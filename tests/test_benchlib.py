"""The benchmark scripts' shared helpers (benchmarks/benchlib.py): child processes, signals, files.

The benchmarks themselves are measurements, not tests; these are the parts of
them whose failure would leave runs training unsupervised or files half-written.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import pytest

BENCH_DIR = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH_DIR))
import benchlib  # noqa: E402

pytestmark = pytest.mark.skipif(os.name != "posix", reason="process sessions and signals are POSIX")


def test_write_json_replaces_the_file_whole_and_leaves_no_partial(tmp_path):
    target = tmp_path / "out" / "report.json"
    benchlib.write_json(str(target), {"a": 1})
    benchlib.write_json(str(target), {"a": 2, "b": [1, 2]})
    assert json.loads(target.read_text()) == {"a": 2, "b": [1, 2]}
    assert sorted(p.name for p in target.parent.iterdir()) == ["report.json"]


def test_write_json_without_a_path_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    benchlib.write_json(None, {"a": 1})
    assert list(tmp_path.iterdir()) == []


def test_signals_as_interrupt_turns_sigterm_into_keyboard_interrupt_and_restores_the_handler():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with benchlib.signals_as_interrupt():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises before this ends
    assert signal.getsignal(signal.SIGTERM) is before


def _sleeper(tmp_path: Path, on_request: str, grandchild: bool = False) -> list[str]:
    """A child that writes 'ready', then sleeps; on SIGINT or SIGTERM it writes ``on_request`` and
    exits 130 ("stopped") or goes on ("ignored"). Its pid (and its own child's, with ``grandchild``)
    go to pids.txt, so a test can clean up whatever it leaves."""
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(f"""
        import os, signal, subprocess, sys, time, pathlib
        out = pathlib.Path({str(tmp_path / 'child.log')!r})
        pids = [os.getpid()]
        if {grandchild!r}:
            pids.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]).pid)
        pathlib.Path({str(tmp_path / 'pids.txt')!r}).write_text(" ".join(map(str, pids)))
        def handler(signum, frame):
            out.write_text(out.read_text() + {on_request!r} + "\\n")
            if {on_request!r} == "stopped":
                sys.exit(130)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        out.write_text("ready\\n")
        time.sleep(60)
    """))
    return [sys.executable, str(script)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by its parent) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


@pytest.fixture
def cleanup(tmp_path):
    """Kills whatever a test's children left running (they live in sessions of their own)."""
    yield
    pids = tmp_path / "pids.txt"
    for pid in map(int, pids.read_text().split() if pids.exists() else []):
        try:  # only if still ours: a finished child's pid may belong to another process by now
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"child.py" in cmdline or b"time.sleep(60)" in cmdline:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _wait_ready(log: Path) -> None:
    deadline = time.monotonic() + 120
    while not (log.exists() and log.read_text().startswith("ready")):
        assert time.monotonic() < deadline, "the child never started"
        time.sleep(0.05)


def test_start_child_puts_the_child_in_a_session_of_its_own(tmp_path, cleanup):
    proc = benchlib.start_child(_sleeper(tmp_path, "stopped"))
    try:
        _wait_ready(tmp_path / "child.log")
        assert os.getsid(proc.pid) == proc.pid != os.getsid(0)
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("request_signal", [signal.SIGTERM, signal.SIGINT])
def test_stop_child_asks_first_and_the_child_exits_on_its_own(tmp_path, cleanup, request_signal):
    proc = benchlib.start_child(_sleeper(tmp_path, "stopped"))
    _wait_ready(tmp_path / "child.log")
    benchlib.stop_child(proc, request_signal, grace_s=20)
    assert proc.returncode == 130
    assert (tmp_path / "child.log").read_text().splitlines() == ["ready", "stopped"]


def test_stop_child_kills_a_child_that_ignores_the_request_and_its_whole_session(tmp_path, cleanup):
    proc = benchlib.start_child(_sleeper(tmp_path, "ignored", grandchild=True))
    _wait_ready(tmp_path / "child.log")
    child, grandchild = map(int, (tmp_path / "pids.txt").read_text().split())
    benchlib.stop_child(proc, grace_s=5)  # SIGTERM, ignored: killed after 5 s, with the process it started
    assert proc.returncode == -signal.SIGKILL
    assert (tmp_path / "child.log").read_text().splitlines() == ["ready", "ignored"]
    deadline = time.monotonic() + 10
    while _alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(grandchild)


def test_signals_as_interrupt_leaves_an_ignored_hangup_ignored():
    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        with benchlib.signals_as_interrupt():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, before)


def test_stop_child_of_a_finished_child_sends_nothing(tmp_path):
    proc = benchlib.start_child([sys.executable, "-c", "pass"])
    proc.wait()
    benchlib.stop_child(proc)  # must not raise (no process left to signal)
    assert proc.returncode == 0


def test_mbrl_venv_python_with_no_install_names_the_setup_command(tmp_path, monkeypatch):
    monkeypatch.setenv("MBRL_VENV", str(tmp_path / "venv"))
    args = types.SimpleNamespace(mbrl_python=None, no_install=True)
    with pytest.raises(SystemExit, match=r"no ready mbrl-lib venv at .*venv \(--no-install given\).*setup_venv\.sh"):
        benchlib.mbrl_venv_python(args)


def test_mbrl_venv_python_takes_a_venv_as_ready_only_with_the_marker(tmp_path, monkeypatch):
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text("")
    monkeypatch.setenv("MBRL_VENV", str(venv))
    args = types.SimpleNamespace(mbrl_python=None, no_install=True)
    with pytest.raises(SystemExit, match="no ready mbrl-lib venv"):  # cut short: no marker yet
        benchlib.mbrl_venv_python(args)
    (venv / benchlib.MBRL_READY_MARKER).write_text("")
    assert benchlib.mbrl_venv_python(args) == venv / "bin" / "python"


@pytest.mark.parametrize("imports", [True, False])
def test_a_venv_without_the_marker_is_ready_only_if_its_smoke_import_passes(tmp_path, monkeypatch, imports):
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text(f"#!/bin/sh\nexit {0 if imports else 1}\n")  # a stand-in that passes or fails the import
    python.chmod(0o755)
    monkeypatch.setenv("MBRL_VENV", str(venv))
    args = types.SimpleNamespace(mbrl_python=None, no_install=True)
    if imports:
        assert benchlib.mbrl_venv_python(args) == python
        assert (venv / benchlib.MBRL_READY_MARKER).exists()
    else:
        with pytest.raises(SystemExit, match="no ready mbrl-lib venv"):
            benchlib.mbrl_venv_python(args)
        assert not (venv / benchlib.MBRL_READY_MARKER).exists()


def test_mbrl_venv_python_uses_a_given_interpreter_as_it_is_and_refuses_a_missing_one(tmp_path):
    given = tmp_path / "python"
    given.write_text("")
    assert benchlib.mbrl_venv_python(types.SimpleNamespace(mbrl_python=str(given), no_install=True)) == given
    with pytest.raises(SystemExit, match="no such interpreter"):
        benchlib.mbrl_venv_python(types.SimpleNamespace(mbrl_python=str(tmp_path / "nope"), no_install=False))


def test_setup_script_writes_the_marker_only_at_its_end():
    script = benchlib.MBRL_SETUP.read_text()
    assert benchlib.MBRL_READY_MARKER in script
    removes = script.index(f'rm -f "$VENV/{benchlib.MBRL_READY_MARKER}"')
    writes = script.index(f'touch "$VENV/{benchlib.MBRL_READY_MARKER}"')
    assert removes < script.index("pip install") < script.index("Smoke import") < writes


def test_machine_lines_say_when_a_present_gpu_was_not_used():
    info = {"cpu_model": "cpu", "cpu_count": 2, "flags": {}, "torch_version": "t", "torch_threads": 1,
            "python": "3", "cuda_device": "Some GPU", "cuda_version": "12", "device": "cpu"}
    gpu_line = [line for line in benchlib.machine_lines(info) if line.startswith("- GPU")]
    assert gpu_line == ["- GPU: Some GPU (CUDA 12); not used: the measured code ran on cpu"]
    info["device"] = "cuda:0"
    assert [line for line in benchlib.machine_lines(info) if line.startswith("- GPU")] == ["- GPU: Some GPU (CUDA 12)"]


def _timed_sweep_stand_in(tmp_path: Path, on_request: str) -> subprocess.Popen:
    """whole_experiment's own wait loop in a process of its own, timing a stand-in for the sweep."""
    runner = tmp_path / "runner.py"
    runner.write_text(textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(BENCH_DIR)!r})
        import whole_experiment
        code, seconds, interrupted = whole_experiment.run_sweep_timed(
            {_sleeper(tmp_path, on_request)!r}, __import__("pathlib").Path({str(tmp_path / "seg.json")!r}), [])
        print(json.dumps({{"code": code, "interrupted": interrupted}}))
    """))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(BENCH_DIR), *sys.path]))
    return subprocess.Popen([sys.executable, str(runner)], stdout=subprocess.PIPE, text=True, env=env)


@pytest.mark.parametrize("sweep_stops", [True, False])
def test_whole_experiment_passes_an_interrupt_on_to_the_sweep_and_a_second_one_kills_it(tmp_path, cleanup,
                                                                                       sweep_stops):
    """A SIGTERM of the script reaches the sweep once, as its Ctrl-C, and the script waits for it to
    stop; a sweep that does not is killed at the second. Either way the segment is kept, unfinished."""
    proc = _timed_sweep_stand_in(tmp_path, "stopped" if sweep_stops else "ignored")
    try:
        _wait_ready(tmp_path / "child.log")  # (the runner's imports come first: a slow start on a busy machine)
        proc.send_signal(signal.SIGTERM)
        if not sweep_stops:
            deadline = time.monotonic() + 60
            while (tmp_path / "child.log").read_text().splitlines() != ["ready", "ignored"]:
                assert time.monotonic() < deadline, "the first interrupt never reached the stand-in"
                time.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    code = 130 if sweep_stops else -signal.SIGKILL
    assert json.loads(out.strip().splitlines()[-1]) == {"code": code, "interrupted": True}
    assert (tmp_path / "child.log").read_text().splitlines() == ["ready", "stopped" if sweep_stops else "ignored"]
    segment = json.loads((tmp_path / "seg.json").read_text())
    assert len(segment) == 1 and segment[0]["complete"] is False
