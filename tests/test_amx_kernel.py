"""The native bf16 AMX layer (mbexplore.models.kernels) and its use by the planning copy.

The kernel tests run where the kernel builds (a Linux x86 CPU with AMX-BF16 and a C
compiler) and are skipped elsewhere; the fallback tests run everywhere.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import pytest

from mbexplore.models import kernels
from mbexplore.models.ensemble import FoldedBiasEnsemble, GaussianEnsemble

STATUS = kernels.amx_bf16_status()
needs_kernel = pytest.mark.skipif(not STATUS.available, reason=f"AMX kernel unavailable here: {STATUS.reason}")


def _reference(x: torch.Tensor, weight: torch.Tensor, activation: str, ones_column: int) -> torch.Tensor:
    """The layer in fp32 from the same bf16 operands, rounded once to bf16."""
    y = torch.bmm(x.float(), weight.float())
    y = {"none": lambda v: v, "silu": F.silu, "relu": F.relu}[activation](y)
    if ones_column >= 0:
        y[..., ones_column] = 1.0
    return y.to(torch.bfloat16)


@needs_kernel
@pytest.mark.parametrize("activation", ["none", "silu", "relu"])
@pytest.mark.parametrize("batch,rows,k,n", [
    (5, 700, 224, 224),   # the planner's hidden layer
    (5, 100, 8, 224),     # the first layer: k < 32, one short k block
    (3, 37, 64, 48),      # a last strip of 5 rows; n / 16 odd (a single last column tile)
    (2, 16, 32, 16),      # one tile of everything
    (1, 1, 2, 32),        # one row
])
def test_layer_equals_the_fp32_layer_rounded_once(activation, batch, rows, k, n):
    gen = torch.Generator().manual_seed(rows + k)
    x = torch.randn(batch, rows, k, generator=gen).bfloat16()
    weight = (torch.randn(batch, k, n, generator=gen) * k ** -0.5).bfloat16()
    ones = n - 3 if activation != "none" else -1
    got = kernels.amx_bf16_layer(x, kernels.pack_weight(weight), n, activation, ones)
    want = _reference(x, weight, activation, ones)
    assert got.shape == (batch, rows, n) and got.dtype == torch.bfloat16
    # fp32 sums in another order (absolute errors ~1e-6, which decide the rounding of values
    # near zero), and SiLU with a < 6e-5 relative error (~0.3% of values round the other way):
    # one bf16 ulp (at most 2^-7 relative) on a few values, equal elsewhere.
    diff = (got.float() - want.float()).abs()
    assert torch.all(diff <= want.float().abs() * 2.0 ** -7 + 1e-4), diff.max()
    assert (diff > 0).float().mean().item() < 0.01
    if ones >= 0:
        assert torch.all(got[..., ones] == 1.0)


@needs_kernel
def test_layer_reads_one_input_for_all_members_and_writes_into_out():
    gen = torch.Generator().manual_seed(1)
    shared = torch.randn(96, 32, generator=gen).bfloat16()
    weight = (torch.randn(4, 32, 64, generator=gen) * 0.2).bfloat16()
    packed = kernels.pack_weight(weight)
    out = torch.full((4, 96, 64), float("nan"), dtype=torch.bfloat16)
    got = kernels.amx_bf16_layer(shared.unsqueeze(0).expand(4, -1, -1), packed, 64, "silu", out=out)
    assert got.data_ptr() == out.data_ptr()
    assert torch.equal(got, kernels.amx_bf16_layer(shared.expand(4, -1, -1).contiguous(), packed, 64, "silu"))
    assert not torch.isnan(out).any()


@needs_kernel
def test_layer_does_not_depend_on_the_thread_count():
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(5, 301, 224, generator=gen).bfloat16()
    packed = kernels.pack_weight((torch.randn(5, 224, 224, generator=gen) * 0.07).bfloat16())
    threads = torch.get_num_threads()
    try:
        results = []
        for count in (1, 2, 3):
            torch.set_num_threads(count)
            results.append(kernels.amx_bf16_layer(x, packed, 224, "silu", 200))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(results[0], r) for r in results[1:])


@needs_kernel
def test_layer_refuses_shapes_it_cannot_run():
    x = torch.zeros(2, 10, 40, dtype=torch.bfloat16)  # k = 40: neither < 32 nor a multiple of 32
    with pytest.raises(ValueError, match="shapes do not fit"):
        kernels.amx_bf16_layer(x, torch.zeros(2, 2, 1, 16, 16, 2, dtype=torch.bfloat16), 16)
    with pytest.raises(ValueError, match="bf16"):
        kernels.amx_bf16_layer(x.float(), torch.zeros(2, 2, 1, 16, 16, 2, dtype=torch.bfloat16), 16)
    with pytest.raises(ValueError, match="multiple of 16"):
        kernels.pack_weight(torch.zeros(2, 32, 20))


def test_pack_weight_lays_out_vnni_tiles():
    """Tile (k block, n tile), row r, column c holds the pair w[32 kb + 2r + (0, 1), 16 nt + c]."""
    weight = torch.arange(2 * 40 * 32, dtype=torch.float32).view(2, 40, 32)
    packed = kernels.pack_weight(weight)
    assert packed.shape == (2, 2, 2, 16, 16, 2)
    kb, nt, r, c = 1, 1, 3, 5
    k, col = 32 * kb + 2 * r, 16 * nt + c
    assert packed[1, kb, nt, r, c].tolist() == [weight[1, k, col].bfloat16().item(), weight[1, k + 1, col].bfloat16().item()]
    assert torch.all(packed[:, 1, :, 4:] == 0)  # rows 40..63 of the second k block: zero padding


def test_a_missing_compiler_or_cpu_feature_is_reported_not_raised(monkeypatch, tmp_path):
    monkeypatch.setenv("MBEXPLORE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernels.platform, "system", lambda: "Linux")
    monkeypatch.setattr(kernels.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(kernels, "cpu_flags", lambda: {"avx512f", "avx2"})
    status = kernels._load()
    assert not status.available and "avx512_bf16" in status.reason and "amx_bf16" in status.reason
    monkeypatch.setattr(kernels, "cpu_flags", lambda: set(kernels.REQUIRED_CPU_FLAGS))
    monkeypatch.setenv("CC", "false")  # a "compiler" that fails
    status = kernels._load()
    assert not status.available and status.reason.startswith("false failed to build it"), status.reason
    assert not any(tmp_path.rglob("*.so")) and not any(tmp_path.rglob("*.tmp"))  # nothing half-written


@needs_kernel
def test_the_built_library_is_reused_from_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("MBEXPLORE_CACHE_DIR", str(tmp_path))
    first = kernels._load()
    assert first.available and first.path.parent == tmp_path / "kernels"
    stamp = first.path.stat().st_mtime_ns
    second = kernels._load()
    assert second.path == first.path and first.path.stat().st_mtime_ns == stamp
    assert [p.name for p in (tmp_path / "kernels").iterdir()] == [first.path.name]


@pytest.mark.parametrize("activation", ["silu", "tanh"])
def test_planning_copy_uses_the_kernel_only_where_it_can(activation):
    ensemble = GaussianEnsemble(5, 4, hidden_size=40, num_hidden_layers=2, activation=activation)
    auto = FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto")
    assert auto.uses_amx_kernel == (STATUS.available and activation == "silu")
    assert not FoldedBiasEnsemble(ensemble, torch.bfloat16, "torch").uses_amx_kernel
    assert not FoldedBiasEnsemble(ensemble, torch.float16, "auto").uses_amx_kernel
    with pytest.raises(ValueError, match="allowed: auto, torch"):
        FoldedBiasEnsemble(ensemble, torch.bfloat16, "amx")


@needs_kernel
def test_planning_copy_with_the_kernel_is_at_least_as_close_to_fp32_as_torchs():
    """A 4 x 200 ensemble with biases (the planner's shape), all members and a subset,
    on a broadcast input as the exploration planner passes it."""
    gen = torch.Generator().manual_seed(5)
    ensemble = GaussianEnsemble(6, 4, generator=gen)
    with torch.no_grad():
        for layer in [*ensemble.hidden, ensemble.head]:
            layer.weight.mul_(3.0)
            layer.bias.normal_(std=0.3, generator=gen)
    with_kernel = FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto")
    with_torch = FoldedBiasEnsemble(ensemble, torch.bfloat16, "torch")
    assert with_kernel.uses_amx_kernel
    x = torch.randn(777, 6, generator=gen)
    for members, inputs in ((None, x.unsqueeze(0).expand(5, -1, -1)), (torch.tensor([0, 2, 4]), x.expand(3, -1, -1).contiguous())):
        with torch.inference_mode():
            exact, _ = ensemble(inputs.contiguous(), members)
            kernel_mean, kernel_logvar = with_kernel(inputs, members)
            torch_mean, torch_logvar = with_torch(inputs, members)
        assert kernel_mean.shape == torch_mean.shape == exact.shape
        kernel_error = (kernel_mean.float() - exact).abs().mean().item()
        torch_error = (torch_mean.float() - exact).abs().mean().item()
        assert 0 < kernel_error <= torch_error, (kernel_error, torch_error)
        assert (kernel_logvar.float() - torch_logvar.float()).abs().max().item() < 0.1


def test_planner_kernel_setting_reaches_the_planning_copy():
    import numpy as np

    from mbexplore.config import ConfigError, load_config
    from mbexplore.runner.build import build_model, build_mpc_agent
    from mbexplore.tasks import get_task

    task = get_task("cartpole", 200)
    for kernel in ("auto", "torch"):
        config = load_config("cartpole", preset="tiny", overrides=["device=cpu", "planner.precision=bf16", f"planner.kernel={kernel}"])
        model = build_model(config, task, torch.device("cpu"), torch.Generator().manual_seed(0))
        build_mpc_agent(config, task, model, np.array([-1.0]), np.array([1.0]), torch.Generator().manual_seed(1))
        assert model._planning_ensemble.uses_amx_kernel == (kernel == "auto" and STATUS.available)
    with pytest.raises(ConfigError, match="auto.*torch"):
        load_config("cartpole", preset="tiny", overrides=["planner.kernel=amx"])


def test_an_unwritable_cache_is_reported_not_raised(monkeypatch, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("MBEXPLORE_CACHE_DIR", str(blocker / "cache"))  # under a file: mkdir fails
    monkeypatch.setattr(kernels.platform, "system", lambda: "Linux")
    monkeypatch.setattr(kernels.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(kernels, "cpu_flags", lambda: set(kernels.REQUIRED_CPU_FLAGS))
    monkeypatch.setenv("CC", "cc")
    status = kernels._load()
    assert not status.available and "could not build it" in status.reason, status.reason


@needs_kernel
def test_a_broken_cached_library_is_built_again(monkeypatch, tmp_path):
    monkeypatch.setenv("MBEXPLORE_CACHE_DIR", str(tmp_path / "first"))
    name = kernels._load().path.name
    broken = tmp_path / "second" / "kernels" / name  # a path not loaded yet (dlopen reuses loaded ones)
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"not a shared library")
    monkeypatch.setenv("MBEXPLORE_CACHE_DIR", str(tmp_path / "second"))
    status = kernels._load()
    assert status.available and status.path == broken and broken.stat().st_size > 1000


@needs_kernel
@pytest.mark.parametrize("out_size,n", [(4, 16), (18, 48), (16, 32)])
def test_head_gives_the_fp32_sums_of_its_real_columns(out_size, n):
    gen = torch.Generator().manual_seed(out_size)
    x = torch.randn(5, 333, 224, generator=gen).bfloat16()
    weight = (torch.randn(5, 224, 2 * out_size, generator=gen) * 0.07).bfloat16()
    packed = kernels.pack_weight(F.pad(weight, (0, n - 2 * out_size)))
    mean, logvar = kernels.amx_bf16_head(x, packed, n, out_size)
    want = torch.bmm(x.float(), weight.float())
    atol = 1e-5 * want.abs().max().item()
    assert mean.dtype == logvar.dtype == torch.float32 and mean.shape == logvar.shape == (5, 333, out_size)
    torch.testing.assert_close(mean, want[..., :out_size], rtol=0, atol=atol)
    torch.testing.assert_close(logvar, want[..., out_size:], rtol=0, atol=atol)
    # Into rows 100..432 of bigger arrays, as the exploration planner's row chunks write.
    big = torch.full((2, 5, 500, out_size), float("nan"))
    kernels.amx_bf16_head(x, packed, n, out_size, out=(big[0, :, 100:433], big[1, :, 100:433]))
    assert torch.equal(big[0, :, 100:433], mean) and torch.equal(big[1, :, 100:433], logvar)
    assert torch.isnan(big[:, :, :100]).all() and torch.isnan(big[:, :, 433:]).all()  # nothing outside


@needs_kernel
def test_soft_clamp_matches_torchs_on_a_strided_slice():
    from mbexplore.models.ensemble import soft_clamp_logvar

    gen = torch.Generator().manual_seed(3)
    head = torch.randn(5, 999, 2 * 17, generator=gen) * 20  # raw log-variances far outside the bounds too
    raw = head[..., 17:]  # the log-variance half of a head output: rows 34 apart
    low, high = torch.full((1, 17), -10.0), torch.linspace(-1.0, 0.5, 17).view(1, 17)
    got = kernels.soft_clamp(raw, low, high)
    assert got.shape == raw.shape and got.is_contiguous()
    torch.testing.assert_close(got, soft_clamp_logvar(raw, low, high), rtol=0, atol=2e-5)
    # A soft clamp: past its upper bound by at most exp(-(high - low)) (< 1.7e-4 here), as torch's.
    assert torch.all(got >= low - 1e-6) and torch.all(got <= high + 1.7e-4)


@needs_kernel
@pytest.mark.parametrize("columns", [1, 4, 5, 16, 18, 33])
def test_soft_clamp_of_contiguous_rows_matches_torchs_for_any_row_length(columns):
    """Contiguous rows go through the kernel as one flat array with the bounds repeating every
    lcm(columns, 16) values: each value must still get its own column's bounds."""
    from mbexplore.models.ensemble import soft_clamp_logvar

    gen = torch.Generator().manual_seed(columns)
    rows = 5 * 701  # not a multiple of 16 values for most row lengths: a short last vector
    raw = torch.randn(rows, columns, generator=gen) * 6
    low = -3.0 - torch.rand(columns, generator=gen) * 5
    high = torch.rand(columns, generator=gen)
    got = kernels.soft_clamp(raw, low, high)
    torch.testing.assert_close(got, soft_clamp_logvar(raw, low, high), rtol=0, atol=2e-5)
    assert torch.equal(kernels.soft_clamp(raw[:1], low, high), got[:1])  # one row


@needs_kernel
def test_silu_is_within_one_ulp_of_the_correctly_rounded_value_over_its_whole_range():
    """SiLU alone: a k = 2 layer whose weight passes x through exactly, on x from -200 to 200
    (where sigmoid saturates both ways) and at +-inf, against fp64 SiLU rounded to bf16."""
    x = torch.cat([torch.linspace(-200.0, 200.0, 16_000), torch.linspace(-8.0, 8.0, 16_000)]).bfloat16()
    x = torch.cat([x, torch.tensor([float("inf"), float("-inf")], dtype=torch.bfloat16)])
    rows = x.numel()
    inputs = torch.stack([x, torch.zeros_like(x)], dim=-1).unsqueeze(0)  # (1, rows, 2)
    weight = torch.zeros(1, 2, 16)
    weight[0, 0, :] = 1.0
    got = kernels.amx_bf16_layer(inputs, kernels.pack_weight(weight), 16, "silu")[0, :, 0].float()
    want = F.silu(x.double()).bfloat16().float()
    finite = torch.isfinite(x)
    # at most one bf16 unit in the last place; below x ~ -87, where SiLU is under 1e-36, it may be 0
    ulp = (want[finite].abs() * 2.0 ** -7).clamp(min=1e-36)
    assert torch.all((got[finite] - want[finite]).abs() <= ulp)
    # the 14-bit reciprocal's error (< 6e-5) turns the rounding of values within it of a rounding
    # boundary: 1.4% of these inputs here (torch's bf16 layer rounds twice, and differs more)
    assert (got[finite] != want[finite]).float().mean().item() < 0.03
    # torch's values at the infinities: silu(inf) = inf, silu(-inf) = -inf * 0 = NaN
    assert got[-2] == float("inf") and torch.isnan(got[-1])


@needs_kernel
def test_nan_stays_nan_as_in_torch():
    """A NaN input spoils its row (NaN x 0 is NaN in the matmul), and no activation or clamp
    turns it back into a number (AVX-512 max / min drop NaN unless told not to)."""
    nan = float("nan")
    x = torch.full((1, 2, 32), 0.5)
    x[0, 1, 3] = nan
    weight = torch.randn(1, 32, 32, generator=torch.Generator().manual_seed(4)).bfloat16()
    packed = kernels.pack_weight(weight)
    for activation in ("silu", "relu", "none"):
        y = kernels.amx_bf16_layer(x.bfloat16(), packed, 32, activation)
        assert torch.isnan(y[0, 1]).all() and not torch.isnan(y[0, 0]).any(), activation
    raw = torch.tensor([[0.0, nan, -50.0, 50.0]])
    clamped = kernels.soft_clamp(raw, torch.full((4,), -10.0), torch.full((4,), 0.5))
    assert torch.isnan(clamped[0, 1]) and not torch.isnan(clamped[0, [0, 2, 3]]).any()
    # the sampling pass: a NaN log-variance gives a NaN sample (exp's clamp keeps it)
    mean = torch.zeros(1, 4)
    sample = kernels.sample_next_obs(mean, raw, torch.tensor([0]), torch.ones(1, 4), mean, torch.ones(4, dtype=torch.bool),
                                     torch.full((4,), -10.0), torch.full((4,), 0.5))
    assert torch.isnan(sample[0, 1]) and not torch.isnan(sample[0, [0, 2, 3]]).any()


@needs_kernel
@pytest.mark.parametrize("out_size", [1, 17, 30])
def test_head_with_odd_widths_and_a_short_last_strip(out_size):
    """340 rows: the last strip has 20 (a full top half and 4 of the bottom half)."""
    n = -(-2 * out_size // 16) * 16
    gen = torch.Generator().manual_seed(out_size)
    x = torch.randn(3, 340, 32, generator=gen).bfloat16()
    weight = (torch.randn(3, 32, 2 * out_size, generator=gen) * 0.2).bfloat16()
    mean, logvar = kernels.amx_bf16_head(x, kernels.pack_weight(F.pad(weight, (0, n - 2 * out_size))), n, out_size)
    want = torch.bmm(x.float(), weight.float())
    torch.testing.assert_close(torch.cat([mean, logvar], dim=-1), want, rtol=0, atol=1e-4)


@needs_kernel
def test_wrappers_refuse_tensors_the_kernel_cannot_take():
    x = torch.zeros(2, 10, 32, dtype=torch.bfloat16)
    packed = kernels.pack_weight(torch.zeros(2, 32, 16))
    with pytest.raises(ValueError, match="contiguous per member"):
        kernels.amx_bf16_layer(torch.zeros(2, 32, 10, dtype=torch.bfloat16).transpose(1, 2), packed, 16)
    shared = torch.zeros(1, 10, 4).expand(2, -1, -1)  # both members would write the same rows
    with pytest.raises(ValueError, match="member stride"):
        kernels.amx_bf16_head(x, packed, 16, 4, out=(shared, shared))
    with pytest.raises(ValueError, match="fp32 CPU"):
        kernels.soft_clamp(torch.zeros(3, 4), torch.zeros(4).bfloat16(), torch.zeros(4))
    dealing = torch.arange(10)
    with pytest.raises(ValueError, match="more than the width 8"):
        kernels.gather_model_input(torch.zeros(10, 9), torch.zeros(9), torch.ones(9), dealing, 8)
    with pytest.raises(ValueError, match="int64"):
        kernels.gather_model_input(torch.zeros(10, 4), torch.zeros(4), torch.ones(4), dealing.int(), 8)
    rows = torch.zeros(10, 4)
    with pytest.raises(ValueError, match="shapes must be"):
        kernels.sample_next_obs(rows, rows, dealing, torch.zeros(9, 4), rows, torch.ones(4, dtype=torch.bool),
                                torch.zeros(4), torch.ones(4))


def test_loader_reports_a_home_less_user(monkeypatch):
    monkeypatch.delenv("MBEXPLORE_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setattr(kernels.platform, "system", lambda: "Linux")
    monkeypatch.setattr(kernels.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(kernels, "cpu_flags", lambda: set(kernels.REQUIRED_CPU_FLAGS))

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(kernels.Path, "home", staticmethod(no_home))
    status = kernels._load()
    assert not status.available and status.cpu_supported and "home directory" in status.reason


def _pretend_status(monkeypatch, available: bool, cpu_supported: bool):
    from mbexplore.models import ensemble as ensemble_module

    monkeypatch.setattr(kernels, "amx_bf16_status", lambda: kernels.KernelStatus(available, "pretended", None, cpu_supported))
    monkeypatch.setattr(ensemble_module, "_KERNEL_FALLBACK_WARNED", False)


def test_planning_copy_packs_every_layer_when_the_kernel_is_there(monkeypatch):
    """Runs on any machine: only the construction, which is plain torch."""
    _pretend_status(monkeypatch, available=True, cpu_supported=True)
    ensemble = GaussianEnsemble(40, 4, hidden_size=200, num_hidden_layers=3)
    folded = FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto")
    assert folded.uses_amx_kernel
    # First layer: 40 inputs + ones -> 41, past 32 so to the kernel's multiple of 32; hidden 200 + ones -> 224.
    assert [tuple(w.shape[1:]) for w in folded.weights] == [(64, 224), (224, 224), (224, 224), (224, 8)]
    assert [tuple(p.shape) for p in folded._packed] == [(5, 2, 14, 16, 16, 2)] + [(5, 7, 14, 16, 16, 2)] * 2
    assert tuple(folded._packed_head.shape) == (5, 7, 1, 16, 16, 2) and folded._head_width == 16


def test_a_cpu_with_amx_that_cannot_run_the_kernel_warns_once(monkeypatch, recwarn):
    from mbexplore.models.ensemble import KernelFallbackWarning

    ensemble = GaussianEnsemble(5, 4, hidden_size=40, num_hidden_layers=2)
    _pretend_status(monkeypatch, available=False, cpu_supported=False)
    FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto")
    assert not [w for w in recwarn if w.category is KernelFallbackWarning]  # another CPU: torch is the path
    _pretend_status(monkeypatch, available=False, cpu_supported=True)
    for _ in range(3):
        assert not FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto").uses_amx_kernel
    FoldedBiasEnsemble(ensemble, torch.bfloat16, "torch")  # asked for torch: nothing to say
    messages = [str(w.message) for w in recwarn if w.category is KernelFallbackWarning]
    assert len(messages) == 1 and "pretended" in messages[0] and "planner.kernel=torch" in messages[0]


@needs_kernel
def test_a_copy_made_where_the_kernel_is_missing_runs_torchs_path(monkeypatch):
    """copy.deepcopy (which a DynamicsModel copy makes of its planning copy) re-checks the kernel."""
    import copy

    gen = torch.Generator().manual_seed(8)
    ensemble = GaussianEnsemble(40, 4, hidden_size=64, num_hidden_layers=2, generator=gen)
    folded = FoldedBiasEnsemble(ensemble, torch.bfloat16, "auto")
    x = torch.randn(5, 100, 40, generator=gen)
    with torch.inference_mode():
        want_mean, want_logvar = folded(x)
        same = copy.deepcopy(folded)
        assert same.uses_amx_kernel and torch.equal(same(x)[0], want_mean)
        _pretend_status(monkeypatch, available=False, cpu_supported=False)
        fallback = copy.deepcopy(folded)
        assert not fallback.uses_amx_kernel
        mean, logvar = fallback(x)
    torch.testing.assert_close(mean.float(), want_mean, rtol=0, atol=0.02 * want_mean.abs().max().item())
    torch.testing.assert_close(logvar.float(), want_logvar, rtol=0, atol=0.07)


def test_supported_shapes():
    """k: even, and below 32 (one short block) or a multiple of 32; n: a multiple of 16. No empty
    tiles (a zero-width tile configuration would fault)."""
    assert kernels.supports_shape(8, 224) and kernels.supports_shape(224, 16) and kernels.supports_shape(2, 32)
    assert not any(kernels.supports_shape(k, n) for k, n in ((0, 16), (32, 0), (7, 16), (40, 16), (32, 24)))


@needs_kernel
def test_gather_model_input_equals_the_torch_path_bit_for_bit():
    """Normalize, pad to the dealt slots, deal, round to bf16, ones: DynamicsModel.step's torch ops."""
    gen = torch.Generator().manual_seed(8)
    rows, in_size, width, members = 703, 7, 8, 5
    raw = torch.randn(rows, in_size, generator=gen) * 4 + 2
    mean, std = torch.randn(1, in_size, generator=gen), torch.rand(1, in_size, generator=gen) + 0.1
    group = -(-rows // members)
    dealing = torch.cat([torch.randperm(rows, generator=gen), torch.arange(rows, group * members)])
    dealing = dealing[torch.randperm(dealing.numel(), generator=gen)]
    got = kernels.gather_model_input(raw, mean, std, dealing, width)
    x = (raw - mean) / std
    x = torch.cat([x, x.new_zeros(group * members - rows, in_size)]).index_select(0, dealing)
    want = F.pad(x.to(torch.bfloat16), (0, width - in_size), value=1.0)
    assert got.shape == (group * members, width) and torch.equal(got, want)
    wide = kernels.gather_model_input(raw, mean, std, dealing, 40)  # a k past 32, two vectors a row
    assert torch.equal(wide, F.pad(x.to(torch.bfloat16), (0, 40 - in_size), value=1.0))


@needs_kernel
@pytest.mark.parametrize("num_elites,particles,propagation", [
    (5, 700, "random_model"),   # groups of 140
    (3, 701, "random_model"),   # elites out of order, and padding slots
    (5, 703, "fixed_model"),
    (5, 2003, "random_model"),  # 12,018 values: the sampling pass on both threads
])
def test_dealt_step_in_the_kernel_matches_the_torch_ops_on_the_same_forward(monkeypatch, num_elites, particles,
                                                                           propagation):
    """DynamicsModel.step's native branch against its torch branch on the same AMX forward:
    the same random draws, and the same values but for exp's last bits."""
    from mbexplore.models.dynamics import DynamicsModel

    gen = torch.Generator().manual_seed(num_elites + particles)
    obs_dim, action_dim = 6, 2
    ensemble = GaussianEnsemble(obs_dim + action_dim, obs_dim, hidden_size=64, num_hidden_layers=2)
    model = DynamicsModel(ensemble, obs_dim, action_dim, lambda o: o, no_delta_dims=(1,), num_elites=num_elites,
                          propagation=propagation)
    model.elites = torch.tensor([4, 0, 2]) if num_elites == 3 else model.elites
    model.normalizer.fit(torch.randn(500, obs_dim + action_dim, generator=gen) * 3 + 1)
    model.set_planning_dtype(torch.bfloat16)
    model.native_noise = False  # torch.randn's draws, as the torch branch's
    assert model._kernel_deals(torch.zeros(1, obs_dim), torch.zeros(1, action_dim))
    obs = torch.randn(particles, obs_dim, generator=gen)
    action = torch.rand(particles, action_dim, generator=gen) * 2 - 1
    fixed = model.draw_assignment(particles, gen) if propagation == "fixed_model" else None
    with torch.inference_mode():
        native, _ = model.step(obs, action, torch.Generator().manual_seed(3), assignment=fixed)
        monkeypatch.setattr(DynamicsModel, "_kernel_deals", lambda self, obs, action: False)
        via_torch, _ = model.step(obs, action, torch.Generator().manual_seed(3), assignment=fixed)
    assert native.shape == (particles, obs_dim) and torch.isfinite(native).all()
    torch.testing.assert_close(native, via_torch, rtol=1e-6, atol=1e-6)
    assert not torch.equal(native[:, 1], obs[:, 1])  # a no-delta dim is predicted, not added to


@needs_kernel
@pytest.mark.parametrize("rows,in_width,hidden,out_size,broadcast", [
    (1403, 8, [224, 224, 224], 4, False),  # the cart-pole planner's shapes, a short last strip
    (101, 26, [224, 96], 18, True),         # one input for all members (the all-member forward)
    (5, 64, [96], 3, False),                # fewer rows than a strip; one hidden layer
])
def test_forward_in_one_call_equals_the_layers_one_by_one(rows, in_width, hidden, out_size, broadcast):
    """amx_bf16_forward runs each strip through all layers before the next, in one parallel
    region: the same arithmetic in the same order as the layer calls, so the same bits."""
    gen = torch.Generator().manual_seed(rows)
    members = 5
    x = torch.randn(1 if broadcast else members, rows, in_width, generator=gen).bfloat16()
    x = x.expand(members, -1, -1) if broadcast else x
    widths = [*hidden, -(-2 * out_size // 16) * 16]
    packed, k = [], in_width
    for n in widths:
        packed.append(kernels.pack_weight((torch.randn(members, k, n, generator=gen) * k ** -0.5).bfloat16()))
        k = n
    ones = [n - 24 for n in hidden]  # as the planner's 200 units in 224: columns past 192 or 208 are padding
    h = x
    for weights, n, one in zip(packed[:-1], hidden, ones):
        h = kernels.amx_bf16_layer(h, weights, n, "silu", one)
    want_mean, want_logvar = kernels.amx_bf16_head(h, packed[-1], widths[-1], out_size)
    mean, logvar = kernels.amx_bf16_forward(x, packed, widths, ones, "silu", out_size)
    assert mean.shape == (members, rows, out_size) and torch.isfinite(mean).all()
    assert torch.equal(mean, want_mean) and torch.equal(logvar, want_logvar)
    # Columns past the ones column rounded up to 16 left out: zero their weights (as the
    # planning copy's padding is), and the forward is the same without computing them.
    computed = [-(-(one + 1) // 16) * 16 for one in ones]
    trimmed = [p.clone() for p in packed]
    for i, c in enumerate(computed):
        trimmed[i][:, :, c // 16:] = 0  # this layer's column tiles from c on
    h = x
    for weights, n, one in zip(trimmed[:-1], hidden, ones):
        h = kernels.amx_bf16_layer(h, weights, n, "silu", one)
    want_trimmed = kernels.amx_bf16_head(h, trimmed[-1], widths[-1], out_size)
    got_trimmed = kernels.amx_bf16_forward(x, trimmed, widths, ones, "silu", out_size, computed_widths=computed)
    assert any(c < n for c, n in zip(computed, hidden))  # something left uncomputed
    assert torch.equal(got_trimmed[0], want_trimmed[0]) and torch.equal(got_trimmed[1], want_trimmed[1])
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one_thread = kernels.amx_bf16_forward(x, packed, widths, ones, "silu", out_size)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one_thread[0], mean) and torch.equal(one_thread[1], logvar)


@needs_kernel
def test_forward_zeroes_columns_another_layer_wrote_where_this_one_computes_fewer():
    """Layers 0 and 2 share a strip buffer: with layer 2 computing fewer columns than layer 0,
    layer 0's values must not stand in layer 2's uncomputed (zero-weight) columns."""
    gen = torch.Generator().manual_seed(11)
    members, rows, widths, ones = 3, 70, [224, 224, 224, 16], [219, 219, 200]
    computed = [224, 224, 208]
    x = torch.randn(members, rows, 8, generator=gen).bfloat16()
    packed, k = [], 8
    for i, n in enumerate(widths):
        w = (torch.randn(members, k, n, generator=gen) * k ** -0.5)
        if i == 2:
            w[:, :, 208:] = 0  # layer 2's padding columns
        packed.append(kernels.pack_weight(w.bfloat16()))
        k = n
    h = x
    for weights, n, one in zip(packed[:-1], widths[:-1], ones):
        h = kernels.amx_bf16_layer(h, weights, n, "silu", one)
    want = kernels.amx_bf16_head(h, packed[-1], 16, 4)
    got = kernels.amx_bf16_forward(x, packed, widths, ones, "silu", 4, computed_widths=computed)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@needs_kernel
def test_dealing_passes_refuse_assignments_that_are_no_dealing():
    raw, mean, std = torch.zeros(6, 3), torch.zeros(3), torch.ones(3)
    with pytest.raises(ValueError, match="slots in"):
        kernels.gather_model_input(raw, mean, std, torch.tensor([0, 1, 2, 3, 4, -1]), 8)
    with pytest.raises(ValueError, match="slots in"):
        kernels.gather_model_input(raw, mean, std, torch.tensor([0, 1, 2, 3, 4, 6]), 8)
    with pytest.raises(ValueError, match="6 particles"):
        kernels.gather_model_input(raw, mean, std, torch.tensor([0, 1, 2]), 8)
    rows, lo, hi, delta = torch.zeros(6, 4), torch.zeros(4), torch.ones(4), torch.ones(4, dtype=torch.bool)
    with pytest.raises(ValueError, match="exactly one"):  # particle 1 twice, particle 5 never
        kernels.sample_next_obs(rows, rows, torch.tensor([0, 1, 1, 2, 3, 4]), rows, rows, delta, lo, hi)
    with pytest.raises(ValueError, match="exactly one"):
        kernels.sample_next_obs(rows, rows, torch.tensor([0, 1, 2, 3, 4, 7]), rows, rows, delta, lo, hi)
    with pytest.raises(ValueError, match="O = 4 values"):
        kernels.sample_next_obs(rows, rows, torch.arange(6), rows, rows, delta, lo[:1], hi)
    padded = torch.cat([rows, torch.zeros(2, 4)])  # 8 slots for 6 particles, slots 6 and 7 padding
    got = kernels.sample_next_obs(padded, padded, torch.tensor([7, 0, 1, 2, 6, 3, 4, 5]), rows, rows, delta, lo, hi)
    assert got.shape == (6, 4) and torch.isfinite(got).all()


@needs_kernel
def test_forward_refuses_layers_that_do_not_chain():
    x = torch.zeros(2, 10, 8, dtype=torch.bfloat16)
    first = kernels.pack_weight(torch.zeros(2, 8, 32))
    head = kernels.pack_weight(torch.zeros(2, 64, 16))  # expects k = 64, the layer gives 32
    with pytest.raises(ValueError, match="shapes do not fit"):
        kernels.amx_bf16_forward(x, [first, head], [32, 16], [3], "silu", 4)
    with pytest.raises(ValueError, match="one entry per layer"):
        kernels.amx_bf16_forward(x, [first, head], [32, 16], [], "silu", 4)
