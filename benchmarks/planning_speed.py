"""Planning and training speed of mbexplore, and how close the ensemble forward gets to the machine's matmul peak.

    .venv/bin/python benchmarks/planning_speed.py                      # the full measurement
    .venv/bin/python benchmarks/planning_speed.py --record --json out.json
    .venv/bin/python benchmarks/planning_speed.py --steps 2 --warmup 1 --skip-100k --flop-reps 2 \\
        --override planner.population_size=20          # a smoke run

In one process, for each task whose preset exists (cart-pole always;
halfcheetah when that task is registered and its environment can be built),
with random model weights and an input normalizer fitted on transitions of
random actions in the real environment:

1. planning time per environment step: the median over ``--steps`` calls of
   ``MPCAgent.act`` after ``--warmup`` untimed ones, for PETS and for the
   exploration agent (the same MPC agent, its trajectory sampler scoring
   ``(1 - eps) r + eps phi(disagreement)`` with eps = ``--epsilon``, so the
   all-member forward of eq. 3.1 runs at every model step), each in
   ``planner.precision`` fp32 and bf16. Everything is built from the preset
   with ``load_config`` and ``runner.build``, as a training run builds it.
   After the timed steps, each planner's model evaluations per step are
   counted in one more act() and set against this machine's floor for them
   (:func:`planning_floor`);
2. model training time per epoch at the preset's batch size, on a 10k and a
   100k transition buffer of random data (one ``EnsembleTrainer.fit`` with
   ``num_epochs=1``, after one untimed fit on 1k transitions; the fit's whole
   wall time is reported, input statistics, bootstrap and scoring included);
3. achieved FLOP/s of the planner's forward (``DynamicsModel._plan_forward`` /
   ``predict_all_members``; in bf16 the ``FoldedBiasEnsemble`` copy, its padding
   not counted as FLOPs) under ``torch.inference_mode`` at the planner's shapes, against ``torch.mm`` (and
   ``torch.bmm``) of the same dtype and the same rows x hidden x hidden size,
   measured right after on the same machine: the share of the practical peak.
   FLOPs of one forward = 2 * rows * (in*h + (L-1)*h*h + h*2*out);
4. with ``--compile``: ``torch.compile`` of that forward, its compile time and
   its speed against eager (reported only; the library does not compile).

Prints markdown tables; ``--json`` writes the raw numbers, ``--record``
appends the tables to benchmarks/RESULTS.md with the command, the date and
the machine.
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

import benchlib
from mbexplore.config import ConfigError, ExperimentConfig, load_config, task_presets
from mbexplore.exploration import ExplorationObjective
from mbexplore.models.ensemble import _INPLACE, _aligned
from mbexplore.runner.allocator import keep_freed_memory
from mbexplore.runner.build import (
    PLANNING_DTYPES,
    build_model,
    build_model_trainer,
    build_mpc_agent,
    resolve_device,
    seeded_generator,
)
from mbexplore.tasks import TASKS, Task, get_task

AGENTS = {"pets": "pets", "explore": "explore-random"}
"""Benchmark agent name -> config agent. Both explore-* agents plan with the same
objective; they differ only in how D_unc is collected, which is not planning."""

MIN_STEPS, MIN_WARMUP, MIN_FLOP_REPS = 20, 3, 10


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="cartpole,halfcheetah",
                   help="comma-separated tasks; absent tasks are skipped (default cartpole,halfcheetah)")
    p.add_argument("--preset", default="thesis", help="task preset (default thesis)")
    p.add_argument("--agents", default="pets,explore", help="pets and/or explore (default both)")
    p.add_argument("--precisions", default="fp32,bf16", help="planner.precision values (default fp32,bf16)")
    p.add_argument("--steps", type=int, default=MIN_STEPS, help=f"timed act() calls per case (default {MIN_STEPS})")
    p.add_argument("--warmup", type=int, default=MIN_WARMUP, help=f"untimed act() calls first (default {MIN_WARMUP})")
    p.add_argument("--rounds", type=int, default=1,
                   help="split the timed calls into this many rounds, cycling through the cases, so "
                        "slow drifts in machine load hit every case alike (default 1)")
    p.add_argument("--epsilon", type=float, default=0.5, help="exploration weight of the explore agent (default 0.5)")
    p.add_argument("--skip-planning", action="store_true")
    p.add_argument("--skip-train", action="store_true", help="skip the training-epoch measurement")
    p.add_argument("--skip-100k", action="store_true", help="train-epoch timing on the 10k buffer only")
    p.add_argument("--skip-flops", action="store_true")
    p.add_argument("--flop-reps", type=int, default=20, help="timed forwards / matmuls per FLOP case (default 20)")
    p.add_argument("--compile", action="store_true", help="also time torch.compile of the planning forward")
    p.add_argument("--default-malloc", action="store_true",
                   help="leave glibc malloc's thresholds as they are (mbexplore train raises them)")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's own)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every case, e.g. planner.population_size=100 (repeatable)")
    benchlib.add_record_args(p)
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- set-up


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def random_transitions(task: Task, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions of uniform random actions in the task's real environment."""
    env = task.make_env()
    rng = np.random.default_rng(seed)
    low = np.asarray(env.action_space.low, dtype=np.float32)
    high = np.asarray(env.action_space.high, dtype=np.float32)
    obs_l, act_l, next_l = [], [], []
    obs, _ = env.reset(seed=seed)
    while len(obs_l) < n:
        action = rng.uniform(low, high).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(action)
        obs_l.append(np.asarray(obs, dtype=np.float32))
        act_l.append(action)
        next_l.append(np.asarray(next_obs, dtype=np.float32))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return {"obs": np.stack(obs_l), "action": np.stack(act_l), "next_obs": np.stack(next_l), "low": low, "high": high}


