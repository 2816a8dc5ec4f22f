"""The native fp32 forward (kernels.fp32_forward, avx512_planning.c) and fp32 planning on it.

The kernel tests run where the AVX-512 library builds (a Linux x86 CPU with AVX-512 F/BW/VL/DQ
and a C compiler) and are skipped elsewhere; the fallback tests run everywhere.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from mbexplore.models import kernels
from mbexplore.models.dynamics import DynamicsModel
from mbexplore.models.ensemble import GaussianEnsemble, NativeFp32Ensemble

STATUS = kernels.native_status()
needs_native = pytest.mark.skipif(not STATUS.available, reason=f"AVX-512 library unavailable here: {STATUS.reason}")


def _ensemble(in_size: int, out_size: int, hidden: int, layers: int, seed: int, activation: str = "silu",
              members: int = 5) -> GaussianEnsemble:
    """Weights with biases that matter (the initialization leaves them zero)."""
    gen = torch.Generator().manual_seed(seed)
    ensemble = GaussianEnsemble(in_size, out_size, ensemble_size=members, hidden_size=hidden,
                                num_hidden_layers=layers, activation=activation, generator=gen)
    with torch.no_grad():
        for layer in [*ensemble.hidden, ensemble.head]:
            layer.weight.mul_(2.0)
            layer.bias.normal_(std=0.3, generator=gen)
    return ensemble


def _native_inputs(ensemble: GaussianEnsemble):
    layers = [*ensemble.hidden, ensemble.head]
    packed = [kernels.pack_fp32_weight(layer.weight, layer.bias) for layer in layers]
    return [w for w, _ in packed], [b for _, b in packed], [layer.weight.shape[-1] for layer in layers]


def test_pack_fp32_weight_cuts_column_panels():
    gen = torch.Generator().manual_seed(0)
    weight, bias = torch.randn(2, 7, 200, generator=gen), torch.randn(2, 1, 200, generator=gen)
    packed, padded_bias = kernels.pack_fp32_weight(weight, bias)
    assert packed.shape == (2, 7 * 208) and padded_bias.shape == (2, 208)
    # columns 0-191 in full 48-wide panels, then 192-207 (192-199 real) in a 16-wide one
    for b, k, col in ((1, 3, 5), (0, 6, 70), (1, 0, 130), (1, 4, 199)):
        c0 = col // kernels.FP32_PANEL * kernels.FP32_PANEL
        width = min(kernels.FP32_PANEL, 208 - c0)
        assert packed[b, c0 * 7 + k * width + col - c0].item() == weight[b, k, col].item()
    last = packed[:, 192 * 7:].view(2, 7, 16)
    assert torch.all(last[:, :, 8:] == 0) and torch.equal(last[:, :, :8], weight[:, :, 192:])
    assert torch.equal(padded_bias[:, :200], bias[:, 0]) and torch.all(padded_bias[:, 200:] == 0)


@needs_native
@pytest.mark.parametrize("in_size,hidden,layers,out_size,rows,activation,broadcast", [
    (5, 200, 4, 4, 1403, "silu", False),    # the cart-pole planner: 1,403 rows end in a short strip and tile
    (24, 200, 4, 18, 101, "silu", True),    # half-cheetah's head (36 -> 48 columns); one input for all
    (7, 40, 2, 3, 5, "relu", False),         # fewer rows than a tile; a 48-column hidden layer
    (1, 16, 1, 1, 49, "silu", False),        # one input, one 16-column hidden layer, a 2-column head
    (3, 72, 3, 13, 97, "silu", False),       # 80 columns: a full panel and a 32-wide one; a 26-column head
])
def test_forward_equals_the_ensembles_fp32_forward(in_size, hidden, layers, out_size, rows, activation, broadcast):
    ensemble = _ensemble(in_size, out_size, hidden, layers, seed=rows, activation=activation)
    x = torch.randn(1 if broadcast else 5, rows, in_size, generator=torch.Generator().manual_seed(1))
    x = x.expand(5, -1, -1) if broadcast else x
    weights, biases, widths = _native_inputs(ensemble)
    with torch.inference_mode():
        want_mean, want_logvar = ensemble.forward_unclamped(x.contiguous())
        mean, logvar = kernels.fp32_forward(x, weights, biases, widths, activation, out_size)
    assert mean.shape == logvar.shape == (5, rows, out_size)
    scale = max(want_mean.abs().max().item(), want_logvar.abs().max().item())
    torch.testing.assert_close(mean, want_mean, rtol=0, atol=3e-6 * scale)
    torch.testing.assert_close(logvar, want_logvar, rtol=0, atol=3e-6 * scale)
    assert not torch.equal(mean[0], mean[1])  # each member its own weights


@needs_native
def test_forward_does_not_depend_on_the_thread_count():
    ensemble = _ensemble(5, 4, 200, 3, seed=3)
    x = torch.randn(5, 777, 5, generator=torch.Generator().manual_seed(2))
    weights, biases, widths = _native_inputs(ensemble)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = kernels.fp32_forward(x, weights, biases, widths, "silu", 4)
        torch.set_num_threads(max(2, threads))
        many = kernels.fp32_forward(x, weights, biases, widths, "silu", 4)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], many[0]) and torch.equal(one[1], many[1])


def _silu_through_the_kernel(values: torch.Tensor) -> torch.Tensor:
    """SiLU of each value, by a one-hidden-layer ensemble of identities: the hidden layer is
    silu(x I + 0), the head passes it through (x I + 0, exact). values: (N, 16) -> (N, 16)."""
    ensemble = GaussianEnsemble(16, 8, ensemble_size=1, hidden_size=16, num_hidden_layers=1)
    with torch.no_grad():
        for layer in (ensemble.hidden[0], ensemble.head):
            layer.weight.copy_(torch.eye(16).unsqueeze(0))
            layer.bias.zero_()
    weights, biases, widths = _native_inputs(ensemble)
    mean, logvar = kernels.fp32_forward(values.unsqueeze(0), weights, biases, widths, "silu", 8)
    return torch.cat([mean[0], logvar[0]], dim=1)


@needs_native
def test_silu_is_within_two_ulp_of_the_exact_value_over_its_range():
    """Where exp(-|x|) is a normal fp32 (|x| <= 87): within 2 units in the last place of the exact
    SiLU (measured 1.72; torch's fp32 SiLU 1.16); beyond, where fp32 itself has fewer bits, within
    1e-42 (torch's fp32 SiLU is off by up to 1e-38 there)."""
    gen = torch.Generator().manual_seed(4)
    values = torch.cat([torch.linspace(-110.0, 110.0, 16 * 4000), torch.randn(16 * 4000, generator=gen) * 4,
                        torch.tensor([0.0, -0.0, 1e-30, -1e-30, 88.0, -88.0, -87.0, 30.0] * 2)]).view(-1, 16)
    got = _silu_through_the_kernel(values).double()
    exact = F.silu(values.double())
    inside = (values.abs() <= 87) & (exact.abs() >= torch.finfo(torch.float32).tiny)
    ulps = (got - exact).abs() / (torch.finfo(torch.float32).eps * exact.abs().clamp_min(1e-300))
    assert ulps[inside].max().item() <= 2.0, ulps[inside].max().item()
    assert (got - exact)[~inside].abs().max().item() <= 1e-42
    assert torch.equal(got[values == 0], exact[values == 0])


@needs_native
def test_nan_stays_nan_and_stays_in_its_row():
    values = torch.randn(48, 16, generator=torch.Generator().manual_seed(5))
    values[7, 3] = float("nan")
    out = _silu_through_the_kernel(values)
    assert torch.isnan(out[7, 3])
    others = torch.ones(48, dtype=torch.bool)
    others[7] = False
    assert torch.isfinite(out[others]).all()


@needs_native
def test_forward_writes_into_row_chunks_of_one_array():
    """outputs=: the exploration planner's chunks write their rows of one (B, N, O) array."""
    ensemble = _ensemble(5, 4, 64, 2, seed=6)
    x = torch.randn(5, 300, 5, generator=torch.Generator().manual_seed(6))
    weights, biases, widths = _native_inputs(ensemble)
    whole = kernels.fp32_forward(x, weights, biases, widths, "silu", 4)
    mean, logvar = torch.full((5, 300, 4), float("nan")), torch.full((5, 300, 4), float("nan"))
    for rows in (slice(0, 128), slice(128, 300)):
        kernels.fp32_forward(x[:, rows].contiguous(), weights, biases, widths, "silu", 4, out=(mean[:, rows], logvar[:, rows]))
    assert torch.equal(mean, whole[0]) and torch.equal(logvar, whole[1])


@needs_native
def test_forward_refuses_what_it_cannot_take():
    ensemble = _ensemble(5, 4, 64, 2, seed=7)
    weights, biases, widths = _native_inputs(ensemble)
    x = torch.randn(5, 10, 5)
    with pytest.raises(ValueError, match="fp32 CPU"):
        kernels.fp32_forward(x.double(), weights, biases, widths, "silu", 4)
    with pytest.raises(ValueError, match="contiguous per member"):
        kernels.fp32_forward(torch.randn(5, 5, 10).transpose(1, 2), weights, biases, widths, "silu", 4)
    with pytest.raises(ValueError, match="pack_fp32_weight"):
        kernels.fp32_forward(torch.randn(5, 10, 6), weights, biases, widths, "silu", 4)  # 6 inputs, weights for 5
    with pytest.raises(ValueError, match="pack_fp32_weight"):
        kernels.fp32_forward(x[:3], weights, biases, widths, "silu", 4)  # weights of 5 members
    with pytest.raises(ValueError, match="2 x out_size"):
        kernels.fp32_forward(x, weights, biases, widths, "silu", 3)
    with pytest.raises(ValueError, match="one entry per layer"):
        kernels.fp32_forward(x, weights[:-1], biases, widths, "silu", 4)


@needs_native
def test_gather_fp32_equals_the_torch_path_bit_for_bit():
    gen = torch.Generator().manual_seed(8)
    obs_dim, action_dim = 4, 1
    model = DynamicsModel(GaussianEnsemble(obs_dim + action_dim, obs_dim, hidden_size=32, num_hidden_layers=2),
                          obs_dim, action_dim, lambda o: o)
    model.normalizer.fit(torch.randn(300, obs_dim + action_dim, generator=gen) * 2 + 0.5)
    raw = torch.randn(701, obs_dim + action_dim, generator=gen)
    dealing = model.draw_assignment(701, gen)  # 705 slots: 4 padding rows
    got = kernels.gather_model_input_fp32(raw, model.normalizer.mean, model.normalizer.std, dealing)
    x = model.normalizer.normalize(raw)
    want = torch.cat([x, x.new_zeros(dealing.numel() - 701, x.shape[1])]).index_select(0, dealing)
    assert torch.equal(got, want)
    with pytest.raises(ValueError, match="slots in"):
        kernels.gather_model_input_fp32(raw, model.normalizer.mean, model.normalizer.std, dealing + 10)


def _torch_gather(blocks, mean, std, dealing, bf16_width=None):
    """The torch path's concatenation, normalize, zero padding and dealing (and bf16 rounding, ones)."""
    x = (torch.cat(blocks, dim=-1) - mean) / std
    x = torch.cat([x, x.new_zeros(dealing.numel() - x.shape[0], x.shape[1])]).index_select(0, dealing)
    return x if bf16_width is None else F.pad(x.to(torch.bfloat16), (0, bf16_width - x.shape[1]), value=1.0)


@needs_native
@pytest.mark.parametrize("bf16_width", [None, 32, 48])
def test_gather_reads_column_blocks_where_they_are(bf16_width):
    """The input's blocks as a task's features give them (strided slices, new columns, one row
    broadcast to all particles) are laid side by side, normalized and dealt, as torch.cat and the
    torch path would, bit for bit; blocks straddle the kernel's 16-column chunks."""
    gen = torch.Generator().manual_seed(11)
    rows, obs_dim = 703, 18
    obs = torch.randn(rows, obs_dim, generator=gen) * 3
    action = torch.rand(rows, 6, generator=gen) * 2 - 1
    context = torch.randn(1, 2, generator=gen).expand(rows, -1)  # row stride 0
    blocks = [obs[:, 1:2], torch.sin(obs[:, 2:3]), torch.cos(obs[:, 2:3]), obs[:, 3:], context, obs[:, :0], action]
    width = sum(b.shape[1] for b in blocks)  # 26: two chunks, obs[:, 3:] across their border
    mean, std = torch.randn(width, generator=gen), torch.rand(width, generator=gen) + 0.2
    dealing = torch.cat([torch.randperm(rows, generator=gen), torch.arange(rows, 705)])
    dealing = dealing[torch.randperm(705, generator=gen)]
    if bf16_width is None:
        got = kernels.gather_model_input_fp32(blocks, mean, std, dealing)
    else:
        got = kernels.gather_model_input(blocks, mean, std, dealing, bf16_width)
    want = _torch_gather(blocks, mean, std, dealing, bf16_width)
    assert got.shape == want.shape and got.dtype == want.dtype and torch.equal(got, want)
    one = kernels.gather_model_input_fp32(torch.cat(blocks, dim=-1), mean, std, dealing)
    assert torch.equal(one, _torch_gather(blocks, mean, std, dealing))  # one (N, I) block, as before


@needs_native
def test_bf16_gather_rounds_as_torch_rounds_ties_and_nans():
    """Round to nearest even at exact ties (fp32 values halfway between two bf16 values), NaN
    stays NaN, infinities stay infinite: the values torch's .to(bfloat16) gives."""
    ties = torch.tensor([1.0 + 2.0**-8, 1.0 + 3 * 2.0**-8, -(1.0 + 2.0**-8), 3.0e38, -3.4e38, 1e-39])
    raw = torch.cat([ties, torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0])]).view(1, -1)
    raw = raw.expand(3, -1).contiguous()
    width = raw.shape[1]
    got = kernels.gather_model_input(raw, torch.zeros(width), torch.ones(width), torch.arange(3), 16)
    want = F.pad(raw.to(torch.bfloat16), (0, 16 - width), value=1.0)
    torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)
    assert got[0, 0] == 1.0 and got[0, 1] == 1.0 + 4 * 2.0**-8  # ties to the even neighbour


