"""mbrl-lib 0.2.0's PETS planner on cart-pole or half-cheetah: median time of one act().

Run with the throwaway virtualenv of ``setup_venv.sh`` (never with mbexplore's):

    /tmp/mbrl-venv/bin/python benchmarks/mbrl_lib/plan_step.py --steps 20
    /tmp/mbrl-venv/bin/python benchmarks/mbrl_lib/plan_step.py --steps 20 --shape 350,20,15,5 --shape 100,20,15,5
    /tmp/mbrl-venv/bin/python benchmarks/mbrl_lib/plan_step.py --task halfcheetah --transitions T.npz \\
        --population 200 --elite-ratio 0.16 --alpha 0.12

Everything is built through mbrl-lib's own Python API, as its PETS example
does: ``mbrl.util.common.create_one_dim_tr_model`` instantiates a
``GaussianMLP`` ensemble from a config and wraps it in a
``OneDTransitionRewardModel``; ``ModelEnv`` rolls it out with mbrl-lib's
cart-pole reward and termination functions; and
``create_trajectory_optim_agent_for_model`` instantiates a
``TrajectoryOptimizerAgent`` with its ``CEMOptimizer``.

Half-cheetah uses mbrl-lib's PETS half-cheetah pieces as its
``pets_halfcheetah`` example configures them: ``reward_fns.halfcheetah``,
``termination_fns.no_termination``, ``HalfCheetahEnv.preprocess_fn`` as the
observation pre-processing (drop obs[0], sin/cos of the root angle) and
``no_delta_list: [0]``. mbrl 0.2.0's wheel ships without the
``half_cheetah.xml`` its environment loads, so the environment itself cannot be
built from PyPI; only its spaces are needed for planning (18-dim observation,
6 torques in [-1, 1]), and the normalizer's transitions come from
``--transitions``, an ``.npz`` of random-action transitions (``obs``,
``action``, ``next_obs``) that ``compare_mbrl_lib.py`` writes from mbexplore's
own PETS half-cheetah, which has the same observation layout.

The defaults are mbexplore's thesis cart-pole preset (the ``planner`` and
``dynamics`` sections of presets/tasks/cartpole/thesis.yaml and the schema
defaults): 5 members, 4 hidden layers of 200 with SiLU, random_model
propagation (TS1), 20 particles, horizon 15, CEM with population 350, elite
ratio 0.1, 5 iterations, alpha 0.1, the elites' mean returned, truncated (not
clipped) normal sampling. The weights are random (mbrl-lib's own
initialization); the input normalizer is fitted on transitions of random
actions in mbrl-lib's cart-pole, so the planner sees sane inputs.

Prints one JSON object on stdout (per-step times in seconds, their median,
the configuration, the versions); everything else goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings


# mbrl-lib's names for each task's pieces (its conf/overrides/pets_*.yaml):
# reward and termination functions, observation pre-processing, no-delta dims.
TASKS = {
    "cartpole": {"reward": "cartpole", "termination": "cartpole", "obs_process_fn": None, "no_delta_list": None},
    "halfcheetah": {
        "reward": "halfcheetah",
        "termination": "no_termination",
        "obs_process_fn": "mbrl.env.pets_halfcheetah.HalfCheetahEnv.preprocess_fn",
        "no_delta_list": [0],
    },
}


def _parse_shape(text: str) -> tuple[int, int, int, int]:
    parts = text.split(",")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"--shape wants POPULATION,PARTICLES,HORIZON,ITERATIONS, got '{text}'")
    try:
        return tuple(int(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shape wants four integers, got '{text}'") from None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="cartpole", choices=sorted(TASKS), help="which mbrl-lib task (default cartpole)")
    p.add_argument("--transitions", default=None,
                   help=".npz with obs / action / next_obs for the normalizer (required for halfcheetah)")
    p.add_argument("--steps", type=int, default=20, help="timed act() calls (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed act() calls first (default 3)")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--population", type=int, default=350)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--elite-ratio", type=float, default=0.1)
    p.add_argument("--alpha", type=float, default=0.1)
    p.add_argument("--ensemble-size", type=int, default=5)
    p.add_argument("--hidden-size", type=int, default=200)
    p.add_argument("--num-layers", type=int, default=4, help="hidden layers (mbrl-lib's num_layers)")
    p.add_argument("--propagation", default="random_model", choices=["random_model", "fixed_model", "expectation"])
    p.add_argument(
        "--shape",
        type=_parse_shape,
        action="append",
        default=None,
        metavar="POP,PARTICLES,HORIZON,ITERS",
        help="measure this planner shape (repeatable); default: the single shape given by the flags above",
    )
    p.add_argument("--normalizer-samples", type=int, default=1000, help="random-action transitions for the normalizer")
    return p.parse_args(argv)


def _random_transitions(env, n: int, rng):
    """Transitions of uniform random actions in ``env`` (gymnasium 0.26 API), as numpy arrays."""
    import numpy as np

    obs_l, act_l, next_l, rew_l, term_l, trunc_l = [], [], [], [], [], []
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    low, high = env.action_space.low, env.action_space.high
    while len(obs_l) < n:
        action = rng.uniform(low, high).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        obs_l.append(obs)
        act_l.append(action)
        next_l.append(next_obs)
        rew_l.append(reward)
        term_l.append(terminated)
        trunc_l.append(truncated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    as_array = lambda xs, dt: np.asarray(xs, dtype=dt)  # noqa: E731
    return (
        as_array(obs_l, np.float32),
        as_array(act_l, np.float32),
        as_array(next_l, np.float32),
        as_array(rew_l, np.float32),
        as_array(term_l, bool),
        as_array(trunc_l, bool),
    )


class _SpacesOnly:
    """Stands in for an environment where mbrl-lib's planner only reads the spaces."""

    def __init__(self, obs_dim: int, action_dim: int):
        import numpy as np
        from gymnasium.spaces import Box

        self.observation_space = Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        self.action_space = Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)


