"""``mbexplore video``: render evaluation episodes of a trained run to an mp4.

    mbexplore video RUN_DIR [--checkpoint STEP|final] [--out FILE.mp4] [--episodes 1]
                            [--variant NAME] [--seed N]

Loads the run's ``config.yaml`` and a model snapshot ``checkpoints/model_<step>.pt``,
builds the model and the MPC agent exactly as training does
(:mod:`mbexplore.runner.build`), and plays episodes planning with the model
on the task's reward (PETS planning, no exploration bonus: eps = 0), or on a
reward variant (a transfer task, thesis 5.5). Frames come from MuJoCo's
offscreen renderer (gymnasium ``render_mode="rgb_array"``), which needs a
headless OpenGL backend: ``MUJOCO_GL=egl`` or ``osmesa`` (taken from the
environment, else the first of the two that works here). Where none works,
or the task has no renderer, it says so in one line (exit status 2).
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
from pathlib import Path

import numpy as np

HEADLESS_BACKENDS = ("egl", "osmesa")
_PROBE = (
    "import os, sys\n"
    "backend = os.environ['MUJOCO_GL']\n"
    "module = __import__('mujoco.' + backend, fromlist=['GLContext'])\n"
    "context = module.GLContext(16, 16)\n"
    "context.make_current()\n"
    "context.free()\n"
)


class VideoError(RuntimeError):
    """Why no video can be made, in one line for the user."""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "video",
        help="render evaluation episodes of a trained run to an mp4 (MuJoCo tasks)",
        description="Plan with a run's model checkpoint (no exploration) and save the episodes as an mp4.",
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (with config.yaml and checkpoints/)")
    parser.add_argument("--checkpoint", default="final", metavar="STEP|final",
                        help="which checkpoints/model_<STEP>.pt to plan with (default final: the last one)")
    parser.add_argument("--out", metavar="FILE.mp4", help="output file (default RUN_DIR/videos/model_<STEP, 8 digits>[_<VARIANT>].mp4)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to play, one after the other (default 1)")
    parser.add_argument("--variant", default=None, help="plan on a reward variant of the task, e.g. velocity_4")
    parser.add_argument("--seed", type=int, default=0, help="seeds the environment and the planner (default 0)")
    parser.set_defaults(handler=cmd_video)


def cmd_video(args) -> int:
    try:
        path, returns = make_video(
            args.run_dir, checkpoint=args.checkpoint, out=args.out, episodes=args.episodes,
            variant=args.variant, seed=args.seed,
        )
    except VideoError as err:
        print(f"mbexplore: error: {err}", file=sys.stderr)
        return 2
    shown = ", ".join(f"{r:.1f}" for r in returns)
    print(f"wrote {path}: {len(returns)} episode(s), returns {shown}")
    return 0


def find_checkpoint(run_dir: Path, checkpoint: str) -> tuple[int, Path]:
    """``(step, path)`` of ``model_<step>.pt`` for a step number or ``final`` (the highest step)."""
    folder = run_dir / "checkpoints"
    found = {}
    for file in folder.glob("model_*.pt"):
        try:
            found[int(file.stem.removeprefix("model_"))] = file
        except ValueError:
            continue
    if not found:
        raise VideoError(f"{run_dir} has no model checkpoints (checkpoints/model_<step>.pt)")
    if checkpoint == "final":
        step = max(found)
    else:
        try:
            step = int(checkpoint)
        except ValueError:
            raise VideoError(f"--checkpoint must be a step number or final, got '{checkpoint}'") from None
        if step not in found:
            raise VideoError(f"no checkpoint at step {step} in {folder} (there are: {', '.join(map(str, sorted(found)))})")
    return step, found[step]


def select_gl_backend() -> str:
    """The headless OpenGL backend to render with; sets ``MUJOCO_GL`` (and PyOpenGL's platform).

    ``MUJOCO_GL`` from the environment wins; otherwise EGL, then OSMesa, each
    tried in a subprocess (a failed OpenGL set-up cannot be undone in-process).
    """
    wanted = os.environ.get("MUJOCO_GL")
    candidates = (wanted,) if wanted else HEADLESS_BACKENDS
    failures = []
    for backend in candidates:
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        try:
            probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        except subprocess.TimeoutExpired:
            failures.append(f"{backend}: no answer within 120 s")
            continue
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
        last = (probe.stderr.strip().splitlines() or ["failed"])[-1]
        failures.append(f"{backend}: {last}")
    raise VideoError(
        "no headless OpenGL backend for MuJoCo's renderer ("
        + "; ".join(failures)
        + "); install EGL or OSMesa (Debian: apt-get install libegl1 libosmesa6) or set MUJOCO_GL"
    )


def make_video(
    run_dir: str | Path,
    *,
    checkpoint: str = "final",
    out: str | Path | None = None,
    episodes: int = 1,
    variant: str | None = None,
    seed: int = 0,
) -> tuple[Path, list[float]]:
    """Render ``episodes`` planned episodes of a run's checkpoint to ``out``; returns (path, returns)."""
    from mbexplore.analysis.evaluate import load_checkpoint_model
    from mbexplore.analysis.runs import AnalysisError
    from mbexplore.config import ConfigError, load_run_config
    from mbexplore.runner.build import build_mpc_agent, resolve_device, seeded_generator
    from mbexplore.tasks import get_task

    run_dir = Path(run_dir)
    if episodes < 1:
        raise VideoError(f"--episodes must be at least 1, got {episodes}")
    if seed < 0:
        raise VideoError(f"--seed must be >= 0, got {seed}")
    if out:  # (None or "": the default path below)
        _check_out_path(Path(out))
    if not (run_dir / "config.yaml").is_file():
        raise VideoError(f"{run_dir} is not a run directory (no config.yaml)")
    try:
        config = load_run_config(run_dir / "config.yaml")
        # With a variant, the environment's reward is the variant's too, so the
        # printed returns are the transfer task's.
        task = get_task(config.task, config.train.trial_length).for_variant(variant)
    except ConfigError as err:
        raise VideoError(str(err)) from None
    except (KeyError, ValueError) as err:
        raise VideoError(str(err.args[0])) from None
    step, checkpoint_path = find_checkpoint(run_dir, checkpoint)
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (imageio's mp4 writer)
    except ImportError:
        raise VideoError("writing mp4 needs imageio with ffmpeg: pip install 'mbexplore[video]'") from None
    try:
        env = task.make_env()
    except ConfigError as err:
        raise VideoError(str(err)) from None
    try:
        if not hasattr(env.unwrapped, "mujoco_renderer"):
            raise VideoError(f"task {config.task} has no renderer (videos are made for the MuJoCo tasks)")
        try:
            device = resolve_device("auto")
            model = load_checkpoint_model(config, task, checkpoint_path, device)  # as `mbexplore evaluate` loads it
        except (AnalysisError, RuntimeError) as err:  # a broken checkpoint; a device torch cannot use
            raise VideoError(str(err)) from None
        low = np.asarray(env.action_space.low, dtype=np.float32)
        high = np.asarray(env.action_space.high, dtype=np.float32)
        planner_seed = np.random.SeedSequence(seed).spawn(2)[1]  # the planner's stream as before
        agent = build_mpc_agent(config, task, model, low, high, seeded_generator(planner_seed, device))
        select_gl_backend()
        env.unwrapped.render_mode = "rgb_array"
        out_path = Path(out) if out else run_dir / "videos" / f"model_{step:08d}{'_' + variant if variant else ''}.mp4"
        out_path.parent.mkdir(parents=True, exist_ok=True)
        returns = _write_episodes(imageio, env, agent, out_path, episodes, seed)
    finally:
        env.close()
    return out_path, returns


VIDEO_SUFFIXES = (".mp4",)
"""What ``--out`` may end in: the mp4 writer that imageio-ffmpeg provides."""


def _check_out_path(out_path: Path) -> None:
    """Refuse an ``--out`` that cannot be written, before anything is loaded or planned."""
    if out_path.suffix.lower() not in VIDEO_SUFFIXES:
        raise VideoError(f"--out {out_path}: the file must end in {', '.join(VIDEO_SUFFIXES)}")
    if out_path.is_dir():
        raise VideoError(f"--out {out_path} is a folder; name a file in it, e.g. {out_path / 'episode.mp4'}")
    for parent in out_path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise VideoError(f"--out {out_path}: {parent} is a file, not a folder")
            break


def _write_episodes(imageio, env, agent, out_path: Path, episodes: int, seed: int) -> list[float]:
    """Plan and render ``episodes`` episodes into ``out_path``; returns their returns.

    The frames go to a hidden file beside it (same suffix, so the writer picks the
    container), renamed over ``out_path`` only once every episode is written: an
    interrupted or failed video leaves no truncated mp4 that looks finished.
    """
    partial = out_path.with_name(f".{out_path.stem}.{secrets.token_hex(6)}.partial{out_path.suffix}")
    fps = int(env.unwrapped.metadata.get("render_fps", 30))
    returns = []
    try:
        with imageio.get_writer(partial, fps=fps, macro_block_size=8) as writer:
            for episode in range(episodes):
                obs, _ = env.reset(seed=seed if episode == 0 else None)  # seeded once, then continuing
                agent.reset()
                writer.append_data(env.render())
                total, done = 0.0, False
                while not done:
                    obs, reward, terminated, truncated, _ = env.step(agent.act(obs))
                    total += float(reward)
                    done = terminated or truncated
                    writer.append_data(env.render())
                returns.append(total)
        os.replace(partial, out_path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return returns
