"""The same components on CUDA (skipped where torch sees no GPU)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from mbexplore.config import load_config
from mbexplore.planning.cem import truncated_standard_normal
from mbexplore.runner.build import build_model, build_mpc_agent, resolve_device
from mbexplore.tasks import get_task

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def test_auto_device_is_cuda_exactly_when_available():
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA device"):
            resolve_device("cuda")


def test_a_cuda_index_past_the_gpus_is_refused_naming_them(monkeypatch):
    # As on a machine with two GPUs (checked before torch would fail deep inside a run).
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(RuntimeError, match=r"torch sees 2 CUDA devices \(allowed here: auto, cpu, cuda, cuda:0, cuda:1\)"):
        resolve_device("cuda:7")


@cuda
def test_planning_on_cuda_matches_cpu_shapes_and_bounds():
    config = load_config("cartpole", preset="tiny")
    task = get_task("cartpole", 200)
    device = torch.device("cuda")
    model = build_model(config, task, device, torch.Generator().manual_seed(0))
    generator = torch.Generator(device=device).manual_seed(0)
    agent = build_mpc_agent(config, task, model, np.array([-1.0]), np.array([1.0]), generator)
    action = agent.act(np.zeros(4, dtype=np.float32))
    assert action.shape == (1,) and -1 <= action[0] <= 1
    cpu_model = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
    x = torch.randn(5, 64, 5)
    with torch.no_grad():
        torch.testing.assert_close(model.ensemble(x.to(device))[0].cpu(), cpu_model.ensemble(x)[0], atol=1e-4, rtol=1e-4)


@cuda
def test_bf16_planning_copy_follows_the_model_to_the_gpu():
    """A model set to bf16 planning on the CPU and then moved plans on the GPU with its weights."""
    from mbexplore.models.dynamics import DynamicsModel

    config = load_config("cartpole", preset="tiny")
    task = get_task("cartpole", 200)
    model = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert isinstance(model, DynamicsModel)
    model.set_planning_dtype(torch.bfloat16)
    model.to("cuda")
    obs, action = torch.zeros(8, 4, device="cuda"), torch.zeros(8, 1, device="cuda")
    with torch.inference_mode():
        mean, _ = model.predict_all_members(obs, action, planning=True)
        exact, _ = model.predict_all_members(obs, action)
    assert mean.device.type == "cuda"
    torch.testing.assert_close(mean, exact, atol=0.05, rtol=0.05)


@cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_tiny_cartpole_run_on_cuda(cli, tmp_path, precision):
    out = tmp_path / "run"
    result = cli("train", "cartpole", "--preset", "tiny", "--device", "cuda", "--quiet", "--steps", "300",
                 f"planner.precision={precision}", "--out", str(out))
    assert result.returncode == 0, result.stderr
    with open(out / "results.csv") as f:
        assert len(list(csv.DictReader(f))) > 0


@cuda
@pytest.mark.parametrize("optimizer", ["cem", "icem"])
@pytest.mark.parametrize("agent", ["pets", "explore-random"])
def test_a_planned_step_on_cuda_synchronizes_only_for_its_action(optimizer, agent):
    """No host-device synchronization inside the planning loop: with torch's sync debug mode set to
    raise, planning a step (CEM or iCEM, with or without the disagreement) runs through; only the
    action's copy to the host, after it, synchronizes."""
    from mbexplore.exploration import ExplorationObjective

    config = load_config("cartpole", agent, preset="tiny", overrides=[f"planner.optimizer={optimizer}"])
    task = get_task("cartpole", 200)
    device = torch.device("cuda")
    model = build_model(config, task, device, torch.Generator().manual_seed(0))
    objective = ExplorationObjective(epsilon=0.5) if agent != "pets" else None
    agent_ = build_mpc_agent(config, task, model, np.array([-1.0]), np.array([1.0]),
                             torch.Generator(device=device).manual_seed(0), step_objective=objective)
    obs = torch.zeros(4, device=device)
    agent_.plan_actions(obs.cpu().numpy())  # warm-up: cuBLAS / cuFFT plans, the workspace
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        plan = agent_.optimizer.optimize(lambda population: agent_.sampler.evaluate(obs, population), agent_.plan,
                                         agent_.sampler.generator)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert plan.shape == (15, 1) and torch.isfinite(plan).all()