def fit_normalizer(model, data: dict[str, np.ndarray], device: torch.device) -> None:
    """Input statistics (and target scale) from real transitions, as a training would set them."""
    obs = torch.as_tensor(data["obs"], device=device)
    action = torch.as_tensor(data["action"], device=device)
    next_obs = torch.as_tensor(data["next_obs"], device=device)
    model.normalizer.fit(model.raw_input(obs, action))
    scale = model.target(obs, next_obs).std(dim=0, unbiased=False)
    model.target_scale.copy_(torch.where(scale > 1e-12, scale, torch.ones_like(scale)))
    model.weights_changed()


def case_config(task_name: str, agent: str, precision: str, args, extra: tuple[str, ...] = ()) -> ExperimentConfig:
    overrides = [f"planner.precision={precision}", f"device={args.device}", f"seed={args.seed}", *args.override, *extra]
    return load_config(task_name, AGENTS[agent], preset=args.preset, overrides=overrides)


def evals_per_step(cfg: ExperimentConfig, agent: str) -> int | None:
    """Model evaluations (one member on one particle for one model step) per act(), plain CEM only."""
    p = cfg.planner
    if p.optimizer != "cem":
        return None  # iCEM's population shrinks per iteration
    per_member = p.population_size * p.num_particles * p.horizon * p.num_iterations
    return per_member * (cfg.dynamics.ensemble_size if agent == "explore" else 1)


@dataclass
class PlanningCase:
    """One MPC agent, built as a training run builds it, ready to act."""

    task_name: str
    agent: str
    precision: str
    cfg: ExperimentConfig
    device: torch.device
    mpc: object
    observations: np.ndarray
    times: list[float] = field(default_factory=list)
    calls: int = 0

    @property
    def label(self) -> str:
        return f"{self.task_name}/{self.agent}/{self.precision}"

    def act(self, n: int, record: bool = True) -> list[float]:
        """``n`` act() calls on successive real observations; returns (and keeps) their times."""
        out = []
        for _ in range(n):
            obs = self.observations[self.calls % len(self.observations)]
            self.calls += 1
            start = time.perf_counter()
            self.mpc.act(obs)  # ends with .cpu(): a synchronization on CUDA
            out.append(time.perf_counter() - start)
        if record:
            self.times.extend(out)
        return out


def build_planning_case(task: Task, agent: str, precision: str, data: dict, args) -> PlanningCase:
    cfg = case_config(task.name, agent, precision, args)
    device = resolve_device(cfg.device)
    streams = np.random.SeedSequence(cfg.seed).spawn(2)
    model = build_model(cfg, task, device, seeded_generator(streams[0], torch.device("cpu")))
    model.normalize_disagreement = cfg.exploration.normalize_variance
    fit_normalizer(model, data, device)
    objective = None
    if agent == "explore":
        ex = cfg.exploration
        objective = ExplorationObjective(ex.uncertainty_map, ex.reward_map, epsilon=args.epsilon)
        assert objective.needs_disagreement, "epsilon must be > 0 for the fused disagreement path"
    mpc = build_mpc_agent(
        cfg, task, model, data["low"], data["high"], seeded_generator(streams[1], device), step_objective=objective
    )
    return PlanningCase(task.name, agent, precision, cfg, device, mpc, data["obs"])