def _load_transitions(path: str):
    """The ``_random_transitions`` tuple from an .npz of obs / action / next_obs (rewards and flags zero)."""
    import numpy as np

    data = np.load(path)
    obs = data["obs"].astype(np.float32)
    n = len(obs)
    return (obs, data["action"].astype(np.float32), data["next_obs"].astype(np.float32),
            np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool))


def build_agent(args, shape, env, transitions):
    """mbrl-lib's PETS agent for ``shape`` = (population, particles, horizon, iterations)."""
    import omegaconf
    import torch

    import mbrl.env.reward_fns as reward_fns
    import mbrl.env.termination_fns as termination_fns
    import mbrl.models
    import mbrl.planning
    import mbrl.types
    import mbrl.util.common

    population, particles, horizon, iterations = shape
    if (population * particles) % args.ensemble_size != 0 and args.propagation != "expectation":
        # GaussianMLP raises on this itself, deep inside the first rollout.
        raise SystemExit(
            f"mbrl-lib's GaussianMLP needs population*particles ({population * particles}) to be a "
            f"multiple of the ensemble size ({args.ensemble_size})"
        )
    obs_shape, act_shape = env.observation_space.shape, env.action_space.shape
    # Hydra >= 1.1 instantiates nested configs recursively by default; mbrl-lib
    # 0.2.0 was written for hydra 1.0 and expects nested `*_cfg` entries to
    # arrive as configs (it instantiates them itself), hence `_recursive_: False`
    # on both configs: without it GaussianMLP receives an nn.SiLU instead of
    # activation_fn_cfg, and TrajectoryOptimizerAgent a CEMOptimizer instead of
    # optimizer_cfg, and each fails.
    cfg = omegaconf.OmegaConf.create(
        {
            "dynamics_model": {
                "_target_": "mbrl.models.GaussianMLP",
                "_recursive_": False,
                "device": args.device,
                "num_layers": args.num_layers,
                "in_size": "???",
                "out_size": "???",
                "ensemble_size": args.ensemble_size,
                "hid_size": args.hidden_size,
                "deterministic": False,
                "propagation_method": args.propagation,
                "learn_logvar_bounds": False,
                "activation_fn_cfg": {"_target_": "torch.nn.SiLU"},
            },
            # mbrl-lib's algorithm/pets.yaml values for these.
            "algorithm": {
                "learned_rewards": False,
                "target_is_delta": True,
                "normalize": True,
                "normalize_double_precision": True,
            },
            "overrides": {
                "num_elites": args.ensemble_size,
                "obs_process_fn": TASKS[args.task]["obs_process_fn"],
                "no_delta_list": TASKS[args.task]["no_delta_list"],
            },
        }
    )
    dynamics_model = mbrl.util.common.create_one_dim_tr_model(cfg, obs_shape, act_shape)
    dynamics_model.update_normalizer(mbrl.types.TransitionBatch(*transitions))

    generator = torch.Generator(device=args.device)
    generator.manual_seed(args.seed)
    pieces = TASKS[args.task]
    model_env = mbrl.models.ModelEnv(
        env,
        dynamics_model,
        getattr(termination_fns, pieces["termination"]),
        getattr(reward_fns, pieces["reward"]),
        generator=generator,
    )
    agent_cfg = omegaconf.OmegaConf.create(
        {
            "_target_": "mbrl.planning.TrajectoryOptimizerAgent",
            "_recursive_": False,
            "action_lb": "???",  # filled from the env by complete_agent_cfg
            "action_ub": "???",
            "planning_horizon": horizon,
            "replan_freq": 1,
            "verbose": False,
            "optimizer_cfg": {
                # Instantiated later by TrajectoryOptimizer, after it has written
                # the horizon-tiled action bounds into this config.
                "_target_": "mbrl.planning.CEMOptimizer",
                "num_iterations": iterations,
                "elite_ratio": args.elite_ratio,
                "population_size": population,
                "alpha": args.alpha,
                "lower_bound": "???",
                "upper_bound": "???",
                "return_mean_elites": True,
                "device": args.device,
                "clipped_normal": False,
            },
        }
    )
    return mbrl.planning.create_trajectory_optim_agent_for_model(model_env, agent_cfg, num_particles=particles)


