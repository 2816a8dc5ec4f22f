"""Fitting the ensemble: bootstrap, Gaussian NLL, weight decay, early stopping, elites.

One call of :meth:`EnsembleTrainer.fit` is one "train the dynamics model" of
the PETS loop (thesis Alg. 3.1 line 4), following what the thesis's mbrl-lib
trainer did:

* input statistics are refitted on all data first;
* a ``validation_ratio`` share of the data (shuffled) is held out; the rest is
  resampled with replacement once per member (the bootstrap of PETS);
* each epoch visits every member's sample in a shared shuffled order, in
  batches of ``batch_size``, minimizing the summed per-member NLL (eq. 2.5)
  with Adam and weight decay;
* after each epoch every member's MSE on the held-out data (on the training
  data when the ratio is 0) is scored; when any member improves by more than
  ``improvement_threshold`` (relative) the weights are kept as the best so
  far, and ``patience`` epochs without improvement stop the fit;
* the best weights are restored and the ``num_elites`` best members marked.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
import torch

from mbexplore.models.dynamics import DynamicsModel


@dataclass(frozen=True)
class FitResult:
    """What one model training did, for ``model_train.csv``."""

    epochs: int
    train_loss: float  # mean per-member loss (2 x NLL without log 2 pi) over the last epoch's batches
    val_score: float  # mean over members of the MSE on the evaluation data, after restoring the best weights
    num_train: int
    num_val: int
    duration_s: float


class EnsembleTrainer:
    """Trains a :class:`DynamicsModel` on transitions; keeps its Adam state across fits."""

    def __init__(
        self,
        model: DynamicsModel,
        lr: float = 7.5e-4,
        weight_decay: float = 3e-5,
        batch_size: int = 256,
        num_epochs: int = 25,
        patience: int = 25,
        validation_ratio: float = 0.0,
        bootstrap: bool = True,
        improvement_threshold: float = 0.01,
    ):
        self.model = model
        self.batch_size, self.num_epochs, self.patience = batch_size, num_epochs, patience
        self.validation_ratio, self.bootstrap = validation_ratio, bootstrap
        self.improvement_threshold = improvement_threshold
        params = [p for p in model.ensemble.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)

    @torch.no_grad()
    def _scores(self, x: torch.Tensor, y: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
        """Per-member MSE of the predicted mean: x (N, in), y (N, O) -> (B,)."""
        ensemble = self.model.ensemble
        total = torch.zeros(ensemble.ensemble_size, dtype=torch.float64, device=x.device)
        for start in range(0, x.shape[0], chunk):
            xb = x[start : start + chunk]
            mean, _ = ensemble(xb.unsqueeze(0).expand(ensemble.ensemble_size, *xb.shape))
            total += ((mean - y[start : start + chunk]) ** 2).mean(dim=-1).sum(dim=-1).double()
        return total / x.shape[0]

    def fit(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, rng: np.random.Generator
    ) -> FitResult:
        """Fit on transitions obs (N, O), action (N, A), next_obs (N, O); returns what happened."""
        start_time = time.perf_counter()
        model, ensemble = self.model, self.model.ensemble
        n_members = ensemble.ensemble_size
        model.normalizer.fit(model.raw_input(obs, action))
        x = model.model_input(obs, action)
        y = model.target(obs, next_obs)
        scale = y.std(dim=0, unbiased=False) if y.shape[0] > 1 else torch.ones_like(y[0])
        model.target_scale.copy_(torch.where(scale > 1e-12, scale, torch.ones_like(scale)))

        n = x.shape[0]
        order = rng.permutation(n)
        n_val = int(n * self.validation_ratio)
        val_idx, train_idx = order[:n_val], order[n_val:]
        n_train = len(train_idx)
        if self.bootstrap:
            member_idx = train_idx[rng.integers(0, n_train, size=(n_members, n_train))]
        else:
            member_idx = np.tile(train_idx, (n_members, 1))
        eval_idx = torch.as_tensor(val_idx if n_val > 0 else train_idx, device=x.device)
        x_eval, y_eval = x[eval_idx], y[eval_idx]

        ensemble.train()
        best_scores = self._scores(x_eval, y_eval)
        best_state = None
        epochs_since_improvement = 0
        epochs_run = 0
        train_loss = float("nan")
        for _ in range(self.num_epochs):
            epochs_run += 1
            positions = rng.permutation(n_train)
            batch_losses = []
            for begin in range(0, n_train, self.batch_size):
                idx = torch.as_tensor(member_idx[:, positions[begin : begin + self.batch_size]], device=x.device)
                loss = ensemble.gaussian_nll(x[idx], y[idx])  # idx (B, b) -> x[idx] (B, b, in)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                batch_losses.append(loss.item() / n_members)
            train_loss = float(np.mean(batch_losses))
            scores = self._scores(x_eval, y_eval)
            improvement = (best_scores - scores) / best_scores.abs().clamp_min(1e-12)
            improved = improvement > self.improvement_threshold
            if bool(improved.any()):
                # Every member's best moves, also by gains below the threshold (mbrl-lib's
                # torch.minimum): small gains then do not add up against a stale best.
                best_scores = torch.minimum(best_scores, scores)
                best_state = copy.deepcopy(ensemble.state_dict())
                epochs_since_improvement = 0
            else:
                epochs_since_improvement += 1
            if epochs_since_improvement >= self.patience:
                break
        if best_state is not None:
            ensemble.load_state_dict(best_state)
        ensemble.eval()
        final_scores = self._scores(x_eval, y_eval)
        model.elites.copy_(torch.argsort(final_scores)[: model.num_elites].sort().values)
        model.weights_changed()
        return FitResult(
            epochs=epochs_run,
            train_loss=train_loss,
            val_score=float(final_scores.mean()),
            num_train=n_train,
            num_val=n_val,
            duration_s=time.perf_counter() - start_time,
        )
