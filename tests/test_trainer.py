"""Unit tests for EnsembleTrainer: learning, validation split, early stopping, elites, determinism."""

from __future__ import annotations

import numpy as np
import torch

from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble
from mbexplore.models.trainer import EnsembleTrainer, FitResult
from mbexplore.tasks.base import identity_obs

OBS, ACT = 3, 1


def _model(ensemble_size: int = 3, num_elites: int | None = None, seed: int = 0) -> DynamicsModel:
    ens = GaussianEnsemble(
        OBS + ACT, OBS, ensemble_size=ensemble_size, hidden_size=32, num_hidden_layers=2,
        generator=torch.Generator().manual_seed(seed),
    )
    return DynamicsModel(ens, OBS, ACT, identity_obs, num_elites=num_elites)


def _linear_data(n: int = 200, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """next = obs + obs @ M + a @ Bm, a small linear system."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=gen)
    action = torch.rand(n, ACT, generator=gen) * 2 - 1
    m = torch.tensor([[0.0, 0.1, 0.0], [-0.1, 0.0, 0.2], [0.05, 0.0, -0.1]])
    bm = torch.tensor([[0.3, -0.2, 0.5]])
    next_obs = obs + obs @ m + action @ bm + 0.01 * torch.randn(n, OBS, generator=gen)
    return obs, action, next_obs


@torch.no_grad()
def _member_mse(model: DynamicsModel, obs, action, next_obs) -> torch.Tensor:
    """Per-member MSE of the predicted mean target under the model's current normalizer: (B,)."""
    mean, _ = model.predict_all_members(obs, action)
    return ((mean - model.target(obs, next_obs)) ** 2).mean(dim=(1, 2))


def test_fit_reduces_validation_score():
    """Fitting lowers the mean member MSE below the untrained model's, and further over repeated fits."""
    model = _model()
    obs, action, next_obs = _linear_data()
    model.normalizer.fit(model.raw_input(obs, action))
    untrained = _member_mse(model, obs, action, next_obs).mean().item()
    trainer = EnsembleTrainer(model, lr=3e-3, batch_size=64, num_epochs=5, patience=100, improvement_threshold=0.0)
    rng = np.random.default_rng(0)
    scores = []
    for _ in range(3):
        result = trainer.fit(obs, action, next_obs, rng)
        assert isinstance(result, FitResult)
        assert np.isfinite(result.train_loss)
        scores.append(result.val_score)
    assert scores[0] < 0.5 * untrained
    assert scores[-1] < scores[0]
    assert scores[-1] < 0.1 * untrained
    # val_score is the mean member MSE on the evaluation data (all data when validation_ratio == 0).
    np.testing.assert_allclose(scores[-1], _member_mse(model, obs, action, next_obs).mean().item(), rtol=1e-4)


def test_validation_split_sizes():
    """validation_ratio > 0 holds out int(N * ratio) transitions; the rest are training data."""
    obs, action, next_obs = _linear_data(n=103)
    for ratio in (0.2, 0.3, 0.0):
        model = _model()
        trainer = EnsembleTrainer(model, batch_size=64, num_epochs=1, validation_ratio=ratio)
        result = trainer.fit(obs, action, next_obs, np.random.default_rng(0))
        assert result.num_val == int(103 * ratio)
        assert result.num_train == 103 - int(103 * ratio)


def test_early_stopping_after_patience():
    """patience=1 with an unreachable improvement threshold stops after exactly one epoch."""
    model = _model()
    obs, action, next_obs = _linear_data(n=100)
    trainer = EnsembleTrainer(model, batch_size=32, num_epochs=10, patience=1, improvement_threshold=1e9)
    result = trainer.fit(obs, action, next_obs, np.random.default_rng(0))
    assert result.epochs == 1


def test_early_stopping_patience_counts_epochs():
    """patience=3 with no improvement ever stops after exactly three epochs; without stopping all epochs run."""
    obs, action, next_obs = _linear_data(n=100)
    trainer = EnsembleTrainer(_model(), batch_size=32, num_epochs=10, patience=3, improvement_threshold=1e9)
    assert trainer.fit(obs, action, next_obs, np.random.default_rng(0)).epochs == 3
    trainer = EnsembleTrainer(_model(), batch_size=32, num_epochs=4, patience=100)
    assert trainer.fit(obs, action, next_obs, np.random.default_rng(0)).epochs == 4


def test_elites_are_the_best_members():
    """After fit, model.elites holds the num_elites members with the lowest evaluation MSE, unique and sorted."""
    model = _model(ensemble_size=5, num_elites=3)
    obs, action, next_obs = _linear_data(n=200)
    trainer = EnsembleTrainer(model, lr=3e-3, batch_size=64, num_epochs=3, patience=100)
    trainer.fit(obs, action, next_obs, np.random.default_rng(1))
    # Cripple two members so the ranking is unambiguous, then refit with a negligible learning rate.
    with torch.no_grad():
        for m in (0, 3):
            model.ensemble.head.bias[m, 0, :OBS] += 5.0
    trainer = EnsembleTrainer(model, lr=1e-8, batch_size=64, num_epochs=1, patience=100)
    trainer.fit(obs, action, next_obs, np.random.default_rng(2))
    elites = model.elites.tolist()
    assert len(elites) == 3 == model.num_elites
    assert len(set(elites)) == 3
    assert elites == sorted(elites)
    scores = _member_mse(model, obs, action, next_obs)
    assert set(elites) == set(torch.argsort(scores)[:3].tolist())
    assert 0 not in elites and 3 not in elites


def test_fit_is_deterministic():
    """Two fresh models with the same init seed, fitted with the same numpy seed, end with identical weights."""
    obs, action, next_obs = _linear_data(n=150)
    states, results = [], []
    for _ in range(2):
        model = _model(ensemble_size=4, num_elites=2, seed=5)
        trainer = EnsembleTrainer(model, batch_size=32, num_epochs=3, validation_ratio=0.2)
        results.append(trainer.fit(obs, action, next_obs, np.random.default_rng(123)))
        states.append(model.state_dict())
    assert states[0].keys() == states[1].keys()
    for key in states[0]:
        assert torch.equal(states[0][key], states[1][key]), key
    assert results[0].val_score == results[1].val_score
    assert results[0].train_loss == results[1].train_loss
    # A different numpy seed gives a different fit (the seed really matters).
    model = _model(ensemble_size=4, num_elites=2, seed=5)
    EnsembleTrainer(model, batch_size=32, num_epochs=3, validation_ratio=0.2).fit(
        obs, action, next_obs, np.random.default_rng(124)
    )
    assert not torch.equal(model.state_dict()["ensemble.head.weight"], states[0]["ensemble.head.weight"])


def test_fit_refits_normalizer():
    """fit refits the input statistics on all data."""
    model = _model()
    obs, action, next_obs = _linear_data(n=100)
    obs = obs * 4 + 2
    EnsembleTrainer(model, batch_size=64, num_epochs=1).fit(obs, action, next_obs, np.random.default_rng(0))
    raw = model.raw_input(obs, action)
    torch.testing.assert_close(model.normalizer.mean, raw.mean(dim=0, keepdim=True), atol=1e-4, rtol=1e-4)


def test_fit_records_the_target_scale_for_the_normalized_disagreement():
    """The normalized-variance option divides deltas by the std of the training targets per dim
    (a constant dim keeps scale 1); the thesis's raw variance is unchanged by it."""
    model = _model()
    obs, action, next_obs = _linear_data(n=150)
    next_obs = next_obs.clone()
    next_obs[:, 1] = obs[:, 1] * 1.0 + (next_obs[:, 1] - obs[:, 1]) * 40  # one dim on a 40x larger scale
    next_obs[:, 2] = obs[:, 2]  # a dim that never changes: its delta has std 0
    EnsembleTrainer(model, batch_size=64, num_epochs=1).fit(obs, action, next_obs, np.random.default_rng(0))
    deltas = (next_obs - obs).double().numpy()
    expected = deltas.std(axis=0)
    expected[2] = 1.0
    np.testing.assert_allclose(model.target_scale.numpy(), expected, rtol=1e-5)
    raw = model.disagreement(obs, action)
    model.normalize_disagreement = True
    means, _ = model.predict_all_members(obs, action)
    scaled = (means / model.target_scale).var(dim=0, unbiased=True).mean(dim=-1)  # eq. 3.1 on scaled deltas
    torch.testing.assert_close(model.disagreement(obs, action), scaled, rtol=1e-4, atol=1e-8)
    assert not torch.allclose(raw, scaled)


def test_an_improving_epoch_moves_every_members_best_as_mbrl_lib_does(monkeypatch):
    """Scores [1, 1] -> [0.9, 0.995] -> [0.9, 0.986]: after epoch 1 member 2's best is 0.995, so epoch 2
    (0.9% better) is no improvement and the weights of epoch 1 are restored. Keeping member 2's best at
    1.0 counted epoch 2 as 1.4% better and restored its weights instead."""
    import mbexplore.models.trainer as trainer_module

    model = _model(ensemble_size=2)
    obs, action, next_obs = _linear_data(n=64)
    trainer = EnsembleTrainer(model, batch_size=32, num_epochs=2, patience=10, improvement_threshold=0.01)
    sequence = iter([[1.0, 1.0], [0.9, 0.995], [0.9, 0.986], [0.9, 0.99]])  # before, epoch 1, epoch 2, final
    monkeypatch.setattr(trainer, "_scores", lambda x, y: torch.tensor(next(sequence), dtype=torch.float64))
    import copy
    import types

    saved = []  # the trainer's own deepcopy calls: one per kept best state
    monkeypatch.setattr(trainer_module, "copy", types.SimpleNamespace(
        deepcopy=lambda obj: saved.append(copy.deepcopy(obj)) or saved[-1]))
    trainer.fit(obs, action, next_obs, np.random.default_rng(0))
    assert len(saved) == 1  # only epoch 1's weights were kept as the best
    final = model.ensemble.state_dict()
    assert saved[0].keys() == final.keys()
    assert all(torch.equal(saved[0][k], final[k]) for k in final)  # and they are what the model ends with


def test_without_bootstrap_every_member_trains_on_the_same_data(monkeypatch):
    """bootstrap=False: each member's batches are the whole training split in one order (PETS
    without its bootstrap); with it, each member draws its own resample."""
    model = _model(ensemble_size=3)
    obs, action, next_obs = _linear_data(n=48)
    real = model.ensemble.gaussian_nll
    seen = {False: [], True: []}
    for bootstrap in (False, True):
        monkeypatch.setattr(model.ensemble, "gaussian_nll",
                            lambda x, y, b=bootstrap: seen[b].append(x.detach().clone()) or real(x, y))
        EnsembleTrainer(model, batch_size=16, num_epochs=1, patience=5, bootstrap=bootstrap).fit(
            obs, action, next_obs, np.random.default_rng(0))
    assert seen[False] and all(torch.equal(x[0], x[m]) for x in seen[False] for m in (1, 2))  # (B, b, in)
    assert any(not torch.equal(x[0], x[1]) for x in seen[True])
