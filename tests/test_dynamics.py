"""Unit tests for DynamicsModel: targets, dealings and the three propagation rules."""

from __future__ import annotations

import math

import pytest
import torch

from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.planning.trajectory_sampling import TrajectorySampler
from mbexplore.tasks.base import identity_obs, no_termination

OBS, ACT = 3, 2


def _model(
    propagation: str = "random_model",
    ensemble_size: int = 5,
    num_elites: int | None = None,
    no_delta_dims: tuple[int, ...] = (),
    seed: int = 0,
) -> DynamicsModel:
    ens = GaussianEnsemble(
        OBS + ACT, OBS, ensemble_size=ensemble_size, hidden_size=16, num_hidden_layers=2,
        generator=torch.Generator().manual_seed(seed),
    )
    with torch.no_grad():  # non-trivial biases so members differ clearly
        for i, layer in enumerate([*ens.hidden, ens.head]):
            layer.bias.normal_(std=0.3, generator=torch.Generator().manual_seed(100 + i))
    model = DynamicsModel(
        ens, OBS, ACT, identity_obs, no_delta_dims=no_delta_dims, num_elites=num_elites, propagation=propagation
    )
    gen = torch.Generator().manual_seed(seed + 1)
    model.normalizer.fit(torch.randn(64, OBS + ACT, generator=gen) * 2 + 0.5)
    return model


def _batch(n: int, seed: int = 7) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, OBS, generator=gen), torch.rand(n, ACT, generator=gen) * 2 - 1


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ------------------------------------------------------------------ targets


def test_target_round_trip_with_no_delta_dims():
    """target() is next-obs minus obs on delta dims and next_obs itself on no-delta dims; to_next_obs inverts it."""
    model = _model(no_delta_dims=(1,))
    obs, _ = _batch(10)
    next_obs = torch.randn(10, OBS, generator=_gen(3))
    target = model.target(obs, next_obs)
    torch.testing.assert_close(target[:, 0], next_obs[:, 0] - obs[:, 0])
    torch.testing.assert_close(target[:, 2], next_obs[:, 2] - obs[:, 2])
    torch.testing.assert_close(target[:, 1], next_obs[:, 1])
    torch.testing.assert_close(model.to_next_obs(obs, target), next_obs)
    # A predicted target maps to next obs: delta dims add obs, the no-delta dim is taken directly.
    pred = torch.randn(10, OBS, generator=_gen(4))
    out = model.to_next_obs(obs, pred)
    torch.testing.assert_close(out[:, 1], pred[:, 1])
    torch.testing.assert_close(out[:, 0], obs[:, 0] + pred[:, 0])


def test_target_all_delta_by_default():
    """Without no_delta_dims every dim is a delta."""
    model = _model()
    obs, _ = _batch(4)
    next_obs = obs + 1.5
    torch.testing.assert_close(model.target(obs, next_obs), torch.full((4, OBS), 1.5))


def test_unknown_propagation_raises():
    """An unknown propagation name is rejected."""
    ens = GaussianEnsemble(OBS + ACT, OBS, ensemble_size=2, hidden_size=8, num_hidden_layers=1, generator=_gen(0))
    with pytest.raises(ValueError):
        DynamicsModel(ens, OBS, ACT, identity_obs, propagation="bogus")


# ------------------------------------------------------------------ dealings


def _counts(model: DynamicsModel, members: torch.Tensor) -> torch.Tensor:
    return torch.bincount(members, minlength=model.ensemble_size)


def test_random_model_dealing_is_balanced_when_divisible():
    """N divisible by E: each elite member steps exactly N / E particles."""
    model = _model(ensemble_size=5)
    gen = _gen(0)
    for _ in range(20):
        assignment = model.draw_assignment(20, gen)
        assert sorted(assignment.tolist()) == list(range(20))
        members = model.member_of_particle(assignment, 20)
        assert members.shape == (20,)
        assert torch.all(_counts(model, members) == 4)


@pytest.mark.parametrize(("n", "members"), [(7, 5), (23, 5), (10, 3), (20, 5)])
def test_a_padded_dealing_puts_the_particles_and_the_padding_where_a_mask_would(n, members):
    """The dealing fills its slots by a stable sort of the padding flags (no boolean mask, whose
    size is data: a host synchronization on a GPU); the result is the masked assignment's."""
    model = _model(ensemble_size=members)
    group = math.ceil(n / members)
    padded = group * members
    dealing = model.draw_assignment(n, _gen(5))
    perm = torch.randperm(n, generator=_gen(5))
    if padded == n:
        assert torch.equal(dealing, perm)
        return
    is_pad = torch.zeros(padded, dtype=torch.bool)
    is_pad[torch.arange(members - (padded - n), members) * group + group - 1] = True
    expected = torch.empty(padded, dtype=perm.dtype)
    expected[~is_pad], expected[is_pad] = perm, torch.arange(n, padded)
    assert torch.equal(dealing, expected)


