"""Optional native kernels for planning, compiled on first use and cached.

Two native libraries:

* ``avx512_planning.c``, for CPUs with AVX-512 (F, BW, VL, DQ; :func:`native_status`):
  :func:`fp32_forward` (the whole fp32 forward in one call, each hidden layer's matmul,
  bias and activation fused; fp32 planning runs it,
  :class:`~mbexplore.models.ensemble.NativeFp32Ensemble`), :func:`soft_clamp` (the
  log-variance clamp in one pass), and the data passes of a dealt model step around a
  native forward (:func:`gather_model_input` for bf16 and :func:`gather_model_input_fp32`,
  :func:`sample_next_obs`; used by ``DynamicsModel.step``);
* ``amx_bf16_layer.c``, for CPUs with AMX-BF16 and AVX512-BF16 as well
  (:func:`amx_bf16_status`): :func:`amx_bf16_forward` (the whole bf16 forward in one call:
  each hidden layer's matmul and activation fused, the output head's fp32 sums), which
  bf16 planning runs (:class:`~mbexplore.models.ensemble.FoldedBiasEnsemble`), its parts
  one layer at a time (:func:`amx_bf16_layer`, :func:`amx_bf16_head`).

Each is compiled with the system C compiler (``$CC``, else ``cc``) into
``$MBEXPLORE_CACHE_DIR`` (default ``~/.cache/mbexplore``) the first time a process
asks for it, and loaded with ctypes. Where any part is missing (another CPU or OS,
no compiler, the kernel refused by the OS), the status says why and planning runs
torch's kernels instead, which compute the same layers.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

NATIVE_SOURCE = Path(__file__).with_name("avx512_planning.c")
NATIVE_CFLAGS = ("-O3", "-std=gnu11", "-shared", "-fPIC", "-fopenmp", "-ffp-contract=off", "-mavx512f", "-mavx512bw",
                 "-mavx512vl", "-mavx512dq")
"""-fopenmp: the kernel's threads come from libgomp, the OpenMP runtime torch's CPU
wheels load under the same soname, so both share one pool of already-running threads.
-ffp-contract=off: a multiply and an add written apart stay apart (rounded twice, as torch's
elementwise ops do); the fused multiply-adds the kernel wants are written as such."""
NATIVE_CPU_FLAGS = ("avx512f", "avx512bw", "avx512vl", "avx512dq")

SOURCE = Path(__file__).with_name("amx_bf16_layer.c")
CFLAGS = ("-O3", "-std=gnu11", "-shared", "-fPIC", "-fopenmp", "-ffp-contract=off", "-mavx512f", "-mavx512bw",
          "-mavx512vl", "-mavx512bf16", "-mamx-tile", "-mamx-bf16")

REQUIRED_CPU_FLAGS = ("avx512f", "avx512bw", "avx512vl", "avx512_bf16", "amx_tile", "amx_bf16")
FP32_PANEL = 48  # PANEL in avx512_planning.c: the column panels of fp32_forward's packed weights
ACTIVATION_CODES = {"none": 0, "silu": 1, "relu": 2}
MAX_COLUMN_PERIOD = 4096  # MAX_PERIOD in the C source: its per-column tables' length


@dataclass(frozen=True)
class KernelStatus:
    """Whether the kernel can run in this process; ``reason`` says why not."""

    available: bool
    reason: str
    path: Path | None = None
    cpu_supported: bool = False  # the CPU has every flag the kernel needs (so a failure is worth a warning)


_lock = threading.RLock()  # amx_bf16_status asks native_status under it
_status: KernelStatus | None = None
_library: ctypes.CDLL | None = None  # the AMX library
_native_status: KernelStatus | None = None
_native: ctypes.CDLL | None = None  # the AVX-512 library


def cache_dir() -> Path:
    if os.environ.get("MBEXPLORE_CACHE_DIR"):
        return Path(os.environ["MBEXPLORE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mbexplore"


def cpu_flags() -> set[str]:
    """The CPU feature flags Linux reports (empty elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _compile(compiler: str, target: Path, source: Path = SOURCE, cflags: tuple[str, ...] = CFLAGS) -> str | None:
    """Build the shared library at ``target`` (atomically); an error message, or None."""
    partial = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        done = subprocess.run([compiler, *cflags, str(source), "-o", str(partial)],
                              capture_output=True, text=True, timeout=300)
        if done.returncode != 0:
            lines = (done.stderr or done.stdout).strip().splitlines()
            return f"{compiler} failed to build it: {lines[-1] if lines else f'exit status {done.returncode}'}"
        os.replace(partial, target)  # another process may have built the same file: same bytes
        return None
    except (OSError, subprocess.SubprocessError) as err:
        return f"{compiler} could not build it: {err}"
    finally:
        try:
            partial.unlink(missing_ok=True)
        except OSError:  # its folder could not be made either
            pass


def _load() -> KernelStatus:
    try:
        return _try_load()
    except Exception as err:  # noqa: BLE001 - a home-less user, an unreadable cache: report, never raise
        return KernelStatus(False, f"{type(err).__name__}: {err}", cpu_supported=_cpu_supported())


def _cpu_supported() -> bool:
    return (platform.system() == "Linux" and platform.machine() in ("x86_64", "AMD64")
            and all(flag in cpu_flags() for flag in REQUIRED_CPU_FLAGS))


def _build_and_load(source_path: Path, cflags: tuple[str, ...], required: tuple[str, ...],
                    what: str) -> tuple[KernelStatus, ctypes.CDLL | None]:
    """Build (once, into the cache) and load one native library; its status, and the library or None."""
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return KernelStatus(False, f"needs Linux on x86_64 (this is {platform.system()} on {platform.machine()})"), None
    missing = [flag for flag in required if flag not in cpu_flags()]
    if missing:
        return KernelStatus(False, f"this CPU lacks {', '.join(missing)}"), None
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        return KernelStatus(False, "no C compiler found (set CC, or install gcc)", cpu_supported=True), None
    try:
        source = source_path.read_bytes()
    except OSError as err:
        return KernelStatus(False, f"its source is missing from the installed package: {err}", cpu_supported=True), None
    key = hashlib.sha256(source + " ".join((compiler, *cflags)).encode()).hexdigest()[:16]
    target = cache_dir() / "kernels" / f"{source_path.stem}-{key}.so"
    for attempt in range(2):  # a cached file that does not load (cut short, say) is built again once
        if attempt or not target.is_file():
            error = _compile(compiler, target, source_path, cflags)
            if error:
                return KernelStatus(False, error, cpu_supported=True), None
        try:
            library = ctypes.CDLL(str(target), use_errno=True)
            return KernelStatus(True, f"{what} compiled and loaded", target, cpu_supported=True), library
        except OSError as err:
            if attempt:
                return KernelStatus(False, f"cannot load {target}: {err}", cpu_supported=True), None
    raise AssertionError("unreachable")


def _load_native() -> KernelStatus:
    global _native
    try:
        status, library = _build_and_load(NATIVE_SOURCE, NATIVE_CFLAGS, NATIVE_CPU_FLAGS, "the AVX-512 library")
    except Exception as err:  # noqa: BLE001 - a home-less user, an unreadable cache: report, never raise
        flags = cpu_flags()
        return KernelStatus(False, f"{type(err).__name__}: {err}", cpu_supported=all(f in flags for f in NATIVE_CPU_FLAGS))
    if library is None:
        return status
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    library.mbx_soft_clamp.argtypes = [ptr, i64, i64, i64, ptr, ptr, ptr, ctypes.c_int]
    library.mbx_soft_clamp.restype = None
    library.mbx_sample_step.argtypes = [ptr, ptr, i64, ptr, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ctypes.c_int]
    library.mbx_sample_step.restype = ctypes.c_int
    library.mbx_gather_input.argtypes = [ptr, i64, i64, i64, ptr, i64, ptr, ptr, ptr, ctypes.c_int, i64, ctypes.c_int]
    library.mbx_gather_input.restype = ctypes.c_int
    library.mbx_fp32_forward.argtypes = [ptr, i64, i64, i64, i64, ptr, ptr, ptr, ptr, ctypes.c_int, ctypes.c_int,
                                         ptr, ptr, i64, i64]
    library.mbx_fp32_forward.restype = ctypes.c_int
    library.mbx_normal_fill.argtypes = [ptr, ptr, i64, ctypes.c_int]
    library.mbx_normal_fill.restype = None
    library.mbx_fp32_panel_width.restype = ctypes.c_int64
    if library.mbx_fp32_panel_width() != FP32_PANEL:
        return KernelStatus(False, f"its panel width is {library.mbx_fp32_panel_width()}, not {FP32_PANEL}",
                            cpu_supported=True)
    _native = library
    return status


def native_status() -> KernelStatus:
    """Build and load the AVX-512 library once per process (fp32 planning's forward, the clamp and
    the model step's passes); later calls return the first answer."""
    global _native_status
    with _lock:
        if _native_status is None:
            _native_status = _load_native()
        return _native_status


def _try_load() -> KernelStatus:
    global _library
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return KernelStatus(False, f"needs Linux on x86_64 (this is {platform.system()} on {platform.machine()})")
    missing = [flag for flag in REQUIRED_CPU_FLAGS if flag not in cpu_flags()]
    if missing:
        return KernelStatus(False, f"this CPU lacks {', '.join(missing)}")
    base = native_status()  # the clamp and the sampling pass the bf16 path uses
    if not base.available:
        return KernelStatus(False, f"its AVX-512 library is unavailable: {base.reason}", cpu_supported=True)
    status, library = _build_and_load(SOURCE, CFLAGS, REQUIRED_CPU_FLAGS, "the AMX library")
    if library is None:
        return status
    if library.mbx_request_amx() != 0:
        error = ctypes.get_errno()
        return KernelStatus(False, "the OS refused this process the AMX tile state (arch_prctl"
                            f"{f': {os.strerror(error)}' if error else ''}; Linux grants it from 5.16)", cpu_supported=True)
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    library.mbx_amx_layer.argtypes = [ptr, i64, i64, i64, i64, ptr, i64, ptr, ctypes.c_int, i64, ctypes.c_int,
                                      ptr, ptr, i64, i64]
    library.mbx_amx_layer.restype = ctypes.c_int
    library.mbx_amx_forward.argtypes = [ptr, i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ctypes.c_int, ctypes.c_int,
                                        ptr, ptr, i64, i64]
    library.mbx_amx_forward.restype = ctypes.c_int
    _library = library
    return KernelStatus(True, "compiled and loaded", status.path, cpu_supported=True)


def amx_bf16_status() -> KernelStatus:
    """Build and load the kernel once per process; later calls return the first answer."""
    global _status
    with _lock:
        if _status is None:
            _status = _load()
        return _status


def pack_weight(weight: torch.Tensor) -> torch.Tensor:
    """Members' bf16 weights in the kernel's tile layout: (B, k, n) -> (B, ceil(k/32), n/16, 16, 16, 2).

    Rows past ``k`` (up to the next multiple of 32) are zero; the kernel reads only
    the first ``k`` when ``k < 32``.
    """
    batch, k, n = weight.shape
    if n % 16 or k % 2:
        raise ValueError(f"the AMX layer needs an even k and n a multiple of 16 (got k={k}, n={n})")
    padded = torch.nn.functional.pad(weight.to(torch.bfloat16), (0, 0, 0, -(-k // 32) * 32 - k))
    tiles = padded.view(batch, -1, 16, 2, n // 16, 16)  # (b, k block, k pair, pair half, n tile, column)
    return tiles.permute(0, 1, 4, 2, 5, 3).contiguous()


def supports_shape(k: int, n: int) -> bool:
    return k >= 2 and k % 2 == 0 and (k < 32 or k % 32 == 0) and n >= 16 and n % 16 == 0  # k, n = 0: no tile


def amx_bf16_layer(x: torch.Tensor, packed: torch.Tensor, n: int, activation: str = "silu", ones_column: int = -1,
                   out: torch.Tensor | None = None) -> torch.Tensor:
    """``activation(x[b] @ w[b])`` for every member b, with ``w`` packed by :func:`pack_weight`.

    x: (B, N, k) bf16, contiguous per member; its member dimension may be a stride-0
    broadcast (one input for all members). packed: (B, ...) from :func:`pack_weight`.
    Returns (B, N, n) bf16 (into ``out`` when given, contiguous). ``ones_column`` >= 0 is
    set to 1.0 after the activation. Call only when :func:`amx_bf16_status` is available.
    """
    _check_layer_inputs(x, packed, n)
    batch, rows, _ = x.shape
    if out is None:
        out = torch.empty(batch, rows, n, dtype=torch.bfloat16)
    elif out.shape != (batch, rows, n) or not out.is_contiguous() or out.dtype != torch.bfloat16 or out.device.type != "cpu":
        raise ValueError(f"out must be a contiguous bf16 CPU ({batch}, {rows}, {n}) tensor")
    _check(_library.mbx_amx_layer(x.data_ptr(), _member_stride(x), *x.shape, packed.data_ptr(), n, out.data_ptr(),
                                  ACTIVATION_CODES[activation], ones_column, torch.get_num_threads(), None, None, 0, 0))
    return out


def amx_bf16_head(x: torch.Tensor, packed: torch.Tensor, n: int, out_size: int,
                  out: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The output head in fp32, no activation: mean and raw log-variance, (B, N, out_size) each.

    ``x[b] @ w[b]`` for every member b, as :func:`amx_bf16_layer`, where ``w`` is the
    (k, 2 out_size) head zero-padded to ``n`` (a multiple of 16) columns before
    packing; its first ``out_size`` columns go to the mean, the next ``out_size`` to the
    log-variance. ``out``: two fp32 (B, N, out_size) tensors to write into, rows
    contiguous and the member stride the same in both (row chunks of one bigger array).
    """
    _check_layer_inputs(x, packed, n)
    batch, rows, _ = x.shape
    mean, logvar = _head_outputs(batch, rows, n, out_size, out)
    _check(_library.mbx_amx_layer(x.data_ptr(), _member_stride(x), batch, rows, x.shape[2], packed.data_ptr(), n,
                                  None, 0, -1, torch.get_num_threads(), mean.data_ptr(), logvar.data_ptr(), out_size,
                                  mean.stride(0)))
    return mean, logvar


def _head_outputs(batch: int, rows: int, n: int, out_size: int,
                  out: tuple[torch.Tensor, torch.Tensor] | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The head's two fp32 outputs: ``out`` checked, or new ones."""
    if not 0 < 2 * out_size <= n:
        raise ValueError(f"2 x out_size must be in 1..{n} (got out_size={out_size})")
    if out is None:
        return torch.empty(batch, rows, out_size), torch.empty(batch, rows, out_size)
    mean = out[0]
    for t in out:
        if (t.shape != (batch, rows, out_size) or t.dtype != torch.float32 or t.device.type != "cpu"
                or (out_size > 1 and t.stride(2) != 1) or (rows > 1 and t.stride(1) != out_size)
                or t.stride(0) != mean.stride(0) or (batch > 1 and t.stride(0) < rows * out_size)):
            raise ValueError(f"head outputs must be fp32 CPU ({batch}, {rows}, {out_size}) tensors with rows "
                             f"{out_size} apart and one member stride of at least rows x {out_size}")
    return out


def amx_bf16_forward(x: torch.Tensor, packed: list[torch.Tensor], widths: list[int], ones_columns: list[int],
                     activation: str, out_size: int, out: tuple[torch.Tensor, torch.Tensor] | None = None,
                     computed_widths: list[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole forward in one native call: every hidden layer (:func:`amx_bf16_layer`) and the
    head (:func:`amx_bf16_head`), each 32-row strip of a member through all of them before the
    next (its activations stay in the core's L1; no layer's output goes to memory).

    x: (B, N, k) bf16 as :func:`amx_bf16_layer` takes it; packed: the hidden layers' packed
    weights and the head's last; widths: their n (the head's zero-padded to a multiple of 16);
    ones_columns: the hidden layers'. Returns mean and raw log-variance, (B, N, out_size) fp32,
    into ``out`` as :func:`amx_bf16_head` takes it. The same values as the layers one by one.
    ``computed_widths``: per hidden layer, how many of its columns to compute (a multiple of 16;
    default all): the columns past it must have zero weights (padding to the next layer's k),
    their outputs are zeros without being computed.
    """
    if len(packed) != len(widths) or len(ones_columns) != len(packed) - 1 or not packed:
        raise ValueError("packed and widths need one entry per layer (the head last), ones_columns one per hidden layer")
    _check_layer_inputs(x, packed[0], widths[0])
    batch, rows, _ = x.shape
    for weights, k, n in zip(packed[1:], widths[:-1], widths[1:]):
        _check_packed(weights, batch, k, n, x)
    mean, logvar = _head_outputs(batch, rows, widths[-1], out_size, out)
    layers = len(packed) - 1
    computed = list(widths[:-1]) if computed_widths is None else list(computed_widths)
    if len(computed) != layers or any(c % 16 or not ones < c <= n
                                      for c, n, ones in zip(computed, widths, ones_columns)):
        raise ValueError("computed_widths: one per hidden layer, a multiple of 16 past its ones column and "
                         f"at most its width (got {computed} for widths {widths[:-1]})")
    ks = [x.shape[2], *widths[:-1]]
    pointers = (ctypes.c_void_p * len(packed))(*(w.data_ptr() for w in packed))
    int64s = ctypes.c_int64 * len(packed)
    per_layer = ctypes.c_int64 * max(layers, 1)
    _check(_library.mbx_amx_forward(x.data_ptr(), _member_stride(x), batch, rows, layers, pointers, int64s(*ks),
                                    int64s(*widths), per_layer(*computed), per_layer(*ones_columns),
                                    ACTIVATION_CODES[activation], torch.get_num_threads(), mean.data_ptr(),
                                    logvar.data_ptr(), out_size, mean.stride(0)),
           "the AMX forward could not allocate its strip buffers")
    return mean, logvar


def _check(code: int, what: str = "the AMX layer could not allocate its buffer for a short last row strip") -> None:
    if code != 0:
        raise MemoryError(what)


def soft_clamp(raw: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """PETS A.1's soft clamp (``ensemble.soft_clamp_logvar``) in one native pass, fp32.

    raw: (..., O) fp32 with unit stride in O and equal strides between its rows (a
    column slice of a head output is fine); low, high: (O,) or (1, O). Returns a
    contiguous (..., O) fp32 tensor. Its exp and log1p are short polynomials, within
    ~1e-6 of torch's.
    """
    _need_native()
    columns = raw.shape[-1]
    rows = raw.numel() // max(columns, 1)
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in (raw, low, high)):
        raise ValueError("soft_clamp takes fp32 CPU tensors")
    flat_rows = raw.reshape(rows, columns) if not raw.is_contiguous() else raw.view(rows, columns)
    if flat_rows.stride(-1) != 1:
        flat_rows = flat_rows.contiguous()
    low = low.detach().reshape(-1).float().contiguous()
    high = high.detach().reshape(-1).float().contiguous()
    if low.numel() != columns or high.numel() != columns:
        raise ValueError(f"bounds must have {columns} values")
    out = torch.empty(raw.shape, dtype=torch.float32)
    _native.mbx_soft_clamp(flat_rows.data_ptr(), rows, flat_rows.stride(0) if rows > 1 else columns, columns,
                            low.data_ptr(), high.data_ptr(), out.data_ptr(), torch.get_num_threads())
    return out


InputBlocks = torch.Tensor | Sequence[torch.Tensor]
"""A model step's unnormalized input as column blocks laid side by side: (N, I) fp32, or (N, w_i)
fp32 blocks whose widths sum to I (``DynamicsModel.raw_input_blocks``), read where they are."""

MAX_GATHER_WIDTH = 1024  # MAX_GATHER_WIDTH in avx512_planning.c: the widest model input the gathers take


def gather_model_input(blocks: InputBlocks, mean: torch.Tensor, std: torch.Tensor, assignment: torch.Tensor,
                       width: int) -> torch.Tensor:
    """The AMX forward's bf16 first-layer input for a dealt model step, in one native pass.

    blocks: the (N, I) unnormalized model inputs (``DynamicsModel.raw_input``), or its column
    blocks (:data:`InputBlocks`); mean, std: (I,) or (1, I), the normalizer's; assignment: (P,)
    int64, a dealing of the N particles padded to P slots (``DynamicsModel.draw_assignment``).
    Returns (P, width) bf16: row j holds ``(raw[p] - mean) / std`` for particle ``p =
    assignment[j]`` (zeros for a padding slot, ``p >= N``), rounded as torch rounds to bf16, then 1.0
    up to ``width`` (the folded bias's ones column), as the torch path's concatenation, normalize,
    zero padding, ``index_select`` and ``FoldedBiasEnsemble`` padding give it.
    """
    return _gather(blocks, mean, std, assignment, width)


def gather_model_input_fp32(blocks: InputBlocks, mean: torch.Tensor, std: torch.Tensor,
                            assignment: torch.Tensor) -> torch.Tensor:
    """:func:`gather_model_input` for :func:`fp32_forward`: (P, I) fp32, row j ``(raw[p] - mean) / std``
    for ``p = assignment[j]``, zeros for a padding slot; no ones column (the fp32 forward adds its
    biases itself)."""
    return _gather(blocks, mean, std, assignment, None)


def _gather(blocks: InputBlocks, mean: torch.Tensor, std: torch.Tensor, assignment: torch.Tensor,
            bf16_width: int | None) -> torch.Tensor:
    """Both gathers: checked arguments to one mbx_gather_input call (bf16 out with a width, else fp32)."""
    _need_native()
    blocks = [blocks] if isinstance(blocks, torch.Tensor) else list(blocks)
    if not blocks:
        raise ValueError("the model input needs at least one block of columns")
    rows = blocks[0].shape[0] if blocks[0].dim() == 2 else -1
    for i, block in enumerate(blocks):
        if block.dim() != 2 or block.dtype != torch.float32 or block.device.type != "cpu" or block.shape[0] != rows:
            raise ValueError(f"the model input's blocks must be fp32 CPU (N, w) tensors with one N (block {i}: "
                             f"{tuple(block.shape)}, {block.dtype}, {block.device})")
        if block.shape[1] > 1 and block.stride(1) != 1:
            blocks[i] = block.contiguous()
    in_size = sum(block.shape[1] for block in blocks)
    if not 0 < in_size <= MAX_GATHER_WIDTH:
        raise ValueError(f"the model input must have 1 to {MAX_GATHER_WIDTH} columns (got {in_size})")
    if bf16_width is not None and in_size > bf16_width:
        raise ValueError(f"the model input has {in_size} columns, more than the width {bf16_width}")
    if assignment.dtype != torch.int64 or assignment.dim() != 1 or assignment.device.type != "cpu":
        raise ValueError("assignment must be a 1-d int64 CPU tensor")
    if assignment.numel() < rows:
        raise ValueError(f"assignment has {assignment.numel()} slots for {rows} particles")
    if mean.device.type != "cpu" or std.device.type != "cpu":
        raise ValueError("mean and std must be CPU tensors")
    mean = mean.detach().reshape(-1).float().contiguous()
    std = std.detach().reshape(-1).float().contiguous()
    if mean.numel() != in_size or std.numel() != in_size:
        raise ValueError(f"mean and std must have {in_size} values")
    assignment = assignment.contiguous()
    table = (ctypes.c_int64 * (3 * len(blocks)))(
        *[value for block in blocks for value in (block.data_ptr(), block.stride(0), block.shape[1])])
    padded = assignment.numel()
    if bf16_width is None:
        out = torch.empty(padded, in_size, dtype=torch.float32)
    else:
        out = torch.empty(padded, bf16_width, dtype=torch.bfloat16)
    code = _native.mbx_gather_input(table, len(blocks), rows, in_size, assignment.data_ptr(), padded,
                                    mean.data_ptr(), std.data_ptr(), out.data_ptr(), int(bf16_width is not None),
                                    bf16_width or 0, torch.get_num_threads())
    if code == -3:
        raise ValueError(f"assignment values must be slots in [0, {padded})")
    if code == -4:  # checked above: a layout the kernel would misread
        raise AssertionError(f"mbx_gather_input refused the blocks' layout ({len(blocks)} blocks, {in_size} columns)")
    _check(code, "the model input's gather could not allocate its table of column blocks")
    return out


def _need_native() -> None:
    """Load the AVX-512 library on first use; a clear error where it cannot be."""
    if _native is None and not native_status().available:
        raise RuntimeError(f"the AVX-512 kernels are unavailable here: {native_status().reason}")


def pack_fp32_weight(weight: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One layer's member weights and biases in :func:`fp32_forward`'s layout.

    weight: (B, k, n), bias: (B, 1, n) or (B, n). Returns the weights as (B, k * n16) fp32,
    n16 = n rounded up to 16 with zero columns, cut into column panels of :data:`FP32_PANEL`
    (the last one narrower), each its k rows of its columns, one after another; and the
    biases as (B, n16), zero-padded the same way.
    """
    batch, k, n = weight.shape
    padded = -(-n // 16) * 16
    weight = F.pad(weight.detach().float(), (0, padded - n))
    panels = [weight[:, :, c0:c0 + FP32_PANEL].reshape(batch, -1) for c0 in range(0, padded, FP32_PANEL)]
    bias = F.pad(bias.detach().float().reshape(batch, n), (0, padded - n))
    return torch.cat(panels, dim=1).contiguous(), bias.contiguous()


def fp32_forward(x: torch.Tensor, packed: list[torch.Tensor], biases: list[torch.Tensor], widths: list[int],
                 activation: str, out_size: int,
                 out: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole fp32 forward of an ensemble in one native call, depth first (48 rows of a member
    through every layer before the next 48): each hidden layer ``activation(h @ w + b)`` in
    registers, the head's ``h @ w + b`` split into mean and raw log-variance.

    x: (B, N, I) fp32, contiguous per member (or a stride-0 broadcast over members);
    packed, biases: per layer (hidden layers, then the head) from :func:`pack_fp32_weight`,
    for the same B members; widths: the layers' real output widths (the head's 2 x out_size).
    Returns mean and raw log-variance, (B, N, out_size) fp32 each, into ``out`` when given
    (as :func:`amx_bf16_head` takes it).
    """
    _need_native()
    if len(packed) != len(biases) or len(packed) != len(widths) or len(packed) < 1:
        raise ValueError("packed, biases and widths need one entry per layer (the head last)")
    if x.dim() != 3 or x.dtype != torch.float32 or x.device.type != "cpu":
        raise ValueError(f"x must be a (B, N, I) fp32 CPU tensor (got {tuple(x.shape)}, {x.dtype}, {x.device})")
    batch, rows, in_size = x.shape
    if ((in_size > 1 and x.stride(2) != 1) or (rows > 1 and x.stride(1) != in_size)
            or (batch > 1 and x.stride(0) not in (0, rows * in_size))):
        raise ValueError("fp32_forward needs x contiguous per member (member stride 0 or rows * I)")
    if widths[-1] != 2 * out_size:
        raise ValueError(f"the head's width must be 2 x out_size = {2 * out_size} (got {widths[-1]})")
    ks = [in_size, *widths[:-1]]
    padded = [-(-n // 16) * 16 for n in widths]
    for weights, bias, k, n in zip(packed, biases, ks, padded):
        if (weights.shape != (batch, k * n) or bias.shape != (batch, n) or weights.dtype != torch.float32
                or bias.dtype != torch.float32 or not weights.is_contiguous() or not bias.is_contiguous()
                or weights.device.type != "cpu" or bias.device.type != "cpu"):
            raise ValueError(f"packed layers must be contiguous fp32 CPU (B={batch}, k x n16 = {k} x {n}) weights "
                             f"and (B, n16) biases from pack_fp32_weight (x {tuple(x.shape)})")
    mean, logvar = _head_outputs(batch, rows, padded[-1], out_size, out)
    count = len(packed)
    pointers = ctypes.c_void_p * count
    int64s = ctypes.c_int64 * count
    _check(_native.mbx_fp32_forward(x.data_ptr(), _member_stride(x), batch, rows, count - 1,
                                    pointers(*(w.data_ptr() for w in packed)), pointers(*(b.data_ptr() for b in biases)),
                                    int64s(*ks), int64s(*padded), ACTIVATION_CODES[activation], torch.get_num_threads(),
                                    mean.data_ptr(), logvar.data_ptr(), out_size, mean.stride(0)),
           "the fp32 forward could not allocate its strip buffers")
    return mean, logvar


def sample_next_obs(mean: torch.Tensor, raw_logvar: torch.Tensor, assignment: torch.Tensor,
                    noise: torch.Tensor | None, obs: torch.Tensor, delta_mask: torch.Tensor, low: torch.Tensor,
                    high: torch.Tensor, noise_key: torch.Tensor | None = None) -> torch.Tensor:
    """The sampling half of a dealt model step, in one native pass: (N, O) next observations.

    mean, raw_logvar: (P, O) fp32, the members' outputs on the dealt rows (grouped order,
    P = padded slots); assignment: (P,) int64, which particle each row is (>= N: padding);
    noise, obs: (N, O) fp32 in particle order; delta_mask: (O,) bool; low, high: (O,) the
    soft clamp's bounds. For particle p on row j: ``mean[j] + exp(0.5 clamp(raw[j])) * noise[p]``,
    plus ``obs[p]`` on the delta dims (``DynamicsModel.step`` and ``to_next_obs``). ``noise``
    None: drawn in the pass, ``standard_normal(noise_key, (N, O))``'s values, without writing them.
    """
    _need_native()
    padded, out_size = mean.shape
    rows = obs.shape[0]
    if noise is None:
        _check_key(noise_key, "without noise, noise_key")
    elif noise_key is not None:
        raise ValueError("give noise or noise_key, not both")
    tensors = (mean, raw_logvar, obs, low, high) + (() if noise is None else (noise,))
    if any(t.dtype != torch.float32 or t.device.type != "cpu" for t in tensors):
        raise ValueError("sample_next_obs takes fp32 CPU tensors")
    if noise is None:
        noise = obs  # only its shape is checked below; the kernel gets NULL
        key = noise_key
    else:
        key = None
    if (raw_logvar.shape != (padded, out_size) or noise.shape != (rows, out_size) or obs.shape != (rows, out_size)
            or assignment.shape != (padded,) or assignment.dtype != torch.int64 or delta_mask.shape != (out_size,)):
        raise ValueError(f"shapes must be (P, O) for mean and raw_logvar, (N, O) for noise and obs, (P,) int64 for "
                         f"assignment and (O,) for delta_mask (got P={padded}, O={out_size}, N={rows})")
    if padded < rows or assignment.device.type != "cpu" or delta_mask.device.type != "cpu":
        raise ValueError(f"assignment and delta_mask must be CPU tensors, with P >= N slots (got P={padded}, N={rows})")
    if low.numel() != out_size or high.numel() != out_size:
        raise ValueError(f"low and high must have O = {out_size} values")
    if padded * out_size >= 2**31:
        raise ValueError("sample_next_obs counts rows and noise values with 32 bits: P x O must be < 2^31")
    mean, raw_logvar, noise, obs, assignment = (t.contiguous() for t in (mean, raw_logvar, noise, obs, assignment))
    noise_pointer = None if key is not None else noise.data_ptr()
    key_pointer = None if key is None else key.data_ptr()
    mask = delta_mask.to(torch.bool).contiguous()  # one byte, 0 or 1, each: read as uint8 (no copy for a bool mask)
    low = low.detach().reshape(-1).float().contiguous()
    high = high.detach().reshape(-1).float().contiguous()
    out = torch.empty(rows, out_size, dtype=torch.float32)
    code = _native.mbx_sample_step(mean.data_ptr(), raw_logvar.data_ptr(), out_size, assignment.data_ptr(), padded,
                                    rows, noise_pointer, key_pointer, obs.data_ptr(), mask.data_ptr(), low.data_ptr(),
                                    high.data_ptr(), out.data_ptr(), torch.get_num_threads())
    if code == -2:
        raise ValueError(f"sample_next_obs needs lcm(O, 16) <= {MAX_COLUMN_PERIOD} (O = {out_size})")
    if code == -3:
        raise ValueError(f"assignment must deal each of the {rows} particles to exactly one of the {padded} rows")
    _check(code, "sample_next_obs could not allocate its table of rows")
    return out


def standard_normal(key: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Standard normal fp32 draws that are a function of ``key`` (a (1,) int64 CPU tensor, from
    :func:`draw_noise_key`) and each value's index alone: the same values for any thread count, and
    those :func:`sample_next_obs` draws for that key. Fewer than 2^31 values."""
    _need_native()
    _check_key(key, "key")
    count = math.prod(shape)
    if count >= 2**31:
        raise ValueError(f"standard_normal draws fewer than 2^31 values (asked for {count})")
    out = torch.empty(shape, dtype=torch.float32)
    _native.mbx_normal_fill(key.data_ptr(), out.data_ptr(), count, torch.get_num_threads())
    return out


def draw_noise_key(generator: torch.Generator) -> torch.Tensor:
    """A key for :func:`standard_normal` / :func:`sample_next_obs`: one int64 drawn from ``generator``
    (a CPU one), left in a tensor, which the kernel reads (no host read-back in the planning loop)."""
    return torch.randint(-2**63, 2**63 - 1, (1,), dtype=torch.int64, generator=generator)


def _check_key(key, what: str) -> None:
    if not (isinstance(key, torch.Tensor) and key.shape == (1,) and key.dtype == torch.int64
            and key.device.type == "cpu" and key.is_contiguous()):
        raise ValueError(f"{what} must be a (1,) int64 CPU tensor from draw_noise_key (got {key!r})")


def sample_step_supports(out_size: int) -> bool:
    """Whether :func:`sample_next_obs` takes rows of ``out_size`` values (lcm with 16 at most
    :data:`MAX_COLUMN_PERIOD`)."""
    return 0 < out_size and math.lcm(out_size, 16) <= MAX_COLUMN_PERIOD


def _check_layer_inputs(x: torch.Tensor, packed: torch.Tensor, n: int) -> None:
    batch, rows, k = x.shape
    if _library is None:
        raise RuntimeError("the AMX kernel is not loaded (see amx_bf16_status())")
    if x.dtype != torch.bfloat16 or x.device.type != "cpu":
        raise ValueError("the AMX layer takes bf16 CPU tensors")
    _check_packed(packed, batch, k, n, x)
    member_stride = x.stride(0)
    if x.stride(2) != 1 or x.stride(1) != k or (member_stride not in (0, rows * k) and batch > 1):
        raise ValueError("the AMX layer needs x contiguous per member (member stride 0 or rows * k)")


def _check_packed(packed: torch.Tensor, batch: int, k: int, n: int, x: torch.Tensor) -> None:
    """A layer's packed (k, n) weights for ``batch`` members; x only names the input in the message."""
    if packed.dtype != torch.bfloat16 or packed.device.type != "cpu":
        raise ValueError("the AMX layer takes bf16 CPU tensors")
    if not supports_shape(k, n) or packed.shape != (batch, -(-k // 32), n // 16, 16, 16, 2):
        raise ValueError(f"shapes do not fit the AMX layer: x {tuple(x.shape)}, packed {tuple(packed.shape)}, "
                         f"k={k}, n={n}")
    if not packed.is_contiguous():
        raise ValueError("packed weights must be contiguous")


def _member_stride(x: torch.Tensor) -> int:
    return x.stride(0) if x.shape[0] > 1 else 0
