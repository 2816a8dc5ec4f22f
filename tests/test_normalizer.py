"""Unit tests for the input normalizer (mbexplore.models.normalizer)."""

from __future__ import annotations

import torch

from mbexplore.models.normalizer import Normalizer


def _data(n: int = 500) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    scale = torch.tensor([1.0, 10.0, 0.01, 300.0])
    shift = torch.tensor([0.0, -5.0, 2.0, 1000.0])
    return torch.randn(n, 4, generator=gen) * scale + shift


def test_round_trip():
    """denormalize(normalize(x)) == x after fitting."""
    norm = Normalizer(4)
    data = _data()
    norm.fit(data)
    z = norm.normalize(data)
    torch.testing.assert_close(norm.denormalize(z), data, atol=1e-3, rtol=1e-5)
    # Also for points that were not in the fitting data.
    other = torch.randn(10, 4, generator=torch.Generator().manual_seed(1)) * 50
    torch.testing.assert_close(norm.denormalize(norm.normalize(other)), other, atol=1e-3, rtol=1e-5)


def test_normalized_data_is_standardized():
    """Normalized training data has per-dim mean ~0 and std ~1."""
    norm = Normalizer(4)
    data = _data()
    norm.fit(data)
    z = norm.normalize(data).double()
    torch.testing.assert_close(z.mean(dim=0), torch.zeros(4, dtype=torch.float64), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(dim=0), torch.ones(4, dtype=torch.float64), atol=1e-4, rtol=0)
    # The statistics themselves are those of the data.
    torch.testing.assert_close(norm.mean[0], data.double().mean(0).float(), atol=1e-3, rtol=1e-5)


def test_std_is_the_sample_std_as_in_mbrl_lib():
    """The std divides by N - 1 (mbrl-lib's Normalizer takes torch's default std), not by N."""
    norm = Normalizer(1)
    norm.fit(torch.tensor([[0.0], [1.0], [2.0], [3.0]]))
    assert norm.mean.item() == 1.5
    torch.testing.assert_close(norm.std, torch.tensor([[(5.0 / 3.0) ** 0.5]]))  # population std: 1.118


def test_unfitted_normalizer_is_identity():
    """Before fit: mean 0, std 1, so normalize is the identity."""
    norm = Normalizer(3)
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(norm.normalize(x), x)


def test_constant_dimension_gets_std_one():
    """A constant dim gets std 1 (no division by zero): normalized to 0, finite, round-trips."""
    norm = Normalizer(3)
    data = _data()[:, :3].clone()
    data[:, 1] = 7.5
    norm.fit(data)
    assert norm.std[0, 1].item() == 1.0
    assert norm.mean[0, 1].item() == 7.5
    z = norm.normalize(data)
    assert torch.isfinite(z).all()
    assert torch.all(z[:, 1] == 0)
    torch.testing.assert_close(norm.denormalize(z), data, atol=1e-4, rtol=1e-5)
    # The other dims are still scaled.
    assert norm.std[0, 0].item() != 1.0


def test_single_sample_fit_is_finite():
    """Fitting on one sample gives std 1 everywhere (no NaN from a 1-sample std)."""
    norm = Normalizer(2)
    norm.fit(torch.tensor([[3.0, -1.0]]))
    assert torch.all(norm.std == 1.0)
    assert torch.isfinite(norm.normalize(torch.tensor([[0.0, 0.0]]))).all()