def test_random_model_dealing_with_padding_covers_every_particle():
    """N=7, E=5: the padded dealing is a permutation of ceil(N/E)*E slots, every particle gets one
    member and no member gets more than ceil(N/E) particles."""
    model = _model(ensemble_size=5)
    gen = _gen(0)
    n, group = 7, math.ceil(7 / 5)
    for _ in range(50):
        assignment = model.draw_assignment(n, gen)
        assert sorted(assignment.tolist()) == list(range(group * 5))
        members = model.member_of_particle(assignment, n)
        assert members.shape == (n,)
        assert members.min() >= 0 and members.max() < 5
        counts = _counts(model, members)
        assert counts.sum() == n
        assert counts.max() <= group
        # The member of each particle is the group holding its slot.
        slots = torch.nonzero(assignment.unsqueeze(1) == torch.arange(n), as_tuple=False)
        for slot, particle in slots.tolist():
            assert members[particle] == slot // group


def test_random_model_dealing_is_floor_ceil_balanced_when_not_divisible():
    """N=7, E=5: each elite should get floor(N/E) or ceil(N/E) particles (1 or 2) in every dealing."""
    model = _model(ensemble_size=5)
    gen = _gen(0)
    for n in (7, 13, 24):
        for _ in range(30):
            counts = _counts(model, model.member_of_particle(model.draw_assignment(n, gen), n))
            assert counts.sum() == n
            assert counts.min() >= n // 5 and counts.max() <= math.ceil(n / 5), counts.tolist()


def test_random_model_dealing_changes_between_draws():
    """Consecutive draws from one generator deal particles differently."""
    model = _model(ensemble_size=5)
    gen = _gen(0)
    members = [model.member_of_particle(model.draw_assignment(50, gen), 50) for _ in range(5)]
    for a, b in zip(members[:-1], members[1:]):
        assert not torch.equal(a, b)


def test_dealing_only_to_elites():
    """With num_elites < ensemble_size, particles are dealt only to elite members, balanced among them."""
    model = _model(ensemble_size=5, num_elites=3)
    model.elites.copy_(torch.tensor([0, 2, 4]))
    gen = _gen(0)
    for _ in range(20):
        members = model.member_of_particle(model.draw_assignment(30, gen), 30)
        counts = _counts(model, members)
        assert counts[1] == 0 and counts[3] == 0
        assert counts[0] == counts[2] == counts[4] == 10


def test_step_ignores_non_elite_members():
    """step with random_model never uses a non-elite member's prediction."""
    model = _model(ensemble_size=5, num_elites=2)
    model.elites.copy_(torch.tensor([1, 3]))
    with torch.no_grad():
        for m in (0, 2, 4):  # non-elites predict an absurd delta
            model.ensemble.head.bias[m, 0, :OBS] = 1e4
            model.ensemble.head.weight[m] = 0.0
    obs, act = _batch(11)
    for with_disagreement in (False, True):
        next_obs, _ = model.step(obs, act, _gen(0), with_disagreement=with_disagreement)
        assert (next_obs - obs).abs().max() < 100


# ------------------------------------------------------------------ propagation rules


def _recording_step(model: DynamicsModel, calls: list) -> None:
    original = model.step

    def step(obs, action, generator, assignment=None, with_disagreement=False, repeats=1):
        calls.append(assignment)
        return original(obs, action, generator, assignment=assignment, with_disagreement=with_disagreement,
                        repeats=repeats)

    model.step = step  # instance attribute shadows the method


def _sampler(model: DynamicsModel, particles: int = 4) -> TrajectorySampler:
    reward = lambda a, s: -(s**2).sum(-1, keepdim=True)  # noqa: E731
    return TrajectorySampler(model, reward, no_termination, particles, _gen(3))


def test_fixed_model_keeps_one_dealing_for_all_steps():
    """fixed_model: evaluate passes the same assignment to every horizon step; a new one per evaluate call."""
    model = _model(propagation="fixed_model")
    calls: list = []
    _recording_step(model, calls)
    sampler = _sampler(model)
    actions = torch.rand(6, 4, ACT, generator=_gen(1)) * 2 - 1
    sampler.evaluate(torch.zeros(OBS), actions)
    assert len(calls) == 4
    assert all(a is not None for a in calls)
    assert all(a is calls[0] for a in calls)
    first = calls[0].clone()
    calls.clear()
    sampler.evaluate(torch.zeros(OBS), actions)
    assert all(a is calls[0] for a in calls)
    assert not torch.equal(calls[0], first)


