"""The dynamics model: task preprocessing + input normalization + the ensemble.

``DynamicsModel`` turns ``(obs, action)`` into normalized model inputs, turns
``(obs, next_obs)`` into training targets (deltas, except the task's no-delta
dims), and steps batches of particles forward with one of the three
propagation rules of trajectory sampling (PETS 4; SPEC):

* ``random_model`` (TS1, the thesis's): every model step, particles are dealt
  afresh to the members, balanced so each member gets the same number;
* ``fixed_model`` (TSinf): one dealing per planned trajectory, kept for all steps;
* ``expectation``: the average of the elites' means, no sampling (PETS's "E"
  mode; mbrl-lib's ``expectation`` averages means and log-variances and then
  samples; the thesis uses neither).

A dealing is a permutation ``perm`` of the (padded) particle indices: member
``k`` evaluates the particles ``perm[k*G:(k+1)*G]`` (``G`` = group size), so
the members run as one batched forward over ``(E, G, in)`` and each particle
costs one member evaluation.
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from mbexplore.models import kernels
from mbexplore.models.ensemble import (
    EnsembleLinear,
    FoldedBiasEnsemble,
    ForwardWorkspace,
    GaussianEnsemble,
    NativeFp32Ensemble,
    _warn_kernel_fallback,
    storage_versions,
)
from mbexplore.models.normalizer import Normalizer
from mbexplore.tasks.base import ObsFeatureBlocks, ObsTransform

PROPAGATIONS = ("random_model", "fixed_model", "expectation")
# All-member planning forwards run in row chunks whose hidden activations
# (members x rows x hidden x bytes) stay near this size, so each layer's
# output is still in the core's cache when the bias, the activation and the
# next layer read it. Measured at the cart-pole preset (5 members x 7,000
# rows x 200 units): fp32 in one piece 69.6 ms, in 1,536-row chunks 50.2 ms;
# bf16 in one piece 26.0 ms, in 3,500-row chunks 18.8 ms (both ~6-7 MB; the
# budget gives 1,536 and 3,136 rows). CPUs only: a GPU runs one piece.
PLANNING_CHUNK_BYTES = 6 * 2**20


def _refresh_after_load(model: "DynamicsModel", incompatible_keys) -> None:
    """load_state_dict post hook: rebuild the planning copy from the loaded weights."""
    model.weights_changed()


class DynamicsModel(nn.Module):
    """A probabilistic ensemble over the task's state deltas.

    Args:
        ensemble: the batched Gaussian MLPs; ``in_size`` = model-input features + action dim.
        obs_dim / action_dim: sizes of the raw observation and action.
        obs_to_model_input: task preprocessing of observations, (N, O) -> (N, I).
        no_delta_dims: dims of the observation predicted directly, not as a delta.
        num_elites: members used for propagation (the best on validation).
        propagation: one of :data:`PROPAGATIONS`.
    """

    def __init__(
        self,
        ensemble: GaussianEnsemble,
        obs_dim: int,
        action_dim: int,
        obs_to_model_input: ObsTransform,
        no_delta_dims: tuple[int, ...] = (),
        num_elites: int | None = None,
        propagation: str = "random_model",
    ):
        super().__init__()
        if propagation not in PROPAGATIONS:
            raise ValueError(f"unknown propagation '{propagation}' (allowed: {', '.join(PROPAGATIONS)})")
        self.ensemble = ensemble
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.obs_to_model_input = obs_to_model_input
        self.propagation = propagation
        self.normalizer = Normalizer(ensemble.in_size)
        delta_mask = torch.ones(obs_dim, dtype=torch.bool)
        delta_mask[list(no_delta_dims)] = False
        self.register_buffer("delta_mask", delta_mask)
        n_elites = ensemble.ensemble_size if num_elites is None else num_elites
        self.register_buffer("elites", torch.arange(n_elites))
        # Planning may run on a copy of the weights: reduced precision (bf16 on
        # CPUs with AMX/AVX512-BF16 and on GPUs), with the biases folded into
        # the matmuls (FoldedBiasEnsemble), or fp32 in the native AVX-512 layout
        # (NativeFp32Ensemble); states and returns stay fp32. The copy is not a
        # submodule, so it is neither trained nor checkpointed; it is built when
        # planning first asks for it and again whenever the weights have changed
        # since (see _planning_ensemble).
        self.planning_dtype = torch.float32
        self.planning_kernel = "auto"
        self._planning_copy: list[FoldedBiasEnsemble | NativeFp32Ensemble] = []
        self._planning_copy_key: tuple | None = None  # the weights' storage and versions the copy was made from
        self._planning_params: list[torch.Tensor] = []  # the ensemble's parameters then
        self._weights_frozen = False  # inside frozen_weights(): the copy is not checked again
        self._planning_workspace = ForwardWorkspace()
        # On a CPU with the AVX-512 library a model step's Gaussian noise comes from a counter-based
        # generator keyed by one draw of the planner's generator (kernels.standard_normal: the same
        # distribution as torch.randn, other values; a dealt step on a native forward draws it inside
        # its sampling pass: 164 against 263 us for the cart-pole pass with torch.randn's noise).
        # False: torch.randn in every branch.
        self.native_noise = True
        widths = [m.weight.shape[-1] for m in ensemble.modules() if isinstance(m, EnsembleLinear)]
        self._widest_layer = max(widths, default=2 * obs_dim)  # sizes the planning row chunks
        # Per-dim std of the training targets (set by the trainer). With
        # `normalize_disagreement` the eq. 3.1 variance is taken over targets
        # divided by it, so no single large-scale dim dominates; the thesis
        # used raw deltas (False).
        self.register_buffer("target_scale", torch.ones(obs_dim))
        self.normalize_disagreement = False
        # After any load_state_dict that reaches these weights, this model's own or a
        # parent module's (torch runs submodules' post hooks, not their load_state_dict).
        self.register_load_state_dict_post_hook(_refresh_after_load)

    def set_planning_dtype(self, dtype: torch.dtype, kernel: str = "auto") -> None:
        """Plan in ``dtype`` (torch.float32 or torch.bfloat16 / float16); ``kernel`` is
        ``planner.kernel`` (see :class:`~mbexplore.models.ensemble.FoldedBiasEnsemble`)."""
        self.planning_dtype = dtype
        self.planning_kernel = kernel
        self.weights_changed()

    def weights_changed(self) -> None:
        """Drop the planning copy (rebuilt from the current weights when planning next asks for
        it) and the ensemble's cached weights for row blocks; called after every training and load.
        Changes that bump the parameters' version counters (in-place updates, a direct
        ``ensemble.load_state_dict``) are noticed without it; PyTorch's fused optimizers do not
        bump them, so after training with one, call this."""
        self.ensemble.clear_inference_cache()
        self._planning_copy.clear()
        self._planning_copy_key = None
        self._planning_params = []

    def _weights_key(self) -> tuple:
        """The parameters' storage and version counters (a new dtype or kernel goes through
        set_planning_dtype, new parameter tensors through _apply or a load, both weights_changed)."""
        return storage_versions(self._planning_params)

    def _build_planning_copy(self) -> None:
        self._planning_copy.clear()
        # Normal tensors even when first asked for inside the planner's inference mode.
        with torch.inference_mode(False), torch.no_grad():
            if self.planning_dtype != torch.float32:
                self._planning_copy.append(FoldedBiasEnsemble(self.ensemble, self.planning_dtype, self.planning_kernel))
            elif (self.planning_kernel == "auto" and isinstance(self.ensemble, GaussianEnsemble)
                  and self.ensemble.head.weight.device.type == "cpu" and self.ensemble.head.weight.dtype == torch.float32):
                # fp32 on a CPU: the native AVX-512 forward where it builds (NativeFp32Ensemble)
                if NativeFp32Ensemble.supports(self.ensemble):
                    self._planning_copy.append(NativeFp32Ensemble(self.ensemble))
                elif NativeFp32Ensemble.supports_activation(self.ensemble):
                    _warn_kernel_fallback(kernels.native_status(), "AVX-512, but the native fp32 forward",
                                          "1.2-1.4x")

    def _apply(self, fn, recurse: bool = True):
        # .to(device), .cuda(), .double(), ... move or cast the ensemble; the planning
        # copy is no submodule, so it is rebuilt from the moved weights.
        result = super()._apply(fn, recurse)
        self.weights_changed()
        return result

    @property
    def _planning_ensemble(self) -> GaussianEnsemble | FoldedBiasEnsemble | NativeFp32Ensemble:
        """What planning runs: the reduced-precision copy, the native fp32 copy, or the fp32 ensemble
        itself; the copy (re)built first when the weights are not those it was made from (their
        storage or version counter changed: ~30 us for the thesis's 26 parameters, so a planner
        evaluation checks once, in :meth:`frozen_weights`)."""
        if self._planning_copy_key is None or (not self._weights_frozen and self._weights_key() != self._planning_copy_key):
            self._planning_params = list(self.ensemble.parameters())
            self._build_planning_copy()
            self._planning_copy_key = self._weights_key()
        return self._planning_copy[0] if self._planning_copy else self.ensemble

    @contextlib.contextmanager
    def frozen_weights(self):
        """Promise that the weights do not change inside the block (one planner evaluation): the
        planning copy is checked against them once, on entry, instead of at every model step
        (the 26 parameters' storage and versions took ~30 us a step: 2 ms of a HalfCheetah
        planning step). Nests; ``weights_changed`` still drops the copy."""
        outer = self._weights_frozen
        try:
            self._weights_frozen = False
            self._planning_ensemble  # noqa: B018 - (re)built here if the weights changed since
            self._weights_frozen = True
            yield self
        finally:
            self._weights_frozen = outer

    def _plan_forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The ensemble forward used in planning, in ``planning_dtype``; outputs in fp32."""
        mean, logvar = self._planning_ensemble(x, members, workspace=self._planning_workspace)
        return mean.float(), logvar.float()

    def _plan_forward_unclamped(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """All members on ``x`` (B, N, in) in ``planning_dtype``: mean in fp32, the raw
        log-variance unclamped (see :meth:`_planning_logvar`), in ``planning_dtype`` (fp32 from
        a native forward: the AMX kernel's head never rounds to bf16)."""
        mean, raw_logvar = self._planning_ensemble.forward_unclamped(x, workspace=self._planning_workspace)
        return mean.float(), raw_logvar

    def _planning_logvar(self, raw_logvar: torch.Tensor) -> torch.Tensor:
        """The soft clamp of the planning ensemble on rows of :meth:`_plan_forward_unclamped`, in fp32.

        Elementwise, in the same dtype as :meth:`_plan_forward` applies it, so the
        selected rows get the values the full forward would have given them.
        """
        return self._planning_ensemble.clamp_logvar(raw_logvar).float()

    @property
    def ensemble_size(self) -> int:
        return self.ensemble.ensemble_size

    @property
    def num_elites(self) -> int:
        return int(self.elites.numel())

    def _elite_members(self) -> torch.Tensor | None:
        """Member index tensor for the ensemble forward, or None when all members are elites."""
        return None if self.num_elites == self.ensemble_size else self.elites

    # ------------------------------------------------------------ data transforms

    def raw_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Unnormalized model input: (N, O), (N, A) -> (N, I + A)."""
        return torch.cat(self.raw_input_blocks(obs, action), dim=-1)

    def raw_input_blocks(self, obs: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
        """:meth:`raw_input` as column blocks to lay side by side, not yet concatenated: the task's
        features (its :class:`~mbexplore.tasks.base.ObsFeatureBlocks`' blocks, or the whole
        transform's output), then the action. (N, O), (N, A) -> [(N, w_i)], sum w_i = I + A."""
        transform = self.obs_to_model_input
        features = transform.blocks(obs) if isinstance(transform, ObsFeatureBlocks) else [transform(obs)]
        return [*features, action]

    def model_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalized model input: (N, O), (N, A) -> (N, I + A)."""
        return self.normalizer.normalize(self.raw_input(obs, action))

    def target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """Training target: ``next_obs - obs`` on delta dims, ``next_obs`` on the others. (N, O)."""
        return torch.where(self.delta_mask, next_obs - obs, next_obs)

    def to_next_obs(self, obs: torch.Tensor, predicted_target: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`target`: (N, O), (N, O) -> (N, O)."""
        return torch.where(self.delta_mask, obs + predicted_target, predicted_target)

    # ------------------------------------------------------------ forward passes

    def predict_all_members(
        self, obs: torch.Tensor, action: torch.Tensor, planning: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member on every input: (N, O), (N, A) -> mean, logvar (B, N, O) of the target.

        ``planning`` uses the planning precision; otherwise full fp32 weights.
        """
        if not planning:
            x = self.model_input(obs, action)
            return self.ensemble(x.unsqueeze(0).expand(self.ensemble_size, -1, -1))
        mean, raw_logvar = self._plan_all_members(obs, action)
        return mean, self._planning_logvar(raw_logvar)

    def _plan_all_members(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member on every input in the planning precision, in row chunks on CPUs with torch's kernels:
        (N, O), (N, A) -> mean (B, N, O) in fp32 and the unclamped log-variance (B, N, O)
        in ``planning_dtype`` or, from a native forward, fp32 (the planner clamps only the rows it
        samples from)."""
        x = self.model_input(obs, action)
        ensemble = self._planning_ensemble
        if getattr(ensemble, "native_forward", False):
            # The native forwards run depth first, each strip's activations in the core's cache: one
            # call for all rows (cart-pole explore shape, 5 x 7,000 rows, interleaved medians: fp32 30.7
            # against 32.0 ms in 1,536-row chunks, bf16 6.8 against 7.3 ms in 3,136-row ones).
            return ensemble.forward_unclamped(x.unsqueeze(0).expand(self.ensemble_size, -1, -1))
        chunk = self.planning_chunk_rows() if x.device.type == "cpu" else max(1, x.shape[0])
        parts = [
            self._plan_forward_unclamped(x[i : i + chunk].unsqueeze(0).expand(self.ensemble_size, -1, -1))
            for i in range(0, max(1, x.shape[0]), chunk)
        ]
        if len(parts) == 1:
            return parts[0]
        return torch.cat([m for m, _ in parts], dim=1), torch.cat([v for _, v in parts], dim=1)

    def planning_chunk_rows(self) -> int:
        """Rows per all-member planning forward: :data:`PLANNING_CHUNK_BYTES` of hidden activations,
        rounded down to a multiple of 64 so the rows split into equal blocks for the threads
        (:func:`~mbexplore.models.ensemble.thread_balanced_blocks`)."""
        rows = PLANNING_CHUNK_BYTES // (self.ensemble_size * self._widest_layer * self.planning_dtype.itemsize)
        return max(256, rows // 64 * 64)

    def draw_assignment(self, num_particles: int, generator: torch.Generator) -> torch.Tensor:
        """A balanced random dealing of ``num_particles`` particles to the elites (padded perm).

        When ``num_particles`` is not a multiple of the elites, the padding slots
        take the last place of the last groups, so every member gets
        ``floor`` or ``ceil`` of the share.
        """
        n_members = self.num_elites
        group = math.ceil(num_particles / n_members)
        padded = group * n_members
        perm = torch.randperm(num_particles, generator=generator, device=generator.device)
        if padded == num_particles:
            return perm
        is_pad = torch.zeros(padded, dtype=torch.bool, device=perm.device)
        is_pad[torch.arange(n_members - (padded - num_particles), n_members, device=perm.device) * group + group - 1] = True
        # The slots in order, the particles' first, then the padding's (a stable sort, not a boolean
        # mask: a mask's size is data, which on a GPU is a host synchronization).
        slots = torch.argsort(is_pad.to(torch.uint8), stable=True)
        dealing = torch.empty(padded, dtype=perm.dtype, device=perm.device)
        dealing.index_copy_(0, slots[:num_particles], perm)
        dealing.index_copy_(0, slots[num_particles:], torch.arange(num_particles, padded, device=perm.device))
        return dealing

    def member_of_particle(self, assignment: torch.Tensor, num_particles: int) -> torch.Tensor:
        """Which member (index into all B) steps each particle under ``assignment``: (N,)."""
        group = assignment.numel() // self.num_elites
        return self.elites[self._inverse_dealing(assignment)[:num_particles] // group]

    def _inverse_dealing(self, assignment: torch.Tensor) -> torch.Tensor:
        """The inverse permutation of a dealing: ``slot[assignment[j]] = j``, (padded,).

        ``index_copy_`` rather than ``slot[assignment] = ...`` (advanced-index
        assignment is several times slower on a CPU); it takes int64 indices only.
        """
        index = assignment.long()
        slot = torch.empty_like(index)
        return slot.index_copy_(0, index, torch.arange(index.numel(), device=index.device))

    def step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        generator: torch.Generator,
        assignment: torch.Tensor | None = None,
        with_disagreement: bool = False,
        repeats: int = 1,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Sample next observations for a batch of particles.

        Args:
            obs: (N, O) current particle states; action: (N, A).
            generator: source of the dealing (``random_model``) and the Gaussian noise.
            assignment: a dealing from :meth:`draw_assignment` (``fixed_model``); drawn
                here when None.
            with_disagreement: also return the eq. 3.1 variance across all B members'
                means per particle. The same all-member forward then also gives each
                particle's own member's output, so this costs B evaluations per
                particle, not B + 1.
            repeats: the rows come in consecutive groups of ``repeats`` identical
                ``(obs, action)`` pairs (the planner's first model step: every
                particle of a candidate starts from the current state). Where that
                saves evaluations (with the disagreement, or when ``repeats`` > B)
                the members run once per group, not once per particle: B x N /
                repeats member evaluations instead of N (or B x N with the
                disagreement); otherwise the rows run as usual. What is computed is
                unchanged; each particle still gets its own member and its own noise.

        Returns:
            next_obs (N, O), and the disagreement (N,) or None.
        """
        n = obs.shape[0]
        if repeats > 1 and n % repeats:
            raise ValueError(f"{n} rows do not form groups of {repeats}")
        if self.propagation == "expectation":
            mean, _ = self._plan_all_members(obs[::repeats], action[::repeats])  # no variance: no clamp
            prediction = mean[self.elites].mean(dim=0).repeat_interleave(repeats, dim=0)
            disagreement = self.disagreement_of(mean).repeat_interleave(repeats) if with_disagreement else None
            return self.to_next_obs(obs, prediction), disagreement

        if assignment is None:
            assignment = self.draw_assignment(n, generator)
        disagreement = None
        # Without the disagreement, running all B members once per group pays
        # only when a group is larger than B (B x N / repeats < N evaluations).
        if with_disagreement or repeats > self.ensemble_size:
            # (B, N / repeats, O): every member on every distinct input.
            mean_all, raw_logvar_all = self._plan_all_members(obs[::repeats], action[::repeats])
            member = self.member_of_particle(assignment, n)
            group = torch.arange(n, device=obs.device) // repeats
            # Only each particle's own member's variance is sampled from: clamp
            # (and widen to fp32) those N rows, not all B x N.
            mean, logvar = mean_all[member, group], self._planning_logvar(raw_logvar_all[member, group])
            if with_disagreement:
                disagreement = self.disagreement_of(mean_all).repeat_interleave(repeats)
        elif self._kernel_deals(obs, action):
            return self._kernel_dealt_step(obs, action, assignment, generator), None
        else:
            x = self.model_input(obs, action)
            padded = assignment.numel()
            if padded > n:
                x = torch.cat([x, x.new_zeros(padded - n, x.shape[1])])
            # index_select, not x[assignment]: the same rows, 3-4x faster on a CPU
            # (7,000 x 6 fp32: 47 against 138 us; scattering the outputs back
            # with `mean[assignment] = ...` took 259 us, the gather below 59 us).
            grouped = x.index_select(0, assignment).view(self.num_elites, padded // self.num_elites, x.shape[1])
            mean_g, logvar_g = self._plan_forward(grouped, self._elite_members())
            # Grouped row j holds particle assignment[j]: particle i is row slot[i].
            slot = self._inverse_dealing(assignment)[:n]
            mean = mean_g.reshape(padded, self.obs_dim).index_select(0, slot)
            logvar = logvar_g.reshape(padded, self.obs_dim).index_select(0, slot)
        if self._draws_native_noise(mean):
            noise = kernels.standard_normal(kernels.draw_noise_key(generator), tuple(mean.shape))
        else:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        prediction = mean + torch.exp(0.5 * logvar) * noise
        return self.to_next_obs(obs, prediction), disagreement

    def _draws_native_noise(self, like: torch.Tensor) -> bool:
        """Whether a step's noise for fp32 CPU values like ``like`` comes from kernels.standard_normal
        (:attr:`native_noise`, where the AVX-512 library runs): every branch of :meth:`step` draws it
        the same way, so the branches agree for one generator state."""
        return (self.native_noise and like.device.type == "cpu" and like.dtype == torch.float32
                and kernels.native_status().available)

    def _kernel_deals(self, obs: torch.Tensor, action: torch.Tensor) -> bool:
        """Whether a dealt model step of these fp32 states and actions runs end to end natively
        (:meth:`_kernel_dealt_step`); other dtypes take the torch branch."""
        ensemble = self._planning_ensemble
        return (getattr(ensemble, "native_forward", False) and kernels.sample_step_supports(self.obs_dim)
                and obs.dtype == action.dtype == torch.float32)

    def _kernel_dealt_step(
        self, obs: torch.Tensor, action: torch.Tensor, assignment: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """:meth:`step`'s dealt branch with a native forward (AMX bf16 or AVX-512 fp32), in three
        native calls instead of ~15 torch ops: the input's blocks (:meth:`raw_input_blocks`, read in
        place) concatenated, normalized, dealt (and for bf16 rounded) in one pass
        (``ensemble.gather_input``), the members' layers, and the
        clamp, the sample and the delta in one pass back to particle order
        (:func:`~mbexplore.models.kernels.sample_next_obs`). The dealing is drawn as in the torch
        branch; the noise in the sampling pass from one key drawn from ``generator``
        (:attr:`native_noise`; with it False, torch.randn's values as the torch branch draws them, and
        then the torch branch's values but for exp's last bits). (N, O) -> (N, O)."""
        ensemble = self._planning_ensemble
        n, padded = obs.shape[0], assignment.numel()
        assignment = assignment.long()  # the torch branch takes int32 dealings too
        h = ensemble.gather_input(self.raw_input_blocks(obs, action), self.normalizer.mean, self.normalizer.std,
                                  assignment)
        mean, raw_logvar = ensemble.kernel_forward_padded(h.view(self.num_elites, padded // self.num_elites, -1),
                                                          self._elite_members())
        if self._draws_native_noise(obs):
            noise, key = None, kernels.draw_noise_key(generator)
        else:
            noise, key = torch.randn((n, self.obs_dim), generator=generator, dtype=torch.float32), None
        return kernels.sample_next_obs(mean.view(padded, self.obs_dim), raw_logvar.view(padded, self.obs_dim), assignment,
                                       noise, obs, self.delta_mask, *ensemble.kernel_logvar_bounds, noise_key=key)

    def disagreement_of(self, member_means: torch.Tensor) -> torch.Tensor:
        """Eq. 3.1: unbiased variance across members of the predicted means, averaged over dims.

        member_means: (B, N, O) -> (N,). Scaled per dim by ``target_scale`` when
        ``normalize_disagreement`` is set.
        """
        if self.normalize_disagreement:
            member_means = member_means / self.target_scale
        # Written out rather than Tensor.var(dim=0): torch's var reduces over
        # the leading dim of a (5, 7,000, 4) tensor with a slow strided kernel
        # (5.3 ms, as long as a quarter of the bf16 forward); this is ~10x faster.
        centered = member_means - member_means.mean(dim=0, keepdim=True)
        return centered.square().sum(dim=0).mean(dim=-1) / (member_means.shape[0] - 1)

    @torch.no_grad()
    def disagreement(self, obs: torch.Tensor, action: torch.Tensor, chunk: int = 16384) -> torch.Tensor:
        """Eq. 3.1 for each transition of a dataset, in full precision: (N, O), (N, A) -> (N,)."""
        parts = [
            self.disagreement_of(self.predict_all_members(obs[i : i + chunk], action[i : i + chunk])[0])
            for i in range(0, obs.shape[0], chunk)
        ]
        return torch.cat(parts) if parts else obs.new_zeros(0)