# Operators that read a tensor's values on the host: on a GPU each waits for the device.
HOST_READ_OPS = {"_local_scalar_dense", "item", "is_nonzero", "nonzero", "nonzero_static", "masked_select",
                 "unique_dim", "_unique2", "unique_consecutive", "equal"}
# Python-level calls that read tensor data on the host, or build a tensor from host data.
HOST_CALLS = {"item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__", "tensor", "as_tensor"}


class _HostReads(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops: dict[str, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func._schema.name.split("::")[-1]
        if name in ("index", "index_put", "index_put_") and any(
                isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else ())):
            name = "boolean mask index"  # its nonzero runs inside the operator, not through the dispatcher
        if name in HOST_READ_OPS or name == "boolean mask index":
            self.ops[name] = self.ops.get(name, 0) + 1
        return func(*args, **(kwargs or {}))


class _HostCalls(TorchFunctionMode):
    def __init__(self):
        super().__init__()
        self.calls: dict[str, int] = {}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in HOST_CALLS:
            self.calls[name] = self.calls.get(name, 0) + 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("optimizer", ["cem", "icem"])
@pytest.mark.parametrize("agent", ["pets", "explore-random"])
def test_a_planned_step_reads_nothing_back_to_the_host_on_the_cpu(monkeypatch, optimizer, agent):
    """The CUDA test above, as far as a CPU can check it (it has never had a GPU to run on): every
    operator of a planned step is recorded, and none reads a tensor's values on the host (``.item()``,
    ``bool(t)``, ``nonzero``, boolean masks, ...) or builds a tensor from host data; on a GPU each would
    be a synchronization or a copy. CEM draws as it does on a GPU (inverse CDF): on the CPU it keeps
    torch's ``trunc_normal_``, whose checks read scalars back, free on a CPU."""
    from mbexplore.exploration import ExplorationObjective

    def as_on_a_gpu(tensor, mean, std, a, b, generator):
        return tensor.copy_(truncated_standard_normal(tuple(tensor.shape), generator, tensor.device, tensor.dtype))

    config = load_config("cartpole", agent, preset="tiny", overrides=[f"planner.optimizer={optimizer}", "device=cpu"])
    task = get_task("cartpole", 200)
    model = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
    objective = ExplorationObjective(epsilon=0.5) if agent != "pets" else None
    agent_ = build_mpc_agent(config, task, model, np.array([-1.0]), np.array([1.0]),
                             torch.Generator().manual_seed(0), step_objective=objective)
    monkeypatch.setattr(torch.nn.init, "trunc_normal_", as_on_a_gpu)  # after the weights' own initialization
    obs = torch.zeros(4)
    agent_.plan_actions(obs.numpy())  # warm-up: the workspace, the warm-start plan
    reads, calls = _HostReads(), _HostCalls()
    with torch.inference_mode(), calls, reads:
        plan = agent_.optimizer.optimize(lambda population: agent_.sampler.evaluate(obs, population), agent_.plan,
                                         agent_.sampler.generator)
    assert plan.shape == (15, 1) and torch.isfinite(plan).all()
    assert reads.ops == {} and calls.calls == {}


def test_the_host_read_probe_sees_what_it_looks_for():
    """The probe of the test above, on code that does read back: it must not be blind."""
    reads, calls = _HostReads(), _HostCalls()
    x = torch.arange(6.0)
    with torch.inference_mode(), calls, reads:
        x.sum().item()
        bool((x > 2).any())
        x[x > 2]
        x[x > 2] = 0.0
        torch.tensor([1.0])
    assert {"item", "is_nonzero", "boolean mask index"} <= set(reads.ops)
    assert {"item", "__bool__", "tensor"} <= set(calls.calls)
