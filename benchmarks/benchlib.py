"""Helpers shared by the benchmark scripts: the machine, the statistics, RESULTS.md.

Not part of the mbexplore package; the scripts in this folder import it by
name (Python puts a script's own folder first on ``sys.path``).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import statistics
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_MD = BENCH_DIR / "RESULTS.md"
MBRL_VENV_DEFAULT = "/tmp/mbrl-venv"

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


def machine_info() -> dict:
    """What RESULTS.md records about where a number was measured."""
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
        lines.append(f"- GPU: {info['cuda_device']} (CUDA {info['cuda_version']})")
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
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2) + "\n")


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
