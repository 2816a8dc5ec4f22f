"""The same components on CUDA (skipped where torch sees no GPU)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from mbexplore.config import load_config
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
