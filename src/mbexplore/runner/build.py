"""Building a run's parts from a validated config: model, trainer, planner, agents.

Kept apart from the loop so that the analysis tools (checkpoint evaluation,
uncertainty) and the benchmarks build exactly the parts training used.
"""

from __future__ import annotations

import platform
import warnings

import numpy as np
import torch

from mbexplore.config import ExperimentConfig, MbexploreWarning
from mbexplore.models import DynamicsModel, EnsembleTrainer, GaussianEnsemble
from mbexplore.planning import CEMOptimizer, ICEMOptimizer, MPCAgent, TrajectorySampler
from mbexplore.planning.trajectory_sampling import StepObjective
from mbexplore.tasks import Task
from mbexplore.tasks.base import RewardFn


PLANNING_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


class SlowPrecisionWarning(MbexploreWarning):
    """Reduced-precision planning asked for on a CPU without native matmuls of that dtype."""


def cpu_has_native_matmul(precision: str) -> bool | None:
    """Whether oneDNN runs ``precision`` ("bf16" / "fp16") matmuls natively on this x86 CPU
    (bf16: AVX512-BF16 or AMX; fp16: AVX512-FP16 or AMX-FP16); None where unknown
    (another architecture, or a torch without the check).

    Without them torch emulates the dtype: measured on a 2-core AVX2 AMD EPYC, a
    bf16 bmm of 10 x 700 x 224 by 224 x 224 took 226 ms against 4.4 ms in fp32.
    """
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    check = {"bf16": "_is_mkldnn_bf16_supported", "fp16": "_is_mkldnn_fp16_supported"}.get(precision)
    try:
        return bool(getattr(torch.ops.mkldnn, check)())
    except (AttributeError, RuntimeError, TypeError):
        return None


_PRECISIONS_WARNED_ABOUT: set[str] = set()


def warn_if_precision_is_slow(precision: str, device: torch.device) -> None:
    """A :class:`SlowPrecisionWarning` when ``planner.precision`` would be emulated on this CPU
    (once per process and precision: a run builds several planners)."""
    if precision in _PRECISIONS_WARNED_ABOUT or precision == "fp32":
        return
    if device.type == "cuda" and precision == "bf16" and not torch.cuda.is_bf16_supported(including_emulation=False):
        _PRECISIONS_WARNED_ABOUT.add(precision)
        warnings.warn(SlowPrecisionWarning(
            f"planner.precision=bf16 on this GPU ({torch.cuda.get_device_name(device)}) has no native bf16 matmul "
            "(it needs compute capability 8.0 or newer); use planner.precision=fp16 or fp32 here"), stacklevel=3)
        return
    if device.type != "cpu":
        return
    if cpu_has_native_matmul(precision) is False:
        _PRECISIONS_WARNED_ABOUT.add(precision)
        warnings.warn(SlowPrecisionWarning(
            f"planner.precision={precision} on this CPU is emulated (no native {precision} matmul: "
            f"{'AVX512-BF16 or AMX' if precision == 'bf16' else 'AVX512-FP16 or AMX-FP16'}) and plans tens of "
            "times slower than fp32; use planner.precision=fp32 here"), stacklevel=3)


def resolve_device(name: str) -> torch.device:
    """``auto`` is CUDA when available, else the CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device '{name}' requested but torch sees no CUDA device (allowed here: auto, cpu)")
    device = torch.device(name)
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        count = torch.cuda.device_count()
        raise RuntimeError(f"device '{name}' requested but torch sees {count} CUDA device{'s' * (count != 1)} "
                           f"(allowed here: auto, cpu, cuda, {', '.join(f'cuda:{i}' for i in range(count))})")
    return device


def seeded_generator(seed_sequence: np.random.SeedSequence, device: torch.device) -> torch.Generator:
    generator = torch.Generator(device=device)
    generator.manual_seed(int(seed_sequence.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
    return generator


def build_model(config: ExperimentConfig, task: Task, device: torch.device, generator: torch.Generator) -> DynamicsModel:
    """The probabilistic ensemble of SPEC, its weights drawn from ``generator`` (on the CPU)."""
    d = config.dynamics
    ensemble = GaussianEnsemble(
        in_size=task.model_input_obs_dim + task.action_dim,
        out_size=task.obs_dim,
        ensemble_size=d.ensemble_size,
        hidden_size=d.hidden_size,
        num_hidden_layers=d.num_hidden_layers,
        activation=d.activation,
        learn_logvar_bounds=d.learn_logvar_bounds,
        min_logvar=d.min_logvar,
        max_logvar=d.max_logvar,
        generator=generator,
    )
    model = DynamicsModel(
        ensemble,
        obs_dim=task.obs_dim,
        action_dim=task.action_dim,
        obs_to_model_input=task.obs_to_model_input,
        no_delta_dims=task.no_delta_dims,
        num_elites=d.num_elites,
        propagation=d.propagation,
    )
    return model.to(device)


def build_model_trainer(config: ExperimentConfig, model: DynamicsModel) -> EnsembleTrainer:
    t = config.model_training
    return EnsembleTrainer(
        model,
        lr=t.lr,
        weight_decay=t.weight_decay,
        batch_size=t.batch_size,
        num_epochs=t.num_epochs,
        patience=t.patience,
        validation_ratio=t.validation_ratio,
        bootstrap=t.bootstrap,
        improvement_threshold=t.improvement_threshold,
    )


def build_mpc_agent(
    config: ExperimentConfig,
    task: Task,
    model: DynamicsModel,
    action_low: np.ndarray,
    action_high: np.ndarray,
    generator: torch.Generator,
    reward_fn: RewardFn | None = None,
    step_objective: StepObjective | None = None,
) -> MPCAgent:
    """MPC with CEM over trajectory-sampled returns; ``reward_fn`` defaults to the task's."""
    p = config.planner
    device = model.delta_mask.device
    warn_if_precision_is_slow(p.precision, device)
    model.set_planning_dtype(PLANNING_DTYPES[p.precision], p.kernel)
    sampler = TrajectorySampler(
        model,
        reward_fn or task.reward_fn,
        task.termination_fn,
        num_particles=p.num_particles,
        generator=generator,
        step_objective=step_objective,
    )
    bounds = dict(
        lower_bound=torch.as_tensor(action_low, dtype=torch.float32, device=device),
        upper_bound=torch.as_tensor(action_high, dtype=torch.float32, device=device),
    )
    common = dict(num_iterations=p.num_iterations, population_size=p.population_size, elite_ratio=p.elite_ratio,
                  alpha=p.alpha, return_mean_elites=p.return_mean_elites, **bounds)
    if p.optimizer == "icem":
        optimizer: CEMOptimizer = ICEMOptimizer(
            **common, noise_beta=p.noise_beta, population_decay=p.population_decay,
            keep_elite_fraction=p.keep_elite_fraction,
        )
    else:
        optimizer = CEMOptimizer(**common, clipped_normal=p.clipped_normal)
    return MPCAgent(optimizer, sampler, horizon=p.horizon, device=device)
