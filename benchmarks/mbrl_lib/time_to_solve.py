"""mbrl-lib 0.2.0's own PETS on its own cart-pole preset: wall time to the first 200-return episode.

Run with the throwaway virtualenv of ``setup_venv.sh`` (never with mbexplore's):

    /tmp/mbrl-venv/bin/python benchmarks/mbrl_lib/time_to_solve.py --seeds 0,1,2
    # smoke: a few planned steps of a tiny planner
    /tmp/mbrl-venv/bin/python benchmarks/mbrl_lib/time_to_solve.py --seeds 0 --timeout 120 \\
        --override overrides.num_steps=210 --override overrides.cem_population_size=20

For each seed a worker process (this file with ``--worker``) does what
mbrl-lib's ``examples/main.py`` does for ``algorithm=pets
overrides=pets_cartpole``: compose the package's hydra configuration
(``main.yaml``: PETS, the 7-member GaussianMLP ensemble, the pets_cartpole
overrides, CEM), build the environment with mbrl-lib's handler, seed numpy
and torch, and call ``mbrl.algorithms.pets.train``. The parent polls the
``results.csv`` that mbrl-lib's logger writes into the worker's directory
(one row per episode, flushed per row), and stops the worker at the first
episode whose return reaches ``--target``.

What had to be adapted to run mbrl-lib 0.2.0's configuration on hydra 1.3
(the wheel pins hydra-core 1.0.3, which does not import on Python 3.11):

* its YAML files start with ``# @package _group_``, a hydra 1.0 header that
  hydra 1.3 takes literally (every group would land under a key named
  ``_group_``); the files are composed from a temporary copy with that line
  removed, which gives the group's own package, i.e. what hydra 1.0 did;
* the wheel ships ``conf/`` without its ``action_optimizer/`` folder, so
  ``main.yaml``'s default ``action_optimizer: cem`` cannot be found; the copy
  gets an ``action_optimizer/cem.yaml`` with the values of mbrl-lib's
  repository file (every CEM setting taken from the ``cem_*`` keys of the
  overrides preset, elites' mean returned, device from the top level);
* ``_recursive_: false`` is added to the agent and the model configs
  (hydra >= 1.1 would otherwise instantiate their nested ``*_cfg`` entries,
  which mbrl-lib instantiates itself).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # benchlib: the standard library only
import benchlib  # noqa: E402

# mbrl-lib's repository file action_optimizer/cem.yaml, missing from the 0.2.0 wheel.
CEM_OPTIMIZER_CONFIG = {
    "_target_": "mbrl.planning.CEMOptimizer",
    "num_iterations": "${overrides.cem_num_iters}",
    "elite_ratio": "${overrides.cem_elite_ratio}",
    "population_size": "${overrides.cem_population_size}",
    "alpha": "${overrides.cem_alpha}",
    "lower_bound": "???",
    "upper_bound": "???",
    "return_mean_elites": True,
    "device": "${device}",
    "clipped_normal": "${overrides.cem_clipped_normal}",
}
PACKAGE_HEADER = "# @package _group_"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--target", type=float, default=200.0, help="episode return that counts as solved")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per seed before giving up")
    p.add_argument("--poll", type=float, default=0.5, help="seconds between looks at results.csv")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch threads in the worker")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="hydra override for mbrl-lib's config, e.g. overrides.num_steps=1000 (repeatable)")
    p.add_argument("--keep", metavar="DIR", help="keep the workers' directories under DIR")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    # internal: the training process itself
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--work-dir", help=argparse.SUPPRESS)
    return p.parse_args(argv)


# ---------------------------------------------------------------- worker side


def prepare_config_dir(destination: Path) -> Path:
    """A copy of the installed package's conf/ that hydra 1.3 can compose (see the module doc)."""
    import mbrl

    source = Path(mbrl.__file__).parent / "examples" / "conf"
    for path in source.rglob("*.yaml"):
        target = destination / path.relative_to(source)
        target.parent.mkdir(parents=True, exist_ok=True)
        lines = [line for line in path.read_text().splitlines(keepends=True) if line.strip() != PACKAGE_HEADER]
        target.write_text("".join(lines))
    cem = destination / "action_optimizer" / "cem.yaml"
    if not cem.exists():
        from omegaconf import OmegaConf

        cem.parent.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(OmegaConf.create(CEM_OPTIMIZER_CONFIG), cem)
    return destination


def compose_config(config_dir: Path, seed: int, device: str, overrides: list[str]):
    import hydra

    with hydra.initialize_config_dir(config_dir=str(config_dir), version_base=None):
        return hydra.compose(
            "main",
            overrides=[
                f"seed={seed}",
                f"device={device}",
                "++algorithm.agent._recursive_=false",
                "++dynamics_model._recursive_=false",
                *overrides,
            ],
        )


