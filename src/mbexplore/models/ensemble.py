"""The probabilistic ensemble: B Gaussian MLPs evaluated in one batched op per layer.

Every layer holds the weights of all members stacked as ``(B, in, out)``, so a
forward pass is a chain of ``torch.baddbmm`` calls over the member dimension
and never a Python loop over members (PETS, Chua et al. 2018; thesis 2.1.3).
Each member outputs the mean and the log-variance of a diagonal Gaussian over
the model target (the state delta), with the log-variance soft-clamped between
bounds (PETS appendix A.1).
"""

from __future__ import annotations

import functools
import math
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from mbexplore.config import MbexploreWarning
from mbexplore.models import kernels

PLANNING_KERNELS = ("auto", "torch")
"""``planner.kernel``: "auto" runs CPU planning's forward in a native kernel where it can be
built: bf16 in the AMX kernel (:class:`FoldedBiasEnsemble`), fp32 in the AVX-512 one
(:class:`NativeFp32Ensemble`); "torch" never does."""

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
_INPLACE = {
    nn.SiLU: lambda h: F.silu(h, inplace=True),
    nn.ReLU: lambda h: F.relu(h, inplace=True),
    nn.Tanh: lambda h: h.tanh_(),
}


def soft_clamp_logvar(raw_logvar: torch.Tensor, min_logvar: torch.Tensor, max_logvar: torch.Tensor) -> torch.Tensor:
    """PETS A.1's soft clamp of a log-variance between two bounds, elementwise.

    Smooth, so gradients still flow near the bounds.
    """
    logvar = max_logvar - F.softplus(max_logvar - raw_logvar)
    return min_logvar + F.softplus(logvar - min_logvar)


NARROW_HEAD_WIDTH = 16
"""An output head narrower than this many columns (cart-pole's 2 x 4) runs its fp32 CPU
inference matmul zero-padded to this width (other dtypes were not measured). Measured on a 2-core AVX2 AMD EPYC, fp32,
2 threads, 200-unit input: 10 x 700 rows to 8 columns 1.42 ms, to 16 columns 0.50 ms
(5 x 3,500 rows: 3.01 against 1.10 ms); at half-cheetah's 36 columns, padding to 48
was slower (1.11 against 1.18 ms), so wider heads keep their width. The padded
outputs are the same dot products, summed in the kernel's order for the wider
matrix, so they may differ from the unpadded matmul's in the last bits."""

MIN_BLOCK_ROWS = 64
"""Smallest row block :func:`thread_balanced_blocks` cuts a member's rows into."""


def thread_balanced_blocks(batch: int, rows: int, threads: int | None = None) -> int:
    """Row blocks per member that keep every CPU thread busy in a batched matmul.

    torch's CPU ``bmm`` gives each thread whole matrices of the batch, so the 5
    members of the thesis's ensemble on 2 threads leave one thread idle for a
    fifth of every layer. Cutting each member's ``rows`` into ``s`` equal blocks,
    with the member's weights repeated ``s`` times, makes the batch ``batch * s``
    matrices: ``s = 2`` gives 10 matrices, 5 per thread. Measured on the 2-core
    development CPU, fp32, 2 threads, 200 x 200 weights (medians of 30):
    5 x 1,400 rows 3.08 ms, as 10 x 700 rows 2.60 ms; 5 x 800 rows 1.78 vs 1.47 ms;
    the results equal to the bit (each output row is the same dot products).

    Returns the ``s`` in ``1..threads`` that divides ``rows`` into blocks of at
    least :data:`MIN_BLOCK_ROWS` with the least idle thread time (the smallest
    such ``s`` on ties); 1 when ``batch`` already spreads evenly or nothing does
    better.
    """
    return _best_blocks(batch, rows, torch.get_num_threads() if threads is None else threads)


@functools.lru_cache(maxsize=256)
def _best_blocks(batch: int, rows: int, threads: int) -> int:
    """:func:`thread_balanced_blocks`, memoized: planning asks it ~75 times per step for a few shapes."""
    if threads <= 1 or batch % threads == 0:
        return 1

    def busy_share(blocks: int) -> float:
        matrices = batch * blocks
        return matrices / (math.ceil(matrices / threads) * threads)

    best = 1
    for blocks in range(2, threads + 1):
        if rows % blocks == 0 and rows // blocks >= MIN_BLOCK_ROWS and busy_share(blocks) > busy_share(best) + 1e-9:
            best = blocks
    return best


def _repeat_members(tensor: torch.Tensor, blocks: int) -> torch.Tensor:
    """(B, ...) -> (B * blocks, ...), each member's slice ``blocks`` times in a row."""
    return tensor.repeat_interleave(blocks, dim=0) if blocks > 1 else tensor