def test_random_model_draws_fresh_dealing_each_step():
    """random_model: evaluate passes no assignment, so step draws a fresh dealing each step."""
    model = _model(propagation="random_model")
    calls: list = []
    _recording_step(model, calls)
    drawn: list = []
    original_draw = model.draw_assignment

    def draw(n, generator):
        a = original_draw(n, generator)
        drawn.append(a)
        return a

    model.draw_assignment = draw
    sampler = _sampler(model)
    sampler.evaluate(torch.zeros(OBS), torch.rand(6, 4, ACT, generator=_gen(1)) * 2 - 1)
    assert calls == [None] * 4
    assert len(drawn) == 4
    members = [model.member_of_particle(a, 24) for a in drawn]
    assert any(not torch.equal(members[0], m) for m in members[1:])


def test_fixed_model_step_uses_given_assignment():
    """step with an explicit assignment uses it: same assignment + same noise state gives the same result."""
    model = _model(propagation="fixed_model")
    obs, act = _batch(10)
    assignment = model.draw_assignment(10, _gen(0))
    a, _ = model.step(obs, act, _gen(5), assignment=assignment)
    b, _ = model.step(obs, act, _gen(5), assignment=assignment)
    torch.testing.assert_close(a, b)
    other = model.draw_assignment(10, _gen(1))
    c, _ = model.step(obs, act, _gen(5), assignment=other)
    assert not torch.allclose(a, c)