def count_model_evaluations(case: PlanningCase) -> int:
    """Model evaluations (one member on one row, padding rows included) of one ``act()``,
    counted at the planning ensemble's forward as the planner calls it.

    Exact for every optimizer (iCEM's shrinking population too) and every path:
    PETS's dealt particles, the first model step's one row per candidate for all
    members (``DynamicsModel.step``'s ``repeats``), the exploration planner's
    all-member forwards. The act() it makes is not timed and advances the planner
    like any other.
    """
    ensemble = case.mpc.sampler.model._planning_ensemble
    # Every forward of torch's layers goes through forward_unclamped(); every native forward (AMX
    # bf16, AVX-512 fp32) through kernel_forward_padded() (the native dealt step calls it directly). The
    # instance attribute shadows the method for this one call.
    name = "kernel_forward_padded" if getattr(ensemble, "native_forward", False) else "forward_unclamped"
    inner = getattr(ensemble, name)
    count = 0

    def counting(x, *args, **kwargs):
        nonlocal count
        count += x.shape[0] * x.shape[1]
        return inner(x, *args, **kwargs)

    setattr(ensemble, name, counting)
    try:
        case.act(1, record=False)
    finally:
        delattr(ensemble, name)
    return count


def planning_floor(case: PlanningCase, evaluations: int, reps: int = 50) -> dict:
    """The fastest any planner computing the same ``evaluations`` could run on this machine.

    Each evaluation's matmul FLOPs (2 * (in*h + (L-1)*h*h + h*2*out)) at the best rate
    of a plain ``torch.mm`` of the planning dtype, (rows x h) times (h x h) for rows =
    population x particles, 4,096 and 16,384 (small row counts run far below the
    peak), plus its ``L * h`` activations at the in-place activation's best rate on
    buffers of those sizes, all timed now (the fastest of ``reps`` repetitions each). Sampling, rewards, the optimizer and
    the bias add are left out, so no planner of the same computation built on torch's
    kernels can be faster (a faster hand-written kernel could be); ``mbrl-lib / floor``
    bounds the ratio to mbrl-lib any such planner can reach.
    """
    model = case.mpc.sampler.model
    cfg = case.cfg
    d = cfg.dynamics
    in_size, out_size, h, layers = model.ensemble.in_size, model.ensemble.out_size, d.hidden_size, d.num_hidden_layers
    flops_per_evaluation = 2 * (in_size * h + (layers - 1) * h * h + h * 2 * out_size)
    dtype = PLANNING_DTYPES[case.precision]
    gen = torch.Generator().manual_seed(cfg.seed)
    w = torch.randn(h, h, generator=gen).to(device=case.device, dtype=dtype)
    activate = _INPLACE.get(type(model.ensemble.activation), model.ensemble.activation)
    mm_flops_per_s, activation_s_per_element = 0.0, math.inf
    for rows in sorted({cfg.planner.population_size * cfg.planner.num_particles, 4096, 16384}):
        a = torch.randn(rows, h, generator=gen).to(device=case.device, dtype=dtype)
        buffer = torch.randn(rows, h, generator=gen).to(device=case.device, dtype=dtype)
        with torch.inference_mode():
            # The fastest of the repetitions, not the median: a floor is what the
            # machine can do at best, so noise from other load cannot raise it.
            t_mm = min(time_call(lambda: torch.mm(a, w), reps, case.device))
            t_act = min(time_call(lambda: activate(buffer), reps, case.device))
        mm_flops_per_s = max(mm_flops_per_s, 2 * rows * h * h / t_mm)
        activation_s_per_element = min(activation_s_per_element, t_act / (rows * h))
    matmul_s = evaluations * flops_per_evaluation / mm_flops_per_s
    activation_s = evaluations * layers * h * activation_s_per_element
    return {"model_evaluations": evaluations, "flops_per_evaluation": flops_per_evaluation,
            "mm_flops_per_s": mm_flops_per_s, "activation_s_per_element": activation_s_per_element,
            "matmul_floor_s": matmul_s, "activation_floor_s": activation_s, "floor_s": matmul_s + activation_s}