@needs_native
def test_gather_refuses_blocks_it_cannot_read():
    mean, std, dealing = torch.zeros(5), torch.ones(5), torch.arange(4)
    with pytest.raises(ValueError, match="one N"):
        kernels.gather_model_input_fp32([torch.zeros(4, 3), torch.zeros(5, 2)], mean, std, dealing)
    with pytest.raises(ValueError, match="fp32 CPU"):
        kernels.gather_model_input_fp32([torch.zeros(4, 3), torch.zeros(4, 2).double()], mean, std, dealing)
    with pytest.raises(ValueError, match="must have 3 values"):
        kernels.gather_model_input_fp32([torch.zeros(4, 3)], mean, std, dealing)
    with pytest.raises(ValueError, match="at least one block"):
        kernels.gather_model_input_fp32([], mean, std, dealing)
    with pytest.raises(ValueError, match="1 to 1024 columns"):
        kernels.gather_model_input_fp32(torch.zeros(4, 1025), torch.zeros(1025), torch.ones(1025), dealing)
    columns = torch.zeros(5, 4).t()  # (4, 5) with column-major rows: copied, then read
    got = kernels.gather_model_input_fp32([columns], mean, std, dealing)
    assert torch.equal(got, torch.zeros(4, 5))


def _model(propagation: str = "random_model", num_elites: int | None = None) -> DynamicsModel:
    gen = torch.Generator().manual_seed(9)
    obs_dim, action_dim = 6, 2
    model = DynamicsModel(_ensemble(obs_dim + action_dim, obs_dim, 64, 2, seed=9), obs_dim, action_dim, lambda o: o,
                          no_delta_dims=(1,), num_elites=num_elites, propagation=propagation)
    if num_elites == 3:
        model.elites = torch.tensor([4, 0, 2])
    model.normalizer.fit(torch.randn(500, obs_dim + action_dim, generator=gen) * 3 + 1)
    model.weights_changed()
    return model


