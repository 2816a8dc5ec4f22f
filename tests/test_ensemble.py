"""Unit tests for the batched probabilistic ensemble (mbexplore.models.ensemble)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mbexplore.models.ensemble import EnsembleLinear, GaussianEnsemble


def _ensemble(seed: int = 0, **kwargs) -> GaussianEnsemble:
    params = dict(in_size=3, out_size=2, ensemble_size=4, hidden_size=16, num_hidden_layers=2)
    params.update(kwargs)
    return GaussianEnsemble(**params, generator=torch.Generator().manual_seed(seed))


def _manual_forward(ens: GaussianEnsemble, x: torch.Tensor, member: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One member's forward with plain matmuls: x (N, in) -> mean, logvar (N, out)."""
    h = x
    for layer in ens.hidden:
        h = F.silu(h @ layer.weight[member] + layer.bias[member, 0])
    out = h @ ens.head.weight[member] + ens.head.bias[member, 0]
    mean, raw = out[:, : ens.out_size], out[:, ens.out_size :]
    logvar = ens.max_logvar[0] - F.softplus(ens.max_logvar[0] - raw)
    logvar = ens.min_logvar[0] + F.softplus(logvar - ens.min_logvar[0])
    return mean, logvar


def test_output_shapes():
    """forward maps (B, N, in) to mean and logvar of shape (B, N, out)."""
    ens = _ensemble()
    x = torch.randn(4, 7, 3, generator=torch.Generator().manual_seed(1))
    mean, logvar = ens(x)
    assert mean.shape == (4, 7, 2)
    assert logvar.shape == (4, 7, 2)
    lin = EnsembleLinear(4, 3, 5, generator=torch.Generator().manual_seed(0))
    assert lin(x).shape == (4, 7, 5)