def run_worker(args: argparse.Namespace) -> int:
    warnings.simplefilter("ignore")
    import numpy as np
    import torch

    import mbrl.algorithms.pets as pets
    import mbrl.util

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    work_dir = Path(args.work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    cfg = compose_config(prepare_config_dir(work_dir / "conf"), args.seed, args.device, args.override)
    (work_dir / "config.yaml").write_text(__import__("omegaconf").OmegaConf.to_yaml(cfg))
    # What mbrl-lib's examples/main.py does before calling the algorithm.
    env, term_fn, reward_fn = mbrl.util.create_handler(cfg).make_env(cfg)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    best = pets.train(env, term_fn, reward_fn, cfg, silent=False, work_dir=str(work_dir))
    print(f"mbrl-lib pets finished: best return {best}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- parent side


def read_returns(path: Path) -> list[tuple[int, float]]:
    """(env_step, episode_reward) rows of mbrl-lib's results.csv; incomplete rows are skipped."""
    if not path.exists():
        return []
    rows = []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            try:
                rows.append((int(float(row["env_step"])), float(row["episode_reward"])))
            except (KeyError, TypeError, ValueError):
                continue
    return rows


def solve_one(args: argparse.Namespace, seed: int, root: Path) -> dict:
    work_dir = root / f"seed_{seed}"
    if work_dir.exists():
        shutil.rmtree(work_dir)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--seed", str(seed),
           "--work-dir", str(work_dir), "--device", args.device]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    for item in args.override:
        cmd += ["--override", item]
    log = (root / f"seed_{seed}.log").open("w")
    result = {"seed": seed, "solved": False, "wall_s": None, "env_step": None, "episodes": 0,
              "best_return": None, "exit": None}
    start = time.perf_counter()
    proc = None
    try:
        # In this script's process group, not a session of its own: started by time_to_solve.py this
        # script leads a session, whose kill (benchlib.kill_child) then reaches the worker too.
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        while True:
            rows = read_returns(work_dir / "results.csv")
            result["episodes"] = len(rows)
            if rows:
                result["best_return"] = max(r for _, r in rows)
            hit = next(((step, r) for step, r in rows if r >= args.target), None)
            if hit is not None:
                result.update(solved=True, wall_s=time.perf_counter() - start, env_step=hit[0])
                break
            if proc.poll() is not None:
                result["exit"] = proc.returncode
                break
            if time.perf_counter() - start > args.timeout:
                result["exit"] = "timeout"
                break
            time.sleep(args.poll)
    finally:
        if proc is not None:  # SIGTERM: mbrl-lib's loop has no handler, it ends there
            benchlib.stop_child(proc, signal.SIGTERM, grace_s=15.0)
        log.close()
    if not result["solved"]:
        result["elapsed_s"] = time.perf_counter() - start
        result["log_tail"] = (root / f"seed_{seed}.log").read_text()[-2000:]
    return result


def solve_all(args: argparse.Namespace, seeds: list[int], root: Path, results: list[dict]) -> None:
    for seed in seeds:
        r = solve_one(args, seed, root)
        results.append(r)
        what = (f"solved in {r['wall_s']:.1f} s (episode ending at env step {r['env_step']})" if r["solved"]
                else f"not solved (exit {r['exit']}, best return {r['best_return']}, {r['episodes']} episodes)")
        print(f"mbrl-lib seed {seed}: {what}", file=sys.stderr)
        if not r["solved"] and r["exit"] not in (0, "timeout"):
            print(r.get("log_tail", ""), file=sys.stderr)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker:
        return run_worker(args)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mbrl-tts-"))
    root.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        with benchlib.signals_as_interrupt():  # a SIGTERM from time_to_solve.py stops the worker too
            solve_all(args, seeds, root, results)
    except KeyboardInterrupt:
        print(f"mbrl-lib time_to_solve: interrupted after {len(results)} seed(s)", file=sys.stderr)
        return 130
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    solved = [r["wall_s"] for r in results if r["solved"]]
    out = {
        "library": "mbrl-lib",
        "preset": "pets_cartpole (mbrl-lib's own)",
        "overrides": args.override,
        "target": args.target,
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "results": results,
        "solved": len(solved),
        "median_wall_s": statistics.median(solved) if len(solved) == len(results) and solved else None,
        "median_wall_s_of_solved": statistics.median(solved) if solved else None,
    }
    text = json.dumps(out)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