def test_expectation_is_deterministic_mean_of_elites():
    """expectation: same output regardless of generator, equal to to_next_obs(mean over elites of member means)."""
    model = _model(propagation="expectation", ensemble_size=5, num_elites=3, no_delta_dims=(2,))
    model.elites.copy_(torch.tensor([0, 1, 4]))
    obs, act = _batch(8)
    a, dis = model.step(obs, act, _gen(0))
    b, _ = model.step(obs, act, _gen(123))
    assert dis is None
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    with torch.no_grad():
        mean, _ = model.predict_all_members(obs, act)
    expected = model.to_next_obs(obs, mean[[0, 1, 4]].mean(dim=0))
    torch.testing.assert_close(a, expected, atol=1e-6, rtol=1e-6)
    # Not the mean over all members (the elites matter).
    assert not torch.allclose(a, model.to_next_obs(obs, mean.mean(dim=0)), atol=1e-4)


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model"])
@pytest.mark.parametrize("num_elites,n", [(5, 20), (5, 7), (3, 10)])
def test_disagreement_path_matches_grouped_path(propagation, num_elites, n):
    """with_disagreement=True (fused all-member forward) samples the same next_obs as the grouped forward
    from identical generator states, and its disagreement is the unbiased variance across all members'
    means averaged over dims."""
    model = _model(propagation=propagation, ensemble_size=5, num_elites=num_elites)
    if num_elites < 5:
        model.elites.copy_(torch.tensor([0, 2, 3]))
    obs, act = _batch(n)
    assignment = None if propagation == "random_model" else model.draw_assignment(n, _gen(9))
    plain, none = model.step(obs, act, _gen(42), assignment=assignment)
    fused, dis = model.step(obs, act, _gen(42), assignment=assignment, with_disagreement=True)
    assert none is None
    torch.testing.assert_close(fused, plain, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        mean, _ = model.predict_all_members(obs, act)
    expected = mean.var(dim=0, unbiased=True).mean(dim=-1)
    assert dis.shape == (n,)
    torch.testing.assert_close(dis, expected, atol=1e-6, rtol=1e-5)
    # Hand-computed unbiased variance, to pin the formula down independently of torch.var.
    centred = mean - mean.mean(dim=0, keepdim=True)
    manual = (centred**2).sum(dim=0).div(mean.shape[0] - 1).mean(dim=-1)
    torch.testing.assert_close(dis, manual, atol=1e-6, rtol=1e-5)


def test_step_matches_manual_per_particle_sampling():
    """random_model step equals mean + exp(logvar/2) * noise of each particle's dealt member."""
    model = _model(propagation="random_model", ensemble_size=5, num_elites=3, no_delta_dims=(0,))
    model.elites.copy_(torch.tensor([1, 2, 4]))
    n = 8
    obs, act = _batch(n)
    gen = _gen(17)
    next_obs, _ = model.step(obs, act, gen)
    # Replay the same draws by hand.
    replay = _gen(17)
    assignment = model.draw_assignment(n, replay)
    if model._draws_native_noise(obs):  # kernels.standard_normal where the AVX-512 library runs
        from mbexplore.models import kernels

        noise = kernels.standard_normal(kernels.draw_noise_key(replay), (n, OBS))
    else:
        noise = torch.randn((n, OBS), generator=replay)
    members = model.member_of_particle(assignment, n)
    with torch.no_grad():
        mean, logvar = model.predict_all_members(obs, act)
    idx = torch.arange(n)
    pred = mean[members, idx] + torch.exp(0.5 * logvar[members, idx]) * noise
    torch.testing.assert_close(next_obs, model.to_next_obs(obs, pred), atol=1e-5, rtol=1e-5)


def test_expectation_disagreement():
    """expectation with_disagreement returns the same next_obs and the across-member variance."""
    model = _model(propagation="expectation")
    obs, act = _batch(6)
    a, _ = model.step(obs, act, _gen(0))
    b, dis = model.step(obs, act, _gen(0), with_disagreement=True)
    torch.testing.assert_close(a, b)
    with torch.no_grad():
        mean, _ = model.predict_all_members(obs, act)
    torch.testing.assert_close(dis, mean.var(dim=0, unbiased=True).mean(dim=-1))


@pytest.mark.parametrize("propagation", ["random_model", "fixed_model", "expectation"])
@pytest.mark.parametrize("with_disagreement", [False, True])
@pytest.mark.parametrize("num_elites", [None, 3])
@pytest.mark.parametrize("particles", [4, 7])  # below and above the 5 members (the grouped path / once per group)
@torch.inference_mode()  # as the planner runs it: the workspace path of the ensemble
def test_repeated_rows_give_the_plain_steps_result(propagation, with_disagreement, num_elites, particles):
    """`repeats` (the planner's first step) may run the members once per group of identical rows;
    every particle still gets its own member and noise, so the result is that of the plain step."""
    model = _model(propagation=propagation, num_elites=num_elites)
    candidates = 7
    obs = torch.randn(1, OBS, generator=_gen(0)).expand(candidates * particles, -1)
    action = (torch.rand(candidates, ACT, generator=_gen(1)) * 2 - 1).repeat_interleave(particles, dim=0)
    assignment = model.draw_assignment(candidates * particles, _gen(2)) if propagation == "fixed_model" else None
    plain, plain_var = model.step(obs, action, _gen(3), assignment=assignment, with_disagreement=with_disagreement)
    once, once_var = model.step(obs, action, _gen(3), assignment=assignment, with_disagreement=with_disagreement,
                                repeats=particles)
    torch.testing.assert_close(once, plain, rtol=1e-5, atol=1e-6)
    if with_disagreement:
        torch.testing.assert_close(once_var, plain_var, rtol=1e-5, atol=1e-8)
    else:
        assert once_var is None and plain_var is None
    if propagation != "expectation":  # the particles of a group differ (members, noise)
        assert not torch.allclose(once[0], once[1])


def test_repeats_must_divide_the_rows():
    model = _model()
    with pytest.raises(ValueError, match="groups of 4"):
        model.step(torch.zeros(6, OBS), torch.zeros(6, ACT), _gen(0), repeats=4)


def test_each_step_puts_the_particles_back_in_order_under_its_own_dealing():
    """Stepping with dealings A, B, A, B, B changed in place, an int32 copy of B, and an inference
    tensor (as the planner deals) each equals a fresh model's step with that dealing alone."""
    model = _model(propagation="fixed_model")
    obs, act = _batch(12)

    def fresh_step(assignment):
        return _model(propagation="fixed_model").step(obs, act, _gen(5), assignment=assignment.clone())[0]

    a = model.draw_assignment(12, _gen(0))
    b = model.draw_assignment(12, _gen(1))
    for dealing in (a, b, a, b):
        assert torch.equal(model.step(obs, act, _gen(5), assignment=dealing)[0], fresh_step(dealing))
    b.copy_(b.flip(0))  # the same tensor object, changed in place
    assert torch.equal(model.step(obs, act, _gen(5), assignment=b)[0], fresh_step(b))
    assert torch.equal(model.step(obs, act, _gen(5), assignment=b.int())[0], fresh_step(b))
    with torch.inference_mode():  # as the planner deals: inference tensors, no version counter
        c = model.draw_assignment(12, _gen(2))
        assert torch.equal(model.step(obs, act, _gen(5), assignment=c)[0], fresh_step(c))
        assert torch.equal(model.step(obs, act, _gen(5), assignment=c)[0], fresh_step(c))
