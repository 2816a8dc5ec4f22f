"""The exploration agent (thesis Alg. 3.1): eq. 3.1-3.4, the eps law, the D_unc schedule."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import torch
from torch import nn

from mbexplore.config import load_config
from mbexplore.exploration import EpsilonSchedule, ExplorationObjective, UncertaintySampling, adaptive_frequency
from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.planning import CEMOptimizer, MPCAgent, TrajectorySampler
from mbexplore.runner.loop import TrainingRun
from mbexplore.runner.run_dir import RunDirectory
from mbexplore.tasks.base import identity_obs, no_termination


class HandSetEnsemble(nn.Module):
    """What DynamicsModel needs of an ensemble besides sizes: the forward, unclamped and clamped."""

    def clamp_logvar(self, raw_logvar):
        return raw_logvar  # fixed variances, no bounds

    def forward(self, x, members=None, workspace=None):
        mean, raw_logvar = self.forward_unclamped(x, members, workspace)
        return mean, self.clamp_logvar(raw_logvar)


class LinearEnsemble(HandSetEnsemble):
    """A hand-set ensemble: member b predicts ``W_b [s, a]`` with a tiny fixed variance."""

    def __init__(self, weights: torch.Tensor, logvar: float = -20.0):
        super().__init__()
        self.weights = weights  # (B, in, out)
        self.in_size, self.ensemble_size, self.out_size = weights.shape[1], weights.shape[0], weights.shape[2]
        self.logvar = logvar

    def forward_unclamped(self, x, members=None, workspace=None):
        w = self.weights if members is None else self.weights[members]
        mean = torch.bmm(x, w)
        return mean, torch.full_like(mean, self.logvar)


def test_disagreement_equals_hand_computation():
    """Eq. 3.1 on a fixed 3-member linear ensemble, computed by hand."""
    weights = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]],
                            [[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]],
                            [[0.0, 0.0], [0.0, 3.0], [0.0, 0.0]]])  # (B=3, in=2+1, out=2)
    model = DynamicsModel(LinearEnsemble(weights), obs_dim=2, action_dim=1, obs_to_model_input=identity_obs)
    obs = torch.tensor([[1.0, 1.0], [2.0, -1.0]])
    action = torch.zeros(2, 1)
    # point 1: member predictions (1,1), (2,1), (0,3): dim0 values 1,2,0 -> var 1; dim1 1,1,3 -> var 4/3
    # point 2: (2,-1), (4,-1), (0,-3): dim0 var 4; dim1 var 4/3
    expected = torch.tensor([(1 + 4 / 3) / 2, (4 + 4 / 3) / 2])
    torch.testing.assert_close(model.disagreement(obs, action), expected)
    # The planner's fused step reports the same numbers.
    _, fused = model.step(obs, action, torch.Generator().manual_seed(0), with_disagreement=True)
    torch.testing.assert_close(fused, expected)
    # Normalized per dim by the training targets' std (the option): dim1 scaled by 2.
    model.target_scale.copy_(torch.tensor([1.0, 2.0]))
    model.normalize_disagreement = True
    torch.testing.assert_close(model.disagreement(obs, action), torch.tensor([(1 + 1 / 3) / 2, (4 + 1 / 3) / 2]))


def test_epsilon_follows_eq_3_2_with_running_maximum():
    schedule = EpsilonSchedule()
    sequence = [0.4, 0.2, 0.1, 0.8, 0.4, 0.0]
    expected = [1.0, 0.5, 0.25, 1.0, 0.5, 0.0]  # a new maximum gives eps = 1
    assert [schedule.update(s) for s in sequence] == pytest.approx(expected)
    assert schedule.sigma_max == pytest.approx(0.8)
    assert schedule.update(float("nan")) == 0.0  # a broken evaluation leaves eps unchanged ...
    assert schedule.update(0.2) == pytest.approx(0.25)
    assert schedule.update(float("nan")) == pytest.approx(0.25)  # ... also when it is not 0
    assert schedule.sigma_max == pytest.approx(0.8)
    assert schedule.update(float("inf")) == pytest.approx(0.25)  # a diverged model: inf / inf is no eps
    assert schedule.sigma_max == pytest.approx(0.8) and math.isfinite(schedule.smoothed)


def test_smoothed_epsilon_is_an_ema_and_rate_one_is_the_thesis_law():
    smooth = EpsilonSchedule(smoothing=0.5)
    values = [smooth.update(s) for s in (1.0, 0.0, 0.0)]
    # EMA: 1, 0.5, 0.25 ; max stays 1
    assert values == pytest.approx([1.0, 0.5, 0.25])
    thesis = EpsilonSchedule(smoothing=1.0)
    assert [thesis.update(s) for s in (1.0, 0.0, 0.0)] == pytest.approx([1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("eps", "trial", "steps", "expected"),
    [
        (1.0, 200, 3000, 200),      # trial_length / 1
        (0.8, 200, 3000, 250),      # 200 / 0.8
        (0.5, 200, 3000, 300),      # 400 capped at num_steps / 10 = 300
        (0.05, 1000, 200000, 20000),  # 1000 / 0.05 = 20000 = cap
        (0.1, 1000, 200000, 10000),
        (0.0, 150, 15000, 1500),    # eps 0: the cap
        (2.0, 200, 3000, 200),      # never below trial_length
    ],
)
def test_adaptive_uncertainty_frequency(eps, trial, steps, expected):
    assert adaptive_frequency(eps, trial, steps) == expected


@pytest.mark.slow
def test_the_d_unc_interval_follows_the_eps_in_force_at_the_collection(tmp_path):
    """SPEC's adaptive interval, with the eps of the previous training (the thesis's code
    sets the interval before it updates eps on the fresh D_unc); at the first collection eps is 1."""
    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    config = load_config("cartpole", "explore-random", preset="tiny",
                         overrides=[*(o for o in SMALL if not o.startswith("train.num_steps=")),
                                    "train.num_steps=10000000"])  # so the cap num_steps / 10 never binds
    TrainingRun(config, directory).run(progress=False, until=460)
    rows = _rows(directory.path / "uncertainty.csv")
    refreshed = [i for i, r in enumerate(rows) if r["d_unc_refreshed"] == "1"]
    assert len(refreshed) >= 2  # at the first training (200) and once the first interval has passed
    eps_before = 1.0
    for i, row in enumerate(rows):
        if i in refreshed:
            assert int(row["uncertainty_sample_freq"]) == adaptive_frequency(eps_before, 200, 10_000_000)
        else:
            assert row["uncertainty_sample_freq"] == rows[i - 1]["uncertainty_sample_freq"]
        eps_before = float(row["epsilon"])
    # eps changed between the collections, so the eps after the update would give other intervals
    assert any(adaptive_frequency(float(rows[i]["epsilon"]), 200, 10_000_000) != int(rows[i]["uncertainty_sample_freq"])
               for i in refreshed)


def test_the_d_unc_intervals_cap_counts_the_steps_after_the_random_trial(tmp_path):
    # The thesis's code counts num_steps after its random trial: its 3,000-step cart-pole run
    # (our thesis preset's 3,200 steps) caps the interval at 300, not 320; resuming keeps that count.
    config = load_config("cartpole", "explore-random", overrides=["device=cpu"])
    assert config.train.num_steps == 3200
    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    run = TrainingRun(config, directory)
    assert run.sampling.num_steps == 3000
    run.sampling.collected(200, epsilon=0.5)  # 200 / 0.5 = 400, capped at 3,000 / 10
    assert run.sampling.frequency == 300


def test_uncertainty_sampling_schedule():
    sampling = UncertaintySampling(frequency=200, adaptive=True, trial_length=200, num_steps=3000)
    assert sampling.due(200)
    sampling.collected(200, epsilon=0.5)  # -> 300 (capped)
    assert sampling.frequency == 300
    assert not sampling.due(450) and sampling.due(500)
    fixed = UncertaintySampling(frequency=100, adaptive=False, trial_length=200, num_steps=3000)
    fixed.collected(200, epsilon=0.01)
    assert fixed.frequency == 100


def _model(seed: int = 0) -> DynamicsModel:
    ensemble = GaussianEnsemble(3, 2, ensemble_size=5, hidden_size=16, num_hidden_layers=2,
                                generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        for i, layer in enumerate([*ensemble.hidden, ensemble.head]):
            layer.bias.normal_(std=0.3, generator=torch.Generator().manual_seed(10 + i))
    return DynamicsModel(ensemble, obs_dim=2, action_dim=1, obs_to_model_input=identity_obs)


def _agent(model, objective, seed=3, population=40):
    gen = torch.Generator().manual_seed(seed)
    reward = lambda a, s: -(s**2).sum(-1, keepdim=True)  # noqa: E731
    sampler = TrajectorySampler(model, reward, no_termination, num_particles=5, generator=gen, step_objective=objective)
    cem = CEMOptimizer(4, population, 0.1, 0.1, torch.tensor([-1.0]), torch.tensor([1.0]))
    return MPCAgent(cem, sampler, horizon=6, device=torch.device("cpu"))


def test_epsilon_zero_plans_exactly_what_pets_plans():
    model = _model()
    pets, explore = _agent(model, None), _agent(model, ExplorationObjective(epsilon=0.0))
    obs = np.array([0.3, -0.2], dtype=np.float32)
    for _ in range(4):
        a, b = pets.act(obs), explore.act(obs)
        assert np.array_equal(a, b)
        obs = (obs + 0.1 * a.repeat(2)).astype(np.float32)


class RegionEnsemble(HandSetEnsemble):
    """Members agree (delta = 0.2 a) except where x > 0.3 (or x < -0.3): there they disagree."""

    def __init__(self, side: float):
        super().__init__()
        self.in_size, self.out_size, self.ensemble_size, self.side = 2, 1, 5, side
        self.offsets = torch.linspace(-1, 1, 5).view(5, 1, 1)

    def forward_unclamped(self, x, members=None, workspace=None):
        offsets = self.offsets if members is None else self.offsets[members]
        s, a = x[..., :1], x[..., 1:]
        in_region = (s * self.side > 0.3).to(x.dtype)
        mean = 0.2 * a + offsets * in_region
        return mean, torch.full_like(mean, -20.0)


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model"])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_epsilon_one_heads_into_the_region_of_disagreement(side, propagation):
    model = DynamicsModel(RegionEnsemble(side), obs_dim=1, action_dim=1, obs_to_model_input=identity_obs,
                          propagation=propagation)
    gen = torch.Generator().manual_seed(0)
    zero_reward = lambda a, s: torch.zeros(s.shape[0], 1)  # noqa: E731
    sampler = TrajectorySampler(model, zero_reward, no_termination, num_particles=10, generator=gen,
                                step_objective=ExplorationObjective(epsilon=1.0))
    cem = CEMOptimizer(5, 100, 0.1, 0.1, torch.tensor([-1.0]), torch.tensor([1.0]))
    agent = MPCAgent(cem, sampler, horizon=5, device=torch.device("cpu"))
    plan = agent.plan_actions(np.zeros(1, dtype=np.float32))
    assert plan[0, 0] * side > 0.5, plan.flatten()
    # Following the plan, the state (0.2 x the sum of the actions so far) is in
    # the region from the third step on. (Entering at step two needs a0 + a1 >
    # 1.5; many candidates tie there, so the CEM mean sits at that border.)
    positions = 0.2 * side * np.cumsum(plan[:, 0].numpy())
    assert (positions[2:] > 0.3).all(), positions


class _RewardOnlyNeedingDisagreement:
    needs_disagreement = True

    def __call__(self, reward, disagreement):
        assert disagreement is not None
        return reward


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model"])
def test_fused_forward_gives_the_same_rollouts(propagation):
    """The all-member forward (exploration) steps particles exactly as the grouped one (PETS)."""
    model = _model(seed=4)
    model.propagation = propagation
    reward = lambda a, s: -(s**2).sum(-1, keepdim=True)  # noqa: E731
    obs = torch.tensor([0.2, 0.1])
    population = torch.rand(30, 6, 1, generator=torch.Generator().manual_seed(1)) * 2 - 1
    values = []
    for objective in (None, _RewardOnlyNeedingDisagreement()):
        sampler = TrajectorySampler(model, reward, no_termination, 5, torch.Generator().manual_seed(9), objective)
        values.append(sampler.evaluate(obs, population))
    torch.testing.assert_close(values[0], values[1], rtol=1e-5, atol=1e-5)


def test_objective_weights_reward_and_mapped_disagreement():
    objective = ExplorationObjective("log1p", "identity", epsilon=0.25)
    reward, var = torch.tensor([1.0, 2.0]), torch.tensor([0.0, math.e - 1])
    torch.testing.assert_close(objective(reward, var), 0.75 * reward + 0.25 * torch.tensor([0.0, 1.0]))
    objective.epsilon = 0.0  # PETS's value: no disagreement needed
    assert not objective.needs_disagreement
    torch.testing.assert_close(objective(reward, None), reward)
    with pytest.raises(ValueError, match="unknown map 'cube'"):
        ExplorationObjective("cube")


@pytest.mark.parametrize("name", ["log1p", "sqrt", "tanh", "identity"])
def test_reward_maps_are_defined_and_increasing_for_negative_rewards(name):
    """Half-cheetah and reacher rewards are negative: every map stays finite and monotone there,
    and equals the plain function for r >= 0 (the thesis's cart-pole rewards)."""
    objective = ExplorationObjective("identity", name, epsilon=0.0)
    assert torch.isfinite(objective(torch.tensor([-1e4, -50.0, -1.0, -0.5]), None)).all()
    reward = torch.linspace(-5.0, 5.0, 1001)
    mapped = objective(reward, None)
    assert (mapped[1:] > mapped[:-1]).all()
    plain = {"log1p": torch.log1p, "sqrt": torch.sqrt, "tanh": torch.tanh, "identity": lambda x: x}[name]
    positive = reward >= 0
    torch.testing.assert_close(mapped[positive], plain(reward[positive]))


SMALL = ["train.num_steps=330", "train.freq_model_checkpoint=110", "planner.population_size=30",
         "planner.num_particles=5", "planner.horizon=8", "planner.num_iterations=2", "device=cpu"]


def _rows(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in ("wall_time", "duration_s")} for r in csv.DictReader(f)]


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["explore-random", "explore-policy"])
def test_exploration_run_logs_and_resumes_exactly(tmp_path, agent):
    """A short exploration run logs eps and D_unc accounting; resuming mid-run reproduces it."""
    config = load_config("cartpole", agent, preset="tiny", overrides=SMALL)
    ref = RunDirectory(tmp_path / "ref")
    ref.path.mkdir()
    TrainingRun(config, ref).run(progress=False)
    rows = _rows(ref.path / "results.csv")
    unc = _rows(ref.path / "uncertainty.csv")
    assert [int(r["env_step"]) for r in unc] == [200, 250, 300]
    assert float(unc[0]["epsilon"]) == 1.0 and unc[0]["d_unc_refreshed"] == "1"  # first D_unc: a new maximum
    assert all(0.0 <= float(r["epsilon"]) <= 1.0 for r in unc)
    last = rows[-1]
    assert int(last["uncertainty_env_steps"]) > 0
    assert int(last["total_env_steps"]) == int(last["env_step"]) + int(last["uncertainty_env_steps"])

    # Stop after the checkpoint at step 220, as a kill would, then resume in a new process state.
    cut = RunDirectory(tmp_path / "cut")
    cut.path.mkdir()
    first = TrainingRun(config, cut)
    first.run(progress=False, until=220)
    assert not cut.is_finished()
    resumed = TrainingRun(config, cut)
    assert resumed.load_checkpoint() and resumed.env_step == 220
    resumed.run(progress=False)
    assert _rows(cut.path / "results.csv") == rows
    assert _rows(cut.path / "uncertainty.csv") == unc


