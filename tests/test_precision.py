"""Reduced-precision planning (bf16, fp16): close to fp32 on a trained model, and still solves cart-pole."""

from __future__ import annotations

import copy
import csv

import numpy as np
import pytest
import torch

from mbexplore.config import load_config
from mbexplore.runner.build import build_mpc_agent
from mbexplore.runner.loop import TrainingRun
from mbexplore.runner.run_dir import RunDirectory

# With the same random draws, bf16 rollouts pick (nearly) the same elites, so the
# first planned action stays within this distance of the fp32 one (actions in [-1, 1]).
FIRST_ACTION_TOLERANCE = 0.15


@pytest.fixture(scope="module")
def trained_cartpole(tmp_path_factory):
    config = load_config("cartpole", preset="tiny", overrides=["train.num_steps=400", "device=cpu"])
    directory = RunDirectory(tmp_path_factory.mktemp("run"))
    run = TrainingRun(config, directory)
    run.run(progress=False)
    return config, run


@pytest.mark.slow
def test_reduced_precision_first_action_is_close_to_fp32(trained_cartpole):
    """bf16 and fp16 against fp32 from the same states and draws. fp16 has 3 more
    mantissa bits than bf16 but 3 fewer exponent bits: a hidden activation or
    log-variance out of its range would show up as a far-off (or NaN) action."""
    config, run = trained_cartpole
    config = config.model_copy(update={"planner": config.planner.model_copy(update={"population_size": 200})})
    states = np.random.default_rng(0).uniform(-0.05, 0.05, size=(10, 4)).astype(np.float32)
    gaps = {"bf16": [], "fp16": []}
    for state in states:
        actions = {}
        for precision in ("fp32", *gaps):
            cfg = config.model_copy(update={"planner": config.planner.model_copy(update={"precision": precision})})
            model = copy.deepcopy(run.model)
            agent = build_mpc_agent(cfg, run.task, model, np.array([-1.0]), np.array([1.0]),
                                    torch.Generator().manual_seed(11))
            actions[precision] = agent.act(state)[0]
        for reduced, gap in gaps.items():
            assert np.isfinite(actions[reduced]), (reduced, actions)
            gap.append(abs(actions["fp32"] - actions[reduced]))
    for reduced, gap in gaps.items():
        assert np.median(gap) < FIRST_ACTION_TOLERANCE / 3, (reduced, gap)
        assert max(gap) < FIRST_ACTION_TOLERANCE, (reduced, gap)


@pytest.mark.slow
def test_bf16_cartpole_run_solves_the_task(cli, tmp_path):
    out = tmp_path / "run"
    # 800 steps, not the tiny preset's 600: bf16 rounding sends the run down
    # another trajectory than fp32's, and on seed 0 its first 200-return
    # episode has ended at step 537 to 641, by the CPU, the thread count and
    # planner.kernel (AMX layer: 548; fp32: within 600, tests/test_learning.py).
    result = cli("train", "cartpole", "--preset", "tiny", "--quiet", "device=cpu", "planner.precision=bf16",
                 "--steps", "800", "--out", str(out))
    assert result.returncode == 0, result.stderr
    with open(out / "results.csv") as f:
        returns = [float(r["episode_reward"]) for r in csv.DictReader(f) if int(r["env_step"]) > 200]
    assert max(returns) == 200.0, returns


def test_bf16_planning_copy_is_rebuilt_when_the_model_is_moved_or_cast():
    """The reduced-precision copy is no submodule: `.to(...)` rebuilds it from the weights the
    model holds then (on a GPU this is what moves it along; see test_cuda)."""
    from mbexplore.runner.build import build_model
    from mbexplore.tasks import get_task

    config = load_config("cartpole", preset="tiny")
    model = build_model(config, get_task("cartpole", 200), torch.device("cpu"), torch.Generator().manual_seed(0))
    model.set_planning_dtype(torch.bfloat16)
    before = model._planning_ensemble
    with torch.no_grad():
        model.ensemble.head.bias.add_(1.0)  # a change the copy has not seen
    model.to("cpu")
    after = model._planning_ensemble
    assert after is not before and after.weights[-1].device.type == "cpu"
    bias_row = model.ensemble.head.weight.shape[1]  # the head's bias rides in the row after its inputs
    torch.testing.assert_close(after.weights[-1][:, bias_row].float(), model.ensemble.head.bias[:, 0].bfloat16().float())


