"""Helpers shared by the benchmark scripts: the machine, the statistics, RESULTS.md.

Not part of the mbexplore package; the scripts in this folder import it by
name (Python puts a script's own folder first on ``sys.path``).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
import shlex
import signal
import statistics
import subprocess
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_MD = BENCH_DIR / "RESULTS.md"
MBRL_VENV_DEFAULT = "/tmp/mbrl-venv"
MBRL_SETUP = BENCH_DIR / "mbrl_lib" / "setup_venv.sh"
MBRL_READY_MARKER = ".mbexplore-bench-ready"  # setup_venv.sh writes it once its smoke import has passed

CPU_FLAGS_OF_INTEREST = ("avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8", "avx512_fp16")


def cpu_info() -> dict:
    """CPU model and the bf16-relevant feature flags, from /proc/cpuinfo."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and model is None:
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    model = model or platform.processor() or "unknown"
    return {"cpu_model": model, "flags": {f: f in flags for f in CPU_FLAGS_OF_INTEREST}}


def machine_info(device: str | None = None) -> dict:
    """What RESULTS.md records about where a number was measured.

    ``device``: where the measured code ran (a resolved name such as ``cpu`` or
    ``cuda:0``), so that a GPU that is present but unused is said to be unused.
    """
    import torch

    info = cpu_info()
    info.update(
        cpu_count=os.cpu_count(),
        torch_version=torch.__version__,
        torch_threads=torch.get_num_threads(),
        python=platform.python_version(),
        platform=platform.platform(),
        mkldnn_bf16=_mkldnn_bf16_supported(),
    )
    if device is not None:
        info["device"] = str(device)
    try:
        info["loadavg_1m_5m_15m"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
        info["cuda_version"] = torch.version.cuda
    return info


def _mkldnn_bf16_supported() -> bool | None:
    try:
        import torch

        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001 - an introspection helper; absence is an answer
        return None


def machine_lines(info: dict) -> list[str]:
    flags = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in info["flags"].items())
    lines = [
        f"- CPU: {info['cpu_model']}; os.cpu_count() = {info['cpu_count']}; flags: {flags}",
        f"- torch {info['torch_version']}, torch threads {info['torch_threads']}, "
        f"oneDNN bf16 supported: {info.get('mkldnn_bf16')}; Python {info['python']}",
    ]
    if "loadavg_1m_5m_15m" in info:
        lines.append(
            f"- load average at start (1/5/15 min): {' / '.join(map(str, info['loadavg_1m_5m_15m']))} "
            "(other processes on the machine; a load near or above the core count makes the numbers noisy)"
        )
    if "cuda_device" in info:
        used = str(info.get("device", "")).startswith("cuda")
        lines.append(f"- GPU: {info['cuda_device']} (CUDA {info['cuda_version']})"
                     + ("" if used else f"; not used: the measured code ran on {info.get('device', 'the CPU')}"))
    return lines


def command_line() -> str:
    """The command as typed from the repository root (interpreter path made relative when inside it)."""
    exe = Path(sys.executable)
    try:
        exe = exe.relative_to(Path.cwd())
    except ValueError:
        pass
    return " ".join(shlex.quote(str(a)) for a in [exe, *sys.argv])


def summarize(times: list[float]) -> dict:
    """Median, mean, min, max and quartiles of a list of seconds."""
    ordered = sorted(times)
    q = statistics.quantiles(ordered, n=4) if len(ordered) >= 2 else [ordered[0]] * 3
    return {
        "n": len(ordered),
        "median_s": statistics.median(ordered),
        "mean_s": statistics.fmean(ordered),
        "min_s": ordered[0],
        "max_s": ordered[-1],
        "q1_s": q[0],
        "q3_s": q[2],
    }


def add_record_args(parser) -> None:
    parser.add_argument("--json", metavar="PATH", help="write the raw numbers here")
    parser.add_argument("--record", action="store_true", help="append the tables to benchmarks/RESULTS.md")
    parser.add_argument("--results-md", metavar="PATH", default=None,
                        help="with --record: append to this file instead of benchmarks/RESULTS.md")


def markdown_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def write_json(path: str | None, data: dict) -> None:
    """Write ``data`` to ``path`` (if given) whole or not at all: a temporary file renamed into place."""
    if path:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.partial")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        os.replace(tmp, target)


def add_mbrl_venv_args(parser) -> None:
    parser.add_argument("--mbrl-python", default=None,
                        help="python of the mbrl-lib venv (default $MBRL_VENV/bin/python, else "
                             f"{MBRL_VENV_DEFAULT}/bin/python, created by {MBRL_SETUP.name} if missing)")
    parser.add_argument("--no-install", action="store_true",
                        help="fail instead of creating a missing mbrl-lib venv")


