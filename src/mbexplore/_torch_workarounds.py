"""Work-arounds for bugs in the PyTorch builds mbexplore runs on, applied when it is imported.

**oneMKL VML's first-call race** (pytorch/pytorch#188792, open; a fix like this one is proposed
in pytorch/pytorch#188791). ATen runs contiguous fp32 / fp64 unary ops on more than 2,048
values (``exp``, ``log``, ``sin``, ``cos``, ``sqrt``, ...) on its intra-op threads through
oneMKL's VML, which picks each function's kernel lazily, on its first call. When that first
call runs on two threads at once, one of them can run a low-accuracy kernel on its whole share
of that one call. Measured here (torch 2.13.0, 2-core Xeon): in 3 of 60 fresh processes the
first ``torch.exp`` of a (700, 6) tensor came back 9e-5 relative off (about 750 ulp) on the
worker thread's half; ``log``, ``sin``, ``cos`` and ``sqrt`` showed it too. In planning that
made a seed's first planned step differ from run to run (``DynamicsModel.step``'s torch branch
takes ``exp`` of the log-variance) and a kernel test fail about once in ten runs. One call per
function and dtype on a single value, on the importing thread before anything runs in
parallel, settles each dispatch; it costs well under a millisecond.
"""

from __future__ import annotations

import torch

VML_FUNCTIONS = (
    "abs", "acos", "asin", "atan", "ceil", "cos", "cosh", "erf", "erfc", "erfinv", "exp", "expm1", "floor",
    "lgamma", "log", "log10", "log1p", "log2", "sin", "sinh", "sqrt", "tan", "tanh", "trunc",
)
"""torch functions whose CPU kernels may call oneMKL's VML (aten/src/ATen/cpu/vml.h); those that
do not are harmless to call."""


def warm_up_vml_dispatch() -> None:
    """Call each of :data:`VML_FUNCTIONS` once on one fp32 and one fp64 value, serially."""
    with torch.inference_mode():
        for dtype in (torch.float32, torch.float64):
            value = torch.full((1,), 0.5, dtype=dtype)
            for name in VML_FUNCTIONS:
                getattr(torch, name)(value)


warm_up_vml_dispatch()