@pytest.mark.parametrize("through_parent", [False, True])
def test_bf16_planning_copy_follows_a_load_state_dict(through_parent):
    """Loading weights rebuilds the copy, also when the load is a parent module's (torch then
    calls no load_state_dict of the model itself, only its post hooks)."""
    from mbexplore.runner.build import build_model
    from mbexplore.tasks import get_task

    config = load_config("cartpole", preset="tiny")
    task = get_task("cartpole", 200)
    source = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(1))
    target = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
    target.set_planning_dtype(torch.bfloat16)
    if through_parent:
        torch.nn.ModuleDict({"dynamics": target}).load_state_dict({"dynamics." + k: v for k, v in source.state_dict().items()})
    else:
        target.load_state_dict(source.state_dict())
    x = torch.randn(source.ensemble_size, 7, source.ensemble.in_size, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        expected, _ = source.ensemble(x)
        planned, _ = target._planning_ensemble(x)
    error = (planned.float() - expected).abs().max()
    assert error < 0.02 * expected.abs().max(), (error, expected.abs().max())  # bf16 rounding, not other weights


@pytest.mark.parametrize(("native", "precision", "warned"), [
    (False, "bf16", True), (True, "bf16", False), (None, "bf16", False), (False, "fp32", False), (False, "fp16", True),
])
def test_reduced_precision_on_a_cpu_that_emulates_it_is_warned_about(monkeypatch, native, precision, warned):
    """bf16 / fp16 planning on a CPU without native matmuls of that dtype (e.g. an AVX2-only
    CPU) is tens of times slower than fp32: building the planner says so."""
    import warnings

    from mbexplore.runner import build
    from mbexplore.tasks import get_task

    monkeypatch.setattr(build, "cpu_has_native_matmul", lambda p: native)
    monkeypatch.setattr(build, "_PRECISIONS_WARNED_ABOUT", set())
    config = load_config("cartpole", preset="tiny", overrides=[f"planner.precision={precision}"])
    task = get_task("cartpole", 200)
    model = build.build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2):  # a run builds several planners: said once
            build_mpc_agent(config, task, model, -np.ones(1), np.ones(1), torch.Generator().manual_seed(0))
    messages = [str(w.message) for w in caught if issubclass(w.category, build.SlowPrecisionWarning)]
    assert messages == ([f"planner.precision={precision} on this CPU is emulated (no native {precision} matmul: "
                         f"{'AVX512-BF16 or AMX' if precision == 'bf16' else 'AVX512-FP16 or AMX-FP16'}) and plans "
                         "tens of times slower than fp32; use planner.precision=fp32 here"] if warned else [])


@pytest.mark.parametrize(("native", "warned"), [(False, True), (True, False)])
def test_bf16_on_a_gpu_without_native_bf16_is_warned_about(monkeypatch, native, warned):
    """A GPU before compute capability 8.0 (V100, T4) has no bf16 matmul: said once, fp16 suggested."""
    import warnings

    from mbexplore.runner import build

    monkeypatch.setattr(build, "_PRECISIONS_WARNED_ABOUT", set())
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: native)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla V100-SXM2-16GB")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2):
            build.warn_if_precision_is_slow("bf16", torch.device("cuda"))
        build.warn_if_precision_is_slow("fp16", torch.device("cuda"))  # fp16: tensor cores since Volta
    messages = [str(w.message) for w in caught if issubclass(w.category, build.SlowPrecisionWarning)]
    assert messages == (["planner.precision=bf16 on this GPU (Tesla V100-SXM2-16GB) has no native bf16 matmul (it "
                         "needs compute capability 8.0 or newer); use planner.precision=fp16 or fp32 here"]
                        if warned else [])


def test_the_cli_prints_the_precision_warning_as_one_line(monkeypatch, tmp_path, capsys):
    from mbexplore.cli import main
    from mbexplore.runner import build

    monkeypatch.setattr(build, "cpu_has_native_matmul", lambda p: False)
    monkeypatch.setattr(build, "_PRECISIONS_WARNED_ABOUT", set())
    assert main(["train", "cartpole", "--preset", "tiny", "--steps", "60", "--quiet", "--out", str(tmp_path / "run"),
                 "planner.precision=bf16", "device=cpu", "train.initial_exploration_steps=20"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mbexplore: warning: planner.precision=bf16 on this CPU is emulated"), lines