def run_planning(cases: list[PlanningCase], steps: int, warmup: int, rounds: int) -> None:
    for case in cases:
        case.act(warmup, record=False)
    per_round = [steps // rounds + (1 if r < steps % rounds else 0) for r in range(rounds)]
    for n in per_round:
        for case in cases:
            case.act(n)


def planning_result(case: PlanningCase, floor: dict | None = None) -> dict:
    p = case.cfg.planner
    return {
        "task": case.task_name,
        "agent": case.agent,
        "config_agent": AGENTS[case.agent],
        "precision": case.precision,
        "optimizer": p.optimizer,
        "population": p.population_size,
        "particles": p.num_particles,
        "horizon": p.horizon,
        "iterations": p.num_iterations,
        "ensemble_size": case.cfg.dynamics.ensemble_size,
        "model_evals_per_step": evals_per_step(case.cfg, case.agent),
        "floor": floor,
        "step_times_s": case.times,
        **benchlib.summarize(case.times),
    }


# ----------------------------------------------------------------------------- training


def time_training(task: Task, buffer_size: int, args) -> dict:
    cfg = case_config(task.name, "pets", "fp32", args, extra=("model_training.num_epochs=1",))
    device = resolve_device(cfg.device)
    streams = np.random.SeedSequence(cfg.seed).spawn(2)
    model = build_model(cfg, task, device, seeded_generator(streams[0], torch.device("cpu")))
    trainer = build_model_trainer(cfg, model)
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    obs = torch.randn(buffer_size, task.obs_dim, generator=gen).to(device)
    action = (torch.rand(buffer_size, task.action_dim, generator=gen) * 2 - 1).to(device)
    next_obs = obs + 0.05 * torch.randn(buffer_size, task.obs_dim, generator=gen).to(device)
    warm = min(1000, buffer_size)
    trainer.fit(obs[:warm], action[:warm], next_obs[:warm], rng)  # untimed: first-call allocations
    sync(device)
    start = time.perf_counter()
    fit = trainer.fit(obs, action, next_obs, rng)
    sync(device)
    elapsed = time.perf_counter() - start
    bs = cfg.model_training.batch_size
    return {
        "task": task.name,
        "buffer": buffer_size,
        "batch_size": bs,
        "batches_per_epoch": math.ceil(buffer_size * (1 - cfg.model_training.validation_ratio) / bs),
        "seconds_per_epoch": elapsed,
        "fit_duration_s": fit.duration_s,
        "epochs": fit.epochs,
    }


# ----------------------------------------------------------------------------- FLOP/s


def time_call(fn, reps: int, device: torch.device, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    sync(device)
    out = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - start)
    return out


def ensemble_shapes(cfg: ExperimentConfig) -> dict[str, int]:
    """Rows per member of the planner's two ensemble forwards at this config."""
    n = cfg.planner.population_size * cfg.planner.num_particles
    members = cfg.dynamics.num_elites
    return {
        "pets": math.ceil(n / members),  # each particle dealt to one elite member
        "explore": n,  # every member on every particle (eq. 3.1)
    }


def flops_cases(task: Task, args) -> tuple[list[dict], list[dict], list[dict]]:
    cfg = case_config(task.name, "pets", "fp32", args)
    device = resolve_device(cfg.device)
    model = build_model(cfg, task, device, seeded_generator(np.random.SeedSequence(cfg.seed), torch.device("cpu")))
    d = cfg.dynamics
    in_size, out_size, h, layers = model.ensemble.in_size, model.ensemble.out_size, d.hidden_size, d.num_hidden_layers
    flops_per_row = 2 * (in_size * h + (layers - 1) * h * h + h * 2 * out_size)
    results, compiled, fused_layers = [], [], []
    gen = torch.Generator().manual_seed(args.seed)
    for precision in args.precisions.split(","):
        dtype = PLANNING_DTYPES[precision]
        ensemble = copy.deepcopy(model.ensemble).to(dtype).requires_grad_(False)
        model.set_planning_dtype(dtype)
        for shape, rows_per_member in ensemble_shapes(cfg).items():
            if shape == "explore" and "explore" not in args.agents.split(","):
                continue
            members = d.num_elites if shape == "pets" else d.ensemble_size
            rows = members * rows_per_member
            subset = None if members == d.ensemble_size else torch.arange(members, device=device)
            x = torch.randn(members, rows_per_member, in_size, generator=gen).to(device=device, dtype=dtype)
            # The forward as the planner calls it: PETS's grouped members on
            # inputs already normalized (DynamicsModel._plan_forward; the
            # normalization is part of the rollout step, outside it),
            # exploration's all-member forward in its cache-sized row chunks
            # (predict_all_members, normalization included); both with the
            # planning workspace and the log-variance clamp.
            if shape == "pets":
                xp = x.float()
                planning_forward = lambda: model._plan_forward(xp, subset)  # noqa: E731
            else:
                obs = torch.randn(rows_per_member, task.obs_dim, generator=gen).to(device)
                act = torch.randn(rows_per_member, task.action_dim, generator=gen).to(device)
                planning_forward = lambda: model.predict_all_members(obs, act, planning=True)  # noqa: E731
            a = torch.randn(rows, h, generator=gen).to(device=device, dtype=dtype)
            w = torch.randn(h, h, generator=gen).to(device=device, dtype=dtype)
            ab = a.view(members, rows_per_member, h)
            wb = torch.randn(members, h, h, generator=gen).to(device=device, dtype=dtype)
            # The activation alone on one hidden layer's output, as the forward
            # applies it (in place where it can): on CPUs with AMX, bf16 SiLU
            # over a layer costs about as much as that layer's matmul, which
            # bounds the forward's share of the matmul peak from above.
            act_buf = torch.randn(rows, h, generator=gen).to(device=device, dtype=dtype)
            activate = _INPLACE.get(type(model.ensemble.activation), model.ensemble.activation)
            with torch.inference_mode():
                t_ens = statistics.median(time_call(planning_forward, args.flop_reps, device))
                t_mm = statistics.median(time_call(lambda: torch.mm(a, w), args.flop_reps, device))
                t_bmm = statistics.median(time_call(lambda: torch.bmm(ab, wb), args.flop_reps, device))
                t_act = statistics.median(time_call(lambda: activate(act_buf), args.flop_reps, device))
            ens_flops, mm_flops = flops_per_row * rows, 2 * rows * h * h
            # Matmuls at the plain mm's rate plus one activation per hidden layer, nothing else.
            matmul_floor_s = ens_flops / (mm_flops / t_mm)
            results.append({
                "task": task.name, "shape": shape, "precision": precision, "members": members,
                "rows_per_member": rows_per_member, "rows": rows, "in": in_size, "hidden": h,
                "hidden_layers": layers, "out": out_size,
                "flops_per_forward": ens_flops, "ensemble_s": t_ens, "ensemble_flops_per_s": ens_flops / t_ens,
                "mm_s": t_mm, "mm_flops_per_s": mm_flops / t_mm, "bmm_s": t_bmm, "bmm_flops_per_s": mm_flops / t_bmm,
                "share_of_mm_peak": (ens_flops / t_ens) / (mm_flops / t_mm),
                "share_of_bmm_peak": (ens_flops / t_ens) / (mm_flops / t_bmm),
                "activation_s_per_layer": t_act, "activation_s_per_forward": t_act * layers,
                "share_bound_with_activation": matmul_floor_s / (matmul_floor_s + t_act * layers),
            })
            if device.type == "cpu" and shape == "explore":
                # At the row chunk the all-member forward runs in.
                chunk = min(rows_per_member, model.planning_chunk_rows())
                fused = fused_layer_case(task.name, precision, members, chunk, h, args.flop_reps, args.seed)
                if fused is not None:
                    fused_layers.append(fused)
            if args.compile and shape == "pets" and subset is None:
                compiled.append(compile_case(task.name, precision, ensemble, x, args.flop_reps, device, t_ens))
    return results, compiled, fused_layers


def fused_layer_case(task_name: str, precision: str, members: int, rows_per_member: int, hidden: int,
                     reps: int, seed: int) -> dict | None:
    """One hidden layer, CPU only, three ways: as the planner runs it, its matmul alone, and
    oneDNN's linear with SiLU fused as a post-op.

    The planner's layer: fp32 ``bmm``, bias added in place, SiLU in place
    (``GaussianEnsemble._inference_forward``); bf16 / fp16 the folded copy's ``bmm``
    on widths padded for the bias row and the ones column, SiLU in place, ones
    written back (``FoldedBiasEnsemble``). The fused op is PyTorch's private
    ``torch.ops.mkldnn._linear_pointwise`` (what inductor's CPU freezing passes
    emit), with weights prepacked for the row count; one call per member, since it
    has no batched form. None where it is missing.
    """
    lp = getattr(torch.ops.mkldnn, "_linear_pointwise", None)
    reorder = getattr(torch.ops.mkldnn, "_reorder_linear_weight", None)
    if lp is None or reorder is None or not torch.backends.mkldnn.is_available():
        return None
    dtype = PLANNING_DTYPES[precision]
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(members, rows_per_member, hidden, generator=gen).to(dtype)
    w = (torch.randn(members, hidden, hidden, generator=gen) / math.sqrt(hidden)).to(dtype)
    b = torch.randn(members, 1, hidden, generator=gen).to(dtype)
    out = torch.empty(members, rows_per_member, hidden, dtype=dtype)
    packed = [reorder(w[m].t().contiguous(), rows_per_member) for m in range(members)]
    biases = [b[m, 0].contiguous() for m in range(members)]
    padded = _aligned(hidden + 1)
    x_folded = torch.zeros(members, rows_per_member, padded, dtype=dtype)
    x_folded[..., :hidden] = x
    x_folded[..., hidden] = 1.0
    w_folded = torch.zeros(members, padded, padded, dtype=dtype)
    w_folded[:, :hidden, :hidden] = w
    w_folded[:, hidden, :hidden] = b[:, 0]
    out_folded = torch.empty(members, rows_per_member, padded, dtype=dtype)

    def planner_layer():
        if dtype == torch.float32:
            h = torch.bmm(x, w, out=out)
            h += b
            return F.silu(h, inplace=True)
        h = F.silu(torch.bmm(x_folded, w_folded, out=out_folded), inplace=True)
        h[..., hidden] = 1.0
        return h

    def fused_layer():
        return [lp(x[m], packed[m], biases[m], "swish", [], "") for m in range(members)]

    with torch.inference_mode():
        fused = torch.stack(fused_layer())
        reference = planner_layer()[..., :hidden].clone()
        max_diff = (fused.float() - reference.float()).abs().max().item()
        t_planner = statistics.median(time_call(planner_layer, reps, torch.device("cpu")))
        t_bmm = statistics.median(time_call(lambda: torch.bmm(x, w, out=out), reps, torch.device("cpu")))
        t_fused = statistics.median(time_call(fused_layer, reps, torch.device("cpu")))
    return {"task": task_name, "precision": precision, "members": members, "rows_per_member": rows_per_member,
            "hidden": hidden, "planner_layer": "bmm + bias + SiLU" if dtype == torch.float32 else
            f"folded bmm {padded}x{padded} + SiLU", "planner_layer_s": t_planner, "bmm_s": t_bmm,
            "fused_s": t_fused, "max_abs_diff": max_diff}


def compile_case(task_name, precision, ensemble, x, reps, device, planner_s) -> dict:
    """torch.compile of the ensemble forward: compile time, then speed against the same module eager.

    ``ensemble`` is the plain :class:`GaussianEnsemble` in the planning dtype;
    the speed-up is against that module run eagerly (measured here), not
    against the planner's forward (``planner_s``, reported beside it), which in
    bf16 / fp16 is the folded-bias copy and so another implementation.
    """
    import torch._dynamo

    torch._dynamo.reset()
    result = {"task": task_name, "precision": precision, "rows": x.shape[0] * x.shape[1], "planner_s": planner_s}
    with torch.inference_mode():
        result["eager_s"] = statistics.median(time_call(lambda: ensemble(x), reps, device))
    try:
        fn = torch.compile(ensemble)
        with torch.inference_mode():
            start = time.perf_counter()
            fn(x)
            sync(device)
            result["compile_s"] = time.perf_counter() - start
            result["compiled_s"] = statistics.median(time_call(lambda: fn(x), reps, device))
        result["speedup"] = result["eager_s"] / result["compiled_s"]
    except Exception as err:  # noqa: BLE001 - reported, not fatal: the library never compiles
        result["error"] = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
    return result


# ----------------------------------------------------------------------------- tables


def planning_table(rows: list[dict]) -> str:
    by_key = {(r["task"], r["agent"], r["precision"]): r for r in rows}
    out = []
    for r in rows:
        pets = by_key.get((r["task"], "pets", r["precision"]))
        fp32 = by_key.get((r["task"], r["agent"], "fp32"))
        out.append([
            r["task"], r["agent"], r["precision"],
            f"{r['population']}x{r['particles']}x{r['horizon']}x{r['iterations']} ({r['optimizer']})",
            "-" if r["model_evals_per_step"] is None else f"{r['model_evals_per_step']:,}",
            f"{r['floor']['model_evaluations']:,}" if r.get("floor") else "-",
            benchlib.fmt_ms(r["median_s"]),
            f"{benchlib.fmt_ms(r['q1_s'])}–{benchlib.fmt_ms(r['q3_s'])}",
            benchlib.fmt_ms(r["min_s"]), r["n"],
            benchlib.fmt_ratio(r["median_s"] / pets["median_s"]) if pets and r["agent"] != "pets" else "-",
            benchlib.fmt_ratio(fp32["median_s"] / r["median_s"]) if fp32 and r["precision"] != "fp32" else "-",
            benchlib.fmt_ms(r["floor"]["floor_s"]) if r.get("floor") else "-",
            benchlib.fmt_ratio(r["median_s"] / r["floor"]["floor_s"]) if r.get("floor") else "-",
        ])
    return benchlib.markdown_table(
        ["task", "agent", "precision", "pop x particles x horizon x iters", "model evals/step (product)",
         "model evals/step (counted)", "median ms/step", "q1–q3 ms", "min ms", "steps", "time vs pets",
         "speed-up vs fp32", "floor ms", "ours / floor"], out)


def training_table(rows: list[dict]) -> str:
    return benchlib.markdown_table(
        ["task", "buffer", "batch size", "batches/epoch", "s/epoch"],
        [[r["task"], f"{r['buffer']:,}", r["batch_size"], r["batches_per_epoch"], f"{r['seconds_per_epoch']:.2f}"]
         for r in rows])


def flops_table(rows: list[dict]) -> str:
    g = lambda x: f"{x / 1e9:.1f}"  # noqa: E731
    return benchlib.markdown_table(
        ["task", "shape", "precision", "members x rows", "GFLOP/forward", "forward ms", "forward GFLOP/s",
         "mm GFLOP/s", "share of mm peak", "bmm GFLOP/s", "share of bmm peak", "activation ms/forward",
         "bound: mm + activation only"],
        [[r["task"], r["shape"], r["precision"], f"{r['members']} x {r['rows_per_member']}",
          f"{r['flops_per_forward'] / 1e9:.2f}", benchlib.fmt_ms(r["ensemble_s"]), g(r["ensemble_flops_per_s"]),
          g(r["mm_flops_per_s"]), f"{100 * r['share_of_mm_peak']:.0f}%", g(r["bmm_flops_per_s"]),
          f"{100 * r['share_of_bmm_peak']:.0f}%", benchlib.fmt_ms(r["activation_s_per_forward"]),
          f"{100 * r['share_bound_with_activation']:.0f}%"] for r in rows])


def fused_layer_table(rows: list[dict]) -> str:
    return benchlib.markdown_table(
        ["task", "precision", "members x rows", "planner's layer", "planner layer ms", "200x200 matmul alone ms",
         "fused linear+SiLU ms", "fused vs planner", "max abs diff"],
        [[r["task"], r["precision"], f"{r['members']} x {r['rows_per_member']}", r.get("planner_layer", "-"),
          benchlib.fmt_ms(r["planner_layer_s"]),
          benchlib.fmt_ms(r["bmm_s"]), benchlib.fmt_ms(r["fused_s"]),
          benchlib.fmt_ratio(r["planner_layer_s"] / r["fused_s"]), f"{r['max_abs_diff']:.3g}"] for r in rows])


def compile_table(rows: list[dict]) -> str:
    out = []
    for r in rows:
        start = [r["task"], r["precision"], r["rows"], benchlib.fmt_ms(r.get("planner_s"))]
        if "error" in r:
            out.append([*start, "-", benchlib.fmt_ms(r["eager_s"]), "-", r["error"]])
        else:
            out.append([*start, f"{r['compile_s']:.1f}", benchlib.fmt_ms(r["eager_s"]),
                        benchlib.fmt_ms(r["compiled_s"]), benchlib.fmt_ratio(r["speedup"])])
    return benchlib.markdown_table(["task", "precision", "rows", "planner's forward ms", "compile s",
                                    "eager ms (same module)", "compiled ms", "speed-up"], out)


# ----------------------------------------------------------------------------- tasks


def available_tasks(names: list[str], preset: str, trial_check: bool = True) -> tuple[list[Task], dict[str, str]]:
    """The tasks that can be measured here, and why the others are skipped."""
    tasks, skipped = [], {}
    for name in names:
        if name not in TASKS:
            skipped[name] = "task not registered in mbexplore.tasks.TASKS"
            continue
        if preset not in task_presets(name):
            skipped[name] = f"no '{preset}' preset"
            continue
        try:
            cfg = load_config(name, "pets", preset=preset)
            task = get_task(name, cfg.train.trial_length)
            env = task.make_env()  # e.g. mujoco missing
            env.reset(seed=0)
            env.close()
        except (ImportError, ConfigError) as err:
            skipped[name] = f"{type(err).__name__}: {err}"
            continue
        except Exception as err:  # noqa: BLE001 - gymnasium's DependencyNotInstalled and the like
            skipped[name] = f"environment cannot be built: {type(err).__name__}: {err}"
            continue
        tasks.append(task)
    return tasks, skipped


def is_smoke(args) -> bool:
    return (
        (not args.skip_planning and (args.steps < MIN_STEPS or args.warmup < MIN_WARMUP))
        or (not args.skip_flops and args.flop_reps < MIN_FLOP_REPS)
    )


def apply_process_settings(args) -> None:
    """``--threads`` and, unless ``--default-malloc``, the malloc thresholds `mbexplore train` sets."""
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if not args.default_malloc:
        keep_freed_memory()  # as `mbexplore train` does (src/mbexplore/runner/allocator.py)


def main(argv=None) -> int:
    args = parse_args(argv)
    apply_process_settings(args)
    info = benchlib.machine_info()
    tasks, skipped = available_tasks([t for t in args.tasks.split(",") if t], args.preset)
    for name, why in skipped.items():
        print(f"skipping {name}: {why}", file=sys.stderr)
    if not tasks:
        print("no task to measure", file=sys.stderr)
        return 1
    report: dict = {"machine": info, "command": benchlib.command_line(), "args": vars(args), "skipped": skipped,
                    "planning": [], "training": [], "flops": [], "compile": [],
                    "fused_layer": []}

    if not args.skip_planning:
        cases = []
        for task in tasks:
            data = random_transitions(task, 1000, args.seed)
            for agent in args.agents.split(","):
                for precision in args.precisions.split(","):
                    cases.append(build_planning_case(task, agent, precision, data, args))
        print(f"planning: {len(cases)} cases x ({args.warmup} warm-up + {args.steps} timed) act() calls",
              file=sys.stderr)
        run_planning(cases, args.steps, args.warmup, args.rounds)
        # After the timed steps (each count makes one untimed act()): the floor of each case.
        report["planning"] = [planning_result(c, planning_floor(c, count_model_evaluations(c))) for c in cases]
        for r in report["planning"]:
            print(f"  {r['task']}/{r['agent']}/{r['precision']}: {r['median_s'] * 1000:.1f} ms/step", file=sys.stderr)
        del cases

    if not args.skip_train:
        sizes = [10_000] if args.skip_100k else [10_000, 100_000]
        for task in tasks:
            for size in sizes:
                r = time_training(task, size, args)
                print(f"  training {task.name} {size}: {r['seconds_per_epoch']:.2f} s/epoch", file=sys.stderr)
                report["training"].append(r)

    if not args.skip_flops:
        for task in tasks:
            flops, compiled, fused = flops_cases(task, args)
            report["flops"] += flops
            report["compile"] += compiled
            report["fused_layer"] += fused

    sections = []
    if report["planning"]:
        sections.append("Planning time per environment step (`MPCAgent.act`; explore = eps "
                        f"{args.epsilon}, all-member disagreement fused into the rollout). Model evaluations: "
                        "the plain CEM product, and counted at the ensemble in one more act() (iCEM too; the "
                        "first model step runs all members once per candidate); `floor`: the counted "
                        "evaluations at this machine's best plain-matmul and activation rates with torch's "
                        "kernels, nothing else (`planning_floor`)\n\n"
                        + planning_table(report["planning"]))
    if report["training"]:
        sections.append("Model training, one epoch (`EnsembleTrainer.fit`, num_epochs=1, random data)\n\n"
                        + training_table(report["training"]))
    if report["flops"]:
        sections.append("Planning forward of the ensemble (pets: `DynamicsModel._plan_forward` on grouped members; "
                        "explore: `predict_all_members` in its row chunks; inference mode, planning workspace) "
                        "against a plain matmul of the same dtype and rows x hidden x hidden size. "
                        "`activation ms/forward`: the hidden layers' activation alone (in place, one layer's "
                        "rows x hidden, times the hidden layers); `bound`: the share of the mm peak a forward "
                        "would reach if its matmuls ran at the mm rate and the activations were its only other "
                        "cost\n\n"
                        + flops_table(report["flops"]))
    if report["fused_layer"]:
        sections.append("One hidden layer at the all-member forward's row chunk: as the planner runs it (fp32: "
                        "bmm, bias in place, SiLU in place; bf16: the folded copy's padded bmm with the bias "
                        "inside, SiLU in place), its matmul alone, and oneDNN's linear with SiLU fused as a "
                        "post-op (PyTorch's private `mkldnn._linear_pointwise`, prepacked weights, one call per "
                        "member; reported only)\n\n" + fused_layer_table(report["fused_layer"]))
    if report["compile"]:
        sections.append("torch.compile of the planning forward (reported only; not used by the library)\n\n"
                        + compile_table(report["compile"]))
    body = "\n\n".join(sections)
    print(body)
    benchlib.write_json(args.json, report)
    if args.record:
        notes = [f"- skipped: {name} ({why})" for name, why in skipped.items()]
        if args.override:
            notes.append(f"- overrides: {' '.join(args.override)}")
        benchlib.append_results(f"planning_speed ({args.preset} preset, device {args.device})", info, body,
                                smoke=is_smoke(args), notes=notes, path=args.results_md)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ConfigError as err:
        print(f"planning_speed: {err}", file=sys.stderr)
        sys.exit(2)