def mbrl_venv_python(args) -> Path:
    """The mbrl-lib side's interpreter; its throwaway virtualenv is created first when missing.

    mbrl-lib 0.2.0 lives in a virtualenv of its own (``mbrl_lib/setup_venv.sh``),
    never in mbexplore's. A venv counts as ready once that script has written
    :data:`MBRL_READY_MARKER` after its smoke import, so one cut short half-way
    is set up again rather than failing later inside the benchmark. An
    interpreter given with ``--mbrl-python`` is the user's own and used as it is.
    """
    if args.mbrl_python:
        python = Path(args.mbrl_python)
        if not python.exists():
            raise SystemExit(f"--mbrl-python {python}: no such interpreter")
        return python
    venv = Path(os.environ.get("MBRL_VENV", MBRL_VENV_DEFAULT))
    python = venv / "bin" / "python"
    if (venv / MBRL_READY_MARKER).exists() and python.exists():
        return python
    if python.exists() and _mbrl_imports(python):  # e.g. made before the marker existed: no reinstall
        try:
            (venv / MBRL_READY_MARKER).write_text("")
        except OSError:  # a read-only venv: checked again next time
            pass
        return python
    if args.no_install:
        raise SystemExit(f"no ready mbrl-lib venv at {venv} (--no-install given); create it with: "
                         f"MBRL_VENV={venv} bash {MBRL_SETUP}")
    print(f"creating the mbrl-lib 0.2.0 virtualenv at {venv} ({MBRL_SETUP.name}; once, a few minutes)",
          file=sys.stderr)
    done = subprocess.run(["bash", str(MBRL_SETUP)], env={**os.environ, "MBRL_VENV": str(venv)})
    if done.returncode != 0 or not (venv / MBRL_READY_MARKER).exists():
        raise SystemExit(f"creating the mbrl-lib venv at {venv} failed (exit {done.returncode}); "
                         f"its output is above; retry with: MBRL_VENV={venv} bash {MBRL_SETUP}")
    return python


MBRL_SMOKE_IMPORT = ("import hydra, omegaconf, gymnasium, numpy, torch, mbrl, mbrl.models, mbrl.planning, "
                     "mbrl.util.common, mbrl.algorithms.pets, mbrl.env.cartpole_continuous, mbrl.env.reward_fns, "
                     "mbrl.env.termination_fns, mbrl.util; mbrl.util.create_handler_from_str('cartpole_continuous')")


def _mbrl_imports(python: Path) -> bool:
    """Whether ``python`` imports what the mbrl-lib side uses (setup_venv.sh's smoke import)."""
    try:
        return subprocess.run([str(python), "-c", MBRL_SMOKE_IMPORT], capture_output=True, timeout=300).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@contextlib.contextmanager
def signals_as_interrupt():
    """Within: SIGTERM and SIGHUP end the script as Ctrl-C does (a KeyboardInterrupt).

    Python's default for both is to die on the spot, so the ``finally`` blocks
    that stop a benchmark's child processes never ran: a ``kill`` of the
    script, or a lost terminal, left the runs it had started training on,
    unsupervised. Children started with :func:`start_child` sit in sessions of
    their own, so a terminal's Ctrl-C or hang-up reaches the script alone,
    which then stops each child exactly once (:func:`stop_child`).
    """
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # A signal ignored on purpose stays ignored: SIGHUP under nohup, both in a batch job that asks so.
    wanted = [sig for sig in (signal.SIGTERM, signal.SIGHUP) if signal.getsignal(sig) is not signal.SIG_IGN]
    previous = {sig: signal.signal(sig, interrupt) for sig in wanted}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def start_child(cmd: list[str], **popen_kwargs) -> subprocess.Popen:
    """A child process in a session of its own: only this script signals it (see :func:`signals_as_interrupt`)."""
    return subprocess.Popen(cmd, start_new_session=True, **popen_kwargs)


def stop_child(proc: subprocess.Popen, first_signal: int = signal.SIGTERM, grace_s: float = 20.0) -> None:
    """Ask ``proc`` to stop with ``first_signal``; after ``grace_s`` s, or at once on a second
    interrupt, kill it with its process group (:func:`kill_child`).

    SIGTERM by default: every mbexplore command takes it as a Ctrl-C, and unlike
    SIGINT it is never found ignored (a script started with ``&`` from a
    non-interactive shell passes an ignored SIGINT on to its children).
    """
    if proc.poll() is not None:
        return
    proc.send_signal(first_signal)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        kill_child(proc)
    except KeyboardInterrupt:  # interrupted again while waiting: do not leave it behind
        kill_child(proc)
        raise


def kill_child(proc: subprocess.Popen) -> None:
    """SIGKILL a :func:`start_child` child and its process group (:func:`kill_group`), then reap it."""
    kill_group(proc)
    proc.wait()


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL a :func:`start_child` child and its process group: the processes it started
    without a session of their own (a sweep's workers, the mbrl-lib script's worker). Does not
    wait, so a signal handler may call it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the child leads its own process group
    except ProcessLookupError:
        pass


def append_results(title: str, info: dict, body: str, smoke: bool, notes: list[str] = (),
                   path: str | Path | None = None) -> None:
    """Append one dated entry (command, machine, tables) to benchmarks/RESULTS.md (or ``path``)."""
    results_md = Path(path) if path else RESULTS_MD
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    heading = f"## {when} — {title}"
    if smoke:
        heading += " — SMOKE RUN (below the measurement minimums; not a result)"
    parts = [heading, "", "```text", command_line(), "```", "", *machine_lines(info), *notes, "", body, ""]
    if not results_md.exists():
        results_md.write_text("# Benchmark results\n\n")
    with results_md.open("a") as f:
        f.write("\n".join(parts) + "\n")
    print(f"appended to {results_md}", file=sys.stderr)


def fmt_ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1000:.1f}"


def fmt_ratio(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"