@needs_native
def test_fp32_planning_runs_the_native_copy_unless_asked_for_torch():
    model = _model()
    assert isinstance(model._planning_ensemble, NativeFp32Ensemble)
    model.set_planning_dtype(torch.float32, kernel="torch")
    assert model._planning_ensemble is model.ensemble
    model.set_planning_dtype(torch.float32, kernel="auto")
    model.double()  # fp64 weights: the native forward would change what is computed
    assert model._planning_ensemble is model.ensemble


@needs_native
@pytest.mark.parametrize("num_elites,propagation", [(None, "random_model"), (3, "random_model"), (None, "fixed_model")])
def test_native_fp32_step_matches_torchs_layers(num_elites, propagation):
    """A dealt model step (and an all-member one with the disagreement) natively against the same
    model with planner.kernel=torch: the same random draws, values equal to fp32 rounding."""
    native_model = _model(propagation, num_elites)
    native_model.native_noise = False  # torch.randn's draws, as the torch branch's
    torch_model = copy.deepcopy(native_model)
    torch_model.set_planning_dtype(torch.float32, kernel="torch")
    gen = torch.Generator().manual_seed(10)
    obs, action = torch.randn(701, 6, generator=gen), torch.rand(701, 2, generator=gen) * 2 - 1
    fixed = native_model.draw_assignment(701, gen) if propagation == "fixed_model" else None
    assert native_model._kernel_deals(obs, action)
    with torch.inference_mode():
        for with_disagreement in (False, True):
            native, native_var = native_model.step(obs, action, torch.Generator().manual_seed(3), fixed, with_disagreement)
            via_torch, torch_var = torch_model.step(obs, action, torch.Generator().manual_seed(3), fixed, with_disagreement)
            torch.testing.assert_close(native, via_torch, rtol=1e-5, atol=1e-5)
            if with_disagreement:
                torch.testing.assert_close(native_var, torch_var, rtol=1e-4, atol=1e-7)
            assert not torch.equal(native[:, 1], obs[:, 1])  # a no-delta dim is predicted, not added to