def measure(agent, observations, steps: int, warmup: int) -> list[float]:
    """Times ``steps`` act() calls after ``warmup`` untimed ones, cycling through real observations."""
    import torch

    times = []
    for i in range(warmup + steps):
        obs = observations[i % len(observations)]
        start = time.perf_counter()
        agent.act(obs)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - start
        if i >= warmup:
            times.append(elapsed)
    return times


def main(argv=None) -> int:
    args = parse_args(argv)
    warnings.simplefilter("ignore")  # hydra / gymnasium deprecation chatter; stdout stays JSON only
    import numpy as np
    import torch

    import mbrl
    import mbrl.env.cartpole_continuous as cartpole_continuous

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)  # random_model propagation draws from torch's global generator
    rng = np.random.default_rng(args.seed)

    import gymnasium as gym

    if args.task == "cartpole":
        # The same environment (and time limit) as mbrl-lib's handler builds for "cartpole_continuous".
        env = gym.wrappers.TimeLimit(cartpole_continuous.CartPoleEnv(), max_episode_steps=200)
        transitions = _random_transitions(env, args.normalizer_samples, rng)
    else:
        if args.transitions is None:
            raise SystemExit(f"--task {args.task} needs --transitions (an .npz with obs, action, next_obs)")
        env = _SpacesOnly(obs_dim=18, action_dim=6)
        transitions = _load_transitions(args.transitions)
    observations = transitions[0]

    shapes = args.shape or [(args.population, args.particles, args.horizon, args.iterations)]
    results = []
    for shape in shapes:
        agent = build_agent(args, shape, env, transitions)
        agent.reset()
        times = measure(agent, observations, args.steps, args.warmup)
        population, particles, horizon, iterations = shape
        results.append(
            {
                "population": population,
                "particles": particles,
                "horizon": horizon,
                "iterations": iterations,
                "model_evals_per_step": population * particles * horizon * iterations,
                "step_times_s": times,
                "median_s": statistics.median(times),
                "min_s": min(times),
            }
        )
        print(
            f"mbrl-lib pets {args.task} {population}x{particles}x{horizon}x{iterations}: "
            f"median {statistics.median(times) * 1000:.1f} ms/step over {len(times)} steps",
            file=sys.stderr,
        )
    import hydra
    import omegaconf

    out = {
        "library": "mbrl-lib",
        "task": args.task,
        "mbrl_version": mbrl.__version__,
        "torch_version": torch.__version__,
        "hydra_version": hydra.__version__,
        "omegaconf_version": omegaconf.__version__,
        "python": platform.python_version(),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "device": args.device,
        "steps": args.steps,
        "warmup": args.warmup,
        "config": {
            "ensemble_size": args.ensemble_size,
            "num_layers": args.num_layers,
            "hidden_size": args.hidden_size,
            "activation": "silu",
            "propagation": args.propagation,
            "elite_ratio": args.elite_ratio,
            "alpha": args.alpha,
            "return_mean_elites": True,
            "clipped_normal": False,
        },
        "results": results,
    }
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