def test_chunked_all_member_forward_matches_one_piece(monkeypatch):
    """Planning with torch's kernels runs the all-member forward in row chunks (a native forward runs
    it in one call); the numbers are those of one piece."""
    from mbexplore.models import dynamics

    model = _model(seed=5)
    model.set_planning_dtype(torch.float32, kernel="torch")
    # 330 rows of 5 members x 16 fp32 units per chunk, so the test stays small; rounded
    # down to a multiple of 64 rows (equal row blocks for the threads).
    monkeypatch.setattr(dynamics, "PLANNING_CHUNK_BYTES", 330 * 5 * 16 * 4)
    assert model.planning_chunk_rows() == 320
    n = 2 * model.planning_chunk_rows() + 17
    gen = torch.Generator().manual_seed(0)
    obs, action = torch.randn(n, 2, generator=gen), torch.rand(n, 1, generator=gen) * 2 - 1
    chunked_mean, chunked_logvar = model.predict_all_members(obs, action, planning=True)
    whole_mean, whole_logvar = model.predict_all_members(obs, action, planning=False)
    assert chunked_mean.shape == (5, n, 2)
    torch.testing.assert_close(chunked_mean, whole_mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(chunked_logvar, whole_logvar, rtol=1e-5, atol=1e-6)
    grouped, _ = model.step(obs, action, torch.Generator().manual_seed(3))
    fused, var = model.step(obs, action, torch.Generator().manual_seed(3), with_disagreement=True)
    torch.testing.assert_close(fused, grouped, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(var, model.disagreement(obs, action), rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_planner_clamps_only_the_sampled_members_to_the_same_bits(monkeypatch, dtype):
    """The all-member planning step clamps the log-variance of each particle's own member
    only; that equals clamping all B x N rows and then selecting, bit for bit."""
    from mbexplore.models import dynamics

    model = _model(seed=7)
    with torch.no_grad():  # raw log-variances on both sides of the bounds, so both softplus arms matter
        model.ensemble.head.bias[..., 2:].uniform_(-14.0, 3.0, generator=torch.Generator().manual_seed(1))
    model.set_planning_dtype(dtype)
    monkeypatch.setattr(dynamics, "PLANNING_CHUNK_BYTES", 300 * 5 * 16 * dtype.itemsize)
    n = 2 * model.planning_chunk_rows() + 37  # two full chunks and an odd tail
    gen = torch.Generator().manual_seed(2)
    obs, action = torch.randn(n, 2, generator=gen), torch.rand(n, 1, generator=gen) * 2 - 1
    with torch.inference_mode():
        mean_all, logvar_all = model.predict_all_members(obs, action, planning=True)  # every row clamped
        assignment = model.draw_assignment(n, torch.Generator().manual_seed(4))
        member = model.member_of_particle(assignment, n)
        rows = torch.arange(n)
        expected_mean, expected_logvar = mean_all[member, rows], logvar_all[member, rows]
        if model._draws_native_noise(expected_mean):  # kernels.standard_normal where the AVX-512 library runs
            from mbexplore.models import kernels

            noise = kernels.standard_normal(kernels.draw_noise_key(torch.Generator().manual_seed(5)),
                                            tuple(expected_mean.shape))
        else:
            noise = torch.randn(expected_mean.shape, generator=torch.Generator().manual_seed(5), dtype=expected_mean.dtype)
        expected = model.to_next_obs(obs, expected_mean + torch.exp(0.5 * expected_logvar) * noise)

        calls = []
        clamp = model._planning_logvar
        monkeypatch.setattr(model, "_planning_logvar", lambda raw: calls.append(raw.shape) or clamp(raw))
        generator = torch.Generator().manual_seed(5)
        next_obs, _ = model.step(obs, action, generator, assignment=assignment, with_disagreement=True)
    assert calls == [torch.Size([n, 2])]  # N rows clamped, not B x N
    assert torch.equal(next_obs, expected)


class _Killed(Exception):
    pass


def test_resume_state_is_saved_after_every_training(tmp_path):
    """A kill loses at most freq_train_model steps: the full state follows every training;
    model snapshots still come only every freq_model_checkpoint steps."""
    overrides = [o for o in SMALL if not o.startswith("train.freq_model_checkpoint")]
    config = load_config("cartpole", "explore-random", preset="tiny",
                         overrides=[*overrides, "train.freq_model_checkpoint=200"])
    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    killed = TrainingRun(config, directory)
    step = killed._one_step

    def one_step_then_die_at_270(bar):
        step(bar)
        if killed.env_step == 270:
            raise _Killed  # as a kill at that step: the loop ends without saving anything more

    killed._one_step = one_step_then_die_at_270
    with pytest.raises(_Killed):
        killed.run(progress=False)
    state = torch.load(directory.state_path, weights_only=False)
    assert state["env_step"] == 250  # the last training, not the last model checkpoint (200)
    assert [step for step, _ in directory.model_checkpoints()] == [200]
    resumed = TrainingRun(config, directory)
    assert resumed.load_checkpoint() and resumed.env_step == 250
    # ... and resuming from there reproduces the uninterrupted run.
    resumed.run(progress=False)
    reference = RunDirectory(tmp_path / "reference")
    reference.path.mkdir()
    TrainingRun(config, reference).run(progress=False)
    assert _rows(directory.path / "results.csv") == _rows(reference.path / "results.csv")
    assert _rows(directory.path / "uncertainty.csv") == _rows(reference.path / "uncertainty.csv")


def _count_member_evaluations(model, monkeypatch) -> list[int]:
    """Patch the ensemble's forward (every planning forward goes through it) to record
    member x row evaluations per call."""
    model.set_planning_dtype(torch.float32, kernel="torch")  # planning runs self.ensemble itself
    assert model._planning_ensemble is model.ensemble
    counts: list[int] = []
    forward = model.ensemble.forward_unclamped

    def counting(x, members=None, workspace=None):
        counts.append(x.shape[0] * x.shape[1])
        return forward(x, members, workspace)

    monkeypatch.setattr(model.ensemble, "forward_unclamped", counting)
    return counts


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model"])
def test_an_exploration_model_step_costs_b_evaluations_per_particle(monkeypatch, propagation):
    """The disagreement and the particle's own next state come from one all-member forward: B x N, not (B + 1) x N."""
    model = _model(seed=2)
    model.propagation = propagation
    counts = _count_member_evaluations(model, monkeypatch)
    n = 40
    gen = torch.Generator().manual_seed(1)
    obs, action = torch.randn(n, 2, generator=gen), torch.rand(n, 1, generator=gen) * 2 - 1
    assignment = model.draw_assignment(n, gen) if propagation == "fixed_model" else None
    model.step(obs, action, gen, assignment=assignment, with_disagreement=True)
    assert sum(counts) == model.ensemble_size * n
    counts.clear()
    model.step(obs, action, gen, assignment=assignment)  # PETS: each particle through its own member only
    assert sum(counts) == n
    counts.clear()
    # The planner's first step: 8 candidates x 5 particles share a state and an action each.
    first_obs, first_action = obs[::5].repeat_interleave(5, 0), action[::5].repeat_interleave(5, 0)
    model.step(first_obs, first_action, gen, assignment=assignment, with_disagreement=True, repeats=5)
    assert sum(counts) == model.ensemble_size * n // 5


@pytest.mark.slow
def test_explore_policy_with_eps_held_at_zero_runs_exactly_as_pets(tmp_path):
    """pi_u plans from its own generator: collecting D_unc with MPC leaves the training planner's
    random numbers alone, so with eps = 0 the whole run acts as the PETS run of its seed."""
    small = [o for o in SMALL if not o.startswith("train.num_steps")] + ["train.num_steps=280", "seed=4"]
    returns = {}
    for agent in ("pets", "explore-policy"):
        directory = RunDirectory(tmp_path / agent)
        directory.path.mkdir()
        run = TrainingRun(load_config("cartpole", agent, preset="tiny", overrides=small), directory)
        if run.explores:
            run.objective.epsilon = 0.0
            run.epsilon_schedule.update = lambda sigma: 0.0  # hold eps at 0 through every training
        run.run(progress=False)
        returns[agent] = [(r["env_step"], r["episode_reward"]) for r in _rows(directory.path / "results.csv")]
        if run.explores:
            assert run.uncertainty_env_steps > 0  # D_unc was collected by MPC episodes
            assert float(_rows(directory.path / "results.csv")[-1]["epsilon"]) == 0.0
    assert len(returns["pets"]) >= 3
    assert returns["explore-policy"] == returns["pets"]


@pytest.mark.slow
def test_uncertainty_log_columns_are_eq_3_4_on_the_named_data(tmp_path):
    """uncertainty.csv after the last training: model uncertainty on D_unc, the whole buffer
    and the last trial, recomputed here from the run's own model and data."""
    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    config = load_config("cartpole", "explore-random", preset="tiny", overrides=SMALL)
    run = TrainingRun(config, directory)
    run.run(progress=False, until=300)  # tiny trains every 50 steps: the last training is at 300
    last = _rows(directory.path / "uncertainty.csv")[-1]
    assert int(last["env_step"]) == 300
    data = run.buffer.arrays()
    assert len(data["obs"]) == 300

    def eq_3_4(obs, action):
        with torch.no_grad():
            return np.mean([float(run.model.disagreement(torch.as_tensor(o[None]), torch.as_tensor(a[None]))[0])
                            for o, a in zip(obs, action)])

    trial = config.train.trial_length
    assert float(last["uncertainty_full"]) == pytest.approx(eq_3_4(data["obs"], data["action"]), rel=1e-4)
    assert float(last["uncertainty_trial"]) == pytest.approx(eq_3_4(data["obs"][-trial:], data["action"][-trial:]),
                                                             rel=1e-4)
    assert float(last["model_uncertainty"]) == pytest.approx(eq_3_4(run.d_unc["obs"], run.d_unc["action"]), rel=1e-4)
    # D_unc is trials of trial_length steps, not episodes: cart-pole's random episodes end
    # after ~25 steps, and the environment is reset inside a trial (SPEC; the thesis's code).
    expected = config.exploration.num_uncertainty_trajectories * trial
    assert len(run.d_unc["obs"]) == expected and int(last["d_unc_size"]) == expected
    assert run.uncertainty_env_steps == expected * sum(int(r["d_unc_refreshed"]) for r in
                                                       _rows(directory.path / "uncertainty.csv"))
    sigmas = [float(r["model_uncertainty"]) for r in _rows(directory.path / "uncertainty.csv")]
    assert float(last["sigma_max"]) == pytest.approx(max(sigmas), rel=1e-12)
    assert float(last["epsilon"]) == pytest.approx(min(1.0, sigmas[-1] / max(sigmas)), rel=1e-9)


def test_no_d_unc_is_collected_after_the_last_step_and_an_extended_run_collects_it_next(tmp_path):
    """The last step still trains (the final checkpoint holds a model fit on all data), but pi_u's
    trials there would only set an eps no action uses; extended, the run collects at its next training."""
    from mbexplore.runner.api import resume_run, start_run

    overrides = [*(o for o in SMALL if not o.startswith(("train.num_steps=", "train.freq_model"))),
                 "train.num_steps=300", "train.freq_model_checkpoint=50",
                 "exploration.adaptive_uncertainty_freq=false", "exploration.uncertainty_sample_freq=50"]
    config = load_config("cartpole", "explore-random", preset="tiny", overrides=overrides)
    run = start_run(config, tmp_path / "run")
    run.run(progress=False)
    directory = run.run_dir
    rows = _rows(directory.path / "uncertainty.csv")
    assert [(int(r["env_step"]), r["d_unc_refreshed"]) for r in rows] == [(200, "1"), (250, "1"), (300, "0")]
    per_collection = config.exploration.num_uncertainty_trajectories * config.train.trial_length
    assert run.uncertainty_env_steps == 2 * per_collection
    assert (directory.path / "checkpoints" / "model_00000300.pt").exists()  # trained and saved at the end

    extended = resume_run(directory.path, num_steps=400)
    extended.run(progress=False)
    rows = _rows(directory.path / "uncertainty.csv")
    assert [(int(r["env_step"]), r["d_unc_refreshed"]) for r in rows][2:] == [(300, "0"), (350, "1"), (400, "0")]
    assert extended.uncertainty_env_steps == 3 * per_collection


def test_a_run_whose_only_training_is_its_last_step_still_collects_its_first_d_unc(tmp_path):
    """num_steps = the random trial: the one training is the last step, and eq. 3.4 needs a D_unc."""
    from mbexplore.runner.api import start_run

    overrides = [*(o for o in SMALL if not o.startswith("train.num_steps=")), "train.num_steps=200"]
    run = start_run(load_config("cartpole", "explore-random", preset="tiny", overrides=overrides), tmp_path / "run")
    run.run(progress=False)
    rows = _rows(tmp_path / "run" / "uncertainty.csv")
    assert [(int(r["env_step"]), r["d_unc_refreshed"]) for r in rows] == [(200, "1")]
    assert math.isfinite(float(rows[0]["model_uncertainty"]))


@pytest.mark.slow
def test_a_run_saved_before_pi_u_had_its_own_generator_resumes_exactly(tmp_path):
    """Checkpoints of explore-policy runs started when pi_u shared the planner's generator
    carry no generator of its own; such a run keeps sharing it and resumes exactly."""
    config = load_config("cartpole", "explore-policy", preset="tiny", overrides=SMALL)

    def old_style_run(path):
        directory = RunDirectory(path)
        directory.path.mkdir()
        run = TrainingRun(config, directory)
        run.unc_agent.sampler.generator = run.plan_generator  # what such a run did
        return run, directory

    reference, reference_dir = old_style_run(tmp_path / "reference")
    reference.run(progress=False)
    cut, cut_dir = old_style_run(tmp_path / "cut")
    cut.run(progress=False, until=260)
    state = torch.load(cut_dir.state_path, weights_only=False)
    state["exploration"].pop("unc_plan_generator", None)  # as such a version saved it
    torch.save(state, cut_dir.state_path)
    resumed = TrainingRun(config, cut_dir)
    assert resumed.load_checkpoint() and resumed.env_step == 260
    assert resumed.unc_agent.sampler.generator is resumed.plan_generator
    resumed.run(progress=False, until=300)
    resumed.close()
    # Resumed once more from the state this version saved: it still shares the generator.
    again = TrainingRun(config, cut_dir)
    assert again.load_checkpoint() and again.env_step == 300
    assert again.unc_agent.sampler.generator is again.plan_generator
    again.run(progress=False)
    assert _rows(cut_dir.path / "results.csv") == _rows(reference_dir.path / "results.csv")
    assert _rows(cut_dir.path / "uncertainty.csv") == _rows(reference_dir.path / "uncertainty.csv")


def test_every_exploration_setting_reaches_the_run_it_configures(tmp_path):
    """The exploration keys (and the trainer's bootstrap, the random trial's length) are honoured
    by the TrainingRun they build, not only validated: each lands where the loop reads it."""
    from mbexplore.exploration.objective import MAPS, REWARD_MAPS

    config = load_config("cartpole", "explore-policy", preset="tiny", overrides=[
        "device=cpu", "exploration.uncertainty_map=sqrt", "exploration.reward_map=tanh",
        "exploration.normalize_variance=true", "exploration.num_uncertainty_trajectories=2",
        "exploration.uncertainty_sample_freq=150", "exploration.adaptive_uncertainty_freq=false",
        "exploration.epsilon_smoothing=0.25", "model_training.bootstrap=false", "train.initial_exploration_steps=120",
    ])
    directory = RunDirectory(tmp_path / "run")
    directory.path.mkdir()
    run = TrainingRun(config, directory)
    assert run.objective.phi is MAPS["sqrt"] and run.objective.reward_map is REWARD_MAPS["tanh"]
    assert run.model.normalize_disagreement is True
    assert run.epsilon_schedule.smoothing == 0.25
    assert (run.sampling.frequency, run.sampling.adaptive) == (150, False)
    assert run.sampling.num_steps == config.train.num_steps - 120  # counted after the 120-step random trial
    assert run.model_trainer.bootstrap is False
    assert run.unc_agent is not run.mpc_agent and run.unc_agent.sampler.step_objective is None  # pi_u: reward only
    run.sampling.collected(300, epsilon=0.01)  # not adaptive: the interval stays
    assert run.sampling.frequency == 150