@needs_native
def test_a_copy_made_where_the_library_is_missing_runs_the_ensemble(monkeypatch):
    model = _model()
    native = model._planning_ensemble
    x = torch.randn(5, 100, 8, generator=torch.Generator().manual_seed(11))
    with torch.inference_mode():
        want = native(x)
        monkeypatch.setattr(kernels, "native_status", lambda: kernels.KernelStatus(False, "pretended"))
        fallback = copy.deepcopy(native)
        assert not fallback.native_forward
        got = fallback(x)
        exact = model.ensemble(x)
    assert torch.equal(got[0], exact[0]) and torch.equal(got[1], exact[1])
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-5)


def test_no_native_copy_where_the_library_is_missing(monkeypatch):
    """Runs on any machine: where the library is unavailable fp32 planning is torch's ensemble."""
    monkeypatch.setattr(kernels, "native_status", lambda: kernels.KernelStatus(False, "pretended", None, False))
    model = _model()
    assert model._planning_ensemble is model.ensemble
    assert not NativeFp32Ensemble.supports(model.ensemble)
    with pytest.raises(ValueError, match="pretended"):
        NativeFp32Ensemble(model.ensemble)


def test_a_cpu_without_avx512_is_reported_not_raised(monkeypatch):
    monkeypatch.setattr(kernels.platform, "system", lambda: "Linux")
    monkeypatch.setattr(kernels.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(kernels, "cpu_flags", lambda: {"avx2", "fma"})
    status = kernels._load_native()
    assert not status.available and not status.cpu_supported and "avx512f" in status.reason


@needs_native
def test_the_planning_copy_follows_weights_changed_in_place_and_a_fresh_model_uses_it():
    gen = torch.Generator().manual_seed(12)
    model = DynamicsModel(_ensemble(8, 6, 64, 2, seed=12), 6, 2, lambda o: o)  # no weights_changed() called
    model.normalizer.fit(torch.randn(200, 8, generator=gen))
    assert isinstance(model._planning_ensemble, NativeFp32Ensemble)
    model.native_noise = False  # torch.randn's draws, so the torch branch's values can be compared
    obs, action = torch.randn(300, 6, generator=gen), torch.rand(300, 2, generator=gen)
    with torch.inference_mode():
        before, _ = model.step(obs, action, torch.Generator().manual_seed(1))
    with torch.no_grad():
        model.ensemble.head.bias.add_(0.5)  # in place: the version counter moves
        model.ensemble.load_state_dict(model.ensemble.state_dict())  # a direct load does too
    reference = copy.deepcopy(model)
    reference.set_planning_dtype(torch.float32, kernel="torch")
    with torch.inference_mode():
        after, _ = model.step(obs, action, torch.Generator().manual_seed(1))
        want, _ = reference.step(obs, action, torch.Generator().manual_seed(1))
    assert (after - before).abs().max().item() > 0.1
    torch.testing.assert_close(after, want, rtol=1e-5, atol=1e-5)


@needs_native
def test_frozen_weights_checks_the_copy_once_on_entry():
    """Inside frozen_weights() (one planner evaluation) the copy is not checked again; on entry
    and after the block it is, so a change made before the block is planned with."""
    model = DynamicsModel(_ensemble(8, 6, 64, 2, seed=14), 6, 2, lambda o: o)
    first = model._planning_ensemble
    with torch.no_grad():
        model.ensemble.head.bias.add_(0.5)
    with model.frozen_weights():
        entered = model._planning_ensemble
        assert entered is not first  # rebuilt on entry: the change came before the block
        with torch.no_grad():
            model.ensemble.head.bias.add_(0.5)
        assert model._planning_ensemble is entered  # the promise: no check inside
        with model.frozen_weights():  # nested: checks on its own entry
            assert model._planning_ensemble is not entered
    assert not model._weights_frozen
    model.weights_changed()
    with model.frozen_weights():
        assert model._planning_copy  # weights_changed drops it; entry builds it again


@needs_native
def test_a_planner_evaluation_keys_the_copy_once(monkeypatch):
    from mbexplore.planning.trajectory_sampling import TrajectorySampler
    from mbexplore.tasks.base import no_termination

    model = DynamicsModel(_ensemble(8, 6, 32, 2, seed=15), 6, 2, lambda o: o)
    calls = []
    original = DynamicsModel._weights_key
    monkeypatch.setattr(DynamicsModel, "_weights_key", lambda self: (calls.append(1), original(self))[1])
    sampler = TrajectorySampler(model, lambda a, o: o[:, :1], no_termination, 4, torch.Generator().manual_seed(0))
    sampler.evaluate(torch.zeros(6), torch.zeros(10, 7, 2))  # 7 model steps
    assert len(calls) <= 2  # built (or checked) on entry, not at each step


@needs_native
def test_an_int32_dealing_takes_the_native_step_too():
    model = _model("fixed_model")
    gen = torch.Generator().manual_seed(13)
    obs, action = torch.randn(12, 6, generator=gen), torch.rand(12, 2, generator=gen)
    dealing = model.draw_assignment(12, gen)
    with torch.inference_mode():
        as_int64, _ = model.step(obs, action, torch.Generator().manual_seed(2), assignment=dealing)
        as_int32, _ = model.step(obs, action, torch.Generator().manual_seed(2), assignment=dealing.int())
    assert torch.equal(as_int64, as_int32)


def test_an_activation_the_kernel_lacks_plans_with_torch_and_says_nothing(recwarn):
    from mbexplore.models.ensemble import KernelFallbackWarning

    model = DynamicsModel(_ensemble(8, 6, 32, 2, seed=14, activation="tanh"), 6, 2, lambda o: o)
    assert model._planning_ensemble is model.ensemble
    assert not [w for w in recwarn if w.category is KernelFallbackWarning]


@needs_native
def test_standard_normal_is_standard_normal_and_a_function_of_key_and_index():
    key, other_key = torch.tensor([12345]), torch.tensor([-2**63 + 12345])
    z = kernels.standard_normal(key, (1000, 1000)).double().flatten()
    n = z.numel()
    assert abs(z.mean().item()) < 5 / n**0.5 and abs(z.var().item() - 1) < 5 * (2 / n) ** 0.5
    assert abs(((z - z.mean()) ** 4).mean().item() / z.var().item() ** 2 - 3) < 0.05
    ordered, _ = torch.sort(z)
    cdf = torch.special.ndtr(ordered)
    i = torch.arange(1, n + 1, dtype=torch.float64)
    ks = torch.maximum(i / n - cdf, cdf - (i - 1) / n).max().item()
    assert ks * n**0.5 < 1.63  # Kolmogorov-Smirnov at the 1% level
    assert abs(torch.corrcoef(torch.stack([z[:-1], z[1:]]))[0, 1].item()) < 5 / n**0.5
    other = kernels.standard_normal(other_key, (1000, 1000)).double().flatten()
    assert abs(torch.corrcoef(torch.stack([z, other]))[0, 1].item()) < 5 / n**0.5
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert torch.equal(kernels.standard_normal(key, (1000, 1000)).double().flatten(), z)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(kernels.standard_normal(key, (77,)), kernels.standard_normal(key, (1000,))[:77])
    with pytest.raises(ValueError, match="key must be"):
        kernels.standard_normal(12345, (3,))


@needs_native
def test_sampling_pass_draws_the_keys_normals():
    """noise_key: the pass's own draws are standard_normal(key)'s values, bit for bit."""
    gen = torch.Generator().manual_seed(16)
    particles, out_size = 703, 6
    model = _model()
    dealing = model.draw_assignment(particles, gen)
    mean, raw = torch.randn(dealing.numel(), out_size, generator=gen), torch.randn(dealing.numel(), out_size, generator=gen)
    obs = torch.randn(particles, out_size, generator=gen)
    delta, low, high = torch.tensor([1, 0, 1, 1, 0, 1], dtype=torch.bool), torch.full((6,), -10.0), torch.full((6,), 0.5)
    key = kernels.draw_noise_key(gen)
    drawn = kernels.sample_next_obs(mean, raw, dealing, None, obs, delta, low, high, noise_key=key)
    given = kernels.sample_next_obs(mean, raw, dealing, kernels.standard_normal(key, (particles, out_size)), obs, delta,
                                    low, high)
    assert torch.equal(drawn, given)
    with pytest.raises(ValueError, match="noise or noise_key"):
        kernels.sample_next_obs(mean, raw, dealing, given, obs, delta, low, high, noise_key=key)
    with pytest.raises(ValueError, match="noise_key must be"):
        kernels.sample_next_obs(mean, raw, dealing, None, obs, delta, low, high)


@needs_native
def test_a_native_noise_step_is_seeded_and_unbiased():
    """With native_noise (the default) a step is a function of the generator's seed, and its
    particles' deviations from their members' means, in units of their standard deviations, are
    standard normal."""
    model = _model()
    gen = torch.Generator().manual_seed(17)
    obs = torch.randn(1, 6, generator=gen).expand(4000, -1).contiguous()
    action = torch.rand(1, 2, generator=gen).expand(4000, -1).contiguous()
    with torch.inference_mode():
        first, _ = model.step(obs, action, torch.Generator().manual_seed(5))
        again, _ = model.step(obs, action, torch.Generator().manual_seed(5))
        other, _ = model.step(obs, action, torch.Generator().manual_seed(6))
        model.native_noise = False
        via_randn, _ = model.step(obs, action, torch.Generator().manual_seed(5))
        mean, logvar = model.predict_all_members(obs[:1], action[:1], planning=True)
    assert torch.equal(first, again) and not torch.equal(first, other) and not torch.equal(first, via_randn)
    # every particle starts from the same state: member k's particles spread around member k's mean
    member = model.member_of_particle(model.draw_assignment(4000, torch.Generator().manual_seed(5)), 4000)
    target = torch.where(model.delta_mask, first - obs, first)
    z = (target - mean[member, 0]) / torch.exp(0.5 * logvar[member, 0])
    assert abs(z.mean().item()) < 0.05 and abs(z.std().item() - 1) < 0.05


def test_halfcheetah_features_come_as_blocks_and_concatenate_to_the_transform():
    """HalfCheetah's transform (drop obs[0], the angle obs[2] as sin and cos) as column blocks: the
    model's raw input from them is the concatenation the transform and torch.cat give."""
    from mbexplore.tasks.base import ObsFeatureBlocks
    from mbexplore.tasks.halfcheetah import halfcheetah_feature_blocks, halfcheetah_obs_to_model_input

    obs = torch.randn(9, 18, generator=torch.Generator().manual_seed(12)) * 4
    want = torch.cat([obs[:, 1:2], torch.sin(obs[:, 2:3]), torch.cos(obs[:, 2:3]), obs[:, 3:]], dim=-1)
    assert isinstance(halfcheetah_obs_to_model_input, ObsFeatureBlocks)
    assert torch.equal(halfcheetah_obs_to_model_input(obs), want)
    assert [b.shape[1] for b in halfcheetah_feature_blocks(obs)] == [1, 1, 1, 15]
    assert "halfcheetah_feature_blocks" in repr(halfcheetah_obs_to_model_input)
    model = DynamicsModel(GaussianEnsemble(24, 18, hidden_size=16, num_hidden_layers=1), 18, 6,
                          halfcheetah_obs_to_model_input)
    action = torch.rand(9, 6)
    assert torch.equal(model.raw_input(obs, action), torch.cat([want, action], dim=-1))
    blocks = model.raw_input_blocks(obs, action)
    assert len(blocks) == 5 and blocks[-1] is action
    identity = DynamicsModel(GaussianEnsemble(24, 18, hidden_size=16, num_hidden_layers=1), 18, 6, lambda o: o)
    assert [b is t for b, t in zip(identity.raw_input_blocks(obs, action), (obs, action))] == [True, True]


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_a_native_step_on_feature_blocks_matches_the_torch_step(dtype):
    """A dealt native step whose input comes from HalfCheetah's feature blocks against the same
    model planning with torch's kernels (fp32) or the torch branch on the same forward (bf16)."""
    from mbexplore.tasks.halfcheetah import halfcheetah_obs_to_model_input

    if dtype == torch.bfloat16 and not kernels.amx_bf16_status().available:
        pytest.skip(f"AMX kernel unavailable here: {kernels.amx_bf16_status().reason}")
    gen = torch.Generator().manual_seed(13)
    model = DynamicsModel(_ensemble(24, 18, 64, 2, seed=13), 18, 6, halfcheetah_obs_to_model_input,
                          no_delta_dims=(0,))
    model.normalizer.fit(torch.randn(500, 24, generator=gen) * 2 + 0.5)
    model.set_planning_dtype(dtype)
    model.native_noise = False
    obs, action = torch.randn(403, 18, generator=gen) * 2, torch.rand(403, 6, generator=gen) * 2 - 1
    assert model._kernel_deals(obs, action)
    reference = copy.deepcopy(model)
    if dtype == torch.float32:
        reference.set_planning_dtype(torch.float32, kernel="torch")
    else:
        reference._kernel_deals = lambda obs, action: False  # the torch ops around the same AMX forward
    with torch.inference_mode():
        native, _ = model.step(obs, action, torch.Generator().manual_seed(3))
        via_torch, _ = reference.step(obs, action, torch.Generator().manual_seed(3))
    torch.testing.assert_close(native, via_torch, rtol=1e-5, atol=1e-5)


def _exact_sample(mean, raw, dealing, noise, obs, delta, low, high):
    """DynamicsModel.step's sampling for a dealing in float64 (the soft clamp, the sample, the
    delta), each value's standard-deviation term |sd z|, and its clamped log-variance."""
    from mbexplore.models.ensemble import soft_clamp_logvar

    slot = torch.empty_like(dealing).index_copy_(0, dealing, torch.arange(dealing.numel()))[:obs.shape[0]]
    logvar = soft_clamp_logvar(raw[slot].double(), low.double(), high.double())
    sd = torch.exp(0.5 * logvar)
    prediction = mean[slot].double() + sd * noise.double()
    return torch.where(delta, obs.double() + prediction, prediction), (sd * noise.double()).abs(), logvar


@needs_native
@pytest.mark.parametrize("out_size,low,high,ulps", [
    (4, -10.0, 0.5, 4),   # cart-pole's rows, the closed-form standard deviation
    (18, -10.0, 0.5, 4),  # half-cheetah's: rows across 16-value vectors and 16-particle blocks
    (7, -60.0, 0.5, 32),  # high - low past 40: the clamp's own formula (its softplus series)
    (5, -170.0, -140.0, 32),  # low below -160: the clamp's own formula too
])
def test_sampling_pass_is_the_exact_sample_to_a_few_ulp(out_size, low, high, ulps):
    """The pass against the same sample in float64, for a padded dealing of a particle count that
    leaves a short last block, raw log-variances far past both bounds, infinite and NaN: each
    value within ``ulps`` units in the last place of its sd * z term (torch's fp32
    exp(0.5 clamp(raw)) is within 5 of the exact standard deviation, the closed form's within 3),
    widened by the log-variance's own fp32 rounding (|logvar| / 2 ulp of sd), plus the fp32
    rounding of the sums."""
    gen = torch.Generator().manual_seed(out_size)
    particles = 1003
    group = -(-particles // 5)
    dealing = torch.cat([torch.randperm(particles, generator=gen), torch.arange(particles, 5 * group)])
    dealing = dealing[torch.randperm(dealing.numel(), generator=gen)]
    mean = torch.randn(dealing.numel(), out_size, generator=gen)
    raw = torch.randn(dealing.numel(), out_size, generator=gen) * 8 - 3
    raw.view(-1)[:4] = torch.tensor([float("inf"), -float("inf"), float("nan"), 1e30])
    obs, noise = torch.randn(particles, out_size, generator=gen), torch.randn(particles, out_size, generator=gen)
    delta = torch.rand(out_size, generator=gen) < 0.7
    lo, hi = torch.full((out_size,), low), torch.full((out_size,), high)
    got = kernels.sample_next_obs(mean, raw, dealing, noise, obs, delta, lo, hi).double()
    want, sd_term, logvar = _exact_sample(mean, raw, dealing, noise, obs, delta, lo, hi)
    eps = torch.finfo(torch.float32).eps
    slot = torch.empty_like(dealing).index_copy_(0, dealing, torch.arange(dealing.numel()))[:particles]
    sums = mean[slot].double().abs() + torch.where(delta, obs.double().abs(), 0.0) + want.abs()
    assert torch.isnan(got).sum() == torch.isnan(want).sum() == 1
    assert torch.isnan(got).eq(torch.isnan(want)).all()
    finite = ~torch.isnan(want)
    error = (got - want).abs()[finite]
    bound = ulps * eps * sd_term * (1 + 0.5 * logvar.abs()) + eps * sums
    assert (error <= bound[finite]).all(), (error / bound[finite]).max()
