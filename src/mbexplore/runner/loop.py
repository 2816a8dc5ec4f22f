"""The training loop (PETS; thesis Alg. 3.1), with exact checkpoint and resume.

One environment step, in order:

1. reset the environment (and the agent's warm start) if the last episode ended;
2. act: random during the first ``initial_exploration_steps`` steps, then MPC;
3. step the environment and store the transition; at an episode's end, log it;
4. at the end of the random trial and every ``freq_train_model`` steps after
   it: refit the model;
5. every ``freq_model_checkpoint`` steps after the random trial (the thesis's
   code counted its steps from there), and at the run's last step: checkpoint.

Every random draw comes from generators seeded from the run's seed, and all of
them are saved in the checkpoint with the environment, the model, its Adam
state, the buffer and the agent's warm start, so a resumed run continues with
exactly the numbers the uninterrupted run would have produced.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mbexplore.config import (EXPLORATION_AGENTS, ConfigError, ExperimentConfig, RunNeverTrainsWarning,
                              never_trains_message)
from mbexplore.data import ReplayBuffer
from mbexplore.exploration import (
    EpsilonSchedule,
    ExplorationObjective,
    UncertaintySampling,
    steps_after_random_trial,
)
from mbexplore.planning import RandomAgent
from mbexplore.runner.build import build_model, build_model_trainer, build_mpc_agent, resolve_device, seeded_generator
from mbexplore.runner.run_dir import (
    MODEL_TRAIN_COLUMNS,
    RESULTS_COLUMNS,
    UNCERTAINTY_COLUMNS,
    RunDirectory,
    RunDirectoryInUse,
    RunLock,
    atomic_torch_save,
    atomic_write_text,
)
from mbexplore.tasks import Task, get_task

CHECKPOINT_VERSION = 1


@dataclass
class RunSummary:
    """What a finished (or stopped) run reports."""

    run_dir: Path
    env_steps: int
    episodes: int
    best_return: float
    last_return: float
    first_best_step: int | None  # env_step at the end of the first episode with the best return
    wall_time_s: float


class RunInterrupted(RuntimeError):
    """A run object whose step an exception interrupted is asked to go on (resume the run instead)."""


def warn_if_run_never_trains(config: ExperimentConfig) -> None:
    """A :class:`RunNeverTrainsWarning` where :func:`never_trains_message` has a reason."""
    message = never_trains_message(config)
    if message is not None:
        warnings.warn(RunNeverTrainsWarning(message), stacklevel=3)


class TrainingRun:
    """All state of one training run, built from a validated config.

    Args:
        config: the run's configuration.
        run_dir: where its files go (must exist; :func:`mbexplore.runner.api.start_run` prepares it).
        task: the task object; built from ``config.task`` when None (a user's own
            task is passed here, see the README's Python API).
    """

    def __init__(self, config: ExperimentConfig, run_dir: RunDirectory, task: Task | None = None):
        self.config = config
        self.run_dir = run_dir
        # The run directory's lock, taken by start_run / resume_run for as long as this
        # object trains there; close() (or the process's end) gives it back.
        self.lock: RunLock | None = None
        self.task = task or get_task(config.task, config.train.trial_length)
        self.device = resolve_device(config.device)
        warn_if_run_never_trains(config)
        # Child i of a SeedSequence depends only on (seed, i): a stream added at the
        # end leaves the others, and every earlier run's numbers, as they were.
        streams = np.random.SeedSequence(config.seed).spawn(8)
        model_init = seeded_generator(streams[0], torch.device("cpu"))
        self.plan_generator = seeded_generator(streams[1], self.device)
        self.train_rng = np.random.default_rng(streams[2])
        self.action_rng = np.random.default_rng(streams[3])
        self.env_seed = int(streams[4].generate_state(1)[0])

        self.env = self.task.make_env()
        low = np.asarray(self.env.action_space.low, dtype=np.float32)
        high = np.asarray(self.env.action_space.high, dtype=np.float32)
        self.model = build_model(config, self.task, self.device, model_init)
        self.model_trainer = build_model_trainer(config, self.model)
        self.model.normalize_disagreement = config.exploration.normalize_variance
        self.explores = config.agent in EXPLORATION_AGENTS
        ex = config.exploration
        self.objective = ExplorationObjective(ex.uncertainty_map, ex.reward_map) if self.explores else None
        self.mpc_agent = build_mpc_agent(
            config, self.task, self.model, low, high, self.plan_generator, step_objective=self.objective
        )
        self.random_agent = RandomAgent(low, high, self.action_rng)
        if self.explores:
            # D_unc comes from its own copy of the environment (thesis 3.2.3), acted
            # on by pi_u: uniform random, or MPC on the task reward alone.
            self.unc_env = self.task.make_env()
            self.unc_env_seed = int(streams[5].generate_state(1)[0])
            self.unc_rng = np.random.default_rng(streams[6])
            if config.agent == "explore-random":
                self.unc_agent = RandomAgent(low, high, self.unc_rng)
            else:
                # pi_u plans from its own generator, so collecting D_unc leaves the
                # training planner's random numbers alone (with eps = 0 an
                # explore-policy run then acts exactly as the PETS run of its seed).
                self.unc_plan_generator = seeded_generator(streams[7], self.device)
                self.unc_agent = build_mpc_agent(config, self.task, self.model, low, high, self.unc_plan_generator)
            self.epsilon_schedule = EpsilonSchedule(smoothing=ex.epsilon_smoothing)
            self.sampling = UncertaintySampling(
                frequency=ex.uncertainty_sample_freq or config.train.trial_length,
                adaptive=ex.adaptive_uncertainty_freq,
                trial_length=config.train.trial_length,
                num_steps=steps_after_random_trial(config.train.num_steps, config.train.random_steps),
            )
        self.unc_env_seeded = False
        self.d_unc: dict[str, np.ndarray] | None = None
        self.uncertainty_env_steps = 0
        self.model_uncertainty = float("nan")
        capacity = config.train.num_steps
        try:
            self.buffer = ReplayBuffer(capacity, self.task.obs_dim, self.task.action_dim)
        except (MemoryError, ValueError, OverflowError):  # numpy: MemoryError, or "array is too big"
            raise ConfigError(
                f"train.num_steps={capacity}: a replay buffer of that many transitions does not fit in this "
                "machine's memory (it holds every step of the run); give fewer steps"
            ) from None

        self.results = run_dir.csv_log("results.csv", RESULTS_COLUMNS)
        self.model_log = run_dir.csv_log("model_train.csv", MODEL_TRAIN_COLUMNS)
        self.uncertainty_log = run_dir.csv_log("uncertainty.csv", UNCERTAINTY_COLUMNS)
        # Loop state (all of it goes into the checkpoint).
        self.env_step = 0
        self.episode = 0
        self.model_trainings = 0
        self.obs: np.ndarray | None = None
        self.episode_reward = 0.0
        self.episode_length = 0
        self.env_seeded = False
        self.elapsed_before = 0.0
        self.state_saved_at_step: int | None = None  # env step of the last resume state written or loaded
        # The step an exception (Ctrl-C included) interrupted: its planning, model training or
        # logging may be half done, so this object must not go on (see run()).
        self.interrupted_in_step: int | None = None
        self.returns: list[float] = []
        self.best_return = -float("inf")
        self.first_best_step: int | None = None
        self._tb = None
        self._start = time.perf_counter()

    def close(self) -> None:
        """Give back the run directory's lock (the run can be resumed by another process)."""
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _hold_lock(self) -> None:
        """Take the run directory's lock unless this object holds it already (start_run /
        resume_run took it); refuse when another process saved the run since this object did."""
        if self.lock is not None and self.lock.held:
            return
        self.lock = self.run_dir.lock()
        # The status names the step of the last saved state. If it is not the one this
        # object last saved or loaded (0: none yet), someone else trained the run meanwhile.
        # (An object interrupted inside a step never gets here: run() refuses it, see RunInterrupted.)
        saved_step = self.run_dir.status().get("env_step")
        own_step = self.state_saved_at_step or 0
        if isinstance(saved_step, int) and saved_step != own_step:
            self.close()
            raise RunDirectoryInUse(
                f"{self.run_dir.path} was saved at step {saved_step} by another process since this run "
                f"object saved or loaded step {own_step}; resume it again (mbexplore.resume_run)"
            )
        # Another process may have resumed the run meanwhile and been killed before its next
        # save: the rows it logged after this object's step (a half-written last line too)
        # are on the disk but in no saved state, and this object will log those episodes
        # again. Cut them, as a resume does.
        try:
            self._cut_logs_to_own_rows()
        except BaseException:
            self.close()  # run() has not begun: nothing else gives the lock back
            raise

    def _cut_logs_to_own_rows(self) -> None:
        """Cut each log back to the rows this object's state counts (RuntimeError if it holds fewer)."""
        self.results.truncate(self.episode)
        self.model_log.truncate(self.model_trainings)
        self.uncertainty_log.truncate(self.model_trainings)

    def __enter__(self) -> "TrainingRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop

    @property
    def uses_model(self) -> bool:
        return self.config.agent != "random"

    def wall_time(self) -> float:
        return self.elapsed_before + time.perf_counter() - self._start

    def run(self, progress: bool = True, until: int | None = None) -> RunSummary:
        """Train until ``train.num_steps`` environment steps; returns the summary.

        ``until`` stops earlier, after that many steps: the resume state is
        written at that step (so nothing is redone), and the run is finished
        only when it reaches ``train.num_steps``.
        """
        cfg = self.config.train
        stop = cfg.num_steps if until is None else min(until, cfg.num_steps)
        if self.interrupted_in_step is not None:
            raise RunInterrupted(
                f"this run object was interrupted inside step {self.interrupted_in_step}, so its state may be "
                f"half updated; continue from the last save (step {self.state_saved_at_step or 0}) with "
                f"mbexplore.resume_run('{self.run_dir.path}')"
            )
        self._hold_lock()
        try:
            for log in (self.results, self.model_log, self.uncertainty_log):
                log.ensure()
            bar = _progress_bar(cfg.num_steps, self.env_step, progress, self.config)
            try:
                while self.env_step < stop:
                    step = self.env_step + 1
                    try:
                        self._one_step(bar)
                    except BaseException:
                        self.interrupted_in_step = step
                        raise
                if 0 < self.env_step < cfg.num_steps and self.state_saved_at_step != self.env_step:
                    try:
                        self.save_checkpoint(model_snapshot=False)
                    except BaseException:  # a save cut short (Ctrl-C) leaves this object as a step would
                        self.interrupted_in_step = self.env_step
                        raise
            finally:
                bar.close()
            if self.env_step >= cfg.num_steps:
                self.run_dir.write_status("finished", env_step=self.env_step, episodes=self.episode)
        finally:
            self.close()  # the logs are complete up to the saved state: others may resume now
        return self.summary()

    def _one_step(self, bar) -> None:
        cfg = self.config.train
        if self.obs is None:
            self.obs, _ = self.env.reset(seed=None if self.env_seeded else self.env_seed)
            self.env_seeded = True
            self.mpc_agent.reset()
            self.episode_reward, self.episode_length = 0.0, 0
        random_phase = self.env_step < cfg.random_steps or not self.uses_model
        agent = self.random_agent if random_phase else self.mpc_agent
        action = agent.act(self.obs)
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.env_step += 1
        # The random trial ends after exactly `random_steps` steps (SPEC); an
        # episode still running then is cut like a time limit.
        truncated = bool(truncated) or (self.uses_model and self.env_step == cfg.random_steps)
        self.buffer.add(self.obs, action, next_obs, float(reward), bool(terminated), truncated)
        self.obs = next_obs
        self.episode_reward += float(reward)
        self.episode_length += 1
        bar.update(1)
        if terminated or truncated:
            self._end_episode()
        # Refit right after the step that completes the random trial, then every
        # freq_train_model steps: the model the next action plans with, and the
        # one the checkpoint at this step holds.
        since_random = self.env_step - cfg.random_steps
        trained = self.uses_model and since_random >= 0 and since_random % cfg.freq_train_model == 0
        if trained:
            self.train_model()
        # Model snapshots every freq_model_checkpoint steps after the random trial, as the thesis's
        # code counted them: its checkpoint 10,000 of half-cheetah is our step 11,000, and so ours.
        counted = since_random if self.uses_model else self.env_step
        at_checkpoint = (counted >= 0 and counted % cfg.freq_model_checkpoint == 0) or self.env_step == cfg.num_steps
        # The resume state is also saved after every training, so a killed run
        # redoes at most freq_train_model steps, not freq_model_checkpoint
        # (10,000 on the MuJoCo presets: hours of planning).
        if at_checkpoint or trained:
            self.save_checkpoint(model_snapshot=at_checkpoint)
        if not random_phase:
            bar.set_postfix_str(self._postfix(agent.last_planning_time), refresh=False)

    def _end_episode(self) -> None:
        self.episode += 1
        row = {
            "env_step": self.env_step,
            "episode": self.episode,
            "episode_reward": self.episode_reward,
            "episode_length": self.episode_length,
            "wall_time": round(self.wall_time(), 3),
            "epsilon": self.epsilon,
            "model_uncertainty": self.model_uncertainty,
            "uncertainty_env_steps": self.uncertainty_env_steps,
            "total_env_steps": self.env_step + self.uncertainty_env_steps,
        }
        self.results.append(row)
        self.returns.append(self.episode_reward)
        if self.episode_reward > self.best_return:
            self.best_return, self.first_best_step = self.episode_reward, self.env_step
        self.tensorboard.add_scalar("episode/reward", self.episode_reward, self.env_step)
        self.tensorboard.add_scalar("episode/length", self.episode_length, self.env_step)
        self.obs = None

    def train_model(self) -> None:
        """Refit the ensemble on the whole buffer (Alg. 3.1 line 4)."""
        data = self.buffer.arrays()
        as_tensor = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        fit = self.model_trainer.fit(
            as_tensor(data["obs"]), as_tensor(data["action"]), as_tensor(data["next_obs"]), self.train_rng
        )
        self.model_trainings += 1
        self.model_log.append(
            {
                "env_step": self.env_step,
                "epochs": fit.epochs,
                "train_loss": fit.train_loss,
                "val_score": fit.val_score,
                "num_train": fit.num_train,
                "num_val": fit.num_val,
                "duration_s": round(fit.duration_s, 4),
            }
        )
        self.tensorboard.add_scalar("model/train_loss", fit.train_loss, self.env_step)
        self.tensorboard.add_scalar("model/val_score", fit.val_score, self.env_step)
        self.update_uncertainty()

    @property
    def epsilon(self) -> float:
        return self.objective.epsilon if self.objective is not None else 0.0

    def _mean_disagreement(self, obs: np.ndarray, action: np.ndarray) -> float:
        """Eq. 3.4: the mean eq. 3.1 disagreement over a dataset."""
        if len(obs) == 0:
            return float("nan")
        as_tensor = lambda a: torch.as_tensor(a, device=self.device)  # noqa: E731
        return float(self.model.disagreement(as_tensor(obs), as_tensor(action)).double().mean())

    def update_uncertainty(self) -> None:
        """After a training: refresh D_unc when due, evaluate eq. 3.4, update eps (eq. 3.2)."""
        data = self.buffer.arrays()
        last = slice(-self.config.train.trial_length, None)
        full = self._mean_disagreement(data["obs"], data["action"])
        trial = self._mean_disagreement(data["obs"][last], data["action"][last])
        refreshed = False
        if self.explores:
            # Not after the run's last step (unless there is no D_unc yet): no action of
            # this run plans with the eps it would set, and pi_u's trials cost up to
            # 3 x trial_length MPC steps (explore-policy on half-cheetah: 3,000). The
            # training itself still runs there, so the last checkpoint holds a model fit
            # on all the data (the thesis's cart-pole runs also trained at their step
            # 3,000: their last episode ran past it). eps is still updated, on the D_unc
            # held; a run extended later plans with that eps until its next training,
            # which collects (the interval has passed).
            last_step = self.env_step >= self.config.train.num_steps
            if self.sampling.due(self.env_step) and (not last_step or self.d_unc is None):
                self.collect_uncertainty_data()
                refreshed = True
                # The next interval follows the eps in force when D_unc was
                # collected (the previous training's), as the thesis's code
                # sets it before its eps update (schedule.py).
                self.sampling.collected(self.env_step, self.objective.epsilon)
            self.model_uncertainty = self._mean_disagreement(self.d_unc["obs"], self.d_unc["action"])
            self.objective.epsilon = self.epsilon_schedule.update(self.model_uncertainty)
        self.uncertainty_log.append(
            {
                "env_step": self.env_step,
                "epsilon": self.epsilon,
                "model_uncertainty": self.model_uncertainty,
                "uncertainty_full": full,
                "uncertainty_trial": trial,
                "sigma_max": self.epsilon_schedule.sigma_max if self.explores else float("nan"),
                "d_unc_refreshed": int(refreshed),
                "d_unc_size": 0 if self.d_unc is None else len(self.d_unc["obs"]),
                "uncertainty_sample_freq": self.sampling.frequency if self.explores else 0,
            }
        )
        tb = self.tensorboard
        tb.add_scalar("uncertainty/full", full, self.env_step)
        tb.add_scalar("uncertainty/trial", trial, self.env_step)
        if self.explores:
            tb.add_scalar("uncertainty/d_unc", self.model_uncertainty, self.env_step)
            tb.add_scalar("exploration/epsilon", self.epsilon, self.env_step)

    def collect_uncertainty_data(self) -> None:
        """Fill D_unc with ``num_uncertainty_trajectories`` trials of pi_u on the second env.

        A trial is ``trial_length`` steps, the environment reset whenever an
        episode ends inside it (SPEC; the thesis's code collects step counts,
        not episodes): on a task whose random-policy episodes end early, such
        as cart-pole's ~25 steps, D_unc still holds
        ``num_uncertainty_trajectories x trial_length`` transitions.
        """
        trial_length = self.config.train.trial_length
        observations, actions = [], []
        for _ in range(self.config.exploration.num_uncertainty_trajectories):
            done = True
            for _ in range(trial_length):
                if done:
                    obs, _ = self.unc_env.reset(seed=None if self.unc_env_seeded else self.unc_env_seed)
                    self.unc_env_seeded = True
                    self.unc_agent.reset()
                action = self.unc_agent.act(obs)
                observations.append(obs)
                actions.append(action)
                obs, _, terminated, truncated, _ = self.unc_env.step(action)
                self.uncertainty_env_steps += 1
                done = terminated or truncated
        # float32 as in the replay buffer: a user's env may return float64 observations.
        self.d_unc = {"obs": np.stack(observations).astype(np.float32),
                      "action": np.stack(actions).astype(np.float32)}

    def _postfix(self, planning_time: float) -> str:
        last = f"{self.returns[-1]:.1f}" if self.returns else "-"
        eps = f", eps {self.epsilon:.2f}" if self.explores else ""
        return f"plan {planning_time * 1000:.0f} ms/step, last return {last}{eps}"

    @property
    def tensorboard(self):
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.run_dir.tensorboard_dir), purge_step=self.env_step or None)
        return self._tb

    def summary(self) -> RunSummary:
        return RunSummary(
            run_dir=self.run_dir.path,
            env_steps=self.env_step,
            episodes=self.episode,
            best_return=max(self.returns) if self.returns else float("nan"),
            last_return=self.returns[-1] if self.returns else float("nan"),
            first_best_step=self.first_best_step,
            wall_time_s=self.wall_time(),
        )

    # ------------------------------------------------------------ checkpointing

    def model_state(self) -> dict:
        """What ``model_<step>.pt`` holds: enough to plan with the model later."""
        return {
            "version": CHECKPOINT_VERSION,
            "device_type": self.device.type,  # the device it was trained on
            "env_step": self.env_step,
            "task": self.config.task,
            "agent": self.config.agent,
            "model": self.model.state_dict(),
        }

    def save_checkpoint(self, model_snapshot: bool = True) -> None:
        """Model snapshot for analysis (optional), then the full state for resume (both atomic)."""
        if model_snapshot and self.uses_model and self.model_trainings > 0:
            atomic_torch_save(self.run_dir.model_checkpoint_path(self.env_step), self.model_state())
        state = {
            "version": CHECKPOINT_VERSION,
            "device_type": self.device.type,  # the random streams below are this device's
            "env_step": self.env_step,
            "episode": self.episode,
            "model_trainings": self.model_trainings,
            "model": self.model.state_dict(),
            "optimizer": self.model_trainer.optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "plan_generator": self.plan_generator.get_state(),
            "train_rng": self.train_rng.bit_generator.state,
            "action_rng": self.action_rng.bit_generator.state,
            "env": self.task.save_env_state(self.env),
            "env_seeded": self.env_seeded,
            "obs": self.obs,
            "episode_reward": self.episode_reward,
            "episode_length": self.episode_length,
            "agent": self.mpc_agent.state_dict(),
            "elapsed": self.wall_time(),
            "returns": list(self.returns),
            "exploration": self._exploration_state(),
            "best_return": self.best_return,
            "first_best_step": self.first_best_step,
        }
        # The rows this state counts reach the disk first: a resume trusts them (truncate).
        for log in (self.results, self.model_log, self.uncertainty_log):
            log.sync()
        atomic_torch_save(self.run_dir.state_path, state)
        self.state_saved_at_step = self.env_step
        self.tensorboard.flush()
        self.run_dir.write_status("running", env_step=self.env_step, episodes=self.episode)

    def _exploration_state(self) -> dict:
        state = {
            "uncertainty_env_steps": self.uncertainty_env_steps,
            "model_uncertainty": self.model_uncertainty,
            "d_unc": self.d_unc,
            "unc_env_seeded": self.unc_env_seeded,
        }
        if self.explores:
            state.update(
                epsilon=self.objective.epsilon,
                schedule=self.epsilon_schedule.state_dict(),
                sampling=self.sampling.state_dict(),
                unc_env=self.task.save_env_state(self.unc_env),
                unc_rng=self.unc_rng.bit_generator.state,
                unc_agent=self.unc_agent.state_dict(),
            )
            # A run resumed from a version whose pi_u shared the training planner's
            # generator keeps sharing it (see _load_exploration_state), so it saves no
            # generator of its own: its next resume must share it again.
            if self.config.agent == "explore-policy" and self.unc_agent.sampler.generator is self.unc_plan_generator:
                state["unc_plan_generator"] = self.unc_plan_generator.get_state()
        return state

    def _load_exploration_state(self, state: dict) -> None:
        self.uncertainty_env_steps = state["uncertainty_env_steps"]
        self.model_uncertainty = state["model_uncertainty"]
        self.d_unc = state["d_unc"]
        self.unc_env_seeded = state["unc_env_seeded"]
        if self.explores:
            self.objective.epsilon = state["epsilon"]
            self.epsilon_schedule.load_state_dict(state["schedule"])
            self.sampling.load_state_dict(state["sampling"])
            # A resume may extend the run (--steps): the adaptive interval's cap
            # (num_steps / 10) follows the new length from the next collection on.
            self.sampling.num_steps = steps_after_random_trial(self.config.train.num_steps,
                                                               self.config.train.random_steps)
            self.unc_env = self.task.load_env_state(self.unc_env, state["unc_env"])
            self.unc_rng.bit_generator.state = state["unc_rng"]
            if self.config.agent == "explore-policy":
                if "unc_plan_generator" in state:
                    self.unc_plan_generator.set_state(state["unc_plan_generator"].cpu())
                else:
                    # Saved by a version whose pi_u shared the training planner's
                    # generator: keep sharing it, so the run resumes exactly.
                    self.unc_agent.sampler.generator = self.plan_generator
            self.unc_agent.load_state_dict(state["unc_agent"])

    def load_checkpoint(self) -> bool:
        """Restore the latest full state; False when the run has none yet."""
        path = self.run_dir.state_path
        if not path.exists():
            return False
        state = torch.load(path, map_location=self.device, weights_only=False)
        if state.get("version") != CHECKPOINT_VERSION:
            raise RuntimeError(f"{path}: checkpoint version {state.get('version')} is not {CHECKPOINT_VERSION}")
        saved_on = state.get("device_type", self.device.type)  # absent in checkpoints before it was saved
        if saved_on != self.device.type:
            # A CUDA generator's state does not load into a CPU one (nor back), and the run would
            # not go on as it would have: a run continues on the kind of device it began on.
            raise RuntimeError(
                f"{path} was saved on a {saved_on} device and its random streams are that device's; "
                f"resume it where config.yaml's device '{self.config.device}' gives {saved_on} (here: {self.device.type})"
            )
        self.model.load_state_dict(state["model"])
        self.model_trainer.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.plan_generator.set_state(state["plan_generator"].cpu())
        self.train_rng.bit_generator.state = state["train_rng"]
        self.action_rng.bit_generator.state = state["action_rng"]
        self.env = self.task.load_env_state(self.env, state["env"])
        self.mpc_agent.load_state_dict(state["agent"])
        for key in ("env_step", "episode", "model_trainings", "env_seeded", "obs", "episode_reward",
                    "episode_length", "returns", "best_return", "first_best_step"):
            setattr(self, key, state[key])
        self._load_exploration_state(state["exploration"])
        self.elapsed_before = state["elapsed"]
        self._start = time.perf_counter()
        self.state_saved_at_step = self.env_step
        # Rows logged after this checkpoint will be produced again.
        self._cut_logs_to_own_rows()
        return True


def _progress_bar(total: int, initial: int, enabled: bool, config: ExperimentConfig):
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=initial,
        disable=not enabled,
        desc=f"{config.task}/{config.agent}/seed_{config.seed}",
        unit="step",
        dynamic_ncols=True,
        mininterval=0.5,
    )


def write_config(run_dir: RunDirectory, config: ExperimentConfig) -> None:
    atomic_write_text(run_dir.config_path, config.to_yaml())