class MemberBlockWeights:
    """Per-layer member stacks (B, ...) as the row-blocked forward needs them:
    (B' * blocks, ...) for a members subset (B' = len(members)) or all members.

    The all-member repeats are kept per ``blocks`` until :meth:`get` is called with
    another ``version`` (a caller whose tensors change passes their version
    counters) or :meth:`clear`; a subset is gathered anew each call, as it was
    before row blocks.
    """

    def __init__(self) -> None:
        self._version: object = None
        self._repeated: dict[int, list[torch.Tensor]] = {}

    def get(self, tensors: list[torch.Tensor], members: torch.Tensor | None, blocks: int,
            version: object = None) -> list[torch.Tensor]:
        if members is not None:
            index = _repeat_members(members, blocks)
            return [t[index] for t in tensors]
        if blocks == 1:
            return tensors
        if version != self._version:
            self._repeated.clear()
            self._version = version
        if blocks not in self._repeated:
            # Normal tensors even inside the planner's inference mode, so a forward
            # under plain no_grad may use them later.
            with torch.inference_mode(False), torch.no_grad():
                self._repeated[blocks] = [_repeat_members(t, blocks) for t in tensors]
        return self._repeated[blocks]

    def clear(self) -> None:
        self._repeated.clear()


def storage_versions(tensors) -> tuple:
    """Each tensor's (storage address, version counter): a key that changes when one is replaced or
    changed in place. Inference tensors (parameters made under ``torch.inference_mode``, as a
    model deep-copied inside the planner's) keep no counter: -1, so only their replacement shows."""
    return tuple((t.data_ptr(), -1 if t.is_inference() else t._version) for t in tensors)