def test_batched_forward_matches_per_member_matmuls():
    """The baddbmm forward equals each member computed separately with plain matmuls."""
    ens = _ensemble()
    # Non-zero biases, so a wrong bias broadcast would show.
    with torch.no_grad():
        for layer in [*ens.hidden, ens.head]:
            layer.bias.normal_(generator=torch.Generator().manual_seed(5))
    x = torch.randn(4, 9, 3, generator=torch.Generator().manual_seed(2))
    mean, logvar = ens(x)
    for b in range(4):
        m_ref, lv_ref = _manual_forward(ens, x[b], b)
        torch.testing.assert_close(mean[b], m_ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(logvar[b], lv_ref, atol=1e-5, rtol=1e-5)


def test_members_subset_selects_the_right_members():
    """forward(x, members=idx) gives the same outputs as those members in the full forward."""
    ens = _ensemble()
    x_one = torch.randn(1, 6, 3, generator=torch.Generator().manual_seed(3))
    full_mean, full_logvar = ens(x_one.expand(4, -1, -1))
    members = torch.tensor([3, 1])
    sub_mean, sub_logvar = ens(x_one.expand(2, -1, -1), members=members)
    assert sub_mean.shape == (2, 6, 2)
    torch.testing.assert_close(sub_mean, full_mean[members])
    torch.testing.assert_close(sub_logvar, full_logvar[members])
    # The members really differ, so selecting the wrong one would be detected.
    assert not torch.allclose(full_mean[3], full_mean[1])


def test_gaussian_nll_decreases_on_toy_regression():
    """Adam on the summed Gaussian NLL fits y = sin(x) + noise: the loss falls clearly."""
    gen = torch.Generator().manual_seed(0)
    ens = GaussianEnsemble(1, 1, ensemble_size=3, hidden_size=32, num_hidden_layers=2, generator=gen)
    x = torch.rand(3, 128, 1, generator=gen) * 6 - 3
    y = torch.sin(x) + 0.05 * torch.randn(x.shape, generator=gen)
    opt = torch.optim.Adam([p for p in ens.parameters() if p.requires_grad], lr=1e-2)
    with torch.no_grad():
        initial = ens.gaussian_nll(x, y).item()
    for _ in range(200):
        loss = ens.gaussian_nll(x, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = ens.gaussian_nll(x, y).item()
        mean, _ = ens(x)
    assert final < initial - 3.0  # summed over 3 members; a fitted model has negative NLL
    assert final < 0
    assert ((mean - torch.sin(x)) ** 2).mean().item() < 0.02


@pytest.mark.parametrize("scale", [1.0, 1e3, 1e5])
def test_logvar_soft_clamped_within_bounds(scale):
    """logvar stays within [min_logvar, max_logvar] for any input, also huge ones.

    The PETS soft clamp ``min + softplus(max - softplus(max - raw) - min)`` can
    overshoot ``max`` by at most ``log1p(exp(-(max - min)))`` (~2.8e-5 for the
    defaults), which is the tolerance allowed above the upper bound.
    """
    ens = _ensemble(min_logvar=-10.0, max_logvar=0.5)
    # Make the raw log-variance large in both directions.
    with torch.no_grad():
        ens.head.weight[..., 2:].mul_(50.0)
    x = scale * torch.randn(4, 200, 3, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        _, logvar = ens(x)
    assert torch.isfinite(logvar).all()
    overshoot = math.log1p(math.exp(-(0.5 - (-10.0))))
    assert logvar.min().item() >= -10.0
    assert logvar.max().item() <= 0.5 + overshoot + 1e-6
    if scale >= 1e3:
        # Huge inputs really do push against both bounds.
        assert logvar.min().item() < -9.9
        assert logvar.max().item() > 0.4


def test_learn_logvar_bounds_true_makes_bounds_trainable():
    """learn_logvar_bounds=True: the bounds are trainable parameters and receive gradients."""
    ens = _ensemble(learn_logvar_bounds=True)
    assert ens.learn_logvar_bounds
    assert ens.min_logvar.requires_grad and ens.max_logvar.requires_grad
    trainable = {id(p) for p in ens.parameters() if p.requires_grad}
    assert id(ens.min_logvar) in trainable and id(ens.max_logvar) in trainable
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 8, 3, generator=gen)
    y = torch.randn(4, 8, 2, generator=gen)
    ens.gaussian_nll(x, y).backward()
    assert ens.min_logvar.grad is not None and ens.max_logvar.grad is not None
    assert ens.max_logvar.grad.abs().sum() > 0


def test_learn_logvar_bounds_false_freezes_bounds():
    """learn_logvar_bounds=False: the bounds have requires_grad False and get no gradient."""
    ens = _ensemble(learn_logvar_bounds=False, min_logvar=-7.0, max_logvar=0.25)
    assert not ens.learn_logvar_bounds
    assert not ens.min_logvar.requires_grad and not ens.max_logvar.requires_grad
    assert torch.all(ens.min_logvar == -7.0) and torch.all(ens.max_logvar == 0.25)
    gen = torch.Generator().manual_seed(0)
    ens.gaussian_nll(torch.randn(4, 8, 3, generator=gen), torch.randn(4, 8, 2, generator=gen)).backward()
    assert ens.min_logvar.grad is None and ens.max_logvar.grad is None
    # Still saved with the model.
    assert "min_logvar" in ens.state_dict() and "max_logvar" in ens.state_dict()


def test_init_reproducible_from_generator_seed():
    """The same generator seed gives identical weights; a different seed different ones."""
    a, b, c = _ensemble(seed=11), _ensemble(seed=11), _ensemble(seed=12)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key
    weight_keys = [k for k in sa if k.endswith("weight")]
    assert weight_keys
    for key in weight_keys:
        assert not torch.equal(sa[key], sc[key]), key


def test_init_is_truncated_normal_and_members_differ():
    """Weights lie within the +-2 std truncation of std 1/(2 sqrt(in)) and differ across members."""
    lin = EnsembleLinear(3, 64, 32, generator=torch.Generator().manual_seed(0))
    std = 1.0 / (2.0 * math.sqrt(64))
    assert lin.weight.abs().max().item() <= 2 * std + 1e-7
    assert 0.5 * std < lin.weight.std().item() < 1.2 * std
    assert torch.all(lin.bias == 0)
    assert not torch.equal(lin.weight[0], lin.weight[1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_workspace_forward_equals_the_plain_one_across_shapes(dtype):
    """The reused activation buffers change no number, also when the shape changes between calls
    and when they were first made in inference mode and are reused under no_grad."""
    from mbexplore.models.ensemble import ForwardWorkspace

    ensemble = GaussianEnsemble(3, 2, ensemble_size=5, hidden_size=16, num_hidden_layers=3,
                                generator=torch.Generator().manual_seed(0)).to(dtype)
    workspace = ForwardWorkspace()
    gen = torch.Generator().manual_seed(1)
    subset = torch.tensor([0, 2, 4])
    for rows, members, context in [(40, None, torch.inference_mode), (7, subset, torch.inference_mode),
                                   (40, None, torch.no_grad), (90, subset, torch.no_grad)]:
        batch = 5 if members is None else 3
        x = torch.randn(batch, rows, 3, generator=gen).to(dtype)
        with context():
            plain = ensemble(x, members)
            reused = ensemble(x, members, workspace=workspace)
        for a, b in zip(plain, reused):
            assert torch.equal(a, b)


@pytest.mark.parametrize("kernel", ["torch", "auto"])
@pytest.mark.parametrize("activation", ["silu", "relu", "tanh", "elu"])
def test_folded_bias_copy_computes_the_ensemble_to_bf16_rounding(activation, kernel):
    """The bf16 planning copy with its biases inside the matmuls gives the plain bf16 copy's
    outputs to within bf16 rounding, for every activation and for a members subset; with
    torch's kernels and with whatever ``auto`` picks here (the AMX layer where it builds)."""
    import copy

    from mbexplore.models.ensemble import FOLD_INPUT_ALIGN, FoldedBiasEnsemble, ForwardWorkspace

    ensemble = GaussianEnsemble(7, 3, ensemble_size=5, hidden_size=40, num_hidden_layers=3, activation=activation,
                                generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        for i, layer in enumerate([*ensemble.hidden, ensemble.head]):
            layer.bias.normal_(std=0.5, generator=torch.Generator().manual_seed(20 + i))
    folded = FoldedBiasEnsemble(ensemble, torch.bfloat16, kernel)
    if kernel == "torch":
        assert not folded.uses_amx_kernel
    plain_bf16 = copy.deepcopy(ensemble).to(torch.bfloat16)
    # Widths: inputs + ones rounded up to the alignment; the head keeps its 2 x out outputs.
    assert FOLD_INPUT_ALIGN == 8
    assert [tuple(w.shape[1:]) for w in folded.weights] == [(8, 64), (64, 64), (64, 64), (64, 6)]
    gen = torch.Generator().manual_seed(3)
    workspace = ForwardWorkspace()
    for members in (None, torch.tensor([1, 3])):
        batch = 5 if members is None else 2
        x = torch.randn(batch, 300, 7, generator=gen)
        with torch.inference_mode():
            exact_mean, exact_logvar = ensemble(x, members)
            ref_mean, ref_logvar = plain_bf16(x.bfloat16(), members)
            mean, logvar = folded(x, members, workspace=workspace)
        # The AMX kernel's head returns its fp32 sums, torch's path the bf16 matmul's output.
        assert mean.dtype == (torch.float32 if folded.uses_amx_kernel else torch.bfloat16)
        assert mean.shape == (batch, 300, 3) and logvar.shape == (batch, 300, 3)
        # Against the unfolded bf16 copy: the same weights, only the bias added at another
        # point of the fp32 accumulation, so a few bf16 ulps at most.
        scale = ref_mean.float().abs().amax().item()
        torch.testing.assert_close(mean.float(), ref_mean.float(), rtol=0, atol=0.03 * scale)
        # The plain copy clamps in bf16, on raw log-variances near -8 where one ulp is 0.0625;
        # the AMX path clamps its head's fp32 sums in fp32, so it may differ by that one ulp.
        atol = 0.07 if folded.uses_amx_kernel else 0.06
        torch.testing.assert_close(logvar.float(), ref_logvar.float(), rtol=0, atol=atol)
        # And no farther from the fp32 ensemble than the plain bf16 copy is.
        folded_error = (mean.float() - exact_mean).abs().mean()
        plain_error = (ref_mean.float() - exact_mean).abs().mean()
        assert folded_error <= 1.5 * plain_error + 1e-6, (folded_error, plain_error)
        assert torch.all(logvar.float() <= ensemble.max_logvar + 1e-2) and torch.all(logvar.float() >= ensemble.min_logvar - 1e-2)


def test_thread_balanced_blocks_fills_the_threads_with_equal_blocks():
    """Row blocks are chosen so members x blocks spreads over the threads, only in equal
    blocks of enough rows, and not at all when the members already spread evenly."""
    from mbexplore.models.ensemble import MIN_BLOCK_ROWS, thread_balanced_blocks

    assert thread_balanced_blocks(5, 1400, threads=1) == 1
    assert thread_balanced_blocks(5, 1400, threads=2) == 2  # 10 matrices, 5 per thread
    assert thread_balanced_blocks(4, 1400, threads=2) == 1  # 4 members already even
    assert thread_balanced_blocks(5, 1401, threads=2) == 1  # no equal blocks
    assert thread_balanced_blocks(5, 2 * MIN_BLOCK_ROWS - 2, threads=2) == 1  # blocks too small
    assert thread_balanced_blocks(3, 3 * MIN_BLOCK_ROWS, threads=2) == 2

    def busy(batch, blocks, threads):
        return batch * blocks / (math.ceil(batch * blocks / threads) * threads)

    for batch, rows, threads in [(5, 1400, 16), (5, 800, 8), (7, 960, 6), (5, 1536, 4)]:
        chosen = thread_balanced_blocks(batch, rows, threads=threads)
        assert rows % chosen == 0 and rows // chosen >= MIN_BLOCK_ROWS
        admissible = [s for s in range(1, threads + 1) if rows % s == 0 and rows // s >= MIN_BLOCK_ROWS]
        assert busy(batch, chosen, threads) == max(busy(batch, s, threads) for s in admissible)
    assert thread_balanced_blocks(5, 1400, threads=16) == 14  # 70 matrices on 16 threads: 88% busy


@pytest.fixture
def torch_threads():
    """Restores torch's thread count after a test that changes it."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def test_row_blocks_for_the_threads_change_no_number(torch_threads):
    """The inference forward split into row blocks for 2 or 3 threads gives the one-thread
    (unsplit) outputs bit for bit: the fp32 ensemble and its folded bf16 copy, all members
    and a subset, in inference mode and under no_grad."""
    from mbexplore.models.ensemble import FoldedBiasEnsemble, ForwardWorkspace

    ensemble = GaussianEnsemble(6, 4, ensemble_size=5, hidden_size=64, num_hidden_layers=3,
                                generator=torch.Generator().manual_seed(4))
    folded = FoldedBiasEnsemble(ensemble, torch.bfloat16)
    x = torch.randn(5, 768, 6, generator=torch.Generator().manual_seed(5))
    subset = torch.tensor([0, 1, 3])

    def outputs():
        results = []
        for model in (ensemble, folded):
            with torch.inference_mode():
                results += model(x, workspace=ForwardWorkspace()) + model(x[:3], subset)
            with torch.no_grad():
                results += model(x)
        return results

    torch_threads(1)
    unsplit = outputs()
    for threads in (2, 3):
        torch_threads(threads)
        for a, b in zip(unsplit, outputs()):
            assert torch.equal(a, b)


def test_repeated_weights_follow_training_and_loading(torch_threads):
    """The weights repeated for row blocks are rebuilt after an optimizer step and a load,
    so a split forward always computes the current weights."""
    torch_threads(2)
    ensemble = GaussianEnsemble(3, 2, ensemble_size=5, hidden_size=16, num_hidden_layers=2,
                                generator=torch.Generator().manual_seed(6))
    x = torch.randn(5, 256, 3, generator=torch.Generator().manual_seed(7))
    target = torch.randn(5, 256, 2, generator=torch.Generator().manual_seed(8))
    before = ensemble.state_dict()
    before = {k: v.clone() for k, v in before.items()}

    def split_and_plain():
        with torch.inference_mode():
            split = ensemble(x)[0]
        plain = torch.stack([_manual_forward(ensemble, x[m], m)[0] for m in range(5)]).detach()
        return split, plain

    first, plain = split_and_plain()
    torch.testing.assert_close(first, plain, rtol=1e-5, atol=1e-6)
    optimizer = torch.optim.SGD(ensemble.parameters(), lr=0.5)
    ensemble.gaussian_nll(x, target).backward()
    optimizer.step()
    trained, plain = split_and_plain()
    assert not torch.allclose(trained, first)
    torch.testing.assert_close(trained, plain, rtol=1e-5, atol=1e-6)
    ensemble.load_state_dict(before)
    loaded, _ = split_and_plain()
    assert torch.equal(loaded, first)
    # A fused optimizer updates the weights without bumping their versions: clearing the
    # cache (DynamicsModel.weights_changed does after every training) is what refreshes it.
    fused = torch.optim.Adam(ensemble.parameters(), lr=0.1, fused=True)
    ensemble.zero_grad()
    ensemble.gaussian_nll(x, target).backward()
    fused.step()
    ensemble.clear_inference_cache()
    refreshed, plain = split_and_plain()
    assert not torch.allclose(refreshed, first)
    torch.testing.assert_close(refreshed, plain, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("out_size", [2, 4, 8, 9])
def test_inference_forward_with_a_narrow_head_equals_the_training_forward(out_size, threads, torch_threads):
    """The inference forward, whose head runs zero-padded to NARROW_HEAD_WIDTH columns when it
    is narrower (out_size 2, 4: heads of 4 and 8 columns), gives the autograd forward's outputs
    with their own shapes, for all members and a subset, unsplit (1 thread) and in row blocks
    (2 threads) (a wrong slice of the padded head fails)."""
    from mbexplore.models.ensemble import NARROW_HEAD_WIDTH, thread_balanced_blocks

    torch_threads(threads)
    assert thread_balanced_blocks(5, 300) == threads

    ensemble = _ensemble(seed=3, in_size=5, out_size=out_size, ensemble_size=5, hidden_size=32)
    with torch.no_grad():
        for layer in [*ensemble.hidden, ensemble.head]:
            layer.bias.normal_(generator=torch.Generator().manual_seed(4))
    x = torch.randn(5, 300, 5, generator=torch.Generator().manual_seed(5))
    subset = torch.tensor([4, 0])
    reference = ensemble(x)  # grad enabled: the training path
    sub_reference = ensemble(x[:2], subset)
    with torch.inference_mode():
        planned = ensemble(x)
        sub_planned = ensemble(x[:2], subset)
    assert (2 * out_size < NARROW_HEAD_WIDTH) == (out_size < 8)
    for got, want in [*zip(planned, reference), *zip(sub_planned, sub_reference)]:
        assert got.shape == want.shape
        torch.testing.assert_close(got, want.detach(), rtol=1e-5, atol=1e-6)


def test_a_copy_made_under_inference_mode_runs_its_row_block_forward():
    """Parameters deep-copied inside inference mode are inference tensors, which keep no version
    counter: the row-block weight cache keys them by storage alone instead of failing."""
    import copy

    ensemble = GaussianEnsemble(5, 4, hidden_size=32, num_hidden_layers=2)
    x = torch.randn(5, 3000, 5, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        twin = copy.deepcopy(ensemble)
        assert twin.head.weight.is_inference()
        want = ensemble(x)
        got = twin(x)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