class ForwardWorkspace:
    """Two reusable flat buffers for the hidden activations of inference forwards.

    Planning runs the ensemble ~75 times per environment step on the same
    shapes. Fresh multi-megabyte activations each time cost the kernel a page
    fault per 4 KiB (measured at the cart-pole exploration preset, bf16: 1.9 GB
    of newly faulted pages per environment step; this workspace and
    ``runner/allocator.py`` together took a step from 2.17 to 1.64 s).
    Layer ``i`` writes into buffer ``i % 2`` and reads the other, so the hidden
    activations are never allocated anew (the output head, ELU, which has no
    in-place form, and the weight gathers of an elite subset still are).
    """

    def __init__(self) -> None:
        self._buffers: tuple[torch.Tensor, torch.Tensor] | None = None

    def pair(self, numel: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Two flat buffers of at least ``numel`` elements (grown, never shrunk)."""
        current = self._buffers
        if current is None or current[0].numel() < numel or current[0].dtype != dtype or current[0].device != device:
            # Normal tensors even when first asked for inside the planner's
            # inference mode, so a later forward under plain no_grad may write them.
            with torch.inference_mode(False):
                self._buffers = (torch.empty(numel, dtype=dtype, device=device),
                                 torch.empty(numel, dtype=dtype, device=device))
        return self._buffers


class EnsembleLinear(nn.Module):
    """``B`` independent affine maps applied at once: (B, N, in) -> (B, N, out)."""

    def __init__(self, ensemble_size: int, in_size: int, out_size: int, generator: torch.Generator | None = None):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_size, out_size))
        self.bias = nn.Parameter(torch.zeros(ensemble_size, 1, out_size))
        # Truncated normal with std 1 / (2 sqrt(in)), as PETS and mbrl-lib initialize.
        nn.init.trunc_normal_(self.weight, std=1.0 / (2.0 * math.sqrt(in_size)), a=-2.0 / (2.0 * math.sqrt(in_size)), b=2.0 / (2.0 * math.sqrt(in_size)), generator=generator)

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B', N, in) -> (B', N, out); ``members`` (B',) selects a subset of members."""
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        return torch.baddbmm(bias, x, weight)


class GaussianEnsemble(nn.Module):
    """B probabilistic MLPs: input (B, N, in) -> mean and log-variance (B, N, out).

    Args:
        in_size: width of the (normalized) model input.
        out_size: width of the target.
        ensemble_size: number of members B.
        hidden_size / num_hidden_layers: the MLP's hidden layers (SPEC: 4 x 200).
        activation: name in :data:`ACTIVATIONS`.
        learn_logvar_bounds: whether the soft-clamp bounds are trained.
        min_logvar / max_logvar: initial (or fixed) log-variance bounds.
        generator: seeds the weight initialization.
    """

    def __init__(
        self,
        in_size: int,
        out_size: int,
        ensemble_size: int = 5,
        hidden_size: int = 200,
        num_hidden_layers: int = 4,
        activation: str = "silu",
        learn_logvar_bounds: bool = False,
        min_logvar: float = -10.0,
        max_logvar: float = 0.5,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        self.in_size, self.out_size, self.ensemble_size = in_size, out_size, ensemble_size
        sizes = [in_size] + [hidden_size] * num_hidden_layers
        self.hidden = nn.ModuleList(
            EnsembleLinear(ensemble_size, a, b, generator) for a, b in zip(sizes[:-1], sizes[1:])
        )
        self.activation = ACTIVATIONS[activation]()
        # One head gives mean and log-variance together: one matmul instead of two.
        self.head = EnsembleLinear(ensemble_size, hidden_size, 2 * out_size, generator)
        self.min_logvar = nn.Parameter(torch.full((1, out_size), float(min_logvar)), requires_grad=learn_logvar_bounds)
        self.max_logvar = nn.Parameter(torch.full((1, out_size), float(max_logvar)), requires_grad=learn_logvar_bounds)
        self._block_weights = MemberBlockWeights()  # see _inference_weights

    @property
    def learn_logvar_bounds(self) -> bool:
        return self.min_logvar.requires_grad

    def forward(
        self, x: torch.Tensor, members: torch.Tensor | None = None, workspace: ForwardWorkspace | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B', N, in) with B' = B, or B' = len(members) -> mean, logvar: (B', N, out).

        ``workspace`` (inference only) holds the hidden activations between calls.
        """
        mean, raw_logvar = self.forward_unclamped(x, members, workspace)
        return mean, self.clamp_logvar(raw_logvar)

    def forward_unclamped(
        self, x: torch.Tensor, members: torch.Tensor | None = None, workspace: ForwardWorkspace | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` without the soft clamp: mean and raw log-variance, (B', N, out) each.

        The clamp is elementwise, so a caller that needs the log-variance of only
        some rows (the exploration planner: each particle's own member among all B)
        can select them first and clamp those alone, to the same values.
        """
        if torch.is_grad_enabled():
            h = x
            for layer in self.hidden:
                h = self.activation(layer(h, members))
            out = self.head(h, members)
        else:
            out = self._inference_forward(x, members, workspace)
        return out[..., : self.out_size], out[..., self.out_size :]

    def clamp_logvar(self, raw_logvar: torch.Tensor) -> torch.Tensor:
        """Soft clamp (PETS A.1) between the log-variance bounds, elementwise: (..., out) -> (..., out)."""
        return soft_clamp_logvar(raw_logvar, self.min_logvar, self.max_logvar)

    def _inference_forward(
        self, x: torch.Tensor, members: torch.Tensor | None, workspace: ForwardWorkspace | None = None
    ) -> torch.Tensor:
        """The same layers without autograd, bias and activation applied in place.

        Planning calls this tens of times per environment step on tens of
        thousands of rows; reusing each layer's output buffer for the bias and
        the activation saves two full passes over memory per layer (measured
        1.4x on fp32 and 1.7x on bf16 at the cart-pole planner's shapes).
        """
        # fp32: a plain bmm and an in-place bias add; an ensemble cast to bf16 /
        # fp16 itself: baddbmm, which oneDNN runs with the bias as its C input
        # (bf16 elementwise passes are the expensive part there). Measured at
        # the cart-pole all-member shape (5 x 3,500 x 200), medians of
        # interleaved rounds: bf16 21.5 -> 18.8 ms, fp32 52.4 vs 54.8 ms.
        # (Reduced-precision planning runs FoldedBiasEnsemble, not this path.)
        fuse_bias = x.dtype != torch.float32
        batch, rows = x.shape[0], x.shape[1]
        # Each member's rows in `blocks` row blocks, so the matmuls keep every
        # CPU thread busy (thread_balanced_blocks); the same rows, the same values.
        blocks = thread_balanced_blocks(batch, rows) if x.device.type == "cpu" else 1
        *hidden, (head_weight, head_bias) = self._inference_weights(members, blocks)
        outputs = head_weight.shape[-1]
        if x.device.type == "cpu" and not fuse_bias and outputs < NARROW_HEAD_WIDTH:
            # Zero columns up to NARROW_HEAD_WIDTH: the CPU matmul is ~3x faster
            # with them than at the head's own width (see NARROW_HEAD_WIDTH);
            # the extra outputs are zeros and are sliced off.
            head_weight = F.pad(head_weight, (0, NARROW_HEAD_WIDTH - outputs))
            head_bias = F.pad(head_bias, (0, NARROW_HEAD_WIDTH - outputs))
        matrices, block_rows = batch * blocks, rows // blocks
        buffers = None
        if workspace is not None:
            widest = max(weight.shape[-1] for weight, _ in hidden)
            buffers = workspace.pair(batch * rows * widest, x.dtype, x.device)
        h = x if blocks == 1 else x.reshape(matrices, block_rows, x.shape[-1])
        for i, (weight, bias) in enumerate(hidden):
            out = None
            if buffers is not None:
                width = weight.shape[-1]
                out = buffers[i % 2][: batch * rows * width].view(matrices, block_rows, width)
            if fuse_bias:
                h = torch.baddbmm(bias, h, weight, out=out)
            else:
                h = torch.bmm(h, weight, out=out)
                h += bias
            h = self.activation(h) if isinstance(self.activation, nn.ELU) else _INPLACE[type(self.activation)](h)
        out = torch.baddbmm(head_bias, h, head_weight)
        if blocks > 1:
            out = out.view(batch, rows, out.shape[-1])
        return out if out.shape[-1] == outputs else out[..., :outputs]

    def _inference_weights(self, members: torch.Tensor | None, blocks: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each layer's (weight, bias) for an inference forward over ``members`` in ``blocks``
        row blocks per member: (B' * blocks, in, out) and (B' * blocks, 1, out).

        All members in blocks reuse one repeated copy until a weight changes:
        in-place updates (optimizer steps, loads) bump the tensors' version
        counters, which the copy is keyed on. PyTorch's fused optimizers
        (``Adam(fused=True)``) do not bump them; after training with one, call
        :meth:`clear_inference_cache` (``DynamicsModel.weights_changed`` does).
        """
        tensors = [p for layer in (*self.hidden, self.head) for p in (layer.weight, layer.bias)]
        version = storage_versions(tensors) if members is None and blocks > 1 else None
        flat = self._block_weights.get(tensors, members, blocks, version)
        return list(zip(flat[0::2], flat[1::2]))

    def clear_inference_cache(self) -> None:
        """Drop the weights repeated for row blocks; the next split forward repeats them anew."""
        self._block_weights.clear()

    def gaussian_nll(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Gaussian negative log-likelihood (thesis eq. 2.5), summed over members.

        x: (B, N, in); target: (B, N, out). Each member's loss is
        ``(mean - target)^2 / var + log var`` averaged over its batch and target
        dims: twice the NLL without its constant log 2 pi, as mbrl-lib computes it
        (so weight decay weighs against it as in the thesis's runs); when the bounds
        are learned, PETS's 0.01 * (sum max - sum min) keeps them from drifting apart.
        """
        mean, logvar = self(x)
        inv_var = torch.exp(-logvar)
        per_member = ((mean - target) ** 2 * inv_var + logvar).mean(dim=(1, 2))
        loss = per_member.sum()
        if self.learn_logvar_bounds:
            loss = loss + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        return loss


class KernelFallbackWarning(MbexploreWarning):
    """``planner.kernel=auto`` on a CPU made for a native kernel (the AMX bf16 forward, the AVX-512
    fp32 one), which could not be built or run here."""


_KERNEL_FALLBACK_WARNED = False


def _warn_kernel_fallback(status: kernels.KernelStatus, what: str = "AMX, but the fused bf16 layer",
                          slower: str = "1.7-1.9x") -> None:
    """Once per process, and only where the CPU has what the kernel needs (elsewhere torch's
    kernels are simply the path, nothing to warn about)."""
    global _KERNEL_FALLBACK_WARNED
    if status.cpu_supported and not _KERNEL_FALLBACK_WARNED:
        _KERNEL_FALLBACK_WARNED = True
        warnings.warn(KernelFallbackWarning(
            f"planner.kernel=auto: this CPU has {what} is unavailable ({status.reason}); "
            f"planning runs torch's kernels instead, {slower} slower per step where measured (planner.kernel=torch "
            "asks for that and silences this)"), stacklevel=4)


FOLD_ALIGN = 32
"""Widths of the folded planning layers are rounded up to a multiple of this. The AMX
bf16 matmul of this CPU is fastest on multiples of 32: at a cart-pole all-member
chunk of 5 x 3,145 rows a 224 x 224 bmm took 1.14 ms, 200 x 200 1.40 ms, 201 x 201
1.60 ms (medians of 15, one thread)."""


FOLD_INPUT_ALIGN = 8
"""The first layer's input (a few features, the ones column) is rounded up to a multiple
of this instead: its matmul is bound by writing the hidden layer, and the narrower
the input, the cheaper it is to build. At the chunk above, 8 x 224 took 0.40-0.51 ms,
32 x 224 0.56 ms, and building the input 0.07 against 0.15-0.28 ms."""


def _aligned(width: int, align: int = FOLD_ALIGN) -> int:
    return -(-width // align) * align


class _PlanningCopy:
    """What the planning copies of a :class:`GaussianEnsemble` share: calling one is
    :meth:`forward`, which is the subclass's ``forward_unclamped`` and then its ``clamp_logvar``."""

    def __call__(self, x, members=None, workspace=None):
        return self.forward(x, members, workspace)

    def forward(
        self, x: torch.Tensor, members: torch.Tensor | None = None, workspace: ForwardWorkspace | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B', N, in) -> mean, logvar (B', N, out): fp32 from a native forward, else the copy's dtype."""
        mean, raw_logvar = self.forward_unclamped(x, members, workspace)
        return mean, self.clamp_logvar(raw_logvar)


class FoldedBiasEnsemble(_PlanningCopy):
    """A reduced-precision inference copy of a :class:`GaussianEnsemble` whose biases
    ride inside the matmuls.

    Each layer's input carries a column of ones after its real features, and the
    layer's weight a matching row holding the bias, zero-padded to widths that are
    multiples of :data:`FOLD_ALIGN` (the model input: :data:`FOLD_INPUT_ALIGN`); so
    a layer is one ``bmm`` and the activation, with no separate pass that writes
    the bias. A hidden layer's zero weight columns
    give zero outputs, which every activation of :data:`ACTIVATIONS` keeps at zero,
    and its ones column is written back after the activation. Measured per hidden
    layer at a cart-pole all-member chunk of 5 x 3,145 rows (bf16, one thread):
    baddbmm + SiLU 3.78 ms, folded bmm + SiLU + ones 3.37 ms.

    The weights and biases are the ensemble's, cast to ``dtype`` as a plain copy
    would cast them; the bias is added inside the matmul's fp32 accumulation instead
    of after it, so the outputs agree with the unfolded copy to the dtype's rounding,
    not bit for bit. Rebuilt after every training (``DynamicsModel.weights_changed``).

    With ``kernel="auto"``, bf16 on a CPU with AMX runs the whole forward in one call of
    the fused native kernel of :mod:`mbexplore.models.kernels` where it can be built here
    (:meth:`kernel_forward_padded`): a hidden layer is the matmul and SiLU / ReLU in one
    pass, the activation taken on the fp32 sums before one rounding to bf16; the head
    returns its fp32 sums, and the log-variance clamp is one native fp32 pass. ``kernel="torch"`` always runs torch's ``bmm`` and
    activation. :attr:`uses_amx_kernel` says which.

    Args:
        ensemble: the trained fp32 ensemble.
        dtype: the planning dtype (torch.bfloat16 or torch.float16).
        kernel: "auto" or "torch" (``planner.kernel``).
    """

    def __init__(self, ensemble: GaussianEnsemble, dtype: torch.dtype, kernel: str = "auto"):
        if kernel not in PLANNING_KERNELS:
            raise ValueError(f"unknown planning kernel '{kernel}' (allowed: {', '.join(PLANNING_KERNELS)})")
        self.in_size, self.out_size, self.ensemble_size = ensemble.in_size, ensemble.out_size, ensemble.ensemble_size
        self.dtype = dtype
        layers = [*ensemble.hidden, ensemble.head]
        activation = next((name for name, cls in ACTIVATIONS.items() if type(ensemble.activation) is cls), None)
        wants_kernel = (kernel == "auto" and dtype == torch.bfloat16 and ensemble.head.weight.device.type == "cpu"
                        and activation in kernels.ACTIVATION_CODES)
        self.uses_amx_kernel = wants_kernel and kernels.amx_bf16_status().available
        if wants_kernel and not self.uses_amx_kernel:
            _warn_kernel_fallback(kernels.amx_bf16_status())
        self._kernel_activation = activation
        self.weights: list[torch.Tensor] = []  # (B, K, M) per layer
        self.ones_columns: list[int] = []  # where each hidden layer's output keeps its ones
        width = ensemble.in_size
        with torch.no_grad():
            for i, layer in enumerate(layers):
                weight, bias = layer.weight.detach(), layer.bias.detach()
                outputs = weight.shape[-1]
                is_head = i == len(layers) - 1
                rows = _aligned(width + 1, FOLD_INPUT_ALIGN if i == 0 else FOLD_ALIGN)
                if self.uses_amx_kernel and rows > 32:
                    rows = _aligned(rows)  # the kernel's k: below 32 or a multiple of it
                folded = torch.zeros(weight.shape[0], rows, outputs if is_head else _aligned(outputs + 1),
                                     dtype=weight.dtype, device=weight.device)
                folded[:, :width, :outputs] = weight
                folded[:, width, :outputs] = bias[:, 0]
                self.weights.append(folded.to(dtype))
                if not is_head:
                    self.ones_columns.append(outputs)
                width = outputs
            self.min_logvar = ensemble.min_logvar.detach().to(dtype)
            self.max_logvar = ensemble.max_logvar.detach().to(dtype)
        self._activate = _INPLACE.get(type(ensemble.activation), ensemble.activation)
        self._block_weights = MemberBlockWeights()  # the weights never change: no version
        # The hidden layers' weights in the kernel's tile layout, (B, k/32, n/16, 16, 16, 2) each, and the
        # head's with its columns zero-padded to a multiple of 16; fp32 bounds for the kernel's clamp.
        self._packed: list[torch.Tensor] = []
        if self.uses_amx_kernel:
            self._packed = [kernels.pack_weight(w) for w in self.weights[:-1]]
            head = self.weights[-1]
            self._head_width = _aligned(head.shape[-1], 16)
            self._packed_head = kernels.pack_weight(F.pad(head, (0, self._head_width - head.shape[-1])))
            self._min_logvar32 = ensemble.min_logvar.detach().float().clone()  # a snapshot, as the bf16 copy's
            self._max_logvar32 = ensemble.max_logvar.detach().float().clone()
            # Of a hidden layer's columns (224 for 200 units) only those up to its ones column, rounded
            # up to a tile of 16 (208), are computed: the rest have zero weights, padding for the next
            # layer's k.
            self._kernel_widths = [w.shape[-1] for w in self.weights[:-1]] + [self._head_width]
            self._kernel_computed = [-(-(ones + 1) // 16) * 16 for ones in self.ones_columns]

    @property
    def widest_layer(self) -> int:
        return max(w.shape[-1] for w in self.weights)

    def __setstate__(self, state: dict) -> None:
        # A copy (copy.deepcopy comes here) made where the kernel cannot run, as after a move to
        # another machine: torch's path runs the same weights (its padding is only wider).
        self.__dict__.update(state)
        if self.uses_amx_kernel and not kernels.amx_bf16_status().available:
            self.uses_amx_kernel = False

    @property
    def native_forward(self) -> bool:
        """Whether the forward runs natively (:meth:`kernel_forward_padded`, :meth:`gather_input`;
        fp32 outputs, ``outputs=`` accepted)."""
        return self.uses_amx_kernel

    def gather_input(self, raw: kernels.InputBlocks, mean: torch.Tensor, std: torch.Tensor,
                     assignment: torch.Tensor) -> torch.Tensor:
        """A dealt model step's first-layer input for :meth:`kernel_forward_padded`: (P, :attr:`input_width`)
        bf16 from the raw input or its column blocks (:func:`mbexplore.models.kernels.gather_model_input`)."""
        return kernels.gather_model_input(raw, mean, std, assignment, self.input_width)

    def forward_unclamped(
        self, x: torch.Tensor, members: torch.Tensor | None = None, workspace: ForwardWorkspace | None = None,
        outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` without the log-variance clamp (see :meth:`GaussianEnsemble.forward_unclamped`).

        ``outputs`` (only with the AMX kernel): fp32 views to write the mean and raw
        log-variance into, as :func:`mbexplore.models.kernels.amx_bf16_head` takes them.
        """
        if self.uses_amx_kernel:
            return self._kernel_forward_unclamped(x, members, workspace, outputs)
        if outputs is not None:
            raise ValueError("outputs= needs the AMX kernel (uses_amx_kernel)")
        batch, rows = x.shape[0], x.shape[1]
        blocks = thread_balanced_blocks(batch, rows) if x.device.type == "cpu" else 1
        weights = self._block_weights.get(self.weights, members, blocks)
        matrices, block_rows = batch * blocks, rows // blocks
        # The features, then ones in every padding column: the weight rows past the
        # bias row are zero, so only the first of them counts.
        h = F.pad(x.to(self.dtype), (0, weights[0].shape[1] - self.in_size), value=1.0)
        if blocks > 1:
            h = h.view(matrices, block_rows, h.shape[-1])
        buffers = workspace.pair(batch * rows * self.widest_layer, self.dtype, x.device) if workspace else None
        for i, (weight, ones) in enumerate(zip(weights[:-1], self.ones_columns)):
            out = None
            if buffers is not None:
                width = weight.shape[-1]
                out = buffers[i % 2][: batch * rows * width].view(matrices, block_rows, width)
            h = self._activate(torch.bmm(h, weight, out=out))
            h[..., ones] = 1.0
        out = torch.bmm(h, weights[-1])
        if blocks > 1:
            out = out.view(batch, rows, out.shape[-1])
        return out[..., : self.out_size], out[..., self.out_size :]

    def _kernel_forward_unclamped(
        self, x: torch.Tensor, members: torch.Tensor | None, workspace: ForwardWorkspace | None,
        outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward_unclamped` with every layer in the AMX kernel: x (B', N, in) -> mean, raw
        log-variance (B', N, out) each, in fp32 (the head's fp32 sums, never rounded to bf16).

        An input broadcast over the members (the exploration planner's all-member
        forward) is padded and read once. ``outputs``: two fp32 (B', N, out) views to
        write the mean and raw log-variance into (see :func:`kernels.amx_bf16_head`).
        """
        padding = self.input_width - self.in_size
        if x.shape[0] > 1 and x.stride(0) == 0:
            h = F.pad(x[0].to(self.dtype), (0, padding), value=1.0).unsqueeze(0).expand(x.shape[0], -1, -1)
        else:
            h = F.pad(x.to(self.dtype), (0, padding), value=1.0)
        return self.kernel_forward_padded(h, members, outputs)

    @property
    def input_width(self) -> int:
        """Columns of the first layer's input: ``in_size``, the ones column, and padding to the kernel's k."""
        return self.weights[0].shape[1]

    def kernel_forward_padded(
        self, h: torch.Tensor, members: torch.Tensor | None = None,
        outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The AMX kernel's forward from a first-layer input already in bf16 with its ones
        column: h (B', N, :attr:`input_width`) -> mean, raw log-variance (B', N, out) in fp32
        (as :func:`mbexplore.models.kernels.gather_model_input` makes it). One native call for
        all layers, depth first: its activations never reach memory, so it needs no workspace."""
        packed = [*self._packed, self._packed_head]
        if members is not None:
            packed = [p[members] for p in packed]
        return kernels.amx_bf16_forward(h, packed, self._kernel_widths, list(self.ones_columns),
                                        self._kernel_activation, self.out_size, out=outputs,
                                        computed_widths=self._kernel_computed)

    @property
    def kernel_logvar_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The log-variance's soft-clamp bounds in fp32, as the AMX path clamps with them."""
        return self._min_logvar32, self._max_logvar32

    def clamp_logvar(self, raw_logvar: torch.Tensor) -> torch.Tensor:
        """The soft clamp of :meth:`GaussianEnsemble.clamp_logvar`: with torch's kernels in ``dtype``
        (bounds rounded to it), with the AMX kernel in fp32 by its native clamp (one pass; torch's
        five elementwise passes on these small strided tensors cost ~0.5 ms per forward)."""
        if self.uses_amx_kernel:
            return kernels.soft_clamp(raw_logvar.float(), self._min_logvar32, self._max_logvar32)
        return soft_clamp_logvar(raw_logvar, self.min_logvar, self.max_logvar)


class NativeFp32Ensemble(_PlanningCopy):
    """An fp32 inference copy of a :class:`GaussianEnsemble` for the native AVX-512 forward
    (:func:`mbexplore.models.kernels.fp32_forward`), which fp32 planning runs where it can be
    built (``planner.kernel=auto`` on a CPU with AVX-512).

    The same weights and the same fp32 arithmetic as the ensemble's own inference forward, in one
    native call instead of three torch passes per layer (bmm, bias, activation): each hidden
    layer's sums start from the bias and take SiLU / ReLU while in registers, and each member's
    rows go through every layer 48 at a time. The outputs agree with the ensemble's to fp32
    rounding (the sums in another order, SiLU within a few units in the last place), not bit
    for bit. Rebuilt after every training (``DynamicsModel.weights_changed``).

    The interface of :class:`FoldedBiasEnsemble` with the kernel: :meth:`forward`,
    :meth:`forward_unclamped` (``outputs=``), :meth:`kernel_forward_padded`,
    :meth:`gather_input`, :meth:`clamp_logvar` (the native clamp), :attr:`kernel_logvar_bounds`.
    A copy unpickled where the library cannot run forwards to the ensemble it was made from.
    Inference only, as the bf16 copy: its outputs never carry gradients.
    """

    uses_amx_kernel = False

    @staticmethod
    def supports_activation(ensemble: GaussianEnsemble) -> bool:
        """Whether the kernel has this ensemble's activation (SiLU, ReLU)."""
        activation = next((name for name, cls in ACTIVATIONS.items() if type(ensemble.activation) is cls), None)
        return activation in kernels.ACTIVATION_CODES

    @staticmethod
    def supports(ensemble: GaussianEnsemble) -> bool:
        """Whether the native fp32 forward can run this ensemble here (fp32 CPU weights, an activation
        the kernel has, the library built)."""
        return (ensemble.head.weight.device.type == "cpu" and ensemble.head.weight.dtype == torch.float32
                and NativeFp32Ensemble.supports_activation(ensemble) and kernels.native_status().available)

    def __init__(self, ensemble: GaussianEnsemble):
        if not self.supports(ensemble):
            raise ValueError("the native fp32 forward needs fp32 CPU weights, SiLU or ReLU, and the AVX-512 "
                             f"library ({kernels.native_status().reason})")
        self.in_size, self.out_size, self.ensemble_size = ensemble.in_size, ensemble.out_size, ensemble.ensemble_size
        self.dtype = torch.float32
        self._ensemble = ensemble
        self._activation = next(name for name, cls in ACTIVATIONS.items() if type(ensemble.activation) is cls)
        layers = [*ensemble.hidden, ensemble.head]
        with torch.no_grad():
            packed = [kernels.pack_fp32_weight(layer.weight, layer.bias) for layer in layers]
            self._min_logvar32 = ensemble.min_logvar.detach().float().clone()  # a snapshot, as the weights
            self._max_logvar32 = ensemble.max_logvar.detach().float().clone()
        self._weights = [w for w, _ in packed]  # (B, k * n16) each, column panels
        self._biases = [b for _, b in packed]  # (B, n16)
        self._widths = [layer.weight.shape[-1] for layer in layers]
        self.native_forward = True

    def __setstate__(self, state: dict) -> None:
        # A copy (copy.deepcopy comes here) made where the library cannot run, as after a move to
        # another machine: the ensemble it was made from runs the same layers with torch's kernels.
        self.__dict__.update(state)
        self.native_forward = kernels.native_status().available

    @property
    def input_width(self) -> int:
        return self.in_size

    def forward_unclamped(
        self, x: torch.Tensor, members: torch.Tensor | None = None, workspace: ForwardWorkspace | None = None,
        outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`GaussianEnsemble.forward_unclamped` natively: x (B', N, in), a stride-0 broadcast over
        the members read once -> mean, raw log-variance (B', N, out) fp32; ``outputs`` as
        :func:`mbexplore.models.kernels.amx_bf16_head` takes them. ``workspace`` is not needed."""
        if not self.native_forward:
            if outputs is not None:
                raise ValueError("outputs= needs the native forward (native_forward)")
            return self._ensemble.forward_unclamped(x, members, workspace)
        x = x.float()
        if x.shape[0] > 1 and x.stride(0) == 0:
            x = x[0].contiguous().unsqueeze(0).expand(x.shape[0], -1, -1)
        else:
            x = x.contiguous()
        return self.kernel_forward_padded(x, members, outputs)

    def kernel_forward_padded(
        self, h: torch.Tensor, members: torch.Tensor | None = None,
        outputs: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The native forward from a first-layer input as :meth:`gather_input` makes it: h (B', N,
        in) fp32, contiguous per member -> mean, raw log-variance (B', N, out) fp32."""
        weights, biases = self._weights, self._biases
        if members is not None:
            weights, biases = [w[members] for w in weights], [b[members] for b in biases]
        return kernels.fp32_forward(h, weights, biases, self._widths, self._activation, self.out_size, out=outputs)

    def gather_input(self, raw: kernels.InputBlocks, mean: torch.Tensor, std: torch.Tensor,
                     assignment: torch.Tensor) -> torch.Tensor:
        """A dealt model step's normalized, dealt input: (P, in) fp32 from the raw input or its column
        blocks (:func:`mbexplore.models.kernels.gather_model_input_fp32`)."""
        return kernels.gather_model_input_fp32(raw, mean, std, assignment)

    @property
    def kernel_logvar_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self._min_logvar32, self._max_logvar32

    def clamp_logvar(self, raw_logvar: torch.Tensor) -> torch.Tensor:
        """The soft clamp of :meth:`GaussianEnsemble.clamp_logvar`, by the native fp32 pass."""
        if not self.native_forward:
            return soft_clamp_logvar(raw_logvar, self._min_logvar32, self._max_logvar32)
        return kernels.soft_clamp(raw_logvar.float(), self._min_logvar32, self._max_logvar32)
